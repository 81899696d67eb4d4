"""`OfficialGASAPolicy`: the official NavGPT-2 policy network (`PolicyConfig.variant = "official"`).

The function of the official `NavGPT` (GengzeZhou/NavGPT-2 @ 1f535cb, map_nav_src/models/NavGPT_model.py) in
per-step mode: `img_embeddings` = ImageEmbeddings.forward_per_step, `policy` = NavGPTAction.forward_per_step.
Its state dict keys are the official checkpoint's (`policy.official.from_official_state_dict`); it has the
interface of `policy.model.GASAPolicy`, so training and evaluation run it unchanged. Where it differs from
our default variant (`policy.model`), it follows the official code:

- every view adds row 1 of `token_type_embeddings` before `layer_norm`;
- the pano encoder's FFN is 3072 wide whatever `ffn` is; its padded rows are not zeroed (they are never read:
  every later attention masks them as keys);
- graph nodes take 7-d positions (`official_positions`), [STOP] = [0, 1, 0, 1, 0, 0, 0];
- masks are additive `(1 - mask) * -10000`, separate Q/K/V projections, no token packing;
- dynamic fusion follows the official loop: a ghost node that is not a current candidate gets the summed local
  logits of the candidates that are VISITED nodes (`gmap_visited_masks`), and local logits are -inf at padding.

Deliberate differences, none changing the function: the text keys/values are projected once per episode
(`encode_instruction`), not in every layer at every step; `feat_dropout` (our agent-side feature dropout;
the official agent has none) applies to the view latents in training as in the default variant; attention
scales the queries before the product (`policy.layers.attend`), the official code the scores after it (equal up
to fp32 rounding). Only `ablation="full"` (no `single_action_head`), no match features and the "math"
attention kernel are supported (`PolicyConfig` refuses the rest).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from policy.batch import LOC_DIM, POSE_DIM, GraphBatch, InstructionBatch, LocalBatch, PanoramaBatch
from policy.config import PolicyConfig
from policy.layers import LN_EPS, ClsHead, Dropout, bert_init
from policy.model import InstructionMemory
from policy.official_layers import Encoder, PanoEncoder, extend_neg_masks

STOP_POSITION = (0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0)  # GraphMap.get_pos_fts of vpid None: sin 0, cos 0, 0 m, 0 hops
Trace = dict[str, Tensor] | None  # filled with the official hook names (`debug/...`) when a dict is given


def official_positions(pos_features: Tensor) -> Tensor:
    """Our graph positions [B, N, 14] -> the official `gmap_pos_fts` [B, N, 7].

    `policy.batch.location_features` puts `GraphMap.get_pos_fts(current, node)` in the target half [7:]; the
    official [STOP] row is `STOP_POSITION` where ours has zeros; padding rows stay 0."""
    pos = pos_features[..., POSE_DIM:].clone()
    pos[:, 0] = pos.new_tensor(STOP_POSITION)
    return pos


class ImageEmbeddings(nn.Module):
    """NavGPT_model.ImageEmbeddings (llm_token_merge='linear', use_clip_img_emb=False, no objects).

    `nav_type_embedding` is saved by the official code but never read (its use is commented out in
    forward_per_step), so it is not a module here (`policy.official.OFFICIAL_UNREAD`)."""

    def __init__(self, cfg: PolicyConfig, d_llm: int) -> None:
        super().__init__()
        h = cfg.hidden
        self.vp_proj = nn.Sequential(nn.Linear(d_llm, h), nn.LayerNorm(h, eps=LN_EPS))
        self.token_merge = nn.Conv1d(cfg.n_query, 1, kernel_size=1)
        self.img_linear = nn.Linear(h, h)
        self.img_layer_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.loc_linear = nn.Linear(LOC_DIM, h)
        self.loc_layer_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.token_type_embeddings = nn.Embedding(2, h)
        self.layer_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.dropout = Dropout(cfg.dropout)
        self.pano_encoder = PanoEncoder(cfg.pano_layers, h, cfg.heads, cfg.dropout) if cfg.pano_layers else None

    def forward(self, merged: Tensor, loc_fts: Tensor, pano_masks: Tensor, trace: Trace = None) -> Tensor:
        """forward_per_step after the token merge: merged [B, N, H] (zeros at padding, pad_tensors_wgrad),
        loc_fts [B, N, 14], pano_masks [B, N] bool -> pano_embeds [B, N, H]."""
        token_type = self.token_type_embeddings.weight[1]  # token_type_embeddings(torch.ones(1, 1))
        x = self.img_layer_norm(self.img_linear(merged)) + self.loc_layer_norm(self.loc_linear(loc_fts))
        x = self.dropout(self.layer_norm(x + token_type))
        if trace is not None:
            trace["debug/pano_encoder_in"] = x
        return x if self.pano_encoder is None else self.pano_encoder(x, ~pano_masks)


class NavGPTAction(nn.Module):
    """NavGPT_model.NavGPTAction (global_cross_attn=True, graph_sprels=True), per-step mode."""

    def __init__(self, cfg: PolicyConfig, d_llm: int) -> None:
        super().__init__()
        h = cfg.hidden
        self.gmap_pos_embeddings = nn.Sequential(nn.Linear(POSE_DIM, h), nn.LayerNorm(h, eps=LN_EPS))
        self.gmap_step_embeddings = nn.Embedding(cfg.step_table, h)
        self.global_encoder = Encoder(cfg.graph_layers, h, cfg.heads, cfg.ffn, d_llm, cfg.dropout)
        self.sprel_linear = nn.Linear(1, 1)
        self.global_sap_head = ClsHead(h)
        self.local_encoder = self.local_sap_head = self.sap_fuse_linear = None
        if cfg.dynamic_fusion:  # fusion != 'global'
            self.local_encoder = Encoder(cfg.graph_layers, h, cfg.heads, cfg.ffn, d_llm, cfg.dropout)
            self.local_sap_head = ClsHead(h)
            self.sap_fuse_linear = ClsHead(h, input_size=2 * h)

    def text_layers(self) -> list:
        """Every GraphLXRTXLayer in InstructionMemory order: the global encoder's, then the local encoder's."""
        local = list(self.local_encoder.x_layers) if self.local_encoder is not None else []
        return [*self.global_encoder.x_layers, *local]

    def forward(
        self,
        memory: InstructionMemory,
        gmap: tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor],
        vp: tuple[Tensor, Tensor, Tensor] | None,
        trace: Trace = None,
    ) -> dict[str, Tensor]:
        """forward_per_step. gmap = (gmap_img_embeds [B, G, H], gmap_step_ids [B, G], gmap_pos_fts [B, G, 7],
        gmap_masks [B, G], gmap_pair_dists [B, G, G] metres, gmap_visited_masks [B, G]); vp = (vp_img_embeds
        [B, 1+N, H], vp_masks [B, 1+N], vp_cand_gmap_index [B, 1+N] long, -1 at [STOP] and padding), given iff
        dynamic. Returns the official `outs` names: gmap_embeds, global_logits, and with vp: vp_embeds,
        local_logits, fused_logits; with `trace`, also global_head_raw, local_head_raw, fuse_weights."""
        img, step_ids, pos, masks, dists, visited = gmap
        kv = list(zip(memory.keys.unbind(0), memory.values.unbind(0), strict=True))
        x = img + self.gmap_step_embeddings(step_ids) + self.gmap_pos_embeddings(pos)
        sprels = self.sprel_linear(dists.float()[..., None]).squeeze(3).unsqueeze(1)  # [B, 1, G, G]
        if trace is not None:
            trace["debug/global_encoder_in"], trace["debug/graph_sprels"] = x, sprels
        self_bias = extend_neg_masks(masks) + sprels
        for i, layer in enumerate(self.global_encoder.x_layers):
            x = layer(x, kv[i], memory.bias, self_bias)
            if trace is not None:
                trace[f"debug/global_layer{i}_out"] = x
        global_raw = self.global_sap_head(x).float()  # [B, G]
        out = {"gmap_embeds": x}
        if trace is not None:
            trace["global_head_raw"] = global_raw
        if vp is None:
            out["global_logits"] = global_raw.masked_fill(visited | ~masks, float("-inf"))
            return out
        assert self.local_encoder is not None and self.local_sap_head is not None and self.sap_fuse_linear
        vp_x, vp_masks, cand_index = vp
        vp_bias = extend_neg_masks(vp_masks)
        n_global = len(self.global_encoder.x_layers)
        for i, layer in enumerate(self.local_encoder.x_layers):
            vp_x = layer(vp_x, kv[n_global + i], memory.bias, vp_bias)
            if trace is not None:
                trace[f"debug/local_layer{i}_out"] = vp_x
        weights = torch.sigmoid(self.sap_fuse_linear(torch.cat([x[:, 0], vp_x[:, 0]], 1)).float())[:, None]
        local_raw = self.local_sap_head(vp_x).float()  # [B, 1+N]
        global_logits = (global_raw * weights).masked_fill(visited | ~masks, float("-inf"))
        local_logits = (local_raw * (1 - weights)).masked_fill(~vp_masks, float("-inf"))
        if trace is not None:
            trace["local_head_raw"], trace["fuse_weights"] = local_raw, weights
        out.update(vp_embeds=vp_x, global_logits=global_logits, local_logits=local_logits)
        out["fused_logits"] = fuse_logits(global_logits, local_logits, masks, visited, vp_masks, cand_index)
        return out


def fuse_logits(
    global_logits: Tensor, local_logits: Tensor, gmap_masks: Tensor, visited: Tensor, vp_masks: Tensor, index: Tensor
) -> Tensor:
    """The official fusion loop of NavGPTAction.forward_per_step, vectorised: [B, G] fused logits.

    fused = global; fused[:, 0] += local[:, 0]; every real, unvisited node j >= 1 adds the local logit of the
    candidate that is node j, or, if none is, bw = the sum of the local logits of the candidates that are visited
    nodes (0 if none). Visited nodes and padding keep -inf. `index` [B, 1+N]: gmap index of each local slot."""
    cand_real = vp_masks[:, 1:] & (index[:, 1:] >= 0)  # [B, N]
    node = index[:, 1:].clamp(min=0)
    local = torch.where(cand_real, local_logits[:, 1:], torch.zeros_like(local_logits[:, 1:]))
    cand_visited = visited.gather(1, node) & cand_real
    backtrack = torch.where(cand_visited, local, torch.zeros_like(local)).sum(1, keepdim=True)  # [B, 1]
    direct_mask = cand_real & ~cand_visited
    direct = torch.zeros_like(global_logits).scatter_add(1, node, torch.where(direct_mask, local, 0.0))
    covered = torch.zeros_like(global_logits).scatter_add(1, node, direct_mask.float()) > 0
    add = torch.where(covered, direct, backtrack)
    add = torch.where(gmap_masks & ~visited, add, torch.zeros_like(add))
    add[:, 0] = local_logits[:, 0]
    return global_logits + add


class OfficialGASAPolicy(nn.Module):
    """The official network behind the `policy.model.GASAPolicy` interface; see the module docstring."""

    def __init__(self, cfg: PolicyConfig, d_llm: int) -> None:
        super().__init__()
        if d_llm < 1:
            raise ValueError(f"OfficialGASAPolicy: d_llm must be positive, got {d_llm}")
        self.cfg, self.d_llm = cfg, d_llm
        self.img_embeddings = ImageEmbeddings(cfg, d_llm)
        self.policy = NavGPTAction(cfg, d_llm)
        self.feat_drop = Dropout(cfg.feat_dropout)
        self.apply(bert_init)  # BertPreTrainedModel.init_weights; MHA in_proj and Conv1d keep torch's init

    def encode_instruction(self, instr: InstructionBatch) -> InstructionMemory:
        """Every GraphLXRTXLayer's text keys/values [X, B, h, L, dh] and the `extend_neg_masks` bias [B, 1, 1, L]."""
        latents, mask = instr
        if latents.shape[-1] != self.d_llm or mask.shape != latents.shape[:2]:
            raise ValueError(f"encode_instruction: latents {tuple(latents.shape)} / mask {tuple(mask.shape)}")
        kv = [layer.text_keys_values(latents) for layer in self.policy.text_layers()]
        keys, values = (torch.stack(t) for t in zip(*kv, strict=True))
        return InstructionMemory(keys, values, extend_neg_masks(mask))

    def merge_views(self, views: Tensor, trace: Trace = None) -> Tensor:
        """vp_proj then token_merge: [n, Q, D] view tokens -> [n, H]."""
        n, q, d = views.shape
        if q != self.cfg.n_query or d != self.d_llm:
            raise ValueError(f"merge_views: view_latents {tuple(views.shape)}, want [n, {self.cfg.n_query}, {d}]")
        merged = self.img_embeddings.token_merge(self.img_embeddings.vp_proj(self.feat_drop(views)))  # [n, 1, H]
        if trace is not None:
            trace["debug/token_merge_out"] = merged
        return merged.squeeze(1)

    def encode_panorama(self, pano: PanoramaBatch, merged: Tensor | None = None, trace: Trace = None) -> Tensor:
        """pano_embeds [B, C, H] of the current candidates (padded rows computed, not zeroed); `merged` as in
        GASAPolicy.encode_panorama (`merge_views` of the real candidates, in mask order)."""
        views, mask = pano.view_latents, pano.mask
        b, c = mask.shape
        real = mask.reshape(-1).nonzero().squeeze(1)
        if merged is None:
            if views is None:
                raise ValueError("encode_panorama: needs view_latents or merged")
            merged = self.merge_views(views.reshape(b * c, *views.shape[2:])[real], trace)
        x = merged.new_zeros(b * c, merged.shape[-1]).index_copy(0, real, merged).view(b, c, -1)
        return self.img_embeddings(x, pano.loc_features, mask, trace)

    def score_nodes(self, graph: GraphBatch, memory: InstructionMemory, local: LocalBatch | None = None) -> Tensor:
        """[B, N] logits over [STOP] + nodes: global_logits (fusion 'global') or fused_logits (dynamic)."""
        if (local is not None) != self.cfg.dynamic_fusion:
            raise ValueError(f"score_nodes: local given={local is not None}, dynamic_fusion={self.cfg.dynamic_fusion}")
        visited = graph.node_mask & ~graph.action_mask
        gmap = (graph.node_embeds, graph.step_ids, official_positions(graph.pos_features), graph.node_mask)
        vp = None
        if local is not None:
            cand, cand_mask, cand_node = local
            ones = cand_mask.new_ones(cand_mask.shape[0], 1)
            index = torch.cat([-ones.long(), torch.where(cand_mask, cand_node, -1)], 1)
            vp = (torch.cat([torch.zeros_like(cand[:, :1]), cand], 1), torch.cat([ones, cand_mask], 1), index)
        out = self.policy(memory, (*gmap, graph.distances_m, visited), vp)
        return out["fused_logits" if local is not None else "global_logits"]


__all__ = ["OfficialGASAPolicy", "fuse_logits", "official_positions"]
