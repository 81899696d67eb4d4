"""The bad-input corpus of `test_cli_bad_inputs_pipeline`, for the policy commands (train-policy, evaluate --checkpoint, reason)
and for unwritable outputs: exit code 2, one line on stderr naming the file or option, no traceback, nothing
new or modified under the case's directory.

The cases share one tiny trained run (grid world, d=16 synthetic store, 2 iterations), built once per session
and copied into each case's directory.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from conftest import write_feature_world, write_grid_dir
from test_cli_bad_inputs_pipeline import Case, Registry, _snapshot
from typer.testing import CliRunner

from cli import app
from pipeline.store.synthetic import write_random_store

SPLITS = ["train", "val_seen", "val_unseen"]
TINY_POLICY = {
    "hidden": 32,
    "heads": 2,
    "ffn": 64,
    "pano_layers": 1,
    "graph_layers": 2,
    "dropout": 0.0,
    "feat_dropout": 0.0,
}
TINY = {
    "iterations": 2,
    "batch_size": 2,
    "lr": 1e-3,
    "eval_every": 2,
    "eval_limit": 2,
    "eval_batch_size": 4,
    "policy": TINY_POLICY,
}

CASES = Registry()
case = CASES.case


# ---------------------------------------------------------------- the shared run


_BASE: dict[str, Path] = {}


def _base() -> Path:
    """data/ (grid world), store/ (d=16), preset.json (TINY) and run/ (trained on store/), built once."""
    if "root" not in _BASE:
        from policy.config import load_train_config
        from policy.train import train_policy

        root = Path(tempfile.mkdtemp(prefix="navgpt2-policy-bad-"))
        write_grid_dir(root / "data")
        write_random_store(root / "store", root / "data", SPLITS, d_model=16, seed=0)
        (root / "preset.json").write_text(json.dumps(TINY))
        cfg = load_train_config(root / "preset.json")
        train_policy(cfg, root / "store", root / "data", root / "run", progress=False)
        _BASE["root"] = root
    return _BASE["root"]


def _world(root: Path, run: bool = False) -> None:
    base = _base()
    for name in ("data", "store", "preset.json", *(("run",) if run else ())):
        src = base / name
        shutil.copytree(src, root / name) if src.is_dir() else shutil.copy2(src, root / name)


def _train(
    root: Path,
    bad: str,
    keyword: str,
    *extra: str,
    store: str = "store",
    out: Path | None = None,
    preset: Path | None = None,
) -> Case:
    _world(root)
    out = out or root / "out" / "run"
    args = [
        "train-policy",
        "--store",
        str(root / store),
        "--data-dir",
        str(root / "data"),
        "--out",
        str(out),
        "--preset",
        str(preset or root / "preset.json"),
        *extra,
    ]
    return Case(args, bad, keyword, out)


def _resume(root: Path, bad: str, keyword: str, *extra: str) -> Case:
    _world(root, run=True)
    args = [
        "train-policy",
        "--store",
        str(root / "store"),
        "--data-dir",
        str(root / "data"),
        "--out",
        str(root / "run"),
        "--preset",
        str(root / "preset.json"),
        "--iterations",
        "4",
        "--resume",
        *extra,
    ]
    return Case(args, bad, keyword, root / "run" / "nothing-written")


def _eval(
    root: Path,
    bad: str,
    keyword: str,
    *,
    store: str = "store",
    split: str = "val_unseen",
    checkpoint: str = "best.safetensors",
) -> Case:
    _world(root, run=True)
    out = root / "out" / "metrics.json"
    args = [
        "evaluate",
        "--checkpoint",
        str(root / "run" / checkpoint),
        "--store",
        str(root / store),
        "--data-dir",
        str(root / "data"),
        "--split",
        split,
        "--output",
        str(out),
    ]
    return Case(args, bad, keyword, out)


def _probe_unwritable(folder: Path) -> None:
    """chmod 0o500 `folder`; skip when writes still succeed (root ignores mode bits)."""
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o500)
    probe = folder / ".probe"
    try:
        probe.write_text("x")
    except PermissionError:
        return
    probe.unlink()
    folder.chmod(0o700)
    pytest.skip(f"running as uid {os.getuid()}: chmod 0o500 does not stop writes into {folder}")


# ---------------------------------------------------------------- train-policy: store and options


@case("train_store_lacks_train_split")
def _(root, request):
    c = _train(root, "valstore", "no latents for split 'train'", store="valstore")
    write_random_store(root / "valstore", root / "data", ["val_seen", "val_unseen"], d_model=16)
    return c


@case("train_iterations_zero")
def _(root, request):
    return _train(root, "iterations", "positive int, got 0", "--iterations", "0")


@case("train_device_cuda_without_a_gpu")  # it would end in a traceback from torch
def _(root, request):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    return _train(root, "--set device", "no CUDA device", "--set", "device=cuda")


@case("train_device_unknown")
def _(root, request):
    return _train(root, "device", "expected one of cpu, cuda, got 'tpu'", "--set", "device=tpu")


@case("train_batch_size_zero")
def _(root, request):
    return _train(root, "batch_size", "positive int, got 0", "--set", "batch_size=0")


@case("train_batch_size_negative")
def _(root, request):
    return _train(root, "batch_size", "positive int, got -3", "--set", "batch_size=-3")


@case("train_eval_every_zero")
def _(root, request):
    return _train(root, "eval_every", "positive int, got 0", "--set", "eval_every=0")


@case("train_lr_zero")
def _(root, request):
    return _train(root, "--set lr", "positive number, got 0", "--set", "lr=0")


@case("train_bc_weight_negative")
def _(root, request):
    return _train(root, "bc_weight", "non-negative number, got -0.5", "--set", "bc_weight=-0.5")


@case("train_match_bins_negative")
def _(root, request):
    return _train(root, "match_bins", "int >= 0, got -1", "--set", "policy.match_bins=-1")


@case("train_match_only_without_bins")
def _(root, request):
    return _train(root, "match_only", "needs match_bins > 0", "--set", "policy.match_only=true")


@case("train_match_window_without_bins")
def _(root, request):
    return _train(root, "match_window", "match_window=3 needs match_bins > 0", "--set", "policy.match_window=3")


@case("train_match_window_zero")
def _(root, request):
    return _train(
        root, "match_window", "positive int, got 0", "--set", "policy.match_bins=4", "--set", "policy.match_window=0"
    )


@case("train_lr_schedule_unknown")
def _(root, request):
    return _train(root, "lr_schedule", "constant, cosine, got 'linear'", "--set", "lr_schedule=linear")


@case("train_expert_mix_above_one")
def _(root, request):
    return _train(root, "expert_mix", "a probability in .0, 1., got 1.5", "--set", "expert_mix=1.5")


@case("train_lr_final_above_lr")
def _(root, request):
    return _train(root, "lr_final", "at most lr", "--set", "lr_schedule=cosine", "--set", "lr_final=1")


@case("train_fraction_out_of_range")
def _(root, request):
    return _train(root, "train_fraction", r"fraction in \(0, 1\]", "--set", "train_fraction=1.5")


@case("train_mode_unknown")
def _(root, request):
    return _train(root, "mode", "expected one of bc\\+dagger, bc, got 'rl'", "--set", "mode=rl")


@case("train_ablation_unknown")
def _(root, request):
    return _train(
        root, "policy.ablation", "expected one of full, no-policy, got 'half'", "--set", "policy.ablation=half"
    )


@case("train_aug_file_missing")
def _(root, request):
    return _train(root, "aug.json", "not found", "--aug", str(root / "aug.json"))


# ---------------------------------------------------------------- train-policy: presets


@case("preset_unknown_key")
def _(root, request):
    preset = root / "typo.json"
    preset.write_text(json.dumps({**TINY, "learning_rate": 0.1}))
    return _train(
        root, "typo.json", r"field 'learning_rate': unknown field \(TrainConfig has: iterations, ", preset=preset
    )


@case("preset_not_json")
def _(root, request):
    preset = root / "preset.yaml"
    preset.write_text("iterations: 2\nbatch_size: 2\n")
    return _train(root, "preset.yaml", "invalid JSON", preset=preset)


@case("preset_not_an_object")
def _(root, request):
    preset = root / "list.json"
    preset.write_text("[1, 2]")
    return _train(root, "list.json", "JSON object", preset=preset)


@case("preset_bad_value")
def _(root, request):
    preset = root / "zero.json"
    preset.write_text(json.dumps({**TINY, "iterations": 0}))
    return _train(root, "zero.json", "field 'iterations'.*positive int", preset=preset)


@case("preset_not_a_bool")
def _(root, request):
    preset = root / "blind.json"
    preset.write_text(json.dumps({**TINY, "blind": "yes"}))
    return _train(root, "blind.json", "field 'blind'.*true or false, got 'yes'", preset=preset)


@case("preset_bad_policy")
def _(root, request):
    preset = root / "heads.json"
    preset.write_text(json.dumps({**TINY, "policy": {**TINY_POLICY, "heads": 5}}))
    return _train(root, "heads.json", "field 'policy.heads'.*not a multiple of heads=5", preset=preset)


@case("preset_unknown_policy_key")
def _(root, request):
    preset = root / "typo.json"
    preset.write_text(json.dumps({**TINY, "policy": {**TINY_POLICY, "match_binz": 8}}))
    return _train(
        root,
        "typo.json",
        r"field 'policy.match_binz': unknown field \(PolicyConfig has: variant, hidden, ",
        preset=preset,
    )


@case("preset_unknown_name")
def _(root, request):
    return _train(root, "train_nosuch.json", "no preset 'nosuch' .presets: demo, demo_dagger", preset="nosuch")


@case("preset_base_missing")
def _(root, request):
    preset = root / "child.json"
    preset.write_text(json.dumps({"base": "nothere.json", "iterations": 2}))
    return _train(root, "nothere.json", "file not found", preset=preset)


@case("preset_base_cycle")
def _(root, request):
    (root / "a.json").write_text(json.dumps({"base": "b.json"}))
    (root / "b.json").write_text(json.dumps({"base": "a.json"}))
    return _train(root, "a.json", "field 'base': its bases form a cycle", preset=root / "a.json")


@case("preset_diff_error_names_the_file_that_set_it")
def _(root, request):
    (root / "child.json").write_text(json.dumps({"base": "preset.json", "lr": -1}))
    return _train(root, "child.json", "field 'lr'.*positive number, got -1", preset=root / "child.json")


@case("set_unknown_field")
def _(root, request):
    return _train(
        root,
        "--set policy.match_binz",
        r"unknown field \(PolicyConfig has: variant, hidden, heads",
        "--set",
        "policy.match_binz=8",
    )


@case("set_unknown_top_level_field")
def _(root, request):
    return _train(
        root, "--set learning_rate", r"unknown field \(TrainConfig has: iterations", "--set", "learning_rate=1"
    )


@case("set_bad_int")
def _(root, request):
    return _train(root, "--set policy.match_bins", "expected an int, got 'eight'", "--set", "policy.match_bins=eight")


@case("set_bad_bool")
def _(root, request):
    return _train(root, "--set blind", "expected true or false, got 'maybe'", "--set", "blind=maybe")


@case("set_without_equals")
def _(root, request):
    return _train(root, "--set lr", "expected key=value", "--set", "lr")


@case("set_a_group")
def _(root, request):
    return _train(root, "--set policy", "is a group of fields", "--set", "policy=1")


@case("preset_missing")
def _(root, request):
    return _train(root, "nothere.json", "not found", preset=root / "nothere.json")


# ---------------------------------------------------------------- train-policy: run directories


@case("train_out_foreign_dir")  # used to write config.json and metrics.jsonl among the user's files
def _(root, request):
    (root / "mine").mkdir()
    (root / "mine" / "config.json").write_text("{}")
    c = _train(root, "mine", "non-empty directory without metrics.jsonl", out=root / "mine")
    return c._replace(output=root / "mine" / "metrics.jsonl")


@case("train_out_is_data_dir")
def _(root, request):
    return _train(root, "data", "overlaps the input", out=root / "data")._replace(
        output=root / "data" / "metrics.jsonl"
    )


@case("train_out_holds_data_dir")
def _(root, request):
    return _train(root, "case", "overlaps the input", out=root)._replace(output=root / "metrics.jsonl")


@case("train_out_inside_store")
def _(root, request):
    return _train(root, "store/run", "inside the latent store", out=root / "store" / "run")


@case("train_out_is_store")
def _(root, request):
    c = _train(root, "store", "inside the latent store", out=root / "store")
    return c._replace(output=root / "store" / "metrics.jsonl")


@case("train_out_parent_is_a_file")
def _(root, request):
    (root / "afile").write_text("not a directory")
    return _train(root, "afile/run", "cannot write the run directory", out=root / "afile" / "run")


@case("train_out_unwritable")
def _(root, request):
    c = _train(root, "locked/run", "cannot write the run directory", out=root / "locked" / "run")
    _probe_unwritable(root / "locked")
    return c


@case("train_out_already_holds_a_run")
def _(root, request):
    c = _train(root, "run", "already holds a training run", out=root / "run")
    _world(root / "again", run=True)
    shutil.copytree(root / "again" / "run", root / "run")
    shutil.rmtree(root / "again")
    return c._replace(output=root / "run" / "nothing-written")


@case("resume_with_fewer_iterations")  # the run has done 2
def _(root, request):
    c = _resume(root, "iterations", "has done 2 iterations")
    i = c.args.index("--iterations")
    return c._replace(args=[*c.args[: i + 1], "1", *c.args[i + 2 :]])


@case("resume_with_other_config")
def _(root, request):
    return _resume(root, "last.safetensors", r"other settings \(lr\)", "--set", "lr=0.1")


@case("resume_with_other_store")
def _(root, request):
    c = _resume(root, "last.safetensors", "store_identity")
    write_random_store(root / "other", root / "data", SPLITS, d_model=16, seed=1)
    return c._replace(args=[*c.args[:2], str(root / "other"), *c.args[3:]])


class _Pwn:
    """A pickled object that, if unpickled by a full unpickler, creates `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


@case("resume_opt_state_with_pickled_object")
def _(root, request):
    c = _resume(root, "last.opt.pt", "not a navgpt2 training state.*UnpicklingError")
    state = torch.load(root / "run" / "last.opt.pt", weights_only=True)
    state["loop"]["evil"] = _Pwn(root / "pwned")
    torch.save(state, root / "run" / "last.opt.pt")
    return c._replace(output=root / "pwned")


@case("resume_opt_state_truncated")
def _(root, request):
    c = _resume(root, "last.opt.pt", "not a navgpt2 training state")
    path = root / "run" / "last.opt.pt"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return c


@case("resume_opt_state_missing_keys")
def _(root, request):
    c = _resume(root, "last.opt.pt", "training state is missing optimizer")
    torch.save({"iteration": 2, "torch_rng": torch.get_rng_state(), "loop": {}}, root / "run" / "last.opt.pt")
    return c


# ---------------------------------------------------------------- evaluate --checkpoint


def _eval_to(root: Path, output: Path, bad: str, keyword: str) -> Case:
    c = _eval(root, bad, keyword)
    args = [*c.args[:-1], str(output)]
    return c._replace(args=args, output=root / "nothing-written")


@case("eval_output_is_the_checkpoint")
def _(root, request):
    ckpt = root / "run" / "best.safetensors"
    return _eval_to(root, ckpt, str(ckpt), "is the input")


@case("eval_output_inside_the_store")
def _(root, request):
    return _eval_to(root, root / "store" / "metrics.json", "store/metrics.json", "inside the input directory")


@case("eval_output_over_annotations")
def _(root, request):
    ann = root / "data" / "annotations" / "R2R_val_unseen.json"
    return _eval_to(root, ann, str(ann), "inside the input directory")


def _hold_lock(run: Path, request) -> int:
    """A live process holding `run`'s writer lock for the test (killed at teardown); returns its pid."""
    import subprocess
    import sys

    code = (
        "import sys, time; from pipeline.store.lock import store_lock\n"
        "with store_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(120)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(run)], stdout=subprocess.PIPE, text=True)
    request.addfinalizer(lambda: (proc.kill(), proc.wait()))
    assert proc.stdout.readline().strip() == "held"
    return proc.pid


@case("train_run_dir_held_by_a_live_run")
def _(root, request):
    """A second fresh run on a directory whose first run has not yet saved a checkpoint."""
    c = _train(root, "out/run", "another train-policy run holds this run directory")
    (root / "out" / "run").mkdir(parents=True)
    (root / "out" / "run" / "metrics.jsonl").write_text("")
    pid = _hold_lock(root / "out" / "run", request)
    return c._replace(keyword=f"{c.keyword} \\(pid {pid} ", output=root / "nothing-written")


@case("resume_run_dir_held_by_a_live_run")
def _(root, request):
    c = _resume(root, "run", "another train-policy run holds this run directory")
    pid = _hold_lock(root / "run", request)
    return c._replace(keyword=f"{c.keyword} \\(pid {pid} ")


@case("eval_checkpoint_truncated")
def _(root, request):
    c = _eval(root, "best.safetensors", "not a safetensors checkpoint")
    path = root / "run" / "best.safetensors"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return c


@case("eval_checkpoint_empty")
def _(root, request):
    c = _eval(root, "best.safetensors", "not a safetensors checkpoint")
    (root / "run" / "best.safetensors").write_bytes(b"")
    return c


@case("eval_checkpoint_not_safetensors")
def _(root, request):
    c = _eval(root, "last.opt.pt", "not a safetensors checkpoint", checkpoint="last.opt.pt")
    return c


@case("eval_checkpoint_plain_safetensors")
def _(root, request):
    from safetensors.torch import save_file

    c = _eval(root, "plain.safetensors", "expected a navgpt2-policy/1 checkpoint", checkpoint="plain.safetensors")
    save_file({"w": torch.zeros(2)}, root / "run" / "plain.safetensors")
    return c


@case("eval_checkpoint_missing")
def _(root, request):
    return _eval(root, "nothere.safetensors", "checkpoint not found", checkpoint="nothere.safetensors")


@case("eval_checkpoint_other_store")
def _(root, request):
    c = _eval(root, "best.safetensors", "field 'store_identity'.*trained on a store with identity", store="other")
    write_random_store(root / "other", root / "data", SPLITS, d_model=16, seed=1)
    return c


@case("eval_checkpoint_other_width")
def _(root, request):
    c = _eval(root, "best.safetensors", "field 'd_model'.*16-wide latents.*24-wide", store="wide")
    write_random_store(root / "wide", root / "data", SPLITS, d_model=24, seed=0)
    return c


@case("eval_checkpoint_unknown_split")
def _(root, request):
    return _eval(root, "store", "no latents for split 'nosuch'", split="nosuch")


@case("eval_checkpoint_is_a_fifo")  # reading a FIFO blocks forever
def _(root, request):
    c = _eval(root, "ckpt.fifo", "found a FIFO", checkpoint="ckpt.fifo")
    os.mkfifo(root / "run" / "ckpt.fifo")
    return c


@case("eval_checkpoint_is_a_directory")
def _(root, request):
    c = _eval(root, "ckpt.d", "found a directory", checkpoint="ckpt.d")
    (root / "run" / "ckpt.d").mkdir()
    return c


@case("eval_checkpoint_with_allow_partial")  # used to be ignored without a word
def _(root, request):
    c = _eval(root, "--allow-partial", "goes with --predictions")
    return c._replace(args=[*c.args, "--allow-partial"])


@case("eval_checkpoint_device_cuda_without_a_gpu")  # it would end in a traceback from torch
def _(root, request):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    c = _eval(root, "--device", "no CUDA device")
    return c._replace(args=[*c.args, "--device", "cuda"])


@case("eval_checkpoint_device_unknown")
def _(root, request):
    c = _eval(root, "--device", "expected one of cpu, cuda")
    return c._replace(args=[*c.args, "--device", "tpu"])


def _write_test_split(root: Path) -> None:
    """data/annotations/R2R_test.json in the R2R test format: the val_unseen records cut to their start viewpoint."""
    recs = json.loads((root / "data" / "annotations" / "R2R_val_unseen.json").read_text())
    test = [{k: v for k, v in r.items() if k != "distance"} | {"path": r["path"][:1]} for r in recs]
    (root / "data" / "annotations" / "R2R_test.json").write_text(json.dumps(test))


@case("eval_checkpoint_output_on_a_split_without_ground_truth")  # metrics of a test split would be made up
def _(root, request):
    c = _eval(root, "metrics.json", "split 'test' has no ground truth", split="test")
    _write_test_split(root)
    return c


@case("train_on_a_split_without_ground_truth")  # the expert of a test episode would be told to stop at once
def _(root, request):
    c = _train(root, "R2R_test.json", "has no ground truth.*cannot be trained on or scored", store="tstore")
    _write_test_split(root)
    write_random_store(root / "tstore", root / "data", [*SPLITS, "test"], d_model=16)
    return c._replace(args=[*c.args, "--set", "eval_splits=val_seen,test", "--set", "best_split=val_seen"])


@case("train_seed_past_int64")  # used to crash inside torch.manual_seed with a traceback
def _(root, request):
    return _train(root, "seed", r"int <= 2\*\*63 - 1", "--seed", str(2**64))


@case("train_eval_split_repeated")  # it used to be evaluated twice, its metrics logged under one key
def _(root, request):
    return _train(
        root,
        "eval_splits",
        "'val_seen' is given twice",
        "--set",
        "eval_splits=val_seen,val_seen",
        "--set",
        "best_split=val_seen",
    )


@case("train_best_metric_unknown")  # it used to be accepted, and the run to fail at its first evaluation
def _(root, request):
    return _train(root, "best_metric", r"higher is better\), got 'FOO'", "--set", "best_metric=FOO")


@case("train_threads_past_the_cpus")  # torch used to crash with SIGSEGV
def _(root, request):
    return _train(root, "--set threads", "at most", "--set", "threads=100000")


@case("train_nproc_zero")
def _(root, request):
    return _train(root, "--nproc", "positive int, got 0", "--nproc", "0")


@case("train_nproc_past_the_batch")  # a rank without episodes would have no loss to backward
def _(root, request):
    return _train(root, "--nproc", "3 processes need batch_size >= 3", "--nproc", "3")


@case("train_step_table_too_small")  # it used to end in an IndexError inside the first rollout
def _(root, request):
    return _train(root, "policy.step_table", "must exceed max_steps=15", "--set", "policy.step_table=2")


@case("train_n_query_other_than_the_store")  # it used to end in a ValueError inside the first rollout
def _(root, request):
    return _train(root, "--set policy.n_query", "holds 32 per view", "--set", "policy.n_query=7")


@case("train_match_features_on_an_unaligned_store")  # the demo preset on a `tiny` store trained blind in effect
def _(root, request):
    keyword = r"backbone 'synthetic'.* not aligned; policy.match_bins=8 .* --backbone tiny-aligned-1800"
    c = _train(root, "plain", keyword, store="plain", preset=root / "match.json")
    write_random_store(root / "plain", root / "data", SPLITS, d_model=16, seed=0, aligned=False)
    (root / "match.json").write_text(json.dumps({**TINY, "policy": {**TINY_POLICY, "match_bins": 8}}))
    return c


@case("train_set_a_field_that_has_an_option")  # --iterations used to win over --set without a word
def _(root, request):
    return _train(root, "--set iterations", "is the option --iterations", "--set", "iterations=3", "--iterations", "2")


@case("train_set_given_twice")  # the last value used to win without a word
def _(root, request):
    return _train(root, "--set lr", "given twice", "--set", "lr=0.1", "--set", "lr=0.2")


@case("train_latents_unknown")
def _(root, request):
    return _train(root, "latents", "expected one of decoupled, joint, got 'mixed'", "--latents", "mixed")


@case("train_dagger_loss_unknown")
def _(root, request):
    return _train(root, "dagger_loss", "expected one of inline, replay, got 'both'", "--set", "dagger_loss=both")


@case("eval_latents_joint_on_a_store_of_no_backbone")  # a synthetic store: no frozen VLM to re-encode with
def _(root, request):
    c = _eval(root, "store", r"backbone 'synthetic', neither a preset nor a backbone directory here.*--backbone-path")
    return c._replace(args=[*c.args, "--latents", "joint"])


# ---------------------------------------------------------------- reason


@case("reason_unknown_episode")
def _(root, request):
    _world(root, run=True)
    out = root / "out" / "reason"
    args = [
        "reason",
        "--episode",
        "nosuch_0",
        "--checkpoint",
        str(root / "run" / "best.safetensors"),
        "--store",
        str(root / "store"),
        "--data-dir",
        str(root / "data"),
        "--out",
        str(out),
    ]
    return Case(args, "store", "episode nosuch_0 is in none of the store's splits", out)


def _reason_to(root: Path, out: Path, bad: str, keyword: str) -> Case:
    c = CASES.cases["reason_unknown_episode"](root, None)
    return c._replace(args=[*c.args[:-1], str(out)], bad=bad, keyword=keyword, output=root / "nothing-written")


def _reason_with(root: Path, bad: str, keyword: str, *extra: str, episode: str = "val_unseen0_0") -> Case:
    c = CASES.cases["reason_unknown_episode"](root, None)
    return c._replace(args=[c.args[0], "--episode", episode, *c.args[3:], *extra], bad=bad, keyword=keyword)


@case("reason_episode_repeated")  # used to explain the episode twice and write its page over itself
def _(root, request):
    return _reason_with(root, "--episode", "val_unseen0_0 is given twice", "--episode", "val_unseen0_0")


@case("reason_episode_and_split")  # --split used to be ignored without a word
def _(root, request):
    return _reason_with(root, "--episode/--split", "not both", "--split", "val_unseen")


@case("reason_limit_negative")
def _(root, request):
    c = CASES.cases["reason_unknown_episode"](root, None)
    args = [c.args[0], "--split", "val_unseen", "--limit", "-1", *c.args[3:]]
    return c._replace(args=args, bad="--limit", keyword=">= 0, got -1")


@case("reason_out_foreign_dir")
def _(root, request):
    (root / "mine").mkdir()
    (root / "mine" / "notes.txt").write_text("x")
    return _reason_to(root, root / "mine", "mine", "non-empty directory without reasoning.jsonl")


@case("reason_out_inside_the_store")
def _(root, request):
    return _reason_to(root, root / "store" / "pages", "store/pages", "overlaps the input")


@case("reason_out_is_a_file")
def _(root, request):
    (root / "pages").write_text("x")
    return _reason_to(root, root / "pages", "pages", "not a directory")


# ---------------------------------------------------------------- import-official policy, export-official

OFFICIAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "official_policy" / "official_checkpoint.pt"


def _official(root: Path) -> dict:
    """The reference official checkpoint ({'NavGPT': ...}), loaded; skip loudly without ../shared/data."""
    if not OFFICIAL.is_file():
        pytest.skip(f"official reference checkpoint missing: {OFFICIAL}")
    _world(root)
    return torch.load(OFFICIAL, weights_only=True)


def _import(root: Path, checkpoint: Path, bad: str, keyword: str, out: Path | None = None) -> Case:
    out = out or root / "imported"
    args = ["import-official", "policy", "--checkpoint", str(checkpoint), "--out", str(out)]
    return Case([*args, "--store", str(root / "store"), "--heads", "4"], bad, keyword, out)


@case("import_official_truncated")
def _(root, request):
    _official(root)
    (root / "ckpt.pt").write_bytes(OFFICIAL.read_bytes()[: OFFICIAL.stat().st_size // 2])
    return _import(root, root / "ckpt.pt", "ckpt.pt", "not a torch checkpoint")


@case("import_official_not_a_checkpoint")
def _(root, request):
    _official(root)
    (root / "ckpt.pt").write_text("epoch 2500\n")
    return _import(root, root / "ckpt.pt", "ckpt.pt", "not a torch checkpoint")


@case("import_official_safetensors_truncated")
def _(root, request):
    _official(root)
    src = OFFICIAL.with_name("official_state_dict.safetensors")
    (root / "ckpt.safetensors").write_bytes(src.read_bytes()[:1000])
    return _import(root, root / "ckpt.safetensors", "ckpt.safetensors", "not a safetensors file")


@case("import_official_pickle_needs_code")
def _(root, request):
    ckpt = _official(root)
    ckpt["NavGPT"]["epoch"] = _Pwn(root / "pwned")
    torch.save(ckpt, root / "ckpt.pt")
    return _import(root, root / "ckpt.pt", "ckpt.pt", "refused: a pickle that needs code execution")


@case("import_official_not_the_layout")
def _(root, request):
    torch.save({"model": {"epoch": 1}}, root / "ckpt.pt")
    _official(root)
    return _import(root, root / "ckpt.pt", "ckpt.pt", "expected the official layout")


@case("import_official_missing_keys")
def _(root, request):
    ckpt = _official(root)
    del ckpt["NavGPT"]["state_dict"]["policy.global_sap_head.net.0.weight"]
    torch.save(ckpt, root / "ckpt.pt")
    return _import(root, root / "ckpt.pt", "ckpt.pt", "missing keys: policy.global_sap_head.net.0.weight")


@case("import_official_unknown_keys")
def _(root, request):
    ckpt = _official(root)
    ckpt["NavGPT"]["state_dict"]["policy.extra_head.weight"] = torch.zeros(2)
    torch.save(ckpt, root / "ckpt.pt")
    return _import(root, root / "ckpt.pt", "ckpt.pt", "unknown keys: policy.extra_head.weight")


@case("import_official_inconsistent_shape")
def _(root, request):
    ckpt = _official(root)
    ckpt["NavGPT"]["state_dict"]["policy.global_sap_head.net.0.weight"] = torch.zeros(16, 15)
    torch.save(ckpt, root / "ckpt.pt")
    return _import(root, root / "ckpt.pt", "ckpt.pt", "inconsistent shapes: policy.global_sap_head")


@case("import_official_heads_do_not_divide")
def _(root, request):
    _official(root)
    c = _import(root, OFFICIAL, "official_checkpoint.pt", "cannot build the official policy")
    return c._replace(args=[*c.args[:-1], "5"])


@case("import_official_store_other_width")
def _(root, request):
    _official(root)
    return _import(root, OFFICIAL, "store", "16-wide latents, the checkpoint .* reads 48-wide")


@case("import_official_out_foreign_dir")
def _(root, request):
    _official(root)
    (root / "mine").mkdir()
    (root / "mine" / "notes.txt").write_text("mine")
    c = _import(root, OFFICIAL, "mine", "non-empty directory without import-official.json", out=root / "mine")
    return c._replace(output=root / "mine" / "best.safetensors")


def _export(root: Path, checkpoint: Path, out: Path, bad: str, keyword: str) -> Case:
    return Case(["export-official", "--checkpoint", str(checkpoint), "--out", str(out)], bad, keyword, out)


@case("export_official_not_the_official_variant")
def _(root, request):
    _world(root, run=True)
    ckpt = root / "run" / "best.safetensors"
    return _export(root, ckpt, root / "out.pt", "best.safetensors", "only variant 'official' exports")


@case("export_official_truncated")
def _(root, request):
    _world(root, run=True)
    ckpt = root / "run" / "best.safetensors"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    return _export(root, ckpt, root / "out.pt", "best.safetensors", "not a safetensors checkpoint")


@case("export_official_out_is_the_checkpoint")
def _(root, request):
    _world(root, run=True)
    ckpt = root / "run" / "best.safetensors"
    return _export(root, ckpt, ckpt, "best.safetensors", "is the input checkpoint")._replace(output=root / "none")


# ---------------------------------------------------------------- extract into an unwritable place
# (an OSError from zarr: cli.py `_cli` turns it into one line)


def _extract(root: Path, request, store: Path) -> Case:
    bb = request.getfixturevalue("tiny_backbone")
    write_feature_world(root)
    args = [
        "extract",
        "--split",
        "train",
        "--data-dir",
        str(root),
        "--store",
        str(store),
        "--images",
        str(root / "feats.h5"),
        "--backbone-path",
        str(bb),
        "--set",
        "dtype=fp32",
    ]
    return Case(args, store.parent.name, "(?i)not a directory|permission|cannot", store)


@case("extract_store_parent_is_a_file")
def _(root, request):
    (root / "afile").write_text("not a directory")
    return _extract(root, request, root / "afile" / "latents.zarr")


@case("extract_store_unwritable")
def _(root, request):
    c = _extract(root, request, root / "locked" / "latents.zarr")
    _probe_unwritable(root / "locked")
    return c


# ---------------------------------------------------------------- the run


@pytest.mark.parametrize("name", CASES.params())
def test_bad_policy_input_is_one_line_exit_2(name, tmp_path, request):
    root = tmp_path / "case"
    root.mkdir()
    c = CASES.cases[name](root, request)
    before = _snapshot(root, None)
    try:
        r = CliRunner().invoke(app, c.args)
    finally:
        for p in root.rglob("*"):  # undo _probe_unwritable so that tmp_path can be cleaned
            if p.is_dir():
                p.chmod(0o700)
    everything = r.stdout + r.stderr
    assert "Traceback" not in everything
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, everything
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert c.bad in lines[0], lines[0]
    assert re.search(c.keyword, lines[0]), lines[0]
    assert _snapshot(root, None) == before, "an input was modified or an output written"
    assert not c.output.exists()
