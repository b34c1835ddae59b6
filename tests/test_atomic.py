import pytest

from photocal.atomic import atomic_path, write_atomic


def test_a_finished_block_replaces_the_file_whole(tmp_path):
    target = tmp_path / "sub" / "model.bin"
    write_atomic(target, b"old")
    with atomic_path(target) as partial:
        partial.write_bytes(b"new")
        assert target.read_bytes() == b"old"  # nothing under the name changes until the end
    assert target.read_bytes() == b"new"
    assert [p.name for p in target.parent.iterdir()] == ["model.bin"]


def test_a_failed_block_leaves_the_old_file_and_no_partial_one(tmp_path):
    target = tmp_path / "model.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="killed"), atomic_path(target) as partial:
        partial.write_bytes(b"half")
        raise RuntimeError("killed")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["model.bin"]
