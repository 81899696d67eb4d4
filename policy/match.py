"""View-instruction match features: where in the instruction each candidate view is named, at which step.

Optional (`PolicyConfig.match_bins` > 0; off by default, as NavGPT-2). Deliberate deviation, to give back part of
what our decoupled store gives up: the paper's joint prompt lets the LLM attend across the instruction and the
views before the policy reads them; our cached view latents never saw the instruction. Where the frozen VLM puts
views and words in one space (InstructBLIP projects the Q-former's queries into the LLM's input space; the demo's
`pretrain-tiny --align-weight 1` trains the tiny one to), the cosine similarity between a view's pooled latent and
each instruction token, with no learned weight, already says which word a view shows, as CLIP-Nav (Dorbala et al.,
2022) scores views against instruction phrases with frozen CLIP. The policy's learned cross-attention would have
to find that map from few houses; these features hand it over (docs/experiments.md has what they measured).

Per candidate c of a step t, with v_c its unit pooled view latent and u_j the unit latent of token j:
  s_cj = v_c . u_j - mean_c' v_c' . u_j     (contrast: what this candidate shows that the others do not)
  m_cb = max_{j in bin b} s_cj              (bins: `bins` equal slices of the instruction's token positions)
and the feature vector is m_c placed in row t of a [MATCH_STEPS, bins] grid, flattened: one Linear of it is a
step-specific weighting of the bins, so the policy can learn "at step 2 look for the words of the second third".
A blind policy's views are zeros, so its features are zeros.

`window` > 1 (`PolicyConfig.match_window`) first replaces each token latent by the mean of the `window` tokens
around it (`phrase_means`): the tiny VLM's alignment objective pairs a pooled view latent with the *mean* latent of
a phrase ("the red table", split into sub-word tokens), not with single tokens.
"""

from __future__ import annotations

import numpy as np

MATCH_STEPS = 15  # grid rows: one per decision step (R2R max_action_len); later steps share the last row
EPS = 1e-8


def require_aligned_store(match_bins: int, manifest: dict, store) -> None:
    """Refuse (InputError, one line) match features over a store whose backbone does not put views and words in
    one space: on such latents the features are noise, and a policy trained on them is blind in effect."""
    from pipeline.common.errors import InputError
    from pipeline.vlm.presets import DEFAULT_BACKBONE, store_has_aligned_latents

    if match_bins and not store_has_aligned_latents(manifest):
        name = (manifest.get("backbone") or {}).get("name")
        raise InputError(
            store,
            f"made with backbone {name!r}, whose view and word latents are not aligned; policy.match_bins="
            f"{match_bins} (the view-instruction match features) needs an aligned backbone: extract a new --store "
            f"with --backbone {DEFAULT_BACKBONE}, or train with --set policy.match_bins=0",
        )


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm in float32; all-zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + EPS)


def view_units(latents: np.ndarray) -> np.ndarray:
    """[n, Q, D] view latents -> [n, D] unit vectors of their means over the Q tokens: the view side of the match."""
    return unit_rows(np.asarray(latents).astype(np.float32).mean(axis=1))


def text_units(tokens: np.ndarray, window: int) -> np.ndarray:
    """[L, D] instruction token latents -> [L, D] unit vectors of their `phrase_means`: the text side."""
    return unit_rows(phrase_means(tokens, window))


def phrase_means(tokens: np.ndarray, window: int) -> np.ndarray:
    """[L, D] float32: row j is the mean of rows lo..lo+window-1, lo = j - window // 2, clipped to the sequence
    (so the first and last rows average fewer tokens); window 1 returns the rows unchanged."""
    if window < 1:
        raise ValueError(f"phrase_means: window must be >= 1, got {window}")
    x = np.asarray(tokens, dtype=np.float32)
    if window == 1 or len(x) == 0:
        return x
    csum = np.concatenate([np.zeros((1, x.shape[1]), np.float64), np.cumsum(x, axis=0, dtype=np.float64)])
    start = np.arange(len(x)) - window // 2
    lo, hi = np.maximum(start, 0), np.minimum(start + window, len(x))
    return ((csum[hi] - csum[lo]) / (hi - lo)[:, None]).astype(np.float32)


def match_dim(bins: int) -> int:
    return MATCH_STEPS * bins


def contrast_similarity(views: np.ndarray, text: np.ndarray) -> np.ndarray:
    """[C, L] s_cj = v_c . u_j minus its mean over the C candidates (unit rows in, see `unit_rows`)."""
    sim = views @ text.T
    return sim - sim.mean(axis=0, keepdims=True)


def match_features(views: np.ndarray, text: np.ndarray, step: int, bins: int) -> np.ndarray:
    """[C, MATCH_STEPS * bins] float32 features of one step's candidates (see the module docstring).

    views: [C, D] unit pooled view latents (`unit_rows` of the mean over the 32 tokens); text: [L, D] unit token
    latents of the episode's instruction; step: the decision index t >= 0; bins >= 1. A bin that holds no token
    (an instruction shorter than `bins`) is 0.
    """
    if bins < 1 or step < 0:
        raise ValueError(f"match_features: bins must be >= 1 and step >= 0, got bins={bins}, step={step}")
    c, length = len(views), len(text)
    out = np.zeros((c, MATCH_STEPS, bins), dtype=np.float32)
    if c == 0 or length == 0:
        return out.reshape(c, -1)
    sim = contrast_similarity(views, text)  # [C, L]
    which = (np.arange(length) * bins) // length  # bin of each token position
    row = min(step, MATCH_STEPS - 1)
    for b in range(bins):
        cols = which == b
        if cols.any():
            out[:, row, b] = sim[:, cols].max(axis=1)
    return out.reshape(c, -1)
