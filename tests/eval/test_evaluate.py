import json
import math
import os

import numpy as np
import pytest
from manhattan import manhattan_image

from photocal.camera import Camera
from photocal.cli import main
from photocal.eval.evaluate import evaluate, horizon_error
from photocal.eval.methods import ConstantMethod, Method, make_method
from photocal.imageio import write_image


def test_horizon_error_is_hlw():
    t = {"vfov_deg": 60.0, "pitch_deg": 0.0, "roll_deg": 0.0}
    assert horizon_error(t, dict(t), 640, 480) == 0.0
    # Pitch 0 -> horizon through the centre; a 10 deg pitch moves it f tan(10) pixels.
    p = {**t, "pitch_deg": 10.0}
    f = 480 / (2 * math.tan(math.radians(30)))
    assert horizon_error(t, p, 640, 480) == pytest.approx(f * math.tan(math.radians(10)) / 480)
    # A roll about the centre: the largest offset is at the borders, (W/2) tan(roll) / H.
    r = {**t, "roll_deg": 5.0}
    assert horizon_error(t, r, 640, 480) == pytest.approx(320 * math.tan(math.radians(5)) / 480)
    assert math.isinf(horizon_error(t, {**t, "pitch_deg": None}, 640, 480))


def test_constant_method_scores_match_an_independent_computation(folder, tmp_path):
    const = ConstantMethod(constant=(53.3, 1.7, 0.4))
    summary = evaluate(folder, [const], tmp_path / "rep", plots=False, progress=False)
    s = summary["methods"]["constant"]
    labels = json.loads((folder / "labels.json").read_text())
    truth = np.array([[r["vfov_deg"], r["pitch_deg"], r["roll_deg"]] for r in labels], float)
    for col, key in enumerate(("vfov", "pitch", "roll")):
        e = np.abs(truth[:, col] - (53.3, 1.7, 0.4)[col])
        assert s[key]["median"] == pytest.approx(np.median(e))
        assert s[key]["mean"] == pytest.approx(e.mean())
        # AUC at 10 deg as GeoCalib / SuperGlue define it: the recall curve through the sorted
        # errors below the threshold, linear between them and flat after the last, integrated
        # on a fine grid.
        grid = np.linspace(0, 10, 200001)
        pts = np.sort(e)
        rec = np.arange(1, 7) / 6
        below = pts < 10
        recall = np.interp(grid, np.r_[0, pts[below]], np.r_[0, rec[below]])
        assert s[key]["auc"][2] == pytest.approx(np.trapezoid(recall, grid) / 10 * 100, abs=0.05)
    assert s["failures"] == 0 and s["n"] == 6
    assert set(summary["scenes"]) == {"a", "b"}
    assert summary["scenes"]["a"]["constant"]["n"] == 3


def test_report_plots_cache_and_methods_side_by_side(folder, tmp_path):
    out = tmp_path / "rep"
    assert (
        main(
            ["evaluate", str(folder), "--methods", "photocal,constant,vp", "--out", str(out), "-q"]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["methods"]) == ["photocal", "constant", "vp"]
    vp = summary["methods"]["vp"]
    assert vp["failures"] == 0 and vp["roll"]["median"] < 0.5 and vp["pitch"]["median"] < 1.0
    assert vp["horizon"]["auc"][0] > 90
    report = (out / "report.md").read_text()
    assert "| vp | pitch | 6 | 0 |" in report and "## Per scene" in report
    for name in (
        "pitch_error_by_value",
        "roll_error_by_value",
        "vfov_error_by_value",
        "vfov_error_cdf",
    ):
        for ext in ("png", "svg"):
            assert (out / "plots" / f"{name}.{ext}").stat().st_size > 1000
    # A rerun only scores: cached predictions are kept as they are.
    cache = out / "predictions" / "vp.jsonl"
    before = cache.read_text()
    assert (
        main(["evaluate", str(folder), "--methods", "vp", "--out", str(out), "-q", "--no-plots"])
        == 0
    )
    assert cache.read_text() == before
    # A photo changed since (its time stamp moved, as a copy over it would) is predicted
    # again, and only it.
    first = json.loads(before.splitlines()[0])["file"]
    st = (folder / first).stat()
    os.utime(folder / first, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert main(["evaluate", str(folder), "--methods", "vp", "--out", str(out), "-q",
                 "--no-plots"]) == 0  # fmt: skip
    again = [json.loads(x)["file"] for x in cache.read_text().splitlines()]
    assert len(again) == len(before.splitlines()) + 1 and again[-1] == first
    # A changed method (another constant camera) is predicted again.
    main(
        [
            "evaluate",
            str(folder),
            "--methods",
            "constant",
            "--constant",
            "40,0,0",
            "--out",
            str(out),
            "-q",
            "--no-plots",
        ]
    )
    cached = (out / "predictions" / "constant.jsonl").read_text().splitlines()
    lines = [json.loads(x) for x in cached]
    assert len(lines) == 6 and all(x["vfov_deg"] == 40.0 for x in lines)


def test_vp_failures_are_counted(tmp_path):
    d = tmp_path / "flat"
    d.mkdir()
    write_image(d / "grey.png", np.full((240, 320, 3), 128, np.uint8))
    (d / "labels.json").write_text(
        json.dumps([{"file": "grey.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0}])
    )
    s = evaluate(d, [make_method("vp")], tmp_path / "rep", plots=False, progress=False)
    vp = s["methods"]["vp"]
    assert vp["failures"] == 1 and vp["pitch"]["median"] is None and vp["pitch"]["auc"] == [0, 0, 0]
    pred = json.loads((tmp_path / "rep" / "predictions" / "vp.jsonl").read_text())
    assert pred["pitch_deg"] is None and "segments" in pred["error"]


def test_a_user_method_plugs_in(folder, tmp_path):
    class Upright(Method):
        name = "upright-zero"

        def predict_one(self, path):
            return {"vfov_deg": 50.0, "pitch_deg": 0.0, "roll_deg": 0.0}

    s = evaluate(folder, [Upright()], tmp_path / "rep", plots=False, progress=False)
    assert s["methods"]["upright-zero"]["roll"]["median"] == pytest.approx(3.5)


def _labelled(tmp_path, labels, images=("a.png",)):
    d = tmp_path / "f"
    d.mkdir(exist_ok=True)
    for name in images:
        write_image(d / name, np.full((60, 80, 3), 100, np.uint8))
    if labels is not None:
        (d / "labels.json").write_text(labels if isinstance(labels, str) else json.dumps(labels))
    return d


@pytest.mark.parametrize(
    "labels,message",
    [
        (None, "no labels.json"),
        ('[{"file": ', "not valid JSON"),
        ({"file": "a.png"}, "JSON list"),
        ([{"file": "a.png", "vfov_deg": 50, "pitch_deg": 0}], "missing 'roll_deg'"),
        ([{"file": "a.png", "vfov_deg": "wide", "pitch_deg": 0, "roll_deg": 0}], "finite number"),
        ([{"file": "b.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0}], "not found"),
        ([{"file": "../f/a.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0}], "lies outside"),
        ([{"file": 7, "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0}], "a path within"),
    ],
)
def test_bad_labelled_folders_give_one_line_errors(tmp_path, capsys, labels, message):
    d = _labelled(tmp_path, labels)
    assert main(["evaluate", str(d), "--methods", "constant", "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_images_without_labels_and_unreadable_images(tmp_path, capsys):
    lab = [{"file": "a.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0}]
    d = _labelled(tmp_path, lab, images=("a.png", "extra.png"))
    assert main(["evaluate", str(d), "--methods", "constant", "--out", str(tmp_path / "r")]) == 1
    assert "have no entry in labels.json" in capsys.readouterr().err
    (d / "extra.png").unlink()
    (d / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    lab.append({"file": "broken.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0})
    (d / "labels.json").write_text(json.dumps(lab))
    out = tmp_path / "r2"
    assert (
        main(["evaluate", str(d), "--methods", "constant", "--out", str(out), "-q", "--no-plots"])
        == 1
    )
    assert "broken.png" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["methods"]["constant"]["n"] == 1
    # A JPEG cut short has a whole header: it is left out as unreadable too, not counted as
    # the methods' failure.
    write_image(d / "cut.jpg", np.full((240, 320, 3), 90, np.uint8))
    (d / "cut.jpg").write_bytes((d / "cut.jpg").read_bytes()[:400])
    lab.append({"file": "cut.jpg", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0})
    (d / "labels.json").write_text(json.dumps(lab))
    out = tmp_path / "r3"
    args = ["evaluate", str(d), "--methods", "constant", "--out", str(out), "-q", "--no-plots"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "cut.jpg" in err and "truncated" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["constant"]["n"] == 1
    assert summary["methods"]["constant"]["failures"] == 0


def test_unknown_method_is_a_usage_error_before_any_work(folder, tmp_path, capsys):
    out = tmp_path / "rep"
    args = ["evaluate", str(folder), "--methods", "vp,nope", "--out", str(out), "-q"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown method 'nope'" in err[0] and "vp" in err[0]
    assert not out.exists()  # vp did not run first


def test_report_says_what_produced_it_and_counts_scene_failures(tmp_path, capsys):
    from photocal import __version__

    d = tmp_path / "mixed"
    d.mkdir()
    cam = Camera.from_vfov(480, 360, math.radians(50), math.radians(5), math.radians(-3))
    write_image(d / "lines.png", manhattan_image(cam, seed=0, yaw_deg=30))
    write_image(d / "grey.png", np.full((360, 480, 3), 128, np.uint8))  # no lines: vp fails
    labels = [
        {"file": "lines.png", "vfov_deg": 50, "pitch_deg": 5, "roll_deg": -3, "scene": "a"},
        {"file": "grey.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0, "scene": "b"},
    ]
    (d / "labels.json").write_text(json.dumps(labels))
    out = tmp_path / "rep"
    args = ["evaluate", str(d), "--methods", "constant,vp", "--out", str(out), "-q", "--no-plots"]
    assert main(args) == 0
    report = (out / "report.md").read_text()
    prov = json.loads((out / "summary.json").read_text())["provenance"]
    assert prov["photocal"] == __version__ and len(prov["model_sha256"]) == 64
    assert prov["command"] == "photocal " + " ".join(args) and prov["date"][:2] == "20"
    assert f"photocal {__version__}" in report and prov["model_sha256"][:16] in report
    rows = {line.split(" | ")[0]: line for line in report.splitlines() if line.startswith("| ")}
    assert "all 1 failed" in rows["| b"] and "–" not in rows["| b"]
    assert "failed" not in rows["| a"]


def test_a_method_named_twice_is_a_usage_error(folder, tmp_path, capsys):
    out = tmp_path / "rep"
    args = ["evaluate", str(folder), "--methods", "vp,constant,vp", "--out", str(out), "-q"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "names vp twice" in err[0] and not out.exists()
