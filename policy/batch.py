"""Typed inputs of the graph policy, and the DUET location features that fill them.

The environment builds these batches (padding every row to the longest one in the batch, with masks); the
policy in `policy.model` consumes them. Shapes use B = episodes, L = instruction tokens, C = current
candidates, N = graph nodes (node 0 is STOP), Q = latent tokens per view (32 Q-former queries), D = width of
the cached LLM latents, H = policy width.
"""

from __future__ import annotations

from typing import NamedTuple, TypeVar

import numpy as np
import torch
from torch import Tensor

MAX_DIST_M = 30.0  # DUET graph_utils.MAX_DIST: distances are divided by 30 m
MAX_HOPS = 10.0  # DUET graph_utils.MAX_STEP: hop counts are divided by 10
POSE_DIM = 7  # [sin dh, cos dh, sin de, cos de, euclid/30, graph_dist/30, hops/10]
LOC_DIM = 2 * POSE_DIM  # two poses per token, see `location_features`


class InstructionBatch(NamedTuple):
    latents: Tensor  # [B, L, D] float: cached LLM hidden states of the instruction tokens
    mask: Tensor  # [B, L] bool: True = real token (every row needs at least one)


class PanoramaBatch(NamedTuple):
    view_latents: Tensor | None  # [B, C, Q, D] latents of the view in which each current candidate is seen (None:
    # not read, see GASAPolicy.encode_panorama's `merged`)
    loc_features: Tensor  # [B, C, 14] `location_features` of each candidate
    mask: Tensor  # [B, C] bool: True = real candidate
    match: Tensor | None = None  # [B, C, M] `policy.match` features (PolicyConfig.match_bins > 0)


class GraphBatch(NamedTuple):
    node_embeds: Tensor  # [B, N, H] node 0 = STOP (zeros); others from encode_panorama via the graph map
    step_ids: Tensor  # [B, N] long: visited = last visit step + 1; ghost and STOP = 0
    pos_features: Tensor  # [B, N, 14] `location_features` of each node (STOP: target half zero)
    node_mask: Tensor  # [B, N] bool: real node (STOP included)
    action_mask: Tensor  # [B, N] bool: choosable = STOP + unvisited (ghost) nodes
    distances_m: Tensor  # [B, N, N] float: partial-graph shortest-path metres (STOP row/col 0)


class LocalBatch(NamedTuple):
    """Inputs of the optional DUET local branch (`PolicyConfig.dynamic_fusion`)."""

    cand_embeds: Tensor  # [B, C, H] output of encode_panorama for the current candidates
    cand_mask: Tensor  # [B, C] bool
    cand_node_index: Tensor  # [B, C] long: graph node index of each candidate (its ghost/visited node)


Batch = TypeVar("Batch", InstructionBatch, PanoramaBatch, GraphBatch, LocalBatch)


def to_device(batch: Batch, device: torch.device) -> Batch:
    """`batch` with every tensor on `device`; a tensor already there is the same object (no copy on CPU)."""
    return type(batch)(*(None if x is None else x.to(device) for x in batch))


def relative_pose_features(
    origin_xyz: np.ndarray,
    heading_rad: float,
    elevation_rad: float,
    target_xyz: np.ndarray,
    graph_dist_m: np.ndarray,
    hops: np.ndarray,
) -> np.ndarray:
    """7-d pose of each target seen from `origin_xyz` with the given heading/elevation: [T, 7] float32.

    DUET `GraphMap.get_pos_fts` with `calculate_vp_rel_pos_fts` (map_nav_src/models/graph_utils.py):
    [sin dh, cos dh, sin de, cos de, euclid_m / 30, graph_dist_m / 30, hops / 10], where dh is the MP3D
    heading of the offset (radians from +y, clockwise: atan2(dx, dy)) minus `heading_rad`, and de is
    asin(dz / euclid) minus `elevation_rad`. DUET writes the heading as asin(dx / xy), mirrored when dy < 0;
    atan2 is the same angle modulo 2 pi, so the sines and cosines agree. A target at the origin gets
    dh = -heading_rad and de = -elevation_rad, as DUET's 1e-8 clamps give.

    origin_xyz: [3]; target_xyz: [T, 3] metres; graph_dist_m, hops: [T] (shortest path on the partial graph
    and its number of edges).
    """
    origin = np.asarray(origin_xyz, dtype=np.float64).reshape(3)
    target = np.asarray(target_xyz, dtype=np.float64).reshape(-1, 3)
    offset = target - origin  # [T, 3]
    xy = np.hypot(offset[:, 0], offset[:, 1])  # [T]
    euclid = np.sqrt(xy**2 + offset[:, 2] ** 2)  # [T]
    dh = np.arctan2(offset[:, 0], offset[:, 1]) - heading_rad
    de = np.arctan2(offset[:, 2], xy) - elevation_rad  # = asin(dz / euclid), 0 at the origin
    graph_dist = np.asarray(graph_dist_m, dtype=np.float64).reshape(-1)
    hop_count = np.asarray(hops, dtype=np.float64).reshape(-1)
    if not (len(graph_dist) == len(hop_count) == len(target)):
        raise ValueError(
            f"relative_pose_features: {len(target)} targets but {len(graph_dist)} graph distances "
            f"and {len(hop_count)} hop counts"
        )
    cols = [np.sin(dh), np.cos(dh), np.sin(de), np.cos(de), euclid / MAX_DIST_M, graph_dist / MAX_DIST_M]
    return np.stack([*cols, hop_count / MAX_HOPS], axis=1).astype(np.float32)


def location_features(
    cur_xyz: np.ndarray,
    heading_rad: float,
    elevation_rad: float,
    start_xyz: np.ndarray,
    start_graph_dist_m: float,
    start_hops: int,
    target_xyz: np.ndarray,
    target_graph_dist_m: np.ndarray,
    target_hops: np.ndarray,
) -> np.ndarray:
    """14-d location features of T targets (candidates or graph nodes) for the agent at `cur_xyz`: [T, 14].

    Layout as NavGPT-2 `_local_feature_variable` (`vp_loc_fts`) and DUET `_nav_vp_variable` (`vp_pos_fts`):
    [:7] the START node and [7:] the target, both as `relative_pose_features` from the current node with the
    agent's current heading and elevation (graph distance and hops from the current node). The first half is
    therefore the same for every target of one step.

    Deliberate deviation: DUET/NavGPT-2 feed graph nodes only the 7-d target half (`gmap_pos_fts`); we give
    graph nodes the same 14-d layout as candidates, so one function serves both. For the STOP node DUET uses
    zeros for the target half (`get_pos_fts` with vp None); the environment writes that row itself.
    """
    start = relative_pose_features(
        cur_xyz,
        heading_rad,
        elevation_rad,
        np.asarray(start_xyz).reshape(1, 3),
        [start_graph_dist_m],
        [start_hops],
    )  # [1, 7]
    target = relative_pose_features(
        cur_xyz, heading_rad, elevation_rad, target_xyz, target_graph_dist_m, target_hops
    )  # [T, 7]
    return np.concatenate([np.broadcast_to(start, target.shape), target], axis=1)
