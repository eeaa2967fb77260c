"""Files and folders written whole or not at all."""

import os

import pytest

from inaf_batch.io.atomic import atomic_path, staged_output, temporary_name, write_bytes, write_text


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_file_appears_whole_under_its_name_and_nothing_else_stays(tmp_path):
    path = tmp_path / "metrics.json"
    with atomic_path(path) as tmp:
        assert tmp == temporary_name(path) and tmp.name == f".metrics.tmp-{os.getpid()}.json"  # the suffix kept
        tmp.write_text("{}")
        assert not path.exists()  # not before the block ends
    assert path.read_text() == "{}" and _leftovers(tmp_path) == []
    write_text(path, "new")
    write_bytes(tmp_path / "best.pt", b"\x00\x01", durable=True)
    assert path.read_text() == "new" and (tmp_path / "best.pt").read_bytes() == b"\x00\x01"


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "trajectory.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("the writer failed")
    assert path.read_text() == "old" and _leftovers(tmp_path) == []
    with pytest.raises(FileNotFoundError, match="nothing was written"):
        with atomic_path(path):
            pass
    assert path.read_text() == "old"


def test_a_staged_folder_replaces_an_old_one_only_when_asked(tmp_path):
    final = tmp_path / "bag2"
    with staged_output(final, overwrite=False) as staged:
        staged.mkdir()
        (staged / "metadata.yaml").write_text("first")
    assert (final / "metadata.yaml").read_text() == "first"
    with pytest.raises(FileExistsError):
        with staged_output(final, overwrite=False):
            pass
    with staged_output(final, overwrite=True) as staged:
        staged.mkdir()
        (staged / "metadata.yaml").write_text("second")
    assert (final / "metadata.yaml").read_text() == "second" and _leftovers(tmp_path) == []
    with pytest.raises(RuntimeError):
        with staged_output(final, overwrite=True) as staged:
            staged.mkdir()
            raise RuntimeError("the writer failed")
    assert (final / "metadata.yaml").read_text() == "second" and _leftovers(tmp_path) == []
