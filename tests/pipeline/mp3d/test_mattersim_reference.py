"""Our renders against the real MatterSim's (../shared/data/mattersim_render: 72 discretised + 12 free views)."""

from __future__ import annotations

import pytest
from conftest import real_data

from pipeline.mp3d.reference import compare_reference


@pytest.mark.realdata
def test_every_reference_view_matches_mattersim():
    ref = real_data("mattersim_render")
    results = compare_reference(ref, real_data("R2R"))
    assert len(results) == 84
    bad = [(rec["file"], err) for rec, err in results if not (err.mae < 0.1 and err.within2 >= 0.9999)]
    assert not bad, bad
    # the float32 lookup leaves only single pixels on cube edges far off: at most 12 channel values per view
    assert max((1 - err.within2) * 640 * 480 * 3 for _, err in results) <= 12
