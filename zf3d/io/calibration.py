"""``calibration.yaml``: the project's calibration file (versioned).

Layout (version 1)::

    version: 1
    world: camera:top        # or "tank" when experiment.yaml defines a world reference
    units: {length: mm, pixels: px}
    cameras:
      top:   {image_size: [w, h], K: 3x3, dist: [k1, k2, p1, p2, k3, ...], R: 3x3, t: [3],
              rms_px: 0.21, n_images: 18}
      front: {...,             # optional flat refracting interface (world frame, mm):
              interface: {point: [0, 290, 0], normal: [0, 1, 0], n_outer: 1.0, n_inner: 1.333,
                          glass_mm: 0, n_glass: 1.49}}   # glass_mm, n_glass only when > 0
    stereo: {rms_px: 0.3, pairs: {...}}
    metadata: {...}

``R`` and ``t`` map world points (mm) into the camera frame: ``x_cam = R @ X + t``.
A camera with an ``interface`` projects and back-projects through it
(:mod:`zf3d.refraction`); files without one read as before (still version 1).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from zf3d.camera import CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.experiment import load_yaml
from zf3d.io.tables import atomic_path

VERSION = 1


def write_calibration(group: CameraGroup, path: str | Path, extra: dict | None = None) -> None:
    """Write ``group`` (plus per-camera and global ``extra`` fields) atomically.

    ``extra`` may hold ``cameras: {name: {...}}`` merged into each camera, and any
    other top-level keys (``stereo``, ``metadata``).
    """
    extra = dict(extra or {})
    d = {"version": VERSION, "units": {"length": "mm", "pixels": "px"}, **group.to_dict()}
    for name, fields in (extra.pop("cameras", None) or {}).items():
        d["cameras"][name].update(fields)
    d.update(extra)
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=120))


def read_calibration(path: str | Path) -> CameraGroup:
    """Read ``calibration.yaml`` into a :class:`~zf3d.camera.CameraGroup`."""
    d = load_yaml(Path(path))
    version = d.get("version")
    if version != VERSION:
        raise Zf3dError(
            f"{path}: calibration version {version!r} is not supported (expected {VERSION}); "
            "re-run zf3d calibrate"
        )
    try:
        return CameraGroup.from_dict(d)
    except Zf3dError as exc:
        raise Zf3dError(f"{path}: {exc}") from exc
