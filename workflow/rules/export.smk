rule export:
    input:
        lambda w: TARGETS[w.out].final_tracks(),
    output:
        "{out}/summary.csv",
        "{out}/trajectories.png",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["export"]),
    log:
        "{out}/logs/export.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d export {params.exp:q} --out {wildcards.out:q} --params {params.cfg:q} --log {log:q}"


rule evaluate:
    input:
        lambda w: TARGETS[w.out].final_tracks(),
    output:
        "{out}/evaluation.json",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["evaluate"]),
    log:
        "{out}/logs/evaluate.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d evaluate-experiment {params.exp:q} --out {wildcards.out:q} --params {params.cfg:q} "
        "--log {log:q}"
