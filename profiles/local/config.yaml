# One machine: snakemake --profile profiles/local [--config experiments=PATH results=OUT]
# Every core; a failed experiment does not stop the others; a run killed half-way
# (power cut, Ctrl-C twice, SIGKILL) restarts where it stopped.
cores: all
keep-going: true
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
