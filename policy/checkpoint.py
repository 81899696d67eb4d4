"""Policy checkpoints: safetensors weights that carry their own configs and the identity of their latent store.

Files of a run directory:
    last.safetensors   weights (fp32) + metadata: train/policy config, store identity, d_model, iteration
    last.opt.pt        training state: weights, optimizer, RNG and loop state (for a bit-identical `resume`);
                       read with `torch.load(weights_only=True)`, so it can hold no pickled objects
    best.safetensors   weights with the best `best_metric` on `best_split`
    config.json        the same configs and store identity, readable without torch
Every write is atomic (temp file + os.replace), so a crash leaves the previous checkpoint intact. A resume starts
from last.opt.pt alone (it carries its own copy of the weights), so a kill between the two writes of
`save_checkpoint` leaves a resumable pair: the run continues from the older, complete training state.

A checkpoint is refused (InputError naming the file and field) against a store with another identity hash
(backbone, prompts, dtype, image source, schema) or another latent width.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from pipeline.common import numerics
from pipeline.common.config import to_dict
from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes, check_input_file
from pipeline.store.latents import LatentStore
from policy.config import TrainConfig, saved_train_config
from policy.variants import Policy, build_policy

FORMAT = "navgpt2-policy/1"
LAST, BEST, OPT, CONFIG = "last.safetensors", "best.safetensors", "last.opt.pt", "config.json"
CARRIED = "carried/"  # prefix of tensors a checkpoint carries but no policy loads (see `save_weights`)


@dataclass(frozen=True)
class CheckpointMeta:
    train: TrainConfig
    store_identity: str
    d_model: int
    iteration: int
    numerics: dict = field(default_factory=dict)  # `pipeline.common.numerics.record()` of the run ({} if older)
    official: dict = field(default_factory=dict)  # import-official: source, epoch, heads, key order ({} if trained)


def _metadata(cfg: TrainConfig, store: LatentStore, iteration: int, official: dict | None = None) -> dict[str, str]:
    """One metadata key holding sorted JSON: safetensors writes several keys in a random order, which would make
    equal checkpoints differ in bytes."""
    meta = {
        "format": FORMAT,
        "train_config": to_dict(cfg),
        "store_identity": store.identity,
        "d_model": store.d_model,
        "iteration": iteration,
        "numerics": numerics.record(),
        **({"official": official} if official else {}),
    }
    return {"navgpt2": json.dumps(meta, sort_keys=True)}


def save_weights(
    path: Path,
    model: Policy,
    cfg: TrainConfig,
    store: LatentStore,
    iteration: int,
    carried: dict[str, torch.Tensor] | None = None,
    official: dict | None = None,
) -> None:
    """The model's weights, plus `carried` tensors saved under `CARRIED` + name that no model reads (an imported
    official checkpoint's never-read keys, kept for export-official)."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors |= {CARRIED + k: v.detach().contiguous() for k, v in (carried or {}).items()}
    atomic_write_bytes(path, st_save(tensors, metadata=_metadata(cfg, store, iteration, official)))


def save_checkpoint(
    run_dir: Path,
    model: Policy,
    opt: torch.optim.Optimizer,
    cfg: TrainConfig,
    store: LatentStore,
    iteration: int,
    loop_state: dict[str, Any],
) -> None:
    """last.safetensors, then last.opt.pt (weights, optimizer, RNG, `loop_state`): the training state is
    complete in the second file alone, so resume never depends on the two writes both having happened. Every
    tensor is saved from a CPU copy (a CUDA run's files load on a machine without a GPU); a CUDA run also keeps
    the GPU's RNG state (its dropout masks)."""
    save_weights(run_dir / LAST, model, cfg, store, iteration)
    buf = io.BytesIO()
    model_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    state = {
        "iteration": iteration,
        "model": model_state,
        "optimizer": _on_cpu(opt.state_dict()),
        "torch_rng": torch.get_rng_state(),
        "loop": loop_state,
    }
    if next(model.parameters()).is_cuda:
        state["cuda_rng"] = torch.cuda.get_rng_state()
    torch.save(state, buf)
    atomic_write_bytes(run_dir / OPT, buf.getvalue())


def _on_cpu(x: Any) -> Any:
    """`x` (an optimizer state dict: nested dicts and lists) with every tensor on the CPU (the same object there)."""
    if isinstance(x, torch.Tensor):
        return x.cpu()
    if isinstance(x, dict):
        return {k: _on_cpu(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_on_cpu(v) for v in x]
    return x


def write_config(run_dir: Path, cfg: TrainConfig, store: LatentStore) -> None:
    from pipeline.common.jsonio import atomic_write_json

    atomic_write_json(
        run_dir / CONFIG,
        {
            "format": FORMAT,
            "train": to_dict(cfg),
            "store": str(store.path),
            "store_identity": store.identity,
            "d_model": store.d_model,
            "numerics": numerics.record(),
        },
    )


def read_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], CheckpointMeta]:
    path = Path(path)
    if not path.exists():
        raise InputError(path, "checkpoint not found")
    check_input_file(path, "a safetensors checkpoint")
    raw = path.read_bytes()
    try:
        tensors = st_load(raw)
        header_len = int.from_bytes(raw[:8], "little")
        meta = json.loads((json.loads(raw[8 : 8 + header_len]).get("__metadata__") or {}).get("navgpt2", "{}"))
    except (SafetensorError, ValueError, AttributeError) as e:
        raise InputError(path, f"not a safetensors checkpoint ({e})") from None
    if meta.get("format") != FORMAT:
        raise InputError(path, f"expected a {FORMAT} checkpoint, got {meta.get('format')!r}", field="format")
    try:
        cfg = saved_train_config(meta["train_config"], path)
        numbers = meta.get("numerics", {})
        official = meta.get("official", {})
        info = CheckpointMeta(
            cfg, meta["store_identity"], int(meta["d_model"]), int(meta["iteration"]), numbers, official
        )
    except (KeyError, ValueError) as e:
        raise InputError(path, f"checkpoint metadata is incomplete ({e})", field="__metadata__") from None
    return tensors, info


def check_store(path: str | Path, meta: CheckpointMeta, store: LatentStore) -> None:
    """Refuse a store the policy was not trained on."""
    if meta.d_model != store.d_model:
        raise InputError(
            path,
            f"trained on {meta.d_model}-wide latents, store {store.path} holds {store.d_model}-wide ones",
            field="d_model",
        )
    if meta.store_identity != store.identity:
        raise InputError(
            path,
            f"trained on a store with identity {meta.store_identity}, store {store.path} has {store.identity} "
            "(another backbone, prompts, dtype or image source)",
            field="store_identity",
        )


def load_policy(path: str | Path, store: LatentStore) -> tuple[Policy, CheckpointMeta]:
    """The policy of a checkpoint, checked against `store`, in eval mode."""
    tensors, meta = read_weights(path)
    check_store(path, meta, store)
    model = build_policy(meta.train.policy, meta.d_model)
    model.load_state_dict(policy_tensors(tensors))
    return model.eval(), meta


def policy_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A checkpoint's tensors less the `CARRIED` ones: what `load_state_dict` takes."""
    return {k: v for k, v in tensors.items() if not k.startswith(CARRIED)}


TRAINING_STATE_KEYS = ("iteration", "optimizer", "torch_rng", "loop")


def load_training_state(run_dir: Path) -> dict[str, Any]:
    """last.opt.pt, unpickled with `weights_only=True` (tensors, dicts, lists, numbers only: no arbitrary objects);
    anything else, a truncated file or a missing key is an InputError naming the file."""
    path = run_dir / OPT
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise InputError(path, "no optimizer state to resume from; start without resume") from None
    except Exception as e:  # UnpicklingError (a non-allowlisted object), RuntimeError / EOFError (truncated zip)
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise InputError(
            path,
            f"not a navgpt2 training state ({type(e).__name__}: {first[:200]}); "
            "delete it and the run's last.safetensors to start over",
        ) from None
    missing = [k for k in TRAINING_STATE_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise InputError(path, f"training state is missing {', '.join(missing)}")
    return state


__all__ = ["CheckpointMeta", "check_store", "load_policy", "policy_tensors", "read_weights", "save_checkpoint"]
