"""Loading a backbone directory offline: the HF InstructBLIP, NavGPT-2's added tokens, the stage-1 overlay.

Follows the official NavGPT-2 code (GengzeZhou/NavGPT-2, `blip2_t5_instruct_nav.py`): the LLM tokenizer gains
`[IMG]`, `[/IMG]`, `<image>`, `[INST]`, `[/INST]`; the embedding matrix is resized to the tokenizer length and the
new rows are the mean of the existing rows (we do the same for an untied `lm_head`; the official code leaves its new
rows at the resize default). Deviations: the official T5 variant also adds an unused `[DEC]` bos token, which we do
not; for Vicuna we add `[PAD]` only when there is no pad token, and keep the tokenizer's own bos/eos/unk (the
official code maps them all to `</s>`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch
import transformers
from transformers import (
    AddedToken,
    AutoTokenizer,
    BlipImageProcessorPil,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
)

from pipeline.common.errors import InputError
from pipeline.store.provenance import POST_LN_EPS, STAGE1_FILE, stage1_base
from pipeline.vlm import prompts
from pipeline.vlm.backbone_dir import (
    QFORMER_SUBFOLDER,
    STAGE1_PREFIXES,
    STAGE1_WEIGHTS,
    VISION_PREFIX,
    replace_dir,
    weights_digest,
)

transformers.utils.logging.disable_progress_bar()  # as pipeline.vlm.tiny: no bars in logs and test output


class LoadedBackbone(NamedTuple):
    model: Any  # InstructBlipForConditionalGeneration, eval mode, gradients off
    tokenizer: Any  # the LLM tokenizer with NavGPT-2's tokens, right padding
    qformer_tokenizer: Any
    image_processor: Any
    family: str  # 't5' or 'llama'
    new_token_ids: list[int]  # ids of the added tokens


def _nav_added_tokens() -> list[AddedToken]:
    return [AddedToken(t, special=True, normalized=False) for t in prompts.NAV_TOKENS]


def add_nav_tokens(model: Any, tokenizer: Any, family: str) -> list[int]:
    """Add NavGPT-2's tokens; resize the LLM's embeddings (and an untied lm_head) to the tokenizer length, new rows
    = mean of the rows of the tokens that were there before (official: `input_embeddings[:-num_new].mean(0)`)."""
    before = len(tokenizer)
    tokenizer.add_tokens(_nav_added_tokens(), special_tokens=True)
    if family == "llama" and tokenizer.pad_token is None:
        tokenizer.add_special_tokens({"pad_token": "[PAD]"})
    n_rows, new_ids = len(tokenizer), list(range(before, len(tokenizer)))
    lm = model.language_model
    emb = lm.get_input_embeddings()
    head = lm.get_output_embeddings()
    tied = head is not None and head.weight is emb.weight
    old = [i for i in range(min(n_rows, emb.weight.shape[0])) if i not in set(new_ids)]

    def grown(w: torch.Tensor) -> torch.Tensor:  # [V_old, d] -> [n_rows, d]
        out = torch.empty(n_rows, w.shape[1], dtype=w.dtype, device=w.device)
        keep = min(n_rows, w.shape[0])
        out[:keep] = w[:keep]
        out[new_ids] = w[old].float().mean(0).to(w.dtype)
        return out

    with torch.no_grad():
        new_emb = torch.nn.Embedding(n_rows, emb.weight.shape[1], device=emb.weight.device, dtype=emb.weight.dtype)
        new_emb.weight.copy_(grown(emb.weight))
        lm.set_input_embeddings(new_emb)
        if head is not None:
            w = head.weight
            new_head = torch.nn.Linear(head.in_features, n_rows, bias=False, device=w.device, dtype=w.dtype)
            new_head.weight = new_emb.weight if tied else torch.nn.Parameter(grown(w))
            lm.set_output_embeddings(new_head)
    lm.config.vocab_size = model.config.text_config.vocab_size = n_rows
    return new_ids


def marker_span(ids: Sequence[int], inst_ids: Sequence[int], text: str) -> tuple[int, int]:
    """Positions of the one `[INST]` and the one `[/INST]` in a tokenised navigation prompt."""
    ids = list(ids)
    starts = [i for i, t in enumerate(ids) if t == inst_ids[0]]
    ends = [i for i, t in enumerate(ids) if t == inst_ids[1]]
    if len(starts) != 1 or len(ends) != 1 or ends[0] < starts[0]:
        raise ValueError(f"instruction must not contain {prompts.INST_START}/{prompts.INST_END}: {text!r}")
    return starts[0], ends[0]


def instruction_token_counts(backbone_dir: str | Path, instructions: Sequence[str]) -> list[int]:
    """How many latent rows each instruction gets (tokens strictly between the markers), from the tokenizer alone,
    so that extraction can plan the ragged store's offsets before any model is loaded."""
    tokenizer = AutoTokenizer.from_pretrained(stage1_base(backbone_dir) or Path(backbone_dir), local_files_only=True)
    tokenizer.add_tokens(_nav_added_tokens(), special_tokens=True)
    inst_ids = tokenizer.convert_tokens_to_ids([prompts.INST_START, prompts.INST_END])
    enc = tokenizer([prompts.instruction_prompt(s) for s in instructions], verbose=False)["input_ids"]
    counts = []
    for ids, text in zip(enc, instructions, strict=True):
        s, e = marker_span(ids, inst_ids, text)
        counts.append(e - s - 1)
    return counts


class _DropUntiedWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "present in the checkpoints with different values" not in record.getMessage()


@contextlib.contextmanager
def _quiet_untied_lm_head() -> Iterator[None]:
    """transformers v5 always declares T5's lm_head tied and warns when a checkpoint (FlanT5, tiny) has its own:
    the expected case here, so that one message is dropped while loading."""
    logger, flt = logging.getLogger("transformers.modeling_utils"), _DropUntiedWarning()
    logger.addFilter(flt)
    try:
        yield
    finally:
        logger.removeFilter(flt)


def load_hf_backbone(path: Path, device: str, dtype: torch.dtype) -> LoadedBackbone:
    """A full HF InstructBLIP directory, loaded offline (`local_files_only`), with NavGPT-2's tokens added, on
    `device`, in eval mode with gradients off. Raises InputError for anything that is not a loadable backbone."""
    if not (path / "config.json").is_file():
        raise InputError(path, f"not a backbone directory (no config.json or {STAGE1_FILE})")
    try:
        config = InstructBlipConfig.from_pretrained(path, local_files_only=True)
        family = {"t5": "t5", "llama": "llama"}.get(config.text_config.model_type)
        if family is None:
            raise InputError(path, f"LLM type '{config.text_config.model_type}' unsupported (t5 or llama)")
        with _quiet_untied_lm_head():
            model = InstructBlipForConditionalGeneration.from_pretrained(path, dtype=dtype, local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        qtok = AutoTokenizer.from_pretrained(path, subfolder=QFORMER_SUBFOLDER, local_files_only=True)
        image_processor = BlipImageProcessorPil.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        raise InputError(path, f"cannot load backbone ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    tokenizer.padding_side = "right"
    new_ids = add_nav_tokens(model, tokenizer, family)
    model.to(device).eval().requires_grad_(False)
    return LoadedBackbone(model, tokenizer, qtok, image_processor, family, new_ids)


def checked_stage1_base(path: Path) -> Path:
    """The base backbone of a stage-1 directory, refused unless its weights are the ones that were tuned."""
    from pipeline.common.jsonio import read_json

    base_dir, meta = stage1_base(path), read_json(path / STAGE1_FILE)
    base_hash = meta["base"].get("weights_hash")
    if not isinstance(base_hash, str):
        raise InputError(path / STAGE1_FILE, "expected the sha256 of the base's weights", field="base.weights_hash")
    found = weights_digest(base_dir)
    if found != base_hash:
        raise InputError(
            path / STAGE1_FILE,
            f"base backbone {base_dir} has other weights than the ones tuned "
            f"(field 'base.weights_hash': {base_hash[:12]}, found {found[:12]})",
        )
    return base_dir


def overlay_stage1(model: Any, path: Path) -> set[str]:
    """Overwrite the stage-1 parameters (`STAGE1_PREFIXES`, and the whole vision tower where the directory holds it)
    of the loaded base `model` with a stage-1 directory's tensors; refuses a tensor set or a shape that differs
    from the base's. Returns the names overwritten."""
    from safetensors.torch import load_file

    try:
        tuned = load_file(path / STAGE1_WEIGHTS)
    except (OSError, ValueError) as e:
        raise InputError(path / STAGE1_WEIGHTS, f"cannot read the tuned Q-former ({e})") from None
    params = dict(model.named_parameters())
    want = {k for k in params if k.startswith(STAGE1_PREFIXES)}
    with_vit = want | {k for k in params if k.startswith(VISION_PREFIX)}
    if set(tuned) not in (want, with_vit):
        odd = sorted(set(tuned) ^ (with_vit if set(tuned) - want else want))[0]
        raise InputError(path / STAGE1_WEIGHTS, f"tensor set differs from the base's stage-1 parameters (e.g. {odd!r})")
    with torch.no_grad():
        for k, v in tuned.items():
            if v.shape != params[k].shape:
                raise InputError(
                    path / STAGE1_WEIGHTS,
                    f"tensor {k!r} has shape {tuple(v.shape)}, base has {tuple(params[k].shape)}",
                )
            params[k].copy_(v.to(params[k].dtype))
    _set_post_layernorm_eps(model, path)
    return set(tuned)


def _set_post_layernorm_eps(model: Any, path: Path) -> None:
    """Give `vision_model.post_layernorm` the eps a stage-1 dir records (an imported LAVIS `ln_vision`: 1e-5,
    where transformers' port uses the ViT's 1e-6)."""
    from pipeline.common.jsonio import read_json

    eps = read_json(path / STAGE1_FILE).get(POST_LN_EPS)
    if eps is None:
        return
    if isinstance(eps, bool) or not isinstance(eps, float) or not 0 < eps < 1:
        raise InputError(path / STAGE1_FILE, f"expected a float in (0, 1), got {eps!r}", field=POST_LN_EPS)
    model.vision_model.post_layernorm.eps = eps


def write_stage1_dir(
    out_dir: Path,
    tensors: dict[str, torch.Tensor],
    base_dir: Path,
    manifest: dict,
    marker: str = STAGE1_FILE,
    extra: Callable[[Path], None] | None = None,
) -> None:
    """A stage-1 directory: `tensors` (float32) over the base `base_dir` (referenced repo-relative where it lies in
    the repository, with the hash of its weights) + `manifest`, swapped in whole by `replace_dir` (never half a
    backbone); `extra(tmp)` writes further files, `marker` among them when it is not `STAGE1_FILE`."""
    from safetensors.torch import save_file

    from pipeline.store.provenance import REPO_ROOT

    def write(tmp: Path) -> None:
        save_file({n: t.detach().float().contiguous() for n, t in tensors.items()}, tmp / STAGE1_WEIGHTS)
        resolved = base_dir.resolve()
        ref = os.path.relpath(resolved, REPO_ROOT) if resolved.is_relative_to(REPO_ROOT) else str(resolved)
        meta = {"base": {"path": ref, "weights_hash": weights_digest(base_dir)}, **manifest}
        (tmp / STAGE1_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        if extra is not None:
            extra(tmp)

    replace_dir(out_dir, write, marker)
