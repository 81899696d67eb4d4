"""The whole pipeline through the real CLI on the tiny demo world: demo-world -> extract -> train-policy ->
evaluate --checkpoint -> reason. Small, but every stage runs the code a user runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import lavis_state_dict, write_lavis_checkpoint
from typer.testing import CliRunner

from cli import app

TINY_POLICY = {
    "iterations": 4,
    "batch_size": 4,
    "lr": 1e-3,
    "eval_every": 2,
    "eval_batch_size": 8,
    "eval_limit": 8,
    "policy": {
        "hidden": 32,
        "heads": 2,
        "ffn": 64,
        "pano_layers": 1,
        "graph_layers": 2,
        "dropout": 0.0,
        "feat_dropout": 0.0,
    },
}


def _ok(*args: str) -> str:
    r = CliRunner().invoke(app, list(args))
    assert r.exit_code == 0, f"{args[0]}: {r.output}\n{r.stderr if hasattr(r, 'stderr') else ''}"
    return r.output


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory, tiny_backbone) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("e2e")
    world, store, run = root / "world", root / "latents.zarr", root / "run"
    _ok("demo-world", "--out", str(world), "--size", "tiny")
    for split in ("val_unseen", "val_seen", "train", "test"):
        _ok(
            "extract",
            "--split",
            split,
            "--data-dir",
            str(world),
            "--store",
            str(store),
            "--backbone-path",
            str(tiny_backbone),
        )
    preset = root / "preset.json"
    preset.write_text(json.dumps(TINY_POLICY))
    out = _ok(
        "train-policy", "--store", str(store), "--data-dir", str(world), "--out", str(run), "--preset", str(preset)
    )
    return {"world": world, "store": store, "run": run, "train_output": out, "backbone": tiny_backbone}


def test_training_writes_checkpoints_metrics_and_curve(pipeline_run):
    run = pipeline_run["run"]
    for name in ("best.safetensors", "last.safetensors", "config.json", "metrics.jsonl", "learning_curve.png"):
        assert (run / name).is_file(), name
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [2, 4]
    assert set(lines[0]["splits"]) == {"val_seen", "val_unseen"}
    assert "val_unseen" in pipeline_run["train_output"]


def test_evaluate_checkpoint_writes_leaderboard_predictions(pipeline_run):
    run, world = pipeline_run["run"], pipeline_run["world"]
    out = _ok(
        "evaluate",
        "--checkpoint",
        str(run / "best.safetensors"),
        "--store",
        str(pipeline_run["store"]),
        "--data-dir",
        str(world),
        "--split",
        "val_unseen",
        "--output",
        str(run / "m.json"),
    )
    preds = json.loads((run / "val_unseen_predictions.json").read_text())
    episodes = json.loads((world / "annotations" / "R2R_val_unseen.json").read_text())
    assert len(preds) == sum(len(e["instructions"]) for e in episodes)
    assert all(len(step) == 3 for p in preds for step in p["trajectory"])
    metrics = json.loads((run / "m.json").read_text())["metrics"]
    assert 0.0 <= metrics["SR"] <= 100.0 and "SR" in out
    # the same predictions scored by the predictions path give the same numbers
    _ok(
        "evaluate",
        "--predictions",
        str(run / "val_unseen_predictions.json"),
        "--data-dir",
        str(world),
        "--split",
        "val_unseen",
        "--output",
        str(run / "m2.json"),
    )
    assert json.loads((run / "m2.json").read_text())["metrics"] == metrics


def test_reason_explains_every_step_and_writes_the_page(pipeline_run, tmp_path):
    world = pipeline_run["world"]
    ep = json.loads((world / "annotations" / "R2R_val_unseen.json").read_text())[0]
    iid = f"{ep['path_id']}_0"
    out = _ok(
        "reason",
        "--episode",
        iid,
        "--checkpoint",
        str(pipeline_run["run"] / "best.safetensors"),
        "--store",
        str(pipeline_run["store"]),
        "--data-dir",
        str(world),
        "--backbone-path",
        str(pipeline_run["backbone"]),
        "--set",
        "num_beams=1",
        "--set",
        "max_new_tokens=4",
        "--out",
        str(tmp_path),
    )
    steps = [json.loads(x) for x in (tmp_path / "reasoning.jsonl").read_text().splitlines()]
    assert steps and all(s["instr_id"] == iid for s in steps)
    assert [s["step"] for s in steps] == list(range(len(steps)))
    assert all(s["agreement"] in ("agree", "disagree", "no commitment") for s in steps)
    page = (tmp_path / f"{iid}.html").read_text()
    assert page.count("<h3>step") == len(steps)
    assert page.count("data:image/png;base64") == 1 + sum(len(s["candidates"]) for s in steps)
    assert (tmp_path / f"{iid}_map.png").stat().st_size > 1000
    assert "agreement" in out


def _checkpoint_args(run: dict[str, Path], split: str) -> list[str]:
    store, world = str(run["store"]), str(run["world"])
    return [
        "--checkpoint",
        str(run["run"] / "best.safetensors"),
        "--store",
        store,
        "--data-dir",
        world,
        "--split",
        split,
    ]


def test_evaluate_checkpoint_on_the_test_split_writes_predictions_and_no_metrics(pipeline_run):
    """R2R test has only start viewpoints: leaderboard predictions, never a score (it used to print SR 100 when
    stopping at once)."""
    run = pipeline_run["run"]
    out = _ok("evaluate", *_checkpoint_args(pipeline_run, "test"))
    assert "no ground truth" in out and "SPL" not in out
    preds = json.loads((run / "test_predictions.json").read_text())
    episodes = json.loads((pipeline_run["world"] / "annotations" / "R2R_test.json").read_text())
    assert len(preds) == sum(len(e["instructions"]) for e in episodes)
    assert not (run / "test_metrics.json").exists()
    r = CliRunner().invoke(app, ["evaluate", *_checkpoint_args(pipeline_run, "test"), "--output", str(run / "t.json")])
    assert r.exit_code == 2 and "has no ground truth" in r.stderr and not (run / "t.json").exists()


def test_reason_on_the_test_split_explains_without_scoring(pipeline_run, tmp_path):
    args = _checkpoint_args(pipeline_run, "test") + ["--limit", "1", "--backbone-path", str(pipeline_run["backbone"])]
    out = _ok("reason", *args, "--set", "num_beams=1", "--set", "max_new_tokens=4", "--out", str(tmp_path))
    steps = [json.loads(x) for x in (tmp_path / "reasoning.jsonl").read_text().splitlines()]
    assert steps and "\n1 episodes, " in out
    assert "SPL" not in out and "has no ground truth" not in out


def test_reason_takes_an_imported_official_qformer(pipeline_run, tmp_path):
    """`reason --backbone DIR` with a dir from `import-official qformer` (a LAVIS checkpoint over the tiny)."""
    ckpt = write_lavis_checkpoint(tmp_path / "lavis.pth", lavis_state_dict(pipeline_run["backbone"]))
    imported = tmp_path / "imported"
    base = str(pipeline_run["backbone"])
    _ok("import-official", "qformer", "--checkpoint", str(ckpt), "--base", base, "--out", str(imported))
    args = _checkpoint_args(pipeline_run, "val_unseen") + ["--limit", "1", "--backbone", str(imported)]
    out = _ok("reason", *args, "--set", "num_beams=1", "--set", "max_new_tokens=4", "--out", str(tmp_path / "r"))
    steps = [json.loads(x) for x in (tmp_path / "r" / "reasoning.jsonl").read_text().splitlines()]
    assert steps and all(s["step"] == i for i, s in enumerate(steps)) and "\n1 episodes, " in out


def test_joint_latents_train_evaluate_and_reason_through_the_cli(pipeline_run, tmp_path):
    """`--latents joint` through the CLI: a policy trained on the joint prompt's latents, evaluated as trained,
    and explained by `reason` from a rollout on the same latents."""
    world, store, backbone = (str(pipeline_run[k]) for k in ("world", "store", "backbone"))
    preset = tmp_path / "preset.json"
    preset.write_text(json.dumps({**TINY_POLICY, "iterations": 2, "eval_every": 2, "eval_limit": 4}))
    run = tmp_path / "run"
    common = ["--store", store, "--data-dir", world, "--backbone-path", backbone]
    out = _ok("train-policy", *common, "--out", str(run), "--preset", str(preset), "--latents", "joint")
    assert "ms per decision" in out
    assert json.loads((run / "config.json").read_text())["train"]["latents"] == "joint"
    ckpt = ["--checkpoint", str(run / "best.safetensors"), "--split", "val_unseen"]
    as_trained = _ok("evaluate", *common, *ckpt)
    assert "joint latents:" in as_trained  # read as trained, without --latents
    decoupled = _ok("evaluate", *common, *ckpt, "--latents", "decoupled")
    assert "joint latents:" not in decoupled and "val_unseen" in decoupled
    ep = json.loads((Path(world) / "annotations" / "R2R_val_unseen.json").read_text())[0]
    out = _ok("reason", *common, "--episode", f"{ep['path_id']}_0", "--checkpoint", str(run / "best.safetensors"),
              "--set", "num_beams=1", "--set", "max_new_tokens=4")  # fmt: skip
    assert "agreement" in out
