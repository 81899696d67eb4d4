"""`navgpt2 visualize` through the real CLI on the two-storey world of gallery_world.py."""

import json
import re

import numpy as np
import pytest
from gallery_world import write_world
from PIL import Image
from typer.testing import CliRunner

from cli import app
from pipeline.gallery.views import route_view_indices, view_index_towards
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.predictions import read_predictions
from pipeline.r2r.scoring import score_trajectories


def _run(*args) -> str:
    r = CliRunner().invoke(app, ["visualize", *map(str, args)])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture
def gallery(tmp_path):
    data, a, b = write_world(tmp_path)
    out = tmp_path / "gallery"
    summary = _run("--predictions", a, "--predictions", b, "--split", "val", "--data-dir", data, "--out", out)
    return data, a, b, out, summary


def test_the_gallery_holds_every_episode_with_the_scorers_metrics(gallery):
    data, a, b, out, summary = gallery
    assert summary.startswith("3 episodes of val, 2 agents")
    manifest = json.loads((out / "gallery.json").read_text())
    assert [x["label"] for x in manifest["agents"]] == ["A.json", "B.json"]
    d = DataDir(data)
    eps = d.episodes("val")
    for k, path in enumerate((a, b)):
        report = score_trajectories("val", read_predictions(path, eps, d.graph)[0], eps, d)
        assert {i: e["per_agent"][k] for i, e in manifest["episodes"].items()} == report.per_episode
        assert manifest["agents"][k]["metrics"] == report.metrics
    assert [e["per_agent"][1]["SR"] for e in manifest["episodes"].values()] == [0.0, 1.0, 1.0]
    for iid in ("1_0", "1_1", "2_0"):
        assert Image.open(out / "episodes" / f"{iid}.png").format == "PNG"
    page = (out / "index.html").read_text()
    assert len(re.findall(r"<div class='card'", page)) == 3
    assert "walk back to the front door &lt;/script&gt; &amp; &lt;b&gt;" in page  # escaped in the card
    blob = page.split("<script type='application/json' id='gallery-data'>")[1].split("</script>")[0]
    assert json.loads(blob)["agents"] == ["A.json", "B.json"]  # the embedded '</' cannot close the script


def test_a_rerun_replaces_its_own_gallery_whole(gallery):
    data, a, b, out, _ = gallery
    (out / "episodes" / "stale.png").write_bytes(b"old")
    _run("--predictions", b, "--split", "val", "--data-dir", data, "--out", out, "--limit", "1")
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["1_0.png"]
    assert [x["label"] for x in json.loads((out / "gallery.json").read_text())["agents"]] == ["B.json"]


def test_only_the_episodes_every_file_predicts_are_shown(tmp_path):
    data, a, b = write_world(tmp_path)
    partial = tmp_path / "preds" / "partial.json"
    partial.write_text(json.dumps(json.loads(b.read_text())[1:]))
    summary = _run(
        "--predictions", a, "--predictions", partial, "--split", "val", "--data-dir", data, "--out", tmp_path / "g"
    )
    assert summary.startswith("2 episodes of val")
    assert sorted(json.loads((tmp_path / "g" / "gallery.json").read_text())["episodes"]) == ["1_1", "2_0"]


def test_view_indices_face_the_next_viewpoint(tmp_path):
    data, _, _ = write_world(tmp_path)
    g = DataDir(data).graph("house")
    # a -> b is +y (heading 0: view 12), b -> c is +x (90 deg: view 15), c -> b is -x (270 deg: view 21)
    assert route_view_indices(g, ["a", "b", "b", "c"]) == [("a", 12), ("b", 15), ("c", 15)]
    assert route_view_indices(g, ["c", "b"]) == [("c", 21), ("b", 21)]
    assert view_index_towards(np.radians(359)) == 12 and view_index_towards(np.radians(44)) == 13


def test_step_views_from_an_image_dir(tmp_path):
    data, a, b = write_world(tmp_path)
    images = tmp_path / "views"
    for k, vp in enumerate(("a", "b", "c", "s", "u1", "u2", "u3")):
        (images / "house" / vp).mkdir(parents=True)
        for ix in range(12, 24):
            Image.fromarray(np.full((48, 64, 3), 10 * k + ix, np.uint8)).save(images / "house" / vp / f"{ix:02d}.png")
    out = tmp_path / "g"
    _run("--predictions", a, "--predictions", b, "--split", "val", "--data-dir", data, "--out", out, "--views", images)
    page = (out / "episodes" / "1_0.html").read_text()
    # reference 6 stops, A the same 6, B 3 (a, b, c)
    assert page.count("<img src='data:image/png;base64,") == 6 + 6 + 3
    assert "href='episodes/1_0.html'" in (out / "index.html").read_text()
