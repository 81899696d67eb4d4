"""`PolicyConfig` and `TrainConfig`: the graph policy's architecture and every knob of BC + DAgger training.

Defaults are the official NavGPT-2 / DUET R2R values (`manifests/train_official.json` is an empty diff); the
presets in `manifests/train_*.json` are diffs over them (`pipeline.common.config`). docs/training.md lists
every field from the comments below (`tools/config_docs.py`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.common.config import build, load
from pipeline.common.device import DEVICES
from pipeline.common.errors import InputError, check_bool, check_int, check_number
from pipeline.common.precision import bf16_is_fast

BEST_METRICS = ("SR", "OSR", "SPL", "nDTW", "sDTW", "CLS")  # of pipeline.r2r.metrics.METRIC_KEYS: higher is better

MODES = ("bc+dagger", "bc")
LR_SCHEDULES = ("constant", "cosine")
DAGGER_FEEDBACKS = ("sample", "expl_sample")
DAGGER_LOSSES = ("inline", "replay")
LATENTS = ("decoupled", "joint")  # what the policy reads: the store, or the joint prompt online (policy.joint)
ABLATIONS = ("full", "no-policy")
ATTENTION_KERNELS = ("math", "sdpa")
VARIANTS = ("navgpt2", "official")
WHERE = "train config"  # what an InputError names; `pipeline.common.config.load` names the file or --set
POLICY = "policy config"


@dataclass(frozen=True)
class PolicyConfig:
    # "navgpt2" (`policy.model`, our documented deviations) | "official" (`policy.official_model`: the official
    # NavGPT-2 network's function and checkpoint key names; ablation "full", match_bins 0, attention "math")
    variant: str = "navgpt2"
    hidden: int = 768  # policy width H (BERT-base, as DUET / NavGPT-2)
    heads: int = 12  # attention heads; must divide hidden
    pano_layers: int = 2  # pre-LN transformer layers over the current candidates (num_pano_layers)
    graph_layers: int = 4  # cross-modal GASA layers (num_x_layers)
    ffn: int = 3072  # feed-forward width (intermediate_size)
    dropout: float = 0.1  # hidden and attention-probability dropout (hidden_dropout_prob)
    feat_dropout: float = 0.4  # dropout on the view latents in training (DUET `--feat_dropout 0.4`, `drop_env`)
    step_table: int = 100  # rows of the node step embedding (NavGPT-2 nn.Embedding(100, H))
    n_query: int = 32  # latent tokens per view (Q-former queries), merged by a learned 1x1 Conv1d
    ablation: str = "full"  # "full" | "no-policy": Table 5 "w/o policy model" (NavGPT-2 single_action_head)
    dynamic_fusion: bool = False  # DUET local branch + learned global/local fusion (the official XL log used it)
    attention: str = "math"  # attention kernel: "math" (explicit softmax) | "sdpa"
    match_bins: int = 0  # > 0: add `policy.match` features with this many instruction bins (0 = paper)
    match_only: bool = False  # the views enter through the match features alone (no learned view-latent embedding)
    match_window: int = 1  # > 1: match views to means of this many instruction tokens (`phrase_means`)

    def __post_init__(self) -> None:
        for name in ("hidden", "heads", "graph_layers", "ffn", "step_table", "n_query", "match_window"):
            check_int(getattr(self, name), POLICY, name, 1)
        for name in ("pano_layers", "match_bins"):
            check_int(getattr(self, name), POLICY, name, 0)
        if self.hidden % self.heads:
            raise InputError(POLICY, f"hidden={self.hidden} is not a multiple of heads={self.heads}", field="heads")
        for name in ("dropout", "feat_dropout"):
            check_number(getattr(self, name), POLICY, name, "a probability in [0, 1)", 0.0, 1.0, high_open=True)
        for name, allowed in (("variant", VARIANTS), ("ablation", ABLATIONS), ("attention", ATTENTION_KERNELS)):
            if getattr(self, name) not in allowed:
                raise InputError(
                    POLICY, f"expected one of {', '.join(allowed)}, got {getattr(self, name)!r}", field=name
                )
        for name in ("match_only", "dynamic_fusion"):
            check_bool(getattr(self, name), POLICY, name)
        if self.match_only and not self.match_bins:
            raise InputError(POLICY, "match_only=true needs match_bins > 0 (the features it keeps)", field="match_only")
        if self.match_window > 1 and not self.match_bins:
            raise InputError(POLICY, f"match_window={self.match_window} needs match_bins > 0", field="match_window")
        if self.dynamic_fusion and self.ablation == "no-policy":
            raise InputError(
                POLICY,
                "dynamic_fusion=true needs ablation 'full' (the local branch cross-attends)",
                field="dynamic_fusion",
            )

        if self.variant == "official" and (self.ablation, self.match_bins, self.attention) != ("full", 0, "math"):
            raise InputError(
                POLICY,
                "variant 'official' needs ablation 'full', match_bins 0 and attention 'math', got "
                f"{self.ablation!r}, {self.match_bins}, {self.attention!r}",
                field="variant",
            )

    @property
    def cross_attention(self) -> bool:
        """False for "no-policy": NavGPT-2 sets global_cross_attn=False with single_action_head."""
        return self.ablation == "full"

    @property
    def n_graph_layers(self) -> int:
        """ "no-policy" runs one GASA + FFN layer (NavGPT-2 single_action_head sets num_x_layers=1)."""
        return self.graph_layers if self.cross_attention else 1

    @property
    def n_pano_layers(self) -> int:
        """ "no-policy" has no panorama transformer (single_action_head sets num_pano_layers=0)."""
        return self.pano_layers if self.cross_attention else 0

    @property
    def n_instruction_layers(self) -> int:
        """Cross-attention layers fed by `InstructionMemory`: the global layers, then the local ones."""
        if not self.cross_attention:
            return 0
        return self.n_graph_layers * (2 if self.dynamic_fusion else 1)


@dataclass(frozen=True)
class TrainConfig:
    iterations: int = 200_000  # optimizer iterations (official: 200k)
    batch_size: int = 2  # episodes per rollout (official: 2)
    lr: float = 1e-5  # AdamW learning rate (official: 1e-5)
    # "constant" (official) or "cosine": `lr` up to iteration `lr_decay_start`, then half a cosine down to
    # `lr_final` at the last iteration, one run in place of a chain of `init_from` runs at falling learning rates
    # (each of which restarts AdamW's moments); see `lr_at`
    lr_schedule: str = "constant"
    lr_decay_start: int = 0  # cosine: the last iteration at `lr` before the decay
    lr_final: float = 0.0  # cosine: the learning rate of the last iteration
    weight_decay: float = 0.01  # AdamW weight decay (official: 0.01)
    grad_clip: float = 40.0  # max global grad norm (official: 40)
    bc_weight: float = 0.2  # lambda in lambda * L_BC + L_DAgger (official ml_weight 0.2)
    mode: str = "bc+dagger"  # "bc+dagger" | "bc" (teacher forcing only, for the ablation)
    bc_warmup: int = 0  # first iterations trained with BC only before `mode` applies (0 = official: none)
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
    # how the DAgger rollout's loss is computed: "replay" = its log replayed in batched chunks of bounded memory
    # (`policy.iteration.loss_chunks`), GEMMs as tall as all its decisions; "inline" = from the forwards that chose its
    # actions, kept for backward (the official code's way: one forward less per decision, memory grows with the
    # rollout). On a 2-core AVX2 CPU inline is x1.25 faster at batch 8 and x0.85 at the official batch 2
    dagger_loss: str = "replay"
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
    # "decoupled": the store's latents (views and instructions encoded apart, once); "joint": the paper's joint
    # prompt re-encoded by the frozen LLM at every decision (policy.joint; slower, needs the store's image source)
    latents: str = "decoupled"
    seed: int = 0  # seeds weights, episode order, dropout and sampling
    # bf16 autocast for matmuls (fp32 master weights); default: where bf16 is native (AMX-BF16: ~7x faster than
    # fp32; emulated on plain AVX-512 it is ~3x slower), see pipeline.common.precision; the saved config keeps it
    bf16: bool = field(default_factory=bf16_is_fast)
    # "cpu" | "cuda": where the policy trains and is evaluated during training (weights, batches, autocast); the
    # actions are sampled on the CPU either way; on cuda set bf16=true (the default reads the CPU's flags)
    device: str = "cpu"
    threads: int = 0  # torch threads (0 = OMP_NUM_THREADS if set, else every core this process may run on)
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # the graph policy's architecture

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "max_steps", "eval_every", "eval_batch_size"):
            check_int(getattr(self, name), WHERE, name, 1)
        for name in ("eval_limit", "threads", "seed", "bc_warmup", "lr_decay_start"):
            check_int(getattr(self, name), WHERE, name, 0)
        for name in ("official_loss", "blind", "bf16"):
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
        if self.device not in DEVICES:  # a missing GPU is refused by train_policy: a cuda run still loads on a CPU
            raise InputError(WHERE, f"expected one of {', '.join(DEVICES)}, got {self.device!r}", field="device")
        if self.latents not in LATENTS:
            raise InputError(WHERE, f"expected one of {', '.join(LATENTS)}, got {self.latents!r}", field="latents")
        if self.mode not in MODES:
            raise InputError(WHERE, f"expected one of {', '.join(MODES)}, got {self.mode!r}", field="mode")
        if self.dagger_feedback not in DAGGER_FEEDBACKS:
            raise InputError(
                WHERE,
                f"expected one of {', '.join(DAGGER_FEEDBACKS)}, got {self.dagger_feedback!r}",
                field="dagger_feedback",
            )
        if self.dagger_loss not in DAGGER_LOSSES:
            raise InputError(
                WHERE, f"expected one of {', '.join(DAGGER_LOSSES)}, got {self.dagger_loss!r}", field="dagger_loss"
            )
        check_number(self.expl_max_ratio, WHERE, "expl_max_ratio", "a number in [0, 1]", 0.0, 1.0)
        check_number(self.expert_mix, WHERE, "expert_mix", "a probability in [0, 1]", 0.0, 1.0)
        check_number(self.train_fraction, WHERE, "train_fraction", "a fraction in (0, 1]", 0.0, 1.0, low_open=True)
        if self.policy.step_table <= self.max_steps:  # a node's step id runs to max_steps
            raise InputError(
                WHERE,
                f"policy.step_table={self.policy.step_table} must exceed max_steps={self.max_steps} "
                "(one row per step id)",
                field="policy.step_table",
            )
        if self.best_metric not in BEST_METRICS:  # it used to fail at the first evaluation, after training
            raise InputError(
                WHERE,
                f"expected one of {', '.join(BEST_METRICS)} (higher is better), got {self.best_metric!r}",
                field="best_metric",
            )
        repeated = next((x for k, x in enumerate(self.eval_splits) if x in self.eval_splits[:k]), None)
        if repeated is not None:  # it would be evaluated twice and its metrics logged under one key
            raise InputError(WHERE, f"split {repeated!r} is given twice", field="eval_splits")
        if self.best_split not in self.eval_splits:
            raise InputError(
                WHERE, f"{self.best_split!r} is not one of eval_splits {list(self.eval_splits)}", field="best_split"
            )
        if self.official_loss and self.mode != "bc+dagger":
            raise InputError(
                WHERE, "official_loss=True keeps only the DAgger term; it needs mode 'bc+dagger'", field="official_loss"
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


# knobs removed since (docs/experiments.md keeps where each lived): a saved config may carry one at this value,
# the only behaviour the code still has
RETIRED = {"expert_cost": "full", "sap_warmup": 0, "geometry_dropout": 0.0, "geometry_ensemble": False}


def load_train_config(
    preset: str | Path | None = "demo",
    overrides: Mapping[str, Any] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> TrainConfig:
    """`TrainConfig` from a preset name (manifests/train_<name>.json) or JSON path, then `overrides` (`--set`),
    then `flags` (named options); see `pipeline.common.config.load`."""
    return load(TrainConfig, preset, overrides, prefix="train", flags=flags)


def saved_train_config(data: Any, source: str | Path) -> TrainConfig:
    """The `TrainConfig` a checkpoint or run directory saved (`to_dict`); a removed knob is accepted at its
    only remaining value and refused at any other."""
    if not isinstance(data, dict):
        raise InputError(source, "expected an object of TrainConfig fields", field="train_config")
    data = dict(data)
    data.setdefault("dagger_loss", "replay")  # saved before the field existed: the only loss there was
    for name, value in RETIRED.items():
        if name in data and data.pop(name) != value:
            raise InputError(
                source, f"was trained with {name}, an option since removed (docs/experiments.md)", field=name
            )
    return build(TrainConfig, data, lambda field: str(source))
