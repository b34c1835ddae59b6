"""Geometric refinement: fit roll, pitch and focal length to the image's lines, with the network's
distributions as the prior.

The network is robust but coarse (a pitch error of a few degrees); vanishing points are precise
where straight lines exist and useless elsewhere. Refinement couples them (the direction GeoCalib
showed wins):

1. LSD segments (``lines.detect_segments``); each is assigned, by its angle to the vanishing point
   the network's camera predicts, to the vertical direction, to one of up to two horizontal
   vanishing points found by RANSAC (kept only if they lie near the network's horizon), or to
   nothing (outliers).
2. A robust least-squares fit (iteratively reweighted, Cauchy weights) of roll, pitch, log focal
   length and one azimuth per horizontal direction, minimising the angles between the segments
   and their vanishing points plus the network's prior ``((x - mu) / sigma)^2`` for roll, pitch and
   log focal. Horizontal directions make the focal length observable; without them the prior
   keeps it. Reassignment and fit alternate twice.
3. The posterior covariance ``(J^T W J)^-1`` at the solution gives the refined uncertainty.

Fewer than ``MIN_LINES`` segments on the vertical or a horizontal vanishing point: the network's
answer stands unchanged. Horizontal lines alone are enough: they give the horizon line (roll and
pitch), while the focal length leans on the prior. (Until run 9 the fit also asked for vertical
segments of at least half an image diagonal in total; on the validation scenes dropping that
refines 330 crops instead of 128 and moves the median roll error 1.28 -> 1.02 deg, pitch 2.95 ->
2.86, vFoV 7.11 -> 7.36: see docs/BENCHMARKS.md.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .lines import _homogeneous_lines, _normalise, _ransac_vp, _residuals, detect_segments

__all__ = ["refine_camera", "Refinement", "MIN_LINES", "FEW_VERTICAL"]

WORK_SIDE = 512  # long side, pixels, at which segments are detected
MIN_LINES = 2  # segments on vanishing points needed to refine at all
# Below this total length of vertical segments (image diagonals) the fit rests on the horizon
# line; its answers are looser and their uncertainty gets its own floor (calibrator).
FEW_VERTICAL = 0.5
LINE_SIGMA = math.sin(math.radians(1.0))  # Cauchy scale of the angular residuals
ASSIGN_DEG = 4.0  # a segment within this angle of a vanishing point belongs to it


@dataclass
class Refinement:
    roll: float
    pitch: float
    vfov: float
    roll_std: float
    pitch_std: float
    vfov_std: float
    refined: bool
    n_segments: int
    n_vertical: int
    n_horizontal: int
    reason: str | None = None
    vertical_length: float = 0.0  # of the segments on the vertical point, image diagonals

    @property
    def kind(self) -> str | None:
        """``"refined"`` (enough vertical lines), ``"refined_horizon"`` (the horizon line from
        horizontal ones) or None (not refined); each kind has its own uncertainty floor."""
        if not self.refined:
            return None
        return "refined" if self.vertical_length >= FEW_VERTICAL else "refined_horizon"


def _vp(direction_cam: np.ndarray, f: float) -> np.ndarray:
    """Homogeneous vanishing point (normalised image units, y down) of a camera direction."""
    x, y, z = direction_cam
    return np.array([f * x, -f * y, z])


def _rotation(roll: float, pitch: float) -> np.ndarray:
    """``camera.rotation_matrix`` for scalars, fast (the fit calls it hundreds of times)."""
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    return np.array([[cr, -sr * cp, sr * sp], [sr, cr * cp, -cr * sp], [0.0, sp, cp]])


def _up_cam(roll: float, pitch: float) -> np.ndarray:
    return _rotation(roll, pitch)[:, 1]


def _horizontal_cam(roll: float, pitch: float, azimuth: float) -> np.ndarray:
    return _rotation(roll, pitch) @ np.array([math.sin(azimuth), 0.0, math.cos(azimuth)])


def _residual_vector(theta, seg_v, seg_h, mu, sigma):
    roll, pitch, logf = theta[:3]
    f = math.exp(logf)
    parts = []
    if len(seg_v):
        parts.append(_residuals(_vp(_up_cam(roll, pitch), f)[None], seg_v)[0] / LINE_SIGMA)
    for j, seg in enumerate(seg_h):
        if len(seg):
            vp = _vp(_horizontal_cam(roll, pitch, theta[3 + j]), f)
            parts.append(_residuals(vp[None], seg)[0] / LINE_SIGMA)
    lines = np.concatenate(parts) if parts else np.zeros(0)
    prior = (np.asarray(theta[:3]) - mu) / sigma
    return lines, prior


def _fit(theta, seg_v, w_v, seg_h, w_h, mu, sigma, iters=6):
    """IRLS Gauss-Newton with a numerical Jacobian; returns (theta, covariance)."""
    theta = np.array(theta, float)
    weights = np.concatenate([w_v, *w_h]) if (len(w_v) or w_h) else np.zeros(0)
    eps = 1e-5
    cov = np.diag(np.r_[sigma ** 2, np.full(len(theta) - 3, 1.0)])
    for _ in range(iters):
        r_l, r_p = _residual_vector(theta, seg_v, seg_h, mu, sigma)
        cauchy = 1.0 / (1.0 + r_l ** 2)  # robust: an outlier line weighs little
        wl = weights * cauchy
        jl = np.zeros((len(r_l), len(theta)))
        jp = np.zeros((len(r_p), len(theta)))
        for k in range(len(theta)):
            t2 = theta.copy()
            t2[k] += eps
            a, b = _residual_vector(t2, seg_v, seg_h, mu, sigma)
            jl[:, k], jp[:, k] = (a - r_l) / eps, (b - r_p) / eps
        h = jl.T @ (wl[:, None] * jl) + jp.T @ jp
        g = jl.T @ (wl * r_l) + jp.T @ r_p
        h += 1e-9 * np.eye(len(theta))
        step = np.linalg.solve(h, -g)
        theta = theta + step
        cov = np.linalg.inv(h)
        if np.max(np.abs(step)) < 1e-7:
            break
    return theta, cov


def refine_camera(image: np.ndarray, roll: float, pitch: float, vfov: float, roll_std: float,
                  pitch_std: float, vfov_std: float, fix_vfov: bool = False,
                  fix_roll: bool = False, fix_pitch: bool = False, seed: int = 0) -> Refinement:
    """Refine the network's camera (radians) on an RGB uint8 image; see the module docstring.

    ``fix_vfov`` / ``fix_roll`` / ``fix_pitch`` hold those at the given values (known from EXIF,
    the user or an IMU's gravity): the lines then only improve the rest.
    """
    # Lines are found at one working resolution, so the answer does not depend on the size of
    # the file (a small photo is upsampled, a large one area-averaged).
    h0, w0 = image.shape[:2]
    k = WORK_SIDE / max(h0, w0)
    if k != 1.0:
        image = cv2.resize(image, (max(1, round(w0 * k)), max(1, round(h0 * k))),
                           interpolation=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR)
    h, w = image.shape[:2]
    s = max(w, h) / 2.0
    seg_px, _ = detect_segments(image, max_side=WORK_SIDE)
    n = len(seg_px)
    f0 = (h / s) / (2 * math.tan(vfov / 2))

    def unchanged(reason, nv=0, nh=0):
        return Refinement(roll, pitch, vfov, roll_std, pitch_std, vfov_std, False, n, nv, nh,
                          reason)

    if n < 4:
        return unchanged(f"only {n} line segments")
    seg = _normalise(seg_px, w, h)
    lines = _homogeneous_lines(seg)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    diag = math.hypot(w, h) / s
    # The prior in (roll, pitch, log f); d log f = d vfov / sin(vfov).
    tiny = 1e-4
    mu = np.array([roll, pitch, math.log(f0)])
    sigma = np.array([tiny if fix_roll else max(roll_std, math.radians(0.3)),
                      tiny if fix_pitch else max(pitch_std, math.radians(0.3)),
                      tiny if fix_vfov else max(vfov_std / math.sin(vfov), 0.01)])
    thresh = math.sin(math.radians(ASSIGN_DEG))
    rng = np.random.default_rng(seed)
    theta = np.array([roll, pitch, math.log(f0)])
    n_v = n_h = 0
    cov = None
    for _ in range(2):  # assign segments to vanishing points, fit, reassign
        r, p, f = theta[0], theta[1], math.exp(theta[2])
        vz = _vp(_up_cam(r, p), f)
        vert = _residuals(vz[None], seg)[0] < thresh
        # Horizontal vanishing points among the rest, kept if they lie near the horizon.
        remaining = ~vert
        groups, azimuths = [], []
        up = _up_cam(r, p)
        for _ in range(2):
            vp, mask = _ransac_vp(seg, lines, length, remaining, rng, 200, thresh)
            if vp is None or mask.sum() < 4:
                break
            d = np.array([vp[0], -vp[1], f * vp[2]])
            d /= np.linalg.norm(d)
            if abs(d @ up) > math.sin(math.radians(8)):  # not a horizontal direction
                remaining &= ~mask
                continue
            d_world = _rotation(r, p).T @ (d if d[2] >= 0 else -d)
            groups.append(mask)
            azimuths.append(math.atan2(d_world[0], d_world[2]))
            remaining &= ~mask
        n_v_pass, n_h_pass = int(vert.sum()), int(sum(g.sum() for g in groups))
        if n_v_pass + n_h_pass < MIN_LINES:
            if cov is None:
                return unchanged("too few lines on vanishing points", n_v_pass)
            break  # the reassignment lost them: keep the first fit
        n_v, n_h = n_v_pass, n_h_pass
        v_len = float(length[vert].sum() / diag)
        start = np.r_[theta, azimuths]
        theta_full, cov = _fit(start, seg[vert], length[vert], [seg[g] for g in groups],
                               [length[g] for g in groups], mu, sigma)
        theta = theta_full[:3]
    r, p, logf = theta
    f = math.exp(logf)
    new_vfov = 2 * math.atan((h / s) / (2 * f))
    # What was given stays exactly as given (the fit held it within 1e-4 rad).
    r, p, new_vfov = (roll if fix_roll else r), (pitch if fix_pitch else p), \
        (vfov if fix_vfov else new_vfov)
    std = np.sqrt(np.clip(np.diag(cov)[:3], 0, None))
    std[[fix_roll, fix_pitch, fix_vfov]] = 0.0  # given, not estimated
    vfov_sd = std[2] * math.sin(new_vfov)  # d vfov = sin(vfov) d log f, for small changes
    return Refinement(float(r), float(p), float(new_vfov), float(std[0]), float(std[1]),
                      float(vfov_sd), True, n, n_v, n_h, vertical_length=v_len)
