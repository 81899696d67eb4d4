"""`atomic_write_bytes` replaces only regular files; `check_output_file` refuses an output that is an input."""

from __future__ import annotations

import os

import pytest

from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes, check_output_file


def test_a_regular_file_is_replaced(tmp_path):
    atomic_write_bytes(tmp_path / "a.json", b"1")
    atomic_write_bytes(tmp_path / "a.json", b"2")
    assert (tmp_path / "a.json").read_bytes() == b"2" and sorted(os.listdir(tmp_path)) == ["a.json"]


def test_a_symlink_is_refused_and_kept(tmp_path):
    (tmp_path / "target").write_bytes(b"keep")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    with pytest.raises(InputError, match="link: is a symlink"):
        atomic_write_bytes(tmp_path / "link", b"new")
    assert (tmp_path / "link").is_symlink() and (tmp_path / "target").read_bytes() == b"keep"


def test_a_fifo_is_refused_and_kept(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(InputError, match="fifo: exists and is not a regular file"):
        atomic_write_bytes(tmp_path / "fifo", b"new")
    assert not (tmp_path / "fifo").is_file() and sorted(os.listdir(tmp_path)) == ["fifo"]


def test_a_device_is_refused():
    with pytest.raises(InputError, match="/dev/null: exists and is not a regular file"):
        check_output_file("/dev/null")


def test_an_input_is_refused(tmp_path):
    (tmp_path / "in.json").write_text("[]")
    os.link(tmp_path / "in.json", tmp_path / "hard.json")
    for out in ("in.json", "./in.json", "hard.json"):
        with pytest.raises(InputError, match="is the input"):
            check_output_file(tmp_path / out, [None, tmp_path / "in.json"])
    with pytest.raises(InputError, match="inside the input directory"):
        check_output_file(tmp_path / "d" / "x.json", (), [tmp_path / "d"])
    check_output_file(tmp_path / "out.json", [tmp_path / "in.json"], [tmp_path / "d"])
