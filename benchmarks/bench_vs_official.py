"""Our policy against the official NavGPT-2 policy code, side by side in one process, at the same shapes.

The official modules (`map_nav_src/models/NavGPT_model.py`: `ImageEmbeddings`, `NavGPTAction`, built from the
official `r2r/parser.py` with the flags of `scripts/run_r2r_xl.sh`) are imported at run time from a checkout the
user gives (GengzeZhou/NavGPT-2); nothing of it is copied here. Three import-only stand-ins make that checkout
load offline and without LAVIS: `lavis.models.load_model` (builds the frozen VLM, which neither side runs: both
read fixed LLM latents), `PretrainedConfig.from_pretrained("bert-base-uncased")` (= `BertConfig()`, whose
defaults are that config) and `init_weights` (transformers 5 renamed its internals; the weights' values do not
matter for speed).

Shapes (issue 37): B 8 episodes, 4 candidates, 60 instruction tokens, 20 graph nodes, LLM width 2048, H 768,
`--steps` 7 decisions per episode. Measured, median of `--repeats`:
- iteration: what one training iteration of each code runs. Official (`agent_base.train`, dagger,
  ml_weight 0.2): a teacher rollout and a sampled rollout, each `steps` decisions with gradients (panorama
  embedding + global policy per decision, the instruction re-projected at every cross-attention of every
  decision), one backward, clip 40, AdamW (torch's default, for-loop on CPU). Ours (`policy/train.py`): the
  teacher rollout needs no model call and its log is replayed in one batched forward (`policy/replay.py`);
  the sampled rollout decides with no-grad forwards and is replayed like the teacher's (`dagger_loss`
  "replay", the default), or ("inline") trains on its own forwards, the instruction projected once per episode;
  a backward per loss, clip 40, fused AdamW. Both of ours are measured.
- step: one decision trained on its own (forward, backward, clip, AdamW).
- FLOPs: counted by `torch.utils.flop_counter.FlopCounterMode` on one iteration / step of each (matmuls,
  convolutions and attention, forward and backward), so each share of the same-run 2048^3 GEMM peak is
  measured FLOPs / measured time / peak.
fp32 always; bf16 (autocast, both codes) only where bf16 is native (`pipeline.common.precision`), unless forced.

Run: .venv/bin/python benchmarks/bench_vs_official.py --official-repo PATH [--repeats 5] [--steps 7]
[--dtypes fp32 bf16] [--json OUT]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import sys
import tempfile
import types
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from bench_model import (
    D_LLM,
    B,
    C,
    L,
    N,
    batched_inputs,
    batched_loss,
    decision_loss,
    gemm_gflops,
    machine,
    make_inputs,
    timed,
)
from torch.utils.flop_counter import FlopCounterMode

from policy.config import PolicyConfig
from policy.model import GASAPolicy, count_parameters

# scripts/run_r2r_xl.sh (the policy's flags; --batch_size is the shapes' B, --output_dir a scratch dir)
XL_FLAGS = (
    "--dataset r2r --tokenizer bert --enc_full_graph --graph_sprels --fusion global --expert_policy spl "
    "--train_alg dagger --num_x_layers 4 --max_action_steps 15 --max_instr_len 200 --lr 1e-5 --optim adamW "
    "--features eva-clip-g --image_feat_size 1408 --angle_feat_size 4 --ml_weight 0.2 --feat_dropout 0.4 "
    "--dropout 0.5 --gamma 0. --freeze_qformer"
)
ML_WEIGHT = 0.2  # the teacher rollout's loss weight in the official dagger iteration


@contextlib.contextmanager
def official_import_path(repo: Path) -> Iterator[None]:
    """sys.path and the three import-only stand-ins of the module docstring, for the duration of the import."""
    import transformers

    src = repo / "map_nav_src"
    if not (src / "models" / "NavGPT_model.py").is_file():
        print(
            f"error: {repo}: no map_nav_src/models/NavGPT_model.py; expected a GengzeZhou/NavGPT-2 checkout",
            file=sys.stderr,
        )
        sys.exit(2)  # bad input: the project's exit code for it

    def load_model(*_a, **_k):
        raise RuntimeError("stand-in: the frozen VLM is not built by this benchmark")

    lavis, lavis_models = types.ModuleType("lavis"), types.ModuleType("lavis.models")
    lavis_models.load_model, lavis.models = load_model, lavis_models
    saved = {k: sys.modules.get(k) for k in ("lavis", "lavis.models")}
    sys.modules.update({"lavis": lavis, "lavis.models": lavis_models})
    cfg_cls, pre_cls = transformers.PretrainedConfig, transformers.BertPreTrainedModel
    from_pretrained, init_weights = cfg_cls.__dict__["from_pretrained"], pre_cls.init_weights

    def bert_base(cls, name, *a, **k):
        if name == "bert-base-uncased":
            return transformers.BertConfig()
        return from_pretrained.__func__(cls, name, *a, **k)

    cfg_cls.from_pretrained = classmethod(bert_base)
    pre_cls.init_weights = lambda self: self.apply(self._init_weights)
    sys.path.insert(0, str(src))
    try:
        yield
    finally:
        sys.path.remove(str(src))
        cfg_cls.from_pretrained, pre_cls.init_weights = from_pretrained, init_weights
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def build_official(repo: Path) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The official `ImageEmbeddings` and `NavGPTAction` of the XL run, freshly initialised."""
    with official_import_path(repo):
        import models.NavGPT_model as navgpt  # type: ignore[import-not-found]
        import r2r.parser as parser  # type: ignore[import-not-found]

        argv = sys.argv
        sys.argv = ["main_nav.py", *shlex.split(XL_FLAGS), "--batch_size", str(B), "--output_dir", tempfile.mkdtemp()]
        try:
            args = parser.parse_args()
        finally:
            sys.argv = argv
        torch.manual_seed(0)
        return navgpt.ImageEmbeddings(args), navgpt.NavGPTAction(args)


class OfficialHarness:
    """One decision of the official agent's rollout (`GMapNavAgent.rollout`, fusion "global"), on the inputs
    of `bench_model.make_inputs`: the graph holds [STOP] + the current candidates + the earlier nodes."""

    def __init__(self, img: torch.nn.Module, policy: torch.nn.Module, gen: torch.Generator) -> None:
        self.img, self.policy = img.train(), policy.train()
        self.params = [*img.parameters(), *policy.parameters()]
        self.opt = torch.optim.AdamW(self.params, lr=1e-5)  # agent_base: optimizer(NavGPT.parameters(), lr)
        self.criterion = torch.nn.CrossEntropyLoss(ignore_index=-100, reduction="sum")
        instr, pano, g = make_inputs(gen)
        visited = ~g["action_mask"]
        visited[:, 0] = False
        self.pano = {
            "view_cls_fts": None,
            "view_llm_fts": pano.view_latents.reshape(B * C * 32, D_LLM),  # [sum(view_lens) * 32, C_llm]
            "obj_img_fts": None,
            "loc_fts": pano.loc_features,
            "nav_types": None,
            "view_lens": torch.full((B,), C),
            "obj_lens": None,
        }
        self.nav = {
            "text_embeds": instr.latents,
            "text_masks": instr.mask,
            "gmap_step_ids": g["step_ids"],
            "gmap_pos_fts": g["pos_features"][..., :7],  # get_pos_fts: angle_feat_size 4 + 3
            "gmap_masks": g["node_mask"],
            "gmap_pair_dists": g["distances_m"],
            "gmap_visited_masks": visited,
            "gmap_vpids": [[None, *range(N - 1)] for _ in range(B)],
            "vp_cand_vpids": [[None, *range(C)] for _ in range(B)],
            "vp_masks": torch.ones(B, C + 1, dtype=torch.bool),
        }
        self.old_nodes, self.target = g["old_nodes"], g["target"]

    def decision(self) -> torch.Tensor:
        """Global logits [B, N] of one decision: panorama embedding, node features, the global policy."""
        pano_embeds, _ = self.img("per_step", self.pano)
        gmap = torch.cat([pano_embeds.new_zeros(B, 1, pano_embeds.shape[-1]), pano_embeds, self.old_nodes], 1)
        vp = torch.cat([torch.zeros_like(pano_embeds[:, :1]), pano_embeds], 1)  # _nav_vp_variable
        batch = {**self.nav, "gmap_img_embeds": gmap, "vp_img_embeds": vp}
        return self.policy("per_step", batch)["global_logits"]

    def rollout_loss(self, steps: int, weight: float, sample: bool) -> torch.Tensor:
        loss = torch.zeros(())
        for _ in range(steps):
            logits = self.decision()
            loss = loss + self.criterion(logits, self.target) * weight / B
            if sample:  # the sampled action (the trajectory itself is fixed by the shapes here)
                torch.distributions.Categorical(torch.softmax(logits, 1)).sample()
        return loss

    def optimizer_step(self) -> None:
        torch.nn.utils.clip_grad_norm_(self.params, 40.0)
        self.opt.step()

    def iteration(self, steps: int) -> None:
        self.opt.zero_grad()
        loss = self.rollout_loss(steps, ML_WEIGHT, sample=False) + self.rollout_loss(steps, 1.0, sample=True)
        loss.backward()
        self.optimizer_step()

    def step(self) -> None:
        self.opt.zero_grad()
        self.rollout_loss(1, 1.0, sample=False).backward()
        self.optimizer_step()


class OursHarness:
    """Our policy (default `PolicyConfig`) as `policy/train.py` runs it with `dagger_loss`, on the same inputs."""

    def __init__(self, gen: torch.Generator, steps: int, dagger_loss: str) -> None:
        torch.manual_seed(0)
        self.model = GASAPolicy(PolicyConfig(), D_LLM).train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=1e-5, weight_decay=0.01, fused=True)
        self.instr, self.pano, self.g = make_inputs(gen)
        self.pano_s, self.g_s = batched_inputs(self.pano, self.g, steps)
        self.steps, self.dagger_loss = steps, dagger_loss

    def optimizer_step(self) -> None:
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 40.0, foreach=True)
        self.opt.step()

    def iteration(self, steps: int) -> None:
        assert steps == self.steps
        m = self.model
        self.opt.zero_grad(set_to_none=True)
        if self.dagger_loss == "inline":  # the sampled rollout, its forwards kept for backward, memory once
            memory = m.encode_instruction(self.instr)
            loss = torch.zeros(())
            for _ in range(steps):
                loss = loss + decision_loss(m, memory, self.pano, self.g)
                torch.multinomial(loss.detach().new_ones(B, N), 1)
            loss.backward()
        else:
            with torch.no_grad():  # one forward per decision to choose, memory once
                memory = m.encode_instruction(self.instr)
                for _ in range(steps):
                    torch.multinomial(decision_loss(m, memory, self.pano, self.g).new_ones(B, N), 1)
            batched_loss(m, self.instr, self.pano_s, self.g_s).backward()  # its log, replayed
        batched_loss(m, self.instr, self.pano_s, self.g_s).backward()  # the teacher rollout's log, replayed
        self.optimizer_step()

    def step(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        decision_loss(self.model, self.model.encode_instruction(self.instr), self.pano, self.g).backward()
        self.optimizer_step()


def counted_flops(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def measure(harness, steps: int, repeats: int, autocast) -> dict[str, float]:
    """Counted FLOPs, median ms and GFLOP/s of one iteration and one step of `harness`."""

    def iteration() -> None:
        with autocast():
            harness.iteration(steps)

    def step() -> None:
        with autocast():
            harness.step()

    out = {"iteration_flops": counted_flops(iteration), "step_flops": counted_flops(step)}
    out["iteration_ms"] = timed(iteration, repeats, warmup=1)
    out["step_ms"] = timed(step, repeats, warmup=1)
    for k in ("iteration", "step"):
        out[f"{k}_gflops_per_s"] = out[f"{k}_flops"] / out[f"{k}_ms"] / 1e6
    return out


def run(repo: Path, steps: int, repeats: int, dtypes: list[str] | None) -> dict[str, object]:
    from pipeline.common.precision import bf16_is_fast

    dtypes = dtypes or (["fp32", "bf16"] if bf16_is_fast() else ["fp32"])
    img, policy = build_official(repo)
    official_params = sum(p.numel() for p in (*img.parameters(), *policy.parameters()))
    print(f"{machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        f"shapes: B {B}, {C} candidates, {L} instruction tokens, {N} nodes, LLM width {D_LLM}, H 768, "
        f"{steps} decisions per rollout"
    )
    print(
        f"parameters: official ImageEmbeddings + NavGPTAction {official_params:,}; "
        f"ours {count_parameters(GASAPolicy(PolicyConfig(), D_LLM)):,}"
    )
    if "bf16" not in dtypes:
        print("bf16: not native on this CPU, not measured (emulated bf16 GEMMs run at ~1% of fp32)")
    results: dict[str, object] = {"cpu": machine(), "threads": torch.get_num_threads(), "steps": steps}
    for dtype in dtypes:
        torch_dtype = torch.float32 if dtype == "fp32" else torch.bfloat16
        autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if dtype == "bf16" else contextlib.nullcontext
        runs = {
            "official": lambda: OfficialHarness(img, policy, torch.Generator().manual_seed(0)),
            "replay": lambda: OursHarness(torch.Generator().manual_seed(0), steps, "replay"),
            "inline": lambda: OursHarness(torch.Generator().manual_seed(0), steps, "inline"),
        }
        measured, peaks = {}, [gemm_gflops(torch_dtype)]
        for name, make in runs.items():  # the peak between runs too: a shared machine's rate moves
            measured[name] = measure(make(), steps, repeats, autocast)
            peaks.append(gemm_gflops(torch_dtype))
        peak = max(peaks)  # the attainable rate; shares against it are the conservative ones
        for r in measured.values():
            for k in ("iteration", "step"):
                r[f"{k}_share_of_peak"] = r[f"{k}_gflops_per_s"] / peak
        official, ours = measured.pop("official"), measured
        results[dtype] = {"gemm_peak_gflops": peaks, "official": official, "ours": ours}
        print(f"\n[{dtype}] GEMM 2048^3 peak {', '.join(f'{p:.0f}' for p in peaks)} GFLOP/s (before, after each)")
        print(f"  {'':<14}{'iteration ms':>14}{'GFLOPs':>9}{'% peak':>8}{'step ms':>10}{'GFLOPs':>9}{'% peak':>8}")
        for name, r in (("official", official), *((f"ours, {k}", v) for k, v in ours.items())):
            print(
                f"  {name:<14}{r['iteration_ms']:>14.0f}{r['iteration_flops'] / 1e9:>9.1f}"
                f"{r['iteration_share_of_peak']:>8.0%}{r['step_ms']:>10.0f}{r['step_flops'] / 1e9:>9.1f}"
                f"{r['step_share_of_peak']:>8.0%}"
            )
        for k, r in ours.items():
            print(
                f"  ours ({k}) vs official: iteration x{official['iteration_ms'] / r['iteration_ms']:.2f} "
                f"(FLOPs official / ours x{official['iteration_flops'] / r['iteration_flops']:.2f}), "
                f"step x{official['step_ms'] / r['step_ms']:.2f}"
            )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--official-repo", type=Path, required=True, help="a GengzeZhou/NavGPT-2 checkout")
    parser.add_argument("--steps", type=int, default=7, help="decisions per rollout")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtypes", nargs="+", default=None, choices=["fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results = run(args.official_repo, args.steps, args.repeats, args.dtypes)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
