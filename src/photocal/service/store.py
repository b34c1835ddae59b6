"""The service's state: results, jobs and their files under one data folder, in SQLite.

Nothing a request names reaches the file system: results and jobs are looked up by id in the
database (ids are random, of a fixed alphabet), and their files' names are made here from those
ids. SQLite runs in WAL mode with a busy timeout, so worker processes writing a job's progress
never block the HTTP process's reads for long.
"""

from __future__ import annotations

import json
import re
import secrets
import shutil
import sqlite3
import time
from contextlib import contextmanager
from pathlib import Path

from ..atomic import write_atomic

__all__ = ["Store", "ID_PATTERN", "new_id"]

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{16,32}$")

SCHEMA = """
CREATE TABLE IF NOT EXISTS results (
    id TEXT PRIMARY KEY, created REAL NOT NULL, expires REAL NOT NULL, json TEXT NOT NULL,
    image TEXT);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, state TEXT NOT NULL, progress REAL NOT NULL,
    created REAL NOT NULL, updated REAL NOT NULL, expires REAL NOT NULL, params TEXT NOT NULL,
    error TEXT, done INTEGER NOT NULL DEFAULT 0, failed INTEGER NOT NULL DEFAULT 0,
    total INTEGER NOT NULL DEFAULT 0);
"""


def new_id() -> str:
    return secrets.token_urlsafe(16)  # 22 characters


def connect(db: str | Path) -> sqlite3.Connection:
    c = sqlite3.connect(str(db), timeout=10, isolation_level=None)
    c.row_factory = sqlite3.Row
    c.execute("PRAGMA busy_timeout = 10000")
    # WAL with synchronous NORMAL: a commit survives the process being killed (not a power
    # cut), without an fsync per request.
    c.execute("PRAGMA synchronous = NORMAL")
    return c


class Store:
    """Results (a calibration's JSON and its photo) and jobs (insert, batch) under ``root``."""

    def __init__(self, root: str | Path, ttl_s: float = 3600.0):
        self.root = Path(root)
        self.ttl_s = ttl_s
        for sub in ("images", "overlays", "jobs"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.db = self.root / "service.sqlite"
        with self._c() as c:
            c.execute("PRAGMA journal_mode = WAL")
            c.executescript(SCHEMA)

    @contextmanager
    def _c(self):
        c = connect(self.db)
        try:
            yield c
        finally:
            c.close()

    # ---------------------------------------------------------------- results
    def add_result(self, result: dict, image: bytes | None, suffix: str) -> str:
        rid = new_id()
        name = None
        if image is not None:
            name = rid + suffix
            write_atomic(self.root / "images" / name, image)
        now = time.time()
        with self._c() as c:
            c.execute(
                "INSERT INTO results (id, created, expires, json, image) VALUES (?, ?, ?, ?, ?)",
                (rid, now, now + self.ttl_s, json.dumps(result), name),
            )
        return rid

    def result(self, rid: str) -> tuple[dict, Path | None] | None:
        """(the result's JSON, its photo) or None when unknown or expired."""
        if not ID_PATTERN.match(rid):
            return None
        with self._c() as c:
            row = c.execute(
                "SELECT json, image FROM results WHERE id = ? AND expires > ?", (rid, time.time())
            ).fetchone()
        if row is None:
            return None
        image = self.root / "images" / row["image"] if row["image"] else None
        return json.loads(row["json"]), image

    def overlay_path(self, rid: str) -> Path:
        return self.root / "overlays" / f"{rid}.png"  # rid checked by result() first

    # ---------------------------------------------------------------- jobs
    def job_dir(self, jid: str) -> Path:
        return self.root / "jobs" / jid

    def add_job(self, kind: str, params: dict, total: int = 1) -> str:
        jid = new_id()
        self.job_dir(jid).mkdir(parents=True)
        now = time.time()
        with self._c() as c:
            c.execute(
                "INSERT INTO jobs (id, kind, state, progress, created, updated, expires, params,"
                " total) VALUES (?, ?, 'queued', 0, ?, ?, ?, ?, ?)",
                (jid, kind, now, now, now + self.ttl_s, json.dumps(params), total),
            )
        return jid

    def job(self, jid: str) -> dict | None:
        if not ID_PATTERN.match(jid):
            return None
        with self._c() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ?", (jid,)).fetchone()
        if row is None:
            return None
        job = dict(row)
        job["params"] = json.loads(job["params"])
        return job

    def update_job(self, jid: str, **fields) -> None:
        fields["updated"] = time.time()
        if fields.get("state") in ("done", "failed"):
            fields["expires"] = fields["updated"] + self.ttl_s
        keys = ", ".join(f"{k} = ?" for k in fields)
        with self._c() as c:
            c.execute(f"UPDATE jobs SET {keys} WHERE id = ?", (*fields.values(), jid))

    def unfinished_jobs(self) -> list[str]:
        """Jobs a stopped server left queued or running: they are run again (a batch keeps
        the items it finished)."""
        with self._c() as c:
            rows = c.execute(
                "SELECT id FROM jobs WHERE state IN ('queued', 'running') ORDER BY created"
            ).fetchall()
            c.execute("UPDATE jobs SET state = 'queued' WHERE state = 'running'")
        return [r["id"] for r in rows]

    def queued_jobs(self) -> int:
        with self._c() as c:
            return c.execute("SELECT COUNT(*) FROM jobs WHERE state = 'queued'").fetchone()[0]

    # ---------------------------------------------------------------- expiry
    def expire(self) -> int:
        """Delete results and finished jobs past their time (and their files); returns how
        many."""
        now = time.time()
        with self._c() as c:
            old = c.execute("SELECT id, image FROM results WHERE expires <= ?", (now,)).fetchall()
            jobs = c.execute(
                "SELECT id FROM jobs WHERE expires <= ? AND state IN ('done', 'failed')", (now,)
            ).fetchall()
            c.execute("DELETE FROM results WHERE expires <= ?", (now,))
            c.execute("DELETE FROM jobs WHERE expires <= ? AND state IN ('done', 'failed')", (now,))
        for r in old:
            if r["image"]:
                (self.root / "images" / r["image"]).unlink(missing_ok=True)
            self.overlay_path(r["id"]).unlink(missing_ok=True)
        for j in jobs:
            shutil.rmtree(self.job_dir(j["id"]), ignore_errors=True)
        return len(old) + len(jobs)
