"""zf3d: multi-zebrafish tracking in 2D and 3D.

Pipeline stages, one module each: :mod:`zf3d.calibrate`, :mod:`zf3d.detect`,
:mod:`zf3d.track2d`, :mod:`zf3d.fuse3d`, :mod:`zf3d.smooth` (the only module that
imports gtsam), :mod:`zf3d.evaluate`, :mod:`zf3d.export`. :mod:`zf3d.synth` makes
synthetic experiments. I/O lives in :mod:`zf3d.io` and the CLI in :mod:`zf3d.cli`.
"""

__version__ = "0.1.0"
