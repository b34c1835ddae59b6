import json
import math
import os
import signal

import numpy as np
import pytest

from photocal.data.build import BuildConfig, build_dataset
from photocal.training.train import resolve_config, train


@pytest.fixture(scope="module")
def tiny_dataset(pano_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    cfg = BuildConfig(
        seed=1,
        crops_per_panorama={"train": 6, "val": 4, "test": 2},
        val_scenes=1,
        test_scenes=1,
        shard_size=10,
    )
    build_dataset(pano_folder, out, cfg, progress=False)
    return out


def test_train_writes_a_run_and_resumes(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    overrides = [
        "pretrained=false",
        "input_size=64",
        "batch_size=4",
        "val_every=3",
        "checkpoint_every=2",
        "workers=0",
        "score=vfov",
    ]
    cfg = resolve_config(overrides + ["epochs=1"], data=str(tiny_dataset), out=str(run))
    best = train(cfg, progress=False)
    assert {"roll_median_deg", "pitch_median_deg", "vfov_median_deg"} <= set(best)
    for name in ("config.json", "last.pt", "best.safetensors", "metrics.jsonl"):
        assert (run / name).exists(), name
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [3, 6]  # 24 crops / 4 = 6 steps, validated every 3
    assert json.loads((run / "config.json").read_text())["batch_size"] == 4
    assert (run / "best.safetensors").stat().st_mode & 0o044 == 0o044  # others can read it

    # Resume for a second epoch: the step count goes on from where it stopped (the dataset's
    # folder spelt another way is the same data).
    data = os.path.relpath(tiny_dataset)
    cfg2 = resolve_config(overrides + ["epochs=2"], data=data, out=str(run))
    train(cfg2, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [3, 6, 9, 12]
    assert all(m["score"] == m["vfov_median_deg"] for m in lines)  # score=vfov: its median alone
    with pytest.raises(ValueError, match="holds a run with other score"):  # resumed, summed anew
        other = overrides[:-1] + ["score=roll,pitch,vfov", "epochs=3"]
        train(resolve_config(other, data=data, out=str(run)), progress=False)
    with pytest.raises(ValueError, match="holds a run with other batch_size, lr"):
        train(resolve_config(["lr=0.01", "batch_size=8"], out=str(run)), progress=False)
    # A rerun that names nothing goes on with the run's own settings, not the defaults.
    again = resolve_config(["epochs=3"], out=str(run))
    assert (again.batch_size, again.score, again.input_size) == (4, "vfov", 64)
    train(again, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [3, 6, 9, 12, 15, 18]

    from photocal.calibrator import Calibrator

    calib = Calibrator.load(run / "best.safetensors")
    assert calib.preprocess.input_size == 64


@pytest.mark.parametrize(
    "override, message",
    [
        ("nonsense=1", "unknown config key"),
        ("batch_size", "key=value"),
        ("zoom=abc", "'zoom=abc': expected a number"),
        ("epochs=1.5", "'epochs=1.5': expected an integer"),
        ("pretrained=1", "'pretrained=1': expected true or false"),
        ("zoom=2", "zoom is a share of the training crops"),
        ("field_weight=1", "needs head=spatial"),
        ("batch_size=0", "batch_size must be at least 1"),
        ("score=roll,yaw", "score: unknown parameter 'yaw'"),
        ("score=", "score: unknown parameter ''"),
        ("score=roll,,vfov", "score: unknown parameter ''"),
        ("score=vfov,roll,vfov", "score: a repeated parameter 'vfov'"),
    ],
)
def test_a_bad_override_is_named(override, message):
    with pytest.raises(ValueError, match=message):
        resolve_config([override])


def test_validation_on_photos_sees_them_as_the_calibrator_does(tiny_dataset, pano_folder, tmp_path):
    from photocal.calibrator import Calibrator
    from photocal.data.build import export_labelled_folder
    from photocal.imageio import read_rgb
    from photocal.training.train import photo_batches

    photos = tmp_path / "photos"
    export_labelled_folder(pano_folder, tiny_dataset, photos, split="val", progress=False)
    kept = json.loads((photos / "labels.json").read_text())
    (photos / kept.pop()["file"]).unlink()  # 3 photos, against the shards' 4 validation crops
    (photos / "labels.json").write_text(json.dumps(kept))
    run = tmp_path / "run"
    overrides = ["pretrained=false", "input_size=64", "batch_size=4", "val_every=3", "workers=0",
                 "epochs=1", f"val_photos={photos}"]  # fmt: skip
    train(resolve_config(overrides, data=str(tiny_dataset), out=str(run)), progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["n"] for m in lines] == [3, 3]  # the folder's photos, not the shards' crops
    # The batches are the calibrator's own network inputs, and the labels the folder's.
    calib = Calibrator.load(run / "best.safetensors", backend="torch", flip_tta=False)
    (images, labels), *_ = photo_batches(photos, calib.preprocess, 1.6)
    first = json.loads((photos / "labels.json").read_text())[0]
    want = calib.preprocess(read_rgb(photos / first["file"]))
    assert np.array_equal(images[0].numpy(), want)
    assert math.isclose(math.degrees(labels[0]["vfov"]), first["vfov_deg"])
    # the best validation's errors are the calibrator's, network alone, on those photos
    errs = []
    for x in json.loads((photos / "labels.json").read_text()):
        got = calib.calibrate_json(read_rgb(photos / x["file"]), refine=False)["vfov_deg"]
        errs.append(abs(got - x["vfov_deg"]))
    best = min(lines, key=lambda m: m["score"])
    assert math.isclose(best["vfov_median_deg"], float(np.median(errs)), abs_tol=0.05)
    twice = overrides[:-1] + [f"val_photos={photos},{photos}"]  # the folders add up
    train(resolve_config(twice, data=str(tiny_dataset), out=str(tmp_path / "r1")), progress=False)
    assert json.loads((tmp_path / "r1" / "metrics.jsonl").read_text().splitlines()[0])["n"] == 6
    with pytest.raises(ValueError, match="no such folder"):
        bad = overrides[:-1] + [f"val_photos={tmp_path / 'missing'}"]
        train(resolve_config(bad, data=str(tiny_dataset), out=str(tmp_path / "r2")), progress=False)


def test_the_validation_score_sums_the_medians_named():
    from photocal.training.train import validation_metrics

    errs = {"roll": np.array([1.0, 3.0]), "pitch": np.array([2.0, 2.0]), "vfov": np.array([5, 9.0])}
    assert validation_metrics(errs, 0.0)["score"] == 2 + 2 + 7
    assert resolve_config(["score=vfov"]).score_params == ("vfov",)
    assert validation_metrics(errs, 0.0, ("vfov",))["score"] == 7


def test_config_errors(tmp_path):
    assert resolve_config(["lr=1", "zoom=0.5"]).lr == 1.0
    with pytest.raises(ValueError, match="not a photocal dataset"):
        train(resolve_config([], data=str(tmp_path), out=str(tmp_path / "r")), progress=False)


def test_train_with_weight_averaging_gentler_backbone_and_zoom(tiny_dataset, tmp_path):
    cfg = resolve_config(
        [
            "pretrained=false",
            "input_size=64",
            "batch_size=4",
            "workers=0",
            "epochs=1",
            "ema_decay=0.9",
            "backbone_lr_scale=0.1",
            "zoom=0.5",
        ],
        data=str(tiny_dataset),
        out=str(tmp_path / "run"),
    )
    best = train(cfg, progress=False)
    assert best["step"] == 6
    import torch

    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert "ema" in ck and len(ck["optimizer"]["param_groups"]) == 2
    lrs = [g["lr"] for g in ck["optimizer"]["param_groups"]]
    assert lrs[0] == pytest.approx(0.1 * lrs[1])


def test_perceptual_weights_favour_noticeable_errors():
    import math

    import numpy as np
    import torch

    from photocal.bins import default_bins
    from photocal.training.train import perceptual_weights

    bins = default_bins()
    truth = {"vfov": math.radians(60), "pitch": 0.0, "roll": 0.0}
    # Two samples: the network is right about the first and 15 deg off in roll on the second.
    logits = {}
    for head, values in (
        ("psi", [0.0, math.radians(15)]),
        ("rho", [0.0, 0.0]),
        ("vfov", [math.radians(60)] * 2),
    ):
        logits[head] = torch.log(torch.as_tensor(bins[head].encode(np.array(values))) + 1e-9)
    w = perceptual_weights(logits, [truth, truth], bins, strength=3.0)
    assert w[0] < 1.2 and w[1] > 3.0


def test_fine_tune_from_a_checkpoint_with_perceptual_weights(tiny_dataset, tmp_path):
    first = tmp_path / "a"
    base = ["pretrained=false", "input_size=64", "batch_size=4", "workers=0", "epochs=1"]
    train(resolve_config(base, data=str(tiny_dataset), out=str(first)), progress=False)
    cfg = resolve_config(
        base + [f"init={first / 'best.safetensors'}", "perceptual_weight=2"],
        data=str(tiny_dataset),
        out=str(tmp_path / "b"),
    )
    best = train(cfg, progress=False)
    assert best["step"] == 6
    with pytest.raises(ValueError, match="cannot start"):
        train(
            resolve_config(
                base + [f"init={first / 'best.safetensors'}", "head=spatial"],
                data=str(tiny_dataset),
                out=str(tmp_path / "c"),
            ),
            progress=False,
        )
    from photocal.model import pair_checkpoints

    pair = tmp_path / "pair.safetensors"
    pair_checkpoints(first / "best.safetensors", tmp_path / "b" / "best.safetensors", pair)
    with pytest.raises(ValueError, match="paired checkpoint holds two networks"):
        train(resolve_config(base + [f"init={pair}"], data=str(tiny_dataset),
                             out=str(tmp_path / "d")), progress=False)  # fmt: skip


def test_max_steps_stops_an_equal_step_comparison(tiny_dataset, tmp_path):
    base = [
        "pretrained=false",
        "input_size=64",
        "batch_size=4",
        "workers=0",
        "epochs=3",
        "val_every=2",
    ]
    run = tmp_path / "run"
    train(
        resolve_config(base + ["max_steps=4"], data=str(tiny_dataset), out=str(run)), progress=False
    )
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4]  # validated at the last step, then stopped mid-epoch
    # Rerunning with the same limit does nothing more.
    train(
        resolve_config(base + ["max_steps=4"], data=str(tiny_dataset), out=str(run)), progress=False
    )
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2


def test_zoom_narrows_the_labelled_view_of_some_training_crops(tiny_dataset):
    from photocal.data.dataset import ShardStream
    from photocal.preprocess import Preprocess

    def labels(zoom):
        stream = ShardStream(
            tiny_dataset, "train", Preprocess(input_size=64), augment=True, shuffle=False, zoom=zoom
        )
        return [label for _, label in stream]

    plain, zoomed = labels(0.0), labels(1.0)
    assert len(plain) == len(zoomed) >= 12
    narrower = [z["vfov"] < p["vfov"] for p, z in zip(plain, zoomed, strict=True)]
    assert sum(narrower) >= len(plain) // 2  # all but those whose offset would leave range
    for p, z in zip(plain, zoomed, strict=True):
        s = z["height"] / p["height"]
        assert math.tan(z["vfov"] / 2) == pytest.approx(s * math.tan(p["vfov"] / 2))
        assert z["rho"] == pytest.approx(p["rho"] / s) and z["pitch"] == p["pitch"]


def test_field_targets_follow_each_crop_through_flips_and_zoom(tiny_dataset):
    from photocal.data.dataset import ShardStream, field_targets
    from photocal.preprocess import Preprocess

    stream = ShardStream(
        tiny_dataset,
        "train",
        Preprocess(input_size=64),
        augment=True,
        shuffle=False,
        zoom=0.5,
        field=True,
    )
    samples = [label for _, label in stream]
    assert len(samples) >= 12 and any(x["roll"] < 0 for x in samples)
    for x in samples:
        lat, up = x["field"][0], x["field"][1:]
        assert x["field"].shape == (3, 3, 3)
        # The middle cell is the image centre (to letterbox rounding): latitude = pitch, and
        # up is perpendicular to the horizon of the (possibly mirrored) roll.
        assert lat[1, 1] == pytest.approx(x["pitch"], abs=0.02)
        assert up[:, 1, 1] == pytest.approx([-math.sin(x["roll"]), -math.cos(x["roll"])], abs=0.02)
        if abs(x["roll"]) < 0.5:
            assert lat[0, 1] > lat[1, 1] > lat[2, 1]  # rows go down the image
    x = samples[0]
    mirrored = field_targets(dict(x, roll=-x["roll"]), x["width"], x["height"], 64)
    assert mirrored[0] == pytest.approx(x["field"][0][:, ::-1], abs=1e-6)
    assert mirrored[1] == pytest.approx(-x["field"][1][:, ::-1], abs=1e-6)


def test_train_with_the_perspective_field_as_an_auxiliary_loss(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    cfg = resolve_config(
        [
            "pretrained=false",
            "input_size=64",
            "batch_size=4",
            "workers=0",
            "epochs=1",
            "head=spatial",
            "field_weight=2",
        ],
        data=str(tiny_dataset),
        out=str(run),
    )
    train(cfg, progress=False)
    import torch

    from photocal.calibrator import Calibrator

    ck = torch.load(run / "last.pt", weights_only=False)
    assert ck["field_head"]["weight"].shape == (3, 64, 1, 1)
    metrics = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert 0 < metrics["train_field_l1"] < 3
    calib = Calibrator.load(run / "best.safetensors")  # the saved model has no field head
    assert not any("field" in k for k in calib.model.state_dict())


def test_train_only_one_head_leaves_the_rest_bit_identical(tiny_dataset, tmp_path):
    """Fine-tuning the field of view's head alone: the other heads, the backbone and its
    batch-norm statistics come out exactly as they went in."""
    import torch
    from safetensors.torch import load_file

    first = tmp_path / "a"
    base = ["pretrained=false", "input_size=64", "batch_size=4", "workers=0", "epochs=1"]
    train(resolve_config(base, data=str(tiny_dataset), out=str(first)), progress=False)
    init = first / "best.safetensors"
    args = base + [f"init={init}", "train_only=heads.vfov", "lr=0.01"]
    train(resolve_config(args, data=str(tiny_dataset), out=str(tmp_path / "b")), progress=False)
    before, after = load_file(init), load_file(tmp_path / "b" / "best.safetensors")
    changed = {k for k in before if k.startswith("model.") and not torch.equal(before[k], after[k])}
    assert changed == {"model.heads.vfov.weight", "model.heads.vfov.bias"}
    with pytest.raises(ValueError, match="names no parameter"):
        train(
            resolve_config(
                base + ["train_only=heads.nope"], data=str(tiny_dataset), out=str(tmp_path / "c")
            ),
            progress=False,
        )


def test_distillation_keeps_the_named_heads_near_the_start(tiny_dataset, tmp_path):
    """Learning without forgetting: with the start as its teacher, the model's slope head moves
    less from the start's than without; the loss is zero where model and teacher agree."""
    import torch

    from photocal.model import load_checkpoint
    from photocal.training.train import distill_loss

    first = tmp_path / "a"
    base = ["pretrained=false", "input_size=64", "batch_size=4", "workers=0", "epochs=1"]
    train(resolve_config(base, data=str(tiny_dataset), out=str(first)), progress=False)
    init = first / "best.safetensors"
    start = load_checkpoint(init)[0]
    images = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        assert abs(distill_loss(start(images), start, images, "psi,rho").item()) < 1e-6
    moved = {}
    for w in (0, 50):
        args = base + [f"init={init}", "lr=0.01", f"distill_weight={w}", "distill_heads=psi"]
        train(resolve_config(args, data=str(tiny_dataset), out=str(tmp_path / f"w{w}")), False)
        model = load_checkpoint(tmp_path / f"w{w}" / "best.safetensors")[0]
        with torch.no_grad():
            moved[w] = distill_loss(model(images), start, images, "psi").item()
    assert moved[50] < moved[0]
    with pytest.raises(ValueError, match="needs init"):
        resolve_config(base + ["distill_weight=1"], data=str(tiny_dataset))


@pytest.mark.parametrize("workers", [2, 3])
def test_loader_workers_share_an_epoch_without_overlap(tiny_dataset, workers):
    """With several loader workers every training crop comes once an epoch, none twice."""
    from torch.utils.data import DataLoader

    from photocal.data.dataset import ShardStream, collate
    from photocal.preprocess import Preprocess

    def keys(n):
        stream = ShardStream(tiny_dataset, "train", Preprocess(input_size=32), augment=False,
                             shuffle=True, seed=5, buffer=4)  # fmt: skip
        stream.epoch = 3
        loader = DataLoader(stream, batch_size=2, collate_fn=collate, num_workers=n)
        return sorted(
            (round(lab["rho"], 6), round(lab["vfov"], 6)) for _, labels in loader for lab in labels
        )

    assert keys(workers) == keys(0) and len(keys(0)) == 24


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])  # Ctrl-C; schedulers, docker
def test_ctrl_c_saves_the_run_at_the_end_of_its_step(
    tiny_dataset, tmp_path, monkeypatch, request, sig
):
    import importlib

    import torch

    T = importlib.import_module("photocal.training.train")  # the module, not its function
    step_loss, calls = T._step_loss, []

    def interrupted_at_the_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(sig)  # as Ctrl-C: mid-step
        return step_loss(*args, **kwargs)

    monkeypatch.setattr(T, "_step_loss", interrupted_at_the_third)
    # as in a terminal (a background job, as under CI, ignores Ctrl-C, and so does training)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, before))
    run = tmp_path / "run"
    overrides = ["pretrained=false", "input_size=64", "batch_size=4", "val_every=100",
                 "checkpoint_every=100", "workers=0", "epochs=2"]  # fmt: skip
    cfg = resolve_config(overrides, data=str(tiny_dataset), out=str(run))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    state = torch.load(run / "last.pt", weights_only=False)
    assert state["state"]["step"] == 3  # the step under way when it came was finished, saved
    monkeypatch.setattr(T, "_step_loss", step_loss)
    train(cfg, progress=False)  # resumes there and ends
    # ... where the same run without the interruption ends, to the bit: the resumed epoch
    # replays the shuffle over what it had seen and draws the same augmentations and dropout
    whole = resolve_config(overrides, data=str(tiny_dataset), out=str(tmp_path / "whole"))
    train(whole, progress=False)
    resumed, uninterrupted = (
        torch.load(r / "last.pt", weights_only=False)["model"] for r in (run, tmp_path / "whole")
    )
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)
    assert torch.load(run / "last.pt", weights_only=False)["state"]["step"] == 12


def test_a_damaged_run_or_dataset_is_named_before_any_step(tiny_dataset, tmp_path):
    import shutil

    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"\x80\x04 not a training state")
    cfg = resolve_config(["pretrained=false", "input_size=64", "workers=0"],
                         data=str(tiny_dataset), out=str(run))  # fmt: skip
    with pytest.raises(ValueError, match="last.pt: not a readable training state"):
        train(cfg, progress=False)
    data = tmp_path / "ds"
    shutil.copytree(tiny_dataset, data)
    (data / "val-00000.tar").write_bytes(b"junk")
    cfg = resolve_config(["pretrained=false", "input_size=64", "workers=0"],
                         data=str(data), out=str(tmp_path / "run2"))  # fmt: skip
    with pytest.raises(ValueError, match="val-00000.tar: damaged"):
        train(cfg, progress=False)
    assert not (tmp_path / "run2").exists()  # refused before the run folder is made
