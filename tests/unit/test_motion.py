"""Tests of zf3d.motion: segments, recovery of the motion model's parameters, CLI, errors."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from zf3d.cli import main
from zf3d.errors import Zf3dError
from zf3d.motion import (
    MOTION_KEYS,
    confident_segments,
    fit_double_gaussian,
    fit_motion,
    motion_figure,
    motion_params,
    read_motion_yaml,
)
from zf3d.track2d import OUTPUT_COLUMNS, params_with_defaults, predict_step_length, wrap180

TRUE = {
    "sigma_v_px": 3.885,
    "sigma_theta1_deg": 1.478,
    "sigma_theta2_deg": 7.271,
    "theta_mix": 0.5,
    "turn_decay": 0.5,
}


def simulate_tracks(
    n_fish: int = 4,
    blocks: int = 300,
    block_len: int = 10,
    start_step_px: float = 150.0,
    seed: int = 0,
    p: dict = TRUE,
) -> pd.DataFrame:
    """A track table drawn from the tracker's own motion model.

    Heading: ``theta_t = d theta_{t-1} + e``, ``e`` from the double Gaussian, on every frame.
    Steps: blocks of ``block_len`` confident frames; the first three steps of a block are
    ``start_step_px`` + N(0, 1), then ``L_t = predict_step_length(last three) + N(0,
    sigma_v^2)``. The third-order model is an extrapolation (it drifts), so blocks restart
    it and start fast enough that a step never turns negative (a block that would is
    redrawn). Between blocks one frame is merged (n_in_blob 2) or coasting, alternately.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for fish in range(n_fish):
        frame, x, y = 0, 0.0, 0.0
        delta, theta = rng.uniform(-180, 180), 0.0
        for b in range(blocks):
            while True:
                L = list(start_step_px + rng.standard_normal(3))
                for _ in range(block_len - 4):
                    pred = float(predict_step_length(np.array([L[-1], L[-2], L[-3]])))
                    L.append(pred + p["sigma_v_px"] * rng.standard_normal())
                if min(L) > 0:
                    break
            # frame of the block start, then block_len - 1 steps
            for k in range(block_len):
                if k:
                    sig = p["sigma_theta1_deg"] if rng.random() < p["theta_mix"] else None
                    sig = sig or p["sigma_theta2_deg"]
                    theta = p["turn_decay"] * theta + sig * rng.standard_normal()
                    delta = float(wrap180(delta + theta))
                    x += L[k - 1] * np.cos(np.radians(delta))
                    y += L[k - 1] * np.sin(np.radians(delta))
                rows.append((frame, fish, x, y, 40.0, 8.0, delta, 1, False, np.nan))
                frame += 1
            # separator frame: merged or coasting (position jumps, heading keeps its model)
            sig = p["sigma_theta1_deg"] if rng.random() < p["theta_mix"] else None
            theta = p["turn_decay"] * theta + (sig or p["sigma_theta2_deg"]) * rng.standard_normal()
            delta = float(wrap180(delta + theta))
            merged = b % 2 == 0
            rows.append(
                (frame, fish, x, y, 40.0, 8.0, delta, 2 if merged else 1, not merged, np.nan)
            )
            frame += 1
    return pd.DataFrame(rows, columns=OUTPUT_COLUMNS)


@pytest.fixture(scope="module")
def synth() -> pd.DataFrame:
    return simulate_tracks()


# ----------------------------------------------------------------------------- segments


def _table(n: int = 30, overrides: dict | None = None) -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "frame": np.arange(n),
            "id": 0,
            "x": np.arange(n, dtype=float),
            "y": 0.0,
            "major": 40.0,
            "minor": 8.0,
            "angle": 0.0,
            "n_in_blob": 1,
            "coasting": False,
        }
    )
    for (col, idx), v in (overrides or {}).items():
        df.loc[idx, col] = v
    return df


def test_segments_split_at_merge_coasting_and_gaps():
    df = _table(n=40, overrides={("n_in_blob", 10): 2, ("coasting", 20): True})
    df = df.drop(index=30).reset_index(drop=True)  # missing frame 30
    seg = confident_segments(df, min_len=1)
    runs = [tuple(g["frame"].iloc[[0, -1]]) for _, g in seg.groupby("segment")]
    assert runs == [(0, 9), (11, 19), (21, 29), (31, 39)]
    assert confident_segments(df, min_len=10)["segment"].nunique() == 1  # only 0-9
    # two fish interleaved are separate segments; text booleans are understood
    two = pd.concat([_table(12), _table(12).assign(id=1)]).sort_values("frame")
    two["coasting"] = two["coasting"].astype(str)
    assert confident_segments(two, min_len=10)["segment"].nunique() == 2


def test_segments_missing_column():
    with pytest.raises(Zf3dError, match="n_in_blob"):
        confident_segments(_table().drop(columns="n_in_blob"))


# ----------------------------------------------------------------------------- fits


def test_double_gaussian_em_recovers_mixture():
    rng = np.random.default_rng(1)
    n = 20000
    narrow = rng.random(n) < 0.3
    x = rng.standard_normal(n) * np.where(narrow, 2.0, 10.0)
    w, s1, s2 = fit_double_gaussian(x)
    assert abs(w - 0.3) < 0.03
    assert s1 == pytest.approx(2.0, rel=0.05)
    assert s2 == pytest.approx(10.0, rel=0.05)


def test_fit_recovers_model_parameters(synth):
    fit = fit_motion(synth, fps=15.0)
    assert fit["sigma_v_px"] == pytest.approx(TRUE["sigma_v_px"], rel=0.05)
    assert fit["sigma_theta1_deg"] == pytest.approx(TRUE["sigma_theta1_deg"], rel=0.10)
    assert fit["sigma_theta2_deg"] == pytest.approx(TRUE["sigma_theta2_deg"], rel=0.10)
    assert abs(fit["theta_mix"] - TRUE["theta_mix"]) < 0.1
    assert abs(fit["turn_decay"] - TRUE["turn_decay"]) < 0.1
    assert abs(fit["step_residual_mean_px"]) < 0.2
    # 4 fish x 300 blocks of 10 frames: 6 residuals and 8 turn pairs per block
    assert fit["n_segments"] == 1200
    assert fit["n_steps"] == 1200 * 6
    assert fit["n_turns"] == 1200 * 8
    assert fit["step_mean_px_per_s"] == pytest.approx(15.0 * fit["step_mean_px"], rel=1e-3)
    assert sorted(fit["per_fish"]) == [0, 1, 2, 3]
    for f in fit["per_fish"].values():
        assert f["sigma_v_px"] == pytest.approx(TRUE["sigma_v_px"], rel=0.10)
        assert abs(f["turn_decay"] - TRUE["turn_decay"]) < 0.15
        assert f["n_steps"] == 300 * 6
    params = motion_params(fit)
    assert tuple(params) == MOTION_KEYS
    assert params_with_defaults(params)["sigma_v_px"] == fit["sigma_v_px"]


def test_per_fish_needs_enough_steps(synth):
    few = synth[(synth["id"] != 3) | (synth["frame"] < 11 * 20)]  # fish 3: 20 blocks only
    fit = fit_motion(few)
    assert sorted(fit["per_fish"]) == [0, 1, 2]


def test_turn_decay_clipped_and_flips_ignored(synth):
    rng = np.random.default_rng(3)
    noisy = synth.copy()
    noisy["angle"] = rng.uniform(-180, 180, len(noisy))  # uncorrelated: flips everywhere
    p = {**TRUE, "turn_decay": 0.0}
    fit = fit_motion(simulate_tracks(n_fish=2, blocks=100, p=p, seed=4))
    assert 0.0 <= fit["turn_decay"] <= 0.1
    fit = fit_motion(noisy, min_steps=10)
    assert fit["n_turn_outliers"] > 0
    assert 0.0 <= fit["turn_decay"] <= 1.0


def test_too_few_steps():
    with pytest.raises(Zf3dError, match=r"found 16 step residuals .* need at least 50"):
        fit_motion(_table(n=20))


# ----------------------------------------------------------------------------- figure / CLI


def test_figure(synth, tmp_path):
    fit = fit_motion(synth)
    out = tmp_path / "fig" / "motion.png"
    motion_figure(synth, fit, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["motion.png"]  # no temp file left


def test_cli_writes_track2d_params(synth, tmp_path, capsys):
    csv = tmp_path / "top.csv"
    synth.to_csv(csv, index=False)
    out, fig = tmp_path / "motion.yaml", tmp_path / "motion.png"
    assert main(["fit-motion", str(csv), "--out", str(out), "--figure", str(fig)]) == 0
    assert fig.is_file()
    data = yaml.safe_load(out.read_text())
    assert sorted(data) == sorted(MOTION_KEYS)
    p = params_with_defaults(data)  # usable as zf3d track2d --params
    assert p["sigma_v_px"] == pytest.approx(TRUE["sigma_v_px"], rel=0.05)
    params, diag = read_motion_yaml(out)
    assert params == data
    assert diag["n_steps"] == 1200 * 6 and sorted(diag["per_fish"]) == [0, 1, 2, 3]
    assert diag["source"] == str(csv)
    # without --out the parameters go to stdout as YAML
    assert main(["fit-motion", str(csv)]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == data


def test_cli_too_few_steps(tmp_path, capsys):
    csv = tmp_path / "short.csv"
    _table(n=20).to_csv(csv, index=False)
    assert main(["fit-motion", str(csv), "--out", str(tmp_path / "m.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("zf3d fit-motion: error: fit-motion: too few confident steps")
    assert not Path(tmp_path / "m.yaml").exists()


def test_turn_decay_uses_the_bend_side_when_the_tracks_have_it():
    from zf3d.motion import fit_motion

    rng = np.random.default_rng(3)
    rows, delta, theta, x, y = [], 0.0, 5.0, 100.0, 100.0
    for f in range(3000):
        # the body bend says the side of the next turn; the last turn's sign says nothing
        bend = rng.choice([-0.5, 0.5])
        rows.append((f, 0, x, y, 40.0, 8.0, delta, 1, False, bend))
        theta = np.sign(bend) * 0.5 * abs(theta) + rng.normal(0, 3.0)
        delta = float(wrap180(delta + theta))
        x += 2.0 * np.cos(np.radians(delta))
        y += 2.0 * np.sin(np.radians(delta))
    df = pd.DataFrame(rows, columns=OUTPUT_COLUMNS)
    with_bend = fit_motion(df)
    without = fit_motion(df.drop(columns="bend"))
    assert abs(with_bend["turn_decay"] - 0.5) < 0.05
    assert without["turn_decay"] < 0.1  # the old predictor sees no attenuation
