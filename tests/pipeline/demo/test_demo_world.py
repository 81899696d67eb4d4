"""The demo world: deterministic, readable by the data-dir readers, R2R-like, landmarks visible on the path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.errors import InputError
from pipeline.demo import generate_world
from pipeline.demo.geometry import build_scene, object_visible
from pipeline.demo.language import travel_headings
from pipeline.r2r.candidates import scan_candidates
from pipeline.r2r.datadir import SPLITS, DataDir


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "world"
    generate_world(out, seed=3, size="tiny")
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(world_dir, tmp_path):
    again = tmp_path / "again"
    generate_world(again, seed=3, size="tiny")
    assert _files(again) == _files(world_dir)


def test_other_seed_differs_and_existing_world_is_reused(world_dir, tmp_path):
    other = tmp_path / "other"
    generate_world(other, seed=4, size="tiny")
    assert _files(other) != _files(world_dir)
    stats = generate_world(world_dir, seed=3, size="tiny")  # same seed/size: reused, not rewritten
    assert stats.seed == 3 and stats.houses == 5
    with pytest.raises(InputError):
        generate_world(world_dir, seed=5, size="tiny")


def test_more_houses_keep_the_first_ones():
    """`--size large` claims its first houses are the default world's training houses: houses are drawn in
    order from one generator, so a longer list starts with the shorter one."""
    from dataclasses import replace

    from pipeline.demo.world import SIZES, make_houses

    small = replace(SIZES["tiny"], train_houses=1, unseen_houses=0, test_houses=1)
    big = replace(small, train_houses=3)
    a, b = make_houses(7, small), make_houses(7, big)
    assert [h.scan for h in b[:2]] == [h.scan for h in a]
    assert b[1].world == a[1].world and b[1].edges == a[1].edges
    assert len({h.scan for h in b}) == 4


def test_layout_and_stats(world_dir):
    stats = json.loads((world_dir / "world" / "stats.json").read_text())
    scans = (world_dir / "connectivity" / "scans.txt").read_text().split()
    assert len(scans) == stats["houses"] == 5
    assert all(len(s) == 12 and s.isalnum() and s.islower() for s in scans)
    for name in ("NavGPT_train.json", "NavGPT_val.json", *(f"R2R_{s}.json" for s in SPLITS)):
        assert (world_dir / "annotations" / name).is_file()
    assert stats["episodes"]["train"] >= 60 and stats["episodes"]["val_unseen"] >= 20


def test_readers_load_everything_and_candidates_work(world_dir):
    dd = DataDir(world_dir)
    for scan in dd.scans():
        graph = dd.graph(scan)
        assert len(graph.viewpoints) > 10
        cands = scan_candidates(graph)
        assert all(len(c) >= 1 for c in cands.values())
        for vp, cs in cands.items():  # every graph neighbour is a candidate
            assert {c.viewpoint for c in cs} == {graph.viewpoints[j] for j in graph.neighbours[graph.index[vp]]}
        import networkx as nx

        assert nx.is_connected(graph.nx_graph)
    for split in SPLITS:
        assert len(dd.episodes(split)) > 0
    assert all(len(e.path) == 1 and e.distance_m is None for e in dd.episodes("test"))


def test_poses_and_heights(world_dir):
    scan = DataDir(world_dir).scans()[0]
    recs = json.loads((world_dir / "connectivity" / f"{scan}_connectivity.json").read_text())
    world = json.loads((world_dir / "world" / f"{scan}.json").read_text())
    assert all(len(r["image_id"]) == 32 and int(r["image_id"], 16) >= 0 for r in recs)
    assert {r["image_id"] for r in recs} == {v["id"] for v in world["viewpoints"]}
    z = np.array([r["pose"][11] for r in recs])
    assert set(np.round(z[[not v["stairs"] for v in world["viewpoints"]]], 3)) <= {1.5, 4.5}
    assert world["levels"] == 2 and z.max() == pytest.approx(4.5)  # the first house has stairs


def test_paths_are_r2r_like(world_dir):
    dd = DataDir(world_dir)
    train_scans = {e.scan for e in dd.episodes("train")}
    assert {e.scan for e in dd.episodes("val_seen")} <= train_scans
    assert not {e.scan for e in dd.episodes("val_unseen")} & train_scans
    assert not {e.scan for e in dd.episodes("test")} & train_scans
    for split in ("train", "val_seen", "val_unseen"):
        recs = json.loads(dd.annotation_path(split).read_text())
        for r in recs:
            g = dd.graph(r["scan"])
            assert 4 <= len(r["path"]) <= 7
            assert 5.0 <= r["distance"] <= 20.0
            assert len(r["instructions"]) == 3 and len(set(r["instructions"])) == 3
            assert 0 <= r["heading"] < 2 * math.pi
            assert r["path"] == g.shortest_path(r["path"][0], r["path"][-1])
            length = sum(g.distance(a, b) for a, b in zip(r["path"], r["path"][1:], strict=False))
            assert r["distance"] == pytest.approx(length, abs=1e-3)
    seen = {(e.scan, e.path) for e in dd.episodes("val_seen")}
    assert not seen & {(e.scan, e.path) for e in dd.episodes("train")}


def test_named_objects_are_visible_along_the_path(world_dir):
    dd = DataDir(world_dir)
    checked = 0
    for split in ("train", "val_unseen"):
        for r in json.loads(dd.annotation_path(split).read_text()):
            world = json.loads((world_dir / "world" / f"{r['scan']}.json").read_text())
            scene = build_scene(world)
            g = dd.graph(r["scan"])
            pos = np.array([g.positions[g.index[v]] for v in r["path"]])
            heads = travel_headings(pos)
            for text in r["instructions"]:
                for obj in world["objects"]:
                    if f"{obj['colour']} {obj['type']}" not in text:
                        continue
                    same = [o for o in world["objects"] if (o["colour"], o["type"]) == (obj["colour"], obj["type"])]
                    assert any(
                        object_visible(scene, world, pos[k], heads[k], o["id"]) for o in same for k in range(len(pos))
                    ), (text, obj)
                    checked += 1
    assert checked > 20


def test_navgpt_stage1_records(world_dir):
    dd = DataDir(world_dir)
    recs = json.loads((world_dir / "annotations" / "NavGPT_train.json").read_text())
    assert len(recs) > 20 and len({r["sample_id"] for r in recs}) == len(recs)
    for r in recs:
        g = dd.graph(r["scan"])
        cands = {c.viewpoint: c for c in scan_candidates(g)[r["viewpoint"]]}
        assert set(r["candidate"]) == set(cands)
        for key, c in r["candidate"].items():
            assert c["viewID"] == cands[key].view_index and -180 <= c["heading"] <= 180
        assert len(r["llm_thought"]) > 100 and r["instruction"]


def test_instructions_are_varied(world_dir):
    stats = json.loads((world_dir / "world" / "stats.json").read_text())
    assert stats["vocabulary"] > 80
    assert stats["plausible_share"] > 0.5


def test_augmentation_adds_training_paths_only_and_leaves_the_world_alone(world_dir, tmp_path):
    import shutil

    from pipeline.demo.augment import write_augmentation

    work = tmp_path / "w"
    shutil.copytree(world_dir, work)
    before = {p.relative_to(work): p.read_bytes() for p in work.rglob("*") if p.is_file()}
    aug, n_paths = write_augmentation(work, 5)
    after = {p.relative_to(work): p.read_bytes() for p in work.rglob("*") if p.is_file()}
    assert set(after) - set(before) == {aug.relative_to(work)}
    assert all(after[k] == v for k, v in before.items())  # the world's own files are untouched
    data = DataDir(work)
    eps = data.episodes_from_file(aug)  # validated against the graphs like any annotation file
    records = json.loads(aug.read_text())
    train_scans = {ep.scan for ep in data.episodes("train")}
    assert {r["scan"] for r in records} <= train_scans  # training houses only (3 in the tiny world)
    assert 3 * 5 - 3 <= len(records) <= 3 * 5 and len(eps) == 3 * len(records) and n_paths == len(records)
    val_seen = {
        (r["scan"], tuple(r["path"])) for r in json.loads((work / "annotations" / "R2R_val_seen.json").read_text())
    }
    assert not val_seen & {(r["scan"], tuple(r["path"])) for r in records}
    world_ids = {ep.instr_id for s in ("train", "val_seen", "val_unseen") for ep in data.episodes(s)}
    assert not world_ids & {ep.instr_id for ep in eps}
    again = tmp_path / "again"
    shutil.copytree(world_dir, again)
    assert write_augmentation(again, 5)[0].read_bytes() == aug.read_bytes()  # deterministic in the world's seed


def test_reading_with_and_without_vision():
    """The blind reading keeps turn words and stairs only; the seeing one tells rooms and objects apart too."""
    from pipeline.demo.language import Segment, reading

    world = {"objects": [{"colour": "red", "type": "table"}, {"colour": "pink", "type": "sofa"}]}
    base = [
        Segment("start", 0, "kitchen", -1, "left"),
        Segment("enter_obj", 2, "bedroom", 0, ""),
        Segment("turn_obj", 3, "bedroom", 1, "right"),
        Segment("stairs_up", 4, "stairs", -1, ""),
        Segment("stop_obj", 5, "bedroom", 1, ""),
    ]
    assert reading(world, base, blind=True) == (("start", "left"), ("turn", "right"), ("stairs_up",))
    assert reading(world, base, blind=False)[1] == ("enter_obj", "bedroom", "red table", "")
    other_room = [base[0], base[1]._replace(room="office", obj=1), *base[2:]]
    other_step = [base[0], base[1]._replace(step=1), *base[2:]]  # where a segment falls is not said
    other_turn = [base[0]._replace(turn="right"), *base[1:]]
    assert reading(world, other_room, True) == reading(world, base, True) != reading(world, other_turn, True)
    assert reading(world, other_room, False) != reading(world, base, False) == reading(world, other_step, False)


def test_instruction_ceiling_on_a_tiny_world(world_dir):
    """benchmarks/instruction_ceiling.py: the reference path is always one of its consistent alternatives, and a
    blind reading never singles out fewer paths than the seeing one (it keeps less of each segment)."""
    import importlib.util

    script = Path(__file__).parents[3] / "benchmarks" / "instruction_ceiling.py"
    spec = importlib.util.spec_from_file_location("instruction_ceiling", script)
    ceiling = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ceiling)
    houses, world = ceiling.load_world(world_dir)
    assert world == {"seed": 3, "size": "tiny"}
    records = json.loads((world_dir / "annotations" / "R2R_val_unseen.json").read_text())
    for r in records:
        house = houses[r["scan"]]
        idx = {v["id"]: i for i, v in enumerate(house.world["viewpoints"])}
        c = ceiling.episode_ceilings(house, [idx[v] for v in r["path"]], r["heading"])
        assert 1 <= c["consistent_vision"] <= c["consistent_blind"]
        assert c["vision"] > 0 and c["vision_prior"] > 0  # the reference itself succeeds and fits the prior
        path = [idx[v] for v in r["path"]]
        assert ceiling.departures(house, path, path, r["heading"]) == ("success", -1, "")
        assert ceiling.departures(house, path, path[:1], r["heading"])[0] in ("stopped early on the path", "success")
    from pipeline.demo.captions import DemoLabeller

    labeller = DemoLabeller(world_dir)
    firsts = [ceiling.first_decision(labeller, ep) for ep in labeller.data.episodes("train")[:30]]
    assert any(unique for unique, _, _ in firsts)
    for unique, acc, chance in firsts:
        assert unique == np.isnan(acc) == np.isnan(chance)
        assert unique or (0.0 <= acc <= 1.0 and 0 < chance <= 0.5)
