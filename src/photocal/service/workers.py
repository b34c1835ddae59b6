"""What the service's worker processes run: each loads the model once and calibrates uploads or
renders insertions. The pools are Pebble's, which kills a task over its time limit and replaces
that worker with a fresh one while the others go on."""

from __future__ import annotations

import math
import multiprocessing
import os

__all__ = ["make_pool", "calibrate_upload", "insert_job"]

_CALIBRATOR = None


def _init(model: str | None, backend: str | None, threads: int) -> None:
    """``threads`` for each worker's OpenCV, ONNX Runtime and torch (the cores shared out
    among the workers), the model loaded once."""
    global _CALIBRATOR
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import importlib.util

    import cv2

    cv2.setNumThreads(threads)
    if importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(threads)
    from ..calibrator import Calibrator

    _CALIBRATOR = Calibrator.load(model, backend=backend, threads=threads)


def make_pool(workers: int, model: str | None, backend: str | None):
    from pebble import ProcessPool

    threads = max(1, (os.cpu_count() or 1) // workers)
    return ProcessPool(
        max_workers=workers,
        initializer=_init,
        initargs=(model, backend, threads),
        context=multiprocessing.get_context("spawn"),
    )


def calibrate_upload(data: bytes, options: dict) -> dict:
    """Calibrate an upload's bytes -> the calibrate JSON object (its ``path`` the upload's
    name), or ``{"path", "error"}`` for a bad image (said in one line, without the name)."""
    row = _CALIBRATOR.calibrate_json(
        data,
        use_exif=options.get("exif", True),
        vfov_deg=options.get("vfov_deg"),
        focal_px=options.get("focal_px"),
        roll_deg=options.get("roll_deg"),
        pitch_deg=options.get("pitch_deg"),
        refine=options.get("refine", True),
    )
    return {**row, "path": options.get("name")}


def insert_job(db: str, job_id: str, photo: str, camera: dict, params: dict, out: str) -> dict:
    """Render an insertion into the stored photo (a job in its own pool), the job's progress
    written to the database as the renders finish. Returns what the job reports."""
    from ..apps.insert import insert_object
    from ..apps.meshes import load_mesh
    from ..camera import Camera
    from ..imageio import read_rgb, write_image
    from .store import connect

    def progress(fraction: float) -> None:
        c = connect(db)
        try:
            c.execute("UPDATE jobs SET progress = ? WHERE id = ?", (0.05 + 0.9 * fraction, job_id))
        finally:
            c.close()

    image = read_rgb(photo)
    h, w = image.shape[:2]
    cam = Camera.from_vfov(
        w,
        h,
        math.radians(camera["vfov_deg"]),
        math.radians(camera["pitch_deg"]),
        math.radians(camera["roll_deg"]),
    )
    mesh = load_mesh(params["mesh"])
    at = (params["x"] * w / camera["width"], params["y"] * h / camera["height"])
    envmap = None
    if params.get("light", "photo") == "photo":
        from ..apps.lighting import environment_from_photo

        envmap = environment_from_photo(image, cam, ground_at=at).envmap
    res = insert_object(
        image,
        cam,
        at,
        mesh,
        camera_height=params["camera_height"],
        spp=params["spp"],
        envmap=envmap,
        match_exposure=envmap is None,
        on_progress=progress,
    )
    write_image(out, res.image)
    return {
        "mesh": params["mesh"],
        "distance_m": round(float(abs(res.ground_point[2])), 3),
        "seconds": round(res.seconds, 2),
        "camera": {k: camera[k] for k in ("vfov_deg", "pitch_deg", "roll_deg")},
    }
