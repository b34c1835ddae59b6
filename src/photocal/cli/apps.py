"""``photocal insert`` and ``photocal meshes``."""

from __future__ import annotations

import argparse
import math
import sys

from ..extras import needs
from .common import Parser

__all__ = ["register"]


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in pixels, got {text!r}") from None
    return x, y


def _cmd_insert(args) -> int:
    from ..apps.insert import insert_object
    from ..apps.meshes import load_mesh
    from ..camera import Camera
    from ..imageio import read_rgb, write_image

    angles = (args.vfov_deg, args.pitch_deg, args.roll_deg)
    if any(a is not None for a in angles) and any(a is None for a in angles):
        raise ValueError(
            "give all three of --vfov-deg, --pitch-deg and --roll-deg, or none "
            "(then the calibrator estimates them)"
        )
    mesh = load_mesh(args.mesh, up=args.up, height=args.object_height)
    image = read_rgb(args.image)
    h, w = image.shape[:2]
    if angles[0] is None:
        from ..calibrator import Calibrator

        est = Calibrator.load(args.model).calibrate(args.image)
        if est.pitch is None:
            raise ValueError(
                f"{args.image}: the calibrator cannot tell the pitch "
                f"({'; '.join(est.warnings)}); give the camera with --vfov-deg, "
                "--pitch-deg and --roll-deg"
            )
        angles = (est.vfov_deg, est.pitch_deg, est.roll_deg)
        print(
            f"estimated camera: vfov {angles[0]:.1f}, pitch {angles[1]:.1f}, roll "
            f"{angles[2]:.1f} deg",
            file=sys.stderr,
        )
    cam = Camera.from_vfov(w, h, *(math.radians(a) for a in angles))
    envmap = None
    if args.envmap:
        from ..panorama import read_image_file

        envmap, hdr = read_image_file(args.envmap)
        if not hdr:
            from ..colour import display_decode

            envmap = display_decode(envmap)
    res = insert_object(
        image,
        cam,
        args.at,
        mesh,
        camera_height=args.camera_height,
        yaw_deg=args.yaw_deg,
        envmap=envmap,
        envmap_yaw=math.radians(args.envmap_yaw_deg),
        spp=args.spp,
        progress=not args.quiet,
    )
    write_image(args.output, res.image)
    print(
        f"{args.output}: {args.mesh} at ({args.at[0]:g}, {args.at[1]:g}), "
        f"{float(abs(res.ground_point[2])):.1f} m away; rendered in {res.seconds:.1f} s",
        file=sys.stderr,
    )
    return 0


def _cmd_meshes_fetch(args) -> int:
    from ..apps.meshes import fetch_meshes

    dest = fetch_meshes(args.dir, cache=args.cache, progress=not args.quiet)
    print(f"meshes in {dest}", file=sys.stderr)
    return 0


def _cmd_meshes_list(args) -> int:
    from ..apps.meshes import FETCHED, PRIMITIVES, mesh_dir

    for name, height in PRIMITIVES.items():
        print(f"{name:<10} built in, {height} m")
    for name, (_, height) in FETCHED.items():
        state = "fetched" if (mesh_dir() / f"{name}.off").exists() else "not fetched"
        print(f"{name:<10} {state}, {height} m")
    return 0


def register(sub) -> None:
    i = sub.add_parser("insert", help="insert a 3D object into a photo (physically based)")
    i.add_argument("image")
    i.add_argument(
        "--at",
        type=_point,
        required=True,
        metavar="X,Y",
        help="where the object stands: pixels from the top-left corner, y down",
    )
    i.add_argument(
        "--mesh",
        required=True,
        help="a mesh name (photocal meshes list) or an OBJ/PLY/GLB/OFF file in metres",
    )
    i.add_argument("-o", "--output", required=True, help="output image (same size as IMAGE)")
    i.add_argument("--camera-height", type=float, default=1.6, help="metres above ground (1.6)")
    i.add_argument("--object-height", type=float, help="scale the object to this height (m)")
    i.add_argument("--yaw-deg", type=float, default=0.0, help="turn the object about its axis")
    i.add_argument("--up", choices=("y", "z"), default="y", help="the mesh file's up axis (y)")
    i.add_argument("--vfov-deg", type=float)
    i.add_argument("--pitch-deg", type=float)
    i.add_argument("--roll-deg", type=float)
    i.add_argument("--envmap", help="equirectangular panorama to light with (default: a sky)")
    i.add_argument(
        "--envmap-yaw-deg",
        type=float,
        default=0.0,
        help="the panorama longitude the photo faces (for crops of it)",
    )
    i.add_argument("--spp", type=int, default=64, help="samples per pixel (64)")
    i.add_argument("--model", help="checkpoint for estimating the camera")
    i.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    i.set_defaults(func=_cmd_insert)
    needs(i, "render")

    m = sub.add_parser("meshes", help="the objects photocal insert knows")
    msub = m.add_subparsers(dest="meshes_command", required=True, parser_class=Parser)
    f = msub.add_parser("fetch", help="fetch the scanned meshes from Debian's libcgal-demo")
    f.add_argument(
        "dir",
        nargs="?",
        help="destination (default $PHOTOCAL_MESHES, else "
        "~/.cache/photocal/meshes, which is where insert looks)",
    )
    f.add_argument("--cache", help="folder for the downloaded package")
    f.add_argument("-q", "--quiet", action="store_true")
    f.set_defaults(func=_cmd_meshes_fetch)
    ls = msub.add_parser("list", help="list mesh names")
    ls.set_defaults(func=_cmd_meshes_list)
