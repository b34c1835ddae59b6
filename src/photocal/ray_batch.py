"""Batch calibration on Ray Data: a photo archive spread over a cluster's CPUs.

Inputs are paths or URIs (``s3://``, ``gs://``, ... read through ``pyarrow.fs`` where the
credentials exist). Each Ray actor loads the model once and calibrates a batch of inputs at a
time (reading, decoding, the network and the line fusion all happen there); results stream back
to the caller as the calibrate JSON objects, in the order they finish. Local Ray by default
(``workers`` actors on this machine), a running cluster when an ``address`` is given.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

from .extras import require

__all__ = ["calibrate_on_ray", "is_uri", "read_input"]


def is_uri(path: str) -> bool:
    return "://" in path and not path.startswith("file://")


def read_input(path: str) -> bytes:
    """The bytes of a local path or a URI (``pyarrow.fs``); ``ValueError`` (one line) when it
    cannot be read."""
    if not is_uri(path):
        try:
            with open(path.removeprefix("file://"), "rb") as f:
                return f.read()
        except OSError as exc:
            raise ValueError(f"{path}: {exc.strerror or exc}") from None
    from pyarrow import fs

    try:
        filesystem, inner = fs.FileSystem.from_uri(path)
        with filesystem.open_input_stream(inner) as f:
            return f.read()
    except Exception as exc:  # pyarrow raises OSError and its own ArrowException types
        raise ValueError(f"{path}: cannot read it ({type(exc).__name__}: {exc})") from None


class _Calibrate:
    """A Ray actor: the model, loaded once; a batch of inputs -> their JSON lines."""

    def __init__(self, model, backend, options):
        from .calibrator import Calibrator

        self.calib = Calibrator.load(model, refine=options["refine"], backend=backend, threads=1)
        self.options = options

    def __call__(self, batch):
        o = self.options
        out = []
        for path in batch["path"]:
            try:  # a local file is opened by the calibrator itself; a URI is read here
                source = read_input(path) if is_uri(path) else path
            except ValueError as exc:
                out.append(json.dumps({"path": path, "error": str(exc)}))
                continue
            row = self.calib.calibrate_json(
                source,
                path=path,
                use_exif=o["use_exif"],
                vfov_deg=o["vfov_deg"],
                focal_px=o["focal_px"],
                roll_deg=o["roll_deg"],
                pitch_deg=o["pitch_deg"],
            )
            out.append(json.dumps(row))
        return {"json": out}


def calibrate_on_ray(
    inputs: list[str],
    model: str | None = None,
    backend: str | None = None,
    address: str | None = None,
    workers: int | None = None,
    batch_size: int = 8,
    use_exif: bool = True,
    vfov_deg: float | None = None,
    focal_px: float | None = None,
    roll_deg: float | None = None,
    pitch_deg: float | None = None,
    refine: bool = True,
) -> Iterator[dict]:
    """Calibrate ``inputs`` (paths or URIs) on Ray -> their calibrate JSON objects (or
    ``{"path", "error"}``), streamed as they finish."""
    require("ray", "calibrating on Ray")
    import ray
    import ray.data

    if not inputs:
        return
    import logging
    import warnings

    for name in ("ray", "ray.data"):  # progress goes to photocal's bar; errors still show
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module="ray")
    # Ray 2.61 deprecates passing actor options as keywords; the extra pins Ray below 2.64.
    warnings.filterwarnings("ignore", message=".*ray_remote_args.*")
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, logging_level="ERROR", **kwargs)
        started = True
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        concurrency = workers or max(1, int(ray.available_resources().get("CPU", 1)))
        options = {
            "use_exif": use_exif,
            "vfov_deg": vfov_deg,
            "focal_px": focal_px,
            "roll_deg": roll_deg,
            "pitch_deg": pitch_deg,
            "refine": refine,
        }
        # Blocks of a batch each, made here: a repartition would need a CPU the actors hold.
        ds = ray.data.from_items(
            [{"path": p} for p in inputs],
            override_num_blocks=max(1, math.ceil(len(inputs) / batch_size)),
        )

        class Bound(_Calibrate):  # its arguments travel with the class, not the object store
            def __init__(self):
                super().__init__(model, backend, options)

        results = ds.map_batches(
            Bound,
            concurrency=concurrency,
            batch_size=batch_size,
            num_cpus=1,
            max_restarts=0,  # a failed actor fails the run (the output file resumes it)
        )
        for row in results.iter_rows():
            yield json.loads(row["json"])
    finally:
        if started:
            ray.shutdown()
