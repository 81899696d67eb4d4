"""The official NavGPT-2 network's layers, module for module, so that their state dict keys are the official ones.

Sources (GengzeZhou/NavGPT-2 @ 1f535cb): `map_nav_src/models/vilmodel.py` (BertSelfAttention, BertOutAttention,
BertSelfOutput, BertXAttention, BertIntermediate, BertOutput), `map_nav_src/models/NavGPT_model.py`
(GraphLXRTXLayer, GACAEncoder), `map_nav_src/models/transformer.py` + `ops.py` (the DETR TransformerEncoderLayer
of `create_transformer_encoder`). The attribute names (`visn_self_att.self.query`, `visual_attention.att.key`,
`layers.0.self_attn.in_proj_weight`, ...) are the official ones; the arithmetic is the official one too:
BERT post-norm layers with erf GELU and LayerNorm eps 1e-12, additive `(1 - mask) * -10000` masks
(`extend_neg_masks`), the pano encoder pre-norm with nn.MultiheadAttention, a bool key padding mask (-inf),
FFN width 3072 whatever `intermediate_size` is, LayerNorm eps 1e-5 inside its layers.

One deliberate difference, in cost and not in function: the official `BertOutAttention` projects the unchanging
instruction to keys/values in every layer at every step; here `text_keys_values` is called once per episode
and its result passed to `GraphLXRTXLayer.forward` (`policy.official.OfficialGASAPolicy.encode_instruction`).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from policy.layers import LN_EPS, PRE_LN_EPS, Dropout, attend, merge_heads, split_heads

PANO_FFN = 3072  # create_transformer_encoder: dim_feedforward=3072, hard-coded (not config.intermediate_size)
NEG_MASK = -10000.0  # ops.extend_neg_masks: (1 - mask) * -10000


def extend_neg_masks(mask: Tensor) -> Tensor:
    """ops.extend_neg_masks: [B, L] bool (True = real) -> [B, 1, 1, L] float32, 0 real, -10000 padding."""
    return (1.0 - mask[:, None, None, :].float()) * NEG_MASK


class QKV(nn.Module):
    """BertSelfAttention / BertOutAttention's projections: `query` from the tokens, `key`/`value` from a context
    of width `ctx_dim` (the LLM width for the cross-attention, the hidden width for self-attention)."""

    def __init__(self, hidden: int, ctx_dim: int) -> None:
        super().__init__()
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(ctx_dim, hidden)
        self.value = nn.Linear(ctx_dim, hidden)


class SelfOutput(nn.Module):
    """BertSelfOutput / BertOutput: LayerNorm(dropout(dense(x)) + residual)."""

    def __init__(self, d_in: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.dense = nn.Linear(d_in, hidden)
        self.LayerNorm = nn.LayerNorm(hidden, eps=LN_EPS)  # noqa: N815 (the official attribute name)
        self.dropout = Dropout(dropout)

    def forward(self, x: Tensor, residual: Tensor) -> Tensor:
        return self.LayerNorm(self.dropout(self.dense(x)) + residual)


class Intermediate(nn.Module):
    """BertIntermediate: erf GELU(dense(x))."""

    def __init__(self, hidden: int, ffn: int) -> None:
        super().__init__()
        self.dense = nn.Linear(hidden, ffn)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.dense(x))


class XAttention(nn.Module):
    """BertXAttention: `att` (BertOutAttention, keys/values of the text) + `output` (BertSelfOutput)."""

    def __init__(self, hidden: int, heads: int, ctx_dim: int, dropout: float) -> None:
        super().__init__()
        self.att = QKV(hidden, ctx_dim)
        self.output = SelfOutput(hidden, hidden, dropout)
        self.heads, self.dropout = heads, dropout


class Attention(nn.Module):
    """BertAttention: `self` (BertSelfAttention) + `output` (BertSelfOutput)."""

    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.self = QKV(hidden, hidden)
        self.output = SelfOutput(hidden, hidden, dropout)
        self.heads, self.dropout = heads, dropout

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        """x [B, N, H]; bias float broadcastable to [B, h, N, N] (mask + graph sprels)."""
        p = self.dropout if self.training else 0.0
        q, k, v = (split_heads(proj(x), self.heads) for proj in (self.self.query, self.self.key, self.self.value))
        return self.output(merge_heads(attend(q, k, v, bias, p, "math")), x)


class GraphLXRTXLayer(nn.Module):
    """NavGPT_model.GraphLXRTXLayer.forward: cross-attention to the text, then (graph-aware) self-attention, then
    the FFN, each post-norm. `use_lang2visn_attn` is False in every official script, so it has no lang_* modules."""

    def __init__(self, hidden: int, heads: int, ffn: int, ctx_dim: int, dropout: float) -> None:
        super().__init__()
        self.visn_self_att = Attention(hidden, heads, dropout)
        self.visn_inter = Intermediate(hidden, ffn)
        self.visn_output = SelfOutput(ffn, hidden, dropout)
        self.visual_attention = XAttention(hidden, heads, ctx_dim, dropout)

    def text_keys_values(self, text: Tensor) -> tuple[Tensor, Tensor]:
        """This layer's text keys and values: [B, L, C] -> two [B, h, L, dh] (BertOutAttention key/value)."""
        att, heads = self.visual_attention.att, self.visual_attention.heads
        return split_heads(att.key(text), heads), split_heads(att.value(text), heads)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], text_bias: Tensor, self_bias: Tensor) -> Tensor:
        """x [B * G, N, H] tokens (G consecutive rows share one episode's text, as `policy.layers.CrossAttention`);
        kv: `text_keys_values` [B, h, L, dh]; text_bias [B, 1, 1, L]; self_bias broadcastable to [B * G, h, N, N]
        (`extend_neg_masks` of the token mask, plus the graph sprels in the global encoder)."""
        xa = self.visual_attention
        bg, n, hidden = x.shape
        b = kv[0].shape[0]
        if bg % b:
            raise ValueError(f"GraphLXRTXLayer: {bg} query rows for {b} texts")
        q = split_heads(xa.att.query(x).reshape(b, (bg // b) * n, hidden), xa.heads)
        p = xa.dropout if self.training else 0.0
        ctx = merge_heads(attend(q, kv[0], kv[1], text_bias, p, "math")).reshape(bg, n, hidden)
        x = xa.output(ctx, x)
        x = self.visn_self_att(x, self_bias)
        return self.visn_output(self.visn_inter(x), x)


class Encoder(nn.Module):
    """NavGPT_model.GACAEncoder: `x_layers` of GraphLXRTXLayer (the global and the local encoder)."""

    def __init__(self, layers: int, hidden: int, heads: int, ffn: int, ctx_dim: int, dropout: float) -> None:
        super().__init__()
        self.x_layers = nn.ModuleList(GraphLXRTXLayer(hidden, heads, ffn, ctx_dim, dropout) for _ in range(layers))


class PanoEncoderLayer(nn.Module):
    """transformer.TransformerEncoderLayer.forward_pre (normalize_before=True, activation 'gelu' = erf GELU)."""

    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(hidden, heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(hidden, PANO_FFN)
        self.linear2 = nn.Linear(PANO_FFN, hidden)
        self.norm1 = nn.LayerNorm(hidden, eps=PRE_LN_EPS)
        self.norm2 = nn.LayerNorm(hidden, eps=PRE_LN_EPS)
        self.dropout, self.dropout1, self.dropout2 = Dropout(dropout), Dropout(dropout), Dropout(dropout)

    def forward(self, x: Tensor, key_padding_mask: Tensor) -> Tensor:
        """x [B, N, H]; key_padding_mask [B, N] bool, True = padding (-inf in the attention)."""
        y = self.norm1(x)
        # official: batch_first=False after a transpose to [N, B, H]; the same function on [B, N, H]
        x = x + self.dropout1(self.self_attn(y, y, y, key_padding_mask=key_padding_mask, need_weights=False)[0])
        y = self.linear2(self.dropout(F.gelu(self.linear1(self.norm2(x)))))
        return x + self.dropout2(y)


class PanoEncoder(nn.Module):
    """transformer.TransformerEncoder with `norm` = LayerNorm(eps 1e-12) (create_transformer_encoder, norm=True)."""

    def __init__(self, layers: int, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(PanoEncoderLayer(hidden, heads, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(hidden, eps=LN_EPS)

    def forward(self, x: Tensor, key_padding_mask: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, key_padding_mask)
        return self.norm(x)
