"""2D multi-fish tracking with a joint particle filter (Cong et al., particle-filter-zebrafish).

The method, per frame:

1. **Predict** (eq. 3-7): each fish's particles move by a step ``L ~ N(L_t, sigma_v^2)``
   along the head direction turned by ``theta ~ theta_t + double Gaussian``, with ``L_t``
   from the third-order (velocity, acceleration, jerk) model of the fish's last steps and
   ``theta_t = d (delta_{t-1} - delta_{t-2})``. Particle orientations ``delta`` are drawn
   around ``delta_{t-1} + theta_t``.
2. **Score** (eq. 8): a particle's ellipse ``(lx, ly, a-bar, b-bar, delta)`` is sampled by a
   fixed sunflower pattern of points in the unit disc; the fraction of points on a blob is
   the particle's weight for that blob.
3. **Joint assignment** (eq. 2): ``S[i, k]`` = summed weight of fish ``i``'s particles on
   blob ``k``; fish are assigned to blobs (with capacities) maximising the total score by
   :func:`scipy.optimize.linear_sum_assignment`, which is the best of the paper's ``m!``
   linking hypotheses (see :func:`hypotheses_bruteforce`).
4. **Update**: a fish alone in its blob snaps to the blob's centroid and PCA ellipse and
   updates its mean length / width. Fish sharing a blob are weighed jointly
   (:func:`joint_weights`): a particle's ellipse scores the blob points that the other fish's
   current ellipses do not already explain (soft exclusion), the fish are refitted in turn
   for a few coordinate-ascent rounds, and the particles are redrawn around the fit and
   scored again (annealing); the estimate blends the weighted particle mean with the
   centroid of the blob pixels nearest the fish's ellipse. Particles are resampled
   (systematic).

Units: positions and lengths in px (x along columns, y down the rows), angles in deg in the
image frame, time in frames. ``major``/``minor`` are full axis lengths.
"""

from __future__ import annotations

import collections
import copy
import itertools
import logging
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from zf3d import stitch as stitching
from zf3d.detect import (
    BlobTable,
    LabelCanvas,
    blob_table,
    contrast,
    detect_frame,
    detect_frames,
    estimate_background,
    find_blobs,
    mask_from_contrast,
    polarity,
    split_blobs,
)
from zf3d.errors import Zf3dError
from zf3d.io.video import FrameSource
from zf3d.kernels import (
    ellipse_cover_counts,
    ellipse_labels,
    joint_means,
    label_fractions,
    point_boxes,
)
from zf3d.progress import progress
from zf3d.threads import prefetch, prefetch_process

log = logging.getLogger(__name__)

DEFAULTS: dict = {
    "particles": 500,
    "seed": 0,
    "threshold": 25.0,
    "polarity": "auto",
    "min_area_px": 15,
    "background_frames": 60,
    "sigma_v_px": 3.885,
    "sigma_theta1_deg": 1.478,
    "sigma_theta2_deg": 7.271,
    "theta_mix": 0.5,
    "turn_decay": 0.5,
    "motion_model": "hybrid",
    "split_blobs": False,
    "detection_size_px": 12.0,
    "detection_sigma_px": 1.0,
    "chunk_frames": 0,
    "chunk_overlap": 300,
    "workers": 1,
    "detect_process": True,
    "chunk_jobs": False,  # the workflow: one Snakemake job per chunk (zf3d.workflow.Target)
    "fit_motion": False,
    "per_fish": {},
    "stitch": dict(stitching.DEFAULTS),
}
MOTION_PARAM_KEYS = (
    "sigma_v_px",
    "sigma_theta1_deg",
    "sigma_theta2_deg",
    "theta_mix",
    "turn_decay",
)

OUTPUT_COLUMNS = [
    "frame", "id", "x", "y", "major", "minor", "angle", "n_in_blob", "coasting", "bend"
]  # fmt: skip

N_POINTS = 80  # sample points per particle ellipse
DETECT_AHEAD = 4  # frames whose blobs are found ahead of the filter (in a thread)
EXTRA_SLOT_PENALTY = 0.3  # score cost of each fish beyond a blob's area-estimated capacity
PROXIMITY_BONUS = 0.05  # score for a blob near the fish's prediction (re-acquires lost fish)
PROXIMITY_OFFSET = 0.01  # far blobs score slightly below 0
CLAIM_BONUS = 1.0  # score of a fish-sized blob being claimed by some fish (a blob is a fish)
CLAIM_REACH = 2.0  # ... for the fish within this many proximity gates of it
CLAIM_MIN_AREA = 0.5  # ... if it has at least this fraction of a single fish's area
LOST_COAST_SCORE = -0.05  # coasting value: below a free slot of any blob, above an extra slot
# particles scored for a fish alone and far from the others (same tracks; fish100 ~10 % faster)
FAR_PARTICLES = 50
FAR_REACH = 0.6  # ... far: centres more than this many times the two fish's lengths apart
JITTER_PX = 0.5  # isotropic jitter added to every particle, px (keeps diversity at rest)
HEAD_MIN_STEP_PX = 0.5  # below this step per frame the head keeps its previous direction
MAX_STEP_GAIN = 1.5  # L_t is clipped to [0, MAX_STEP_GAIN * max(last three steps)]
TURN_MAX_DEG = 90.0  # a larger heading change in one frame is a head / tail flip
SKEW_MIN = 0.1  # |blob skew| below this: the body shape does not tell head from tail
BEND_MIN = 0.1  # |body bend| below this (rad): the fish is straight, no predicted turn
MOTION_MODELS = ("hybrid", "uniform")  # "uniform": constant velocity (the paper's Fig. 5)
BROAD_FRACTION = 0.1  # particles always drawn from the broad prior (recovers from bad predictions)
REJOIN_BROAD_FRACTION = 0.5  # the same for a fish just out of a merge (its steps were estimated)
SPLIT_ITERATIONS = 3  # ownership / centroid iterations when splitting a merged blob
MAX_BACKWARD_FRAMES = 300  # frames before initialisation kept (as masks) for the backward pass
SPLIT_BLEND = 0.5  # merged fish: estimate = blend of particle mean and its split-pixel centroid
JOINT_ROUNDS = 3  # coordinate-ascent rounds of the joint likelihood in a merged blob
JOINT_OVERLAP = 0.6  # value of a blob point already inside another fish's ellipse (soft exclusion)
JOINT_OUTSIDE = 0.0  # cost of an ellipse point off the blob
JOINT_SHARPNESS = 10.0  # merged fish: particle weight = exp(JOINT_SHARPNESS * joint score)
JOINT_RESAMPLE_POWER = 0.3  # merged fish resample on weight**power (keeps the cloud wide)
JOINT_STAGES = 2  # annealing stages: redraw particles around the fit and score again
ANNEAL_PX = 1.5  # position jitter of a redrawn particle, px
ANNEAL_DEG = 6.0  # orientation jitter of a redrawn particle, deg
APPEARANCE_WINDOW = 20  # a fish's length / width: the mean of its last this many isolated views
SPLIT_AREA_RATIO = 1.5  # blobs this many single-fish areas large are tried for a split
BLANK_RANGE = 8  # grey levels: sampled frames spanning fewer are blank (no fish to see)
MAX_IMAGE_PX = 32768  # no camera image is wider or taller
MAX_FOREGROUND = 0.5  # a frame with more of its pixels foreground than this shows no fish


# ----------------------------------------------------------------------------- parameters


def params_with_defaults(params: dict | None) -> dict:
    """The ``track2d`` parameters with defaults filled in and values checked.

    Raises
    ------
    Zf3dError
        Unknown key or out-of-range value.
    """
    params = dict(params or {})
    unknown = sorted(set(params) - set(DEFAULTS))
    if unknown:
        raise Zf3dError(
            f"track2d: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(DEFAULTS)}"
        )
    p = {**DEFAULTS, **params}
    checks = [
        ("particles", int(p["particles"]) >= 10, "an integer >= 10"),
        ("seed", float(p["seed"]) == int(p["seed"]), "an integer"),
        ("threshold", float(p["threshold"]) > 0, "> 0"),
        ("polarity", p["polarity"] in ("dark", "bright", "auto"), "dark, bright or auto"),
        ("min_area_px", int(p["min_area_px"]) >= 1, "an integer >= 1"),
        ("background_frames", int(p["background_frames"]) >= 3, "an integer >= 3"),
        ("sigma_v_px", float(p["sigma_v_px"]) > 0, "> 0"),
        ("sigma_theta1_deg", float(p["sigma_theta1_deg"]) > 0, "> 0"),
        ("sigma_theta2_deg", float(p["sigma_theta2_deg"]) > 0, "> 0"),
        ("theta_mix", 0 <= float(p["theta_mix"]) <= 1, "in [0, 1]"),
        ("turn_decay", 0 <= float(p["turn_decay"]) <= 1, "in [0, 1]"),
        ("motion_model", p["motion_model"] in MOTION_MODELS, "hybrid or uniform"),
        ("split_blobs", isinstance(p["split_blobs"], bool), "true or false"),
        ("detection_size_px", float(p["detection_size_px"]) > 0, "> 0"),
        ("detection_sigma_px", float(p["detection_sigma_px"]) > 0, "> 0"),
        ("chunk_frames", int(p["chunk_frames"]) >= 0, "an integer >= 0 (0: no chunks)"),
        ("chunk_overlap", int(p["chunk_overlap"]) >= 1, "an integer >= 1"),
        ("workers", int(p["workers"]) >= 1, "an integer >= 1"),
        ("detect_process", isinstance(p["detect_process"], bool), "true or false"),
        ("fit_motion", isinstance(p["fit_motion"], bool), "true or false"),
        ("stitch", isinstance(p["stitch"], dict), "a mapping (enabled, max_gap_frames, pf_bonus)"),
        ("per_fish", isinstance(p["per_fish"], dict), "a mapping fish id -> motion keys"),
    ]
    for key, ok, want in checks:
        if not ok:
            raise Zf3dError(f"track2d.{key} = {p[key]!r}: must be {want}")
    if p["per_fish"] and int(p["chunk_frames"]) > 0:
        # each chunk numbers its fish afresh, so fish id k would be another fish per chunk
        raise Zf3dError(
            "track2d.per_fish and track2d.chunk_frames exclude each other (each chunk numbers "
            "its fish afresh, so per-fish parameters would reach other fish); set "
            "chunk_frames: 0 or per_fish: {}"
        )
    for fid, d in p["per_fish"].items():
        bad = (
            sorted(set(d) - set(MOTION_PARAM_KEYS)) if isinstance(d, dict) else ["(not a mapping)"]
        )
        if bad or not str(fid).lstrip("-").isdigit():
            keys = ", ".join(MOTION_PARAM_KEYS)
            raise Zf3dError(
                f"track2d.per_fish[{fid!r}]: expected a fish id -> {{{keys}}} mapping, got {d!r}"
            )
    p["stitch"] = stitching.params_with_defaults(p["stitch"])
    return p


# ----------------------------------------------------------------------------- pure functions


def wrap180(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to (-180, 180] deg."""
    a = np.mod(np.asarray(angle, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(a == -180.0, 180.0, a)


def head_direction(axis_deg: np.ndarray, ref_deg: np.ndarray) -> np.ndarray:
    """Resolve an axial angle (180 deg ambiguous) to the direction closest to ``ref_deg``.

    Parameters
    ----------
    axis_deg, ref_deg : ndarray, shape (n,)
        Body axis and reference direction (motion or previous head), deg.

    Returns
    -------
    ndarray, shape (n,)
        Head direction, deg in (-180, 180].
    """
    axis = wrap180(axis_deg)
    flip = np.abs(wrap180(axis - ref_deg)) > 90.0
    return wrap180(np.where(flip, axis + 180.0, axis))


def shape_head(axis_deg: np.ndarray, skew: np.ndarray) -> np.ndarray:
    """Head direction of single-fish blobs from their mass asymmetry.

    A fish is thickest at the head, so the pixels' distribution along the body axis has
    its long tail at the tail end (:func:`zf3d.detect.find_blobs` ``skew`` > 0 towards
    ``axis_deg``).

    Parameters
    ----------
    axis_deg, skew : ndarray, shape (n,)
        Blob axis (deg) and skew along it.

    Returns
    -------
    ndarray, shape (n,)
        Head direction, deg in (-180, 180]; NaN where ``|skew| < SKEW_MIN`` (undecided).
    """
    axis, skew = np.asarray(axis_deg, dtype=np.float64), np.asarray(skew, dtype=np.float64)
    head = wrap180(np.where(skew > 0, axis + 180.0, axis))
    return np.where(np.abs(skew) >= SKEW_MIN, head, np.nan)


def predict_step_length(steps: np.ndarray) -> np.ndarray:
    """Step length of the third-order motion model, eq. (4).

    ``L_t = s1 + (s1 - s2) + (s1 - 2 s2 + s3) / 2`` (last step + velocity change +
    half the acceleration change), clipped to ``[0, 1.5 max(s1, s2, s3)]``.

    Parameters
    ----------
    steps : ndarray, shape (..., 3)
        The last step lengths ``s1`` (most recent), ``s2``, ``s3``, px/frame.

    Returns
    -------
    ndarray, shape (...)
        Predicted step length, px/frame.
    """
    steps = np.asarray(steps, dtype=np.float64)
    s1, s2, s3 = steps[..., 0], steps[..., 1], steps[..., 2]
    pred = s1 + (s1 - s2) + 0.5 * (s1 - 2.0 * s2 + s3)
    return np.clip(pred, 0.0, MAX_STEP_GAIN * steps.max(axis=-1))


def motion_means(
    steps: np.ndarray,
    ang_hist: np.ndarray,
    model: str,
    turn_decay: float,
    bend: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted step length and turn per fish for a motion model.

    Parameters
    ----------
    steps : ndarray, shape (n, 3)
        The last step lengths, most recent first, px/frame.
    ang_hist : ndarray, shape (n, 2)
        The last two head directions, most recent first, deg.
    model : {"hybrid", "uniform"}
        ``"hybrid"``: third-order step model, eq. (4), and attenuated turn
        ``+-turn_decay |delta_{t-1} - delta_{t-2}|``, eq. (6), turning to the side the
        body is bent to. ``"uniform"``: constant velocity, the last step along the last
        head direction (the paper's Fig. 5 comparison).
    turn_decay : float or ndarray, shape (n,)
        Attenuation constant ``d`` of eq. (6), pooled or per fish.
    bend : ndarray, shape (n,), optional
        Body bend in the head's frame, rad (> 0: bent, and turning, towards increasing
        angles). A straight body (``|bend| < BEND_MIN``) predicts no turn, as the paper's
        fish only turn with a bent body. NaN, or no ``bend`` at all (point detections
        without a body): the sign of the last heading change instead.

    Returns
    -------
    step_mean, turn_mean : ndarray, shape (n,)
        Step length (px/frame) and signed turn (deg).
    """
    steps = np.asarray(steps, dtype=np.float64)
    ang_hist = np.asarray(ang_hist, dtype=np.float64)
    if model == "uniform":
        return steps[..., 0].copy(), np.zeros(ang_hist.shape[:-1])
    if model != "hybrid":
        raise Zf3dError(f"track2d.motion_model = {model!r}: must be one of {MOTION_MODELS}")
    change = wrap180(ang_hist[..., 0] - ang_hist[..., 1])
    # A change of heading beyond TURN_MAX_DEG in one frame is a head / tail flip of the
    # resolved axis, not a turn: extrapolating it would throw the particles sideways.
    turn = np.where(np.abs(change) <= TURN_MAX_DEG, turn_decay * change, 0.0)
    if bend is not None:
        bend = np.broadcast_to(np.asarray(bend, dtype=np.float64), turn.shape)
        side = np.where(np.abs(bend) >= BEND_MIN, np.sign(bend), 0.0)
        turn = np.where(np.isnan(bend), turn, side * np.abs(turn))
    return predict_step_length(steps), turn


def sample_turn(
    rng: np.random.Generator, size, sigma1_deg: float, sigma2_deg: float, mix: float
) -> np.ndarray:
    """Zero-mean draws from the double Gaussian turning distribution, deg.

    With probability ``mix`` from ``N(0, sigma1^2)``, else from ``N(0, sigma2^2)``; the
    standard deviation is ``sqrt(mix sigma1^2 + (1 - mix) sigma2^2)``.
    """
    narrow = rng.random(size) < mix
    return rng.standard_normal(size) * np.where(narrow, sigma1_deg, sigma2_deg)


def predict(
    pos: np.ndarray,
    delta: np.ndarray,
    step_mean: np.ndarray,
    turn_mean: np.ndarray,
    params: dict,
    rng: np.random.Generator,
    broad_sigma: np.ndarray | None = None,
    broad_all: np.ndarray | None = None,
    broad_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Move particles by the hybrid motion model, eq. (3)-(7).

    Parameters
    ----------
    pos : ndarray, shape (n, P, 2)
        Particle positions at t-1, px.
    delta : ndarray, shape (n, P)
        Particle head directions at t-1, deg.
    step_mean : ndarray, shape (n,)
        Predicted step length ``L_t`` per fish, px/frame.
    turn_mean : ndarray, shape (n,)
        Predicted signed turn ``theta_t`` per fish, deg.
    params : dict
        ``sigma_v_px``, ``sigma_theta1_deg``, ``sigma_theta2_deg``, ``theta_mix``: scalars,
        or arrays of shape (n,) (one value per fish).
    rng : numpy.random.Generator or FishStreams
        Every draw has the fish as its first axis.
    broad_sigma : ndarray, shape (n,), optional
        Std of a broad isotropic prior around each particle's last position, px (orientation
        std ``sigma_theta2``). Without it, only the motion model is used.
    broad_all : ndarray, shape (n,), bool, optional
        Fish whose history is too short: all their particles use the broad prior.
    broad_fraction : float or ndarray, shape (n, 1)
        Fraction of every fish's particles drawn from the broad prior anyway, a safety net
        against a wrong motion prediction (pooled, or one value per fish).

    Returns
    -------
    pos, delta : ndarray, shapes (n, P, 2) and (n, P)
        Predicted particle positions (px) and head directions (deg, (-180, 180]).
    """
    n, n_part = delta.shape

    def per_fish(key):  # a scalar, or one value per fish (shape (n,))
        return np.broadcast_to(np.asarray(params[key], dtype=np.float64), (n,))[:, None]

    s1, s2, mix = per_fish("sigma_theta1_deg"), per_fish("sigma_theta2_deg"), per_fish("theta_mix")
    step = step_mean[:, None] + per_fish("sigma_v_px") * rng.standard_normal((n, n_part))
    move_dir = np.radians(delta + turn_mean[:, None] + sample_turn(rng, (n, n_part), s1, s2, mix))
    new_delta = wrap180(delta + turn_mean[:, None] + sample_turn(rng, (n, n_part), s1, s2, mix))
    new_pos = pos + step[..., None] * np.stack([np.cos(move_dir), np.sin(move_dir)], axis=-1)
    new_pos = new_pos + JITTER_PX * rng.standard_normal(new_pos.shape)
    if broad_sigma is not None:
        sig = np.broadcast_to(np.asarray(broad_sigma, dtype=np.float64), (n,))
        broad = rng.random((n, n_part)) < broad_fraction
        if broad_all is not None:
            broad |= np.asarray(broad_all, dtype=bool)[:, None]
        # full-size draws (not one per broad particle): each fish's row is its own stream
        wide_pos = pos + sig[:, None, None] * rng.standard_normal((n, n_part, 2))
        wide_delta = wrap180(delta + s2 * rng.standard_normal((n, n_part)))
        new_pos = np.where(broad[..., None], wide_pos, new_pos)
        new_delta = np.where(broad, wide_delta, new_delta)
    return new_pos, new_delta


def unit_disc_points(m: int = N_POINTS) -> np.ndarray:
    """``m`` evenly spread points in the unit disc (sunflower / Fibonacci pattern), shape (m, 2)."""
    j = np.arange(m) + 0.5
    r = np.sqrt(j / m)
    phi = j * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def ellipse_points(
    pos: np.ndarray, major: np.ndarray, minor: np.ndarray, angle_deg: np.ndarray, unit: np.ndarray
) -> np.ndarray:
    """Sample points of ellipses, vectorised over fish and particles.

    Parameters
    ----------
    pos : ndarray, shape (..., 2)
        Centres, px.
    major, minor : ndarray, broadcastable to ``pos.shape[:-1]``
        Full axis lengths, px.
    angle_deg : ndarray, shape ``pos.shape[:-1]``
        Major axis direction, deg.
    unit : ndarray, shape (m, 2)
        Points in the unit disc.

    Returns
    -------
    ndarray, shape (..., m, 2), float32
        Points, px (single precision: ample for pixel lookups, half the memory traffic).
    """
    f4 = np.float32
    th = np.radians(np.asarray(angle_deg, dtype=f4))[..., None]
    c, s = np.cos(th), np.sin(th)
    unit = np.asarray(unit, dtype=f4)
    u = unit[:, 0] * (f4(0.5) * np.asarray(major, dtype=f4))[..., None]
    v = unit[:, 1] * (f4(0.5) * np.asarray(minor, dtype=f4))[..., None]
    pos = np.asarray(pos, dtype=f4)
    out = np.empty((*np.broadcast_shapes(th.shape[:-1], pos.shape[:-1]), unit.shape[0], 2), f4)
    out[..., 0] = pos[..., 0, None] + c * u - s * v
    out[..., 1] = pos[..., 1, None] + s * u + c * v
    return out


def pad_labels(labels: np.ndarray) -> np.ndarray:
    """A label image with a one-pixel border of background, for :func:`lookup_padded`.

    Parameters
    ----------
    labels : ndarray, shape (h, w), int

    Returns
    -------
    ndarray, shape (h + 2, w + 2), int32
    """
    return np.pad(np.asarray(labels, dtype=np.int32), 1)


def lookup_padded(padded: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Labels at rounded points of a :func:`pad_labels` image; points outside read 0.

    Parameters
    ----------
    padded : ndarray, shape (h + 2, w + 2), int32
    pts : ndarray, shape (..., 2)
        ``(x, y)`` points in the unpadded image, px.

    Returns
    -------
    ndarray, shape ``pts.shape[:-1]``, int32
    """
    h, w = padded.shape[0] - 2, padded.shape[1] - 2
    # A point clipped to [-1, w] x [-1, h] lands on the border when it is outside, so no
    # mask is needed; + 1.5 then truncation = rounding, shifted by the border.
    xi = (np.clip(pts[..., 0], -1.0, w) + 1.5).astype(np.int32)
    yi = (np.clip(pts[..., 1], -1.0, h) + 1.5).astype(np.int32)
    return padded.ravel().take(yi * (w + 2) + xi)


def lookup_labels(labels: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Label image values at rounded points; points outside the image read 0 (background).

    Parameters
    ----------
    labels : ndarray, shape (h, w), int
    pts : ndarray, shape (..., 2)
        ``(x, y)`` points, px.

    Returns
    -------
    ndarray, shape ``pts.shape[:-1]``, int32
    """
    return lookup_padded(pad_labels(labels), pts)


def weigh(point_labels: np.ndarray, blob_label: np.ndarray) -> np.ndarray:
    """Particle weights of eq. (8): fraction of each ellipse's points on the fish's blob.

    Parameters
    ----------
    point_labels : ndarray, shape (n, P, m), int
        Labels under each particle's sample points (0 = background).
    blob_label : ndarray, shape (n,), int
        Label of the blob assigned to each fish; <= 0 = none (all weights 0).

    Returns
    -------
    ndarray, shape (n, P), float
        Weights in [0, 1] (unnormalised).
    """
    return label_fractions(point_labels, np.asarray(blob_label))


def blob_scores(counts: np.ndarray, n_points: int) -> np.ndarray:
    """Score ``S[i, k]``: mean over fish ``i``'s particles of the fraction of points on blob k+1.

    Parameters
    ----------
    counts : ndarray, shape (n, n_blobs + 1), int
        How many of each fish's particle points read each label (0 = background), from
        :func:`zf3d.kernels.label_counts` or ``ellipse_labels(..., n_labels=n_blobs + 1)``.
    n_points : int
        Points per fish (particles x points per ellipse).

    Returns
    -------
    ndarray, shape (n, n_blobs), float in [0, 1]
        (The paper's summed particle weights, divided by the particle count.)
    """
    return np.asarray(counts)[:, 1:] / float(n_points)


def assign_blobs(
    scores: np.ndarray,
    capacity: np.ndarray,
    extra_penalty: float = EXTRA_SLOT_PENALTY,
    coast_score: float = 0.0,
    claim_bonus: np.ndarray | None = None,
) -> np.ndarray:
    """Best joint fish-to-blob assignment (eq. 2) by the Hungarian algorithm.

    Each blob ``k`` is replicated into slots; the first ``capacity[k]`` slots score
    ``scores[:, k]``, the ``j``-th extra slot scores ``scores[:, k] - j * extra_penalty``.
    Each fish may instead coast (score ``coast_score``).

    Parameters
    ----------
    scores : ndarray, shape (n, K)
    capacity : ndarray, shape (K,), int >= 1
        Estimated fish per blob.
    extra_penalty, coast_score : float
    claim_bonus : ndarray, shape (n, K), optional
        Added to fish ``i``'s value of the first slot of blob ``k``: the value of the blob
        being explained by some fish. Where it is the same for all fish near a blob, it
        changes only whether a spare fish of a shared blob moves to an unclaimed one.

    Returns
    -------
    ndarray, shape (n,), int
        Blob index 0..K-1 per fish, -1 = coasting.
    """
    scores = np.asarray(scores, dtype=np.float64)
    n, k = scores.shape
    capacity = np.maximum(np.asarray(capacity, dtype=np.int64), 1)
    slot_blob, slot_pen = [], []
    for b in range(k):
        n_slots = int(min(n, capacity[b] + 3))
        j = np.arange(n_slots)
        slot_blob.append(np.full(n_slots, b))
        slot_pen.append(np.maximum(j - capacity[b] + 1, 0) * extra_penalty)
    if k:
        slot_blob = np.concatenate(slot_blob)
        slot_pen = np.concatenate(slot_pen)
        value = scores[:, slot_blob] - slot_pen[None, :]
        if claim_bonus is not None:
            first = np.flatnonzero(np.r_[True, slot_blob[1:] != slot_blob[:-1]])
            value[:, first] += np.asarray(claim_bonus, dtype=np.float64)
    else:
        slot_blob = np.zeros(0, dtype=np.int64)
        value = np.zeros((n, 0))
    value = np.concatenate([value, np.full((n, n), coast_score)], axis=1)
    rows, cols = linear_sum_assignment(value, maximize=True)
    out = np.full(n, -1, dtype=np.int64)
    is_blob = cols < slot_blob.size
    out[rows[is_blob]] = slot_blob[cols[is_blob]]
    return out


def hypotheses_bruteforce(scores: np.ndarray) -> tuple[np.ndarray, float]:
    """The paper's enumeration of all ``m!`` linking hypotheses (for checking; m <= 6).

    Parameters
    ----------
    scores : ndarray, shape (m, K), K >= m
        ``scores[i, k]``: summed particle weights of fish ``i`` on observation ``k``.

    Returns
    -------
    cols : ndarray, shape (m,), int
        Observation per fish of the best hypothesis (one fish per observation).
    total : float
        Its summed score.
    """
    scores = np.asarray(scores, dtype=np.float64)
    m, k = scores.shape
    if m > 6 or k < m:
        raise Zf3dError(f"hypotheses_bruteforce: need m <= 6 and K >= m, got m={m}, K={k}")
    best, best_cols = -np.inf, None
    rows = np.arange(m)
    for perm in itertools.permutations(range(k), m):
        total = scores[rows, perm].sum()
        if total > best:
            best, best_cols = total, perm
    return np.asarray(best_cols, dtype=np.int64), float(best)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling, vectorised over rows.

    Parameters
    ----------
    weights : ndarray, shape (n, P) or (P,)
        Non-negative weights (normalised per row here).
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, same shape, int
        Indices into each row; particle ``r`` appears ``floor(P w_r)`` or ``ceil(P w_r)`` times.
    """
    w = np.asarray(weights, dtype=np.float64)
    single = w.ndim == 1
    w = np.atleast_2d(w)
    n, n_part = w.shape
    tot = w.sum(axis=1, keepdims=True)
    if np.any(tot <= 0) or np.any(w < 0):
        raise Zf3dError("systematic_resample: weights must be >= 0 with a positive sum per row")
    cdf = np.cumsum(w / tot, axis=1)
    cdf[:, -1] = 1.0
    u = (rng.random((n, 1)) + np.arange(n_part)[None, :]) / n_part
    off = np.arange(n)[:, None]
    idx = np.searchsorted((cdf + off).ravel(), (u + off).ravel(), side="right")
    idx = np.minimum(idx.reshape(n, n_part) - off * n_part, n_part - 1)
    return idx[0] if single else idx


class FishStreams:
    """Random draws for one frame, one stream per fish, keyed by the fish's own state.

    Stream ``i`` is seeded by ``(root, frame, bits of key[i])``, so a fish's draws depend on
    its own state and the frame only, not on its index or on the draws of other fish. Two
    runs of the filter that reach the same fish states (as a set, in any id order) therefore
    draw the same numbers from then on: a chunk of a long video that starts afresh
    converges to the unchunked run once every fish has been alone in its blob for a few
    frames (:data:`APPEARANCE_WINDOW`), instead of diverging on a different random stream.

    Duck-types the two :class:`numpy.random.Generator` methods the filter uses: the first
    axis of every ``size`` is the fish, and row ``i`` comes from stream ``i``.

    Parameters
    ----------
    root : int
        Root seed (from the run's seeded generator).
    frame : int
        Frame number in the video (>= 0).
    keys : ndarray, shape (n, k), float64
        Each fish's state key (e.g. last position, px, and head, deg).
    """

    def __init__(self, root: int, frame: int, keys: np.ndarray) -> None:
        bits = np.ascontiguousarray(keys, dtype=np.float64).view(np.uint64)
        self.gens = [
            np.random.Generator(np.random.PCG64([int(root), int(frame), *map(int, row)]))
            for row in bits
        ]

    def subset(self, rows: np.ndarray) -> FishStreams:
        """The streams of fish ``rows`` (indices), in that order."""
        out = object.__new__(FishStreams)
        out.gens = [self.gens[int(i)] for i in rows]
        return out

    def _draw(self, method: str, size) -> np.ndarray:
        size = (size,) if np.isscalar(size) else tuple(size)
        if not size or size[0] != len(self.gens):
            raise Zf3dError(f"FishStreams: first axis of {size} must be the {len(self.gens)} fish")
        out = np.empty(size)
        if len(size) == 1:
            out[:] = [getattr(g, method)() for g in self.gens]
            return out
        # each fish's draws straight into its row (no per-fish array, no stacking)
        for g, row in zip(self.gens, out, strict=True):
            getattr(g, method)(out=row)
        return out

    def standard_normal(self, size) -> np.ndarray:
        return self._draw("standard_normal", size)

    def random(self, size) -> np.ndarray:
        return self._draw("random", size)


def split_blob(
    xs: np.ndarray,
    ys: np.ndarray,
    centres: np.ndarray,
    major: np.ndarray,
    minor: np.ndarray,
    angle_deg: np.ndarray,
    n_iter: int = SPLIT_ITERATIONS,
) -> np.ndarray:
    """Share a merged blob's pixels among the fish predicted in it.

    Each pixel goes to the fish whose ellipse (centre, full axes, axis angle) is nearest in
    the ellipse's own normalised (Mahalanobis-like) distance; the centres then move to the
    centroids of their pixels and the split is repeated ``n_iter`` times.

    Parameters
    ----------
    xs, ys : ndarray, shape (q,)
        Blob pixels, px.
    centres : ndarray, shape (m, 2)
        Predicted fish centres, px.
    major, minor, angle_deg : ndarray, shape (m,)
        Predicted full axes (px) and axis angles (deg).

    Returns
    -------
    ndarray, shape (q,), int
        Owner 0..m-1 of every pixel.
    """
    c = np.array(centres, dtype=np.float64)
    th = np.radians(angle_deg)
    cos, sin = np.cos(th)[:, None], np.sin(th)[:, None]
    sa = np.maximum(0.5 * np.asarray(major, float), 1.0)[:, None]
    sb = np.maximum(0.5 * np.asarray(minor, float), 1.0)[:, None]
    owner = np.zeros(xs.size, dtype=np.int64)
    m = c.shape[0]
    for _ in range(max(1, n_iter)):
        dx = xs[None, :] - c[:, 0, None]
        dy = ys[None, :] - c[:, 1, None]
        u = (cos * dx + sin * dy) / sa
        v = (-sin * dx + cos * dy) / sb
        owner = np.argmin(u * u + v * v, axis=0)
        cnt = np.bincount(owner, minlength=m)
        have = cnt > 0
        c[have, 0] = np.bincount(owner, weights=xs, minlength=m)[have] / cnt[have]
        c[have, 1] = np.bincount(owner, weights=ys, minlength=m)[have] / cnt[have]
    return owner


def ellipse_cover(
    pts: np.ndarray,
    centres: np.ndarray,
    major: np.ndarray,
    minor: np.ndarray,
    angle_deg: np.ndarray,
) -> np.ndarray:
    """How many of the given ellipses contain each point.

    Parameters
    ----------
    pts : ndarray, shape (..., 2)
        Points, px.
    centres : ndarray, shape (J, 2)
    major, minor, angle_deg : ndarray, shape (J,)
        Full axes (px) and axis angles (deg).

    Returns
    -------
    ndarray, shape ``pts.shape[:-1]``, int
    """
    if not len(centres):
        return np.zeros(pts.shape[:-1], dtype=np.int64)
    if not len(centres) == len(major) == len(minor) == len(angle_deg):
        raise Zf3dError("ellipse_cover: centres, major, minor and angle_deg differ in length")
    cos, sin, sa, sb = _ellipse_terms(major, minor, angle_deg)
    x, y = pts[..., 0].ravel(), pts[..., 1].ravel()
    return ellipse_cover_counts(x, y, centres, cos, sin, sa, sb).reshape(pts.shape[:-1])


def _ellipse_terms(major, minor, angle_deg) -> tuple[np.ndarray, ...]:
    """cos and sin of the axis angles and the half axes (>= 1 px) of ellipses, shape (J,)
    each; the angles one scalar at a time (a handful), as the tracks were made."""
    th = [np.radians(ang) for ang in angle_deg]
    return (
        np.array([np.cos(t) for t in th], dtype=np.float64),
        np.array([np.sin(t) for t in th], dtype=np.float64),
        np.maximum(0.5 * np.asarray(major, dtype=np.float64), 1.0),
        np.maximum(0.5 * np.asarray(minor, dtype=np.float64), 1.0),
    )


def joint_weights(
    pos: np.ndarray,
    delta: np.ndarray,
    pts: np.ndarray,
    on_blob: np.ndarray,
    major: np.ndarray,
    minor: np.ndarray,
    centres: np.ndarray,
    axes: np.ndarray,
    rounds: int = JOINT_ROUNDS,
    overlap: float = JOINT_OVERLAP,
    outside: float = JOINT_OUTSIDE,
    sharpness: float = JOINT_SHARPNESS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint likelihood of the ``m`` fish sharing one blob, by coordinate ascent.

    Fish ``i``'s particle scores the mean over its ellipse points of: 1 on a blob point no
    other fish's current ellipse covers, ``overlap ** c`` on a blob point ``c`` other
    ellipses cover (fish do overlap in projection, so the exclusion is soft) and
    ``-outside`` off the blob; its weight is ``exp(sharpness * score)``. The fish's current
    ellipse then moves to its weighted particle mean (axis: weighted axial mean) before the
    next fish is scored, for ``rounds`` rounds. The particles thus spread over the blob so
    that the union of the ellipses covers it.

    Parameters
    ----------
    pos : ndarray, shape (m, P, 2)
        Particle positions, px.
    delta : ndarray, shape (m, P)
        Particle orientations, deg.
    pts : ndarray, shape (m, P, q, 2)
        The particles' ellipse sample points, px.
    on_blob : ndarray, shape (m, P, q), bool
        Whether each point lies on the blob.
    major, minor : ndarray, shape (m,)
        Full axes of each fish's ellipse, px.
    centres, axes : ndarray, shapes (m, 2) and (m,)
        Starting ellipse centres (px) and axis angles (deg).

    Returns
    -------
    w : ndarray, shape (m, P)
        Normalised particle weights.
    centres, axes : ndarray, shapes (m, 2) and (m,)
        The final ellipse centres and axis angles.
    """
    m, n_part = delta.shape
    c = np.array(centres, dtype=np.float64)
    ax = np.array(axes, dtype=np.float64)
    w = np.full((m, n_part), 1.0 / n_part)
    d2 = np.radians(2.0 * delta)
    cos2, sin2 = np.cos(d2), np.sin(d2)
    powers = overlap ** np.arange(m, dtype=np.float64)  # overlap ** c by lookup, not pow
    cos, sin, sa, sb = _ellipse_terms(major, minor, ax)
    lo, hi = point_boxes(pts)  # (m, P, 2) each: the same points in every round
    for _ in range(max(1, rounds)):
        for i in range(m):
            # mean over the points of powers[ellipses of the others covering it] or -outside
            s = sharpness * joint_means(
                pts[i], on_blob[i], c, cos, sin, sa, sb, i, powers, outside, (lo[i], hi[i])
            )
            wi = np.exp(s - s.max())
            wi /= wi.sum()
            w[i] = wi
            c[i] = wi @ pos[i]
            # axial mean, in the particles' own head / tail convention
            mean_axis = 0.5 * np.degrees(np.arctan2(wi @ sin2[i], wi @ cos2[i]))
            ax[i] = head_direction(np.array([mean_axis]), delta[i, wi.argmax()][None])[0]
            t = np.radians(ax[i])  # the scalar operations of _ellipse_terms
            cos[i], sin[i] = np.cos(t), np.sin(t)
    return w, c, ax


def blob_xy(blobs) -> np.ndarray:
    """Blob centres of a blob table (:class:`zf3d.detect.BlobTable` or DataFrame), shape
    (k, 2), px."""
    return np.column_stack([np.asarray(blobs["x"], float), np.asarray(blobs["y"], float)])


def single_fish(blobs: Iterable[BlobTable], n_fish: int) -> dict | None:
    """A single fish's blob from a sample of frames: area (px), major and minor axes (px).

    Medians over the blobs of the frames that show exactly ``n_fish`` blobs (every fish
    alone); without such a frame, over those of the frames with the most blobs (the fewest
    merges; this does not trust ``n_fish``, so a video with more fish than declared still
    shows them, see :func:`check_fish_count`). Measured once per video (on the background
    sample), so every chunk of a long video uses the same values.

    Parameters
    ----------
    blobs : iterable of BlobTable or DataFrame
        Each sampled frame's blob table (``area, major, minor``).
    n_fish : int

    Returns
    -------
    dict or None
        ``area, major, minor``; None if no frame has a blob.
    """
    frames = [b for b in blobs if len(b)]
    if not frames:
        return None
    counts = np.array([len(b) for b in frames])
    want = n_fish if (counts == n_fish).any() else counts.max()
    both = [b for b, c in zip(frames, counts, strict=True) if c == want]
    return {
        k: float(np.median(np.concatenate([np.asarray(b[k], float) for b in both])))
        for k in ("area", "major", "minor")
    }


def allocate_fish(areas: np.ndarray, n_fish: int) -> np.ndarray:
    """Share ``n_fish`` among blobs: one per blob first, the rest by area.

    Every blob holds at least one fish (a small blob is a fish seen end-on, not noise:
    noise is removed by ``min_area_px``), largest blobs first when there are more blobs
    than fish; the remaining fish go to blobs in proportion to their areas (D'Hondt highest
    averages).

    Returns
    -------
    ndarray, shape (K,), int
        Fish per blob; sums to ``n_fish`` (or to K when K < ``n_fish`` is impossible).
    """
    areas = np.asarray(areas, dtype=np.float64)
    count = np.zeros(areas.size, dtype=np.int64)
    order = np.argsort(-areas, kind="stable")
    count[order[:n_fish]] = 1
    for _ in range(n_fish - int(count.sum())):
        count[np.argmax(areas / (count + 1))] += 1
    return count


# ----------------------------------------------------------------------------- tracker


class ParticleTracker:
    """Joint particle filter over ``n_fish`` identities; feed it one frame's blobs at a time.

    Parameters
    ----------
    n_fish : int
        Number of fish (identities 0..n_fish-1, never more).
    params : dict
        ``track2d`` parameters (defaults applied).
    rng : numpy.random.Generator
        Seeds the run: one root seed is drawn from it, and each frame's draws come from
        :class:`FishStreams` keyed by that root, the frame number and each fish's state.
    single : dict, optional
        The video's single fish (:func:`single_fish`): its blob area sets how many fish a
        blob holds, its axes are a fish's length and width until the fish is seen alone.
        Without it, the area is the median over recent frames of the areas of fish alone in
        their blobs, and the axes those of the first frame's single blobs.
    point_sigma : float, optional
        px. The blobs are detected points (:func:`track_detections`) with this position
        noise: a fish alone on its detection is weighed by a Gaussian point likelihood and
        placed at its particles' posterior mean. None (video): blob centroids are exact.

    Notes
    -----
    The filter forgets: its state after a fish has been alone in its blob for a while is a
    function of the recent frames only (the last :attr:`HIST` positions; the length and
    width from the last :data:`APPEARANCE_WINDOW` isolated observations), and it is
    equivariant in the fish's order. A filter started at any frame (a chunk of a long video)
    therefore reaches the same state as one started earlier, with its ids permuted, once
    every fish has been observed alone long enough; from then on they agree exactly.
    """

    HIST = 4  # positions kept (3 steps)

    def __init__(
        self,
        n_fish: int,
        params: dict,
        rng: np.random.Generator,
        single: dict | None = None,
        point_sigma: float | None = None,
    ) -> None:
        if int(n_fish) != n_fish or n_fish < 1:
            raise Zf3dError(f"n_fish = {n_fish!r}: must be a positive integer")
        self.n = int(n_fish)
        self.p = params_with_defaults(params)
        self.root = int(rng.integers(2**63))
        self.single = None if single is None else {k: float(v) for k, v in single.items()}
        self.n_part = int(self.p["particles"])
        self.unit = unit_disc_points(N_POINTS)
        # motion parameters per fish: the pooled values, overridden by per_fish entries
        self.motion = {k: np.full(self.n, float(self.p[k])) for k in MOTION_PARAM_KEYS}
        for fid, d in self.p["per_fish"].items():
            if 0 <= int(fid) < self.n:
                for k, v in d.items():
                    self.motion[k][int(fid)] = float(v)
        self.initialised = False
        self.point_sigma = None if point_sigma is None else float(point_sigma)

    # -- helpers
    @property
    def area_ref(self) -> float:
        """A single fish's blob area, px: the video's (:func:`single_fish`), or without it
        the median of the recent frames' isolated-fish areas."""
        return self.single["area"] if self.single else float(np.median(self._areas))

    def _far_alone(self, pred: np.ndarray) -> np.ndarray:
        """Fish alone in their blobs last frame, not coasting, whose predicted centre
        (``pred``, (n, 2) px) is farther from every other fish's than
        :data:`FAR_REACH` times their two lengths: (n,) bool."""
        d = np.linalg.norm(pred[:, None, :] - pred[None, :, :], axis=-1)
        reach = FAR_REACH * (self.a[:, None] + self.a[None, :])
        np.fill_diagonal(d, np.inf)
        return (self.prev_n_in == 1) & (self.coast_count == 0) & (d > reach).all(axis=1)

    def _capacity(self, areas: np.ndarray) -> np.ndarray:
        by_area = np.maximum(1, np.floor(areas / self.area_ref + 0.3)).astype(np.int64)
        # The number of fish is known: every fish is in some blob, so the blobs share all
        # n fish in proportion to their areas, even when the area estimate says fewer.
        return np.maximum(by_area, allocate_fish(areas, self.n))

    def _init(self, blobs: BlobTable | pd.DataFrame) -> bool:
        areas = np.asarray(blobs["area"], float)
        if areas.size == 0:
            return False
        self._areas = collections.deque([float(np.median(areas))], maxlen=APPEARANCE_WINDOW)
        if self._capacity(areas).sum() < self.n:
            return False
        count = allocate_fish(areas, self.n)
        n, P = self.n, self.n_part
        bx, by = np.asarray(blobs["x"]), np.asarray(blobs["y"])
        bmaj, bmin, bang = (np.asarray(blobs[c], float) for c in ("major", "minor", "angle"))
        bang = np.nan_to_num(bang)  # a point detection has no axis
        single = count == 1
        if self.single:
            ref_a, ref_b = self.single["major"], self.single["minor"]
        else:
            ref_a = float(np.median(bmaj[single])) if single.any() else float(np.median(bmaj))
            ref_b = float(np.median(bmin[single])) if single.any() else float(np.median(bmin))
        self.ref_ab = np.array([ref_a, ref_b])
        xs, ys, a, b, ang = [], [], [], [], []
        for k in np.flatnonzero(count):
            c = int(count[k])
            t = ((np.arange(c) + 0.5) / c - 0.5) * (bmaj[k] if c > 1 else 0.0)
            th = np.radians(bang[k])
            xs.extend(bx[k] + t * np.cos(th))
            ys.extend(by[k] + t * np.sin(th))
            a.extend([bmaj[k] if c == 1 else ref_a] * c)
            b.extend([bmin[k] if c == 1 else ref_b] * c)
            ang.extend([bang[k]] * c)
        est = np.stack([xs, ys], axis=-1)
        self.a = np.asarray(a, float)
        self.b = np.asarray(b, float)
        self.a_last, self.b_last = self.a.copy(), self.b.copy()
        seen = single[np.repeat(np.flatnonzero(count), count[count > 0])]
        # each fish's last APPEARANCE_WINDOW isolated observations, newest first (NaN: none)
        self.obs_ab = np.full((n, APPEARANCE_WINDOW, 2), np.nan)
        self.obs_ab[seen, 0] = np.stack([self.a, self.b], axis=-1)[seen]
        self.head = wrap180(np.asarray(ang, float))
        if "skew" in blobs:
            sk = np.repeat(np.asarray(blobs["skew"], float)[count > 0], count[count > 0])
            by_shape = shape_head(self.head, np.where(seen, sk, 0.0))
            self.head = np.where(np.isnan(by_shape), self.head, by_shape)
        self.bend = np.full(n, np.nan if "bend" not in blobs else 0.0)
        self.pos_hist = np.repeat(est[:, None, :], self.HIST, axis=1)  # (n, H, 2), [0] newest
        self.ang_hist = np.repeat(self.head[:, None], 2, axis=1)  # (n, 2)
        self.hist_len = np.ones(n, dtype=np.int64)
        self.coast_count = np.zeros(n, dtype=np.int64)
        self.prev_n_in = np.ones(n, dtype=np.int64)
        self.since_rejoin = np.full(n, self.HIST, dtype=np.int64)  # frames since a merge ended
        self.pos = np.repeat(est[:, None, :], P, axis=1)
        self.delta = np.repeat(self.head[:, None], P, axis=1)
        self.initialised = True
        log.info("initialised %d fish on %d blobs", n, int((count > 0).sum()))
        return True

    def _out_init(self, blobs: BlobTable | pd.DataFrame) -> dict:
        # the initial frame: report the placement directly
        d = np.linalg.norm(self.pos_hist[:, 0, None, :] - blob_xy(blobs)[None], axis=-1)
        k = d.argmin(axis=1)
        n_in = np.bincount(k, minlength=len(blobs))[k]
        return {
            "x": self.pos_hist[:, 0, 0].copy(),
            "y": self.pos_hist[:, 0, 1].copy(),
            "major": self.a.copy(),
            "minor": self.b.copy(),
            "angle": self.head.copy(),
            "n_in_blob": n_in,
            "coasting": np.zeros(self.n, dtype=bool),
            "bend": np.full(self.n, np.nan),
        }

    def update(
        self, labels: np.ndarray, blobs: BlobTable | pd.DataFrame, frame: int
    ) -> dict | None:
        """Process one frame.

        Parameters
        ----------
        labels : ndarray, shape (h, w), int32
            Blob label image from :func:`zf3d.detect.find_blobs`.
        blobs : BlobTable or DataFrame
            Blob table from :func:`zf3d.detect.find_blobs` (or with the same columns).
        frame : int
            The frame's number in the video (>= 0; keys the random draws).

        Returns
        -------
        dict of ndarray, shape (n_fish,) each, or None
            ``x, y, major, minor, angle, n_in_blob, coasting``; None before initialisation.
        """
        if not self.initialised:
            return self._out_init(blobs) if self._init(blobs) else None
        n, p = self.n, self.p
        # keys: the fish's last position and head, exactly what a converged run shares
        keys = np.concatenate([self.pos_hist[:, 0], self.head[:, None]], axis=1)
        rng = FishStreams(self.root, frame, keys)
        K = len(blobs)
        bxy = blob_xy(blobs)
        barea = np.asarray(blobs["area"], float)

        # ---- predict
        steps = np.linalg.norm(np.diff(self.pos_hist, axis=1), axis=-1)  # (n, 3) newest first
        step_mean, turn_mean = motion_means(
            steps, self.ang_hist, p["motion_model"], self.motion["turn_decay"], self.bend
        )
        short = self.hist_len < self.HIST
        step_mean = np.where(short, 0.0, step_mean)
        # just out of a merge, the history holds the merge's estimated steps: use them,
        # with a wider safety net
        recent = self.since_rejoin < self.HIST - 1
        broad_fraction = np.where(recent, REJOIN_BROAD_FRACTION, BROAD_FRACTION)[:, None]
        turn_mean = np.where(self.hist_len < 2, 0.0, turn_mean)
        sv = self.motion["sigma_v_px"]
        broad = np.maximum(2.0 * sv, 0.5 * self.a) * (1.0 + self.coast_count)
        self.pos, self.delta = predict(
            self.pos,
            self.delta,
            step_mean,
            turn_mean,
            {**p, **self.motion},
            rng,
            broad,
            short,
            broad_fraction,
        )
        # a fish is somewhere in the image: a coasting fish's particles (no blob holds them
        # back) would otherwise drift off it with their velocity
        h, w = labels.shape
        np.clip(self.pos, 0.0, [w - 1.0, h - 1.0], out=self.pos)

        # ---- score particles against blobs, assign fish to blobs
        # A fish alone in its blob, far from every other fish, cannot share a blob now:
        # its particles only say which blob is its (then its estimate is that blob's, or
        # with detected points its particles' posterior over all of them), and the first
        # FAR_PARTICLES of them (a random subset: predict's draws are independent) say it
        # as well. The assignment is not bound to be the same as with all particles; on
        # the benchmark videos it is (a strided subset changed fish100's tracks).
        pred = self.pos.mean(axis=1)
        P, m = self.n_part, min(FAR_PARTICLES, self.n_part)
        far = self._far_alone(pred) if m < P else np.zeros(n, bool)

        def score(rows, n_use):
            """Label and count the points of the first ``n_use`` particles of fish ``rows``."""
            lab, cnt = ellipse_labels(
                self.pos[rows, :n_use],
                self.a[rows],
                self.b[rows],
                self.delta[rows, :n_use],
                self.unit,
                labels,
                n_labels=K + 1,
            )
            plab[rows, :n_use] = lab
            on_label[rows] = cnt * (P / n_use)  # as a count over all P particles

        if far.any():
            plab = np.zeros((n, P, len(self.unit)), np.int32)
            on_label = np.zeros((n, K + 1))
            score(~far, P)
            score(far, m)
        else:
            plab, on_label = ellipse_labels(
                self.pos, self.a, self.b, self.delta, self.unit, labels, n_labels=K + 1
            )
        assigned = np.full(n, -1, dtype=np.int64)
        if K:
            S = blob_scores(on_label, P * len(self.unit))
            gate = np.maximum(self.a, 4.0) * (1.5 + 0.5 * np.minimum(self.coast_count, 10))
            d2 = ((pred[:, None, :] - bxy[None]) ** 2).sum(-1)
            prox = PROXIMITY_BONUS * np.exp(-0.5 * d2 / gate[:, None] ** 2) - PROXIMITY_OFFSET
            # Coasting scores below a free slot of a far blob, so a lost fish takes the
            # slot that the known fish count leaves open rather than coasting forever.
            # A blob is a fish: a fish-sized blob no fish claims, near a blob that holds a
            # spare fish, is that fish, swum off unseen by its particles. One claim per
            # blob, not one per single fish's area: in a side view areas vary with
            # distance and heading, and claims by area pulled fish into near, large blobs
            # (demo front view, 3 tracker seeds: switches 16.3 -> 33.0; one claim: 10.7).
            sized = barea >= CLAIM_MIN_AREA * self.area_ref
            claim = CLAIM_BONUS * (sized[None, :] & (d2 <= (CLAIM_REACH * gate[:, None]) ** 2))
            assigned = assign_blobs(
                S + prox, self._capacity(barea), coast_score=LOST_COAST_SCORE, claim_bonus=claim
            )
        counts = np.bincount(assigned[assigned >= 0], minlength=max(K, 1))
        n_in_blob = np.where(assigned >= 0, counts[np.maximum(assigned, 0)], 0)

        # ---- several fish in one blob: joint likelihood (soft exclusion of the other fish)
        fish_label = assigned + 1
        merged_blobs = np.flatnonzero(counts > 1) if K else np.zeros(0, dtype=np.int64)
        if far.any():
            rescore = far & (n_in_blob > 1)  # (a lost fish joined it): all particles count
            if rescore.any():
                score(rescore, P)
                far &= ~rescore
            # Unscored particles weigh 0. A far fish is now alone (it restarts from its
            # blob or, with points, is weighed again), or coasting (uniform weights below).
            w = np.zeros((n, P))
            w[~far] = weigh(plab[~far], fish_label[~far])
            w[far, :m] = weigh(plab[far, :m], fish_label[far])
        else:
            w = weigh(plab, fish_label)
        coasting = w.sum(axis=1) <= 0
        isolated = n_in_blob == 1
        w = np.where(coasting[:, None], 1.0, w) + 1e-12
        w = w / w.sum(axis=1, keepdims=True)
        est = (w[..., None] * self.pos).sum(axis=1)
        best = w.argmax(axis=1)
        axis = self.delta[np.arange(n), best]
        if merged_blobs.size:
            split_c = np.full((n, 2), np.nan)
            for k in merged_blobs:
                fish = np.flatnonzero((assigned == k) & ~coasting)
                if fish.size < 2:
                    continue
                # the coordinate ascent visits the fish in an order that does not depend
                # on their ids (by last position), so permuted runs agree
                fish = fish[np.lexsort(keys[fish].T[::-1])]
                fish_rng = rng.subset(fish)
                fpos, fdel = self.pos[fish], self.delta[fish]
                fpts = ellipse_points(fpos, self.a[fish, None], self.b[fish, None], fdel, self.unit)
                # the fish's last observed shape (foreshortening changes slowly)
                fa, fb = self.a_last[fish], self.b_last[fish]
                on = plab[fish] == k + 1
                cj, aj = est[fish], axis[fish]
                wj = np.full(fdel.shape, 1.0 / fdel.shape[1])
                for stage in range(JOINT_STAGES):
                    if stage:
                        # annealing: redraw the particles around the stage's fit, score again
                        idx = systematic_resample(wj, fish_rng)
                        fpos = np.take_along_axis(fpos, idx[..., None], axis=1)
                        fdel = np.take_along_axis(fdel, idx, axis=1)
                        fpos = fpos + ANNEAL_PX * fish_rng.standard_normal(fpos.shape)
                        fdel = wrap180(fdel + ANNEAL_DEG * fish_rng.standard_normal(fdel.shape))
                        flab, fpts = ellipse_labels(
                            fpos, fa, fb, fdel, self.unit, labels, points=True
                        )
                        on = flab == k + 1
                    wj, cj, aj = joint_weights(
                        fpos,
                        fdel,
                        fpts,
                        on,
                        fa,
                        fb,
                        cj,
                        aj,
                        JOINT_ROUNDS,
                        JOINT_OVERLAP,
                        JOINT_OUTSIDE,
                        JOINT_SHARPNESS,
                    )
                self.pos[fish], self.delta[fish] = fpos, fdel
                est[fish], axis[fish] = cj, aj
                wt = wj**JOINT_RESAMPLE_POWER + 1e-300
                w[fish] = wt / wt.sum(axis=1, keepdims=True)
                if SPLIT_BLEND > 0:
                    bx0, by0, bx1, by1 = (int(blobs[c][k]) for c in ("x0", "y0", "x1", "y1"))
                    ys, xs = np.nonzero(labels[by0:by1, bx0:bx1] == k + 1)
                    fx, fy = (xs + bx0).astype(float), (ys + by0).astype(float)
                    owner = split_blob(fx, fy, cj, self.a[fish], self.b[fish], aj, n_iter=1)
                    cnt = np.bincount(owner, minlength=fish.size)
                    have = cnt > 0
                    split_c[fish[have], 0] = np.bincount(owner, fx, fish.size)[have] / cnt[have]
                    split_c[fish[have], 1] = np.bincount(owner, fy, fish.size)[have] / cnt[have]
            use = ~np.isnan(split_c[:, 0])
            est[use] = (1 - SPLIT_BLEND) * est[use] + SPLIT_BLEND * split_c[use]
        major, minor = self.a.copy(), self.b.copy()
        restart = isolated.copy()  # isolated fish restart from their observation
        if isolated.any():
            k = assigned[isolated]
            est[isolated] = bxy[k]
            if self.point_sigma:
                # a detected point is noisy: weigh the particles by the point likelihood
                # and keep their posterior mean (restart only a fish its particles missed)
                iso = np.flatnonzero(isolated)
                d2 = ((self.pos[iso] - bxy[k][:, None, :]) ** 2).sum(-1)
                near = d2.min(axis=1) <= (3.0 * self.point_sigma) ** 2
                lw = -0.5 * d2[near] / self.point_sigma**2
                wi = np.exp(lw - lw.max(axis=1, keepdims=True))
                wi /= wi.sum(axis=1, keepdims=True)
                w[iso[near]] = wi
                est[iso[near]] = (wi[..., None] * self.pos[iso[near]]).sum(axis=1)
                restart[iso[near]] = False
            axis[isolated] = np.asarray(blobs["angle"], float)[k]
            major[isolated] = np.asarray(blobs["major"], float)[k]
            minor[isolated] = np.asarray(blobs["minor"], float)[k]
            coasting[isolated] = False
        # head / tail: from the body shape of a single fish; else the motion direction;
        # else, at rest or merged (where the estimate's motion is unreliable), the
        # previous head
        motion = est - self.pos_hist[:, 0]
        moving = np.hypot(motion[:, 0], motion[:, 1]) > HEAD_MIN_STEP_PX
        moving &= n_in_blob <= 1
        ref = np.where(moving, np.degrees(np.arctan2(motion[:, 1], motion[:, 0])), self.head)
        # a detection without a shape (a point) has no axis: it is the motion's direction
        # over the history (one noisy step's direction would be no better than a guess)
        span = est - self.pos_hist[:, -1]
        along = np.degrees(np.arctan2(span[:, 1], span[:, 0]))
        steady = np.hypot(span[:, 0], span[:, 1]) > HEAD_MIN_STEP_PX * self.HIST
        axis = np.where(np.isnan(axis), np.where(steady & moving, along, ref), axis)
        head = head_direction(axis, ref)
        has_shape = "skew" in blobs and "bend" in blobs
        if isolated.any() and has_shape:
            k = assigned[isolated]
            by_shape = shape_head(axis[isolated], np.asarray(blobs["skew"], float)[k])
            head[isolated] = np.where(np.isnan(by_shape), head[isolated], by_shape)
        # body bend in the head's frame; a merged fish's bend is not measured: no turn
        bend_out = np.full(n, np.nan)
        if has_shape:
            self.bend = np.zeros(n)
            if isolated.any():
                along = np.abs(wrap180(head[isolated] - axis[isolated])) <= 90.0
                bend = np.asarray(blobs["bend"], float)[assigned[isolated]]
                self.bend[isolated] = np.where(along, bend, -bend)
                bend_out[isolated] = self.bend[isolated]

        # ---- appearance: mean length / width of the fish's last APPEARANCE_WINDOW
        # isolated, single-sized blobs (a window, not a running mean: the state must
        # forget), else the video's single fish
        if isolated.any():
            k = assigned[isolated]
            single = barea[k] < 1.5 * self.area_ref
            idx = np.flatnonzero(isolated)[single]
            if idx.size:
                self.a_last[idx], self.b_last[idx] = major[idx], minor[idx]
                self.obs_ab[idx, 1:] = self.obs_ab[idx, :-1]
                self.obs_ab[idx, 0] = np.stack([major[idx], minor[idx]], axis=-1)
                self._areas.append(float(np.median(barea[k[single]])))
        seen = ~np.isnan(self.obs_ab[:, :, 0])
        cnt = seen.sum(axis=1)
        tot = np.where(seen[..., None], self.obs_ab, 0.0).sum(axis=1)
        ab = np.where(cnt[:, None] > 0, tot / np.maximum(cnt, 1)[:, None], self.ref_ab)
        self.a, self.b = ab[:, 0].copy(), ab[:, 1].copy()

        # ---- resample; isolated fish restart from their observation
        idx = systematic_resample(w, rng)
        self.pos = np.take_along_axis(self.pos, idx[..., None], axis=1)
        self.delta = np.take_along_axis(self.delta, idx, axis=1)
        flip = np.abs(wrap180(head - axis)) > 90.0  # particles carry the head direction
        self.delta = np.where(flip[:, None], wrap180(self.delta + 180.0), self.delta)
        if isolated.any():
            self.pos[restart] = est[restart, None, :]
            self.delta[isolated] = head[isolated, None]

        # ---- history
        self.pos_hist = np.concatenate([est[:, None, :], self.pos_hist[:, :-1]], axis=1)
        self.ang_hist = np.stack([head, self.ang_hist[:, 0]], axis=1)
        self.head = head
        self.coast_count = np.where(coasting, self.coast_count + 1, 0)
        # A fish coming out of a merge keeps its history (the steps estimated in the merge
        # predict better than none: synthetic 10 fish 1280 x 1024, 3 seeds, IDF1 0.826 ->
        # 0.888; FastTrack, 9 seeds, 0.909 -> 0.943), with more broad particles for a while.
        # A fish that coasted restarts its model.
        rejoined = isolated & (self.prev_n_in != 1) & (self.hist_len >= 1)
        self.since_rejoin = np.where(rejoined, 0, np.minimum(self.since_rejoin + 1, self.HIST))
        grown = np.minimum(self.hist_len + 1, self.HIST)  # capped: longer is no different
        self.hist_len = np.where(coasting, 0, grown)
        self.prev_n_in = n_in_blob
        return {
            "x": est[:, 0],
            "y": est[:, 1],
            "major": major,
            "minor": minor,
            "angle": head,
            "n_in_blob": n_in_blob,
            "coasting": coasting,
            "bend": bend_out,
        }


# ----------------------------------------------------------------------------- public API


def track(
    frames: Iterable[np.ndarray],
    n_fish: int,
    params: dict,
    rng: np.random.Generator,
    background: np.ndarray | None = None,
    n_frames: int | None = None,
    first_frame: int = 0,
    single: dict | None = None,
) -> pd.DataFrame:
    """Track ``n_fish`` fish through grey frames.

    Parameters
    ----------
    frames : iterable of ndarray, each (h, w) uint8, or FrameSource
        Frames in order; frame numbers count from ``first_frame``. A
        :class:`~zf3d.io.video.FrameSource` with a ``background`` is read and its blobs
        detected in a child process (``detect_process``), a few frames ahead.
    n_fish : int
        Number of fish; identities 0..n_fish-1.
    params : dict
        ``track2d`` parameters (missing keys take the defaults of config/schema.yaml).
    rng : numpy.random.Generator
        Source of every random draw.
    background : ndarray, shape (h, w), optional
        Background image. If None, all frames are read into memory; the background, the
        polarity (if "auto") and ``single`` come from ``background_frames`` evenly spaced
        frames (:func:`sample_model`).
    n_frames : int, optional
        Number of frames, for the progress bar only.
    first_frame : int
        The first frame's number in the video (a chunk of it): the output's frame numbers
        and the random draws (:class:`FishStreams`) count from it.
    single : dict, optional
        The video's single fish (:func:`single_fish`); see :class:`ParticleTracker`.

    Returns
    -------
    DataFrame
        ``frame, id, x, y, major, minor, angle, n_in_blob, coasting, bend``: positions (px),
        full axes (px), head direction (deg, (-180, 180]), fish assigned to the same blob
        (1 = isolated, 0 = coasting), whether the fish had no observation, and the body bend
        in the head's frame (rad, > 0 bent towards increasing angles; NaN unless the fish
        is alone in its blob). Exactly ``n_fish`` rows per frame from the first frame where
        the blobs can hold ``n_fish`` fish.

    Raises
    ------
    Zf3dError
        Bad parameters or frames, or no frame ever shows ``n_fish`` fish.
    """
    p = params_with_defaults(params)
    if background is None:
        frames = list(frames)
        if not frames:
            raise Zf3dError("track: no frames")
        n_frames = len(frames)
        pick = np.unique(np.linspace(0, n_frames - 1, min(p["background_frames"], n_frames)))
        p, background, single = sample_model(np.stack([frames[int(i)] for i in pick]), p, n_fish)
    tracker = ParticleTracker(n_fish, p, rng, single)
    pol = p["polarity"]
    # grey levels: the frame-by-frame contrast is then one saturating uint8 subtraction
    background = np.clip(np.rint(np.asarray(background, dtype=np.float32)), 0, 255).astype(np.uint8)

    def detect(t: int, frame: np.ndarray) -> tuple[np.ndarray, BlobTable]:
        nonlocal pol
        frame = np.asarray(frame)
        if frame.ndim != 2:
            raise Zf3dError(f"frame {t}: expected a grey image (height, width), got {frame.shape}")
        if pol == "auto":
            pol = polarity(frame, background)
            log.info("fish polarity: %s", pol)
        diff, labels, blobs, odd = detect_frame(
            frame, background, pol, p["threshold"], p["min_area_px"], MAX_FOREGROUND
        )
        if odd:  # a dropped (black), flashed or shaken frame, not fish: nothing observed
            odd_frames.append(t)
        if p["split_blobs"] and len(blobs):
            single = tracker.area_ref if tracker.initialised else float(np.median(blobs["area"]))
            labels, blobs = split_blobs(
                diff, labels, blobs, p["threshold"], SPLIT_AREA_RATIO * single, p["min_area_px"]
            )
        return labels, blobs

    def from_child(items) -> Iterator[tuple[np.ndarray, BlobTable]]:
        canvas = LabelCanvas()  # the filter keeps no frame's labels past its update
        for t, (packed, blobs, odd) in enumerate(items):
            if odd:
                odd_frames.append(t)
            yield canvas.rebuild(packed), blobs

    odd_frames: list[int] = []
    # Detection does not depend on the filter's state (unless blobs are split by the
    # filter's area estimate): it runs a few frames ahead while the filter works. Frames
    # of a video file are read and detected in a child process (no interpreter lock
    # shared with the filter); other frames in a thread.
    ahead = not p["split_blobs"] or tracker.single is not None
    if ahead and p["detect_process"] and isinstance(frames, FrameSource) and pol != "auto":
        args = (frames, background, pol, p["threshold"], p["min_area_px"], MAX_FOREGROUND)
        observations = from_child(prefetch_process(detect_frames, args, DETECT_AHEAD))
    else:
        observations = (detect(t, f) for t, f in enumerate(frames))
        if ahead:
            observations = prefetch(observations, DETECT_AHEAD)
    df = _run(tracker, observations, p, n_frames, first_frame)
    if odd_frames:
        log.warning(
            "%d frame(s) differ from the background almost everywhere and were treated as "
            "empty (the fish coast): %s",
            len(odd_frames),
            ", ".join(map(str, odd_frames[:10])) + (", ..." if len(odd_frames) > 10 else ""),
        )
    return df


def _run(
    tracker: ParticleTracker, observations, p: dict, n_frames: int | None, first_frame: int = 0
) -> pd.DataFrame:
    """Run the filter over ``(labels, blobs)`` per frame (numbered from ``first_frame``);
    backward pass; stitching."""
    cols: dict[str, list] = {c: [] for c in OUTPUT_COLUMNS}

    def emit(t: int, out: dict) -> None:
        cols["frame"].append(np.full(tracker.n, t))
        cols["id"].append(np.arange(tracker.n))
        for c in OUTPUT_COLUMNS[2:]:
            cols[c].append(np.asarray(out[c]))

    seen = 0
    fish_sized: list[int] = []  # per tracked frame: blobs of at least half a fish's area
    # Frames before the first one that shows n_fish fish (fish merged at the start) are
    # kept (as sparse labels) and tracked backwards from that frame afterwards, so they get
    # rows too.
    early: list[tuple[int, tuple]] = []
    backward: ParticleTracker | None = None
    for t, (labels, blobs) in enumerate(
        progress(observations, n_frames, "track2d", log), start=first_frame
    ):
        out = tracker.update(labels, blobs, t)
        seen += 1
        if tracker.initialised:
            area = np.asarray(blobs["area"]) if len(blobs) else np.zeros(0)
            fish_sized.append(int((area >= 0.5 * tracker.area_ref).sum()))
        if out is None:
            if len(early) < MAX_BACKWARD_FRAMES:
                ys, xs = np.nonzero(labels)
                early.append((t, (labels.shape, ys, xs, labels[ys, xs], blobs)))
            continue
        if early and backward is None:
            backward = copy.deepcopy(tracker)
        emit(t, out)
    if backward is not None:
        log.info("tracking the %d frames before initialisation backwards", len(early))
        for t, (shape, ys, xs, lv, blobs) in reversed(early):
            labels = np.zeros(shape, dtype=np.int32)
            labels[ys, xs] = lv
            emit(t, backward.update(labels, blobs, t))
    if not cols["frame"]:
        raise Zf3dError(
            f"track: no frame of {seen} showed {tracker.n} fish (blobs too few or too small); "
            "check n_fish, track2d.threshold, track2d.polarity and track2d.min_area_px"
        )
    check_fish_count(np.asarray(fish_sized), tracker.n)
    df = pd.DataFrame({c: np.concatenate(v) for c, v in cols.items()})
    df = df.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)
    df = df.astype({"frame": np.int64, "id": np.int64, "n_in_blob": np.int64, "coasting": bool})
    if p["stitch"]["enabled"]:
        df = stitching.stitch(df, p["stitch"])
    log.info(
        "tracked %d fish over %d frames (%.1f %% coasting rows)",
        tracker.n,
        df["frame"].nunique(),
        100.0 * df["coasting"].mean(),
    )
    return df


def check_fish_count(fish_sized: np.ndarray, n_fish: int, min_frames: int = 10) -> None:
    """Refuse a video that shows more fish than declared; warn if it never shows as many.

    Identities are never created beyond ``n_fish``, so with too few declared the surplus fish
    are silently left out, or take identities from the declared ones at every crossing.
    Merged fish make blobs fewer, never more: more fish-sized blobs than ``n_fish`` in most
    frames means more fish.

    Parameters
    ----------
    fish_sized : ndarray, shape (n_frames,), int
        Blobs of at least half the single-fish area, per tracked frame.
    n_fish : int
        The declared number of fish.
    min_frames : int
        Fewer tracked frames than this are too few to judge.

    Raises
    ------
    Zf3dError
        When the median frame holds more than ``n_fish`` fish-sized blobs.
    """
    fish_sized = np.asarray(fish_sized)
    if fish_sized.size < min_frames:
        return
    median = int(np.median(fish_sized))
    log.info(
        "fish-sized blobs per frame: median %d, max %d (fish: %d)",
        median,
        int(fish_sized.max()),
        n_fish,
    )
    if median > n_fish:
        frac = float(np.mean(fish_sized > n_fish))
        raise Zf3dError(
            f"{median} fish-sized blobs in the median frame ({100 * frac:.0f} % of "
            f"{fish_sized.size} frames show more than {n_fish}), but experiment.yaml says "
            f"fish: {n_fish}; set fish: {median} there if the video holds {median} fish"
        )
    most = int(fish_sized.max())
    if most < n_fish:
        # not an error: fish that never all swim apart, or hide, are possible
        log.warning(
            "at most %d fish-sized blobs in any of %d frames, fewer than fish: %d of "
            "experiment.yaml: %d identities never had a fish of their own and follow others "
            "or noise; set fish: %d there unless some fish stay merged or hidden all along",
            most,
            fish_sized.size,
            n_fish,
            n_fish - most,
            most,
        )


def detection_observations(
    det: pd.DataFrame, shape: tuple[int, int], size_px: float
) -> Iterator[tuple[np.ndarray, BlobTable]]:
    """External detections as the filter's observations: one labelled ellipse per detection.

    Each detection becomes a small blob (its ellipse if the table gives ``major, minor,
    angle``, else a disc of diameter ``size_px``; an ``occluded`` detection, standing for
    several fish, has twice the area). A pixel covered by several detections belongs to the
    one it is nearest to (in the ellipses' own normalised distance), so close detections
    stay separate blobs. The blobs decide which fish a detection belongs to (the weight of
    eq. (8), the fraction of a particle's ellipse on the blob); a fish alone on its
    detection then weighs its particles by a Gaussian point likelihood
    (``detection_sigma_px``, :class:`ParticleTracker` ``point_sigma``). A disc has no axis:
    its ``angle`` is NaN and the fish's heading comes from its motion.

    Parameters
    ----------
    det : DataFrame
        ``frame, x, y`` (px) and optionally ``major, minor`` (full axes, px), ``angle``
        (deg) and ``occluded`` (0/1). Frames 0..max(frame); frames without rows have no
        detections.
    shape : (int, int)
        Image height and width, px.
    size_px : float
        Diameter of a detection without a size, px.

    Yields
    ------
    labels : ndarray, shape (h, w), int32
    blobs : BlobTable
        As :func:`zf3d.detect.find_blobs`, with ``x, y`` the detected points.
    """
    h, w = shape
    has_shape = all(c in det for c in ("major", "minor", "angle"))
    by_frame = dict(tuple(det.groupby("frame")))
    n_frames = int(det["frame"].max()) + 1 if len(det) else 0
    for t in range(n_frames):
        g = by_frame.get(t)
        labels = np.zeros((h, w), dtype=np.int32)
        best = np.full((h, w), np.inf, dtype=np.float32)
        rows = []
        for r in [] if g is None else g.itertuples(index=False):
            x, y = float(r.x), float(r.y)
            if has_shape and np.isfinite([r.major, r.minor, r.angle]).all():
                a, b, ang = float(r.major), float(r.minor), float(r.angle)
            else:
                a, b, ang = size_px, size_px, np.nan  # a disc: no axis
            if getattr(r, "occluded", 0):
                a, b = a * np.sqrt(2.0), b * np.sqrt(2.0)
            half = 0.5 * max(a, b) + 1
            x0, x1 = max(int(x - half), 0), min(int(x + half) + 2, w)
            y0, y1 = max(int(y - half), 0), min(int(y + half) + 2, h)
            if x0 >= x1 or y0 >= y1:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1]
            th = np.radians(np.nan_to_num(ang))
            u = (np.cos(th) * (xx - x) + np.sin(th) * (yy - y)) / max(0.5 * a, 0.5)
            v = (-np.sin(th) * (xx - x) + np.cos(th) * (yy - y)) / max(0.5 * b, 0.5)
            d = u * u + v * v
            win = (d <= 1.0) & (d < best[y0:y1, x0:x1])
            best[y0:y1, x0:x1][win] = d[win]
            labels[y0:y1, x0:x1][win] = len(rows) + 1
            rows.append((x, y, a, b, ang))
        # a detection whose pixels all went to nearer ones is dropped; labels stay 1..k
        present = np.unique(labels[labels > 0])
        remap = np.zeros(len(rows) + 1, dtype=np.int32)
        remap[present] = np.arange(1, present.size + 1, dtype=np.int32)
        labels = remap[labels]
        blobs = blob_table(labels, int(present.size))
        if present.size:
            # the detected points and shapes, not the centroids of the drawn pixels; a
            # drawn ellipse has no head / tail asymmetry or bend to measure
            arr = np.asarray(rows, dtype=np.float64)[present - 1]
            blobs = blobs.replace(
                x=arr[:, 0],
                y=arr[:, 1],
                major=arr[:, 2],
                minor=arr[:, 3],
                angle=arr[:, 4],
                skew=np.nan,
                bend=np.nan,
            )
        yield labels, blobs


def track_detections(
    det: pd.DataFrame,
    n_fish: int,
    params: dict,
    shape: tuple[int, int] | None = None,
) -> pd.DataFrame:
    """Track ``n_fish`` fish through external detections (DeepLabCut, SLEAP, YOLO, ...).

    The same filter, joint assignment and stitching as for video, on the observations of
    :func:`detection_observations`; a fish alone on its detection is weighed by a Gaussian
    point likelihood of std ``detection_sigma_px`` and estimated by the particles' posterior
    mean (detections are noisy, blob centroids much less so); ``rng =
    default_rng(params["seed"])``.

    Parameters
    ----------
    det : DataFrame
        ``frame, x, y`` (px), optionally ``major, minor, angle, occluded``.
    n_fish : int
    params : dict
        ``track2d`` parameters; ``detection_size_px`` is the diameter of a point without a
        size.
    shape : (int, int), optional
        Image height and width, px; default: the detections' extent plus a margin.

    Returns
    -------
    DataFrame
        As :func:`track`.
    """
    p = params_with_defaults(params)
    if len(det) == 0:
        raise Zf3dError("track_detections: the detections table is empty")
    if shape is None:
        margin = 2 * p["detection_size_px"]
        shape = (
            int(np.ceil(det["y"].max() + margin)),
            int(np.ceil(det["x"].max() + margin)),
        )
        if max(shape) > MAX_IMAGE_PX:
            # the label image per frame would be this large: a unit or column mix-up
            raise Zf3dError(
                f"detections reach x = {det['x'].max():g}, y = {det['y'].max():g} px, beyond "
                f"any camera image ({MAX_IMAGE_PX} px); give x, y in px of the view's image"
            )
    rng = np.random.default_rng(int(p["seed"]))
    tracker = ParticleTracker(n_fish, p, rng, point_sigma=p["detection_sigma_px"])
    obs = detection_observations(det, shape, float(p["detection_size_px"]))
    return _run(tracker, obs, p, int(det["frame"].max()) + 1)


def unlinked_detections(det: pd.DataFrame) -> pd.DataFrame:
    """External detections as 2D candidates without identities.

    Parameters
    ----------
    det : DataFrame
        ``frame, x, y`` (px) and optionally ``major, minor, angle`` (px, px, deg) and
        ``occluded`` (1 where the detection stands for overlapping fish).

    Returns
    -------
    DataFrame
        The columns of :func:`track` with ``id = -1`` (not linked in 2D: the 3D linker gives
        the identities), ``n_in_blob`` 2 for occluded detections else 1, ``coasting`` False.
    """
    n = len(det)
    out = pd.DataFrame(
        {
            "frame": det["frame"].to_numpy(np.int64),
            "id": np.full(n, -1, np.int64),
            "x": det["x"].to_numpy(float),
            "y": det["y"].to_numpy(float),
            "major": det["major"].to_numpy(float) if "major" in det else np.full(n, np.nan),
            "minor": det["minor"].to_numpy(float) if "minor" in det else np.full(n, np.nan),
            "angle": det["angle"].to_numpy(float) if "angle" in det else np.full(n, np.nan),
            "n_in_blob": np.where(det["occluded"] > 0, 2, 1)
            if "occluded" in det
            else np.ones(n, int),
            "coasting": np.zeros(n, bool),
            "bend": np.full(n, np.nan),
        }
    )
    return out.sort_values("frame", kind="stable").reset_index(drop=True)


def track_source(source, n_fish: int, params: dict) -> pd.DataFrame:
    """Track a :class:`zf3d.io.video.FrameSource`.

    The background is the median of ``source.sample(background_frames)``, the polarity (if
    "auto") is decided on the same sample, and ``rng = default_rng(params["seed"])``.

    With ``fit_motion`` the video is tracked twice: the motion parameters (sigma_v, the
    turning sigmas and d) are fitted to the first pass's confident segments and used for
    the second (:func:`_track_fitted`).

    With ``chunk_frames > 0`` a video longer than that is tracked in chunks of
    ``chunk_frames`` (overlapping by ``chunk_overlap`` frames), ``workers`` at a time in
    separate processes; the chunks are joined in their overlaps
    (:func:`zf3d.stitch.join_chunks`) and stitched once over the whole video. Memory then
    grows with the chunk, not with the video, and the wall time divides by the workers. A
    chunk's filter starts afresh and converges to the unchunked run's state in the overlap
    (see :class:`ParticleTracker`), so where it does the joined table equals the unchunked
    one.

    Returns
    -------
    DataFrame
        As :func:`track`.
    """
    p = params_with_defaults(params)
    if p["fit_motion"]:
        return _track_fitted(source, n_fish, p)
    p, background, single = _source_background(source, p, n_fish)
    n = len(source)
    spans = chunk_spans(n, int(p["chunk_frames"]), int(p["chunk_overlap"]))
    if len(spans) == 1:
        rng = np.random.default_rng(int(p["seed"]))
        return track(source, n_fish, p, rng, background, n, single=single)
    jobs = [_chunk_job(source, spans, k, n_fish, p, background, single) for k in range(len(spans))]
    log.info(
        "%s: %d frames in %d chunks of about %d frames, %d worker(s)",
        source.path,
        n,
        len(jobs),
        int(p["chunk_frames"]),
        int(p["workers"]),
    )
    if int(p["workers"]) > 1:
        with ProcessPoolExecutor(max_workers=int(p["workers"])) as pool:
            tables = list(pool.map(_track_chunk, jobs))
    else:
        tables = [_track_chunk(j) for j in jobs]
    return join_chunk_tables(tables, p)


def chunk_spans(
    n_frames: int, chunk_frames: int, overlap: int = DEFAULTS["chunk_overlap"]
) -> list[tuple[int, int]]:
    """The frame spans ``(start, stop)`` of a video tracked in chunks.

    Chunks start every ``chunk_frames`` frames and run ``overlap`` frames into the next
    one; a short tail joins the last chunk. ``chunk_frames`` 0, or a video not longer than
    one chunk and its overlap, is one span.
    """
    if chunk_frames <= 0 or n_frames <= chunk_frames + overlap:
        return [(0, n_frames)]
    # a chunk starts only where the previous one (with its overlap) does not reach the end
    starts = [s for s in range(0, n_frames, chunk_frames) if s == 0 or s + overlap < n_frames]
    if n_frames - starts[-1] < chunk_frames // 2:  # no short tail: the last chunk runs on
        starts.pop()
    last = len(starts) - 1
    return [
        (s, n_frames if k == last else min(s + chunk_frames + overlap, n_frames))
        for k, s in enumerate(starts)
    ]


def track_source_chunk(source, n_fish: int, params: dict, k: int) -> pd.DataFrame:
    """Chunk ``k`` of :func:`chunk_spans` of a source, as :func:`track_source` tracks it.

    For a cluster: each chunk is its own job, and :func:`join_chunk_tables` of all the
    chunks' tables equals :func:`track_source` with the same ``chunk_frames``.

    Returns
    -------
    DataFrame
        As :func:`track`, with the video's frame numbers, not stitched.
    """
    p = params_with_defaults(params)
    if p["fit_motion"]:
        raise Zf3dError("track2d.fit_motion needs the whole video: not with chunk jobs")
    p, background, single = _source_background(source, p, n_fish)
    spans = chunk_spans(len(source), int(p["chunk_frames"]), int(p["chunk_overlap"]))
    if not 0 <= k < len(spans):
        raise Zf3dError(f"{source.path}: no chunk {k}; the video has {len(spans)} chunk(s)")
    return _track_chunk(_chunk_job(source, spans, k, n_fish, p, background, single))


def join_chunk_tables(tables: list[pd.DataFrame], params: dict) -> pd.DataFrame:
    """Join the chunks' tables in their overlaps, then stitch once over the whole video."""
    p = params_with_defaults(params)
    df = stitching.join_chunks(tables)
    if p["stitch"]["enabled"]:
        df = stitching.stitch(df, p["stitch"])
    return df


def sample_model(sample: np.ndarray, p: dict, n_fish: int) -> tuple[dict, np.ndarray, float | None]:
    """What a video's sample of frames tells before tracking.

    Parameters
    ----------
    sample : ndarray, shape (k, h, w), uint8
        Frames spread over the video.
    p : dict
        ``track2d`` parameters (defaults applied).
    n_fish : int

    Returns
    -------
    p : dict
        ``p`` with ``polarity`` decided if it was "auto".
    background : ndarray, shape (h, w), float32
        Median of the sample (:func:`zf3d.detect.estimate_background`).
    single : dict or None
        The single fish (:func:`single_fish` of the sample's blobs).
    """
    background = estimate_background(sample)
    if p["polarity"] == "auto":
        p = {**p, "polarity": polarity(sample, background)}
    bg8 = np.clip(np.rint(background), 0, 255).astype(np.uint8)
    tables = []
    for frame in sample:
        mask = mask_from_contrast(contrast(frame, bg8, p["polarity"]), p["threshold"])
        if np.count_nonzero(mask) <= MAX_FOREGROUND * mask.size:
            tables.append(find_blobs(mask, p["min_area_px"])[1])
    return p, background, single_fish(tables, n_fish)


def _source_background(source, p: dict, n_fish: int) -> tuple[dict, np.ndarray, float | None]:
    """:func:`sample_model` of a source's sample; a blank video is an error."""
    sample = source.sample(int(p["background_frames"]))
    lo, hi = int(sample.min()), int(sample.max())
    if hi - lo < BLANK_RANGE:
        raise Zf3dError(
            f"{source.path}: blank video: every sampled frame is uniform (grey levels "
            f"{lo}-{hi} in {len(sample)} frames); check the recording (lens cap, exposure)"
        )
    auto = p["polarity"] == "auto"
    p, background, single = sample_model(sample, p, n_fish)
    if auto:
        log.info("%s: fish polarity %s", source.path, p["polarity"])
    log.info(
        "%s: single fish %s (from %d sampled frames)",
        source.path,
        "unknown"
        if single is None
        else "area {area:.0f} px, major {major:.1f} px, minor {minor:.1f} px".format(**single),
        len(sample),
    )
    return p, background, single


def _chunk_job(source, spans, k: int, n_fish: int, p: dict, background, single) -> tuple:
    # Every chunk has the run's seed: the draws are keyed by frame and fish state
    # (FishStreams), so a chunk converges to the unchunked run. No stitching here: that
    # runs once on the joined table.
    chunk_p = {**p, "stitch": {**p["stitch"], "enabled": False}}
    if int(p["workers"]) > 1:
        # chunks tracked side by side already take the cores: no detection process each
        # (short videos, 2 workers: ratio to decoding 0.18 -> 0.15 with them)
        chunk_p["detect_process"] = False
    start, stop = spans[k]
    return (source, start, stop, n_fish, chunk_p, background, single)


def _track_fitted(source, n_fish: int, p: dict) -> pd.DataFrame:
    """Two passes: track with the given motion parameters, fit them to the confident
    segments of that result (:func:`zf3d.motion.fit_motion`, section 4.1), track again."""
    from zf3d import motion  # motion imports this module

    first = track_source(source, n_fish, {**p, "fit_motion": False})
    try:
        fit = motion.fit_motion(first)
    except Zf3dError as err:
        log.warning("%s: motion fit failed (%s); keeping the first pass", source.path, err)
        return first
    fitted = motion.motion_params(fit)
    # Pooled parameters: per-fish fits (fit["per_fish"], usable through track2d.per_fish)
    # cost identities on the synthetic 5 fish (4 seeds, stitched IDF1 0.996 -> 0.994,
    # switches 1.0 -> 6.5), whose fish share one motion model.
    log.info("%s: motion parameters fitted on the first pass: %s", source.path, fitted)
    return track_source(source, n_fish, {**p, **fitted, "fit_motion": False})


def _track_chunk(job: tuple) -> pd.DataFrame:
    """Track frames ``start .. stop - 1`` of a source (one chunk; runs in a worker process;
    a :class:`~zf3d.io.video.FrameSource` pickles as its path and frame window)."""
    src, start, stop, n_fish, p, background, single = job
    rng = np.random.default_rng(int(p["seed"]))
    df = track(
        src.window(start, stop),
        n_fish,
        p,
        rng,
        background=background,
        n_frames=stop - start,
        first_frame=start,
        single=single,
    )
    log.info("%s: chunk of frames %d-%d tracked", src.path, start, stop - 1)
    return df
