"""Batched rollouts of the graph policy over cached latents: all B episodes of a batch decide together.

One rollout = `encode_instruction` once, then up to `max_steps` decisions; each decision is one padded forward
of `encode_panorama` + `score_nodes` over every episode still running. The feedback mode is an argument:

- "teacher": take the expert action (behaviour cloning along the ground truth);
- "sample": sample from the policy (DAgger: the expert label is still the loss target);
- "argmax": greedy evaluation.

Training rollouts ("teacher", "sample") end when the agent stands at the goal (DUET: `a_t_stop` is "at the goal",
not the predicted STOP; a sampled STOP elsewhere is a step without moving). Evaluation ends on the predicted
STOP. Every episode also ends when no unvisited node is left or after `max_steps` decisions. An evaluation
episode then moves to the visited node with the highest stop probability seen during the episode (DUET /
NavGPT-2 behaviour); training rollouts skip that move, which only changes their unused trajectories.

Node embeddings live in one tensor per batch, [B, K, H] sums and [B, K] counts, updated out of place with one
`index_copy` (visited nodes: mean of their candidate views) and one `index_add` (ghost nodes: running mean of
every observation) per step, so autograd sees a handful of ops per step instead of per node.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.annotations import Episode
from pipeline.candidates import view_heading_elevation
from pipeline.store import N_QUERY
from policy.batch import LOC_DIM, POSE_DIM, GraphBatch, InstructionBatch, PanoramaBatch, location_features
from policy.env import EpisodeState, NavEnv, expert_action
from policy.model import GASAPolicy

FEEDBACKS = ("teacher", "sample", "argmax")
MAX_STEPS = 15  # DUET / NavGPT-2 max_action_len for R2R
CAND_BUCKET, NODE_BUCKET, TOKEN_BUCKET = 4, 8, 16  # pad sizes up to multiples: fewer distinct GEMM shapes


def _round_up(n: int, m: int) -> int:
    return max(m, -(-n // m) * m)


@dataclass
class RolloutResult:
    loss: Tensor  # scalar: cross-entropy against the expert, summed over steps and episodes (0 if no labels)
    states: list[EpisodeState]  # final states; `path` holds every hop, `views` the view faced at each
    decisions: int  # episode-decisions taken (sum over steps of running episodes)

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


def _panorama(env: NavEnv, states: list[EpisodeState], dtype: torch.dtype):
    """Observe the current viewpoint of each state; build the padded candidate batch."""
    cands = [env.candidates(st.episode.scan, st.viewpoint) for st in states]
    b, c = len(states), _round_up(max(len(cs) for cs, _ in cands), CAND_BUCKET)
    d = env.store.d_model
    loc = np.zeros((b, c, LOC_DIM), dtype=np.float32)
    mask = np.zeros((b, c), dtype=bool)
    for i, (st, (cs, _)) in enumerate(zip(states, cands, strict=True)):
        mask[i, : len(cs)] = True
        if not cs:
            continue
        g, gm = st.graph, st.gmap
        cur = gm.index[st.viewpoint]
        dist, hops = gm.distances[cur], gm.hops(st.viewpoint)
        idx = [gm.index[x.viewpoint] for x in cs]
        start = gm.index[st.episode.start]
        loc[i, : len(cs)] = location_features(
            g.positions[g.index[st.viewpoint]], *view_heading_elevation(st.view_index),
            g.positions[g.index[st.episode.start]], dist[start], hops[start],
            g.positions[[g.index[x.viewpoint] for x in cs]], dist[idx], hops[idx],
        )  # fmt: skip
    views = torch.zeros(b, c, N_QUERY, d, dtype=dtype)
    rows = np.concatenate([r for _, r in cands]) if any(len(r) for _, r in cands) else np.zeros(0, np.int64)
    if len(rows) and not env.blind:
        lat = torch.from_numpy(env.view_latents(rows)).to(dtype)  # [n, Q, D]
        views[torch.from_numpy(mask)] = lat
    return [cs for cs, _ in cands], PanoramaBatch(views, torch.from_numpy(loc), torch.from_numpy(mask))


def _graph(states: list[EpisodeState], node_embeds: Tensor, n_nodes: int) -> GraphBatch:
    """[STOP] + graph-map nodes of every state, padded to 1 + n_nodes; node_embeds [b, n_nodes, H]."""
    b = len(states)
    n = 1 + n_nodes
    step_ids = np.zeros((b, n), dtype=np.int64)
    pos = np.zeros((b, n, LOC_DIM), dtype=np.float32)
    node_mask = np.zeros((b, n), dtype=bool)
    action_mask = np.zeros((b, n), dtype=bool)
    dists = np.zeros((b, n, n), dtype=np.float32)
    for i, st in enumerate(states):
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
        pos[i, 1 : k + 1] = feats
        pos[i, 0, :POSE_DIM] = feats[0, :POSE_DIM]  # STOP: start half only
        visited = np.array([v in gm.visited_step for v in gm.nodes])
        step_ids[i, 1 : k + 1] = [gm.visited_step.get(v, -1) + 1 for v in gm.nodes]
        node_mask[i, : k + 1] = True
        action_mask[i, 0] = True
        action_mask[i, 1 : k + 1] = ~visited
        dists[i, 1 : k + 1, 1 : k + 1] = gm.distances
    embeds = torch.cat([node_embeds.new_zeros(b, 1, node_embeds.shape[-1]), node_embeds], dim=1)
    return GraphBatch(
        embeds,
        torch.from_numpy(step_ids),
        torch.from_numpy(pos),
        torch.from_numpy(node_mask),
        torch.from_numpy(action_mask),
        torch.from_numpy(dists),
    )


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
    bf16: bool = True,
    with_loss: bool | None = None,
) -> RolloutResult:
    """Run one batch of episodes to the end; see the module docstring. `with_loss` defaults to training modes."""
    if feedback not in FEEDBACKS:
        raise ValueError(f"rollout: feedback must be one of {FEEDBACKS}, got {feedback!r}")
    training = feedback != "argmax"
    with_loss = training if with_loss is None else with_loss
    autocast = autocast_context(bf16)
    dtype = torch.bfloat16 if bf16 else torch.float32
    states = env.reset(episodes)
    b, h = len(states), model.cfg.hidden
    with autocast():
        memory = model.encode_instruction(instruction_batch(env, episodes, dtype))
    sums = torch.zeros(b, 0, h)  # [B, K, H] node embedding sums
    counts = np.zeros((b, 0), dtype=np.float32)  # [B, K]
    loss = torch.zeros(())
    decisions = 0
    for t in range(max_steps):
        run = [i for i, st in enumerate(states) if not st.done]
        if not run:
            break
        sts = [states[i] for i in run]
        for st in sts:
            cs, _ = env.candidates(st.episode.scan, st.viewpoint)
            st.gmap.observe(st.viewpoint, t, [c.viewpoint for c in cs], [c.distance_m for c in cs])
        cands, pano = _panorama(env, sts, dtype)
        with autocast():
            cand_emb = model.encode_panorama(pano).float()  # [b, C, H]
        k = _round_up(max(len(states[i].gmap.nodes) for i in run), NODE_BUCKET)
        if k > sums.shape[1]:
            sums = torch.cat([sums, sums.new_zeros(b, k - sums.shape[1], h)], dim=1)
            counts = np.concatenate([counts, np.zeros((b, k - counts.shape[1]), np.float32)], axis=1)
        kk = sums.shape[1]
        n_cand = pano.mask.sum(1, keepdim=True).clamp(min=1).float()  # [b, 1]
        visited_emb = cand_emb.sum(1) / n_cand  # [b, H]
        v_rows, g_rows, g_src = [], [], []
        for j, (i, st) in enumerate(zip(run, sts, strict=True)):
            gm = st.gmap
            v_rows.append(i * kk + gm.index[st.viewpoint])
            counts[i, gm.index[st.viewpoint]] = 1.0
            for c, cand in enumerate(cands[j]):
                if cand.viewpoint not in gm.visited_step:
                    g_rows.append(i * kk + gm.index[cand.viewpoint])
                    g_src.append(j * pano.mask.shape[1] + c)
                    counts[i, gm.index[cand.viewpoint]] += 1.0
        flat = sums.reshape(b * kk, h).index_copy(0, torch.tensor(v_rows), visited_emb)
        if g_rows:
            flat = flat.index_add(0, torch.tensor(g_rows), cand_emb.reshape(-1, h)[torch.tensor(g_src)])
        sums = flat.view(b, kk, h)
        run_t = torch.tensor(run)
        node_embeds = sums[run_t, :k] / torch.from_numpy(np.maximum(counts[run, :k], 1.0))[..., None]
        graph = _graph(sts, node_embeds, k)
        mem = memory if len(run) == b else memory.select(run_t)
        with autocast():
            logits = model.score_nodes(graph, mem).float()  # [b, 1 + k]
        probs = logits.detach().softmax(-1)
        decisions += len(run)
        labels = None
        if with_loss or feedback == "teacher":
            labels = torch.tensor([expert_action(st, st.gmap.nodes) for st in sts])
        if with_loss:
            loss = loss + F.cross_entropy(logits, labels, reduction="sum")
        if feedback == "teacher":
            actions = labels
        elif feedback == "sample":
            actions = torch.multinomial(probs, 1).squeeze(1)
        else:
            actions = logits.argmax(-1)
        no_left = ~graph.action_mask[:, 1:].any(1)
        for j, st in enumerate(sts):
            st.gmap.stop_prob[st.viewpoint] = float(probs[j, 0])
            a = int(actions[j])
            stop = st.viewpoint == st.episode.goal if training else a == 0
            if stop or bool(no_left[j]) or t == max_steps - 1:
                _end(env, st, to_best_stop=not training)
            elif a > 0:
                env.move(st, st.gmap.nodes[a - 1])
    return RolloutResult(loss, states, decisions)
