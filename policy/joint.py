"""`--latents joint`: the policy reads latents the frozen LLM computes online from the paper's joint prompt.

The decoupled store (the default) encodes every view and every instruction once, apart. With `joint`, each
decision re-encodes the instruction and that decision's candidate views together (`pipeline.vlm.joint`), as the
paper trains and evaluates, so the instruction latents change from step to step and a view's latents depend on
the instruction and on the other candidates. What does not depend on them is cached: each viewpoint's ViT
tokens (`vit_cache_bytes`); the Q-former (whose text is the instruction) and the LLM run per decision, one call
each per decision step for all running episodes.

The store still gives the view keys, the backbone and the image source the joint latents must be computed
with: a backbone or an image source other than the store's is refused, so a checkpoint trained on one store
reads the same frozen model and the same pixels in both modes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from pipeline.common.errors import InputError
from pipeline.r2r.candidates import Candidate
from pipeline.store.latents import LatentStore
from pipeline.vlm.joint import JointLatents, joint_latents
from policy.byte_cache import ByteCache

VIT_CACHE_BYTES = 2 << 30  # every demo-world viewpoint's ViT tokens at tiny width (~0.8 GB in float32)


class JointEncoder:
    """Joint-prompt latents of one decision step (`step`), with the time spent and decisions encoded so far."""

    def __init__(self, vlm, source, vit_cache_bytes: int = VIT_CACHE_BYTES) -> None:
        self.vlm, self.source = vlm, source
        self._vit = ByteCache(vit_cache_bytes)
        self.seconds = 0.0  # in the frozen VLM (ViT, Q-former, LLM) and the image source
        self.decisions = 0

    @classmethod
    def open(
        cls, store: LatentStore, data_dir: str | Path, images: str = "demo", backbone_path: str | Path | None = None
    ) -> JointEncoder:
        """The store's backbone and image source, checked against what the store recorded."""
        from pipeline.store.provenance import backbone_fingerprint
        from pipeline.store.units import make_source, source_fingerprint
        from pipeline.vlm.backbone import FrozenVLM
        from pipeline.vlm.presets import is_backbone_dir, load_presets, resolve_backbone

        made = store.manifest.get("backbone") or {}
        name = made.get("name")
        if not isinstance(name, str):
            raise InputError(store.path, "the manifest names no backbone; --latents joint needs it", field="backbone")
        if backbone_path is None and name not in load_presets() and not is_backbone_dir(name):
            raise InputError(
                store.path,
                f"made with backbone {name!r}, neither a preset nor a backbone directory here; --latents joint "
                "re-runs that frozen model (give its directory as --backbone-path)",
            )
        backbone_dir = resolve_backbone(name, backbone_path)
        found = backbone_fingerprint(backbone_dir, name)
        for key in ("config_hash", "weights_hash"):
            if found[key] != made.get(key):
                raise InputError(
                    backbone_dir,
                    f"backbone {name!r} here has {key} {found[key]}, the store {store.path} was made with "
                    f"{made.get(key)}; --latents joint must run the store's frozen model",
                )
        fp = source_fingerprint(images, data_dir)
        if fp != store.manifest.get("image_source"):
            raise InputError(
                "--images",
                f"{images!r} is {fp['fingerprint']}, the store {store.path} was made from "
                f"{(store.manifest.get('image_source') or {}).get('fingerprint')}; give the store's image source",
            )
        dtype = torch.bfloat16 if store.manifest.get("compute_dtype") == "bf16" else torch.float32
        vlm = FrozenVLM.load(backbone_dir, dtype=dtype, name=name)
        return cls(vlm, make_source(images, data_dir))

    def _viewpoint_vit(self, scan: str, vp: str, cands: list[Candidate]) -> tuple[list[int], np.ndarray]:
        """The ViT tokens [n, 257, Dv] of the candidate views of a viewpoint (`cands`: all of its candidates; one
        fixed batch per viewpoint, so a cache miss recomputes the same bits) and their view indices."""
        ix = sorted({c.view_index for c in cands})
        feats = self._vit.lookup((scan, vp))
        if feats is None:
            batch = self.source.load(scan, vp, ix)
            if batch.vit_features is not None:
                feats = np.asarray(batch.vit_features, dtype=np.float32)
            else:
                feats = self.vlm.vit_features(self.vlm.preprocess(list(batch.pixels))).float().numpy()
            self._vit.put((scan, vp), feats)
        return ix, feats

    def step(self, states, cands: list[list[Candidate]], blind: bool = False) -> list[JointLatents]:
        """The joint latents of each state's decision. `blind`: zeros for every image token in the prompt (the
        LLM sees no pixels, so neither do the instruction latents) and zeros for the view latents."""
        t0 = time.perf_counter()
        q, d = self.vlm.num_query_tokens, self.vlm.d_model
        feats, texts = [], []
        if not blind:
            for st, cs in zip(states, cands, strict=True):
                ix, vit = self._viewpoint_vit(st.episode.scan, st.viewpoint, cs)
                feats.extend(vit[ix.index(c.view_index)] for c in cs)
                texts.extend([st.episode.instruction] * len(cs))
        if feats:
            tokens = self.vlm.image_tokens(None, texts, vit_features=np.stack(feats))  # [sum C, 32, d]
        else:
            tokens = torch.zeros(sum(len(cs) for cs in cands), q, d, dtype=self.vlm.dtype)
        blocks = list(torch.split(tokens, [len(cs) for cs in cands]))
        rel = [[c.heading_rad - st.heading_rad for c in cs] for st, cs in zip(states, cands, strict=True)]
        out = joint_latents(self.vlm, [st.episode.instruction for st in states], blocks, rel)
        if blind:
            out = [JointLatents(j.instruction, np.zeros_like(j.views)) for j in out]
        self.seconds += time.perf_counter() - t0
        self.decisions += len(states)
        return out


def cost_line(seconds: float, decisions: int) -> str:
    """What the joint latents cost, for a command's summary."""
    return f"joint latents: {seconds:.1f} s in the frozen VLM, {1e3 * seconds / decisions:.1f} ms per decision"
