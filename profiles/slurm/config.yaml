# Cluster profile: snakemake --profile profiles/slurm
# Needs the executor plugin: pip install snakemake-executor-plugin-slurm
executor: slurm
jobs: 50
latency-wait: 60
retries: 1
default-resources:
  mem_mb: 4000
  runtime: 240        # minutes
  cpus_per_task: 1
