"""`navgpt2 evaluate --check-submission` through the real CLI: every problem kind, each one line on stdout naming
its record, one summary line on stderr, exit 2; a valid file exits 0. Scan 'line': a - b - c - d (0, 1, 3, 6 m)."""

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.r2r.datadir import DataDir
from tests.conftest import LINE_EDGES, LINE_NODES, real_data, write_scan

VALID = [
    {"instr_id": "7_0", "trajectory": [["a", 0.0, 0.0], ["b", 0.5, 0.0], ["b", 1.0, -0.2], ["c", 1.0, 0.0]]},
    {"instr_id": "7_1", "trajectory": [["a", 0.0, 0.0]]},
    {"instr_id": "8_0", "trajectory": [["d", 3.14, 0.0], ["c", 3.14, 0.1]]},
]


@pytest.fixture
def data(tmp_path) -> Path:
    """Split 'test' in the R2R test format: only the start viewpoint of each path."""
    root = tmp_path / "data"
    write_scan(root, "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    records = [
        {"scan": "line", "path_id": 7, "path": ["a"], "heading": 0.0, "instructions": ["go to the end", "walk on"]},
        {"scan": "line", "path_id": 8, "path": ["d"], "heading": 3.14, "instructions": ["turn around"]},
    ]
    (root / "annotations").mkdir()
    (root / "annotations" / "R2R_test.json").write_text(json.dumps(records))
    return root


def _check(data: Path, tmp_path: Path, content, *extra):
    path = tmp_path / "submission.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    r = CliRunner().invoke(
        app, ["evaluate", "--check-submission", str(path), "--split", "test", "--data-dir", str(data), *extra]
    )
    assert "Traceback" not in r.output
    return r, path


def _problems(r, path: Path) -> list[str]:
    """The problem lines on stdout, each `FILE: record R: ...`; the exit code and the summary line checked."""
    assert r.exit_code == 2, r.output
    lines = r.stdout.strip().splitlines()
    assert all(line.startswith(f"{path}: record ") for line in lines), lines
    summary = r.stderr.strip().splitlines()
    assert len(summary) == 1 and f"{len(lines)} problem" in summary[0] and "not a valid submission" in summary[0]
    assert summary[0].endswith(lines[0].removeprefix(f"{path}: "))  # the first problem repeated in the summary
    return [line.removeprefix(f"{path}: ") for line in lines]


def _edit(record: int, trajectory) -> list:
    out = json.loads(json.dumps(VALID))
    out[record]["trajectory"] = trajectory
    return out


def test_a_valid_submission_exits_0(data, tmp_path):
    r, path = _check(data, tmp_path, VALID)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == f"{path}: a valid submission for split 'test': 3 episodes, each once, on the graph"


@pytest.mark.parametrize(
    "submission, problem",
    [
        (VALID[:2], "record 8_0: missing: no entry for this episode of the split"),
        (VALID + [VALID[1]], "record 3 (instr_id 7_1): field 'instr_id': duplicate instr_id (also at record 1)"),
        (_edit(1, [["b", 0.0, 0.0]]), "record 1 (instr_id 7_1): field 'trajectory[0]': starts at b, the episode starts at a"),
        (_edit(0, [["a", 0, 0], ["c", 0, 0], ["d", 0, 0]]), "record 0 (instr_id 7_0): field 'trajectory[1]': move a -> c is not an edge of scan line (a teleport)"),
        (_edit(2, [["d", 0, 0], ["x", 0, 0]]), "record 2 (instr_id 8_0): field 'trajectory[1]': viewpoint x is not in scan line"),
        (_edit(2, [["d", 0, 0], ["zz", 0, 0]]), "record 2 (instr_id 8_0): field 'trajectory[1]': viewpoint zz is not in scan line"),
        (_edit(1, ["a"]), "record 1 (instr_id 7_1): field 'trajectory[0]': expected [viewpoint, heading, elevation] (the leaderboard layout), got a"),
        (_edit(1, [["a", "north", 0]]), "record 1 (instr_id 7_1): field 'trajectory[0]': heading 'north' is not a number"),
        (_edit(1, []), "record 1 (instr_id 7_1): field 'trajectory': expected a non-empty list of [viewpoint, heading, elevation]"),
        (VALID + [{"instr_id": "9_0", "trajectory": [["a", 0, 0]]}], "record 3 (instr_id 9_0): field 'instr_id': unknown instr_id (not an episode of the split)"),
        ([*VALID[:2], {"instr_id": 80, "trajectory": [["d", 0, 0]]}], ["record 2: field 'instr_id': expected a string such as '7_0', got 80", "record 8_0: missing: no entry for this episode of the split"]),
        ([*VALID, ["7_0", []]], "record 3: expected an object with 'instr_id' and 'trajectory'"),
        ([*VALID[:2], {"instr_id": "8_0"}], "record 2 (instr_id 8_0): field 'trajectory': missing field"),
    ],
)  # fmt: skip
def test_each_problem_is_one_line_naming_its_record(data, tmp_path, submission, problem):
    r, path = _check(data, tmp_path, submission)
    assert _problems(r, path) == (problem if isinstance(problem, list) else [problem])


def test_nan_and_infinity_are_problems_of_their_record_not_an_unreadable_file(data, tmp_path):
    text = json.dumps(_edit(0, [["a", math.nan, 0.0], ["b", math.nan, math.inf], ["c", 0.0, 0.0]]))
    assert "NaN" in text and "Infinity" in text  # what json.dump writes for a float NaN
    r, path = _check(data, tmp_path, text)
    assert _problems(r, path) == [
        "record 0 (instr_id 7_0): field 'trajectory[0]': heading nan is not a finite number (2 steps like this)",
        "record 0 (instr_id 7_0): field 'trajectory[1]': elevation inf is not a finite number",
    ]


def test_a_repeated_key_is_a_problem_of_its_record(data, tmp_path):
    text = json.dumps(VALID[:2])[:-1] + ', {"instr_id": "8_0", "instr_id": "8_0", "trajectory": [["d", 0, 0]]}]'
    r, path = _check(data, tmp_path, text)
    assert _problems(r, path) == [
        "record 2 (instr_id 8_0): field 'instr_id': appears twice in one object (a reader keeps one)"
    ]


def test_every_problem_of_a_file_is_listed_in_file_order_then_the_missing(data, tmp_path):
    bad = [
        {"instr_id": "7_0", "trajectory": [["b", 0, 0], ["d", math.nan, 0]]},  # wrong start, teleport, NaN
        {"instr_id": "7_0", "trajectory": [["a", 0, 0]]},  # duplicate
    ]
    r, path = _check(data, tmp_path, json.dumps(bad))
    assert _problems(r, path) == [
        "record 0 (instr_id 7_0): field 'trajectory[1]': heading nan is not a finite number",
        "record 0 (instr_id 7_0): field 'trajectory[0]': starts at b, the episode starts at a",
        "record 0 (instr_id 7_0): field 'trajectory[1]': move b -> d is not an edge of scan line (a teleport)",
        "record 1 (instr_id 7_0): field 'instr_id': duplicate instr_id (also at record 0)",
        "record 7_1: missing: no entry for this episode of the split",
        "record 8_0: missing: no entry for this episode of the split",
    ]
    assert "6 problems" in r.stderr


@pytest.mark.parametrize(
    "content, needle",
    [({"7_0": [["a", 0, 0]]}, "expected a JSON array"), ('[{"instr_id": "7_0",', "invalid JSON"), ("", "invalid JSON")],
)
def test_an_unreadable_file_is_one_line(data, tmp_path, content, needle):
    r, path = _check(data, tmp_path, content)
    assert r.exit_code == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and needle in lines[0], r.stderr


def test_scoring_options_are_refused_beside_it(data, tmp_path):
    r, _ = _check(data, tmp_path, VALID, "--allow-partial")
    assert r.exit_code == 2 and "error: --allow-partial: does not go with --check-submission" in r.stderr


@pytest.mark.realdata
def test_real_test_split_staying_at_every_start_is_valid_and_a_teleport_is_not(tmp_path):
    root = real_data("R2R")
    records = json.loads((root / "annotations" / "R2R_test.json").read_text())
    sub = [
        {"instr_id": f"{r['path_id']}_{k}", "trajectory": [[r["path"][0], r["heading"], 0.0]]}
        for r in records
        for k in range(len(r["instructions"]))
    ]
    r, path = _check(root, tmp_path, sub)
    assert r.exit_code == 0, r.output
    assert f"{len(sub)} episodes" in r.stdout
    g, start = DataDir(root).graph(records[0]["scan"]), records[0]["path"][0]
    far = next(v for v in g.viewpoints if v != start and not g.is_adjacent(start, v))
    sub[0]["trajectory"].append([far, 0.0, 0.0])
    r, path = _check(root, tmp_path, sub)
    lines = _problems(r, path)
    assert lines == [
        f"record 0 (instr_id {sub[0]['instr_id']}): field 'trajectory[1]': move {start} -> {far} is not an edge of scan {g.scan} (a teleport)"
    ]
