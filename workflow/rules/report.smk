rule report:
    input:
        lambda w: TARGETS[w.out].report_inputs(),
    output:
        "{out}/report.html",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
    log:
        "{out}/logs/report.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d report {params.exp:q} --out {wildcards.out:q} --log {log:q}"


rule overlay:
    input:
        tracks="{out}/tracks2d/{view}.csv",
        video=lambda w: wf.video_input(TARGETS[w.out], w.view),
    output:
        video="{out}/overlay/{view}.mp4",
        still="{out}/overlay/{view}.png",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        # the arena drawn comes from experiment.yaml's settings
        settings=lambda w: wf.settings_arg(TARGETS[w.out]),
        trail=config["overlay"]["trail"],
        scale=config["overlay"]["scale"],
    log:
        "{out}/logs/overlay_{view}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d overlay {params.exp:q} {input.tracks:q} --view {wildcards.view} "
        "--out {output.video:q} --trail {params.trail} --scale {params.scale} --log {log:q}"
