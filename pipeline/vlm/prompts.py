"""The text around NavGPT-2's image tokens: special tokens, templates and the joint navigation prompt.

Pure functions of plain data (no transformers). Follows the official code, GengzeZhou/NavGPT-2:
- `map_nav_src/r2r/prompt_template.py` (`NavGPT_PROMPT`, the policy stage, with `[INST]`/`[/INST]` markers),
- `map_nav_src/models/lavis/projects/blip2/train/r2r_navgpt_ft_*.yaml` (the stage-1 prompt, no markers),
- `GMapNavAgent._construct_candidate_dict` / `BlipPromptProcessor.pre_prompt` (the candidate list: a Python
  dict of `"Candidate {i}, facing {deg:.2f} degrees, {direction}"` -> `[IMG]<image>x32[/IMG]`, rendered with
  `str(dict)`, i.e. single-quoted keys and values joined by ", " inside braces; candidates count from 0),
- `blip2_t5_instruct_nav.py` (the special tokens added to the LLM tokenizer, in this order).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

INST_START, INST_END = "[INST]", "[/INST]"
IMG_START, IMG_END = "[IMG]", "[/IMG]"
IMAGE_PLACEHOLDER = "<image>"
NUM_QUERY_TOKENS = 32
# Official order of `add_special_tokens` (the ids of new tokens follow it).
NAV_TOKENS = (IMG_START, IMG_END, IMAGE_PLACEHOLDER, INST_START, INST_END)

INSTRUCTION_TEMPLATE = "You are navigating in an indoor environment given the instruction: [INST]{instruction}[/INST];"
NAVIGATION_TEMPLATE = (
    INSTRUCTION_TEMPLATE
    + "\n\nThe navigable locations are listed below: {candidates};\n\nPlease choose the next direction."
)
STAGE1_TEMPLATE = (
    "You are navigating in an indoor environment given the instruction: {instruction}; "
    "The navigable locations are listed below: {candidates}; Please choose the next direction."
)
# Our choice (the paper has no per-view prompt): the fixed Q-former text for cached, instruction-free view latents.
VIEW_QUERY = "Describe what you see in this direction of the indoor environment."


def image_slot(num_query_tokens: int = NUM_QUERY_TOKENS, placeholder: str = IMAGE_PLACEHOLDER) -> str:
    """`[IMG]` + one placeholder per query token + `[/IMG]`: where one image's projected queries are spliced."""
    if num_query_tokens < 1:
        raise ValueError(f"num_query_tokens must be >= 1, got {num_query_tokens}")
    return IMG_START + placeholder * num_query_tokens + IMG_END


def view_prompt(num_query_tokens: int = NUM_QUERY_TOKENS, placeholder: str = IMAGE_PLACEHOLDER) -> str:
    """The prompt of one cached view latent: the image slot alone (our decoupled design, see issue 4)."""
    return image_slot(num_query_tokens, placeholder)


def instruction_prompt(instruction: str) -> str:
    """The first sentence of the official navigation prompt; instruction latents are the tokens between markers.

    Substituted literally (as the official `str.replace`), so braces in an instruction are kept as they are.
    """
    return INSTRUCTION_TEMPLATE.replace("{instruction}", instruction)


def wrap_degrees(deg: float) -> float:
    """An angle in degrees wrapped to (-180, 180]."""
    r = math.fmod(deg, 360.0)
    if r > 180.0:
        r -= 360.0
    elif r <= -180.0:
        r += 360.0
    return r


def direction_word(deg: float) -> str:
    """Official thresholds: front [-45, 45], right (45, 135], left [-135, -45), rear otherwise (degrees)."""
    if -45.0 <= deg <= 45.0:
        return "front"
    if 45.0 < deg <= 135.0:
        return "right"
    if -135.0 <= deg < -45.0:
        return "left"
    return "rear"


def candidate_key(index: int, deg: float) -> str:
    """`Candidate {i}, facing {deg:.2f} degrees, {direction}` (direction from the unrounded angle, as official)."""
    return f"Candidate {index}, facing {deg:.2f} degrees, {direction_word(deg)}"


def candidates_text(
    rel_headings_rad: Sequence[float],
    placeholder: str = IMAGE_PLACEHOLDER,
    n_query: int = NUM_QUERY_TOKENS,
) -> str:
    """The candidate list exactly as the official `str(candidate_dict)`: `{'Candidate 0, ...': '[IMG]...[/IMG]', ...}`.

    Deviation on purpose: the heading relative to the agent is wrapped to (-180, 180] before printing and before
    choosing the direction word. The official code prints `np.rad2deg(rel_angle)` unwrapped, so an angle of
    -300 deg reads "-300.00 degrees, rear" although the candidate is 60 deg to the right; we print
    "60.00 degrees, right".
    """
    slot = image_slot(n_query, placeholder)
    items = [(candidate_key(i, wrap_degrees(math.degrees(h))), slot) for i, h in enumerate(rel_headings_rad)]
    return "{" + ", ".join(f"{k!r}: {v!r}" for k, v in items) + "}"


def navigation_prompt(
    instruction: str,
    rel_headings_rad: Sequence[float],
    placeholder: str = IMAGE_PLACEHOLDER,
    n_query: int = NUM_QUERY_TOKENS,
) -> str:
    """The paper's joint prompt of the policy stage (official `NavGPT_PROMPT`): instruction between markers, a
    blank line, the candidate list, a blank line, the question. Holds `n_query * len(rel_headings_rad)`
    placeholders, one run of `n_query` per candidate, in candidate order."""
    return NAVIGATION_TEMPLATE.replace("{candidates}", candidates_text(rel_headings_rad, placeholder, n_query)).replace(
        "{instruction}", instruction
    )


def stage1_prompt(
    instruction: str,
    rel_headings_rad: Sequence[float],
    placeholder: str = IMAGE_PLACEHOLDER,
    n_query: int = NUM_QUERY_TOKENS,
) -> str:
    """The stage-1 (reasoning fine-tuning) prompt of the official configs: no `[INST]` markers, no blank lines."""
    return STAGE1_TEMPLATE.replace("{candidates}", candidates_text(rel_headings_rad, placeholder, n_query)).replace(
        "{instruction}", instruction
    )
