"""BOP JSON text: deterministic, one entry per line, integer keys in numeric order, numpy values plain."""
import json

import numpy as np

from datagen.bop.format import dump_json


def test_dump_json_round_trip_and_order():
    obj = {10: [{"cam_t_m2c": np.array([1.5, -2.0, 300.0]), "obj_id": np.int64(3)}], 2: [], 1: {"b": 1, "a": 2}}
    text = dump_json(obj)
    assert json.loads(text) == {"10": [{"cam_t_m2c": [1.5, -2.0, 300.0], "obj_id": 3}], "2": [],
                                "1": {"a": 2, "b": 1}}
    lines = text.splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and len(lines) == 5          # one line per image
    assert [ln.split(":")[0].strip() for ln in lines[1:-1]] == ['"1"', '"2"', '"10"']
    assert dump_json(dict(reversed(list(obj.items())))) == text           # insertion order does not matter
    assert dump_json({}) == "{}\n" and json.loads(dump_json([1, {"x": np.float32(0.5)}])) == [1, {"x": 0.5}]
    mixed = {1: {2: "a", "b": np.arange(2)}}                              # nested keys of mixed types
    assert json.loads(dump_json(mixed)) == {"1": {"2": "a", "b": [0, 1]}}
