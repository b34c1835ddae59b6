"""What photocal's two web apps (the calibration service and the perception study) share: request
limits, JSON errors, secrets read from a file or the environment and compared in constant time,
per-client rate limiting, an access log without secrets, and image checks on uploads (content
sniffed, pixel limit, EXIF GPS removed before anything is stored).

The middlewares are plain ASGI, so they sit under FastAPI (or any Starlette app) without knowing
its routes.
"""

from __future__ import annotations

import hmac
import io
import json
import logging
import math
import os
import re
import threading
import time
import unicodedata
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "read_secret",
    "secret_matches",
    "bearer_token",
    "BodyLimit",
    "AccessLog",
    "RateLimit",
    "json_error_body",
    "sniff_image",
    "image_size",
    "strip_gps",
    "safe_filename",
]

ACCESS_LOG = logging.getLogger("photocal.access")
MIN_SECRET_LENGTH = 8


def read_secret(file: str | os.PathLike | None, env: str, what: str) -> str | None:
    """A secret from ``file`` (its first line) or else the environment variable ``env``, never
    from a command line (visible to every user in ``ps``); None when neither is set.
    ``ValueError`` for an unreadable file or a secret under 8 characters."""
    value = None
    if file:
        try:
            lines = Path(file).read_text().splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{what} file {file}: cannot read it ({exc})") from None
        value = lines[0].strip() if lines else ""
    elif os.environ.get(env):
        value = os.environ[env].strip()
    if value is not None and len(value) < MIN_SECRET_LENGTH:
        raise ValueError(f"the {what} must be at least {MIN_SECRET_LENGTH} characters")
    return value


def secret_matches(given: str | bytes | None, expected: str) -> bool:
    """Constant-time comparison that any input (empty, non-ASCII, undecodable) answers with
    True or False, never an exception."""
    if given is None:
        return False
    if isinstance(given, str):
        given = given.encode("utf-8", "surrogateescape")
    return hmac.compare_digest(given, expected.encode("utf-8"))


def bearer_token(headers) -> bytes | None:
    """The token of an ``Authorization: Bearer ...`` header (raw bytes), or None."""
    value = headers.get("authorization")
    if value is None:
        return None
    raw = value.encode("latin-1", "replace") if isinstance(value, str) else value
    scheme, _, token = raw.partition(b" ")
    return token.strip() if scheme.lower() == b"bearer" else None


def json_error_body(message: str) -> bytes:
    return json.dumps({"error": message}).encode()


async def _send_json(send, status: int, message: str, headers: dict | None = None) -> None:
    body = json_error_body(message)
    extra = [(k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()]
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *extra,
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` (413, JSON) before they are read: by their
    ``Content-Length``, and by counting what arrives when there is none (chunked uploads). Past
    the limit the 413 is sent at once and the application is told the client has gone (an
    ``http.disconnect``), so it stops reading; whatever it then sends or raises is dropped.
    Nothing is raised through the application: its middleware would wrap it (a task group's
    exception group, a form parser's error) into a 500 or a misleading 400."""

    def __init__(self, app, max_bytes: int, html: bool = False):
        self.app, self.max_bytes, self.html = app, max_bytes, html

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        message = f"request body too large (limit {self.max_bytes / 1e6:g} MB)"
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await _send_json(send, 413, message)
        seen = 0
        started = refused = False

        async def counted():
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            event = await receive()
            if event["type"] == "http.request":
                seen += len(event.get("body", b""))
                if seen > self.max_bytes:
                    refused = True
                    if not started:
                        await _send_json(send, 413, message)
                    return {"type": "http.disconnect"}
            return event

        async def tracked(event):
            nonlocal started
            if refused:
                return
            started = started or event["type"] == "http.response.start"
            await send(event)

        try:
            await self.app(scope, counted, tracked)
        except Exception:
            if not refused:
                raise


class AccessLog:
    """One line per request on the ``photocal.access`` logger: client, method, path (never the
    query string, where tokens could be), status, milliseconds. ``observe(route, method, status,
    seconds)`` is called too (the service's metrics)."""

    def __init__(self, app, observe: Callable | None = None):
        self.app, self.observe = app, observe

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = 500

        async def tracked(event):
            nonlocal status
            if event["type"] == "http.response.start":
                status = event["status"]
            await send(event)

        try:
            await self.app(scope, receive, tracked)
        finally:
            seconds = time.perf_counter() - t0
            client = (scope.get("client") or ("-", 0))[0]
            path = scope.get("path", "")
            ACCESS_LOG.info(
                '%s "%s %s" %d %.1f ms', client, scope["method"], path, status, 1000 * seconds
            )
            if self.observe is not None:
                route = scope.get("route")
                name = getattr(route, "path", None) or "unmatched"
                self.observe(name, scope["method"], status, seconds)


class RateLimit:
    """A token bucket per client address: ``per_minute`` requests, bursts of ``burst``; over it,
    429 with ``Retry-After``. ``per_minute`` 0 turns it off. Paths in ``exempt`` (health checks)
    are never limited, nor, with ``only`` (path prefixes), any path outside them."""

    def __init__(
        self,
        app,
        per_minute: float,
        burst: int | None = None,
        exempt=("/healthz",),
        only: tuple[str, ...] = ("/",),
    ):
        self.app, self.rate = app, per_minute / 60.0
        self.burst = float(burst if burst is not None else max(1, math.ceil(per_minute / 6)))
        self.exempt, self.only = set(exempt), tuple(only)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def _take(self, client: str) -> float:
        """0 when a request may pass, else the seconds until one may."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(client, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens >= 1:
                self._buckets[client] = (tokens - 1, now)
                return 0.0
            self._buckets[client] = (tokens, now)
            if len(self._buckets) > 100_000:  # forget idle clients
                self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < 600}
            return (1 - tokens) / self.rate

    async def __call__(self, scope, receive, send):
        path = scope.get("path", "")
        if (
            scope["type"] != "http"
            or self.rate <= 0
            or path in self.exempt
            or not path.startswith(self.only)
        ):
            return await self.app(scope, receive, send)
        client = (scope.get("client") or ("-", 0))[0]
        wait = self._take(client)
        if wait:
            return await _send_json(
                send,
                429,
                "too many requests from this client: slow down",
                {"Retry-After": max(1, math.ceil(wait))},
            )
        await self.app(scope, receive, send)


# ---------------------------------------------------------------------------------- images
_SIGNATURES = (
    (b"\xff\xd8\xff", "jpeg"),
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"GIF87a", "gif"),
    (b"GIF89a", "gif"),
    (b"BM", "bmp"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
)


def sniff_image(data: bytes) -> str | None:
    """The image format from the content's first bytes (never the file name): ``jpeg``,
    ``png``, ``webp``, ``gif``, ``bmp``, ``tiff``, ``heif`` (HEIC/AVIF), or None."""
    for magic, kind in _SIGNATURES:
        if data.startswith(magic):
            return kind
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[4:8] == b"ftyp" and data[8:12] in (b"heic", b"heix", b"mif1", b"msf1", b"avif"):
        return "heif"
    return None


def image_size(data: bytes, max_pixels: int) -> tuple[int, int]:
    """``(width, height)`` from the header alone; ``ValueError`` (one line) for an image that
    cannot be read or has more than ``max_pixels`` (the decompression-bomb guard: nothing is
    decoded)."""
    from PIL import Image

    from .imageio import register_heif

    register_heif()
    try:
        with Image.open(io.BytesIO(data)) as img:
            w, h = img.size
    except Image.DecompressionBombError:
        raise ValueError(f"image too large (limit {max_pixels / 1e6:g} megapixels)") from None
    except Exception as exc:  # PIL raises assorted errors on garbage
        raise ValueError(f"not a readable image ({type(exc).__name__})") from None
    if w * h > max_pixels:
        raise ValueError(f"image too large ({w}x{h} pixels, limit {max_pixels / 1e6:g} megapixels)")
    return w, h


_GPS_IFD = 0x8825
_EXIF_IFD = 0x8769


def strip_gps(data: bytes, kind: str) -> tuple[bytes, str]:
    """The image without its location: EXIF's GPS directory and XMP (which can repeat it) are
    removed, the rest of the EXIF (orientation, focal length) kept. A JPEG keeps its compressed
    pixels (only metadata segments change); other formats are rewritten as PNG. Returns the
    bytes and their file suffix."""
    from PIL import Image

    if kind == "jpeg":
        return _jpeg_without_gps(data), ".jpg"
    with Image.open(io.BytesIO(data)) as img:
        img.load()
        exif = img.getexif()
        exif.get_ifd(_EXIF_IFD)  # loaded, so that it is written back
        exif.pop(_GPS_IFD, None)
        out = io.BytesIO()
        frame = img if img.mode in ("RGB", "RGBA", "L", "LA", "P", "I;16") else img.convert("RGB")
        frame.save(out, "PNG", exif=exif.tobytes() if len(exif) else None)
    return out.getvalue(), ".png"


def _jpeg_without_gps(data: bytes) -> bytes:
    from PIL import Image

    out, i = [data[:2]], 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan: the rest is pixel data
            break
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        segment = data[i : i + 2 + length]
        payload = segment[4:]
        if marker == 0xE1 and payload.startswith(b"Exif\x00\x00"):
            exif = Image.Exif()
            exif.load(payload)
            exif.get_ifd(_EXIF_IFD)
            if _GPS_IFD in exif:
                del exif[_GPS_IFD]
                payload = exif.tobytes()
                segment = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
        elif marker == 0xE1:  # XMP and other APP1 packets: may hold the location again
            segment = b""
        out.append(segment)
        i += 2 + length
    out.append(data[i:])
    return b"".join(out)


def safe_filename(name: str | None, limit: int = 100) -> str | None:
    r"""An uploaded file's name as results report it: its last path component, in NFC; letters,
    digits and marks of any script, spaces and ``._-`` kept, each run of anything else
    (controls, other separators, symbols) one ``_``; at most ``limit`` characters, keeping a
    short suffix; None when nothing but dots is left. The name never reaches the file system.

    >>> safe_filename("../../Été 1.jpg"), safe_filename(".jpg"), safe_filename("x\u202egnp\n.jpg")
    ('Été 1.jpg', '.jpg', 'x_gnp_.jpg')
    >>> safe_filename("C:\\写真\\東京.png"), safe_filename("..")
    ('東京.png', None)
    >>> long = safe_filename("é" * 300 + ".jpg"); len(long), long[-6:]
    (100, 'éé.jpg')
    """
    if not name:
        return None
    base = unicodedata.normalize("NFC", re.split(r"[\\/]", name)[-1])
    kept = (c if c in "._- " or unicodedata.category(c)[0] in "LNM" else "\0" for c in base)
    base = re.sub("\0+", "_", "".join(kept)).strip(" ")
    if not base.strip("."):
        return None
    if len(base) > limit:
        stem, dot, suffix = base.rpartition(".")
        tail = dot + suffix if stem and len(suffix) < 10 else ""
        base = base[: limit - len(tail)] + tail
    return base
