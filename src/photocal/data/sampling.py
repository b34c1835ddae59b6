"""Random cameras following the paper's Table 1.

- focal length (mm): lognormal, s = 0.8, loc = 14, scale = 17, on a 36x24 mm full-frame sensor
  whose 24 mm side is the image height: ``vfov = 2 atan(12 / f_mm)`` (docs/CONVENTIONS.md);
- horizon: normal, mu = 0.046, sigma = 0.6, in the paper's image units (half-heights,
  docs/CONVENTIONS.md), the perpendicular offset rho of the horizon from the image centre;
  pitch follows from it and the vfov;
- roll (rad): Cauchy, x0 = 0, gamma 0.001 or 0.1 with probabilities 0.33 and 0.66 (renormalised);
- aspect ratio: 1:1, 5:4, 4:3, 3:2, 16:9 with probabilities 0.1, 0.1, 0.6, 0.1, 0.1, drawn in
  portrait orientation with probability ``portrait_prob``.

A "wide" part (``SamplerConfig.wide_prob``) replaces a share of Table 1's cameras with the fields
of view today's photos have — vfov uniform in ``wide_vfov_deg`` (phones' main cameras near 53°
landscape and 67° portrait, their ultra-wides near 90°, where Table 1 has almost nothing), portrait
with probability ``wide_portrait_prob``, and, with ``wide_angles``, pitch and roll uniform in
``±wide_angle_deg`` (GeoCalib's and AnyCalib's training cameras). ``CAMERAS`` names the presets of
``photocal data build --cameras``.

The sampler draws the distribution as it is (no truncation); the dataset builder rejects cameras a
source cannot resolve and reports how far its accepted distribution departs from the sampler's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import pitch_to_rho, rho_to_pitch

__all__ = [
    "CameraSample",
    "SamplerConfig",
    "sample_cameras",
    "iter_cameras",
    "focal_mm_to_vfov",
    "vfov_to_focal_mm",
    "CAMERAS",
    "camera_preset",
]

SENSOR_HALF_HEIGHT_MM = 12.0


def focal_mm_to_vfov(focal_mm):
    """Full-frame focal length (mm) to vertical field of view (rad), 24 mm image height."""
    return 2.0 * np.arctan(SENSOR_HALF_HEIGHT_MM / np.asarray(focal_mm, dtype=float))


def vfov_to_focal_mm(vfov):
    return SENSOR_HALF_HEIGHT_MM / np.tan(np.asarray(vfov, dtype=float) / 2.0)


@dataclass(frozen=True)
class SamplerConfig:
    focal_s: float = 0.8
    focal_loc_mm: float = 14.0
    focal_scale_mm: float = 17.0
    horizon_mu: float = 0.046  # half-heights
    horizon_sigma: float = 0.6
    roll_gammas: tuple[float, ...] = (0.001, 0.1)
    roll_probs: tuple[float, ...] = (0.33, 0.66)
    aspects: tuple[float, ...] = (1.0, 5 / 4, 4 / 3, 3 / 2, 16 / 9)
    aspect_probs: tuple[float, ...] = (0.1, 0.1, 0.6, 0.1, 0.1)
    portrait_prob: float = 0.2
    # Beyond Table 1: a share of cameras pitched far up or down (|pitch| uniform in the range,
    # radians), whose horizon lies outside the image, so the network learns to say so.
    extreme_pitch_prob: float = 0.0
    extreme_pitch_range: tuple[float, float] = (0.61, 1.48)  # 35 to 85 degrees
    # Beyond Table 1: today's fields of view (see the module docstring).
    wide_prob: float = 0.0
    wide_vfov_deg: tuple[float, float] = (20.0, 100.0)
    wide_portrait_prob: float = 0.35
    wide_angles: bool = True
    wide_angle_deg: float = 45.0


@dataclass(frozen=True)
class CameraSample:
    """One drawn camera: angles in radians; ``aspect`` = width / height of the image."""

    vfov: float
    pitch: float
    roll: float
    aspect: float
    focal_mm: float
    rho: float  # drawn horizon offset, half-heights


def sample_cameras(n: int, rng: np.random.Generator, config: SamplerConfig | None = None):
    """Draw ``n`` cameras; returns a dict of arrays (``vfov``, ``pitch``, ``roll``, ``aspect``,
    ``focal_mm``, ``rho``, ``portrait``)."""
    c = config or SamplerConfig()
    focal_mm = c.focal_loc_mm + c.focal_scale_mm * np.exp(c.focal_s * rng.standard_normal(n))
    vfov = focal_mm_to_vfov(focal_mm)  # 24 mm is the image height, every aspect
    rho = rng.normal(c.horizon_mu, c.horizon_sigma, n)
    probs = np.asarray(c.roll_probs) / np.sum(c.roll_probs)
    gamma = np.asarray(c.roll_gammas)[rng.choice(len(probs), size=n, p=probs)]
    roll = gamma * rng.standard_cauchy(n)
    aspect_probs = np.asarray(c.aspect_probs) / np.sum(c.aspect_probs)
    aspect = np.asarray(c.aspects)[rng.choice(len(aspect_probs), size=n, p=aspect_probs)]
    portrait = rng.random(n) < c.portrait_prob
    aspect = np.where(portrait, 1.0 / aspect, aspect)
    pitch = rho_to_pitch(rho, vfov)
    if c.wide_prob > 0:
        wide = rng.random(n) < c.wide_prob
        lo, hi = np.radians(c.wide_vfov_deg)
        vfov = np.where(wide, rng.uniform(lo, hi, n), vfov)
        focal_mm = vfov_to_focal_mm(vfov)
        base = np.where(aspect < 1, 1.0 / aspect, aspect)
        aspect = np.where(
            wide, np.where(rng.random(n) < c.wide_portrait_prob, 1 / base, base), aspect
        )
        portrait = aspect < 1
        if c.wide_angles:
            a = math.radians(c.wide_angle_deg)
            pitch = np.where(wide, rng.uniform(-a, a, n), rho_to_pitch(rho, vfov))
            roll = np.where(wide, rng.uniform(-a, a, n), roll)
            rho = pitch_to_rho(pitch, vfov)
        else:  # Table 1's horizon offset at the new field of view
            pitch = rho_to_pitch(rho, vfov)
    if c.extreme_pitch_prob > 0:
        extreme = rng.random(n) < c.extreme_pitch_prob
        lo, hi = c.extreme_pitch_range
        steep = rng.uniform(lo, hi, n) * rng.choice((-1.0, 1.0), n)
        pitch = np.where(extreme, steep, pitch)
        rho = np.where(extreme, pitch_to_rho(pitch, vfov), rho)
    return {
        "vfov": vfov,
        "pitch": pitch,
        "roll": roll,
        "aspect": aspect,
        "focal_mm": focal_mm,
        "rho": rho,
        "portrait": portrait,
    }


CAMERAS = {
    "table1": SamplerConfig(),  # the paper's (SUN360's cameras)
    "wide": SamplerConfig(wide_prob=1.0),
    "mix": SamplerConfig(wide_prob=0.5),
    # half Table 1, half today's fields of view with Table 1's horizon and roll
    "mix-level": SamplerConfig(wide_prob=0.5, wide_angles=False),
}


def camera_preset(name: str, **changes) -> SamplerConfig:
    """A ``CAMERAS`` preset with ``changes`` (e.g. ``extreme_pitch_prob``)."""
    from dataclasses import replace

    if name not in CAMERAS:
        raise ValueError(f"unknown camera distribution '{name}' (choose from {', '.join(CAMERAS)})")
    return replace(CAMERAS[name], **changes)


def iter_cameras(rng: np.random.Generator, config: SamplerConfig | None = None, chunk: int = 256):
    """An endless stream of :class:`CameraSample`."""
    while True:
        draws = sample_cameras(chunk, rng, config)
        for i in range(chunk):
            yield CameraSample(
                vfov=float(draws["vfov"][i]),
                pitch=float(draws["pitch"][i]),
                roll=float(draws["roll"][i]),
                aspect=float(draws["aspect"][i]),
                focal_mm=float(draws["focal_mm"][i]),
                rho=float(draws["rho"][i]),
            )
