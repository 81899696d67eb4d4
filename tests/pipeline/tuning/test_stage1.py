"""Stage 1 (`tune-qformer`): only the Q-former side learns, the output is a backbone dir that loads on top of its
base and that extraction accepts, runs repeat, and the data is validated."""

import json
import re
import shutil

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from pipeline.common.errors import InputError
from pipeline.r2r.navgpt_instruct import read_stage1_records
from pipeline.store.provenance import STAGE1_FILE
from pipeline.tuning.stage1 import Stage1Config, ViewFeatures, batch_loss, record_targets, tune_qformer
from pipeline.vlm.backbone import FrozenVLM
from pipeline.vlm.backbone_dir import STAGE1_PREFIXES, STAGE1_WEIGHTS

CFG = Stage1Config(
    epochs=1, lr=1e-3, warmup_steps=2, batch_size=4, micro_batch=2, train_limit=8, val_limit=3, val_max_new_tokens=6
)


@pytest.fixture(scope="module")
def tuned(tiny_world, tiny_backbone, tmp_path_factory):
    out = tmp_path_factory.mktemp("stage1") / "tuned"
    manifest = tune_qformer(CFG, tiny_world, str(tiny_backbone), out, echo=lambda *_: None)
    return out, manifest


def test_output_is_base_plus_tuned_qformer(tuned, tiny_backbone):
    out, manifest = tuned
    assert sorted(p.name for p in out.iterdir()) == sorted([STAGE1_FILE, STAGE1_WEIGHTS])
    base, vlm = FrozenVLM.load(tiny_backbone), FrozenVLM.load(out)
    assert vlm.stage1_of == tiny_backbone and vlm.weights_hash != base.weights_hash
    assert vlm.config_hash == base.config_hash
    a, b = dict(base.model.named_parameters()), dict(vlm.model.named_parameters())
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith(STAGE1_PREFIXES) for k in changed)
    assert any(k.startswith("qformer.") for k in changed) and any(k.startswith("language_projection") for k in changed)
    assert manifest["stage1"]["best_epoch"] in (0, 1) and len(manifest["stage1"]["history"]) == 2


def test_same_seed_same_tensors(tuned, tiny_world, tiny_backbone, tmp_path):
    manifest = tune_qformer(CFG, tiny_world, str(tiny_backbone), tmp_path / "again", echo=lambda *_: None)
    assert manifest["tensors_sha256"] == tuned[1]["tensors_sha256"]


def test_out_must_be_new_empty_or_an_earlier_output(tuned, tiny_world, tiny_backbone, tmp_path):
    """A foreign directory or the data dir is refused before any training, and kept; an earlier output is
    replaced whole."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="non-empty directory without navgpt2_stage1.json"):
        tune_qformer(CFG, tiny_world, str(tiny_backbone), mine, echo=lambda *_: None)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    data = shutil.copytree(tiny_world, tmp_path / "data")
    files = sorted(data.rglob("*"))
    with pytest.raises(InputError, match="overlaps the input"):
        tune_qformer(CFG, data, str(tiny_backbone), data, echo=lambda *_: None)
    assert sorted(data.rglob("*")) == files
    again = shutil.copytree(tuned[0], tmp_path / "again")
    (again / "stale.txt").write_text("from the first run")
    tune_qformer(CFG, tiny_world, str(tiny_backbone), again, echo=lambda *_: None)
    assert sorted(p.name for p in again.iterdir()) == sorted(p.name for p in tuned[0].iterdir())


def test_only_stage1_parameters_get_gradients_and_the_loss_falls(tiny_world, tiny_backbone):
    from pipeline.store.units import make_source
    from pipeline.tuning.stage1 import _trainable

    vlm = FrozenVLM.load(tiny_backbone)
    recs = read_stage1_records(tiny_world / "annotations" / "NavGPT_train.json")[:2]
    feats = ViewFeatures(vlm, make_source("demo", tiny_world))
    named = _trainable(vlm.model)
    for _, p in named:
        p.requires_grad_(True)
    opt = torch.optim.AdamW([p for _, p in named], lr=3e-3)
    losses = []
    for _ in range(15):
        opt.zero_grad()
        loss = batch_loss(vlm, recs, feats)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(p.grad is None for n, p in vlm.model.named_parameters() if not n.startswith(STAGE1_PREFIXES))
    assert losses[-1] < 0.8 * losses[0], losses


def test_extract_accepts_the_stage1_dir(tuned, tiny_world, tmp_path):
    from pipeline.store.extract import ExtractConfig, run_extract
    from pipeline.store.latents import LatentStore

    out, _ = tuned
    run_extract(ExtractConfig(split="val_unseen", data_dir=tiny_world, store=tmp_path / "s.zarr", backbone=str(out)))
    from pipeline.store.provenance import backbone_fingerprint

    m = LatentStore(tmp_path / "s.zarr").manifest
    assert m["backbone"]["name"] == str(out) and m["backbone"]["d_model"] == 128
    assert m["backbone"]["weights_hash"] != backbone_fingerprint(FrozenVLM.load(out).stage1_of, "base")["weights_hash"]


def test_changed_base_is_refused(tuned, tiny_backbone, tmp_path):
    out, _ = tuned
    base = tmp_path / "base"
    shutil.copytree(tiny_backbone, base)
    meta = json.loads((out / STAGE1_FILE).read_text())
    meta["base"]["path"] = str(base)
    moved = tmp_path / "tuned"
    shutil.copytree(out, moved)
    (moved / STAGE1_FILE).write_text(json.dumps(meta))
    FrozenVLM.load(moved)  # same weights elsewhere: fine
    with open(base / "model.safetensors", "r+b") as f:
        f.seek(-8, 2)
        f.write(b"\x01" * 8)
    with pytest.raises(InputError, match="base.weights_hash"):
        FrozenVLM.load(moved)


def test_record_targets_follow_the_demo_paths(tiny_world):
    from pipeline.r2r.datadir import DataDir

    recs = read_stage1_records(tiny_world / "annotations" / "NavGPT_val.json")
    targets = record_targets(DataDir(tiny_world), recs)
    assert all(t is not None for t in targets)
    assert all(t in {vp for vp, _, _ in r.candidates} for r, t in zip(recs, targets, strict=True))


def _no_train_file(data, tmp):
    (data / "annotations" / "NavGPT_train.json").unlink()
    return ["tune-qformer", "--backbone", "tiny-random"], "NavGPT_train.json", "no NavGPT-Instruct file"


def _bad_view_id(data, tmp):
    path = data / "annotations" / "NavGPT_train.json"
    recs = json.loads(path.read_text())
    vp = next(iter(recs[3]["candidate"]))
    recs[3]["candidate"][vp]["viewID"] = 40
    path.write_text(json.dumps(recs))
    return (
        ["tune-qformer", "--backbone", "tiny-random"],
        "NavGPT_train.json",
        rf"record 3: field 'candidate.{vp}.viewID'",
    )


def _unknown_backbone(data, tmp):
    return ["tune-qformer", "--backbone", "flan-t5-xl"], "backbones.json", "unknown backbone"


def _bad_preset(data, tmp):
    (tmp / "p.json").write_text(json.dumps({"epochs": 1, "lr_max": 1}))
    return ["tune-qformer", "--preset", str(tmp / "p.json")], "p.json", "unknown"


def _not_a_demo_world(data, tmp):
    shutil.rmtree(data / "world")
    return ["pretrain-tiny", "--eval-data-dir", str(data)], "world", "not a demo world"


def _stage1_base_gone(data, tmp):
    (tmp / "s1").mkdir()
    (tmp / "s1" / STAGE1_FILE).write_text(json.dumps({"base": {"path": str(tmp / "gone"), "weights_hash": "0" * 64}}))
    return (
        ["extract", "--split", "val_unseen", "--store", str(tmp / "s.zarr"), "--backbone", str(tmp / "s1")],
        STAGE1_FILE,
        "not found",
    )


def test_config_fields_are_range_checked_with_their_own_message(tmp_path):
    from pipeline.common.config import load

    # the old check said "positive int" for warmup_steps (0 is allowed) and "non-negative number" for lr (0 is
    # not), and let a NaN through every float field
    with pytest.raises(InputError, match=r"'warmup_steps'.*an int >= 0, got -1"):
        Stage1Config(warmup_steps=-1)
    with pytest.raises(InputError, match=r"'lr'.*a positive number, got 0"):
        Stage1Config(lr=0)
    for name in ("lr", "weight_decay", "warmup_start_lr"):
        for bad in (float("nan"), float("inf")):
            with pytest.raises(InputError, match=rf"'{name}'.*got {bad}"):
                Stage1Config(**{name: bad})
    preset = tmp_path / "tune.json"
    preset.write_text('{"epochs": true}')
    with pytest.raises(InputError, match=r"tune\.json: field 'epochs': expected a positive int, got True"):
        load(Stage1Config, preset)
    assert Stage1Config(warmup_steps=0, weight_decay=0.0).warmup_steps == 0


@pytest.mark.parametrize(
    "make", [_no_train_file, _bad_view_id, _unknown_backbone, _bad_preset, _not_a_demo_world, _stage1_base_gone]
)
def test_cli_bad_input_is_one_line_exit_2(make, tiny_world, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_world, data)
    args, bad, keyword = make(data, tmp_path)
    out = tmp_path / "o"
    args = (
        [*args]
        + (["--data-dir", str(data)] if args[0] != "pretrain-tiny" else [])
        + (["--out", str(out)] if args[0] != "extract" else [])
    )
    r = CliRunner().invoke(app, args)
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    assert len(lines) == 1 and bad in lines[0] and re.search(keyword, lines[0]), lines
    assert not out.exists() and not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("family", ["t5", "llama"])
def test_lm_loss_is_the_mean_target_token_cross_entropy(family, tmp_path, tiny_backbone):
    """FlanT5: encoder prompt, decoder labels; Vicuna: one causal sequence with the prompt masked out."""
    from pipeline.vlm.tiny import build_tiny_backbone

    path = tiny_backbone if family == "t5" else build_tiny_backbone(tmp_path / "llama", seed=0, family="llama")
    vlm = FrozenVLM.load(path)
    prompt, target = "walk to the sofa", "I see a sofa."
    loss = vlm.lm_loss([prompt], None, [target])
    tok, lm = vlm.tokenizer, vlm.model.language_model
    with torch.no_grad():
        if family == "t5":
            p = tok([prompt], return_tensors="pt")["input_ids"]
            t = tok([target], return_tensors="pt")["input_ids"]  # ends with </s>
            dec = torch.cat([torch.zeros(1, 1, dtype=torch.long), t[:, :-1]], 1)  # decoder start id 0
            logits = lm(input_ids=p, decoder_input_ids=dec).logits[0]
            want = torch.nn.functional.cross_entropy(logits, t[0])
        else:
            p = tok(prompt)["input_ids"]
            t = tok(target, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
            logits = lm(input_ids=torch.tensor([p + t])).logits[0]
            want = torch.nn.functional.cross_entropy(logits[len(p) - 1 : -1], torch.tensor(t))
    assert float(loss) == pytest.approx(float(want), rel=1e-4)
