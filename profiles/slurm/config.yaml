# SLURM cluster: snakemake --profile profiles/slurm [--config experiments=PATH results=OUT]
# Needs the executor plugin: pip install snakemake-executor-plugin-slurm
# Run it from a login node, in a folder every compute node sees (results are written there).
executor: slurm
jobs: 50                  # jobs queued at once
latency-wait: 60          # s to wait for outputs to appear on a shared file system
retries: 1                # once more on a failure (node failure, preemption)
keep-going: true          # one bad recording does not stop the archive
rerun-incomplete: true
printshellcmds: true
default-resources:
  mem_mb: 2000
  runtime: 60             # minutes
  cpus_per_task: 1
# per rule, measured on 1280 x 1024 video (docs/benchmarks.md): tracking holds a few frames and
# the background model, fuse3d and export hold the tables, report draws figures
set-resources:
  calibrate:
    mem_mb: 4000
    runtime: 60
  track2d:
    mem_mb: 4000
    runtime: 720          # an hour of 60 fps video takes a few hours per view
  fuse3d:
    mem_mb: 8000
    runtime: 240
  export_tracks3d:
    mem_mb: 4000
  report:
    mem_mb: 4000
  overlay:
    runtime: 240          # re-encodes the video
# a tracking job uses as many CPUs as track2d.workers asks for (threads:)
# On clusters without job accounting (no sacct), add: slurm-status-command: squeue
