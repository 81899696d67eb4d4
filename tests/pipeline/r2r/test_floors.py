import numpy as np
import pytest
from conftest import real_data

from pipeline.r2r.floors import floor_heights, floor_levels, floor_of
from pipeline.r2r.graph import NavGraph


def _graph(z, heights=None) -> NavGraph:
    n = len(z)
    pos = np.zeros((n, 3))
    pos[:, 2] = z
    vps = tuple(f"v{i}" for i in range(n))
    return NavGraph("s", vps, pos, tuple(() for _ in range(n)), heights=None if heights is None else np.array(heights))


def test_two_storeys_and_a_staircase_between():
    # ground floor 0 m (4 viewpoints), stairs at 1.0 and 2.0 m (one each), upper floor at 3.0 m (3 viewpoints)
    h = np.array([0.0, 0.1, -0.1, 0.0, 1.0, 2.0, 3.0, 3.1, 2.9])
    assert floor_levels(h) == pytest.approx([0.0, 3.0])
    levels, floor = floor_of(_graph(h + 1.5, [1.5] * 9))
    assert levels == pytest.approx([0.0, 3.0])
    assert floor.tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1]  # each stair viewpoint joins the nearer storey


def test_a_split_level_a_metre_up_is_one_floor():
    assert floor_levels(np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])) == pytest.approx([0.0])


def test_too_few_viewpoints_make_no_level_of_their_own():
    # two viewpoints 5 m up (fewer than MIN_FLOOR_VIEWPOINTS) join the ground floor
    assert floor_levels(np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0])) == pytest.approx([0.0])
    assert floor_levels(np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0])) == pytest.approx([0.0, 5.0])


def test_floor_height_is_camera_z_minus_its_height_with_missing_heights_filled_by_the_median():
    g = _graph([1.5, 4.7, 1.2], [1.5, np.nan, 1.2])
    assert floor_heights(g) == pytest.approx([0.0, 4.7 - 1.35, 0.0])
    assert floor_heights(_graph([1.5, 4.5])) == pytest.approx([1.5, 4.5])  # no heights at all: z itself


def test_one_viewpoint_is_one_floor():
    levels, floor = floor_of(_graph([1.5], [1.5]))
    assert levels == pytest.approx([0.0]) and floor.tolist() == [0]


@pytest.mark.realdata
def test_real_scans_split_into_their_storeys():
    from pipeline.r2r.datadir import DataDir

    data = DataDir(real_data("R2R"))
    levels, floor = floor_of(data.graph("2azQ1b91cZZ"))
    assert len(levels) == 2 and np.bincount(floor).tolist() == [160, 55]
    assert len(floor_of(data.graph("oLBMNvg9in8"))[0]) == 4
    assert len(floor_of(data.graph("Z6MFQCViBuw"))[0]) == 1
    # "Go up all the stairs and stop on the rug at the top": starts on the lower floor, ends on the upper one
    ep = next(e for e in data.episodes("val_unseen") if e.instr_id == "2211_0")
    g = data.graph(ep.scan)
    levels, floor = floor_of(g)
    assert (floor[g.index[ep.start]], floor[g.index[ep.goal]]) == (0, 1)
