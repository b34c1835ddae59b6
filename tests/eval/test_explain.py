"""Smoothed guided backpropagation: the guided rule checked by hand, and what it shows."""

import math

import cv2
import numpy as np
import pytest
import torch
from manhattan import manhattan_image
from PIL import Image
from torch import nn

from photocal import Calibrator
from photocal.camera import Camera
from photocal.cli import main
from photocal.eval.explain import focus_map, guided, photo_gradient
from photocal.preprocess import Preprocess, letterbox_box, to_effective_resolution


def test_guided_backprop_matches_a_hand_computed_gradient():
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0, -2, 0.5], [0.3, 1, -1], [-1, 0.5, 2], [2, 1, 1]]))
        net[0].bias.copy_(torch.tensor([0.1, -0.2, 0.0, -5.0]))
        net[2].weight.copy_(torch.tensor([[1.5, -2.0, -0.7, 3.0]]))
    x = torch.tensor([[0.5, -0.3, 0.8]], requires_grad=True)
    guided(net)(x).sum().backward()
    w1, w2 = net[0].weight.detach(), net[2].weight.detach()[0]
    h = w1 @ x.detach()[0] + net[0].bias.detach()  # [1.6, -1.15, 0.95, -3.2]
    g = w2 * (h > 0) * (w2 > 0)  # through the ReLU: active units, positive gradients only
    assert torch.allclose(x.grad[0], w1.T @ g)
    assert not torch.allclose(x.grad[0], w1.T @ (w2 * (h > 0)))  # plain backprop differs here


@pytest.mark.parametrize("shape", [(360, 480), (640, 427), (1001, 333), (40, 70)])
def test_the_map_goes_back_to_the_photo_by_the_preprocessing_s_adjoint(shape):
    # <P x, g> = <x, P^T g> for the preprocessing P (area downsampling, then the letterbox's
    # bilinear scaling) run by OpenCV itself on a float image
    pre = Preprocess()
    rng = np.random.default_rng(1)
    x = rng.random(shape).astype(np.float32)
    g = rng.standard_normal((1, pre.input_size, pre.input_size)).astype(np.float32)
    small = to_effective_resolution(x, pre.effective_height)
    x0, y0, nw, nh = letterbox_box(small.shape[1], small.shape[0], pre.input_size)
    px = cv2.resize(small, (nw, nh), interpolation=cv2.INTER_LINEAR)
    back = photo_gradient(g, shape, pre)
    assert back.shape == (1, *shape)
    forward = float((px * g[0, y0 : y0 + nh, x0 : x0 + nw]).sum())
    assert forward == pytest.approx(float((x * back[0]).sum()), rel=1e-4)


@pytest.fixture(scope="module")
def calib():
    return Calibrator.load(backend="torch")  # gradients: the PyTorch network


def _share_near_lines(calib, net, n: int, seed: int) -> float:
    """The roll head's share of focus mass within 3 px of the lines of a drawing of ``n``
    lines, over the share of pixels there."""
    cam = Camera.from_vfov(480, 360, math.radians(55), math.radians(5), math.radians(8))
    img = manhattan_image(cam, seed=seed, n=n)
    near = cv2.dilate((img.min(-1) < 150).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    focus = focus_map(calib, img, "roll", samples=25, net=net)
    assert focus.shape == img.shape[:2] and 0 <= focus.min() and focus.max() == 1.0
    return float(focus[near].sum() / focus.sum() / near.mean())


def test_the_roll_head_looks_at_the_lines_of_a_line_drawing(calib):
    # measured (docs/EXPLAIN.md): 8 lines 3.1-4.2x over six drawings, 20 lines 2.1-2.5x; the
    # denser the drawing, the more of the frame lies within 3 px of a line
    net = guided(calib.model)
    sparse = [_share_near_lines(calib, net, 8, seed) for seed in range(4)]
    assert np.mean(sparse) >= 3.0, sparse
    dense = [_share_near_lines(calib, net, 20, seed) for seed in range(2)]
    assert min(dense) >= 2.0, dense


def test_cli_explain_writes_the_overlay_and_the_maps(calib, tmp_path):
    from photocal.calibrator import example_photo_path
    from photocal.imageio import read_rgb

    out, npy = tmp_path / "focus.png", tmp_path / "focus.npy"
    args = ["explain", str(example_photo_path()), "--samples", "4", "-o", str(out)]
    assert main(args + ["--npy", str(npy)]) == 0
    maps = np.load(npy)
    assert maps.shape == (3, 600, 800) and read_rgb(out).shape == (600, 3 * 800 + 16, 3)
    assert main(args + ["--param", "vfov", "--samples", "0"]) == 2
    onnx = ["--model", str(example_photo_path().parents[1] / "models" / "default.onnx")]
    assert main(args + onnx) == 2  # gradients need the PyTorch checkpoint
    assert main(args[:-1] + [str(tmp_path / "focus.txt")]) == 2  # refused before any work
    tiny = tmp_path / "tiny.png"
    Image.fromarray(np.zeros((20, 40, 3), np.uint8)).save(tiny)
    assert main(["explain", str(tiny), "-o", str(out)]) == 1  # too small, as for calibrate
    deep = tmp_path / "new" / "folder" / "roll.npy"
    assert main(args + ["--param", "roll", "--npy", str(deep)]) == 0
    assert np.load(deep).shape == (600, 800)
