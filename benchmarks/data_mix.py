"""Training data mixes compared on real scenes: held out, and seen in training (the gap).

For each run (a ``photocal train`` folder, or a checkpoint file) its kept checkpoint is scored,
network alone on the crops as the training validation sees them, on

- the 4 validation scenes and the 4 test scenes of ``--data`` (byte-identical across the
  builds compared, since extra folders only add training panoramas): 8 real held-out scenes;
- crops of the real training scenes (``--train-per-scene`` of each, from the train shards):
  the gap between these and the held-out errors is what more scenes should close.

The held-out medians are also given scene by scene (``held_out_by_scene``): with 8 scenes, one
hard scene can move the medians, and this shows which. ``held_out_sum_90`` is the 5-95 % range of
the held-out sum of medians when the 8 scenes are drawn again with replacement (2,000 draws), and
``vs_first_run_90`` the same range for the difference to the first ``--run``, over the same draws
(paired): a difference whose range straddles 0 is within what the choice of scenes can do.

Also copied: each run's validation medians at every validation step (equal-step comparison).

    python benchmarks/data_mix.py --data dataset/ --run real=runs/real --run stel=runs/stel \
        --out docs/eval/data_mix.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader

from photocal.data.build import iter_shard
from photocal.data.dataset import ShardStream, collate
from photocal.model import load_checkpoint
from photocal.training.train import split_errors, validation_metrics


def _train_scene_batches(data: Path, pre, per_scene: int, batch: int = 64):
    """Unaugmented training crops, ``per_scene`` of every real training scene."""
    real = {
        r["scene"]
        for r in json.loads((data / "config.json").read_text())["panoramas"]
        if not r.get("extra")
    }
    stream = ShardStream(data, "train", pre, augment=False, shuffle=False)
    taken: dict[str, int] = {}
    items = []
    for shard in stream.shards:
        for png, label in iter_shard(shard, decode=False):
            if label["scene"] in real and taken.get(label["scene"], 0) < per_scene:
                taken[label["scene"]] = taken.get(label["scene"], 0) + 1
                items.append(stream._prepare(png, label, None))
                if len(items) == batch:
                    yield collate(items)
                    items = []
    if items:
        yield collate(items)


def _noting_scenes(loader, scenes: list):
    """``loader``'s batches, appending each crop's scene to ``scenes`` on the way."""
    for images, labels in loader:
        scenes.extend(label["scene"] for label in labels)
        yield images, labels


def _summary(metrics: dict) -> dict:
    keys = (
        "n",
        "roll_median_deg",
        "pitch_median_deg",
        "vfov_median_deg",
        "roll_mean_deg",
        "pitch_mean_deg",
        "vfov_mean_deg",
        "score",
    )
    return {k: round(metrics[k], 3) if isinstance(metrics[k], float) else metrics[k] for k in keys}


def checkpoint_of(path: Path) -> Path:
    """A run folder's kept checkpoint (its best.safetensors), or the checkpoint file itself."""
    return path / "best.safetensors" if path.is_dir() else path


def run_parser(
    doc: str, data_help: str = "a built dataset (its val/test)"
) -> argparse.ArgumentParser:
    """The benchmarks' command line: ``--data``, repeatable ``--run NAME=PATH``, ``--out``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help=data_help)
    ap.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="a run folder (its best.safetensors) or a checkpoint; repeatable",
    )
    ap.add_argument("--out", type=Path, help="write the figures as JSON here too")
    return ap


def parse_run(ap: argparse.ArgumentParser, item: str) -> tuple[str, Path]:
    """A ``--run NAME=PATH`` value -> (name, path); a usage error when it names no checkpoint."""
    name, _, path = item.partition("=")
    if not path or not checkpoint_of(Path(path)).exists():
        ap.error(f"--run {item!r}: give NAME=PATH of an existing run folder or checkpoint")
    return name, Path(path)


def write_results(path: Path | None, results: dict) -> None:
    """The figures as JSON at ``path`` (nothing when it is None)."""
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=1) + "\n")


def score_run(path: Path, data: Path, per_scene: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """-> (the run's figures, each held-out crop's scene, ``scene_bootstrap`` of its sums)."""
    ckpt = checkpoint_of(path)
    model, bins, pre, info = load_checkpoint(ckpt)
    out = {"checkpoint": str(ckpt), "step": (info.get("validation") or {}).get("step")}
    # One pass over each split; the 8 held-out scenes are the two passes together.
    passes, scenes = {}, []
    for split in ("val", "test"):
        loader = DataLoader(
            ShardStream(data, split, pre, augment=False, shuffle=False),
            batch_size=64,
            collate_fn=collate,
            num_workers=0,
        )
        passes[split] = split_errors(model, _noting_scenes(loader, scenes), bins)
        out[split] = _summary(validation_metrics(*passes[split]))
    (ev, lv), (et, lt) = passes["val"], passes["test"]
    held = {k: np.concatenate([ev[k], et[k]]) for k in ev}
    out["held_out"] = _summary(validation_metrics(held, lv + lt))
    scenes = np.array(scenes)
    sums = scene_bootstrap(held, scenes)
    out["held_out_sum_90"] = _range_90(sums)
    out["held_out_by_scene"] = {
        s: {"n": int((scenes == s).sum())}
        | {f"{k}_median_deg": round(float(np.median(held[k][scenes == s])), 3) for k in held}
        for s in sorted(set(scenes))
    }
    out["train_scenes"] = _summary(
        validation_metrics(*split_errors(model, _train_scene_batches(data, pre, per_scene), bins))
    )
    out["gap"] = {
        k: round(out["held_out"][k] - out["train_scenes"][k], 3)
        for k in ("roll_median_deg", "pitch_median_deg", "vfov_median_deg", "score")
    }
    metrics = path / "metrics.jsonl" if path.is_dir() else None
    if metrics and metrics.exists():
        out["validations"] = [
            {
                k: round(m[k], 3)
                for k in ("roll_median_deg", "pitch_median_deg", "vfov_median_deg", "score")
            }
            | {"step": m["step"]}
            for m in map(json.loads, metrics.read_text().splitlines())
        ]
    return out, scenes, sums


def _range_90(values: np.ndarray) -> list[float]:
    return [round(float(q), 3) for q in np.percentile(values, [5, 95])]


def scene_bootstrap(
    held: dict[str, np.ndarray], scenes: np.ndarray, draws: int = 2000, seed: int = 0
) -> np.ndarray:
    """The held-out sum of medians (roll + pitch + vFoV) over ``draws`` resamplings of the
    scenes with replacement; the same ``seed`` draws the same scene sets for every run."""
    names = sorted(set(scenes))
    rows = {n: np.flatnonzero(scenes == n) for n in names}
    picks = np.random.default_rng(seed).integers(len(names), size=(draws, len(names)))
    sums = np.empty(draws)
    for d, pick in enumerate(picks):
        idx = np.concatenate([rows[names[i]] for i in pick])
        sums[d] = sum(np.median(held[k][idx]) for k in ("roll", "pitch", "vfov"))
    return sums


def main(argv=None) -> int:
    ap = run_parser(__doc__, "a dataset whose val/test shards all runs share (the real-only build)")
    ap.add_argument("--train-per-scene", type=int, default=16)
    args = ap.parse_args(argv)
    results, first = {}, None
    for item in args.run:
        name, path = parse_run(ap, item)
        r, scenes, sums = score_run(path, args.data, args.train_per_scene)
        results[name] = r
        h, t, g = r["held_out"], r["train_scenes"], r["gap"]
        print(
            f"{name:>10} step {r['step']}: held-out (8 scenes, {h['n']} crops) roll "
            f"{h['roll_median_deg']:.2f} pitch {h['pitch_median_deg']:.2f} vfov "
            f"{h['vfov_median_deg']:.2f} | training scenes ({t['n']}) "
            f"{t['roll_median_deg']:.2f} / {t['pitch_median_deg']:.2f} / "
            f"{t['vfov_median_deg']:.2f} | gap (sum) {g['score']:.2f} | held-out sum 90 % "
            f"{r['held_out_sum_90']}",
            flush=True,
        )
        if first is None:
            first = name, scenes, sums
        elif np.array_equal(scenes, first[1]):  # the same crops: the draws pair up
            r["vs_first_run_90"] = _range_90(sums - first[2])
            print(
                f"{name:>10} minus {first[0]}: held-out sum 90 % {r['vs_first_run_90']}", flush=True
            )
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
