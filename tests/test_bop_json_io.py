"""BOP-style JSON reading (int keys, errors naming the file) and deterministic writing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eprogdr.bop.json_io import dumps_bop_json, read_json, write_bop_json
from eprogdr.errors import InputError


def test_int_keys_recursive(tmp_path):
    p = tmp_path / "a.json"
    p.write_text('{"1": {"2": [1, 2], "cam_K": 3}, "-4": 5, "x7": 6}')
    assert read_json(p) == {1: {2: [1, 2], "cam_K": 3}, -4: 5, "x7": 6}
    assert read_json(p, keys_to_int=False) == {"1": {"2": [1, 2], "cam_K": 3}, "-4": 5, "x7": 6}


def test_malformed_json_names_file_and_line(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text('{\n  "0": [1, 2,\n}')
    with pytest.raises(InputError, match=r"scene_gt\.json: malformed JSON at line 3"):
        read_json(p)
    with pytest.raises(InputError, match=r"missing\.json: file not found"):
        read_json(tmp_path / "missing.json")
    p.write_text('{"0": Infinity}')
    with pytest.raises(InputError, match="non-finite number 'Infinity'"):
        read_json(p)


def test_layout_matches_toolkit():
    text = dumps_bop_json({10: {"b": 1, "a": [1.5, 2]}, 2: {"z": np.float32(0.5)}})
    assert text == '{\n  "2": {"z": 0.5},\n  "10": {"a": [1.5, 2], "b": 1}\n}'
    assert dumps_bop_json([{"b": 1, "a": 2}, {"c": 3}]) == '[\n  {"a": 2, "b": 1},\n  {"c": 3}\n]'
    assert dumps_bop_json({}) == "{\n}"


def test_round_trip_is_exact_and_deterministic(tmp_path):
    rng = np.random.default_rng(1)
    content = {i: {"cam_R_m2c": rng.normal(size=9), "n": np.int64(i), "neg_zero": -0.0} for i in range(5)}
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    write_bop_json(a, content)
    write_bop_json(b, {k: content[k] for k in reversed(list(content))})
    assert a.read_bytes() == b.read_bytes()
    back = read_json(a)
    for i in range(5):
        assert back[i]["cam_R_m2c"] == content[i]["cam_R_m2c"].tolist()  # bit-exact floats
        assert back[i]["n"] == i
    assert '"neg_zero": 0.0' in a.read_text()
    json.loads(a.read_text())  # plain JSON


def test_non_finite_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"bad\.json: cannot write non-finite numbers"):
        write_bop_json(tmp_path / "bad.json", {0: [float("nan")]})
    assert not (tmp_path / "bad.json").exists()
