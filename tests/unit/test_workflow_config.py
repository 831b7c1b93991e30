import json
from pathlib import Path

import pytest
import yaml

from zf3d import cli
from zf3d.errors import Zf3dError
from zf3d.io.experiment import validate
from zf3d.workflow import Target, Unloadable, json_arg, targets, validate_config

REPO = Path(__file__).resolve().parents[2]


def _exp(root: Path, views=("top", "front"), gt=True, calib=True):
    root.mkdir(parents=True)
    (root / "experiment.yaml").write_text(f"fish: 2\nviews: [{', '.join(views)}]\n")
    for v in views:
        (root / "detections").mkdir(exist_ok=True)
        (root / "detections" / f"{v}.csv").write_text("frame,x,y\n")
        if calib:
            (root / "calib" / v).mkdir(parents=True)
    if gt:
        (root / "gt").mkdir()
        (root / "gt" / "tracks3d.csv").write_text("frame,id,x,y,z\n")
    return root


def test_config_validates_with_defaults():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    schema = yaml.safe_load((REPO / "config" / "schema.yaml").read_text())
    validate(cfg, schema, REPO / "config" / "config.yaml")
    bad = {**cfg, "track2d": {"particles": "many"}}
    with pytest.raises(Exception, match="particles"):
        validate(bad, schema, Path("config.yaml"))


def test_targets_list_the_output_contract(tmp_path):
    _exp(tmp_path / "exps" / "a")
    _exp(tmp_path / "exps" / "b", views=("top",), gt=False)
    t = targets({"experiments": str(tmp_path / "exps"), "results": str(tmp_path / "res")})
    a, b = t[f"{tmp_path}/res/a"], t[f"{tmp_path}/res/b"]
    assert f"{a.out}/tracks3d.csv" in a.files() and f"{a.out}/evaluation.json" in a.files()
    assert not any("tracks3d" in f for f in b.files())
    assert f"{b.out}/tracks2d/top.csv" in b.files()
    # zf3d run: one experiment straight into a folder
    one = targets({"experiments": str(tmp_path / "exps" / "a"), "results": "r", "outdir": "X"})
    assert list(one) == ["X"]


def test_an_experiment_that_cannot_run_is_one_failing_check_job(tmp_path):
    _exp(tmp_path / "exps" / "good")
    _exp(tmp_path / "exps" / "nocalib", calib=False)
    (tmp_path / "exps" / "badyaml").mkdir(parents=True)
    (tmp_path / "exps" / "badyaml" / "experiment.yaml").write_text("fish: [\n")
    t = targets({"experiments": str(tmp_path / "exps"), "results": "res"})
    assert isinstance(t["res/good"], Target)
    for name, needle in [("nocalib", "no board images for view(s) top, front"),
                         ("badyaml", "experiment.yaml")]:  # fmt: skip
        tgt = t[f"res/{name}"]
        assert isinstance(tgt, Unloadable) and needle in tgt.error, tgt
        assert tgt.files() == [f"res/{name}/check.yaml"]


def test_track3d_on_views_of_detections_only_fails_at_planning(tmp_path, capsys):
    # a 3D-ZeF-like experiment: two views, detections only, no videos
    root = _exp(tmp_path / "exps" / "zef")
    cfg = {"experiments": str(tmp_path / "exps"), "results": "res"}
    assert isinstance(targets({**cfg, "fuse3d": {"method": "link"}})["res/zef"], Target)
    tgt = targets({**cfg, "fuse3d": {"method": "track3d"}})["res/zef"]
    assert isinstance(tgt, Unloadable), tgt
    assert "['top', 'front']" in tgt.error and "fuse3d.method: link" in tgt.error
    # its check job (the rule passes the method) fails with that line; with link it passes
    out = tmp_path / "check.yaml"
    code = cli.main(["check", str(root), "--fuse3d-method", "track3d", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "have only detections" in err[0], err
    assert not out.exists()
    assert cli.main(["check", str(root), "--fuse3d-method", "link", "--out", str(out)]) == 0
    assert yaml.safe_load(out.read_text())["fuse3d_method"] == "link"
    # the default, auto, is link here: no view has a video
    assert cli.main(["check", str(root), "--out", str(out)]) == 0
    assert yaml.safe_load(out.read_text())["fuse3d_method"] == "link"


def test_json_arg_is_stable():
    assert json_arg({"b": 1, "a": [1, 2]}) == '{"a":[1,2],"b":1}'
    assert json.loads(json_arg({"x": 1.5})) == {"x": 1.5}


def test_overlay_videos_are_opt_in(tmp_path):
    root = tmp_path / "exps" / "a"
    root.mkdir(parents=True)
    (root / "experiment.yaml").write_text("fish: 2\nviews: [top]\n")
    (root / "videos").mkdir()
    (root / "videos" / "top.mp4").write_bytes(b"")
    cfg = {"experiments": str(tmp_path / "exps"), "results": str(tmp_path / "res")}
    (t,) = targets(cfg).values()
    assert not any("/overlay/" in f for f in t.files())
    (t,) = targets({**cfg, "overlay": {"enabled": True}}).values()
    assert f"{t.out}/overlay/top.mp4" in t.files()


def test_chunk_jobs_exclude_the_motion_fit(tmp_path):
    from zf3d.errors import Zf3dError

    _exp(tmp_path / "exps" / "a")
    cfg = {"experiments": str(tmp_path / "exps"), "results": "res"}
    t2d = {"chunk_frames": 100, "chunk_jobs": True, "fit_motion": True}
    with pytest.raises(Zf3dError, match="exclude each other"):
        targets({**cfg, "track2d": t2d})
    # detections only: no video to cut into chunks, one job per view
    tgt = targets({**cfg, "track2d": {**t2d, "fit_motion": False}})["res/a"]
    assert tgt.chunk_frames == 100 and tgt.track2d_chunks("top") == []


def test_track3d_schema_defaults_are_the_modules():
    from zf3d import track3d

    schema = yaml.safe_load((REPO / "config" / "schema.yaml").read_text())
    props = schema["properties"]["fuse3d"]["properties"]
    given = {k: v["default"] for k, v in props["track3d"]["properties"].items()}
    assert given == {**track3d.DEFAULTS, "seed": 0}
    assert props["method"]["default"] == "auto"


def test_fuse3d_reads_videos_and_detection_settings_only_with_track3d(tmp_path):
    from zf3d.workflow import fuse3d_detect_arg, fuse3d_method, fuse3d_videos

    exp = _exp(tmp_path / "e")

    def target():
        cfg = {"experiments": [str(exp)], "results": str(tmp_path / "r")}
        return next(iter(targets(cfg).values()))

    tgt = target()
    t2d = {"threshold": 25, "workers": 4}
    # detections only: auto is link, which reads no video and no detection setting
    for method in ("link", "auto"):
        cfg = {"fuse3d": {"method": method}, "track2d": t2d}
        assert fuse3d_method(tgt.exp, method) == "link"
        assert fuse3d_videos(tgt, cfg) == [] and fuse3d_detect_arg(tgt, cfg) == ""
    with pytest.raises(Zf3dError, match="have only detections"):
        fuse3d_method(tgt.exp, "track3d")
    (exp / "videos").mkdir()
    for v in ("top", "front"):
        (exp / "videos" / f"{v}.mp4").write_bytes(b"")
    tgt = target()
    # every view has a video: auto is track3d, and reads them with the detection settings
    for method, want in [("auto", "track3d"), ("track3d", "track3d"), ("link", "link")]:
        cfg = {"fuse3d": {"method": method}, "track2d": t2d}
        assert fuse3d_method(tgt.exp, method) == want
        arg = fuse3d_detect_arg(tgt, cfg)
        names = [Path(p).name for p in fuse3d_videos(tgt, cfg)]
        if want == "track3d":
            # only the detection settings: a changed worker count does not rerun the 3D stage
            assert arg.startswith("--detect-params ") and "threshold" in arg
            assert "workers" not in arg
            assert names == ["top.mp4", "front.mp4"]
        else:
            assert arg == "" and names == []


def test_config_strings_from_the_command_line_are_read_as_numbers():
    # snakemake --config fuse3d='{track3d: {particles: 1000}}' hands over '1000'
    cfg = {
        "fuse3d": {"method": "track3d", "track3d": {"particles": "1000", "power": "4.5"}},
        "track2d": {"seed": "1"},
        "calibrate": {"fix_k3": "false"},
    }
    validate_config(cfg)
    assert cfg["fuse3d"]["track3d"] == {"particles": 1000, "power": 4.5}
    assert cfg["track2d"]["seed"] == 1 and cfg["calibrate"]["fix_k3"] is False
    assert cfg["fuse3d"]["method"] == "track3d"  # strings stay strings
    for bad in ("1.5", "true", "many"):  # not an integer: still an error
        with pytest.raises(Zf3dError, match="track2d/seed"):
            validate_config({"track2d": {"seed": bad}})


@pytest.mark.parametrize(
    "section, needles",
    [
        ({"track3d": {"particles": -5}}, ["fuse3d/track3d/particles", "-5", "minimum"]),
        ({"track3d": {"foo": 1}}, ["'foo'", "allowed keys", "particles"]),
        ({"method": "trak3d"}, ["fuse3d/method", "'trak3d'", "link"]),
        ({"track3d": {"width_scale": 0}}, ["width_scale", "0"]),
    ],
)
def test_config_errors_are_one_line_naming_the_key(section, needles):
    with pytest.raises(Zf3dError) as err:
        validate_config({"fuse3d": section})
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("workflow config")
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_cli_params_are_checked_before_any_data_is_read(tmp_path, capsys):
    # the experiment does not even exist: the settings fail first, in one line
    out = tmp_path / "out"
    bad = json.dumps({"method": "track3d", "track3d": {"seed": "abc"}})
    code = cli.main(["fuse3d", str(tmp_path / "nowhere"), "--out", str(out), "--params", bad])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err  # printed once, not twice
    assert err[0].startswith("zf3d fuse3d: error: --params (fuse3d section): track3d/seed")
    assert not out.exists()
    code = cli.main(
        ["fuse3d", str(tmp_path / "x"), "--out", str(out), "--detect-params", '{"thresh": 3}']
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "--detect-params (track2d section)" in err[-1] and "allowed" in err[-1]
