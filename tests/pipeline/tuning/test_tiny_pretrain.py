"""The pretrained tiny VLM: view labels from the demo geometry, a deterministic pre-training, and the shipped
`tiny` preset describing views of houses it never saw."""

import math

import numpy as np
import pytest

from pipeline.demo.captions import DemoLabeller, Leads, ViewLabels
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.vlm.backbone import FrozenVLM
from pipeline.vlm.presets import resolve_backbone


def test_leads_name_the_target_room(tiny_world):
    lab = DemoLabeller(tiny_world)
    scan = lab.data.scans()[0]
    w = lab.world(scan)
    vps = {v["id"]: v for v in w["viewpoints"]}
    n_checked = 0
    for vp in lab.data.graph(scan).viewpoints:
        for c in viewpoint_candidates(lab.data.graph(scan), vp):
            got, dst = lab.leads_to(scan, vp, c.viewpoint), vps[c.viewpoint]
            if dst["stairs"]:
                assert got == Leads("stairs", "")
            elif dst["room"] is not None:
                assert got == Leads("room", w["rooms"][dst["room"]]["type"])
            else:
                assert got.kind == "doorway" and got.room in {
                    "",
                    *(w["rooms"][r]["type"] for r in w["doors"][dst["door"]]["rooms"]),
                }
            n_checked += 1
    assert n_checked > 20


def test_object_in_front_is_labelled(tiny_world):
    """A big object 1-3 m in front of a viewpoint of its room is among the labels of the view facing it."""
    lab = DemoLabeller(tiny_world)
    found = 0
    for scan in lab.data.scans():
        w = lab.world(scan)
        for vp in w["viewpoints"]:
            for o in w["objects"]:
                dx, dy = o["center"][0] - vp["position"][0], o["center"][1] - vp["position"][1]
                if vp["room"] != o["room"] or not 1.0 < math.hypot(dx, dy) < 3.0 or min(o["size"][:2]) < 0.6:
                    continue
                view = round((math.atan2(dx, dy) % (2 * math.pi)) / (math.pi / 6)) % 12 + 12
                top, bottom = o["center"][2] + o["size"][2] / 2, o["center"][2] - o["size"][2] / 2
                d = math.hypot(dx, dy)
                if (vp["position"][2] - top) / d > math.tan(math.radians(25)) or (bottom - vp["position"][2]) / d > 0.4:
                    continue  # below or above the 60-deg vertical field of view
                assert f"{o['colour']} {o['type']}" in lab.objects_in_view(scan, vp["id"], view), (scan, vp["id"], o)
                found += 1
    assert found >= 5


def test_caption_text():
    v = ViewLabels("s", "v", 12, (Leads("room", "kitchen"), Leads("doorway", "hallway")), ("red table", "blue sofa"))
    assert (
        v.caption()
        == "This way leads to the kitchen and a doorway to the hallway. I can see a red table and a blue sofa."
    )
    assert v.where_text() == "To the kitchen and a doorway to the hallway."
    assert ViewLabels("s", "v", 12, (Leads("stairs", ""),), ()).objects_text() == "I see no furniture."
    assert v.facts() == ("the kitchen", "a doorway to the hallway", "the red table", "the blue sofa")


def test_info_nce_values():
    import torch

    from pipeline.tuning.tiny_pretrain import info_nce

    eye = torch.eye(2)
    # logits [[1, 0], [0, 1]] at temperature 1: each row and column -log(e / (e + 1))
    assert info_nce(eye, eye, torch.eye(2, dtype=torch.bool), 1.0).item() == pytest.approx(math.log1p(math.exp(-1)))
    assert info_nce(eye, eye.flip(0), torch.eye(2, dtype=torch.bool), 1.0).item() == pytest.approx(math.log1p(math.e))
    # two positives in row 0: the target is half on each column; scale does not matter (cosine)
    pos = torch.tensor([[True, True], [False, True]])
    b = torch.tensor([[3.0, 0.0], [0.0, 5.0]])
    want_rows = (
        -0.5 * (math.log(math.e / (math.e + 1)) + math.log(1 / (math.e + 1))) - math.log(math.e / (math.e + 1))
    ) / 2
    want_cols = (
        -math.log(math.e / (math.e + 1)) - 0.5 * (math.log(1 / (math.e + 1)) + math.log(math.e / (math.e + 1)))
    ) / 2
    assert info_nce(eye, b, pos, 1.0).item() == pytest.approx((want_rows + want_cols) / 2)


def test_pretraining_is_deterministic_and_learns(tiny_world, tmp_path):
    from safetensors.torch import load_file

    from pipeline.tuning.tiny_pretrain import PretrainConfig, pretrain_tiny

    cfg = PretrainConfig(
        steps=12,
        batch_size=8,
        text_batch_size=2,
        lr=2e-3,
        warmup_steps=2,
        eval_views=8,
        max_views=48,
        world_seed=5,
        world_size="tiny",
        align_weight=1.0,
    )
    runs = [pretrain_tiny(cfg, tmp_path / f"run{i}", tiny_world, echo=lambda *_: None) for i in range(2)]
    a, b = (load_file(tmp_path / f"run{i}" / "model.safetensors") for i in range(2))
    assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)
    assert runs[0]["final_loss"] == runs[1]["final_loss"] < 0.8 * runs[0]["first_loss"]
    assert runs[0]["final_alignment_loss"] < runs[0]["first_alignment_loss"]
    vlm = FrozenVLM.load(tmp_path / "run0")  # a normal backbone dir: NavGPT-2's tokens are already in it
    assert vlm.new_token_ids == [] and vlm.placeholder_id == vlm.tokenizer.convert_tokens_to_ids("<image>")


def _shipped_scores(world, names: tuple[str, ...], score) -> dict[str, dict[str, float]]:
    """`score(vlm, pixels, labels)` of each shipped backbone on 48 val_unseen views of `world` (new houses)."""
    from pipeline.tuning.tiny_pretrain import render_views

    lab = DemoLabeller(world)
    labels = lab.split_labels("val_unseen")
    labels = [labels[i] for i in np.random.default_rng(0).choice(len(labels), 48, replace=False)]
    scores = {}
    for name in names:
        vlm = FrozenVLM.load(resolve_backbone(name))
        scores[name] = score(vlm, render_views(lab, labels, vlm), labels)
    return scores


@pytest.mark.slow
def test_shipped_tiny_describes_unseen_houses(tiny_world):
    """The shipped `tiny` names where a view leads on a world generated with another size (new houses); the
    random one cannot."""
    from pipeline.tuning.tiny_pretrain import caption_scores, describe

    scores = _shipped_scores(
        tiny_world, ("tiny", "tiny-random"), lambda vlm, pixels, labels: caption_scores(describe(vlm, pixels), labels)
    )
    assert scores["tiny"]["destination_acc"] >= 50.0, scores
    assert scores["tiny-random"]["destination_acc"] <= 5.0, scores


@pytest.mark.slow
def test_shipped_tiny_aligned_puts_views_and_phrases_in_one_space(tiny_world):
    """The shipped `tiny-aligned` and `tiny-aligned-1800` (`pretrain-tiny --align-weight 1`, 600 and 1,800 steps):
    on new houses, the fact phrase whose latent is nearest a view's is one of its facts far above chance; the
    caption-only `tiny` is near chance."""
    from pipeline.tuning.tiny_pretrain import fact_retrieval

    scores = _shipped_scores(tiny_world, ("tiny-aligned", "tiny-aligned-1800", "tiny"), fact_retrieval)
    assert scores["tiny-aligned"]["fact_top1"] >= 50.0, scores
    assert scores["tiny-aligned-1800"]["fact_top1"] >= 50.0, scores
    assert scores["tiny"]["fact_top1"] <= 20.0, scores


def test_recreate_command_names_every_non_default_option():
    """The recipe's command re-creates the backbone as written: a 1,800-step aligned run must say --steps 1800."""
    from typer.testing import CliRunner

    from cli import app
    from pipeline.tuning.tiny_pretrain import CLI_OPTIONS, PretrainConfig, recreate_command

    assert recreate_command(PretrainConfig(), "w", "demo") == "navgpt2 pretrain-tiny --out w --eval-data-dir demo"
    cfg = PretrainConfig(steps=1800, seed=3, world_seed=7, align_weight=0.5)
    assert recreate_command(cfg, "w", None) == (
        "navgpt2 pretrain-tiny --out w --steps 1800 --world-seed 7 --seed 3 --align-weight 0.5"
    )
    assert recreate_command(PretrainConfig(steps=1_000_000, align_weight=1.0), "w", None) == (
        "navgpt2 pretrain-tiny --out w --steps 1000000 --align-weight 1"
    )
    help_text = CliRunner().invoke(app, ["pretrain-tiny", "--help"], terminal_width=200).output
    assert all(flag in help_text for flag, _ in CLI_OPTIONS), help_text


def test_out_must_be_new_empty_or_an_earlier_output(tmp_path):
    """A foreign directory is refused before any training, and kept; an earlier output is replaced whole."""
    from pipeline.common.errors import InputError
    from pipeline.tuning.tiny_pretrain import PretrainConfig, pretrain_tiny

    cfg = PretrainConfig(steps=1, batch_size=2, text_batch_size=2, warmup_steps=1, max_views=8, world_size="tiny")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="non-empty directory without navgpt2_backbone.json"):
        pretrain_tiny(cfg, mine, echo=lambda *_: None)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    out = tmp_path / "tiny"
    pretrain_tiny(cfg, out, echo=lambda *_: None)
    (out / "stale.txt").write_text("from the first run")
    pretrain_tiny(cfg, out, echo=lambda *_: None)
    assert not (out / "stale.txt").exists() and (out / "navgpt2_backbone.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "tiny"]
