"""A catalogue of calibrated photos, and retrieval by horizon (the paper's image retrieval).

``photocal index DIR --db catalog.sqlite`` calibrates a folder tree once and keeps, per photo,
its file facts, the camera with its uncertainty and the horizon's border points; ``photocal
search`` finds the photos whose horizon is nearest a query's, by the paper's L2 distance on the
two border points: the y of the horizon at x = 0 and at x = width, in image heights measured down
from the top edge. The schema (docs/CATALOG.md) is plain SQLite, for other tools to read; the
border points sit in an R*-tree, so a query reads a few pages, not the table.
"""

from __future__ import annotations

import math
import sqlite3
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ..registry import sha256_file

__all__ = ["Catalog", "Match", "IndexReport", "border_points", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS photos (
    id INTEGER PRIMARY KEY,
    path TEXT UNIQUE NOT NULL,
    size INTEGER NOT NULL,
    mtime REAL NOT NULL,
    sha256 TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    vfov_deg REAL NOT NULL,
    pitch_deg REAL,
    roll_deg REAL NOT NULL,
    vfov_std_deg REAL NOT NULL,
    pitch_std_deg REAL,
    roll_std_deg REAL NOT NULL,
    focal_px REAL NOT NULL,
    horizon_left REAL,
    horizon_right REAL,
    vfov_source TEXT NOT NULL,
    model_sha256 TEXT NOT NULL,
    indexed_at TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS photos_vfov ON photos (vfov_deg);
CREATE VIRTUAL TABLE IF NOT EXISTS horizons USING rtree(
    id, left_lo, left_hi, right_lo, right_hi, vfov_lo, vfov_hi
);
"""


def border_points(est) -> tuple[float, float] | None:
    """The horizon's y at x = 0 and x = width in image heights from the top edge, or None where
    the estimate has no horizon or it runs wholly above or below the frame."""
    ends = est.horizon_endpoints()
    if ends is None:
        return None
    left, right = ends[0][1] / est.height, ends[1][1] / est.height
    if not (math.isfinite(left) and math.isfinite(right)):
        return None
    if max(left, right) < 0.0 or min(left, right) > 1.0:
        return None
    return float(left), float(right)


@dataclass(frozen=True)
class Match:
    """One search result: its distance to the query's border points (image heights)."""

    path: str
    distance: float
    horizon_left: float
    horizon_right: float
    vfov_deg: float

    def to_json(self) -> dict:
        return {
            "path": self.path,
            "distance": round(self.distance, 6),
            "horizon_left": round(self.horizon_left, 6),
            "horizon_right": round(self.horizon_right, 6),
            "vfov_deg": round(self.vfov_deg, 4),
        }


@dataclass
class IndexReport:
    """What an index run did."""

    added: int = 0
    updated: int = 0
    unchanged: int = 0
    removed: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)


class Catalog:
    """A catalogue file (SQLite); ``with Catalog(path) as cat: ...``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.is_dir():
            raise ValueError(f"{self.path}: is a folder, not a catalogue file")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(str(self.path))
            self.db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise ValueError(f"{self.path}: not a photocal catalogue ({exc})") from None
        version = self._meta("schema_version")
        if version is None:
            self._set_meta("schema_version", str(SCHEMA_VERSION))
            self.db.commit()
        elif int(version) != SCHEMA_VERSION:
            raise ValueError(
                f"{self.path}: catalogue schema {version}, this photocal reads {SCHEMA_VERSION}"
            )

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    def __len__(self) -> int:
        return self.db.execute("SELECT COUNT(*) FROM photos").fetchone()[0]

    def _meta(self, key: str) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else None

    def _set_meta(self, key: str, value: str) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    # ------------------------------------------------------------------ writing
    def add(self, path: str, stat: tuple[int, float, str], est, model_sha256: str) -> None:
        """Store (or replace) one photo's estimate; ``stat`` is (size, mtime, sha256)."""
        j = est.to_json()
        points = border_points(est)
        left, right = points if points else (None, None)
        cur = self.db.execute(
            "INSERT INTO photos (path, size, mtime, sha256, width, height, vfov_deg, pitch_deg, "
            "roll_deg, vfov_std_deg, pitch_std_deg, roll_std_deg, focal_px, horizon_left, "
            "horizon_right, vfov_source, model_sha256, indexed_at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(path) DO UPDATE SET size=excluded.size, mtime=excluded.mtime, "
            "sha256=excluded.sha256, width=excluded.width, height=excluded.height, "
            "vfov_deg=excluded.vfov_deg, pitch_deg=excluded.pitch_deg, "
            "roll_deg=excluded.roll_deg, vfov_std_deg=excluded.vfov_std_deg, "
            "pitch_std_deg=excluded.pitch_std_deg, roll_std_deg=excluded.roll_std_deg, "
            "focal_px=excluded.focal_px, horizon_left=excluded.horizon_left, "
            "horizon_right=excluded.horizon_right, vfov_source=excluded.vfov_source, "
            "model_sha256=excluded.model_sha256, indexed_at=excluded.indexed_at "
            "RETURNING id",
            (
                path,
                *stat,
                j["width"],
                j["height"],
                j["vfov_deg"],
                j["pitch_deg"],
                j["roll_deg"],
                j["vfov_std_deg"],
                j["pitch_std_deg"],
                j["roll_std_deg"],
                j["focal_px"],
                left,
                right,
                j["vfov_source"],
                model_sha256,
                time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            ),
        )
        (row_id,) = cur.fetchone()
        self.db.execute("DELETE FROM horizons WHERE id = ?", (row_id,))
        if points:
            v = j["vfov_deg"]
            self.db.execute(
                "INSERT INTO horizons (id, left_lo, left_hi, right_lo, right_hi, vfov_lo, "
                "vfov_hi) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (row_id, left, left, right, right, v, v),
            )

    def remove(self, path: str) -> None:
        row = self.db.execute("SELECT id FROM photos WHERE path = ?", (path,)).fetchone()
        if row:
            self.db.execute("DELETE FROM horizons WHERE id = ?", row)
            self.db.execute("DELETE FROM photos WHERE id = ?", row)

    def index(
        self,
        folder: str | Path,
        calibrator=None,
        model: str | Path | None = None,
        keep_model: bool = False,
        progress: bool = True,
    ) -> IndexReport:
        """Calibrate the photos under ``folder`` (recursively) that are new or changed since the
        last run, prune those gone, and re-index everything when the model differs from the one
        the catalogue was made with (unless ``keep_model``). Bad files are reported in the
        result and left out; the rest goes on."""
        from tqdm import tqdm

        from ..calibrator import Calibrator, model_file
        from ..imageio import check_image_file, find_images

        folder = Path(folder)
        if not folder.is_dir():
            what = "is a file, not a folder" if folder.exists() else "no such folder"
            raise ValueError(f"{folder}: {what}")
        model_path = model_file(model)
        digest = sha256_file(model_path)
        stored_model = self._meta("model_sha256")
        reindex = stored_model is not None and stored_model != digest and not keep_model
        files = [p.resolve() if p.exists() else p.absolute() for p in find_images(folder)]
        if not files:
            raise ValueError(f"{folder}: no images found in this folder")
        report = IndexReport()
        root = str(folder.resolve())
        known = {
            r[0]: r[1:]
            for r in self.db.execute("SELECT path, size, mtime, sha256, model_sha256 FROM photos")
        }
        present = {str(p) for p in files}
        for path in known:
            if (path == root or path.startswith(root.rstrip("/") + "/")) and path not in present:
                self.remove(path)
                report.removed += 1
        todo = []
        for p in files:
            try:
                check_image_file(p)  # a link to nothing is reported, the rest goes on
            except ValueError as exc:
                report.failed.append((str(p), str(exc)))
                print(f"photocal: error: {exc}", file=sys.stderr)
                continue
            st = p.stat()
            row = known.get(str(p))
            if row and row[0] == st.st_size and row[1] == st.st_mtime and not reindex:
                report.unchanged += 1
                continue
            todo.append((p, st))
        kept = keep_model and stored_model is not None
        self._set_meta("model_sha256", stored_model if kept else digest)
        self.db.commit()
        if not todo:
            return report
        calib = calibrator or Calibrator.load(model_path)
        bar = tqdm(total=len(todo), desc="indexing", unit="img", file=sys.stderr,
                   disable=not progress)  # fmt: skip
        for p, st in todo:
            sha = sha256_file(p)
            row = known.get(str(p))
            if row and row[2] == sha and row[3] == digest:  # touched, not changed
                self.db.execute("UPDATE photos SET mtime = ? WHERE path = ?", (st.st_mtime, str(p)))
                report.unchanged += 1
            else:
                try:
                    est = calib.calibrate(p)
                except (ValueError, OSError) as exc:
                    report.failed.append((str(p), str(exc)))
                    bar.write(f"photocal: error: {exc}", file=sys.stderr)
                else:
                    self.add(str(p), (st.st_size, st.st_mtime, sha), est, digest)
                    if row:
                        report.updated += 1
                    else:
                        report.added += 1
            bar.update(1)
            self.db.commit()  # each photo: an interrupted run loses and repeats none
        bar.close()
        return report

    # ------------------------------------------------------------------ reading
    def lookup(self, path: str | Path) -> tuple[float, float] | None:
        """The stored border points of a catalogued photo (None if absent or no horizon)."""
        row = self.db.execute(
            "SELECT horizon_left, horizon_right FROM photos WHERE path = ?",
            (str(Path(path).resolve()),),
        ).fetchone()
        return None if row is None or row[0] is None else (row[0], row[1])

    def search(
        self,
        left: float,
        right: float,
        k: int = 8,
        vfov_deg: float | None = None,
        vfov_tol: float | None = None,
        exclude: str | None = None,
    ) -> list[Match]:
        """The ``k`` photos whose border points are nearest ``(left, right)`` (exact L2 on the
        stored points, best first), optionally only those with vFoV within ``vfov_tol`` of
        ``vfov_deg``, leaving out the path ``exclude``. The R*-tree (border points and vFoV) is
        searched in growing boxes; SQLite orders what a box holds."""
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        lo, hi = -math.inf, math.inf
        if vfov_deg is not None:
            tol = 5.0 if vfov_tol is None else vfov_tol
            lo, hi = vfov_deg - tol, vfov_deg + tol
        select = (
            "SELECT p.path, p.horizon_left, p.horizon_right, p.vfov_deg, "
            "(p.horizon_left - ?) * (p.horizon_left - ?) + "
            "(p.horizon_right - ?) * (p.horizon_right - ?) AS d2 "
            # the R*-tree drives (CROSS JOIN keeps SQLite's planner from scanning photos)
            "FROM horizons h CROSS JOIN photos p ON p.id = h.id "
            "WHERE h.vfov_hi >= ? AND h.vfov_lo <= ? AND p.vfov_deg BETWEEN ? AND ?"
            + (" AND p.path != ?" if exclude is not None else "")
        )
        # the tree holds 32-bit floats: its vFoV bounds are widened by their rounding
        params = [left, left, right, right, lo - 1e-3, hi + 1e-3, lo, hi] + (
            [exclude] if exclude is not None else []
        )
        box = " AND h.left_hi >= ? AND h.left_lo <= ? AND h.right_hi >= ? AND h.right_lo <= ?"
        n = len(self)
        # A box holding about k photos of a uniform spread over the unit square, grown until it
        # holds k; then the k nearest lie within the k-th one's distance d, so a box of half
        # width d holds them all (exact from there).
        radius = max(0.005, 0.5 * math.sqrt(k / max(n, 1)))
        while radius < 64.0:
            rows = self.db.execute(
                select + box + " ORDER BY d2 LIMIT ?",
                [*params, left - radius, left + radius, right - radius, right + radius, k],
            ).fetchall()
            if len(rows) == k:
                d = math.sqrt(rows[-1][4])
                if d > radius:
                    rows = self.db.execute(
                        select + box + " ORDER BY d2 LIMIT ?",
                        [*params, left - d, left + d, right - d, right + d, k],
                    ).fetchall()
                break
            radius *= 2.0
        else:  # far from every photo: order them all
            rows = self.db.execute(select + " ORDER BY d2 LIMIT ?", [*params, k]).fetchall()
        return [Match(r[0], math.sqrt(r[4]), r[1], r[2], r[3]) for r in rows]

    def __iter__(self) -> Iterator[dict]:
        cur = self.db.execute("SELECT * FROM photos ORDER BY path")
        names = [d[0] for d in cur.description]
        for row in cur:
            yield dict(zip(names, row))
