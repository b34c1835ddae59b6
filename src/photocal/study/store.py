"""The study's state in SQLite: participants bound to browser sessions, batches, votes.

Every method is one short transaction; the database runs in WAL mode with a busy timeout, so
a writer in another process delays a request for at most the timeout instead of freezing the
site (the web app calls these methods from its thread pool, never on the event loop).

Who is careless. Each batch holds ``sentinels_per_batch`` sentinel pairs, distortions nobody
misses. An attentive participant still slips now and then (``lapse``, 5 %); a random clicker
fails half of them. After each batch a participant is blocked when their failures, out of every
sentinel they have answered, would be that many for an attentive participant with probability
at most ``block_tail`` (a binomial tail). How often that blocks random clickers and attentive
people is simulated by ``benchmarks/study_screening.py`` (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import random
import secrets
import sqlite3
import time
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

__all__ = ["StudyConfig", "StudyStore", "StudyError", "block_threshold"]

SCHEMA = """
CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS participants (
    id TEXT PRIMARY KEY, created REAL NOT NULL, blocked INTEGER NOT NULL DEFAULT 0,
    failed_sentinels INTEGER NOT NULL DEFAULT 0, sentinels INTEGER NOT NULL DEFAULT 0,
    session TEXT UNIQUE, source TEXT NOT NULL DEFAULT 'anonymous', finished REAL);
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY, participant TEXT NOT NULL REFERENCES participants(id),
    created REAL NOT NULL, submitted REAL, items TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS images (
    token TEXT PRIMARY KEY, batch TEXT NOT NULL REFERENCES batches(id), file TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS votes (
    batch TEXT NOT NULL REFERENCES batches(id), participant TEXT NOT NULL,
    pair_id INTEGER NOT NULL, sentinel INTEGER NOT NULL, truth_side TEXT NOT NULL,
    choice TEXT NOT NULL, chose_truth INTEGER NOT NULL, rejected INTEGER NOT NULL DEFAULT 0,
    submitted REAL NOT NULL, response_ms INTEGER, screen_w INTEGER, screen_h INTEGER,
    shown_w INTEGER, shown_h INTEGER, PRIMARY KEY (batch, pair_id));
"""
# Columns added since the first study databases; an older database gets them on open.
_ADDED = {
    "participants": ("sentinels INTEGER NOT NULL DEFAULT 0", "session TEXT",
                     "source TEXT NOT NULL DEFAULT 'anonymous'", "finished REAL"),
    "votes": ("response_ms INTEGER", "screen_w INTEGER", "screen_h INTEGER", "shown_w INTEGER",
              "shown_h INTEGER"),
}  # fmt: skip


class StudyError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class StudyConfig:
    batch_size: int = 25
    sentinels_per_batch: int = 7
    lapse: float = 0.05  # an attentive participant's slip rate on sentinels
    block_tail: float = 0.005  # block at failures this unlikely for an attentive participant
    votes_per_pair: int = 10  # accepted votes each regular pair should get

    def __post_init__(self):
        if not 0 < self.sentinels_per_batch < self.batch_size:
            raise ValueError(
                f"a batch of {self.batch_size} needs between 1 and {self.batch_size - 1} "
                f"sentinels, got {self.sentinels_per_batch}"
            )
        if self.votes_per_pair < 1:
            raise ValueError(f"votes per pair must be at least 1, got {self.votes_per_pair}")


PRACTICE_PAIRS = 2  # sentinel pairs shown, with their answers, in the practice


@lru_cache(maxsize=4096)
def block_threshold(sentinels: int, lapse: float = 0.05, tail: float = 0.005) -> int:
    """The fewest failures out of ``sentinels`` that block: the smallest ``k`` with
    ``P(X >= k) <= tail`` for ``X ~ Binomial(sentinels, lapse)``.

    >>> block_threshold(7), block_threshold(14), block_threshold(70)
    (3, 4, 10)
    """
    from scipy.stats import binom

    k = 1
    while binom.sf(k - 1, sentinels, lapse) > tail:
        k += 1
    return k


class StudyStore:
    """Pairs from the manifest; participants, batches and votes in SQLite."""

    def __init__(
        self,
        db: str | Path,
        pairs: list[dict],
        config: StudyConfig | None = None,
        seed: int | None = None,
    ):
        self.db = str(db)
        self.config = config or StudyConfig()
        self.pairs = {p["pair_id"]: p for p in pairs}
        self.regular = [p["pair_id"] for p in pairs if not p.get("sentinel")]
        sentinels = [p["pair_id"] for p in pairs if p.get("sentinel")]
        # The practice shows its pairs' answers: they are never graded in a batch.
        self.practice, self.sentinels = sentinels[:PRACTICE_PAIRS], sentinels[PRACTICE_PAIRS:]
        need = self.config.batch_size - self.config.sentinels_per_batch
        if len(self.sentinels) < self.config.sentinels_per_batch or len(self.regular) < need:
            raise ValueError(
                f"a study needs at least {need} pairs and "
                f"{self.config.sentinels_per_batch + PRACTICE_PAIRS} sentinels "
                f"({PRACTICE_PAIRS} of them for the practice), got {len(self.regular)} and "
                f"{len(sentinels)}"
            )
        self._rng = secrets.SystemRandom() if seed is None else random.Random(seed)
        with self._c() as c:
            c.execute("PRAGMA journal_mode = WAL")
            c.executescript(SCHEMA)
            for table, columns in _ADDED.items():
                have = {r[1] for r in c.execute(f"PRAGMA table_info({table})")}
                for col in columns:
                    if col.split()[0] not in have:
                        c.execute(f"ALTER TABLE {table} ADD COLUMN {col}")
        self.secret = study_secret(self.db)

    @contextmanager
    def _c(self):
        c = sqlite3.connect(self.db, timeout=5, isolation_level=None)
        c.row_factory = sqlite3.Row
        c.execute("PRAGMA busy_timeout = 5000")
        c.execute("PRAGMA foreign_keys = ON")
        try:
            yield c
        finally:
            c.close()

    # ------------------------------------------------------------ participants
    def bind(self, session: str, participant: str | None = None, source: str = "anonymous"):
        """The participant of a browser ``session``: the one it already has, else
        ``participant`` (an invited id or a recruitment platform's, bound here on its first
        visit), else a new anonymous one. An id bound to another session is refused."""
        with self._c() as c:
            c.execute("BEGIN IMMEDIATE")
            mine = c.execute("SELECT * FROM participants WHERE session = ?", (session,)).fetchone()
            if mine is not None and (participant is None or participant == mine["id"]):
                c.execute("COMMIT")
                return mine["id"]
            if participant is None:
                participant = "anon-" + secrets.token_hex(6)
            row = c.execute("SELECT * FROM participants WHERE id = ?", (participant,)).fetchone()
            if row is not None and row["session"] not in (None, session):
                c.execute("ROLLBACK")
                raise StudyError(
                    403, "this participant id is already in use in another browser session"
                )
            if mine is not None:  # the session switches to another id: release the old one
                c.execute("UPDATE participants SET session = NULL WHERE id = ?", (mine["id"],))
            if row is None:
                c.execute(
                    "INSERT INTO participants (id, created, session, source) VALUES (?, ?, ?, ?)",
                    (participant, time.time(), session, source),
                )
            else:
                c.execute(
                    "UPDATE participants SET session = ? WHERE id = ?", (session, participant)
                )
            c.execute("COMMIT")
        return participant

    def participant_of(self, session: str | None) -> str | None:
        if not session:
            return None
        with self._c() as c:
            row = c.execute("SELECT id FROM participants WHERE session = ?", (session,)).fetchone()
        return None if row is None else row["id"]

    def invite(self, n: int) -> list[tuple[str, str]]:
        """``n`` new participant ids with their signed invitation tokens."""
        out = []
        with self._c() as c:
            for _ in range(n):
                pid = "inv-" + secrets.token_hex(6)
                c.execute(
                    "INSERT INTO participants (id, created, source) VALUES (?, ?, 'invite')",
                    (pid, time.time()),
                )
                out.append((pid, sign(self.secret, pid)))
        return out

    def completion_code(self, participant: str) -> str:
        """A code the recruitment platform can check: the same for the same participant."""
        return sign(self.secret, "done:" + participant).split(".")[-1][:12].upper()

    # ------------------------------------------------------------ batches
    def start_batch(self, participant: str) -> str:
        """The participant's open batch, or a new one of pairs they have not judged."""
        cfg = self.config
        with self._c() as c:
            c.execute("BEGIN IMMEDIATE")
            row = c.execute(
                "SELECT blocked FROM participants WHERE id = ?", (participant,)
            ).fetchone()
            if row is None:
                c.execute("ROLLBACK")
                raise StudyError(403, "start from the study's first page")
            if row["blocked"]:
                c.execute("ROLLBACK")
                raise StudyError(
                    403, "this participant id is blocked (too many control pairs answered wrongly)"
                )
            open_batch = c.execute(
                "SELECT id FROM batches WHERE participant = ? AND submitted IS NULL", (participant,)
            ).fetchone()
            if open_batch:
                c.execute("COMMIT")
                return open_batch["id"]
            seen = {
                r[0]
                for r in c.execute(
                    "SELECT pair_id FROM votes WHERE participant = ?", (participant,)
                )
            }
            counts = dict(
                c.execute(
                    "SELECT pair_id, COUNT(*) FROM votes WHERE rejected = 0 GROUP BY pair_id"
                ).fetchall()
            )
            open_pairs = [p for p in self.regular if counts.get(p, 0) < cfg.votes_per_pair]
            if not open_pairs:
                c.execute("ROLLBACK")
                raise StudyError(410, "the study is complete: every pair has its votes")
            fresh = [p for p in open_pairs if p not in seen]
            if not fresh:
                c.execute("ROLLBACK")
                raise StudyError(410, "you have judged every pair there is: thank you")
            self._rng.shuffle(fresh)
            fresh.sort(key=lambda p: counts.get(p, 0))  # the least-voted pairs first
            chosen = fresh[: cfg.batch_size - cfg.sentinels_per_batch]
            controls = list(self.sentinels)
            self._rng.shuffle(controls)
            controls.sort(key=lambda p: p in seen)  # controls they have not seen first
            chosen += controls[: cfg.sentinels_per_batch]
            self._rng.shuffle(chosen)
            batch = secrets.token_urlsafe(12)
            items, images = [], []
            for p in chosen:
                side = self._rng.choice("AB")
                pair = self.pairs[p]
                files = (pair["truth_file"], pair["distorted_file"])
                a, b = files if side == "A" else files[::-1]
                ta, tb = secrets.token_urlsafe(12), secrets.token_urlsafe(12)
                items.append({"pair_id": p, "truth_side": side, "a": ta, "b": tb})
                images += [(ta, batch, a), (tb, batch, b)]
            c.execute(
                "INSERT INTO batches (id, participant, created, items) VALUES (?, ?, ?, ?)",
                (batch, participant, time.time(), json.dumps(items)),
            )
            c.executemany("INSERT INTO images (token, batch, file) VALUES (?, ?, ?)", images)
            c.execute("COMMIT")
        return batch

    def batch(self, batch: str, participant: str | None) -> sqlite3.Row:
        """The batch if it is this participant's (anybody else's is 'no such batch')."""
        with self._c() as c:
            row = c.execute("SELECT * FROM batches WHERE id = ?", (batch,)).fetchone()
        if row is None or participant is None or row["participant"] != participant:
            raise StudyError(404, "no such batch")
        return row

    def image(self, token: str, participant: str | None) -> str:
        """The file behind an opaque image token of this participant's batch."""
        with self._c() as c:
            row = c.execute(
                "SELECT images.file, batches.participant FROM images JOIN batches "
                "ON images.batch = batches.id WHERE images.token = ?",
                (token,),
            ).fetchone()
        if row is None or participant is None or row["participant"] != participant:
            raise StudyError(404, "no such image")
        return row["file"]

    def submit(self, batch: str, participant: str | None, answers: dict[str, str]) -> dict:
        """``answers``: ``{"c0": "A"|"B", ...}`` for every item, optionally ``t0`` (ms to
        answer), ``w0``/``h0`` (the image's displayed size) and ``screen_w``/``screen_h``."""
        with self._c() as c:
            c.execute("BEGIN IMMEDIATE")
            row = c.execute("SELECT * FROM batches WHERE id = ?", (batch,)).fetchone()
            if row is None or participant is None or row["participant"] != participant:
                c.execute("ROLLBACK")
                raise StudyError(404, "no such batch")
            if row["submitted"] is not None:
                c.execute("ROLLBACK")
                raise StudyError(409, "this batch was already submitted")
            items = json.loads(row["items"])
            expected = {f"c{k}" for k in range(len(items))}
            given = {k for k in answers if k.startswith("c")}
            if given != expected:
                c.execute("ROLLBACK")
                raise StudyError(
                    422,
                    f"every pair needs an answer (missing {len(expected - given)}, "
                    f"unexpected {len(given - expected)})",
                )
            bad = [k for k in expected if answers[k] not in ("A", "B")]
            if bad:
                c.execute("ROLLBACK")
                raise StudyError(422, f"answers must be A or B (got {answers[bad[0]][:20]!r})")
            screen = (_int(answers.get("screen_w")), _int(answers.get("screen_h")))
            now, failed, sentinels = time.time(), 0, 0
            for k, item in enumerate(items):
                choice = answers[f"c{k}"]
                sentinel = bool(self.pairs[item["pair_id"]].get("sentinel"))
                truth = choice == item["truth_side"]
                sentinels += sentinel
                failed += sentinel and not truth
                c.execute(
                    "INSERT INTO votes (batch, participant, pair_id, sentinel, truth_side, "
                    "choice, chose_truth, submitted, response_ms, screen_w, screen_h, shown_w, "
                    "shown_h) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (batch, participant, item["pair_id"], int(sentinel), item["truth_side"],
                     choice, int(truth), now, _int(answers.get(f"t{k}")), *screen,
                     _int(answers.get(f"w{k}")), _int(answers.get(f"h{k}"))),
                )  # fmt: skip
            c.execute("UPDATE batches SET submitted = ? WHERE id = ?", (now, batch))
            c.execute("DELETE FROM images WHERE batch = ?", (batch,))
            c.execute(
                "UPDATE participants SET failed_sentinels = failed_sentinels + ?, "
                "sentinels = sentinels + ? WHERE id = ?",
                (failed, sentinels, participant),
            )
            p = c.execute(
                "SELECT failed_sentinels, sentinels FROM participants WHERE id = ?", (participant,)
            ).fetchone()
            cfg = self.config
            blocked = p["failed_sentinels"] >= block_threshold(
                p["sentinels"], cfg.lapse, cfg.block_tail
            )
            if blocked:
                c.execute("UPDATE participants SET blocked = 1 WHERE id = ?", (participant,))
                c.execute("UPDATE votes SET rejected = 1 WHERE participant = ?", (participant,))
            c.execute("COMMIT")
        return {
            "participant": participant,
            "answers": len(items),
            "failed_sentinels": failed,
            "blocked": blocked,
        }

    def finish(self, participant: str) -> str:
        with self._c() as c:
            c.execute(
                "UPDATE participants SET finished = COALESCE(finished, ?) WHERE id = ?",
                (time.time(), participant),
            )
        return self.completion_code(participant)

    # ------------------------------------------------------------ admin
    def stats(self) -> dict:
        with self._c() as c:
            q = lambda sql: c.execute(sql).fetchone()[0]  # noqa: E731
            done = q(
                "SELECT COUNT(*) FROM (SELECT pair_id FROM votes WHERE rejected = 0 AND "
                f"sentinel = 0 GROUP BY pair_id HAVING COUNT(*) >= {self.config.votes_per_pair})"
            )
            return {
                "participants": q("SELECT COUNT(*) FROM participants"),
                "blocked": q("SELECT COUNT(*) FROM participants WHERE blocked = 1"),
                "batches_submitted": q("SELECT COUNT(*) FROM batches WHERE submitted IS NOT NULL"),
                "votes": q("SELECT COUNT(*) FROM votes"),
                "accepted_votes": q("SELECT COUNT(*) FROM votes WHERE rejected = 0"),
                "pairs_with_votes": q(
                    "SELECT COUNT(DISTINCT pair_id) FROM votes WHERE rejected = 0 AND sentinel = 0"
                ),
                "pairs_complete": done,
                "pairs": len(self.regular),
            }

    def export_csv(self) -> str:
        import csv
        import io

        buf = io.StringIO()
        cols = ["participant", "batch", "pair_id", "sentinel", "truth_side", "choice",
                "chose_truth", "rejected", "submitted", "response_ms", "screen_w", "screen_h",
                "shown_w", "shown_h"]  # fmt: skip
        keys = ("vfov_deg", "pitch_deg", "roll_deg")
        cam = [f"{w}_{k}" for w in ("truth", "distorted") for k in keys]
        writer = csv.writer(buf)
        writer.writerow(cols + cam + ["distorted_params"])
        with self._c() as c:
            for r in c.execute(f"SELECT {', '.join(cols)} FROM votes ORDER BY submitted, batch"):
                p = self.pairs.get(r["pair_id"])
                values = (
                    [p[w][k] for w in ("truth", "distorted") for k in keys]
                    if p
                    else [""] * len(cam)
                )
                extra = "+".join(p.get("distorted_params", [])) if p else ""
                writer.writerow([r[k] for k in cols] + values + [extra])
        return buf.getvalue()


def _int(value) -> int | None:
    try:
        v = int(float(value))
    except (TypeError, ValueError):
        return None
    return v if 0 <= v < 10**9 else None


def sign(secret: str, value: str) -> str:
    mac = hmac.new(secret.encode(), value.encode(), hashlib.sha256).hexdigest()[:32]
    return f"{value}.{mac}"


def unsign(secret: str, token: str) -> str | None:
    value, _, _ = token.rpartition(".")
    return value if value and hmac.compare_digest(sign(secret, value), token) else None


def study_secret(db: str | Path) -> str:
    """The study's signing key (sessions, invitations, completion codes), made once and kept
    in its database, so that links and sessions outlive a restart."""
    c = sqlite3.connect(str(db), timeout=5)
    try:
        c.execute("CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        c.execute(
            "INSERT OR IGNORE INTO settings (key, value) VALUES ('secret', ?)",
            (secrets.token_hex(32),),
        )
        c.commit()
        return c.execute("SELECT value FROM settings WHERE key = 'secret'").fetchone()[0]
    finally:
        c.close()
