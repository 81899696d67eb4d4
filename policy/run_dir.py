"""A training run directory: its metrics log, learning curve, resume and warm start.

Files besides the checkpoints (`policy.checkpoint`): metrics.jsonl (one JSON line per evaluation: iteration,
mean loss, metrics per split) and learning_curve.png, both rewritten atomically. A run holds the directory's
writer lock (`_lock.json`, the store's `pipeline.store.lock`) from before it first writes until it exits: a
second run on the same directory refuses with one line naming the holder; a dead holder's lock is taken over.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from contextlib import ExitStack
from pathlib import Path

import torch

from pipeline.common import numerics
from pipeline.common.config import to_dict
from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.store.latents import LatentStore
from pipeline.store.lock import LOCK_FILE, store_lock
from policy.checkpoint import LAST, OPT, check_store, load_training_state, policy_tensors, read_weights
from policy.config import TrainConfig
from policy.model import GASAPolicy
from policy.run_history import METRICS_FILE

CURVE_FILE = "learning_curve.png"


def write_curve(run_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in (run_dir / METRICS_FILE).read_text().splitlines() if line.strip()]
    if not rows:
        return
    its = [r["iteration"] for r in rows]
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(10, 4))
    ax_loss.plot(its, [r["loss"] for r in rows], marker="o")
    ax_loss.set(xlabel="iteration", ylabel="training loss", title="loss")
    for split in rows[0]["splits"]:
        for key, style in (("SR", "-"), ("SPL", "--")):
            ax_val.plot(its, [r["splits"][split][key] for r in rows], style, marker="o", label=f"{split} {key}")
    ax_val.set(xlabel="iteration", ylabel="%", title="validation")
    ax_val.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(run_dir / CURVE_FILE, buf.getvalue())


def resume_run(
    run_dir: Path, cfg: TrainConfig, latents: LatentStore, model: GASAPolicy, opt: torch.optim.Optimizer
) -> dict:
    """Continue from last.opt.pt (weights, optimizer, RNG, loop); metrics lines after its iteration are dropped."""
    tensors, meta = read_weights(run_dir / LAST)
    check_store(run_dir / LAST, meta, latents)
    trained, now = meta.numerics.get("mode"), numerics.mode()
    if trained is not None and trained != now:  # another mode would continue the run with other bits
        raise InputError(
            run_dir / LAST, f"was trained under {numerics.ENV}={trained}; resume it under the same (now {now})"
        )
    if dataclasses.replace(meta.train, iterations=cfg.iterations) != cfg:
        saved = to_dict(meta.train)
        diff = sorted(k for k, v in to_dict(cfg).items() if saved[k] != v and k != "iterations")
        raise InputError(
            run_dir / LAST,
            f"was trained with other settings ({', '.join(diff)}); resume with the same config (only iterations may grow)",
            field="train_config",
        )
    if cfg.lr_schedule == "cosine" and meta.train.iterations != cfg.iterations:
        # the cosine's horizon is the run's length: a longer run would jump back up to a rate already annealed past
        raise InputError(
            run_dir / LAST,
            f"anneals its learning rate over {meta.train.iterations} iterations; resume it with the same iterations, or start a new run with init_from",
            field="iterations",
        )
    state = load_training_state(run_dir)
    it = state["iteration"]
    if it > cfg.iterations:  # the loop would run nothing and report a loss of NaN over "1 iterations"
        raise InputError(
            run_dir / LAST, f"has done {it} iterations; resume with iterations >= {it}", field="iterations"
        )
    if "model" not in state and it != meta.iteration:  # a training state written before it carried the weights
        raise InputError(
            run_dir, f"last.safetensors (iteration {meta.iteration}) and its optimizer state (iteration {it}) disagree"
        )
    try:
        model.load_state_dict(state.get("model", tensors))
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and next(model.parameters()).is_cuda:
            torch.cuda.set_rng_state(state["cuda_rng"])
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        raise InputError(
            run_dir / OPT, f"does not fit this policy ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from None
    metrics = run_dir / METRICS_FILE
    if metrics.exists():
        keep = [ln for ln in metrics.read_text().splitlines() if ln.strip() and json.loads(ln)["iteration"] <= it]
        atomic_write_bytes(metrics, "".join(ln + "\n" for ln in keep).encode())
    return {**state["loop"], "iteration": it}


def init_weights(model: GASAPolicy, cfg: TrainConfig, latents: LatentStore) -> None:
    """Start from another run's weights (optimizer state fresh): same store and architecture, or one clear line."""
    path = Path(cfg.init_from)
    tensors, meta = read_weights(path)
    check_store(path, meta, latents)
    mine, theirs = dataclasses.asdict(cfg.policy), dataclasses.asdict(meta.train.policy)
    diff = sorted(k for k, v in mine.items() if theirs[k] != v and k not in ("dropout", "feat_dropout", "attention"))
    if diff:
        raise InputError(
            path, f"has another policy architecture ({', '.join(diff)}); init_from needs the same one", field="policy"
        )
    model.load_state_dict(policy_tensors(tensors))


def _lock_run(out: Path, held: ExitStack) -> None:
    """Hold `out`'s writer lock until `held` closes; a live holder is the one-line InputError naming it."""
    try:
        held.enter_context(store_lock(out))
    except InputError:
        try:
            h = json.loads((out / LOCK_FILE).read_text())
        except (OSError, ValueError):
            h = {}
        h = h if isinstance(h, dict) else {}
        raise InputError(
            out,
            f"another train-policy run holds this run directory (pid {h.get('pid', '?')} on host "
            f"{h.get('host', '?')}, lock file {LOCK_FILE}); wait for it to finish or choose another --out",
        ) from None


def _refuse_finished(out: Path, resume: bool) -> None:
    if not resume and ((out / LAST).exists() or (out / OPT).exists()):
        raise InputError(out, "already holds a training run; pass resume=True to continue it or choose a new directory")


def open_run(
    out: Path,
    cfg: TrainConfig,
    latents: LatentStore,
    model: GASAPolicy,
    opt: torch.optim.Optimizer,
    resume: bool,
    held: ExitStack,
    inputs: tuple[str | Path, ...] = (),
) -> dict:
    """The loop state a run starts from, with `out` locked until `held` closes: `resume_run` from out/last.* when
    `resume` and a training state is there, else a fresh run (optionally `init_from`) in a new, empty or
    unfinished run directory; a directory holding a finished run without `resume`, one held by a live run, a
    non-empty directory that is no run's (no metrics.jsonl) and one overlapping `inputs` are refused."""
    if resume and (out / OPT).exists():
        _lock_run(out, held)
        loop = resume_run(out, cfg, latents, model, opt)
        for stale in out.glob(".*.tmp"):  # temp files of `atomic_write_bytes` in a process that was killed
            stale.unlink(missing_ok=True)
        return loop
    # with resume=True and no training state yet (killed before the first checkpoint): start over
    _refuse_finished(out, resume)
    if cfg.init_from:
        init_weights(model, cfg, latents)
    new_run_dir(out, latents, held, resume, inputs)
    return {"iteration": 0, "best": -math.inf, "best_iteration": 0, "best_metrics": {}, "loss_sum": 0.0, "loss_n": 0}


def new_run_dir(
    out: Path, latents: LatentStore, held: ExitStack, resume: bool = False, inputs: tuple[str | Path, ...] = ()
) -> None:
    """Create `out` for a fresh run, lock it until `held` closes, and start its metrics log; refuse one inside the
    store (the store's files must never change), one overlapping `inputs` (a data dir), a non-empty directory
    that no run made (its config.json or metrics.jsonl would be overwritten), or one that holds a finished run
    (checked again under the lock)."""
    from pipeline.vlm.backbone_dir import check_out_dir

    o, s = out.resolve(), latents.path.resolve()
    if o == s or s in o.parents:
        raise InputError(out, f"is inside the latent store {latents.path}; choose a run directory outside it")
    only_lock = out.is_dir() and {p.name for p in out.iterdir()} == {LOCK_FILE}  # killed before its first write
    check_out_dir(out, LOCK_FILE if only_lock else METRICS_FILE, inputs)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out, f"cannot write the run directory ({e.strerror or e})") from None
    _lock_run(out, held)
    _refuse_finished(out, resume)
    try:
        (out / METRICS_FILE).write_text("")
    except OSError as e:
        raise InputError(out, f"cannot write the run directory ({e.strerror or e})") from None
