"""The hostile-input list (image folders, datasets, commands), kept so that it stays fixed.

Each case is something a hostile but realistic user does; each checks the outcome and, for a
refusal, the message (one line, naming the file, field or argument). The cases of one module live
beside its other tests: hostile JSON, numbers and image files in ``test_hostile_json.py``; training
configs, checkpoints, signals and full disks in ``test_hostile_training.py`` and ``test_train_config.py``;
concurrent writers in ``test_locks.py``; stale resumes in ``test_sceneopt_run.py``; intrinsics and depth
units in ``test_sceneopt_inputs.py`` and ``test_estimator.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset, read_test_targets
from eprogdr.cli import app as eprogdr_app
from eprogdr.errors import InputError
from eprogdr.synth import SynthConfig, generate_dataset

runner = CliRunner()


def _flat(text: str) -> str:
    return " ".join(text.split())


def _tiny(**kw) -> SynthConfig:
    base = dict(
        split="test",
        n_scenes=1,
        views=2,
        width=48,
        height=36,
        seed=1,
        object_ids=(3, 6),
        objects_per_scene=(2, 2),
        distractors_per_scene=(0, 0),
    )
    base.update(kw)
    return SynthConfig(**base)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------------------------
# eprogdr synth into an existing dataset


@pytest.fixture(scope="module")
def synth_test_split(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("synth") / "ds", _tiny(), show_progress=False)


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def test_synth_other_split_same_models_appends_and_keeps_files(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    before = _tree(ds)
    generate_dataset(ds, _tiny(split="train_pbr", images_per_scene=1), show_progress=False)
    after = _tree(ds)
    assert all(after[k] == v for k, v in before.items() if k != "dataset_info.md")
    info = (ds / "dataset_info.md").read_text()
    assert "split `test`" in info and "split `train_pbr`" in info
    assert BopDataset(ds).splits() == ["test", "train_pbr"]


def test_synth_other_models_are_refused_and_nothing_is_written(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    before = _tree(ds)
    with pytest.raises(InputError) as e:
        generate_dataset(ds, _tiny(split="train_pbr", object_ids=(1, 2)), show_progress=False)
    msg = str(e.value)
    assert str(ds / "models") in msg and "other models" in msg and "--overwrite" in msg and "\n" not in msg
    assert _tree(ds) == before and not (ds / "train_pbr").exists()


def test_synth_other_models_with_overwrite_replace_them(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    generate_dataset(
        ds, _tiny(split="train_pbr", images_per_scene=1, object_ids=(1,)), show_progress=False, overwrite=True
    )
    assert sorted(BopDataset(ds).models()) == [1]


def test_synth_other_camera_is_refused(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    with pytest.raises(InputError) as e:
        generate_dataset(ds, _tiny(split="train_pbr", width=64), show_progress=False)
    assert str(ds / "camera.json") in str(e.value) and "--overwrite" in str(e.value)


def test_synth_targets_cover_every_scene_on_disk(tmp_path):
    ds = generate_dataset(tmp_path / "ds", _tiny(n_scenes=2), show_progress=False)
    full = read_test_targets(ds / "test_targets_bop19.json")
    generate_dataset(ds, _tiny(n_scenes=1), show_progress=False)  # fewer --scenes: nothing shrinks
    assert read_test_targets(ds / "test_targets_bop19.json") == full
    assert {t.scene_id for t in full} == {0, 1}


def test_synth_into_a_real_bop_layout_keeps_its_scenes_and_targets(synth_test_split, tmp_path):
    # A real BOP test split: scene 000002 not made by the generator, with its own target selection.
    ds = _copy(synth_test_split, tmp_path)
    shutil.move(ds / "test" / "000000", ds / "test" / "000002")
    (ds / "test" / "000002" / ".synth_scene.json").unlink()
    real_targets = [{"im_id": 1, "inst_count": 1, "obj_id": 3, "scene_id": 2}]
    (ds / "test_targets_bop19.json").write_text(json.dumps(real_targets))
    real_scene = _tree(ds / "test" / "000002")
    generate_dataset(ds, _tiny(n_scenes=2), show_progress=False)
    targets = read_test_targets(ds / "test_targets_bop19.json")
    assert [t for t in targets if t.scene_id == 2] == read_test_targets_from(real_targets)
    assert {t.scene_id for t in targets} == {0, 1, 2}
    assert _tree(ds / "test" / "000002") == real_scene
    assert BopDataset(ds).scene_ids("test") == [0, 1, 2]


def read_test_targets_from(rows):
    from eprogdr.bop.records import TestTarget

    return [TestTarget(r["scene_id"], r["im_id"], r["obj_id"], r["inst_count"]) for r in rows]


def test_synth_foreign_scene_in_the_range_is_refused_and_kept(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    (ds / "test" / "000000" / ".synth_scene.json").unlink()
    with pytest.raises(InputError) as e:
        generate_dataset(ds, _tiny(), show_progress=False, overwrite=True)
    assert str(ds / "test" / "000000") in str(e.value) and "not completed by the synthetic generator" in str(
        e.value
    )


def test_synth_overwrite_renders_a_scene_of_another_configuration_again(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    with pytest.raises(InputError, match="different configuration"):
        generate_dataset(ds, _tiny(seed=5), show_progress=False)
    generate_dataset(ds, _tiny(seed=5), show_progress=False, overwrite=True)
    fresh = generate_dataset(tmp_path / "fresh", _tiny(seed=5), show_progress=False)
    assert _tree(ds / "test") == _tree(fresh / "test")


def test_synth_cli_overwrite_flag_and_exit_2(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    args = ["synth", str(ds), "--split", "train_pbr", "--objects", "1", "--width", "48", "--height", "36"]
    res = runner.invoke(eprogdr_app, args)
    assert res.exit_code == 2 and "other models" in _flat(res.output)
    res = runner.invoke(eprogdr_app, [*args, "--scenes", "1", "--images-per-scene", "1", "--overwrite"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    ("scenes", "expected"),
    [("100000000", "GiB free"), ("1e8", "parse string as an integer"), ("2000000", "six digits")],
)
def test_synth_size_bounds_refused_fast_with_the_estimate(tmp_path, scenes, expected):
    size = ["--width", "8", "--height", "8", "--views", "1"] if scenes == "2000000" else []
    t0 = time.perf_counter()
    res = runner.invoke(eprogdr_app, ["synth", str(tmp_path / "big"), "--scenes", scenes, *size])
    assert time.perf_counter() - t0 < 10.0  # it took 25 s (a set of every scene id) before the check
    assert res.exit_code == 2
    out = _flat(res.output)
    assert "--scenes" in out and expected in out
    assert not (tmp_path / "big").exists()


# ---------------------------------------------------------------------------------------------
# --out checked against the inputs and the ground truth; existing outputs need --overwrite


def _gt_csv(ds: Path, tmp_path: Path) -> Path:
    csv = tmp_path / "gt.csv"
    res = runner.invoke(eprogdr_app, ["gt-results", "--dataset", str(ds), "--out", str(csv)])
    assert res.exit_code == 0, res.output
    return csv


def test_eval_out_equal_to_results_is_refused_and_the_csv_kept(synth_test_split, tmp_path):
    csv = _gt_csv(synth_test_split, tmp_path)
    before = csv.read_bytes()
    args = ["eval", "--dataset", str(synth_test_split), "--results", str(csv), "--out", str(csv)]
    res = runner.invoke(eprogdr_app, [*args, "--overwrite"])
    assert res.exit_code == 2 and "is also the input --results" in _flat(res.output)
    assert csv.read_bytes() == before


def test_eval_out_through_a_link_to_the_results_is_refused(synth_test_split, tmp_path):
    csv = _gt_csv(synth_test_split, tmp_path)
    link = tmp_path / "link.json"
    link.symlink_to(csv)
    args = [
        "eval",
        "--dataset",
        str(synth_test_split),
        "--results",
        str(csv),
        "--out",
        str(link),
        "--overwrite",
    ]
    res = runner.invoke(eprogdr_app, args)
    assert res.exit_code == 2 and "is also the input --results" in _flat(res.output)


@pytest.mark.parametrize(
    "target",
    ["test/000000/scene_gt.json", "models/models_info.json", "camera.json", "test_targets_bop19.json"],
)
def test_gt_results_out_in_the_ground_truth_is_refused(synth_test_split, tmp_path, target):
    ds = _copy(synth_test_split, tmp_path)
    before = (ds / target).read_bytes()
    res = runner.invoke(
        eprogdr_app, ["gt-results", "--dataset", str(ds), "--out", str(ds / target), "--overwrite"]
    )
    assert res.exit_code == 2 and "lies inside the dataset's ground truth" in _flat(res.output)
    assert (ds / target).read_bytes() == before


def test_eval_out_in_the_ground_truth_is_refused(synth_test_split, tmp_path):
    ds = _copy(synth_test_split, tmp_path)
    csv = _gt_csv(ds, tmp_path)
    out = ds / "test" / "000000" / "scene_gt_info.json"
    res = runner.invoke(eprogdr_app, ["eval", "--dataset", str(ds), "--results", str(csv), "--out", str(out)])
    assert res.exit_code == 2 and "lies inside the dataset's ground truth" in _flat(res.output)


def test_existing_outputs_need_overwrite(synth_test_split, tmp_path):
    csv = _gt_csv(synth_test_split, tmp_path)
    res = runner.invoke(eprogdr_app, ["gt-results", "--dataset", str(synth_test_split), "--out", str(csv)])
    assert res.exit_code == 2 and "exists; pass --overwrite" in _flat(res.output)
    res = runner.invoke(
        eprogdr_app, ["gt-results", "--dataset", str(synth_test_split), "--out", str(csv), "--overwrite"]
    )
    assert res.exit_code == 0, res.output
    scores = tmp_path / "s.json"
    scores.write_text("mine\n")
    args = ["eval", "--dataset", str(synth_test_split), "--results", str(csv), "--out", str(scores)]
    res = runner.invoke(eprogdr_app, args)
    assert res.exit_code == 2 and "exists; pass --overwrite" in _flat(res.output)
    assert scores.read_text() == "mine\n"
    res = runner.invoke(eprogdr_app, [*args, "--overwrite"])
    assert res.exit_code == 0 and json.loads(scores.read_text())["bop19_average_recall"] == 1.0
    res = runner.invoke(eprogdr_app, [*args[:-1], str(tmp_path), "--overwrite"])
    assert res.exit_code == 2 and "is a folder" in _flat(res.output)


# ---------------------------------------------------------------------------------------------
# eprogdr eval: depth of the wrong size, valid JSON


def test_eval_depth_of_the_wrong_size_is_refused(synth_test_split, tmp_path):
    from PIL import Image

    ds = _copy(synth_test_split, tmp_path)
    csv = _gt_csv(ds, tmp_path)
    depth = ds / "test" / "000000" / "depth" / "000000.png"
    Image.fromarray(np.asarray(Image.open(depth))[::2, ::2].copy()).save(depth)
    res = runner.invoke(eprogdr_app, ["eval", "--dataset", str(ds), "--results", str(csv)])
    out = _flat(res.output)
    assert res.exit_code == 2, res.output
    assert str(depth) in out and "the depth image is 24x18 px, the image 48x36 px" in out


def test_eval_huge_time_writes_valid_json(synth_test_split, tmp_path):
    csv = _gt_csv(synth_test_split, tmp_path)
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0], *(line.rsplit(",", 1)[0] + ",1e308" for line in lines[1:])]) + "\n")
    out = tmp_path / "s.json"
    args = ["eval", "--dataset", str(synth_test_split), "--results", str(csv), "--out", str(out)]
    res = runner.invoke(eprogdr_app, args)
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text)["bop19_average_time_per_image"] == pytest.approx(1e308)


# ---------------------------------------------------------------------------------------------
# pose_distribution(on_invalid="none"): per RoI, whatever the input dtype


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_pose_distribution_float16_inputs_give_every_roi_its_distribution(seed):
    import torch

    from eprogdr.pnp import pose_distribution
    from eprogdr.pnp.distribution import DistributionOptions
    from eprogdr.pnp.synthetic import make_problems

    p = make_problems(4, 64, seed=seed, dtype=torch.float16)
    out = pose_distribution(
        p.x3d,
        p.x2d,
        p.w2d,
        p.K,
        64,
        options=DistributionOptions(on_invalid="none"),
        generator=torch.Generator().manual_seed(0),
    )
    assert all(d is not None for d in out)
    assert all(d.covariance.dtype == np.float64 and np.all(np.isfinite(d.samples)) for d in out)


def test_pose_distribution_extreme_focal_fails_only_that_roi():
    import torch

    from eprogdr.pnp import pose_distribution
    from eprogdr.pnp.distribution import DistributionOptions
    from eprogdr.pnp.synthetic import make_problems

    p = make_problems(3, 64, seed=0, dtype=torch.float32)
    K = p.K.clone()
    K[1, 0, 0] = K[1, 1, 1] = 1e9
    args = (p.x3d, p.x2d, p.w2d, K, 64)
    out = pose_distribution(
        *args, options=DistributionOptions(on_invalid="none"), generator=torch.Generator().manual_seed(0)
    )
    assert out[0] is not None and out[1] is None and out[2] is not None
    with pytest.raises(InputError, match="degenerate PnP problem: RoI 1: "):
        pose_distribution(*args, generator=torch.Generator().manual_seed(0))


# ---------------------------------------------------------------------------------------------
# distribution files: one-line errors naming the field


def _distribution_file(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    from eprogdr.distribution import DetectionDistribution, PoseDistribution, save_distributions
    from eprogdr.geometry import make_pose, se3_exp

    rng = np.random.default_rng(0)
    mode = make_pose(np.eye(3), [0.0, 0.0, 0.5])
    dets = []
    for i, k in enumerate((4, 3)):
        logw = np.full(k, -np.log(k))
        dist = PoseDistribution(
            obj_id=2,
            score=0.7,
            bbox=[1, 2, 30, 40],
            mode=mode,
            covariance=np.eye(6) * 1e-4,
            samples=mode @ se3_exp(rng.normal(scale=0.02, size=(k, 6))),
            log_weights=logw,
            log_density=np.zeros(k),
            cost_at_mode=1.0,
        )
        dets.append(DetectionDistribution(0, i, dist))
    path = tmp_path / "d.npz"
    save_distributions(path, dets)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return path, arrays


def _nan_logw(a):
    a["log_weights"][1, 0] = np.nan


def _inf_logw(a):
    a["log_weights"][0, 1] = np.inf


def _big_translation(a):
    a["mode"][0, 2, 3] = 1e200


DISTRIBUTION_FILE_CASES = {
    "nan log weight": (_nan_logw, "log_weights", "detection 1: sample 0 has log weight nan"),
    "+inf log weight": (_inf_logw, "log_weights", "detection 0: sample 1 has log weight inf"),
    "float obj_id 2.9": (
        lambda a: a.update(obj_id=np.array([2.9, 2.0])),
        "obj_id",
        "detection 0: expected an integer id, got 2.9",
    ),
    "float im_id": (lambda a: a.update(im_id=np.array([0.0, 1.5])), "im_id", "detection 1"),
    "string obj_id": (lambda a: a.update(obj_id=np.array(["2", "x"])), "obj_id", "expected integer ids"),
    "string format_version": (
        lambda a: a.update(format_version=np.array("one")),
        "format_version",
        "expected one integer (1)",
    ),
    "float format_version": (
        lambda a: a.update(format_version=np.array(1.5)),
        "format_version",
        "dtype float64",
    ),
    "array format_version": (
        lambda a: a.update(format_version=np.array([1, 1])),
        "format_version",
        "shape (2,)",
    ),
    "format_version 2": (
        lambda a: a.update(format_version=np.array(2)),
        "format_version",
        "unsupported version 2",
    ),
    "translation 1e200": (_big_translation, "mode", "translation of 1e+200 m"),
    "string score": (lambda a: a.update(score=np.array(["a", "b"])), "score", "expected numbers"),
}


@pytest.mark.parametrize("case", sorted(DISTRIBUTION_FILE_CASES))
def test_distribution_file_hostile_input(tmp_path, case):
    from eprogdr.distribution import load_distributions

    change, field, text = DISTRIBUTION_FILE_CASES[case]
    path, arrays = _distribution_file(tmp_path)
    change(arrays)
    np.savez(path, **arrays)
    with pytest.raises(InputError) as e:
        load_distributions(path)
    msg = str(e.value)
    assert e.value.field == field and text in msg and str(path) in msg and "\n" not in msg


def test_results_csv_translation_1e200_is_refused(tmp_path):
    from eprogdr.bop.results import read_results_csv

    csv = tmp_path / "r.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1.0,1 0 0 0 1 0 0 0 1,0 0 1e200,-1\n")
    with pytest.raises(InputError) as e:
        read_results_csv(csv)
    assert e.value.field == "t" and "line 2: translation '0 0 1e200' mm is beyond 1e+07 mm" in str(e.value)


# ---------------------------------------------------------------------------------------------
# corrupt meshes


def _ascii_box_ply() -> list[str]:
    import trimesh

    from eprogdr.bop.models import ply_bytes

    return ply_bytes(trimesh.creation.box(), binary=False).decode().split("\n")


def _nan_vertex(lines):
    i = lines.index("end_header") + 1
    parts = lines[i].split()
    parts[0] = "nan"
    lines[i] = " ".join(parts)


def _bad_face(lines):
    lines[-2] = "3 0 1 99"


@pytest.mark.parametrize(
    ("change", "field", "text"),
    [
        (_nan_vertex, "vertex", "vertex 0 is [nan, "),
        (_bad_face, "face", "face 11 is [0, 1, 99]; expected vertex indices in 0..7"),
    ],
    ids=["nan vertex", "face index out of range"],
)
def test_corrupt_ply_is_refused_in_one_line(tmp_path, change, field, text):
    lines = _ascii_box_ply()
    change(lines)
    ply = tmp_path / "m.ply"
    ply.write_text("\n".join(lines))
    res = runner.invoke(eprogdr_app, ["synth", str(tmp_path / "ds"), "--models", str(ply), "--scenes", "1"])
    assert res.exit_code == 2
    out = _flat(res.output)
    assert str(ply) in out and f"{field}: {text}" in out
    assert not (tmp_path / "ds").exists() or not any((tmp_path / "ds").rglob("*.png"))


# ---------------------------------------------------------------------------------------------
# size bounds


@pytest.mark.parametrize(
    ("num_samples", "text"),
    [
        (100_000_000, "100000000 samples x 2 RoI(s) need at least 52.2 GiB, 1.0 GiB available on cpu"),
        (1e8, "need at least 52.2 GiB"),
        (2.5, "expected a positive integer, got 2.5"),
        ("many", "expected a positive integer"),
    ],
)
def test_pose_distribution_num_samples_bound(monkeypatch, num_samples, text):
    import time

    import torch

    from eprogdr.pnp import distribution as pd
    from eprogdr.pnp.synthetic import make_problems

    monkeypatch.setattr(pd, "available_memory", lambda device: 2**30)
    p = make_problems(2, 16, seed=0, dtype=torch.float32)
    t0 = time.perf_counter()
    with pytest.raises(InputError) as e:
        pd.pose_distribution(p.x3d, p.x2d, p.w2d, p.K, num_samples)
    assert e.value.field == "num_samples" and text in str(e.value)
    assert time.perf_counter() - t0 < 5.0


# ---------------------------------------------------------------------------------------------
# children die with their parent


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"resource_tracker" not in cmdline:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_synth_workers_die_when_the_parent_is_terminated(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    cmd = [
        sys.executable,
        "-m",
        "eprogdr.cli",
        "synth",
        str(tmp_path / "ds"),
        "--workers",
        "2",
        "--scenes",
        "6",
        "--views",
        "8",
        "--width",
        "320",
        "--height",
        "240",
    ]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.2)
            workers = _children(parent.pid)
        assert len(workers) >= 2, "the workers did not start"
        time.sleep(1.0)  # let them get into their first scene
        parent.send_signal(signal.SIGTERM)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "workers outlived their parent"
    finally:
        for pid in [parent.pid, *_children(parent.pid)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        parent.wait(timeout=10)


# ---------------------------------------------------------------------------------------------
# a full disk: one line, no temporary file left


@pytest.fixture
def full_disk(monkeypatch):
    """Every file write through eprogdr.atomic_io fails half-way with ENOSPC (after ``allow`` writes)."""
    import errno

    state = {"allow": 0, "only": None}
    real = Path.write_bytes

    def write_bytes(self, data):
        if state["only"] is not None and not self.name.endswith(state["only"]):
            return real(self, data)
        if state["allow"] > 0:
            state["allow"] -= 1
            return real(self, data)
        real(self, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    return state


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name or p.name.endswith(".partial")]


def test_full_disk_gt_results(synth_test_split, tmp_path, full_disk):
    out = tmp_path / "o" / "gt.csv"
    out.parent.mkdir()
    res = runner.invoke(eprogdr_app, ["gt-results", "--dataset", str(synth_test_split), "--out", str(out)])
    assert res.exit_code == 2 and (res.exception is None or isinstance(res.exception, SystemExit))
    assert f"error: {out}: cannot write the output (No space left on device)" in _flat(res.output)
    assert list(out.parent.iterdir()) == []


def test_full_disk_eval_out(synth_test_split, tmp_path, full_disk):
    full_disk["allow"] = 1  # the results CSV
    csv = _gt_csv(synth_test_split, tmp_path)
    out = tmp_path / "s.json"
    res = runner.invoke(
        eprogdr_app, ["eval", "--dataset", str(synth_test_split), "--results", str(csv), "--out", str(out)]
    )
    assert res.exit_code == 2 and "cannot write the output (No space left on device)" in _flat(res.output)
    assert not out.exists() and _leftovers(tmp_path) == []


def test_full_disk_synth(tmp_path, full_disk):
    full_disk["allow"] = 12  # models, camera, and the first images of the scene
    out = tmp_path / "ds"
    res = runner.invoke(
        eprogdr_app, ["synth", str(out), "--scenes", "1", "--views", "2", "--width", "48", "--height", "36"]
    )
    assert res.exit_code == 2 and "No space left on device" in _flat(res.output)
    assert len(res.output.strip().splitlines()) == 1
    assert _leftovers(out) == []


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_sceneopt_view_web_server_dies_when_the_parent_is_terminated(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    import rerun as rr

    rrd = tmp_path / "s.rrd"
    rec = rr.RecordingStream("t", recording_id="t")
    memory = rec.memory_recording()
    rec.log("p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    rrd.write_bytes(memory.drain_as_bytes())
    web, grpc = _free_port(), _free_port()
    cmd = [
        sys.executable,
        "-m",
        "sceneopt.cli",
        "view",
        str(rrd),
        "--web",
        "--port",
        str(web),
        "--grpc-port",
        str(grpc),
    ]
    parent = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert "serving the recording in the web viewer: open http://127.0.0.1" in parent.stdout.readline()
        servers = _children(parent.pid)
        assert servers, "no viewer process"
        parent.send_signal(signal.SIGTERM)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in servers):
            time.sleep(0.1)
        assert not any(_alive(p) for p in servers), "the rerun server outlived its parent"
    finally:
        for pid in [parent.pid, *_children(parent.pid)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        parent.wait(timeout=10)


# ---------------------------------------------------------------------------------------------
# sceneopt simulate / optimize: --out checked before the work; optimize writes one unit, resumes


def _sceneopt(args):
    from sceneopt.cli import app

    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def simulated(tiny_multiview_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "d.npz"
    res = _sceneopt(["simulate", "--dataset", tiny_multiview_dataset, "--preset", "exact", "--out", out])
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.parametrize(
    ("where", "text"),
    [
        ("ground truth", "lies inside the dataset's ground truth"),
        ("folder", "is a folder; expected the path of a file"),
        ("existing", "exists; pass --overwrite"),
        ("config", "is also the input --config"),
    ],
)
def test_simulate_out_checked_before_the_work(tiny_multiview_dataset, tmp_path, where, text):
    ds = _copy(tiny_multiview_dataset, tmp_path)
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("{}\n")
    out = {
        "ground truth": ds / "test" / "000000" / "scene_gt.json",
        "folder": tmp_path,
        "existing": cfg,
        "config": cfg,
    }[where]
    before = out.read_bytes() if out.is_file() else None
    extra = ["--config", cfg] if where == "config" else []
    res = _sceneopt(
        ["simulate", "--dataset", ds, "--out", out, *extra, *(["--overwrite"] if where != "existing" else [])]
    )
    assert res.exit_code == 2 and text in _flat(res.output), res.output
    assert before is None or out.read_bytes() == before


@pytest.mark.parametrize(
    ("where", "text"),
    [
        ("file", "exists and is not a folder"),
        ("dataset", "is also the input --dataset"),
        ("split", "lies inside the dataset's ground truth"),
        ("holds distributions", "the input --distributions"),
    ],
)
def test_optimize_out_checked_before_solving(
    tiny_multiview_dataset, simulated, tmp_path, monkeypatch, where, text
):
    import sceneopt.graph.solver as solver

    monkeypatch.setattr(solver, "solve_scene", lambda *a, **k: pytest.fail("solved before checking --out"))
    dist = simulated
    if where == "holds distributions":
        (tmp_path / "o").mkdir()
        dist = tmp_path / "o" / "d.npz"
        shutil.copy(simulated, dist)
    (tmp_path / "a_file").write_text("mine\n")
    out = {
        "file": tmp_path / "a_file",
        "dataset": tiny_multiview_dataset,
        "split": tiny_multiview_dataset / "test" / "fused",
        "holds distributions": tmp_path / "o",
    }[where]
    res = _sceneopt(["optimize", "--dataset", tiny_multiview_dataset, "--distributions", dist, "--out", out])
    assert res.exit_code == 2 and text in _flat(res.output), res.output


def test_optimize_interrupted_resumes_finished_scenes_and_writes_one_unit(
    tiny_multiview_dataset, simulated, tmp_path, monkeypatch
):
    import sceneopt.graph.solver as solver

    real = solver.solve_scene
    calls = []

    def interrupted(problem, *a, **k):
        if len({c for c in calls}) == 1 and problem.scene_id not in calls:
            raise KeyboardInterrupt
        calls.append(problem.scene_id)
        return real(problem, *a, **k)

    out = tmp_path / "fused"
    args = [
        "optimize",
        "--dataset",
        tiny_multiview_dataset,
        "--distributions",
        simulated,
        "--out",
        out,
        "--no-rrd",
    ]
    monkeypatch.setattr(solver, "solve_scene", interrupted)
    res = _sceneopt(args)
    assert res.exit_code != 0
    assert not (out / "sceneopt_run.json").exists() and not (out / "scene.json").exists()
    first = set(calls)
    assert len(first) == 1
    calls.clear()
    monkeypatch.setattr(
        solver,
        "solve_scene",
        lambda problem, *a, **k: calls.append(problem.scene_id) or real(problem, *a, **k),
    )
    res = _sceneopt(args)
    assert res.exit_code == 0, res.output
    assert set(calls) and not set(calls) & first, "a finished scene was solved again"
    manifest = json.loads((out / "sceneopt_run.json").read_text())
    assert sorted(manifest["files"]) == ["results.csv", "scene.json"]
    assert not (out / ".sceneopt-run").exists()
    from sceneopt.outputs.export import load_scene_json

    assert sorted(e.scene_id for e in load_scene_json(out / "scene.json")) == [0, 1]
    # another run into the same folder needs --overwrite
    res = _sceneopt([*args, "--method", "max"])
    assert res.exit_code == 2 and "holds the outputs of another run" in _flat(res.output)


def test_optimize_full_disk_on_scene_rrd_is_one_line(tiny_multiview_dataset, simulated, tmp_path, full_disk):
    full_disk["only"] = ".rrd"
    out = tmp_path / "fused"
    res = _sceneopt(
        [
            "optimize",
            "--dataset",
            tiny_multiview_dataset,
            "--distributions",
            simulated,
            "--out",
            out,
            "--scene-ids",
            "0",
        ]
    )
    assert res.exit_code == 2, res.output
    assert f"error: {out / 'scene.rrd'}: cannot write the output (No space left on device)" in _flat(
        res.output
    )
    assert _leftovers(out) == [] and not (out / "sceneopt_run.json").exists()


def test_simulate_full_disk_is_one_line(tiny_multiview_dataset, tmp_path, full_disk):
    import numpy  # noqa: F401  (np.savez writes through a file object, not Path.write_bytes)

    out = tmp_path / "d.npz"
    import eprogdr.distribution as dist_module

    def no_space(*a, **k):
        import errno

        raise OSError(errno.ENOSPC, "No space left on device")

    full_disk["only"] = ".never"
    orig = dist_module.np.savez_compressed
    dist_module.np.savez_compressed = no_space
    try:
        res = _sceneopt(["simulate", "--dataset", tiny_multiview_dataset, "--preset", "exact", "--out", out])
    finally:
        dist_module.np.savez_compressed = orig
    assert res.exit_code == 2 and f"error: {out}: cannot write the output (No space left on device)" in _flat(
        res.output
    )
    assert list(tmp_path.iterdir()) == []
