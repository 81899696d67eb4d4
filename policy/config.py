"""`TrainConfig`: every knob of BC + DAgger training, frozen, validated, saved as JSON into every run.

Defaults are the official NavGPT-2 / DUET R2R values (`manifests/train_official.json`); the demo preset
(`manifests/train_demo.json`) trades them for a run of a few minutes on 2 CPU cores.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.common.errors import InputError, check_bool, check_int, check_number
from pipeline.common.jsonio import read_json
from pipeline.common.precision import bf16_is_fast
from policy.env import EXPERT_COSTS
from policy.model import PolicyConfig

MODES = ("bc+dagger", "bc")
LR_SCHEDULES = ("constant", "cosine")
DAGGER_FEEDBACKS = ("sample", "expl_sample")
WHERE = "train config"  # what an InputError names; `from_json` re-names it after the preset file


@dataclass(frozen=True)
class TrainConfig:
    iterations: int = 200_000  # optimizer iterations (official: 200k)
    batch_size: int = 2  # episodes per rollout (official: 2)
    lr: float = 1e-5  # AdamW learning rate (official: 1e-5)
    # "constant" (official) or "cosine": `lr` up to iteration `lr_decay_start`, then half a cosine down to
    # `lr_final` at the last iteration, one run in place of a chain of `init_from` runs at falling learning rates
    # (each of which restarts AdamW's moments); see `lr_at`
    lr_schedule: str = "constant"
    lr_decay_start: int = 0
    lr_final: float = 0.0
    weight_decay: float = 0.01  # AdamW weight decay (official: 0.01)
    grad_clip: float = 40.0  # max global grad norm (official: 40)
    bc_weight: float = 0.2  # lambda in lambda * L_BC + L_DAgger (official ml_weight 0.2)
    mode: str = "bc+dagger"  # "bc+dagger" | "bc" (teacher forcing only, for the ablation)
    bc_warmup: int = 0  # first iterations trained with BC only before `mode` applies (0 = official: none)
    # proxy-task pre-training before everything else (0 = official: none): single-step action prediction along
    # the expert path (DUET's SAP = teacher-forced BC) with every location/position feature zeroed, so the only
    # way to the expert's node is to match the instruction to the views; see README "Proxy-task pre-training"
    sap_warmup: int = 0
    # after it: the probability that an episode's loss pass sees no location features (0 = official: never), so the
    # policy keeps the view grounding the warm-up taught instead of trading it for the location features
    geometry_dropout: float = 0.0
    # evaluate (and pick best.safetensors, and default `navgpt2 evaluate`) with the geometry ensemble: each greedy
    # decision acts on the mean log-probability of the policy with and without its location features
    # (`policy.rollout.rollout`); for a policy trained with geometry_dropout, which can act either way
    geometry_ensemble: bool = False
    official_loss: bool = False  # True: the loss is only L_DAgger, as the official code (assigns, not adds)
    # DAgger rollout (DUET `--expl_sample`): "sample" = sample from the policy, stop at the goal (official
    # default); "expl_sample" = greedy, a uniformly random action with probability 1 - expl_max_ratio, and the
    # episode ends on the predicted STOP (the test-time state distribution, wrong stops included)
    dagger_feedback: str = "sample"
    expl_max_ratio: float = 0.6  # DUET default: explore on 40% of the decisions
    # beta of DAgger as Ross et al. (2011) define it: the DAgger rollout takes the expert's action at each decision
    # with this probability and the policy's otherwise (0 = official: the policy's always), so its states stay
    # nearer the path; the labels are the expert's at every decision either way
    expert_mix: float = 0.0
    # the DAgger labels' cost d(cur, v) + d(v, goal): "full" = DUET, both terms on the full graph;
    # "walked" = d(cur, v) on the partial graph, what the agent walks to reach v (our deviation, see
    # `policy.env.expert_action`); identical labels on the ground-truth path, so it changes only DAgger's
    # (measured on the demo: 3-4% of them, and no gain; docs/experiments.md, the "walked" expert)
    expert_cost: str = "full"
    max_steps: int = 15  # decisions per episode (max_action_len)
    eval_every: int = 2_500  # iterations between evaluations + checkpoints (official: 2500)
    eval_splits: tuple[str, ...] = ("val_seen", "val_unseen")  # splits evaluated greedily at each eval
    eval_limit: int = 0  # episodes per eval split (0 = all)
    eval_batch_size: int = 16  # episodes per greedy evaluation rollout
    best_split: str = "val_unseen"  # split whose `best_metric` picks best.safetensors
    best_metric: str = "SPL"  # metric (higher is better) that picks best.safetensors
    train_split: str = "train"  # annotation split trained on
    train_fraction: float = 1.0  # fraction of train episodes kept (paper's data-efficiency table), by seed
    aug_path: str | None = None  # augmentation file (PREVALENT format), mixed 1:1 with train batches
    init_from: str | None = None  # policy checkpoint whose weights start the run (fine-tuning, e.g. DAgger after BC)
    blind: bool = False  # zero every view latent, train and eval (the "blind" baseline)
    seed: int = 0  # seeds weights, episode order, dropout and sampling
    # bf16 autocast for matmuls (fp32 master weights); default: where bf16 is native (AMX-BF16: ~7x faster than
    # fp32; emulated on plain AVX-512 it is ~3x slower), see pipeline.common.precision; the saved config keeps it
    bf16: bool = field(default_factory=bf16_is_fast)
    threads: int = 0  # torch threads (0 = OMP_NUM_THREADS if set, else every core this process may run on)
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # the graph policy's architecture

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "max_steps", "eval_every", "eval_batch_size"):
            check_int(getattr(self, name), WHERE, name, 1)
        for name in ("eval_limit", "threads", "seed", "bc_warmup", "sap_warmup", "lr_decay_start"):
            check_int(getattr(self, name), WHERE, name, 0)
        for name in ("official_loss", "geometry_ensemble", "blind", "bf16"):
            check_bool(getattr(self, name), WHERE, name)
        for name in ("lr", "grad_clip"):
            check_number(getattr(self, name), WHERE, name, "a positive number", low_open=True)
        for name in ("weight_decay", "bc_weight", "lr_final"):
            check_number(getattr(self, name), WHERE, name, "a non-negative number")
        if self.lr_schedule not in LR_SCHEDULES:
            raise InputError(
                WHERE, f"expected one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}", field="lr_schedule"
            )
        if self.lr_schedule == "cosine":
            if self.lr_final > self.lr:
                raise InputError(
                    WHERE,
                    f"expected at most lr ({self.lr:g}) for a decaying schedule, got {self.lr_final!r}",
                    field="lr_final",
                )
            if self.lr_decay_start >= self.iterations:
                raise InputError(
                    WHERE,
                    f"expected fewer than iterations ({self.iterations}) so the cosine has iterations to decay over, got {self.lr_decay_start!r}",
                    field="lr_decay_start",
                )
        if self.mode not in MODES:
            raise InputError(WHERE, f"expected one of {', '.join(MODES)}, got {self.mode!r}", field="mode")
        if self.dagger_feedback not in DAGGER_FEEDBACKS:
            raise InputError(
                WHERE,
                f"expected one of {', '.join(DAGGER_FEEDBACKS)}, got {self.dagger_feedback!r}",
                field="dagger_feedback",
            )
        if self.expert_cost not in EXPERT_COSTS:
            raise InputError(
                WHERE, f"expected one of {', '.join(EXPERT_COSTS)}, got {self.expert_cost!r}", field="expert_cost"
            )
        check_number(self.expl_max_ratio, WHERE, "expl_max_ratio", "a number in [0, 1]", 0.0, 1.0)
        check_number(self.expert_mix, WHERE, "expert_mix", "a probability in [0, 1]", 0.0, 1.0)
        check_number(
            self.geometry_dropout, WHERE, "geometry_dropout", "a probability in [0, 1)", 0.0, 1.0, high_open=True
        )
        check_number(self.train_fraction, WHERE, "train_fraction", "a fraction in (0, 1]", 0.0, 1.0, low_open=True)
        if self.best_split not in self.eval_splits:
            raise InputError(
                WHERE, f"{self.best_split!r} is not one of eval_splits {list(self.eval_splits)}", field="best_split"
            )
        if self.official_loss and self.mode != "bc+dagger":
            raise InputError(
                WHERE, "official_loss=True keeps only the DAgger term; it needs mode 'bc+dagger'", field="official_loss"
            )
        if self.blind and self.sap_warmup:
            # measured: with no views and no geometry every ghost node's input is the same, the policy learns one
            # constant logit and its head's ReLUs die; BC afterwards never moved it (loss 10.1 -> 10.1, SR 5%)
            raise InputError(
                WHERE,
                "sap_warmup needs view latents: a blind policy with its geometry masked sees no input (it collapses to constant logits); use sap_warmup 0 for the blind control",
                field="sap_warmup",
            )
        if not isinstance(self.policy, PolicyConfig):
            raise InputError(WHERE, f"expected a PolicyConfig, got {type(self.policy).__name__}", field="policy")

    def lr_at(self, iteration: int) -> float:
        """Learning rate of 1-based `iteration` under `lr_schedule` (pure: resume needs no scheduler state).

        Cosine annealing (Loshchilov & Hutter, SGDR, without restarts), held at `lr` until `lr_decay_start`:
        lr_final + (lr - lr_final) * (1 + cos(pi * t)) / 2, t = (iteration - lr_decay_start) / (iterations -
        lr_decay_start), so the last iteration runs at exactly `lr_final`.
        """
        if self.lr_schedule == "constant" or iteration <= self.lr_decay_start:
            return self.lr
        t = min(1.0, (iteration - self.lr_decay_start) / (self.iterations - self.lr_decay_start))
        return self.lr_final + (self.lr - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * t))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["eval_splits"] = list(self.eval_splits)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = WHERE) -> TrainConfig:
        """Inverse of `to_dict`; an unknown key raises (no silently dropped typos)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(source, f"unknown field(s) {unknown}; known: {sorted(known)}")
        data = dict(data)
        if "eval_splits" in data:
            data["eval_splits"] = tuple(data["eval_splits"])
        if isinstance(data.get("policy"), dict):
            try:
                data["policy"] = PolicyConfig.from_dict(data["policy"])
            except (ValueError, TypeError) as e:
                raise InputError(source, str(e), field="policy") from None
        try:
            return cls(**data)
        except TypeError as e:
            raise InputError(source, str(e)) from None
        except InputError as e:  # __post_init__ names WHERE; name the file it came from instead
            if e.path != WHERE:  # another input (e.g. the NAVGPT2_BF16 of a default): keep its name
                raise
            raise InputError(source, e.what, record=e.record, field=e.field) from None

    @classmethod
    def from_json(cls, path: str | Path, **overrides: Any) -> TrainConfig:
        """A JSON preset (e.g. manifests/train_demo.json) with keyword overrides on top (None = keep)."""
        data = read_json(path)
        if not isinstance(data, dict):
            raise InputError(path, "expected a JSON object of TrainConfig fields")
        return cls.from_dict(data, str(path)).replace(**overrides)

    def replace(self, **overrides: Any) -> TrainConfig:
        """A copy with the given fields changed; None values are ignored; `policy` may be a dict of fields."""
        changes = {k: v for k, v in overrides.items() if v is not None}
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise InputError(WHERE, f"unknown field(s) {unknown}; known: {sorted(known)}")
        if isinstance(changes.get("policy"), dict):
            try:
                changes["policy"] = dataclasses.replace(self.policy, **changes["policy"])
            except (ValueError, TypeError) as e:
                raise InputError(WHERE, str(e), field="policy") from None
        if "eval_splits" in changes:
            changes["eval_splits"] = tuple(changes["eval_splits"])
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)
