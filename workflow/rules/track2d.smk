rule track2d:
    input:
        video=lambda w: wf.video_input(TARGETS[w.out], w.view),
        # with track2d.chunk_jobs: the chunks' tables, joined here (else none)
        chunks=lambda w: TARGETS[w.out].track2d_chunks(w.view),
    output:
        "{out}/tracks2d/{view}.csv",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        # experiment.yaml's settings, not the file: an edited note reruns nothing
        settings=lambda w: wf.settings_arg(TARGETS[w.out]),
        cfg=wf.json_arg(config["track2d"]),
        join=lambda w: wf.join_arg(TARGETS[w.out].track2d_chunks(w.view)),
    threads: config["track2d"]["workers"]
    log:
        "{out}/logs/track2d_{view}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d track2d {params.exp:q} --view {wildcards.view} --out {wildcards.out:q} "
        "--params {params.cfg:q} --workers {threads} {params.join} --log {log:q}"


rule track2d_chunk:
    # one chunk of a long video (track2d.chunk_jobs): a job of its own, e.g. on a cluster
    input:
        video=lambda w: wf.video_input(TARGETS[w.out], w.view),
    output:
        temp("{out}/tracks2d/chunks/{view}.{k}.csv"),
    wildcard_constraints:
        k=r"\d+",
    params:
        exp=lambda w: wf.exp_dir(TARGETS[w.out]),
        # experiment.yaml's settings, not the file: an edited note reruns nothing
        settings=lambda w: wf.settings_arg(TARGETS[w.out]),
        cfg=wf.json_arg(config["track2d"]),
    log:
        "{out}/logs/track2d_{view}.{k}.log",
    conda:
        "../envs/zf3d.yaml"
    shell:
        "zf3d track2d {params.exp:q} --view {wildcards.view} --out {wildcards.out:q} "
        "--params {params.cfg:q} --chunk {wildcards.k} --workers 1 --log {log:q}"
