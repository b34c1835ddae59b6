"""Data-parallel training against one process: same global batch, same steps, same data.

Trains ``--steps`` steps of ``photocal train`` on ``--data`` for each ``--seeds`` value twice:
once as one process with all of this machine's threads, once under ``torchrun
--nproc-per-node N`` (one thread each on the CPU). Every run validates at the end only, so
``train_minutes`` is training alone. Prints a Markdown table: crops a second, the validation
medians, summed mean error and loss of each run, and the relative difference of the summed
mean errors, N processes against 1, seed by seed and on average; the spread between the
seeds of the one-process runs is what a difference has to be read against.

    python benchmarks/ddp_train.py --data ds-mix/ --work runs/ddp --steps 300 --seeds 0 1

A run folder that already holds its steps is not trained again (the training resumes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path


def _run(
    data: Path, out: Path, steps: int, nproc: int, threads: int, seed: int, extra: list[str]
) -> dict:
    launcher = [sys.executable, "-m"]
    if nproc > 1:
        launcher += ["torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}", "-m"]
    sets = [f"max_steps={steps}", f"val_every={steps}", "epochs=1000", "patience=1000",
            f"threads={threads}", "workers=0", f"seed={seed}", *extra]  # fmt: skip
    cmd = [*launcher, "photocal.cli", "train", "--data", str(data), "--out", str(out),
           "--device", "cpu", "-q", "--set", *sets]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    subprocess.run(cmd, check=True, env=env)
    return json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset folder (data build)")
    ap.add_argument("--work", type=Path, required=True, help="folder for the two run folders")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="for both runs")
    args = ap.parse_args()

    cores = os.cpu_count() or 1
    runs = {}
    for seed in args.seeds:
        runs[(1, seed)] = _run(args.data, args.work / f"one-s{seed}", args.steps, 1, cores,
                               seed, args.set)  # fmt: skip
        runs[(args.nproc, seed)] = _run(
            args.data, args.work / f"ddp{args.nproc}-s{seed}", args.steps, args.nproc,
            max(1, cores // args.nproc), seed, args.set,
        )  # fmt: skip
    batch = json.loads((args.work / f"one-s{args.seeds[0]}" / "config.json").read_text())
    batch = batch["batch_size"]
    print(f"{args.steps} steps of {batch} crops (global batch) on {cores} CPU cores\n")
    print("| processes | seed | crops/s | median roll / pitch / vfov ° | summed mean error ° "
          "| loss |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    error = {}
    for (nproc, seed), m in runs.items():
        rate = args.steps * batch / (m["train_minutes"] * 60)
        error[nproc, seed] = m["roll_mean_deg"] + m["pitch_mean_deg"] + m["vfov_mean_deg"]
        print(
            f"| {nproc} | {seed} | {rate:.1f} | {m['roll_median_deg']:.2f} / "
            f"{m['pitch_median_deg']:.2f} / {m['vfov_median_deg']:.2f} | "
            f"{error[nproc, seed]:.2f} | {m['loss']:.3f} |"
        )
    print()
    for seed in args.seeds:
        change = 100 * (error[args.nproc, seed] / error[1, seed] - 1)
        print(f"seed {seed}: {args.nproc} processes against 1, summed mean error {change:+.1f} %")
    mean = {n: sum(error[n, s] for s in args.seeds) / len(args.seeds) for n in (1, args.nproc)}
    print(f"mean over seeds: {100 * (mean[args.nproc] / mean[1] - 1):+.1f} %")
    ones = [error[1, s] for s in args.seeds]
    print(f"one process, spread between seeds: {100 * (max(ones) / min(ones) - 1):.1f} %")


if __name__ == "__main__":
    main()
