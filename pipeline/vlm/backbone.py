"""The frozen InstructBLIP of NavGPT-2: image tokens, view and instruction latents, the LM loss, generation.

Follows the official NavGPT-2 code (GengzeZhou/NavGPT-2, `blip2_t5_instruct_nav.py`, `NavGPT_model.py`):
- the Q-former takes text (a fixed query for cached view latents, the instruction for `reason`), its 32 query
  outputs are projected by `language_projection` and written over the `<image>` placeholders of the prompt's
  input embeddings, one run of 32 per image, so one prompt may hold several images;
- latents are the last encoder layer (FlanT5) or last decoder layer (Vicuna, HF `hidden_states[-1]`, i.e.
  after the final norm) hidden states.
Precomputed ViT features are the ViT's output before its final LayerNorm (official `ln_vision` input).
Presets and their directories: pipeline.vlm.presets; loading and NavGPT-2's added tokens: pipeline.vlm.loading.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.common.errors import InputError
from pipeline.store.provenance import POST_LN_EPS, STAGE1_FILE
from pipeline.vlm import prompts
from pipeline.vlm.backbone_dir import PRETRAIN_FILE, QFORMER_SUBFOLDER, config_digest, replace_dir, weights_digest
from pipeline.vlm.loading import LoadedBackbone, checked_stage1_base, load_hf_backbone, marker_span, overlay_stage1
from pipeline.vlm.presets import resolve_backbone


class FrozenVLM:
    """A frozen InstructBLIP in eval mode, gradients off; every method runs under `torch.inference_mode`."""

    def __init__(self, parts: LoadedBackbone, path: Path, name: str) -> None:
        model, tokenizer, family = parts.model, parts.tokenizer, parts.family
        self.model, self.tokenizer, self.qformer_tokenizer = model, tokenizer, parts.qformer_tokenizer
        self.image_processor, self.path, self.name, self.family = parts.image_processor, path, name, family
        self.new_token_ids = parts.new_token_ids
        self.stage1_of: Path | None = None  # base backbone dir when this is a stage-1 (tuned Q-former) backbone
        self.overlaid: set[str] = set()  # the parameters a stage-1 dir overwrote on its base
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
    def load(
        cls, path: str | Path, device: str = "cpu", dtype: torch.dtype = torch.float32, name: str | None = None
    ) -> FrozenVLM:
        """Load a local backbone directory, offline (`local_files_only`), and add NavGPT-2's tokens. A stage-1
        directory (`navgpt2 tune-qformer`) loads its base backbone, then overwrites the stage-1 parameters."""
        path = Path(path)
        if (path / STAGE1_FILE).is_file():
            base_dir = checked_stage1_base(path)
            vlm = cls.load(base_dir, device=device, dtype=dtype, name=name or path.name)
            vlm.overlaid = overlay_stage1(vlm.model, path)
            vlm.path, vlm.stage1_of = path, base_dir
            return vlm
        return cls(load_hf_backbone(path, device, dtype), path, name or path.name)

    @classmethod
    def from_preset(
        cls, name: str, backbone_path: str | Path | None = None, device: str = "cpu", dtype: torch.dtype = torch.float32
    ) -> FrozenVLM:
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
        files_dir = self.stage1_of or self.path  # a stage-1 dir uses its base's tokenizers and image processor
        config = self.model.config.to_dict()
        eps = self.post_layernorm_eps
        if eps != self.model.config.vision_config.layer_norm_eps:  # set by a stage-1 dir (an imported ln_vision)
            config[POST_LN_EPS] = eps
        return config_digest(config, self.new_token_ids, files_dir)

    @property
    def post_layernorm_eps(self) -> float:
        return float(self.model.vision_model.post_layernorm.eps)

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
    def image_tokens(
        self,
        pixel_values: torch.Tensor | None,
        qformer_text: str | Sequence[str],
        vit_features: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
        """ViT (skipped given `vit_features`) -> Q-former with text -> projection. [n, 32, d_model], model dtype."""
        return self.encode_images(pixel_values, qformer_text, vit_features)

    def encode_images(
        self,
        pixel_values: torch.Tensor | None,
        qformer_text: str | Sequence[str],
        vit_features: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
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
        max_len = self.model.config.qformer_config.max_position_embeddings
        q = self.qformer_tokenizer(texts, padding="longest", truncation=True, return_tensors="pt", max_length=max_len)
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
            attn = enc["attention_mask"].to(self.device)
            out = self.model.language_model(inputs_embeds=embeds, attention_mask=attn, labels=labels)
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
        embeds = self.embed(ids, image_tokens)
        out = self.model.language_model(inputs_embeds=embeds, attention_mask=attn.to(self.device), labels=labels)
        return out.loss

    def save(self, out_dir: str | Path, extra: dict[str, Any]) -> Path:
        """Write this backbone (weights, config, tokenizers with NavGPT-2's tokens, image processor) as a normal HF
        directory, atomically (temp dir, fsync, rename); `extra` goes to `PRETRAIN_FILE`, which marks the directory
        as this method's output (`replace_dir` replaces nothing else)."""

        def write(tmp: Path) -> None:
            self.model.save_pretrained(tmp)
            self.tokenizer.save_pretrained(tmp)
            self.qformer_tokenizer.save_pretrained(tmp / QFORMER_SUBFOLDER)
            self.image_processor.save_pretrained(tmp)
            (tmp / PRETRAIN_FILE).write_text(json.dumps(extra, indent=2, sort_keys=True) + "\n")

        return replace_dir(Path(out_dir), write, PRETRAIN_FILE)

    def _hidden(self, embeds: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        """Last encoder layer (T5) or last decoder layer after the final norm (LLaMA). [B, T, d]"""
        lm = self.model.language_model
        stack = lm.get_encoder() if self.family == "t5" else lm.model
        return stack(inputs_embeds=embeds, attention_mask=attention_mask.to(self.device)).last_hidden_state

    @torch.inference_mode()
    def view_latents(
        self,
        pixel_values: torch.Tensor | None,
        query_text: str = prompts.VIEW_QUERY,
        vit_features: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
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
        return [marker_span(ids, self.inst_ids, text) for ids, text in zip(enc, instructions, strict=True)]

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
        texts = [prompts.instruction_prompt(s) for s in instructions]
        enc = self.tokenizer(texts, padding="longest", return_tensors="pt")
        hidden = self._hidden(self.embed(enc["input_ids"]), enc["attention_mask"])  # [B, T, d]
        return hidden, self._marker_spans(enc["input_ids"].tolist(), instructions)

    @torch.inference_mode()
    def generate(
        self,
        prompt: str,
        image_tokens: torch.Tensor,
        num_beams: int = 5,
        repetition_penalty: float = 1.5,
        max_new_tokens: int = 256,
        length_penalty: float = 1.0,
    ) -> str:
        """Splice `image_tokens` [k, 32, d] (k runs of placeholders in `prompt`) and generate with the LLM (official
        defaults: beam 5, repetition penalty 1.5, 256 new tokens, length penalty 1, greedy beams, min length 1)."""
        return self.generate_many(
            [prompt], image_tokens, num_beams, repetition_penalty, max_new_tokens, length_penalty
        )[0]

    @torch.inference_mode()
    def generate_many(
        self,
        prompts_: Sequence[str],
        image_tokens: torch.Tensor | None,
        num_beams: int = 5,
        repetition_penalty: float = 1.5,
        max_new_tokens: int = 256,
        length_penalty: float = 1.0,
    ) -> list[str]:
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
