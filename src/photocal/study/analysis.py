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
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..eval.plots import save_figure
from ..extras import require
from ..perceptual import K, features, fit_measure

__all__ = [
    "pair_records",
    "study_votes",
    "participant_screening",
    "sensitivity_curves",
    "write_analysis",
]

# feature columns: rho, roll, vfov, rho error, roll error, vfov error
PARAMS = {
    "pitch": (0, 3, "pitch error (image units)", "true horizon (image units)"),
    "roll": (1, 4, "roll error (°)", "true roll (°)"),
    "vfov": (2, 5, "vFoV error (°)", "true vFoV (°)"),
}


@contextmanager
def _study_db(db: str | Path):
    """The study's database, its errors said as one line naming the file."""
    if not Path(db).is_file():
        raise ValueError(f"{db}: no such study database")
    try:
        with sqlite3.connect(str(db)) as c:
            yield c
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{db}: not a study database ({exc})") from None


def pair_records(db: str | Path, pairs: list[dict], exclude: set[str] = frozenset()) -> list[dict]:
    """Accepted, non-sentinel votes aggregated per pair (without the participants in
    ``exclude``)."""
    if not Path(db).exists():
        raise ValueError(f"{db}: no such study database")
    tally = {}
    for _, pid, chose in study_votes(db, exclude):
        wins, n = tally.get(pid, (0, 0))
        tally[pid] = (wins + chose, n + 1)
    rows = [(pid, wins, n) for pid, (wins, n) in sorted(tally.items())]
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


MIN_VOTES = 20  # a point of a curve needs at least this many votes
FAST_MS = 800  # a participant whose median answer comes faster than this is flagged
SIDE_P = 0.001  # a preference for one side this unlikely by chance is flagged
STRAIGHT = 0.9  # a batch with this share of answers on one side is straight-lined


def participant_screening(db: str | Path) -> list[dict]:
    """Per participant: batches, votes, sentinel failures, whether blocked, and the flags of
    careless answering the sentinels cannot see: ``straight-lining`` (a batch with 90 % of its
    answers on one side), ``side bias`` (a share of "A" answers that chance gives with
    probability under 0.1 %, two-sided, from 20 votes), ``too fast`` (median answer under
    0.8 s). Reported, not removed: ``--exclude-flagged`` leaves their votes out."""
    from scipy.stats import binomtest

    with _study_db(db) as c:
        people = c.execute(
            "SELECT id, blocked, failed_sentinels, sentinels, source FROM participants"
        ).fetchall()
        votes = c.execute("SELECT participant, batch, choice, response_ms FROM votes").fetchall()
    by = {}
    for pid, batch, choice, ms in votes:
        by.setdefault(pid, []).append((batch, choice, ms))
    out = []
    for pid, blocked, failed, sentinels, source in people:
        mine = by.get(pid, [])
        if not mine:
            continue
        flags = []
        batches = {}
        for batch, choice, _ in mine:
            batches.setdefault(batch, []).append(choice)
        if any(max(b.count("A"), b.count("B")) >= STRAIGHT * len(b) for b in batches.values()):
            flags.append("straight-lining")
        a = sum(ch == "A" for _, ch, _ in mine)
        if len(mine) >= 20 and binomtest(a, len(mine), 0.5).pvalue < SIDE_P:
            flags.append("side bias")
        times = [ms for *_, ms in mine if ms is not None]
        median_ms = float(np.median(times)) if times else None
        if median_ms is not None and median_ms < FAST_MS:
            flags.append("too fast")
        out.append({
            "participant": pid, "source": source, "batches": len(batches), "votes": len(mine),
            "sentinels": sentinels, "failed_sentinels": failed, "blocked": bool(blocked),
            "share_a": round(a / len(mine), 3), "median_ms": median_ms, "flags": flags,
        })  # fmt: skip
    return out


def study_votes(db: str | Path, exclude: set[str] = frozenset()) -> list[tuple[str, int, int]]:
    """Accepted votes on regular pairs: ``(participant, pair_id, chose_truth)``, without the
    participants in ``exclude``."""
    with _study_db(db) as c:
        rows = c.execute(
            "SELECT participant, pair_id, chose_truth FROM votes WHERE rejected = 0 AND "
            "sentinel = 0"
        ).fetchall()
    return [r for r in rows if r[0] not in exclude]


def sensitivity_curves(
    records: list[dict], votes: list, bins: int = 5, boot: int = 500, rng_seed: int = 0
) -> dict:
    """For each parameter, over the pairs where only it was distorted: the share of votes for
    the ground truth against its error, negative and positive errors apart (quantile bins of
    the error's size within each sign), each point with at least ``MIN_VOTES`` votes and a 95 %
    interval from resampling participants (``boot`` times)."""
    f_all = (
        features(
            np.array([r["truth"] for r in records]).T,
            np.array([r["estimate"] for r in records]).T,
        )
        if records
        else np.zeros((0, 6))
    )
    error_of = {r["pair_id"]: f_all[i] for i, r in enumerate(records)}
    only = {r["pair_id"]: r["distorted_params"] for r in records}
    people = sorted({v[0] for v in votes})
    index = {p: i for i, p in enumerate(people)}
    rng = np.random.default_rng(rng_seed)
    draws = rng.integers(0, max(1, len(people)), size=(boot, len(people)))
    out = {}
    for key, (_, ecol, _, _) in PARAMS.items():
        rows = [(index[p], error_of[pid][ecol], chose) for p, pid, chose in votes
                if pid in error_of and only[pid] == [key]]  # fmt: skip
        out[key] = {
            "votes": len(rows),
            "pairs": len({v[1] for v in votes if only.get(v[1]) == [key]}),
        }
        for side, sign in (("negative", -1), ("positive", 1)):
            pts = []
            mine = [(who, e, c) for who, e, c in rows if np.sign(e) == sign]
            if len(mine) >= MIN_VOTES:
                mags = np.abs([e for _, e, _ in mine])
                edges = np.quantile(mags, np.linspace(0, 1, min(bins, len(mine) // MIN_VOTES) + 1))
                for lo, hi in zip(edges[:-1], edges[1:], strict=True):
                    sel = [(w, e, c) for w, e, c in mine if lo <= abs(e) <= hi]
                    if len(sel) < MIN_VOTES:
                        continue
                    who = np.array([w for w, _, _ in sel])
                    chose = np.array([c for _, _, c in sel], float)
                    # Per participant sums, so a resample of participants is a weighted sum.
                    wins = np.bincount(who, chose, len(people))
                    total = np.bincount(who, None, len(people))
                    bw, bt = wins[draws].sum(1), total[draws].sum(1)
                    shares = bw[bt > 0] / bt[bt > 0]
                    pts.append({
                        "error": float(sign * np.mean(np.abs([e for _, e, _ in sel]))),
                        "share": float(chose.mean()),
                        "ci": [float(q) for q in np.quantile(shares, [0.025, 0.975])],
                        "votes": len(sel),
                        "participants": int((total > 0).sum()),
                    })  # fmt: skip
            out[key][side] = pts
    return out


def write_analysis(
    records: list[dict],
    out: str | Path,
    votes: list | None = None,
    participants: list[dict] | None = None,
) -> list[Path]:
    """Records, curves (with ``votes``: :func:`study_votes`), maps, the measure fitted to the
    records (``measure.json``, when there are enough) and ``participants.csv``
    (:func:`participant_screening`) when given."""
    require("eval", "the study's figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "records.json").write_text(json.dumps(records, indent=1) + "\n")
    written = [out / "records.json"]
    if participants is not None:
        import csv

        cols = ["participant", "source", "batches", "votes", "sentinels", "failed_sentinels",
                "blocked", "share_a", "median_ms", "flags"]  # fmt: skip
        with open(out / "participants.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for p in participants:
                w.writerow([";".join(p[k]) if k == "flags" else p[k] for k in cols])
        written.append(out / "participants.csv")
    if not records:
        return written
    f = features(
        np.array([r["truth"] for r in records]).T, np.array([r["estimate"] for r in records]).T
    )
    share = np.array([r["share"] for r in records]) * 100
    single = {k: np.array([r["distorted_params"] == [k] for r in records]) for k in PARAMS}

    curves = sensitivity_curves(records, votes or [], rng_seed=0)
    (out / "curves.json").write_text(json.dumps(curves, indent=1) + "\n")
    written.append(out / "curves.json")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, (_, _, elabel, _)) in zip(axes, PARAMS.items(), strict=True):
        ax.axhline(50, color="grey", lw=0.8, ls="--")
        ax.axvline(0, color="grey", lw=0.5)
        for side, colour in (("negative", "tab:blue"), ("positive", "tab:orange")):
            pts = curves[key][side]
            if not pts:
                continue
            x = [p["error"] for p in pts]
            y = [100 * p["share"] for p in pts]
            lo = [100 * (p["share"] - p["ci"][0]) for p in pts]
            hi = [100 * (p["ci"][1] - p["share"]) for p in pts]
            ax.errorbar(x, y, yerr=[lo, hi], marker="o", color=colour, capsize=3,
                        label=f"{side} errors")  # fmt: skip
        ax.set_xlabel(elabel)
        ax.set_ylim(30, 102)
        n = curves[key]["votes"]
        ax.set_title(f"{key} ({curves[key]['pairs']} pairs, {n} votes)")
        if curves[key]["negative"] or curves[key]["positive"]:
            ax.legend(loc="lower right", fontsize=8)
    axes[0].set_ylabel("chose the ground truth (%), 95 % CI over participants")
    fig.tight_layout()
    written += save_figure(fig, out, "sensitivity_curves", dpi=110)
    if len(records) >= K:
        written.append(
            fit_measure(records, source=f"study votes ({out})").save(out / "measure.json")
        )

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
