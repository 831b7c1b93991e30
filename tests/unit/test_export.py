"""Exports: Parquet round trips with units, kinematics, summary, movement netCDF."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from zf3d.errors import Zf3dError
from zf3d.export import (
    export_paths,
    kinematics,
    summarize,
    track_table,
    trajectory_figure,
    write_exports,
)
from zf3d.io.movement import read_netcdf, to_movement_dataset
from zf3d.io.parquet import read_parquet

FPS = 30.0
META3D = {
    "frame": "camera:top",
    "frame_description": "origin at the optical centre of camera 'top'",
    "units": {"x,y,z": "mm", "vx,vy,vz": "mm/s", "sigma_mm": "mm", "reproj_px": "px"},
    "views": ["top", "front"],
}


def _circle(n=120, r=50.0, omega=0.5, fid=0, z=None, analytic_velocity=False):
    """A fish on a circle of radius r (units) at angular velocity omega (rad/s)."""
    t = np.arange(n) / FPS
    df = pd.DataFrame(
        {
            "frame": np.arange(n),
            "id": fid,
            "x": 100 + r * np.cos(omega * t),
            "y": 100 + r * np.sin(omega * t),
        }
    )
    if z is not None:
        df["z"] = z
    if analytic_velocity:
        df["vx"] = -r * omega * np.sin(omega * t)
        df["vy"] = r * omega * np.cos(omega * t)
        if z is not None:
            df["vz"] = 0.0
    return df


def _tracks3d(n=40):
    parts = []
    for fid in range(3):
        d = _circle(
            n,
            r=30 + 10 * fid,
            omega=0.4 + 0.1 * fid,
            fid=fid,
            z=600.0 + fid,
            analytic_velocity=True,
        )
        d["sigma_mm"] = 0.4
        d = d.assign(cov_xx=0.16, cov_xy=0.01, cov_xz=0.0, cov_yy=0.16, cov_yz=0.0, cov_zz=0.9)
        d["n_views"] = 2
        d["reproj_px"] = 0.3
        d["id_top"] = fid
        d["id_front"] = (fid + 1) % 3
        parts.append(d)
    t = pd.concat(parts, ignore_index=True)
    t.loc[(t["id"] == 1) & t["frame"].between(10, 14), ["n_views", "reproj_px"]] = [0, np.nan]
    t = t[~((t["id"] == 2) & t["frame"].between(20, 24))]  # a gap: no rows at all
    return t.sort_values(["frame", "id"]).reset_index(drop=True)


def _tracks2d(n=40):
    parts = []
    for fid in range(2):
        d = _circle(n, r=80.0, omega=0.6, fid=fid)
        d["major"], d["minor"], d["angle"] = 40.0, 8.0, 10.0
        d["n_in_blob"] = 1
        d["coasting"] = False
        parts.append(d)
    t = pd.concat(parts, ignore_index=True)
    t.loc[(t["id"] == 0) & t["frame"].between(5, 7), ["coasting", "n_in_blob"]] = [True, 2]
    return t.sort_values(["frame", "id"]).reset_index(drop=True)


# --- Parquet --------------------------------------------------------------------------


def test_tracks3d_parquet_round_trip_with_units(tmp_path):
    import pyarrow.parquet as pq

    tracks = _tracks3d()
    written = write_exports(tracks, tmp_path, "tracks3d", FPS, META3D, n_frames=50)
    paths = export_paths(tmp_path, "tracks3d")
    assert written == list(paths.values()) and all(p.is_file() for p in written)
    assert paths["parquet"] == tmp_path / "tracks3d.parquet"
    assert not list(tmp_path.glob(".*")), "no temporary files left behind"

    back = pd.read_parquet(paths["parquet"])  # plain pandas reads it
    expected, source = track_table(tracks, FPS, ["x", "y", "z"])
    assert source == "columns"
    pd.testing.assert_frame_equal(back, expected)
    assert list(back.columns) == [
        "frame", "time_s", "id", "x", "y", "z", "vx", "vy", "vz",
        "sigma_mm", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz",
        "n_views", "reproj_px", "id_top", "id_front", "observed",
    ]  # fmt: skip
    assert len(back) == len(tracks)
    # the stage's velocity is kept, not recomputed
    merged = back.merge(tracks, on=["frame", "id"], suffixes=("", "_in"))
    np.testing.assert_array_equal(merged["vx"], merged["vx_in"])
    np.testing.assert_allclose(back["time_s"], back["frame"] / FPS)
    bridged = (back["id"] == 1) & back["frame"].between(10, 14)
    assert not back.loc[bridged, "observed"].any() and back.loc[~bridged, "observed"].all()

    df, units, meta = read_parquet(paths["parquet"])
    assert units["x"] == units["z"] == "mm" and units["vy"] == "mm/s"
    assert units["time_s"] == "s" and units["sigma_mm"] == "mm" and units["reproj_px"] == "px"
    assert meta["kind"] == "tracks3d" and meta["fps"] == FPS and meta["frame"] == "camera:top"
    assert meta["source_meta"]["views"] == ["top", "front"]
    field = pq.read_schema(paths["parquet"]).field("vz")
    assert field.metadata[b"unit"] == b"mm/s"


def test_tracks2d_parquet_round_trip_finite_difference_velocity(tmp_path):
    tracks = _tracks2d()
    write_exports(tracks, tmp_path, "tracks2d/top", FPS)
    paths = export_paths(tmp_path, "tracks2d/top")
    assert paths["netcdf"] == tmp_path / "tracks2d" / "top.nc"
    df, units, meta = read_parquet(paths["parquet"])
    pd.testing.assert_frame_equal(df, track_table(tracks, FPS, ["x", "y"])[0])
    assert {"vx", "vy", "major", "minor", "angle", "n_in_blob", "coasting"} <= set(df.columns)
    assert units["x"] == "px" and units["vx"] == "px/s" and units["angle"] == "deg"
    assert meta["view"] == "top" and meta["frame"] == "image:top"
    assert meta["velocity"].startswith("finite differences")
    np.testing.assert_array_equal(df["observed"], ~df["coasting"])
    speed = np.hypot(df["vx"], df["vy"])
    np.testing.assert_allclose(speed[df["frame"].between(1, 38)], 80 * 0.6, rtol=1e-3)

    kin, kunits, _ = read_parquet(paths["kinematics_parquet"])
    assert kunits["speed"] == "px/s" and kunits["turning_rate"] == "deg/s"
    assert kunits["acceleration"] == "px/s^2" and "depth" not in kin.columns
    csv = pd.read_csv(paths["kinematics_csv"])
    assert list(csv.columns) == list(kin.columns)
    np.testing.assert_allclose(csv["speed"], kin["speed"], atol=1e-4)


# --- kinematics -----------------------------------------------------------------------


@pytest.mark.parametrize("omega", [0.5, -1.2])
def test_kinematics_constant_speed_circle_from_positions(omega):
    r = 60.0
    kin = kinematics(_circle(150, r=r, omega=omega), FPS, ["x", "y"])
    v, w = r * abs(omega), np.degrees(omega)
    dt = 1 / FPS
    # finite differences of exact positions: chords, central inside, one-sided at the ends
    inner = kin["frame"].between(2, 147)
    ends = kin["frame"].isin([0, 149])
    central = r * np.sin(abs(omega) * dt) / dt
    np.testing.assert_allclose(kin.loc[~ends, "speed"], central, rtol=1e-9)
    np.testing.assert_allclose(kin.loc[ends, "speed"], 2 * r * np.sin(abs(omega) * dt / 2) / dt)
    np.testing.assert_allclose(kin["speed"], v, rtol=1e-3)
    np.testing.assert_allclose(kin.loc[inner, "turning_rate"], w, rtol=1e-9)  # + from x to y
    np.testing.assert_allclose(kin.loc[inner, "acceleration"], r * omega**2, rtol=1e-3)
    np.testing.assert_allclose(kin.loc[inner, "tangential_acceleration"], 0, atol=1e-2)
    assert list(kin.columns) == [
        "frame", "time_s", "id", "x", "y", "vx", "vy", "speed", "acceleration",
        "tangential_acceleration", "turning_rate", "observed",
    ]  # fmt: skip


def test_kinematics_3d_uses_velocity_columns_and_reports_depth():
    r, omega = 40.0, 0.8
    kin = kinematics(
        _circle(90, r=r, omega=omega, z=612.5, analytic_velocity=True), FPS, ["x", "y", "z"]
    )
    np.testing.assert_allclose(kin["speed"], r * omega, rtol=1e-12)  # exact: given velocity
    np.testing.assert_allclose(kin["turning_rate"], np.degrees(omega), rtol=1e-9)
    np.testing.assert_allclose(kin["turning_rate_3d"], np.degrees(omega), rtol=1e-6)
    np.testing.assert_allclose(kin["acceleration"], r * omega**2, rtol=1e-3)
    np.testing.assert_array_equal(kin["depth"], 612.5)


def test_kinematics_differences_stay_within_runs_of_consecutive_frames():
    t = _circle(30)
    t = t[(t["frame"] != 10) & (t["frame"] != 20) & (t["frame"] != 22)]  # frame 21 isolated
    other = _circle(30, fid=1).assign(x=lambda d: d["x"] + 1000)  # another fish far away
    kin = kinematics(pd.concat([t, other]), FPS, ["x", "y"])
    fish0 = kin[kin["id"] == 0].set_index("frame")
    assert np.isnan(fish0.loc[21, ["vx", "vy", "speed", "turning_rate"]].astype(float)).all()
    np.testing.assert_allclose(fish0.drop(index=21)["speed"], 25.0, rtol=1e-3)
    assert (kin[kin["id"] == 1]["speed"] < 26).all()  # no jump across fish


def test_turning_rate_is_nan_for_a_still_fish():
    still = pd.DataFrame({"frame": range(5), "id": 0, "x": 5.0, "y": 5.0})
    kin = kinematics(still, FPS, ["x", "y"])
    np.testing.assert_array_equal(kin["speed"], 0.0)
    assert kin["turning_rate"].isna().all()


# --- summary --------------------------------------------------------------------------


def test_summary_of_circle_and_walls():
    r, omega, n = 50.0, 0.5, 121  # centre (100, 100)
    tracks = _circle(n, r=r, omega=omega)
    s = summarize(tracks, 200, FPS, ["x", "y"], tank={"x": (40, 200), "y": (0, 200)},
                  wall_distance=15)  # fmt: skip
    row = s.iloc[0]
    for col in ["id", "frames", "first_frame", "last_frame", "coverage", "path_length",
                "mean_speed", "max_gap_frames"]:  # fmt: skip
        assert col in s.columns  # the columns summary.csv has always had
    assert row["frames"] == n and row["coverage"] == pytest.approx(n / 200)
    assert row["observed_coverage"] == pytest.approx(n / 200)
    arc = r * omega * (n - 1) / FPS
    assert row["path_length"] == pytest.approx(arc, rel=1e-4)
    assert row["mean_speed"] == pytest.approx(r * omega, rel=1e-4)
    assert row["median_speed"] == pytest.approx(r * omega, rel=1e-4)
    assert row["max_speed"] == pytest.approx(r * omega, rel=1e-4)
    near = (tracks["x"] - 40) < 15  # only the x = 40 wall is within reach
    assert row["time_near_walls_s"] == pytest.approx(near.sum() / FPS)
    assert row["near_walls_fraction"] == pytest.approx(near.mean())
    assert "mean_depth" not in s.columns


def test_summary_3d_depth_gaps_and_observed():
    s = summarize(_tracks3d(), 40, FPS, ["x", "y", "z"]).set_index("id")
    np.testing.assert_allclose(s["mean_depth"], [600, 601, 602])
    assert s.loc[2, "max_gap_frames"] == 5 and s.loc[2, "frames"] == 35
    assert s.loc[1, "observed_coverage"] == pytest.approx(35 / 40)
    assert s.loc[1, "coverage"] == 1.0


def test_trajectory_figure_still_writes_png(tmp_path):
    trajectory_figure(_tracks3d(), tmp_path / "t.png", ["x", "y", "z"], "mm", dpi=50)
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"


# --- netCDF (movement layout) -----------------------------------------------------------


def test_netcdf_layout_dims_coords_values(tmp_path):
    tracks = _tracks3d()
    write_exports(tracks, tmp_path, "tracks3d", FPS, META3D, n_frames=50)
    ds = read_netcdf(tmp_path / "tracks3d.nc")
    assert ds["position"].dims == ("time", "space", "keypoints", "individuals")
    assert ds["confidence"].dims == ("time", "keypoints", "individuals")
    assert ds.sizes == {"time": 50, "space": 3, "keypoints": 1, "individuals": 3}
    np.testing.assert_allclose(ds["time"], np.arange(50) / FPS)
    assert list(ds["space"].values) == ["x", "y", "z"]
    assert list(ds["individuals"].values) == ["id_0", "id_1", "id_2"]
    assert list(ds["keypoints"].values) == ["centroid"]
    assert ds.attrs["source_software"] == "zf3d" and ds.attrs["ds_type"] == "poses"
    assert ds.attrs["fps"] == FPS and ds.attrs["time_unit"] == "seconds"
    assert ds.attrs["space_unit"] == "mm" and ds["position"].attrs["units"] == "mm"
    assert "camera 'top'" in ds.attrs["reference_frame"]

    pos = ds["position"].sel(keypoints="centroid")
    for row in tracks.sample(20, random_state=0).itertuples():
        got = pos.sel(individuals=f"id_{row.id}").isel(time=row.frame).values
        np.testing.assert_allclose(got, [row.x, row.y, row.z])
    assert pos.isel(time=slice(40, 50)).isnull().all()  # after the last frame
    gap = pos.sel(individuals="id_2").isel(time=slice(20, 25))
    assert gap.isnull().all()
    conf = ds["confidence"].sel(keypoints="centroid")
    assert (conf.sel(individuals="id_1").isel(time=slice(10, 15)) == 0).all()  # interpolated
    assert (conf.sel(individuals="id_0").isel(time=slice(0, 40)) == 1).all()  # 2 of 2 views
    assert conf.sel(individuals="id_2").isel(time=slice(20, 25)).isnull().all()
    assert ds["observed"].dtype == bool
    assert ds["sigma_mm"].attrs["units"] == "mm"
    # The position covariance travels as six variables of (time, individuals), mm^2.
    assert ds["cov_zz"].attrs["units"] == "mm^2"
    np.testing.assert_allclose(ds["cov_zz"].sel(individuals="id_0").isel(time=slice(0, 40)), 0.9)


def test_netcdf_2d_confidence_from_blob_sharing(tmp_path):
    tracks = _tracks2d()
    tracks.loc[(tracks["id"] == 1) & (tracks["frame"] == 3), "n_in_blob"] = 2
    write_exports(tracks, tmp_path, "tracks2d/top", FPS)
    ds = read_netcdf(tmp_path / "tracks2d" / "top.nc")
    assert ds.sizes["space"] == 2 and ds.attrs["space_unit"] == "px"
    conf = ds["confidence"].sel(keypoints="centroid")
    assert conf.sel(individuals="id_1").isel(time=3) == 0.5
    assert (conf.sel(individuals="id_0").isel(time=slice(5, 8)) == 0).all()  # coasting


def test_bad_input_is_refused():
    t = _circle(5)
    with pytest.raises(Zf3dError, match="more than one row"):
        to_movement_dataset(pd.concat([t, t]), FPS, ["x", "y"])
    with pytest.raises(Zf3dError, match="fps"):
        to_movement_dataset(t, 0.0, ["x", "y"])
    with pytest.raises(ValueError, match="export kind"):
        export_paths("out", "tracks4d")


@pytest.mark.filterwarnings("ignore:numpy.ndarray size changed")  # netCDF4<1.7.3 movement pins
def test_movement_loads_the_netcdf(tmp_path):
    try:
        from movement.filtering import filter_by_confidence
        from movement.kinematics import compute_speed
        from movement.validators.datasets import ValidPosesInputs
    except ImportError as exc:
        pytest.skip(f"movement (test extra) is not installed: {exc}")
    import xarray as xr

    tracks = _tracks2d()
    write_exports(tracks, tmp_path, "tracks2d/top", FPS)
    with xr.open_dataset(tmp_path / "tracks2d" / "top.nc") as ds:  # how movement opens it
        ds = ds.load()
    ValidPosesInputs.validate(ds)  # movement's own check of a netCDF poses dataset
    assert ds.attrs["ds_type"] == "poses"

    speed = compute_speed(ds["position"]).sel(keypoints="centroid")
    kin = kinematics(tracks, FPS, ["x", "y"])
    for fid, g in kin.groupby("id"):
        np.testing.assert_allclose(
            speed.sel(individuals=f"id_{fid}").values[g["frame"]], g["speed"], rtol=1e-9
        )
    kept = filter_by_confidence(ds["position"], ds["confidence"], threshold=0.6)
    lost = kept.sel(keypoints="centroid", individuals="id_0").isnull().all("space")
    assert lost.values[5:8].all() and not lost.values[:5].any()  # coasting frames dropped
