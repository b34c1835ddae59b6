"""Objects to insert: primitives built here, scanned meshes fetched from the package registries.

Names (``photocal insert --mesh NAME``):

- built here, no download: ``sphere``, ``cone``, ``cylinder``, ``box``, ``barrel`` (a bulging,
  hooped cylinder), ``rocket`` (a body, a nose cone and four fins), ``tower`` (a tapering stack
  with a spire);
- fetched by ``photocal meshes fetch`` from Debian's ``libcgal-demo`` (CGAL's data set, LGPL-3+ /
  GPL-3+ package): ``bunny`` (the Stanford bunny), ``cow``, ``camel``, ``dragon``,
  ``armadillo``.

Meshes are in metres, Y up; a named mesh is scaled to its default height unless a height is given.
"""

from __future__ import annotations

import json
import os
import sys
import tarfile
from pathlib import Path

import numpy as np

from ..extras import require

__all__ = [
    "load_mesh",
    "mesh_names",
    "available_meshes",
    "fetch_meshes",
    "mesh_dir",
    "PRIMITIVES",
    "FETCHED",
]

# name -> default height in metres
PRIMITIVES = {
    "sphere": 0.5,
    "cone": 0.8,
    "cylinder": 0.8,
    "box": 0.5,
    "barrel": 0.9,
    "rocket": 1.5,
    "tower": 2.5,
}
# (The package's elephant and pig are left out: they do not stand upright in any axis order.)
FETCHED = {
    "bunny": ("bunny00.off", 0.5),
    "cow": ("cow.off", 1.2),
    "camel": ("camel.off", 1.5),
    "dragon": ("ChineseDragon-10kv.off", 0.8),
    "armadillo": ("armadillo.off", 1.0),
}
CGAL_PACKAGE = "libcgal-demo"


def mesh_names() -> list[str]:
    return [*PRIMITIVES, *FETCHED]


def mesh_dir() -> Path:
    """Where fetched meshes live: ``$PHOTOCAL_MESHES`` or ``~/.cache/photocal/meshes``."""
    env = os.environ.get("PHOTOCAL_MESHES")
    return Path(env) if env else Path.home() / ".cache" / "photocal" / "meshes"


def _fetched_path(name: str) -> Path:
    """Where :func:`fetch_meshes` stores the named mesh (its own name, not the archive's)."""
    return mesh_dir() / f"{name}.off"


def available_meshes() -> list[str]:
    """The names :func:`load_mesh` can load now: the primitives and the meshes fetched."""
    return [*PRIMITIVES, *(n for n in FETCHED if _fetched_path(n).exists())]


def _trimesh():
    require("render", "meshes for object insertion")
    import trimesh

    return trimesh


def _revolve(profile: np.ndarray, segments: int = 48):
    """A surface of revolution about +Y from ``(radius, y)`` profile points (bottom to top).

    A pointed tip is a tiny flat cap in the profiles below: one vertex shared by every face
    of a point gets the average of their normals (straight up), and the side near the point,
    shaded with it, turns black when seen from below."""
    trimesh = _trimesh()

    m = trimesh.creation.revolve(np.asarray(profile, float), sections=segments)  # axis: +Z
    m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    return m


def _primitive(name: str):
    trimesh = _trimesh()

    if name == "sphere":
        m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    elif name == "box":
        m = trimesh.creation.box((1.0, 1.0, 1.0))
    elif name == "cone":
        m = _revolve(np.array([[0, 0], [0.35, 0], [0.01, 1.0], [0, 1.0]]))
    elif name == "cylinder":
        m = _revolve(np.array([[0, 0], [0.3, 0], [0.3, 1.0], [0, 1.0]]))
    elif name == "barrel":
        t = np.linspace(0, 1, 17)
        r = 0.3 + 0.06 * np.sin(np.pi * t)
        ring = np.isin(np.arange(17), (2, 14))  # two hoops stand out a little
        r = r + 0.012 * ring
        m = _revolve(np.r_[[[0, 0]], np.c_[r, t], [[0, 1.0]]])
    elif name == "rocket":
        body = _revolve(
            np.array(
                [
                    [0, 0.15],
                    [0.12, 0.15],
                    [0.12, 0.75],
                    [0.10, 0.85],
                    [0.05, 0.95],
                    [0.008, 1.0],
                    [0, 1.0],
                ]
            )  # fmt: skip
        )
        nozzle = _revolve(np.array([[0, 0.0], [0.09, 0.0], [0.07, 0.15], [0, 0.15]]))
        fins = []
        for k in range(4):
            fin = trimesh.creation.box((0.2, 0.25, 0.015))
            fin.apply_translation((0.2, 0.2, 0))
            fin.apply_transform(trimesh.transformations.rotation_matrix(k * np.pi / 2, (0, 1, 0)))
            fins.append(fin)
        m = trimesh.util.concatenate([body, nozzle, *fins])
    elif name == "tower":
        parts, y = [], 0.0
        for w, h in ((0.36, 0.3), (0.3, 0.3), (0.25, 0.25), (0.2, 0.2)):
            b = trimesh.creation.box((w, h, w))
            b.apply_translation((0, y + h / 2, 0))
            parts.append(b)
            y += h
        spire = _revolve(np.array([[0, y], [0.12, y], [0.01, y + 0.3], [0, y + 0.3]]), segments=4)
        m = trimesh.util.concatenate([*parts, spire])
    else:
        raise KeyError(name)
    return m


def fetch_meshes(
    dest: str | Path | None = None, cache: str | Path | None = None, progress: bool = True
) -> Path:
    """Download Debian's ``libcgal-demo`` once and extract the named meshes into ``dest``."""
    dest = Path(dest) if dest else mesh_dir()
    dest.mkdir(parents=True, exist_ok=True)
    manifest = dest / "manifest.json"
    wanted = {name: f for name, (f, _) in FETCHED.items()}
    if manifest.exists() and all((dest / f"{n}.off").exists() for n in wanted):
        return dest
    cache = Path(cache) if cache else dest / ".downloads"
    cache.mkdir(parents=True, exist_ok=True)
    from ..registry import debian_package

    if progress and not sorted(cache.glob(f"{CGAL_PACKAGE}_*.deb")):
        print(f"downloading {CGAL_PACKAGE} (24 MB) ...", file=sys.stderr)
    root, version = debian_package(cache, CGAL_PACKAGE)
    with tarfile.open(root / "usr/share/doc/libcgal-dev/data.tar.gz") as tar:
        members = {
            Path(m.name).name: m for m in tar.getmembers() if m.name.startswith("data/meshes/")
        }
        for name, fname in wanted.items():
            src = tar.extractfile(members[fname])
            (dest / f"{name}.off").write_bytes(src.read())
    manifest.write_text(
        json.dumps(
            {
                "source": f"Debian {CGAL_PACKAGE} {version}, data/meshes/",
                "licence": "CGAL data files, distributed with Debian's libcgal-demo (see its "
                "copyright file); the Stanford bunny: Stanford 3D Scanning Repository",
                "meshes": {n: f for n, f in wanted.items()},
            },
            indent=1,
        )
        + "\n"
    )
    return dest


def load_mesh(name_or_path: str, up: str = "y", height: float | None = None):
    """A ``trimesh.Trimesh`` standing on y = 0, centred on the y axis, Y up, in metres.

    ``up="z"`` turns a Z-up mesh upright. ``height`` scales it uniformly to that height (named
    meshes default to a typical height; files keep their size).
    """
    trimesh = _trimesh()

    if up not in ("y", "z"):
        raise ValueError(f"up axis must be 'y' or 'z', got {up!r}")
    default_height = None
    if name_or_path in PRIMITIVES:
        mesh, default_height = _primitive(name_or_path), PRIMITIVES[name_or_path]
    elif name_or_path in FETCHED:
        path = _fetched_path(name_or_path)
        if not path.exists():
            raise ValueError(
                f"mesh {name_or_path!r} is not fetched yet: run 'photocal meshes fetch' first"
            )
        mesh, default_height = trimesh.load(path, force="mesh"), FETCHED[name_or_path][1]
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise ValueError(
                f"{name_or_path}: no such mesh file, and not a mesh name "
                f"({', '.join(mesh_names())})"
            )
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:
            raise ValueError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"{path}: holds no triangles")
    mesh = mesh.copy()
    if up == "z":  # (x, y, z) Z-up -> (x, z, -y) Y-up
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    lo, hi = mesh.bounds
    mesh.apply_translation((-(lo[0] + hi[0]) / 2, -lo[1], -(lo[2] + hi[2]) / 2))
    target = height if height is not None else default_height
    if target is not None:
        if not target > 0:
            raise ValueError(f"object height must be positive, got {target}")
        extent = mesh.bounds[1][1]
        if extent <= 0:
            raise ValueError(f"{name_or_path}: the mesh is flat (no height)")
        mesh.apply_scale(target / extent)
    return mesh
