"""Batched rollouts of the graph policy over cached latents: all B episodes of a batch decide together.

A rollout steps every running episode up to `max_steps` times and logs each decision in a `DecisionLog`; the
loss, when asked for, is the log replayed in one batched pass (`policy.replay`), or with `grad` the rollout's own
forwards kept for backward (what the official code trains on). The feedback mode says who acts:

- "teacher": the expert (behaviour cloning along the ground truth);
- "sample": a sample from the policy (DAgger: the expert label is still the loss target);
- "expl_sample": DUET's exploration DAgger: greedy, but a uniformly random allowed action (STOP included) with
  probability 1 - `expl_max_ratio`;
  both take the expert's action instead with probability `expert_mix` (DAgger's beta, Ross et al. 2011);
  their random draws come from one generator per episode (`draws`), so an episode's actions do not depend on
  its batch-mates (a data-parallel rank rolls out a slice of the batch: `policy.distributed`);
- "argmax": greedy evaluation.
Every mode labels each decision with `policy.env.expert_action` (DUET's rule). With joint latents (`NavEnv.joint`,
`--latents joint`) each step first encodes its decisions' joint prompts, teacher forcing included, and the log
keeps them for the loss pass.

"teacher" and "sample" rollouts end when the agent stands at the goal (DUET: `a_t_stop` is "at the goal", not
the predicted STOP; a sampled STOP elsewhere is a step without moving). "expl_sample" and evaluation end on the
predicted STOP (DUET tests `feedback in (teacher, sample)` for the goal rule). Every episode also ends when no
unvisited node is left or after `max_steps` decisions. An evaluation episode then moves to the visited node with
the highest stop probability seen during the episode (DUET / NavGPT-2 behaviour); training rollouts skip that
move, which only changes their unused trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.common.precision import bf16_is_fast
from pipeline.r2r.annotations import Episode
from pipeline.r2r.candidates import view_heading_elevation
from policy.batch import LocalBatch
from policy.env import EpisodeState, NavEnv, expert_action
from policy.features import (
    NODE_BUCKET,
    autocast_context,
    device_of,
    graph_batch,
    graph_features,
    instruction_batch,
    instruction_batch_of,
    joint_matches,
    matches,
    node_embeddings,
    observations,
    panorama_batch,
    round_up,
)
from policy.replay import DecisionLog, replay_loss
from policy.variants import Policy
from policy.view_cache import ViewEmbeddingCache

FEEDBACKS = ("teacher", "sample", "expl_sample", "argmax")
MAX_STEPS = 15  # DUET / NavGPT-2 max_action_len for R2R


@dataclass
class RolloutResult:
    loss: Tensor  # scalar: cross-entropy against the expert, summed over steps and episodes (0 if no labels)
    states: list[EpisodeState]  # final states; `path` holds every hop, `views` the view faced at each
    decisions: int  # episode-decisions taken (sum over steps of running episodes)
    log: DecisionLog  # every decision, for a batched loss pass (`policy.replay.replay_loss`)

    def trajectories(self) -> list[dict]:
        """R2R leaderboard format: [{"instr_id", "trajectory": [[viewpoint, heading, elevation], ...]}]."""
        out = []
        for st in self.states:
            traj = [[vp, *view_heading_elevation(v)] for vp, v in zip(st.path, st.views, strict=True)]
            out.append({"instr_id": st.episode.instr_id, "trajectory": traj})
        return out


def rollout(
    model: Policy,
    env: NavEnv,
    episodes: list[Episode],
    feedback: str,
    *,
    max_steps: int = MAX_STEPS,
    bf16: bool | None = None,
    with_loss: bool | None = None,
    expl_max_ratio: float = 0.6,
    expert_mix: float = 0.0,
    view_cache: ViewEmbeddingCache | None = None,
    grad: bool = False,
    draws: list[np.random.Generator] | None = None,
) -> RolloutResult:
    """Run one batch of episodes to the end (see the module docstring); `with_loss` defaults to training modes.
    `view_cache`: reuse the views' token merge across decisions and calls (eval mode only). `bf16` None = where
    bf16 is native (`pipeline.common.precision`). `draws`: the sampling modes' generator per episode (None:
    seeded from one draw of torch's RNG, so `torch.manual_seed` still fixes the rollout).

    `grad` (a mode in which the model chooses): the forwards that chose the actions keep their autograd graph and
    `loss` is the sum of their cross-entropies, as the official rollout (one forward per decision, its dropout
    draws the loss's); `with_loss` is then implied. The same function of the weights as the replay, without its
    second forward (a sampled iteration at the official shapes: 27% fewer FLOPs), but the graph of every decision
    stays alive until backward: memory grows with the rollout (the replay is chunked, `policy.iteration.loss_chunks`).

    The whole rollout runs inside ONE autocast region: autocast caches the bf16 copy of every weight for the
    region, so each weight is cast once per rollout (and its gradient copied back once), not at every step.
    The model runs where its weights are (`device_of`); the actions are drawn on the CPU from scores copied back,
    so one seed samples the same actions from the same scores on any device.
    """
    if feedback not in FEEDBACKS:
        raise ValueError(f"rollout: feedback must be one of {FEEDBACKS}, got {feedback!r}")
    if grad and feedback == "teacher":
        raise ValueError("rollout: grad=True needs a feedback in which the model chooses (teacher forcing runs none)")
    bf16 = bf16_is_fast() if bf16 is None else bf16
    with_loss = feedback != "argmax" if with_loss is None else with_loss
    if feedback in ("sample", "expl_sample") and draws is None:
        base = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        draws = [np.random.default_rng([base, i]) for i in range(len(episodes))]
    if draws is not None and len(draws) != len(episodes):
        raise ValueError(f"rollout: {len(draws)} draws for {len(episodes)} episodes")
    with autocast_context(bf16, device_of(model).type)():
        with torch.set_grad_enabled(grad):  # off for collecting, unless its forwards carry the loss
            states, decisions, log, inline = _collect(
                model, env, episodes, feedback, max_steps, bf16, expl_max_ratio, expert_mix, view_cache, grad, draws
            )
        replayed = with_loss and not grad
        loss = replay_loss(model, env, episodes, log, bf16) if replayed else inline
    return RolloutResult(loss, states, decisions, log)


class _RowTable:
    """Rows appended step by step into one tensor, grown by doubling (concatenation would be quadratic). With
    autograd on (`grad`), concatenated instead: in-place writes into a buffer that earlier steps read would tie
    their backward to its later versions, and a rollout has at most `MAX_STEPS` appends."""

    def __init__(self, grad: bool = False) -> None:
        self.n, self.grad = 0, grad
        self._rows: Tensor | None = None

    def append(self, x: Tensor) -> int:
        """Append [n, H] rows; returns the index of the first."""
        need = self.n + len(x)
        if self.grad:
            self._rows = x if self._rows is None else torch.cat([self._rows, x])
        elif self._rows is None or need > len(self._rows):
            grown = x.new_empty(max(2 * need, 256), x.shape[1])
            if self._rows is not None:
                grown[: self.n] = self._rows[: self.n]
            self._rows = grown
        if not self.grad:
            self._rows[self.n : need] = x
        first, self.n = self.n, need
        return first

    @property
    def rows(self) -> Tensor:
        assert self._rows is not None
        return self._rows[: self.n]


class _InlineScorer:
    """The model's logits at each decision of a rollout, in collection order (with gradients where the rollout
    enables them): the candidates' embeddings of every decision so far stay in one table, and `node_embeddings`
    reads the log's recipes."""

    def __init__(self, model: Policy, env: NavEnv, episodes: list[Episode], dtype, view_cache, grad: bool) -> None:
        self.model, self.env, self.dtype, self.view_cache = model, env, dtype, view_cache
        self.device = device_of(model)
        self.memory = None  # joint latents: a memory per decision, encoded at each step
        if env.joint is None:
            self.memory = model.encode_instruction(instruction_batch(env, episodes, dtype, self.device))
        self.mem, self.mem_rows = self.memory, list(range(len(episodes)))
        self.cands = _RowTable(grad)
        self.first_row: list[int] = []  # per logged decision: its first candidate's row in `cands`

    def __call__(
        self, run, sts, rows, locs, match, feats, k: int, log: DecisionLog, joint=None
    ) -> tuple[Tensor, Tensor]:
        """Logits [len(run), 1 + k] and action mask of the decisions just logged (the last len(run) of `log`), on
        the CPU; `joint`: their joint latents (`--latents joint`)."""
        model, h = self.model, self.model.cfg.hidden
        # the views' token merge comes from the cache when there is one (it reads only the rows it has not seen);
        # a match-only policy merges no view, so neither path reads the latent batch then
        merged = None
        if self.view_cache is not None and not model.cfg.match_only and joint is None:
            merged = self.view_cache.merged(model, self.env, np.concatenate(rows), self.dtype)
        with_views = merged is None and not model.cfg.match_only
        joint_views = None if joint is None else [j.views for j in joint]
        pano = panorama_batch(
            self.env, rows, locs, self.dtype, match, with_views=with_views, joint_views=joint_views, device=self.device
        )
        cand = model.encode_panorama(pano, merged).float()  # [r, C, H]
        r, c = cand.shape[:2]
        first = self.cands.append(cand.reshape(r * c, h))
        self.first_row.extend(first + j * c for j in range(r))
        s0 = len(log) - r
        recipe = log.recipe_indices(
            range(s0, s0 + r), lambda s, j: (s - s0) * k + j, lambda s, c2: self.first_row[s] + c2
        )
        nodes = node_embeddings(self.cands.rows, recipe, r * k).view(r, k, h)
        graph = graph_batch(feats, [st.gmap.distances for st in sts], nodes)
        if joint is not None:
            lat = [j.instruction for j in joint]
            self.mem = model.encode_instruction(
                instruction_batch_of(lat, self.env.store.d_model, self.dtype, self.device)
            )
        elif self.mem_rows != run:
            # the running episodes' instruction memory, re-gathered only when an episode has ended since the
            # last step (the gather copies every layer's keys/values)
            self.mem, self.mem_rows = self.memory.select(torch.tensor(run, device=self.device)), run
        local = None
        if model.cfg.dynamic_fusion:
            cn = np.zeros(pano.mask.shape, np.int64)
            for j, nodes_j in enumerate(log.cand_node[s0:]):
                cn[j, : len(nodes_j)] = nodes_j
            local = LocalBatch(cand, pano.mask, torch.from_numpy(cn).to(self.device))
        return model.score_nodes(graph, self.mem, local).float().cpu(), graph.action_mask.cpu()


def _log(log: DecisionLog, recipes, run, sts, cands, rows, locs, match, feats, labels, joint) -> None:
    """Append this step's decisions, with the node recipes: a visited node is the mean of its candidates now
    (rewritten at each visit); a ghost node the mean of every observation of it so far (DUET `update_node_embed`)."""
    s0 = len(log)
    for j, (i, st) in enumerate(zip(run, sts, strict=True)):
        gm, rec = st.gmap, recipes[i]
        rec[gm.index[st.viewpoint]] = [(s0 + j, c) for c in range(len(cands[j]))]
        for c, cand in enumerate(cands[j]):
            if cand.viewpoint not in gm.visited_step:
                rec.setdefault(gm.index[cand.viewpoint], []).append((s0 + j, c))
        log.episode.append(i)
        log.cand_rows.append(rows[j])
        log.cand_loc.append(locs[j])
        if match is not None:
            log.cand_match.append(match[j])
        if joint is not None:
            log.joint.append(joint[j])
        log.step_ids.append(feats[j][0])
        log.pos.append(feats[j][1])
        log.action_mask.append(feats[j][2])
        log.dists.append(st.gmap.distances.astype(np.float32))
        log.cand_node.append(np.array([1 + gm.index[x.viewpoint] for x in cands[j]], dtype=np.int64))
        log.recipe.append([(n, s2, c2, 1.0 / len(src)) for n, src in rec.items() for s2, c2 in src])
        log.labels.append(labels[j])


def _sample(probs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draws of one action per row of `probs` [r, 1 + k] (zeros past a row's nodes) from uniforms `u`
    [r]: the first action whose cumulative probability exceeds u x the row's total, never a zero-probability one."""
    cdf = np.cumsum(probs, axis=-1, dtype=np.float64)
    picked = (cdf <= (u * cdf[:, -1])[:, None]).sum(-1)
    last = probs.shape[1] - 1 - np.argmax(probs[:, ::-1] > 0, axis=-1)  # u x total can round up to the total
    return np.minimum(picked, last)


def _explore(probs: Tensor, action_mask: Tensor, u: np.ndarray, expl_max_ratio: float) -> list[int]:
    """DUET `expl_sample`: the greedy action, or with probability 1 - expl_max_ratio (u[:, 0]) a uniformly random
    allowed one (u[:, 1])."""
    allowed = action_mask.numpy()
    pick = _sample(allowed.astype(np.float64), u[:, 1])
    return np.where(u[:, 0] > expl_max_ratio, pick, probs.argmax(-1).numpy()).tolist()


def _actions(feedback: str, labels, probs, action_mask, u, expl_max_ratio: float, expert_mix: float) -> list[int]:
    """The running episodes' actions; `u` [r, 3]: each one's uniforms of this step (sample / explore, pick, mix)."""
    if feedback == "teacher":
        actions = labels
    elif feedback == "sample":
        actions = _sample(probs.numpy(), u[:, 0]).tolist()
    elif feedback == "expl_sample":
        actions = _explore(probs, action_mask, u, expl_max_ratio)
    else:
        actions = probs.argmax(-1).tolist()
    if expert_mix > 0 and feedback in ("sample", "expl_sample"):
        actions = [lab if e < expert_mix else int(a) for a, lab, e in zip(actions, labels, u[:, 2], strict=True)]
    return [int(a) for a in actions]


def _end(env: NavEnv, st: EpisodeState, to_best_stop: bool = True) -> None:
    """Finish an episode, at the visited node with the highest stop probability seen if `to_best_stop`."""
    st.done = True
    if to_best_stop and st.gmap.stop_prob:
        best = max(st.gmap.stop_prob, key=st.gmap.stop_prob.__getitem__)  # first wins ties
        if best != st.viewpoint:
            env.move(st, best)


def _collect(model, env, episodes, feedback, max_steps, bf16, expl_max_ratio, expert_mix, view_cache, grad, draws):
    """Step all episodes, logging each decision; the model is called only when it chooses (not "teacher"). A
    sampling step draws 3 uniforms from each running episode's generator in `draws`, whatever it uses. Returns
    the states, the decisions taken, the log and (with `grad`, under which the caller enables autograd) the
    summed cross-entropy of the logits."""
    training = feedback != "argmax"
    goal_stops = feedback in ("teacher", "sample")  # else the predicted STOP ends the episode
    dtype = torch.bfloat16 if bf16 else torch.float32
    states = env.reset(episodes)
    log = DecisionLog()
    recipes: list[dict[int, list[tuple[int, int]]]] = [{} for _ in states]  # per episode: node -> [(s', c')]
    scorer = None if feedback == "teacher" else _InlineScorer(model, env, episodes, dtype, view_cache, grad)
    decisions, inline = 0, torch.zeros(())
    for t in range(max_steps):
        run = [i for i, st in enumerate(states) if not st.done]
        if not run:
            break
        sts = [states[i] for i in run]
        for st in sts:
            cs, _ = env.candidates(st.episode.scan, st.viewpoint)
            st.gmap.observe(st.viewpoint, t, [c.viewpoint for c in cs], [c.distance_m for c in cs])
        cands, rows, locs = observations(env, sts)
        joint = None if env.joint is None else env.joint.step(sts, cands, blind=env.blind)
        match = matches(env, sts, rows, t, model.cfg) if joint is None else joint_matches(joint, t, model.cfg)
        k = round_up(max(len(st.gmap.nodes) for st in sts), NODE_BUCKET)
        feats = [graph_features(st) for st in sts]
        labels = [expert_action(st, st.gmap.nodes) for st in sts]
        _log(log, recipes, run, sts, cands, rows, locs, match, feats, labels, joint)
        decisions += len(run)
        probs = action_mask = None
        if scorer is not None:
            logits, action_mask = scorer(run, sts, rows, locs, match, feats, k, log, joint)
            ce = F.cross_entropy(logits, torch.tensor(labels), reduction="none")
            log.inline_ce.extend(ce.tolist())
            if grad:
                inline = inline + ce.sum()
                logits = logits.detach()
            probs = logits.softmax(-1)
        u = None if draws is None else np.stack([draws[i].random(3) for i in run])  # [r, 3]
        actions = _actions(feedback, labels, probs, action_mask, u, expl_max_ratio, expert_mix)
        for j, st in enumerate(sts):
            log.viewpoint.append(st.viewpoint)
            log.view_index.append(st.view_index)
            if probs is not None:
                st.gmap.stop_prob[st.viewpoint] = float(probs[j, 0])
            a = actions[j]
            log.chosen.append(st.gmap.nodes[a - 1] if a > 0 else None)
            stop = st.viewpoint == st.episode.goal if goal_stops else a == 0
            if stop or not feats[j][2][1:].any() or t == max_steps - 1:
                _end(env, st, to_best_stop=not training)
            elif a > 0:
                env.move(st, st.gmap.nodes[a - 1])
    return states, decisions, log, inline
