"""``photocal serve``: the calibration service (HTTP API and a page) on FastAPI.

One HTTP process; inference in a pool of worker processes (each loads the model once);
insertions in a pool of their own, so a long render never holds up a calibration. Results, jobs
and files live under the data folder (SQLite + files), so a restart keeps finished results and
runs unfinished jobs again (a batch keeps the photos it finished). Limits, errors, tokens, rate
limiting and the access log are ``photocal.web``'s, shared with the perception study.
"""

import asyncio
import io
import json
import logging
import math
import os
import sys
import zipfile
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path, PurePosixPath

from ..apps.meshes import available_meshes
from ..atomic import write_atomic
from ..extras import require
from ..imageio import IMAGE_SUFFIXES
from ..jsonl import append_jsonl, read_jsonl, repair_jsonl
from ..web import (
    AccessLog,
    BodyLimit,
    RateLimit,
    bearer_token,
    image_size,
    safe_filename,
    secret_matches,
    sniff_image,
    strip_gps,
)
from .store import Store
from .workers import calibrate_upload, insert_job, make_pool

__all__ = ["ServiceConfig", "create_app", "default_data_dir"]

LOG = logging.getLogger("photocal.service")
IMAGE_TYPES = "JPEG, PNG, WebP, TIFF, BMP, GIF or HEIC"


def default_data_dir() -> Path:
    """``$PHOTOCAL_SERVICE_DIR`` or ``~/.cache/photocal/service``."""
    env = os.environ.get("PHOTOCAL_SERVICE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "photocal" / "service"


@dataclass
class ServiceConfig:
    data_dir: Path = field(default_factory=default_data_dir)
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    model: str | None = None
    backend: str | None = None
    token: str | None = None
    result_ttl_s: float = 3600.0
    max_upload_mb: float = 25.0
    max_pixels: int = 50_000_000
    max_queue: int | None = None  # requests waiting beyond the busy workers; default 4 per worker
    calibrate_timeout_s: float = 30.0
    insert_timeout_s: float = 900.0
    insert_spp: int = 32
    rate_per_minute: float = 600.0
    cors_origins: tuple[str, ...] = ()
    batch_max_files: int = 1000  # files of one batch, as form fields or zip entries
    zip_max_total_mb: float = 1000.0

    @property
    def queue_limit(self) -> int:
        return self.workers * 4 if self.max_queue is None else self.max_queue


class ApiError(Exception):
    def __init__(self, status: int, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.headers = status, headers


class WorkerLost(ApiError):
    """A worker process ended under its task, or its pool broke: a crash (500), or the
    service stopping (503; what was running is left for the restart)."""

    def __init__(self, stopping: bool, what: str):
        if stopping:
            super().__init__(
                503, "the service is stopping: try again shortly", {"Retry-After": "1"}
            )
        else:
            super().__init__(500, f"the {what} worker failed; try again")


async def _within(future, seconds: float):
    """The result of a worker's future, or TimeoutError once `seconds` have passed.

    The pool checks its own time limit only between messages, so a task that answers soon
    after its limit would still succeed; here the limit holds at the request, and a task
    over it is cancelled, which ends its worker process (the pool starts a fresh one).
    """
    try:
        return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), seconds)
    except TimeoutError:
        future.cancel()
        raise


def _float(form, key: str, low: float | None = None, high: float | None = None):
    raw = form.get(key)
    if raw is None or str(raw).strip() == "":
        return None
    try:
        value = float(str(raw))
    except ValueError:
        raise ApiError(422, f"{key} must be a number, got {str(raw)[:40]!r}") from None
    if (
        not math.isfinite(value)
        or (low is not None and value <= low)
        or (high is not None and value >= high)
    ):
        raise ApiError(422, f"{key} {value:g} is out of range")
    return value


def _bool(form, key: str, default: bool) -> bool:
    raw = form.get(key)
    if raw is None or str(raw).strip() == "":
        return default
    value = str(raw).strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ApiError(422, f"{key} must be true or false, got {str(raw)[:40]!r}")


CAMERA_OPTIONS = ("vfov_deg", "focal_px", "roll_deg", "pitch_deg", "exif", "refine")
INSERT_OPTIONS = (
    *("result_id", "x", "y", "mesh", "camera_height", "vfov_deg", "pitch_deg", "roll_deg"),
    *("focal_px", "exif", "spp", "light"),
)


def _request_options(form, query, names: tuple[str, ...], files: tuple[str, ...]) -> dict:
    """A request's options by name, from its form fields and its query parameters alike
    (a blank value is no value). 422 for a name the route does not take, a file in place of
    an option, and an option given more than once with different values."""
    given: dict[str, list[str]] = {}
    places = (
        ("field", form.multi_items() if form else ()),
        ("query parameter", query.multi_items()),
    )
    for where, items in places:
        for key, value in items:
            if where == "field" and key in files:
                continue  # the route's uploads
            if key not in names:
                takes = ", ".join((*files, *names) if where == "field" else names)
                raise ApiError(422, f"unknown {where} {key[:40]!r}: this route takes {takes}")
            if not isinstance(value, str):
                raise ApiError(422, f"{key} must be a value, not a file")
            if value.strip():
                given.setdefault(key, []).append(value.strip())
    for key, values in given.items():
        if len({_same_value(v) for v in values}) > 1:
            said = ", ".join(repr(v[:40]) for v in dict.fromkeys(values))
            raise ApiError(422, f"{key} is given more than once, differently: {said}")
    return {key: values[0] for key, values in given.items()}


def _same_value(text: str):
    """What an option's value says, for telling a repeat from a conflict: ``50`` and ``50.0``
    are one number, ``True`` and ``true`` one word."""
    try:
        return float(text)
    except ValueError:
        return text.lower()


def _uploads(form, key: str) -> list:
    """The files of the form's field ``key``; 422 for text there."""
    values = form.getlist(key)
    if any(isinstance(v, str) for v in values):
        raise ApiError(422, f"the field {key!r} must hold a file, not text")
    return values


def _camera_options(form) -> dict:
    options = {
        "vfov_deg": _float(form, "vfov_deg", 0, 180),
        "focal_px": _float(form, "focal_px", 0),
        "roll_deg": _float(form, "roll_deg", -90, 90),  # as the command line's
        "pitch_deg": _float(form, "pitch_deg", -90, 90),
        "exif": _bool(form, "exif", True),
        "refine": _bool(form, "refine", True),
    }
    if options["vfov_deg"] is not None and options["focal_px"] is not None:
        raise ApiError(422, "give vfov_deg or focal_px, not both")
    return options


def create_app(config: ServiceConfig):
    """The FastAPI application (pools start with the app's lifespan)."""
    require("service", "the calibration service")
    from fastapi import FastAPI, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles
    from prometheus_client import (
        CONTENT_TYPE_LATEST,
        CollectorRegistry,
        Counter,
        Gauge,
        Histogram,
        generate_latest,
    )
    from starlette.exceptions import HTTPException
    from starlette.requests import ClientDisconnect

    from ..calibrator import default_backend, default_model_path
    from ..registry import sha256_file

    store = Store(config.data_dir, config.result_ttl_s)
    config.backend = config.backend or default_backend(config.model)
    model_file = Path(config.model) if config.model else default_model_path(config.backend)
    digest = sha256_file(model_file)
    registry = CollectorRegistry()
    requests = Counter(
        "photocal_requests", "HTTP requests", ["route", "method", "status"], registry=registry
    )
    latency = Histogram(
        "photocal_request_seconds",
        "HTTP request latency",
        ["route"],
        buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
        registry=registry,
    )
    queue_depth = Gauge(
        "photocal_queue_depth",
        "calibrations running or waiting, and queued jobs",
        registry=registry,
    )
    Gauge("photocal_model_info", "the model served", ["sha256"], registry=registry).labels(
        digest
    ).set(1)
    # "stopping": set by the signal that stops the server (see run()) or, at the latest, when
    # the lifespan ends; a worker lost then fails nothing, its work is left for the restart.
    state = {"in_flight": 0, "pool": None, "job_pool": None, "tasks": set(), "stopping": False}
    job_slots = asyncio.Semaphore(1)

    def observe(route, method, status, seconds):
        requests.labels(route, method, str(status)).inc()
        latency.labels(route).observe(seconds)

    # ------------------------------------------------------------- calibration
    async def in_pool(key: str, function, args: tuple, timeout: float, what: str):
        """``function(*args)`` in the pool ``state[key]``: TimeoutError past ``timeout``,
        WorkerLost when its worker process ended under it or the pool broke. Pebble leaves a
        pool refusing every task once a worker died with no task of its own (idle, or still
        loading): such a pool is replaced, and a task it refused goes to the new one."""
        from concurrent.futures.process import BrokenProcessPool

        from pebble import ProcessExpired

        pool = state[key]
        try:
            try:
                future = pool.schedule(function, args=args, timeout=timeout)
            except RuntimeError:  # broken before this task came, or stopping
                pool = await renew_pool(key, pool)
                future = pool.schedule(function, args=args, timeout=timeout)
        except RuntimeError as exc:
            failure = exc
        else:
            try:
                return await _within(future, timeout)
            except (BrokenProcessPool, ProcessExpired) as exc:  # not the task's own errors
                failure = exc
        if not isinstance(failure, ProcessExpired):
            await renew_pool(key, pool)
        if state["stopping"]:
            LOG.info("a %s worker ended with the shutdown: left for the restart", what)
        else:
            LOG.error("%s worker failed: %s", what, type(failure).__name__)
        raise WorkerLost(state["stopping"], what)

    async def renew_pool(key: str, broken):
        """The pool ``state[key]``, a fresh one in place of ``broken`` (not while stopping:
        the lifespan stops it)."""
        if not state["stopping"] and state[key] is broken:
            state[key] = make_pool(
                config.workers if key == "pool" else 1, config.model, config.backend
            )
            broken.stop()
            await asyncio.to_thread(broken.join)
        return state[key]

    async def calibrate_bytes(data: bytes, options: dict) -> dict:
        limit = config.workers + config.queue_limit
        if state["in_flight"] >= limit:
            raise ApiError(503, "the service is busy: try again shortly", {"Retry-After": "1"})
        state["in_flight"] += 1
        queue_depth.set(state["in_flight"])
        try:
            timeout = config.calibrate_timeout_s
            try:
                return await in_pool(
                    "pool", calibrate_upload, (data, options), timeout, "calibration"
                )
            except TimeoutError:
                raise ApiError(504, f"calibration took longer than {timeout:g} s") from None
            except WorkerLost:
                raise
            except Exception as exc:  # an error raised inside the worker
                LOG.error("calibration failed in the worker: %s", type(exc).__name__)
                raise ApiError(500, "the calibration worker failed; try again") from None
        finally:
            state["in_flight"] -= 1
            queue_depth.set(state["in_flight"])

    def checked_image(data: bytes) -> str:
        """The sniffed format of an upload, or ApiError: empty, not an image, too large."""
        if not data:
            raise ApiError(400, "empty upload: send an image in the field 'image'")
        kind = sniff_image(data)
        if kind is None:
            raise ApiError(415, f"not an image: send {IMAGE_TYPES}")
        try:
            image_size(data, config.max_pixels)
        except ValueError as exc:
            status = 413 if str(exc).startswith("image too large") else 400
            raise ApiError(status, str(exc)) from None
        return kind

    async def read_request(request: Request, names: tuple, files: tuple):
        """(options, form or None): a multipart or url-encoded form, or another body (an
        image) left unread; options from form fields and query parameters alike."""
        ctype = request.headers.get("content-type", "")
        form = None
        if ctype.startswith("multipart/form-data") or ctype.startswith(
            "application/x-www-form-urlencoded"
        ):
            try:
                form = await request.form(max_files=config.batch_max_files, max_fields=100)
            except Exception as exc:
                raise ApiError(400, f"malformed form: {exc}") from None
        return _request_options(form, request.query_params, names, files), form

    async def calibrated_result(data: bytes, name: str | None, options: dict) -> dict:
        kind = checked_image(data)
        result = await calibrate_bytes(data, {**options, "name": name})
        if "error" in result:
            raise ApiError(422, result["error"])
        stripped, suffix = await asyncio.to_thread(strip_gps, data, kind)
        rid = await asyncio.to_thread(store.add_result, result, stripped, suffix)
        return {**result, "id": rid, "overlay_url": f"/v1/results/{rid}/overlay.png"}

    async def image_from(request: Request, names: tuple):
        """(options, image bytes or None, name) from a form's one field ``image``, or a raw
        image body (its options in the query)."""
        options, form = await read_request(request, names, ("image",))
        if form is None:
            ctype = request.headers.get("content-type", "")
            if not (ctype.startswith("image/") or ctype == "application/octet-stream"):
                raise ApiError(
                    415, "send a multipart form with the field 'image', or an image body"
                )
            data = await request.body()
            if not data:
                raise ApiError(400, "empty upload: the request body holds no image")
            return options, data, None
        uploads = _uploads(form, "image")
        if len(uploads) > 1:
            raise ApiError(
                422, f"one image at a time: {len(uploads)} 'image' fields (/v1/batch takes several)"
            )
        if not uploads:
            return options, None, None
        return options, await uploads[0].read(), safe_filename(uploads[0].filename)

    # ------------------------------------------------------------- jobs
    def job_view(job: dict) -> dict:
        out = {
            "id": job["id"],
            "kind": job["kind"],
            "state": job["state"],
            "progress": round(job["progress"], 3),
            "created": job["created"],
            "updated": job["updated"],
        }
        if job["kind"] == "batch":
            out.update(done=job["done"], failed=job["failed"], total=job["total"])
        if job["error"]:
            out["error"] = job["error"]
        if job["state"] == "done":
            suffix = "result.png" if job["kind"] == "insert" else "result.jsonl"
            out["result_url"] = f"/v1/jobs/{job['id']}/{suffix}"
            if job["kind"] == "insert":
                out["info"] = job["params"].get("info")
        return out

    def start_job(jid: str) -> None:
        task = asyncio.get_running_loop().create_task(run_job(jid))
        state["tasks"].add(task)
        task.add_done_callback(state["tasks"].discard)

    async def run_job(jid: str) -> None:
        async with job_slots:
            job = await asyncio.to_thread(store.job, jid)
            if job is None or job["state"] not in ("queued", "running"):
                return
            await asyncio.to_thread(store.update_job, jid, state="running")
            try:
                if job["kind"] == "insert":
                    await run_insert(job)
                else:
                    await run_batch(job)
            except Exception as exc:
                if state["stopping"]:  # not the job's failure: it runs again after the restart
                    LOG.info("job %s stopped with the service", jid)
                    return
                if isinstance(exc, ApiError):
                    error = str(exc)
                else:
                    LOG.exception("job %s failed", jid)
                    error = f"{type(exc).__name__}: {exc}"
                await asyncio.to_thread(store.update_job, jid, state="failed", error=error)

    async def run_insert(job: dict) -> None:
        params = job["params"]
        found = await asyncio.to_thread(store.result, params["result_id"])
        if found is None or found[1] is None:
            raise ApiError(410, "the photo of this job has expired")
        camera, photo = found
        camera = {**camera, **params.get("camera", {})}
        out = store.job_dir(job["id"]) / "result.png"
        args = (str(store.db), job["id"], str(photo), camera, params, str(out))
        try:
            info = await in_pool("job_pool", insert_job, args, config.insert_timeout_s, "render")
        except TimeoutError:
            raise ApiError(
                504, f"the render took longer than {config.insert_timeout_s:g} s"
            ) from None
        except WorkerLost:
            raise
        except ValueError as exc:
            raise ApiError(422, str(exc)) from None
        await asyncio.to_thread(
            store.update_job,
            job["id"],
            state="done",
            progress=1.0,
            params=json.dumps({**params, "info": info}),
        )

    async def run_batch(job: dict) -> None:
        jdir = store.job_dir(job["id"])
        results = jdir / "results.jsonl"
        await asyncio.to_thread(repair_jsonl, results)
        earlier = await asyncio.to_thread(read_jsonl, results)
        done = {row["path"] for row in earlier}
        items = job["params"]["items"]
        counts = {"done": 0, "failed": 0}
        for row in earlier:
            counts["failed" if "error" in row else "done"] += 1
        lock = asyncio.Lock()
        slots = asyncio.Semaphore(config.workers)

        async def one(item):
            async with slots:
                if state["stopping"]:  # this photo, as the one a worker was on, is left for
                    raise WorkerLost(True, "calibration")  # the restart
                if item["error"]:
                    row = {"path": item["name"], "error": item["error"]}
                else:
                    row = await calibrated_row(item)
                async with lock:
                    # durable before it counts: an acknowledged line survives a power cut too
                    await asyncio.to_thread(append_jsonl, results, row, True)
                    counts["failed" if "error" in row else "done"] += 1
                    n = counts["done"] + counts["failed"]
                    await asyncio.to_thread(
                        store.update_job,
                        job["id"],
                        done=counts["done"],
                        failed=counts["failed"],
                        progress=n / max(1, len(items)),
                    )

        async def calibrated_row(item) -> dict:
            data = await asyncio.to_thread((jdir / "inputs" / item["file"]).read_bytes)
            options = {**job["params"]["options"], "name": item["name"]}
            for attempt in (1, 2):
                try:
                    return await calibrate_bytes_waiting(data, options)
                except WorkerLost as exc:
                    # The shutdown's: not the photo's failure (it is run after the restart).
                    # A crash: once more on a fresh worker; twice, the photo's failure.
                    if state["stopping"]:
                        raise
                    if attempt == 2:
                        return {"path": item["name"], "error": str(exc)}
                except ApiError as exc:
                    return {"path": item["name"], "error": str(exc)}

        await asyncio.gather(*(one(item) for item in items if item["name"] not in done))
        await asyncio.to_thread(
            store.update_job,
            job["id"],
            state="done",
            progress=1.0,
            done=counts["done"],
            failed=counts["failed"],
        )

    async def calibrate_bytes_waiting(data: bytes, options: dict) -> dict:
        """A batch's calibration: waits for room instead of answering 503."""
        while True:
            try:
                return await calibrate_bytes(data, options)
            except ApiError as exc:
                if exc.status != 503 or isinstance(exc, WorkerLost):
                    raise
                await asyncio.sleep(0.2)

    async def expiry_loop():
        while True:
            await asyncio.sleep(60)
            try:
                await asyncio.to_thread(store.expire)
            except Exception:  # noqa: BLE001 - a failed sweep is retried next minute
                LOG.exception("expiring old results failed")

    @asynccontextmanager
    async def lifespan(app):
        state["pool"] = make_pool(config.workers, config.model, config.backend)
        state["job_pool"] = make_pool(1, config.model, config.backend)
        await asyncio.to_thread(store.expire)
        for jid in await asyncio.to_thread(store.unfinished_jobs):
            start_job(jid)
        sweeper = asyncio.get_running_loop().create_task(expiry_loop())
        try:
            yield
        finally:
            state["stopping"] = True
            sweeper.cancel()
            for task in list(state["tasks"]):
                task.cancel()
            for pool in (state["pool"], state["job_pool"]):
                pool.stop()
                pool.join(timeout=10)

    app = FastAPI(
        title="photocal",
        summary="Camera calibration from one photo: field of view, pitch, roll, horizon",
        version=_version(),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    app.state.store = store
    app.state.config = config
    app.state.stopping = lambda: state.update(stopping=True)  # the server was told to stop

    @app.exception_handler(ApiError)
    async def api_error(request, exc: ApiError):
        return JSONResponse({"error": str(exc)}, exc.status, headers=exc.headers)

    @app.exception_handler(HTTPException)
    async def http_error(request, exc: HTTPException):
        return JSONResponse({"error": str(exc.detail)}, exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        return JSONResponse({"error": f"{where}: {first.get('msg', 'invalid')}"}, 422)

    @app.exception_handler(Exception)
    async def internal_error(request, exc: Exception):
        if isinstance(exc, ClientDisconnect):  # gone, or cut off past the body limit
            return JSONResponse({"error": "the client went away"}, 400)
        LOG.exception("internal error")
        return JSONResponse({"error": "internal error"}, 500)

    @app.middleware("http")
    async def authorise(request: Request, call_next):
        if config.token and request.url.path.startswith("/v1/"):
            given = bearer_token(request.headers)
            if not secret_matches(given, config.token):
                said, challenge = (
                    ("a bearer token is required (Authorization: Bearer ...)", "Bearer")
                    if given is None
                    else ("the bearer token is not this service's", 'Bearer error="invalid_token"')
                )
                return JSONResponse({"error": said}, 401, headers={"WWW-Authenticate": challenge})
        return await call_next(request)

    # ------------------------------------------------------------- routes
    @app.post("/v1/calibrate")
    async def calibrate(request: Request):
        """Calibrate one photo: multipart field ``image`` (or a raw image body); optional
        ``vfov_deg``, ``focal_px``, ``roll_deg``, ``pitch_deg``, ``exif`` (default true),
        ``refine`` (default true; false gives the network alone), as form fields or query
        parameters. Answers the JSON object of ``photocal calibrate --json`` with ``id`` and
        ``overlay_url``."""
        options, data, name = await image_from(request, CAMERA_OPTIONS)
        if data is None:
            raise ApiError(400, "no image: send it in the multipart field 'image'")
        return await calibrated_result(data, name, _camera_options(options))

    @app.get("/v1/results/{rid}")
    async def result(rid: str):
        found = await asyncio.to_thread(store.result, rid)
        if found is None:
            raise ApiError(404, "no such result (results are kept for a limited time)")
        return {**found[0], "id": rid, "overlay_url": f"/v1/results/{rid}/overlay.png"}

    @app.get("/v1/results/{rid}/overlay.png")
    async def overlay(rid: str):
        found = await asyncio.to_thread(store.result, rid)
        if found is None or found[1] is None:
            raise ApiError(404, "no such result (results are kept for a limited time)")
        target = store.overlay_path(rid)
        if not target.exists():
            await asyncio.to_thread(_draw_overlay, found[1], found[0], target)
        return FileResponse(target, media_type="image/png")

    @app.get("/v1/meshes")
    async def meshes():
        """The objects ``/v1/insert`` can place (the built-in ones, and fetched meshes)."""
        return {"meshes": available_meshes()}

    @app.post("/v1/insert", status_code=202)
    async def insert(request: Request):
        """Insert a built-in object standing on the ground at pixel ``x``, ``y``: fields
        ``image`` (or ``result_id`` of an earlier calibration), ``x``, ``y``, ``mesh``,
        ``camera_height`` (1.6 m), optional ``vfov_deg``/``pitch_deg``/``roll_deg`` (else
        estimated), ``focal_px`` and ``exif`` (with an image), ``spp`` and ``light``
        (``photo``, the default: lit as the photo is; ``sky``: the built-in sky); all but
        ``image`` as form fields or query parameters. Answers 202 and a job
        (``GET /v1/jobs/{id}``)."""
        from ..extras import missing_modules

        if missing_modules("render"):
            raise ApiError(501, "object insertion needs photocal[render] on the server")
        fields, data, name = await image_from(request, INSERT_OPTIONS)
        x, y = _float(fields, "x"), _float(fields, "y")
        if x is None or y is None:
            raise ApiError(422, "give the pixel x and y where the object stands")
        mesh, names = fields.get("mesh"), available_meshes()
        if not mesh:  # as the CLI's --mesh: no object is chosen for the user
            raise ApiError(422, f"give the mesh to insert: {', '.join(names)}")
        if mesh not in names:
            raise ApiError(422, f"unknown mesh {mesh!r}: choose from {', '.join(names)}")
        height = _float(fields, "camera_height", 0, 1000) or 1.6
        spp = int(_float(fields, "spp", 0, 4097) or config.insert_spp)
        light = str(fields.get("light") or "photo")
        if light not in ("photo", "sky"):
            raise ApiError(422, f"light must be photo or sky, got {light[:20]!r}")
        given = {k: _float(fields, k) for k in ("vfov_deg", "pitch_deg", "roll_deg")}
        rid = fields.get("result_id")
        if data is not None and rid is not None:
            raise ApiError(422, "give an image or a result_id, not both")
        if data is None and ("focal_px" in fields or "exif" in fields):
            raise ApiError(422, "focal_px and exif are for an uploaded image, not a result_id")
        if data is not None:
            options = {**_camera_options(fields), "refine": True}
            result = await calibrated_result(data, name, options)
            rid = result["id"]
        elif rid is None:
            raise ApiError(400, "send an image in the field 'image' or a result_id")
        found = await asyncio.to_thread(store.result, str(rid))
        if found is None or found[1] is None:
            raise ApiError(404, "no such result (results are kept for a limited time)")
        camera = {**found[0], **{k: v for k, v in given.items() if v is not None}}
        if camera.get("pitch_deg") is None:
            raise ApiError(422, "the photo's pitch is unknown: give vfov_deg, pitch_deg, roll_deg")
        _check_ground(camera, x, y, height)
        params = {
            "result_id": rid,
            "x": x,
            "y": y,
            "mesh": mesh,
            "camera_height": height,
            "spp": spp,
            "light": light,
            "camera": {k: v for k, v in given.items() if v is not None},
        }
        jid = await asyncio.to_thread(store.add_job, "insert", params)
        start_job(jid)
        return {"id": jid, "url": f"/v1/jobs/{jid}", "result_id": rid}

    @app.post("/v1/batch", status_code=202)
    async def batch(request: Request):
        """Calibrate several photos: ``image`` fields, zips (field ``image`` or ``zip``) or
        both, with ``/v1/calibrate``'s options for all of them. Answers 202 and a job
        whose result is the CLI's JSON Lines."""
        given, form = await read_request(request, CAMERA_OPTIONS, ("image", "zip"))
        if form is None:
            raise ApiError(415, "send a multipart form with 'image' fields or a zip")
        options = _camera_options(given)
        uploads = [u for key in ("image", "zip") for u in _uploads(form, key)]
        if not uploads:
            raise ApiError(400, "no files: send 'image' fields or a zip")
        entries = []
        for upload in uploads:
            data = await upload.read()
            if data[:4] == b"PK\x03\x04":
                entries += await asyncio.to_thread(_zip_entries, data, config)
            else:
                entries.append((safe_filename(upload.filename) or "image", data))
        if len(entries) > config.batch_max_files:
            raise ApiError(413, f"too many files ({len(entries)}, limit {config.batch_max_files})")
        if not entries:
            raise ApiError(400, "the batch holds no files")
        jid = await asyncio.to_thread(store.add_job, "batch", {}, len(entries))
        items = await asyncio.to_thread(_save_items, store.job_dir(jid), entries, checked_image)
        await asyncio.to_thread(
            store.update_job, jid, params=json.dumps({"items": items, "options": options})
        )
        start_job(jid)
        return {"id": jid, "url": f"/v1/jobs/{jid}", "total": len(items)}

    @app.get("/v1/jobs/{jid}")
    async def job(jid: str):
        found = await asyncio.to_thread(store.job, jid)
        if found is None:
            raise ApiError(404, "no such job")
        return job_view(found)

    @app.get("/v1/jobs/{jid}/result.png")
    async def job_png(jid: str):
        found = await asyncio.to_thread(store.job, jid)
        if found is None or found["kind"] != "insert" or found["state"] != "done":
            raise ApiError(404, "no finished insertion with this id")
        return FileResponse(store.job_dir(jid) / "result.png", media_type="image/png")

    @app.get("/v1/jobs/{jid}/result.jsonl")
    async def job_jsonl(jid: str):
        found = await asyncio.to_thread(store.job, jid)
        if found is None or found["kind"] != "batch":
            raise ApiError(404, "no batch with this id")
        path = store.job_dir(jid) / "results.jsonl"
        data = await asyncio.to_thread(lambda: path.read_bytes() if path.exists() else b"")
        return Response(data, media_type="application/jsonl")

    @app.get("/healthz")
    async def healthz():
        return {
            "status": "ok",
            "workers": config.workers,
            "in_flight": state["in_flight"],
            "model_sha256": digest,
        }

    @app.get("/metrics")
    async def metrics():
        queue_depth.set(state["in_flight"] + await asyncio.to_thread(store.queued_jobs))
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    static = files("photocal.service") / "static"

    @app.get("/", response_class=HTMLResponse)
    async def page():
        return HTMLResponse((static / "index.html").read_text())

    app.mount("/static", StaticFiles(directory=str(static)), name="static")

    if config.cors_origins:
        from starlette.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(config.cors_origins),
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )
    # the API alone: the page and its static files, the schema, /healthz and /metrics load at
    # any rate
    app.add_middleware(RateLimit, per_minute=config.rate_per_minute, only=("/v1/",))
    app.add_middleware(BodyLimit, max_bytes=int(config.max_upload_mb * 1e6))
    app.add_middleware(AccessLog, observe=observe)
    return app


def _version() -> str:
    from .. import __version__

    return __version__


def _check_ground(camera: dict, x: float, y: float, height: float) -> None:
    from ..apps.insert import ground_point
    from ..camera import Camera

    cam = Camera.from_vfov(
        camera["width"],
        camera["height"],
        math.radians(camera["vfov_deg"]),
        math.radians(camera["pitch_deg"]),
        math.radians(camera["roll_deg"]),
    )
    try:
        ground_point(cam, x, y, height)
    except ValueError as exc:
        raise ApiError(422, str(exc)) from None


def _draw_overlay(photo: Path, result: dict, target: Path) -> None:
    from ..calibrator import CameraEstimate
    from ..imageio import open_photo
    from ..overlay import draw_estimate

    image = draw_estimate(open_photo(photo), CameraEstimate.from_json(result))
    buf = io.BytesIO()
    image.save(buf, "PNG")
    write_atomic(target, buf.getvalue())


def _zip_entries(data: bytes, config: ServiceConfig) -> list[tuple[str, bytes]]:
    """The photos of a zip upload as (name, bytes). Any entry whose name is absolute or climbs
    out fails the whole archive; then, as in a folder given to the CLI, hidden entries (and
    macOS's ``__MACOSX`` forks) and those with a suffix no photo has (a README, a PDF) are
    skipped, a name without a suffix is kept; entry count and total uncompressed size limited
    before anything is inflated."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        raise ApiError(400, "not a readable zip archive") from None
    infos = [i for i in archive.infolist() if not i.is_dir()]
    files = [(i, PurePosixPath(i.filename.replace("\\", "/"))) for i in infos]
    for info, name in files:
        if name.is_absolute() or ".." in name.parts or ":" in info.filename:
            raise ApiError(400, f"zip entry {info.filename[:80]!r} points outside the archive")

    def photo(name: PurePosixPath) -> bool:
        hidden = any(p[:1] == "." or p == "__MACOSX" for p in name.parts)
        return not hidden and (not name.suffix or name.suffix.lower() in IMAGE_SUFFIXES)

    entries = [(info, name) for info, name in files if photo(name)]
    if len(entries) > config.batch_max_files:
        raise ApiError(413, f"zip has {len(entries)} files (limit {config.batch_max_files})")
    limit = config.zip_max_total_mb * 1e6
    if sum(info.file_size for info, _ in entries) > limit:
        raise ApiError(413, f"zip inflates beyond {config.zip_max_total_mb:g} MB")
    out, total = [], 0
    for info, name in entries:
        with archive.open(info) as f:
            body = f.read(int(min(limit - total, info.file_size)) + 1)
        total += len(body)
        if len(body) > info.file_size or total > limit:  # a size the header lied about
            raise ApiError(413, f"zip inflates beyond {config.zip_max_total_mb:g} MB")
        parts = [safe_filename(p) or "_" for p in name.parts]
        out.append(("/".join(parts), body))
    return out


def _save_items(folder: Path, entries, check) -> list[dict]:
    """A batch's files under its job folder, GPS removed; bad files recorded, not stored."""
    inputs = folder / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    items, names = [], set()
    for k, (name, data) in enumerate(entries):
        unique, n = name, 1
        while unique in names:  # a number before the suffix: a-2.jpg
            n += 1
            path = PurePosixPath(name)
            unique = str(path.with_name(f"{path.stem}-{n}{path.suffix}"))
        names.add(unique)
        try:
            if not data:
                raise ApiError(400, "empty file")
            kind = check(data)
        except ApiError as exc:
            items.append({"name": unique, "file": None, "error": str(exc)})
            continue
        stripped, suffix = strip_gps(data, kind)
        (inputs / f"{k:05d}{suffix}").write_bytes(stripped)
        items.append({"name": unique, "file": f"{k:05d}{suffix}", "error": None})
    return items


def run(config: ServiceConfig, host: str, port: int) -> None:
    """Serve until stopped (one HTTP process; the pools are its children)."""
    import uvicorn
    from uvicorn.main import STARTUP_FAILURE

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    app = create_app(config)
    LOG.info(
        "serving on http://%s:%d with %d worker(s), data in %s",
        host,
        port,
        config.workers,
        config.data_dir,
    )

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame) -> None:
            # A SIGTERM to the whole process group (systemd's stop) ends the workers too, at
            # once: the app hears of the stop first, so that no work of theirs counts as failed.
            app.state.stopping()
            super().handle_exit(sig, frame)

    # uvicorn's own access log prints query strings; photocal.web's does not.
    server = Server(
        uvicorn.Config(app, host=host, port=port, access_log=False, log_level="warning")
    )
    try:  # as uvicorn.run
        server.run()
    except KeyboardInterrupt:
        pass
    if not server.started:
        sys.exit(STARTUP_FAILURE)
