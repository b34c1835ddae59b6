"""``photocal serve`` as users and attackers meet it: a real server process on the loopback,
driven with httpx; the page in headless Chromium; a SIGKILL in the middle of a batch."""

import io
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")
pytest.importorskip("pebble")
httpx = pytest.importorskip("httpx")

from photocal import Calibrator  # noqa: E402
from photocal.calibrator import example_photo_path  # noqa: E402

EXAMPLE = example_photo_path()
CLI_KEYS = {
    "path", "width", "height", "vfov_deg", "pitch_deg", "roll_deg", "focal_px", "horizon_offset",
    "horizon_left_px", "horizon_right_px", "K", "R", "vfov_std_deg", "pitch_std_deg",
    "roll_std_deg", "vfov_source", "refined", "fusion", "warnings",
}  # fmt: skip


class Server:
    """``photocal serve`` in its own process group, on a free port."""

    def __init__(self, port: int, data_dir: Path, *args: str, env: dict | None = None):
        self.port, self.data_dir, self.args = port, data_dir, args
        self.env = {**os.environ, **(env or {})}
        self.log = data_dir.parent / f"serve-{port}.log"
        self.proc = None

    def start(self) -> "Server":
        cmd = [sys.executable, "-m", "photocal.cli", "serve", "--port", str(self.port)]
        cmd += ["--data-dir", str(self.data_dir), *self.args]
        self.proc = subprocess.Popen(
            cmd, stdout=open(self.log, "ab"), stderr=subprocess.STDOUT, env=self.env,
            start_new_session=True,
        )  # fmt: skip
        deadline = time.time() + 120
        while time.time() < deadline:
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            try:
                if httpx.get(self.url("/healthz"), timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise AssertionError("the server did not come up: " + self.log.read_text()[-3000:])

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture(scope="module")
def server(tmp_path_factory, free_port):
    root = tmp_path_factory.mktemp("service")
    s = Server(
        free_port(), root / "data", "--workers", "1", "--max-upload-mb", "5", "--zip-max-mb",
        "2", "--batch-max-files", "30", "--rate-per-minute", "0",
    ).start()  # fmt: skip
    yield s
    s.stop()


@pytest.fixture(scope="module")
def library():
    return Calibrator.load(backend="onnx")


def _post(server, path, timeout=120, **kwargs):
    return httpx.post(server.url(path), timeout=timeout, **kwargs)


def _photo_bytes(seed=0, w=320, h=240, fmt="JPEG") -> bytes:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (120, 160, 230)
    img[h // 2 :] = (90, 80, 60)
    img = np.clip(img + rng.integers(0, 30, img.shape), 0, 255).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(img).save(out, fmt)
    return out.getvalue()


def _is_error(r, status):
    body = r.json()
    return r.status_code == status and set(body) == {"error"} and "Traceback" not in r.text


def test_calibrate_answers_the_cli_json_with_an_id_and_overlay(server, library):
    files = {"image": ("../../holiday/example.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
    r = _post(server, "/v1/calibrate", files=files)
    assert r.status_code == 200, r.text
    row = r.json()
    assert set(row) == CLI_KEYS | {"id", "overlay_url"}
    assert row["path"] == "example.jpg"  # the upload's name, its folders dropped
    truth = library.calibrate(EXAMPLE).to_json()
    for key in ("vfov_deg", "pitch_deg", "roll_deg", "focal_px", "horizon_offset"):
        assert math.isclose(row[key], truth[key], abs_tol=1e-6), key
    assert row["fusion"] == truth["fusion"]
    # A raw image body gives the same camera; network only when refine is false.
    raw = _post(server, "/v1/calibrate", content=EXAMPLE.read_bytes(),
                headers={"content-type": "image/jpeg"}).json()  # fmt: skip
    assert raw["path"] is None and raw["vfov_deg"] == row["vfov_deg"]
    net = _post(server, "/v1/calibrate", files=files, data={"refine": "false"}).json()
    assert net["fusion"]["model"] == "network" and net["refined"] is False
    given = _post(server, "/v1/calibrate", files=files, data={"vfov_deg": "60"}).json()
    assert given["vfov_source"] == "given" and math.isclose(given["vfov_deg"], 60, abs_tol=1e-3)
    overlay = httpx.get(server.url(row["overlay_url"]), timeout=60)
    assert overlay.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(overlay.content)).size == (800, 600)
    again = httpx.get(server.url(f"/v1/results/{row['id']}"), timeout=30).json()
    assert again["vfov_deg"] == row["vfov_deg"]


def _bomb_png(side=30000) -> bytes:
    """A PNG whose header claims side x side pixels, with almost no data behind it."""

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64))


@pytest.mark.parametrize(
    "name, data, status, says",
    [
        ("empty.jpg", b"", 400, "empty upload"),
        ("notes.jpg", b"these are words, not pixels\n" * 10, 415, "not an image"),
        ("malformed.jpg", b"\xff\xd8\xff\xe0" + bytes(range(256)) * 8, 400, "not a readable image"),
        ("truncated.jpg", EXAMPLE.read_bytes()[:3000], 422, "truncated"),
        ("one.png", _photo_bytes(w=1, h=1, fmt="PNG"), 422, "too small"),
        ("bomb.png", _bomb_png(), 413, "image too large"),
        ("big.jpg", b"\xff\xd8\xff" + b"\x00" * 6_000_000, 413, "request body too large"),
    ],
    ids=lambda v: v if isinstance(v, str) and v.count(".") == 1 else "",
)
def test_the_bad_input_corpus_gets_one_line_json_errors(server, name, data, status, says):
    r = _post(server, "/v1/calibrate", files={"image": (name, data, "image/jpeg")})
    assert _is_error(r, status), (r.status_code, r.text)
    assert says in r.json()["error"] and "\n" not in r.json()["error"]


def test_chunked_uploads_over_the_limit_get_413(server):
    """No Content-Length to refuse by: the limit is counted as the body arrives, on a raw
    image body and on a multipart form alike, for every upload route."""

    def raw():
        yield b"\xff\xd8\xff"
        for _ in range(60):
            yield b"\x00" * 100_000

    def form():
        yield (
            b'--b0undary\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"'
            b"\r\nContent-Type: image/jpeg\r\n\r\n"
        )
        yield from raw()
        yield b"\r\n--b0undary--\r\n"

    for route, body, ctype in (
        ("/v1/calibrate", raw, "image/jpeg"),
        ("/v1/calibrate", form, "multipart/form-data; boundary=b0undary"),
        ("/v1/batch", form, "multipart/form-data; boundary=b0undary"),
        ("/v1/insert", form, "multipart/form-data; boundary=b0undary"),
    ):
        r = _post(server, route, content=body(), headers={"content-type": ctype})
        assert _is_error(r, 413), (route, ctype, r.status_code, r.text)
        assert "request body too large (limit 5 MB)" in r.json()["error"]
    assert _post(
        server, "/v1/calibrate", files={"image": ("e.jpg", EXAMPLE.read_bytes())}
    ).is_success


def test_bad_fields_and_requests_are_json_errors(server):
    files = {"image": ("e.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
    for data, says in (
        ({"vfov_deg": "wide"}, "vfov_deg must be a number"),
        ({"vfov_deg": "200"}, "out of range"),
        ({"refine": "maybe"}, "refine must be true or false"),
        ({"vfov_deg": "50", "focal_px": "500"}, "not both"),
    ):
        r = _post(server, "/v1/calibrate", files=files, data=data)
        assert _is_error(r, 422) and says in r.json()["error"], r.text
    r = _post(server, "/v1/calibrate", content=b"{}", headers={"content-type": "application/json"})
    assert _is_error(r, 415)
    r = _post(server, "/v1/calibrate", data={"refine": "true"})
    assert _is_error(r, 400) and "no image" in r.json()["error"]


def test_options_come_as_fields_or_query_parameters_and_none_is_ignored(server):
    """A raw image body takes its options in the query; a form may too. A name the route
    does not take, a second image and an option given twice, differently, are 422s."""
    jpeg, raw = EXAMPLE.read_bytes(), {"content-type": "image/jpeg"}
    files = {"image": ("e.jpg", jpeg, "image/jpeg")}
    net = _post(server, "/v1/calibrate?refine=false", content=jpeg, headers=raw).json()
    assert net["refined"] is False and net["fusion"]["model"] == "network", net
    given = _post(server, "/v1/calibrate?vfov_deg=63.5", files=files).json()
    assert given["vfov_source"] == "given" and math.isclose(given["vfov_deg"], 63.5, abs_tol=1e-3)
    same = _post(server, "/v1/calibrate?refine=false", files=files, data={"refine": "false"})
    assert same.status_code == 200 and same.json()["refined"] is False
    one = _post(server, "/v1/calibrate?vfov_deg=50", files=files, data={"vfov_deg": "50.0"})
    assert one.status_code == 200 and math.isclose(one.json()["vfov_deg"], 50, abs_tol=1e-3)
    two = [("image", ("a.jpg", jpeg, "image/jpeg")), ("image", ("b.png", _photo_bytes(fmt="PNG")))]
    for route, kwargs, status, says in (
        ("/v1/calibrate?vfov_deg=wide", {"content": jpeg, "headers": raw}, 422,
         "vfov_deg must be a number"),
        ("/v1/calibrate?refine=true", {"files": files, "data": {"refine": "false"}}, 422,
         "refine is given more than once, differently: 'false', 'true'"),
        ("/v1/calibrate", {"files": two}, 422, "one image at a time: 2 'image' fields"),
        ("/v1/calibrate", {"files": files, "data": {"bogus": "1"}}, 422,
         "unknown field 'bogus': this route takes image, vfov_deg"),
        ("/v1/calibrate?bogus=1", {"content": jpeg, "headers": raw}, 422,
         "unknown query parameter 'bogus': this route takes vfov_deg"),
        ("/v1/calibrate", {"files": {**files, "refine": ("r.txt", b"false")}}, 422,
         "refine must be a value, not a file"),
        ("/v1/calibrate", {"data": {"image": "e.jpg"}}, 422, "'image' must hold a file"),
        ("/v1/calibrate", {"content": b"", "headers": raw}, 400,
         "empty upload: the request body holds no image"),
        ("/v1/batch?bogus=1", {"files": two}, 422, "unknown query parameter 'bogus'"),
        ("/v1/batch", {"files": two, "data": {"bogus": "1"}}, 422,
         "unknown field 'bogus': this route takes image, zip, vfov_deg"),
        ("/v1/batch?pitch_deg=95", {"files": two}, 422, "pitch_deg 95 is out of range"),
        ("/v1/calibrate?roll_deg=120", {"files": files}, 422, "roll_deg 120 is out of range"),
    ):  # fmt: skip
        r = _post(server, route, **kwargs)
        assert _is_error(r, status) and says in r.json()["error"], (route, r.text)
    twins = [two[0], two[0]]  # one name twice: numbered before the suffix
    job = _post(server, "/v1/batch?refine=false", files=twins).json()
    rows = httpx.get(server.url(_wait_job(server, job["url"])["result_url"])).text.splitlines()
    assert [json.loads(row)["refined"] for row in rows] == [False, False]
    assert sorted(json.loads(row)["path"] for row in rows) == ["a-2.jpg", "a.jpg"]


def test_insert_takes_its_options_as_fields_or_query_parameters_alike(server):
    pytest.importorskip("mitsuba")
    files = {"image": ("e.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
    rid = _post(server, "/v1/calibrate", files=files).json()["id"]
    at = {"result_id": rid, "x": "400", "y": "550", "mesh": "cone"}
    for query, kwargs, says in (
        ("?x=400&y=50&mesh=cone", {"data": {"result_id": rid}}, "horizon"),  # read, and checked
        ("", {"data": {**at, "refine": "false"}}, "unknown field 'refine'"),
        ("?bogus=1", {"data": at}, "unknown query parameter 'bogus'"),
        ("?x=401", {"data": at}, "x is given more than once, differently"),
        ("", {"data": at, "files": files}, "an image or a result_id, not both"),
        ("", {"data": {**at, "focal_px": "500"}}, "focal_px and exif are for an uploaded image"),
    ):
        r = _post(server, "/v1/insert" + query, **kwargs)
        assert _is_error(r, 422) and says in r.json()["error"], (query, r.text)


def test_no_request_path_reaches_the_file_system(server):
    for path in (
        "/v1/results/..%2F..%2Fservice.sqlite",
        "/v1/results/%2e%2e%2f%2e%2e%2fetc%2fpasswd/overlay.png",
        "/v1/results/....//....//service.sqlite",
        "/v1/jobs/..%2Fservice.sqlite/result.jsonl",
        "/static/..%2F..%2Fservice%2Fstore.py",
        "/static/%2e%2e/__init__.py",
    ):
        r = httpx.get(server.url(path), timeout=30)
        assert r.status_code == 404 and "error" in r.json(), (path, r.text[:200])


def test_gps_is_never_stored_or_returned(server):
    img = Image.fromarray(np.full((480, 640, 3), 128, np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769).update({0xA405: 28, 0xA002: 640, 0xA003: 480})  # f35, width, height
    exif.get_ifd(0x8825).update({1: "N", 2: (48.0, 51.0, 30.0), 3: "E", 4: (2.0, 17.0, 40.0)})
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif)
    r = _post(server, "/v1/calibrate", files={"image": ("shot.jpg", buf.getvalue(), "image/jpeg")})
    row = r.json()
    assert r.status_code == 200 and row["vfov_source"] == "exif"  # the rest of EXIF is used
    assert set(row) == CLI_KEYS | {"id", "overlay_url"} and "gps" not in r.text.lower()
    stored = list((server.data_dir / "images").glob(row["id"] + ".*"))
    assert len(stored) == 1
    kept = Image.open(stored[0]).getexif()
    assert 0x8825 not in kept and kept.get_ifd(0x8769)[0xA405] == 28


def test_cors_is_closed_by_default_and_the_schema_health_and_metrics_answer(server):
    r = httpx.get(server.url("/healthz"), headers={"Origin": "https://evil.example"}, timeout=30)
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = httpx.options(
        server.url("/v1/calibrate"),
        headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"},
        timeout=30,
    )
    assert "access-control-allow-origin" not in pre.headers
    schema = httpx.get(server.url("/openapi.json"), timeout=30).json()
    assert {"/v1/calibrate", "/v1/insert", "/v1/batch", "/v1/jobs/{jid}"} <= set(schema["paths"])
    metrics = httpx.get(server.url("/metrics"), timeout=30).text
    digest = httpx.get(server.url("/healthz"), timeout=30).json()["model_sha256"]
    assert 'photocal_requests_total{method="GET",route="/healthz",status="200"}' in metrics
    assert f'photocal_model_info{{sha256="{digest}"}} 1.0' in metrics
    assert "photocal_request_seconds_bucket" in metrics and "photocal_queue_depth" in metrics
    log = server.log.read_text()
    assert '"GET /healthz" 200' in log


def _wait_job(server, url, timeout=300):
    deadline = time.time() + timeout
    while time.time() < deadline:
        job = httpx.get(server.url(url), timeout=30).json()
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {url} did not finish: {job}")


def test_a_batch_of_images_and_a_zip_gives_the_cli_json_lines(server, library, tmp_path):
    photos = {f"p{i}.jpg": _photo_bytes(seed=i) for i in range(3)}
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w") as z:
        for name, data in photos.items():
            z.writestr(f"trip/{name}", data)
        # as in a folder given to the CLI: what is not a photo by its name is skipped
        z.writestr("trip/readme.txt", "not a photo")
        z.writestr("__MACOSX/trip/._p0.jpg", b"\0\5\26\7 a resource fork")
        z.writestr("trip/.hidden.jpg", _photo_bytes(seed=9))
        z.writestr("trip/empty.jpg", b"")  # a photo by its name: counted, and failed
    files = [("image", (n, d, "image/jpeg")) for n, d in photos.items()]
    files.append(("image", ("all.zip", archive.getvalue(), "application/zip")))
    r = _post(server, "/v1/batch", files=files)
    assert r.status_code == 202 and r.json()["total"] == 7, r.text
    job = _wait_job(server, r.json()["url"])
    assert (job["state"], job["done"], job["failed"]) == ("done", 6, 1)
    rows = [json.loads(x) for x in httpx.get(server.url(job["result_url"])).text.splitlines()]
    by_path = {row["path"]: row for row in rows}
    assert sorted(by_path) == sorted([*photos, *(f"trip/{n}" for n in photos), "trip/empty.jpg"])
    assert by_path["trip/empty.jpg"]["error"] == "empty file"
    for name, data in photos.items():
        truth = library.calibrate(data).to_json()
        for path in (name, f"trip/{name}"):
            assert set(by_path[path]) == CLI_KEYS
            assert math.isclose(by_path[path]["roll_deg"], truth["roll_deg"], abs_tol=1e-6)


@pytest.mark.parametrize(
    "entries, status, says",
    [
        ({"../escape.jpg": b"x"}, 400, "outside the archive"),
        ({"ok.jpg": b"x", "../run.sh": b"x"}, 400, "outside the archive"),  # not a photo: still
        ({"..\\..\\evil.exe": b"x"}, 400, "outside the archive"),
        ({"/etc/cron.d/x.jpg": b"x"}, 400, "outside the archive"),
        ({"zeros.jpg": b"\x00" * 3_000_000}, 413, "inflates beyond 2 MB"),
        ({f"f{i}.jpg": b"x" for i in range(31)}, 413, "31 files (limit 30)"),
    ],
)
def test_zip_limits(server, entries, status, says):
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries.items():
            z.writestr(zipfile.ZipInfo(name), data, zipfile.ZIP_DEFLATED)
    r = _post(server, "/v1/batch", files={"zip": ("a.zip", archive.getvalue(), "application/zip")})
    assert _is_error(r, status) and says in r.json()["error"], r.text


def test_insert_renders_a_job_with_progress(server):
    pytest.importorskip("mitsuba")
    row = _post(server, "/v1/calibrate", files={"image": ("e.jpg", EXAMPLE.read_bytes())}).json()
    bad = _post(server, "/v1/insert", data={"result_id": row["id"], "x": 400, "y": 550})
    assert _is_error(bad, 422) and "give the mesh to insert: " in bad.json()["error"]
    bad = _post(server, "/v1/insert", data={"result_id": row["id"], "x": 400, "y": 50,
                                             "mesh": "cone"})  # fmt: skip
    assert _is_error(bad, 422) and "horizon" in bad.json()["error"]
    bad = _post(server, "/v1/insert", data={"result_id": row["id"], "x": 400, "y": 550,
                                             "mesh": "teapot"})  # fmt: skip
    assert _is_error(bad, 422) and "unknown mesh 'teapot'" in bad.json()["error"]
    r = _post(server, "/v1/insert", data={"result_id": row["id"], "x": 400, "y": 550,
                                           "mesh": "cone", "spp": 4})  # fmt: skip
    assert r.status_code == 202, r.text
    job = _wait_job(server, r.json()["url"])
    assert job["state"] == "done" and job["progress"] == 1.0, job
    assert job["info"]["mesh"] == "cone" and 1 < job["info"]["distance_m"] < 30
    png = httpx.get(server.url(job["result_url"]), timeout=30)
    composite = np.asarray(Image.open(io.BytesIO(png.content)).convert("RGB"), np.float32)
    photo = np.asarray(Image.open(EXAMPLE).convert("RGB"), np.float32)
    changed = np.abs(composite - photo).max(-1) > 30
    assert composite.shape == photo.shape and 200 < changed.sum() < 0.2 * changed.size
    ys, xs = np.nonzero(changed)
    assert abs(np.median(xs) - 400) < 60 and np.max(ys) < 570  # standing where it was put


def test_a_token_guards_the_api_and_overload_gives_503_not_timeouts(tmp_path, free_port):
    token = "service-token-1234"
    s = Server(free_port(), tmp_path / "data", "--workers", "1", "--max-queue", "0",
               "--rate-per-minute", "0", env={"PHOTOCAL_TOKEN": token}).start()  # fmt: skip
    try:
        files = {"image": ("e.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
        r = _post(s, "/v1/calibrate", files=files)
        assert _is_error(r, 401) and "a bearer token is required" in r.json()["error"]
        r = _post(s, "/v1/calibrate", files=files, headers={"authorization": "Bearer typo"})
        assert _is_error(r, 401) and "not this service's" in r.json()["error"]
        for bad in (b"Bearer \xc3\xa9\xff", b"Bearer", b"Basic abc", b"Bearer " + b"x" * 5000):
            r = _post(s, "/v1/calibrate", files=files, headers=[(b"authorization", bad)])
            assert _is_error(r, 401), (bad[:20], r.status_code)
        auth = {"authorization": f"Bearer {token}"}
        assert _post(s, "/v1/calibrate", files=files, headers=auth).status_code == 200
        assert httpx.get(s.url("/healthz")).status_code == 200  # health and page stay open
        assert "photocal" in httpx.get(s.url("/")).text
        codes, retry = [], []

        def hit():
            r = _post(s, "/v1/calibrate", files=files, headers=auth, timeout=60)
            codes.append(r.status_code)
            if r.status_code == 503:
                retry.append(r.headers.get("retry-after"))

        threads = [threading.Thread(target=hit) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(codes) == 8 and set(codes) <= {200, 503} and 200 in codes and 503 in codes
        assert all(r == "1" for r in retry)
        assert "service-token-1234" not in s.log.read_text()
    finally:
        s.stop()


def test_usage_errors_are_one_line_before_anything_starts(tmp_path):
    (tmp_path / "short").write_text("abc\n")
    for args, says in (
        (["--token-file", str(tmp_path / "short")], "at least 8 characters"),
        (["--token-file", str(tmp_path / "none")], "cannot read it"),
        (["--workers", "0"], "--workers 0 is impossible"),
        (["--port", "70000"], "not a TCP port"),
    ):
        out = subprocess.run([sys.executable, "-m", "photocal.cli", "serve", *args],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
        err = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(err) == 1 and says in err[0], out.stderr


def test_a_calibration_over_its_time_limit_is_504_and_its_worker_replaced(tmp_path):
    from starlette.testclient import TestClient

    from photocal.service.app import ServiceConfig, create_app

    config = ServiceConfig(data_dir=tmp_path, workers=1, calibrate_timeout_s=0.001)
    app = create_app(config)
    files = {"image": ("e.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
    with TestClient(app) as client:
        r = client.post("/v1/calibrate", files=files)
        assert _is_error(r, 504) and "longer than 0.001 s" in r.json()["error"]
        config.calibrate_timeout_s = 60.0
        r = client.post("/v1/calibrate", files=files)
        assert r.status_code == 200 and r.json()["width"] == 800  # a fresh worker answered


def test_a_sigkill_mid_batch_loses_and_repeats_nothing(tmp_path, free_port):
    port = free_port()
    s = Server(port, tmp_path / "data", "--workers", "2", "--rate-per-minute", "0").start()
    names = [f"shot{i:02d}.jpg" for i in range(24)]
    files = [("image", (n, _photo_bytes(seed=i, w=640, h=480), "image/jpeg"))
             for i, n in enumerate(names)]  # fmt: skip
    kept = _post(s, "/v1/calibrate", files={"image": ("kept.jpg", EXAMPLE.read_bytes())}).json()
    job = _post(s, "/v1/batch", files=files).json()
    deadline = time.time() + 120
    while httpx.get(s.url(job["url"])).json()["done"] < 4:
        assert time.time() < deadline
        time.sleep(0.05)
    s.kill()
    results = s.data_dir / "jobs" / job["id"] / "results.jsonl"
    before = [json.loads(x)["path"] for x in results.read_text().splitlines() if x.endswith("}")]
    assert 4 <= len(before) < 24  # killed mid-batch
    s.start()
    try:
        final = _wait_job(s, job["url"])
        rows = [json.loads(x) for x in httpx.get(s.url(final["result_url"])).text.splitlines()]
        paths = [r["path"] for r in rows]
        assert sorted(paths) == names and len(paths) == len(set(paths))  # none lost, none twice
        assert set(before) <= set(paths) and all("error" not in r for r in rows)
        assert final["done"] == 24 and final["failed"] == 0
        # A result acknowledged before the kill is still served.
        assert httpx.get(s.url(f"/v1/results/{kept['id']}")).json()["vfov_deg"] == kept["vfov_deg"]
    finally:
        s.stop()


def test_the_page_in_headless_chromium(server, chromium):
    pytest.importorskip("mitsuba")
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    for width, keyboard in ((1280, False), (390, True)):
        browser = chromium(width, 900)
        browser.get(server.url("/"))
        wait = WebDriverWait(browser, 120)
        browser.find_element(By.ID, "file").send_keys(str(EXAMPLE))
        wait.until(lambda b: "°" in b.find_element(By.ID, "vfov").text)
        result = json.loads(
            browser.execute_script(
                "return fetch(document.getElementById('download-json').href).then(r => r.text())"
            )
        )
        assert browser.find_element(By.ID, "pitch").text.startswith(f"{result['pitch_deg']:.1f}")
        line = browser.find_element(By.ID, "horizon")
        y1 = float(line.get_attribute("y1"))
        assert math.isclose(y1, result["horizon_left_px"][1], abs_tol=0.01)
        assert line.is_displayed()
        # Layout: nothing wider than the window; side by side on a desktop, stacked on a phone.
        scroll = browser.execute_script("return document.documentElement.scrollWidth")
        photo = browser.find_element(By.ID, "photo").rect
        panel = browser.find_element(By.CLASS_NAME, "panel").rect
        assert scroll <= width and photo["width"] <= width
        if width > 600:
            assert panel["x"] > photo["x"] + photo["width"] - 1 and photo["width"] > 600
        else:
            assert panel["y"] >= photo["y"] + photo["height"] - 1 and photo["width"] > 330
        size = browser.execute_script("return parseFloat(getComputedStyle(document.body).fontSize)")
        assert size >= 14
        # The network-only toggle.
        browser.find_element(By.ID, "network-only").click()
        wait.until(lambda b: "the network alone" in b.find_element(By.ID, "source").text)
        browser.find_element(By.ID, "network-only").click()
        wait.until(lambda b: "the network alone" not in b.find_element(By.ID, "source").text)
        # Insert an object: a click on the ground, or the keyboard (arrows, then Enter).
        browser.find_element(By.CSS_SELECTOR, "#quality option[value='8']").click()
        stage = browser.find_element(By.ID, "stage")
        if keyboard:
            stage.send_keys(Keys.ARROW_DOWN, Keys.ENTER)
        else:
            rect = stage.rect
            browser.execute_script(
                "arguments[0].dispatchEvent(new MouseEvent('click', {bubbles: true, "
                "clientX: arguments[1], clientY: arguments[2]}))",
                stage,
                rect["x"] + rect["width"] * 0.5,
                rect["y"] + rect["height"] * 0.9,
            )
        composite = wait.until(ec.visibility_of_element_located((By.ID, "composite")))
        wait.until(lambda b, c=composite: b.execute_script("return arguments[0].naturalWidth", c))
        assert browser.execute_script("return arguments[0].naturalWidth", composite) == 800
        assert "Inserted a" in browser.find_element(By.ID, "status").text
        assert browser.find_element(By.ID, "download-composite").is_displayed()
        assert not browser.find_element(By.ID, "error").is_displayed()


def test_a_port_in_use_is_refused_before_the_service_says_it_is_there(tmp_path):
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        serve = ["serve", "--port", str(port), "--workers", "1", "--data-dir", str(tmp_path)]
        r = subprocess.run(
            [sys.executable, "-m", "photocal", *serve], capture_output=True, text=True, timeout=120
        )
    said = f"photocal: error: 127.0.0.1:{port}: cannot listen there (Address already in use)"
    assert r.returncode == 1 and r.stderr.strip() == said  # and no address announced


@pytest.mark.parametrize(
    "flags", [["--max-upload-mb", "0"], ["--insert-spp", "0"], ["--max-queue", "-1"]]
)
def test_impossible_limits_are_usage_errors(flags, capsys, tmp_path):
    from photocal.cli import main

    assert main(["serve", "--data-dir", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"photocal serve: error: {flags[0]} {flags[1]} is impossible")
    assert len(err.splitlines()) == 1


def _job_state(s, jid) -> str:
    import sqlite3

    with sqlite3.connect(s.data_dir / "service.sqlite") as db:
        return db.execute("SELECT state FROM jobs WHERE id = ?", (jid,)).fetchone()[0]


def _batch_rows(s, jid):
    results = s.data_dir / "jobs" / jid / "results.jsonl"
    lines = results.read_text().splitlines() if results.exists() else []
    return [json.loads(x) for x in lines if x.endswith("}")]


def test_a_sigterm_to_the_process_group_mid_batch_is_no_photos_failure(tmp_path, free_port):
    """What systemd's stop does: SIGTERM to every process of the service, its workers too.
    A worker killed by the shutdown fails neither its photo nor the job: stopped before the
    first photo, then again mid-batch, the batch finishes after the restarts with every photo
    calibrated once."""
    s = Server(free_port(), tmp_path / "data", "--workers", "1", "--rate-per-minute", "0")
    names = [f"p{i:02d}.jpg" for i in range(10)]
    files = [("image", (n, _photo_bytes(seed=i), "image/jpeg")) for i, n in enumerate(names)]
    job = _post(s.start(), "/v1/batch", files=files).json()
    s.stop()  # at once: the worker is still loading the model, or on the first photo
    assert _batch_rows(s, job["id"]) == [] and _job_state(s, job["id"]) == "running"
    s.start()
    deadline = time.time() + 120
    while len(_batch_rows(s, job["id"])) < 2:
        assert time.time() < deadline, httpx.get(s.url(job["url"])).json()
        time.sleep(0.05)
    s.stop()  # mid-batch, the worker busy on a photo
    before = _batch_rows(s, job["id"])
    assert [r for r in before if "error" in r] == [] and len(before) < len(names)
    assert _job_state(s, job["id"]) == "running"
    s.start()
    try:
        final = _wait_job(s, job["url"])
        rows = [json.loads(x) for x in httpx.get(s.url(final["result_url"])).text.splitlines()]
        assert [r for r in rows if "error" in r] == []
        assert sorted(r["path"] for r in rows) == names  # none lost, none twice
        assert (final["state"], final["done"], final["failed"]) == ("done", len(names), 0)
        assert "calibration worker failed" not in s.log.read_text()
    finally:
        s.stop()


def _workers(server) -> list[int]:
    """The pids of the server's calibration worker processes (spawned, model loaded)."""
    pids = []
    for task in Path(f"/proc/{server.proc.pid}/task").iterdir():
        pids += [int(p) for p in (task / "children").read_text().split()]
    return [p for p in pids if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]


def test_a_worker_killed_outside_a_shutdown_is_replaced_and_its_photo_tried_again(
    tmp_path, free_port
):
    """Pebble leaves a pool whose idle worker died refusing every task: the service replaces
    it; a photo whose worker dies under it is tried once more on a fresh one."""
    s = Server(free_port(), tmp_path / "data", "--workers", "1", "--rate-per-minute", "0").start()
    try:
        files = {"image": ("e.jpg", EXAMPLE.read_bytes(), "image/jpeg")}
        assert _post(s, "/v1/calibrate", files=files).status_code == 200
        (idle,) = _workers(s)
        os.kill(idle, signal.SIGKILL)
        time.sleep(0.5)  # the pool has seen it
        r = _post(s, "/v1/calibrate", files=files)
        assert r.status_code == 200 and r.json()["width"] == 800, r.text
        names = [f"p{i}.jpg" for i in range(6)]
        batch = [("image", (n, _photo_bytes(seed=i), "image/jpeg")) for i, n in enumerate(names)]
        job = _post(s, "/v1/batch", files=batch).json()
        deadline = time.time() + 120
        while not _batch_rows(s, job["id"]):
            assert time.time() < deadline
            time.sleep(0.05)
        for pid in _workers(s):
            os.kill(pid, signal.SIGKILL)
        final = _wait_job(s, job["url"])
        assert (final["state"], final["done"], final["failed"]) == ("done", 6, 0), final
        assert sorted(r["path"] for r in _batch_rows(s, job["id"])) == names
        assert "calibration worker failed: " in s.log.read_text()  # and said so
    finally:
        s.stop()


def test_the_rate_limit_counts_the_api_alone_so_the_page_loads_at_any_rate(tmp_path):
    from starlette.testclient import TestClient

    from photocal.service.app import ServiceConfig, create_app

    app = create_app(ServiceConfig(data_dir=tmp_path, workers=1, rate_per_minute=12))  # burst 2
    with TestClient(app) as client:
        for _ in range(3):
            for path in ("/", "/static/app.js", "/static/app.css", "/openapi.json", "/metrics"):
                assert client.get(path).status_code == 200, path
        codes = [client.get("/v1/meshes").status_code for _ in range(3)]
        assert codes == [200, 200, 429]
        r = client.get("/v1/results/nosuchresultatall00")
        assert _is_error(r, 429) and int(r.headers["retry-after"]) >= 1
        assert client.get("/").status_code == 200


def test_upload_names_keep_their_letters_in_any_script(server):
    long = "é" * 300 + ".jpg"
    files = {"image": (long, EXAMPLE.read_bytes(), "image/jpeg")}
    row = _post(server, "/v1/calibrate", files=files).json()
    assert row["path"] == "é" * 96 + ".jpg", row["path"]
    sent = {
        ".jpg": ".jpg",
        "../写真/東京 2.jpg": "東京 2.jpg",
        "Ünïcödé\u202egpj.exe.jpg": "Ünïcödé_gpj.exe.jpg",  # no right-to-left override
        "a:b*?c.png": "a_b_c.png",
        "C:\\Users\\zoë\\Ελλάδα.jpeg": "Ελλάδα.jpeg",
    }
    batch = [("image", (name, b"", "image/jpeg")) for name in sent]
    job = _wait_job(server, _post(server, "/v1/batch", files=batch).json()["url"])
    rows = [json.loads(x) for x in httpx.get(server.url(job["result_url"])).text.splitlines()]
    assert sorted(r["path"] for r in rows) == sorted(sent.values())
    assert all(r["error"] == "empty file" for r in rows)
