"""`navgpt2 evaluate --predictions` end to end, through the real CLI, on a hand-made data dir and on R2R."""

import json

import pytest
from typer.testing import CliRunner

from cli import app
from tests.conftest import real_data

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


GT = [
    {"instr_id": "7_0", "trajectory": [["a", 0, 0], ["b", 0, 0], ["c", 0, 0], ["d", 0, 0]]},
    {"instr_id": "7_1", "trajectory": ["a", "b", "c"]},
    {"instr_id": "8_0", "trajectory": [["d"], ["c"]]},
]


def test_scores_all_three_layouts(line_dir, tmp_path):
    preds = _write(tmp_path / "p.json", GT)
    out = tmp_path / "m.json"
    r = _run("evaluate", "--predictions", preds, "--split", "val", "--data-dir", line_dir, "--output", out)
    assert r.exit_code == 0, r.output
    report = json.loads(out.read_text())
    assert report["episodes"] == 3
    assert report["per_episode"]["7_0"]["SPL"] == 1.0
    assert report["per_episode"]["7_1"]["SR"] == 0.0  # stopped 3.0 m short: strict threshold
    assert report["per_episode"]["8_0"]["TL"] == pytest.approx(3.0)
    assert report["metrics"]["SR"] == pytest.approx(200 / 3)
    assert "SPL" in r.output


@pytest.mark.parametrize(
    "preds, needle",
    [
        ({"7_0": []}, "JSON array"),
        ([{"instr_id": "9_0", "trajectory": ["a"]}], "unknown instr_id"),
        (GT + [GT[0]], "duplicate instr_id"),
        (GT[:2], "no prediction"),
        ([GT[0], GT[1], {"instr_id": "8_0", "trajectory": ["c", "d"]}], "starts at c"),
        ([GT[0], GT[1], {"instr_id": "8_0", "trajectory": ["d", "b"]}], "not an edge"),
        ([GT[0], GT[1], {"instr_id": "8_0", "trajectory": []}], "non-empty"),
        ([GT[0], GT[1], {"instr_id": "8_0", "trajectory": [[1, 2]]}], "expected a viewpoint id"),
        ([GT[0], GT[1], {"instr_id": "8_0"}], "'instr_id' and 'trajectory'"),
    ],
)
def test_bad_predictions_exit_2_with_one_line(line_dir, tmp_path, preds, needle):
    path = _write(tmp_path / "p.json", preds)
    out = tmp_path / "m.json"
    r = _run("evaluate", "--predictions", path, "--split", "val", "--data-dir", line_dir, "--output", out)
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0], r.stderr
    assert "Traceback" not in r.output and not out.exists()


def test_allow_partial_scores_present_episodes(line_dir, tmp_path):
    path = _write(tmp_path / "p.json", GT[:2])
    r = _run("evaluate", "--predictions", path, "--split", "val", "--data-dir", line_dir, "--allow-partial")
    assert r.exit_code == 0 and "1 episodes had no prediction" in r.output


def test_unknown_split(line_dir, tmp_path):
    r = _run("evaluate", "--predictions", _write(tmp_path / "p.json", GT), "--split", "nope", "--data-dir", line_dir)
    assert r.exit_code == 2 and "unknown split 'nope'" in r.stderr and "val" in r.stderr


@pytest.mark.realdata
def test_ground_truth_on_real_val_unseen_is_perfect(tmp_path):
    root = real_data("R2R")
    records = json.loads((root / "annotations" / "R2R_val_unseen.json").read_text())
    preds = [
        {"instr_id": f"{r['path_id']}_{k}", "trajectory": [[v, 0.0, 0.0] for v in r["path"]]}
        for r in records
        for k in range(len(r["instructions"]))
    ]
    out = tmp_path / "m.json"
    r = _run(
        "evaluate",
        "--predictions",
        _write(tmp_path / "p.json", preds),
        "--split",
        "val_unseen",
        "--data-dir",
        root,
        "--output",
        out,
    )
    assert r.exit_code == 0, r.output
    m = json.loads(out.read_text())
    assert m["episodes"] == 2349
    assert m["metrics"]["SR"] == m["metrics"]["SPL"] == m["metrics"]["nDTW"] == 100.0
    assert m["metrics"]["NE"] == 0.0


@pytest.mark.realdata
def test_candidates_command_on_a_real_scan(tmp_path):
    root = real_data("R2R")
    out = tmp_path / "c.json"
    r = _run("candidates", "--data-dir", root, "--scan", "17DRP5sb8fy", "--output", out)
    assert r.exit_code == 0, r.output
    cands = json.loads(out.read_text())
    assert len(cands) == 44 and sum(map(len, cands.values())) == 166
    first = next(iter(cands.values()))[0]
    assert set(first) == {"viewpoint", "view_index", "heading", "elevation", "distance"}
