"""The pieces both web apps share (photocal.web), on a real Starlette app through httpx."""

import io

import pytest
from PIL import Image

pytest.importorskip("fastapi")

from starlette.applications import Starlette  # noqa: E402
from starlette.responses import JSONResponse  # noqa: E402
from starlette.routing import Route  # noqa: E402
from starlette.testclient import TestClient  # noqa: E402

from photocal.web import (  # noqa: E402
    BodyLimit,
    RateLimit,
    read_secret,
    secret_matches,
    sniff_image,
    strip_gps,
)


async def _echo(request):
    body = await request.body()
    return JSONResponse({"bytes": len(body)})


def _app(middleware, **kwargs):
    app = Starlette(routes=[Route("/", _echo, methods=["GET", "POST"]), Route("/healthz", _echo)])
    app.add_middleware(middleware, **kwargs)
    return TestClient(app)


def test_body_limit_refuses_declared_and_chunked_bodies():
    client = _app(BodyLimit, max_bytes=1000)
    assert client.post("/", content=b"x" * 1000).json() == {"bytes": 1000}
    r = client.post("/", content=b"x" * 1001)
    assert r.status_code == 413 and "request body too large" in r.json()["error"]

    def chunks():  # no Content-Length: counted as it arrives
        for _ in range(20):
            yield b"y" * 100

    r = client.post("/", content=chunks())
    assert r.status_code == 413 and set(r.json()) == {"error"}


def test_rate_limit_answers_429_with_retry_after_and_spares_health_checks():
    client = _app(RateLimit, per_minute=60, burst=3)
    codes = [client.get("/").status_code for _ in range(5)]
    assert codes[:3] == [200, 200, 200] and codes[3:] == [429, 429]
    r = client.get("/")
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert "too many requests" in r.json()["error"]
    assert all(client.get("/healthz").status_code == 200 for _ in range(10))


def test_secrets_compare_any_input_without_raising(tmp_path, monkeypatch):
    assert secret_matches("s3cret-token", "s3cret-token")
    for given in (None, "", "é", "s3cret-tokeN", b"\xc3\xa9\xff", "s3cret-token\x00"):
        assert secret_matches(given, "s3cret-token") is False
    (tmp_path / "t").write_text("from-the-file\n")
    monkeypatch.setenv("PHOTOCAL_TEST_SECRET", "from-the-env")
    assert read_secret(tmp_path / "t", "PHOTOCAL_TEST_SECRET", "token") == "from-the-file"
    assert read_secret(None, "PHOTOCAL_TEST_SECRET", "token") == "from-the-env"
    monkeypatch.delenv("PHOTOCAL_TEST_SECRET")
    assert read_secret(None, "PHOTOCAL_TEST_SECRET", "token") is None
    (tmp_path / "short").write_text("abc\n")
    with pytest.raises(ValueError, match="at least 8 characters"):
        read_secret(tmp_path / "short", "PHOTOCAL_TEST_SECRET", "token")
    with pytest.raises(ValueError, match="cannot read it"):
        read_secret(tmp_path / "missing", "PHOTOCAL_TEST_SECRET", "token")


def _with_gps(fmt: str) -> bytes:
    img = Image.new("RGB", (64, 48), (200, 100, 50))
    exif = Image.Exif()
    exif[0x0112] = 1
    exif.get_ifd(0x8769)[0xA405] = 26  # FocalLengthIn35mmFilm
    exif.get_ifd(0x8825).update({1: "N", 2: (52.0, 30.0, 0.0), 3: "E", 4: (13.0, 24.0, 0.0)})
    out = io.BytesIO()
    img.save(out, fmt, exif=exif)
    return out.getvalue()


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_gps_goes_and_the_focal_length_stays(fmt):
    data = _with_gps(fmt)
    kind = sniff_image(data)
    assert kind == fmt.lower()
    assert Image.open(io.BytesIO(data)).getexif().get_ifd(0x8825)  # the fixture has a location
    clean, suffix = strip_gps(data, kind)
    img = Image.open(io.BytesIO(clean))
    exif = img.getexif()
    assert not exif.get_ifd(0x8825) and 0x8825 not in exif
    assert exif.get_ifd(0x8769)[0xA405] == 26 and img.size == (64, 48)
    assert suffix == (".jpg" if fmt == "JPEG" else ".png")
    if fmt == "JPEG":  # the compressed pixels are the same bytes
        scan = data.index(b"\xff\xda")
        assert clean.endswith(data[scan:])


def test_content_is_sniffed_not_named():
    assert sniff_image(b"\xff\xd8\xff\xe0rest") == "jpeg"
    assert sniff_image(b"RIFF\x00\x00\x00\x00WEBPVP8 ") == "webp"
    assert sniff_image(b"\x00\x00\x00\x18ftypheic") == "heif"
    assert sniff_image(b"<html>") is None and sniff_image(b"") is None
