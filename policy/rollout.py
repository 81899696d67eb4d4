"""Batched rollouts of the graph policy over cached latents: all B episodes of a batch decide together.

One rollout = `encode_instruction` once, then up to `max_steps` decisions; each decision is one padded forward
of `encode_panorama` + `score_nodes` over every episode still running. The feedback mode is an argument:

- "teacher": take the expert action (behaviour cloning along the ground truth);
- "sample": sample from the policy (DAgger: the expert label is still the loss target);
- "expl_sample": DUET's exploration DAgger: greedy, but a uniformly random allowed action (STOP included) with
  probability 1 - `expl_max_ratio`;
  both take the expert's action instead with probability `expert_mix` (DAgger's beta, Ross et al. 2011);
  every mode labels each decision with `policy.env.expert_action` under `expert_cost` ("full": DUET's rule);
- "argmax": greedy evaluation.

"teacher" and "sample" rollouts end when the agent stands at the goal (DUET: `a_t_stop` is "at the goal", not
the predicted STOP; a sampled STOP elsewhere is a step without moving). "expl_sample" and evaluation end on the
predicted STOP (DUET tests `feedback in (teacher, sample)` for the goal rule). Every episode also ends when no
unvisited node is left or after `max_steps` decisions. An evaluation episode then moves to the visited node with
the highest stop probability seen during the episode (DUET / NavGPT-2 behaviour); training rollouts skip that
move, which only changes their unused trajectories.

Node embeddings live in one tensor per batch, [B, K, H] sums and [B, K] counts, updated out of place with one
`index_copy` (visited nodes: mean of their candidate views) and one `index_add` (ghost nodes: running mean of
every observation) per step, so autograd sees a handful of ops per step instead of per node. A geometry ensemble
(`rollout(geometry_ensemble=True)`) keeps two such streams, one fed the location features and one without.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.r2r.annotations import Episode
from pipeline.r2r.candidates import view_heading_elevation
from pipeline.common.precision import bf16_is_fast
from pipeline.store.latents import N_QUERY
from policy.batch import (
    LOC_DIM,
    POSE_DIM,
    GraphBatch,
    InstructionBatch,
    LocalBatch,
    PanoramaBatch,
    location_features,
)
from policy.env import EpisodeState, NavEnv, expert_action
from policy.model import GASAPolicy, PolicyConfig
from policy.match import match_features

FEEDBACKS = ("teacher", "sample", "expl_sample", "argmax")
MAX_STEPS = 15  # DUET / NavGPT-2 max_action_len for R2R
CAND_BUCKET, NODE_BUCKET, TOKEN_BUCKET = 4, 8, 16  # pad sizes up to multiples: fewer distinct GEMM shapes


def _round_up(n: int, m: int) -> int:
    return max(m, -(-n // m) * m)


@dataclass
class RolloutResult:
    loss: Tensor  # scalar: cross-entropy against the expert, summed over steps and episodes (0 if no labels)
    states: list[EpisodeState]  # final states; `path` holds every hop, `views` the view faced at each
    decisions: int  # episode-decisions taken (sum over steps of running episodes)
    log: DecisionLog | None = None  # every decision, for a batched loss pass (see `decisions_loss`)

    def trajectories(self) -> list[dict]:
        """R2R leaderboard format: [{"instr_id", "trajectory": [[viewpoint, heading, elevation], ...]}]."""
        out = []
        for st in self.states:
            traj = [[vp, *view_heading_elevation(v)] for vp, v in zip(st.path, st.views, strict=True)]
            out.append({"instr_id": st.episode.instr_id, "trajectory": traj})
        return out


def autocast_context(bf16: bool) -> Callable[[], AbstractContextManager]:
    return (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else nullcontext


def instruction_batch(env: NavEnv, episodes: list[Episode], dtype: torch.dtype) -> InstructionBatch:
    lat = env.instruction_latents(episodes)
    b, length = len(lat), _round_up(max(len(x) for x in lat), TOKEN_BUCKET)
    out = np.zeros((b, length, env.store.d_model), dtype=np.float16)
    mask = np.zeros((b, length), dtype=bool)
    for i, x in enumerate(lat):
        out[i, : len(x)] = x
        mask[i, : len(x)] = True
    return InstructionBatch(torch.from_numpy(out).to(dtype), torch.from_numpy(mask))


def _observations(env: NavEnv, states: list[EpisodeState]):
    """Candidates, their store rows and location features [c, 14] of each state's current viewpoint."""
    cands, rows, locs = [], [], []
    for st in states:
        cs, r = env.candidates(st.episode.scan, st.viewpoint)
        loc = np.zeros((len(cs), LOC_DIM), dtype=np.float32)
        if cs:
            g, gm = st.graph, st.gmap
            dist, hops = gm.distances[gm.index[st.viewpoint]], gm.hops(st.viewpoint)
            idx = [gm.index[x.viewpoint] for x in cs]
            start = gm.index[st.episode.start]
            loc[:] = location_features(
                g.positions[g.index[st.viewpoint]], *view_heading_elevation(st.view_index),
                g.positions[g.index[st.episode.start]], dist[start], hops[start],
                g.positions[[g.index[x.viewpoint] for x in cs]], dist[idx], hops[idx],
            )  # fmt: skip
        cands.append(cs)
        rows.append(r)
        locs.append(loc)
    return cands, rows, locs


def _matches(env: NavEnv, states: list[EpisodeState], rows: list[np.ndarray], step: int, cfg: PolicyConfig):
    """`policy.match` features [c, M] of each state's candidates at decision `step` (None if off)."""
    if not cfg.match_bins:
        return None
    return [match_features(env.unit_views(r), env.unit_instruction(st.episode, cfg.match_window), step, cfg.match_bins)
            for st, r in zip(states, rows, strict=True)]  # fmt: skip


def _panorama(env: NavEnv, states: list[EpisodeState], dtype: torch.dtype):
    """Candidates of each state and their padded panorama batch."""
    cands, rows, locs = _observations(env, states)
    return cands, _panorama_batch(env, rows, locs, dtype)


def _panorama_batch(env: NavEnv, rows: list[np.ndarray], locs: list[np.ndarray], dtype: torch.dtype,
                    matches: list[np.ndarray] | None = None, with_views: bool = True) -> PanoramaBatch:  # fmt: skip
    """`with_views` False: no view latents are read (None), for a caller that brings `merge_views` itself (a
    `ViewEmbeddingCache`) or a match-only policy, which merges no view."""
    b, c = len(rows), _round_up(max(len(r) for r in rows), CAND_BUCKET)
    loc = np.zeros((b, c, LOC_DIM), dtype=np.float32)
    mask = np.zeros((b, c), dtype=bool)
    for i, (r, lc) in enumerate(zip(rows, locs, strict=True)):
        mask[i, : len(r)] = True
        loc[i, : len(r)] = lc
    views = torch.zeros(b, c, N_QUERY, env.store.d_model, dtype=dtype) if with_views else None
    flat = np.concatenate(rows)
    if views is not None and len(flat) and not env.blind:
        views[torch.from_numpy(mask)] = torch.from_numpy(env.view_latents(flat)).to(dtype)
    match = None
    if matches is not None:
        m = np.zeros((b, c, matches[0].shape[1]), dtype=np.float32)
        for i, x in enumerate(matches):
            m[i, : len(x)] = x
        match = torch.from_numpy(m)
    return PanoramaBatch(views, torch.from_numpy(loc), torch.from_numpy(mask), match)


def _graph_features(st: EpisodeState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step ids [1 + K], position features [1 + K, 14] and action mask [1 + K] of [STOP] + the map's nodes."""
    g, gm = st.graph, st.gmap
    k = len(gm.nodes)
    cur = gm.index[st.viewpoint]
    dist, hops = gm.distances[cur], gm.hops(st.viewpoint)
    start = gm.index[st.episode.start]
    feats = location_features(
        g.positions[g.index[st.viewpoint]], *view_heading_elevation(st.view_index),
        g.positions[g.index[st.episode.start]], dist[start], hops[start],
        g.positions[[g.index[v] for v in gm.nodes]], dist, hops,
    )  # fmt: skip
    pos = np.zeros((k + 1, LOC_DIM), dtype=np.float32)
    pos[1:] = feats
    pos[0, :POSE_DIM] = feats[0, :POSE_DIM]  # STOP: start half only
    step_ids = np.zeros(k + 1, dtype=np.int64)
    step_ids[1:] = [gm.visited_step.get(v, -1) + 1 for v in gm.nodes]
    action_mask = np.ones(k + 1, dtype=bool)
    action_mask[1:] = [v not in gm.visited_step for v in gm.nodes]
    return step_ids, pos, action_mask


def _graph_batch(feats, dists: list[np.ndarray], node_embeds: Tensor, n_nodes: int) -> GraphBatch:
    """[STOP] + graph-map nodes of every state, padded to 1 + n_nodes; node_embeds [b, n_nodes, H]."""
    b, n = len(feats), 1 + n_nodes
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
    return GraphBatch(embeds, torch.from_numpy(step_ids), torch.from_numpy(pos), torch.from_numpy(node_mask),
                      torch.from_numpy(action_mask), torch.from_numpy(dist))  # fmt: skip


def _end(env: NavEnv, st: EpisodeState, to_best_stop: bool = True) -> None:
    """Finish an episode, at the visited node with the highest stop probability seen if `to_best_stop`."""
    st.done = True
    if to_best_stop and st.gmap.stop_prob:
        best = max(st.gmap.stop_prob, key=st.gmap.stop_prob.__getitem__)  # first wins ties
        if best != st.viewpoint:
            env.move(st, best)


def rollout(
    model: GASAPolicy,
    env: NavEnv,
    episodes: list[Episode],
    feedback: str,
    *,
    max_steps: int = MAX_STEPS,
    bf16: bool | None = None,
    with_loss: bool | None = None,
    expl_max_ratio: float = 0.6,
    expert_mix: float = 0.0,
    expert_cost: str = "full",
    mask_geometry: bool = False,
    geometry_ensemble: bool = False,
    view_cache: ViewEmbeddingCache | None = None,
) -> RolloutResult:
    """Run one batch of episodes to the end; see the module docstring. `with_loss` defaults to training modes.
    `mask_geometry` zeroes every location and position feature the policy reads (and logs), as `decisions_loss`
    does for `TrainConfig.sap_warmup`: a greedy rollout then navigates by the views and the instruction alone.
    `geometry_ensemble` scores every decision twice, as is and with the geometry masked, and acts on the mean of
    the two log-probabilities: the test-time use of a policy trained with `TrainConfig.geometry_dropout`, which
    can act either way. It has no loss pass (the log holds the unmasked stream), so it is for evaluation only.
    `view_cache`: reuse the views' token merge across decisions and calls (`ViewEmbeddingCache`; eval mode only).

    The whole rollout runs inside ONE autocast region: autocast caches the bf16 copy of every weight for the
    region, so each weight is cast once per rollout (and its gradient copied back once) instead of at every
    step; per-step casts and grad copies of the ~47M weights were a quarter of the training time. `bf16` None =
    where bf16 is native (`pipeline.common.precision`).
    """
    if feedback not in FEEDBACKS:
        raise ValueError(f"rollout: feedback must be one of {FEEDBACKS}, got {feedback!r}")
    if geometry_ensemble and (mask_geometry or (feedback != "argmax" if with_loss is None else with_loss)):
        raise ValueError("rollout: geometry_ensemble is for greedy evaluation, without mask_geometry or a loss")
    bf16 = bf16_is_fast() if bf16 is None else bf16
    with autocast_context(bf16)():
        return _rollout(model, env, episodes, feedback, max_steps=max_steps, bf16=bf16, with_loss=with_loss,
                        expl_max_ratio=expl_max_ratio, expert_mix=expert_mix, expert_cost=expert_cost,
                        mask_geometry=mask_geometry, geometry_ensemble=geometry_ensemble,
                        view_cache=view_cache)  # fmt: skip


class DecisionLog:
    """What the loss pass needs to recompute every decision of a rollout in ONE batched forward.

    Per decision s: the episode's batch index, the candidates' store rows and location features, the graph
    features, the expert label, and the node-embedding recipe: node j of decision s is the mean of the
    candidate embeddings (decision s', candidate c') listed for it (a visited node: its candidates at its last
    visit; a ghost node: every observation of it so far), exactly the sums/counts of the sequential rollout.
    """

    # the per-decision lists a subset keeps as they are (episode and recipe are renumbered)
    PER_DECISION = ("cand_rows", "cand_loc", "cand_match", "step_ids", "pos", "action_mask", "dists", "cand_node",
                    "labels")  # fmt: skip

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
        self.viewpoint: list[str] = []  # where the agent stood
        self.view_index: list[int] = []  # the view it faced
        self.chosen: list[str | None] = []  # the node it chose (None = STOP or episode end)
        self.inline_ce: list[float] = []  # cross-entropy of the collection pass's own logits (when it ran the model)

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


def decisions_loss(model: GASAPolicy, env: NavEnv, episodes: list[Episode], log: DecisionLog, bf16: bool,
                   weights: Tensor | None = None, mask_geometry: bool | np.ndarray = False) -> Tensor:  # fmt: skip
    """Sum over logged decisions of (weight x) cross-entropy against the expert label, in one batched forward.

    `mask_geometry` zeroes every location and position feature (candidates' and nodes': headings, elevations,
    distances, hops), so the views, the instruction and the graph's topology are all the decision can read:
    the geometry-masked single-step action prediction of `TrainConfig.sap_warmup`. A [B] bool array masks the
    decisions of those episodes only (`TrainConfig.geometry_dropout`).

    Same function of the weights as summing the sequential rollout's per-step losses (the trajectory is fixed
    by the log), but one forward/backward over S = all decisions: GEMMs S times taller, one gradient
    accumulation per weight instead of one per step, and no autograd graph kept across Python steps.
    """
    if not len(log):
        return torch.zeros(())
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
    c = _round_up(max(len(r) for r in log.cand_rows), CAND_BUCKET)
    k = _round_up(max(len(m) - 1 for m in log.action_mask), NODE_BUCKET)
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
    tgt, src, w = [], [], []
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
        for j, s2, c2, wt in log.recipe[s]:
            tgt.append(z * k + j)
            src.append(int(slot[s2]) * c + c2)
            w.append(wt)
    if isinstance(mask_geometry, np.ndarray):
        masked_slots = np.repeat(mask_geometry.astype(bool), g)  # slots are episode-major, G per episode
        loc[masked_slots], pos[masked_slots] = 0.0, 0.0
    elif mask_geometry:
        loc[:], pos[:] = 0.0, 0.0
    views = torch.zeros(n_dec, c, N_QUERY, d, dtype=dtype)
    rows = np.concatenate([log.cand_rows[s] for s in np.argsort(slot, kind="stable")])
    if len(rows) and not env.blind:
        views[torch.from_numpy(cmask)] = torch.from_numpy(env.view_latents(rows)).to(dtype)
    with autocast_context(bf16)():
        pano = PanoramaBatch(views, torch.from_numpy(loc), torch.from_numpy(cmask),
                             None if match is None else torch.from_numpy(match))  # fmt: skip
        cand = model.encode_panorama(pano).float()
        flat = cand.reshape(n_dec * c, h)
        nodes = flat.new_zeros(n_dec * k, h)
        if tgt:
            # index_select, not flat[src]: a candidate feeds several nodes, and the backward of advanced indexing
            # with repeated indices (index_put accumulate) adds in thread order on CPU, so same-seed runs drifted
            # apart; index_select's backward (index_add) is deterministic
            gathered = flat.index_select(0, torch.tensor(src)) * torch.tensor(w)[:, None]
            nodes = nodes.index_add(0, torch.tensor(tgt), gathered)
        embeds = torch.cat([nodes.new_zeros(n_dec, 1, h), nodes.view(n_dec, k, h)], dim=1)
        graph = GraphBatch(embeds, torch.from_numpy(step_ids), torch.from_numpy(pos), torch.from_numpy(node_mask),
                           torch.from_numpy(action_mask), torch.from_numpy(dists))  # fmt: skip
        memory = model.encode_instruction(instruction_batch(env, episodes, dtype))
        local = (
            LocalBatch(cand, torch.from_numpy(cmask), torch.from_numpy(cand_node)) if model.cfg.dynamic_fusion else None
        )
        logits = model.score_nodes(graph, memory, local).float()  # [B * G, 1 + K]
    ce = F.cross_entropy(logits, torch.from_numpy(labels), reduction="none")  # [B * G]
    return (ce * torch.from_numpy(wts)).sum()


def _explore(probs: Tensor, action_mask: Tensor, expl_max_ratio: float) -> list[int]:
    """DUET `expl_sample`: the greedy action, or with probability 1 - expl_max_ratio a uniformly random allowed
    one. Draws from torch's RNG (seeded by the run) so a rollout stays repeatable."""
    explore = torch.rand(len(probs)) > expl_max_ratio
    pick = torch.multinomial(action_mask.float(), 1).squeeze(1)
    return torch.where(explore, pick, probs.argmax(-1)).tolist()


class ViewEmbeddingCache:
    """`GASAPolicy.merge_views` of each store row seen so far, for greedy evaluation.

    The token merge reads only the view, so with fixed weights in eval mode (no feature dropout) it is a function
    of the row. A cache is valid for one model, env (blind or not) and dtype, the rows being its only key:
    `policy.predict.predict` keeps one per call. A merge costs 100 MFLOPs per view at XL width, and an
    evaluation meets each view several times: the same viewpoints recur from episode to episode (and within one,
    when the agent comes back), 4.4 sightings per merged view over 256 XL val_unseen episodes of an untrained
    policy. A hit also skips the store read of the view's [32, d] latents. The table is [n, H] in the merge's
    dtype: 3 KB per view at H = 768, 119 MB if all 38,794 R2R candidate views were met.
    """

    def __init__(self) -> None:
        self._slot: dict[int, int] = {}
        self._table: Tensor | None = None  # grown by doubling: appending by concatenation would be quadratic

    def __len__(self) -> int:
        return len(self._slot)

    def merged(self, model: GASAPolicy, env: NavEnv, rows: np.ndarray, dtype: torch.dtype) -> Tensor:
        """[len(rows), H]: the merged embedding of each store row, computing only rows not seen before."""
        if model.training:
            raise ValueError("ViewEmbeddingCache: the model is in training mode (feature dropout is random)")
        keys = [int(r) for r in rows]
        missing = [r for r in dict.fromkeys(keys) if r not in self._slot]
        if missing or self._table is None:  # an empty first call still makes the table (the merge's dtype)
            new = model.merge_views(torch.from_numpy(env.view_latents(np.asarray(missing, np.int64))).to(dtype))
            n, need = len(self._slot), len(self._slot) + len(missing)
            if self._table is None or need > len(self._table):
                table = new.new_empty(max(2 * need, 256), new.shape[1])
                if self._table is not None:
                    table[:n] = self._table[:n]
                self._table = table
            self._table[n:need] = new
            self._slot.update((r, n + i) for i, r in enumerate(missing))
        return self._table[torch.tensor([self._slot[r] for r in keys], dtype=torch.long)]


@dataclass
class _NodeStream:
    """The sequential rollout's node embeddings: [B, K, H] sums and [B, K] counts (see the module docstring)."""

    sums: Tensor
    counts: np.ndarray

    @classmethod
    def empty(cls, b: int, h: int) -> _NodeStream:
        return cls(torch.zeros(b, 0, h), np.zeros((b, 0), dtype=np.float32))

    def score(self, model, env, run, sts, cands, rows, loc, feats, k, mem, cand_nodes, dtype,
              matches=None, view_cache: ViewEmbeddingCache | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """Update the node embeddings with this step's observations and return the logits [len(run), 1 + k]
        of the running episodes and their action mask (`cand_nodes`: the step's logged graph node of each
        candidate; `view_cache`: where the views' token merge comes from, in eval mode)."""
        b, h = self.sums.shape[0], self.sums.shape[2]
        with torch.no_grad():
            # the views' token merge comes from the cache when there is one (it reads only the rows it has not
            # seen); a match-only policy merges no view, so neither path reads the latent batch then
            merged = None
            if view_cache is not None and not model.cfg.match_only:
                merged = view_cache.merged(model, env, np.concatenate(rows), dtype)
            with_views = merged is None and not model.cfg.match_only
            pano = _panorama_batch(env, rows, loc, dtype, matches, with_views=with_views)
            cand_emb = model.encode_panorama(pano, merged).float()  # [b, C, H]
            if k > self.sums.shape[1]:
                self.sums = torch.cat([self.sums, self.sums.new_zeros(b, k - self.sums.shape[1], h)], dim=1)
                self.counts = np.concatenate([self.counts, np.zeros((b, k - self.counts.shape[1]), np.float32)], axis=1)
            kk = self.sums.shape[1]
            n_cand = pano.mask.sum(1, keepdim=True).clamp(min=1).float()  # [b, 1]
            visited_emb = cand_emb.sum(1) / n_cand  # [b, H]
            v_rows, g_rows, g_src = [], [], []
            for j, (i, st) in enumerate(zip(run, sts, strict=True)):
                gm = st.gmap
                v_rows.append(i * kk + gm.index[st.viewpoint])
                self.counts[i, gm.index[st.viewpoint]] = 1.0
                for c, cand in enumerate(cands[j]):
                    if cand.viewpoint not in gm.visited_step:
                        g_rows.append(i * kk + gm.index[cand.viewpoint])
                        g_src.append(j * pano.mask.shape[1] + c)
                        self.counts[i, gm.index[cand.viewpoint]] += 1.0
            flat = self.sums.reshape(b * kk, h).index_copy(0, torch.tensor(v_rows), visited_emb)
            if g_rows:
                flat = flat.index_add(0, torch.tensor(g_rows), cand_emb.reshape(-1, h)[torch.tensor(g_src)])
            self.sums = flat.view(b, kk, h)
            run_t = torch.tensor(run)
            node_embeds = self.sums[run_t, :k] / torch.from_numpy(np.maximum(self.counts[run, :k], 1.0))[..., None]
            graph = _graph_batch(feats, [st.gmap.distances for st in sts], node_embeds, k)
            local = None
            if model.cfg.dynamic_fusion:
                cn = np.zeros(pano.mask.shape, np.int64)
                for j in range(len(run)):
                    cn[j, : len(cand_nodes[j])] = cand_nodes[j]
                local = LocalBatch(cand_emb, pano.mask, torch.from_numpy(cn))
            return model.score_nodes(graph, mem, local).float(), graph.action_mask


def _rollout(model, env, episodes, feedback, *, max_steps, bf16, with_loss, expl_max_ratio, expert_mix, expert_cost,
             mask_geometry, geometry_ensemble, view_cache) -> RolloutResult:  # fmt: skip
    """Collect: step all episodes (the model is called only when it chooses: sample/argmax), logging each
    decision; then, if `with_loss`, recompute the logged decisions' loss in one batched pass."""
    training = feedback != "argmax"
    goal_stops = feedback in ("teacher", "sample")  # else the predicted STOP ends the episode
    with_loss = training if with_loss is None else with_loss
    dtype = torch.bfloat16 if bf16 else torch.float32
    states = env.reset(episodes)
    b, h = len(states), model.cfg.hidden
    uses_model = feedback != "teacher"
    log = DecisionLog()
    recipes: list[dict[int, list[tuple[int, int]]]] = [{} for _ in states]  # per episode: node -> [(s', c')]
    with torch.no_grad():
        memory = model.encode_instruction(instruction_batch(env, episodes, dtype)) if uses_model else None
    # one stream per way of reading the geometry: each keeps its own node embeddings (the candidates' embeddings
    # depend on their location features); a geometry ensemble scores with both and averages the log-probabilities
    masks = (False, True) if geometry_ensemble else (mask_geometry,)  # per stream: is its geometry masked
    streams = [_NodeStream.empty(b, h) for _ in masks]
    decisions = 0
    mem, mem_rows = memory, list(range(b))
    for t in range(max_steps):
        run = [i for i, st in enumerate(states) if not st.done]
        if not run:
            break
        sts = [states[i] for i in run]
        for st in sts:
            cs, _ = env.candidates(st.episode.scan, st.viewpoint)
            st.gmap.observe(st.viewpoint, t, [c.viewpoint for c in cs], [c.distance_m for c in cs])
        cands, rows, loc = _observations(env, sts)
        matches = _matches(env, sts, rows, t, model.cfg)
        stream_loc = [[np.zeros_like(x) for x in loc] if masked else loc for masked in masks]
        loc = stream_loc[0]
        k = _round_up(max(len(states[i].gmap.nodes) for i in run), NODE_BUCKET)
        # node recipes (for the loss pass) and graph features of this decision
        s0 = len(log)
        for j, (i, st) in enumerate(zip(run, sts, strict=True)):
            gm, rec = st.gmap, recipes[i]
            rec[gm.index[st.viewpoint]] = [(s0 + j, c) for c in range(len(cands[j]))]
            for c, cand in enumerate(cands[j]):
                if cand.viewpoint not in gm.visited_step:
                    rec.setdefault(gm.index[cand.viewpoint], []).append((s0 + j, c))
        feats = [_graph_features(st) for st in sts]
        stream_feats = [
            [(sid, np.zeros_like(pos), am) for sid, pos, am in feats] if masked else feats for masked in masks
        ]
        feats = stream_feats[0]
        labels = [expert_action(st, st.gmap.nodes, expert_cost) for st in sts]
        for j, (i, st) in enumerate(zip(run, sts, strict=True)):
            rec = recipes[i]
            log.episode.append(i)
            log.cand_rows.append(rows[j])
            log.cand_loc.append(loc[j])
            if matches is not None:
                log.cand_match.append(matches[j])
            log.step_ids.append(feats[j][0])
            log.pos.append(feats[j][1])
            log.action_mask.append(feats[j][2])
            log.dists.append(st.gmap.distances.astype(np.float32))
            log.cand_node.append(np.array([1 + st.gmap.index[x.viewpoint] for x in cands[j]], dtype=np.int64))
            log.recipe.append([(n, s2, c2, 1.0 / len(src)) for n, src in rec.items() for s2, c2 in src])
            log.labels.append(labels[j])
        decisions += len(run)
        probs = None
        if uses_model:
            if mem_rows != run:
                # the running episodes' instruction memory, re-gathered only when an episode has ended since
                # the last step (the gather copies every layer's keys/values: 14% of a demo evaluation)
                mem, mem_rows = (memory if len(run) == b else memory.select(torch.tensor(run))), run
            scored = [stream.score(model, env, run, sts, cands, rows, sl, sf, k, mem, log.cand_node[s0:], dtype,
                                   matches, view_cache)
                      for stream, sl, sf in zip(streams, stream_loc, stream_feats, strict=True)]  # fmt: skip
            stream_logits, action_mask = [lg for lg, _ in scored], scored[0][1]  # the streams share the mask
            # a geometry ensemble averages the streams' log-probabilities (a product of experts)
            logits = (stream_logits[0] if len(stream_logits) == 1
                      else torch.stack([x.log_softmax(-1) for x in stream_logits]).mean(0))  # fmt: skip
            probs = logits.softmax(-1)
            log.inline_ce.extend(F.cross_entropy(logits, torch.tensor(labels), reduction="none").tolist())
        if feedback == "teacher":
            actions = labels
        elif feedback == "sample":
            actions = torch.multinomial(probs, 1).squeeze(1).tolist()
        elif feedback == "expl_sample":
            actions = _explore(probs, action_mask, expl_max_ratio)
        else:
            actions = probs.argmax(-1).tolist()
        if expert_mix > 0 and feedback in ("sample", "expl_sample"):
            # drawn only when enabled, so the default keeps its RNG stream (and its weights, bit for bit)
            expert = (torch.rand(len(sts)) < expert_mix).tolist()
            actions = [lab if e else int(a) for a, lab, e in zip(actions, labels, expert, strict=True)]
        for j, st in enumerate(sts):
            log.viewpoint.append(st.viewpoint)
            log.view_index.append(st.view_index)
            if probs is not None:
                st.gmap.stop_prob[st.viewpoint] = float(probs[j, 0])
            a = int(actions[j])
            log.chosen.append(st.gmap.nodes[a - 1] if a > 0 else None)
            stop = st.viewpoint == st.episode.goal if goal_stops else a == 0
            if stop or not feats[j][2][1:].any() or t == max_steps - 1:
                _end(env, st, to_best_stop=not training)
            elif a > 0:
                env.move(st, st.gmap.nodes[a - 1])
    loss = decisions_loss(model, env, episodes, log, bf16) if with_loss else torch.zeros(())
    return RolloutResult(loss, states, decisions, log)
