"""``photocal serve``: the calibration service (HTTP API and a page)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ..extras import needs
from .common import UsageError, finite

__all__ = ["register"]


def _cmd_serve(args) -> int:
    from ..service.app import ServiceConfig, default_data_dir, run
    from ..web import read_secret

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers} is impossible: give 1 or more")
    if not 0 < args.port < 65536:
        raise UsageError(f"--port {args.port} is not a TCP port")
    for flag, value, least in (
        ("--max-upload-mb", args.max_upload_mb, 0),
        ("--max-megapixels", args.max_megapixels, 0),
        ("--keep-results-s", args.keep_results_s, 0),
        ("--zip-max-mb", args.zip_max_mb, 0),
    ):
        if not value > least:
            raise UsageError(f"{flag} {value:g} is impossible: give more than {least}")
    for flag, value, least in (
        ("--max-queue", args.max_queue, 0),
        ("--insert-spp", args.insert_spp, 1),
        ("--batch-max-files", args.batch_max_files, 1),
    ):
        if value is not None and value < least:
            raise UsageError(f"{flag} {value} is impossible: give {least} or more")
    if args.model and not Path(args.model).exists():
        raise UsageError(f"--model {args.model}: no such file")
    try:
        token = read_secret(args.token_file, "PHOTOCAL_TOKEN", "access token")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    data_dir = Path(args.data_dir) if args.data_dir else default_data_dir()
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--data-dir {data_dir}: cannot create it ({exc.strerror})") from None
    config = ServiceConfig(
        data_dir=data_dir,
        workers=args.workers or os.cpu_count() or 1,
        model=args.model,
        backend=args.backend,
        token=token,
        result_ttl_s=args.keep_results_s,
        max_upload_mb=args.max_upload_mb,
        max_pixels=int(args.max_megapixels * 1e6),
        max_queue=args.max_queue,
        rate_per_minute=args.rate_per_minute,
        cors_origins=tuple(args.cors_origin or ()),
        insert_spp=args.insert_spp,
        batch_max_files=args.batch_max_files,
        zip_max_total_mb=args.zip_max_mb,
    )
    _check_port(args.host, args.port)
    print(
        f"photocal serve: http://{args.host}:{args.port}/ ({config.workers} worker"
        f"{'s' * (config.workers != 1)}"
        f"{', bearer token required' if token else ''}; data in {data_dir})",
        file=sys.stderr,
    )
    run(config, args.host, args.port)
    return 0


def _check_port(host: str, port: int) -> None:
    """Refuse a port another program holds before saying that the service is there (the
    server binds it again itself, with address reuse, as this probe does)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise UsageError(f"--host {host}: {exc.strerror}") from None
    for family, kind, proto, _, address in infos:  # the server listens on every one of them
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(address)
            except OSError as exc:
                raise OSError(f"{host}:{port}: cannot listen there ({exc.strerror})") from None


def register(sub) -> None:
    s = sub.add_parser(
        "serve",
        help="the calibration service: an HTTP API and a page",
        description="Serve photocal over HTTP: POST /v1/calibrate, /v1/insert, /v1/batch, "
        "a page at /, the OpenAPI schema at /openapi.json, /healthz and /metrics. An access "
        "token, if wanted, comes from --token-file or $PHOTOCAL_TOKEN (never the command line).",
    )
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    s.add_argument("--port", type=int, default=8080, help="TCP port (8080)")
    s.add_argument("--workers", type=int, help="inference processes (default: the cores)")
    s.add_argument(
        "--data-dir",
        metavar="DIR",
        help="results, jobs and files (default: $PHOTOCAL_SERVICE_DIR or "
        "~/.cache/photocal/service); a restart keeps them",
    )
    s.add_argument("--model", help="a .safetensors or .onnx model (default: the shipped one)")
    s.add_argument(
        "--backend",
        choices=("torch", "onnx"),
        help="the network's runtime (default: onnx, or torch for a .safetensors --model)",
    )
    s.add_argument(
        "--token-file",
        metavar="F",
        help="require 'Authorization: Bearer <first line of F>' (8 characters or more)",
    )
    s.add_argument(
        "--keep-results-s",
        type=finite,
        default=3600.0,
        metavar="S",
        help="how long results, overlays and finished jobs are kept (3600)",
    )
    s.add_argument("--max-upload-mb", type=finite, default=25.0, help="request size limit (25)")
    s.add_argument(
        "--max-megapixels", type=finite, default=50.0, help="image size limit, megapixels (50)"
    )
    s.add_argument(
        "--max-queue",
        type=int,
        help="calibrations that may wait beyond the busy workers before 503 (4 per worker)",
    )
    s.add_argument(
        "--rate-per-minute",
        type=finite,
        default=600.0,
        help="requests per minute per client address, in bursts of at most a sixth of it "
        "(10 seconds' worth); 0 for no limit (600)",
    )
    s.add_argument(
        "--cors-origin",
        action="append",
        metavar="URL",
        help="allow browser pages from this origin (repeatable; none by default)",
    )
    s.add_argument(
        "--batch-max-files", type=int, default=1000, help="files in one batch or zip (1000)"
    )
    s.add_argument(
        "--zip-max-mb", type=finite, default=1000.0, help="a zip's size once inflated (1000)"
    )
    s.add_argument(
        "--insert-spp", type=int, default=32, help="samples per pixel of insertions (32, denoised)"
    )
    s.set_defaults(func=_cmd_serve)
    needs(s, "service")
