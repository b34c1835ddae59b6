"""Network time per photo, PyTorch against ONNX Runtime, one thread.

    python benchmarks/runtime_speed.py [--repeats 30] [--onnx float.onnx]

The shipped network on preprocessed inputs (no decoding, no lines), at batch 1 and 32, with and
without mirror averaging (a photo and its mirror image in one batch); milliseconds per photo,
the median of ``--repeats`` runs; ``--onnx`` adds other exports (e.g. the float export beside the
shipped int8 one).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from photocal.calibrator import default_model_path
from photocal.model import load_checkpoint
from photocal.runtime import TorchNet, load_onnx


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--onnx", action="append", default=[], metavar="M.onnx")
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = {
        "torch": TorchNet(load_checkpoint(default_model_path())[0]),
        "onnxruntime": load_onnx(default_model_path("onnx"), threads=1)[0],
        **{f"onnxruntime, {m}": load_onnx(m, threads=1)[0] for m in args.onnx},
    }
    rng = np.random.default_rng(0)
    print("| backend | batch | mirror averaging | ms per photo |")
    print("|---|---|---|---|")
    for name, net in nets.items():
        for batch in (1, 32):
            for mirror in (False, True):
                x = rng.standard_normal((batch * (2 if mirror else 1), 3, 96, 96), np.float32)
                net(x)  # warm up
                times = []
                for _ in range(args.repeats):
                    t = time.perf_counter()
                    net(x)
                    times.append((time.perf_counter() - t) / batch * 1000)
                print(
                    f"| {name} | {batch} | {'on' if mirror else 'off'} | {np.median(times):.2f} |"
                )


if __name__ == "__main__":
    main()
