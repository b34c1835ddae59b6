import pytest

from photocal.apps.meshes import FETCHED, PRIMITIVES, available_meshes, fetch_meshes, load_mesh

pytest.importorskip("trimesh")


@pytest.mark.network
def test_fetch_scanned_meshes_from_debian(tmp_path, monkeypatch, download_cache):
    cache = download_cache
    dest = fetch_meshes(tmp_path / "meshes", cache=cache, progress=False)
    monkeypatch.setenv("PHOTOCAL_MESHES", str(dest))
    # what the service offers is what load_mesh can load: every fetched one
    assert available_meshes() == [*PRIMITIVES, *FETCHED]
    for name in FETCHED:
        m = load_mesh(name, height=1.0)
        assert len(m.faces) > 500, name
        assert m.bounds[0][1] == pytest.approx(0.0, abs=1e-9)
        assert m.bounds[1][1] == pytest.approx(1.0)
    # The bunny stands on its feet: its largest horizontal extent is below its height's 1.3x.
    bunny = load_mesh("bunny", height=1.0)
    assert max(bunny.extents[0], bunny.extents[2]) < 1.3
    before = (dest / "bunny.off").stat().st_mtime_ns
    fetch_meshes(dest, cache=cache, progress=False)  # idempotent: nothing fetched again
    assert (dest / "bunny.off").stat().st_mtime_ns == before


def test_unfetched_named_mesh_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("PHOTOCAL_MESHES", str(tmp_path))
    assert available_meshes() == list(PRIMITIVES)
    with pytest.raises(ValueError, match="photocal meshes fetch"):
        load_mesh("cow")


def test_mesh_files_and_bad_ones(tmp_path):
    import trimesh

    box = trimesh.creation.box((2.0, 1.0, 3.0))  # 1 m tall in Y, 3 m in Z
    box.export(tmp_path / "box.obj")
    m = load_mesh(str(tmp_path / "box.obj"))
    assert m.extents == pytest.approx([2.0, 1.0, 3.0])  # files keep their size
    mz = load_mesh(str(tmp_path / "box.obj"), up="z")
    assert mz.extents == pytest.approx([2.0, 3.0, 1.0])  # Z was up: now 3 m tall
    (tmp_path / "junk.ply").write_text("not a mesh")
    with pytest.raises(ValueError, match="junk.ply"):
        load_mesh(str(tmp_path / "junk.ply"))
    with pytest.raises(ValueError, match="no such mesh"):
        load_mesh(str(tmp_path / "missing.obj"))
