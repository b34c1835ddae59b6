"""The study app under load, killed twice: no acknowledged vote lost, none counted twice.

    python benchmarks/study_load.py [--participants 50] [--seconds 12]

``photocal study serve`` on the loopback with a synthetic study (3000 pairs, placeholder images);
``--participants`` simulated people at once, each consenting, starting batches and submitting
them (attentive: they read the truth side from the database, as if they saw it), retrying when
the server is gone. The server and its process group get SIGKILL at one third and two thirds of
the run and are started again at once. At the end: every batch the server acknowledged has its
votes in the database, no vote is there twice, replays are refused, ``PRAGMA integrity_check``
is ok; prints requests per second and latency percentiles.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np


def _study(folder: Path) -> Path:
    pairs = folder / "pairs"
    (pairs / "images").mkdir(parents=True)
    (pairs / "images" / "x.jpg").write_bytes(b"\xff\xd8\xff\xd9")
    with open(pairs / "manifest.jsonl", "w") as f:
        for i in range(3000):
            f.write(json.dumps({"pair_id": i, "sentinel": i % 10 == 9, "truth_file": "images/x.jpg",
                                "distorted_file": "images/x.jpg", "truth": {}, "distorted": {},
                                "distorted_params": []}) + "\n")  # fmt: skip
    return pairs


class Server:
    def __init__(self, pairs: Path, db: Path, token: Path):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.cmd = [sys.executable, "-m", "photocal.cli", "study", "serve", "--pairs", str(pairs),
                    "--db", str(db), "--admin-token-file", str(token),
                    "--port", str(self.port)]  # fmt: skip
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self):
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True)  # fmt: skip
        for _ in range(300):
            try:
                httpx.get(self.url + "/", timeout=1)
                return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("the study server did not start")

    def kill(self):
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=12.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    pairs, db, token = _study(tmp), tmp / "study.sqlite", tmp / "token"
    token.write_text("load-test-admin-token\n")
    server = Server(pairs, db, token)
    server.start()
    stop = time.monotonic() + args.seconds
    acked, latencies, errors, lock = [], [], [], threading.Lock()

    def request(client, method, path, **kw):
        while time.monotonic() < stop + 30:
            t0 = time.perf_counter()
            try:
                r = client.request(method, server.url + path, **kw)
                with lock:
                    latencies.append(time.perf_counter() - t0)
                return r
            except httpx.HTTPError:
                time.sleep(0.2)  # the server is being restarted
        raise RuntimeError("gave up")

    def participant(n):
        with httpx.Client(timeout=30, follow_redirects=False) as c:
            request(c, "POST", "/consent", data={"consent": "yes"})
            while time.monotonic() < stop:
                r = request(c, "POST", "/start")
                if r.status_code != 303:
                    errors.append(f"start {r.status_code}")
                    return
                batch = r.headers["location"].rsplit("/", 1)[1]
                con = sqlite3.connect(db, timeout=30)
                items = json.loads(con.execute("SELECT items FROM batches WHERE id = ?",
                                               (batch,)).fetchone()[0])  # fmt: skip
                con.close()
                answers = {f"c{k}": it["truth_side"] for k, it in enumerate(items)}
                r = request(c, "POST", f"/batch/{batch}", data=answers)
                if r.status_code == 200 and "id='done'" in r.text:
                    with lock:
                        acked.append(batch)
                elif r.status_code != 409:  # 409: stored before a kill cut the answer off
                    errors.append(f"submit {r.status_code}")
                if request(c, "POST", f"/batch/{batch}", data=answers).status_code != 409:
                    errors.append("a replay was accepted")

    threads = [threading.Thread(target=participant, args=(i,)) for i in range(args.participants)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for k in (1, 2):
        time.sleep(max(0.0, t0 + k * args.seconds / 3 - time.monotonic()))
        server.kill()
        server.start()
    for t in threads:
        t.join()
    wall = time.monotonic() - t0
    server.kill()
    con = sqlite3.connect(db)
    check = con.execute("PRAGMA integrity_check").fetchone()[0]
    stored = {b for (b,) in con.execute("SELECT DISTINCT batch FROM votes")}
    per_batch = dict(con.execute("SELECT batch, COUNT(*) FROM votes GROUP BY batch").fetchall())
    dupes = con.execute(
        "SELECT COUNT(*) FROM (SELECT batch, pair_id FROM votes GROUP BY batch, pair_id "
        "HAVING COUNT(*) > 1)"
    ).fetchone()[0]
    votes = con.execute("SELECT COUNT(*) FROM votes").fetchone()[0]
    size = {b: len(json.loads(i)) for b, i in con.execute("SELECT id, items FROM batches")}
    lost = [b for b in acked if b not in stored or per_batch[b] != size[b]]
    lat = np.array(latencies) * 1000
    print(f"{args.participants} participants, {wall:.1f} s, two SIGKILLs: {len(acked)} batches "
          f"acknowledged, {votes} votes stored; lost {len(lost)}, duplicated {dupes}; "
          f"integrity_check {check}; errors {sorted(set(errors)) or 'none'}")  # fmt: skip
    print(f"{len(lat) / wall:.0f} requests/s; latency p50 {np.median(lat):.0f} ms, "
          f"p99 {np.quantile(lat, 0.99):.0f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
