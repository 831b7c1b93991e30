rule track2d:
    input:
        exp=lambda w: f"{wf.exp_dir(TARGETS[w.out])}/experiment.yaml",
        video=lambda w: wf.video_input(TARGETS[w.out], w.view),
    output:
        "{out}/tracks2d/{view}.csv",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["track2d"]),
    threads: config["track2d"]["workers"]
    log:
        "{out}/logs/track2d_{view}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d track2d {params.exp:q} --view {wildcards.view} --out {wildcards.out:q} "
        "--params {params.cfg:q} --workers {threads} --log {log:q}"
