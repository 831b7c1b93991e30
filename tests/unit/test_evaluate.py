import numpy as np
import pandas as pd
import pytest

from zf3d.errors import Zf3dError
from zf3d.evaluate import evaluate, format_table


def _tracks(n_frames=10, n_ids=2, dims=3, offset=0.0, swap_at=None):
    rows = []
    for f in range(n_frames):
        for i in range(n_ids):
            pid = i
            if swap_at is not None and f >= swap_at:
                pid = (i + 1) % n_ids
            pos = [100.0 * i + offset, 0.0, 0.0][:dims]
            rows.append({"frame": f, "id": pid, **dict(zip("xyz", pos, strict=False))})
    return pd.DataFrame(rows)


def test_perfect_result():
    gt = _tracks()
    m = evaluate(gt, gt, threshold=10)
    assert m["mota"] == 1.0 and m["idf1"] == 1.0 and m["num_switches"] == 0
    assert m["dims"] == 3 and m["motp"] == 0.0


def test_motp_is_a_distance_not_a_squared_distance():
    gt = _tracks()
    m = evaluate(_tracks(offset=3.0), gt, threshold=10)
    assert m["motp"] == pytest.approx(3.0)  # squared would be 9


def test_rmse_of_the_matched_distances():
    gt = _tracks(n_frames=4, n_ids=1)
    res = gt.copy()
    res["x"] += [1.0, 3.0, 5.0, 20.0]  # the last one is beyond the threshold: not matched
    m = evaluate(res, gt, threshold=10)
    assert m["motp"] == pytest.approx(3.0)
    assert m["rmse"] == pytest.approx(np.sqrt((1 + 9 + 25) / 3))
    assert evaluate(res.iloc[3:], gt, threshold=10)["rmse"] is None


def test_beyond_threshold_is_miss_and_false_positive():
    gt = _tracks(n_frames=4, n_ids=1)
    m = evaluate(_tracks(n_frames=4, n_ids=1, offset=11.0), gt, threshold=10)
    assert m["num_misses"] == 4 and m["num_false_positives"] == 4
    assert m["mota"] == pytest.approx(-1.0)


def test_identity_swap_counts_switches():
    gt = _tracks(n_frames=10)
    m = evaluate(_tracks(n_frames=10, swap_at=5), gt, threshold=10)
    assert m["num_switches"] == 2
    assert m["idf1"] == pytest.approx(0.5)
    assert m["mota"] == pytest.approx(1 - 2 / 20)


def test_2d_when_no_z_and_frames_gt():
    gt = _tracks(n_frames=5, dims=2)
    res = pd.concat([gt, gt.assign(frame=gt["frame"] + 100)])
    assert evaluate(res, gt, threshold=1, frames="gt")["num_false_positives"] == 0
    assert evaluate(res, gt, threshold=1)["num_false_positives"] == 10
    text = format_table(evaluate(gt, gt, 1))
    assert "MOTA" in text and "IDF1" in text


def test_nan_positions_are_ignored():
    gt = _tracks(n_frames=3, n_ids=1)
    res = gt.copy()
    res.loc[0, "x"] = np.nan
    assert evaluate(res, gt, 5)["num_misses"] == 1


def test_predictions_in_reference_gaps_can_be_left_out():
    from zf3d.evaluate import gap_predictions

    # 3 fish; frame 1's truth leaves out fish 2 (e.g. merged), the tracker still reports it
    gt = pd.DataFrame(
        {"frame": [0, 0, 0, 1, 1], "id": [0, 1, 2, 0, 1], "x": [0.0, 50, 100, 1, 51], "y": 0.0}
    )
    res = pd.DataFrame(
        {"frame": [0, 0, 0, 1, 1, 1], "id": [7, 8, 9, 7, 8, 9], "x": [0.0, 50, 100, 1, 51, 99]}
    ).assign(y=0.0)
    strict = evaluate(res, gt, 5.0)
    assert strict["num_false_positives"] == 1 and strict["idf1"] < 1.0
    ignored = evaluate(res, gt, 5.0, n_objects=3)
    assert ignored["num_false_positives"] == 0 and ignored["idf1"] == 1.0
    # only as many as the truth misses, the farthest from any truth point first
    skip = gap_predictions(np.array([[0.0, 0], [30, 0], [90, 0]]), np.array([[0.0, 0]]), 5.0, 1)
    assert skip.tolist() == [False, False, True]
    # a wrong position near a truth point is still an error when nothing is missing
    assert not gap_predictions(np.array([[9.0, 0]]), np.array([[0.0, 0]]), 5.0, 0).any()


def test_crossing_partners_are_the_rows_next_to_a_fish_the_truth_leaves_out():
    from zf3d.evaluate import crossing_partners

    # fish 1 and 2 swim towards each other along y = 0 and cross in frames 3-5, where the
    # truth drops fish 2 and keeps fish 1 at the centre of their blob; fish 0 is far away
    # and fish 3 appears only at frame 4 (no rows before: nothing to interpolate)
    f = np.arange(9.0)
    rows = [(k, 0, 500.0, 500.0) for k in f]
    rows += [(k, 1, 10.0 * k, 0.0) for k in f if not 3 <= k <= 5]
    rows += [(k, 1, 40.0, 0.0) for k in (3.0, 4.0, 5.0)]  # the merged blob's centre
    rows += [(k, 2, 80.0 - 10.0 * k, 0.0) for k in f if not 3 <= k <= 5]
    rows += [(k, 3, 40.0, 5.0) for k in f if k >= 4]
    # fish 4 leaves for good after frame 5: it is expected nowhere (not held at (70, 3),
    # which fish 1 passes in frame 7)
    rows += [(k, 4, 70.0, 3.0) for k in f if k <= 5]
    gt = pd.DataFrame(rows, columns=["frame", "id", "x", "y"]).sample(frac=1.0, random_state=1)
    mark = crossing_partners(gt, 15.0)
    assert sorted(gt[mark][["frame", "id"]].itertuples(index=False)) == [(3, 1), (4, 1), (5, 1)]
    # fish 2 is expected at x = 50, 40, 30 in frames 3-5: 10, 0 and 10 px off the row
    assert gt[crossing_partners(gt, 5.0)][["frame", "id"]].values.tolist() == [[4, 1]]
    with pytest.raises(Zf3dError, match="positive"):
        crossing_partners(gt, 0.0)
    # a gap longer than max_gap is no crossing
    assert not crossing_partners(gt, 15.0, max_gap=2).any()
    assert crossing_partners(gt, 15.0, max_gap=3).sum() == 3
    # frames far apart cost nothing (only the frames present are a grid)
    far = gt.assign(frame=gt["frame"] * 10**9)
    assert (crossing_partners(far, 15.0) == mark).all()
    with pytest.raises(Zf3dError, match="whole number"):
        crossing_partners(gt.assign(frame=gt["frame"] + 0.5), 15.0)
    with pytest.raises(Zf3dError, match="rows in frame"):
        crossing_partners(pd.concat([gt, gt.iloc[:1]]), 15.0)

    # a tracker that keeps both fish: its fish 2 passes nearer the blob centre (40, 0) than
    # its fish 1 does in frame 4, so the full truth counts two switches there
    res = gt[~gt["id"].isin([3])].drop_duplicates(["frame", "id"]).copy()
    res = res[~((res["id"] == 1) & res["frame"].between(3, 5))]
    extra = [(k, 1, 10.0 * k, 0.0) for k in (3.0, 4.0, 5.0)] + [
        (k, 2, 80.0 - 10.0 * k, 0.0) for k in (3.0, 4.0, 5.0)
    ]
    res = pd.concat([res, pd.DataFrame(extra, columns=["frame", "id", "x", "y"])])
    res.loc[(res["id"] == 2) & (res["frame"] == 4), "x"] = 41.0
    res.loc[(res["id"] == 1) & (res["frame"] == 4), "x"] = 37.0
    res = pd.concat([res, gt[gt["id"] == 3]])
    full = evaluate(res, gt, 5.0, "gt", 5)
    bodies = evaluate(res, gt[~crossing_partners(gt, 15.0)], 5.0, "gt", 5)
    assert full["num_switches"] == 2
    assert bodies["num_switches"] == 0 and bodies["idf1"] == 1.0


def test_covariance_calibration_of_errors_drawn_from_the_stated_covariances():
    from zf3d.io.tables import covariance_columns

    rng = np.random.default_rng(0)
    gt = _tracks(n_frames=2000, n_ids=2)
    # Anisotropic covariances, each row its own orientation; errors drawn from them.
    a = rng.normal(size=(len(gt), 3, 3))
    cov = np.einsum("nij,nkj->nik", a, a) + 0.1 * np.eye(3)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(len(gt), 3)))
    res = gt.copy()
    res[["x", "y", "z"]] = gt[["x", "y", "z"]].to_numpy() + err
    m = evaluate(res.assign(**covariance_columns(cov)), gt, threshold=50)
    assert m["cov_median_d2"] == pytest.approx(2.37, abs=0.2)
    assert m["cov_within_90"] == pytest.approx(0.90, abs=0.02)
    # Covariances 4 times too small: the errors look 2 sigma large.
    over = evaluate(res.assign(**covariance_columns(cov / 4)), gt, threshold=50)
    assert over["cov_median_d2"] == pytest.approx(4 * m["cov_median_d2"], rel=0.01)
    assert over["cov_within_90"] < 0.5
    # Without covariance columns (2D, older tables): no such entries.
    assert "cov_median_d2" not in evaluate(res, gt, threshold=50)
    assert "inside their 90 % ellipsoid" in format_table(m)
    assert "ellipsoid" not in format_table(evaluate(res, gt, threshold=50))
