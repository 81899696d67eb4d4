"""`replace_dir` replaces only its own earlier output, whole; `check_out_dir` refuses everything else."""

from __future__ import annotations

import os

import pytest

from pipeline.common.errors import InputError
from pipeline.vlm.backbone_dir import check_out_dir, replace_dir


def _writer(text: str):
    def write(tmp):
        (tmp / "marker.json").write_text(text)

    return write


def test_replaces_an_earlier_output_whole(tmp_path):
    out = tmp_path / "bb"
    replace_dir(out, _writer("1"), "marker.json")
    (out / "stale.bin").write_text("from the first run")
    replace_dir(out, _writer("2"), "marker.json")
    assert sorted(p.name for p in out.iterdir()) == ["marker.json"]
    assert (out / "marker.json").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bb"]  # no temp dir, no .bb.old


def test_an_empty_directory_is_filled(tmp_path):
    (tmp_path / "bb").mkdir()
    replace_dir(tmp_path / "bb", _writer("1"), "marker.json")
    assert (tmp_path / "bb" / "marker.json").read_text() == "1"


def test_a_foreign_directory_is_kept(tmp_path):
    out = tmp_path / "bb"
    out.mkdir()
    (out / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="non-empty directory without marker.json"):
        replace_dir(out, _writer("1"), "marker.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bb"]
    assert (out / "notes.txt").read_text() == "x"


def test_a_directory_changed_while_writing_is_kept(tmp_path):
    """The target is checked again just before the swap."""
    out = tmp_path / "bb"

    def write(tmp):
        out.mkdir()
        (out / "notes.txt").write_text("x")
        (tmp / "marker.json").write_text("1")

    with pytest.raises(InputError, match="without marker.json"):
        replace_dir(out, write, "marker.json")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bb"]


@pytest.mark.parametrize("kind", ["file", "symlink"])
def test_a_non_directory_is_refused(tmp_path, kind):
    target = tmp_path / "real"
    target.mkdir()
    (target / "marker.json").write_text("1")
    out = tmp_path / "bb"
    out.write_text("x") if kind == "file" else os.symlink(target, out)
    with pytest.raises(InputError, match="not a directory"):
        replace_dir(out, _writer("2"), "marker.json")
    assert (target / "marker.json").read_text() == "1"


@pytest.mark.parametrize("rel", [".", "sub", ".."])
def test_an_output_overlapping_an_input_is_refused(tmp_path, rel):
    data = tmp_path / "a" / "data"
    data.mkdir(parents=True)
    with pytest.raises(InputError, match="overlaps the input"):
        check_out_dir(data / rel, "marker.json", [None, data])
