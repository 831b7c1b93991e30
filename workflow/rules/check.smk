rule check:
    # only for an experiment that does not load (zf3d.workflow.Unloadable): its one job,
    # which fails with the experiment's error while the other experiments run
    output:
        "{out}/check.yaml",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        method=config["fuse3d"]["method"],
    log:
        "{out}/logs/check.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d check {params.exp:q} --fuse3d-method {params.method} --out {output:q} --log {log:q}"
