"""``photocal insert`` and ``photocal meshes``."""

from __future__ import annotations

import argparse
import math
import sys

from ..extras import needs
from .common import (
    RENDER_OUTPUTS,
    Parser,
    UsageError,
    check_camera_flags,
    finite,
    flag_error,
    output_file,
)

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
    check_camera_flags(args)
    if args.spp < 1:
        raise UsageError(f"--spp {args.spp} is impossible: give 1 or more samples per pixel")
    if any(a is not None for a in angles) and any(a is None for a in angles):
        raise UsageError(
            "give all three of --vfov-deg, --pitch-deg and --roll-deg, or none "
            "(then the calibrator estimates them)"
        )
    for flag, value in (("--camera-height", args.camera_height),
                        ("--object-height", args.object_height)):  # fmt: skip
        if value is not None and not value > 0:
            raise UsageError(f"{flag} {value:g} is impossible: give metres > 0")
    if args.envmap and args.light not in (None, args.envmap):
        raise UsageError(f"--light {args.light} and --envmap {args.envmap} conflict: give one")
    light = args.envmap or args.light or "photo"
    output_file("-o", args.output, RENDER_OUTPUTS, inputs=(args.image,))
    pano = None
    if light not in ("photo", "sky"):  # read first: a bad panorama is found before any work
        from ..panorama import load_panorama

        try:
            pano = load_panorama(light)
        except ValueError as exc:  # named by its flag: the photo is a file too
            raise ValueError(flag_error("--light", light, exc)) from None
    mesh = load_mesh(args.mesh, up=args.up, height=args.object_height)
    image = read_rgb(args.image)
    h, w = image.shape[:2]
    from ..apps.insert import check_inside, ground_point

    check_inside(float(args.at[0]), float(args.at[1]), w, h)  # before the camera is estimated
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
    ground_point(cam, float(args.at[0]), float(args.at[1]), args.camera_height)  # fails first
    envmap, envmap_yaw, match = None, math.radians(args.envmap_yaw_deg), True
    if light == "photo":
        from ..apps.lighting import environment_from_photo

        found = environment_from_photo(image, cam, ground_at=tuple(args.at))
        envmap, envmap_yaw, match = found.envmap, 0.0, False
        if not args.quiet:
            where = (
                f"a light at elevation {found.light_elevation_deg:.0f}°, azimuth "
                f"{found.light_azimuth_deg:.0f}°"
                if found.light is not None
                else "no light in view (soft light from the photo)"
            )
            print(f"lighting from the photo: {where}", file=sys.stderr)
    elif pano is not None:
        from ..colour import display_decode

        envmap = pano.image[..., :3] if pano.hdr else display_decode(pano.image[..., :3])
    res = insert_object(
        image,
        cam,
        args.at,
        mesh,
        camera_height=args.camera_height,
        yaw_deg=args.yaw_deg,
        envmap=envmap,
        envmap_yaw=envmap_yaw,
        match_exposure=match,
        spp=args.spp,
        denoise=False if args.no_denoise else None,
        progress=not args.quiet,
    )
    write_image(args.output, res.image)
    print(
        f"{args.output}: {args.mesh} at ({args.at[0]:g}, {args.at[1]:g}), "
        f"{float(abs(res.ground_point[2])):.1f} m away; rendered in {res.seconds:.1f} s",
        file=sys.stderr,
    )
    return 0


def _box(text: str) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X0,Y0,X1,Y1 in pixels, got {text!r}") from None
    if not (x0 < x1 and y0 < y1):
        raise argparse.ArgumentTypeError(f"{text} is empty: give X0 < X1 and Y0 < Y1")
    return x0, y0, x1, y1


def _calibrated(calib, path):
    est = calib.calibrate(path)
    if est.camera is None:
        raise ValueError(
            f"{path}: the calibrator cannot tell the pitch ({'; '.join(est.warnings)})"
        )
    print(
        f"{path}: vfov {est.vfov_deg:.1f}, pitch {est.pitch_deg:.1f}, roll {est.roll_deg:.1f} deg",
        file=sys.stderr,
    )
    return est.camera


def _cmd_transfer(args) -> int:
    import numpy as np

    from ..apps.transfer import mask_from_box, mismatch, transfer_object
    from ..calibrator import Calibrator
    from ..imageio import read_rgb, write_image

    if args.camera_height is not None and (
        args.source_camera_height is not None or args.target_camera_height is not None
    ):
        raise UsageError("give --camera-height, or --source/--target-camera-height, not both")
    for name in ("camera_height", "source_camera_height", "target_camera_height"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {v:g}")
    output_file("-o", args.output, RENDER_OUTPUTS, inputs=(args.source, args.to, args.mask))
    source, target = read_rgb(args.source), read_rgb(args.to)
    if args.mask:
        mask = read_rgb(args.mask)[..., 0].astype(np.float32) / 255.0
        if mask.shape != source.shape[:2]:
            raise ValueError(
                f"{args.mask}: the mask is {mask.shape[1]}x{mask.shape[0]}, the source "
                f"{source.shape[1]}x{source.shape[0]}"
            )
        if not (mask > 0.5).any():
            raise ValueError(
                f"{args.mask}: no pixel of the mask is white (over half brightness): the object "
                "must be white on black"
            )
    else:
        mask = mask_from_box(source, args.box)
    calib = Calibrator.load(args.model)
    src_cam, dst_cam = _calibrated(calib, args.source), _calibrated(calib, args.to)
    noticed = mismatch(src_cam, dst_cam)
    if noticed > 50 and not args.force:
        raise ValueError(
            f"the two photos' cameras differ so much that {noticed:.0f} % of people would notice "
            "the pasted object's perspective: find a better target with 'photocal search --like "
            f"{args.source}', or --force"
        )
    default = args.camera_height if args.camera_height is not None else 1.6
    res = transfer_object(
        source,
        src_cam,
        mask,
        target,
        dst_cam,
        at=args.at,
        source_camera_height=args.source_camera_height or default,
        target_camera_height=args.target_camera_height or default,
        blend=args.blend,
    )
    write_image(args.output, res.image)
    print(
        f"{args.output}: object {res.height_m:.2f} m tall, {res.height_px:.0f} px at "
        f"({res.contact_px[0]:.0f}, {res.contact_px[1]:.0f}), {res.distance_m:.1f} m away "
        f"(perspective mismatch {noticed:.0f} %)",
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
    i = sub.add_parser(
        "insert",
        help="insert a 3D object into a photo (physically based)",
        description="Render a 3D object standing on the ground at pixel --at of IMAGE, seen by "
        "the photo's camera (estimated, or given with --vfov-deg, --pitch-deg and --roll-deg) "
        "and lit by the photo itself (--light photo), the built-in sky or a panorama; its "
        "shadow falls on the ground plane.",
    )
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
    i.add_argument("--camera-height", type=finite, default=1.6, help="metres above ground (1.6)")
    i.add_argument("--object-height", type=finite, help="scale the object to this height (m)")
    i.add_argument("--yaw-deg", type=finite, default=0.0, help="turn the object about its axis")
    i.add_argument("--up", choices=("y", "z"), default="y", help="the mesh file's up axis (y)")
    i.add_argument("--vfov-deg", type=finite)
    i.add_argument("--pitch-deg", type=finite)
    i.add_argument("--roll-deg", type=finite)
    i.add_argument(
        "--light",
        default=None,
        metavar="photo|sky|PANO",
        help="photo: an environment from the photo itself (its light where it shows one; "
        "the default); sky: a built-in clear sky; or an equirectangular panorama file",
    )
    i.add_argument("--envmap", metavar="PANO", help="the same as --light PANO")
    i.add_argument(
        "--envmap-yaw-deg",
        type=finite,
        default=0.0,
        help="the panorama longitude the photo faces (for crops of it)",
    )
    i.add_argument("--spp", type=int, default=32, help="samples per pixel (32, denoised)")
    i.add_argument(
        "--no-denoise",
        action="store_true",
        help="keep the path tracer's noise (raise --spp to 64 or more)",
    )
    i.add_argument("--model", help="checkpoint for estimating the camera")
    i.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    i.set_defaults(func=_cmd_insert)
    needs(i, "render")

    t = sub.add_parser(
        "transfer",
        help="paste an object from one photo into another at the right perspective size",
        description="Cut an object out of SOURCE (a mask, or a box refined by GrabCut) and "
        "paste it into TARGET standing at --at, scaled for both calibrated cameras at their "
        "heights above a flat ground. Refused when the cameras differ so much that most people "
        "would notice (the perceptual measure), unless --force.",
    )
    t.add_argument("source", metavar="SOURCE")
    which = t.add_mutually_exclusive_group(required=True)
    which.add_argument("--mask", help="the object's mask (white on black, SOURCE's size)")
    which.add_argument("--box", type=_box, metavar="X0,Y0,X1,Y1", help="a box around it")
    t.add_argument("--to", required=True, metavar="TARGET", help="the photo to paste into")
    t.add_argument("--at", type=_point, metavar="X,Y", help="where it stands in TARGET (pixels)")
    t.add_argument("--camera-height", type=finite, help="both cameras' height, metres (1.6)")
    t.add_argument("--source-camera-height", type=finite, help="metres above the ground")
    t.add_argument("--target-camera-height", type=finite, help="metres above the ground")
    t.add_argument("--blend", choices=("alpha", "poisson"), default="alpha")
    t.add_argument("--force", action="store_true", help="paste even into a mismatched photo")
    t.add_argument("--model", help="checkpoint for calibrating the photos")
    t.add_argument("-o", "--output", required=True)
    t.set_defaults(func=_cmd_transfer)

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
