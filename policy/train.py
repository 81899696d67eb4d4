"""BC + DAgger training of the graph policy on cached latents, top to bottom: collect -> loss -> step.

Each iteration (DUET / NavGPT-2 `train` with feedback "sample" and ml_weight 0.2):
1. collect: a teacher-forcing rollout along the expert ("teacher") on one batch and an on-policy rollout
   (`TrainConfig.dagger_feedback`, DAgger) on the next; both label every decision with `policy.env.expert_action`;
2. loss = bc_weight * L_BC + L_DAgger, each the cross-entropy summed over steps divided by the batch size, by
   replaying each rollout's decision log (`policy.replay`; these two steps are `policy.iteration`); `official_loss` keeps only L_DAgger, as the official
   code (it assigns the loss instead of adding; its teacher rollout still runs, so the RNG stream is the same);
   mode "bc" uses L_BC only;
3. step: grad-norm clip, AdamW at the learning rate `TrainConfig.lr_at` gives the iteration.
The first `bc_warmup` iterations (default 0, as the official run) use step 1's teacher rollout and L_BC only.
With an augmentation file each iteration then repeats 1-3 on augmentation batches (1:1 mixing, as DUET's
alternating train/aug environments). Every `eval_every` iterations: greedy evaluation of `eval_splits`,
last/best checkpoints, one line of metrics.jsonl and learning_curve.png (`policy.run_dir`).

Episode order is a pure function of (seed, batch number), a DAgger episode's sampled actions one of (seed,
batch number, position in the batch) and the weights (`policy.distributed.episode_draws`), and the checkpoint
carries the optimizer and torch RNG states, so `resume=True` reproduces an uninterrupted run bit for bit.

Data-parallel (`policy.distributed`; `torchrun` or `train-policy --nproc N`): each rank rolls out and backwards
its slice of every batch, the gradients are summed across ranks before the step, evaluation is sharded too, and
rank 0 alone writes the run directory. With dropout 0, N ranks give the single process's losses and weights up
to float rounding; with dropout on, the same distribution (`rank_rng`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.common.device import require_device
from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.common.memory import HeapTrimmer
from pipeline.r2r.annotations import Episode, require_ground_truth
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.metrics import METRIC_KEYS
from pipeline.store.latents import LatentStore
from policy.checkpoint import (
    BEST,
    save_checkpoint,
    save_weights,
    write_config,
)
from policy.config import TrainConfig
from policy.distributed import (
    SOLO,
    RankLost,
    Shard,
    all_reduce_gradients,
    broadcast,
    episode_draws,
    gather,
    process_group,
    rank_rng,
)
from policy.env import NavEnv
from policy.iteration import apply_gradients, batch_at, iteration_backward
from policy.match import require_aligned_store
from policy.predict import predict, score_predictions
from policy.run_dir import METRICS_FILE, open_run, write_curve
from policy.variants import Policy, build_policy

log = logging.getLogger(__name__)


@dataclass
class TrainSummary:
    run_dir: Path
    iterations: int
    seconds: float  # training wall time of this call, evaluations excluded
    train_episodes_per_s: float  # rollout episodes (BC + DAgger) per second of training
    ms_per_iteration: float
    final_loss: float
    best_iteration: int
    best_metrics: dict[str, dict[str, float]]  # split -> metrics at the best checkpoint
    final_metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    vlm_seconds: float = 0.0  # `--latents joint`: time in the frozen VLM (training and evaluations)
    vlm_decisions: int = 0  # `--latents joint`: decisions it encoded

    def table(self) -> str:
        lines = [
            f"trained {self.iterations} iterations in {self.seconds:.1f} s ({self.train_episodes_per_s:.1f} "
            f"episodes/s, {self.ms_per_iteration:.0f} ms/iteration); final loss {self.final_loss:.3f}",
            f"best checkpoint: iteration {self.best_iteration} -> {self.run_dir / BEST}",
            f"{'split':<12}" + "".join(f"{k:>8}" for k in METRIC_KEYS),
        ]
        for split, m in self.best_metrics.items():
            lines.append(f"{split:<12}" + "".join(f"{m[k]:>8.2f}" for k in METRIC_KEYS))
        if self.vlm_decisions:
            from policy.joint import cost_line

            lines.append(cost_line(self.vlm_seconds, self.vlm_decisions))
        return "\n".join(lines)


def _threads(cfg: TrainConfig) -> None:
    """cfg.threads, else OMP_NUM_THREADS (the usual way to share a node), else every core we may run on. The count
    changes the last bits (ATen splits its reductions by thread), so checkpoints record it (`numerics.record`)."""
    if cfg.threads > (os.cpu_count() or 1):  # torch crashed (SIGSEGV) on threads=100000; checked here, not in the
        # config, so that a checkpoint trained on a larger machine still loads on this one
        raise InputError("--set threads", f"expected at most {os.cpu_count()} (this machine's CPUs), got {cfg.threads}")
    env = os.environ.get("OMP_NUM_THREADS", "")
    n = cfg.threads or (int(env) if env.isdigit() and int(env) > 0 else len(os.sched_getaffinity(0)))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def _train_episodes(cfg: TrainConfig, data: DataDir) -> list[Episode]:
    eps = data.episodes(cfg.train_split)
    if cfg.train_fraction < 1.0:
        keep = max(1, round(cfg.train_fraction * len(eps)))
        eps = [eps[i] for i in sorted(np.random.default_rng([cfg.seed, 99]).permutation(len(eps))[:keep])]
    return eps


def _check_instructions(store: LatentStore, episodes: list[Episode], source: str | Path) -> None:
    missing = [ep.instr_id for ep in episodes if ep.instr_id not in store.instr_row]
    if missing:
        raise InputError(
            store.path,
            f"no instruction latents for {len(missing)} episodes of {source} (first: {missing[0]}); extract them first",
        )


def _evaluate(
    model: Policy, env: NavEnv, data: DataDir, cfg: TrainConfig, shard: Shard = SOLO
) -> dict[str, dict[str, float]]:
    """Greedy metrics per eval split; each rank predicts its slice of the split and every rank scores all of
    them (the same numbers on every rank, so the best-checkpoint choice needs no broadcast)."""
    out = {}
    for split in cfg.eval_splits:
        eps = data.episodes(split)[: cfg.eval_limit or None]
        mine = shard.take(eps)
        preds = predict(model, env, mine, batch_size=cfg.eval_batch_size, bf16=cfg.bf16, max_steps=cfg.max_steps)
        out[split] = score_predictions(split, gather(preds, shard), eps, data).metrics
    return out


def _progress(enabled: bool, total: int, done: int):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    p = Progress(
        TextColumn("train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.3f}"),
        TextColumn("{task.fields[eps]:.1f} ep/s"),
        TimeRemainingColumn(),
        disable=not enabled,
    )
    task = p.add_task("train", total=total, completed=done, loss=float("nan"), eps=0.0)
    return p, task


def train_policy(
    cfg: TrainConfig,
    store: Path,
    data_dir: Path,
    out: Path,
    resume: bool = False,
    progress: bool = True,
    images: str = "demo",
    backbone_path: Path | None = None,
) -> TrainSummary:
    """Train into run directory `out` (see the module docstring); `resume` continues from out/last.*. `images`
    and `backbone_path`: where `cfg.latents == "joint"` finds the store's image source and frozen VLM. Under
    torchrun's environment (WORLD_SIZE > 1) this process is one rank of a data-parallel run."""
    _threads(cfg)
    device = require_device(cfg.device)
    with process_group(device) as shard:  # a CUDA rank's current device is its LOCAL_RANK's GPU from here on
        try:
            return _train_ranked(cfg, store, data_dir, out, resume, progress, images, backbone_path, shard, device)
        except RankLost as e:  # one line naming the run (`command_boundary` prints an OSError's file and text)
            raise RankLost(e.errno, f"{e.strerror}; it can continue with --resume", str(out)) from None


def _train_ranked(
    cfg, store, data_dir, out, resume, progress, images, backbone_path, shard: Shard, device: torch.device
) -> TrainSummary:
    if shard.world > cfg.batch_size:  # a rank without episodes would have no loss to backward
        raise InputError(
            "--nproc", f"{shard.world} processes need batch_size >= {shard.world}, got batch_size={cfg.batch_size}"
        )
    data, latents, out = DataDir(data_dir), LatentStore(store), Path(out)
    if cfg.policy.n_query != latents.n_query:  # it used to fail inside the first rollout
        raise InputError(
            "--set policy.n_query", f"is {cfg.policy.n_query}, but the store {store} holds {latents.n_query} per view"
        )
    require_aligned_store(cfg.policy.match_bins, latents.manifest, store)
    for split in (cfg.train_split, *cfg.eval_splits):
        latents.require_split(split)
        require_ground_truth(data.episodes(split), data.annotation_path(split), "trained on or scored")
    train_eps = _train_episodes(cfg, data)
    aug_eps = data.episodes_from_file(cfg.aug_path) if cfg.aug_path else []
    if aug_eps:
        require_ground_truth(aug_eps, cfg.aug_path, "trained on")
    if cfg.aug_path:
        _check_instructions(latents, aug_eps, cfg.aug_path)
    joint = None
    if cfg.latents == "joint":
        from policy.joint import JointEncoder

        joint = JointEncoder.open(latents, data_dir, images, backbone_path)
    env = NavEnv(data, latents, blind=cfg.blind, joint=joint)
    torch.manual_seed(cfg.seed)
    model = build_policy(cfg.policy, latents.d_model).to(device).train()  # drawn on the CPU: same weights anywhere
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    with ExitStack() as held:  # the run directory's lock (rank 0's), released on every exit
        loop = open_run(out, cfg, latents, model, opt, resume, held, inputs=(data_dir,)) if shard.main else {}
        loop = _same_start(model, opt, loop, shard)
        return _train_loop(cfg, out, latents, data, env, model, opt, loop, train_eps, aug_eps, progress, shard)


def _same_start(model: Policy, opt: torch.optim.Optimizer, loop: dict, shard: Shard) -> dict:
    """Rank 0's starting state on every rank: weights, optimizer, torch RNG and loop state, whether the run is
    fresh, `init_from` or resumed (rank 0 alone opened the run directory). Returns the loop state."""
    if shard.world == 1:
        return loop
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "rng": torch.get_rng_state(), "loop": loop}
    state = broadcast(state if shard.main else None, shard)
    if not shard.main:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
    return state["loop"]


def _train_loop(
    cfg, out, latents, data, env, model, opt, loop, train_eps, aug_eps, progress, shard: Shard = SOLO
) -> TrainSummary:
    """The iterations after `loop["iteration"]` of the run that holds `out` (steps 1-3 of the module docstring);
    rank 0 alone writes `out`."""
    if shard.main:
        write_config(out, cfg, latents)
    start, episodes, train_s = loop["iteration"], 0, 0.0
    last_loss, final_metrics = float("nan"), {}
    bar, task = _progress(progress and shard.main, cfg.iterations, start)
    rollouts = 1 if cfg.mode == "bc" else 2
    # BC warm-up: sampled rollouts of a random policy wander for max_steps and teach it to stop late; teacher
    # forcing first gives DAgger a policy whose mistakes are worth correcting (batch numbering is unchanged)
    warm = dataclasses.replace(cfg, mode="bc", official_loss=False)
    trim = HeapTrimmer()
    with bar:
        for it in range(start + 1, cfg.iterations + 1):
            t0 = time.perf_counter()
            for group in opt.param_groups:  # one rate per iteration, for the train and the augmentation step alike
                group["lr"] = cfg.lr_at(it)
            for stream, pool in ((0, train_eps), (1, aug_eps)):
                if not pool:
                    continue
                ks = [(it - 1) * rollouts + r for r in range(rollouts)]
                bs = [[pool[i] for i in batch_at(len(pool), cfg.batch_size, k, cfg.seed, stream)] for k in ks]
                opt.zero_grad(set_to_none=True)
                phase = warm if it <= cfg.bc_warmup else cfg
                draws = episode_draws(cfg.seed, stream, ks[-1], len(bs[-1]))
                with rank_rng(shard):
                    part = iteration_backward(model, env, (bs[0], bs[-1]), phase, shard=shard, draws=draws)
                last_loss, n = all_reduce_gradients(model.parameters(), shard, part)
                n = int(n)
                apply_gradients(model, opt, cfg.grad_clip)
                trim()  # the iteration's freed activations, once RSS has crept (pipeline/common/memory.py)
                episodes += n
                loop["loss_sum"] += last_loss
                loop["loss_n"] += 1
            train_s += time.perf_counter() - t0
            bar.update(task, completed=it, loss=last_loss, eps=episodes / max(train_s, 1e-9))
            if it % cfg.eval_every == 0 or it == cfg.iterations:
                final_metrics = _evaluate(model, env, data, cfg, shard)
                score = final_metrics[cfg.best_split][cfg.best_metric]
                mean_loss = loop["loss_sum"] / max(loop["loss_n"], 1)
                loop.update(loss_sum=0.0, loss_n=0)
                best = score > loop["best"]
                if best:
                    loop.update(best=score, best_iteration=it, best_metrics=final_metrics)
                if shard.main:
                    _write_eval(out, model, opt, cfg, latents, it, loop, best, mean_loss, final_metrics)
                if shard.main:
                    log.info(
                        "iteration %d: loss %.3f, %s %s %.2f", it, mean_loss, cfg.best_split, cfg.best_metric, score
                    )
    done = cfg.iterations - start
    return TrainSummary(
        run_dir=out,
        iterations=cfg.iterations,
        seconds=train_s,
        train_episodes_per_s=episodes / train_s if train_s else 0.0,
        ms_per_iteration=1e3 * train_s / done if done else 0.0,
        final_loss=last_loss,
        best_iteration=loop["best_iteration"],
        best_metrics=loop["best_metrics"],
        final_metrics=final_metrics,
        vlm_seconds=env.joint.seconds if env.joint is not None else 0.0,
        vlm_decisions=env.joint.decisions if env.joint is not None else 0,
    )


def _write_eval(out, model, opt, cfg, latents, it, loop, best, mean_loss, metrics) -> None:
    """One evaluation's files: best.safetensors if `best`, a metrics.jsonl line, the curve, then the checkpoint."""
    if best:
        save_weights(out / BEST, model, cfg, latents, it)
    line = json.dumps({"iteration": it, "loss": mean_loss, "splits": metrics}) + "\n"
    atomic_write_bytes(out / METRICS_FILE, (out / METRICS_FILE).read_bytes() + line.encode())
    write_curve(out)
    # last: a kill before this leaves the previous training state, and resume drops the line above
    save_checkpoint(out, model, opt, cfg, latents, it, {k: v for k, v in loop.items() if k != "iteration"})
