import math

import numpy as np
import pytest

from pipeline.r2r.metrics import aggregate, dtw, episode_metrics

# a line a(0) - b(1) - c(3) - d(6) metres, indices 0..3, plus e 10 m off b's side (index 4, via b)
POS = np.array([0.0, 1.0, 3.0, 6.0])
D = np.zeros((5, 5))
D[:4, :4] = np.abs(POS[:, None] - POS[None, :])
D[4, :4] = D[:4, 4] = 10.0 + D[1, :4]
D[4, 4] = 0.0


def test_identical_path_is_perfect():
    m = episode_metrics([0, 1, 2, 3], [0, 1, 2, 3], D)
    assert m == pytest.approx(
        {"TL": 6.0, "NE": 0.0, "SR": 1.0, "OSR": 1.0, "SPL": 1.0, "nDTW": 1.0, "sDTW": 1.0, "CLS": 1.0}
    )


def test_stop_short_by_exactly_three_metres_fails_strictly():
    m = episode_metrics([0, 1, 2], [0, 1, 2, 3], D)
    assert m["NE"] == 3.0 and m["SR"] == 0.0 and m["OSR"] == 0.0 and m["SPL"] == 0.0


def test_overshoot_and_come_back():
    # a b c d c d: TL = 1 + 2 + 3 + 3 + 3 = 12, success, SPL = 6 / 12
    m = episode_metrics([0, 1, 2, 3, 2, 3], [0, 1, 2, 3], D)
    assert m["TL"] == pytest.approx(12.0)
    assert m["SR"] == 1.0 and m["SPL"] == pytest.approx(0.5)
    # DTW: the extra (c, d) pair aligns to d and c at costs 3 and 0 -> DTW 3
    assert dtw([0, 1, 2, 3, 2, 3], [0, 1, 2, 3], D) == pytest.approx(3.0)
    assert m["nDTW"] == pytest.approx(math.exp(-3.0 / 12.0))
    assert m["sDTW"] == pytest.approx(math.exp(-3.0 / 12.0))
    # PC = 1 (every gt node visited); EPL = 6, LS = 6 / (6 + 6)
    assert m["CLS"] == pytest.approx(0.5)


def test_oracle_success_and_repeated_nodes():
    # walk to d then wander off to e: NE = d(e, d) = 15, OSR = 1 (d was visited); a repeated node adds 0
    m = episode_metrics([0, 0, 1, 2, 3, 4], [0, 1, 2, 3], D)
    assert m["TL"] == pytest.approx(1 + 2 + 3 + 15.0)
    assert m["NE"] == pytest.approx(15.0) and m["SR"] == 0.0 and m["OSR"] == 1.0


def test_wrong_branch_cls_and_ndtw_by_hand():
    # path a b e, gt a b c: PC = mean(exp(0), exp(0), exp(-2/3)); TL = 11, L_gt = 3
    m = episode_metrics([0, 1, 4], [0, 1, 2], D)
    pc = (2 + math.exp(-2.0 / 3.0)) / 3
    epl = pc * 3.0
    assert m["CLS"] == pytest.approx(pc * epl / (epl + abs(epl - 11.0)))
    # DTW: a-a 0, b-b 0, then e vs c: cost d(e, c) = 12  -> DTW 12
    assert m["nDTW"] == pytest.approx(math.exp(-12.0 / 9.0))


def test_aggregate_reports_percent():
    rows = [episode_metrics([0, 1, 2, 3], [0, 1, 2, 3], D), episode_metrics([0, 1, 2], [0, 1, 2, 3], D)]
    agg = aggregate(rows)
    assert agg["SR"] == pytest.approx(50.0) and agg["NE"] == pytest.approx(1.5) and agg["TL"] == pytest.approx(4.5)
