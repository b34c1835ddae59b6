"""The paper's figures: box-percentile plots of the error binned by the true value (Figs. 5, 6) and
the CDF of the vFoV error, every method side by side (PNG and SVG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..extras import require
from ..metrics import angle_errors

__all__ = ["write_plots", "box_percentile", "save_figure"]

PARAMS = {"pitch": "pitch", "roll": "roll", "vfov": "vertical field of view"}
N_BINS = 6


def box_percentile(ax, values: np.ndarray, x: float, width: float, color) -> None:
    """Esty & Banfield's box-percentile shape: its half-width at height ``y`` is proportional to
    ``min(F(y), 1 - F(y))``, so it is widest at the median; quartiles and median marked."""
    v = np.sort(values)
    n = len(v)
    if n == 0:
        return
    p = (np.arange(n) + 0.5) / n
    half = width / 2 * np.minimum(p, 1 - p) / 0.5
    ax.fill_betweenx(v, x - half, x + half, color=color, alpha=0.45, linewidth=0)
    ax.plot(np.r_[x - half, (x + half)[::-1]], np.r_[v, v[::-1]], color=color, linewidth=0.8)
    for q, lw in ((0.25, 0.8), (0.5, 1.8), (0.75, 0.8)):
        y = np.quantile(v, q)
        hw = width / 2 * min(q, 1 - q) / 0.5
        ax.plot([x - hw, x + hw], [y, y], color=color, linewidth=lw)


def save_figure(fig, out: Path, name: str, dpi: int = 120) -> list[Path]:
    """Save as PNG and SVG, close; returns the paths."""
    require("eval", "evaluation plots")
    import matplotlib.pyplot as plt

    paths = [out / f"{name}.{ext}" for ext in ("png", "svg")]
    for path in paths:
        fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return paths


def _bin_edges(truth: np.ndarray) -> np.ndarray:
    edges = np.unique(np.quantile(truth, np.linspace(0, 1, N_BINS + 1)))
    return edges if len(edges) > 1 else np.array([truth.min(), truth.max() + 1e-9])


def write_plots(
    records: list[dict], predictions: dict[str, list[dict]], out: Path, summary: dict | None = None
) -> list[Path]:
    require("eval", "evaluation plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    written = []
    methods = list(predictions)
    for key, title in PARAMS.items():
        truth = np.array([r[f"{key}_deg"] for r in records])
        edges = _bin_edges(truth)
        which = np.clip(np.searchsorted(edges, truth, side="right") - 1, 0, len(edges) - 2)
        fig, ax = plt.subplots(figsize=(8, 4.2))
        slot = 0.8 / len(methods)
        top = 0.0
        for m_i, m in enumerate(methods):
            err = angle_errors([p.get(f"{key}_deg") for p in predictions[m]], truth)
            for b in range(len(edges) - 1):
                e = err[(which == b) & np.isfinite(err)]
                if len(e):
                    top = max(top, float(np.quantile(e, 0.98)))
                x = b - 0.4 + slot * (m_i + 0.5)
                box_percentile(ax, e, x, slot * 0.9, colors[m_i % len(colors)])
            fails = int((~np.isfinite(err)).sum())
            ax.plot(
                [],
                [],
                color=colors[m_i % len(colors)],
                linewidth=6,
                alpha=0.45,
                label=m + (f" ({fails} failures)" if fails else ""),
            )
        ax.set_xticks(range(len(edges) - 1))
        ax.set_xticklabels([f"{a:.0f}…{b:.0f}°" for a, b in zip(edges[:-1], edges[1:])])
        ax.set_xlabel(f"true {title}")
        ax.set_ylabel(f"absolute {key} error (°)")
        ax.set_ylim(0, max(top * 1.05, 1.0))
        ax.grid(axis="y", alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        ax.set_title(f"{title}: error by true value")
        fig.tight_layout()
        written += save_figure(fig, out, f"{key}_error_by_value")

    fig, ax = plt.subplots(figsize=(6, 4.2))
    truth = np.array([r["vfov_deg"] for r in records])
    for m_i, m in enumerate(methods):
        err = np.sort(angle_errors([p.get("vfov_deg") for p in predictions[m]], truth))
        share = np.arange(1, len(err) + 1) / len(err)
        ok = np.isfinite(err)
        ax.step(
            np.r_[0, err[ok]],
            np.r_[0, share[ok]] * 100,
            where="post",
            color=colors[m_i % len(colors)],
            label=m,
        )
    ax.set_xlim(0, 40)
    ax.set_ylim(0, 100)
    ax.set_xlabel("absolute vFoV error (°)")
    ax.set_ylabel("images with a smaller error (%)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("cumulative distribution of the vFoV error")
    fig.tight_layout()
    written += save_figure(fig, out, "vfov_error_cdf")

    if summary and all("perceptual" in s for s in summary["methods"].values()):
        fig, ax = plt.subplots(figsize=(6, 4.2))
        for m_i, m in enumerate(methods):
            box_percentile(
                ax,
                np.array(summary["methods"][m]["perceptual"]["values"]),
                m_i,
                0.7,
                colors[m_i % len(colors)],
            )
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels(methods)
        ax.set_ylim(0, 100)
        ax.set_ylabel("perceptual sensitivity (%)")
        ax.grid(axis="y", alpha=0.3)
        ax.set_title("how many people would notice the error")
        fig.tight_layout()
        written += save_figure(fig, out, "perceptual_sensitivity")
    return written
