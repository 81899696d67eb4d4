"""Which network a `PolicyConfig` builds (`variant`): "navgpt2" -> `policy.model.GASAPolicy` (our default, with its
documented deviations), "official" -> `policy.official_model.OfficialGASAPolicy` (the official NavGPT-2 network's
function, under the official checkpoint key names). Both have the same four calls (encode_instruction,
merge_views, encode_panorama, score_nodes), so training, evaluation and checkpoints take either."""

from __future__ import annotations

from policy.config import PolicyConfig
from policy.model import GASAPolicy
from policy.official_model import OfficialGASAPolicy

Policy = GASAPolicy | OfficialGASAPolicy


def build_policy(cfg: PolicyConfig, d_llm: int) -> Policy:
    """A freshly initialised policy of `cfg.variant` over LLM latents of width `d_llm`."""
    if cfg.variant == "official":
        return OfficialGASAPolicy(cfg, d_llm)
    return GASAPolicy(cfg, d_llm)


__all__ = ["Policy", "build_policy"]
