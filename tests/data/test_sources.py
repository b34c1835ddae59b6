import json
import shutil
import struct
import subprocess

import numpy as np
import pytest

from photocal.data.sources import (
    cubemap_to_equirect,
    debian_package,
    decode_ktx_cubemap,
    fetch_panoramas,
)


def _r11g11b10(exponent_r: int, exponent_g: int, exponent_b: int) -> int:
    return (exponent_r << 6) | ((exponent_g << 6) << 11) | ((exponent_b << 5) << 22)


def _ktx(faces_bits: list[int], size: int = 8) -> bytes:
    header = struct.pack(
        "<13I", 0x04030201, 35898, 1, 35898, 35898, 35898, size, size, 0, 0, 6, 1, 0
    )
    body = struct.pack("<I", size * size * 4)
    for bits in faces_bits:
        body += np.full(size * size, bits, "<u4").tobytes()
    return b"\xabKTX 11\xbb\r\n\x1a\n" + header + body


def test_ktx_r11g11b10_decoding():
    # Face f holds R = 2^(f-3), G = 1, B = 0.5 (exponent bias 15).
    data = _ktx([_r11g11b10(12 + f, 15, 14) for f in range(6)])
    faces = decode_ktx_cubemap(data)
    assert faces.shape == (6, 8, 8, 3)
    for f in range(6):
        assert np.allclose(faces[f, ..., 0], 2.0 ** (f - 3))
    assert np.allclose(faces[..., 1], 1.0) and np.allclose(faces[..., 2], 0.5)
    with pytest.raises(ValueError, match="KTX"):
        decode_ktx_cubemap(b"not a ktx file at all" * 4)


def test_cubemap_faces_land_on_their_axes():
    faces = np.zeros((6, 16, 16, 3), np.float32)
    for f in range(6):
        faces[f] = f + 1
    eq = cubemap_to_equirect(faces, width=256)
    h, w = eq.shape[:2]

    def at(lon_deg, lat_deg):
        col = int((lon_deg + 180) / 360 * w)
        row = int((90 - lat_deg) / 180 * h)
        return eq[min(row, h - 1), min(col, w - 1), 0]

    assert at(90, 0) == 1  # +X: right of the centre column
    assert at(-90, 0) == 2  # -X
    assert at(0, 89) == 3  # +Y: up
    assert at(0, -89) == 4  # -Y
    assert at(0, 0) == 5  # +Z: the centre column
    assert at(179, 0) == 6  # -Z


@pytest.mark.network
def test_fetch_real_panoramas_is_idempotent(tmp_path_factory, download_cache):
    """The 34 registry panoramas (33 scenes); a second run fetches and rewrites nothing."""
    folder = tmp_path_factory.mktemp("panos")
    cache = download_cache
    records = fetch_panoramas(folder, cache=cache, progress=False)
    assert len(records) == 34
    assert len({r["scene"] for r in records}) == 33
    for r in records:
        assert r["width"] == 2 * r["height"] and r["width"] >= 512
        assert r["licence"] and r["source"] and len(r["sha256"]) == 64
    mtimes = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.exr")}
    again = fetch_panoramas(folder, cache=cache, progress=False)
    assert again == records
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("*.exr")} == mtimes
    manifest = json.loads((folder / "manifest.json").read_text())
    assert len(manifest["panoramas"]) == 34


@pytest.mark.skipif(not shutil.which("dpkg-deb"), reason="needs Debian's dpkg-deb")
def test_a_debian_package_unpacks_into_a_relative_cache(tmp_path, monkeypatch):
    """``photocal data fetch panoramas/`` gives a relative cache; dpkg-deb runs inside it."""
    pkg = tmp_path / "src"
    (pkg / "DEBIAN").mkdir(parents=True)
    (pkg / "DEBIAN" / "control").write_text(
        "Package: tiny\nVersion: 1.2-3\nArchitecture: all\nMaintainer: x <x@y.z>\nDescription: t\n"
    )
    (pkg / "usr" / "share").mkdir(parents=True)
    (pkg / "usr" / "share" / "f.txt").write_text("hello")
    cache = tmp_path / "panos" / ".downloads"
    cache.mkdir(parents=True)
    subprocess.run(
        ["dpkg-deb", "-b", str(pkg), str(cache / "tiny_1.2-3_all.deb")],
        check=True,
        capture_output=True,
    )
    monkeypatch.chdir(tmp_path)
    root, version = debian_package("panos/.downloads", "tiny")
    assert version == "1.2-3" and (root / "usr" / "share" / "f.txt").read_text() == "hello"


def test_an_interrupted_fetch_resumes_where_it_stopped(tmp_path, monkeypatch):
    from photocal.data import sources
    from photocal.data.sources import read_manifest

    decoded, stop_at = [], [2]

    def fake(cache):
        for i in range(3):

            def load(i=i):
                if len(decoded) == stop_at[0]:
                    raise KeyboardInterrupt  # as Ctrl-C while the third is decoded
                decoded.append(i)
                return np.full((16, 32, 3), 0.1 * (i + 1), np.float32)

            yield f"fake-{i}", "test:fake", "1", "CC0-1.0", f"fake/{i}.exr", load

    monkeypatch.setitem(sources.SOURCES, "fake", fake)
    monkeypatch.setitem(sources.SOURCE_FILES, "fake", [f"fake-{i}" for i in range(3)])
    with pytest.raises(KeyboardInterrupt):
        fetch_panoramas(tmp_path, sources=("fake",), progress=False)
    with pytest.raises(ValueError, match="its fetch was interrupted: rerun"):
        read_manifest(tmp_path)  # a build refuses the unfinished folder
    stop_at[0] = None
    records = fetch_panoramas(tmp_path, sources=("fake",), progress=False)
    assert decoded == [0, 1, 2]  # the two done before were not decoded again
    assert [r["file"] for r in read_manifest(tmp_path)] == [r["file"] for r in records]
    assert len(records) == 3
