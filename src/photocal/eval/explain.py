"""What the network looks at: smoothed guided backpropagation (the paper's "Feature analysis").

Guided backpropagation (Springenberg et al. 2015) passes a gradient back through a ReLU only
where both the forward input and the gradient are positive; SmoothGrad (Smilkov et al. 2017)
averages it over noisy copies of the input. For one head, the score is the logit of the bin the
network predicts for the clean photo; the map is the per-pixel largest absolute channel of the
averaged gradient, taken from the network's input back through the letterbox into the photo's
own pixels (smoothed over one input pixel, against the checkerboard of strided convolutions)
and scaled to [0, 1] (its 99th percentile is 1).
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
import torch
from torch import nn

from ..preprocess import letterbox_box, to_effective_resolution

__all__ = ["HEAD_OF", "guided", "focus_map", "focus_overlay"]

HEAD_OF = {"roll": "psi", "pitch": "rho", "vfov": "vfov"}


class _GuidedClamp(torch.autograd.Function):
    """A ReLU (or ReLU6) whose backward pass lets through only positive gradients, and only
    where its input was in the active range."""

    @staticmethod
    def forward(ctx, x, upper):
        ctx.save_for_backward(x)
        ctx.upper = upper
        return x.clamp(0.0, upper)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        active = (x > 0) & (x < ctx.upper)
        return grad.clamp(min=0.0) * active, None


class _GuidedReLU(nn.Module):
    def __init__(self, upper: float):
        super().__init__()
        self.upper = upper

    def forward(self, x):
        return _GuidedClamp.apply(x, self.upper)


def guided(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (in eval mode) whose ReLU and ReLU6 pass gradients the guided way."""
    out = copy.deepcopy(model).eval()
    for module in list(out.modules()):
        for child_name, child in list(module.named_children()):
            if isinstance(child, nn.ReLU6):
                setattr(module, child_name, _GuidedReLU(6.0))
            elif isinstance(child, nn.ReLU):
                setattr(module, child_name, _GuidedReLU(float("inf")))
    for p in out.parameters():
        p.requires_grad_(False)
    return out


def focus_map(
    calib,
    image: np.ndarray,
    param: str = "roll",
    samples: int = 25,
    noise: float = 0.15,
    seed: int = 0,
    net: nn.Module | None = None,
) -> np.ndarray:
    """The SGB map ``(H, W)`` float32 in [0, 1] of the head for ``param`` ("roll", "pitch" or
    "vfov") over a uint8 RGB photo, in the photo's pixels. ``net`` is a :func:`guided` copy of
    ``calib.model`` to reuse across calls."""
    if param not in HEAD_OF:
        raise ValueError(f"param must be one of {', '.join(HEAD_OF)}, got {param!r}")
    if samples < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    net = net or guided(calib.model)
    pre = calib.preprocess
    x = torch.from_numpy(pre(image))[None]
    head = HEAD_OF[param]
    with torch.no_grad():
        target = int(net(x)[head][0].argmax())
    sigma = noise * float(x.max() - x.min())
    rng = torch.Generator().manual_seed(seed)
    total = torch.zeros_like(x)
    for _ in range(samples):
        noisy = (x + sigma * torch.randn(x.shape, generator=rng)).requires_grad_(True)
        net(noisy)[head][0, target].backward()
        total += noisy.grad
    grad = (total / samples)[0].abs().amax(0).numpy()  # (S, S)
    # the stride-2 convolutions leave a checkerboard in input pixels: smooth over one
    grad = cv2.GaussianBlur(grad, (0, 0), 1.0)
    # back through the letterbox: the photo's region of the input, at the photo's size
    small = to_effective_resolution(image, pre.effective_height)
    x0, y0, nw, nh = letterbox_box(small.shape[1], small.shape[0], pre.input_size)
    region = np.ascontiguousarray(grad[y0 : y0 + nh, x0 : x0 + nw])
    h, w = image.shape[:2]
    full = cv2.resize(region, (w, h), interpolation=cv2.INTER_LINEAR)
    top = float(np.percentile(full, 99))
    return np.clip(full / top, 0.0, 1.0).astype(np.float32) if top > 0 else full * 0.0


def focus_overlay(image: np.ndarray, focus: np.ndarray, strength: float = 0.6) -> np.ndarray:
    """The photo dimmed to grey with the map over it in colour (uint8 RGB)."""
    colour = cv2.applyColorMap(np.round(focus * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    grey = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    a = (strength * focus)[..., None]
    out = (1 - a) * grey.astype(np.float32) + a * colour[..., ::-1].astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
