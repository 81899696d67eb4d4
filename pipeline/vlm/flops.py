"""Analytic forward FLOPs of the real InstructBLIP backbones (one multiply-add = 2 FLOPs), for capacity planning.

Architectures from the Hugging Face configs of `Salesforce/instructblip-*`: EVA-CLIP ViT-g/14 as BLIP-2 uses it
(39 of its 40 layers, width 1408, MLP 6144, 224 px -> 256 patches + CLS), the BERT-base Q-former (12 layers,
cross-attention to the image every 2nd layer, 32 queries), FlanT5 encoders (gated-GELU FFN) and Vicuna decoders
(SwiGLU FFN). Matmuls and attention scores only; norms, softmax and biases are < 1% and left out.
"""

from __future__ import annotations

from typing import NamedTuple


class Transformer(NamedTuple):
    layers: int
    width: int
    ffn: int
    ffn_mats: int  # 2 for a plain MLP, 3 for gated (FlanT5 gated-GELU, LLaMA SwiGLU)
    attn_inner: int  # heads * head_dim


VIT_G = Transformer(layers=39, width=1408, ffn=6144, ffn_mats=2, attn_inner=1408)
VIT_TOKENS, PATCH_PIXELS = 257, 14 * 14 * 3
QFORMER = Transformer(layers=12, width=768, ffn=3072, ffn_mats=2, attn_inner=768)
LLMS = {
    "flant5-xl": Transformer(layers=24, width=2048, ffn=5120, ffn_mats=3, attn_inner=2048),
    "flant5-xxl": Transformer(layers=24, width=4096, ffn=10240, ffn_mats=3, attn_inner=4096),
    "vicuna-7b": Transformer(layers=32, width=4096, ffn=11008, ffn_mats=3, attn_inner=4096),
    "vicuna-13b": Transformer(layers=40, width=5120, ffn=13824, ffn_mats=3, attn_inner=5120),
}


def layer_flops(t: Transformer, tokens: int) -> float:
    """One self-attention layer over `tokens`: Q, K, V, O projections, scores and weighted sum, FFN."""
    proj = 2 * tokens * 4 * t.width * t.attn_inner
    scores = 2 * 2 * tokens * tokens * t.attn_inner
    ffn = 2 * tokens * t.ffn_mats * t.width * t.ffn
    return proj + scores + ffn


def vit_flops(vit: Transformer = VIT_G, tokens: int = VIT_TOKENS, patch_pixels: int = PATCH_PIXELS) -> float:
    """EVA-CLIP ViT-g/14 at 224 px (~521 GFLOPs)."""
    patch_embed = 2 * (tokens - 1) * patch_pixels * vit.width
    return patch_embed + vit.layers * layer_flops(vit, tokens)


def qformer_flops(
    text_tokens: int = 16,
    queries: int = 32,
    qformer: Transformer = QFORMER,
    cross_layers: int = QFORMER.layers // 2,
    d_img: int = VIT_G.width,
    img_tokens: int = VIT_TOKENS,
) -> float:
    """Q-former over 32 queries + the query text; cross-attention to 257 image tokens in every 2nd layer."""
    tokens = queries + text_tokens
    self_part = qformer.layers * layer_flops(qformer, tokens)
    w = qformer.width
    cross = cross_layers * (2 * queries * 2 * w * w + 2 * img_tokens * 2 * d_img * w + 4 * queries * img_tokens * w)
    return self_part + cross


def llm_flops(preset: str, tokens: int = 40) -> float:
    """The LLM stack the latents come from (FlanT5 encoder / Vicuna decoder) over `tokens` (XL at 40: ~93 GFLOPs)."""
    t = LLMS[preset]
    return t.layers * layer_flops(t, tokens)


def view_flops(preset: str, llm_tokens: int = 40) -> dict[str, float]:
    """FLOPs of one cached view latent, by stage."""
    parts = {"vit": vit_flops(), "qformer": qformer_flops(), "llm": llm_flops(preset, llm_tokens)}
    parts["total"] = sum(parts.values())
    return parts


def config_view_flops(config, llm_tokens: int = 40, text_tokens: int = 16) -> dict[str, float]:
    """`view_flops` of any InstructBLIP with a FlanT5 encoder, from its transformers `InstructBlipConfig` (the
    same formulas; for the `flant5-xl` architecture it equals `view_flops("flant5-xl")`)."""
    v, q, t = config.vision_config, config.qformer_config, config.text_config
    vit = Transformer(v.num_hidden_layers, v.hidden_size, v.intermediate_size, 2, v.hidden_size)
    img_tokens = (v.image_size // v.patch_size) ** 2 + 1
    qformer = Transformer(q.num_hidden_layers, q.hidden_size, q.intermediate_size, 2, q.hidden_size)
    cross = -(-q.num_hidden_layers // q.cross_attention_frequency)  # layers i with i % frequency == 0
    gated = 3 if t.feed_forward_proj.startswith("gated") else 2
    llm = Transformer(t.num_layers, t.d_model, t.d_ff, gated, t.num_heads * t.d_kv)
    parts = {
        "vit": vit_flops(vit, img_tokens, v.patch_size**2 * 3),
        "qformer": qformer_flops(text_tokens, config.num_query_tokens, qformer, cross, v.hidden_size, img_tokens),
        "llm": llm.layers * layer_flops(llm, llm_tokens),
    }
    parts["total"] = sum(parts.values())
    return parts
