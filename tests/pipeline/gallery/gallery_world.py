"""A two-storey scan 'house' and two agents' predictions with known outcomes, for the gallery tests."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import write_scan

# ground floor (camera at 1.5 m): a - b - c; stairs s (floor height 1.5 m); upper floor (4.5 m): u1 - u2 - u3
NODES = {
    "a": (0.0, 0.0, 1.5),
    "b": (0.0, 2.0, 1.5),
    "c": (2.0, 2.0, 1.5),
    "s": (2.0, 4.0, 3.0),
    "u1": (2.0, 6.0, 4.5),
    "u2": (4.0, 6.0, 4.5),
    "u3": (4.0, 8.0, 4.5),
}
EDGES = [("a", "b"), ("b", "c"), ("c", "s"), ("s", "u1"), ("u1", "u2"), ("u2", "u3")]
EPISODES = [
    {"scan": "house", "path_id": 1, "path": ["a", "b", "c", "s", "u1", "u2"], "heading": 0.0, "distance": 10.0,
     "instructions": ["go up the stairs and stop by the second door", "climb the stairs, turn right"]},
    {"scan": "house", "path_id": 2, "path": ["c", "b", "a"], "heading": 0.0, "distance": 4.0,
     "instructions": ["walk back to the front door </script> & <b>"]},
]  # fmt: skip
# A follows every reference; B stops at c on 1_0 (fail), goes one past the goal on 1_1 (u3 is 2 m from u2:
# success) and turns back at b on 2_0 (b is 2 m from a: success)
PRED_A = [
    {"instr_id": f"{e['path_id']}_{k}", "trajectory": e["path"]}
    for e in EPISODES
    for k in range(len(e["instructions"]))
]
PRED_B = [
    {"instr_id": "1_0", "trajectory": [["a", 0, 0], ["b", 0, 0], ["c", 0, 0]]},
    {"instr_id": "1_1", "trajectory": [["a"], ["b", "c"], ["s", "u1", "u2"], ["u3"]]},
    {"instr_id": "2_0", "trajectory": ["c", "b"]},
]


def write_world(root: Path) -> tuple[Path, Path, Path]:
    """(data dir with split 'val', predictions A, predictions B)."""
    data = root / "data"
    write_scan(data, "house", NODES, EDGES)
    (data / "annotations").mkdir(parents=True)
    (data / "annotations" / "R2R_val.json").write_text(json.dumps(EPISODES))
    (root / "preds").mkdir()
    a, b = root / "preds" / "A.json", root / "preds" / "B.json"
    a.write_text(json.dumps(PRED_A))
    b.write_text(json.dumps(PRED_B))
    return data, a, b
