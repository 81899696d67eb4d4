import json

import pytest

from pipeline.common.errors import InputError
from pipeline.r2r.datadir import DataDir
from tests.conftest import real_data

GOOD = {
    "distance": 6.0,
    "scan": "line",
    "path_id": 7,
    "path": ["a", "b", "c", "d"],
    "heading": 0.0,
    "instructions": ["go", "walk"],
}


def test_one_episode_per_instruction(line_dir):
    eps = DataDir(line_dir).episodes("val")
    assert [e.instr_id for e in eps] == ["7_0", "7_1", "8_0"]
    assert eps[0].path == ("a", "b", "c", "d") and eps[0].goal == "d" and eps[2].heading_rad == 3.14


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"path": None}, "field 'path'"),
        ({"instructions": None}, "field 'instructions'"),
        ({"instructions": ["ok", "  "]}, "field 'instructions[1]'"),
        ({"scan": "nowhere"}, "unknown scan 'nowhere'"),
        ({"path": ["a", "b", "zz"]}, "zz is not in scan line"),
        ({"path": ["a", "b", "c", "d", "x"]}, "x is excluded"),
        ({"path": ["a", "c"]}, "a -> c is not an edge"),
        ({"heading": "north"}, "field 'heading'"),
    ],
)
def test_bad_records(line_dir, change, needle):
    rec = dict(GOOD)
    for k, v in change.items():
        if v is None:
            rec.pop(k)
        else:
            rec[k] = v
    path = line_dir / "annotations" / "R2R_bad.json"
    path.write_text(json.dumps([rec]))
    with pytest.raises(InputError) as e:
        DataDir(line_dir).episodes("bad")
    assert needle in str(e.value) and str(path) in str(e.value)


def test_duplicate_path_ids_and_non_utf8(line_dir):
    path = line_dir / "annotations" / "R2R_bad.json"
    path.write_text(json.dumps([GOOD, GOOD]))
    with pytest.raises(InputError, match="duplicate path_id"):
        DataDir(line_dir).episodes("bad")
    path.write_bytes(json.dumps([GOOD]).replace("walk", "w\xe9lk").encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8"):
        DataDir(line_dir).episodes("bad")


@pytest.mark.realdata
def test_real_r2r_splits():
    data = DataDir(real_data("R2R"))
    counts = {s: len(data.episodes(s)) for s in ("train", "val_seen", "val_unseen", "test")}
    assert counts == {"train": 14039, "val_seen": 1021, "val_unseen": 2349, "test": 4173}
    assert "757_3" in {e.instr_id for e in data.episodes("val_seen")}
