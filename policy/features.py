"""What the policy reads at a decision, as padded batches: instruction, panorama, graph, node embeddings.

Pure functions of the environment's state (no model): the rollout and the replayed loss build their batches
here, so both feed the network the same inputs. Sizes are padded up to buckets (fewer distinct GEMM shapes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch
from torch import Tensor, nn

from pipeline.r2r.annotations import Episode
from pipeline.r2r.candidates import Candidate, view_heading_elevation
from pipeline.store.latents import N_QUERY
from pipeline.vlm.joint import JointLatents
from policy.batch import (
    LOC_DIM,
    POSE_DIM,
    GraphBatch,
    InstructionBatch,
    PanoramaBatch,
    location_features,
    to_device,
)
from policy.config import PolicyConfig
from policy.env import EpisodeState, NavEnv
from policy.match import match_features, text_units, view_units

CAND_BUCKET, NODE_BUCKET, TOKEN_BUCKET = 4, 8, 16
CPU = torch.device("cpu")


def round_up(n: int, m: int) -> int:
    return max(m, -(-n // m) * m)


def device_of(model: nn.Module) -> torch.device:
    """Where the policy's weights live (`TrainConfig.device`, `evaluate --device`): its batches are built there."""
    return next(model.parameters()).device


def autocast_context(bf16: bool, device_type: str = "cpu") -> Callable[[], AbstractContextManager]:
    return (lambda: torch.autocast(device_type, dtype=torch.bfloat16)) if bf16 else nullcontext


def instruction_batch(
    env: NavEnv, episodes: list[Episode], dtype: torch.dtype, device: torch.device = CPU
) -> InstructionBatch:
    return instruction_batch_of(env.instruction_latents(episodes), env.store.d_model, dtype, device)


def instruction_batch_of(
    lat: Sequence[np.ndarray], d: int, dtype: torch.dtype, device: torch.device = CPU
) -> InstructionBatch:
    """[L_i, d] latents (one per episode, or per decision with `--latents joint`), padded, on `device`."""
    b, length = len(lat), round_up(max(len(x) for x in lat), TOKEN_BUCKET)
    out = np.zeros((b, length, d), dtype=np.float16)
    mask = np.zeros((b, length), dtype=bool)
    for i, x in enumerate(lat):
        out[i, : len(x)] = x
        mask[i, : len(x)] = True
    return to_device(InstructionBatch(torch.from_numpy(out).to(dtype), torch.from_numpy(mask)), device)


def _locations(st: EpisodeState, node_ids: Sequence[str]) -> np.ndarray:
    """`location_features` [n, 14] of `node_ids` seen from the agent's pose (current viewpoint and view)."""
    g, gm = st.graph, st.gmap
    cur, start = gm.index[st.viewpoint], gm.index[st.episode.start]
    dist, hops = gm.distances[cur], gm.hops(st.viewpoint)
    idx = [gm.index[v] for v in node_ids]
    heading, elevation = view_heading_elevation(st.view_index)
    here, origin = g.positions[g.index[st.viewpoint]], g.positions[g.index[st.episode.start]]
    targets = g.positions[[g.index[v] for v in node_ids]]
    return location_features(here, heading, elevation, origin, dist[start], hops[start], targets, dist[idx], hops[idx])


def observations(env: NavEnv, states: list[EpisodeState]):
    """Candidates, their store rows and location features [c, 14] of each state's current viewpoint."""
    cands: list[list[Candidate]] = []
    rows, locs = [], []
    for st in states:
        cs, r = env.candidates(st.episode.scan, st.viewpoint)
        loc = np.zeros((len(cs), LOC_DIM), dtype=np.float32)
        if cs:
            loc[:] = _locations(st, [x.viewpoint for x in cs])
        cands.append(cs)
        rows.append(r)
        locs.append(loc)
    return cands, rows, locs


def matches(env: NavEnv, states: list[EpisodeState], rows: list[np.ndarray], step: int, cfg: PolicyConfig):
    """`policy.match` features [c, M] of each state's candidates at decision `step` (None if off)."""
    if not cfg.match_bins:
        return None
    out = []
    for st, r in zip(states, rows, strict=True):
        words = env.unit_instruction(st.episode, cfg.match_window)
        out.append(match_features(env.unit_views(r), words, step, cfg.match_bins))
    return out


def joint_matches(joint: Sequence[JointLatents], step: int, cfg: PolicyConfig) -> list[np.ndarray] | None:
    """`matches` over each decision's joint latents (`policy.joint`): the same features, from the instruction
    and view latents of that decision's joint prompt."""
    if not cfg.match_bins:
        return None
    return [
        match_features(view_units(j.views), text_units(j.instruction, cfg.match_window), step, cfg.match_bins)
        for j in joint
    ]


def panorama_batch(
    env: NavEnv,
    rows: list[np.ndarray],
    locs: list[np.ndarray],
    dtype: torch.dtype,
    matches: list[np.ndarray] | None = None,
    with_views: bool = True,
    joint_views: Sequence[np.ndarray] | None = None,
    device: torch.device = CPU,
) -> PanoramaBatch:
    """The padded candidates of each decision, on `device` (filled on the CPU, then copied there once).
    `with_views` False: no view latents are read (None), for a caller that brings `merge_views` itself (a
    `ViewEmbeddingCache`) or a match-only policy. `joint_views`: each decision's [c, Q, D] joint latents
    (`--latents joint`) instead of the store's rows."""
    b, c = len(rows), round_up(max(len(r) for r in rows), CAND_BUCKET)
    loc = np.zeros((b, c, LOC_DIM), dtype=np.float32)
    mask = np.zeros((b, c), dtype=bool)
    for i, (r, lc) in enumerate(zip(rows, locs, strict=True)):
        mask[i, : len(r)] = True
        loc[i, : len(r)] = lc
    views = torch.zeros(b, c, N_QUERY, env.store.d_model, dtype=dtype) if with_views else None
    flat = np.concatenate(rows)
    if views is not None and len(flat) and not env.blind:
        src = env.view_latents(flat) if joint_views is None else np.concatenate(list(joint_views))
        views[torch.from_numpy(mask)] = torch.from_numpy(src).to(dtype)
    match = None
    if matches is not None:
        m = np.zeros((b, c, matches[0].shape[1]), dtype=np.float32)
        for i, x in enumerate(matches):
            m[i, : len(x)] = x
        match = torch.from_numpy(m)
    return to_device(PanoramaBatch(views, torch.from_numpy(loc), torch.from_numpy(mask), match), device)


def graph_features(st: EpisodeState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step ids [1 + K], position features [1 + K, 14] and action mask [1 + K] of [STOP] + the map's nodes."""
    gm = st.gmap
    k = len(gm.nodes)
    feats = _locations(st, gm.nodes)
    pos = np.zeros((k + 1, LOC_DIM), dtype=np.float32)
    pos[1:] = feats
    pos[0, :POSE_DIM] = feats[0, :POSE_DIM]  # STOP: start half only
    step_ids = np.zeros(k + 1, dtype=np.int64)
    step_ids[1:] = [gm.visited_step.get(v, -1) + 1 for v in gm.nodes]
    action_mask = np.ones(k + 1, dtype=bool)
    action_mask[1:] = [v not in gm.visited_step for v in gm.nodes]
    return step_ids, pos, action_mask


def graph_batch(feats, dists: list[np.ndarray], node_embeds: Tensor) -> GraphBatch:
    """[STOP] + graph-map nodes of every decision, padded to 1 + K; node_embeds [b, K, H] (the batch goes to its
    device)."""
    b, n = len(feats), 1 + node_embeds.shape[1]
    step_ids = np.zeros((b, n), dtype=np.int64)
    pos = np.zeros((b, n, LOC_DIM), dtype=np.float32)
    node_mask = np.zeros((b, n), dtype=bool)
    action_mask = np.zeros((b, n), dtype=bool)
    dist = np.zeros((b, n, n), dtype=np.float32)
    for i, ((sid, p, am), dd) in enumerate(zip(feats, dists, strict=True)):
        k1 = len(sid)
        step_ids[i, :k1], pos[i, :k1], node_mask[i, :k1], action_mask[i, :k1] = sid, p, True, am
        dist[i, 1:k1, 1:k1] = dd
    embeds = torch.cat([node_embeds.new_zeros(b, 1, node_embeds.shape[-1]), node_embeds], dim=1)
    tensors = (step_ids, pos, node_mask, action_mask, dist)
    return GraphBatch(embeds, *(torch.from_numpy(x).to(embeds.device) for x in tensors))


def node_embeddings(cands: Tensor, recipe: tuple[list[int], list[int], list[float]], n_nodes: int) -> Tensor:
    """[n_nodes, H] node embeddings from candidate embeddings `cands` [N, H]: node `tgt` is the weighted sum of
    the candidate rows `src` of its recipe (`DecisionLog.recipe`: a visited node, the mean of its candidates at
    its last visit; a ghost node, the mean of every observation of it so far; DUET's graph map update).

    The one rule for the rollout's inline scores and the replayed loss. index_select, not cands[src]: a candidate
    feeds several nodes, and the backward of advanced indexing with repeated indices adds in thread order on CPU
    (same-seed runs drifted apart); index_select's backward (index_add) is deterministic."""
    tgt, src, w = recipe
    nodes = cands.new_zeros(n_nodes, cands.shape[-1])
    if not tgt:
        return nodes
    dev = cands.device
    gathered = cands.index_select(0, torch.tensor(src, device=dev)) * torch.tensor(w, device=dev)[:, None]
    return nodes.index_add(0, torch.tensor(tgt, device=dev), gathered)
