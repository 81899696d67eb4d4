"""The graph policy alone: padding (and the packing that skips it) never changes a decision's logits."""

from __future__ import annotations

import pytest
import torch

from pipeline.common.errors import InputError
from policy.batch import GraphBatch, InstructionBatch
from policy.config import PolicyConfig
from policy.layers import Packing
from policy.model import GASAPolicy

D_LLM, H = 24, 32


def _decision(gen: torch.Generator, n: int) -> dict[str, torch.Tensor]:
    action = torch.rand(n, generator=gen) > 0.3
    action[0] = True
    return {
        "node_embeds": torch.randn(n, H, generator=gen),
        "step_ids": torch.randint(0, 9, (n,), generator=gen),
        "pos_features": torch.randn(n, 14, generator=gen),
        "action_mask": action,
        "distances_m": torch.rand(n, n, generator=gen) * 10,
    }


def _batch(decisions: list[dict[str, torch.Tensor]], width: int) -> GraphBatch:
    b = len(decisions)
    out = GraphBatch(
        torch.zeros(b, width, H),
        torch.zeros(b, width, dtype=torch.long),
        torch.zeros(b, width, 14),
        torch.zeros(b, width, dtype=torch.bool),
        torch.zeros(b, width, dtype=torch.bool),
        torch.zeros(b, width, width),
    )
    for i, d in enumerate(decisions):
        n = len(d["step_ids"])
        out.node_embeds[i, :n], out.step_ids[i, :n], out.pos_features[i, :n] = (
            d["node_embeds"],
            d["step_ids"],
            d["pos_features"],
        )
        out.node_mask[i, :n], out.action_mask[i, :n], out.distances_m[i, :n, :n] = (
            True,
            d["action_mask"],
            d["distances_m"],
        )
    return out


def test_padding_and_packing_leave_each_decisions_logits_unchanged():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    for ablation in ("full", "no-policy"):
        model = GASAPolicy(PolicyConfig(hidden=H, heads=4, ffn=64, graph_layers=2, ablation=ablation), D_LLM).eval()
        sizes = [3, 7, 5]
        decs = [_decision(gen, n) for n in sizes]
        instr = InstructionBatch(
            torch.randn(3, 6, D_LLM, generator=gen),
            torch.tensor([[True] * 6, [True] * 4 + [False] * 2, [True] * 5 + [False]]),
        )
        with torch.no_grad():
            memory = model.encode_instruction(instr)
            together = model.score_nodes(_batch(decs, 9), memory)  # padded to 9 nodes: packing runs
            for i, (d, n) in enumerate(zip(decs, sizes, strict=True)):
                alone = model.score_nodes(_batch([d], n), memory.select(torch.tensor([i])))  # no padding at all
                torch.testing.assert_close(together[i, :n], alone[0], rtol=1e-5, atol=1e-5)
                assert torch.isinf(together[i, n:]).all()  # padding is never choosable
            # the loss pass's layout: several decisions (rows) of ONE episode share its instruction memory
            first = memory.select(torch.tensor([0]))
            grouped = model.score_nodes(_batch(decs, 9), first)
            for i, (d, n) in enumerate(zip(decs, sizes, strict=True)):
                torch.testing.assert_close(
                    grouped[i, :n], model.score_nodes(_batch([d], n), first)[0], rtol=1e-5, atol=1e-5
                )


def test_packing_round_trip():
    mask = torch.tensor([[True, True, False], [True, False, False]])
    p = Packing.of(mask)
    assert p is not None and p.index.tolist() == [0, 1, 3]
    x = torch.arange(6.0).view(2, 3, 1)
    assert p.pack(x).squeeze(1).tolist() == [0.0, 1.0, 3.0]
    assert p.pad(p.pack(x)).squeeze(-1).tolist() == [[0.0, 1.0, 0.0], [3.0, 0.0, 0.0]]
    assert Packing.of(torch.ones(2, 3, dtype=torch.bool)) is None
    g = p.regroup(1)  # both rows in one group: 3 real tokens, left-aligned
    assert (g.rows, g.width, g.index.tolist()) == (1, 3, [0, 1, 2])


def _flop_inputs(cfg: PolicyConfig, b: int, c: int, length: int, n: int):
    from policy.batch import LOC_DIM, PanoramaBatch
    from policy.match import match_dim

    gen = torch.Generator().manual_seed(0)
    instr = InstructionBatch(torch.randn(b, length, D_LLM, generator=gen), torch.ones(b, length, dtype=torch.bool))
    match = torch.randn(b, c, match_dim(cfg.match_bins), generator=gen) if cfg.match_bins else None
    pano = PanoramaBatch(
        torch.randn(b, c, cfg.n_query, D_LLM, generator=gen),
        torch.randn(b, c, LOC_DIM, generator=gen),
        torch.ones(b, c, dtype=torch.bool),
        match,
    )
    graph = GraphBatch(
        torch.randn(b, n, cfg.hidden, generator=gen),
        torch.zeros(b, n, dtype=torch.long),
        torch.randn(b, n, LOC_DIM, generator=gen),
        torch.ones(b, n, dtype=torch.bool),
        torch.ones(b, n, dtype=torch.bool),
        torch.rand(b, n, n, generator=gen),
    )
    return instr, pano, graph


def test_analytic_flops_equal_torchs_count():
    """`policy_flops` (the benchmarks' GFLOP/s) = torch's FlopCounterMode of each call, with every option."""
    from torch.utils.flop_counter import FlopCounterMode

    from policy.batch import LocalBatch
    from policy.model import policy_flops

    b, c, length, n = 3, 4, 7, 6
    for change in (
        {},
        {"match_bins": 3},
        {"match_bins": 2, "match_only": True},
        {"dynamic_fusion": True},
        {"ablation": "no-policy"},
    ):
        cfg = PolicyConfig(hidden=H, heads=4, ffn=64, graph_layers=2, **change)
        model = GASAPolicy(cfg, D_LLM).eval()
        instr, pano, graph = _flop_inputs(cfg, b, c, length, n)
        counted = []
        with torch.no_grad():
            for call in ("instruction", "panorama", "graph"):
                with FlopCounterMode(display=False) as fc:
                    if call == "instruction":
                        memory = model.encode_instruction(instr)
                    elif call == "panorama":
                        cand = model.encode_panorama(pano)
                    else:
                        local = (
                            LocalBatch(cand, pano.mask, torch.arange(1, c + 1).repeat(b, 1))
                            if cfg.dynamic_fusion
                            else None
                        )
                        model.score_nodes(graph, memory, local)
                counted.append(fc.get_total_flops())
        assert tuple(policy_flops(cfg, D_LLM, b, c, length, n)) == tuple(counted), change


def test_match_only_reads_the_views_through_the_match_features_alone():
    cfg = PolicyConfig(hidden=H, heads=4, ffn=64, graph_layers=2, match_bins=2, match_only=True)
    model = GASAPolicy(cfg, D_LLM).eval()
    _, pano, _ = _flop_inputs(cfg, 2, 3, 5, 4)
    with torch.no_grad():
        out = model.encode_panorama(pano)
        same = model.encode_panorama(pano._replace(view_latents=torch.zeros_like(pano.view_latents)))
        other = model.encode_panorama(pano._replace(match=pano.match + 1.0))
    torch.testing.assert_close(out, same, rtol=0, atol=0)
    assert not torch.allclose(out, other)
    with pytest.raises(InputError, match="match_only=true needs match_bins > 0"):
        PolicyConfig(match_only=True)


def test_bench_model_runs_and_its_ratios_follow_from_its_timings(monkeypatch):
    """benchmarks/bench_model.py at toy shapes (its timings are not asserted, only its bookkeeping): every figure
    it derives is the stated function of the measured ones. It had crashed for a stop on the optional match
    field of `PanoramaBatch` without any test noticing."""
    from benchmarks import bench_model as bm

    b, steps = 2, 2
    for name, value in {"B": b, "C": 2, "L": 5, "N": 6, "D_LLM": D_LLM}.items():
        monkeypatch.setattr(bm, name, value)
    monkeypatch.setattr(bm, "gemm_gflops", lambda dtype: 100.0)  # the peak is not under test
    out = bm.run(["math"], repeats=1, steps=steps, dtypes=["fp32"])
    assert set(out) == {"peaks_gflops", "flops", "shapes", "math/fp32"}  # no bf16 rows when not asked for
    assert out["peaks_gflops"] == {"fp32": 100.0}
    r = out["math/fp32"]
    measured = {k: v for k, v in r.items() if k.endswith("_ms") and k != "backward_ms"}
    assert all(v > 0 for v in measured.values()), measured  # elapsed times; any load keeps them positive
    assert all(v == v for v in r.values()), r
    assert r["backward_ms"] == r["forward_backward_ms"] - r["forward_ms"]  # derived, may be negative under load
    assert r["speedup_step_vs_official"] == pytest.approx(bm.OFFICIAL_MS["fp32"] / r["step_ms"])
    assert r["train_episodes_per_s"] == pytest.approx(2 * b / r["iteration_ms"] * 1e3)  # BC + DAgger rollouts
    official_iteration = 2 * steps * (bm.OFFICIAL_MS["fp32"] - bm.OFFICIAL_OPT_MS) + bm.OFFICIAL_OPT_MS
    assert r["speedup_train_episodes_vs_official_est"] == pytest.approx(official_iteration / r["iteration_ms"])
    from policy.model import policy_flops

    flops = policy_flops(PolicyConfig(), D_LLM, b, 2, 5, 6)
    assert out["flops"] == flops._asdict()
    fwd = flops.instruction + flops.per_step
    assert r["forward_gflops_per_s"] == pytest.approx(fwd / r["forward_ms"] / 1e6)
    assert r["train_gflops_per_s_3x"] == pytest.approx(3 * fwd / r["forward_backward_ms"] / 1e6)
