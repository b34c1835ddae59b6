import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from photocal.cli import main

KEYS = {
    "path",
    "width",
    "height",
    "vfov_deg",
    "pitch_deg",
    "roll_deg",
    "focal_px",
    "horizon_offset",
    "horizon_left_px",
    "horizon_right_px",
    "K",
    "R",
    "vfov_std_deg",
    "pitch_std_deg",
    "roll_std_deg",
}


def _photo(path, w=320, h=240, seed=0, exif=None):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (120, 160, 230)
    img[h // 2 :] = (90, 80, 60)
    img = np.clip(img + rng.integers(0, 30, img.shape), 0, 255).astype(np.uint8)
    pil = Image.fromarray(img)
    pil.save(path, exif=exif) if exif is not None else pil.save(path)
    return path


def _run(args, capsys):
    try:
        code = main(args)
    except SystemExit as stop:  # argparse's own usage errors: the process's exit status
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def test_json_lines_and_overlay(tmp_path, capsys):
    a = _photo(tmp_path / "a.jpg")
    b = _photo(tmp_path / "b.png", 200, 300, seed=1)
    code, out, err = _run(
        ["calibrate", str(a), str(b), "--json", "--overlay", str(tmp_path / "ov"), "-q"], capsys
    )
    assert code == 0
    rows = [json.loads(line) for line in out.strip().splitlines()]
    assert len(rows) == 2
    for row in rows:
        assert KEYS <= set(row)
        assert 0 < row["vfov_deg"] < 180
        f = row["focal_px"]
        assert math.isclose(
            row["vfov_deg"], math.degrees(2 * math.atan(row["height"] / (2 * f))), rel_tol=1e-3
        )
        assert np.allclose(
            np.array(row["K"]),
            [[f, 0, row["width"] / 2], [0, f, row["height"] / 2], [0, 0, 1]],
            atol=1e-2,
        )
        r = np.array(row["R"])
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-5)
    assert (rows[1]["width"], rows[1]["height"]) == (200, 300)
    for name in ("a.jpg", "b.png.jpg"):  # a JPEG keeps its name, others add .jpg
        with Image.open(tmp_path / "ov" / name) as im:
            assert im.size in ((320, 240), (200, 300))
    assert "NaN" not in out


def test_table_output_folder_recursive_and_corrupt_file(tmp_path, capsys):
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    _photo(tmp_path / "sub" / "one.jpg")
    _photo(tmp_path / "sub" / "deeper" / "two.jpg", seed=2)
    (tmp_path / "sub" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not an image")
    good = tmp_path / "sub" / "trunc.jpg"
    _photo(good, 640, 480, seed=3)
    good.write_bytes(good.read_bytes()[:2000])  # truncated JPEG
    code, out, err = _run(["calibrate", str(tmp_path / "sub"), "-q"], capsys)
    assert code == 1  # something failed
    lines = out.strip().splitlines()
    assert len(lines) == 2 and all("vfov" in x for x in lines)  # the good ones went on
    assert "broken.jpg" in err and "trunc.jpg" in err and "truncated" in err
    code, out, _ = _run(["calibrate", str(tmp_path / "sub"), "--json", "-q"], capsys)
    rows = [json.loads(x) for x in out.strip().splitlines()]
    errors = [r for r in rows if "error" in r]
    assert len(rows) == 4 and len(errors) == 2
    assert all(set(r) == {"path", "error"} for r in errors)


def test_empty_folder_missing_file_and_glob(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, out, err = _run(["calibrate", str(tmp_path / "empty")], capsys)
    assert code == 1 and "no images found" in err and out == ""
    code, out, err = _run(["calibrate", str(tmp_path / "nope.jpg")], capsys)
    assert code == 1 and "no such file" in err
    _photo(tmp_path / "g1.jpg")
    _photo(tmp_path / "g2.jpg", seed=4)
    code, out, _ = _run(["calibrate", str(tmp_path / "g*.jpg"), "--json", "-q"], capsys)
    assert code == 0 and len(out.strip().splitlines()) == 2


def test_exif_rotation_is_honoured(tmp_path, capsys):
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    path = _photo(tmp_path / "rot.jpg", 320, 240, exif=exif)
    code, out, _ = _run(["calibrate", str(path), "--json", "-q"], capsys)
    row = json.loads(out)
    assert code == 0 and (row["width"], row["height"]) == (240, 320)


def test_exif_focal_length_prior_by_default(tmp_path, capsys):
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 50  # 35 mm equivalent
    exif.get_ifd(0x8769)[0xA002], exif.get_ifd(0x8769)[0xA003] = 3600, 2400  # a scaled copy
    path = _photo(tmp_path / "exif.jpg", 360, 240, exif=exif)
    truth = math.degrees(2 * math.atan(12 / 50))
    for flags in ([], ["--use-exif"]):  # the default; the old flag still works, doing nothing
        code, out, _ = _run(["calibrate", str(path), "--json", "-q", *flags], capsys)
        row = json.loads(out)
        assert code == 0 and row["vfov_source"] == "exif"
        assert row["vfov_deg"] == pytest.approx(truth, abs=0.05)
        assert row["vfov_std_deg"] == pytest.approx(
            0.02 * math.sin(math.radians(truth)) * 180 / math.pi, rel=0.01
        )
    code, out, _ = _run(["calibrate", str(path), "--json", "--no-exif", "-q"], capsys)
    assert json.loads(out)["vfov_source"] != "exif"
    code, out, _ = _run(["calibrate", str(path), "--json", "--vfov-deg", "30", "-q"], capsys)
    assert json.loads(out)["vfov_deg"] == pytest.approx(30, abs=0.05)
    # No pixel dimensions to check the focal length against: the network decides, and says why.
    del exif.get_ifd(0x8769)[0xA002], exif.get_ifd(0x8769)[0xA003]
    bare = _photo(tmp_path / "bare.jpg", 360, 240, exif=exif)
    code, out, _ = _run(["calibrate", str(bare), "--json", "-q"], capsys)
    row = json.loads(out)
    assert row["vfov_source"] != "exif"
    assert any("no pixel dimensions" in w for w in row["warnings"])


def test_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--no-such-flag", "x.jpg"])
    assert exc.value.code == 2
    assert _run(["calibrate"], capsys)[0] == 2
    assert _run(["calibrate", "x.jpg", "--vfov-deg", "200"], capsys)[0] == 2
    # Training: a bad override or backbone is refused before any data is read.
    for bad, says in (
        (["--set", "zoom=abc"], "'zoom=abc': expected a number"),
        (["--set", "nonsense=1"], "unknown config key 'nonsense'"),
        (["--backbone", "resnet"], "unknown backbone 'resnet'"),
        (["--set", "head=attention"], "unknown head 'attention'"),
    ):
        code, _, err = _run(
            ["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), *bad], capsys
        )
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_data_crop_cli(tmp_path, capsys):
    from photocal.imageio import write_image

    img = np.zeros((256, 512, 3), np.float32)
    img[:128] = 1.0
    write_image(tmp_path / "pano.png", img)
    code, _, err = _run(
        [
            "data",
            "crop",
            str(tmp_path / "pano.png"),
            "--vfov-deg",
            "60",
            "--pitch-deg",
            "10",
            "--roll-deg",
            "0",
            "--yaw-deg",
            "0",
            "--size",
            "160x120",
            "-o",
            str(tmp_path / "crop.png"),
        ],
        capsys,
    )
    assert code == 0, err
    crop = np.asarray(Image.open(tmp_path / "crop.png"))
    assert crop.shape == (120, 160, 3)
    # Pitch up 10 deg: horizon at row 60 + f tan(10 deg), f = 60 / tan(30 deg).
    row = 60 + 60 / math.tan(math.radians(30)) * math.tan(math.radians(10))
    col = crop[:, 80, 0].astype(float)
    assert col[int(row) - 2] > 200 and col[int(row) + 2] < 50
    code, _, err = _run(
        [
            "data",
            "crop",
            str(tmp_path / "pano.png"),
            "--vfov-deg",
            "0",
            "-o",
            str(tmp_path / "x.png"),
        ],
        capsys,
    )
    assert code == 2 and "--vfov-deg 0 is impossible" in err  # a usage error, before any work
    code, _, err = _run(
        [
            "data",
            "crop",
            str(tmp_path / "missing.exr"),
            "--vfov-deg",
            "50",
            "-o",
            str(tmp_path / "x.png"),
        ],
        capsys,
    )
    assert code == 1 and "no such file" in err
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "data",
                "crop",
                str(tmp_path / "pano.png"),
                "--vfov-deg",
                "50",
                "--size",
                "big",
                "-o",
                str(tmp_path / "x.png"),
            ]
        )
    assert exc.value.code == 2


@pytest.mark.parametrize("module", ["photocal", "photocal.cli"])
def test_console_script_runs(module):
    out = subprocess.run(
        [sys.executable, "-m", module, "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("photocal ")


def test_heic_input(tmp_path, capsys):
    pillow_heif = pytest.importorskip("pillow_heif")
    pillow_heif.register_heif_opener()
    src = _photo(tmp_path / "src.png", 300, 200)
    Image.open(src).save(tmp_path / "photo.heic")
    code, out, _ = _run(["calibrate", str(tmp_path / "photo.heic"), "--json", "-q"], capsys)
    row = json.loads(out)
    assert code == 0 and (row["width"], row["height"]) == (300, 200)


def test_batch_output_file_resumes(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    for i in range(3):
        _photo(tmp_path / "in" / f"p{i}.jpg", seed=i)
    (tmp_path / "in" / "bad.jpg").write_bytes(b"nope")
    log = tmp_path / "cams.jsonl"
    code, out, _ = _run(["calibrate", str(tmp_path / "in"), "-o", str(log), "-q"], capsys)
    assert code == 1 and len(log.read_text().splitlines()) == 4
    # Rerun: the three done photos are skipped, only the failed one is tried again.
    code, out, err = _run(["calibrate", str(tmp_path / "in"), "-o", str(log), "-q"], capsys)
    assert code == 1 and "3 inputs already" in err
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(rows) == 5 and sum("error" in r for r in rows) == 2
    (tmp_path / "in" / "bad.jpg").unlink()
    code, _, _ = _run(["calibrate", str(tmp_path / "in"), "-o", str(log), "-q"], capsys)
    assert code == 0


def test_a_resumed_output_knows_a_photo_however_its_path_is_spelt(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for i in range(2):
        _photo(tmp_path / f"p{i}.jpg", seed=i)
    code, _, _ = _run(["calibrate", "p0.jpg", "-o", "cams.jsonl", "-q"], capsys)
    assert code == 0
    code, _, err = _run(
        ["calibrate", str(tmp_path / "p0.jpg"), "./p1.jpg", "-o", "cams.jsonl", "-q"], capsys
    )
    assert code == 0 and "1 inputs already in cams.jsonl" in err
    rows = [json.loads(x)["path"] for x in (tmp_path / "cams.jsonl").read_text().splitlines()]
    assert rows == ["p0.jpg", "p1.jpg"]


def test_data_fetch_names_an_unknown_source(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "fetch", str(tmp_path), "--sources", "blender,sun360"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown source 'sun360'" in err[0] and "stellarium" in err[0]


def test_images_too_small_are_refused_and_the_batch_goes_on(tmp_path, capsys):
    for w, h in ((1, 1), (10, 10), (400, 20)):
        _photo(tmp_path / f"tiny{w}x{h}.png", w, h)
    _photo(tmp_path / "ok.png")
    code, out, err = _run(["calibrate", str(tmp_path), "--json", "-q"], capsys)
    rows = [json.loads(x) for x in out.strip().splitlines()]
    bad = [r for r in rows if "error" in r]
    assert code == 1 and len(rows) == 4 and len(bad) == 3
    assert all("too small to calibrate" in r["error"] and "32 px" in r["error"] for r in bad)
    assert "1 calibrated, 3 failed" in err


def test_json_has_warnings_and_no_stray_warning_key(tmp_path, capsys):
    _photo(tmp_path / "wide.png", 800, 200)  # an unusual aspect ratio earns a warning
    code, out, _ = _run(["calibrate", str(tmp_path / "wide.png"), "--json", "-q"], capsys)
    row = json.loads(out)
    assert code == 0 and row["warnings"] and "warning" not in row


def test_overlays_of_same_named_inputs_are_all_kept(tmp_path, capsys):
    for sub in ("day", "night"):
        (tmp_path / sub).mkdir()
        _photo(tmp_path / sub / "x.jpg", seed=len(sub))
    _photo(tmp_path / "night" / "x.png", seed=7)
    _photo(tmp_path / "day" / "x.jpeg", seed=8)  # would be day/x.jpg too
    ov = tmp_path / "ov"
    code, _, err = _run(
        ["calibrate", str(tmp_path / "day"), str(tmp_path / "night"), "-q", "--overlay", str(ov)],
        capsys,
    )
    assert code == 0 and "4 calibrated, 0 failed" in err
    made = sorted(p.relative_to(ov).as_posix() for p in ov.rglob("*.jpg"))
    assert made == ["day/x.jpeg.jpg", "day/x.jpg.jpg", "night/x.jpg", "night/x.png.jpg"]


def test_links_are_named_as_given_in_overlays_and_exports(tmp_path, capsys):
    (tmp_path / "lk").mkdir()
    (tmp_path / "elsewhere").mkdir()
    _photo(tmp_path / "lk" / "a.jpg")
    _photo(tmp_path / "elsewhere" / "x.jpg", seed=2)
    (tmp_path / "lk" / "b.jpg").symlink_to("../elsewhere/x.jpg")
    (tmp_path / "lk" / "c.jpg").symlink_to("a.jpg")  # the same photo under a second name
    ov, ex = tmp_path / "ov", tmp_path / "ex"
    args = ["calibrate", str(tmp_path / "lk"), "-q", "--overlay", str(ov)]
    code, _, err = _run([*args, "--export", "json", "--export-dir", str(ex)], capsys)
    assert code == 0 and "3 calibrated, 0 failed" in err
    assert sorted(p.name for p in ov.iterdir()) == ["a.jpg", "b.jpg", "c.jpg"]
    assert sorted(p.name for p in ex.iterdir()) == [
        "a.camera.json",
        "b.camera.json",
        "c.camera.json",
    ]


def test_an_overlay_never_overwrites_a_photo(tmp_path, capsys):
    photo = _photo(tmp_path / "x.jpg")
    before = photo.read_bytes()
    for folder in (tmp_path, tmp_path / "."):
        code, _, err = _run(["calibrate", str(photo), "-q", "--overlay", str(folder)], capsys)
        assert code == 2 and "would overwrite that photo" in err and err.count("\n") == 1
    assert photo.read_bytes() == before
    # In a batch one such photo refuses the run before any overlay is written.
    png = _photo(tmp_path / "y.png", seed=3)
    code, _, _ = _run(["calibrate", str(png), str(photo), "--overlay", str(tmp_path)], capsys)
    assert code == 2 and photo.read_bytes() == before
    assert not (tmp_path / "y.png.jpg").exists()


def test_output_file_drops_a_partial_last_line_on_resume(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    for i in range(3):
        _photo(tmp_path / "in" / f"p{i}.jpg", seed=i)
    log = tmp_path / "cams.jsonl"
    code, _, _ = _run(["calibrate", str(tmp_path / "in" / "p0.jpg"), "-o", str(log), "-q"], capsys)
    assert code == 0
    with open(log, "a") as f:  # a crash in the middle of writing the next line
        f.write('{"path": "' + str(tmp_path / "in" / "p1.jpg") + '", "vfov_d')
    code, _, err = _run(["calibrate", str(tmp_path / "in"), "-o", str(log), "-q"], capsys)
    assert code == 0 and "dropped a partial last line" in err and "1 inputs already" in err
    rows = [json.loads(x) for x in log.read_text().splitlines()]  # every line parses
    assert sorted(r["path"].rsplit("/", 1)[1] for r in rows) == ["p0.jpg", "p1.jpg", "p2.jpg"]


def test_output_file_keeps_a_whole_last_line_and_refuses_what_is_not_json_lines(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    photo = _photo(tmp_path / "in" / "p0.jpg")
    other = _photo(tmp_path / "in" / "p1.jpg", seed=1)
    log = tmp_path / "cams.jsonl"
    code, _, _ = _run(["calibrate", str(photo), "-o", str(log), "-q"], capsys)
    assert code == 0
    log.write_text(log.read_text().rstrip("\n"))  # whole, but its newline lost
    code, _, err = _run(["calibrate", str(photo), str(other), "-o", str(log), "-q"], capsys)
    assert code == 0 and "1 inputs already" in err and "dropped" not in err
    assert len([json.loads(x) for x in log.read_text().splitlines()]) == 2
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes line 1\nmy notes line 2")
    for target, says in ((notes, "is not a JSON Lines file (line 1)"), (photo, "not a JSON"),
                         (tmp_path / "in", "is a folder")):  # fmt: skip
        before = target.read_bytes() if target.is_file() else None
        code, out, err = _run(["calibrate", str(other), "-o", str(target)], capsys)
        assert code == 2 and out == "" and says in err and len(err.strip().splitlines()) == 1
        assert before is None or target.read_bytes() == before  # untouched


@pytest.mark.parametrize(
    "args, says",
    [
        (["--threads", "-1"], "--threads: -1 is impossible"),
        (["--bogus"], "photocal calibrate: error: unrecognized arguments: --bogus"),
        (["--vfov-deg", "-5"], "strictly between 0 and 180 degrees"),
        (["--vfov-deg", "60", "--focal-px", "500"], "--vfov-deg and --focal-px conflict"),
        (["--focal-px", "0"], "--focal-px 0 is impossible"),
        (["--roll-deg", "95"], "--roll-deg 95 is impossible"),
        (["--overlay", "/proc/nope/deeper"], "--overlay /proc/nope/deeper: cannot create"),
        ([], "none.safetensors: no such file"),
    ],
)
def test_calibrate_usage_errors_come_before_any_work(tmp_path, capsys, args, says):
    photo = _photo(tmp_path / "a.jpg")
    # A model that does not exist is refused last: each of these must be found before it.
    code, out, err = _run(
        ["calibrate", str(photo), "--model", str(tmp_path / "none.safetensors"), *args], capsys
    )
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1 and says in lines[0], err


def test_an_unknown_flag_is_said_by_the_command_it_was_given_to(capsys):
    for argv, prog in ((["--bogus", "calibrate", "x.jpg"], "photocal"),
                       (["calibrate", "x.jpg", "--bogus"], "photocal calibrate")):  # fmt: skip
        code, out, err = _run(argv, capsys)
        assert code == 2 and out == ""
        assert err.strip() == f"{prog}: error: unrecognized arguments: --bogus"


def test_a_resumed_output_refuses_other_settings(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    for i in range(2):
        _photo(tmp_path / "in" / f"p{i}.jpg", seed=i)
    log = tmp_path / "cams.jsonl"
    base = ["calibrate", str(tmp_path / "in"), "-o", str(log), "-q"]
    assert _run([*base, "--no-refine"], capsys)[0] == 0
    rows = log.read_text()
    code, out, err = _run([*base, "--vfov-deg", "60"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "other settings" in err and "vfov_deg None then, 60.0 now" in err
    assert "refine False then, True now" in err and log.read_text() == rows  # untouched
    code, _, err = _run([*base, "--no-refine"], capsys)  # the same settings: resumed
    assert code == 0 and "2 inputs already" in err and log.read_text() == rows


def test_a_model_that_does_not_load_is_a_usage_error(tmp_path, capsys):
    from photocal.calibrator import default_model_path

    photo = _photo(tmp_path / "a.jpg")
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(default_model_path("torch").read_bytes()[:3000])
    (tmp_path / "notes.onnx").write_text("not a model")
    for model, backend, says in (
        (cut, "torch", "not a photocal checkpoint"),
        (tmp_path / "notes.onnx", "onnx", "not an ONNX model"),
        (photo, "onnx", "the onnx backend runs .onnx models"),
    ):
        code, out, err = _run(
            ["calibrate", str(photo), str(photo), "--model", str(model), "--backend", backend],
            capsys,
        )
        lines = err.strip().splitlines()  # no progress bar: nothing was started
        assert code == 2 and out == "" and len(lines) == 1, err
        assert f"--model {model}: " in lines[0] and says in lines[0], err


def test_export_writes_every_camera_of_a_resumed_batch(tmp_path, capsys):
    for sub in ("day", "night"):
        (tmp_path / sub).mkdir()
        _photo(tmp_path / sub / "x.jpg", seed=len(sub))
    log, out = tmp_path / "cams.jsonl", tmp_path / "colmap"
    args = ["--export", "colmap", "--export-dir", str(out), "-o", str(log), "-q"]
    code, _, err = _run(["calibrate", str(tmp_path / "day" / "x.jpg"), *args], capsys)
    assert code == 0 and "1 camera exported as colmap: 4 files" in err
    # The rerun calibrates only the new photo, and the batch file holds both cameras.
    both = [str(tmp_path / "day"), str(tmp_path / "night")]
    code, _, err = _run(["calibrate", *both, *args], capsys)
    assert code == 0 and "1 inputs already" in err and "2 cameras exported" in err
    rows = {json.loads(x)["path"]: json.loads(x) for x in log.read_text().splitlines()}
    cameras = [x.split() for x in (out / "cameras.txt").read_text().splitlines() if x[0] != "#"]
    gravity = json.loads((out / "gravity.json").read_text())["images"]
    assert sorted(gravity) == ["day/x.jpg", "night/x.jpg"] and len(cameras) == 2
    for name, g in gravity.items():
        row = rows[str(tmp_path / name)]
        cam = cameras[g["camera_id"] - 1]
        assert cam[1:4] == ["SIMPLE_PINHOLE", str(row["width"]), str(row["height"])]
        assert math.isclose(float(cam[4]), row["focal_px"], rel_tol=1e-9)


def test_export_flags_are_checked_before_any_work(tmp_path, capsys):
    photo = str(_photo(tmp_path / "p.jpg"))
    for argv, says in (
        (["--export", "colmap"], "--export colmap needs --export-dir"),
        (["--export-dir", str(tmp_path / "o")], "--export-dir needs --export FORMAT"),
        (["--export", "json", "--export-dir", "o", "--camera-height", "0"], "--camera-height 0"),
        (["--camera-height", "-1"], "it needs --export FORMAT"),  # not silently left unused
    ):
        code, out, err = _run(["calibrate", photo, *argv], capsys)
        assert code == 2 and out == "" and says in err and len(err.strip().splitlines()) == 1
    for argv, says in (
        (["--export", "fbx", "--export-dir", "o"], "invalid choice: 'fbx'"),
        (["--no-exif", "--use-exif"], "not allowed with argument"),
        (["--export", "json", "--export-dir", "o", "--camera-height", "inf"], "not a finite"),
        (["--vfov-deg", "nan"], "nan is not a finite number"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["calibrate", photo, *argv])
        assert exc.value.code == 2 and says in capsys.readouterr().err


def test_outputs_that_cannot_be_written_are_refused_before_any_work(tmp_path, capsys):
    photo = _photo(tmp_path / "a.jpg")
    (tmp_path / "afile").write_text("a file, not a folder")
    bad = str(tmp_path / "afile" / "out.png")
    for argv, flag in (
        (["insert", str(photo), "--mesh", "cone", "--at", "160,200", "--vfov-deg", "50",
          "--pitch-deg", "0", "--roll-deg", "0", "-o", bad], "-o"),
        (["transfer", str(photo), "--box", "100,100,200,200", "--to", str(photo), "-o", bad],
         "-o"),
        (["explain", str(photo), "-o", bad], "-o"),
        (["explain", str(photo), "-o", str(tmp_path / "ok.png"), "--npy",
          str(tmp_path / "afile" / "f.npy")], "--npy"),
        (["search", "--db", str(tmp_path / "none.sqlite"), "--horizon", "0.4,0.5", "--montage",
          bad], "--montage"),
    ):  # fmt: skip
        code, out, err = _run(argv, capsys)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "cannot write there" in lines[0], (argv, err)
        assert f"{flag} {tmp_path / 'afile'}" in lines[0], err
    code, _, err = _run(["insert", str(photo), "--mesh", "cone", "--at", "160,200", "--light",
                         "sky", "--envmap", str(photo), "-o", str(tmp_path / "i.png")],
                        capsys)  # fmt: skip
    assert code == 2 and "--light sky and --envmap" in err and "conflict" in err


def test_a_folder_walk_takes_gif_and_avif_and_reports_a_broken_link(tmp_path, capsys):
    src = _photo(tmp_path / "src.png")
    (tmp_path / "in").mkdir()
    for fmt in ("gif", "avif"):
        Image.open(src).save(tmp_path / "in" / f"x.{fmt}")
    (tmp_path / "in" / "gone.jpg").symlink_to(tmp_path / "nothere.jpg")
    code, out, err = _run(["calibrate", str(tmp_path / "in"), "--json"], capsys)
    rows = {Path(r["path"]).name: r for r in map(json.loads, out.splitlines())}
    assert code == 1 and set(rows) == {"x.gif", "x.avif", "gone.jpg"}
    assert "vfov_deg" in rows["x.gif"] and "vfov_deg" in rows["x.avif"]
    assert "a link to nothing" in rows["gone.jpg"]["error"]


@pytest.mark.parametrize(
    "args, says",
    [
        (["--crops-per-panorama", "0"], "train crops per panorama must be 1 or more, got 0"),
        (["--eval-crops-per-panorama", "-3"], "val crops per panorama must be 1 or more"),
        (["--shard-size", "0"], "the shard size must be 1 or more crops, got 0"),
        (["--effective-heights", "56", "24"], "0 < MIN <= MAX, got 56 24"),
        (["--extreme-pitch-share", "1.5"], "within 0-1, got 1.5"),
    ],
)
def test_data_build_refuses_values_it_cannot_use_before_any_work(tmp_path, capsys, args, says):
    out = tmp_path / "ds"
    code, _, err = _run(["data", "build", "--panoramas", str(tmp_path / "none"), "--out",
                         str(out), *args], capsys)  # fmt: skip
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and says in lines[0], err
    assert not out.exists()


def test_data_export_refuses_a_long_side_it_cannot_render(tmp_path, capsys):
    code, _, err = _run(["data", "export", "--panoramas", str(tmp_path), "--dataset",
                         str(tmp_path), "--out", str(tmp_path / "e"), "--long-side", "0"],
                        capsys)  # fmt: skip
    assert code == 2 and err.strip() == (
        "photocal data export: error: --long-side 0 is impossible: give 8 pixels or more"
    )


def test_files_that_are_not_what_a_command_needs_are_said_in_one_line(tmp_path, capsys):
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    junk_db = tmp_path / "study.sqlite"
    junk_db.write_bytes(b"not a database at all" * 100)
    cases = [
        (["data", "fetch", str(a_file)], f"{a_file}: already exists, and is not a folder"),
        (["study", "analyse", "--db", str(junk_db), "--pairs", str(tmp_path), "--out",
          str(tmp_path / "an")], f"{junk_db}: not a study database"),
    ]  # fmt: skip
    for args, says in cases:
        code, _, err = _run(args, capsys)
        assert code == 1 and err.strip().count("\n") == 0 and says in err, (args, err)


def test_threads_are_capped_at_the_cores_and_leave_torch_unloaded():
    import os

    from photocal.cli.common import threads

    cores = len(os.sched_getaffinity(0))
    assert threads("1000") == cores and threads("1") == 1 and threads("0") == 0
    # On the default ONNX backend a thread count does not import torch (seconds of start-up).
    code = (
        "import sys; from photocal.cli import main; "
        "rc = main(['calibrate', '--example', '--threads', '1', '-q']); "
        "print(rc, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["0", "False"], out.stderr


def test_a_reader_that_goes_away_stops_it_quietly(tmp_path):
    # `photocal ... | head`: the pipe closes under the writer; no error line, the pipe's status.
    for k in range(12):
        _photo(tmp_path / f"{k:02d}.jpg", seed=k)
    cmd = (
        f"'{sys.executable}' -m photocal calibrate '{tmp_path}' --json -q --no-refine "
        "| head -c 10 > /dev/null; echo ${PIPESTATUS[0]}"
    )
    out = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, check=True)
    assert out.stderr == "" and out.stdout.strip() == "141"


def test_every_help_text_reads_as_written():
    # argparse formats help= strings with %, not descriptions: a "%%" must not show.
    import argparse

    from photocal.cli import build_parser

    def parsers(p):
        yield p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    yield from parsers(sub)

    for p in parsers(build_parser()):
        text = p.format_help()
        assert "%%" not in text and "%(" not in text, p.prog


def test_a_folder_scan_leaves_out_hidden_files_and_hidden_folders_alike(tmp_path, capsys):
    from photocal.imageio import find_images

    root = tmp_path / ".photos"  # a hidden folder given by name is looked into
    for rel in ("a.jpg", "sub/b.jpg", "sub/.c.jpg", "sub/.cache/d.jpg", ".thumbs/e.jpg"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        _photo(root / rel)
    assert [p.relative_to(root).as_posix() for p in find_images(root)] == ["a.jpg", "sub/b.jpg"]
