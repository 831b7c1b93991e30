"""One particle filter per fish in 3D, weighted by every view's foreground at once.

The paper's filter (eq. 8: a particle's weight is the share of its predicted ellipse on
foreground) lifted to 3D: each fish is a set of particles over its 3D position, velocity
and body direction; a particle's body (the fish's length and width along its direction)
is projected into every calibrated view as an ellipse, and its weight is the product over
the views of that share. A fish merged with others in one view is told apart by the
other view, with no 2D tracking and no cross-view pairing step. The linked tracks'
measured positions (the 2D trackers' ellipse centres triangulated) add a second, identity-
free likelihood term (``link_weight``): the position error falls by 0.4 mm, the identities
stay within the runs' spread (docs/benchmarks.md).

Pure numpy core (plus the compiled ellipse kernels of :mod:`zf3d.kernels`): label images
in, a 3D track table out (:func:`track_labels`). :func:`track` is the workflow's
``fuse3d.method: track3d`` stage: it starts the fish from :func:`zf3d.fuse3d.fuse`'s linked
tracks and follows them through the videos (``benchmarks/stereo_sets.py`` measures it
against the ``link`` method).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from zf3d.camera import CameraGroup, closest_point_to_rays
from zf3d.errors import Zf3dError
from zf3d.io.labels import LabelStore
from zf3d.io.tables import COV_COLUMNS, covariance_columns
from zf3d.kernels import ellipse_labels, shared_coverage
from zf3d.progress import progress
from zf3d.reconcile import check_contacts, reconcile
from zf3d.threads import prefetch
from zf3d.track2d import systematic_resample, unit_disc_points

log = logging.getLogger(__name__)

DEFAULTS = {
    "particles": 500,
    "power": 8.0,  # weight = (share on foreground) ** power, per view
    "sigma_a_mm": 0.5,  # white-noise acceleration, mm/frame^2
    "sigma_p_mm": 0.3,  # position noise, mm per frame
    # the body's width / the width of the blobs' PCA ellipses (which edge blur widens)
    "width_scale": 0.8,
    # A particle within link_sigma_mm of a linked 3D point (any fish's) weighs up to
    # 1 + link_weight more, before the power (0: the images alone)
    "link_weight": 0.5,
    "link_sigma_mm": 3.0,
    "burst_share": 0.0,  # share of particles that kick forward along the body each frame ...
    "burst_mm": 1.5,  # ... by |N(0, this)| mm/frame^2
    "sigma_heading_rad": 0.15,  # body direction random walk, rad per frame
    "points": 48,  # sample points per ellipse
    "lost_cover": 0.3,  # a fish covering less than this share in a view is lost ...
    "lost_frames": 3,  # ... after this many frames in a row
    "duplicate_mm": 2.0,  # the lighter of two fish this close is lost
    "gate_mm": 5.0,  # a re-start pairs free foreground across the views within this ray distance
    # a second run backward in time; where the two disagree, body lengths decide
    "backward": True,
    # every contact of two fish: exchanged back where they left it with each other's lengths
    "contact_check": True,
}
_FLOOR = 1e-3  # share added before the power: no particle's weight is exactly 0
COVER_SCALE = (1.2, 2.0)  # re-start: kept fish erase their bodies' ellipses this much larger
FREE_MIN_SHARE = 0.3  # ... and what is left counts from this share of a fish's area
PREFETCH_FRAMES = 8  # label images detected ahead of the filter
MIN_SIGMA_MM = 0.1  # floor of the reported position std, mm
START_MIN_SPEED_MM = 0.3  # a fish slower than this (mm/frame) at the start: direction +x


def body_ellipses(cam, pos: np.ndarray, heading: np.ndarray, length, width):
    """Project fish bodies into one view as ellipses.

    Parameters
    ----------
    cam : zf3d.camera.Camera
    pos, heading : ndarray, shape (n, P, 3)
        Body centres (mm) and unit body directions of ``P`` particles of ``n`` fish.
    length, width : ndarray, shape (n,)
        Body length and width, mm.

    Returns
    -------
    centre : ndarray, shape (n, P, 2)
        px.
    major, minor : ndarray, shape (n,)
        Full axes, px: the projected body's length and width (median over the particles;
        the major never shorter than the minor).
    angle : ndarray, shape (n, P)
        Direction of the major axis, deg.
    """
    n, P, _ = pos.shape
    half = (0.5 * np.asarray(length, float))[:, None, None] * heading
    c = cam.project(pos.reshape(-1, 3)).reshape(n, P, 2)
    h = cam.project((pos + half).reshape(-1, 3)).reshape(n, P, 2)
    t = cam.project((pos - half).reshape(-1, 3)).reshape(n, P, 2)
    d = h - t
    angle = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    depth = np.linalg.norm(pos - cam.center, axis=-1)
    major = np.median(np.linalg.norm(d, axis=-1), axis=1)
    minor = np.median(np.asarray(width, float)[:, None] * cam.K[0, 0] / depth, axis=1)
    return c, np.maximum(major, minor), minor, angle


def coverage(
    labels: np.ndarray,
    centre: np.ndarray,
    major: np.ndarray,
    minor: np.ndarray,
    angle: np.ndarray,
    unit: np.ndarray,
    ellipses: tuple,
    member: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each particle's share of its ellipse on foreground (eq. 8), shared points discounted.

    Parameters
    ----------
    labels : ndarray, shape (h, w), int32
        One view's label image (0 = background).
    centre, major, minor, angle
        As returned by :func:`body_ellipses`.
    unit : ndarray, shape (m, 2)
        Sample points in the unit disc.
    ellipses : tuple of ndarray
        The fish's predicted ellipses ``(centres (J, 2) px, cos (J,), sin (J,),
        half_major (J,), half_minor (J,))``; a foreground point that ``k`` of them
        (other than the fish's own) contain counts ``1 / (1 + k)``.
    member : ndarray, shape (n,), int
        Which of ``ellipses`` is fish ``i``'s own; -1 for none.

    Returns
    -------
    share : ndarray, shape (n, P)
        In [0, 1].
    own : ndarray, shape (n, P)
        The share on foreground that no other fish's ellipse contains.
    """
    lab, pts = ellipse_labels(centre, major, minor, angle, unit, labels, points=True)
    return shared_coverage(lab, pts, member, *ellipses)


class ParticleFilter3D:
    """The filters of ``n`` fish, stepped one frame at a time over every view's labels.

    Parameters
    ----------
    group : CameraGroup
        Calibrated cameras, view order of the label images.
    start : ndarray, shape (n, 3)
        Positions at the first frame, mm; a row of NaN for a fish not yet seen, which
        starts (as a lost fish re-starts) where foreground no other fish covers pairs
        across the views.
    velocity : ndarray, shape (n, 3)
        Velocities there, mm per frame (NaN rows where ``start`` is NaN).
    length, width : ndarray, shape (n,)
        Body sizes, mm (> 0).
    params : dict, optional
        See :data:`DEFAULTS`.
    rng : numpy.random.Generator
    """

    def __init__(self, group: CameraGroup, start, velocity, length, width, params, rng):
        self.p = {**DEFAULTS, **(params or {})}
        start = np.asarray(start, float)
        on = np.isfinite(start).all(axis=1) if start.ndim == 2 else None
        if start.ndim != 2 or start.shape[1] != 3 or not (on | np.isnan(start).all(axis=1)).all():
            raise Zf3dError(
                "track3d: start positions must be finite (or all NaN for a fish not yet "
                f"seen), shape (n_fish, 3); got {start.shape}"
            )
        velocity = np.asarray(velocity, float)
        if velocity.shape != start.shape or not np.isfinite(velocity[on]).all():
            raise Zf3dError(
                f"track3d: start velocities must be finite, shape {start.shape}; "
                f"got {velocity.shape}"
            )
        self.length = np.asarray(length, float)
        self.width = np.asarray(width, float)
        if not (np.isfinite(self.length).all() and (self.length > 0).all()):
            raise Zf3dError(f"track3d: body lengths must be > 0 mm; got {self.length}")
        if not (np.isfinite(self.width).all() and (self.width > 0).all()):
            raise Zf3dError(f"track3d: body widths must be > 0 mm; got {self.width}")
        self.group, self.rng = group, rng
        self.n, P = len(start), int(self.p["particles"])
        # a fish not yet seen waits where every camera looks, lost (out of every count)
        self.on = on
        start = np.where(on[:, None], start, _look_at(group))
        velocity = np.where(on[:, None], velocity, 0.0)
        self.pos = np.repeat(start[:, None], P, axis=1)
        self.vel = np.repeat(velocity[:, None], P, axis=1)
        speed = np.linalg.norm(self.vel[:, 0], axis=1, keepdims=True)
        head = np.where(
            speed > START_MIN_SPEED_MM, self.vel[:, 0] / np.maximum(speed, 1e-12), [1.0, 0.0, 0.0]
        )
        self.head = head  # (n, 3): each fish's body direction
        self.hd = np.repeat(head[:, None], P, axis=1)  # (n, P, 3): each particle's
        self.estimate = start.copy()
        self.cov = np.zeros((self.n, 3, 3))  # the particles' spread, mm^2
        self.n_views = np.zeros(self.n, int)  # views where the fish covers its foreground
        self.unit = unit_disc_points(int(self.p["points"]))
        # frames in a row a fish has been lost
        self.low = np.where(on, 0, int(self.p["lost_frames"]))
        self.restarts = 0
        self.jumped = np.zeros(self.n, bool)  # (re-)started at the last step
        self._first = True

    def _predict(self) -> None:
        p, rng = self.p, self.rng
        acc = rng.normal(0.0, p["sigma_a_mm"], self.vel.shape)
        if p["burst_share"] > 0:
            # burst-and-coast: some particles kick forward along the body this frame
            burst = rng.random(self.vel.shape[:2]) < p["burst_share"]
            fwd = np.where(np.einsum("npk,npk->np", self.vel, self.hd) < 0, -1.0, 1.0)
            kick = np.abs(rng.normal(0.0, p["burst_mm"], self.vel.shape[:2])) * fwd * burst
            acc += kick[..., None] * self.hd
        self.vel = self.vel + acc
        self.pos = self.pos + self.vel + rng.normal(0.0, p["sigma_p_mm"], self.pos.shape)
        self.hd = self.hd + rng.normal(0.0, p["sigma_heading_rad"], self.hd.shape)
        self.hd /= np.linalg.norm(self.hd, axis=-1, keepdims=True)

    def step(self, labels: list[np.ndarray], points: np.ndarray | None = None) -> np.ndarray:
        """Advance one frame.

        Parameters
        ----------
        labels : list of ndarray, each (h, w), int32
            Every view's label image (0 = background, ``k`` = blob k).
        points : ndarray, shape (k, 3), optional
            Measured 3D positions of fish this frame (mm, no identities; :func:`linked_points`):
            a particle at distance ``d`` from the nearest has its eq. (8) product times
            ``1 + link_weight * exp(-d^2 / (2 link_sigma_mm^2))``.

        Returns
        -------
        ndarray, shape (n, 3)
            The estimated positions, mm (NaN for a fish not yet seen). The particles'
            covariance is in ``cov`` (n, 3, 3), mm^2, and the number of views where the
            fish's body is on foreground in ``n_views``.
        """
        p, n = self.p, self.n
        if len(labels) != len(self.group):
            raise Zf3dError(f"track3d: {len(labels)} label images for {len(self.group)} views")
        if not self._first:
            self._predict()
        self._first = False
        lik = np.ones(self.pos.shape[:2])  # eq. (8) over the views, before the power
        shares, owns = [], []
        pred = self.pos.mean(axis=1)
        for cam, lab in zip(self.group.cameras, labels, strict=True):
            c, major, minor, angle = body_ellipses(cam, self.pos, self.hd, self.length, self.width)
            idx = np.flatnonzero(self.on)  # the fish seen cover foreground
            pc, pmaj, pmin, pang = self._fish_ellipses(cam, idx, pred)
            th = np.radians(pang[:, 0])
            ellipses = (pc[:, 0], np.cos(th), np.sin(th), 0.5 * pmaj, 0.5 * pmin)
            member = np.full(n, -1)
            member[idx] = np.arange(idx.size)
            share, own = coverage(
                np.ascontiguousarray(lab, dtype=np.int32),
                c, major, minor, angle, self.unit, ellipses, member,
            )  # fmt: skip
            lik *= share + _FLOOR
            shares.append(share)
            owns.append(own)
        if points is not None and len(points) and p["link_weight"] > 0:
            # measured positions of some fish, whichever: where the particles lag behind
            # a fish, they pull them onto it
            pts = np.asarray(points, float).reshape(-1, 3)
            d2 = ((self.pos[:, :, None] - pts[None, None]) ** 2).sum(-1).min(axis=2)
            lik *= 1.0 + p["link_weight"] * np.exp(-0.5 * d2 / p["link_sigma_mm"] ** 2)
        w = lik ** p["power"]
        w /= w.sum(axis=1, keepdims=True)
        self.estimate = (w[..., None] * self.pos).sum(axis=1)
        # The spread under eq. (8) itself: with the power on the weights a few particles
        # can carry them all, and their spread says nothing of the error.
        wl = lik / lik.sum(axis=1, keepdims=True)
        d = self.pos - (wl[..., None] * self.pos).sum(axis=1)[:, None]
        self.cov = np.einsum("np,npi,npj->nij", wl, d, d) + MIN_SIGMA_MM**2 * np.eye(3)
        # the heavier particles' body axis, its sign aligned with the fish's
        sgn = np.sign(np.einsum("npk,nk->np", self.hd, self.head))
        hm = (w[..., None] * self.hd * np.where(sgn == 0, 1.0, sgn)[..., None]).sum(axis=1)
        self.head = hm / np.maximum(np.linalg.norm(hm, axis=1, keepdims=True), 1e-12)
        self._lost(w, shares, owns, labels)
        idx = systematic_resample(w, self.rng)
        for name in ("pos", "vel", "hd"):
            setattr(self, name, np.take_along_axis(getattr(self, name), idx[..., None], axis=1))
        return np.where(self.on[:, None], self.estimate, np.nan)

    def _lost(self, w, shares, owns, labels) -> None:
        """Count lost frames; re-start the fish lost long enough (:meth:`_free_points`)."""
        p = self.p
        share = np.stack([(w * s).sum(axis=1) for s in shares])  # (views, n)
        own = np.stack([(w * s).sum(axis=1) for s in owns])
        self.n_views = np.where(self.on, (share >= p["lost_cover"]).sum(axis=0), 0)
        # no foreground in a view, or only other fish's in every view (a ghost)
        lost = (share.min(axis=0) < p["lost_cover"]) | (own.max(axis=0) < p["lost_cover"])
        lost |= ~self.on
        d = np.linalg.norm(self.estimate[:, None] - self.estimate[None], axis=-1)
        d[~self.on] = d[:, ~self.on] = np.inf
        np.fill_diagonal(d, np.inf)
        strength = share.min(axis=0)
        for i, j in zip(*np.nonzero(d < p["duplicate_mm"]), strict=True):
            if i < j:
                lost[i if strength[i] < strength[j] else j] = True
        self.low = np.where(lost, self.low + 1, 0)
        self.jumped[:] = False
        out = np.flatnonzero(self.low >= p["lost_frames"])
        if not out.size:
            return
        pts = self._free_points(np.setdiff1d(np.flatnonzero(self.on), out), out, labels)
        if not len(pts):
            return
        cost = np.linalg.norm(self.estimate[out][:, None] - pts[None], axis=-1)
        # fish not yet seen take the points the lost ones leave
        cost[~self.on[out]] = 1e6
        r, c = linear_sum_assignment(cost)
        P = self.pos.shape[1]
        for i, k in zip(out[r], c, strict=True):
            self.pos[i] = pts[k] + self.rng.normal(0.0, 1.0, (P, 3))
            self.vel[i] = self.rng.normal(0.0, p["sigma_a_mm"], (P, 3))
            u = self.rng.normal(0.0, 1.0, (P, 3))
            self.hd[i] = u / np.linalg.norm(u, axis=1, keepdims=True)
            w[i] = 1.0 / P
            self.estimate[i] = pts[k]
            self.cov[i] = np.eye(3)
            self.low[i] = 0
            self.restarts += int(self.on[i])
            self.on[i] = self.jumped[i] = True
            self.n_views[i] = len(self.group)  # free foreground paired in every view
            log.debug("track3d: fish %d re-started at %s", i, np.round(pts[k], 1))

    def _fish_ellipses(self, cam, idx: np.ndarray, at: np.ndarray):
        """:func:`body_ellipses` of fish ``idx`` at positions ``at[idx]`` (n, 3), one each."""
        return body_ellipses(
            cam, at[idx][:, None], self.head[idx][:, None], self.length[idx], self.width[idx]
        )

    def _free_points(self, keep, lost, labels) -> np.ndarray:
        """3D points where foreground that no kept fish covers pairs across the views.

        In every view the kept fish's projected bodies (enlarged by :data:`COVER_SCALE`)
        are erased from the foreground; what is left in pieces of at least
        :data:`FREE_MIN_SHARE` of a lost fish's projected area is paired across the views
        by ray distance (``gate_mm``). A blob that holds a tracked fish and an untracked
        one still offers the untracked one's part.
        """
        from zf3d.fuse3d import associate  # fuse3d imports tqdm and more: only here

        free = []
        for cam, lab in zip(self.group.cameras, labels, strict=True):
            fg = (np.asarray(lab) > 0).astype(np.uint8)
            if keep.size:
                c, major, minor, angle = self._fish_ellipses(cam, keep, self.estimate)
                for k in range(len(keep)):
                    axes = (COVER_SCALE[0] * major[k], COVER_SCALE[1] * minor[k])
                    cv2.ellipse(
                        fg,
                        ((float(c[k, 0, 0]), float(c[k, 0, 1])), axes, float(angle[k, 0])),
                        0,
                        -1,
                    )
            _, lm, mn, _ = self._fish_ellipses(cam, lost, self.estimate)
            min_area = FREE_MIN_SHARE * np.pi / 4 * float(np.median(lm * mn))
            _, _, stats, cent = cv2.connectedComponentsWithStats(fg)
            big = stats[1:, cv2.CC_STAT_AREA] >= min_area
            free.append(cent[1:][big])
        if not all(len(x) for x in free):
            return np.zeros((0, 3))
        pairs = associate(self.group, free, self.p["gate_mm"])
        pairs = pairs[(pairs >= 0).all(axis=1)] if len(pairs) else pairs
        if not len(pairs):
            return np.zeros((0, 3))
        rays = [self.group.cameras[v].rays(free[v][pairs[:, v]]) for v in range(len(free))]
        return closest_point_to_rays(np.stack([r[0] for r in rays]), np.stack([r[1] for r in rays]))


def _look_at(group: CameraGroup) -> np.ndarray:
    """The point nearest to every camera's central ray, mm, shape (3,)."""
    centres = [
        np.array([[(c.image_size[0] - 1) / 2, (c.image_size[1] - 1) / 2]]) for c in group.cameras
    ]
    rays = [c.rays(x) for c, x in zip(group.cameras, centres, strict=True)]
    return closest_point_to_rays(np.stack([r[0] for r in rays]), np.stack([r[1] for r in rays]))[0]


def track_labels(
    group: CameraGroup,
    frames,
    start: np.ndarray,
    velocity: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    params: dict | None,
    rng: np.random.Generator,
    first_frame: int = 0,
    points: dict | None = None,
) -> pd.DataFrame:
    """Track ``n`` fish through a sequence of label images.

    Parameters
    ----------
    group : CameraGroup
    frames : iterable of list
        Per frame, every view's label image (as :meth:`ParticleFilter3D.step` takes them).
    start, velocity, length, width, params, rng
        As :class:`ParticleFilter3D`.
    first_frame : int
        Frame number of the first item.
    points : dict of int to ndarray, optional
        Per frame number, measured 3D fish positions (k, 3), mm (``step``'s ``points``).

    Returns
    -------
    DataFrame
        ``frame, id, x, y, z`` (mm), ``cov_xx ... cov_zz`` (the particles' covariance,
        mm^2), ``n_views`` (views where the body is on foreground), ``restart`` (the fish
        starts here, or re-starts elsewhere: the track jumps); one row per fish and frame
        from the frame it is first seen; ``id`` is the row of ``start``.
    """
    pf = ParticleFilter3D(group, start, velocity, length, width, params, rng)
    frame, ids, pos, cov, views, jumped = [], [], [], [], [], []
    seen_before = np.zeros(len(start), bool)
    for k, labels in enumerate(frames):
        est = pf.step(labels, None if points is None else points.get(first_frame + k))
        seen = np.flatnonzero(np.isfinite(est).all(axis=1))
        frame.append(np.full(seen.size, first_frame + k))
        ids.append(seen)
        pos.append(est[seen])
        cov.append(pf.cov[seen])
        views.append(pf.n_views[seen])
        jumped.append(pf.jumped[seen] | ~seen_before[seen])
        seen_before[seen] = True
    log.info("track3d: %d frames, %d re-starts", len(frame), pf.restarts)
    if not frame:
        return pd.DataFrame(
            columns=["frame", "id", "x", "y", "z", *COV_COLUMNS, "n_views", "restart"]
        )
    pos = np.concatenate(pos)
    return pd.DataFrame(
        {
            "frame": np.concatenate(frame),
            "id": np.concatenate(ids),
            "x": pos[:, 0],
            "y": pos[:, 1],
            "z": pos[:, 2],
            **covariance_columns(np.concatenate(cov)),
            "n_views": np.concatenate(views),
            "restart": np.concatenate(jumped),
        }
    )


def label_stream(sources: list, params2d: dict | None, n_fish: int):
    """Every view's label image per frame, detected as :mod:`zf3d.track2d` detects.

    Parameters
    ----------
    sources : list of zf3d.io.video.FrameSource
        One per view (the camera order), the same frames (``view_sources``).
    params2d : dict
        The ``track2d`` config section (background, polarity, threshold, min area).
    n_fish : int

    Yields
    ------
    list of ndarray, each (h, w), int32
        Frame by frame, one label image per view.
    """
    from zf3d.detect import detect_frame
    from zf3d.track2d import MAX_FOREGROUND, params_with_defaults, sample_model

    p2 = params_with_defaults(params2d)
    models = []
    for src in sources:
        pv, bg, _ = sample_model(src.sample(int(p2["background_frames"])), p2, n_fish)
        models.append((pv, np.clip(np.rint(bg), 0, 255).astype(np.uint8)))
    for frames in zip(*sources, strict=False):
        labels = []
        for frame, (pv, bg) in zip(frames, models, strict=True):
            _, lab, _, _ = detect_frame(
                frame, bg, pv["polarity"], pv["threshold"], pv["min_area_px"], MAX_FOREGROUND
            )
            labels.append(lab)
        yield labels


def start_from(fused: pd.DataFrame, n_fish: int, fps: float, frame: int = 0):
    """The start of :class:`ParticleFilter3D` from 3D tracks at one frame.

    Parameters
    ----------
    fused : DataFrame
        ``frame, id, x, y, z`` (mm), ``vx, vy, vz`` (mm/s), ids ``0 .. n_fish - 1``.
    n_fish : int
    fps : float
        1/s.
    frame : int

    Returns
    -------
    start, velocity : ndarray, shape (n_fish, 3)
        mm and mm per frame; NaN rows for the ids without a row at ``frame``.
    """
    start = np.full((n_fish, 3), np.nan)
    velocity = np.full((n_fish, 3), np.nan)
    at = fused[(fused["frame"] == frame) & fused["id"].between(0, n_fish - 1)]
    ids = at["id"].to_numpy(int)
    start[ids] = at[["x", "y", "z"]].to_numpy(float)
    velocity[ids] = at[["vx", "vy", "vz"]].to_numpy(float) / fps
    return start, velocity


def body_sizes(
    group: CameraGroup, fused: pd.DataFrame, tracks2d: dict, n_fish: int, fps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each fish's body length and width, mm, from the views where it swam alone.

    The length is the median over the fish's rows of :func:`zf3d.fuse3d.body_lengths`
    (the view where lengths are steadiest; where no view is steady enough, e.g. a short
    recording, the ellipses' major axis at the fish's depth); the width is the length
    times the median minor / major ratio of that view's ellipses of fish alone in their
    blobs. A fish with no length takes the median of the others'.

    Parameters
    ----------
    group : CameraGroup
    fused : DataFrame
        3D tracks with ``id_<view>`` (:func:`zf3d.fuse3d.fuse`).
    tracks2d : dict of str to DataFrame
        2D tracks per view, with ``major, minor, n_in_blob``.
    n_fish : int
    fps : float

    Returns
    -------
    length, width : ndarray, shape (n_fish,)
        mm.

    Raises
    ------
    Zf3dError
        No view saw any fish alone in its blob.
    """
    from zf3d.fuse3d import body_lengths

    lengths, view = body_lengths(group, fused, tracks2d, fps)
    if view is None:  # too short or too still a recording: the plain scale at the fish's depth
        lengths, view = _depth_scaled_lengths(group, fused, tracks2d)
        log.warning("track3d: body lengths from view %s's ellipses at the fish's depth", view)
    else:
        log.info("track3d: body lengths from view %s", view)
    per_id = pd.Series(lengths).groupby(fused["id"].to_numpy()).median()
    length = per_id.reindex(range(n_fish)).to_numpy(float)
    length = np.where(np.isfinite(length), length, np.nanmedian(length))
    t = tracks2d[view]
    alone = t[(t["n_in_blob"] == 1) & (t["major"] > 0)]
    ratio = float(np.median(alone["minor"] / alone["major"]))
    return length, length * ratio


def _depth_scaled_lengths(group, fused, tracks2d) -> tuple[np.ndarray, str]:
    """Per 3D row, the 2D ellipse's major axis (px) of a fish alone in its blob times the
    depth over the focal length, in the view with the most such rows (NaN elsewhere)."""
    from zf3d.fuse3d import view_rows

    best = None
    for cam in group.cameras:
        t, col = tracks2d.get(cam.name), f"id_{cam.name}"
        if t is None or col not in fused or not {"major", "n_in_blob"} <= set(t):
            continue
        m = view_rows(fused, t, cam.name, ["major", "n_in_blob"])
        major = np.where(m["n_in_blob"].to_numpy(float) == 1, m["major"].to_numpy(float), np.nan)
        depth = np.linalg.norm(fused[["x", "y", "z"]].to_numpy(float) - cam.center, axis=1)
        lengths = major * depth / cam.K[0, 0]
        n = int(np.isfinite(lengths).sum())
        if n and (best is None or n > best[0]):
            best = (n, lengths, cam.name)
    if best is None:
        raise Zf3dError(
            "track3d: no view saw a fish alone in its blob, so there is no body size to "
            "start from; use fuse3d.method: link for this recording"
        )
    return best[1], best[2]


def linked_points(fused: pd.DataFrame, tracks2d: dict) -> dict[int, np.ndarray]:
    """Per frame, the linked 3D positions that are measurements: seen in two views or more,
    and alone in its blob in at least one.

    In a merge in every view the linked position is the 2D trackers' guess, not a
    measurement (with those positions too: A/B sets IDF1 5 fish 0.902, 10 fish 0.934,
    against 0.924 and 0.951 without; the long recording 0.862 against 0.850).

    Parameters
    ----------
    fused : DataFrame
        :func:`zf3d.fuse3d.fuse`'s ``link`` tracks: ``frame, x, y, z`` (mm), ``n_views``,
        ``id_<view>``.
    tracks2d : dict of str to DataFrame
        ``frame, id, n_in_blob`` per view.

    Returns
    -------
    dict of int to ndarray, shape (k, 3)
        mm, no identities.
    """
    from zf3d.fuse3d import view_rows

    seen = fused[fused["n_views"] >= 2]
    alone = np.zeros(len(seen), bool)
    for v, t in tracks2d.items():
        col = f"id_{v}"
        if col not in seen or "n_in_blob" not in t:
            continue
        alone |= view_rows(seen, t, v, ["n_in_blob"])["n_in_blob"].to_numpy(float) == 1
    seen = seen[alone]
    return {int(f): g[["x", "y", "z"]].to_numpy(float) for f, g in seen.groupby("frame")}


def view_ids(
    group: CameraGroup, tracks3d: pd.DataFrame, tracks2d: dict, gate_px: float
) -> pd.DataFrame:
    """``tracks3d`` with ``id_<view>``: the 2D track each 3D position projects onto.

    Per view and frame, the 3D positions' projections and the 2D rows are matched by
    linear assignment on their distance (px), gated at ``gate_px``; -1 where none.

    Parameters
    ----------
    group : CameraGroup
    tracks3d : DataFrame
        ``frame, id, x, y, z`` (mm).
    tracks2d : dict of str to DataFrame
        ``frame, id, x, y`` (px) per view.
    gate_px : float

    Returns
    -------
    DataFrame
        ``tracks3d`` with one ``id_<view>`` column per view of ``group``.
    """
    out = tracks3d.copy()
    X = out[["x", "y", "z"]].to_numpy(float)
    frames = out["frame"].to_numpy()
    for cam in group.cameras:
        uv = cam.project(X)
        ids = np.full(len(out), -1, np.int64)
        t = tracks2d[cam.name]
        by_frame = {f: g for f, g in t[t["id"] >= 0].groupby("frame")}
        for f, rows in pd.Series(np.arange(len(out))).groupby(frames):
            g = by_frame.get(f)
            if g is None:
                continue
            rows = rows.to_numpy()
            d = np.linalg.norm(uv[rows][:, None] - g[["x", "y"]].to_numpy(float)[None], axis=-1)
            d = np.where(np.isfinite(d), d, _BIG)
            r, c = linear_sum_assignment(d)
            ok = d[r, c] <= gate_px
            ids[rows[r[ok]]] = g["id"].to_numpy()[c[ok]]
        out[f"id_{cam.name}"] = ids
    return out


_BIG = 1e9


def track(
    group: CameraGroup,
    sources: list,
    fused: pd.DataFrame,
    tracks2d: dict,
    n_fish: int,
    fps: float,
    params: dict | None,
    params2d: dict | None,
    link_gate_px: float,
) -> pd.DataFrame:
    """The ``fuse3d.method: track3d`` stage: 3D particle filters over the videos.

    The fish start from the linked 3D tracks (:func:`zf3d.fuse3d.fuse`) at frame 0, with
    their body sizes (:func:`body_sizes`); a fish those tracks miss at frame 0 starts
    where foreground nobody covers pairs across the views. From there the particles are
    weighed by the videos and, with ``link_weight``, by the linked tracks' measured
    positions (:func:`linked_points`, no identities). With ``backward`` (the default) the
    filters also run backward in time from the last frame, side by side with the forward
    run, and :func:`zf3d.reconcile.reconcile` undoes the forward run's exchanges that the
    backward run and the body lengths agree on. With ``contact_check`` (the default),
    :func:`zf3d.reconcile.check_contacts` then undoes the exchanges the lengths alone show
    at contacts of two fish.

    Parameters
    ----------
    group : CameraGroup
    sources : list of zf3d.io.video.FrameSource
        One per camera of ``group``, in its order, the same frames.
    fused : DataFrame
        :func:`zf3d.fuse3d.fuse`'s tracks of the same recording.
    tracks2d : dict of str to DataFrame
        The 2D tracks per view (sizes; ``id_<view>`` of the result).
    n_fish : int
    fps : float
        1/s.
    params : dict
        The ``fuse3d.track3d`` config section (:data:`DEFAULTS` and ``seed``).
    params2d : dict
        The ``track2d`` config section (detection).
    link_gate_px : float
        Largest distance between a projected 3D position and the 2D row it is said to be,
        px.

    Returns
    -------
    DataFrame
        :func:`track_labels`'s table with ``id_<view>``, ``shared`` (False) and
        ``reproj_px`` (NaN), the rows :func:`zf3d.fuse3d.smooth_tracks` takes.
    """
    from zf3d.fuse3d import body_lengths

    p = {**DEFAULTS, "seed": 0, **(params or {})}
    unknown = set(p) - set(DEFAULTS) - {"seed"}
    if unknown:
        raise Zf3dError(f"fuse3d.track3d: unknown parameter(s) {sorted(unknown)}")
    start, velocity = start_from(fused, n_fish, fps)
    length, width = body_sizes(group, fused, tracks2d, n_fish, fps)
    width = width * p.pop("width_scale")
    log.info(
        "track3d: %d of %d fish start from the linked tracks; lengths %s mm",
        int(np.isfinite(start).all(axis=1).sum()),
        n_fish,
        np.round(length, 1).tolist(),
    )
    backward = bool(p.pop("backward"))
    check = bool(p.pop("contact_check"))
    seed = int(p.pop("seed"))
    pts = linked_points(fused, tracks2d)
    n_frames = min(len(s) for s in sources)
    frames = label_stream(sources, params2d, n_fish)
    if (backward or check) and body_lengths(group, fused, tracks2d, fps)[1] is None:
        log.info("track3d: no steady body lengths to check identities with")
        backward = check = False
    if not backward:
        # decoding and detection run ahead in a thread (OpenCV releases the GIL)
        frames = progress(prefetch(frames, PREFETCH_FRAMES), n_frames, "track3d", log)
        res = _timed(group, frames, start, velocity, length, width, p, seed, pts)
    else:
        # detection runs ahead into the store; the forward filter follows it, the backward
        # filter starts from the last frame once every frame is in (numba, OpenCV and large
        # numpy operations release the GIL: the two filters run side by side)
        with LabelStore() as store, ThreadPoolExecutor(1, thread_name_prefix="zf3d") as pool:
            store.fill(frames)
            try:
                sizes = (length, width)
                back = pool.submit(_backward_run, group, store, fused, sizes, fps, p, seed, pts)
                frames = progress(store.forward(), n_frames, "track3d", log)
                res = _timed(group, frames, start, velocity, length, width, p, seed, pts)
                run = back.result()
            except BaseException:
                store.stop()  # the backward filter too
                raise
    res = view_ids(group, res, tracks2d, link_gate_px)
    if backward or check:
        # the rows keep their order through both steps: one set of lengths serves
        lengths, view = body_lengths(group, res, tracks2d, fps)
        if view is not None and backward:
            res, info = reconcile(res, run, lengths, fps)
            log.info(
                "track3d: backward run: %d disputes with the forward run, %d exchanges "
                "undone (lengths from view %s)",
                info["disputes"],
                info["exchanged"],
                view,
            )
        if view is not None and check:
            res, info = check_contacts(res, lengths, fps)
            log.info(
                "track3d: contact check: %d contacts of two fish, %d exchanges undone "
                "(lengths from view %s)",
                info["contacts"],
                info["exchanged"],
                view,
            )
    return res.assign(shared=False, reproj_px=np.nan)


def _timed(group, frames, start, velocity, length, width, p, seed, points) -> pd.DataFrame:
    """:func:`track_labels` forward with the Generator of ``seed``, its speed logged."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    res = track_labels(group, frames, start, velocity, length, width, p, rng, points=points)
    n = res["frame"].nunique()
    log.info("track3d: %d frames at %.1f frames/s", n, n / max(time.perf_counter() - t0, 1e-9))
    return res


def _backward_run(group, store, fused, sizes, fps, p, seed, points) -> pd.DataFrame:
    """The filters run backward in time over ``store``'s label images, in forward frame numbers.

    They start from the linked tracks ``fused`` at the last frame, velocities reversed,
    with their own Generator (seeded by ``(seed, 1)``).
    """
    last = store.wait() - 1
    start, velocity = start_from(fused, len(sizes[0]), fps, frame=last)
    frames = progress(store.reverse(), last + 1, "track3d backward", log)
    back = {last - f: x for f, x in points.items()}
    rng = np.random.default_rng([seed, 1])
    run = track_labels(group, frames, start, -velocity, *sizes, p, rng, points=back)
    run["frame"] = last - run["frame"]
    return run.sort_values(["frame", "id"]).reset_index(drop=True)
