from pathlib import Path

import numpy as np
import pytest
import torch

from photocal.bins import default_bins
from photocal.model import (
    HEADS,
    CalibrationNet,
    PairedNet,
    kl_loss,
    load_checkpoint,
    pair_checkpoints,
    save_checkpoint,
    unpair_checkpoint,
)
from photocal.preprocess import Preprocess


@pytest.fixture(scope="module")
def bins():
    return default_bins()


def _targets(bins, n, seed=0):
    rng = np.random.default_rng(seed)
    values = {
        "psi": rng.uniform(-0.3, 0.3, n),
        "rho": rng.uniform(-1, 1, n),
        "vfov": rng.uniform(0.5, 1.3, n),
    }
    return {
        k: torch.from_numpy(bins[k].encode(v, 1.0).astype(np.float32)) for k, v in values.items()
    }


@pytest.mark.parametrize(
    "backbone, head",
    [
        ("efficientnet-lite0", "pool"),
        ("efficientnet-lite0", "spatial"),
        ("efficientnet-lite2", "spatial"),
        ("densenet121", "pool"),
    ],
)
def test_forward_backward_and_loss_decreases(bins, backbone, head):
    torch.manual_seed(0)
    model = CalibrationNet(backbone, pretrained=False, dropout=0.0, head=head)
    x = torch.randn(4, 3, 64, 64)
    targets = _targets(bins, 4)
    logits = model(x)
    assert all(logits[k].shape == (4, 256) for k in HEADS)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        loss, parts = kl_loss(model(x), targets)
        assert torch.isfinite(loss) and set(parts) == set(HEADS)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


@pytest.mark.parametrize("variant", [0, 1, 2])
def test_imagenet_weights_are_loaded_for_every_lite_backbone(variant):
    torch.manual_seed(0)
    name = f"efficientnet-lite{variant}"
    scratch = CalibrationNet(name, pretrained=False).backbone.state_dict()
    trained = CalibrationNet(name, pretrained=True).backbone.state_dict()
    assert scratch.keys() == trained.keys()
    # Every convolution starts from ImageNet, not from the random initialisation.
    convs = [k for k, v in trained.items() if k.endswith("weight") and v.ndim == 4]
    assert len(convs) > 40
    assert all(not torch.equal(scratch[k], trained[k]) for k in convs)
    # BatchNorm statistics come with the weights too (a fresh layer has mean 0, var 1).
    means = [v for k, v in trained.items() if k.endswith("running_mean")]
    assert all(v.abs().sum() > 0 for v in means)


def test_kl_is_zero_for_a_perfect_prediction(bins):
    t = _targets(bins, 3)
    logits = {k: torch.log(v.clamp_min(1e-12)) for k, v in t.items()}
    loss, _ = kl_loss(logits, t)
    assert float(loss) == pytest.approx(0.0, abs=1e-4)


@pytest.mark.parametrize("head", ["pool", "spatial"])
def test_checkpoint_round_trip(bins, tmp_path, head):
    model = CalibrationNet("efficientnet-lite0", pretrained=False, head=head).eval()
    pre = Preprocess(input_size=64, effective_height=40)
    save_checkpoint(tmp_path / "m.safetensors", model, bins, pre, info={"note": "test"})
    loaded, lbins, lpre, info = load_checkpoint(tmp_path / "m.safetensors")
    assert lpre == pre and info == {"note": "test"}
    assert all(np.array_equal(lbins[k].edges, bins[k].edges) for k in bins)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        a, b = model(x), loaded(x)
    for k in HEADS:  # half-precision weights: close, not equal
        assert torch.allclose(torch.softmax(a[k], -1), torch.softmax(b[k], -1), atol=2e-3)
    assert (tmp_path / "m.safetensors").stat().st_size < 10_000_000  # half precision


def test_bad_checkpoints(tmp_path):
    with pytest.raises(ValueError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"junk" * 10)
    with pytest.raises(ValueError, match="not a photocal checkpoint"):
        load_checkpoint(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="unknown backbone"):
        CalibrationNet("resnet9000")
    with pytest.raises(ValueError, match="unknown head"):
        CalibrationNet(head="attention")


def test_a_paired_checkpoint_reads_roll_and_horizon_from_one_network_and_vfov_from_the_other(
    bins, tmp_path
):
    pre = Preprocess(input_size=64, effective_height=40)
    nets = []
    for name, head, seed in (("a", "spatial", 0), ("b", "pool", 1)):
        torch.manual_seed(seed)
        net = CalibrationNet("efficientnet-lite0", pretrained=False, head=head).eval()
        info = {"note": name, "uncertainty_scale": {"network": {"roll": 0.3}}}
        save_checkpoint(tmp_path / f"{name}.safetensors", net, bins, pre, info=info)
        nets.append(load_checkpoint(tmp_path / f"{name}.safetensors")[0])
    out = tmp_path / "pair.safetensors"
    pair_checkpoints(tmp_path / "a.safetensors", tmp_path / "b.safetensors", out)
    paired, pbins, ppre, info = load_checkpoint(out)
    assert isinstance(paired, PairedNet) and ppre == pre
    assert [info["paired"][r]["info"] for r in ("angles", "vfov")] == [{"note": "a"}, {"note": "b"}]
    assert len(info["paired"]["vfov"]["sha256"]) == 64  # each source named, its sigmas not kept
    x = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        got, a, b = paired(x), nets[0](x), nets[1](x)
    for k, want in (("psi", a), ("rho", a), ("vfov", b)):
        assert torch.equal(got[k], want[k]), k
    assert not torch.allclose(a["vfov"], b["vfov"])  # the two networks do differ

    other = {**bins, "vfov": type(bins["vfov"])(np.linspace(0.2, 2.0, 257))}
    save_checkpoint(tmp_path / "c.safetensors", nets[1], other, pre)
    with pytest.raises(ValueError, match="different vfov bins"):
        pair_checkpoints(tmp_path / "a.safetensors", tmp_path / "c.safetensors", out)
    with pytest.raises(ValueError, match="already a paired checkpoint"):
        pair_checkpoints(out, tmp_path / "b.safetensors", tmp_path / "again.safetensors")

    # Each network back out of the pair, as it went in (its sigmas' calibration not kept).
    for role, net, note in (("angles", nets[0], "a"), ("vfov", nets[1], "b")):
        assert (
            unpair_checkpoint(out, role, tmp_path / f"{role}.safetensors")["file"]
            == f"{note}.safetensors"
        )
        back, _, bpre, binfo = load_checkpoint(tmp_path / f"{role}.safetensors")
        assert isinstance(back, CalibrationNet) and bpre == pre and binfo == {"note": note}
        with torch.no_grad():
            assert all(torch.equal(back(x)[k], net(x)[k]) for k in HEADS)
    with pytest.raises(ValueError, match="not a paired checkpoint"):
        unpair_checkpoint(tmp_path / "a.safetensors", "vfov", tmp_path / "x.safetensors")
    with pytest.raises(ValueError, match="no network 'roll'"):
        unpair_checkpoint(out, "roll", tmp_path / "x.safetensors")
    with pytest.raises(ValueError, match="the pair checkpoint itself"):
        unpair_checkpoint(out, "vfov", out)
    with pytest.raises(ValueError, match="written as a .safetensors checkpoint"):
        unpair_checkpoint(out, "vfov", tmp_path / "x.onnx")
    # Nor does a pair overwrite a network it is made of (the network would be lost).
    before = (tmp_path / "a.safetensors").read_bytes()
    with pytest.raises(ValueError, match="the angles checkpoint itself"):
        pair_checkpoints(
            tmp_path / "a.safetensors", tmp_path / "b.safetensors", tmp_path / "a.safetensors"
        )
    assert (tmp_path / "a.safetensors").read_bytes() == before
    with pytest.raises(ValueError, match="written as a .safetensors checkpoint"):
        pair_checkpoints(tmp_path / "a.safetensors", tmp_path / "b.safetensors", tmp_path / "p.jpg")


def test_cli_model_pair(bins, tmp_path, capsys):
    from photocal.cli import main

    net = CalibrationNet("efficientnet-lite0", pretrained=False).eval()
    save_checkpoint(tmp_path / "a.safetensors", net, bins, Preprocess(input_size=64))
    out = tmp_path / "pair.safetensors"
    args = ["model", "pair", "--angles", str(tmp_path / "a.safetensors"), "-o", str(out)]
    assert main(args + ["--vfov", str(tmp_path / "a.safetensors")]) == 0
    assert isinstance(load_checkpoint(out)[0], PairedNet)
    assert "fit-uncertainty" in capsys.readouterr().err
    # Its sigmas are raw until they are fitted, and both info and calibrate say so.
    assert main(["model", "info", str(out)]) == 0
    assert "its sigmas are not calibrated" in capsys.readouterr().err
    photo = Path(__file__).parent / "fixtures" / "canon-6d.jpg"
    assert main(["calibrate", str(photo), "--model", str(out), "-q", "--no-refine"]) == 0
    assert "its sigmas are not calibrated" in capsys.readouterr().err
    assert main(["model", "info"]) == 0  # the shipped model's are
    assert "not calibrated" not in capsys.readouterr().err
    again = ["model", "pair", "--angles", str(out), "--vfov", str(out), "-o", str(out)]
    assert main(again) == 2  # refused before either network is read
    assert "-o " + str(out) + ": would overwrite the input" in capsys.readouterr().err
    assert main(args + ["--vfov", str(tmp_path / "missing.safetensors")]) == 1
    err = capsys.readouterr().err.strip()
    assert "missing.safetensors: no such checkpoint" in err and "\n" not in err
    back = tmp_path / "back.safetensors"
    assert main(["model", "unpair", str(out), "--part", "vfov", "-o", str(back)]) == 0
    err = capsys.readouterr().err
    assert f"{back}: the vfov network of {out} (a.safetensors when paired" in err
    assert isinstance(load_checkpoint(back)[0], CalibrationNet)
    with pytest.raises(SystemExit) as stop:  # argparse's own usage error
        main(["model", "unpair", str(out), "--part", "roll", "-o", str(back)])
    assert stop.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    assert main(["model", "unpair", str(back), "--part", "vfov", "-o", str(out)]) == 1
    assert "not a paired checkpoint" in capsys.readouterr().err
