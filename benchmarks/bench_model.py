"""Speed of the GASA policy alone (no environment, no store) at the shapes of issue 5, against GEMM peaks.

Shapes: B = 8 episodes, 4 candidates, 60 instruction tokens, 20 graph nodes, d_llm = 2048 (FlanT5-XL), default
PolicyConfig (H = 768). Prints, in fp32 and (where bf16 is native, or with --dtypes) under
torch.autocast("cpu", dtype=torch.bfloat16):

- "step": one decision trained on its own, like the official measurement (501 ms fp32 / 373 ms bf16 on this
  machine): encode_instruction + encode_panorama + score_nodes + cross-entropy, backward, grad-norm clip 40,
  AdamW (fused). The split into forward / backward / optimizer is printed too.
- "episode": one episode trained step by step: encode_instruction once, --steps decisions, one backward, one
  clip + AdamW. Episodes/s = B / time. The official figure for the same episode is estimated from its
  per-step numbers as steps * (step - optimizer) + optimizer, optimizer = 165 ms (issue 5).
- "eval step": greedy forward of one decision without gradients (model.eval()).
- analytic forward GFLOPs (policy.model.policy_flops) and achieved GFLOP/s, against measured 2048^3 GEMM
  throughput in fp32 and bf16.

Run: .venv/bin/python benchmarks/bench_model.py [--repeats 10] [--steps 6] [--attention math sdpa] [--dtypes fp32 bf16]
[--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import torch
import torch.nn.functional as F

from policy.batch import GraphBatch, InstructionBatch, PanoramaBatch, to_device
from policy.config import PolicyConfig
from policy.model import GASAPolicy, count_parameters, policy_flops

B, C, L, N, D_LLM = 8, 4, 60, 20, 2048
OFFICIAL_MS = {"fp32": 501.0, "bf16": 373.0}  # issue 5: official policy, same shapes, this machine
OFFICIAL_OPT_MS = 165.0  # issue 5: its AdamW (unfused) + clipping


def _sync() -> None:
    if torch.cuda.is_initialized():  # GPU kernels run asynchronously: time them to their end
        torch.cuda.synchronize()


def timed(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median wall time of fn() in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync()
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def machine() -> str:
    """The CPU's model name, the cores this process may use and the load: what a timing's reader needs to know."""
    lines = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    return f"{name}, {len(os.sched_getaffinity(0))} cores, load {' / '.join(f'{x:.1f}' for x in os.getloadavg())}"


def gemm_gflops(dtype: torch.dtype, size: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    return 2 * size**3 / timed(lambda: a @ b, repeats) / 1e6


def make_inputs(
    gen: torch.Generator, device: str = "cpu"
) -> tuple[InstructionBatch, PanoramaBatch, dict[str, torch.Tensor]]:
    """The inputs drawn on the CPU from `gen` (the same on any device), then moved to `device`."""
    instr = InstructionBatch(torch.randn(B, L, D_LLM, generator=gen), torch.ones(B, L, dtype=torch.bool))
    pano = PanoramaBatch(
        torch.randn(B, C, 32, D_LLM, generator=gen),
        torch.randn(B, C, 14, generator=gen),
        torch.ones(B, C, dtype=torch.bool),
    )
    action = torch.rand(B, N, generator=gen) > 0.4
    action[:, 0] = True
    graph = {
        "step_ids": torch.randint(0, 15, (B, N), generator=gen),
        "pos_features": torch.randn(B, N, 14, generator=gen),
        "node_mask": torch.ones(B, N, dtype=torch.bool),
        "action_mask": action,
        "distances_m": torch.rand(B, N, N, generator=gen) * 20,
        "old_nodes": torch.randn(B, N - 1 - C, 768, generator=gen),  # embeddings from earlier steps
        "target": torch.zeros(B, dtype=torch.long),  # STOP is always choosable
    }
    dev = torch.device(device)
    return to_device(instr, dev), to_device(pano, dev), {k: v.to(dev) for k, v in graph.items()}


def decision_loss(model: GASAPolicy, memory, pano: PanoramaBatch, g: dict[str, torch.Tensor]) -> torch.Tensor:
    cand = model.encode_panorama(pano)  # [B, C, H]
    nodes = torch.cat([cand.new_zeros(B, 1, cand.shape[-1]), cand, g["old_nodes"].to(cand.dtype)], dim=1)
    graph = GraphBatch(nodes, g["step_ids"], g["pos_features"], g["node_mask"], g["action_mask"], g["distances_m"])
    logits = model.score_nodes(graph, memory)
    return F.cross_entropy(logits, g["target"], reduction="sum") / B


def batched_inputs(
    pano: PanoramaBatch, g: dict[str, torch.Tensor], steps: int
) -> tuple[PanoramaBatch, dict[str, torch.Tensor]]:
    """The inputs of `steps` decisions of each of the B episodes as ONE batch of B * steps rows, episode-major."""
    rep = lambda t: t.repeat_interleave(steps, 0)  # noqa: E731
    return PanoramaBatch(*(None if t is None else rep(t) for t in pano)), {k: rep(v) for k, v in g.items()}


def batched_loss(
    model: GASAPolicy, instr: InstructionBatch, pano_s: PanoramaBatch, g_s: dict[str, torch.Tensor]
) -> torch.Tensor:
    """What training runs (policy/replay.py `replay_loss`): every decision of the B episodes in ONE forward,
    cross-attention grouped per episode (`batched_inputs` rows)."""
    cand = model.encode_panorama(pano_s)
    nodes = torch.cat([cand.new_zeros(cand.shape[0], 1, cand.shape[-1]), cand, g_s["old_nodes"].to(cand.dtype)], 1)
    graph = GraphBatch(
        nodes, g_s["step_ids"], g_s["pos_features"], g_s["node_mask"], g_s["action_mask"], g_s["distances_m"]
    )
    logits = model.score_nodes(graph, model.encode_instruction(instr))
    return F.cross_entropy(logits, g_s["target"], reduction="sum") / B


def bench_config(attention: str, dtype: str, repeats: int, steps: int, device: str = "cpu") -> dict[str, float]:
    """Every timing of the module docstring for one kernel and dtype, on `device` ("cpu" | "cuda")."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    model = GASAPolicy(PolicyConfig(attention=attention), D_LLM).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, weight_decay=0.01, fused=True)
    instr, pano, g = make_inputs(gen, device)
    autocast: Callable[[], AbstractContextManager] = (
        (lambda: torch.autocast(torch.device(device).type, dtype=torch.bfloat16)) if dtype == "bf16" else nullcontext
    )

    def forward() -> torch.Tensor:
        with autocast():
            return decision_loss(model, model.encode_instruction(instr), pano, g)

    def optimizer_step() -> None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), 40.0, foreach=True)
        opt.step()

    def train_step() -> None:
        opt.zero_grad(set_to_none=True)
        forward().backward()
        optimizer_step()

    def episode() -> None:
        opt.zero_grad(set_to_none=True)
        with autocast():
            memory = model.encode_instruction(instr)
            loss = sum(decision_loss(model, memory, pano, g) for _ in range(steps))
        loss.backward()
        optimizer_step()

    pano_s, g_s = batched_inputs(pano, g, steps)

    def batched() -> torch.Tensor:
        return batched_loss(model, instr, pano_s, g_s)

    def bc_backward() -> None:  # a teacher-forcing (BC) rollout: the trajectory needs no model call
        with autocast():
            loss = batched()
        loss.backward()

    def dagger_backward() -> None:  # a sampled (DAgger) rollout: `steps` no-grad decisions, then the batched pass
        with torch.no_grad(), autocast():
            memory = model.encode_instruction(instr)
            for _ in range(steps):
                decision_loss(model, memory, pano, g)
        bc_backward()

    def episode_batched() -> None:  # BC alone, with its optimizer step
        opt.zero_grad(set_to_none=True)
        bc_backward()
        optimizer_step()

    def iteration() -> None:  # policy/train.py: BC + DAgger backward, then ONE clip + AdamW
        opt.zero_grad(set_to_none=True)
        bc_backward()
        dagger_backward()
        optimizer_step()

    def eval_step() -> None:
        with torch.no_grad(), autocast():
            decision_loss(model, model.encode_instruction(instr), pano, g)

    step_ms = timed(train_step, repeats)
    fwd_ms = timed(forward, repeats)
    fwd_bwd_ms = timed(lambda: forward().backward(), repeats)
    opt_ms = timed(optimizer_step, repeats)
    episode_ms = timed(episode, max(3, repeats // 3))
    batched_ms = timed(episode_batched, max(3, repeats // 3))
    iteration_ms = timed(iteration, max(3, repeats // 3))
    model.eval()
    eval_ms = timed(eval_step, repeats)
    with torch.no_grad(), autocast():
        memory = model.encode_instruction(instr)

    def eval_step_cached() -> None:  # the evaluation loop's steady state: memory built once per episode
        with torch.no_grad(), autocast():
            decision_loss(model, memory, pano, g)

    eval_ms_no_instr = timed(eval_step_cached, repeats)
    return {
        "step_ms": step_ms,
        "forward_ms": fwd_ms,
        "forward_backward_ms": fwd_bwd_ms,
        # a difference of two noisy timings: negative on a busy machine with few repeats
        "backward_ms": fwd_bwd_ms - fwd_ms,
        "clip_adamw_ms": opt_ms,
        "episode_ms": episode_ms,
        "episode_batched_bc_ms": batched_ms,
        "iteration_ms": iteration_ms,  # one BC + one DAgger rollout of B episodes each, one optimizer step
        "eval_step_ms": eval_ms,
        "eval_step_cached_instruction_ms": eval_ms_no_instr,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=6, help="decisions per episode (R2R averages ~6)")
    parser.add_argument("--attention", nargs="+", default=["math"], choices=["math", "sdpa"])
    parser.add_argument(
        "--dtypes",
        nargs="+",
        default=None,
        choices=["fp32", "bf16"],
        help="default: fp32, and bf16 where it is native (pipeline.common.precision; emulated bf16 is ~100x slower)",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    results = run(args.attention, args.repeats, args.steps, args.dtypes)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


def run(attentions: list[str], repeats: int, steps: int, dtypes: list[str] | None = None) -> dict[str, object]:
    """Measure and print every figure of the module docstring; returns them (also used by bench_policy --model).

    `dtypes` None = fp32, plus bf16 where the CPU has native bf16 matmuls: emulated bf16 (AVX2) runs 2048^3 GEMMs
    at under 1 GFLOP/s (fp32: ~100), so its rows would take hours and say nothing about the bf16 targets."""
    from pipeline.common.precision import bf16_is_fast

    dtypes = dtypes or (["fp32", "bf16"] if bf16_is_fast() else ["fp32"])
    cfg = PolicyConfig()
    flops = policy_flops(cfg, D_LLM, B, C, L, N)
    peaks = {d: gemm_gflops(torch.float32 if d == "fp32" else torch.bfloat16) for d in dict.fromkeys(["fp32", *dtypes])}
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"parameters (default config, d_llm {D_LLM}): {count_parameters(GASAPolicy(cfg, D_LLM)):,}")
    bf16_peak = (
        f"bf16 {peaks['bf16']:.0f} GFLOP/s (x{peaks['bf16'] / peaks['fp32']:.1f})"
        if "bf16" in peaks
        else ("bf16 not measured (not native on this CPU)")
    )
    print(f"GEMM 2048^3 peak: fp32 {peaks['fp32']:.0f} GFLOP/s, {bf16_peak}")
    print(
        f"forward GFLOPs: instruction {flops.instruction / 1e9:.2f} (once per episode), panorama "
        f"{flops.panorama / 1e9:.2f} + graph {flops.graph / 1e9:.2f} = {flops.per_step / 1e9:.2f} per step"
    )
    results: dict[str, object] = {
        "peaks_gflops": peaks,
        "flops": flops._asdict(),
        "shapes": [B, C, L, N, D_LLM],
    }
    fwd_flops = flops.instruction + flops.per_step
    for attention in attentions:
        for dtype in dtypes:
            r = bench_config(attention, dtype, repeats, steps)
            fwd_gflops = fwd_flops / r["forward_ms"] / 1e6
            train_gflops = 3 * fwd_flops / r["forward_backward_ms"] / 1e6
            official_episode = steps * (OFFICIAL_MS[dtype] - OFFICIAL_OPT_MS) + OFFICIAL_OPT_MS
            # the official iteration: teacher + sampled rollout, one step per decision (forward + backward), one
            # AdamW; against its fp32 figure too (the figure issue 5's x5 target is stated against)
            official_iteration = {
                k: 2 * steps * (v - OFFICIAL_OPT_MS) + OFFICIAL_OPT_MS for k, v in OFFICIAL_MS.items()
            }
            r |= {
                "forward_gflops_per_s": fwd_gflops,
                "train_gflops_per_s_3x": train_gflops,
                "episodes_per_s": B / r["episode_ms"] * 1e3,
                "train_episodes_per_s": 2 * B / r["iteration_ms"] * 1e3,
                "speedup_train_episodes_vs_official_est": official_iteration[dtype] / r["iteration_ms"],
                "speedup_train_episodes_vs_official_fp32_est": official_iteration["fp32"] / r["iteration_ms"],
                "speedup_step_vs_official": OFFICIAL_MS[dtype] / r["step_ms"],
                "speedup_episode_vs_official_est": official_episode / r["episode_ms"],
            }
            results[f"{attention}/{dtype}"] = r
            print(f"\n[{attention} attention, {dtype}]")
            print(
                f"  train step {r['step_ms']:.1f} ms = forward {r['forward_ms']:.1f} + backward "
                f"{r['backward_ms']:.1f} + clip/AdamW(fused) {r['clip_adamw_ms']:.1f}; official "
                f"{OFFICIAL_MS[dtype]:.0f} ms -> x{r['speedup_step_vs_official']:.2f}"
            )
            print(
                f"  episode ({steps} decisions, 1 backward, 1 AdamW) {r['episode_ms']:.1f} ms = "
                f"{r['episodes_per_s']:.1f} episodes/s; official est. {official_episode:.0f} ms -> "
                f"x{r['speedup_episode_vs_official_est']:.2f}"
            )
            print(
                f"  training as it runs (batched loss pass): BC rollout + step {r['episode_batched_bc_ms']:.1f} ms; "
                f"iteration (BC + DAgger rollouts, one step) {r['iteration_ms']:.1f} ms -> "
                f"{r['train_episodes_per_s']:.1f} episodes/s; "
                f"official est. {2 * B / official_iteration[dtype] * 1e3:.2f} episodes/s ({dtype}) -> "
                f"x{r['speedup_train_episodes_vs_official_est']:.2f}; vs official fp32 "
                f"x{r['speedup_train_episodes_vs_official_fp32_est']:.2f}"
            )
            print(
                f"  eval step {r['eval_step_ms']:.1f} ms ({r['eval_step_cached_instruction_ms']:.1f} ms with "
                f"the instruction memory cached)"
            )
            ref = "bf16" if "bf16" in peaks else "fp32"  # the target is a fraction of the bf16 peak
            print(
                f"  forward {fwd_gflops:.0f} GFLOP/s = {fwd_gflops / peaks[dtype]:.0%} of {dtype} GEMM peak, "
                f"{fwd_gflops / peaks[ref]:.0%} of {ref} peak; training (3x forward FLOPs) "
                f"{train_gflops:.0f} GFLOP/s = {train_gflops / peaks[ref]:.0%} of {ref} peak"
            )
    return results


if __name__ == "__main__":
    main()
