"""The paper's joint navigation prompt through the frozen LLM: per decision, instruction and candidate latents.

Follows the official policy stage (GengzeZhou/NavGPT-2, `NavGPT_model.py`, `NavGPTLLM.forward` with
`load_patch_feature` and no thought target; `agent.py`, `_language_variable`): the Q-former reads each candidate
view's ViT tokens with the instruction as its text, the 32 projected queries of every candidate are written over
the placeholders of the navigation prompt (`prompts.navigation_prompt`, candidates in order), the LLM encoder
(FlanT5; Vicuna: the last decoder layer after its norm) runs over the whole prompt, and the policy reads the
hidden states at the image placeholders (`view_embeds`) and strictly between `[INST]` and `[/INST]`
(`instruct_text_embeds`). The LLM calls of a decision step cover all its running episodes (length-sorted groups of prompts).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from pipeline.vlm import prompts

MAX_PROMPT_TOKENS = 1024  # official `max_txt_len` of Blip2InstructNav; it truncates, we refuse (a cut prompt
# would lose candidates' image tokens)


class JointLatents(NamedTuple):
    instruction: np.ndarray  # [L, d] float16: hidden states between the markers
    views: np.ndarray  # [C, 32, d] float16: hidden states at each candidate's placeholders, in candidate order


@torch.inference_mode()
def joint_latents(
    vlm,
    instructions: Sequence[str],
    image_tokens: Sequence[torch.Tensor],
    rel_headings_rad: Sequence[Sequence[float]],
    chunk: int = 8,
) -> list[JointLatents]:
    """One decision per entry: its instruction, its candidates' image tokens [C, 32, d] (`FrozenVLM.image_tokens`
    with the instruction as Q-former text) and their headings relative to the agent. float16 out, as the store.
    The LLM runs on `chunk` prompts at a time, right-padded, grouped by length."""
    if not (len(instructions) == len(image_tokens) == len(rel_headings_rad)):
        raise ValueError("joint_latents: one instruction, token block and heading list per decision")
    if not instructions:
        return []
    q, d = vlm.num_query_tokens, vlm.d_model
    for toks, heads in zip(image_tokens, rel_headings_rad, strict=True):
        if tuple(toks.shape) != (len(heads), q, d):
            raise ValueError(f"joint_latents: image tokens {tuple(toks.shape)} for {len(heads)} candidates")
    texts = [prompts.navigation_prompt(s, h, n_query=q) for s, h in zip(instructions, rel_headings_rad, strict=True)]
    ids_all = vlm.tokenizer(texts)["input_ids"]
    longest = max(map(len, ids_all))
    if longest > MAX_PROMPT_TOKENS:
        raise ValueError(f"joint prompt of {longest} tokens, over the official {MAX_PROMPT_TOKENS}")
    # prompts of similar length share a call: padding costs the LLM's [B, heads, T, T] attention T^2 per prompt
    order = sorted(range(len(texts)), key=lambda i: len(ids_all[i]))
    out: list[JointLatents | None] = [None] * len(texts)
    for k in range(0, len(order), chunk):
        part = order[k : k + chunk]
        width = len(ids_all[part[-1]])
        pad = vlm.tokenizer.pad_token_id
        ids = torch.tensor([ids_all[i] + [pad] * (width - len(ids_all[i])) for i in part])
        attn = torch.tensor([[1] * len(ids_all[i]) + [0] * (width - len(ids_all[i])) for i in part])
        blocks = [image_tokens[i] for i in part if len(image_tokens[i])]
        tokens = torch.cat(blocks) if blocks else None
        hidden = vlm._hidden(vlm.embed(ids, tokens), attn).float().cpu().numpy().astype(np.float16)  # [b, T, d]
        spans = vlm._marker_spans([ids_all[i] for i in part], [instructions[i] for i in part])
        is_ph = (ids == vlm.placeholder_id).numpy()
        for j, (i, (s, e)) in enumerate(zip(part, spans, strict=True)):
            out[i] = JointLatents(hidden[j, s + 1 : e], hidden[j][is_ph[j]].reshape(-1, q, d))
    return out  # type: ignore[return-value]
