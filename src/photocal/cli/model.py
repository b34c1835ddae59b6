"""``photocal model info | fit-uncertainty | export-onnx | pair | unpair``."""

from __future__ import annotations

import sys
from pathlib import Path

from ..extras import needs, require
from .common import Parser, UsageError, output_file

__all__ = ["register"]


def _cmd_model_info(args) -> int:
    import json

    from ..calibrator import default_model_path
    from ..runtime import read_checkpoint_info

    path = Path(args.model) if args.model else default_model_path()
    if not path.exists():
        raise ValueError(f"{path}: no such checkpoint")
    quantized = None
    if path.suffix == ".onnx":  # one session for its metadata and its info
        from ..runtime import load_onnx

        net, _, _, info = load_onnx(path, threads=1)
        meta = net.session.get_modelmeta().custom_metadata_map
        quantized = json.loads(meta.get("photocal_quantization", "null"))
    else:
        info = read_checkpoint_info(path)
    print(json.dumps(info if quantized is None else {**info, "quantization": quantized}, indent=1))
    if quantized is not None:
        print(f"{path.name}: quantized, {quantized['scheme']}; float: {quantized['float']}; "
              f"calibrated on {_photos(quantized['calibration_photos'])} and their mirrors",
              file=sys.stderr)  # fmt: skip
    from ..calibrator import UNCALIBRATED, sigmas_calibrated

    if not sigmas_calibrated(info):
        print(f"photocal: warning: {path.name}: {UNCALIBRATED}", file=sys.stderr)
    if "paired" in info:
        a, v = (info["paired"][r] for r in ("angles", "vfov"))
        print(f"{path.name}: a pair of networks: roll and horizon from {a['file']} (sha256 "
              f"{a['sha256'][:12]}), field of view from {v['file']} (sha256 {v['sha256'][:12]})",
              file=sys.stderr)  # fmt: skip
    return 0


def _cmd_model_fit_uncertainty(args) -> int:
    import json

    from ..calibrator import Calibrator, default_model_path
    from ..data.labels import load_labels
    from ..eval.uncertainty import fit_uncertainty
    from ..model import update_checkpoint_info

    src = Path(args.model) if args.model else default_model_path()
    out = Path(args.out)
    if src.suffix not in (".safetensors", ".onnx"):
        raise UsageError(f"--model {src}: a .safetensors checkpoint or an .onnx export is needed")
    if out.suffix != src.suffix:
        raise UsageError(f"-o {out}: must be a {src.suffix} file like --model {src.name} "
                         "(an ONNX file is made by 'photocal model export-onnx')")  # fmt: skip
    if not src.exists():
        raise ValueError(f"{src}: no such model")
    if src.suffix == ".onnx":
        require("export", "writing the calibration into an ONNX file")
    for folder in args.fit:
        load_labels(folder)  # a bad folder fails before the model loads
    if args.steep:
        require("data", "reading the --steep panoramas")
    calib = Calibrator.load(src)
    fitted = fit_uncertainty(calib, args.fit, args.steep or [], progress=not args.quiet)
    keys = ("uncertainty_scale", "uncertainty_floor_deg", "low_confidence_pitch_std_deg")
    updates = {k: fitted[k] for k in keys if k in fitted}
    if src.suffix == ".onnx":
        from ..runtime import update_onnx_info

        update_onnx_info(src, out, updates)
    else:
        update_checkpoint_info(src, out, updates)
    print(json.dumps(fitted, indent=1))
    for w in fitted["warnings"]:
        print(f"photocal: warning: {w}", file=sys.stderr)
    print(f"uncertainty calibration written into {args.out}", file=sys.stderr)
    return 0


def _cmd_model_export_onnx(args) -> int:
    from ..calibrator import default_model_path
    from ..runtime import OPSET, export_onnx

    if args.int8 is None and args.int8_photos is not None:
        raise UsageError("--int8-photos: only with --int8 FOLDER")
    src = Path(args.model) if args.model else default_model_path()
    output_file("OUT", args.out, (".onnx",), inputs=(src,))
    if src.suffix != ".safetensors":
        raise UsageError(f"--model {src}: a .safetensors checkpoint is needed (an ONNX file "
                         "is an export already)")  # fmt: skip
    if not src.exists():
        raise ValueError(f"{src}: no such checkpoint")
    if args.int8 is None:
        out = export_onnx(src, args.out)
        print(f"{out}: {src.name} as ONNX (opset {OPSET}), {out.stat().st_size / 1e6:.1f} MB",
              file=sys.stderr)  # fmt: skip
        return 0
    import tempfile

    from ..runtime import quantize_onnx

    n = 256 if args.int8_photos is None else args.int8_photos
    if n < 1:
        raise UsageError(f"--int8-photos {n}: must be at least 1")
    photos = _calibration_photos(Path(args.int8), n)  # a bad folder fails before the export
    if len(photos) < n:
        print(f"photocal: warning: --int8 {args.int8}: calibrating on {_photos(len(photos))} "
              f"only ({n} asked for)", file=sys.stderr)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        print(f"exporting {src.name} ...", file=sys.stderr)
        full = export_onnx(src, Path(tmp) / "float.onnx")
        print(f"quantizing, calibrated on {_photos(len(photos))} and their mirrors (about a "
              "minute for 256) ...", file=sys.stderr)  # fmt: skip
        out = quantize_onnx(full, photos, args.out)
    print(f"{out}: {src.name} as int8 ONNX (opset {OPSET}), calibrated on {_photos(len(photos))} "
          f"of {args.int8}, {out.stat().st_size / 1e6:.1f} MB", file=sys.stderr)  # fmt: skip
    return 0


def _photos(n: int) -> str:
    return f"{n} photo{'' if n == 1 else 's'}"


def _calibration_photos(folder: Path, n: int) -> list:
    """Up to ``n`` photos for an int8 calibration, drawn at random (seed 0): a dataset build's
    training crops, or photos of a folder, each decoded at most 480 px tall (the network sees
    48); an unreadable photo is reported and another drawn."""
    import numpy as np

    from ..data.build import list_shards, sample_crops
    from ..imageio import find_images, open_photo
    from ..preprocess import to_effective_resolution

    if not folder.exists():
        raise ValueError(f"--int8 {folder}: no such folder")
    if not folder.is_dir():
        raise ValueError(f"--int8 {folder}: not a folder (a folder of photos or a dataset build)")
    if list_shards(folder, "train"):
        return sample_crops(folder, n)
    if any(list_shards(folder, split) for split in ("val", "test")):
        raise ValueError(f"--int8 {folder}: a dataset build without training shards")
    files = find_images(folder)
    if not files:
        raise ValueError(f"--int8 {folder}: no photos and no dataset build in it")
    print(f"reading up to {_photos(n)} of {folder} ...", file=sys.stderr)
    photos = []
    for j in np.random.default_rng(0).permutation(len(files)):
        if len(photos) >= n:
            break
        try:
            image = np.asarray(open_photo(files[j], draft_height=480)[0])
        except ValueError as exc:
            print(f"photocal: warning: skipped {exc}", file=sys.stderr)
            continue
        photos.append(to_effective_resolution(image, 480))
    if not photos:
        raise ValueError(f"--int8 {folder}: none of its photos could be read")
    return photos


def _cmd_model_pair(args) -> int:
    from ..model import pair_checkpoints

    output_file("-o", args.out, (".safetensors",), inputs=(args.angles, args.vfov))
    pair_checkpoints(args.angles, args.vfov, args.out)  # a missing file: "no such checkpoint"
    print(f"{args.out}: roll and horizon from {args.angles}, field of view from {args.vfov}; "
          "fit its sigmas with 'photocal model fit-uncertainty'", file=sys.stderr)  # fmt: skip
    return 0


def _cmd_model_unpair(args) -> int:
    from ..model import unpair_checkpoint

    output_file("-o", args.out, (".safetensors",), inputs=(args.pair,))
    src = unpair_checkpoint(args.pair, args.part, args.out)
    print(f"{args.out}: the {args.part} network of {args.pair} ({src['file']} when paired, "
          "its weights and training info; its sigmas' calibration was not kept: "
          "'photocal model fit-uncertainty' fits them)", file=sys.stderr)  # fmt: skip
    return 0


def register(sub) -> None:
    mo = sub.add_parser("model", help="inspect a checkpoint or calibrate its uncertainties")
    msub = mo.add_subparsers(dest="model_command", parser_class=Parser, required=True)
    mi = msub.add_parser("info", help="print a checkpoint's metadata (training, metrics, sigmas)")
    mi.add_argument(
        "model", nargs="?", help="a .safetensors checkpoint or .onnx (default: the shipped one)"
    )
    mi.set_defaults(func=_cmd_model_info)
    mf = msub.add_parser(
        "fit-uncertainty",
        help="fit the sigma scales, floors and low-confidence threshold on validation images",
        description="Fit what makes +-1 sigma hold the truth for 68 % of images, in each third "
        "of them by sigma: per source of the answer (the network alone, each model of the line "
        "fusion) and parameter a scale on the sigma and a floor added in quadrature; with "
        "--steep also the low-confidence pitch threshold (without it the threshold follows the "
        "pitch scale). Fitted on labelled validation folders, pooled; written into a copy of "
        "the model (a .safetensors checkpoint, or an .onnx export, fitted on that export's own "
        "answers). The network needs 200 images, a model of the lines 50; where there are "
        "fewer, a warning says what was kept instead.",
    )
    mf.add_argument(
        "--fit",
        required=True,
        action="append",
        help="a labelled validation folder (data export); repeatable (pooled)",
    )
    mf.add_argument(
        "--model", help="checkpoint or ONNX export to calibrate (default: the shipped checkpoint)"
    )
    mf.add_argument(
        "-o", "--out", required=True, help="the calibrated copy to write (same kind as --model)"
    )
    mf.add_argument(
        "--steep",
        action="append",
        metavar="PANORAMA",
        help="a validation panorama for the low-confidence threshold (repeatable)",
    )
    mf.add_argument("-q", "--quiet", action="store_true")
    mf.set_defaults(func=_cmd_model_fit_uncertainty)
    needs(mf, "torch")
    mx = msub.add_parser(
        "export-onnx",
        help="export a checkpoint to ONNX (runs on ONNX Runtime, without torch)",
        description="Write the network as one ONNX file (dynamic batch) carrying the "
        "checkpoint's bins, preprocessing and metadata; 'photocal calibrate --model OUT.onnx' "
        "and Calibrator.load('OUT.onnx') run it on ONNX Runtime.",
    )
    mx.add_argument("out", metavar="OUT.onnx")
    mx.add_argument("--model", help="a .safetensors checkpoint (default: the shipped one)")
    mx.add_argument(
        "--int8",
        metavar="FOLDER",
        help="quantize to int8 (the networks at about half their time with mirror "
        "averaging, on a CPU), calibrated on photos "
        "of FOLDER: a dataset build (its training crops) or a folder of photos",
    )
    mx.add_argument(
        "--int8-photos",
        type=int,
        metavar="N",
        help="how many photos of --int8 to calibrate on (default 256)",
    )
    mx.set_defaults(func=_cmd_model_export_onnx)
    needs(mx, "torch", "export")
    mp = msub.add_parser(
        "pair",
        help="one checkpoint of two networks: roll and horizon from one, vFoV from another",
        description="Write a checkpoint that runs two networks on each photo and reads the "
        "slope and offset heads (roll, horizon) of --angles and the field-of-view head of "
        "--vfov (e.g. a fine-tune on wide cameras whose roll got worse). They must share bins "
        "and preprocessing. The sigmas' calibration is not carried over: run "
        "'photocal model fit-uncertainty' on the result.",
    )
    mp.add_argument("--angles", required=True, help="the checkpoint for roll and horizon")
    mp.add_argument("--vfov", required=True, help="the checkpoint for the field of view")
    mp.add_argument("-o", "--out", required=True, help="the paired checkpoint to write")
    mp.set_defaults(func=_cmd_model_pair)
    needs(mp, "torch")
    mu = msub.add_parser(
        "unpair",
        help="one network of a paired checkpoint as a checkpoint of its own",
        description="Write the --part network (angles: roll and horizon; vfov: the field of "
        "view) of a checkpoint made by 'photocal model pair', with the metadata it was paired "
        "with, e.g. to fine-tune it further ('photocal train --set init=OUT').",
    )
    mu.add_argument("pair", help="a paired .safetensors checkpoint (the shipped one is)")
    mu.add_argument("--part", required=True, choices=("angles", "vfov"))
    mu.add_argument("-o", "--out", required=True, help="the checkpoint to write")
    mu.set_defaults(func=_cmd_model_unpair)
    needs(mu, "torch")
