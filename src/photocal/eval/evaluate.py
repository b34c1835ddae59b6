"""``photocal evaluate``: run methods on a labelled folder once, score them, write the report.

REPORT_DIR/
    predictions/NAME.jsonl      one line per image: file, vfov_deg, pitch_deg, roll_deg[, error],
                                seconds, stamp (cached: a rerun only predicts the images still
                                missing or changed since - their size and time stamp - and redoes
                                a method whose fingerprint - e.g. its model - changed)
    predictions/NAME.meta.json  the method's fingerprint
    summary.json                {"n", "methods": {NAME: {"n", "failures", "roll"|"pitch"|"vfov":
                                {"n", "failures", "mean", "median", "auc": [1, 5, 10 deg, %]},
                                "horizon": {... "auc": [at 0.25 image heights, %]},
                                "seconds_per_image"}}, "scenes": {SCENE: {NAME: ...}}}
    report.md                   the same as tables, plus the per-scene table
    plots/*.png, *.svg          box-percentile plots of the error by true value, vFoV error CDF

Scoring follows GeoCalib: absolute errors in degrees, a failure is an infinite error (it lowers
the AUC; means and medians are over successes with the failure count beside). The horizon error is
HLW's: the largest vertical distance between the true and the estimated horizon at the left and
right image borders, in image heights, its AUC taken up to 0.25.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..camera import horizon_endpoints, vfov_to_focal
from ..data.labels import load_labels
from ..jsonl import read_jsonl
from ..metrics import angle_errors, number_or_dash, recall_auc, summarise_errors
from .methods import Method

__all__ = ["run_method", "horizon_error", "score", "evaluate", "PARAMS"]

PARAMS = ("roll", "pitch", "vfov")
HORIZON_AUC_LIMIT = 0.25


def run_method(
    method: Method, folder: Path, records: list[dict], cache_dir: Path, progress: bool = True
) -> list[dict]:
    """Predictions for every record, in order, predicting only those not cached yet."""
    from tqdm import tqdm

    cache_dir.mkdir(parents=True, exist_ok=True)
    cache, meta = cache_dir / f"{method.name}.jsonl", cache_dir / f"{method.name}.meta.json"
    fp = method.fingerprint()
    if meta.exists() and json.loads(meta.read_text()).get("fingerprint") != fp:
        cache.unlink(missing_ok=True)  # the method changed: its old answers do not count
    meta.write_text(json.dumps({"method": method.name, "fingerprint": fp}) + "\n")

    def stamp(name: str) -> list[int] | None:  # a file changed since it was predicted
        try:
            st = (folder / name).stat()
        except OSError:
            return None
        return [st.st_size, st.st_mtime_ns]

    # an answer (or a method's "no answer") counts while its file is the one it was made from
    rows = [d for d in read_jsonl(cache) if "file" in d]
    done = {d["file"]: d for d in rows if d.get("stamp") == stamp(d["file"])}
    todo = [r for r in records if r["file"] not in done]
    with (
        open(cache, "a") as f,
        tqdm(
            total=len(todo),
            desc=method.name,
            unit="img",
            disable=not progress or not todo,
            file=sys.stderr,
        ) as bar,
    ):
        for i in range(0, len(todo), max(1, method.batch_size)):
            batch = todo[i : i + max(1, method.batch_size)]
            t0 = time.perf_counter()
            preds = method.predict([folder / r["file"] for r in batch])
            dt = (time.perf_counter() - t0) / len(batch)
            for r, p in zip(batch, preds, strict=True):
                line = {
                    "file": r["file"],
                    "stamp": stamp(r["file"]),
                    **{k: p.get(k) for k in ("vfov_deg", "pitch_deg", "roll_deg")},
                    **({"error": p["error"]} if p.get("error") else {}),
                    "seconds": round(dt, 5),
                }
                done[r["file"]] = line
                f.write(json.dumps(line) + "\n")
            f.flush()
            bar.update(len(batch))
    return [done[r["file"]] for r in records]


def horizon_error(truth: dict, pred: dict, width: int, height: int) -> float:
    """HLW horizon error in image heights (``inf`` when the prediction has no horizon)."""
    if any(pred.get(k) is None for k in ("vfov_deg", "pitch_deg", "roll_deg")):
        return math.inf

    def rows(c):
        f = float(vfov_to_focal(math.radians(c["vfov_deg"]), height))
        (_, vl), (_, vr) = horizon_endpoints(
            math.radians(c["pitch_deg"]), math.radians(c["roll_deg"]), f, width, height
        )
        return np.array([vl, vr])

    with np.errstate(invalid="ignore"):
        e = float(np.max(np.abs(rows(truth) - rows(pred)))) / height
    return e if math.isfinite(e) else math.inf


def _summarise(truth: list[dict], preds: list[dict], sizes: list[tuple[int, int]]) -> dict:
    out: dict = {"n": len(truth)}
    failed = np.zeros(len(truth), bool)
    for key in PARAMS:
        e = angle_errors([p.get(f"{key}_deg") for p in preds], [t[f"{key}_deg"] for t in truth])
        failed |= ~np.isfinite(e)
        out[key] = summarise_errors(e)
    h = np.array([horizon_error(t, p, *s) for t, p, s in zip(truth, preds, sizes, strict=True)])
    ok = h[np.isfinite(h)]
    out["horizon"] = {
        "n": len(h),
        "failures": int(len(h) - len(ok)),
        "mean": float(ok.mean()) if len(ok) else None,
        "median": float(np.median(ok)) if len(ok) else None,
        "auc": [round(recall_auc(h, (HORIZON_AUC_LIMIT,))[0], 2)],
    }
    out["failures"] = int(failed.sum())
    secs = [p["seconds"] for p in preds if "seconds" in p]
    out["seconds_per_image"] = float(np.mean(secs)) if secs else None
    return out


def score(
    records: list[dict], predictions: dict[str, list[dict]], sizes: list[tuple[int, int]]
) -> dict:
    """The summary: every method overall and, where labels name scenes, per scene."""
    summary = {
        "n": len(records),
        "methods": {m: _summarise(records, p, sizes) for m, p in predictions.items()},
    }
    scenes = sorted({r["scene"] for r in records if r.get("scene")})
    if scenes:
        summary["scenes"] = {}
        for s in scenes:
            idx = [i for i, r in enumerate(records) if r.get("scene") == s]
            summary["scenes"][s] = {
                m: _summarise(
                    [records[i] for i in idx], [p[i] for i in idx], [sizes[i] for i in idx]
                )
                for m, p in predictions.items()
            }
    return summary


def _scene_cell(result: dict) -> str:
    """Medians of one method on one scene, with its failure count where it has any."""
    n, failed = result["n"], result["failures"]
    if failed == n:
        return f"all {n} failed"
    cell = " / ".join(number_or_dash(result[k]["median"], 1) for k in PARAMS)
    return cell + (f" ({failed} failed)" if failed else "")


def report_markdown(summary: dict, folder: str) -> str:
    lines = [f"# Calibration accuracy on `{folder}`", ""]
    prov = summary.get("provenance")
    if prov:
        lines += [
            f"photocal {prov['photocal']}, model `{prov['model']}` (sha256 "
            f"{prov['model_sha256'][:16]}), {prov['date']}; command: `{prov['command']}`",
            "",
        ]
    lines += [
        f"{summary['n']} labelled images. Absolute errors in degrees; a failure counts as an "
        "infinite error in the AUC (recall up to 1°/5°/10°, in %); means and medians are over "
        "successes, with the failures beside. Horizon: HLW error in image heights, AUC up to "
        f"{HORIZON_AUC_LIMIT}.",
        "",
        "| method | parameter | n | failures | mean | median | AUC@1° | AUC@5° | AUC@10° |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m, s in summary["methods"].items():
        for key in PARAMS:
            r = s[key]
            lines.append(
                f"| {m} | {key} | {r['n']} | {r['failures']} | {number_or_dash(r['mean'])} | "
                f"{number_or_dash(r['median'])} | "
                + " | ".join(number_or_dash(a, 1) for a in r["auc"])
                + " |"
            )
    lines += [
        "",
        "| method | horizon mean | horizon median | AUC@0.25 | failures | s / image |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for m, s in summary["methods"].items():
        h = s["horizon"]
        lines.append(
            f"| {m} | {number_or_dash(h['mean'], 3)} | {number_or_dash(h['median'], 3)} | "
            f"{number_or_dash(h['auc'][0], 1)}"
            f" | {h['failures']} | {number_or_dash(s['seconds_per_image'], 3)} |"
        )
    if all("perceptual" in s for s in summary["methods"].values()):
        lines += [
            "",
            "Perceptual sensitivity (percent of people who would notice the error in an "
            f"object insertion; measure: {summary.get('perceptual_measure')}; a failure "
            "counts as 100):",
            "",
            "| method | median | mean | 3rd quartile | share above 50 % |",
            "|---|---:|---:|---:|---:|",
        ]
        for m, s in summary["methods"].items():
            p = s["perceptual"]
            lines.append(
                f"| {m} | {number_or_dash(p['median'], 1)} | {number_or_dash(p['mean'], 1)} | "
                f"{number_or_dash(p['q75'], 1)} | {number_or_dash(p['share_above_50'], 1)} |"
            )
    if summary.get("scenes"):
        methods = list(summary["methods"])
        lines += [
            "",
            "## Per scene (median error, degrees: roll / pitch / vFoV)",
            "",
            "| scene | n | " + " | ".join(methods) + " |",
            "|---|---:|" + "---|" * len(methods),
        ]
        for scene, per in summary["scenes"].items():
            n = next(iter(per.values()))["n"]
            cells = [_scene_cell(per[m]) for m in methods]
            lines.append(f"| {scene} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def evaluate(
    folder: str | Path,
    methods: list[Method],
    out: str | Path,
    plots: bool = True,
    progress: bool = True,
    provenance: dict | None = None,
    measure=None,
) -> dict:
    """Run, score and report; returns the summary (also written to ``out/summary.json``).
    ``measure``: the perceptual measure (default: the shipped one).

    ``provenance`` (``photocal``, ``model``, ``model_sha256``, ``date``, ``command``) heads the
    report and is kept in the summary, so that a report says what produced it."""
    from ..imageio import open_photo

    folder, out = Path(folder), Path(out)
    records = load_labels(folder, ignore=out)
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"methods named twice: {', '.join(names)}")
    sizes, skipped, kept = [], [], []
    for r in records:  # an unreadable image is reported and left out; the rest go on
        try:  # decoded (a JPEG at an eighth of its size): a truncated file is unreadable too
            sizes.append(open_photo(folder / r["file"], draft_height=64)[1])
            kept.append(r)
        except ValueError as exc:
            skipped.append({"file": r["file"], "error": str(exc)})
    records = kept
    if not records:
        raise ValueError(f"{folder}: none of the labelled images can be read")
    predictions = {
        m.name: run_method(m, folder, records, out / "predictions", progress) for m in methods
    }
    summary = score(records, predictions, sizes)
    summary["skipped"] = skipped
    if provenance:
        summary["provenance"] = dict(provenance)
    from ..perceptual import add_perceptual

    add_perceptual(summary, records, predictions, measure)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "report.md").write_text(report_markdown(summary, str(folder)))
    if plots:
        from .plots import write_plots

        write_plots(records, predictions, out / "plots", summary)
    return summary
