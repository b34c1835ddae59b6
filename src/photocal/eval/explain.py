"""What the network looks at: smoothed guided backpropagation (the paper's "Feature analysis").

Guided backpropagation (Springenberg et al. 2015) passes a gradient back through a ReLU only
where both the forward input and the gradient are positive; SmoothGrad (Smilkov et al. 2017)
averages it over noisy copies of the input. For one head, the score is the logit of the bin the
network predicts for the clean photo. The averaged gradient with respect to the network's input
is carried back through the preprocessing — the letterbox's bilinear scaling and the area
downsampling to the effective resolution, both linear, so by their adjoints (transposes) — to a
gradient with respect to the photo's own pixels (the uint8 rounding between them is taken as
the identity); the map is its per-pixel largest absolute channel, scaled to [0, 1] (its 99th
percentile is 1).
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
import torch
from torch import nn

from ..preprocess import effective_size, letterbox_box

__all__ = ["HEAD_OF", "guided", "focus_map", "focus_overlay", "photo_gradient"]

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
    grad = photo_gradient((total / samples)[0].numpy(), image.shape[:2], pre)
    full = np.abs(grad).max(0)
    top = float(np.percentile(full, 99))
    return np.clip(full / top, 0.0, 1.0).astype(np.float32) if top > 0 else full * 0.0


def photo_gradient(grad: np.ndarray, shape: tuple[int, int], pre) -> np.ndarray:
    """A gradient with respect to the network's input ``(C, S, S)`` carried back to the pixels
    of the ``(H, W)`` photo it was preprocessed from (``pre``: its ``Preprocess``): through the
    letterbox's bilinear scaling and the area downsampling, both linear, by their transposes.
    Returns ``(C, H, W)`` float32."""
    h, w = shape
    sw, sh = effective_size(w, h, pre.effective_height)
    x0, y0, nw, nh = letterbox_box(sw, sh, pre.input_size)
    rows = _area_weights(h, sh) @ _linear_weights(sh, nh)  # (H, nh)
    cols = _area_weights(w, sw) @ _linear_weights(sw, nw)  # (W, nw)
    region = np.asarray(grad, np.float32)[:, y0 : y0 + nh, x0 : x0 + nw]
    return np.stack([rows @ c @ cols.T for c in region])


def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """``(n_in, n_out)``: how much each of ``n_in`` pixels weighs in each of ``n_out`` after
    ``cv2.INTER_AREA`` downsampling along one axis (the sources each output covers, by overlap;
    the identity where nothing is downsampled)."""
    if n_out >= n_in:
        return np.eye(n_in, dtype=np.float32)
    s = n_in / n_out
    i, j = np.arange(n_in)[:, None], np.arange(n_out)[None]
    overlap = np.minimum(i + 1, (j + 1) * s) - np.maximum(i, j * s)
    return (np.clip(overlap, 0.0, None) / s).astype(np.float32)


def _linear_weights(n_in: int, n_out: int) -> np.ndarray:
    """``(n_in, n_out)`` weights of ``cv2.INTER_LINEAR`` resizing along one axis (each source's
    unit impulse, resized)."""
    eye = np.eye(n_in, dtype=np.float32)
    return cv2.resize(eye, (n_out, n_in), interpolation=cv2.INTER_LINEAR).reshape(n_in, n_out)


def focus_overlay(image: np.ndarray, focus: np.ndarray, strength: float = 0.6) -> np.ndarray:
    """The photo dimmed to grey with the map over it in colour (uint8 RGB)."""
    colour = cv2.applyColorMap(np.round(focus * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    grey = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    a = (strength * focus)[..., None]
    out = (1 - a) * grey.astype(np.float32) + a * colour[..., ::-1].astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
