"""The `official` variant against tensors recorded from the official NavGPT-2 code (../shared/data/official_policy:
a tiny perturbed model, 4 R2R episodes, 5 decision steps, fusions global and dynamic)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from policy.batch import POSE_DIM, GraphBatch, InstructionBatch, LocalBatch, PanoramaBatch
from policy.official import load_official, run_official_step
from policy.official_model import fuse_logits

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "official_policy"
TOL = 1e-5  # fp32 absolute


@pytest.fixture(scope="module")
def reference():
    files = [DATA / f for f in ("official_state_dict.safetensors", "inputs.safetensors", "outputs.safetensors")]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        pytest.skip(f"official reference data missing: {', '.join(missing)}")
    heads = json.loads((DATA / "config.json").read_text())["overrides"]["num_attention_heads"]
    return heads, *(load_file(str(f)) for f in files)


def _steps(inputs: dict) -> list[int]:
    return sorted({int(k.split("/")[0].removeprefix("step")) for k in inputs})


@pytest.mark.parametrize("fusion", ["global", "dynamic"])
def test_every_output_and_intermediate_matches_the_official_forward(reference, fusion):
    heads, state, inputs, outputs = reference
    model = load_official(state, heads, dynamic=fusion == "dynamic")
    worst: dict[str, float] = {}
    for t in _steps(inputs):
        x = {k.split("/", 1)[1]: v for k, v in inputs.items() if k.startswith(f"step{t}/")}
        got = run_official_step(model, x, fusion)
        want = {k.split("/", 2)[2]: v for k, v in outputs.items() if k.startswith(f"{fusion}/step{t}/")}
        assert set(want) <= set(got), sorted(set(want) - set(got))
        for name, ref in want.items():
            out = got[name]
            assert out.shape == ref.shape, (t, name, out.shape, ref.shape)
            if ref.dtype == torch.bool:
                assert torch.equal(out, ref), (t, name)
                continue
            inf = torch.isinf(ref)
            assert torch.equal(torch.isinf(out), inf) and torch.equal(out[inf], ref[inf]), (t, name)
            err = float((out[~inf] - ref[~inf]).abs().max()) if (~inf).any() else 0.0
            worst[name] = max(worst.get(name, 0.0), err)
    bad = {k: v for k, v in worst.items() if v > TOL}
    assert not bad, bad
    expected = {"pano_embeds", "gmap_embeds", "global_logits", "debug/token_merge_out", "debug/graph_sprels"}
    if fusion == "dynamic":
        expected |= {"vp_embeds", "local_logits", "fused_logits", "fuse_weights", "debug/local_layer1_out"}
    assert expected <= set(worst)


def test_a_state_dict_path_runs_and_the_global_model_holds_the_official_global_keys(reference):
    heads, state, inputs, outputs = reference
    keys_global = json.loads((DATA / "config.json").read_text())["keys"]["global"]
    read = {k for k in keys_global if not k.startswith(("llm.", "img_embeddings.nav_type_embedding."))}
    assert set(load_official(state, heads, dynamic=False).state_dict()) == read
    x = {k.split("/", 1)[1]: v for k, v in inputs.items() if k.startswith("step0/")}
    got = run_official_step(DATA / "official_state_dict.safetensors", x, "dynamic", heads=heads)
    assert torch.equal(torch.isinf(got["fused_logits"]), torch.isinf(outputs["dynamic/step0/fused_logits"]))


def test_the_training_interface_gives_the_official_logits(reference):
    """encode_instruction / encode_panorama / score_nodes on our batch layout (14-d node positions, [STOP] target
    half zero; LocalBatch with node 0 at padding, as the rollout writes it) = the official outputs."""
    heads, state, inputs, outputs = reference
    for fusion in ("global", "dynamic"):
        model = load_official(state, heads, dynamic=fusion == "dynamic")
        for t in _steps(inputs):
            x = {k.split("/", 1)[1]: v for k, v in inputs.items() if k.startswith(f"step{t}/")}
            lens, masks, visited = x["view_lens"], x["gmap_masks"], x["gmap_visited_masks"]
            b, n = len(lens), int(lens.max())
            cand_mask = torch.arange(n)[None] < lens[:, None]
            views = torch.zeros(b, n, model.cfg.n_query, model.d_llm)
            views[cand_mask] = x["view_llm_fts"].reshape(-1, model.cfg.n_query, model.d_llm)
            with torch.no_grad():
                memory = model.encode_instruction(InstructionBatch(x["text_embeds"], x["text_masks"]))
                pano = model.encode_panorama(PanoramaBatch(views, x["loc_fts"], cand_mask))
                want = outputs[f"{fusion}/step{t}/pano_embeds"]
                assert (pano - want)[cand_mask].abs().max() <= TOL
                pos = torch.cat([torch.zeros_like(x["gmap_pos_fts"]), x["gmap_pos_fts"]], -1)
                pos[:, 0, POSE_DIM:] = 0.0
                graph = GraphBatch(
                    x["gmap_img_embeds"], x["gmap_step_ids"], pos, masks, masks & ~visited, x["gmap_pair_dists"]
                )
                local = None
                if fusion == "dynamic":
                    cand_node = x["vp_cand_gmap_index"][:, 1:].clamp(min=0)
                    local = LocalBatch(x["vp_img_embeds"][:, 1:], x["vp_masks"][:, 1:], cand_node)
                logits = model.score_nodes(graph, memory, local)
            want = outputs[f"{fusion}/step{t}/{'fused' if local is not None else 'global'}_logits"]
            finite = torch.isfinite(want)
            assert torch.equal(torch.isfinite(logits), finite), (fusion, t)
            assert (logits - want)[finite].abs().max() <= TOL, (fusion, t)


def _official_fusion_loop(global_logits, local_logits, gmap_vpids, visited, vp_cand_vpids):
    """NavGPTAction.forward_per_step's fusion, transcribed from the official code (lists of vpids per sample)."""
    fused = torch.clone(global_logits)
    fused[:, 0] += local_logits[:, 0]
    for i in range(len(gmap_vpids)):
        visited_nodes = {vp for vp, m in zip(gmap_vpids[i], visited[i], strict=False) if m}
        tmp, bw = {}, 0
        for j, cand in enumerate(vp_cand_vpids[i]):
            if j > 0:
                if cand in visited_nodes:
                    bw += local_logits[i, j]
                else:
                    tmp[cand] = local_logits[i, j]
        for j, vp in enumerate(gmap_vpids[i]):
            if j > 0 and vp not in visited_nodes:
                fused[i, j] += tmp.get(vp, bw)
    return fused


def test_fusion_matches_the_official_loop_with_several_visited_candidates():
    gen = torch.Generator().manual_seed(0)
    b, g, n = 3, 9, 5
    gmap_masks = torch.arange(g)[None] < torch.tensor([[9], [7], [4]])
    visited = torch.zeros(b, g, dtype=torch.bool)
    visited[0, [1, 2, 5]] = visited[1, [1, 3]] = visited[2, 1] = True
    # candidates (gmap indices): sample 0 sees 3 visited nodes + 2 ghosts; 1 sees 2 visited; 2 sees ghosts only
    cands = [[1, 2, 5, 3, 6], [3, 1, 4], [2, 3]]
    index = torch.full((b, 1 + n), -1)
    vp_masks = torch.zeros(b, 1 + n, dtype=torch.bool)
    for i, c in enumerate(cands):
        index[i, 1 : 1 + len(c)] = torch.tensor(c)
        vp_masks[i, : 1 + len(c)] = True
    glob = torch.randn(b, g, generator=gen).masked_fill(visited | ~gmap_masks, float("-inf"))
    local = torch.randn(b, 1 + n, generator=gen).masked_fill(~vp_masks, float("-inf"))
    vpids = [[None, *(f"v{j}" for j in range(1, int(m.sum())))] for m in gmap_masks]
    vp_cand_vpids = [[None, *(f"v{j}" for j in c)] for c in cands]
    want = _official_fusion_loop(glob, local, vpids, visited, vp_cand_vpids)
    got = fuse_logits(glob, local, gmap_masks, visited, vp_masks, index)
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    assert torch.allclose(got[torch.isfinite(want)], want[torch.isfinite(want)], atol=1e-6, rtol=0)


def test_the_official_variant_trains_and_its_checkpoint_loads(grid_dir, tmp_path):
    from pipeline.store.latents import LatentStore
    from pipeline.store.synthetic import write_random_store
    from policy.checkpoint import load_policy
    from policy.config import PolicyConfig, TrainConfig
    from policy.official_model import OfficialGASAPolicy
    from policy.train import train_policy

    store = write_random_store(tmp_path / "store", grid_dir, ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    policy = PolicyConfig(
        variant="official", hidden=16, heads=2, ffn=32, pano_layers=1, graph_layers=1, dynamic_fusion=True
    )
    cfg = TrainConfig(iterations=2, batch_size=2, eval_every=2, eval_limit=2, threads=1, policy=policy)
    summary = train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    assert summary.iterations == 2 and torch.isfinite(torch.tensor(summary.final_loss))
    model, meta = load_policy(tmp_path / "run" / "last.safetensors", LatentStore(store))
    assert isinstance(model, OfficialGASAPolicy) and meta.train.policy.variant == "official"
    assert "policy.global_encoder.x_layers.0.visual_attention.att.key.weight" in model.state_dict()


def test_the_official_variant_refuses_what_it_does_not_implement():
    from pipeline.common.errors import InputError
    from policy.config import PolicyConfig

    for bad in ({"ablation": "no-policy"}, {"match_bins": 4}, {"attention": "sdpa"}):
        with pytest.raises(InputError, match="variant 'official' needs ablation 'full'"):
            PolicyConfig(variant="official", **bad)
    with pytest.raises(InputError, match="expected one of navgpt2, official"):
        PolicyConfig(variant="duet")
