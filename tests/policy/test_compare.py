"""`navgpt2 compare` end to end through the real CLI, on a hand-made 4 x 4 grid with 10 paths of 3 instructions."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.r2r.metrics import METRIC_KEYS
from policy import checkpoint, run_dir
from policy.run_history import CONFIG_FILE, METRICS_FILE
from tests.conftest import grid_nodes, real_data, write_scan

ROUTES = [[f"g{r}0", f"g{r}1", f"g{r}2"] for r in range(4)] + [[f"g0{c}", f"g1{c}", f"g2{c}"] for c in range(4)]
ROUTES += [["g00", "g01", "g11"], ["g33", "g32", "g22"]]  # 10 routes of 4 m: staying at the start fails (NE 4 m)


def _run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


@pytest.fixture
def world(tmp_path):
    data = tmp_path / "data"
    write_scan(data, "grid", *grid_nodes(4))
    records = [
        {"distance": 4.0, "scan": "grid", "path_id": 100 + k, "path": p, "heading": 0.0,
         "instructions": [f"walk to {p[-1]}", f"go to {p[-1]} now", f"end at {p[-1]}"]}
        for k, p in enumerate(ROUTES)
    ]  # fmt: skip
    _write(data / "annotations" / "R2R_val_unseen.json", records)
    _write(data / "annotations" / "R2R_test.json", [{**r, "path": r["path"][:1]} for r in records])
    return data


def _preds(good_paths) -> list[dict]:
    """Follow the route on the paths listed in `good_paths`, stay at the start on the others."""
    return [
        {"instr_id": f"{100 + k}_{i}", "trajectory": [[v, 0.0, 0.0] for v in (p if k in good_paths else p[:1])]}
        for k, p in enumerate(ROUTES)
        for i in range(3)
    ]


def _compare(tmp_path, *sources, extra=()):
    out = tmp_path / "cmp"
    r = _run("compare", *sources, "--split", "val_unseen", "--data-dir", tmp_path / "data", "--out", out, *extra)
    assert r.exit_code == 0, r.output
    return json.loads((out / "compare.json").read_text()), r.output


def _metric(result, label, key):
    return next(g for g in result["groups"] if g["label"] == label)["metrics"][key]


def test_identical_runs_differ_by_exactly_zero(world, tmp_path):
    a = _write(tmp_path / "a.json", _preds({0, 2, 3, 7}))
    res, _ = _compare(tmp_path, a, a)
    assert res["episodes"] == 30 and res["clusters"] == 10
    for k in METRIC_KEYS:
        d = res["differences"][0]["metrics"][k]
        assert (d["diff"], d["ci"], d["p"]) == (0.0, [0.0, 0.0], 1.0)
        assert _metric(res, "A", k) == _metric(res, "B", k)


def test_clearly_better_run_has_an_exact_small_p_and_a_ci_excluding_zero(world, tmp_path):
    stay, follow = _write(tmp_path / "stay.json", _preds(set())), _write(tmp_path / "gt.json", _preds(set(range(10))))
    res, text = _compare(tmp_path, stay, follow)
    sr = res["differences"][0]["metrics"]["SR"]
    assert sr["diff"] == 100.0 and sr["ci"] == [100.0, 100.0]
    assert sr["p"] == pytest.approx(2 / 2**10)  # 10 informative paths: every sign pattern, only all + and all - hit
    assert res["differences"][0]["metrics"]["NE"]["diff"] == pytest.approx(-4.0)
    assert _metric(res, "A", "SR")["ci"] == [0.0, 0.0] and _metric(res, "B", "SPL")["mean"] == 100.0
    assert "SR     B   100.00" in text and "+100.00" in text


def test_means_are_what_evaluate_prints(world, tmp_path):
    half = _write(tmp_path / "half.json", _preds({1, 4, 5, 8, 9}))
    res, _ = _compare(tmp_path, half, half)
    r = _run(
        "evaluate", "--predictions", half, "--split", "val_unseen", "--data-dir", world, "--output", tmp_path / "m.json"
    )
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "m.json").read_text())["metrics"]
    assert {k: _metric(res, "A", k)["mean"] for k in METRIC_KEYS} == pytest.approx(metrics)
    lo, hi = _metric(res, "A", "SR")["ci"]
    assert lo < 50.0 < hi and _metric(res, "A", "SR")["mean"] == 50.0


def test_output_is_repeatable_and_the_seed_is_the_only_source_of_chance(world, tmp_path):
    a, b = _write(tmp_path / "a.json", _preds({0, 1, 2})), _write(tmp_path / "b.json", _preds({0, 1, 2, 3, 4, 5, 6}))
    first, _ = _compare(tmp_path, a, b)
    again, _ = _compare(tmp_path, a, b)  # into the same --out: an earlier compare output is replaced
    other, _ = _compare(tmp_path, a, b, extra=("--seed", "1"))
    assert first == again
    assert _metric(first, "A", "SR")["episode_se"] != _metric(other, "A", "SR")["episode_se"]
    assert first["differences"][0]["metrics"]["SR"]["diff"] == other["differences"][0]["metrics"]["SR"]["diff"] == 40.0
    rows = (tmp_path / "cmp" / "compare.csv").read_text().splitlines()
    assert rows[0].startswith("metric,group,source,runs,mean") and len(rows) == 1 + 2 * len(METRIC_KEYS)


def _run_dir(root: Path, preds, history, seed: int) -> Path:
    _write(root / "val_unseen_predictions.json", preds)
    (root / METRICS_FILE).write_text("".join(json.dumps(h) + "\n" for h in history))
    _write(root / CONFIG_FILE, {"train": {"seed": seed, "best_split": "val_unseen", "best_metric": "SPL"}})
    return root


def _evaluation(it, seen, unseen):
    return {"iteration": it, "loss": 1.0, "splits": {"val_seen": {"SR": seen, "SPL": seen}, "val_unseen": {"SR": unseen, "SPL": unseen}}}  # fmt: skip


def test_a_dir_of_seed_runs_is_one_group_with_its_seed_spread_and_selection_bias(world, tmp_path):
    stay = _write(tmp_path / "stay.json", _preds(set()))
    seeds = tmp_path / "runs"
    _run_dir(seeds / "seed0", _preds(set(range(10))), [_evaluation(50, 10, 40), _evaluation(100, 30, 35), _evaluation(150, 20, 50)], 0)  # fmt: skip
    _run_dir(seeds / "seed1", _preds({0, 1, 2, 3, 4}), [_evaluation(50, 25, 20), _evaluation(100, 20, 30)], 1)
    (seeds / "notes").mkdir()  # a folder that is no run is not a member
    res, text = _compare(tmp_path, stay, seeds)
    sr = _metric(res, "B", "SR")
    assert res["groups"][1]["runs"] == [str(seeds / "seed0" / "val_unseen_predictions.json"), str(seeds / "seed1" / "val_unseen_predictions.json")]  # fmt: skip
    assert sr["mean"] == 75.0 and sr["per_run"] == [100.0, 50.0]
    assert sr["seed_sd"] == pytest.approx(35.35534, abs=1e-4)  # sd of 100 and 50 (n - 1)
    assert _metric(res, "A", "SR")["seed_sd"] is None
    sel = {s["run"]: s["metrics"]["SPL"] for s in res["selection"]}
    assert sel[str(seeds / "seed0")] == {"max": 50.0, "at_selected": 35.0, "gap": 15.0, "selected_iteration": 100, "max_iteration": 150}  # fmt: skip
    assert sel[str(seeds / "seed1")]["gap"] == 10.0 and sel[str(seeds / "seed1")]["selected_iteration"] == 50
    assert res["selection"][0]["chosen_on"] == ["val_unseen", "SPL"]
    assert "selection bias, B" in text and "gap 15.00" in text and "picked on val_unseen SPL" in text


def test_run_history_names_match_the_writers():
    assert METRICS_FILE == run_dir.METRICS_FILE and CONFIG_FILE == checkpoint.CONFIG


def _real_preds(records, follow: bool) -> list[dict]:
    return [
        {"instr_id": f"{r['path_id']}_{k}", "trajectory": [[v, 0.0, 0.0] for v in (r["path"] if follow else r["path"][:1])]}
        for r in records
        for k in range(len(r["instructions"]))
    ]  # fmt: skip


@pytest.mark.realdata
def test_real_val_unseen_clusters_by_path_and_separates_ground_truth_from_staying(tmp_path):
    root = real_data("R2R")
    records = json.loads((root / "annotations" / "R2R_val_unseen.json").read_text())
    gt = _write(tmp_path / "gt.json", _real_preds(records, True))
    stay = _write(tmp_path / "stay.json", _real_preds(records, False))
    out = tmp_path / "cmp"
    r = _run("compare", stay, gt, "--split", "val_unseen", "--data-dir", root, "--out", out, "--resamples", "2000")
    assert r.exit_code == 0, r.output
    res = json.loads((out / "compare.json").read_text())
    assert (res["episodes"], res["clusters"]) == (2349, 783)
    sr = res["differences"][0]["metrics"]["SR"]
    assert sr["ci"][0] > 90.0 and sr["p"] == pytest.approx(1 / 2001)
    assert _metric(res, "B", "SR")["ci"] == [100.0, 100.0]
