"""Load on ``photocal serve`` over the loopback, against the library call on the same machine.

    python benchmarks/service_load.py [--requests 200] [--image PHOTO.jpg]

For 1 and 2 workers: the latency of ``POST /v1/calibrate`` one request at a time (p50, p99)
beside the library's ``Calibrator.calibrate`` on the same bytes (one thread, the same ONNX
Runtime backend), then the throughput with 4 clients at once; last, an overload (1 worker, no
queue, 16 clients) counts 503 answers against timeouts. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from photocal import Calibrator
from photocal.calibrator import example_photo_path


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    def __init__(self, workers: int, *extra: str):
        self.port = _port()
        self.dir = tempfile.TemporaryDirectory()
        cmd = [sys.executable, "-m", "photocal.cli", "serve", "--port", str(self.port)]
        cmd += ["--workers", str(workers), "--data-dir", self.dir.name, "--rate-per-minute", "0"]
        self.proc = subprocess.Popen(
            [*cmd, *extra],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.url = f"http://127.0.0.1:{self.port}"
        for _ in range(600):
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)

    def close(self):
        os.killpg(self.proc.pid, signal.SIGTERM)
        self.proc.wait(timeout=60)
        self.dir.cleanup()


def _post(client, url, data):
    t0 = time.perf_counter()
    r = client.post(url + "/v1/calibrate", files={"image": ("p.jpg", data, "image/jpeg")})
    return r.status_code, time.perf_counter() - t0


def _concurrent(url, data, clients, total, timeout=60.0):
    codes, times, lock = [], [], threading.Lock()
    per = total // clients

    def run():
        with httpx.Client(timeout=timeout) as client:
            for _ in range(per):
                try:
                    code, dt = _post(client, url, data)
                except httpx.TimeoutException:
                    code, dt = "timeout", timeout
                with lock:
                    codes.append(code)
                    times.append(dt)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return codes, times, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--image", default=str(example_photo_path()))
    args = ap.parse_args()
    data = Path(args.image).read_bytes()

    calib = Calibrator.load(backend="onnx", threads=1)
    calib.calibrate(data)
    lib = []
    for _ in range(min(args.requests, 100)):
        t0 = time.perf_counter()
        calib.calibrate(data)
        lib.append(time.perf_counter() - t0)
    lib_p50 = 1000 * np.median(lib)
    p99 = 1000 * np.quantile(lib, 0.99)
    print(f"library call (ONNX Runtime, one thread): p50 {lib_p50:.1f} ms, p99 {p99:.1f} ms")

    print("\n| workers | p50 one at a time | p99 | p50 / library | requests/s, 4 clients |")
    print("|---|---|---|---|---|")
    throughput = {}
    for workers in (1, 2):
        s = Served(workers)
        try:
            with httpx.Client(timeout=60) as client:
                for _ in range(5):
                    _post(client, s.url, data)  # warm up every worker
                seq = [_post(client, s.url, data)[1] for _ in range(min(args.requests, 100))]
            codes, _, wall = _concurrent(s.url, data, 4, args.requests)
            assert all(c == 200 for c in codes), set(codes)
            throughput[workers] = len(codes) / wall
            p50 = 1000 * np.median(seq)
            print(
                f"| {workers} | {p50:.1f} ms | {1000 * np.quantile(seq, 0.99):.1f} ms | "
                f"{p50 / lib_p50:.2f}x | {throughput[workers]:.1f} |"
            )
        finally:
            s.close()
    print(f"\n2 workers / 1 worker throughput: {throughput[2] / throughput[1]:.2f}x")

    s = Served(1, "--max-queue", "0")
    try:
        codes, times, wall = _concurrent(s.url, data, 16, 160, timeout=30)
    finally:
        s.close()
    n = {str(k): codes.count(k) for k in sorted(set(codes), key=str)}
    print(
        f"overload (1 worker, no queue, 16 clients, 160 requests in {wall:.1f} s): {n}; "
        f"slowest answer {max(times):.2f} s"
    )


if __name__ == "__main__":
    main()
