rule calibrate:
    input:
        boards=lambda w: wf.calib_inputs(TARGETS[w.out]),
    output:
        "{out}/calibration.yaml",
        "{out}/calibration_qc.png",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        # experiment.yaml's settings, not the file: an edited note reruns nothing
        settings=lambda w: wf.settings_arg(TARGETS[w.out]),
        cfg=wf.json_arg(config["calibrate"]),
    log:
        "{out}/logs/calibrate.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d calibrate {params.exp:q} --out {wildcards.out:q} --params {params.cfg:q} --log {log:q}"
