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
