"""The 3D particle filter (zf3d.track3d): projection, weights, identities, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.synth import TANK_MM, scene_cameras
from zf3d.track2d import unit_disc_points
from zf3d.track3d import (
    ParticleFilter3D,
    body_ellipses,
    body_sizes,
    coverage,
    linked_points,
    track_labels,
    view_ids,
)

LENGTH, WIDTH = 33.0, 5.0  # mm


def _pinhole(f=900.0, size=(640, 512)) -> Camera:
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1.0]])
    return Camera("top", K, np.zeros(5), np.eye(3), np.zeros(3), size)


def test_body_ellipses_of_a_fish_across_the_view():
    cam = _pinhole()
    pos = np.array([[[10.0, -5.0, 600.0]]])
    heading = np.array([[[1.0, 0.0, 0.0]]])
    c, major, minor, angle = body_ellipses(cam, pos, heading, [LENGTH], [WIDTH])
    np.testing.assert_allclose(c[0, 0], cam.project(pos[0])[0])
    np.testing.assert_allclose(major, [900.0 * LENGTH / 600.0], rtol=1e-9)
    np.testing.assert_allclose(minor, [900.0 * WIDTH / np.linalg.norm(pos[0, 0])], rtol=1e-9)
    assert abs(angle[0, 0]) < 1e-9
    # seen end-on the body is no longer than it is wide
    _, major, minor, _ = body_ellipses(cam, pos, np.array([[[0.0, 0.0, 1.0]]]), [LENGTH], [WIDTH])
    assert major[0] == pytest.approx(minor[0])


def _labels_with(ellipses, size=(640, 512)):
    """A label image with filled ellipses ``(cx, cy, major, minor, angle_deg)``, one blob each."""
    mask = np.zeros(size[::-1], np.uint8)
    for cx, cy, a, b, ang in ellipses:
        cv2.ellipse(mask, ((cx, cy), (a, b), ang), 1, -1)
    _, lab = cv2.connectedComponents(mask)
    return lab.astype(np.int32)


def test_coverage_against_a_pixel_count():
    unit = unit_disc_points(48)
    lab = _labels_with([(200.0, 150.0, 50.0, 8.0, 30.0)])
    centre = np.array([[[200.0, 150.0], [200.0, 154.0], [260.0, 150.0]]])
    angle = np.array([[30.0, 30.0, 30.0]])
    none = (np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    alone = np.array([-1])
    share, own = coverage(lab, centre, np.array([50.0]), np.array([8.0]), angle, unit, none, alone)
    # brute force: the same sample points, rounded to pixels, looked up one by one
    th = np.radians(30.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pts = (unit * [25.0, 4.0]) @ rot.T
    for k in range(3):
        xy = np.floor(centre[0, k] + pts + 0.5).astype(int)
        expect = np.mean(lab[xy[:, 1], xy[:, 0]] > 0)
        assert share[0, k] == pytest.approx(expect, abs=1.5 / len(unit))
    assert share[0, 0] > 0.95 and share[0, 2] == 0.0
    np.testing.assert_array_equal(share, own)  # no other fish: nothing is shared
    # another fish's ellipse on the same pixels: each point counts half, none is its own
    other = (np.array([[200.0, 150.0]]), [np.cos(th)], [np.sin(th)], [25.0], [4.0])
    share2, own2 = coverage(lab, centre[:, :1], np.array([50.0]), np.array([8.0]), angle[:, :1],
                            unit, other, alone)  # fmt: skip
    # ... unless that ellipse is the fish's own
    share3, own3 = coverage(lab, centre[:, :1], np.array([50.0]), np.array([8.0]), angle[:, :1],
                            unit, other, np.array([0]))  # fmt: skip
    np.testing.assert_array_equal(share3, share[:, :1])
    np.testing.assert_array_equal(own3, share[:, :1])
    assert share2[0, 0] == pytest.approx(0.5 * share[0, 0], abs=0.03)
    assert own2[0, 0] < 0.05


def _scene(frames=60):
    """Two fish that meet one above the other in the top view and turn back.

    In the top view (x, y of the tank) they swim towards each other along x at one y,
    overlap for 10 frames and each returns the way it came: a constant-velocity guess
    would exchange them. They are 20 mm apart in depth, which the front view sees.
    Returns the cameras, the true 3D centres (frames, 2, 3) and the body directions.
    """
    group, R_tank, t_tank = scene_cameras((640, 512))
    tx, ty, tz = TANK_MM
    x = np.concatenate([np.linspace(-25, 0, 25), np.zeros(10), np.linspace(0, -25, 25)])
    x = x[:frames]
    tank = np.zeros((frames, 2, 3))
    mid_y, mid_z = np.full(frames, ty / 2), np.full(frames, tz / 2)
    tank[:, 0] = np.column_stack([tx / 2 + x - 1.0, mid_y, mid_z - 10])
    tank[:, 1] = np.column_stack([tx / 2 - x + 1.0, mid_y, mid_z + 10])
    world = tank @ R_tank.T + t_tank
    heading = np.broadcast_to(R_tank @ np.array([1.0, 0.0, 0.0]), (frames, 2, 3))
    return group, world, heading


def _render(group, world, heading):
    """Per frame, every view's label image, drawn from the fish bodies."""
    out = []
    for f in range(len(world)):
        labels = []
        for cam in group.cameras:
            c, major, minor, angle = body_ellipses(
                cam, world[f][:, None], heading[f][:, None], [LENGTH] * 2, [WIDTH] * 2
            )
            labels.append(
                _labels_with([(*c[i, 0], major[i], minor[i], angle[i, 0]) for i in range(2)])
            )
        out.append(labels)
    return out


def test_the_other_view_keeps_the_identities_where_one_view_merges():
    group, world, heading = _scene()
    top = group.cameras[0].project(world.reshape(-1, 3)).reshape(world.shape[0], 2, 2)
    front = group.cameras[1].project(world.reshape(-1, 3)).reshape(world.shape[0], 2, 2)
    assert np.linalg.norm(top[:, 0] - top[:, 1], axis=1).min() < 6.0  # one above the other
    assert np.linalg.norm(front[:, 0] - front[:, 1], axis=1).min() > 20.0  # apart
    frames = _render(group, world, heading)
    vel = world[1] - world[0]
    out = track_labels(
        group, frames, world[0], vel, [LENGTH] * 2, [WIDTH] * 2, {"particles": 300},
        np.random.default_rng(0),
    )  # fmt: skip
    est = out.sort_values(["frame", "id"])[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
    err = np.linalg.norm(est - world, axis=-1)
    swapped = np.linalg.norm(est - world[:, ::-1], axis=-1)
    assert (err < swapped).all()  # every frame, each track nearer its own fish
    assert err.max() < 5.0, err.max()  # the fish are 20 mm apart
    assert np.median(err) < 1.0
    # and the same seed gives the same tracks
    again = track_labels(
        group, frames, world[0], vel, [LENGTH] * 2, [WIDTH] * 2, {"particles": 300},
        np.random.default_rng(0),
    )  # fmt: skip
    np.testing.assert_array_equal(out.to_numpy(), again.to_numpy())
    # with the front view blank the top view alone does not hold them
    blind = [[lab[0], np.zeros_like(lab[1])] for lab in frames]
    alone = track_labels(
        group, blind, world[0], vel, [LENGTH] * 2, [WIDTH] * 2, {"particles": 300},
        np.random.default_rng(0),
    )  # fmt: skip
    est = alone.sort_values(["frame", "id"])[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
    assert np.linalg.norm(est - world, axis=-1).max() > 20.0


def test_a_lost_fish_restarts_on_the_foreground_no_fish_covers():
    group, world, heading = _scene(20)
    frames = _render(group, world, heading)
    start = world[0].copy()
    start[1] += [40.0, 0.0, 0.0]  # fish 1 starts far from its body: no foreground there
    out = track_labels(
        group, frames, start, np.zeros((2, 3)), [LENGTH] * 2, [WIDTH] * 2,
        {"particles": 200, "lost_frames": 3}, np.random.default_rng(1),
    )  # fmt: skip
    est = out.sort_values(["frame", "id"])[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
    err = np.linalg.norm(est - world, axis=-1)
    assert err[0, 1] > 30.0
    assert err[-5:, 1].max() < 3.0  # re-started on its own body
    assert err[:, 0].max() < 3.0  # the other fish kept


def test_a_fish_not_seen_at_the_start_starts_on_free_foreground():
    group, world, heading = _scene(20)
    frames = _render(group, world, heading)
    start = world[0].copy()
    start[1] = np.nan  # the linked tracks had no fish 1 at frame 0
    vel = np.where(np.isnan(start), np.nan, 0.0)
    out = track_labels(
        group, frames, start, vel, [LENGTH] * 2, [WIDTH] * 2, {"particles": 200},
        np.random.default_rng(2),
    )  # fmt: skip
    one = out[out["id"] == 1].sort_values("frame")
    assert one["frame"].iloc[0] == 0  # started at once: its foreground is nobody's
    err = np.linalg.norm(one[["x", "y", "z"]].to_numpy() - world[one["frame"], 1], axis=1)
    assert err.max() < 3.0
    # the first row of every fish is a (re-)start: the smoother cuts its track there
    first = out.groupby("id")["frame"].transform("min") == out["frame"]
    np.testing.assert_array_equal(out["restart"].to_numpy(), first.to_numpy())
    # the spread: a positive-definite covariance per row, of the order of the error
    cov = out[["cov_xx", "cov_yy", "cov_zz"]].to_numpy()
    assert (cov > 0).all() and np.sqrt(np.median(cov)) < 3.0
    assert (out["n_views"] == 2).all()


def test_view_ids_match_the_2d_tracks_the_3d_fish_project_onto():
    group, world, _ = _scene(3)
    t3 = pd.DataFrame(
        [(f, i, *world[f, i]) for f in range(3) for i in range(2)],
        columns=["frame", "id", "x", "y", "z"],
    )
    tracks2d = {}
    for cam in group.cameras:
        uv = cam.project(world.reshape(-1, 3)).reshape(3, 2, 2)
        rows = [(f, 7 - i, *uv[f, i]) for f in range(3) for i in range(2)]  # 2D ids 7, 6
        rows.append((2, 9, 0.0, 0.0))  # a 2D track far from every 3D fish
        tracks2d[cam.name] = pd.DataFrame(rows, columns=["frame", "id", "x", "y"])
    tracks2d[group.names[1]] = tracks2d[group.names[1]].query("frame != 1")  # none there
    out = view_ids(group, t3, tracks2d, gate_px=10.0)
    np.testing.assert_array_equal(out[f"id_{group.names[0]}"], 7 - out["id"])
    front = out[f"id_{group.names[1]}"].to_numpy()
    np.testing.assert_array_equal(front, np.where(out["frame"] == 1, -1, 7 - out["id"]))


def test_the_motion_model_moments_match_its_parameters():
    group, world, _ = _scene(2)
    P, sa, share, kick = 20000, 0.05, 0.3, 1.5
    vel = np.array([[2.0, 0.0, 0.0]])
    params = {"particles": P, "sigma_a_mm": sa, "burst_share": share, "burst_mm": kick}
    pf = ParticleFilter3D(group, world[0, :1], vel, [33], [5], params, np.random.default_rng(3))
    pf.hd[:] = [1.0, 0.0, 0.0]  # the body along the motion
    pf._predict()
    dv = pf.vel[0] - vel[0]
    # across the body: the white-noise acceleration alone
    assert np.std(dv[:, 1:]) == pytest.approx(sa, rel=0.03)
    # along it: a share of the particles kicked forward by |N(0, burst_mm)|
    along = dv[:, 0]
    assert np.mean(along > 4 * sa) == pytest.approx(share * 0.9, abs=0.03)  # |N| > 0.2
    assert np.mean(along) == pytest.approx(share * kick * np.sqrt(2 / np.pi), rel=0.05)
    assert (along > -5 * sa).all()  # never backwards
    # heading noise: the body direction's random walk
    params = {"particles": P, "sigma_heading_rad": 0.1}
    pf2 = ParticleFilter3D(group, world[0, :1], vel, [33], [5], params, np.random.default_rng(4))
    pf2.hd[:] = [1.0, 0.0, 0.0]
    pf2._predict()
    # the turn is the 2D noise across the body: Rayleigh, median sigma sqrt(2 ln 2)
    turn = np.arccos(np.clip(pf2.hd[0, :, 0], -1, 1))
    assert np.median(turn) == pytest.approx(0.1 * np.sqrt(2 * np.log(2)), rel=0.05)


def test_body_sizes_of_a_short_recording_from_the_scale_at_depth():
    group, world, _ = _scene(12)  # too few rows for fuse3d.body_lengths' steadiness test
    rows3, rows2 = [], {v: [] for v in group.names}
    for f in range(len(world)):
        for i in range(2):
            rows3.append((f, i, *world[f, i], *(10 + i for _ in group.names)))
            for cam in group.cameras:
                k = cam.K[0, 0] / np.linalg.norm(world[f, i] - cam.center)  # px per mm
                rows2[cam.name].append((f, 10 + i, 0.0, 0.0, (30 + 4 * i) * k, 5 * k, 1))
    fused = pd.DataFrame(
        rows3, columns=["frame", "id", "x", "y", "z"] + [f"id_{v}" for v in group.names]
    )
    cols = ["frame", "id", "x", "y", "major", "minor", "n_in_blob"]
    tracks2d = {v: pd.DataFrame(r, columns=cols) for v, r in rows2.items()}
    length, width = body_sizes(group, fused, tracks2d, 3, 30.0)
    # fish 2 is in no table: the others' median
    np.testing.assert_allclose(length, [30.0, 34.0, 32.0], rtol=1e-6)
    np.testing.assert_allclose(width, length * np.median([5 / 30, 5 / 34] * len(world)))
    for t in tracks2d.values():
        t["n_in_blob"] = 2  # never alone: no size to start from
    with pytest.raises(Zf3dError, match="alone"):
        body_sizes(group, fused, tracks2d, 3, 30.0)


def test_bad_input_is_an_error():
    group, world, heading = _scene(2)
    rng = np.random.default_rng(0)
    with pytest.raises(Zf3dError, match="shape"):
        ParticleFilter3D(group, world[0, :, :2], np.zeros((2, 3)), [33, 33], [5, 5], {}, rng)
    with pytest.raises(Zf3dError, match="velocities"):
        ParticleFilter3D(group, world[0], np.zeros((3, 3)), [33, 33], [5, 5], {}, rng)
    half = world[0].copy()
    half[1, 0] = np.nan  # a start row is all NaN (not seen) or finite
    with pytest.raises(Zf3dError, match="NaN"):
        ParticleFilter3D(group, half, np.zeros((2, 3)), [33, 33], [5, 5], {}, rng)
    with pytest.raises(Zf3dError, match="lengths"):
        ParticleFilter3D(group, world[0], np.zeros((2, 3)), [33, 0], [5, 5], {}, rng)
    pf = ParticleFilter3D(group, world[0], np.zeros((2, 3)), [33, 33], [5, 5], {}, rng)
    with pytest.raises(Zf3dError, match="label images"):
        pf.step([np.zeros((512, 640), np.int32)])
    assert isinstance(group, CameraGroup)


def _burst_scene(frames=30):
    """Fish 0 swims at 0.5 mm/frame along x and bursts to 2.5 mm/frame at frame 10; fish 1
    rests 40 mm away. Returns the cameras, the centres (frames, 2, 3), the directions."""
    group, R_tank, t_tank = scene_cameras((640, 512))
    tx, ty, tz = TANK_MM
    speed = np.where(np.arange(frames) < 10, 0.5, 2.5)
    x = np.cumsum(speed) - 60.0
    tank = np.zeros((frames, 2, 3))
    tank[:, 0] = np.column_stack([tx / 2 + x, np.full(frames, ty / 2), np.full(frames, tz / 2)])
    tank[:, 1] = [tx / 2 - 20.0, ty / 2 + 40.0, tz / 2]
    world = tank @ R_tank.T + t_tank
    heading = np.broadcast_to(R_tank @ np.array([1.0, 0.0, 0.0]), (frames, 2, 3))
    return group, world, heading


def test_linked_points_pull_the_particles_onto_a_fish_they_lag_behind():
    group, world, heading = _burst_scene()
    frames = _render(group, world, heading)
    vel = world[1] - world[0]
    points = {f: world[f] for f in range(len(world))}  # measured positions, no identities

    def run(params, pts, seed):
        out = track_labels(
            group, frames, world[0], vel, [LENGTH] * 2, [WIDTH] * 2,
            {"particles": 300, **params}, np.random.default_rng(seed), points=pts,
        )  # fmt: skip
        est = out.sort_values(["frame", "id"])[["x", "y", "z"]].to_numpy().reshape(-1, 2, 3)
        return np.linalg.norm(est - world, axis=-1)[:, 0]

    # over three filter seeds (one run's lag varies by a factor of 2)
    alone = np.mean([run({"link_weight": 0.0}, points, s) for s in range(3)], axis=0)
    pulled = np.mean([run({"link_weight": 0.5}, points, s) for s in range(3)], axis=0)
    # the burst: the images alone lag behind it, the measured positions pull the filter on
    assert pulled[10:20].mean() < 0.6 * alone[10:20].mean(), (pulled[10:20], alone[10:20])
    assert alone.max() > 2.0 and pulled.max() < 0.8 * alone.max()
    np.testing.assert_array_equal(run({"link_weight": 0.0}, points, 0), run({}, None, 0))


def test_linked_points_are_the_measured_rows_alone_in_some_view():
    fused = pd.DataFrame(
        {
            "frame": [0, 0, 0, 1],
            "x": [1.0, 2.0, 3.0, 4.0], "y": 0.0, "z": 0.0,
            "n_views": [2, 2, 1, 2],  # row 2: one view only (a ray, not a point)
            "id_top": [0, 1, 2, 0],
            "id_front": [5, 6, 7, -1],
        }
    )  # fmt: skip
    tracks2d = {
        # frame 0: fish 0 alone in the top view; fish 1 merged in both views
        "top": pd.DataFrame({"frame": [0, 0, 0, 1], "id": [0, 1, 2, 0], "n_in_blob": [1, 2, 1, 2]}),
        "front": pd.DataFrame({"frame": [0, 0, 0], "id": [5, 6, 7], "n_in_blob": [2, 2, 1]}),
    }
    pts = linked_points(fused, tracks2d)
    assert list(pts) == [0]  # frame 1's fish is merged in the top view and unseen in the front
    np.testing.assert_array_equal(pts[0], [[1.0, 0.0, 0.0]])
