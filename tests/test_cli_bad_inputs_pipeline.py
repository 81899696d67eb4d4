"""A corpus of bad inputs, each run through the real CLI: exit code 2, one line on stderr naming the file, no
traceback, and nothing written. Reader-side store cases (no command reads a store yet) use the Python API.

Every case builds its own inputs in `tmp_path`; `Case.output` is the file the command would have written, which
must not appear. A case may instead leave `Case.store` behind: an extraction that fails inside a unit keeps its
store in the pending state, and a reader must refuse it.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from conftest import (
    LINE_EDGES,
    LINE_NODES,
    lavis_state_dict,
    write_feature_world,
    write_lavis_checkpoint,
    write_scan,
    write_skyboxes,
)
from typer.testing import CliRunner

from cli import app
from pipeline.common.errors import InputError
from pipeline.store.latents import LatentStore


class Case(NamedTuple):
    args: list[str]  # CLI arguments
    bad: str  # the file (or option) the message must name
    keyword: str  # regex the message must match (what was wrong)
    output: Path  # the output the command would write; must stay absent
    store: Path | None = None  # a pending store the failed extraction may leave, which readers must refuse


class Registry:
    """Named bad-input cases (shared with test_cli_bad_inputs_policy.py); `params()` feeds pytest.mark.parametrize,
    with a strict xfail where a case declares one."""

    def __init__(self) -> None:
        self.cases: dict[str, Callable[..., Case]] = {}
        self.xfail: dict[str, str] = {}

    def case(self, name: str, xfail: str | None = None):
        def register(fn):
            self.cases[name] = fn
            if xfail:
                self.xfail[name] = xfail
            return fn

        return register

    def params(self) -> list:
        return [
            pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=self.xfail[n])) if n in self.xfail else n
            for n in self.cases
        ]


CASES = Registry()
case = CASES.case


# ---------------------------------------------------------------- worlds


GT = [
    {"instr_id": "7_0", "trajectory": [["a", 0, 0], ["b", 0, 0], ["c", 0, 0], ["d", 0, 0]]},
    {"instr_id": "7_1", "trajectory": ["a", "b", "c"]},
    {"instr_id": "8_0", "trajectory": [["d"], ["c"]]},
]
EPISODES = [
    {
        "distance": 6.0,
        "scan": "line",
        "path_id": 7,
        "path": ["a", "b", "c", "d"],
        "heading": 0.0,
        "instructions": ["walk straight to the end", "go forward six metres"],
    },
    {
        "distance": 3.0,
        "scan": "line",
        "path_id": 8,
        "path": ["d", "c"],
        "heading": 3.14,
        "instructions": ["turn around"],
    },
]


def _line(root: Path) -> Path:
    """The `line_dir` world: scan 'line' a-b-c-d plus excluded 'x', split 'val'."""
    data = root / "data"
    write_scan(data, "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    (data / "annotations").mkdir()
    _dump(data / "annotations" / "R2R_val.json", EPISODES)
    return data


def _dump(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def _conn(data: Path) -> Path:
    return data / "connectivity" / "line_connectivity.json"


def _candidates(root: Path, data: Path, bad: str, keyword: str, scan: str = "line") -> Case:
    out = root / "out" / "cands.json"
    return Case(["candidates", "--data-dir", str(data), "--scan", scan, "--output", str(out)], bad, keyword, out)


def _evaluate(root: Path, data: Path, bad: str, keyword: str, preds=GT, split: str = "val") -> Case:
    p = preds if isinstance(preds, Path) else _dump(root / "preds.json", preds)
    out = root / "out" / "metrics.json"
    args = [
        "evaluate",
        "--predictions",
        str(p),
        "--split",
        split,
        "--data-dir",
        str(data),
        "--output",
        str(out),
    ]
    return Case(args, bad, keyword, out)


def _extract(
    root: Path,
    backbone: Path,
    bad: str,
    keyword: str,
    *,
    images: str | None = None,
    split: str = "train",
    extra: tuple[str, ...] = (),
    pending_ok: bool = False,
    store: Path | None = None,
) -> Case:
    store = store or root / "out" / "latents.zarr"
    args = [
        "extract",
        "--split",
        split,
        "--data-dir",
        str(root),
        "--store",
        str(store),
        "--images",
        images or str(root / "feats.h5"),
        "--backbone-path",
        str(backbone),
        *(() if any(e.startswith("dtype=") for e in extra) else ("--set", "dtype=fp32")),
        *extra,
    ]
    return Case(args, bad, keyword, store, store if pending_ok else None)


def _edit_conn(root: Path, edit: Callable[[list], None], keyword: str) -> Case:
    data = _line(root)
    rows = json.loads(_conn(data).read_text())
    edit(rows)
    _conn(data).write_text(json.dumps(rows))
    return _candidates(root, data, _conn(data).name, keyword)


def _edit_ann(root: Path, edit: Callable[[list], None], keyword: str) -> Case:
    data = _line(root)
    eps = json.loads(json.dumps(EPISODES))
    edit(eps)
    ann = _dump(data / "annotations" / "R2R_val.json", eps)
    return _evaluate(root, data, ann.name, keyword)


def _preds(root: Path, preds, keyword: str, **kw) -> Case:
    return _evaluate(root, _line(root), "preds.json", keyword, preds=preds, **kw)


# ---------------------------------------------------------------- connectivity (navgpt2 candidates)


@case("conn_invalid_json")
def _(root, bb):
    data = _line(root)
    _conn(data).write_text('[{"image_id": "a", pose: }]')
    return _candidates(root, data, _conn(data).name, "invalid JSON")


@case("conn_truncated")
def _(root, bb):
    data = _line(root)
    text = _conn(data).read_text()
    _conn(data).write_text(text[: len(text) // 2])
    return _candidates(root, data, _conn(data).name, "invalid JSON")


@case("conn_empty_file")
def _(root, bb):
    data = _line(root)
    _conn(data).write_bytes(b"")
    return _candidates(root, data, _conn(data).name, "invalid JSON")


@case("conn_not_array")
def _(root, bb):
    data = _line(root)
    _dump(_conn(data), {"a": 1})
    return _candidates(root, data, _conn(data).name, "JSON array")


@case("conn_missing_pose")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[1].pop("pose"), "field 'pose': missing")


@case("conn_missing_unobstructed")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[2].pop("unobstructed"), "field 'unobstructed': missing")


@case("conn_pose_wrong_length")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[0].update(pose=rows[0]["pose"][:12]), "pose.*expected 16 numbers")


@case("conn_pose_nan")
def _(root, bb):
    return _edit_conn(
        root, lambda rows: rows[3]["pose"].__setitem__(7, float("nan")), "NaN is not a JSON number"
    )  # strict JSON: refused as it is read


@case("conn_unobstructed_wrong_length")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[1]["unobstructed"].pop(), "unobstructed.*expected 5 booleans")


@case("conn_unobstructed_not_bool")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[1]["unobstructed"].__setitem__(0, 1), "unobstructed.*booleans")


@case("conn_duplicate_image_id")
def _(root, bb):
    return _edit_conn(root, lambda rows: rows[1].update(image_id="a"), "duplicate image_id")


@case("conn_non_utf8")
def _(root, bb):
    data = _line(root)
    _conn(data).write_bytes('[{"image_id": "caf\u00e9"}]'.encode("latin-1"))
    return _candidates(root, data, _conn(data).name, "not UTF-8")


@case("conn_unknown_scan")
def _(root, bb):
    return _candidates(root, _line(root), "ghost_connectivity.json", "unknown scan", scan="ghost")


@case("conn_not_a_data_dir")
def _(root, bb):
    (root / "empty").mkdir()
    return _candidates(root, root / "empty", "empty", "not a data dir")


# ---------------------------------------------------------------- annotations (navgpt2 evaluate)


@case("ann_invalid_json")
def _(root, bb):
    data = _line(root)
    (data / "annotations" / "R2R_val.json").write_text('[{"scan": "line",')
    return _evaluate(root, data, "R2R_val.json", "invalid JSON")


@case("ann_not_array")
def _(root, bb):
    data = _line(root)
    _dump(data / "annotations" / "R2R_val.json", {"scan": "line"})
    return _evaluate(root, data, "R2R_val.json", "JSON array")


@case("ann_missing_path")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[1].pop("path"), "field 'path': missing")


@case("ann_missing_instructions")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0].pop("instructions"), "field 'instructions': missing")


@case("ann_empty_instruction")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0]["instructions"].__setitem__(1, "   "), "instructions\\[1\\].*empty")


@case("ann_empty_instruction_list")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0].update(instructions=[]), "instructions.*non-empty")


@case("ann_unknown_scan")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[1].update(scan="ghost"), "unknown scan 'ghost'")


@case("ann_viewpoint_not_in_graph")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0]["path"].__setitem__(2, "zz"), "viewpoint zz is not in scan line")


@case("ann_excluded_viewpoint")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0]["path"].append("x"), "viewpoint x is excluded")


@case("ann_not_adjacent")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0].update(path=["a", "c", "d"]), "a -> c is not an edge")


@case("ann_duplicate_path_id")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[1].update(path_id=7), "duplicate path_id")


@case("ann_heading_not_number")
def _(root, bb):
    return _edit_ann(root, lambda eps: eps[0].update(heading="north"), "heading.*finite number")


@case("ann_non_utf8")
def _(root, bb):
    data = _line(root)
    text = json.dumps(EPISODES, ensure_ascii=False).replace("turn around", "turn around the caf\u00e9")
    (data / "annotations" / "R2R_val.json").write_bytes(text.encode("latin-1"))
    return _evaluate(root, data, "R2R_val.json", "not UTF-8")


@case("ann_is_a_fifo")  # used to say "unknown split 'val'" while listing val
def _(root, bb):
    data = _line(root)
    (data / "annotations" / "R2R_val.json").unlink()
    os.mkfifo(data / "annotations" / "R2R_val.json")
    return _evaluate(root, data, "R2R_val.json", "found a FIFO")


# ---------------------------------------------------------------- predictions (navgpt2 evaluate)


@case("pred_invalid_json")
def _(root, bb):
    data = _line(root)
    p = root / "preds.json"
    p.write_text('[{"instr_id": "7_0", "trajectory": ["a"')
    return _evaluate(root, data, "preds.json", "invalid JSON", preds=p)


@case("pred_file_missing")
def _(root, bb):
    return _evaluate(root, _line(root), "nothere.json", "not found", preds=root / "nothere.json")


@case("pred_not_a_list")
def _(root, bb):
    return _preds(root, {"7_0": ["a", "b"]}, "JSON array")


@case("pred_unknown_instr_id")
def _(root, bb):
    return _preds(root, [*GT, {"instr_id": "9_0", "trajectory": ["a"]}], "9_0.*unknown instr_id")


@case("pred_duplicate_instr_id")
def _(root, bb):
    return _preds(root, [*GT, GT[1]], "7_1.*duplicate instr_id")


@case("pred_missing_instr_id")
def _(root, bb):
    return _preds(root, GT[:2], "1 of 3 episodes have no prediction")


@case("pred_wrong_start")
def _(root, bb):
    return _preds(root, [GT[0], {"instr_id": "7_1", "trajectory": ["b", "c"]}, GT[2]], "7_1.*starts at b")


@case("pred_non_adjacent_move")
def _(root, bb):
    return _preds(root, [GT[0], {"instr_id": "7_1", "trajectory": ["a", "c"]}, GT[2]], "a -> c is not an edge")


@case("pred_viewpoint_not_in_scan")
def _(root, bb):
    return _preds(root, [GT[0], {"instr_id": "7_1", "trajectory": ["a", "zz"]}, GT[2]], "zz is not in scan")


@case("pred_empty_trajectory")
def _(root, bb):
    return _preds(root, [GT[0], {"instr_id": "7_1", "trajectory": []}, GT[2]], "trajectory.*non-empty list")


@case("pred_wrong_entry_shape")
def _(root, bb):
    return _preds(root, [GT[0], ["7_1", ["a"]], GT[2]], "record 1.*instr_id.*trajectory")


@case("pred_wrong_step_shape")
def _(root, bb):
    return _preds(root, [GT[0], {"instr_id": "7_1", "trajectory": ["a", 3.5]}, GT[2]], "trajectory\\[1\\]")


def _raw_preds(root: Path, text: str | bytes, keyword: str) -> Case:
    p = root / "preds.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return _evaluate(root, _line(root), "preds.json", keyword, preds=p)


@case("pred_nan")  # json.loads takes NaN and Infinity, which are not JSON
def _(root, bb):
    return _raw_preds(root, '[{"instr_id": "7_0", "trajectory": [["a", NaN, 0]]}]', "NaN is not a JSON number")


@case("pred_repeated_key")  # json.loads keeps the last of two equal keys without a word
def _(root, bb):
    return _raw_preds(root, '[{"instr_id": "7_0", "instr_id": "7_1", "trajectory": ["a"]}]', "duplicate key 'instr_id'")


@case("pred_nested_too_deep")  # json.loads raises RecursionError, not JSONDecodeError
def _(root, bb):
    return _raw_preds(root, "[" * 100_000 + "]" * 100_000, "nested too deeply")


@case("pred_integer_too_long")  # json.loads raises ValueError past Python's 4300-digit limit
def _(root, bb):
    return _raw_preds(root, '[{"instr_id": 1' + "0" * 5000 + ', "trajectory": []}]', "4300 digits")


@case("pred_utf16")
def _(root, bb):
    return _raw_preds(root, json.dumps(GT).encode("utf-16"), "not UTF-8")


@case("pred_is_a_fifo")  # reading a FIFO blocks forever
def _(root, bb):
    fifo = root / "preds.fifo"
    os.mkfifo(fifo)
    return _evaluate(root, _line(root), "preds.fifo", "found a FIFO", preds=fifo)


@case("pred_is_a_directory")
def _(root, bb):
    (root / "preds.d").mkdir()
    return _evaluate(root, _line(root), "preds.d", "found a directory", preds=root / "preds.d")


@case("pred_none_scored_with_allow_partial")  # used to exit 0 with a table of NaN over 0 episodes
def _(root, bb):
    c = _preds(root, [], "nothing to score")
    return c._replace(args=[*c.args, "--allow-partial"])


@case("pred_split_without_ground_truth")  # an R2R test split used to score SR 100 for staying at the start
def _(root, bb):
    data = _line(root)
    _dump(
        data / "annotations" / "R2R_test.json",
        [{k: v for k, v in EPISODES[0].items() if k != "distance"} | {"path": ["a"]}],
    )
    preds = [{"instr_id": f"7_{k}", "trajectory": ["a"]} for k in range(2)]
    return _evaluate(root, data, "R2R_test.json", "has no ground truth", preds=preds, split="test")


@case("pred_one_record_without_route")
def _(root, bb):
    data = _line(root)
    _dump(data / "annotations" / "R2R_val.json", [EPISODES[0], {**EPISODES[1], "path": ["d"]}])
    return _evaluate(root, data, "R2R_val.json", "path_id 8.*route of >= 2 viewpoints", preds=GT)


@case("cli_evaluate_blind_with_predictions")  # --blind used to be ignored without a word
def _(root, bb):
    c = _preds(root, GT, "goes with --checkpoint")
    return c._replace(args=[*c.args, "--blind"], bad="--blind")


@case("cli_evaluate_latents_with_predictions")
def _(root, bb):
    c = _preds(root, GT, "goes with --checkpoint")
    return c._replace(args=[*c.args, "--latents", "joint"], bad="--latents")


@case("cli_evaluate_device_with_predictions")
def _(root, bb):
    c = _preds(root, GT, "goes with --checkpoint")
    return c._replace(args=[*c.args, "--device", "cuda"], bad="--device")


@case("conn_is_a_fifo")
def _(root, bb):
    data = _line(root)
    _conn(data).unlink()
    os.mkfifo(_conn(data))
    return _candidates(root, data, "line_connectivity.json", "found a FIFO")


# ---------------------------------------------------------------- submissions (navgpt2 evaluate --check-submission)


def _submission(root: Path, sub, keyword: str, *extra: str) -> Case:
    """Check `sub` (a list, or raw text) against split 'val' of the line world; nothing is ever written."""
    data = _line(root)
    p = root / "sub.json"
    p.write_text(sub if isinstance(sub, str) else json.dumps(sub))
    args = ["evaluate", "--check-submission", str(p), "--split", "val", "--data-dir", str(data), *extra]
    return Case(args, "sub.json", keyword, root / "nothing-written")


SUB = [
    {"instr_id": "7_0", "trajectory": [["a", 0, 0], ["b", 0, 0], ["c", 0, 0], ["d", 0, 0]]},
    {"instr_id": "7_1", "trajectory": [["a", 0, 0], ["b", 0, 0]]},
    {"instr_id": "8_0", "trajectory": [["d", 0, 0], ["c", 0, 0]]},
]


@case("submission_not_a_list")
def _(root, bb):
    return _submission(root, {"7_0": SUB[0]["trajectory"]}, "expected a JSON array")


@case("submission_missing_id")
def _(root, bb):
    return _submission(root, SUB[:2], "1 problem, .*record 8_0: missing")


@case("submission_duplicate_id")
def _(root, bb):
    return _submission(root, [*SUB, SUB[0]], "record 3 \\(instr_id 7_0\\).*duplicate instr_id")


@case("submission_wrong_start")
def _(root, bb):
    return _submission(root, [SUB[0], {"instr_id": "7_1", "trajectory": [["b", 0, 0]]}, SUB[2]], "7_1.*starts at b")


@case("submission_teleport")
def _(root, bb):
    sub = [{"instr_id": "7_0", "trajectory": [["a", 0, 0], ["d", 0, 0]]}, *SUB[1:]]
    return _submission(root, sub, "trajectory\\[1\\].*a -> d is not an edge.*teleport")


@case("submission_nan_heading")  # strict JSON refuses NaN; a submission's NaN is reported on its record
def _(root, bb):
    return _submission(
        root, json.dumps(SUB).replace('["b", 0, 0]', '["b", NaN, 0]', 1), "7_0.*heading nan is not a finite"
    )


@case("submission_plain_viewpoint_list")  # evaluate accepts it; the leaderboard does not
def _(root, bb):
    return _submission(root, [SUB[0], {"instr_id": "7_1", "trajectory": ["a", "b"]}, SUB[2]], "leaderboard layout")


@case("submission_with_scoring_options")
def _(root, bb):
    c = _submission(root, SUB, "does not go with --check-submission", "--output", str(root / "m.json"))
    return c._replace(bad="--output", output=root / "m.json")


# ---------------------------------------------------------------- comparisons (navgpt2 compare)


def _compare(root: Path, sources: list[Path], keyword: str, bad: str, *extra: str, split: str = "val") -> Case:
    data = root / "data" if (root / "data").exists() else _line(root)
    out = root / "cmp"
    args = ["compare", *map(str, sources), "--split", split, "--data-dir", str(data), "--out", str(out), *extra]
    return Case(args, bad, keyword, out / "compare.json")


@case("compare_one_source")
def _(root, bb):
    return _compare(root, [_dump(root / "a.json", GT)], "at least two", "SOURCES")


@case("compare_source_missing")
def _(root, bb):
    return _compare(root, [_dump(root / "a.json", GT), root / "ghost.json"], "not found", "ghost.json")


@case("compare_dir_without_predictions")
def _(root, bb):
    (root / "runs" / "seed0").mkdir(parents=True)
    return _compare(root, [_dump(root / "a.json", GT), root / "runs"], "no val_predictions.json", "runs")


@case("compare_run_without_predictions")  # a trained run not yet evaluated on the split
def _(root, bb):
    (root / "runs" / "seed0").mkdir(parents=True)
    (root / "runs" / "seed0" / "best.safetensors").write_bytes(b"")
    return _compare(root, [_dump(root / "a.json", GT), root / "runs"], "evaluate --checkpoint", "seed0")


@case("compare_bad_predictions")
def _(root, bb):
    bad = _dump(root / "b.json", [GT[0], {"instr_id": "7_1", "trajectory": ["b"]}, GT[2]])
    return _compare(root, [_dump(root / "a.json", GT), bad], "7_1.*starts at b", "b.json")


@case("compare_bad_metrics_history")
def _(root, bb):
    run = root / "run"
    _dump(run / "val_predictions.json", GT)
    (run / "metrics.jsonl").write_text('{"iteration": 50, "splits": {"val_seen": {"SR": 1}}}\nnot json\n')
    return _compare(
        root, [_dump(root / "a.json", GT), run], "line 2.*iteration", "metrics.jsonl", "--select-split", "val_seen"
    )


@case("compare_split_without_ground_truth")
def _(root, bb):
    data = _line(root)
    _dump(data / "annotations" / "R2R_test.json", [{**EPISODES[0], "path": ["a"]}])
    preds = _dump(root / "a.json", [{"instr_id": f"7_{k}", "trajectory": ["a"]} for k in range(2)])
    return _compare(root, [preds, preds], "has no ground truth", "R2R_test.json", split="test")


@case("compare_resamples_too_few")
def _(root, bb):
    a = _dump(root / "a.json", GT)
    return _compare(root, [a, a], "int >= 100, got 10", "--resamples", "--resamples", "10")


@case("compare_resamples_too_many")  # the replicates are held in memory
def _(root, bb):
    a = _dump(root / "a.json", GT)
    return _compare(root, [a, a], "at most 1,000,000", "--resamples", "--resamples", "2000000")


@case("compare_out_foreign_dir")
def _(root, bb):
    _dump(root / "cmp" / "mine.txt", "keep")
    a = _dump(root / "a.json", GT)
    return _compare(root, [a, a], "without compare.json", "cmp")


@case("compare_out_is_the_data_dir")
def _(root, bb):
    a = _dump(root / "a.json", GT)
    c = _compare(root, [a, a], "overlaps the input", "data")
    return c._replace(args=[*c.args[:-1], str(root / "data")], output=root / "data" / "compare.json")


# ---------------------------------------------------------------- CLI options


@case("cli_evaluate_unknown_split")
def _(root, bb):
    return _evaluate(root, _line(root), "R2R_nosuch.json", "unknown split 'nosuch'", split="nosuch")


@case("cli_extract_unknown_split")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "R2R_nosuch.json", "unknown split 'nosuch'", split="nosuch")


@case("cli_batch_size_zero")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set batch_size", "positive int, got 0", extra=("--set", "batch_size=0"))


@case("cli_batch_size_negative")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set batch_size", "positive int, got -4", extra=("--set", "batch_size=-4"))


@case("cli_workers_negative")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set workers", ">= 0", extra=("--set", "workers=-1"))


@case("cli_workers_past_the_cores")  # a LocalCluster of that many processes would take the machine down
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set workers", "at most", extra=("--set", "workers=100000"))


@case("cli_device_cuda_without_a_gpu")  # used to end in a traceback from torch
def _(root, bb):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    write_feature_world(root)
    return _extract(root, bb, "--set device", "no CUDA device", extra=("--set", "device=cuda"))


@case("cli_backbone_path_not_a_backbone")  # used to extract with the shipped tiny backbone, exit 0
def _(root, bb):
    write_feature_world(root)
    c = _extract(root, bb, "nothere", "not a backbone directory")
    i = c.args.index("--backbone-path")
    return c._replace(args=[*c.args[: i + 1], str(root / "nothere"), *c.args[i + 2 :]])


@case("cli_extract_set_split_beside_the_option")  # --split used to win over --set split without a word
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set split", "is the option --split", extra=("--set", "split=val"))


@case("cli_dtype_unknown")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "--set dtype", "bf16, fp32", extra=("--set", "dtype=fp8"))


@case("cli_align_weight_negative")
def _(root, bb):
    out = root / "out" / "tiny"
    return Case(["pretrain-tiny", "--out", str(out), "--align-weight", "-1"], "--align-weight", ">= 0", out)


@case("cli_pretrain_seed_negative")  # used to end in a traceback from numpy
def _(root, bb):
    out = root / "out" / "tiny"
    return Case(["pretrain-tiny", "--out", str(out), "--seed", "-1"], "--seed", ">= 0", out)


@case("cli_pretrain_world_seed_negative")
def _(root, bb):
    out = root / "out" / "tiny"
    return Case(["pretrain-tiny", "--out", str(out), "--world-seed", "-2"], "--world-seed", ">= 0", out)


@case("cli_world_size_unknown")
def _(root, bb):
    out = root / "out" / "world"
    return Case(["demo-world", "--out", str(out), "--size", "huge"], "--size", "default, tiny, large", out)


@case("cli_world_seed_negative")  # used to end in a traceback from numpy
def _(root, bb):
    out = root / "out" / "world"
    return Case(["demo-world", "--out", str(out), "--size", "tiny", "--seed", "-1"], "--seed", ">= 0", out)


@case("cli_world_out_foreign_dir")
def _(root, bb):
    out = root / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    return Case(
        ["demo-world", "--out", str(out), "--size", "tiny"], "mine", "not a demo world of seed 0", out / "world"
    )


@case("cli_world_preview_is_a_file")  # used to fail after the world was written
def _(root, bb):
    out = root / "out" / "world"
    (root / "notes.txt").write_text("mine")
    args = ["demo-world", "--out", str(out), "--size", "tiny", "--preview", str(root / "notes.txt")]
    return Case(args, "notes.txt", "not a directory", out)


@case("cli_world_preview_foreign_dir")  # its PNGs used to be written among the user's files
def _(root, bb):
    out = root / "out" / "world"
    (root / "shots").mkdir()
    (root / "shots" / "holiday.jpg").write_bytes(b"jpeg")
    args = ["demo-world", "--out", str(out), "--size", "tiny", "--preview", str(root / "shots")]
    return Case(args, "shots", "not previews", out)


def _demo(root: Path, option: str, value: str, keyword: str) -> Case:
    out = root / "out" / "demo"
    args = ["demo", "--world", str(out / "world"), "--run", str(out / "run"), "--size", "tiny", option, value]
    return Case(args, option, keyword, out)


@case("cli_demo_seed_negative")  # used to end in a traceback from numpy
def _(root, bb):
    return _demo(root, "--seed", "-1", ">= 0")


@case("cli_demo_workers_negative")  # used to be refused only after the world was written
def _(root, bb):
    return _demo(root, "--workers", "-1", ">= 0")


@case("cli_demo_iterations_zero")
def _(root, bb):
    return _demo(root, "--iterations", "0", "positive int")


@case("cli_demo_size_unknown")
def _(root, bb):
    out = root / "out" / "demo"
    return Case(
        ["demo", "--world", str(out / "world"), "--run", str(out / "run"), "--size", "huge"],
        "--size",
        "default, tiny, large",
        out,
    )


# ---------------------------------------------------------------- output directories (tune-qformer, pretrain-tiny)


def _tune(root: Path, bb: Path, out: Path, keyword: str, data: Path | None = None) -> Case:
    data = data or _line(root)
    args = ["tune-qformer", "--out", str(out), "--data-dir", str(data), "--backbone", str(bb)]
    return Case(args, str(out), keyword, out / "navgpt2_stage1.json")


def _pretrain(out: Path, keyword: str, *extra: str) -> Case:
    return Case(["pretrain-tiny", "--out", str(out), *extra], str(out), keyword, out / "navgpt2_backbone.json")


@case("out_tune_foreign_dir")
def _(root, bb):
    _dump(root / "out" / "notes.json", {"mine": 1})
    return _tune(root, bb, root / "out", "non-empty directory without navgpt2_stage1.json")


@case("out_tune_is_data_dir")
def _(root, bb):
    data = _line(root)
    return _tune(root, bb, data, "overlaps the input", data=data)


@case("out_tune_inside_data_dir")
def _(root, bb):
    data = _line(root)
    return _tune(root, bb, data / "stage1", "overlaps the input", data=data)


@case("out_tune_holds_data_dir")
def _(root, bb):
    data = _line(root)
    return _tune(root, bb, root, "overlaps the input", data=data)


@case("out_tune_is_a_file")
def _(root, bb):
    (root / "stage1").write_text("x")
    return _tune(root, bb, root / "stage1", "not a directory")


@case("out_tune_other_commands_output")
def _(root, bb):
    _dump(root / "out" / "navgpt2_backbone.json", {"pretrain": {}})
    return _tune(root, bb, root / "out", "without navgpt2_stage1.json")


@case("out_pretrain_foreign_dir")
def _(root, bb):
    _dump(root / "out" / "notes.json", {"mine": 1})
    return _pretrain(root / "out", "without navgpt2_backbone.json")


@case("out_pretrain_is_eval_dir")
def _(root, bb):
    data = _line(root)
    return _pretrain(data, "overlaps the input", "--eval-data-dir", str(data))


@case("out_pretrain_is_a_file")
def _(root, bb):
    (root / "tiny").write_text("x")
    return _pretrain(root / "tiny", "not a directory")


# ---------------------------------------------------------------- output files (evaluate, candidates)


def _eval_to(root: Path, output: Path, keyword: str, preds: Path | None = None) -> Case:
    c = _evaluate(root, _line(root), str(output), keyword, preds=preds or GT)
    return c._replace(args=[*c.args[:-1], str(output)], output=root / "nothing-written")


@case("out_evaluate_is_predictions")
def _(root, bb):
    preds = _dump(root / "preds.json", GT)
    return _eval_to(root, preds, "is the input", preds=preds)


@case("out_evaluate_symlink")
def _(root, bb):
    target = _dump(root / "elsewhere" / "keep.json", {"keep": 1})
    (root / "m.json").symlink_to(target)
    return _eval_to(root, root / "m.json", "is a symlink")


@case("out_evaluate_fifo")
def _(root, bb):
    import os

    os.mkfifo(root / "m.json")
    return _eval_to(root, root / "m.json", "not a regular file")


@case("out_evaluate_over_annotations")
def _(root, bb):
    return _eval_to(root, root / "data" / "annotations" / "R2R_val.json", "inside the input directory")


@case("out_candidates_over_connectivity")
def _(root, bb):
    data = _line(root)
    c = _candidates(root, data, str(_conn(data)), "inside the input directory")
    return c._replace(args=[*c.args[:-1], str(_conn(data))], output=root / "nothing-written")


# ---------------------------------------------------------------- stores (navgpt2 extract)


@case("store_exists_not_zarr")
def _(root, bb):
    write_feature_world(root)
    store = root / "out" / "latents.zarr"
    _dump(store / "notes.json", {"hello": 1})
    c = _extract(root, bb, "latents.zarr", "not a zarr store")
    return c._replace(output=root / "out" / "latents.zarr" / "zarr.json")


@case("store_is_a_file")
def _(root, bb):
    write_feature_world(root)
    store = root / "out" / "latents.zarr"
    _dump(store, [1, 2])
    c = _extract(root, bb, "latents.zarr", "not a zarr store")
    return c._replace(output=root / "out" / "nothing-written")


@case("store_other_dtype")
def _(root, bb):
    """Extending an fp32 store with --dtype bf16."""
    shutil.copytree(_fp32_world(bb), root, dirs_exist_ok=True)
    c = _extract(
        root,
        bb,
        "latents.zarr",
        "another compute_dtype",
        store=root / "store" / "latents.zarr",
        extra=("--set", "dtype=bf16"),
    )
    return c._replace(output=root / "store" / "nothing-written")


_FP32: dict[str, Path] = {}


def _fp32_world(bb: Path) -> Path:
    """A feature world with a finished fp32 store of `train` in store/latents.zarr (built once per session)."""
    if "root" not in _FP32:
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="navgpt2-fp32-"))
        write_feature_world(root)
        r = CliRunner().invoke(app, _extract(root, bb, "", "", store=root / "store" / "latents.zarr").args)
        assert r.exit_code == 0, r.output
        _FP32["root"] = root
    return _FP32["root"]


# ---------------------------------------------------------------- images and features (navgpt2 extract)


def _rewrite_h5(root: Path, *, drop: str | None = None, width: int = 96) -> None:
    import h5py

    rng = np.random.default_rng(0)
    with h5py.File(root / "feats.h5", "w") as f:
        for i in range(6):
            if f"zig_v{i}" != drop:
                f[f"zig_v{i}"] = rng.standard_normal((36, 257, width)).astype(np.float16)


@case("h5_key_missing")
def _(root, bb):
    write_feature_world(root)
    _rewrite_h5(root, drop="zig_v2")
    return _extract(root, bb, "feats.h5", "no dataset 'zig_v2'", pending_ok=True)


@case("h5_wrong_width")
def _(root, bb):
    write_feature_world(root)
    _rewrite_h5(root, width=64)
    return _extract(root, bb, "feats.h5", "64", pending_ok=True)


@case("h5_wrong_view_count")
def _(root, bb):
    import h5py

    write_feature_world(root)
    with h5py.File(root / "feats.h5", "a") as f:
        del f["zig_v0"]
        f["zig_v0"] = np.zeros((7, 257, 96), np.float16)
    return _extract(root, bb, "feats.h5", "holds 7 views", pending_ok=True)


@case("h5_not_hdf5")
def _(root, bb):
    write_feature_world(root)
    (root / "feats.h5").write_bytes(b"this is not an HDF5 file" * 10)
    return _extract(root, bb, "feats.h5", "not a readable HDF5", pending_ok=True)


@case("h5_file_missing")
def _(root, bb):
    write_feature_world(root)
    return _extract(root, bb, "other.h5", "not found", images=str(root / "other.h5"))


@case("images_unknown_kind")
def _(root, bb):
    write_feature_world(root)
    (root / "feats.txt").write_text("x")
    return _extract(root, bb, "feats.txt", "expected 'demo'", images=str(root / "feats.txt"))


def _image_dir(root: Path, broken: bytes | None) -> Path:
    """Every view of every zig viewpoint as a small PNG; with `broken`, view 00.. of v0 are those bytes instead."""
    from PIL import Image

    imgs = root / "views"
    for i in range(6):
        folder = imgs / "zig" / f"v{i}"
        folder.mkdir(parents=True)
        for ix in range(36):
            if broken is not None and i == 0:
                (folder / f"{ix:02d}.png").write_bytes(broken)
            else:
                Image.new("RGB", (32, 24), (ix * 7, i * 40, 100)).save(folder / f"{ix:02d}.png")
    return imgs


@case("imagedir_unreadable_image")
def _(root, bb):
    write_feature_world(root)
    imgs = _image_dir(root, b"\x89PNG\r\n\x1a\n garbage, not a png")
    return _extract(root, bb, "/v0/", "unreadable image", images=str(imgs), pending_ok=True)


@case("imagedir_missing_view")
def _(root, bb):
    write_feature_world(root)
    imgs = _image_dir(root, None)
    for p in (imgs / "zig" / "v1").iterdir():
        p.unlink()
    return _extract(root, bb, "/v1/", "not found", images=str(imgs), pending_ok=True)


def _lmdb(root: Path, value: dict | bytes, key: str = "zig_v0") -> Path:
    import lmdb
    import msgpack

    path = root / "feats.lmdb"
    env = lmdb.open(str(path), map_size=1 << 28)
    with env.begin(write=True) as txn:
        for i in range(6):
            k = f"zig_v{i}"
            good = np.zeros((36, 257, 96), np.float16)
            v = value if k == key else {"data": good.tobytes(), "type": "float16", "shape": list(good.shape)}
            txn.put(k.encode(), v if isinstance(v, bytes) else msgpack.packb(v))
    env.close()
    return path


@case("lmdb_value_wrong_shape")
def _(root, bb):
    write_feature_world(root)
    bad = np.zeros((36, 257, 96), np.float16)
    path = _lmdb(root, {"data": bad.tobytes(), "type": "float16", "shape": [36, 257, 95]})
    return _extract(
        root,
        bb,
        "feats.lmdb",
        "zig_v0.*shape.*holds 888192 float16 numbers",
        images=str(path),
        pending_ok=True,
    )


@case("lmdb_value_wrong_view_count")
def _(root, bb):
    write_feature_world(root)
    bad = np.zeros((5, 257, 96), np.float16)
    path = _lmdb(root, {"data": bad.tobytes(), "type": "float16", "shape": list(bad.shape)})
    return _extract(root, bb, "feats.lmdb", "holds 5 views", images=str(path), pending_ok=True)


@case("lmdb_value_not_msgpack")
def _(root, bb):
    write_feature_world(root)
    path = _lmdb(root, b"\xc1\xc1 not msgpack")
    return _extract(root, bb, "feats.lmdb", "not msgpack", images=str(path), pending_ok=True)


# ---------------------------------------------------------------- import-official qformer (LAVIS checkpoints)


class _Pwn:
    """A pickled object that, if unpickled by a full unpickler, creates `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@functools.cache
def _lavis(bb: Path) -> dict:
    return lavis_state_dict(bb)


def _qformer(root: Path, bb: Path, keyword: str, state=None, bad: str = "ckpt.pth", out: Path | None = None) -> Case:
    """`import-official qformer` of root/ckpt.pth (a LAVIS checkpoint of `state`, when given) over the tiny base."""
    if state is not None:
        write_lavis_checkpoint(root / "ckpt.pth", state)
    out = out or root / "imported"
    args = ["import-official", "qformer", "--checkpoint", str(root / "ckpt.pth"), "--base", str(bb), "--out", str(out)]
    return Case(args, bad, keyword, out / "navgpt2_stage1.json")


@case("import_qformer_truncated")
def _(root, bb):
    write_lavis_checkpoint(root / "full.pth", _lavis(bb))
    (root / "ckpt.pth").write_bytes((root / "full.pth").read_bytes()[:5000])
    return _qformer(root, bb, "not a torch checkpoint")


@case("import_qformer_not_a_checkpoint")
def _(root, bb):
    (root / "ckpt.pth").write_text("model: blip2_t5_instruct_nav\n")
    return _qformer(root, bb, "not a torch checkpoint")


@case("import_qformer_pickle_needs_code")
def _(root, bb):
    import torch

    torch.save({"model": dict(_lavis(bb)), "epoch": _Pwn(root / "pwned")}, root / "ckpt.pth")
    c = _qformer(root, bb, "refused: a pickle that needs code execution")
    return c._replace(output=root / "pwned")


@case("import_qformer_not_the_layout")
def _(root, bb):
    import torch

    torch.save({"model": {}, "epoch": 3}, root / "ckpt.pth")
    return _qformer(root, bb, r"expected a LAVIS checkpoint \{'model': state_dict")


@case("import_qformer_missing_keys")
def _(root, bb):
    state = dict(_lavis(bb))
    del state["Qformer.bert.encoder.layer.1.output_query.dense.weight"]
    return _qformer(root, bb, "missing keys: Qformer.bert.encoder.layer.1.output_query.dense.weight", state)


@case("import_qformer_unknown_keys")
def _(root, bb):
    import torch

    state = dict(_lavis(bb)) | {"Qformer.cls.predictions.bias": torch.zeros(3)}
    return _qformer(root, bb, "unknown keys: Qformer.cls.predictions.bias", state)


@case("import_qformer_shape_mismatch")
def _(root, bb):
    import torch

    state = dict(_lavis(bb)) | {"t5_proj.weight": torch.zeros(2048, 128)}  # FlanT5-XL's width on the tiny base
    return _qformer(root, bb, r"shapes differ from the base .*t5_proj.weight \[2048, 128\]", state)


@case("import_qformer_position_ids_not_a_count")
def _(root, bb):
    state = dict(_lavis(bb))
    state["Qformer.bert.embeddings.position_ids"] = state["Qformer.bert.embeddings.position_ids"].flip(-1)
    return _qformer(root, bb, "position_ids is not 0..N-1", state)


@case("import_qformer_out_foreign_dir")
def _(root, bb):
    _dump(root / "mine" / "notes.json", {"mine": 1})
    c = _qformer(root, bb, "non-empty directory without import-official.json", _lavis(bb), "mine", root / "mine")
    return c


@case("import_qformer_base_not_a_backbone")
def _(root, bb):
    c = _qformer(root, bb, "unknown backbone 'nothere'", _lavis(bb), "backbones.json")
    return c._replace(args=[*c.args[:5], "nothere", *c.args[6:]])


# ---------------------------------------------------------------- Matterport3D skyboxes (mp3d:DIR)


def _mp3d(root: Path, layout: str = "small") -> tuple[Path, Path]:
    """The feature world (scan 'zig', v0..v5) in root/data and random skyboxes of its viewpoints in root/scans."""
    data = write_feature_world(root / "data")
    write_skyboxes(root / "scans", "zig", [f"v{i}" for i in range(6)], face=8, layout=layout)
    return data, root / "scans"


def _sky(scans: Path, vp: str = "v0") -> Path:
    return scans / "zig" / "matterport_skybox_images" / f"{vp}_skybox_small.jpg"


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _extract_mp3d(root: Path, bb: Path, data: Path, scans: Path, bad: str, keyword: str, pending_ok=True) -> Case:
    store = root / "out" / "latents.zarr"
    return _extract(data, bb, bad, keyword, images=f"mp3d:{scans}", store=store, pending_ok=pending_ok)


@case("mp3d_scans_dir_missing")
def _(root, bb):
    data, _ = _mp3d(root)
    return _extract_mp3d(root, bb, data, root / "nowhere", "nowhere", "scans folder not found", pending_ok=False)


@case("mp3d_skybox_missing")
def _(root, bb):
    data, scans = _mp3d(root)
    _sky(scans).unlink()
    return _extract_mp3d(root, bb, data, scans, "v0_skybox_small.jpg", "no skybox of viewpoint v0")


@case("mp3d_jpeg_truncated")
def _(root, bb):
    data, scans = _mp3d(root)
    _truncate(_sky(scans))
    return _extract_mp3d(root, bb, data, scans, "v0_skybox_small.jpg", "unreadable skybox JPEG")


@case("mp3d_face_wrong_size")
def _(root, bb):
    from PIL import Image

    data, scans = _mp3d(root)
    Image.new("RGB", (40, 8)).save(_sky(scans))
    return _extract_mp3d(root, bb, data, scans, "v0_skybox_small.jpg", "40x8, expected six square faces")


@case("mp3d_zip_without_viewpoint")
def _(root, bb):
    import zipfile

    data, scans = _mp3d(root, layout="zip")
    path = scans / "zig" / "matterport_skybox_images.zip"
    with zipfile.ZipFile(path) as zf:
        keep = {n: zf.read(n) for n in zf.namelist() if "/v0_" not in n}
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in keep.items():
            zf.writestr(n, b)
    return _extract_mp3d(root, bb, data, scans, "matterport_skybox_images.zip", "no skybox of viewpoint v0")


@case("mp3d_scan_without_skyboxes")
def _(root, bb):
    data, scans = _mp3d(root)
    shutil.rmtree(scans / "zig" / "matterport_skybox_images")
    return _extract_mp3d(root, bb, data, scans, "scans/zig", "holds neither matterport_skybox_images/")


def _render_views(root: Path, data: Path, scans: Path, bad: str, keyword: str, *extra: str, out=None) -> Case:
    out = out or root / "out" / "views"
    args = ["render-views", "--data-dir", str(data), "--images", f"mp3d:{scans}", "--scan", "zig", "--out", str(out)]
    return Case([*args, "--size", "16x12", *extra], bad, keyword, out)


@case("render_views_size_malformed")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "--size", "expected WIDTHxHEIGHT", "--size", "640by480")


@case("render_views_vfov_out_of_range")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "--vfov-deg", r"in \(0, 180\) degrees", "--vfov-deg", "180")


@case("render_views_panorama_not_two_to_one")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "--size", "twice as wide as high", "--panorama")


@case("render_views_format_unknown")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "--format", "png, hdf5", "--format", "jpg")


@case("render_views_images_not_mp3d")
def _(root, bb):
    data, _ = _mp3d(root)
    return _render_views(root, data, Path("x"), "--images", "expected mp3d:DIR", "--images", "demo")


@case("render_views_elevation_without_heading")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "--elevation", "goes with --heading", "--elevation", "0.2")


@case("render_views_unknown_viewpoint")
def _(root, bb):
    return _render_views(root, *_mp3d(root), "zig_connectivity.json", "no included viewpoint 'v9'", "--viewpoint", "v9")


@case("render_views_skybox_missing")
def _(root, bb):
    data, scans = _mp3d(root)
    _sky(scans, "v4").unlink()  # checked before the first view of v0 is drawn
    return _render_views(root, data, scans, "v4_skybox_small.jpg", "no skybox of viewpoint v4")


@case("render_views_jpeg_truncated")
def _(root, bb):
    data, scans = _mp3d(root)
    _truncate(_sky(scans, "v3"))  # found while drawing: the views of v0..v2 never appear
    return _render_views(root, data, scans, "v3_skybox_small.jpg", "unreadable skybox JPEG")


@case("render_views_out_foreign_dir")
def _(root, bb):
    out = root / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    c = _render_views(root, *_mp3d(root), "mine", "without render_views.json", out=out)
    return c._replace(output=out / "render_views.json")


def _features(root: Path, bb: Path, data: Path, images: str, bad: str, keyword: str, fmt="duet-hdf5", out=None) -> Case:
    out = out or root / "out" / "feats.h5"
    args = ["extract-features", "--data-dir", str(data), "--images", images, "--backbone", str(bb)]
    return Case([*args, "--format", fmt, "--out", str(out)], bad, keyword, out)


@case("features_format_unknown")
def _(root, bb):
    data, scans = _mp3d(root)
    return _features(root, bb, data, f"mp3d:{scans}", "--format", "duet-hdf5, navgpt2-lmdb", fmt="npy")


@case("features_images_are_features")
def _(root, bb):
    data, _ = _mp3d(root)
    return _features(root, bb, data, str(data / "feats.h5"), "--images", "holds features already")


@case("features_jpeg_truncated")
def _(root, bb):
    data, scans = _mp3d(root)
    _truncate(_sky(scans, "v1"))  # found after v0's features: no file appears
    return _features(root, bb, data, f"mp3d:{scans}", "v1_skybox_small.jpg", "unreadable skybox JPEG")


@case("features_lmdb_out_foreign_dir")
def _(root, bb):
    data, scans = _mp3d(root)
    out = root / "mine.lmdb"
    out.mkdir()
    (out / "data.mdb").write_bytes(b"someone else's")
    c = _features(root, bb, data, f"mp3d:{scans}", "mine.lmdb", "without navgpt2_features.json", "navgpt2-lmdb", out)
    return c._replace(output=out / "navgpt2_features.json")


# ---------------------------------------------------------------- the gallery (navgpt2 visualize)


def _visualize(root: Path, bad: str, keyword: str, preds=(GT,), extra=(), out: Path | None = None, data=None) -> Case:
    data = data or _line(root)
    files = []
    for k, p in enumerate(preds):
        files += ["--predictions", str(p if isinstance(p, Path) else _dump(root / "preds" / f"p{k}.json", p))]
    out = out or root / "gallery"
    args = ["visualize", *files, "--split", "val", "--data-dir", str(data), "--out", str(out), *extra]
    return Case(args, bad, keyword, out if not out.exists() else out / "index.html")


@case("visualize_out_foreign_dir")
def _(root, bb):
    (root / "mine").mkdir()
    (root / "mine" / "notes.txt").write_text("keep")
    return _visualize(root, "mine", "non-empty directory without gallery.json", out=root / "mine")


@case("visualize_out_inside_data_dir")
def _(root, bb):
    return _visualize(root, "gallery", "overlaps the input", out=root / "data" / "gallery")


@case("visualize_out_is_a_file")
def _(root, bb):
    (root / "gallery").write_text("a file")
    return _visualize(root, "gallery", "not a directory", out=root / "gallery")


@case("visualize_same_file_twice")
def _(root, bb):
    p = _dump(root / "preds" / "p.json", GT)
    return _visualize(root, "p.json", "given twice", preds=(p, p))


@case("visualize_too_many_files")
def _(root, bb):
    return _visualize(root, "--predictions", "at most 6 files", preds=[GT] * 7)


@case("visualize_no_common_episode")
def _(root, bb):
    return _visualize(root, "p0.json", "predicted by every --predictions file", preds=(GT[:1], GT[2:]))


@case("visualize_split_without_ground_truth")
def _(root, bb):
    data = _line(root)
    _dump(data / "annotations" / "R2R_val.json", [{**e, "path": e["path"][:1]} for e in EPISODES])
    starts = [{"instr_id": g["instr_id"], "trajectory": g["trajectory"][:1]} for g in GT]
    return _visualize(root, "R2R_val.json", "cannot be visualized", preds=(starts,), data=data)


@case("visualize_prediction_not_an_edge")
def _(root, bb):
    bad = [GT[0] | {"trajectory": ["a", "d"]}, *GT[1:]]
    return _visualize(root, "p1.json", "is not an edge", preds=(GT, bad))


@case("visualize_limit_negative")
def _(root, bb):
    return _visualize(root, "--limit", "expected an int >= 0", extra=("--limit", "-1"))


@case("visualize_views_features_only")
def _(root, bb):
    import h5py

    with h5py.File(root / "feats.h5", "w") as f:
        f["line_a"] = np.zeros((36, 257, 8), np.float16)
    return _visualize(root, "--views", "holds ViT features, not images", extra=("--views", str(root / "feats.h5")))


@case("visualize_views_not_a_source")
def _(root, bb):
    return _visualize(
        root,
        "no_such_views",
        r"expected 'demo', .*a directory of view images",
        extra=("--views", str(root / "no_such_views")),
    )


# ---------------------------------------------------------------- the run


def _snapshot(root: Path, skip: Path | None) -> dict[str, tuple[bytes, int]]:
    out = {}
    for p in sorted(root.rglob("*")):
        if skip is not None and (p == skip or skip in p.parents):
            continue
        if p.is_file():
            out[str(p.relative_to(root))] = (p.read_bytes(), p.stat().st_mtime_ns)
    return out


@pytest.mark.parametrize("name", CASES.params())
def test_bad_input_is_one_line_exit_2(name, tmp_path, tiny_backbone):
    root = tmp_path / "case"
    root.mkdir()
    c = CASES.cases[name](root, tiny_backbone)
    before = _snapshot(root, c.store)
    r = CliRunner().invoke(app, c.args)
    everything = r.stdout + r.stderr
    assert "Traceback" not in everything
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, everything
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert c.bad in lines[0], lines[0]
    assert re.search(c.keyword, lines[0]), lines[0]
    assert _snapshot(root, c.store) == before, "an input was modified or an output written"
    assert not c.output.exists() or c.output == c.store
    if c.store is not None and c.store.exists():
        with pytest.raises(InputError, match="interrupted"):
            LatentStore(c.store)


# ---------------------------------------------------------------- reader side, through the Python API


def test_scans_txt_lists_a_scan_without_file(tmp_path):
    from pipeline.r2r.datadir import DataDir

    data = _line(tmp_path)
    (data / "connectivity" / "scans.txt").write_text("line\nghost\n")
    with pytest.raises(InputError, match=r"scans.txt: record line 2: scan ghost has no file ghost_connectivity.json"):
        DataDir(data).scans()


def test_scans_txt_not_utf8(tmp_path):
    from pipeline.r2r.datadir import DataDir

    data = _line(tmp_path)
    (data / "connectivity" / "scans.txt").write_bytes("line\ncaf\u00e9\n".encode("latin-1"))
    with pytest.raises(InputError, match=r"scans.txt: not UTF-8"):
        DataDir(data).scans()


def _copy_store(bb: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(_fp32_world(bb) / "store" / "latents.zarr", tmp_path / "latents.zarr"))


def test_reader_refuses_pending_attribute(tmp_path, tiny_backbone):
    import zarr

    store = _copy_store(tiny_backbone, tmp_path)
    zarr.open_group(store, mode="r+", use_consolidated=False).attrs["pending"] = "val_seen"
    with pytest.raises(InputError, match="latents.zarr: an extraction into this store was interrupted"):
        LatentStore(store)


def test_reader_refuses_store_with_pending_plan(tmp_path, tiny_backbone):
    """Killed inside finalize, after `pending` left the attributes but before `_pending.json` was removed."""
    store = _copy_store(tiny_backbone, tmp_path)
    (store / "_pending.json").write_text("{}")
    with pytest.raises(InputError, match="latents.zarr: an extraction into this store was interrupted"):
        LatentStore(store)


def test_reader_refuses_non_store(tmp_path):
    (tmp_path / "latents.zarr").mkdir()
    with pytest.raises(InputError, match="latents.zarr: not a zarr store"):
        LatentStore(tmp_path / "latents.zarr")


def test_reader_refuses_corrupt_metadata(tmp_path, tiny_backbone):
    store = _copy_store(tiny_backbone, tmp_path)
    (store / "zarr.json").write_text('{"zarr_format": 3, "node_type": ')
    with pytest.raises(InputError, match="latents.zarr: unreadable zarr store"):
        LatentStore(store)


def test_reader_refuses_missing_array(tmp_path, tiny_backbone):
    import zarr

    store = _copy_store(tiny_backbone, tmp_path)
    shutil.rmtree(store / "instructions" / "offsets")
    zarr.consolidate_metadata(store)
    with pytest.raises(InputError, match="latents.zarr: store is missing array"):
        LatentStore(store)


def test_reader_refuses_corrupt_chunk(tmp_path, tiny_backbone):
    store = _copy_store(tiny_backbone, tmp_path)
    chunk = store / "views" / "latents" / "c" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:100])
    st = LatentStore(store)
    with pytest.raises(InputError, match=r"latents.zarr/views/latents: chunk \(0, 0, 0\): checksum mismatch"):
        st.view_latents([0])
