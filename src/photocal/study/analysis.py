"""Study results -> per-pair records, the paper's sensitivity figures, and a fitted measure.

``records.json``: one record per pair with accepted votes, ``{"pair_id", "truth": [vfov, pitch,
roll], "estimate": [...], "share", "votes", "distorted_params"}``: what
:func:`photocal.perceptual.fit_measure` takes. Figures: the share choosing the ground truth against
each parameter's error, median and quartiles over pairs (paper Fig. 4), and the median share over
bins of (true value, error) (paper Fig. 5), for pairs where only that parameter was distorted.
"""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np

from ..eval.plots import save_figure
from ..extras import require
from ..perceptual import features

__all__ = ["pair_records", "write_analysis"]

# feature columns: rho, roll, vfov, rho error, roll error, vfov error
PARAMS = {
    "pitch": (0, 3, "pitch error (image units)", "true horizon (image units)"),
    "roll": (1, 4, "roll error (°)", "true roll (°)"),
    "vfov": (2, 5, "vFoV error (°)", "true vFoV (°)"),
}


def pair_records(db: str | Path, pairs: list[dict]) -> list[dict]:
    """Accepted, non-sentinel votes aggregated per pair."""
    if not Path(db).exists():
        raise ValueError(f"{db}: no such study database")
    with sqlite3.connect(str(db)) as c:
        rows = c.execute(
            "SELECT pair_id, SUM(chose_truth), COUNT(*) FROM votes WHERE rejected = 0 "
            "AND sentinel = 0 GROUP BY pair_id"
        ).fetchall()
    by_id = {p["pair_id"]: p for p in pairs}
    keys = ("vfov_deg", "pitch_deg", "roll_deg")
    out = []
    unknown = [(pid, n) for pid, _, n in rows if pid not in by_id]
    if unknown:
        print(
            f"photocal: warning: {sum(n for _, n in unknown)} votes for {len(unknown)} pairs "
            f"missing from the manifest (ids {', '.join(str(p) for p, _ in unknown[:5])}"
            f"{', ...' if len(unknown) > 5 else ''}) were skipped",
            file=sys.stderr,
        )
    for pid, wins, n in rows:
        p = by_id.get(pid)
        if p is None:
            continue
        out.append(
            {
                "pair_id": pid,
                "truth": [p["truth"][k] for k in keys],
                "estimate": [p["distorted"][k] for k in keys],
                "share": wins / n,
                "votes": n,
                "distorted_params": p.get("distorted_params", []),
            }
        )
    return out


def write_analysis(records: list[dict], out: str | Path) -> list[Path]:
    require("eval", "the study's figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "records.json").write_text(json.dumps(records, indent=1) + "\n")
    written = [out / "records.json"]
    if not records:
        return written
    f = features(
        np.array([r["truth"] for r in records]).T, np.array([r["estimate"] for r in records]).T
    )
    share = np.array([r["share"] for r in records]) * 100
    single = {k: np.array([r["distorted_params"] == [k] for r in records]) for k in PARAMS}

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, (_, ecol, elabel, _)) in zip(axes, PARAMS.items(), strict=True):
        sel = single[key]
        ax.axhline(50, color="grey", lw=0.8, ls="--")
        if sel.sum() >= 3:
            e, s = f[sel, ecol], share[sel]
            edges = np.quantile(e, np.linspace(0, 1, min(12, sel.sum() // 3) + 1))
            centres, q = [], []
            for lo, hi in zip(edges[:-1], edges[1:], strict=True):
                m = (e >= lo) & (e <= hi)
                if m.any():
                    centres.append(e[m].mean())
                    q.append(np.quantile(s[m], [0.25, 0.5, 0.75]))
            q = np.array(q)
            ax.fill_between(centres, q[:, 0], q[:, 2], alpha=0.3)
            ax.plot(centres, q[:, 1], marker="o")
        ax.set_xlabel(elabel)
        ax.set_ylim(40, 102)
        ax.set_title(f"{key} ({int(sel.sum())} pairs)")
    axes[0].set_ylabel("chose the ground truth (%)")
    fig.tight_layout()
    written += save_figure(fig, out, "sensitivity_curves", dpi=110)

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, (vcol, ecol, elabel, vlabel)) in zip(axes, PARAMS.items(), strict=True):
        sel = single[key]
        if sel.sum() >= 3:
            v, e, s = f[sel, vcol], f[sel, ecol], share[sel]
            ve = np.quantile(v, np.linspace(0, 1, 7))
            ee = np.quantile(e, np.linspace(0, 1, 9))
            grid = np.full((len(ee) - 1, len(ve) - 1), np.nan)
            for i in range(len(ee) - 1):
                for j in range(len(ve) - 1):
                    m = (e >= ee[i]) & (e <= ee[i + 1]) & (v >= ve[j]) & (v <= ve[j + 1])
                    if m.any():
                        grid[i, j] = np.median(s[m])
            im = ax.pcolormesh(ve, ee, grid, vmin=50, vmax=100, cmap="viridis")
            fig.colorbar(im, ax=ax, label="chose the ground truth (%)")
        ax.set_xlabel(vlabel)
        ax.set_ylabel(elabel)
        ax.set_title(key)
    fig.tight_layout()
    written += save_figure(fig, out, "error_value_maps", dpi=110)
    return written
