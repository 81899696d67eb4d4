"""`import-official policy` and `export-official` on the official reference checkpoint (../shared/data/official_policy):
the imported run reproduces the official outputs, evaluates end to end, and exports back bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import write_grid_dir
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from cli import app
from pipeline.store.latents import LatentStore
from pipeline.store.synthetic import write_random_store
from policy.checkpoint import load_policy, save_weights
from policy.config import TrainConfig
from policy.official import load_official, run_official_step

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "official_policy"
TOL = 1e-5  # fp32 absolute
FILES = ("official_checkpoint.pt", "official_state_dict.safetensors", "inputs.safetensors", "outputs.safetensors")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(root, heads): a grid world with a 48-wide store (the reference LLM width), the reference imported into
    root/run through the CLI."""
    missing = [str(DATA / f) for f in FILES if not (DATA / f).is_file()]
    if missing:
        pytest.skip(f"official reference data missing: {', '.join(missing)}")
    heads = json.loads((DATA / "config.json").read_text())["overrides"]["num_attention_heads"]
    root = tmp_path_factory.mktemp("official-io")
    write_grid_dir(root / "data")
    write_random_store(root / "store", root / "data", ["train", "val_seen", "val_unseen"], d_model=48, seed=0)
    _cli("import-official", "policy", "--checkpoint", DATA / FILES[0], "--out", root / "run", "--store",
         root / "store", "--heads", heads)  # fmt: skip
    return root, heads


def _cli(*args) -> str:
    r = CliRunner().invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.stdout + r.stderr
    return r.stdout


def _official(path: Path) -> dict:
    return torch.load(path, weights_only=True)["NavGPT"]


def test_the_imported_run_reproduces_the_official_outputs(world):
    root, _ = world
    model, meta = load_policy(root / "run" / "best.safetensors", LatentStore(root / "store"))
    assert meta.train.policy.variant == "official" and meta.train.policy.dynamic_fusion
    assert meta.iteration == 2500 and meta.d_model == 48
    inputs, outputs = load_file(str(DATA / FILES[2])), load_file(str(DATA / FILES[3]))
    worst = 0.0
    for fusion in ("global", "dynamic"):
        for t in range(5):
            x = {k.split("/", 1)[1]: v for k, v in inputs.items() if k.startswith(f"step{t}/")}
            got = run_official_step(model, x, fusion)
            for name in (
                "pano_embeds",
                "gmap_embeds",
                "global_logits",
                *(("fused_logits",) if fusion == "dynamic" else ()),
            ):
                ref, out = outputs[f"{fusion}/step{t}/{name}"], got[name]
                finite = torch.isfinite(ref)
                assert torch.equal(torch.isfinite(out), finite), (fusion, t, name)
                worst = max(worst, float((out[finite] - ref[finite]).abs().max()))
    assert worst <= TOL, worst


def test_export_gives_back_the_reference_bit_for_bit(world, tmp_path):
    root, _ = world
    out = _cli("export-official", "--checkpoint", root / "run" / "best.safetensors", "--out", tmp_path / "x.pt")
    assert "177 tensors, epoch 2501" in out
    ref, got = _official(DATA / FILES[0]), _official(tmp_path / "x.pt")
    assert list(got["state_dict"]) == list(ref["state_dict"])  # names and order, never-read keys included
    assert all(torch.equal(got["state_dict"][k], ref["state_dict"][k]) for k in ref["state_dict"])
    assert got["epoch"] == ref["epoch"] and got["optimizer"] == ref["optimizer"]


def test_evaluate_takes_the_imported_checkpoint(world):
    root, _ = world
    out = _cli("evaluate", "--checkpoint", root / "run" / "best.safetensors", "--store", root / "store",
               "--data-dir", root / "data", "--split", "val_unseen")  # fmt: skip
    assert "val_unseen" in out
    metrics = json.loads((root / "run" / "val_unseen_metrics.json").read_text())
    assert metrics  # scored over the split's episodes


def test_a_ddp_safetensors_state_dict_imports_to_the_same_weights(world, tmp_path):
    root, heads = world
    state = {f"module.{k}": v for k, v in load_file(str(DATA / FILES[1])).items()}
    save_file(state, str(tmp_path / "ddp.safetensors"))
    _cli("import-official", "policy", "--checkpoint", tmp_path / "ddp.safetensors", "--out", tmp_path / "run",
         "--store", root / "store", "--heads", heads)  # fmt: skip
    mine = load_file(str(tmp_path / "run" / "best.safetensors"))
    theirs = load_file(str(root / "run" / "best.safetensors"))
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


def test_a_checkpoint_trained_here_exports_the_reference_key_set(world, tmp_path):
    """No carried keys: the never-read ones are re-created at their official shapes."""
    root, heads = world
    model = load_official(DATA / FILES[1], heads, dynamic=False)
    save_weights(tmp_path / "g.safetensors", model, TrainConfig(policy=model.cfg), LatentStore(root / "store"), 9)
    _cli("export-official", "--checkpoint", tmp_path / "g.safetensors", "--out", tmp_path / "g.pt")
    got = _official(tmp_path / "g.pt")
    keys_global = json.loads((DATA / "config.json").read_text())["keys"]["global"]
    ref = _official(DATA / FILES[0])["state_dict"]
    assert sorted(got["state_dict"]) == sorted(keys_global) and got["epoch"] == 10
    assert all(got["state_dict"][k].shape == ref[k].shape for k in keys_global)


def test_import_over_an_earlier_import_replaces_it(world, tmp_path):
    root, heads = world
    args = ["import-official", "policy", "--checkpoint", DATA / FILES[0], "--out", tmp_path / "run", "--store",
            root / "store", "--heads", heads]  # fmt: skip
    _cli(*args)
    _cli(*args)
    assert (tmp_path / "run" / "import-official.json").is_file()
