"""`--latents joint` (policy.joint, pipeline.vlm.joint): the paper's joint prompt re-encoded at every decision,
on the tiny demo world and a tiny backbone of the real architecture."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.common.errors import InputError
from pipeline.r2r.datadir import DataDir
from pipeline.store.extract import ExtractConfig, run_extract
from pipeline.store.latents import LatentStore
from pipeline.vlm import prompts
from pipeline.vlm.backbone import FrozenVLM
from pipeline.vlm.joint import joint_latents
from policy.config import PolicyConfig
from policy.env import NavEnv
from policy.joint import JointEncoder
from policy.model import GASAPolicy
from policy.rollout import rollout

TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2, dropout=0.0, feat_dropout=0.0)


@pytest.fixture(scope="module")
def joint_world(tmp_path_factory, tiny_world, tiny_backbone):
    store = tmp_path_factory.mktemp("joint") / "latents.zarr"
    for split in ("val_unseen", "train"):
        run_extract(ExtractConfig(split, tiny_world, store, backbone_path=tiny_backbone))
    latents = LatentStore(store)
    encoder = JointEncoder.open(latents, tiny_world, "demo", tiny_backbone)
    return DataDir(tiny_world), latents, encoder, tiny_backbone


def _hidden_unpadded(
    vlm: FrozenVLM, instruction: str, tokens: torch.Tensor, rel: list[float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's hidden states of one joint prompt, alone (no batch-mates, no padding): [T, d], and its ids."""
    ids = vlm.tokenizer(
        [prompts.navigation_prompt(instruction, rel, n_query=vlm.num_query_tokens)], return_tensors="pt"
    )
    embeds = vlm.embed(ids["input_ids"], tokens)
    enc = vlm.model.language_model.get_encoder()
    with torch.inference_mode():
        return enc(inputs_embeds=embeds, attention_mask=ids["attention_mask"]).last_hidden_state[0], ids["input_ids"][0]


def test_joint_latents_are_the_prompt_hidden_states_at_the_markers_and_placeholders(joint_world):
    """Batched with a longer prompt (padding) = each prompt alone; the instruction rows lie strictly between [INST]
    and [/INST], candidate c's rows at its own 32 placeholders; and the latents depend on the other candidates."""
    _, _, encoder, _ = joint_world
    vlm = encoder.vlm
    torch.manual_seed(0)
    q, d = vlm.num_query_tokens, vlm.d_model
    a = ("walk past the red table and stop at the door", torch.randn(2, q, d), [0.3, -2.0])
    b = ("go up the stairs, turn left into the kitchen and wait by the sink", torch.randn(3, q, d), [0.0, 1.0, 3.0])
    both = joint_latents(vlm, [a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
    for (text, tokens, rel), got in zip((a, b), both, strict=True):
        hidden, ids = _hidden_unpadded(vlm, text, tokens, rel)
        s, e = [int(torch.nonzero(ids == t)[0]) for t in vlm.inst_ids]
        want_instr = hidden[s + 1 : e].numpy()
        want_views = hidden[ids == vlm.placeholder_id].view(len(rel), q, d).numpy()
        assert got.instruction.shape == (e - s - 1, d) and got.views.shape == (len(rel), q, d)
        np.testing.assert_allclose(got.instruction.astype(np.float32), want_instr, atol=2e-3, rtol=2e-3)
        np.testing.assert_allclose(got.views.astype(np.float32), want_views, atol=2e-3, rtol=2e-3)
    alone = joint_latents(vlm, [a[0]], [a[1][:1]], [a[2][:1]])[0]
    assert np.abs(alone.views[0].astype(np.float32) - both[0].views[0].astype(np.float32)).max() > 1e-2
    assert np.abs(alone.instruction.astype(np.float32) - both[0].instruction.astype(np.float32)).max() > 1e-2


@pytest.mark.parametrize("variant", ["plain", "match"])
def test_joint_loss_pass_equals_the_sequential_decisions(joint_world, variant):
    """The batched loss pass reads each decision's own joint latents (views and a per-decision instruction
    memory): its loss equals the sum of the rollout's inline per-step losses."""
    data, store, encoder, _ = joint_world
    torch.manual_seed(0)
    cfg = TINY if variant == "plain" else dataclasses.replace(TINY, match_bins=4, match_window=3)
    model = GASAPolicy(cfg, store.d_model).eval()
    eps = data.episodes("train")[:5]
    env = NavEnv(data, store, joint=encoder)
    res = rollout(model, env, eps, "argmax", with_loss=True, bf16=False)
    assert len(res.log.joint) == len(res.log) == res.decisions > len(eps)
    assert res.loss.item() == pytest.approx(sum(res.log.inline_ce), rel=1e-4)
    # the joint latents are not the store's: the policy sees other numbers than it would decoupled
    decoupled = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False)
    assert decoupled.loss.item() != pytest.approx(res.loss.item(), rel=1e-3)


def test_blind_joint_prompt_carries_no_pixels(joint_world):
    """Blind: the LLM sees zeros for every image token, so the instruction latents do not change with the views,
    and the policy's view latents are zeros."""
    data, store, encoder, _ = joint_world
    env = NavEnv(data, store, joint=encoder, blind=True)
    eps = data.episodes("val_unseen")[:2]
    states = env.reset(eps)
    cands = [env.candidates(st.episode.scan, st.viewpoint)[0] for st in states]
    blind = encoder.step(states, cands, blind=True)
    seeing = encoder.step(states, cands, blind=False)
    assert all(not j.views.any() for j in blind)
    assert any(np.abs(j.views).max() > 0 for j in seeing)
    assert any(not np.array_equal(x.instruction, y.instruction) for x, y in zip(blind, seeing, strict=True))


def test_joint_refuses_another_image_source_or_backbone(joint_world, tmp_path, tiny_world):
    _, store, _, backbone = joint_world
    with pytest.raises(InputError, match="give the store's image source"):
        JointEncoder.open(store, tiny_world, str(tmp_path), backbone)
    with pytest.raises(InputError, match="must run the store's frozen model"):
        JointEncoder.open(store, tiny_world, "demo", None)  # the shipped tiny-aligned-1800, not the store's
