"""One training iteration's math, apart from the run around it (`policy.train`): which episodes a batch holds,
the two rollouts, the loss over their decision logs with bounded memory, and the optimizer step.

`iteration_backward` is step 1-2 of `policy.train`'s module docstring (collect, loss and backward) and
`apply_gradients` step 3; `batch_at` makes episode order a pure function of (seed, batch number).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.r2r.annotations import Episode
from policy.config import TrainConfig
from policy.distributed import SOLO, Shard
from policy.env import NavEnv
from policy.replay import DecisionLog, replay_loss
from policy.rollout import RolloutResult, rollout
from policy.variants import Policy


def batch_at(n: int, batch_size: int, k: int, seed: int, stream: int) -> list[int]:
    """Episode indices of batch k: consecutive slices of a concatenation of per-epoch permutations of range(n)."""
    out: list[int] = []
    pos = k * batch_size
    while len(out) < batch_size:
        epoch, off = divmod(pos, n)
        perm = np.random.default_rng([seed, stream, epoch]).permutation(n)
        take = perm[off : off + batch_size - len(out)]
        out.extend(int(i) for i in take)
        pos += len(take)
    return out


def dagger_rollout(model: Policy, env: NavEnv, episodes: list[Episode], cfg: TrainConfig, **kw) -> RolloutResult:
    """The DAgger rollout of one iteration, as `cfg` configures it (feedback, exploration, expert mix); `kw` go to
    `rollout` (max_steps, bf16, with_loss)."""
    return rollout(
        model, env, episodes, cfg.dagger_feedback, expl_max_ratio=cfg.expl_max_ratio, expert_mix=cfg.expert_mix, **kw
    )


# padded graph slots (episodes x their most decisions x (1 + most nodes)) per loss chunk, times the policy width:
# 512 slots at the official width 768 (the loss pass's activations grow with slots x width)
LOSS_CHUNK_BUDGET = 512 * 768


def loss_chunk_slots(hidden: int) -> int:
    return max(1, LOSS_CHUNK_BUDGET // hidden)


def loss_chunks(log: DecisionLog, n_episodes: int, max_slots: int) -> list[tuple[int, int]]:
    """Consecutive episode ranges [lo, hi) for the chunked loss pass, each as many episodes as fit in `max_slots`
    padded graph slots (at least one episode).

    Why slots and not a fixed episode count: the loss pass pads a chunk to its longest episode and largest map,
    and its activations grow with that padded size (an untrained policy on R2R runs 15 decisions over maps of
    ~60 nodes, 16x the slots of a 6-decision episode over 20 nodes), so a slot budget keeps the peak memory flat
    whatever the episodes (docs/performance.md has the peaks measured).
    """
    decisions = np.zeros(n_episodes, np.int64)
    nodes = np.ones(n_episodes, np.int64)
    for e, mask in zip(log.episode, log.action_mask, strict=True):
        decisions[e] += 1
        nodes[e] = max(nodes[e], len(mask))
    out, lo = [], 0
    while lo < n_episodes:
        hi = lo + 1
        while hi < n_episodes and (hi + 1 - lo) * decisions[lo : hi + 1].max() * nodes[lo : hi + 1].max() <= max_slots:
            hi += 1
        out.append((lo, hi))
        lo = hi
    return out


def iteration_backward(
    model: Policy,
    env: NavEnv,
    batches: tuple[list[Episode], list[Episode]],
    cfg: TrainConfig,
    max_slots: int | None = None,
    shard: Shard = SOLO,
    draws: list[np.random.Generator] | None = None,
) -> tuple[float, int]:
    """Backward of one iteration's loss with bounded memory: collect both rollouts (`batches` = the BC batch,
    the DAgger batch), then replay their logs over `loss_chunks`, calling backward per chunk (the gradients add
    up to those of the whole sum); with `cfg.dagger_loss` "inline" the DAgger rollout's own forwards carry its
    loss instead (`rollout(grad=True)`), and only the BC log is replayed. Returns the loss value and the number
    of rollout episodes. `max_slots` None = `loss_chunk_slots` of the width. `draws`: the DAgger batch's
    generator per episode (None: from torch's RNG).

    `shard`: this rank takes its slice of each global batch and divides by the GLOBAL batch size, so the ranks'
    losses and gradients sum to the single process's; the value and count returned are this rank's part."""
    bc_all, dagger_all = batches
    bc_eps, dagger_eps = shard.take(bc_all), shard.take(dagger_all)
    max_slots = loss_chunk_slots(model.cfg.hidden) if max_slots is None else max_slots
    kw = {"max_steps": cfg.max_steps, "bf16": cfg.bf16, "with_loss": False}
    bc_log = rollout(model, env, bc_eps, "teacher", **kw).log
    terms = [(bc_eps, bc_log, 1.0 if cfg.mode == "bc" else cfg.bc_weight, len(bc_all))]
    total, n = 0.0, len(bc_eps)
    if cfg.mode != "bc":
        if cfg.official_loss:
            terms = []
        n += len(dagger_eps)
        mine = None if draws is None else shard.take(draws)
        if cfg.dagger_loss == "inline":  # backward at once: its graph is freed before the BC replay builds one
            res = dagger_rollout(model, env, dagger_eps, cfg, draws=mine, **kw, grad=True)
            loss = res.loss / len(dagger_all)
            if loss.requires_grad:  # as the replay's: a rollout of no decision has no graph
                loss.backward()
            total += float(loss.detach())
        else:
            log = dagger_rollout(model, env, dagger_eps, cfg, draws=mine, **kw).log
            terms.append((dagger_eps, log, 1.0, len(dagger_all)))
    for eps, log, weight, n_global in terms:
        for lo, hi in loss_chunks(log, len(eps), max_slots):
            loss = replay_loss(model, env, eps[lo:hi], log.subset(lo, hi), cfg.bf16) * (weight / n_global)
            if loss.requires_grad:
                loss.backward()
            total += float(loss.detach())
    return total, n


def apply_gradients(model: Policy, opt: torch.optim.Optimizer, clip: float) -> None:
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip, foreach=True)
    opt.step()
