"""Reading and writing photos: EXIF orientation, HEIC, size limits, one-line errors."""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from .extras import require

__all__ = [
    "read_rgb",
    "read_exr",
    "open_photo",
    "write_image",
    "check_image_file",
    "image_size",
    "MAX_PIXELS",
    "IMAGE_SUFFIXES",
    "find_images",
]

MAX_PIXELS = 400_000_000
IMAGE_SUFFIXES = {
    ".jpg",
    ".jpeg",
    ".png",
    ".tif",
    ".tiff",
    ".bmp",
    ".webp",
    ".heic",
    ".heif",
    ".gif",
    ".avif",
}

_heif_registered = False


def register_heif() -> None:
    global _heif_registered
    if not _heif_registered:
        try:
            import pillow_heif

            pillow_heif.register_heif_opener()
        except ImportError:  # optional: HEIC then fails with a clear message
            pass
        _heif_registered = True


def find_images(folder: str | Path) -> list[Path]:
    """The image files under ``folder``, recursively (by suffix; hidden files and everything in
    hidden folders below it left out, as a shell's ``*`` would), sorted. A link to nothing is
    listed too, so that reading it says so rather than it going unseen."""
    folder = Path(folder)
    return sorted(
        q
        for q in folder.rglob("*")
        if (q.is_file() or (q.is_symlink() and not q.exists()))
        and q.suffix.lower() in IMAGE_SUFFIXES
        and not any(part.startswith(".") for part in q.relative_to(folder).parts)
    )


def check_image_file(path: Path) -> None:
    """Raise a one-line ``ValueError`` when ``path`` is missing, a folder or empty."""
    if not path.exists():
        if path.is_symlink():
            raise ValueError(f"{path}: a link to nothing ({os.readlink(path)} does not exist)")
        raise ValueError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not an image")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file")


def open_photo(path: str | Path | bytes, draft_height: int | None = None, with_exif: bool = False):
    """Open a photo with PIL, upright (EXIF orientation applied), fully decoded, in RGB.

    ``draft_height`` lets JPEG decoding skip resolution the caller does not need (the smaller
    side stays at least that large); then the result is ``(image, (width, height), exif)`` with
    the original's upright size and the EXIF tags (IFD0 merged with the Exif IFD). Without it
    and ``with_exif`` the image alone is returned.

    ``path`` may also be the file's bytes (an upload); messages then name it ``image``.
    Raises ``ValueError`` with a one-line message naming the problem.
    """
    if isinstance(path, (bytes, bytearray)):
        if not path:
            raise ValueError("image: empty file")
        source, path = io.BytesIO(path), "image"
    else:
        path = source = Path(path)
        check_image_file(path)
    register_heif()
    Image.MAX_IMAGE_PIXELS = MAX_PIXELS
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(source)
            if img.width * img.height > MAX_PIXELS:
                raise ValueError(
                    f"{path}: image too large ({img.width}x{img.height} pixels, "
                    f"limit {MAX_PIXELS // 1_000_000} megapixels)"
                )
            size = img.size
            exif = {}
            if with_exif:
                raw = img.getexif()
                exif = {**dict(raw), **dict(raw.get_ifd(0x8769))}
            if draft_height and img.format == "JPEG":
                img.draft("RGB", (draft_height, draft_height))
            img.load()
    except ValueError:
        raise
    except Exception as exc:  # PIL raises assorted errors on garbage input
        raise _unreadable(path, exc) from None
    orientation = img.getexif().get(0x0112, 1)
    img = ImageOps.exif_transpose(img)
    if img.mode != "RGB":
        img = _to_8bit(img).convert("RGB")
    if draft_height is None and not with_exif:
        return img
    if orientation in (5, 6, 7, 8):
        size = (size[1], size[0])
    return img, size, exif


def _to_8bit(img: Image.Image) -> Image.Image:
    """A 16-bit or 32-bit grey image scaled to 8 bits (Pillow's own conversion clips it:
    a 16-bit photo would turn white). 16-bit modes, and 32-bit integers beyond 255, span
    0-65535; floats 0-1 where they stay within it, else 0-65535 too."""
    if not (img.mode.startswith("I") or img.mode == "F"):
        return img
    a = np.asarray(img, dtype=np.float64)
    top = a.max(initial=0.0)
    if img.mode == "F" and top <= 1.0:
        full = 1.0
    elif img.mode in ("I", "F") and top <= 255:
        full = 255.0
    else:
        full = 65535.0
    return Image.fromarray(np.clip(np.rint(a * (255.0 / full)), 0, 255).astype(np.uint8))


def _unreadable(path, exc: Exception) -> ValueError:
    """The one-line error of a file Pillow could not open or decode."""
    if isinstance(exc, (Image.DecompressionBombError, Image.DecompressionBombWarning)):
        return ValueError(f"{path}: image too large (over {MAX_PIXELS // 1_000_000} megapixels)")
    if isinstance(exc, OSError):
        msg = str(exc)
        if msg.startswith("cannot identify image file"):
            msg = "not an image format photocal reads"
        if "truncated" in msg.lower():
            return ValueError(f"{path}: truncated image file")
        return ValueError(f"{path}: not a readable image ({msg})")
    return ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})")


def image_size(path: str | Path) -> tuple[int, int]:
    """Upright ``(width, height)`` of an image file from its header (EXIF orientation applied)."""
    path = Path(path)
    check_image_file(path)
    register_heif()
    try:
        with Image.open(path) as img:
            w, h = img.size
            orientation = img.getexif().get(0x0112, 1)
    except Exception as exc:
        raise _unreadable(path, exc) from None
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def read_rgb(path: str | Path) -> np.ndarray:
    """A photo as an ``(H, W, 3)`` uint8 array, upright."""
    return np.asarray(open_photo(path))


def write_image(path: str | Path, image: np.ndarray, quality: int = 95) -> None:
    """Write an ``(H, W, 3)`` image: uint8 / float in [0, 1] to JPEG/PNG, float to EXR."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".exr":
        require("data", "writing EXR images")
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        data = np.ascontiguousarray(image, dtype=np.float32)
        with OpenEXR.File(header, {"RGB": data}) as f:
            f.write(str(path))
        return
    if image.dtype != np.uint8:
        image = np.clip(np.round(np.asarray(image, float) * 255.0), 0, 255).astype(np.uint8)
    pil = Image.fromarray(image)
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        pil.save(path, quality=quality)
    elif suffix in (".png", ".tif", ".tiff", ".bmp", ".webp"):
        pil.save(path)
    else:
        raise ValueError(f"{path}: unsupported output format '{suffix}' (use .png, .jpg or .exr)")


def read_exr(path: str | Path) -> np.ndarray:
    """An EXR file's RGB (or grey, repeated) as linear float32 ``(H, W, 3)``, NaN and inf as 0."""
    require("data", "reading EXR images")
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGB" in channels:
            img = channels["RGB"].pixels
        elif "RGBA" in channels:
            img = channels["RGBA"].pixels[..., :3]
        elif all(c in channels for c in "RGB"):
            img = np.stack([channels[c].pixels for c in "RGB"], -1)
        else:
            first = next(iter(channels.values())).pixels
            img = first if first.ndim == 3 else np.repeat(first[..., None], 3, -1)
    return np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
