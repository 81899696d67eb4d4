"""The frozen InstructBLIP of NavGPT-2: backbone presets, the offline `tiny` builder, loading, latents, generation.

The only module of the project that imports `transformers`. Follows the official NavGPT-2 code
(GengzeZhou/NavGPT-2, `blip2_t5_instruct_nav.py`, `NavGPT_model.py`):
- the LLM tokenizer gains `[IMG]`, `[/IMG]`, `<image>`, `[INST]`, `[/INST]`; the embedding matrix is resized to
  the tokenizer length and the new rows are the mean of the existing rows (we do the same for an untied
  `lm_head`; the official code leaves its new rows at the resize default). Deviations: the official T5 variant
  also adds an unused `[DEC]` bos token, which we do not; for Vicuna we add `[PAD]` only when there is no pad
  token, and keep the tokenizer's own bos/eos/unk (the official code maps them all to `</s>`).
- the Q-former takes text (a fixed query for cached view latents, the instruction for `reason`), its 32 query
  outputs are projected by `language_projection` and written over the `<image>` placeholders of the prompt's
  input embeddings, one run of 32 per image, so one prompt may hold several images;
- latents are the last encoder layer (FlanT5) or last decoder layer (Vicuna, HF `hidden_states[-1]`, i.e.
  after the final norm) hidden states.
Precomputed ViT features are the ViT's output before its final LayerNorm (official `ln_vision` input).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # loading never touches the network

import numpy as np  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402
from transformers import (  # noqa: E402
    AddedToken,
    AutoTokenizer,
    BlipImageProcessorPil,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    PreTrainedTokenizerFast,
)

from pipeline.vlm import prompts  # noqa: E402
from pipeline.common.errors import InputError  # noqa: E402
from pipeline.store.provenance import STAGE1_FILE, stage1_base  # noqa: E402

log = logging.getLogger(__name__)
transformers.utils.logging.disable_progress_bar()

PRESETS_PATH = Path(__file__).resolve().parents[2] / "manifests" / "backbones.json"
TINY_BUILDER_VERSION = 1  # bump when build_tiny_backbone changes what it writes
QFORMER_SUBFOLDER = "qformer_tokenizer"  # where HF InstructBlipProcessor keeps the Q-former tokenizer
RANDOM_TINY = "tiny-random"  # the preset whose weights are drawn from a seed (build_tiny_backbone)
STAGE1_WEIGHTS = "qformer.safetensors"
# What stage 1 trains (paper Sec. 3.3; official `blip2_t5_instruct_nav.py` freezes the ViT and the LLM): the query
# tokens, the Q-former (its text embeddings included), `ln_vision` (HF: vision_model.post_layernorm), the projection.
STAGE1_PREFIXES = ("query_tokens", "qformer.", "vision_model.post_layernorm.", "language_projection.")


@dataclass(frozen=True)
class BackbonePreset:
    name: str
    family: str  # 't5' (encoder-decoder FlanT5) or 'llama' (decoder-only Vicuna)
    d_model: int  # LLM hidden width = latent width
    vision_hidden: int  # ViT width (EVA-CLIP ViT-g: 1408)
    num_query_tokens: int  # Q-former queries = image tokens per view
    hf_id: str | None = None  # Hugging Face repo id (real presets)
    seed: int = 0  # tiny only: initialisation seed
    tiny: dict | None = None  # random tiny only: layer sizes (manifests/backbones.json)
    shipped: str | None = None  # a backbone directory in this repository (the pretrained tiny), repo-relative

    def __post_init__(self) -> None:
        if self.family not in ("t5", "llama"):
            raise ValueError(f"preset {self.name}: family must be 't5' or 'llama', got {self.family!r}")
        if min(self.d_model, self.vision_hidden, self.num_query_tokens) < 1:
            raise ValueError(f"preset {self.name}: sizes must be positive")
        if sum(x is not None for x in (self.hf_id, self.tiny, self.shipped)) != 1:
            raise ValueError(
                f"preset {self.name}: exactly one of hf_id (real), tiny (built locally) and shipped (in the repo) is set"
            )


def load_presets(path: Path = PRESETS_PATH) -> dict[str, BackbonePreset]:
    from pipeline.common.jsonio import read_json

    data = read_json(path)
    try:
        return {name: BackbonePreset(name=name, **spec) for name, spec in data["presets"].items()}
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"invalid backbone presets ({e})") from None


def get_preset(name: str) -> BackbonePreset:
    presets = load_presets()
    if name not in presets:
        raise InputError(PRESETS_PATH, f"unknown backbone '{name}'; known: {', '.join(presets)}")
    return presets[name]


def _tiny_spec_hash(preset: BackbonePreset, seed: int, family: str) -> str:
    from pipeline.vlm.tokenizer import corpus_sha256

    spec = {"tiny": preset.tiny, "seed": seed, "family": family, "builder": TINY_BUILDER_VERSION}
    spec["corpus"], spec["transformers"] = corpus_sha256(), transformers.__version__.split(".")[0]
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def tiny_cache_dir(seed: int = 0) -> Path:
    """Where `resolve_backbone('tiny-random')` keeps its build: $NAVGPT2_CACHE or ~/.cache/navgpt2, one dir per
    spec."""
    root = Path(os.environ.get("NAVGPT2_CACHE") or Path.home() / ".cache" / "navgpt2")
    return root / f"tiny-seed{seed}-{_tiny_spec_hash(get_preset(RANDOM_TINY), seed, 't5')}"


def is_backbone_dir(path: str | Path) -> bool:
    """A full HF backbone directory, or a stage-1 directory (base reference + tuned Q-former)."""
    p = Path(path)
    return (p / "config.json").is_file() or (p / STAGE1_FILE).is_file()


def resolve_backbone(name: str, backbone_path: str | Path | None = None) -> Path:
    """The local directory of a backbone: `name` is a preset or a backbone directory (e.g. written by
    `navgpt2 tune-qformer`). `tiny-random` is built once into its cache dir; `tiny` is the pretrained tiny shipped in
    the repository; real presets are looked up in `backbone_path` (the model dir itself, or `DIR/{name}`, or
    `DIR/{repo name}`), then in the HF cache (offline)."""
    if name not in load_presets() and is_backbone_dir(name):
        return Path(name)
    preset = get_preset(name)
    if preset.shipped is not None:
        if backbone_path is not None and is_backbone_dir(backbone_path):
            return Path(backbone_path)
        out = PRESETS_PATH.parents[1] / preset.shipped
        if not (out / "config.json").is_file():
            raise InputError(out, f"the shipped '{name}' backbone is missing (re-create it: navgpt2 pretrain-tiny)")
        return out
    if preset.tiny is not None:
        if backbone_path is not None and (Path(backbone_path) / "config.json").is_file():
            return Path(backbone_path)
        out = Path(backbone_path) if backbone_path is not None else tiny_cache_dir(preset.seed)
        if not (out / "config.json").is_file():
            build_tiny_backbone(out, seed=preset.seed)
        return out
    looked: list[str] = []
    if backbone_path is not None:
        base = Path(backbone_path)
        for cand in (base, base / name, base / preset.hf_id.split("/")[-1]):
            if (cand / "config.json").is_file():
                return cand
            looked.append(str(cand))
    from huggingface_hub import constants, try_to_load_from_cache

    hit = try_to_load_from_cache(preset.hf_id, "config.json")
    if isinstance(hit, str):
        return Path(hit).parent
    looked.append(f"{constants.HF_HUB_CACHE} ({preset.hf_id})")
    raise InputError(
        backbone_path if backbone_path is not None else constants.HF_HUB_CACHE,
        f"backbone '{name}' not found; looked in {'; '.join(looked)}; download {preset.hf_id} on a machine with "
        "internet (hf download) and pass --backbone-path DIR",
    )


def _fsync_tree(root: Path) -> None:
    for p in sorted(root.rglob("*")):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    for d in [root, *sorted(p for p in root.rglob("*") if p.is_dir())]:
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def build_tiny_backbone(out_dir: str | Path, seed: int = 0, family: str = "t5") -> Path:
    """Write the tiny InstructBLIP (random weights from `seed`, offline tokenizers) as a normal HF directory.

    Built in a temp dir beside `out_dir`, fsynced, then renamed: a reader never sees half a backbone. If another
    process finished first, its build is kept. Same seed -> byte-identical `model.safetensors`. `family='llama'`
    builds a decoder-only variant (used by the tests of the Vicuna code path; not a preset).
    """
    from transformers import InstructBlipQFormerConfig, InstructBlipVisionConfig, LlamaConfig, T5Config

    from pipeline.vlm.tokenizer import build_llm_tokenizer, build_qformer_tokenizer

    out_dir, spec = Path(out_dir), get_preset(RANDOM_TINY).tiny
    llm_tok = build_llm_tokenizer(family, spec["llm_vocab_size"])
    q_tok = build_qformer_tokenizer(spec["qformer_vocab_size"])
    vocab = llm_tok.get_vocab_size()
    if family == "t5":
        text = T5Config(vocab_size=vocab, dropout_rate=0.0, decoder_start_token_id=0, pad_token_id=0, eos_token_id=1,
                        tie_word_embeddings=False, **spec["text"])  # fmt: skip
        llm = PreTrainedTokenizerFast(tokenizer_object=llm_tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    else:
        t = spec["text"]
        text = LlamaConfig(vocab_size=vocab, hidden_size=t["d_model"], intermediate_size=t["d_ff"],
                           num_hidden_layers=t["num_layers"], num_attention_heads=t["num_heads"],
                           num_key_value_heads=t["num_heads"], max_position_embeddings=2048, bos_token_id=1,
                           eos_token_id=2, tie_word_embeddings=False)  # fmt: skip
        llm = PreTrainedTokenizerFast(tokenizer_object=llm_tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>")
    vision = InstructBlipVisionConfig(initializer_range=0.02, **spec["vision"])  # HF default 1e-10: a dead ViT
    qformer = InstructBlipQFormerConfig(vocab_size=q_tok.get_vocab_size(), hidden_dropout_prob=0.0,
                                        attention_probs_dropout_prob=0.0, **spec["qformer"])  # fmt: skip
    config = InstructBlipConfig(vision_config=vision.to_dict(), qformer_config=qformer.to_dict(),
                                text_config=text.to_dict(), num_query_tokens=prompts.NUM_QUERY_TOKENS)  # fmt: skip
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = InstructBlipForConditionalGeneration(config)
        with torch.no_grad():  # HF zero-inits the queries; BLIP-2 draws them from N(0, 0.02)
            model.query_tokens.normal_(0.0, config.initializer_range)
            lm = model.language_model
            if family == "t5":  # FlanT5's lm_head is untied (v5 T5Config always says tied; loading unties)
                lm.lm_head.weight = torch.nn.Parameter(torch.randn_like(lm.lm_head.weight))
    qtok = PreTrainedTokenizerFast(tokenizer_object=q_tok, pad_token="[PAD]", unk_token="[UNK]", cls_token="[CLS]",
                                   sep_token="[SEP]", mask_token="[MASK]", model_max_length=512)  # fmt: skip
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}."))
    try:
        model.save_pretrained(tmp)
        llm.save_pretrained(tmp)
        qtok.save_pretrained(tmp / QFORMER_SUBFOLDER)
        BlipImageProcessorPil(size={"height": 224, "width": 224}).save_pretrained(tmp)
        (tmp / "navgpt2_tiny.json").write_text(json.dumps({"seed": seed, "family": family, "spec": spec}, indent=2))
        _fsync_tree(tmp)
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


def _file_sha256(path: Path) -> str:
    """sha256 of a file; a Hugging Face cache symlink to `blobs/<sha256>` (LFS files) is not re-read."""
    target = path.resolve()
    if path.is_symlink() and target.parent.name == "blobs" and len(target.name) == 64:
        return target.name
    h = hashlib.sha256()
    with open(target, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_digest(path: Path) -> str:
    """sha256 over the weight files of a directory (name and content hash of each, sorted)."""
    files = sorted([*Path(path).glob("*.safetensors"), *Path(path).glob("*.bin")])
    return hashlib.sha256("".join(f"{p.name}:{_file_sha256(p)}\n" for p in files).encode()).hexdigest()


def _add_nav_tokens(model: Any, tokenizer: Any, family: str) -> list[int]:
    """Add NavGPT-2's tokens; resize the LLM's embeddings (and an untied lm_head) to the tokenizer length, new rows
    = mean of the rows of the tokens that were there before (official: `input_embeddings[:-num_new].mean(0)`)."""
    before = len(tokenizer)
    tokenizer.add_tokens(
        [AddedToken(t, special=True, normalized=False) for t in prompts.NAV_TOKENS], special_tokens=True
    )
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
            new_head = torch.nn.Linear(head.in_features, n_rows, bias=False, device=head.weight.device,
                                       dtype=head.weight.dtype)  # fmt: skip
            new_head.weight = new_emb.weight if tied else torch.nn.Parameter(grown(head.weight))
            lm.set_output_embeddings(new_head)
    lm.config.vocab_size = model.config.text_config.vocab_size = n_rows
    return new_ids


def _marker_span(ids: Sequence[int], inst_ids: Sequence[int], text: str) -> tuple[int, int]:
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
    tokenizer.add_tokens(
        [AddedToken(t, special=True, normalized=False) for t in prompts.NAV_TOKENS], special_tokens=True
    )
    inst_ids = tokenizer.convert_tokens_to_ids([prompts.INST_START, prompts.INST_END])
    enc = tokenizer([prompts.instruction_prompt(s) for s in instructions])["input_ids"]
    counts = []
    for ids, text in zip(enc, instructions, strict=True):
        s, e = _marker_span(ids, inst_ids, text)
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


class FrozenVLM:
    """A frozen InstructBLIP in eval mode, gradients off; every method runs under `torch.inference_mode`."""

    def __init__(self, model: Any, tokenizer: Any, qformer_tokenizer: Any, image_processor: Any, path: Path,
                 name: str, family: str, new_token_ids: list[int]) -> None:  # fmt: skip
        self.model, self.tokenizer, self.qformer_tokenizer = model, tokenizer, qformer_tokenizer
        self.image_processor, self.path, self.name, self.family = image_processor, path, name, family
        self.new_token_ids = new_token_ids
        self.stage1_of: Path | None = None  # base backbone dir when this is a stage-1 (tuned Q-former) backbone
        cfg = model.config
        self.d_model = int(cfg.text_config.hidden_size if family == "llama" else cfg.text_config.d_model)
        self.num_query_tokens = int(cfg.num_query_tokens)
        self.vision_hidden = int(cfg.vision_config.hidden_size)
        self.n_patches = (cfg.vision_config.image_size // cfg.vision_config.patch_size) ** 2 + 1  # 257
        self.placeholder_id = tokenizer.convert_tokens_to_ids(prompts.IMAGE_PLACEHOLDER)
        self.inst_ids = tokenizer.convert_tokens_to_ids([prompts.INST_START, prompts.INST_END])
        self.device, self.dtype = model.device, model.dtype
        model.config.image_token_id = self.placeholder_id

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", dtype: torch.dtype = torch.float32,
             name: str | None = None) -> FrozenVLM:  # fmt: skip
        """Load a local HF InstructBLIP directory, offline (`local_files_only`), and add NavGPT-2's tokens."""
        path = Path(path)
        if (path / STAGE1_FILE).is_file():
            return cls._load_stage1(path, device=device, dtype=dtype, name=name)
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
        new_ids = _add_nav_tokens(model, tokenizer, family)
        model.to(device).eval().requires_grad_(False)
        return cls(model, tokenizer, qtok, image_processor, path, name or path.name, family, new_ids)

    @classmethod
    def _load_stage1(cls, path: Path, device: str, dtype: torch.dtype, name: str | None) -> FrozenVLM:
        """A `navgpt2 tune-qformer` directory: load its base backbone, then overwrite the stage-1 parameters."""
        from safetensors.torch import load_file

        from pipeline.common.jsonio import read_json

        base_dir, meta = stage1_base(path), read_json(path / STAGE1_FILE)
        base_hash = meta["base"].get("weights_hash")
        if not isinstance(base_hash, str):
            raise InputError(path / STAGE1_FILE, "expected the sha256 of the base's weights", field="base.weights_hash")
        found = weights_digest(base_dir)
        if found != base_hash:
            raise InputError(path / STAGE1_FILE, f"base backbone {base_dir} has other weights than the ones tuned "
                             f"(field 'base.weights_hash': {base_hash[:12]}, found {found[:12]})")  # fmt: skip
        vlm = cls.load(base_dir, device=device, dtype=dtype, name=name or path.name)
        try:
            tuned = load_file(path / STAGE1_WEIGHTS)
        except (OSError, ValueError) as e:
            raise InputError(path / STAGE1_WEIGHTS, f"cannot read the tuned Q-former ({e})") from None
        params = dict(vlm.model.named_parameters())
        want = {k for k in params if k.startswith(STAGE1_PREFIXES)}
        if set(tuned) != want:
            odd = sorted(set(tuned) ^ want)[0]
            raise InputError(
                path / STAGE1_WEIGHTS, f"tensor set differs from the base's stage-1 parameters (e.g. {odd!r})"
            )
        with torch.no_grad():
            for k, v in tuned.items():
                if v.shape != params[k].shape:
                    raise InputError(
                        path / STAGE1_WEIGHTS,
                        f"tensor {k!r} has shape {tuple(v.shape)}, base has {tuple(params[k].shape)}",
                    )
                params[k].copy_(v.to(params[k].dtype))
        vlm.path, vlm.stage1_of = path, base_dir
        return vlm

    @classmethod
    def from_preset(cls, name: str, backbone_path: str | Path | None = None, device: str = "cpu",
                    dtype: torch.dtype = torch.float32) -> FrozenVLM:  # fmt: skip
        return cls.load(resolve_backbone(name, backbone_path), device=device, dtype=dtype, name=name)

    @cached_property
    def weights_hash(self) -> str:
        """sha256 over the weight files (name and content hash of each, sorted); with the base's for stage 1."""
        if self.stage1_of is None:
            return weights_digest(self.path)
        # a stage-1 dir: its tuned tensors on top of the base's weights
        return hashlib.sha256(
            f"base:{weights_digest(self.stage1_of)}\n{weights_digest(self.path)}".encode()
        ).hexdigest()

    @cached_property
    def config_hash(self) -> str:
        """sha256 of what besides the weights fixes the outputs: model config, added tokens, tokenizer and
        image-processor files (volatile keys such as the transformers version and the dtype left out)."""
        cfg = {k: v for k, v in self.model.config.to_dict().items()
               if k not in ("transformers_version", "_name_or_path", "dtype", "torch_dtype")}  # fmt: skip
        h = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode())
        h.update(json.dumps([prompts.NAV_TOKENS, self.new_token_ids]).encode())
        files_dir = self.stage1_of or self.path  # a stage-1 dir uses its base's tokenizers and image processor
        for rel in ("tokenizer.json", "spiece.model", "tokenizer.model", "preprocessor_config.json",
                    f"{QFORMER_SUBFOLDER}/tokenizer.json", f"{QFORMER_SUBFOLDER}/vocab.txt"):  # fmt: skip
            if (files_dir / rel).is_file():
                h.update(f"{rel}:{_file_sha256(files_dir / rel)}\n".encode())
        return h.hexdigest()

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """uint8 [H, W, 3] images -> [n, 3, 224, 224] float pixel values (bicubic resize, CLIP mean/std)."""
        for i, img in enumerate(images):
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
                raise ValueError(f"image {i}: expected uint8 [H, W, 3], got {img.dtype} {img.shape}")
        return self.image_processor(images=list(images), return_tensors="pt")["pixel_values"]

    @torch.inference_mode()
    def vit_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """ViT patch features before the final LayerNorm, as precomputed feature files hold them. [n, 257, Dv]"""
        return self.vit_forward(pixel_values)

    def vit_forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """`vit_features` with autograd: one ViT pass that several Q-former texts can share (tiny pre-training)."""
        vm = self.model.vision_model
        x = vm.embeddings(pixel_values.to(self.device, self.dtype))
        return vm.encoder(inputs_embeds=x).last_hidden_state

    @torch.inference_mode()
    def image_tokens(self, pixel_values: torch.Tensor | None, qformer_text: str | Sequence[str],
                     vit_features: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:  # fmt: skip
        """ViT (skipped given `vit_features`) -> Q-former with text -> projection. [n, 32, d_model], model dtype."""
        return self.encode_images(pixel_values, qformer_text, vit_features)

    def encode_images(self, pixel_values: torch.Tensor | None, qformer_text: str | Sequence[str],
                      vit_features: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:  # fmt: skip
        """`image_tokens` with autograd (training: stage 1, the tiny pre-training)."""
        vm = self.model.vision_model
        if vit_features is not None:
            feats = torch.as_tensor(vit_features)
            if feats.ndim != 3 or feats.shape[1:] != (self.n_patches, self.vision_hidden):
                raise InputError(
                    f"backbone {self.name}",
                    f"ViT features of shape {tuple(feats.shape)}, expected (n, {self.n_patches}, {self.vision_hidden})"
                    " (the backbone's ViT tokens x width; EVA-CLIP ViT-g/14: 257 x 1408)",
                )
            image_embeds = vm.post_layernorm(feats.to(self.device, self.dtype))  # [n, 257, Dv]
        elif pixel_values is not None:
            image_embeds = vm(pixel_values=pixel_values.to(self.device, self.dtype)).last_hidden_state
        else:
            raise ValueError("give pixel_values or vit_features")
        n = image_embeds.shape[0]
        texts = [qformer_text] * n if isinstance(qformer_text, str) else list(qformer_text)
        if len(texts) != n:
            raise ValueError(f"{len(texts)} Q-former texts for {n} images")
        q = self.qformer_tokenizer(texts, padding="longest", truncation=True, return_tensors="pt",
                                   max_length=self.model.config.qformer_config.max_position_embeddings)  # fmt: skip
        queries = self.model.query_tokens.expand(n, -1, -1)  # [n, 32, Hq]
        ones = torch.ones(n, self.num_query_tokens, dtype=torch.long, device=self.device)
        out = self.model.qformer(
            input_ids=q["input_ids"].to(self.device),
            attention_mask=torch.cat([ones, q["attention_mask"].to(self.device)], 1),
            query_embeds=queries,
            encoder_hidden_states=image_embeds,
            encoder_attention_mask=torch.ones(image_embeds.shape[:2], dtype=torch.long, device=self.device),
        ).last_hidden_state  # [n, 32 + T_q, Hq]
        return self.model.language_projection(out[:, : self.num_query_tokens].to(self.dtype))  # [n, 32, d]

    def embed(self, input_ids: torch.Tensor, image_tokens: torch.Tensor | None = None) -> torch.Tensor:
        """LLM input embeddings with the image tokens written over the placeholders, in reading order. [B, T, d]"""
        input_ids = input_ids.to(self.device)
        embeds = self.model.language_model.get_input_embeddings()(input_ids)  # [B, T, d]
        is_ph = input_ids == self.placeholder_id  # [B, T]
        n_img = 0 if image_tokens is None else image_tokens.shape[0] * image_tokens.shape[1]
        if int(is_ph.sum()) != n_img:
            raise ValueError(f"prompt holds {int(is_ph.sum())} image placeholders, got {n_img} image tokens")
        if image_tokens is None:
            return embeds
        flat = image_tokens.reshape(-1, self.d_model).to(embeds.dtype)  # [k * 32, d]
        return embeds.masked_scatter(is_ph[..., None], flat)

    def lm_loss(
        self, prompts_: Sequence[str], image_tokens: torch.Tensor | None, targets: Sequence[str]
    ) -> torch.Tensor:
        """The LLM's language-modelling loss of `targets` given `prompts_` with `image_tokens` spliced in reading order
        (mean over target tokens, as LAVIS/HF). FlanT5: prompt -> encoder, target -> decoder labels (+ `</s>`).
        Vicuna: prompt + target in one causal sequence, the prompt's positions masked out of the loss."""
        tok = self.tokenizer
        enc = tok(list(prompts_), padding="longest", return_tensors="pt")
        if self.family == "t5":
            lab = tok(list(targets), padding="longest", return_tensors="pt")
            labels = lab["input_ids"].masked_fill(lab["attention_mask"] == 0, -100).to(self.device)
            embeds = self.embed(enc["input_ids"], image_tokens)
            out = self.model.language_model(inputs_embeds=embeds, attention_mask=enc["attention_mask"].to(self.device),
                                            labels=labels)  # fmt: skip
            return out.loss
        seqs, masks = [], []
        for p_ids, t in zip(tok(list(prompts_))["input_ids"], targets, strict=True):
            t_ids = tok(t, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
            seqs.append(p_ids + t_ids)
            masks.append([0] * len(p_ids) + [1] * len(t_ids))
        width = max(map(len, seqs))
        ids = torch.tensor([q + [tok.pad_token_id] * (width - len(q)) for q in seqs])
        attn = torch.tensor([[1] * len(q) + [0] * (width - len(q)) for q in seqs])
        in_target = torch.tensor([m + [0] * (width - len(m)) for m in masks]).bool()
        labels = ids.masked_fill(~in_target, -100).to(self.device)
        out = self.model.language_model(inputs_embeds=self.embed(ids, image_tokens), attention_mask=attn.to(self.device),
                                        labels=labels)  # fmt: skip
        return out.loss

    def save(self, out_dir: str | Path, extra: dict[str, Any] | None = None) -> Path:
        """Write this backbone (weights, config, tokenizers with NavGPT-2's tokens, image processor) as a normal HF
        directory, atomically (temp dir, fsync, rename); `extra` goes to `navgpt2_backbone.json`."""
        out_dir = Path(out_dir)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}."))
        try:
            self.model.save_pretrained(tmp)
            self.tokenizer.save_pretrained(tmp)
            self.qformer_tokenizer.save_pretrained(tmp / QFORMER_SUBFOLDER)
            self.image_processor.save_pretrained(tmp)
            if extra is not None:
                (tmp / "navgpt2_backbone.json").write_text(json.dumps(extra, indent=2, sort_keys=True) + "\n")
            _fsync_tree(tmp)
            old = out_dir.with_name(f".{out_dir.name}.old")
            if out_dir.exists():
                os.rename(out_dir, old)
            os.rename(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return out_dir

    def _hidden(self, embeds: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        """Last encoder layer (T5) or last decoder layer after the final norm (LLaMA). [B, T, d]"""
        lm = self.model.language_model
        stack = lm.get_encoder() if self.family == "t5" else lm.model
        return stack(inputs_embeds=embeds, attention_mask=attention_mask.to(self.device)).last_hidden_state

    @torch.inference_mode()
    def view_latents(self, pixel_values: torch.Tensor | None, query_text: str = prompts.VIEW_QUERY,
                     vit_features: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:  # fmt: skip
        """The LLM's hidden states at the 32 placeholders of the view prompt `[IMG]<image>x32[/IMG]`.
        [n, 32, d_model] float32 on CPU."""
        return self.view_hidden(self.image_tokens(pixel_values, query_text, vit_features)).float().cpu()

    def view_hidden(self, tokens: torch.Tensor) -> torch.Tensor:
        """`view_latents` of given image tokens [n, 32, d], with autograd (the tiny pre-training aligns them)."""
        n = tokens.shape[0]
        ids = self.tokenizer([prompts.view_prompt(self.num_query_tokens)], return_tensors="pt")["input_ids"]
        ids = ids.expand(n, -1).to(self.device)  # [n, T]
        hidden = self._hidden(self.embed(ids, tokens), torch.ones_like(ids))  # [n, T, d]
        return hidden[ids == self.placeholder_id].view(n, self.num_query_tokens, self.d_model)

    def instruction_token_ids(self, instructions: Sequence[str]) -> list[list[int]]:
        """The LLM token ids strictly between `[INST]` and `[/INST]` of each navigation prompt."""
        enc = self.tokenizer([prompts.instruction_prompt(s) for s in instructions])["input_ids"]
        return [ids[s + 1 : e] for ids, (s, e) in zip(enc, self._marker_spans(enc, instructions), strict=True)]

    def _marker_spans(self, enc: Sequence[Sequence[int]], instructions: Sequence[str]) -> list[tuple[int, int]]:
        return [_marker_span(ids, self.inst_ids, text) for ids, text in zip(enc, instructions, strict=True)]

    @torch.inference_mode()
    def instruction_latents(self, instructions: Sequence[str]) -> list[torch.Tensor]:
        """Hidden states strictly between the markers of the navigation prompt, one [L_i, d] float32 CPU tensor per
        instruction; batched with right padding (equal to unbatched: T5's encoder masks pads, LLaMA is causal)."""
        if not instructions:
            return []
        hidden, spans = self.instruction_hidden(instructions)
        hidden = hidden.float().cpu()
        return [hidden[i, s + 1 : e].clone() for i, (s, e) in enumerate(spans)]

    def instruction_hidden(self, instructions: Sequence[str]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
        """Hidden states of the padded navigation prompts [B, T, d] (autograd on) and each one's marker span."""
        enc = self.tokenizer([prompts.instruction_prompt(s) for s in instructions], padding="longest",
                             return_tensors="pt")  # fmt: skip
        hidden = self._hidden(self.embed(enc["input_ids"]), enc["attention_mask"])  # [B, T, d]
        return hidden, self._marker_spans(enc["input_ids"].tolist(), instructions)

    @torch.inference_mode()
    def generate(self, prompt: str, image_tokens: torch.Tensor, num_beams: int = 5, repetition_penalty: float = 1.5,
                 max_new_tokens: int = 256, length_penalty: float = 1.0) -> str:  # fmt: skip
        """Splice `image_tokens` [k, 32, d] (k runs of placeholders in `prompt`) and generate with the LLM (official
        defaults: beam 5, repetition penalty 1.5, 256 new tokens, length penalty 1, greedy beams, min length 1)."""
        return self.generate_many(
            [prompt], image_tokens, num_beams, repetition_penalty, max_new_tokens, length_penalty
        )[0]

    @torch.inference_mode()
    def generate_many(self, prompts_: Sequence[str], image_tokens: torch.Tensor | None, num_beams: int = 5,
                      repetition_penalty: float = 1.5, max_new_tokens: int = 256,
                      length_penalty: float = 1.0) -> list[str]:  # fmt: skip
        """`generate` for a batch of prompts (right-padded; the image tokens of all prompts in reading order).
        FlanT5 only for batches: a decoder-only LLM would need left padding."""
        if len(prompts_) > 1 and self.family != "t5":
            raise ValueError("batched generation needs an encoder-decoder LLM; generate one prompt at a time")
        enc = self.tokenizer(list(prompts_), padding="longest", return_tensors="pt")
        embeds = self.embed(enc["input_ids"], image_tokens)
        with warnings.catch_warnings():  # as official: the penalty covers generated tokens, not the prompt
            warnings.filterwarnings("ignore", message="Passing `repetition_penalty` with `inputs_embeds`")
            out = self.model.language_model.generate(
                inputs_embeds=embeds,
                attention_mask=enc["attention_mask"].to(self.device),
                num_beams=num_beams,
                repetition_penalty=repetition_penalty,
                max_new_tokens=max_new_tokens,
                length_penalty=length_penalty,
                min_length=1,
                do_sample=False,
                num_return_sequences=1,
                pad_token_id=self.tokenizer.pad_token_id,
            )
        return [t.strip() for t in self.tokenizer.batch_decode(out, skip_special_tokens=True)]
