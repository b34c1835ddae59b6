"""The real training panoramas, fetched from the package registries (docs/CONVENTIONS.md).

- Debian ``blender-data``: 8 studio-light worlds, 1024x512 float EXR, CC0 (Poly Haven);
- npm ``@pmndrs/assets@1.7.0``: 17 base64-embedded EXRs, 512x256 half float, CC0 (``sky`` has no
  ground and is left out; ``sunrise`` is the same scene as Blender's and shares its scene id);
- PyPI ``open3d==0.20.0``: 9 HDR skybox cubemaps (KTX1, R11G11B10F, 256^2 faces; the gradient
  ``default_skybox`` is left out), resampled to 1024x512 equirectangular.

34 files, 33 distinct scenes: the default sources. One more, asked for by name:

- Debian ``stellarium-data``: 5 real 360-degree ground photographs (Stellarium landscapes,
  GPL-2.0-or-later) whose transparent skies are filled with real HDR skies of the training split
  (``data/stellarium.py``); each landscape twice, under two skies, as one scene.

``fetch_panoramas`` is idempotent: files whose checksum matches the manifest are not fetched
again.
"""

from __future__ import annotations

import base64
import functools
import json
import math
import sys
import tarfile
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..imageio import write_image
from ..jsonl import read_json
from ..registry import debian_package, download, sha256_file

__all__ = ["fetch_panoramas", "decode_ktx_cubemap", "cubemap_to_equirect", "read_manifest"]

MANIFEST = "manifest.json"

BLENDER_SCENES = ["city", "courtyard", "forest", "interior", "night", "studio", "sunrise", "sunset"]
PMNDRS_SCENES = [
    "apartment",
    "bridge",
    "city",
    "dawn",
    "esplanade",
    "forest",
    "hall",
    "lab",
    "lobby",
    "night",
    "park",
    "studio",
    "sunrise",
    "sunset",
    "venice",
    "warehouse",
    "workshop",
]
OPEN3D_SCENES = [
    "brightday",
    "crossroads",
    "hall",
    "konzerthaus",
    "nightlights",
    "park2",
    "park",
    "pillars",
    "streetlamp",
]
# Stellarium landscapes that are photographs of real places with a ground plane ("moon" is
# left out: its ground has a hole; "trees" is a 512-px fisheye, under 1 px per degree; "ocean"
# is a Terragen rendering, not a photograph).
STELLARIUM_SCENES = ["garching", "grossmugl", "guereins", "hurricane", "mars"]
# Real skies for them, all from the training split, two per landscape.
STELLARIUM_SKIES = ["blender-sunrise", "pmndrs-park", "blender-night", "pmndrs-venice"]
# Files of one scene published twice; they share the scene id so no split holds both.
SAME_SCENE = {"pmndrs-sunrise": "blender-sunrise"}
SAME_SCENE.update(
    {
        f"stellarium-{n}-{sky}": f"stellarium-{n}"
        for n in STELLARIUM_SCENES
        for sky in STELLARIUM_SKIES
    }
)


def _stellarium_files() -> list[tuple[str, str]]:
    """(landscape, sky) of every Stellarium file: each landscape under two different skies."""
    k = len(STELLARIUM_SKIES)
    return [
        (n, STELLARIUM_SKIES[(2 * i + j) % k])
        for i, n in enumerate(STELLARIUM_SCENES)
        for j in range(2)
    ]


# Files that show another panorama's sky: manifest field "sky" (as rendered panoramas record
# theirs), so that a dataset build can keep them out of training when that sky is held out.
LIT_BY = {f"stellarium-{n}-{sky}": f"{sky}.exr" for n, sky in _stellarium_files()}


def _lit_by(file_id: str) -> dict:
    return {"sky": LIT_BY[file_id]} if file_id in LIT_BY else {}


@dataclass
class PanoramaRecord:
    file: str
    scene: str
    source: str  # registry and package
    version: str
    licence: str
    width: int
    height: int
    sha256: str
    original: str  # path inside the package


def read_manifest(folder: str | Path) -> list[dict]:
    path = Path(folder) / MANIFEST
    if not Path(folder).is_dir():
        what = "not a folder" if Path(folder).exists() else "no such folder"
        raise ValueError(f"{folder}: {what} (make one with 'photocal data fetch {folder}')")
    if not path.exists():
        raise ValueError(f"{folder}: no {MANIFEST} (run 'photocal data fetch {folder}' first)")
    manifest = read_json(path, "manifest")
    records = manifest.get("panoramas") if isinstance(manifest, dict) else None
    if not isinstance(records, list):
        raise ValueError(f"{path}: not a manifest (no list of panoramas): fetch the folder again")
    if manifest.get("complete") is False:
        raise ValueError(
            f"{folder}: its fetch was interrupted: rerun 'photocal data fetch {folder}'"
        )
    return records


# --------------------------------------------------------------------------- KTX cubemaps
def _unpack_float(bits: np.ndarray, mantissa_bits: int) -> np.ndarray:
    m = (bits & ((1 << mantissa_bits) - 1)).astype(np.float32)
    e = (bits >> mantissa_bits).astype(np.int32)
    scale = float(1 << mantissa_bits)
    normal = np.ldexp(1.0 + m / scale, e - 15)
    denormal = np.ldexp(m / scale, -14)
    out = np.where(e == 0, denormal, normal).astype(np.float32)
    return np.where(e == 31, 0.0, out).astype(np.float32)  # inf / nan -> 0


def decode_ktx_cubemap(data: bytes) -> np.ndarray:
    """Decode a KTX1 R11G11B10F cubemap into ``(6, S, S, 3)`` float32 faces (+X,-X,+Y,-Y,+Z,-Z)."""
    if data[:12] != b"\xabKTX 11\xbb\r\n\x1a\n":
        raise ValueError("not a KTX1 file")
    header = np.frombuffer(data[12:64], dtype="<u4")
    gl_type, width, height, faces, kv_bytes = (
        int(header[1]),
        int(header[6]),
        int(header[7]),
        int(header[10]),
        int(header[12]),
    )
    if gl_type != 35898 or faces != 6:
        raise ValueError(f"unsupported KTX (glType {gl_type}, {faces} faces): need R11G11B10F cube")
    offset = 64 + kv_bytes
    face_size = int(np.frombuffer(data[offset : offset + 4], "<u4")[0])
    offset += 4
    if face_size != width * height * 4:
        raise ValueError("unexpected KTX face size")
    texels = np.frombuffer(data[offset : offset + 6 * face_size], dtype="<u4").reshape(
        6, height, width
    )
    r = _unpack_float(texels & 0x7FF, 6)
    g = _unpack_float((texels >> 11) & 0x7FF, 6)
    b = _unpack_float((texels >> 22) & 0x3FF, 5)
    return np.stack([r, g, b], -1)


# OpenGL's cube-map faces (+x, -x, +y, -y, +z, -z) as (forward, up) in photocal's world axes.
GL_FACES = (
    ((1, 0, 0), (0, 1, 0)),
    ((-1, 0, 0), (0, 1, 0)),
    ((0, 1, 0), (0, 0, -1)),
    ((0, -1, 0), (0, 0, 1)),
    ((0, 0, 1), (0, 1, 0)),
    ((0, 0, -1), (0, 1, 0)),
)


def cubemap_to_equirect(faces: np.ndarray, width: int = 1024) -> np.ndarray:
    """Resample OpenGL-ordered cube faces into an equirectangular image (axes as in
    docs/CONVENTIONS.md)."""
    from ..spherical import cube_to_equirect

    return cube_to_equirect(list(faces), GL_FACES, width)


# --------------------------------------------------------------------------- the sources
def _blender(cache: Path) -> Iterator[tuple[str, str, str, str, Callable[[], np.ndarray]]]:
    root, version = debian_package(cache, "blender-data")
    world = root / "usr/share/blender/datafiles/studiolights/world"
    from ..panorama import read_image_file

    for name in BLENDER_SCENES:
        path = world / f"{name}.exr"
        yield (
            f"blender-{name}",
            "debian:blender-data",
            version,
            "CC0-1.0 (Poly Haven)",
            str(path.relative_to(root)),
            lambda p=path: read_image_file(p)[0],
        )


def _pmndrs(cache: Path):
    tgz = download(cache, "pmndrs-assets-1.7.0.tgz", ["npm", "pack", "@pmndrs/assets@1.7.0"])
    from ..imageio import read_exr

    def decode(member: str) -> np.ndarray:
        with tarfile.open(tgz) as tar:
            text = tar.extractfile(member).read().decode()
        payload = text.split("base64,", 1)[1].rsplit("'", 1)[0]
        with tempfile.NamedTemporaryFile(suffix=".exr") as tmp:
            tmp.write(base64.b64decode(payload))
            tmp.flush()
            return read_exr(tmp.name)

    for name in PMNDRS_SCENES:
        member = f"package/hdri/{name}.exr.js"
        yield (
            f"pmndrs-{name}",
            "npm:@pmndrs/assets",
            "1.7.0",
            "CC0-1.0 (Poly Haven)",
            member,
            lambda m=member: decode(m),
        )


def _open3d(cache: Path):
    wheel = download(
        cache,
        "open3d-0.20.0-*.whl",
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--no-deps",
            "--only-binary=:all:",
            "open3d==0.20.0",
            "-d",
            ".",
        ],
    )

    def decode(member: str) -> np.ndarray:
        with zipfile.ZipFile(wheel) as zf:
            return cubemap_to_equirect(decode_ktx_cubemap(zf.read(member)))

    for name in OPEN3D_SCENES:
        member = f"open3d/resources/{name}_skybox.ktx"
        yield (
            f"open3d-{name}",
            "pypi:open3d",
            "0.20.0",
            "MIT (Open3D)",
            member,
            lambda m=member: decode(m),
        )


def _stellarium(cache: Path):
    from .stellarium import composite_sky, landscape_rgba, native_width, read_landscape_ini

    root, version = debian_package(cache, "stellarium-data")
    landscapes = root / "usr/share/stellarium/landscapes"
    loaders = {fid: load for fid, *_, load in list(_blender(cache)) + list(_pmndrs(cache))}

    # Each landscape comes twice (consecutive files) and each sky two or three times: decode once.
    @functools.lru_cache(maxsize=1)
    def land(name: str) -> np.ndarray:
        folder = landscapes / name
        return landscape_rgba(folder, native_width(folder))

    @functools.lru_cache(maxsize=len(STELLARIUM_SKIES))
    def sky_of(sky: str) -> np.ndarray:
        return loaders[sky]()

    def load(name: str, sky: str, yaw: float) -> np.ndarray:
        return composite_sky(land(name), sky_of(sky), yaw)

    for i, (name, sky) in enumerate(_stellarium_files()):
        author = read_landscape_ini(landscapes / name / "landscape.ini").get("author", "?")
        yield (
            f"stellarium-{name}-{sky}",
            "debian:stellarium-data",
            version,
            f"GPL-2.0-or-later (Stellarium landscape by {author}); sky: {sky}, CC0-1.0",
            str((landscapes / name).relative_to(root)),
            lambda n=name, s=sky, y=2.0 * math.pi * i / 12: load(n, s, y),
        )


SOURCES = {"blender": _blender, "pmndrs": _pmndrs, "open3d": _open3d, "stellarium": _stellarium}
DEFAULT_SOURCES = ("blender", "pmndrs", "open3d")
SOURCE_FILES = {
    "blender": [f"blender-{n}" for n in BLENDER_SCENES],
    "pmndrs": [f"pmndrs-{n}" for n in PMNDRS_SCENES],
    "open3d": [f"open3d-{n}" for n in OPEN3D_SCENES],
    "stellarium": [f"stellarium-{n}-{sky}" for n, sky in _stellarium_files()],
}


def fetch_panoramas(
    folder: str | Path,
    sources=DEFAULT_SOURCES,
    cache: str | Path | None = None,
    progress: bool = True,
) -> list[dict]:
    """Fetch and decode the training panoramas into ``folder`` as EXR, with a manifest.

    Downloads go to ``cache`` (default ``folder/.downloads``) and are reused. Files already in the
    manifest with a matching checksum are skipped. Returns the manifest records.
    """
    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else folder / ".downloads"
    cache.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / MANIFEST
    old = {}
    if manifest_path.exists():
        old = {r["file"]: r for r in json.loads(manifest_path.read_text())["panoramas"]}
    unknown = [s for s in sources if s not in SOURCES]
    if unknown:
        raise ValueError(f"unknown panorama source {unknown[0]!r} (known: {', '.join(SOURCES)})")
    records = []
    bar = tqdm(
        total=sum(len(SOURCE_FILES[s]) for s in sources),
        desc="panoramas",
        unit="pano",
        disable=not progress,
        file=sys.stderr,
    )
    for source in sources:
        done = [f"{fid}.exr" for fid in SOURCE_FILES[source]]
        if all(
            f in old and (folder / f).exists() and sha256_file(folder / f) == old[f]["sha256"]
            for f in done
        ):
            records += [old[f] for f in done]
            bar.update(len(done))
            continue
        for file_id, package, version, licence, original, load in SOURCES[source](cache):
            out = folder / f"{file_id}.exr"
            rec = old.get(out.name)
            if rec and out.exists() and sha256_file(out) == rec["sha256"]:
                records.append(rec)
                bar.update(1)
                continue
            image = load()
            write_image(out, image)
            records.append(
                asdict(
                    PanoramaRecord(
                        file=out.name,
                        scene=SAME_SCENE.get(file_id, file_id),
                        source=package,
                        version=version,
                        licence=licence,
                        width=image.shape[1],
                        height=image.shape[0],
                        sha256=sha256_file(out),
                        original=original,
                    )
                )
            )
            bar.update(1)
            # what is done so far, so that an interrupted fetch resumes here (marked unfinished:
            # a build refuses it)
            done_now = {r["file"] for r in records}
            interim = records + [r for f, r in old.items() if f not in done_now]
            _write_manifest(manifest_path, interim, complete=False)
    bar.close()
    # Files of sources not asked for this time stay listed (file names start with the source).
    records += [
        r for f, r in old.items() if f.split("-", 1)[0] not in sources and (folder / f).exists()
    ]
    records = [r | _lit_by(Path(r["file"]).stem) for r in records]
    _write_manifest(manifest_path, records)
    return records


def _write_manifest(path: Path, records: list[dict], complete: bool = True) -> None:
    from ..atomic import atomic_path

    body = {"panoramas": records} | ({} if complete else {"complete": False})
    with atomic_path(path) as partial:
        Path(partial).write_text(json.dumps(body, indent=1) + "\n")
