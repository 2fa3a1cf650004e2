"""JSON that is hostile rather than wrong (numbers no reader can use, deep nesting, duplicate keys,
ids of other digits; values that used to be refused late): each case is refused when the file is
read, in one line naming the file and the place or field.

The reading layer (``eprogdr.bop.json_io.read_json``) refuses what no reader could use (integers beyond
int64, numbers beyond a double, nesting too deep for the parser, duplicate keys); the field readers
(``eprogdr.bop.fields``, ``scene_files``, ``detections``, ``sceneopt.inputs.images``) refuse values
that are numbers but no camera, box or uncertainty.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from eprogdr.bop.detections import MAX_DETECTIONS_PER_IMAGE, Detection, read_detections_json
from eprogdr.bop.images import read_image_size, read_rgb, write_depth, write_rgb
from eprogdr.bop.json_io import read_json
from eprogdr.bop.scene_files import read_scene_camera
from eprogdr.errors import InputError
from sceneopt.inputs.images import load_image_set

W, H = 64, 48
K = [[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]]
HUGE = "9" * 401
FOLDER_K = [60.0, 0.0, 32.0, 0.0, 60.0, 24.0, 0.0, 0.0, 1.0]


def _one_line(e: pytest.ExceptionInfo) -> str:
    text = str(e.value)
    assert "\n" not in text
    return text


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ the reading layer


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"0": {"cam_K": [1, 0, ' + HUGE + "]}}", r"integer 999999999999\.\.\.9999 \(401 digits\) is out"),
        ('{"0": {"depth_scale": -' + HUGE + "}}", r"\(401 digits\) is out of range"),
        ('{"0": {"cam_K": [1, 2, 1e400]}}', r"number 1e400 is beyond the range of a double"),
        ('{"0": [1, NaN]}', r"non-finite number 'NaN' in JSON"),
    ],
)
def test_numbers_no_reader_can_use_are_refused_at_their_place(tmp_path, text, message):
    p = _write(tmp_path / "scene_camera.json", text)
    with pytest.raises(InputError, match=message) as e:
        read_json(p)
    msg = _one_line(e)
    assert msg.startswith(str(p) + ": ")
    assert msg.endswith((", at 0.cam_K[2]", ", at 0.depth_scale", ", at 0[1]"))


def test_nesting_50000_deep_is_one_line_not_a_recursion_error(tmp_path):
    p = _write(tmp_path / "deep.json", "[" * 50_000 + "]" * 50_000)
    with pytest.raises(InputError, match=r"deep\.json: JSON nested too deeply") as e:
        read_json(p)
    _one_line(e)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"0": {"cam_K": [1], "cam_K": [2]}}', r"duplicate key 'cam_K': a key is given once.*, at 0$"),
        ('{"1": 1, "01": 2}', r"duplicate keys '1' and '01' \(both 1\).*, at \(top level\)$"),
    ],
)
def test_duplicate_keys_are_refused(tmp_path, text, message):
    p = _write(tmp_path / "scene_camera.json", text)
    with pytest.raises(InputError, match=message):
        read_json(p)
    if "01" in text:  # "1" and "01" are the same key only as ints
        assert read_json(p, keys_to_int=False) == {"1": 1, "01": 2}


def test_keys_of_unicode_digits_stay_strings(tmp_path):
    # str.isdigit() accepts "²" and "①", int() does not: they must not reach int()
    p = _write(tmp_path / "a.json", '{"²": 1, "①": 2, "--0": 3, "7": 4, "-4": 5}')
    assert read_json(p) == {"²": 1, "①": 2, "--0": 3, 7: 4, -4: 5}


# ------------------------------------------------------------------------------ scene_camera.json


def _camera(**entry) -> dict:
    base = {"cam_K": FOLDER_K, "depth_scale": 1.0}
    base.update(entry)
    return base


def _cam_K(**at) -> dict:
    """A scene_camera.json entry whose cam_K has the values ``at`` (``k01=1e12``: K[0, 1])."""
    K = list(FOLDER_K)
    for name, v in at.items():
        K[3 * int(name[1]) + int(name[2])] = v
    return _camera(cam_K=K)


@pytest.mark.parametrize(
    ("entry", "field", "message"),
    [
        (_cam_K(k00=1e-300), "cam_K", r"focal lengths f_x 1e-300, f_y 60 px outside"),
        (_cam_K(k00=1e300), "cam_K", r"focal lengths f_x 1e\+300"),
        (_cam_K(k01=1e12), "cam_K", r"skew K\[0,1\] = 1e\+12"),
        (_cam_K(k02=1e300), "cam_K", r"principal point \(1e\+300, 24\) outside"),
        (_cam_K(k10=3), "cam_K", r"expected fx, fy > 0, K\[1,0\] = 0"),
        (_camera(depth_scale=1e300), "depth_scale", r"expected a number in \[0.001, 1000\]"),
        (_camera(depth_scale=1e-300), "depth_scale", r"expected a number in \[0.001, 1000\]"),
        (
            _camera(cam_R_w2c=[1, 0, 0, 0, 1, 0, 0, 0, 1], cam_t_w2c=[0, 0, 1e300]),
            "cam_t_w2c",
            r"beyond 10000 m",
        ),
    ],
)
def test_scene_camera_values_that_are_no_camera(tmp_path, entry, field, message):
    p = _write(tmp_path / "scene_camera.json", json.dumps({"0": entry}))
    with pytest.raises(InputError, match=message) as e:
        read_scene_camera(p)
    assert _one_line(e).startswith(f"{p}: {field}: im_id 0: ")


@pytest.mark.parametrize("key", ["①", "²", "--0"])
def test_scene_camera_keys_of_other_digits(tmp_path, key):
    p = _write(tmp_path / "scene_camera.json", json.dumps({key: _camera()}))
    with pytest.raises(InputError, match=rf"scene_camera\.json: expected integer im_id keys, got '{key}'"):
        read_scene_camera(p)


# ------------------------------------------------------------------------------ detections files


def _dets(tmp_path: Path, content) -> Path:
    return _write(tmp_path / "dets.json", json.dumps(content))


@pytest.mark.parametrize("key", ["²/0", "0/①", "--0/0", "0/-1"])
def test_detection_keys_of_other_digits_or_signs(tmp_path, key):
    p = _dets(tmp_path, {key: [{"obj_id": 1, "bbox_est": [1, 2, 3, 4], "score": 1}]})
    with pytest.raises(InputError, match=rf"dets\.json: expected keys 'scene_id/im_id', got '{key}'") as e:
        read_detections_json(p)
    _one_line(e)


def test_detection_keys_naming_one_image_twice(tmp_path):
    p = _write(tmp_path / "dets.json", '{"0/1": [], "00/1": []}')
    with pytest.raises(InputError, match=r"keys '0/1' and '00/1' are the same image \(scene 0, im_id 1\)"):
        read_detections_json(p)


def test_detection_of_401_digits(tmp_path):
    entry = '{"obj_id": ' + HUGE + ', "bbox_est": [1, 2, 3, 4], "score": 1}'
    p = _write(tmp_path / "dets.json", '{"0/1": [' + entry + "]}")
    with pytest.raises(InputError, match=r"dets\.json: integer .* \(401 digits\) .*at 0/1\[0\]\.obj_id$"):
        read_detections_json(p)


@pytest.mark.parametrize("bbox", [[0, 0, 1e300, 1e300], [1e300, 0, 10, 10], [0, -1e6, 10, 10]])
def test_a_box_of_1e300_is_refused_when_read(tmp_path, bbox):
    p = _dets(tmp_path, {"0/1": [{"obj_id": 1, "bbox_est": bbox, "score": 1}]})
    with pytest.raises(InputError, match=r"dets\.json: bbox_est: 0/1, detection 0: expected pixel coord"):
        read_detections_json(p)
    with pytest.raises(InputError, match=r"bbox: expected finite .*within 100000 px"):
        Detection(0, 1, 1, tuple(bbox), 1.0)


def test_at_most_so_many_detections_per_image(tmp_path):
    one = {"obj_id": 1, "bbox_est": [1, 2, 3, 4], "score": 0.5}
    ok = _dets(tmp_path, {"0/1": [one] * MAX_DETECTIONS_PER_IMAGE})
    assert len(read_detections_json(ok)) == MAX_DETECTIONS_PER_IMAGE
    p = _dets(tmp_path, {"0/0": [one], "0/1": [one] * (MAX_DETECTIONS_PER_IMAGE + 1)})
    with pytest.raises(InputError) as e:
        read_detections_json(p)
    assert _one_line(e) == (
        f"{p}: 0/1: {MAX_DETECTIONS_PER_IMAGE + 1} detections of one image; at most "
        f"{MAX_DETECTIONS_PER_IMAGE} per image (MAX_DETECTIONS_PER_IMAGE): keep the best-scoring ones"
    )


# ------------------------------------------------------------------------------ cameras.json folders


def _folder(tmp_path: Path, entry: dict | None = None, raw: str | None = None) -> Path:
    root = tmp_path / "imgs"
    root.mkdir(exist_ok=True)
    write_rgb(root / "a.png", np.full((H, W, 3), 128, np.uint8))
    if raw is None:
        raw = json.dumps({"images": {"a.png": {"K": K} if entry is None else entry}})
    (root / "cameras.json").write_text(raw)
    return root


def _posed(**entry) -> dict:
    return {"K": K, "T_world_cam": np.eye(4).tolist(), **entry}


@pytest.mark.parametrize(
    ("entry", "field", "message"),
    [
        ({"K": [[1e-300, 0, 32], [0, 60, 24], [0, 0, 1]]}, "K", r"focal lengths f_x 1e-300"),
        ({"K": [[1e300, 0, 32], [0, 60, 24], [0, 0, 1]]}, "K", r"focal lengths f_x 1e\+300"),
        ({"K": [[60, 1e12, 32], [0, 60, 24], [0, 0, 1]]}, "K", r"skew K\[0,1\] = 1e\+12"),
        ({"K": [[60, 0, 32, 0], [60, 24], [0, 0, 1]]}, "K", r"expected 3 rows of 3 numbers, got rows of"),
        ({"K": [[60, 0, 10], [0, 60, 24], [0, 0, 1]]}, "K", r"principal point \(10, 24\) lies outside the"),
        (
            _posed(T_world_cam_sigma={"rotation_deg": 1e300, "translation_m": 0.1}),
            "T_world_cam_sigma.rotation_deg",
            r"expected a number in \[1e-06, 180\] degrees",
        ),
        (
            _posed(T_world_cam_sigma={"rotation_deg": 1, "translation_m": 1e-300}),
            "T_world_cam_sigma.translation_m",
            r"expected a number in \[1e-06, 10000\] m \(smaller: give no uncertainty",
        ),
        (
            _posed(T_world_cam_covariance=(1e-300 * np.eye(6)).tolist()),
            "T_world_cam_covariance",
            r"expected a symmetric positive definite 6x6 matrix .* with eigenvalues in",
        ),
        (_posed(T_world_cam_covariance=(1e300 * np.eye(6)).tolist()), "T_world_cam_covariance", "eigen"),
        ({"K": K, "depth": "a.png", "depth_scale": 1e300}, "depth_scale", r"expected a number in \[0.001,"),
    ],
)
def test_cameras_json_values_refused_when_loaded(tmp_path, entry, field, message):
    root = _folder(tmp_path, entry)
    with pytest.raises(InputError, match=message) as e:
        load_image_set(root, decode=False)
    assert _one_line(e).startswith(f"{root / 'cameras.json'}: {field}: ")


def test_cameras_json_hostile_numbers_and_keys(tmp_path):
    rows = "[[" + HUGE + ", 0, 32], [0, 60, 24], [0, 0, 1]]"
    root = _folder(tmp_path, raw='{"images": {"a.png": {"K": ' + rows + "}}}")
    with pytest.raises(InputError, match=r"cameras\.json: integer .* at images\.a\.png\.K\[0\]\[0\]$"):
        load_image_set(root)
    root = _folder(tmp_path, raw=json.dumps({"images": {"a.png": {"K": K}}})[:-1] + ', "images": {}}')
    with pytest.raises(InputError, match=r"cameras\.json: duplicate key 'images'"):
        load_image_set(root)
    twice = '"K": ' + json.dumps(K) + ', "K": ' + json.dumps(K)
    root = _folder(tmp_path, raw='{"images": {"a.png": {' + twice + "}}}")
    with pytest.raises(InputError, match=r"duplicate key 'K'.*at images\.a\.png$"):
        load_image_set(root)


@pytest.mark.parametrize("name", ["²", "①"])
def test_scene_folder_named_by_other_digits(tmp_path, name):
    scene = tmp_path / "ds" / "test" / name
    scene.mkdir(parents=True)
    (scene / "scene_camera.json").write_text(json.dumps({"0": _camera()}))
    with pytest.raises(InputError, match=r"IMAGES: a BOP scene folder is named by its scene id, of the dig"):
        load_image_set(scene)


# ------------------------------------------------------------------------------ images: EXIF orientation


def test_exif_orientation_is_refused_not_ignored(tmp_path):
    path = tmp_path / "a.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(path, exif=exif)
    for read in (read_rgb, read_image_size):
        with pytest.raises(InputError, match=r"a\.jpg: EXIF orientation 6 \(rotated 90°\): the stored"):
            read(path)
    upright = tmp_path / "b.jpg"
    exif[0x0112] = 1
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(upright, exif=exif)
    assert read_rgb(upright).shape == (H, W, 3)
    root = tmp_path / "imgs"
    root.mkdir()
    path.rename(root / "a.jpg")
    (root / "cameras.json").write_text(json.dumps({"images": {"a.jpg": {"K": K}}}))
    with pytest.raises(InputError, match=r"EXIF orientation 6"):
        load_image_set(root)


# ------------------------------------------------------------------------------ depth_scale in another unit


@pytest.mark.parametrize(("scale", "suggest"), [(1000.0, "1"), (0.001, "1")])
def test_cameras_json_depth_scale_of_another_unit(tmp_path, scale, suggest):
    root = _folder(tmp_path, {"K": K, "depth": "depth/a.png", "depth_scale": scale})
    (root / "depth").mkdir()
    write_depth(root / "depth" / "a.png", np.full((H, W), 0.72), 1.0)  # raw 720: millimetres, scale 1
    with pytest.raises(InputError) as e:
        load_image_set(root)
    msg = _one_line(e)
    assert msg.startswith(f"{root / 'cameras.json'}: depth_scale: a.png: with depth_scale {scale:g} its")
    assert f"raw depth x depth_scale must be millimetres (depth_scale {suggest}?)" in msg
    doc = json.loads((root / "cameras.json").read_text())
    doc["images"]["a.png"]["depth_scale"] = 1.0
    (root / "cameras.json").write_text(json.dumps(doc))
    s = load_image_set(root)
    assert s.records[0].camera.depth_scale == 1.0
