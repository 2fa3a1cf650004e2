"""Hand-built multi-view scenes for the sceneopt front-end tests (no rendering).

``FakeDataset`` has the part of ``BopDataset``'s interface that the front-end uses
(``scene_ids``, ``scene``, ``models``, ``image_size``), with records built in memory from the
demo objects, cameras on a ring looking at the table centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from eprogdr.bop.records import Camera, GTInfo, GTInstance, ImageRecord, ObjectModel, Scene
from eprogdr.geometry import invert_pose, look_at, make_pose, so3_exp
from eprogdr.synth.cameras import intrinsics
from eprogdr.synth.objects import demo_objects

WIDTH, HEIGHT = 640, 480


@dataclass
class FakeDataset:
    scenes: dict[int, Scene]
    model_map: dict[int, ObjectModel]
    split: str = "test"
    world_objects: dict[int, list[tuple[int, np.ndarray]]] = field(default_factory=dict)

    def scene_ids(self, split: str) -> list[int]:
        return sorted(self.scenes) if split == self.split else []

    def scene(self, split: str, scene_id: int) -> Scene:
        return self.scenes[scene_id]

    def models(self) -> dict[int, ObjectModel]:
        return self.model_map

    def eval_models(self) -> dict[int, ObjectModel]:
        return self.model_map

    def image_size(self, record: ImageRecord) -> tuple[int, int]:
        return WIDTH, HEIGHT


_MODELS = None


def models() -> dict[int, ObjectModel]:
    global _MODELS
    if _MODELS is None:
        _MODELS = {m.obj_id: m for m in demo_objects()}
    return _MODELS


def make_scene(
    scene_id: int,
    objects: list[tuple[int, np.ndarray]],
    n_views: int,
    *,
    radius: float = 0.7,
    known_cameras: bool = True,
    seed: int = 0,
) -> tuple[Scene, dict[int, np.ndarray]]:
    """objects: (obj_id, T_world_obj). Cameras on a ring (elevation 35°), every object in every view."""
    rng = np.random.default_rng(seed)
    K = intrinsics(WIDTH, HEIGHT, hfov_deg=70.0)
    images = {}
    cams = {}
    for v in range(n_views):
        az = 2 * math.pi * v / n_views + rng.uniform(-0.2, 0.2)
        el = math.radians(35 + rng.uniform(-5, 5))
        eye = radius * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        T_wc = look_at(eye, np.zeros(3), roll=rng.uniform(-0.1, 0.1))
        cams[v] = T_wc
        gt = tuple(
            GTInstance(
                i,
                obj_id,
                invert_pose(T_wc) @ T_wo,
                GTInfo((0, 0, 10, 10), (0, 0, 10, 10), 100, 100, 100, 1.0),
            )
            for i, (obj_id, T_wo) in enumerate(objects)
        )
        images[v] = ImageRecord(scene_id, v, Camera(K, 1.0, T_wc if known_cameras else None), gt, None)
    return Scene("test", scene_id, images), cams


def table_objects(obj_ids: list[int], seed: int = 0, spacing: float = 0.16) -> list[tuple[int, np.ndarray]]:
    """Objects standing on a grid on the z=0 table, random yaw."""
    rng = np.random.default_rng(seed)
    n = len(obj_ids)
    cols = math.ceil(math.sqrt(n))
    out = []
    for i, obj_id in enumerate(obj_ids):
        r, c = divmod(i, cols)
        xy = (np.array([c, r]) - (cols - 1) / 2) * spacing + rng.uniform(-0.02, 0.02, 2)
        h = models()[obj_id].bbox_size[2] / 2
        out.append(
            (
                obj_id,
                make_pose(
                    so3_exp(np.array([0, 0, rng.uniform(-math.pi, math.pi)])), np.array([xy[0], xy[1], h])
                ),
            )
        )
    return out


def make_dataset(
    scene_specs: dict[int, list[int]], n_views: int = 4, known_cameras: bool = True, seed: int = 0
) -> FakeDataset:
    scenes = {}
    world = {}
    for sid, obj_ids in scene_specs.items():
        objs = table_objects(obj_ids, seed=seed + sid)
        scenes[sid], _ = make_scene(sid, objs, n_views, known_cameras=known_cameras, seed=seed + sid)
        world[sid] = objs
    return FakeDataset(scenes, models(), world_objects=world)
