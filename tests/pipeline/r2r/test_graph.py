import json

import numpy as np
import pytest

from pipeline.common.errors import InputError
from pipeline.r2r.connectivity import read_connectivity
from pipeline.r2r.datadir import DataDir
from tests.conftest import real_data, write_scan


def test_distances_are_geodesic_over_included_viewpoints(line_dir):
    g = DataDir(line_dir).graph("line")
    assert g.viewpoints == ("a", "b", "c", "d")  # x is excluded
    assert g.distance("a", "d") == pytest.approx(6.0)
    assert g.distance("b", "d") == pytest.approx(5.0)
    assert g.shortest_path("a", "d") == ["a", "b", "c", "d"]
    assert g.is_adjacent("c", "b") and not g.is_adjacent("a", "c")
    assert "x" in g.excluded


def test_distance_is_3d_euclidean_without_height_correction(tmp_path):
    write_scan(tmp_path, "s", {"p": (0, 0, 0), "q": (3, 0, 4)}, [("p", "q")])
    assert DataDir(tmp_path).graph("s").distance("p", "q") == pytest.approx(5.0)


def test_disconnected_is_inf(tmp_path):
    write_scan(tmp_path, "s", {"p": (0, 0, 0), "q": (3, 0, 4)}, [])
    assert np.isinf(DataDir(tmp_path).graph("s").distance("p", "q"))


def test_one_directional_unobstructed_still_makes_an_undirected_edge(tmp_path):
    path = write_scan(tmp_path, "s", {"p": (0, 0, 0), "q": (1, 0, 0)}, [("p", "q")])
    rows = json.loads(path.read_text())
    rows[1]["unobstructed"] = [False, False]
    path.write_text(json.dumps(rows))
    g = DataDir(tmp_path).graph("s")
    assert g.is_adjacent("q", "p") and g.neighbours == ((1,), ())


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda r: r[0].pop("pose"), "pose"),
        (lambda r: r[0].pop("unobstructed"), "unobstructed"),
        (lambda r: r[0].update(pose=[0.0] * 15), "pose"),
        (lambda r: r[0].update(unobstructed=[True]), "unobstructed"),
        (lambda r: r[1].update(included="yes"), "included"),
    ],
)
def test_bad_connectivity_names_record_and_field(tmp_path, mutate, field):
    path = write_scan(tmp_path, "s", {"p": (0, 0, 0), "q": (1, 0, 0)}, [("p", "q")])
    rows = json.loads(path.read_text())
    mutate(rows)
    path.write_text(json.dumps(rows))
    with pytest.raises(InputError) as e:
        read_connectivity(path)
    assert str(path) in str(e.value) and f"field '{field}'" in str(e.value)


def test_nan_pose_and_invalid_json(tmp_path):
    path = write_scan(tmp_path, "s", {"p": (0, 0, 0)}, [])
    path.write_text(path.read_text().replace("1.5", "NaN").replace('"pose": [1,', '"pose": [NaN,'))
    with pytest.raises(InputError, match="NaN is not a JSON number"):  # strict JSON, refused by the reader
        read_connectivity(path)
    path.write_text(path.read_text().replace("NaN", "1e999"))  # valid JSON that parses to inf
    with pytest.raises(InputError, match="finite"):
        read_connectivity(path)
    path.write_text("[{")
    with pytest.raises(InputError, match="invalid JSON"):
        read_connectivity(path)


def test_scans_txt_listing_a_missing_file(tmp_path):
    write_scan(tmp_path, "s", {"p": (0, 0, 0)}, [])
    (tmp_path / "connectivity" / "scans.txt").write_text("s\nghost\n")
    with pytest.raises(InputError, match="ghost"):
        DataDir(tmp_path).scans()


@pytest.mark.realdata
def test_real_graphs_statistics():
    data = DataDir(real_data("R2R"))
    scans = data.scans()
    assert len(scans) == 90
    n = sum(len(data.graph(s).viewpoints) for s in scans)
    directed = sum(sum(map(len, data.graph(s).neighbours)) for s in scans)
    assert (n, directed) == (10567, 42936)
