"""The GASA topological-graph policy of NavGPT-2 (Zhou et al., ECCV 2024, Sec. 3.2), DUET-style.

Three calls per episode/step, so that nothing unchanging is recomputed:

- `encode_instruction` once per episode: every cross-attention layer's keys/values, projected from the
  cached LLM latents by ONE stacked Linear. The official code (DUET `BertOutAttention`, NavGPT-2
  `GraphLXRTXLayer` with `ctx_dim=llm_ctx_size`) re-projects the unchanging instruction in every layer at
  every step: 44% of its forward FLOPs at XL width. Same function, computed once.
- `encode_panorama` per step: the current candidates' view tokens merged into one vector each (NavGPT-2
  `ImageEmbeddings.forward_per_step`, `llm_token_merge='linear'`), plus location features, then a 2-layer
  pre-LN transformer over the candidates. Optionally (`match_bins` > 0, off as in the paper) plus the
  parameter-free view-instruction match features of `policy.match`, or those alone (`match_only`).
- `score_nodes` per step: DUET's global branch (node + step + position embedding; cross-modal graph layers
  with graph-aware self-attention `w * dist_m + b`; `ClsPrediction` head), optionally fused with DUET's
  local branch (`dynamic_fusion`, NavGPT-2 `fusion != 'global'`).

Deliberate deviations: the token-type embedding NavGPT-2 adds before the panorama LayerNorm is a constant
vector, redundant with the location LayerNorm's bias, so it is left out; graph nodes take 14-d position
features (see `policy.batch.location_features`) where DUET takes 7-d. `PolicyConfig.variant = "official"`
builds `policy.official_model.OfficialGASAPolicy` instead: the official network, deviations undone.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from policy.batch import LOC_DIM, GraphBatch, InstructionBatch, LocalBatch, PanoramaBatch
from policy.config import PolicyConfig
from policy.layers import (
    LN_EPS,
    ClsHead,
    Dropout,
    GraphLayer,
    Packing,
    PanoLayer,
    bert_init,
    graph_attention_bias,
    key_padding_bias,
    packed,
    padded,
)
from policy.match import match_dim


class InstructionMemory(NamedTuple):
    """Per-episode instruction keys/values for every cross-attention layer (X = cfg.n_instruction_layers)."""

    keys: Tensor  # [X, B, h, L, dh]
    values: Tensor  # [X, B, h, L, dh]
    bias: Tensor  # [B, 1, 1, L] float: 0 for real tokens, MASKED for padding

    def select(self, rows: Tensor) -> InstructionMemory:
        """Keep the episodes `rows` ([B'] long index or [B] bool) of the batch."""
        if rows.dtype == torch.bool:
            rows = rows.nonzero().squeeze(1)
        return InstructionMemory(
            self.keys.index_select(1, rows), self.values.index_select(1, rows), self.bias.index_select(0, rows)
        )


class GASAPolicy(nn.Module):
    """DUET global-map policy with NavGPT-2's LLM-latent view encoder; see the module docstring."""

    def __init__(self, cfg: PolicyConfig, d_llm: int) -> None:
        super().__init__()
        if d_llm < 1:
            raise ValueError(f"GASAPolicy: d_llm must be positive, got {d_llm}")
        self.cfg, self.d_llm = cfg, d_llm
        h, kernel = cfg.hidden, cfg.attention

        # panorama: NavGPT-2 ImageEmbeddings (vp_proj, token_merge, img_linear, loc_linear, layer_norm)
        self.view_proj = nn.Linear(d_llm, h)
        self.view_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.token_merge = nn.Conv1d(cfg.n_query, 1, kernel_size=1)
        self.img_linear = nn.Linear(h, h)
        self.img_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.use_loc = cfg.cross_attention  # single_action_head keeps pano_embeds = img_embeds
        self.loc_linear = nn.Linear(LOC_DIM, h) if self.use_loc else None
        self.loc_norm = nn.LayerNorm(h, eps=LN_EPS) if self.use_loc else None
        self.pano_norm = nn.LayerNorm(h, eps=LN_EPS) if self.use_loc else None
        # view-text match features (off by default): Linear + LayerNorm, added like the location features
        self.match_linear = nn.Linear(match_dim(cfg.match_bins), h) if cfg.match_bins else None
        self.match_norm = nn.LayerNorm(h, eps=LN_EPS) if cfg.match_bins else None
        self.pano_layers = nn.ModuleList(
            PanoLayer(h, cfg.heads, cfg.ffn, cfg.dropout, kernel) for _ in range(cfg.n_pano_layers)
        )
        self.pano_final_norm = nn.LayerNorm(h, eps=LN_EPS) if cfg.n_pano_layers else None
        self.drop = Dropout(cfg.dropout)
        self.feat_drop = Dropout(cfg.feat_dropout)

        # instruction: keys/values of every cross-attention layer from d_llm, stacked into one Linear
        x_layers = cfg.n_instruction_layers
        self.instr_kv = nn.Linear(d_llm, x_layers * 2 * h) if x_layers else None

        # global branch: NavGPT-2 NavGPTAction (gmap_step_embeddings, gmap_pos_embeddings, sprel_linear)
        self.step_embed = nn.Embedding(cfg.step_table, h)
        self.pos_linear = nn.Linear(LOC_DIM, h)
        self.pos_norm = nn.LayerNorm(h, eps=LN_EPS)
        self.sprel = nn.Linear(1, 1)
        self.graph_layers = nn.ModuleList(
            GraphLayer(h, cfg.heads, cfg.ffn, cfg.dropout, kernel, cross=cfg.cross_attention)
            for _ in range(cfg.n_graph_layers)
        )
        self.head = ClsHead(h)

        # local branch (DUET LocalVPEncoder without vp_pos_embeddings, as NavGPT-2) + sap_fuse_linear
        self.local_layers = nn.ModuleList(
            GraphLayer(h, cfg.heads, cfg.ffn, cfg.dropout, kernel, cross=True)
            for _ in range(cfg.n_graph_layers if cfg.dynamic_fusion else 0)
        )
        self.local_head = ClsHead(h) if cfg.dynamic_fusion else None
        self.fuse_head = ClsHead(h, input_size=2 * h) if cfg.dynamic_fusion else None
        self.apply(bert_init)

    def encode_instruction(self, instr: InstructionBatch) -> InstructionMemory:
        """Project the instruction once per episode: [B, L, D] -> per-layer keys/values [X, B, h, L, dh].

        The memory is part of the autograd graph: sum the step losses of an episode and call backward once.
        """
        latents, mask = instr
        b, length, d = latents.shape
        if d != self.d_llm or mask.shape != (b, length):
            raise ValueError(
                f"encode_instruction: latents {tuple(latents.shape)} / mask {tuple(mask.shape)}, d_llm {self.d_llm}"
            )
        h, heads, x_layers = self.cfg.hidden, self.cfg.heads, self.cfg.n_instruction_layers
        bias = key_padding_bias(mask)
        if self.instr_kv is None:
            empty = latents.new_zeros(0, b, heads, length, h // heads)
            return InstructionMemory(empty, empty, bias)
        kv = self.instr_kv(latents).view(b, length, x_layers, 2, heads, h // heads)
        keys, values = kv.permute(3, 2, 0, 4, 1, 5).contiguous().unbind(0)  # [2, X, B, h, L, dh] (see SelfAttention)
        return InstructionMemory(keys, values, bias)

    def merge_views(self, views: Tensor) -> Tensor:
        """The view token merge alone: [n, Q, D] cached latents -> [n, H], one vector per view.

        It reads nothing but the view, so in eval mode (no feature dropout) it is a function of the store row, and
        greedy evaluation caches it per row (`policy.rollout.ViewEmbeddingCache`): at XL width it is 100 MFLOPs
        a view, and an evaluation sees each view several times.
        """
        n, q, d = views.shape
        if q != self.cfg.n_query or d != self.d_llm:
            raise ValueError(
                f"merge_views: view_latents {tuple(views.shape)}, want [n, {self.cfg.n_query}, {self.d_llm}]"
            )
        tokens = self.view_norm(self.view_proj(self.feat_drop(views)))  # [n, Q, H]
        # the 1x1 Conv1d over the Q tokens as a [1, Q] x [n, Q, H] matmul: the same function, without mkldnn's
        # re-layout of the [n, Q, 1, H] input and its convolution backward (3% of a profiled XL step)
        w, bias = self.token_merge.weight.view(1, q), self.token_merge.bias
        return torch.matmul(w.to(tokens.dtype), tokens).squeeze(-2) + bias.to(tokens.dtype)  # [n, H]

    def encode_panorama(self, pano: PanoramaBatch, merged: Tensor | None = None) -> Tensor:
        """Current candidates -> [B, C, H] embeddings (zero for padded candidates).

        `merged`: `merge_views` of the real candidates, [n, H] in the order of `pano.mask`'s True entries, computed
        beforehand (a cache); `pano.view_latents` is then not read and may be None.
        """
        views, loc, mask = pano.view_latents, pano.loc_features, pano.mask
        b, c = mask.shape
        if views is not None and tuple(views.shape) != (b, c, self.cfg.n_query, self.d_llm):
            raise ValueError(
                f"encode_panorama: view_latents {tuple(views.shape)}, want [B, C, {self.cfg.n_query}, {self.d_llm}]"
            )
        if self.cfg.match_only:  # the view-latent embedding sees zeros, as a blind policy's
            x = (loc if views is None else views).new_zeros(b, c, self.cfg.hidden)
        else:
            real = mask.reshape(-1).nonzero().squeeze(1)  # [n] flat indices of real candidates
            if merged is None:
                if views is None:
                    raise ValueError("encode_panorama: needs view_latents or merged")
                merged = self.merge_views(views.reshape(b * c, *views.shape[2:])[real])
            elif merged.shape != (len(real), self.cfg.hidden):
                raise ValueError(
                    f"encode_panorama: merged {tuple(merged.shape)}, want [{len(real)}, {self.cfg.hidden}]"
                )
            x = merged.new_zeros(b * c, merged.shape[-1]).index_copy(0, real, merged).view(b, c, -1)  # [B, C, H]
        x = self.img_norm(self.img_linear(x))
        if self.match_linear is not None:
            assert self.match_norm is not None
            if pano.match is None or pano.match.shape != (b, c, self.match_linear.in_features):
                got = None if pano.match is None else tuple(pano.match.shape)
                raise ValueError(
                    f"encode_panorama: match_bins={self.cfg.match_bins} needs match features "
                    f"[{b}, {c}, {self.match_linear.in_features}], got {got}"
                )
            x = x + self.match_norm(self.match_linear(pano.match.to(x.dtype)))
        if self.use_loc:
            assert self.loc_linear is not None and self.loc_norm is not None and self.pano_norm is not None
            x = self.pano_norm(x + self.loc_norm(self.loc_linear(loc)))
        x = self.drop(x)
        bias = key_padding_bias(mask)
        for layer in self.pano_layers:
            x = layer(x, bias)
        if self.pano_final_norm is not None:
            x = self.pano_final_norm(x)
        return x * mask[..., None].to(x.dtype)

    def score_nodes(self, graph: GraphBatch, memory: InstructionMemory, local: LocalBatch | None = None) -> Tensor:
        """One decision: [B, N] float32 logits over [STOP] + graph nodes, -inf where not `action_mask`."""
        if (local is not None) != self.cfg.dynamic_fusion:
            raise ValueError(
                f"score_nodes: local batch given={local is not None} but dynamic_fusion={self.cfg.dynamic_fusion}"
            )
        x = graph.node_embeds + self.step_embed(graph.step_ids) + self.pos_norm(self.pos_linear(graph.pos_features))
        self_bias = graph_attention_bias(graph.distances_m, graph.node_mask, self.sprel)  # [B, 1, N, N]
        # token-wise ops on the real nodes only (padding to the largest map was up to 2/3 of the rows)
        packing = Packing.of(graph.node_mask)
        episode_packing = packing.regroup(memory.bias.shape[0]) if packing is not None else None
        x = packed(x, packing)
        n_global = self.cfg.n_graph_layers
        # per-layer memories by one unbind each (an index per layer zero-fills a full [X, ...] gradient per layer)
        layer_kv = list(zip(memory.keys.unbind(0), memory.values.unbind(0), strict=True))
        for i, layer in enumerate(self.graph_layers):
            kv = layer_kv[i] if self.cfg.cross_attention else None
            x = layer(x, kv, memory.bias, self_bias, packing, episode_packing)
        logits = self.head(x).float()  # [B, N], or [T] packed
        if packing is not None:
            logits = packing.pad(logits[:, None]).squeeze(-1)  # padding logits 0, masked below
        if local is not None:
            x = padded(x, packing)
            logits = self._fuse_local(logits, x[:, 0], graph, memory.bias, local, layer_kv[n_global:])
        return logits.masked_fill(~graph.action_mask, float("-inf"))

    def _fuse_local(
        self,
        global_logits: Tensor,
        global_stop: Tensor,
        graph: GraphBatch,
        instr_bias: Tensor,
        local: LocalBatch,
        local_kv: list[tuple[Tensor, Tensor]],
    ) -> Tensor:
        """DUET `forward_navigation_per_step` fusion, vectorised: [B, N] fused logits.

        Local tokens are [STOP (zeros)] + candidates. Fused = sigmoid-weighted global logit + local logit of
        the candidate that is that node; a ghost node that is not a current candidate gets the summed local
        logits of the candidates that are visited nodes ("backtrack" mass, DUET's bw_logits).
        """
        assert self.local_head is not None and self.fuse_head is not None
        cand, cand_mask, cand_node = local
        b, _, h = cand.shape
        tokens = torch.cat([cand.new_zeros(b, 1, h), cand], dim=1)  # [B, 1+C, H]
        token_mask = torch.cat([cand_mask.new_ones(b, 1), cand_mask], dim=1)  # [B, 1+C]
        bias = key_padding_bias(token_mask)
        for layer, kv in zip(self.local_layers, local_kv, strict=True):
            tokens = layer(tokens, kv, instr_bias, bias)
        weight = torch.sigmoid(self.fuse_head(torch.cat([global_stop, tokens[:, 0]], dim=-1)).float())  # [B]
        local_logits = (self.local_head(tokens).float() * (1.0 - weight[:, None])).masked_fill(~token_mask, 0.0)
        cand_logits = local_logits[:, 1:]  # [B, C]
        is_ghost = graph.action_mask.gather(1, cand_node) & cand_mask  # candidate leads to a choosable node
        is_back = cand_mask & ~graph.action_mask.gather(1, cand_node)  # candidate is a visited node
        backtrack = (cand_logits * is_back).sum(dim=1, keepdim=True)  # [B, 1]
        direct = torch.zeros_like(global_logits).scatter_add(1, cand_node, cand_logits * is_ghost)
        covered = torch.zeros_like(global_logits).scatter_add(1, cand_node, is_ghost.float()) > 0
        fused_add = torch.where(covered, direct, backtrack)
        fused_add[:, 0] = local_logits[:, 0]  # STOP: local STOP logit
        return global_logits * weight[:, None] + fused_add


class PolicyFlops(NamedTuple):
    """Forward matmul FLOPs (2 per multiply-add) of one call of each method."""

    instruction: int  # encode_instruction, once per episode
    panorama: int  # encode_panorama, every step
    graph: int  # score_nodes, every step

    @property
    def per_step(self) -> int:
        return self.panorama + self.graph


def policy_flops(cfg: PolicyConfig, d_llm: int, batch: int, n_cand: int, n_tokens: int, n_nodes: int) -> PolicyFlops:
    """Analytic forward matmul FLOPs of GASAPolicy at padded sizes: equal to torch's FlopCounterMode count of each
    call when no row is padding (tests/policy/test_model.py)."""
    h, f, bt = cfg.hidden, cfg.ffn, batch

    def layer(tokens: int, keys_self: int, keys_cross: int, cross: bool) -> int:  # one GraphLayer/PanoLayer
        m = bt * tokens
        total = 2 * m * h * 3 * h + 4 * bt * tokens * keys_self * h + 2 * m * h * h + 4 * m * h * f
        if cross:
            total += 2 * m * h * h + 4 * bt * tokens * keys_cross * h + 2 * m * h * h
        return total

    def head(tokens: int, width: int = h) -> int:
        return 2 * bt * tokens * (width * h + h)

    instruction = 2 * bt * n_tokens * d_llm * 2 * h * cfg.n_instruction_layers
    views = bt * n_cand
    panorama = 2 * views * h * h  # img_linear
    if not cfg.match_only:  # view projection + token merge
        panorama += 2 * views * cfg.n_query * d_llm * h + 2 * views * cfg.n_query * h
    if cfg.cross_attention:
        panorama += 2 * views * LOC_DIM * h
    panorama += 2 * views * match_dim(cfg.match_bins) * h
    panorama += cfg.n_pano_layers * layer(n_cand, n_cand, 0, cross=False)
    graph = 2 * bt * n_nodes * LOC_DIM * h  # position embedding (the sprel `w * d + b` is elementwise, not a matmul)
    graph += cfg.n_graph_layers * layer(n_nodes, n_nodes, n_tokens, cfg.cross_attention) + head(n_nodes)
    if cfg.dynamic_fusion:
        graph += cfg.n_graph_layers * layer(1 + n_cand, 1 + n_cand, n_tokens, cross=True)
        graph += head(1 + n_cand) + head(1, width=2 * h)
    return PolicyFlops(instruction, panorama, graph)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "GASAPolicy",
    "InstructionMemory",
    "PolicyFlops",
    "count_parameters",
    "policy_flops",
]
