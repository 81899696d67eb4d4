"""The demo renderer: shape, determinism, exact culling, the visibility memo, and a big object seen straight on
fills the image centre."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo import DemoRenderer, generate_world
from pipeline.demo.geometry import _object_visible, build_scene, cast, object_visible
from pipeline.demo.render import camera_rays, shade
from pipeline.store.images import RendererSource


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "world"
    generate_world(out, seed=1, size="tiny")
    return out


def _scan(world_dir: Path) -> str:
    return (world_dir / "connectivity" / "scans.txt").read_text().split()[0]


def test_shape_dtype_and_determinism(world_dir):
    scan = _scan(world_dir)
    r = DemoRenderer(world_dir)
    vp = json.loads((world_dir / "world" / f"{scan}.json").read_text())["viewpoints"][0]["id"]
    a = r.render(scan, vp, 0.5, 0.0, 224, 168)
    assert a.shape == (168, 224, 3) and a.dtype == np.uint8
    assert np.array_equal(a, DemoRenderer(world_dir).render(scan, vp, 0.5, 0.0, 224, 168))
    assert r.render(scan, vp, 0.5, 0.0, 31, 17).shape == (17, 31, 3)
    assert not np.array_equal(a, r.render(scan, vp, 2.5, 0.0, 224, 168))
    assert len(np.unique(a.reshape(-1, 3), axis=0)) >= 3  # walls, floor, ceiling at least


def test_renderer_source_and_fingerprint(world_dir):
    scan = _scan(world_dir)
    r = DemoRenderer(world_dir)
    vp = json.loads((world_dir / "world" / f"{scan}.json").read_text())["viewpoints"][0]["id"]
    batch = RendererSource(r).load(scan, vp, list(range(36)))
    assert batch[0].shape == (36, 168, 224, 3)
    assert r.fingerprint().startswith("demo-render-") and r.fingerprint() == DemoRenderer(world_dir).fingerprint()


def test_looking_at_an_object_shows_its_colour(world_dir):
    checked = 0
    for scan in (world_dir / "connectivity" / "scans.txt").read_text().split():
        world = json.loads((world_dir / "world" / f"{scan}.json").read_text())
        scene = build_scene(world)
        r = DemoRenderer(world_dir)
        for obj in world["objects"]:
            if obj["shape"] != "box" or obj["wall_mounted"] or obj["size"][2] < 0.8:
                continue
            c = np.array(obj["center"])
            for vp in world["viewpoints"]:
                eye = np.array(vp["position"])
                v = c - eye
                if vp["room"] != obj["room"] or not 1.5 <= np.linalg.norm(v[:2]) <= 4.0:
                    continue
                _, _, ids = cast(scene, eye, v[None])
                if ids[0] != obj["id"]:
                    continue
                heading = math.atan2(v[0], v[1]) % (2 * math.pi)
                elevation = math.atan2(v[2], np.linalg.norm(v[:2]))
                img = r.render(scan, vp["id"], heading, elevation, 224, 168).astype(float)
                centre = np.median(img[82:86, 110:114].reshape(-1, 3), axis=0)
                rgb = np.array(obj["rgb"], dtype=float)
                err = min(np.abs(centre - rgb * f).max() for f in np.linspace(0.4, 1.0, 61))
                assert err < 12, (obj, centre)
                checked += 1
                break
    assert checked >= 5


def test_object_visible_memo_answers_as_the_ray_cast(world_dir):
    scan = _scan(world_dir)
    world = json.loads((world_dir / "world" / f"{scan}.json").read_text())
    scene = build_scene(world)
    answers = []
    for vp in world["viewpoints"][:6]:
        eye = np.array(vp["position"])
        for obj in world["objects"]:
            for heading in (0.0, 1.6, 3.1, 4.7):
                direct = _object_visible(scene, world, eye, heading, obj["id"], np.radians(60), 9.0)
                assert object_visible(scene, world, eye, heading, obj["id"]) == direct
                assert object_visible(scene, world, eye, heading, obj["id"]) == direct  # from the memo
                answers.append(direct)
    assert len(scene.visible_memo) == len(answers)  # one entry per distinct question
    assert any(answers) and not all(answers)


def test_strip_render_equals_one_cast_of_the_viewpoints_rooms(world_dir):
    r = DemoRenderer(world_dir, scale=1)
    scan = _scan(world_dir)
    world, _, eyes = r.world(scan)
    for vp in world["viewpoints"][:4]:
        local, _ = r.local_scene(scan, vp["id"])
        for heading, elevation in ((0.0, 0.0), (2.2, 0.52), (4.4, -0.52), (6.1, 0.3)):
            t, rgb, _ = cast(local, eyes[vp["id"]], camera_rays(heading, elevation, 64, 48))  # no arc culling
            full = shade(t, rgb).reshape(48, 64, 3)
            assert np.array_equal(r.render(scan, vp["id"], heading, elevation, 64, 48), full)
