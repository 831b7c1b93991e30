# zf3d workflow configuration; validated against config/schema.yaml (defaults live there).
# Override on the command line: snakemake --cores 2 --config experiments=PATH results=OUT
experiments: examples
results: results

calibrate:
  max_image_rms_px: 1.0

track2d:
  particles: 500
  seed: 0

fuse3d:
  method: auto  # track3d (3D particle filters over the videos) where every view has a video, else link
  gate_mm: 5.0
  smoother:
    enabled: true

evaluate:
  threshold_mm: 10.0
