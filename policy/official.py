"""The official NavGPT-2 checkpoint's key names, and one official decision step on official-named tensors.

`OfficialGASAPolicy` (`policy.official_model`) is built so that its state dict keys ARE the official
`NavGPT.state_dict()` keys (GengzeZhou/NavGPT-2 @ 1f535cb, `Seq2SeqAgent.save`: `img_embeddings.*` =
ImageEmbeddings, `policy.*` = NavGPTAction), so the name mapping is the identity, less:

- `OFFICIAL_UNREAD`: keys the official code saves but never reads in a forward pass (`nav_type_embedding`,
  whose use is commented out in forward_per_step; `llm.vp_pos_embeddings`, used only with --qformer_pos_emb,
  default off); they are dropped on import;
- `OFFICIAL_LOCAL`: the local branch and fusion head, which a `fusion='global'` model does not have (the
  official global model loads the subset of a dynamic checkpoint's keys, as here);
- the `module.` prefix of a checkpoint saved under DDP (world_size > 1), stripped as the official load() does.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import Tensor

from policy.batch import InstructionBatch, PanoramaBatch
from policy.config import PolicyConfig
from policy.official_model import OfficialGASAPolicy

OFFICIAL_UNREAD = ("img_embeddings.nav_type_embedding.", "llm.vp_pos_embeddings.")
OFFICIAL_LOCAL = ("policy.local_encoder.", "policy.local_sap_head.", "policy.sap_fuse_linear.")
DDP_PREFIX = "module."
FUSIONS = ("global", "dynamic")


def our_name(official: str, dynamic: bool) -> str | None:
    """The `OfficialGASAPolicy` key of an official checkpoint key; None for a key it does not hold."""
    name = official.removeprefix(DDP_PREFIX)
    if name.startswith(OFFICIAL_UNREAD) or (not dynamic and name.startswith(OFFICIAL_LOCAL)):
        return None
    return name


def official_name(ours: str) -> str:
    """The official checkpoint key of an `OfficialGASAPolicy` key (the identity: the modules are named so)."""
    return ours


def from_official_state_dict(state: Mapping[str, Tensor], dynamic: bool) -> dict[str, Tensor]:
    """An official `NavGPT` state dict -> `OfficialGASAPolicy.load_state_dict` input (dynamic or global)."""
    out = {}
    for key, value in state.items():
        name = our_name(key, dynamic)
        if name is not None:
            out[name] = value
    return out


def _count(state: Mapping[str, Tensor], prefix: str) -> int:
    return len({k[len(prefix) :].split(".")[0] for k in state if k.startswith(prefix)})


def official_config(state: Mapping[str, Tensor], heads: int, dynamic: bool) -> tuple[PolicyConfig, int]:
    """(PolicyConfig, d_llm) of an official state dict; `heads` (num_attention_heads) is not in its shapes."""
    s = {k.removeprefix(DDP_PREFIX): v for k, v in state.items()}
    vp = s["img_embeddings.vp_proj.0.weight"]  # [H, C]
    cfg = PolicyConfig(
        variant="official",
        hidden=vp.shape[0],
        heads=heads,
        pano_layers=_count(s, "img_embeddings.pano_encoder.layers."),
        graph_layers=_count(s, "policy.global_encoder.x_layers."),
        ffn=s["policy.global_encoder.x_layers.0.visn_inter.dense.weight"].shape[0],
        step_table=s["policy.gmap_step_embeddings.weight"].shape[0],
        n_query=s["img_embeddings.token_merge.weight"].shape[1],
        dynamic_fusion=dynamic,
    )
    return cfg, vp.shape[1]


def load_official(state: str | Path | Mapping[str, Tensor], heads: int, dynamic: bool) -> OfficialGASAPolicy:
    """An eval-mode `OfficialGASAPolicy` holding an official state dict (a .safetensors path or a mapping);
    strict: a missing or unexpected key raises."""
    tensors = load_file(str(state)) if isinstance(state, (str, Path)) else state
    cfg, d_llm = official_config(tensors, heads, dynamic)
    model = OfficialGASAPolicy(cfg, d_llm)
    model.load_state_dict(from_official_state_dict(tensors, dynamic), strict=True)
    return model.eval()


def run_official_step(
    model_or_state: OfficialGASAPolicy | str | Path | Mapping[str, Tensor],
    inputs: Mapping[str, Tensor],
    fusion: str = "global",
    heads: int | None = None,
) -> dict[str, Tensor]:
    """One official decision (`NavGPT` per-step mode: ImageEmbeddings, then NavGPTAction) in eval mode.

    `inputs`: one step's tensors under the official batch names (view_llm_fts [n * Q, C], loc_fts, view_lens,
    text_embeds, text_masks, gmap_img_embeds, gmap_step_ids, gmap_pos_fts [B, G, 7], gmap_masks,
    gmap_pair_dists, gmap_visited_masks, and for dynamic vp_img_embeds, vp_masks, vp_cand_gmap_index).
    Returns the official outputs (pano_embeds, pano_masks, gmap_embeds, global_logits; dynamic: vp_embeds,
    local_logits, fused_logits) and the intermediates the official forward hooks see (`debug/...`,
    global_head_raw, local_head_raw, fuse_weights). With fusion 'global' a dynamic model runs its global branch
    alone, as the official global model does with the subset of the keys. `heads` is needed for a state dict.
    """
    if fusion not in FUSIONS:
        raise ValueError(f"run_official_step: fusion must be one of {FUSIONS}, got {fusion!r}")
    dynamic = fusion == "dynamic"
    if isinstance(model_or_state, OfficialGASAPolicy):
        model = model_or_state.eval()
        if dynamic and not model.cfg.dynamic_fusion:
            raise ValueError("run_official_step: fusion 'dynamic' needs a model with dynamic_fusion")
    else:
        if heads is None:
            raise ValueError("run_official_step: a state dict needs heads (num_attention_heads)")
        model = load_official(model_or_state, heads, dynamic)
    x = inputs
    trace: dict[str, Tensor] = {}
    with torch.no_grad():
        memory = model.encode_instruction(InstructionBatch(x["text_embeds"], x["text_masks"]))
        views = x["view_llm_fts"].reshape(-1, model.cfg.n_query, model.d_llm)
        merged = model.merge_views(views, trace)
        lens = x["view_lens"]
        pano_masks = torch.arange(int(lens.max()))[None, :] < lens[:, None]  # ops.gen_seq_masks
        pano = model.encode_panorama(PanoramaBatch(None, x["loc_fts"], pano_masks), merged, trace)
        gmap = tuple(x[f"gmap_{k}"] for k in ("img_embeds", "step_ids", "pos_fts", "masks", "pair_dists"))
        vp = (x["vp_img_embeds"], x["vp_masks"], x["vp_cand_gmap_index"]) if dynamic else None
        out = model.policy(memory, (*gmap, x["gmap_visited_masks"]), vp, trace)
    return {"pano_embeds": pano, "pano_masks": pano_masks, **out, **trace}


__all__ = [
    "OFFICIAL_LOCAL",
    "OFFICIAL_UNREAD",
    "from_official_state_dict",
    "load_official",
    "official_config",
    "official_name",
    "our_name",
    "run_official_step",
]
