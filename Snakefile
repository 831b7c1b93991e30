# zf3d workflow: calibrate -> track2d (per view) -> fuse3d (stereo) -> export.
# Run: snakemake --cores 2 [--config experiments=PATH results=OUT]
# Logic lives in the zf3d package; this file only wires the rules.

from snakemake.utils import min_version, validate

from zf3d import workflow as wf

min_version("8.0")


configfile: f"{workflow.basedir}/config/config.yaml"


# one line per error (and --config's strings read as numbers), then Snakemake's defaults
wf.validate_config(config, f"{workflow.basedir}/config/schema.yaml")
validate(config, f"{workflow.basedir}/config/schema.yaml")

TARGETS = wf.targets(config)


wildcard_constraints:
    out=wf.out_regex(TARGETS),
    view=r"[A-Za-z0-9_-]+",


include: "workflow/rules/check.smk"
include: "workflow/rules/calibrate.smk"
include: "workflow/rules/track2d.smk"
include: "workflow/rules/fuse3d.smk"
include: "workflow/rules/export.smk"
include: "workflow/rules/report.smk"


rule all:
    input:
        [f for t in TARGETS.values() for f in t.files()],
    default_target: True
