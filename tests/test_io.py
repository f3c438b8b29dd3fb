"""Atomic writes: files, directories, the kept previous version, stale temporaries."""
import json

import pytest

from torchrl_hdt.io import atomic_path, read_json, remove_stale, write_json, write_text


def test_json_written_atomically(tmp_path):
    write_json(tmp_path / "x.json", {"a": 1})
    write_json(tmp_path / "x.json", {"a": 2})
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "x.txt"
    write_text(path, "old")
    with pytest.raises(OSError, match="disk full"):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise OSError("disk full")
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.txt"]


def test_directories_and_the_previous_version(tmp_path):
    with atomic_path(tmp_path / "part") as tmp:
        (tmp / "sub").mkdir(parents=True)
        (tmp / "sub" / "a").write_text("1")
    assert (tmp_path / "part" / "sub" / "a").read_text() == "1"
    write_text(tmp_path / "c.pt", "v1")
    with atomic_path(tmp_path / "c.pt", previous=tmp_path / "c.prev.pt") as tmp:
        tmp.write_text("v2")
    assert (tmp_path / "c.pt").read_text() == "v2" and (tmp_path / "c.prev.pt").read_text() == "v1"


def test_remove_stale(tmp_path):
    (tmp_path / ".c.pt.tmp-123").write_text("left by a killed process")
    (tmp_path / "..c.pt.tmp-123.stage-9").mkdir()  # a writer staging inside the temporary
    (tmp_path / ".other.tmp-1").write_text("another file's")
    remove_stale(tmp_path, "c.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.tmp-1"]
    remove_stale(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_read_json_names_the_damaged_file_and_the_remedy(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"x.json is damaged .*; rerun it"):
        read_json(tmp_path / "x.json", "rerun it")
    (tmp_path / "x.json").write_text("[1]")
    with pytest.raises(ValueError, match="not a JSON object"):
        read_json(tmp_path / "x.json", "rerun it")
