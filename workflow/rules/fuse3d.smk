rule fuse3d:
    input:
        calibration="{out}/calibration.yaml",
        tracks=lambda w: [f"{w.out}/tracks2d/{v}.csv" for v in TARGETS[w.out].exp.views],
        # where fuse3d runs track3d (fuse3d.method auto with videos): the videos too
        videos=lambda w: wf.fuse3d_videos(TARGETS[w.out], config),
    output:
        "{out}/tracks3d.csv",
        "{out}/tracks3d.meta.yaml",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["fuse3d"]),
        detect=lambda w: wf.fuse3d_detect_arg(TARGETS[w.out], config),
    log:
        "{out}/logs/fuse3d.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d fuse3d {params.exp:q} --out {wildcards.out:q} --params {params.cfg:q} "
        "{params.detect} --log {log:q}"


rule planar:
    input:
        tracks=lambda w: [f"{w.out}/tracks2d/{v}.csv" for v in TARGETS[w.out].exp.views],
        calibration="{out}/calibration.yaml",
    output:
        "{out}/tracksplane.csv",
        "{out}/tracksplane.meta.yaml",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["planar"]),
    log:
        "{out}/logs/planar.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d planar {params.exp:q} --out {wildcards.out:q} --params {params.cfg:q} --log {log:q}"


rule relabel2d:
    input:
        tracks3d="{out}/tracks3d.csv",
        tracks2d="{out}/tracks2d/{view}.csv",
    output:
        "{out}/tracks2d_3d/{view}.csv",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
    log:
        "{out}/logs/relabel2d_{view}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d relabel2d {params.exp:q} --out {wildcards.out:q} --view {wildcards.view} "
        "--log {log:q}"
