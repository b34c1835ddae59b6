"""Drawing an estimate onto its photo: the horizon line and the parameters."""

from __future__ import annotations

from pathlib import Path

from PIL import ImageDraw, ImageFont

from .imageio import open_photo

__all__ = ["draw_estimate", "write_overlay"]


def draw_estimate(image, est):
    """A copy of the PIL ``image`` (the photo, upright) with the estimate drawn on it."""
    img = image.copy()
    draw = ImageDraw.Draw(img)
    w, h = img.size
    scale = max(1, round(max(w, h) / 640))
    line = max(2, round(max(w, h) / 300))
    ends = est.horizon_endpoints()
    sx, sy = w / est.width, h / est.height
    if ends is not None:
        (x0, y0), (x1, y1) = ends
        pts = [(x0 * sx, y0 * sy), (x1 * sx, y1 * sy)]
        draw.line(pts, fill=(0, 0, 0), width=2 * line)
        draw.line(pts, fill=(255, 220, 0), width=line)
    pitch = "n/a" if est.pitch is None else f"{est.pitch_deg:+.1f}"
    text = (
        f"vfov {est.vfov_deg:.1f}  pitch {pitch}  roll {est.roll_deg:+.1f} deg"
        f"  f {est.focal_px:.0f} px"
    )
    try:
        font = ImageFont.load_default(size=14 * scale)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    box = draw.textbbox((8 * scale, 8 * scale), text, font=font)
    draw.rectangle([box[0] - 4, box[1] - 4, box[2] + 4, box[3] + 4], fill=(0, 0, 0))
    draw.text((8 * scale, 8 * scale), text, fill=(255, 255, 255), font=font)
    return img


def write_overlay(path: str | Path, est, out: str | Path) -> Path:
    """Read the photo at ``path`` again at full size and write it with the estimate drawn."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    img = draw_estimate(open_photo(path), est)
    img.save(out, quality=90)
    return out
