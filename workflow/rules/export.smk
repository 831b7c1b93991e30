rule export_summary:
    input:
        lambda w: TARGETS[w.out].final_tracks(),
    output:
        "{out}/summary.csv",
        "{out}/trajectories.png",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["export"]),
    log:
        "{out}/logs/export_summary.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d export {params.exp:q} --out {wildcards.out:q} --what summary "
        "--params {params.cfg:q} --log {log:q}"


rule export_tracks3d:
    input:
        "{out}/tracks3d.csv",
        "{out}/tracks3d.meta.yaml",
    output:
        wf.export_outputs("tracks3d"),
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["export"]),
    log:
        "{out}/logs/export_tracks3d.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d export {params.exp:q} --out {wildcards.out:q} --what tracks3d "
        "--params {params.cfg:q} --log {log:q}"


rule export_tracks2d:
    input:
        "{out}/tracks2d/{view}.csv",
    output:
        wf.export_outputs("tracks2d/{view}"),
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["export"]),
    log:
        "{out}/logs/export_tracks2d_{view}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d export {params.exp:q} --out {wildcards.out:q} --what tracks2d/{wildcards.view} "
        "--params {params.cfg:q} --log {log:q}"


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


rule export_tracksplane:
    input:
        "{out}/tracksplane.csv",
        "{out}/tracksplane.meta.yaml",
    output:
        wf.export_outputs("tracksplane"),
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        cfg=wf.json_arg(config["export"]),
    log:
        "{out}/logs/export_tracksplane.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d export {params.exp:q} --out {wildcards.out:q} --what tracksplane "
        "--params {params.cfg:q} --log {log:q}"
