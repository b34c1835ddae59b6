"""The study web app: forced-choice A/B pages, batches with sentinels, results in SQLite.

    photocal study serve --pairs PAIRS --db study.sqlite --admin-token "$(openssl rand -hex 16)"

A participant enters an id and gets batches of 20 pairs, 2 of them sentinels (obviously distorted
pairs), each pair with the ground-truth composite randomly on the left or the right. They choose
the image where the object's orientation looks better, told to ignore colour, texture, shadows and
lighting (the paper's instruction). A participant who picks the distorted image in both sentinels
of a batch, or in three sentinels overall, is blocked: their votes are kept but marked rejected,
and they get no more batches. A batch is submitted once: a second submission is refused, as is an
incomplete or malformed one. ``/admin`` (token required) shows the progress; ``/admin/export.csv``
exports every vote with its pair's cameras.
"""

import csv
import html
import io
import json
import random
import re
import secrets
import sqlite3
import time
from pathlib import Path

from ..extras import require

__all__ = ["create_app", "StudyStore", "BATCH_SIZE", "SENTINELS_PER_BATCH"]

BATCH_SIZE = 20
SENTINELS_PER_BATCH = 2
BLOCK_AFTER_FAILED_SENTINELS = 3
INSTRUCTION = (
    "In which image does the object's orientation look better? Ignore the colour, "
    "texture, shadows and lighting on or around the object: judge only how it stands "
    "in the scene."
)
ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

SCHEMA = """
CREATE TABLE IF NOT EXISTS participants (
    id TEXT PRIMARY KEY, created REAL NOT NULL, blocked INTEGER NOT NULL DEFAULT 0,
    failed_sentinels INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY, participant TEXT NOT NULL REFERENCES participants(id),
    created REAL NOT NULL, submitted REAL, items TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS votes (
    batch TEXT NOT NULL REFERENCES batches(id), participant TEXT NOT NULL,
    pair_id INTEGER NOT NULL, sentinel INTEGER NOT NULL, truth_side TEXT NOT NULL,
    choice TEXT NOT NULL, chose_truth INTEGER NOT NULL, rejected INTEGER NOT NULL DEFAULT 0,
    submitted REAL NOT NULL, PRIMARY KEY (batch, pair_id));
"""


class StudyError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class StudyStore:
    """The study's state in SQLite; every method is one transaction."""

    def __init__(self, db: str | Path, pairs: list[dict], seed: int | None = None):
        self.db = str(db)
        self.pairs = {p["pair_id"]: p for p in pairs}
        self.regular = [p["pair_id"] for p in pairs if not p.get("sentinel")]
        self.sentinels = [p["pair_id"] for p in pairs if p.get("sentinel")]
        if (
            len(self.sentinels) < SENTINELS_PER_BATCH
            or len(self.regular) < BATCH_SIZE - SENTINELS_PER_BATCH
        ):
            raise ValueError(
                f"a study needs at least {BATCH_SIZE - SENTINELS_PER_BATCH} pairs "
                f"and {SENTINELS_PER_BATCH} sentinels, got {len(self.regular)} and "
                f"{len(self.sentinels)}"
            )
        self._rng = secrets.SystemRandom() if seed is None else random.Random(seed)
        with self._connect() as c:
            c.executescript(SCHEMA)

    def _connect(self) -> sqlite3.Connection:
        c = sqlite3.connect(self.db, timeout=30)
        c.row_factory = sqlite3.Row
        c.execute("PRAGMA foreign_keys = ON")
        return c

    def start_batch(self, participant: str) -> str:
        if not ID_PATTERN.match(participant or ""):
            raise StudyError(422, "a participant id is 1-64 letters, digits, '.', '_' or '-'")
        with self._connect() as c:
            row = c.execute(
                "SELECT blocked FROM participants WHERE id = ?", (participant,)
            ).fetchone()
            if row is None:
                c.execute(
                    "INSERT INTO participants (id, created) VALUES (?, ?)",
                    (participant, time.time()),
                )
            elif row["blocked"]:
                raise StudyError(
                    403, "this participant id is blocked (too many sentinel pairs answered wrongly)"
                )
            open_batch = c.execute(
                "SELECT id FROM batches WHERE participant = ? AND submitted IS NULL", (participant,)
            ).fetchone()
            if open_batch:
                return open_batch["id"]
            seen = {
                r["pair_id"]
                for r in c.execute(
                    "SELECT pair_id FROM votes WHERE participant = ?", (participant,)
                )
            }
            counts = dict(
                c.execute(
                    "SELECT pair_id, COUNT(*) FROM votes WHERE rejected = 0 GROUP BY pair_id"
                ).fetchall()
            )
            fresh = [p for p in self.regular if p not in seen] or list(self.regular)
            self._rng.shuffle(fresh)
            fresh.sort(key=lambda p: counts.get(p, 0))  # the least-voted pairs first
            chosen = fresh[: BATCH_SIZE - SENTINELS_PER_BATCH]
            chosen += self._rng.sample(self.sentinels, SENTINELS_PER_BATCH)
            self._rng.shuffle(chosen)
            items = [{"pair_id": p, "truth_side": self._rng.choice("AB")} for p in chosen]
            batch = secrets.token_urlsafe(12)
            c.execute(
                "INSERT INTO batches (id, participant, created, items) VALUES (?, ?, ?, ?)",
                (batch, participant, time.time(), json.dumps(items)),
            )
        return batch

    def batch(self, batch: str) -> sqlite3.Row:
        with self._connect() as c:
            row = c.execute("SELECT * FROM batches WHERE id = ?", (batch,)).fetchone()
        if row is None:
            raise StudyError(404, "no such batch")
        return row

    def submit(self, batch: str, answers: dict[str, str]) -> dict:
        """``answers``: ``{"c0": "A"|"B", ...}`` for every item. Returns the outcome."""
        with self._connect() as c:
            c.execute("BEGIN IMMEDIATE")
            row = c.execute("SELECT * FROM batches WHERE id = ?", (batch,)).fetchone()
            if row is None:
                raise StudyError(404, "no such batch")
            if row["submitted"] is not None:
                raise StudyError(409, "this batch was already submitted")
            items = json.loads(row["items"])
            expected = {f"c{k}" for k in range(len(items))}
            extra = set(answers) - expected
            missing = expected - set(answers)
            if missing or extra:
                raise StudyError(
                    422,
                    f"every pair needs an answer (missing {len(missing)}, unexpected {len(extra)})",
                )
            bad = [k for k, v in answers.items() if v not in ("A", "B")]
            if bad:
                raise StudyError(422, f"answers must be A or B (got {answers[bad[0]]!r})")
            now, failed = time.time(), 0
            for k, item in enumerate(items):
                choice = answers[f"c{k}"]
                sentinel = bool(self.pairs[item["pair_id"]].get("sentinel"))
                truth = choice == item["truth_side"]
                failed += sentinel and not truth
                c.execute(
                    "INSERT INTO votes (batch, participant, pair_id, sentinel, truth_side, "
                    "choice, chose_truth, submitted) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        batch,
                        row["participant"],
                        item["pair_id"],
                        int(sentinel),
                        item["truth_side"],
                        choice,
                        int(truth),
                        now,
                    ),
                )
            c.execute("UPDATE batches SET submitted = ? WHERE id = ?", (now, batch))
            c.execute(
                "UPDATE participants SET failed_sentinels = failed_sentinels + ? WHERE id = ?",
                (failed, row["participant"]),
            )
            total = c.execute(
                "SELECT failed_sentinels FROM participants WHERE id = ?", (row["participant"],)
            ).fetchone()[0]
            blocked = failed >= SENTINELS_PER_BATCH or total >= BLOCK_AFTER_FAILED_SENTINELS
            if blocked:
                c.execute("UPDATE participants SET blocked = 1 WHERE id = ?", (row["participant"],))
                c.execute(
                    "UPDATE votes SET rejected = 1 WHERE participant = ?", (row["participant"],)
                )
        return {"participant": row["participant"], "failed_sentinels": failed, "blocked": blocked}

    def stats(self) -> dict:
        with self._connect() as c:
            q = lambda sql: c.execute(sql).fetchone()[0]  # noqa: E731
            return {
                "participants": q("SELECT COUNT(*) FROM participants"),
                "blocked": q("SELECT COUNT(*) FROM participants WHERE blocked = 1"),
                "batches_submitted": q("SELECT COUNT(*) FROM batches WHERE submitted IS NOT NULL"),
                "votes": q("SELECT COUNT(*) FROM votes"),
                "accepted_votes": q("SELECT COUNT(*) FROM votes WHERE rejected = 0"),
                "pairs_with_votes": q(
                    "SELECT COUNT(DISTINCT pair_id) FROM votes WHERE rejected = 0 AND sentinel = 0"
                ),
            }

    def export_csv(self) -> str:
        buf = io.StringIO()
        cols = [
            "participant",
            "batch",
            "pair_id",
            "sentinel",
            "truth_side",
            "choice",
            "chose_truth",
            "rejected",
            "submitted",
        ]
        cam = [
            f"{w}_{k}"
            for w in ("truth", "distorted")
            for k in ("vfov_deg", "pitch_deg", "roll_deg")
        ]
        writer = csv.writer(buf)
        writer.writerow(cols + cam + ["distorted_params"])
        with self._connect() as c:
            for r in c.execute(f"SELECT {', '.join(cols)} FROM votes ORDER BY submitted, batch"):
                p = self.pairs[r["pair_id"]]
                writer.writerow(
                    [r[k] for k in cols]
                    + [
                        p[w][k]
                        for w in ("truth", "distorted")
                        for k in ("vfov_deg", "pitch_deg", "roll_deg")
                    ]
                    + ["+".join(p.get("distorted_params", []))]
                )
        return buf.getvalue()


CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
    ".pair{display:flex;gap:1em;margin:1.5em 0;align-items:flex-start}"
    ".pair label{flex:1;text-align:center;cursor:pointer}"
    ".pair img{width:100%;border:3px solid #ddd}input:checked+img{border-color:#2a6}"
    ".err{color:#b00}"
)


def _page(title: str, body: str) -> str:
    return (
        f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>"
        f"{html.escape(title)}</title><style>{CSS}</style></head><body>{body}</body></html>"
    )


def create_app(pairs_dir: str | Path, db: str | Path, admin_token: str, seed: int | None = None):
    """The FastAPI application for a folder made by ``photocal study pairs``."""
    require("study", "the study web app")
    from fastapi import FastAPI, Form, Request
    from fastapi.responses import HTMLResponse, PlainTextResponse, RedirectResponse
    from fastapi.staticfiles import StaticFiles

    pairs_dir = Path(pairs_dir)
    manifest = pairs_dir / "manifest.jsonl"
    if not manifest.exists():
        raise ValueError(
            f"{pairs_dir}: no manifest.jsonl (make the pairs with 'photocal study pairs' first)"
        )
    if not admin_token or len(admin_token) < 8:
        raise ValueError("the admin token must be at least 8 characters")
    pairs = [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]
    store = StudyStore(db, pairs, seed=seed)
    app = FastAPI(title="photocal perception study", docs_url=None, redoc_url=None)
    app.state.store = store
    app.mount("/images", StaticFiles(directory=pairs_dir / "images"), name="images")

    def error(exc: StudyError) -> HTMLResponse:
        return HTMLResponse(
            _page(
                "Error",
                f"<p class='err' id='error'>{html.escape(str(exc))}</p><p><a href='/'>Back</a></p>",
            ),
            status_code=exc.status,
        )

    def check_token(request: Request):
        given = request.query_params.get("token") or request.headers.get("x-admin-token", "")
        if not secrets.compare_digest(given, admin_token):
            raise StudyError(401, "admin token required")

    @app.get("/", response_class=HTMLResponse)
    def index():
        return _page(
            "Perception study",
            f"<h1>Which object looks right?</h1><p>You will see "
            f"{BATCH_SIZE} pairs of images. Each shows the same object inserted into "
            f"the same photo. {html.escape(INSTRUCTION)}</p><form method='post' "
            "action='/start'><label>Participant id <input name='participant' "
            "id='participant' required></label> <button id='start'>Start</button>"
            "</form>",
        )

    @app.post("/start")
    def start(participant: str = Form("")):
        try:
            batch = store.start_batch(participant.strip())
        except StudyError as exc:
            return error(exc)
        return RedirectResponse(f"/batch/{batch}", status_code=303)

    @app.get("/batch/{batch}", response_class=HTMLResponse)
    def show(batch: str):
        try:
            row = store.batch(batch)
        except StudyError as exc:
            return error(exc)
        if row["submitted"] is not None:
            return error(StudyError(409, "this batch was already submitted"))
        parts = [f"<h1>{html.escape(INSTRUCTION)}</h1><form method='post' id='batch'>"]
        for k, item in enumerate(json.loads(row["items"])):
            p = store.pairs[item["pair_id"]]
            a, b = (
                (p["truth_file"], p["distorted_file"])
                if item["truth_side"] == "A"
                else (p["distorted_file"], p["truth_file"])
            )
            parts.append(
                f"<div class='pair'><span>{k + 1}.</span>"
                f"<label><input type='radio' name='c{k}' value='A' required "
                f"id='c{k}A'><img src='/{html.escape(a)}' alt='A'><br>A</label>"
                f"<label><input type='radio' name='c{k}' value='B' id='c{k}B'>"
                f"<img src='/{html.escape(b)}' alt='B'><br>B</label></div>"
            )
        parts.append("<button id='submit'>Submit</button></form>")
        return _page("Perception study", "".join(parts))

    @app.post("/batch/{batch}")
    async def submit(batch: str, request: Request):
        form = await request.form()
        try:
            out = store.submit(batch, {k: str(v) for k, v in form.items()})
        except StudyError as exc:
            return error(exc)
        if out["blocked"]:
            return HTMLResponse(
                _page(
                    "Thank you",
                    "<p id='blocked'>Thank you. Too many "
                    "control pairs were answered wrongly, so this id can "
                    "take no more batches.</p>",
                )
            )
        pid = html.escape(out["participant"])
        return HTMLResponse(
            _page(
                "Thank you",
                f"<p id='done'>Thank you, {pid}: your "
                f"{BATCH_SIZE} answers are saved.</p><form method='post' "
                f"action='/start'><input type='hidden' name='participant' "
                f"value='{pid}'><button id='next'>Next batch</button></form>",
            )
        )

    @app.get("/admin", response_class=HTMLResponse)
    def admin(request: Request):
        try:
            check_token(request)
        except StudyError as exc:
            return error(exc)
        rows = "".join(
            f"<tr><td>{k}</td><td id='{k}'>{v}</td></tr>" for k, v in store.stats().items()
        )
        return _page(
            "Study admin",
            f"<h1>Study progress</h1><table>{rows}</table><p><a "
            "href='/admin/export.csv?token="
            + html.escape(admin_token)
            + "'>Export votes (CSV)</a></p>",
        )

    @app.get("/admin/export.csv")
    def export(request: Request):
        try:
            check_token(request)
        except StudyError as exc:
            return PlainTextResponse(str(exc), status_code=exc.status)
        return PlainTextResponse(store.export_csv(), media_type="text/csv")

    return app
