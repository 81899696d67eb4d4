"""Batched rollouts over a synthetic store: expert success, masking, multi-hop moves, the final stop move, labels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.r2r.datadir import DataDir
from pipeline.store.latents import LatentStore
from pipeline.store.synthetic import write_random_store
from policy.config import PolicyConfig
from policy.env import NavEnv, expert_action
from policy.features import observations, panorama_batch
from policy.match import match_features, phrase_means, unit_rows
from policy.model import GASAPolicy
from policy.predict import score_predictions
from policy.replay import replay_loss
from policy.rollout import _end, rollout
from policy.view_cache import ViewEmbeddingCache

TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2)
SPLITS = ["train", "val_seen", "val_unseen"]


@pytest.fixture
def world(grid_dir, tmp_path):
    store = LatentStore(write_random_store(tmp_path / "store", grid_dir, SPLITS, d_model=16, seed=0))
    data = DataDir(grid_dir)
    torch.manual_seed(0)
    return data, store, GASAPolicy(TINY, store.d_model).eval()


def test_teacher_rollout_reaches_every_goal(world):
    data, store, model = world
    eps = data.episodes("train")
    res = rollout(model, NavEnv(data, store), eps, "teacher")
    report = score_predictions("train", res.trajectories(), eps, data)
    assert report.metrics["SR"] == 100.0
    assert report.metrics["SPL"] == pytest.approx(100.0)  # the expert walks the shortest path
    assert res.loss.item() > 0


def test_visited_nodes_are_never_choosable(world, monkeypatch):
    data, store, model = world
    seen = []
    score = model.score_nodes

    def spy(graph, memory, local=None):
        logits = score(graph, memory, local)
        seen.append((graph, logits))
        return logits

    monkeypatch.setattr(model, "score_nodes", spy)
    with torch.no_grad():
        rollout(model, NavEnv(data, store), data.episodes("val_unseen"), "argmax")
    assert seen
    for graph, logits in seen:
        visited = graph.node_mask & ~graph.action_mask
        visited[:, 0] = False
        assert visited.any()  # the current node at least
        assert torch.isneginf(logits[visited]).all()
        choice = logits.argmax(-1)
        assert not visited.gather(1, choice[:, None]).any()


def test_multi_hop_move_records_every_hop(world):
    data, store, _ = world
    env = NavEnv(data, store)
    ep = data.episodes("val_seen")[0]  # starts at g00
    (st,) = env.reset([ep])
    for vp in ("g00", "g01"):
        cs, _ = env.candidates("grid", st.viewpoint)
        st.gmap.observe(st.viewpoint, 0, [c.viewpoint for c in cs], [c.distance_m for c in cs])
        if vp == "g00":
            env.move(st, "g01")
    env.move(st, "g10")  # a ghost seen from g00: two hops back through it
    assert st.path == ["g00", "g01", "g00", "g10"]
    assert len(st.views) == len(st.path)
    g = data.graph("grid")
    assert all(g.is_adjacent(a, b) for a, b in zip(st.path, st.path[1:], strict=False))
    g10 = next(c for c in env.candidates("grid", "g00")[0] if c.viewpoint == "g10")
    assert st.view_index == g10.view_index  # faces the view in which g10 was seen from g00


def test_episode_ends_at_the_best_stop_node(world):
    data, store, _ = world
    env = NavEnv(data, store)
    (st,) = env.reset([data.episodes("val_seen")[0]])
    cs, _ = env.candidates("grid", "g00")
    st.gmap.observe("g00", 0, [c.viewpoint for c in cs], [c.distance_m for c in cs])
    env.move(st, "g01")
    st.gmap.observe("g01", 1, ["g00", "g02", "g11"], [2.0, 2.0, 2.0])
    st.gmap.stop_prob.update({"g00": 0.7, "g01": 0.2})
    _end(env, st)
    assert st.done and st.path[-1] == "g00" and st.viewpoint == "g00"


def test_expert_label_rule_first_index_wins_ties(world):
    data, store, _ = world
    env = NavEnv(data, store)
    (st,) = env.reset([data.episodes("val_seen")[0]])  # g00 -> g01 -> g11
    st.gmap.observe("g00", 0, ["g01", "g10"], [2.0, 2.0])
    # both ghosts lie on a 4 m path to g11: the first listed wins
    assert expert_action(st, ["g00", "g10", "g01"]) == 2
    assert expert_action(st, ["g00", "g01", "g10"]) == 2
    assert expert_action(st, ["g00", "g20", "g01"]) == 3  # g20 costs 4 + 4 m
    st.viewpoint = "g11"
    assert expert_action(st, ["g00", "g01"]) == 0  # at the goal: STOP


def test_blind_zeroes_view_latents(world):
    data, store, _ = world
    for blind, nonzero in ((False, True), (True, False)):
        env = NavEnv(data, store, blind=blind)
        states = env.reset(data.episodes("train")[:2])
        for s in states:
            cs, _ = env.candidates("grid", s.viewpoint)
            s.gmap.observe(s.viewpoint, 0, [c.viewpoint for c in cs], [c.distance_m for c in cs])
        _, rows, locs = observations(env, states)
        pano = panorama_batch(env, rows, locs, torch.float32)
        assert bool(pano.view_latents.abs().sum() > 0) == nonzero


def test_sampled_rollout_is_repeatable(world):
    data, store, model = world
    eps = data.episodes("train")
    runs = []
    for _ in range(2):
        torch.manual_seed(3)
        runs.append([s.path for s in rollout(model, NavEnv(data, store), eps, "sample").states])
    assert runs[0] == runs[1]
    assert np.mean([len(p) for p in runs[0]]) > 1


def test_expl_sample_is_greedy_or_uniform_and_ends_on_the_predicted_stop(world):
    """DUET expl_sample: expl_max_ratio 1 never explores (the greedy decisions of evaluation, without its final
    move to the best stop node); 0 always picks a uniformly random allowed action; both end on a predicted STOP."""
    data, store, model = world
    eps = data.episodes("train")
    env = NavEnv(data, store)
    greedy = rollout(model, env, eps, "argmax")
    torch.manual_seed(0)
    expl = rollout(model, env, eps, "expl_sample", expl_max_ratio=1.0)
    assert expl.log.chosen == greedy.log.chosen and expl.log.labels == greedy.log.labels
    assert expl.loss.item() > 0  # a training mode: the loss pass runs by default
    runs = []
    for _ in range(2):
        torch.manual_seed(4)
        res = rollout(model, env, eps, "expl_sample", expl_max_ratio=0.0)
        runs.append(res.log.chosen)
    assert runs[0] == runs[1]  # seeded by torch's RNG
    assert runs[0] != greedy.log.chosen
    # a training rollout that ends on the predicted STOP, wherever it stands (sample/teacher stop at the goal)
    last = {e: (vp, chosen) for e, vp, chosen in zip(res.log.episode, res.log.viewpoint, res.log.chosen, strict=True)}
    wrong_stops = [e for e, (vp, chosen) in last.items() if chosen is None and vp != res.states[e].episode.goal]
    steps = np.bincount(res.log.episode)
    assert any(steps[e] < 15 for e in wrong_stops)  # not just the max_steps cut-off
    assert all(res.states[e].viewpoint == last[e][0] for e in wrong_stops)


@pytest.mark.parametrize("feedback", ["sample", "expl_sample"])
def test_expert_mix_one_walks_the_expert_path_zero_is_on_policy(world, feedback):
    """DAgger's beta: 1 walks the expert's path (the teacher's decisions, on the policy's own rollout mode), 0 is
    the plain on-policy rollout (same RNG stream), and 0.5 is neither."""
    data, store, model = world
    eps = data.episodes("train")
    env = NavEnv(data, store)
    teacher = rollout(model, env, eps, "teacher")
    torch.manual_seed(5)
    mixed = rollout(model, env, eps, feedback, expert_mix=1.0)
    assert mixed.log.chosen == teacher.log.chosen and mixed.log.labels == teacher.log.labels
    assert [s.path for s in mixed.states] == [s.path for s in teacher.states]
    torch.manual_seed(5)
    plain = rollout(model, env, eps, feedback)
    torch.manual_seed(5)
    zero = rollout(model, env, eps, feedback, expert_mix=0.0)
    assert zero.log.chosen == plain.log.chosen
    torch.manual_seed(5)
    half = rollout(model, env, eps, feedback, expert_mix=0.5)
    assert half.log.chosen not in (plain.log.chosen, teacher.log.chosen)


@pytest.mark.parametrize("variant", ["plain", "fusion", "match"])
def test_batched_loss_pass_equals_the_sequential_decisions(world, variant):
    """The loss recomputed in one batched pass from the log = the per-step losses of the sequential forward,
    with the DUET local branch (dynamic fusion) and with the view-text match features too."""
    data, store, model = world
    if variant != "plain":
        torch.manual_seed(0)
        change = {"dynamic_fusion": True} if variant == "fusion" else {"match_bins": 4}
        model = GASAPolicy(dataclasses.replace(TINY, **change), store.d_model).eval()
    eps = data.episodes("train")[:6]
    res = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False)
    assert len(res.log) == res.decisions > len(eps)
    assert res.loss.item() == pytest.approx(sum(res.log.inline_ce), rel=1e-4)
    assert all(len(n) == len(r) and (n > 0).all() for n, r in zip(res.log.cand_node, res.log.cand_rows, strict=True))


@pytest.mark.parametrize("variant", ["plain", "fusion"])
def test_the_grad_rollout_trains_the_function_the_replay_trains(world, variant):
    """rollout(grad=True) (the DAgger loss from the forwards that chose the actions) has the loss and the
    gradients of the replay of its own log, dropout off; with dropout on its masks are the rollout's own."""
    data, store, _ = world
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, dropout=0.0, feat_dropout=0.0, dynamic_fusion=variant == "fusion")
    model = GASAPolicy(cfg, store.d_model).train()
    eps = data.episodes("train")[:6]
    env = NavEnv(data, store)
    torch.manual_seed(1)
    res = rollout(model, env, eps, "sample", bf16=False, grad=True)
    assert res.loss.requires_grad and len(res.log) > len(eps)
    res.loss.backward()
    inline = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    replayed = replay_loss(model, env, eps, res.log, bf16=False)
    replayed.backward()
    assert res.loss.item() == pytest.approx(replayed.item(), rel=1e-5)
    assert inline.keys() == {k for k, p in model.named_parameters() if p.grad is not None}
    # relative to the gradients' scale: sums in another order, and some entries (sprel.bias: a shift of every
    # score of a softmax row) are cancellations near zero
    scale = max(float(p.grad.abs().max()) for p in model.parameters() if p.grad is not None)
    for k, g in inline.items():
        diff = float((g - dict(model.named_parameters())[k].grad).abs().max())
        assert diff <= 1e-5 * scale, (k, diff, scale)
    with pytest.raises(ValueError, match="grad=True needs a feedback"):
        rollout(model, env, eps, "teacher", grad=True)


@pytest.mark.parametrize("window", [1, 3])
def test_match_features_reach_the_logits_and_vanish_when_blind(world, window):
    """match_bins > 0: the logged features are the step's `match_features` (row t of the grid) of the instruction
    read through `phrase_means` of match_window tokens, they change the decision logits (not a dead flag), and a
    blind environment's are all zero."""
    data, store, _ = world
    torch.manual_seed(0)
    model = GASAPolicy(dataclasses.replace(TINY, match_bins=4, match_window=window), store.d_model).eval()
    eps = data.episodes("train")[:4]
    env = NavEnv(data, store)
    res = rollout(model, env, eps, "argmax", with_loss=True, bf16=False)
    assert len(res.log.cand_match) == len(res.log)
    first = res.log.cand_match[0].reshape(len(res.log.cand_rows[0]), -1, 4)
    assert first[:, 0].any() and not first[:, 1:].any()  # decision 0 of episode 0 fills row 0 only
    views = env.unit_views(res.log.cand_rows[0])
    text = unit_rows(phrase_means(store.instruction_latents(eps[0].instr_id), window))
    np.testing.assert_array_equal(res.log.cand_match[0], match_features(views, text, 0, 4))
    if window > 1:  # the window changes what is read
        assert not np.array_equal(res.log.cand_match[0], match_features(views, env.unit_instruction(eps[0]), 0, 4))
    with torch.no_grad():
        model.match_linear.weight.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(1))  # LN: not a scale
    after = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False).loss.item()
    assert after != pytest.approx(res.loss.item(), rel=1e-3)
    blind = rollout(model, NavEnv(data, store, blind=True), eps, "argmax", with_loss=True, bf16=False)
    assert not any(m.any() for m in blind.log.cand_match)


def test_dynamic_fusion_uses_the_local_branch(world):
    """With dynamic_fusion the local branch's STOP logit changes the decision logits (it is not a dead flag)."""
    data, store, _ = world
    torch.manual_seed(0)
    model = GASAPolicy(dataclasses.replace(TINY, dynamic_fusion=True), store.d_model).eval()
    eps = data.episodes("train")[:4]
    before = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False).loss.item()
    with torch.no_grad():
        model.local_head.net[-1].bias.add_(3.0)
    after = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False).loss.item()
    assert after != pytest.approx(before, rel=1e-3)


def _backward_ops(t: torch.Tensor) -> set[str]:
    seen, todo, names = set(), [t.grad_fn], set()
    while todo:
        fn = todo.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        names.add(type(fn).__name__)
        todo.extend(f for f, _ in fn.next_functions)
    return names


def test_loss_pass_has_no_thread_order_dependent_backward(world):
    """Advanced indexing with repeated indices backpropagates through index_put(accumulate=True), which on CPU adds
    in thread order: with 2+ threads same-seed training drifted apart after a few iterations. The loss pass must
    gather with index_select (whose backward, index_add, is deterministic on CPU)."""
    data, store, model = world
    eps = data.episodes("train")[:6]
    loss = rollout(model.train(), NavEnv(data, store), eps, "teacher", bf16=False).loss
    ops = _backward_ops(loss)
    assert "IndexSelectBackward0" in ops  # the node-embedding gather is in the graph
    assert not {op for op in ops if op.startswith(("IndexBackward", "IndexPutBackward"))}, ops


def test_dropout_keeps_the_expected_share_scaled_and_is_seeded():
    from policy.layers import dropout

    x = torch.ones(200_000)
    torch.manual_seed(3)
    a = dropout(x, 0.4)
    kept = a != 0
    assert abs(kept.float().mean().item() - 0.6) < 0.005
    assert torch.allclose(a[kept], torch.full((int(kept.sum()),), 1 / 0.6))
    torch.manual_seed(3)
    assert torch.equal(dropout(x, 0.4), a)  # torch's seed fixes the mask
    assert not torch.equal(dropout(x, 0.4), a)  # and the stream moves on
    assert dropout(x, 0.4, training=False) is x and dropout(x, 0.0) is x
    g = torch.ones(1000, requires_grad=True)
    dropout(g, 0.5).sum().backward()
    assert set(g.grad.unique().tolist()) <= {0.0, 2.0}


def test_dropout_in_bf16_scales_like_fp32():
    from policy.layers import dropout

    x = torch.ones(50_000, dtype=torch.bfloat16)
    torch.manual_seed(0)
    a = dropout(x, 0.1)
    torch.manual_seed(0)
    b = dropout(x.float(), 0.1)
    assert a.dtype == torch.bfloat16
    assert torch.equal(a != 0, b != 0)  # same mask for the same seed
    assert torch.allclose(a.float(), b, rtol=1e-2)


def test_predict_keeps_the_episode_order_and_each_episode_is_its_own(tiny_world, tmp_path):
    """predict batches scan by scan; the output is in input order, and each trajectory is that of the episode
    evaluated alone (batch-mates only add masked padding)."""
    from policy.predict import predict

    store = LatentStore(write_random_store(tmp_path / "store", tiny_world, ["val_unseen", "val_seen"], d_model=16))
    data = DataDir(tiny_world)
    torch.manual_seed(0)
    model = GASAPolicy(TINY, store.d_model).eval()
    env = NavEnv(data, store)
    eps = [
        ep for pair in zip(data.episodes("val_unseen")[:6], data.episodes("val_seen")[:6], strict=True) for ep in pair
    ]
    assert len({ep.scan for ep in eps}) > 1 and eps != sorted(eps, key=lambda e: e.scan)  # scans interleave
    preds = predict(model, env, eps, batch_size=4, bf16=False)
    assert [p["instr_id"] for p in preds] == [ep.instr_id for ep in eps]
    alone = [predict(model, env, [ep], batch_size=1, bf16=False)[0] for ep in eps]
    assert preds == alone


def test_a_bounded_unit_cache_changes_no_feature(world):
    """NavEnv's unit-vector caches are bounded in bytes (`policy.byte_cache`); with a budget of one view row, the
    rollout's match features are those of the unbounded-enough default, and the caches stay within budget."""
    data, store, _ = world
    torch.manual_seed(0)
    model = GASAPolicy(dataclasses.replace(TINY, match_bins=4, match_window=3), store.d_model).eval()
    eps = data.episodes("train")[:4]
    ref = rollout(model, NavEnv(data, store), eps, "argmax", with_loss=True, bf16=False)
    small = NavEnv(data, store, cache_bytes=store.d_model * 4)  # one [d] float32 row, no instruction
    res = rollout(model, small, eps, "argmax", with_loss=True, bf16=False)
    assert len(res.log.cand_match) == len(ref.log.cand_match)
    for a, b in zip(res.log.cand_match, ref.log.cand_match, strict=True):
        np.testing.assert_array_equal(a, b)
    assert res.loss.item() == ref.loss.item()
    assert small._unit_views.nbytes <= store.d_model * 4 and len(small._unit_text) == 0


def test_byte_cache_evicts_the_least_recently_used():
    from policy.byte_cache import ByteCache

    c = ByteCache(max_bytes=3 * 8)  # three float64 scalars
    for k in "abc":
        c.put(k, np.full(1, ord(k), dtype=np.float64))
    assert c.lookup("a")[0] == ord("a")  # "a" is now the most recent; "b" the least
    c.put("d", np.zeros(1))
    assert "b" not in c and all(k in c for k in "acd") and c.nbytes == 24
    made = []
    assert c.get("e", lambda: made.append(1) or np.ones(2))[1] == 1.0 and "c" not in c and "a" not in c
    assert c.get("e", lambda: made.append(1) or np.ones(2)).shape == (2,) and made == [1]  # a hit: not made again
    big = c.get("huge", lambda: np.zeros(10))  # larger than the budget: returned, not kept
    assert big.shape == (10,) and "huge" not in c and c.nbytes == 24
    with pytest.raises(ValueError, match="max_bytes"):
        ByteCache(-1)


@pytest.mark.parametrize("change", [{}, {"match_bins": 2, "match_only": True}, {"dynamic_fusion": True}])
def test_view_cache_changes_no_decision_and_merges_each_view_once(world, monkeypatch, change):
    """Greedy rollouts with a `ViewEmbeddingCache` (what `predict` runs) score every decision as without it, and
    a second call through the same cache merges no view again; a match-only policy merges none at all."""
    data, store, _ = world
    torch.manual_seed(0)
    model = GASAPolicy(dataclasses.replace(TINY, **change), store.d_model).eval()
    eps = data.episodes("val_unseen")
    merges, logits = [], []
    merge, score = model.merge_views, model.score_nodes

    def merge_spy(views):
        merges.append(len(views))
        return merge(views)

    def score_spy(graph, memory, local=None):
        out = score(graph, memory, local)
        logits.append(out)
        return out

    monkeypatch.setattr(model, "merge_views", merge_spy)
    monkeypatch.setattr(model, "score_nodes", score_spy)
    runs = {}
    cache = ViewEmbeddingCache()
    for name, vc in (("plain", None), ("cached", cache), ("again", cache)):
        merges.clear(), logits.clear()
        res = rollout(model, NavEnv(data, store), eps, "argmax", bf16=False, view_cache=vc)
        runs[name] = (res.trajectories(), list(logits), sum(merges))
    plain, cached, again = runs["plain"], runs["cached"], runs["again"]
    assert cached[0] == plain[0] == again[0]
    assert len(cached[1]) == len(plain[1])
    for a, b in zip(cached[1], plain[1], strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    if change.get("match_only"):
        assert plain[2] == cached[2] == again[2] == 0 and len(cache) == 0
    else:
        assert cached[2] == len(cache) < plain[2]  # each distinct view once, against once per sighting
        assert again[2] == 0


def test_view_cache_refuses_a_model_in_training_mode(world):
    data, store, model = world
    model.train()
    with pytest.raises(ValueError, match="training mode"):
        rollout(model, NavEnv(data, store), data.episodes("val_unseen"), "argmax", view_cache=ViewEmbeddingCache())
