import io

import numpy as np
import pytest
from gallery_world import write_world
from PIL import Image

from pipeline.gallery.job import VisualizeConfig, load_views
from pipeline.gallery.maps import PANEL_IN, TEXT_IN, MapPainter, fit_limits, floors_touched, runs_on_floor
from pipeline.r2r.datadir import DataDir


@pytest.fixture
def house(tmp_path):
    data, a, b = write_world(tmp_path)
    views, _, _ = load_views(VisualizeConfig((a, b), "val", data, tmp_path / "out"), DataDir(data))
    return DataDir(data), {v.instr_id: v for v in views}


def test_runs_on_floor_keep_the_moves_that_touch_it():
    floor = np.array([0, 0, 0, 1, 1])
    assert runs_on_floor([0, 1, 2, 3, 4], floor, 0) == [[0, 1, 2, 3]]  # the stair move shows on both floors
    assert runs_on_floor([0, 1, 2, 3, 4], floor, 1) == [[2, 3, 4]]
    assert runs_on_floor([3, 4, 3, 2, 1], floor, 1) == [[3, 4, 3, 2]]
    assert runs_on_floor([1, 1], floor, 0) == [[1]] and runs_on_floor([1, 1], floor, 1) == []
    assert runs_on_floor([0, 3, 4, 3, 0], floor, 0) == [[0, 3], [3, 0]]  # up the stairs and back down


def test_fit_limits_widen_the_short_side_to_the_panel():
    lo, hi = fit_limits(np.array([0.0, 0.0]), np.array([10.0, 2.0]), 1.0)
    assert lo == pytest.approx([0.0, -4.0]) and hi == pytest.approx([10.0, 6.0])
    lo, hi = fit_limits(np.array([0.0, 0.0]), np.array([2.0, 10.0]), 0.5)
    assert lo == pytest.approx([-9.0, 0.0]) and hi == pytest.approx([11.0, 10.0])


def test_the_picture_has_a_panel_per_floor_the_routes_touch(house):
    data, views = house
    g = data.graph("house")
    painter = MapPainter(dpi=50)
    levels, floor = painter.floors(g)
    assert levels == pytest.approx([0.0, 3.0]) and floor.tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert floors_touched(views["1_0"], g, floor) == (0, 1)
    assert floors_touched(views["2_0"], g, floor) == (0,)
    for iid, n in (("1_0", 2), ("2_0", 1)):
        size = Image.open(io.BytesIO(painter.png(views[iid], g))).size
        assert size == (round((PANEL_IN * n + TEXT_IN) * 50), round(4.8 * 50))


def test_a_reused_figure_draws_an_episode_exactly_as_a_fresh_one(house):
    data, views = house
    g = data.graph("house")
    painter = MapPainter(dpi=40)
    first = painter.png(views["1_0"], g)
    painter.png(views["1_1"], g)  # same figure (same floors), other routes and texts
    assert painter.png(views["1_0"], g) == first
    assert MapPainter(dpi=40).png(views["1_0"], g) == first
    assert painter.png(views["1_1"], g) != first
    assert len(painter._canvases) == 1


def test_the_figure_cache_is_bounded(house):
    data, views = house
    g = data.graph("house")
    painter = MapPainter(dpi=30, cache=1)
    painter.png(views["1_0"], g)
    painter.png(views["2_0"], g)  # another set of floors: a second figure, the first one dropped
    assert list(painter._canvases) == [("house", (0,), 2)]
