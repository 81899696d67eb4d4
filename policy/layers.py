"""Transformer building blocks of the graph policy: attention, the GASA bias, post-LN and pre-LN layers, heads.

Follows DUET (cshizhe/VLN-DUET, map_nav_src/models/vilmodel.py) and NavGPT-2 (GengzeZhou/NavGPT-2,
map_nav_src/models/NavGPT_model.py, ops.py) in structure and numerics: BERT post-LN layers (LayerNorm eps
1e-12, erf GELU, dropout on attention probabilities and before every residual) for the graph, DETR-style
pre-LN layers with a final LayerNorm for the panorama encoder (`create_transformer_encoder(...,
normalize_before=True)`). Deliberate deviations, all for speed and none changing the function computed:
Q/K/V are one fused Linear; masked keys get a large finite negative bias instead of DUET's -10000 (exact
zeros after softmax, and no NaN for a fully padded row); attention runs in fp32 even under bf16 autocast; graph
layers skip padded nodes in their token-wise ops (`Packing`); dropout draws its masks from numpy (`dropout`:
same distribution, other random numbers than torch's).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

LN_EPS = 1e-12  # BertLayerNorm eps in DUET / NavGPT-2
PRE_LN_EPS = 1e-5  # nn.LayerNorm default, used inside DETR-style TransformerEncoderLayer
MASKED = -1e9  # additive bias of a padded key: exp() underflows to exactly 0 in fp32 and bf16


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """Inverted dropout, the distribution of `F.dropout` (keep probability 1 - p, quantised to 1/65536).

    Why not F.dropout: torch's CPU `bernoulli_` draws ~13x slower than numpy's PCG64 fills 16-bit integers, and
    the feature dropout on the view latents ([decisions, candidates, 32, d_llm], 12.6M values per XL batch) made
    it the largest single op of a training step. The numpy generator is seeded from torch's RNG (one int64
    per call), so `torch.manual_seed` and a checkpoint's torch RNG state still fix every mask.
    """
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu":  # the GPU's own generator is fast
        return F.dropout(x, p, training=True)
    seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
    bits = np.random.default_rng(seed).integers(0, 1 << 16, size=tuple(x.shape), dtype=np.uint16)
    keep = bits >= round(p * (1 << 16))
    scale = torch.tensor(1.0 / (1.0 - p), dtype=x.dtype)
    if x.dtype == torch.bfloat16:  # numpy has no bfloat16: write the mask's bit patterns (0 or the scale)
        pattern = np.uint16(scale.view(torch.int16).item() & 0xFFFF)
        mask = torch.from_numpy(keep.astype(np.uint16) * pattern).view(torch.bfloat16)
    else:
        mask = torch.from_numpy(keep).to(x.dtype) * scale
    return x * mask  # one elementwise op on x (bf16 elementwise ops are slow on CPU: no second pass)


class Dropout(nn.Module):
    """`nn.Dropout` computed by `dropout` above (no parameters, so checkpoints are unchanged)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training)


def key_padding_bias(mask: Tensor) -> Tensor:
    """[B, L] bool (True = real) -> [B, 1, 1, L] float additive bias: 0 for real keys, MASKED for padding."""
    return torch.zeros(mask.shape, dtype=torch.float32, device=mask.device).masked_fill(~mask, MASKED)[:, None, None]


def graph_attention_bias(distances_m: Tensor, node_mask: Tensor, sprel: nn.Linear) -> Tensor:
    """GASA bias `w * d + b` on raw metres, one scalar pair shared by all heads and layers: [B, 1, N, N] float.

    DUET `GlobalMapEncoder.sprel_linear = nn.Linear(1, 1)` is applied once to `gmap_pair_dists` and the result
    is added to the self-attention mask of every `GraphLXRTXLayer` (graph_sprels broadcast over heads).
    Padded keys get MASKED on top.
    """
    bias = distances_m.float() * sprel.weight.reshape(()) + sprel.bias.reshape(())  # [B, N, N]
    return bias.masked_fill(~node_mask[:, None, :], MASKED)[:, None]


def attend(q: Tensor, k: Tensor, v: Tensor, bias: Tensor, dropout_p: float, kernel: str) -> Tensor:
    """softmax(q k^T / sqrt(dh) + bias) v with dropout on the probabilities: [B, h, Lq, dh], q's dtype.

    q: [B, h, Lq, dh]; k, v: [B, h, Lk, dh]; bias: float, broadcastable to [B, h, Lq, Lk]. kernel "math"
    is the explicit softmax, entirely in fp32 even under bf16 autocast: with dh = 64 and <= 60 keys the two
    matmuls are a few MFLOPs, and what costs is the passes over the [B, h, Lq, Lk] scores, so the scale goes on
    q (dh wide) and the scores are never cast (bf16 scores cost a cast pass each way, forward and backward).
    "sdpa" calls F.scaled_dot_product_attention. At the policy's sizes "math" trains faster on CPU: see
    benchmarks/bench_model.py.
    """
    if kernel == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype), dropout_p=dropout_p)
    with torch.autocast(q.device.type, enabled=False):
        q32 = q.float() * (q.shape[-1] ** -0.5)
        scores = torch.matmul(q32, k.float().transpose(-1, -2)) + bias  # [B, h, Lq, Lk] fp32
        probs = dropout(scores.softmax(dim=-1), dropout_p, training=dropout_p > 0.0)
        return torch.matmul(probs, v.float()).to(q.dtype)


def split_heads(x: Tensor, heads: int) -> Tensor:
    """[B, L, H] -> [B, h, L, H / h]."""
    b, length, hidden = x.shape
    return x.view(b, length, heads, hidden // heads).transpose(1, 2)


def merge_heads(x: Tensor) -> Tensor:
    """[B, h, L, dh] -> [B, L, h * dh]."""
    b, heads, length, dh = x.shape
    return x.transpose(1, 2).reshape(b, length, heads * dh)


class Packing(NamedTuple):
    """Real tokens of a padded [R, W] layout, for layers that run the token-wise ops (Linear, FFN, LayerNorm) on the
    real tokens only and pad just for attention.

    Why: a batch of graph decisions is padded to the largest map (and, in the loss pass, to the longest episode);
    on the demo world a third of the padded rows were real. Attention is cheap at these lengths (<= 60 keys), the
    projections and the 4H feed-forward are not.
    """

    index: Tensor  # [T] long: flat positions of the real tokens in the [R * W] layout
    rows: int  # R
    width: int  # W

    @classmethod
    def of(cls, mask: Tensor) -> Packing | None:
        """From a [R, W] bool mask of real tokens; None when every token is real (nothing to gain)."""
        if bool(mask.all()):
            return None
        return cls(mask.reshape(-1).nonzero().squeeze(1), mask.shape[0], mask.shape[1])

    def regroup(self, groups: int) -> Packing:
        """The same tokens in a [groups, W'] layout: rows g * R / groups ... (g + 1) * R / groups - 1 of this
        layout become row g, real tokens left-aligned in order (W' = most real tokens of a group)."""
        if self.rows % groups:
            raise ValueError(f"Packing.regroup: {self.rows} rows do not split into {groups} groups")
        per = (self.rows // groups) * self.width  # padded positions per group
        group = self.index // per
        counts = torch.bincount(group, minlength=groups)
        rank = torch.arange(len(self.index), device=self.index.device) - (torch.cumsum(counts, 0) - counts)[group]
        width = int(counts.max())
        return Packing(group * width + rank, groups, width)

    def pack(self, x: Tensor) -> Tensor:
        """[R, W, C] -> [T, C]."""
        return x.reshape(-1, x.shape[-1]).index_select(0, self.index)

    def pad(self, x: Tensor) -> Tensor:
        """[T, C] -> [R, W, C], zeros at padding."""
        return (
            x.new_zeros(self.rows * self.width, x.shape[-1])
            .index_copy(0, self.index, x)
            .view(self.rows, self.width, -1)
        )


def padded(x: Tensor, packing: Packing | None) -> Tensor:
    return x if packing is None else packing.pad(x)


def packed(x: Tensor, packing: Packing | None) -> Tensor:
    return x if packing is None else packing.pack(x)


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused QKV projection and an output projection (no residual)."""

    def __init__(self, hidden: int, heads: int, dropout: float, kernel: str) -> None:
        super().__init__()
        self.heads, self.dropout, self.kernel = heads, dropout, kernel
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.out = nn.Linear(hidden, hidden)

    def forward(self, x: Tensor, bias: Tensor, packing: Packing | None = None) -> Tensor:
        """x: [B, L, H], or [T, H] real tokens of `packing`'s [B, L] layout (output in x's layout)."""
        qkv = padded(self.qkv(x), packing)  # [B, L, 3H]
        b, length, hidden3 = qkv.shape
        # unbind on the [B, L, 3, h, dh] view, not qkv[0], qkv[1], qkv[2] of a permuted one: each index's backward
        # zero-fills a full-size gradient, and a permuted layout needs a copy back before the Linear's backward;
        # unbind's backward is one stack straight into the Linear's [B, L, 3H] layout (the same values, bit for
        # bit; zero fills were ~10% of a profiled demo step's op time, a few % of its wall time)
        q, k, v = (t.transpose(1, 2) for t in qkv.view(b, length, 3, self.heads, hidden3 // (3 * self.heads)).unbind(2))
        p = self.dropout if self.training else 0.0
        return self.out(packed(merge_heads(attend(q, k, v, bias, p, self.kernel)), packing))


class CrossAttention(nn.Module):
    """Queries from the nodes, keys/values precomputed from the instruction (`InstructionMemory`)."""

    def __init__(self, hidden: int, heads: int, dropout: float, kernel: str) -> None:
        super().__init__()
        self.heads, self.dropout, self.kernel = heads, dropout, kernel
        self.query = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)

    def forward(self, x: Tensor, keys: Tensor, values: Tensor, bias: Tensor, packing: Packing | None = None) -> Tensor:
        """x [B * G, N, H] against keys/values [B, h, L, dh]: G consecutive rows of x share one episode's
        instruction (G = 1 for a step of a rollout; G = decisions per episode in the batched loss pass). Queries
        do not interact in cross-attention, so the G rows are attended as one [G * N]-query sequence without
        copying the instruction memory G times. With `packing` (episode layout [B, Tq], see `Packing.regroup`),
        x is the real tokens [T, H] and only they are attended."""
        q = self.query(x)
        b = keys.shape[0]
        if packing is None:
            bg, n, hidden = q.shape
            if bg % b:
                raise ValueError(f"cross-attention: {bg} query rows for {b} instruction memories")
            q = q.reshape(b, (bg // b) * n, hidden)
        else:
            q = packing.pad(q)  # [B, Tq, H]
        p = self.dropout if self.training else 0.0
        out = merge_heads(attend(split_heads(q, self.heads), keys, values, bias, p, self.kernel))
        return self.out(out.reshape(bg, n, hidden) if packing is None else packing.pack(out))


class GraphLayer(nn.Module):
    """DUET `GraphLXRTXLayer.forward` (post-LN): cross-attention to the instruction, GASA, FFN.

    Without `cross` it is NavGPT-2's `GraphLayer` (the "w/o policy model" ablation): GASA + FFN only.
    """

    def __init__(self, hidden: int, heads: int, ffn: int, dropout: float, kernel: str, cross: bool) -> None:
        super().__init__()
        self.cross = CrossAttention(hidden, heads, dropout, kernel) if cross else None
        self.cross_norm = nn.LayerNorm(hidden, eps=LN_EPS) if cross else None
        self.self_attn = SelfAttention(hidden, heads, dropout, kernel)
        self.self_norm = nn.LayerNorm(hidden, eps=LN_EPS)
        self.fc1 = nn.Linear(hidden, ffn)
        self.fc2 = nn.Linear(ffn, hidden)
        self.ffn_norm = nn.LayerNorm(hidden, eps=LN_EPS)
        self.drop = Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        kv: tuple[Tensor, Tensor] | None,
        instr_bias: Tensor,
        self_bias: Tensor,
        packing: Packing | None = None,
        episode_packing: Packing | None = None,
    ) -> Tensor:
        """x: [R, N, H] nodes, or their real tokens [T, H] with `packing` (token-wise ops then skip the padding)
        and `episode_packing` (the same tokens grouped by episode, for the cross-attention)."""
        if self.cross is not None:
            assert kv is not None and self.cross_norm is not None
            x = self.cross_norm(x + self.drop(self.cross(x, kv[0], kv[1], instr_bias, episode_packing)))
        x = self.self_norm(x + self.drop(self.self_attn(x, self_bias, packing)))
        return self.ffn_norm(x + self.drop(self.fc2(F.gelu(self.fc1(x)))))


class PanoLayer(nn.Module):
    """DETR `TransformerEncoderLayer.forward_pre` (normalize_before=True, GELU), as NavGPT-2's pano encoder."""

    def __init__(self, hidden: int, heads: int, ffn: int, dropout: float, kernel: str) -> None:
        super().__init__()
        self.attn_norm = nn.LayerNorm(hidden, eps=PRE_LN_EPS)
        self.attn = SelfAttention(hidden, heads, dropout, kernel)
        self.ffn_norm = nn.LayerNorm(hidden, eps=PRE_LN_EPS)
        self.fc1 = nn.Linear(hidden, ffn)
        self.fc2 = nn.Linear(ffn, hidden)
        self.drop = Dropout(dropout)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:  # x: [B, C, H]
        x = x + self.drop(self.attn(self.attn_norm(x), bias))
        return x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.ffn_norm(x))))))


class ClsHead(nn.Module):
    """DUET `ClsPrediction`: Linear-ReLU-LayerNorm-Linear -> one value per token."""

    def __init__(self, hidden: int, input_size: int | None = None) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(input_size or hidden, hidden),
            nn.ReLU(),
            nn.LayerNorm(hidden, eps=LN_EPS),
            nn.Linear(hidden, 1),
        )

    def forward(self, x: Tensor) -> Tensor:  # [..., in] -> [...]
        return self.net(x).squeeze(-1)


def bert_init(module: nn.Module) -> None:
    """BertPreTrainedModel._init_weights (initializer_range 0.02), applied by DUET/NavGPT-2 `init_weights()`.

    Linear and Embedding weights ~ N(0, 0.02), biases 0, LayerNorm (1, 0). Conv1d keeps PyTorch's default,
    as in NavGPT-2 (BERT's init does not touch it). sprel Linear(1, 1) is a Linear, so w ~ N(0, 0.02), b = 0.
    """
    if isinstance(module, (nn.Linear, nn.Embedding)):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
