"""`reason --out` file names: an `instr_id` from the data never leaves `--out` nor makes folders."""

from __future__ import annotations

import pytest

from pipeline.common.filenames import safe_stem
from pipeline.r2r.annotations import Episode
from pipeline.r2r.datadir import DataDir
from policy.reason import ReasonReport
from policy.reason_pages import write_outputs


@pytest.mark.parametrize("name", ["7_0", "val-12_3", "a.b_0"])
def test_a_plain_instr_id_is_its_own_name(name):
    assert safe_stem(name) == name


@pytest.mark.parametrize("name", ["../../escape_0", "a/b_0", "..", ".hidden", "", "c:\\x", "é_0", "x" * 101, "a\0b"])
def test_an_unsafe_instr_id_becomes_one_plain_name(name):
    stem = safe_stem(name)
    assert stem and not stem.startswith(".") and len(stem) <= 111
    assert all(c.isascii() and (c.isalnum() or c in "_.-") for c in stem), stem


def test_names_differing_in_unsafe_characters_stay_distinct():
    names = ["a/b_0", "a\\b_0", "a:b_0", "a_b_0", "a b_0"]
    assert len({safe_stem(n) for n in names}) == len(names)


def test_pages_stay_inside_out(line_dir, tmp_path):
    out = tmp_path / "deep" / "er" / "out"
    eps = [
        ("val", Episode(f"{pid}_0", pid, "line", ("a", "b"), 0.0, "walk.", 1.0)) for pid in ("../../escape", "a/b", "7")
    ]
    preds = [{"instr_id": ep.instr_id, "trajectory": [["a", 0, 0], ["b", 0, 0]]} for _, ep in eps]
    files = write_outputs(out, ReasonReport([], {}), eps, preds, DataDir(line_dir), source=None)
    assert all(f.parent == out and f.is_file() for f in files)
    assert sorted(p for p in (tmp_path / "deep").rglob("*") if p.is_file()) == sorted(files)
    assert not [p for p in out.iterdir() if p.is_dir()]
    assert {"7_0.html", "7_0_map.png"} <= {f.name for f in files}
