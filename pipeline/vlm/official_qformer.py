"""A LAVIS InstructBLIP checkpoint (the official NavGPT-2 stage 1, `NavGPT-InstructBLIP-FlanT5XL.pth`) as a
stage-1 backbone directory over a base backbone: `navgpt2 import-official qformer`.

LAVIS names (official `blip2_t5_instruct_nav.py` / `blip2_vicuna_instruct_nav.py`, `Qformer.py`, `eva_vit.py`
vendored by GengzeZhou/NavGPT-2) onto the transformers InstructBLIP names, as transformers'
`convert_instructblip_original_to_pytorch.py` renames them: `Qformer.bert.` -> `qformer.`, `attention.self` /
`crossattention.self` -> `.attention`, `embeddings.LayerNorm` -> `embeddings.layernorm` (the query and text FFNs,
`intermediate[_query]` / `output[_query]`, keep their names), `t5_proj` / `llm_proj` -> `language_projection`,
`ln_vision` -> `vision_model.post_layernorm`, and for a tuned ViT (`visual_encoder.*`, freeze_vit=False) the EVA
names, its `q_bias` and `v_bias` joined into one `qkv.bias` with a zero key bias. `Qformer.bert.embeddings.position_ids`
(a buffer LAVIS saves) must be 0..N-1 and is dropped. tests/pipeline/vlm/test_official_qformer.py checks the
mapping against outputs of the official code (tests/pipeline/vlm/data/lavis_qformer/README.md).

Not in the shapes and taken from the base: the head counts, the Q-former's layer-norm eps, the activation. The
eps of `ln_vision` is LAVIS's (LayerNorm's default 1e-5), recorded in the directory and set on `post_layernorm`
when it loads: transformers' port gives `post_layernorm` the ViT's `layer_norm_eps` (1e-6), which moves the
fixture's image embeddings by 7.7e-5.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import Tensor

from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_json
from pipeline.common.torch_file import load_torch_file
from pipeline.store.provenance import stage1_base
from pipeline.vlm.backbone_dir import STAGE1_PREFIXES, VISION_PREFIX, check_out_dir, file_sha256

MARKER = "import-official.json"
LN_VISION_EPS = 1e-5  # LAVIS blip2.py `LayerNorm(num_features)`: torch's default eps
POSITION_IDS = "Qformer.bert.embeddings.position_ids"
DDP_PREFIX = "module."
_PROJ = {"t5": "t5_proj", "llama": "llm_proj"}  # official FlanT5 / Vicuna projection names
# transformers name -> LAVIS name, first match wins (`{p}` is the projection name of the LLM family)
_RULES = (
    (r"query_tokens", "query_tokens"),
    (r"language_projection\.(weight|bias)", r"{p}.\1"),
    (r"vision_model\.post_layernorm\.(weight|bias)", r"ln_vision.\1"),
    (r"qformer\.embeddings\.layernorm\.(weight|bias)", r"Qformer.bert.embeddings.LayerNorm.\1"),
    (r"qformer\.embeddings\.(word|position)_embeddings\.weight", r"Qformer.bert.embeddings.\1_embeddings.weight"),
    (
        r"qformer\.encoder\.layer\.(\d+)\.(attention|crossattention)\.attention\.(query|key|value)\.(weight|bias)",
        r"Qformer.bert.encoder.layer.\1.\2.self.\3.\4",
    ),
    (
        r"qformer\.encoder\.layer\.(\d+)\.((?:attention|crossattention)\.output|output|output_query)"
        r"\.(dense|LayerNorm)\.(weight|bias)",
        r"Qformer.bert.encoder.layer.\1.\2.\3.\4",
    ),
    (
        r"qformer\.encoder\.layer\.(\d+)\.(intermediate|intermediate_query)\.dense\.(weight|bias)",
        r"Qformer.bert.encoder.layer.\1.\2.dense.\3",
    ),
    (r"vision_model\.embeddings\.class_embedding", "visual_encoder.cls_token"),
    (r"vision_model\.embeddings\.position_embedding", "visual_encoder.pos_embed"),
    (r"vision_model\.embeddings\.patch_embedding\.(weight|bias)", r"visual_encoder.patch_embed.proj.\1"),
    (r"vision_model\.encoder\.layers\.(\d+)\.layer_norm([12])\.(weight|bias)", r"visual_encoder.blocks.\1.norm\2.\3"),
    (r"vision_model\.encoder\.layers\.(\d+)\.self_attn\.qkv\.weight", r"visual_encoder.blocks.\1.attn.qkv.weight"),
    (
        r"vision_model\.encoder\.layers\.(\d+)\.self_attn\.projection\.(weight|bias)",
        r"visual_encoder.blocks.\1.attn.proj.\2",
    ),
    (r"vision_model\.encoder\.layers\.(\d+)\.mlp\.(fc[12])\.(weight|bias)", r"visual_encoder.blocks.\1.mlp.\2.\3"),
)
_QKV_BIAS = re.compile(r"vision_model\.encoder\.layers\.(\d+)\.self_attn\.qkv\.bias")


def lavis_names(hf_name: str, family: str) -> tuple[str, ...]:
    """The LAVIS key(s) whose tensor(s) make the transformers parameter `hf_name` (two for a ViT `qkv.bias`: its
    q_bias and v_bias); () for a parameter LAVIS has no key for."""
    m = _QKV_BIAS.fullmatch(hf_name)
    if m:
        return (f"visual_encoder.blocks.{m[1]}.attn.q_bias", f"visual_encoder.blocks.{m[1]}.attn.v_bias")
    for pattern, template in _RULES:
        m = re.fullmatch(pattern, hf_name)
        if m:
            return (m.expand(template.replace("{p}", _PROJ[family])),)
    return ()


def _listed(keys, n: int = 8) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:n]) + (f" and {len(keys) - n} more" if len(keys) > n else "")


def read_lavis(path: Path) -> dict[str, Tensor]:
    """The state dict of a LAVIS checkpoint (`{'model': state_dict, 'optimizer', 'config', 'scaler', 'epoch'}`, as
    LAVIS `RunnerBase._save_checkpoint` writes it, or a bare state dict), without a DDP `module.` prefix."""
    raw = load_torch_file(path, "a LAVIS checkpoint")
    state = raw.get("model") if isinstance(raw, dict) and isinstance(raw.get("model"), dict) else raw
    if not isinstance(state, dict) or not state:
        raise InputError(path, "expected a LAVIS checkpoint {'model': state_dict, ...} or a state dict")
    bad = sorted(str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, Tensor))
    if bad:
        raise InputError(path, f"the state dict holds non-tensor entries: {_listed(bad)}", field="model")
    return {k.removeprefix(DDP_PREFIX): v.detach() for k, v in state.items()}


def convert(
    path: Path, state: dict[str, Tensor], base: dict[str, Tensor], family: str, base_name: str
) -> dict[str, Tensor]:
    """The transformers tensors (float32) of a LAVIS state dict, checked against the base's parameters `base`
    (name -> tensor of the shape wanted): the stage-1 set, plus the whole vision tower when the checkpoint holds
    `visual_encoder.*`. Missing or unknown keys, and shapes that are not the base's, are one InputError."""
    with_vit = any(k.startswith("visual_encoder.") for k in state)
    want = [k for k in base if k.startswith(STAGE1_PREFIXES) or (with_vit and k.startswith(VISION_PREFIX))]
    sources = {k: lavis_names(k, family) for k in want}
    expected = {n for names in sources.values() for n in names}
    missing = expected - set(state)
    missing |= {f"({k})" for k, names in sources.items() if not names}  # a base parameter LAVIS cannot hold
    unknown = set(state) - expected - {POSITION_IDS}
    if missing or unknown:
        parts = [f"missing keys: {_listed(missing)}"] if missing else []
        parts += [f"unknown keys: {_listed(unknown)}"] if unknown else []
        raise InputError(path, f"not a LAVIS InstructBLIP checkpoint for base {base_name}: " + "; ".join(parts))
    if POSITION_IDS in state:
        ids = state[POSITION_IDS]
        if ids.dtype.is_floating_point or not torch.equal(ids.reshape(-1), torch.arange(ids.numel())):
            raise InputError(path, f"{POSITION_IDS} is not 0..N-1 (transformers always counts positions so)")
    out, wrong = {}, []
    for k, names in sources.items():
        t = state[names[0]].float()
        if len(names) == 2:  # EVA q_bias, v_bias -> one qkv bias, key bias 0
            v = state[names[1]].float()
            t = torch.cat([t, torch.zeros_like(t), v]) if t.dim() == 1 and t.shape == v.shape else None
        if t is None or t.shape != base[k].shape:
            got = " + ".join(f"{n} {list(state[n].shape)}" for n in names)
            wrong.append(f"{got} (base {k} {list(base[k].shape)})")
            continue
        out[k] = t.contiguous()
    if wrong:
        raise InputError(path, f"shapes differ from the base {base_name}: {_listed(wrong, 4)}")
    return out


def import_qformer(checkpoint: Path, base: str, out: Path, backbone_path: Path | None = None) -> str:
    """Write `out` (a stage-1 backbone dir over `base`, for `extract`, `reason`, `tune-qformer`) from a LAVIS
    checkpoint; returns a summary line."""
    from pipeline.store.provenance import POST_LN_EPS
    from pipeline.vlm.loading import write_stage1_dir
    from pipeline.vlm.presets import resolve_backbone

    checkpoint, out = Path(checkpoint), Path(out)
    check_out_dir(out, MARKER, inputs=[checkpoint, backbone_path])
    base_dir = resolve_backbone(base, backbone_path)
    check_out_dir(out, MARKER, inputs=[base_dir])
    if stage1_base(base_dir) is not None:
        raise InputError(base_dir, "is a stage-1 backbone; give its base backbone as --base")
    state = read_lavis(checkpoint)
    params, family = _base_parameters(base_dir)
    tensors = convert(checkpoint, state, params, family, base)
    source = {"file": str(checkpoint.resolve()), "sha256": file_sha256(checkpoint)}
    manifest = {"import": {**source, "format": "lavis", "keys": sorted(state)}, "base_name": base}
    manifest[POST_LN_EPS] = LN_VISION_EPS

    def extra(tmp: Path) -> None:
        atomic_write_json(tmp / MARKER, {**source, "base": base, "tensors": len(tensors)})

    write_stage1_dir(out, tensors, base_dir, manifest, MARKER, extra)
    vit = " and the ViT" if any(k.startswith("visual_encoder.") for k in state) else ""
    return f"imported {checkpoint} ({len(state)} LAVIS tensors) -> {out}: the Q-former{vit} over base {base_dir}"


def _base_parameters(base_dir: Path) -> tuple[dict[str, Tensor], str]:
    """(the base's parameters on the meta device, named as transformers names them; its LLM family)."""
    from transformers import InstructBlipConfig, InstructBlipForConditionalGeneration

    try:
        config = InstructBlipConfig.from_pretrained(base_dir, local_files_only=True)
    except (OSError, ValueError) as e:
        raise InputError(base_dir, f"cannot read the base's config ({str(e).splitlines()[0]})") from None
    family = {"t5": "t5", "llama": "llama"}.get(config.text_config.model_type)
    if family is None:
        raise InputError(base_dir, f"LLM type '{config.text_config.model_type}' unsupported (t5 or llama)")
    with torch.device("meta"):
        model = InstructBlipForConditionalGeneration(config)
    return dict(model.named_parameters()), family
