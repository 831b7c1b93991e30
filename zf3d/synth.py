"""Synthetic experiments: swimming zebrafish seen by one or two calibrated cameras.

:func:`make_experiment` writes a complete experiment directory (the input contract of
zf3d, see :mod:`zf3d.io.experiment`) plus its ground truth::

    OUT/
      experiment.yaml
      videos/top.mp4, videos/front.mp4          (mono: top only)
      calib/top/board_00.png ..., calib/front/board_00.png ...
      gt/tracks3d.csv                           frame,id,x,y,z (mm, top-camera frame)
      gt/tracks2d/<view>.csv                    frame,id,x,y,angle (px, deg)
      gt/cameras.yaml                           the true cameras (+ ``tank`` pose)

Scene
-----
Fish swim in a 290 x 290 x 150 mm tank. Tank coordinates (mm) have their origin at a
tank corner at the water surface, x and y along the walls (0..290) and z the depth
(0..150, pointing down). The world frame of every output is the frame of the top
camera (origin at its optical centre, OpenCV axes), like zf3d's results by default;
``gt/cameras.yaml`` holds ``tank: {R, t}`` with ``X_world = R @ X_tank + t``.

The top camera hangs 580 mm above the water surface over the tank centre looking
straight down (tilted by a fixed 1.0 deg / 0.7 deg); the front camera sits 470 mm in
front of the front wall (y = 290), at mid-depth, looking horizontally towards -y.

**No refraction**: fish and boards are rendered as if the tank were filled with air,
so plain pinhole cameras with lens distortion describe the images exactly.

Everything random is drawn from one ``numpy.random.default_rng(seed)``, passed down
explicitly, so an experiment is reproducible from its seed.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml
from tqdm import tqdm

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.calibration import read_calibration, write_calibration
from zf3d.io.experiment import load_yaml
from zf3d.io.tables import TRACKS3D_COLUMNS, read_table, write_table

log = logging.getLogger(__name__)

TANK_MM = (290.0, 290.0, 150.0)
"""Tank size (x, y, depth), mm."""

BOARD = {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20}
"""Calibration board: 9 x 6 inner corners (10 x 7 squares) of 20 mm."""
BOARD_SUPERSAMPLING = 4  # samples per pixel and axis of the rendered board images

N_SPINE = 20
"""Spine points per fish."""

_BOARD_MARGIN_MM = 20.0  # white border around the 10 x 7 squares
_FISH_GREY = 60.0
_OUTPUT_ENTRIES = ("experiment.yaml", "videos", "calib", "gt")


# -- cameras --------------------------------------------------------------------------------
def _rot(axis: str, deg: float) -> np.ndarray:
    """Rotation matrix (3, 3) about a coordinate axis by ``deg`` degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def scene_cameras(
    image_size: tuple[int, int] = (640, 512), mono: bool = False
) -> tuple[CameraGroup, np.ndarray, np.ndarray]:
    """The true cameras of a synthetic experiment (fixed, not random).

    Parameters
    ----------
    image_size : tuple of int
        ``(width, height)``, px. Focal lengths scale with the width (900 px at 640).
    mono : bool
        Only the top camera.

    Returns
    -------
    group : CameraGroup
        ``top`` (and ``front``) in the world frame of the top camera.
    R_tank : ndarray, shape (3, 3)
    t_tank : ndarray, shape (3,)
        Tank-to-world transform, ``X_world = R_tank @ X_tank + t_tank`` (mm).
    """
    w, h = int(image_size[0]), int(image_size[1])
    s = w / 640.0
    tx, ty, tz = TANK_MM
    # Top camera: tank -> camera axes are the identity (x right, y down the image, z down).
    R_top = _rot("x", 1.0) @ _rot("y", -0.7)
    c_top = np.array([tx / 2, ty / 2, -580.0])
    t_top = -R_top @ c_top
    K_top = np.array([[900 * s, 0, (w - 1) / 2 + 3.2 * s], [0, 900 * s, (h - 1) / 2 - 2.1 * s]])
    top = Camera(
        "top",
        np.vstack([K_top, [0, 0, 1]]),
        [-0.12, 0.05, 4e-4, -3e-4, 0.0],
        np.eye(3),
        np.zeros(3),
        (w, h),
    )
    cams = [top]
    if not mono:
        # Front camera: camera x = tank x, camera y = depth (down), camera z = -y (towards
        # the back wall).
        base = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
        R_f = _rot("x", -0.8) @ _rot("y", 0.5) @ base  # tank -> front camera
        c_f = np.array([tx / 2, ty + 470.0, tz / 2])
        t_f = -R_f @ c_f
        R_fw = R_f @ R_top.T  # world -> front camera
        t_fw = t_f - R_fw @ t_top
        K_f = np.array(
            [[915 * s, 0, (w - 1) / 2 - 2.6 * s], [0, 915 * s, (h - 1) / 2 + 1.8 * s], [0, 0, 1]]
        )
        cams.append(Camera("front", K_f, [-0.11, 0.045, -3e-4, 5e-4, 0.0], R_fw, t_fw, (w, h)))
    return CameraGroup(cams, world="camera:top"), R_top, t_top


def _normalised_grid(cam: Camera, factor: int) -> np.ndarray:
    """Normalised ray coordinates of a ``factor``-times supersampled pixel grid.

    Returns an array (h * factor, w * factor, 2); sample ``(i, j)`` sits at pixel
    ``((j + 0.5) / factor - 0.5, (i + 0.5) / factor - 0.5)``.
    """
    w, h = cam.image_size
    xs = (np.arange(w * factor) + 0.5) / factor - 0.5
    ys = (np.arange(h * factor) + 0.5) / factor - 0.5
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPoints(grid, cam.K, cam.dist, None, None, None, crit)
    return und.reshape(h * factor, w * factor, 2)


# -- fish -----------------------------------------------------------------------------------
@dataclass
class FishBodies:
    """Simulated fish in tank coordinates.

    Attributes
    ----------
    spine : ndarray, shape (frames, fish, N_SPINE, 3)
        Spine points from head (index 0) to tail, mm.
    radius : ndarray, shape (fish, N_SPINE)
        Half-width of the body at each spine point, mm.
    length : ndarray, shape (fish,)
        Body length, mm.
    """

    spine: np.ndarray
    radius: np.ndarray
    length: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """Radius-weighted spine mean (the silhouette centroid), shape (frames, fish, 3), mm."""
        w = self.radius / self.radius.sum(axis=1, keepdims=True)
        return np.einsum("fnk,fnki->fni", np.broadcast_to(w, self.spine.shape[:3]), self.spine)


def width_profile(u: np.ndarray) -> np.ndarray:
    """Relative half-width along the body, ``u`` = 0 (head) .. 1 (tail); 1 at u = 1/3."""
    u = np.asarray(u, dtype=np.float64)
    head = 0.5 + 0.5 * np.sin(0.5 * np.pi * np.clip(u / (1 / 3), 0, 1))
    tail = 1.0 - 0.85 * np.clip((u - 1 / 3) / (2 / 3), 0, 1) ** 1.2
    return np.where(u < 1 / 3, head, tail)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def simulate_fish(
    rng: np.random.Generator, fish: int, frames: int, fps: float, warmup_s: float = 2.0
) -> FishBodies:
    """Simulate a shoal in tank coordinates (burst-and-coast swimming, shoaling, walls).

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    fish, frames : int
        Number of fish and of recorded frames.
    fps : float
        Frame rate, 1/s (one simulation step per frame).
    warmup_s : float
        Simulated seconds before frame 0 (lets the shoal settle), s.

    Returns
    -------
    FishBodies
    """
    n = fish
    dt = 1.0 / fps
    T = np.array(TANK_MM)
    length = 33.0 * rng.uniform(0.9, 1.1, n)
    half_w = 0.5 * rng.uniform(4.5, 5.5, n)
    u = np.linspace(0.0, 1.0, N_SPINE)
    radius = half_w[:, None] * width_profile(u)[None, :]

    # Initial state: spread in the tank, at least 20 mm apart.
    p = np.zeros((n, 3))
    for i in range(n):
        for _ in range(1000):
            cand = rng.uniform([50, 50, 35], [T[0] - 50, T[1] - 50, T[2] - 35])
            if i == 0 or np.min(np.linalg.norm(p[:i] - cand, axis=1)) > 20:
                break
        p[i] = cand
    yaw = rng.uniform(-np.pi, np.pi, n)
    pitch = np.zeros(n)
    v = rng.uniform(15, 40, n)
    v_coast = rng.uniform(10, 20, n)
    t_burst = rng.uniform(0, 0.8, n)
    boost = np.zeros(n)  # speed added per frame while a burst ramps up
    boost_left = np.zeros(n, dtype=int)
    turn = np.zeros(n)  # yaw added per frame during a burst turn
    turn_left = np.zeros(n, dtype=int)
    pitch_wander = np.zeros(n)
    omega_noise = np.zeros(n)
    omega_s = np.zeros(n)
    phase = rng.uniform(0, 2 * np.pi, n)
    ds = length / (N_SPINE - 1)

    n_warm = int(round(warmup_s * fps))
    spine_out = np.empty((frames, n, N_SPINE, 3))
    t = 0.0
    for step in range(n_warm + frames):
        h = np.column_stack(
            [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)]
        )
        # Steering forces: walls (look-ahead point), shoaling.
        force = np.zeros((n, 3))
        q = p + h * (0.5 * length + 8.0)[:, None]
        for a in range(3):
            near = np.clip(1.0 - q[:, a] / 25.0, 0, 2)
            far = np.clip(1.0 - (T[a] - q[:, a]) / 25.0, 0, 2)
            force[:, a] += 3.0 * (near**2 - far**2)
        if n > 1:
            diff = p[None, :, :] - p[:, None, :]  # (i, j): j - i
            dist = np.linalg.norm(diff, axis=-1)
            np.fill_diagonal(dist, np.inf)
            others = (p.sum(axis=0)[None] - p) / (n - 1)
            to_c = others - p
            dc = np.linalg.norm(to_c, axis=1)
            att = np.clip((dc - 60.0) / 60.0, 0, 1) / np.maximum(dc, 1e-9)
            force += 0.6 * att[:, None] * to_c
            nb = dist < 80.0
            align = (nb[:, :, None] * h[None, :, :]).sum(axis=1)
            force += 0.3 * align / np.maximum(nb.sum(axis=1), 1)[:, None]
            rep = np.clip(1.0 - dist / 8.0, 0, 1) / np.maximum(dist, 1e-9)
            force -= 2.0 * (rep[:, :, None] * diff).sum(axis=1)
        D = h + force
        yaw_d = np.arctan2(D[:, 1], D[:, 0])
        pitch_d = np.arctan2(D[:, 2], np.hypot(D[:, 0], D[:, 1]))

        # Bursts: speed boost ramped over 3 frames, a turn spread over 3-6 frames.
        go = t >= t_burst
        k = int(go.sum())
        if k:
            peak = rng.uniform(80, 150, k)
            boost[go] = (peak - v[go]) / 3.0
            boost_left[go] = 3
            ang = np.clip(
                0.6 * _wrap(yaw_d[go] - yaw[go]) + rng.normal(0, np.radians(28), k),
                -np.radians(60),
                np.radians(60),
            )
            nf = rng.integers(3, 7, k)
            turn[go] = ang / nf
            turn_left[go] = nf
            pitch_wander[go] = np.clip(rng.normal(0, np.radians(20), k), -0.5, 0.5)
            v_coast[go] = rng.uniform(10, 20, k)
            t_burst[go] = t + rng.uniform(0.3, 1.2, k)

        # Speed: ramp during a burst, exponential decay to the coasting speed otherwise.
        ramp = boost_left > 0
        v = np.where(ramp, v + boost, v_coast + (v - v_coast) * np.exp(-dt / 0.3))
        boost_left = np.maximum(boost_left - 1, 0)

        # Heading: smooth steering + burst turn + small correlated noise.
        omega_noise = 0.8 * omega_noise + rng.normal(0, 0.25, n)
        omega = 2.5 * _wrap(yaw_d - yaw) + omega_noise
        turning = turn_left > 0
        omega = omega + np.where(turning, turn / dt, 0.0)
        turn_left = np.maximum(turn_left - 1, 0)
        omega = np.clip(omega, -15.0, 15.0)
        yaw = _wrap(yaw + omega * dt)
        pitch_wander *= np.exp(-dt / 2.0)
        goal = np.clip(pitch_wander + 2.0 * (pitch_d - pitch), -np.radians(30), np.radians(30))
        pitch = np.clip(pitch + dt * 3.0 * (goal - pitch), -np.radians(30), np.radians(30))

        h = np.column_stack(
            [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)]
        )
        p = p + (v * dt)[:, None] * h

        # Body: bend with the turning rate plus a travelling tail beat growing with speed.
        omega_s = 0.6 * omega_s + 0.4 * omega
        bend = np.clip(0.18 * omega_s, -1.6, 1.6)
        freq = np.minimum(3.0 + 0.07 * v, 0.3 * fps)
        phase = (phase + 2 * np.pi * freq * dt) % (2 * np.pi)
        amp = np.minimum(0.08 + 0.0035 * v, 0.6)
        um = 0.5 * (u[1:] + u[:-1])  # segment midpoints
        phi = -bend[:, None] * um[None] + amp[:, None] * um[None] ** 1.5 * np.sin(
            phase[:, None] - 2 * np.pi * um[None] / 0.9
        )
        xl = np.concatenate([np.zeros((n, 1)), -np.cumsum(np.cos(phi), axis=1)], axis=1)
        yl = np.concatenate([np.zeros((n, 1)), -np.cumsum(np.sin(phi), axis=1)], axis=1)
        xl *= ds[:, None]
        yl *= ds[:, None]
        e2 = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros(n)])
        off = xl[..., None] * h[:, None, :] + yl[..., None] * e2[:, None, :]
        wgt = radius / radius.sum(axis=1, keepdims=True)
        off -= np.einsum("nk,nki->ni", wgt, off)[:, None, :]
        spine = p[:, None, :] + off

        # Hard containment: every body point stays its half-width inside the tank.
        lo = (radius[..., None] + 0.5) - spine
        hi = spine + radius[..., None] + 0.5 - T
        shift = np.maximum(lo.max(axis=1), 0) - np.maximum(hi.max(axis=1), 0)
        p = p + shift
        spine = spine + shift[:, None, :]

        t += dt
        if step >= n_warm:
            spine_out[step - n_warm] = spine
    return FishBodies(spine=spine_out, radius=radius, length=length)


# -- rendering ------------------------------------------------------------------------------
def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Bright background (h, w) float32 with a gradient, a vignette and fixed pattern noise."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xn, yn = (xs - w / 2) / (w / 2), (ys - h / 2) / (h / 2)
    g = rng.uniform(-1, 1, 2).astype(np.float32)
    bg = 204.0 * (1.0 - 0.06 * (xn**2 + yn**2)) + 5.0 * (g[0] * xn + g[1] * yn)
    bg += rng.normal(0, 1.5, (h, w)).astype(np.float32)
    return bg.astype(np.float32)


def _draw_body(mask: np.ndarray, pts: np.ndarray, rad: np.ndarray) -> None:
    """Add one body (a tube of tapered capsules) to a coverage ``mask`` (h, w) in place.

    Parameters
    ----------
    pts : ndarray, shape (k, 2)
        Spine points in pixels, px.
    rad : ndarray, shape (k,)
        Half-widths, px. Coverage is anti-aliased with a 1 px linear edge ramp.
    """
    h, w = mask.shape
    if not np.isfinite(pts).all():
        return
    x0 = max(int(np.floor((pts[:, 0] - rad).min())) - 2, 0)
    x1 = min(int(np.ceil((pts[:, 0] + rad).max())) + 3, w)
    y0 = max(int(np.floor((pts[:, 1] - rad).min())) - 2, 0)
    y1 = min(int(np.ceil((pts[:, 1] + rad).max())) + 3, h)
    if x1 <= x0 or y1 <= y0:
        return
    gx = np.arange(x0, x1, dtype=np.float64)[None, None, :]
    gy = np.arange(y0, y1, dtype=np.float64)[None, :, None]
    a, b = pts[:-1], pts[1:]
    ab = b - a
    ll = np.maximum((ab**2).sum(axis=1), 1e-12)
    ax, ay = a[:, 0, None, None], a[:, 1, None, None]
    bx, by = ab[:, 0, None, None], ab[:, 1, None, None]
    s = np.clip(((gx - ax) * bx + (gy - ay) * by) / ll[:, None, None], 0.0, 1.0)
    dx = gx - ax - s * bx
    dy = gy - ay - s * by
    r = rad[:-1, None, None] + s * (rad[1:] - rad[:-1])[:, None, None]
    d = np.sqrt(dx * dx + dy * dy) - r
    cov = np.clip(0.5 - d, 0.0, 1.0).max(axis=0).astype(np.float32)
    sub = mask[y0:y1, x0:x1]
    np.maximum(sub, cov, out=sub)


def render_fish_frame(
    cam: Camera,
    spine_w: np.ndarray,
    radius: np.ndarray,
    background: np.ndarray,
    rng: np.random.Generator | None,
    noise_sigma: float = 3.0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Render one grayscale frame of fish seen by ``cam``.

    Parameters
    ----------
    cam : Camera
    spine_w : ndarray, shape (fish, N_SPINE, 3)
        Spine points in the world frame, mm.
    radius : ndarray, shape (fish, N_SPINE)
        Body half-widths, mm.
    background : ndarray, shape (h, w), float32
        Background image (grey levels).
    rng : numpy.random.Generator or None
        Source of the pixel noise (None: no noise).
    noise_sigma : float
        Gaussian pixel noise, grey levels.
    mask : ndarray, shape (h, w), float32, optional
        Work buffer (reused between calls).

    Returns
    -------
    ndarray, shape (h, w), uint8
    """
    nf, k, _ = spine_w.shape
    if mask is None:
        mask = np.zeros(background.shape, np.float32)
    else:
        mask.fill(0.0)
    flat = spine_w.reshape(-1, 3)
    px = cam.project(flat).reshape(nf, k, 2)
    depth = cam.to_camera(flat)[:, 2].reshape(nf, k)
    rad_px = radius * cam.K[0, 0] / np.maximum(depth, 1e-9)
    # Far fish first so nearer ones end on top (same grey, so this barely matters).
    for i in np.argsort(-depth.mean(axis=1)):
        _draw_body(mask, px[i], rad_px[i])
    cv2.GaussianBlur(mask, (0, 0), 0.7, dst=mask)
    img = background - (background - _FISH_GREY) * mask
    if rng is not None and noise_sigma > 0:
        img += noise_sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def board_object_points() -> np.ndarray:
    """Inner corners of the board in board coordinates, shape (54, 3), mm.

    Corner ``j * cols + i`` is at ``(i * square, j * square, 0)``.
    """
    c, r, sq = BOARD["cols"], BOARD["rows"], float(BOARD["square_mm"])
    jj, ii = np.mgrid[0:r, 0:c]
    return np.column_stack([ii.ravel() * sq, jj.ravel() * sq, np.zeros(c * r)])


def _board_outline() -> np.ndarray:
    """Densely sampled outer edge of the board (incl. the white margin), board coords, mm."""
    sq, m = float(BOARD["square_mm"]), _BOARD_MARGIN_MM
    a0, a1 = -sq - m, BOARD["cols"] * sq + m
    b0, b1 = -sq - m, BOARD["rows"] * sq + m
    tt = np.linspace(0, 1, 25)[:, None]
    edges = [
        (1 - tt) * [a0, b0] + tt * [a1, b0],
        (1 - tt) * [a1, b0] + tt * [a1, b1],
        (1 - tt) * [a1, b1] + tt * [a0, b1],
        (1 - tt) * [a0, b1] + tt * [a0, b0],
    ]
    e = np.vstack(edges)
    return np.column_stack([e, np.zeros(len(e))])


def _board_pose(rng: np.random.Generator, stereo: bool) -> tuple[np.ndarray, np.ndarray]:
    """One random board pose in tank coordinates: rotation (3, 3) board->tank, origin (3,)."""
    if stereo:
        n = _rot("x", rng.uniform(-12, 12)) @ np.array([0.0, 1.0, -1.0]) / np.sqrt(2)
        n = _rot("z", rng.uniform(-20, 20)) @ n
        centre = np.array([145.0, 145.0, 75.0]) + rng.uniform([-50, -50, -40], [50, 50, 40])
    else:
        tilt, az = rng.uniform(5, 40), rng.uniform(-180, 180)
        n = _rot("z", az) @ _rot("x", tilt) @ np.array([0.0, 0.0, -1.0])
        centre = (
            np.array([145.0, 145.0, rng.uniform(20, 130)]) + np.r_[rng.uniform(-60, 60, 2), 0.0]
        )
    u0 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    u0 /= np.linalg.norm(u0)
    v0 = np.cross(n, u0)
    roll = np.radians(rng.uniform(-25, 25))
    u = np.cos(roll) * u0 + np.sin(roll) * v0
    v = np.cross(u, n)
    # OpenCV convention: board z = u x v = -n points away from the cameras, so the
    # detected corner order matches board_object_points() in every view.
    R = np.column_stack([u, v, -n])
    sq = float(BOARD["square_mm"])
    mid = np.array([(BOARD["cols"] - 1) * sq / 2, (BOARD["rows"] - 1) * sq / 2])
    origin = centre - mid[0] * u - mid[1] * v
    return R, origin


def _camera_board_pose(rng: np.random.Generator, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """A board pose in front of one camera, in world coordinates (rotation, origin).

    The board centre is 300-600 mm along a random direction of the field of view and its
    normal is tilted 15-45 deg from the viewing direction, about a random axis.
    """
    w, h = cam.image_size
    px = rng.uniform([0.15 * w, 0.15 * h], [0.85 * w, 0.85 * h])
    _, d = cam.rays(px[None])
    centre = cam.center + rng.uniform(300, 600) * d[0]
    n = -d[0]  # towards the camera
    axis = np.cross(n, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.uniform(15, 45))
    # Rodrigues rotation of n about axis by ang.
    n = n * np.cos(ang) + np.cross(axis, n) * np.sin(ang) + axis * (axis @ n) * (1 - np.cos(ang))
    u0 = cam.R[0] - (cam.R[0] @ n) * n  # board x roughly along the image x axis
    u0 /= np.linalg.norm(u0)
    roll = np.radians(rng.uniform(-30, 30))
    v0 = np.cross(n, u0)
    u = np.cos(roll) * u0 + np.sin(roll) * v0
    v = np.cross(u, n)
    R = np.column_stack([u, v, -n])
    sq = float(BOARD["square_mm"])
    mid = np.array([(BOARD["cols"] - 1) * sq / 2, (BOARD["rows"] - 1) * sq / 2])
    return R, centre - mid[0] * u - mid[1] * v


def _pose_ok(cams: list[Camera], R_w: np.ndarray, o_w: np.ndarray, max_oblique: float) -> bool:
    outline = _board_outline() @ R_w.T + o_w
    centre = (board_object_points() @ R_w.T + o_w).mean(axis=0)
    for cam in cams:
        w, h = cam.image_size
        m = max(6.0, 10.0 * w / 640)
        px = cam.project(outline)
        if not np.isfinite(px).all():
            return False
        if (px[:, 0] < m).any() or (px[:, 0] > w - 1 - m).any():
            return False
        if (px[:, 1] < m).any() or (px[:, 1] > h - 1 - m).any():
            return False
        to_cam = cam.center - centre
        cosang = -R_w[:, 2] @ to_cam / np.linalg.norm(to_cam)
        if cosang < np.cos(np.radians(max_oblique)):
            return False
    return True


def render_board(
    cam: Camera,
    R_w: np.ndarray,
    o_w: np.ndarray,
    grid: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Render a checkerboard exactly (ray casting through the lens model, supersampled).

    Each pixel is the mean of ``BOARD_SUPERSAMPLING**2`` samples: with 2 x 2 the aliased
    edges shifted the detected corners enough to cost the synthetic calibration about
    1 mm of camera position.

    Parameters
    ----------
    cam : Camera
    R_w : ndarray, shape (3, 3)
        Board-to-world rotation.
    o_w : ndarray, shape (3,)
        World position of the first inner corner, mm.
    grid : ndarray, shape (s * h, s * w, 2)
        Normalised coordinates of the ``s``-times supersampled pixel grid
        (:func:`_normalised_grid`).
    rng : numpy.random.Generator
        Pixel noise.

    Returns
    -------
    ndarray, shape (h, w), uint8
    """
    w, h = cam.image_size
    ss = grid.shape[0] // h
    full = np.full((h, w), 120.0, np.float32)
    # Ray-cast only the board's bounding box in the image; the rest is background.
    edge = cam.project(_board_outline() @ R_w.T + o_w)
    if np.isfinite(edge).all():
        x0, y0 = np.clip(np.floor(edge.min(axis=0)).astype(int) - 2, 0, None)
        x1, y1 = np.minimum(np.ceil(edge.max(axis=0)).astype(int) + 3, [w, h])
    else:
        x0, y0, x1, y1 = 0, 0, w, h
    grid = grid[y0 * ss : y1 * ss, x0 * ss : x1 * ss]
    Rb = cam.R @ R_w  # board -> camera
    tb = cam.R @ o_w + cam.t
    nrm = Rb[:, 2]
    denom = grid[..., 0] * nrm[0] + grid[..., 1] * nrm[1] + nrm[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (nrm @ tb) / denom
    px_, py_, pz_ = s * grid[..., 0] - tb[0], s * grid[..., 1] - tb[1], s - tb[2]
    a = Rb[0, 0] * px_ + Rb[1, 0] * py_ + Rb[2, 0] * pz_
    b = Rb[0, 1] * px_ + Rb[1, 1] * py_ + Rb[2, 1] * pz_
    sq, mg = float(BOARD["square_mm"]), _BOARD_MARGIN_MM
    cols, rows = BOARD["cols"], BOARD["rows"]
    ok = np.isfinite(s) & (s > 0)
    on_board = ok & (a > -sq - mg) & (a < cols * sq + mg) & (b > -sq - mg) & (b < rows * sq + mg)
    on_pattern = ok & (a > -sq) & (a < cols * sq) & (b > -sq) & (b < rows * sq)
    with np.errstate(invalid="ignore"):
        ia = np.floor(np.nan_to_num(a) / sq).astype(np.int64)
        ib = np.floor(np.nan_to_num(b) / sq).astype(np.int64)
    black = on_pattern & ((ia + ib) % 2 == 1)
    img = np.full(s.shape, 120.0, np.float32)
    img[on_board] = 215.0
    img[black] = 35.0
    full[y0:y1, x0:x1] = img.reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3))
    img = cv2.GaussianBlur(full, (0, 0), 0.5)
    img += 2.0 * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


# -- experiment -----------------------------------------------------------------------------
def _check_args(out: Path, fish, frames, image_size, fps, n_boards) -> tuple[int, int]:
    if int(fish) != fish or fish < 1:
        raise Zf3dError(f"synth: fish must be an integer >= 1, got {fish!r}")
    if int(frames) != frames or frames < 1:
        raise Zf3dError(f"synth: frames must be an integer >= 1, got {frames!r}")
    if int(n_boards) != n_boards or n_boards < 0:
        raise Zf3dError(f"synth: n_boards must be an integer >= 0, got {n_boards!r}")
    if not fps > 0:
        raise Zf3dError(f"synth: fps must be > 0, got {fps!r}")
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError) as exc:
        raise Zf3dError(f"synth: image_size must be (width, height), got {image_size!r}") from exc
    if w < 160 or h < 128:
        raise Zf3dError(f"synth: image_size {w}x{h} is too small; use at least 160x128 px")
    if not 1.0 <= w / h <= 1.6:
        raise Zf3dError(
            f"synth: image_size {w}x{h} has an aspect ratio the scene does not fit; "
            "use width/height between 1.0 and 1.6 (e.g. 640x512)"
        )
    if out.exists() and not out.is_dir():
        raise Zf3dError(f"{out}: exists and is not a folder; delete it or pick another folder")
    if (out / "experiment.yaml").exists():
        raise Zf3dError(
            f"{out}: already holds an experiment (experiment.yaml); delete it or pick another "
            "folder"
        )
    if out.is_dir():
        clash = [e for e in _OUTPUT_ENTRIES if (out / e).exists()]
        if clash:
            raise Zf3dError(
                f"{out}: already has {', '.join(clash)}; delete it or pick another folder"
            )
    return w, h


def make_experiment(
    out: str | Path,
    fish: int,
    frames: int,
    mono: bool = False,
    seed: int = 0,
    image_size: tuple[int, int] = (640, 512),
    fps: float = 30.0,
    n_boards: int = 16,
) -> Path:
    """Write a synthetic experiment directory with ground truth.

    Parameters
    ----------
    out : str or Path
        Experiment folder to create (absent or empty). Everything is written to a
        temporary sibling folder first and moved into place at the end, so a failure
        leaves nothing half-written.
    fish : int
        Number of fish, >= 1.
    frames : int
        Number of video frames, >= 1.
    mono : bool
        Only the top view (else ``top`` and ``front``).
    seed : int
        Seed of the single random generator: same seed, same files.
    image_size : tuple of int
        ``(width, height)`` of every image, px.
    fps : float
        Frame rate, 1/s.
    n_boards : int
        Checkerboard images per view in ``calib/`` (0: none). In stereo each board
        pose is fully visible in both views (same file stem = same pose).

    Returns
    -------
    Path
        The experiment folder.

    Raises
    ------
    Zf3dError
        Bad arguments, or ``out`` already holds an experiment.

    Notes
    -----
    Pixel scale (640 px wide): top view 0.64 mm/px at the surface, 0.81 mm/px at the
    floor; front view 0.51 mm/px at the front wall, 0.83 mm/px at the back wall.
    No refraction is simulated.
    """
    out = Path(out)
    w, h = _check_args(out, fish, frames, image_size, fps, n_boards)
    fish, frames, n_boards, fps = int(fish), int(frames), int(n_boards), float(fps)
    rng = np.random.default_rng(seed)
    group, R_tank, t_tank = scene_cameras((w, h), mono)
    views = group.names

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _write_all(tmp, rng, group, R_tank, t_tank, fish, frames, fps, n_boards, seed)
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if not out.exists():
            os.replace(tmp, out)
        else:  # an existing folder without any of our entries: move them in
            for entry in _OUTPUT_ENTRIES:
                os.replace(tmp / entry, out / entry)
            tmp.rmdir()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "wrote synthetic experiment %s (%d fish, %d frames, views %s)", out, fish, frames, views
    )
    return out


def _write_all(
    root: Path,
    rng: np.random.Generator,
    group: CameraGroup,
    R_tank: np.ndarray,
    t_tank: np.ndarray,
    fish: int,
    frames: int,
    fps: float,
    n_boards: int,
    seed: int,
) -> None:
    views = group.names
    cfg = {
        "fish": fish,
        "fps": fps,
        "views": views,
        "board": dict(BOARD),
        "tank_mm": [float(v) for v in TANK_MM],
        "notes": f"zf3d synth seed={seed}",
    }
    (root / "experiment.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))

    # Ground truth.
    log.info("simulating %d fish for %d frames", fish, frames)
    bodies = simulate_fish(rng, fish, frames, fps)
    spine_w = bodies.spine @ R_tank.T + t_tank  # (frames, fish, k, 3)
    centre_w = bodies.centre @ R_tank.T + t_tank
    fr = np.repeat(np.arange(frames), fish)
    ids = np.tile(np.arange(fish), frames)
    c_flat = centre_w.reshape(-1, 3)
    gt = root / "gt"
    write_table(
        pd.DataFrame(
            {"frame": fr, "id": ids, "x": c_flat[:, 0], "y": c_flat[:, 1], "z": c_flat[:, 2]}
        ),
        gt / "tracks3d.csv",
    )
    head_flat = spine_w[:, :, 0, :].reshape(-1, 3)
    for cam in group.cameras:
        pc = cam.project(c_flat)
        ph = cam.project(head_flat)
        ang = np.degrees(np.arctan2(ph[:, 1] - pc[:, 1], ph[:, 0] - pc[:, 0]))
        ang = np.where(ang <= -180.0, ang + 360.0, ang)
        write_table(
            pd.DataFrame({"frame": fr, "id": ids, "x": pc[:, 0], "y": pc[:, 1], "angle": ang}),
            gt / "tracks2d" / f"{cam.name}.csv",
        )
    write_calibration(
        group,
        gt / "cameras.yaml",
        extra={
            "tank": {"R": np.round(R_tank, 12).tolist(), "t": np.round(t_tank, 9).tolist()},
            "metadata": {"source": f"zf3d synth seed={seed}", "refraction": False},
        },
    )

    # Calibration boards.
    if n_boards:
        log.info("rendering %d calibration boards per view", n_boards)
        grids = {cam.name: _normalised_grid(cam, BOARD_SUPERSAMPLING) for cam in group.cameras}
        for v in views:
            (root / "calib" / v).mkdir(parents=True)
        stereo = len(views) > 1
        for b in range(n_boards):
            for _ in range(20000):
                R_t, o_t = _board_pose(rng, stereo)
                R_w, o_w = R_tank @ R_t, R_tank @ o_t + t_tank
                if _pose_ok(group.cameras, R_w, o_w, 60.0 if stereo else 55.0):
                    break
            else:
                raise Zf3dError(
                    "synth: could not place a calibration board visible in every view; "
                    "use a larger image_size"
                )
            for cam in group.cameras:
                img = render_board(cam, R_w, o_w, grids[cam.name], rng)
                path = root / "calib" / cam.name / f"board_{b:02d}.png"
                if not cv2.imwrite(str(path), img):
                    raise Zf3dError(f"{path}: could not write the image")
        # Per-camera boards, as a user waves the board in front of each camera: strong
        # tilts about both axes and the image corners covered, which the shared poses
        # (seen by both cameras, so all tilted the same way) cannot give the intrinsics.
        for ci, cam in enumerate(group.cameras):
            for b in range(n_boards if stereo else 0):
                for _ in range(20000):
                    R_w, o_w = _camera_board_pose(rng, cam)
                    if _pose_ok([cam], R_w, o_w, 60.0):
                        break
                else:
                    raise Zf3dError(
                        "synth: could not place a single-view board; use a larger image"
                    )
                img = render_board(cam, R_w, o_w, grids[cam.name], rng)
                # Stems unique to the camera, so no other view pairs with them.
                path = root / "calib" / cam.name / f"solo_{100 * (ci + 1) + b:03d}.png"
                if not cv2.imwrite(str(path), img):
                    raise Zf3dError(f"{path}: could not write the image")

    # Videos.
    (root / "videos").mkdir()
    writers, backgrounds, masks = {}, {}, {}
    try:
        for cam in group.cameras:
            path = root / "videos" / f"{cam.name}.mp4"
            vw = cv2.VideoWriter(
                str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, cam.image_size, isColor=False
            )
            if not vw.isOpened():
                raise Zf3dError(
                    f"{path}: OpenCV cannot write mp4v video here (no FFmpeg backend?); "
                    "install opencv-python-headless with video support"
                )
            writers[cam.name] = vw
            backgrounds[cam.name] = _background(rng, *cam.image_size)
            masks[cam.name] = np.zeros(backgrounds[cam.name].shape, np.float32)
        for f in tqdm(
            range(frames), desc="synth frames", file=sys.stderr, disable=None, leave=False
        ):
            for cam in group.cameras:
                img = render_fish_frame(
                    cam,
                    spine_w[f],
                    bodies.radius,
                    backgrounds[cam.name],
                    rng,
                    mask=masks[cam.name],
                )
                writers[cam.name].write(img)
    finally:
        for vw in writers.values():
            vw.release()


def load_truth(exp_dir: str | Path) -> tuple[CameraGroup, pd.DataFrame]:
    """Ground truth of a synthetic experiment.

    Returns
    -------
    cameras : CameraGroup
        The true cameras (``gt/cameras.yaml``), world = top camera.
    tracks3d : pandas.DataFrame
        ``frame, id, x, y, z`` (mm) from ``gt/tracks3d.csv``.
    """
    gt = Path(exp_dir) / "gt"
    return read_calibration(gt / "cameras.yaml"), read_table(gt / "tracks3d.csv", TRACKS3D_COLUMNS)


def load_tank_pose(exp_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Tank-to-world transform ``(R (3, 3), t (3,) mm)`` from ``gt/cameras.yaml``."""
    path = Path(exp_dir) / "gt" / "cameras.yaml"
    d = load_yaml(path)
    try:
        return np.asarray(d["tank"]["R"], float), np.asarray(d["tank"]["t"], float)
    except (KeyError, TypeError) as exc:
        raise Zf3dError(f"{path}: no 'tank: {{R, t}}' entry; not a zf3d synth experiment") from exc
