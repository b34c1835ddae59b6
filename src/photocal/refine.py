"""Fusion: one camera from the network's belief and the image's lines.

The network is robust but coarse; vanishing points are precise where straight lines exist and
silent elsewhere. This module combines them by Bayes' rule and lets the evidence say, per image,
which geometric model the lines follow:

``manhattan``
    an orthogonal pair of horizontal directions (their azimuths differ by 90°), with the vertical
    direction where vertical segments exist and further horizontal directions of free azimuth.
    Two orthogonal vanishing points fix the focal length: the model that measures it.
``atlanta``
    the vertical direction and horizontal directions of free azimuths (none or several). The
    horizontal directions fix the horizon line; the focal length is seen only through a vertical
    vanishing point that lies at a finite distance (a camera pitched up or down).
``horizon``
    horizontal directions alone, the near-vertical segments left unexplained (trunks, poles and
    edges that are not truly vertical): the horizon line, nothing more.
``network``
    no line explains anything better than chance: the network's answer stands.

**Prior.** The network's whole belief (``Belief``): its 256-bin distributions over roll, the
horizon offset rho and the vertical field of view, as smooth densities (a Gaussian kernel on
each bin) with a small uniform share (its tails are never exactly zero), carried to (roll,
pitch, log focal) with the Jacobian of that change of variables. The horizon offset's outermost
bins hold every offset beyond its range, so their mass also continues beyond it: the lines of a
view pitched far up or down may place the horizon that far out. A flat or two-peaked
field-of-view belief lets the lines decide; a sharp one holds them.

**Likelihood.** Each line segment (OpenCV's fast line detector, ``DETECTOR``) is explained by
one of the model's vanishing points or is an outlier: a mixture of a Gaussian in the angle
between the segment and the ray from its midpoint to the vanishing point (sigma
``hypot(NOISE_DEG, NOISE_PX / length)``: long segments are precise) and a uniform angle
(mixing weights fitted per image, EM). The maximum a posteriori
camera is found by iteratively reweighted Gauss-Newton from several starts (the network's own
camera, RANSAC vanishing points, the closed-form focal length of an orthogonal pair: the
posterior is multimodal), with the noise annealed from four times its size so that a prior a
few degrees off still finds its lines.

**Choice.** The Laplace approximation of each model's evidence ``p(lines | model)`` (likelihood
and prior at the optimum, times the posterior volume; azimuths uniform; a BIC term for the
mixing weights; prior odds for structures with and without a vertical direction) ranks the
models. The reported camera is the posterior mean averaged over the models by their evidence —
nearly always one model's alone — and the spread the posterior's: the inverse Hessian for roll
and pitch, the focal length's marginal along its ridge (``_focal_marginal``), and the models'
disagreement where two are close. No threshold decides which model applies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import cv2
import numpy as np

from .bins import Bins
from .camera import (
    focal_to_vfov,
    pitch_to_rho,
    rotation_matrix,
    vfov_to_focal,
)
from .lines import (
    detect_segments,
    homogeneous_lines,
    normalise_segments,
    orthogonal_focal_squared,
    ransac_vanishing_point,
    vanishing_ray,
)

__all__ = ["Belief", "Refinement", "refine_camera", "MODELS", "WORK_SIDE"]

MODELS = ("manhattan", "atlanta", "horizon", "network")
WORK_SIDE = 512  # long side, pixels, at which segments are detected
DETECTOR = "fld"  # photocal.lines.DETECTORS: chosen on validation scenes (docs/BENCHMARKS.md)
MAX_SEGMENTS = 150  # the longest segments are kept; more add time and little information
NOISE_DEG = 0.5  # angular noise of a long segment (edges, blur, lens), degrees
NOISE_PX = 1.0  # endpoint noise, pixels of the working image: sigma of a short one ~ 1 / length
# Segments along one edge or texture are not independent observations: each counts this much.
LINE_WEIGHT = 1.0
PRIOR_FLOOR = 0.001  # share of each network distribution spread uniformly over its range
KERNEL_WIDTH = 1.5  # the belief's smoothing kernel, in bin widths (docs/EXPERIMENTS.md)
# How far beyond its range (half-heights) the horizon offset's outermost bins spread their mass
# (an exponential's length): a camera pitched far up or down, which the network can only call
# "beyond". Set, not tuned: validation moves by under 0.3 % between no tail and this one.
EXP_TAIL = 2.0
# Prior log-odds of a structure of lines against the network alone, by whether it has a
# vertical direction. Chance alignments of a few segments on terrain and foliage (ridges,
# furrows, shadows: nearly horizontal, never vertical) look like horizontal vanishing points,
# and the search over many proposals finds the best of them; man-made structure almost always
# shows its verticals. Fitted on the validation scenes.
STRUCTURE_LOG_PRIOR = {True: -5.0, False: -80.0}
ANNEAL = (4.0, 2.0, 1.4, 1.0)  # noise multipliers of the first iterations, then 1
ITERATIONS = 10
MAX_STEP = 0.25  # radians (and log focal) per iteration at most
_PROPOSE_DEG = 2.0  # RANSAC inlier angle for proposing vanishing points (proposals only)
_LOG_UNIFORM = -math.log(math.pi)  # density of an outlier's angle on (-pi/2, pi/2)
_EXP_FLOOR = -60.0  # log of a share of a sum below which a term counts as none
# the damping of the fit's Gauss-Newton steps (times its ridge), tried from the first: tenfold
_DAMPINGS = np.cumprod([1e-3, 10, 10, 10, 10, 10])


def _vfov_of(logf: float, h_norm: float) -> float:
    """Vertical field of view of a focal length ``exp(logf)`` in units of half the long side."""
    return float(focal_to_vfov(math.exp(logf), h_norm))


@dataclass(frozen=True)
class _Density:
    """A smooth 1-D log-density through values at grid points: each point carries its mass
    (its value times its ``cell``, the width it stands for) as a Gaussian kernel
    ``KERNEL_WIDTH`` cells wide, mirrored at ``lo`` and ``hi`` so no mass leaks out of the range;
    the density's derivatives exist everywhere (the Laplace evidence reads its curvature; a
    density linear between grid points has a curvature that is zero or a kink, and
    rounding-level changes of the network's output then moved the fusion's answer). Beyond
    ``[lo, hi]`` a Gaussian fall-off of width ``tail`` on top (the outermost bins of a head hold
    everything beyond its range)."""

    grid: np.ndarray
    logp: np.ndarray
    lo: float
    hi: float
    step: float  # finite-difference step for its derivatives
    tail: float
    cell: np.ndarray | None = None  # None: the grid's spacing
    # log-masses beyond lo and hi spread as exponential tails EXP_TAIL long (-inf: none)
    beyond: tuple[float, float] = (-math.inf, -math.inf)
    _kernels: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        cell = np.gradient(self.grid) if self.cell is None else np.asarray(self.cell, float)
        width = KERNEL_WIDTH * cell
        log_amp = self.logp + np.log(cell / (width * math.sqrt(2 * math.pi)))
        centre = np.concatenate(
            [2 * self.lo - self.grid[::-1], self.grid, 2 * self.hi - self.grid[::-1]]
        )
        width, log_amp = (np.concatenate([a[::-1], a, a[::-1]]) for a in (width, log_amp))
        object.__setattr__(self, "_kernels", (centre, 1.0 / width, log_amp))

    @cached_property
    def _alone(self) -> _Densities:
        return _Densities([self])

    def __call__(self, x):
        """The log-density at ``x`` (a float, or an array of points evaluated at once)."""
        out = self._alone(np.asarray(x, float).reshape(1, -1))[0]
        return float(out[0]) if np.ndim(x) == 0 else out

    def moments(self) -> tuple[float, float]:
        p = np.exp(self.logp - self.logp.max())
        w = np.gradient(self.grid)
        p = p * w / (p * w).sum()
        m = float(p @ self.grid)
        return m, float(math.sqrt(max(p @ (self.grid - m) ** 2, 0.0)))


class _Densities:
    """Several ``_Density`` evaluated at once, at as many points each: one NumPy pass for all
    (the fits evaluate the prior's three densities thousands of times a photo, a few points at
    a time, so the per-call cost of NumPy, not the arithmetic, is what takes the time). Each
    point sums the kernels within reach of it (8 widths: the rest are below 1e-14 of them), a
    window of a fixed length from the first; kernels so wide that they reach across an eighth
    of the range (the outermost roll bins hold everything beyond it) are summed for every point.
    """

    _REACH = 8.0

    def __init__(self, densities: list[_Density]):
        parts, wide_parts = [], []
        for d in densities:
            centre, inv_width, log_amp = d._kernels
            width = 1.0 / inv_width
            wide = self._REACH * width > (d.hi - d.lo) / 8
            c, w = centre[~wide], width[~wide]
            # the kernels within reach of x are among those from the first whose reach to the
            # right gets to x, to the last whose reach to the left does: bounds made monotone
            right = np.maximum.accumulate(c + self._REACH * w)
            left = np.minimum.accumulate((c - self._REACH * w)[::-1])[::-1]
            runs = left.searchsorted(left, side="right") - right.searchsorted(left)
            parts.append((c, inv_width[~wide], log_amp[~wide], right, int(max(runs.max(), 1))))
            wide_parts.append((centre[wide], inv_width[wide], log_amp[wide]))
        self.window = max(p[4] for p in parts) + 1
        # every density's window search in its own stretch of one sorted array: its reaches
        # shifted there, a point clipped to just beyond them
        pad = np.zeros(self.window)
        centre, inv_width, log_amp, right, last, shift, lo, hi = ([] for _ in range(8))
        start, base = 0, 0.0
        for c, iw, la, r, _ in parts:
            extent = float(r[-1] - r[0])
            last.append(start + len(c) - 1)
            shift.append(base - r[0])
            lo.append(r[0] - 0.5)
            hi.append(r[-1] + 0.5)
            centre += [c, pad]
            inv_width += [iw, pad]
            log_amp += [la, pad - np.inf]  # padding: no mass
            right += [r - r[0] + base, pad + base + extent + 1.0]
            start += len(c) + self.window
            base += extent + 2.0
        self.centre, self.inv_width, self.log_amp, self.right = (
            np.concatenate(a) for a in (centre, inv_width, log_amp, right)
        )
        self.last, self.shift, self.near_lo, self.near_hi = (
            np.array(a)[:, None] for a in (last, shift, lo, hi)
        )
        n_wide = max(max(len(w[0]) for w in wide_parts), 1)
        self.wide = np.zeros((3, len(densities), n_wide))
        self.wide[2] = -np.inf
        for i, (c, iw, la) in enumerate(wide_parts):
            self.wide[:, i, : len(c)] = c, iw, la
        self.lo, self.hi, self.tail = (
            np.array([getattr(d, k) for d in densities])[:, None] for k in ("lo", "hi", "tail")
        )
        self.beyond = np.array([d.beyond for d in densities]) - math.log(EXP_TAIL)
        self.any_beyond = bool(np.isfinite(self.beyond).any())

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Log-densities ``(D, M)`` at points ``x`` ``(D, M)``, row ``i`` in density ``i``."""
        finite = np.isfinite(x)
        if not finite.all():  # nowhere: minus infinity
            return np.where(finite, self(np.where(finite, x, 0.0)), -np.inf)
        near = np.clip(x, self.near_lo, self.near_hi) + self.shift
        first = np.minimum(self.right.searchsorted(near), self.last)
        idx = first[..., None] + np.arange(self.window)
        z = (x[..., None] - self.centre[idx]) * self.inv_width[idx]
        terms = self.log_amp[idx] - 0.5 * z * z
        c, iw, la = self.wide[:, :, None]
        z = (x[..., None] - c) * iw
        terms = np.concatenate([terms, la - 0.5 * z * z], -1)
        top = terms.max(-1)
        # terms far below the top are floored before exp (its underflow is several times
        # slower than its normal path; e^-60 of the largest term is nothing)
        out = top + np.log(np.exp(np.maximum(terms - top[..., None], _EXP_FLOOR)).sum(-1))
        beyond = np.maximum(np.maximum(self.lo - x, x - self.hi), 0.0)
        out = out - 0.5 * (beyond / self.tail) ** 2
        if self.any_beyond and beyond.any():  # what the outermost bins hold beyond the range
            side = np.where(x < self.lo, self.beyond[:, :1], self.beyond[:, 1:])
            tail = np.where(beyond > 0, side - beyond / EXP_TAIL, -np.inf)
            out = np.logaddexp(out, tail)
        return out


def _density_from_bins(
    p: np.ndarray, bins: Bins, floor: float, tail: float, open_ends: bool = False
) -> _Density:
    """``open_ends``: the outermost bins hold everything beyond the range (a horizon far out of
    the image), so their mass is also spread beyond it, over ``EXP_TAIL``."""
    p = np.asarray(p, float)
    p = p / p.sum()
    width = np.diff(bins.edges)
    lo, hi = bins.range
    dens = (1.0 - floor) * p / width + floor / (hi - lo)
    beyond = (math.log(p[0]), math.log(p[-1])) if open_ends else (-math.inf, -math.inf)
    return _Density(
        bins.centers, np.log(dens), lo, hi, float(np.median(width)), tail, width, beyond
    )


def _gaussian_density(mean: float, sigma: float) -> _Density:
    grid = mean + sigma * np.linspace(-8, 8, 161)
    logp = -0.5 * ((grid - mean) / sigma) ** 2 - math.log(sigma * math.sqrt(2 * math.pi))
    return _Density(grid, logp, grid[0], grid[-1], sigma / 10, sigma)


@dataclass(frozen=True)
class Belief:
    """The network's belief about one camera: log-densities of roll (radians), rho (the
    horizon's offset in half-heights) and the vertical field of view (radians)."""

    roll: _Density
    rho: _Density
    vfov: _Density

    @cached_property
    def _all(self) -> _Densities:
        return _Densities([self.roll, self.rho, self.vfov])

    @classmethod
    def from_distributions(
        cls, probs: dict[str, np.ndarray], bins: dict[str, Bins], floor: float = PRIOR_FLOOR
    ) -> Belief:
        """From the softmax distributions ``{"psi", "rho", "vfov"}`` of one image."""
        # Beyond its range: roll cannot be, the field of view fades within a few bins, and the
        # horizon offset's outermost bins, which hold every offset beyond (a camera pitched far
        # up or down), spread their mass over EXP_TAIL half-heights beyond.
        return cls(
            *(
                _density_from_bins(np.ravel(probs[k]), bins[k], floor, tail, k == "rho")
                for k, tail in (("psi", 0.02), ("rho", 0.1), ("vfov", 0.01))
            )
        )

    @classmethod
    def gaussian(
        cls,
        roll: float,
        pitch: float,
        vfov: float,
        roll_std: float,
        pitch_std: float,
        vfov_std: float,
    ) -> Belief:
        """A Gaussian belief (radians): a prior from elsewhere than the network."""
        rho = float(pitch_to_rho(pitch, vfov))
        rho_std = pitch_std / (math.cos(pitch) ** 2 * math.tan(vfov / 2))
        return cls(
            _gaussian_density(roll, roll_std),
            _gaussian_density(rho, rho_std),
            _gaussian_density(vfov, vfov_std),
        )

    def with_vfov(self, vfov: float, sigma: float) -> Belief:
        """The same belief with a Gaussian field of view (EXIF, or a value the user gives)."""
        return replace(self, vfov=_gaussian_density(vfov, sigma))

    def log_prior(self, roll, pitch, logf, h_norm: float):
        """Log-density in (roll, pitch, log focal), focal in units of half the long side
        (floats, or arrays of as many cameras)."""
        vfov = focal_to_vfov(np.exp(logf), h_norm)
        t = np.tan(vfov / 2)
        rho = -np.tan(pitch) / t
        # d rho / d pitch = -sec^2(pitch) / tan(vfov / 2);  d vfov / d log f = -sin(vfov)
        jac = np.log(np.sin(vfov) / (np.cos(pitch) ** 2 * t))
        shape = np.shape(jac)
        if np.shape(roll) == np.shape(rho) == shape:
            points = np.stack((roll, rho, vfov)).reshape(3, -1)
        else:
            roll, rho, vfov, jac = np.broadcast_arrays(roll, rho, vfov, jac)
            shape = np.shape(jac)
            points = np.stack((roll, rho, vfov)).reshape(3, -1)
        out = self._all(points).sum(0).reshape(shape) + jac
        return float(out) if np.ndim(out) == 0 else out


@dataclass
class Refinement:
    """The fused camera (radians) and how it was reached."""

    roll: float
    pitch: float
    vfov: float
    roll_std: float
    pitch_std: float
    vfov_std: float
    model: str  # one of MODELS
    inliers: int  # segments assigned to the chosen model's vanishing points
    n_segments: int
    focal_from_lines: bool = False  # the lines carry at least the network's information on f
    reason: str | None = None
    evidence: dict[str, float] = field(default_factory=dict)  # log evidence per model tried

    @property
    def refined(self) -> bool:
        return self.model != "network"


@dataclass(frozen=True)
class _Structure:
    vertical: bool
    pair: bool  # the first two horizontal directions are orthogonal (one azimuth for both)
    n_free: int  # further horizontal directions, each with its own azimuth

    @property
    def name(self) -> str:
        return "manhattan" if self.pair else ("atlanta" if self.vertical else "horizon")

    @property
    def n_azimuths(self) -> int:
        return int(self.pair) + self.n_free

    @property
    def n_points(self) -> int:
        return int(self.vertical) + 2 * int(self.pair) + self.n_free


def _signed_residuals(vps: np.ndarray, mid: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``(K, N)`` signed sine of the angle between each segment (unit direction ``d``, midpoint
    ``mid``) and the ray from its midpoint to each vanishing point."""
    dx = vps[:, None, 0] - vps[:, None, 2] * mid[:, 0]
    dy = vps[:, None, 1] - vps[:, None, 2] * mid[:, 1]
    # in place: the fit calls this on (candidates x points x probes, segments) arrays dozens
    # of times a photo, where every temporary array costs as much as the arithmetic
    out = dx * d[:, 1]
    out -= dy * d[:, 0]
    dx *= dx
    dy *= dy
    dx += dy
    np.sqrt(dx, out=dx)
    np.maximum(dx, 1e-12, out=dx)
    out /= dx
    return out


class _Lines:
    """Segments in normalised units with their noise."""

    def __init__(self, seg: np.ndarray, length_px: np.ndarray):
        self.seg = seg
        self.mid = 0.5 * (seg[:, :2] + seg[:, 2:])
        d = seg[:, 2:] - seg[:, :2]
        self.d = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.sigma = np.hypot(math.radians(NOISE_DEG), NOISE_PX / np.maximum(length_px, 1.0))
        self.log_norm = np.log(self.sigma * math.sqrt(2 * math.pi))  # at noise scale 1
        self.n = len(seg)


class _Fits:
    """Every candidate model's posterior, fitted together: candidate ``c`` has the structure
    ``structures[c]`` and the parameters ``theta`` = the free ones of (roll, pitch, log f), then
    its azimuths. The candidates share the lines and the prior, so each step of the fit is done
    for all of them in one NumPy pass (padded to the largest: a padded vanishing point has no
    mixing weight, a padded azimuth moves nothing); one at a time, the per-call cost of NumPy
    on arrays this small, not the arithmetic, is what takes the time."""

    def __init__(
        self,
        lines: _Lines,
        belief: Belief,
        structures: list[_Structure],
        h_norm: float,
        base: np.ndarray,
        free: np.ndarray,
    ):
        self.lines, self.belief, self.structures, self.h_norm = lines, belief, structures, h_norm
        self.base, self.free = base, free  # (roll, pitch, log f) with the fixed ones' values
        self.n_cam = int(free.sum())
        self.n_az = max(s.n_azimuths for s in structures)
        self.k = max(s.n_points for s in structures)
        c, k = len(structures), self.k
        # each candidate's vanishing points: the vertical one, or an azimuth (an index into its
        # azimuths, the padded zero at n_az for unused slots) plus an offset
        self.is_up = np.zeros((c, k), bool)
        self.az_index = np.full((c, k), self.n_az)
        self.az_offset = np.zeros((c, k))
        self.valid = np.zeros((c, k + 1), bool)  # the outlier last
        for i, s in enumerate(structures):
            slots = [(None, 0.0)] if s.vertical else []
            if s.pair:
                slots += [(0, 0.0), (0, math.pi / 2)]
            slots += [(j, 0.0) for j in range(int(s.pair), s.n_azimuths)]
            for m, (j, offset) in enumerate(slots):
                self.is_up[i, m] = j is None
                self.az_index[i, m] = self.n_az if j is None else j
                self.az_offset[i, m] = offset
            self.valid[i, : len(slots)] = self.valid[i, -1] = True
        self.no_point = np.where(self.valid, 0.0, -np.inf)  # added to a log weight
        self.dims = np.array([self.n_cam + s.n_azimuths for s in structures])

    def cameras(self, thetas: np.ndarray) -> np.ndarray:
        """``(M, 3)`` (roll, pitch, log f) of ``(M, n)`` rows of parameters."""
        cams = np.empty((len(thetas), 3))
        cams[:] = self.base
        cams[:, self.free] = thetas[:, : self.n_cam]
        return cams

    def residuals(self, thetas: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """``(M, K, N)`` residuals of ``(M, n)`` rows of parameters of candidates ``cand``."""
        cams = self.cameras(thetas)
        rot = rotation_matrix(cams[:, 1], cams[:, 0])  # columns: the world's x, up, z imaged
        az = np.concatenate([thetas[:, self.n_cam :], np.zeros((len(thetas), 1))], 1)
        az = az[np.arange(len(az))[:, None], self.az_index[cand]] + self.az_offset[cand]
        x_axis, up, z_axis = rot[:, None, :, 0], rot[:, None, :, 1], rot[:, None, :, 2]
        dirs = np.sin(az)[..., None] * x_axis + np.cos(az)[..., None] * z_axis
        dirs = np.where(self.is_up[cand][..., None], up, dirs)
        f = np.exp(cams[:, 2])
        dirs[..., 0] *= f[:, None]
        dirs[..., 1] *= -f[:, None]
        r = _signed_residuals(dirs.reshape(-1, 3), self.lines.mid, self.lines.d)
        return r.reshape(len(thetas), self.k, self.lines.n)

    def log_prior(self, thetas: np.ndarray) -> np.ndarray:
        """``(M,)`` log prior of ``(M, n)`` rows of parameters."""
        cams = self.cameras(thetas)
        out = np.full(len(cams), -1e12)
        ok = np.abs(cams[:, 1]) < math.pi / 2 - 1e-3
        if ok.any():
            out[ok] = self.belief.log_prior(cams[ok, 0], cams[ok, 1], cams[ok, 2], self.h_norm)
        return out

    def _mixture(self, r, log_w, scale) -> tuple[np.ndarray, np.ndarray]:
        """``(M, K + 1, N)`` log of weight times density (the outlier last) and ``(M, N)``
        each segment's log-likelihood, for residuals ``r`` ``(M, K, N)`` and log mixing weights
        ``(M, K + 1)`` (minus infinity for a padded point)."""
        inliers = r / (self.lines.sigma * scale)  # then in place (see _signed_residuals)
        inliers *= inliers
        inliers *= -0.5
        inliers -= self.lines.log_norm + math.log(scale)
        inliers += log_w[:, :-1, None]
        out = (_LOG_UNIFORM + log_w[:, -1])[:, None]
        comp = np.concatenate(
            [inliers, np.broadcast_to(out[:, :, None], (len(r), 1, r.shape[2]))], 1
        )
        # the outlier's constant term is a safe shift: an inlier's is bounded above by its
        # density's peak (a few nats), and one far below it only underflows to nothing
        inliers -= out[:, None]
        np.maximum(inliers, _EXP_FLOOR, out=inliers)  # see _Densities
        np.exp(inliers, out=inliers)
        return comp, out + np.log1p(inliers.sum(1))

    def _log_weights(self, weights, cand):
        return np.log(np.maximum(weights, 1e-300)) + self.no_point[cand]

    def log_likelihood(self, thetas, cand, weights, scale=1.0, r=None):
        """``(M,)`` the lines' log-likelihoods and ``(M, K + 1, N)`` responsibilities
        (``r``: the residuals at ``thetas``, where they are known)."""
        r = self.residuals(thetas, cand) if r is None else r
        comp, total = self._mixture(r, self._log_weights(weights, cand), scale)
        resp = np.exp(np.maximum(comp - total[:, None], _EXP_FLOOR)) * self.valid[cand][..., None]
        return LINE_WEIGHT * total.sum(-1), resp

    def _normal_equations(self, thetas, cand, resp, scale, r):
        """Gauss-Newton's ``(H, g)`` of the negative log posterior of each row, and the log
        prior there. The residuals' derivatives by forward differences, the prior's gradient
        and (clipped, diagonal) curvature by central ones, every row's points in one pass."""
        m_rows, n = thetas.shape
        eps = 1e-6
        probes = (thetas[:, None] + eps * np.eye(n)).reshape(-1, n)
        jac = self.residuals(probes, np.repeat(cand, n)).reshape(m_rows, n, -1)
        jac = (jac - r.reshape(m_rows, 1, -1)) / eps
        w = LINE_WEIGHT * resp[:, :-1] / (self.lines.sigma * scale) ** 2
        wf, rf = w.reshape(m_rows, -1), r.reshape(m_rows, -1)
        h = (jac * wf[:, None]) @ jac.transpose(0, 2, 1)
        g = (jac @ (wf * rf)[..., None])[..., 0]
        m = self.n_cam
        steps = np.array([self.belief.roll.step, 2e-3, 4e-3])[self.free]
        e = np.zeros((m, n))
        e[np.arange(m), np.arange(m)] = steps
        pts = np.concatenate([thetas[:, None], thetas[:, None] + e, thetas[:, None] - e], 1)
        f = -self.log_prior(pts.reshape(-1, n)).reshape(m_rows, -1)
        f0, fp, fm = f[:, 0], f[:, 1 : 1 + m], f[:, 1 + m :]
        g[:, :m] += (fp - fm) / (2 * steps)
        h[:, np.arange(m), np.arange(m)] += np.maximum((fp - 2 * f0[:, None] + fm) / steps**2, 0)
        return h, g, -f0

    def fit(self, starts: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Each candidate's MAP ``theta``, the Hessian there, and its log evidence (Laplace),
        from its start ``starts[c]``."""
        c_all, n = len(starts), self.n_cam + self.n_az
        cand = np.arange(c_all)
        theta = np.zeros((c_all, n))
        for i, t0 in enumerate(starts):
            theta[i, : len(t0)] = t0
        n_points = self.valid[:, :-1].sum(1)
        weights = np.where(self.valid[:, :-1], 0.5 / np.maximum(n_points, 1)[:, None], 0.0)
        weights = np.concatenate([weights, np.full((c_all, 1), 0.5)], 1)
        ridge = np.r_[np.full(self.n_cam, 1.0), np.full(self.n_az, 1e-2)]
        r = self.residuals(theta, cand)
        active = np.ones(c_all, bool)
        for it in range(ITERATIONS):
            scale = ANNEAL[it] if it < len(ANNEAL) else 1.0
            a = np.flatnonzero(active)
            th, ra = theta[a], r[a]
            _, resp = self.log_likelihood(th, a, weights[a], scale, ra)
            w = np.where(self.valid[a], np.maximum(resp.mean(-1), 1e-3), 0.0)
            weights[a] = w = w / w.sum(1, keepdims=True)
            h, g, log_prior = self._normal_equations(th, a, resp, scale, ra)
            before = -(self.log_likelihood(th, a, w, scale, ra)[0] + log_prior)
            # damped Gauss-Newton steps, the damping tenfold until one helps: every damping
            # tried at once (one NumPy pass for all; the first that helps is taken, as it would
            # be trying them in turn)
            n_damp = len(_DAMPINGS)
            diag = np.diagonal(h, axis1=1, axis2=2)
            hp = np.repeat(h[:, None], n_damp, axis=1)
            top = diag.max(1)[:, None, None]
            hp[..., np.arange(n), np.arange(n)] = diag[:, None] + (
                ridge * _DAMPINGS[:, None] + 1e-9 * top
            )
            s = np.linalg.solve(hp, -g[:, None, :, None])[..., 0]
            s *= np.minimum(1.0, MAX_STEP / np.maximum(np.abs(s).max(-1), 1e-12))[..., None]
            trial, tried = (th[:, None] + s).reshape(-1, n), np.repeat(a, n_damp)
            r_trial = self.residuals(trial, tried)
            loglik, _ = self.log_likelihood(trial, tried, np.repeat(w, n_damp, 0), scale, r_trial)
            after = -(loglik + self.log_prior(trial)).reshape(len(a), n_damp)
            better = after < before[:, None]
            took = np.flatnonzero(better.any(1))
            row = took * n_damp + better[took].argmax(1)
            step = np.zeros_like(th)
            step[took] = s.reshape(-1, n)[row]
            th[took], ra[took] = trial[row], r_trial[row]
            theta[a], r[a] = th, ra
            if scale == 1.0:
                active[a[np.abs(step).max(1) < 1e-6]] = False
                if not active.any():
                    break
        loglik, resp = self.log_likelihood(theta, cand, weights, r=r)
        h, _, log_prior = self._normal_equations(theta, cand, resp, 1.0, r)
        h = h + np.diag(ridge)  # a proper, if wide, bound on what nothing constrains
        self.weights, self.resp = weights, resp
        out = []
        for i, s in enumerate(self.structures):
            d = self.dims[i]
            _, logdet = np.linalg.slogdet(h[i, :d, :d])
            evidence = (
                loglik[i]
                + log_prior[i]
                + s.n_azimuths * _LOG_UNIFORM
                + 0.5 * d * math.log(2 * math.pi)
                - 0.5 * logdet
                - 0.5 * s.n_points * math.log(max(self.lines.n, 2))
            )
            out.append((theta[i, :d], h[i, :d, :d], float(evidence)))
        return out


def _focal_marginal(fits: _Fits, c: int, theta: np.ndarray, cov: np.ndarray):
    """The posterior of candidate ``c`` over the focal length along its ridge, on a grid: a
    flat or two-peaked belief that the lines do not resolve keeps its mass where it is, which a
    Gaussian around the optimum would not. Returns the posterior mean camera (roll, pitch, vfov)
    and the field of view's standard deviation."""
    k = fits.n_cam - 1  # log f is the last free camera parameter
    lo, hi = max(fits.belief.vfov.lo, 0.05), min(fits.belief.vfov.hi, 3.0)
    sd = math.sqrt(cov[k, k])
    across = np.log(vfov_to_focal(np.linspace(lo, hi, 41), fits.h_norm))
    grid = np.unique(np.r_[across, theta[k] + sd * np.linspace(-3, 3, 13)])
    along = cov[:, k] / cov[k, k]  # the other parameters' conditional optimum moves so
    thetas = theta + np.outer(grid - theta[k], along)
    rows = np.zeros((len(grid), fits.n_cam + fits.n_az))
    rows[:, : len(theta)] = thetas
    cand = np.full(len(grid), c)
    logpost = fits.log_likelihood(rows, cand, fits.weights[cand])[0] + fits.log_prior(rows)
    cams = fits.cameras(rows)
    cams[:, 2] = focal_to_vfov(np.exp(cams[:, 2]), fits.h_norm)
    w = np.exp(logpost - logpost.max()) * np.gradient(grid)
    w /= w.sum()
    mean = w @ cams
    return mean, math.sqrt(max(w @ (cams[:, 2] - mean[2]) ** 2, 0.0))  # vfov sd, radians


def _world_direction(vp: np.ndarray, roll: float, pitch: float, f: float) -> np.ndarray:
    """The world direction of a vanishing point seen by the camera (roll, pitch, f)."""
    return rotation_matrix(pitch, roll).T @ vanishing_ray(vp, f)


def _azimuth(vp: np.ndarray, roll: float, pitch: float, f: float) -> float:
    d = _world_direction(vp, roll, pitch, f)
    return math.atan2(d[0], d[2])


def _elevation(vp: np.ndarray, roll: float, pitch: float, f: float) -> float:
    return math.asin(min(1.0, abs(_world_direction(vp, roll, pitch, f)[1])))


def _up_from_vertical(vp: np.ndarray, f: float) -> tuple[float, float]:
    """Roll and pitch that put the world's up on the vanishing point ``vp``."""
    up = vanishing_ray(vp, f)
    if up[1] < 0:
        up = -up
    return math.atan2(-up[0], up[1]), math.asin(float(np.clip(up[2], -1, 1)))


def refine_camera(
    image: np.ndarray,
    belief: Belief,
    roll: float,
    pitch: float,
    vfov: float,
    fix_vfov: bool = False,
    fix_roll: bool = False,
    fix_pitch: bool = False,
    seed: int = 0,
    work_side: int = WORK_SIDE,
    detector: str = DETECTOR,
) -> Refinement:
    """Fuse the network's ``belief`` with the lines of an RGB uint8 ``image``.

    ``roll``, ``pitch``, ``vfov`` (radians) are the network's answer, returned unchanged when no
    model of the lines beats it; ``fix_*`` hold a parameter at its given value (EXIF, the user,
    an IMU's gravity), so the lines improve only the rest. Segments are detected with the
    photo's long side at ``work_side`` pixels, by ``detector`` (``photocal.lines.DETECTORS``).
    """
    n, network_evidence = 0, 0.0  # the segments found, once they are looked for

    def unchanged(reason, evidence=None):
        roll_sd, pitch_sd, vfov_sd = _belief_spread(belief, pitch, vfov)
        return Refinement(
            roll,
            pitch,
            vfov,
            roll_sd,
            pitch_sd,
            vfov_sd,
            "network",
            0,
            n,
            reason=reason,
            evidence=evidence or {"network": network_evidence},
        )

    if fix_roll and fix_pitch and fix_vfov:
        return unchanged("every parameter is given: nothing for the lines to refine")
    # Lines are found at one working resolution, so the answer does not depend on the size of
    # the file (a small photo is upsampled, a large one area-averaged).
    h0, w0 = image.shape[:2]
    k = work_side / max(h0, w0)
    if k != 1.0:
        image = cv2.resize(
            image,
            (max(1, round(w0 * k)), max(1, round(h0 * k))),
            interpolation=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR,
        )
    h, w = image.shape[:2]
    s = max(w, h) / 2.0
    h_norm = h / s
    seg_px, _ = detect_segments(
        image, max_side=work_side, max_segments=MAX_SEGMENTS, detector=detector
    )
    n = len(seg_px)
    network_evidence = LINE_WEIGHT * n * _LOG_UNIFORM

    if n < 4:
        return unchanged(f"only {n} line segments")
    seg = normalise_segments(seg_px, w, h)
    lines = _Lines(seg, np.hypot(seg_px[:, 2] - seg_px[:, 0], seg_px[:, 3] - seg_px[:, 1]))
    hom = homogeneous_lines(seg)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    f0 = float(vfov_to_focal(vfov, h_norm))
    base = np.array([roll, pitch, math.log(f0)])
    free = ~np.array([fix_roll, fix_pitch, fix_vfov])
    rng = np.random.default_rng(seed)
    thresh = math.sin(math.radians(_PROPOSE_DEG))

    # Proposals: the vertical vanishing point near the network's, then horizontal ones.
    up_vp = (rotation_matrix(pitch, roll)[:, 1] * [f0, -f0, 1.0])[None]
    to_up = np.abs(_signed_residuals(up_vp, lines.mid, lines.d)[0])
    vz, vmask = ransac_vanishing_point(
        seg, hom, length, to_up < math.sin(math.radians(15)), rng, 150, thresh
    )
    cam_v = (roll, pitch)
    if vz is not None and vmask.sum() >= 2:
        r_v, p_v = _up_from_vertical(vz, f0)
        cam_v = (roll if fix_roll else r_v, pitch if fix_pitch else p_v)
    else:
        vmask = np.zeros(n, bool)
    remaining = ~vmask
    horizontals = []
    for _ in range(3):
        vp, mask = ransac_vanishing_point(seg, hom, length, remaining, rng, 200, thresh)
        if vp is None or mask.sum() < 3:
            break
        remaining &= ~mask
        if _elevation(vp, *cam_v, f0) < math.radians(12):
            horizontals.append((vp, mask))

    start_h = (roll, pitch)
    if len(horizontals) >= 2:  # the horizon through two horizontal vanishing points
        line = np.cross(horizontals[0][0], horizontals[1][0])  # a x + b y + c = 0, y down
        if abs(line[1]) > 1e-9:
            line = line / (np.linalg.norm(line[:2]) * np.sign(line[1]))
            # roll > 0 raises the right end; the line lies f tan(pitch) below the centre
            r_h, p_h = math.atan2(line[0], line[1]), math.atan(-line[2] / f0)
            if abs(r_h - roll) < math.radians(20):
                start_h = (roll if fix_roll else r_h, pitch if fix_pitch else p_h)

    candidates = []  # (structure, start theta)

    def start(cam, logf, azimuth_vps):
        full = np.array([cam[0], cam[1], logf])
        az = [_azimuth(v, cam[0], cam[1], math.exp(logf)) for v in azimuth_vps]
        return np.r_[full[free], az]

    hv = [v for v, _ in horizontals]
    if vmask.any():
        # Atlanta from the network's own camera, not from the proposed vertical point's: the
        # fit is multimodal, and that point may be a horizontal one (lines converging above a
        # camera pitched down look vertical), which the second start offers as a horizontal
        # direction, so that the evidence, not the proposal, says which it is
        candidates.append((_Structure(True, False, len(hv)), start((roll, pitch), base[2], hv)))
        candidates.append(
            (_Structure(True, False, len(hv) + 1), start((roll, pitch), base[2], [*hv, vz]))
        )
    if hv:
        candidates.append((_Structure(False, False, len(hv)), start(start_h, base[2], hv)))
    for i in range(len(hv)):
        for j in range(i + 1, len(hv)):
            others = [v for m, v in enumerate(hv) if m not in (i, j)]
            logf = base[2]
            f2 = orthogonal_focal_squared(hv[i], hv[j])
            if (
                free[2]
                and math.isfinite(f2)
                and belief.vfov.lo <= _vfov_of(0.5 * math.log(f2), h_norm) <= belief.vfov.hi
            ):
                logf = 0.5 * math.log(f2)
            cam = cam_v if vmask.any() else start_h
            candidates.append(
                (
                    _Structure(bool(vmask.any()), True, len(others)),
                    start(cam, logf, [hv[i], *others]),
                )
            )

    evidence = {"network": network_evidence}
    fits = []  # (evidence, candidate, theta, Hessian)
    if candidates:
        problem = _Fits(lines, belief, [c[0] for c in candidates], h_norm, base, free)
        for c, (theta, hess, ev) in enumerate(problem.fit([c[1] for c in candidates])):
            structure = candidates[c][0]
            ev += STRUCTURE_LOG_PRIOR[structure.vertical]
            evidence[structure.name] = max(evidence.get(structure.name, -np.inf), ev)
            fits.append((ev, c, theta, hess))
    if not fits or max(f[0] for f in fits) <= network_evidence:
        return unchanged("no model of the lines beats the network alone", evidence)
    # The camera is averaged over the models by their posterior probabilities (the evidence):
    # one model usually holds nearly all of it; where two are close, neither is trusted alone
    # and their disagreement widens the spread.
    top = max(f[0] for f in fits)
    answers = [
        (
            network_evidence,
            np.array([roll, pitch, vfov]),
            np.array(_belief_spread(belief, pitch, vfov)),
        )
    ]
    answers += [
        (ev, *_posterior_camera(problem, c, theta, hess, vfov))
        for ev, c, theta, hess in fits
        if ev > top - 7.0
    ]  # the rest weigh < 1e-3
    ev = np.array([a[0] for a in answers])
    w = np.exp(ev - ev.max())
    w /= w.sum()
    means = np.array([a[1] for a in answers])
    mean = w @ means
    sd = np.sqrt(w @ (np.array([a[2] for a in answers]) ** 2 + (means - mean) ** 2))
    sd[~free] = 0.0
    mean[~free] = base[~free]  # what was given stays exactly as given
    mean[2] = vfov if fix_vfov else mean[2]
    best = max(fits, key=lambda f: f[0])[1]
    resp = problem.resp[best]
    inliers = int((resp[:-1].max(0) > resp[-1]).sum())
    _, prior_sd = belief.vfov.moments()
    focal_from_lines = bool(free[2] and sd[2] ** 2 <= 0.5 * prior_sd**2)
    return Refinement(
        float(mean[0]),
        float(mean[1]),
        float(mean[2]),
        float(sd[0]),
        float(sd[1]),
        float(sd[2]),
        problem.structures[best].name,
        inliers,
        n,
        focal_from_lines=focal_from_lines,
        evidence=evidence,
    )


def _posterior_camera(fits: _Fits, c: int, theta: np.ndarray, hess: np.ndarray, vfov: float):
    """Posterior mean (roll, pitch, vfov) of candidate ``c``'s fit and its standard deviations."""
    r, p, _ = fits.cameras(theta[None])[0]
    full_cov = np.linalg.inv(hess)
    sd = np.zeros(3)
    sd[fits.free] = np.sqrt(np.clip(np.diag(full_cov)[: fits.n_cam], 0, None))
    cam = np.array([r, p, vfov])
    if fits.free[2]:
        cam, sd[2] = _focal_marginal(fits, c, theta, full_cov)
    return cam, sd


def _belief_spread(belief: Belief, pitch: float, vfov: float) -> tuple[float, float, float]:
    """Standard deviations of the belief itself (roll, pitch, vfov), radians."""
    _, r_sd = belief.roll.moments()
    rho_m, rho_sd = belief.rho.moments()
    _, v_sd = belief.vfov.moments()
    # pitch = atan(-rho tan(vfov / 2)): first-order propagation
    t = math.tan(vfov / 2)
    rho = float(pitch_to_rho(pitch, vfov))
    dp_drho = -t / (1 + (rho * t) ** 2)
    dp_dv = -rho / (2 * math.cos(vfov / 2) ** 2) / (1 + (rho * t) ** 2)
    return r_sd, math.hypot(dp_drho * rho_sd, dp_dv * v_sd), v_sd
