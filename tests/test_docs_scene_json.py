"""``docs/scene_json.md`` documents every key ``save_scene_json`` writes, and no key it does not."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from sceneopt.outputs.export import save_scene_json
from sceneopt.scene import CameraEstimate, DetectionSupport, ObjectEstimate, SceneEstimate, SolverStep

PAGE = Path(__file__).resolve().parents[1] / "docs" / "scene_json.md"


def _documented() -> dict[str, set[str]]:
    """Section title -> the keys of its table."""
    out: dict[str, set[str]] = {}
    for title, body in re.findall(r"^## (.+?)\n(.*?)(?=^## |\Z)", PAGE.read_text(), re.S | re.M):
        keys = set(re.findall(r"^\| `([a-zA-Z_]+)` \|", body, re.M))
        if keys:
            out[title] = keys
    return out


def test_every_written_key_is_documented(tmp_path):
    support = DetectionSupport(3, 1, (0.9, 0.1), 0, True, 2.5, None)
    obj = ObjectEstimate(0, 5, np.eye(4), np.eye(6) * 1e-4, 0.9, (support,))
    cam = CameraEstimate(1, np.eye(4), None)
    step = SolverStep(0, 1.0, (np.eye(4),), ((1, np.eye(4)),))
    scene = SceneEstimate(0, "max-sum", (obj,), (cam,), ((1,),), history=(step,))
    save_scene_json(tmp_path / "scene.json", [scene])
    doc = json.loads((tmp_path / "scene.json").read_text())
    s = doc["scenes"][0]
    written = {
        "The file": set(doc),
        "A scene": set(s),
        "An object": set(s["objects"][0]),
        "A detection's support": set(s["objects"][0]["support"][0]),
        "A camera": set(s["cameras"][0]),
        "A solver step": set(s["history"][0]),
    }
    assert _documented() == written
