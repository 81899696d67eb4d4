"""The tiny InstructBLIP: the real transformers architecture at small width, random weights from a fixed seed.

Built offline (the tokenizers come from pipeline.vlm.tokenizer) and written as a normal HF backbone directory, so
that everything downstream loads it like a real preset. Same seed, same spec -> byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import torch
import transformers
from transformers import (
    BlipImageProcessorPil,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    InstructBlipQFormerConfig,
    InstructBlipVisionConfig,
    LlamaConfig,
    PreTrainedTokenizerFast,
    T5Config,
)

from pipeline.vlm import prompts
from pipeline.vlm.backbone_dir import QFORMER_SUBFOLDER, TINY_RANDOM_FILE, fsync_tree
from pipeline.vlm.presets import RANDOM_TINY, BackbonePreset, get_preset
from pipeline.vlm.tokenizer import build_llm_tokenizer, build_qformer_tokenizer, corpus_sha256

log = logging.getLogger(__name__)
transformers.utils.logging.disable_progress_bar()  # as pipeline.vlm.loading: no bars in logs and test output

TINY_BUILDER_VERSION = 1  # bump when build_tiny_backbone changes what it writes


def _tiny_spec_hash(preset: BackbonePreset, seed: int, family: str) -> str:
    spec = {"tiny": preset.tiny, "seed": seed, "family": family, "builder": TINY_BUILDER_VERSION}
    spec["corpus"], spec["transformers"] = corpus_sha256(), transformers.__version__.split(".")[0]
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def tiny_cache_dir(seed: int = 0) -> Path:
    """Where `resolve_backbone('tiny-random')` keeps its build: $NAVGPT2_CACHE or ~/.cache/navgpt2, one dir per
    spec."""
    root = Path(os.environ.get("NAVGPT2_CACHE") or Path.home() / ".cache" / "navgpt2")
    return root / f"tiny-seed{seed}-{_tiny_spec_hash(get_preset(RANDOM_TINY), seed, 't5')}"


def _text_config(family: str, vocab: int, text: dict) -> T5Config | LlamaConfig:
    """The LLM's config: FlanT5-like (untied lm_head, no dropout) or a LLaMA of the same sizes."""
    if family == "t5":
        return T5Config(
            vocab_size=vocab,
            dropout_rate=0.0,
            decoder_start_token_id=0,
            pad_token_id=0,
            eos_token_id=1,
            tie_word_embeddings=False,
            **text,
        )
    return LlamaConfig(
        vocab_size=vocab,
        hidden_size=text["d_model"],
        intermediate_size=text["d_ff"],
        num_hidden_layers=text["num_layers"],
        num_attention_heads=text["num_heads"],
        num_key_value_heads=text["num_heads"],
        max_position_embeddings=2048,
        bos_token_id=1,
        eos_token_id=2,
        tie_word_embeddings=False,
    )


def _model_config(family: str, spec: dict, llm_vocab: int, qformer_vocab: int) -> InstructBlipConfig:
    vision = InstructBlipVisionConfig(initializer_range=0.02, **spec["vision"])  # HF default 1e-10: a dead ViT
    qformer = InstructBlipQFormerConfig(
        vocab_size=qformer_vocab, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0, **spec["qformer"]
    )
    return InstructBlipConfig(
        vision_config=vision.to_dict(),
        qformer_config=qformer.to_dict(),
        text_config=_text_config(family, llm_vocab, spec["text"]).to_dict(),
        num_query_tokens=prompts.NUM_QUERY_TOKENS,
    )


def _random_model(config: InstructBlipConfig, seed: int, family: str) -> InstructBlipForConditionalGeneration:
    """The model drawn from `seed`, leaving the global RNG state as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = InstructBlipForConditionalGeneration(config)
        with torch.no_grad():  # HF zero-inits the queries; BLIP-2 draws them from N(0, 0.02)
            model.query_tokens.normal_(0.0, config.initializer_range)
            lm = model.language_model
            if family == "t5":  # FlanT5's lm_head is untied (v5 T5Config always says tied; loading unties)
                lm.lm_head.weight = torch.nn.Parameter(torch.randn_like(lm.lm_head.weight))
    return model


def build_tiny_backbone(out_dir: str | Path, seed: int = 0, family: str = "t5") -> Path:
    """Write the tiny InstructBLIP (random weights from `seed`, offline tokenizers) as a normal HF directory.

    Built in a temp dir beside `out_dir`, fsynced, then renamed: a reader never sees half a backbone. If another
    process finished first, its build is kept. Same seed -> byte-identical `model.safetensors`. `family='llama'`
    builds a decoder-only variant (used by the tests of the Vicuna code path; not a preset).
    """
    out_dir, spec = Path(out_dir), get_preset(RANDOM_TINY).tiny
    llm_tok = build_llm_tokenizer(family, spec["llm_vocab_size"])
    q_tok = build_qformer_tokenizer(spec["qformer_vocab_size"])
    if family == "t5":
        llm_special = {"pad_token": "<pad>", "eos_token": "</s>", "unk_token": "<unk>"}
    else:
        llm_special = {"bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>"}
    llm = PreTrainedTokenizerFast(tokenizer_object=llm_tok, **llm_special)
    config = _model_config(family, spec, llm_tok.get_vocab_size(), q_tok.get_vocab_size())
    model = _random_model(config, seed, family)
    qformer_kwargs = {
        "pad_token": "[PAD]",
        "unk_token": "[UNK]",
        "cls_token": "[CLS]",
        "sep_token": "[SEP]",
        "mask_token": "[MASK]",
        "model_max_length": 512,
    }
    qtok = PreTrainedTokenizerFast(tokenizer_object=q_tok, **qformer_kwargs)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}."))
    try:
        model.save_pretrained(tmp)
        llm.save_pretrained(tmp)
        qtok.save_pretrained(tmp / QFORMER_SUBFOLDER)
        BlipImageProcessorPil(size={"height": 224, "width": 224}).save_pretrained(tmp)
        (tmp / TINY_RANDOM_FILE).write_text(json.dumps({"seed": seed, "family": family, "spec": spec}, indent=2))
        fsync_tree(tmp)
        try:
            os.rename(tmp, out_dir)
        except OSError:
            if not (out_dir / "config.json").is_file():
                raise
            log.info("tiny backbone already built by another process at %s", out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("built tiny backbone (seed %d, %s) at %s", seed, family, out_dir)
    return out_dir
