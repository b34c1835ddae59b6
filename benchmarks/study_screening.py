"""How the study's sentinel rule treats careless and attentive participants (simulation).

    python benchmarks/study_screening.py [--participants 200000]

The rule of ``photocal.study.store`` (block when a participant's sentinel failures would be that
many for an attentive one with probability at most the tail) with the default batch (25 pairs,
7 sentinels), simulated for random clickers (each sentinel failed with probability 0.5; an
"always A" clicker is the same, the truth side being random) and attentive participants who
slip on 5 % of sentinels. Prints the thresholds and the shares blocked after each batch.
"""

from __future__ import annotations

import argparse

import numpy as np

from photocal.study.store import StudyConfig, block_threshold


def blocked_by(batches: int, fail: float, n: int, cfg: StudyConfig, rng) -> np.ndarray:
    """The share of ``n`` participants blocked by the end of each batch."""
    failures = rng.binomial(cfg.sentinels_per_batch, fail, size=(n, batches)).cumsum(1)
    limits = np.array(
        [block_threshold(cfg.sentinels_per_batch * (b + 1), cfg.lapse, cfg.block_tail)
         for b in range(batches)]
    )  # fmt: skip
    return np.maximum.accumulate(failures >= limits, axis=1).mean(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=200_000)
    args = ap.parse_args()
    cfg = StudyConfig()
    rng = np.random.default_rng(0)
    batches = 10
    limits = [block_threshold(cfg.sentinels_per_batch * (b + 1)) for b in range(batches)]
    print(f"batch of {cfg.batch_size}, {cfg.sentinels_per_batch} sentinels, tail "
          f"{cfg.block_tail:g}, lapse {cfg.lapse:g}")  # fmt: skip
    print("failures that block after batch 1..10:", limits)
    careless = blocked_by(batches, 0.5, args.participants, cfg, rng)
    attentive = blocked_by(batches, cfg.lapse, args.participants, cfg, rng)
    print("\n| after batch | random clickers blocked | attentive blocked |")
    print("|---|---|---|")
    for b in range(batches):
        print(f"| {b + 1} | {100 * careless[b]:.1f} % | {100 * attentive[b]:.2f} % |")
    print(f"\nrandom clickers passing their first two batches: {100 * (1 - careless[1]):.1f} %")
    print(f"attentive participants blocked within ten batches: {100 * attentive[-1]:.2f} %")


if __name__ == "__main__":
    main()
