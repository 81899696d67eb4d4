"""`navgpt2 extract --images mp3d:DIR`: latents straight from the Matterport3D skyboxes, with their hashes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from conftest import write_feature_world, write_skyboxes
from PIL import Image

from pipeline.common.errors import InputError
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.store.extract import ExtractConfig, run_extract
from pipeline.store.images import SkyboxSource
from pipeline.store.latents import LatentStore


def test_mp3d_latents_equal_those_of_the_same_views_as_image_files(tmp_path, tiny_backbone):
    world = write_feature_world(tmp_path / "data")  # scan 'zig', viewpoints v0..v5, split val_seen
    scans = tmp_path / "scans"
    write_skyboxes(scans, "zig", [f"v{i}" for i in range(6)], face=16)
    source = SkyboxSource(scans, world)
    views = tmp_path / "views"  # the same renders as an image folder: {scan}/{viewpoint}/{ix:02d}.png
    graph = DataDir(world).graph("zig")
    for i in range(6):
        (views / "zig" / f"v{i}").mkdir(parents=True)
        ix = sorted({c.view_index for c in viewpoint_candidates(graph, f"v{i}")})  # the views extract reads
        for k, img in zip(ix, source.load("zig", f"v{i}", ix).pixels, strict=True):
            Image.fromarray(img).save(views / "zig" / f"v{i}" / f"{k:02d}.png")
    stores, cfgs = {}, {}
    for name, images in (("mp3d", f"mp3d:{scans}"), ("dir", str(views))):
        stores[name] = tmp_path / f"{name}.zarr"
        cfgs[name] = ExtractConfig(
            "val_seen", world, stores[name], backbone_path=tiny_backbone, images=images, dtype="fp32"
        )
    # a truncated skybox stops the extraction with one InputError; once it is fixed, the same command resumes
    sky = scans / "zig" / "matterport_skybox_images" / "v1_skybox_small.jpg"
    good = sky.read_bytes()
    sky.write_bytes(good[: len(good) // 2])
    with pytest.raises(InputError, match="v1_skybox_small.jpg: unreadable skybox JPEG"):
        run_extract(cfgs["mp3d"])
    sky.write_bytes(good)
    assert run_extract(cfgs["mp3d"]).resumed
    run_extract(cfgs["dir"])
    a, b = LatentStore(stores["mp3d"]), LatentStore(stores["dir"])
    assert a.n_views == b.n_views > 0
    rows = list(range(a.n_views))
    assert np.array_equal(a.view_latents(rows), b.view_latents(rows))
    m = a.manifest
    assert m["image_source"]["kind"] == "mp3d"
    sky = {k: v for k, v in m["inputs"].items() if k.startswith("skybox/")}
    read = sorted({vp for _, vp, _ in a.view_row})  # the viewpoints whose skyboxes were rendered
    assert sorted(sky) == [f"skybox/zig/matterport_skybox_images/{vp}_skybox_small.jpg" for vp in read]
    path = scans / "zig" / "matterport_skybox_images" / "v1_skybox_small.jpg"
    assert (
        sky["skybox/zig/matterport_skybox_images/v1_skybox_small.jpg"]
        == hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    )
