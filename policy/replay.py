"""The batched loss: every logged decision of a rollout recomputed in ONE forward, against the expert's labels.

Same function of the weights as summing the sequential rollout's per-step losses (the trajectory is fixed by
the log), but one forward/backward over S = all decisions: GEMMs S times taller, one gradient accumulation per
weight instead of one per step, and no autograd graph kept across Python steps.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.r2r.annotations import Episode
from pipeline.store.latents import N_QUERY
from pipeline.vlm.joint import JointLatents
from policy.batch import LOC_DIM, GraphBatch, LocalBatch, PanoramaBatch, to_device
from policy.env import NavEnv
from policy.features import (
    CAND_BUCKET,
    NODE_BUCKET,
    autocast_context,
    device_of,
    instruction_batch,
    instruction_batch_of,
    node_embeddings,
    round_up,
)
from policy.variants import Policy


class DecisionLog:
    """Every decision of a rollout: what the loss pass needs to recompute it, and what the agent did.

    Per decision s: the episode's batch index, the candidates' store rows and location features, the graph
    features, the expert label, and the node-embedding recipe: node j of decision s is the weighted sum of the
    candidate embeddings (decision s', candidate c', weight) listed for it (`policy.features.node_embeddings`).
    """

    # the per-decision lists a subset keeps as they are (episode and recipe are renumbered)
    PER_DECISION = (
        "cand_rows",
        "cand_loc",
        "cand_match",
        "step_ids",
        "pos",
        "action_mask",
        "dists",
        "cand_node",
        "labels",
        "joint",
    )

    def __init__(self) -> None:
        self.episode: list[int] = []
        self.cand_rows: list[np.ndarray] = []  # [c_s] store rows
        self.cand_loc: list[np.ndarray] = []  # [c_s, 14]
        self.cand_match: list[np.ndarray] = []  # [c_s, M] view-text match features (PolicyConfig.match_bins > 0)
        self.step_ids: list[np.ndarray] = []  # [1 + k_s]
        self.pos: list[np.ndarray] = []  # [1 + k_s, 14]
        self.action_mask: list[np.ndarray] = []  # [1 + k_s]
        self.dists: list[np.ndarray] = []  # [k_s, k_s]
        self.cand_node: list[np.ndarray] = []  # [c_s] graph-batch node (1 + map index) of each candidate
        self.recipe: list[list[tuple[int, int, int, float]]] = []  # (node j, decision s', candidate c', weight)
        self.labels: list[int] = []
        self.joint: list[JointLatents] = []  # `--latents joint`: the decision's instruction and candidate latents
        self.viewpoint: list[str] = []  # where the agent stood
        self.view_index: list[int] = []  # the view it faced
        self.chosen: list[str | None] = []  # the node it chose (None = STOP or episode end)
        self.inline_ce: list[float] = []  # cross-entropy of the rollout's own logits (when it ran the model)

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, lo: int, hi: int) -> DecisionLog:
        """The decisions of episodes lo..hi-1, renumbered (episode e -> e - lo), for a chunked loss pass."""
        keep = [s for s, e in enumerate(self.episode) if lo <= e < hi]
        new = {s: i for i, s in enumerate(keep)}
        out = DecisionLog()
        for name in self.PER_DECISION:
            if getattr(self, name):  # cand_match is empty when the features are off
                getattr(out, name).extend(getattr(self, name)[s] for s in keep)
        out.episode = [self.episode[s] - lo for s in keep]
        out.recipe = [[(j, new[s2], c2, w) for j, s2, c2, w in self.recipe[s]] for s in keep]
        return out

    def recipe_indices(self, decisions, node_row, cand_row) -> tuple[list[int], list[int], list[float]]:
        """(tgt, src, weight) of `node_embeddings` for `decisions`: node j of decision s lands at row
        `node_row(s, j)`, candidate c' of decision s' is row `cand_row(s', c')` of the candidate table."""
        tgt, src, w = [], [], []
        for s in decisions:
            for j, s2, c2, wt in self.recipe[s]:
                tgt.append(node_row(s, j))
                src.append(cand_row(s2, c2))
                w.append(wt)
        return tgt, src, w


def replay_loss(
    model: Policy, env: NavEnv, episodes: list[Episode], log: DecisionLog, bf16: bool, weights=None
) -> Tensor:
    """Sum over logged decisions of (weight x) cross-entropy against the expert label, in one batched forward on
    the model's device (the batch is filled on the CPU and copied there once)."""
    if not len(log):
        return torch.zeros(())
    device = device_of(model)
    dtype = torch.bfloat16 if bf16 else torch.float32
    # slots episode-major, G per episode (G = most decisions of an episode): the cross-attention then reads each
    # episode's instruction memory once for all its decisions (layers.CrossAttention); empty slots weigh 0
    b = len(episodes)
    t_of = np.zeros(len(log), np.int64)
    seen = np.zeros(b, np.int64)
    for s, e in enumerate(log.episode):
        t_of[s], seen[e] = seen[e], seen[e] + 1
    g = int(seen.max())
    slot = np.asarray(log.episode) * g + t_of  # [S] slot of each decision
    n_dec = b * g
    c = round_up(max(len(r) for r in log.cand_rows), CAND_BUCKET)
    k = round_up(max(len(m) - 1 for m in log.action_mask), NODE_BUCKET)
    d, h = env.store.d_model, model.cfg.hidden
    loc = np.zeros((n_dec, c, LOC_DIM), np.float32)
    match = np.zeros((n_dec, c, log.cand_match[0].shape[1]), np.float32) if log.cand_match else None
    cmask = np.zeros((n_dec, c), bool)
    step_ids = np.zeros((n_dec, 1 + k), np.int64)
    pos = np.zeros((n_dec, 1 + k, LOC_DIM), np.float32)
    node_mask = np.zeros((n_dec, 1 + k), bool)
    node_mask[:, 0] = True
    action_mask = node_mask.copy()
    dists = np.zeros((n_dec, 1 + k, 1 + k), np.float32)
    labels = np.zeros(n_dec, np.int64)
    cand_node = np.zeros((n_dec, c), np.int64)
    wts = np.zeros(n_dec, np.float32)
    for s in range(len(log)):
        z = int(slot[s])
        nc, nk = len(log.cand_rows[s]), len(log.action_mask[s]) - 1
        loc[z, :nc], cmask[z, :nc] = log.cand_loc[s], True
        if match is not None:
            match[z, :nc] = log.cand_match[s]
        step_ids[z, : nk + 1], pos[z, : nk + 1] = log.step_ids[s], log.pos[s]
        node_mask[z, : nk + 1], action_mask[z, : nk + 1] = True, log.action_mask[s]
        dists[z, 1 : nk + 1, 1 : nk + 1] = log.dists[s]
        labels[z] = log.labels[s]
        cand_node[z, :nc] = log.cand_node[s]
        wts[z] = 1.0 if weights is None else float(weights[s])
    recipe = log.recipe_indices(range(len(log)), lambda s, j: int(slot[s]) * k + j, lambda s, c2: int(slot[s]) * c + c2)
    views = torch.zeros(n_dec, c, N_QUERY, d, dtype=dtype)
    order = np.argsort(slot, kind="stable")
    rows = np.concatenate([log.cand_rows[s] for s in order])
    if len(rows) and not env.blind:
        src = np.concatenate([log.joint[s].views for s in order]) if log.joint else env.view_latents(rows)
        views[torch.from_numpy(cmask)] = torch.from_numpy(src).to(dtype)
    with autocast_context(bf16, device.type)():
        match_t = None if match is None else torch.from_numpy(match)
        pano = to_device(PanoramaBatch(views, torch.from_numpy(loc), torch.from_numpy(cmask), match_t), device)
        cand = model.encode_panorama(pano).float()
        nodes = node_embeddings(cand.reshape(n_dec * c, h), recipe, n_dec * k)
        embeds = torch.cat([nodes.new_zeros(n_dec, 1, h), nodes.view(n_dec, k, h)], dim=1)
        tensors = (step_ids, pos, node_mask, action_mask, dists)
        graph = GraphBatch(embeds, *(torch.from_numpy(x).to(device) for x in tensors))
        if log.joint:  # one memory per slot: each decision's own joint instruction latents
            lat = [np.zeros((1, d), np.float16)] * n_dec  # empty slots weigh 0; a row needs one real token
            for s in range(len(log)):
                lat[int(slot[s])] = log.joint[s].instruction
            memory = model.encode_instruction(instruction_batch_of(lat, d, dtype, device))
        else:
            memory = model.encode_instruction(instruction_batch(env, episodes, dtype, device))
        local = None
        if model.cfg.dynamic_fusion:
            local = LocalBatch(cand, pano.mask, torch.from_numpy(cand_node).to(device))
        logits = model.score_nodes(graph, memory, local).float()  # [B * G, 1 + K]
    ce = F.cross_entropy(logits, torch.from_numpy(labels).to(device), reduction="none")  # [B * G]
    return (ce * torch.from_numpy(wts).to(device)).sum()
