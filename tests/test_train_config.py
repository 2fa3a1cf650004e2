"""eprogdr.train.config: the shipped configuration files load, and say the recipes the docs describe."""

from __future__ import annotations

from pathlib import Path

import pytest

from eprogdr.detector.config import load_detector_config
from eprogdr.errors import InputError
from eprogdr.train.config import config_from_mapping, load_config
from eprogdr.train.run import RANGER

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    loader = load_detector_config if "detector" in path.name else load_config
    assert loader(path) is not None


def test_the_demo_recipe_is_the_measured_cpu_recipe():
    cfg = load_config(CONFIGS / "demo.yaml")
    assert cfg.network.pretrained == "efficientnet-lite0" and cfg.network.head_init == "torch"
    assert cfg.phase1.optimizer == cfg.phase2.optimizer == "adamw"
    ab = load_config(CONFIGS / "demo_random_init.yaml")
    assert ab.network.pretrained is None and ab.phase1 == cfg.phase1 and ab.phase2 == cfg.phase2
    det = load_detector_config(CONFIGS / "demo_detector.yaml")
    assert det.network.pretrained == "efficientnet-lite0"
    stage2 = load_detector_config(CONFIGS / "demo_detector_finetune.yaml")  # trained --init from stage 1
    assert stage2.network == det.network and stage2.data == det.data
    assert stage2.optim.lr == det.optim.lr / 2 and stage2.max_steps == 2 * det.max_steps


def test_gdrnpps_gpu_recipe_stays_reachable():
    cfg = load_config(CONFIGS / "gdrnpp_gpu.yaml")
    net = cfg.network
    assert (net.backbone, net.pretrained, net.input_res) == ("convnext_base", "timm", 256)
    assert cfg.phase1.optimizer == RANGER and cfg.network.head_init == "gdrnpp"


def test_optimizer_and_head_init_are_checked():
    with pytest.raises(InputError, match="network.head_init: expected one of"):
        config_from_mapping({"network": {"head_init": "xavier"}})
    with pytest.raises(InputError, match="phase1.optimizer: expected a string"):
        config_from_mapping({"phase1": {"optimizer": 3}})


# --------------------------------------------------------------------------------------------------
# Every field of the training configs is validated, with its key path


@pytest.mark.parametrize(
    "text, message",
    [
        ("phase1: {batch_size: 0}", "phase1.batch_size: expected an integer in [1, 4096], got 0"),
        ("phase1: {batch_size: -4}", "phase1.batch_size: expected an integer in [1, 4096], got -4"),
        ("phase1: {batch_size: 1000000000}", "phase1.batch_size: expected an integer in [1, 4096]"),
        ("phase2: {checkpoint_every: 0}", "phase2.checkpoint_every: expected an integer in [1,"),
        ("phase1: {log_every: 0}", "phase1.log_every: expected an integer in [1,"),
        ("phase1: {val_every: 0}", "phase1.val_every: expected an integer in [1,"),
        ("phase1: {max_steps: 0}", "phase1.max_steps: expected an integer in [1,"),
        ("phase1: {optim: {lr: .nan}}", "phase1.optim.lr: expected a finite number > 0"),
        ("phase1: {optim: {lr: -1}}", "phase1.optim.lr: expected a finite number > 0"),
        ("phase2: {optim: {grad_clip: .nan}}", "phase2.optim.grad_clip: expected a finite number > 0"),
        ("phase1: {optim: {warmup_factor: 0}}", "phase1.optim.warmup_factor: expected a finite number > 0"),
        ("phase1: {optim: {anneal_point: 2}}", "phase1.optim.anneal_point: expected a finite number >= 0"),
        ("phase1: {optim: {weight_decay: .inf}}", "phase1.optim.weight_decay: expected a finite number"),
        ("phase1: {losses: {coord: .inf}}", "phase1.losses.coord: expected a finite number >= 0"),
        ("phase1: {losses: {coord: -1}}", "phase1.losses.coord: expected a finite number >= 0"),
        (
            "phase1: {losses: {coord: 0, mask_visib: 0, mask_amodal: 0, region: 0, point_matching: 0, "
            "centroid: 0, z: 0}}",
            "phase1.losses.coord: every loss weight is 0",
        ),
        ("phase1: {optimizer: ''}", "phase1.optimizer: expected a timm optimizer name"),
        ("phase1: {patience: -1}", "phase1.patience: expected an integer in [0,"),
        ("object_ids: []", "object_ids: expected a non-empty list of object ids"),
        ("object_ids: [0]", "object_ids: expected an integer in [1, 1000000], got 0"),
        ("object_ids: [3, 3]", "object_ids: expected distinct object ids"),
        ("num_model_points: 0", "num_model_points: expected an integer in [16, 100000], got 0"),
        ("seed: 100000000000000000000000", "seed: expected an integer in [0, 4294967295]"),
        ("seed: -1", "seed: expected an integer in [0, 4294967295]"),
        ("threads: -1", "threads: expected an integer in [0, 4096], got -1"),
        ("val_max_rois: 0", "val_max_rois: expected an integer in [1, 1000000], got 0"),
        ("num_workers: -1", "num_workers: expected an integer in [0, 256], got -1"),
        ("val_scenes: 0", "val_scenes: expected the number of scenes held out for validation"),
        ("time_limit_min: .nan", "time_limit_min: expected a finite number >= 0"),
        ("split: ../train_pbr", "split: expected the name of a split folder"),
        ("network: {num_regions: 0}", "network.num_regions: expected a positive integer"),
        ("phase1: {optim: {backbone_lr_scale: 0}}", "phase1.optim.backbone_lr_scale: expected a finite"),
        ("phase2: {optim: {backbone_freeze_steps: -1}}", "phase2.optim.backbone_freeze_steps: expected"),
        ("pnp: {relative_delta: 0}", "pnp.relative_delta: expected a number in (0, 1e+06], got 0"),
        ("pnp: {relative_delta: .nan}", "pnp.relative_delta: expected a number in (0, 1e+06], got nan"),
        ("phase1: {optim: {lr: 1" + "0" * 400 + "}}", "phase1.optim.lr: expected a finite number"),
    ],
)
def test_every_training_field_is_validated_with_its_key_path(tmp_path, text, message):
    p = tmp_path / "c.yaml"
    p.write_text(text + "\n")
    with pytest.raises(InputError) as e:
        load_config(p)
    assert "\n" not in str(e.value)
    assert str(e.value).startswith(f"{p}: ")
    if message is not None:
        assert message in str(e.value), str(e.value)


@pytest.mark.parametrize(
    "text, message",
    [
        ("batch_size: 0", "batch_size: expected an integer in [1, 4096], got 0"),
        ("batch_size: 1000000000", "batch_size: expected an integer in [1, 4096]"),
        ("checkpoint_every: 0", "checkpoint_every: expected an integer in [1,"),
        ("optim: {lr: .nan}", "optim.lr: expected a finite number > 0"),
        ("optim: {grad_clip: .nan}", "optim.grad_clip: expected a finite number > 0"),
        ("losses: {heatmap: .inf}", "losses.heatmap: expected a finite number >= 0"),
        ("seed: 100000000000000000000000", "seed: expected an integer in [0, 4294967295]"),
        ("threads: -1", "threads: expected an integer in [0, 4096]"),
        ("num_workers: -1", "num_workers: expected an integer in [0, 256]"),
        ("val_scenes: 0", "val_scenes: expected the number of scenes held out for validation"),
        ("val_iou: .nan", "val_iou: expected a finite number > 0"),
        ("object_ids: [0]", "object_ids: expected an integer in [1, 1000000], got 0"),
        ("data: {min_box_px: .inf}", "data.min_box_px: expected a finite number >= 0"),
        ("data: {flip_prob: .nan}", "data.flip_prob: expected a finite number >= 0 and <= 1"),
        ("network: {head_channels: 100000}", "network.head_channels: expected an integer in [1, 4096]"),
    ],
)
def test_every_detector_training_field_is_validated_with_its_key_path(tmp_path, text, message):
    p = tmp_path / "d.yaml"
    p.write_text(text + "\n")
    with pytest.raises(InputError) as e:
        load_detector_config(p)
    assert "\n" not in str(e.value) and message in str(e.value), str(e.value)


# --------------------------------------------------------------------------------------------------
# Malformed files in one line; inheritance (base:)


@pytest.mark.parametrize(
    "text, message",
    [
        ("phase1: {batch_size: 4\nphase2: [", "malformed YAML at line 2, column 7"),
        ("phase1:\n  batch_size: 4\n batch: 3\n", "malformed YAML at line 3, column 2"),
        ("seed: 1\nseed: 2\n", "malformed YAML at line 2, column 1: the key 'seed' is given twice"),
        ("- 1\n- 2\n", "expected a mapping of options, got list"),
    ],
)
def test_a_malformed_config_is_one_line_with_line_and_column(tmp_path, text, message):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
    assert message in str(e.value), str(e.value)
    j = tmp_path / "bad.json"
    j.write_text('{"seed": 1,\n "seed": 2}')
    twice = r"bad.json: malformed training config: the key 'seed' is given twice"
    with pytest.raises(InputError, match=twice):
        load_config(j)


def test_a_config_inherits_from_its_base_relative_to_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "base.yaml").write_text(
        "network: {backbone: resnet18, input_res: 64, output_res: 16, head_channels: 32, pnp_channels: 32}\n"
        "phase1: {batch_size: 4, max_steps: 9, optim: {lr: 0.002}}\nseed: 5\n"
    )
    (tmp_path / "sub" / "child.yaml").write_text(
        "base: ../base.yaml\nphase1: {optim: {warmup_steps: 3}}\nseed: 6\n"
    )
    cfg = load_config(tmp_path / "sub" / "child.yaml")
    assert cfg.network.backbone == "resnet18" and cfg.phase1.batch_size == 4 and cfg.phase1.max_steps == 9
    assert cfg.phase1.optim.lr == 0.002 and cfg.phase1.optim.warmup_steps == 3 and cfg.seed == 6
    # a base of a base, and the same loader for the detector's and the simulator's configs
    (tmp_path / "grand.yaml").write_text("base: sub/child.yaml\nthreads: 1\n")
    assert load_config(tmp_path / "grand.yaml").phase1.optim.warmup_steps == 3
    (tmp_path / "det.yaml").write_text(f"base: {CONFIGS / 'detector_tiny.yaml'}\nbatch_size: 2\n")
    det = load_detector_config(tmp_path / "det.yaml")
    assert (
        det.batch_size == 2
        and det.max_steps == load_detector_config(CONFIGS / "detector_tiny.yaml").max_steps
    )
    from eprogdr.simulate import SimulatorConfig

    (tmp_path / "sim0.yaml").write_text("preset: ambiguous\nnum_samples: 64\n")
    (tmp_path / "sim.yaml").write_text("base: sim0.yaml\nsigma_px: 2.0\n")
    sim = SimulatorConfig.from_file(tmp_path / "sim.yaml")
    assert sim.num_samples == 64 and sim.sigma_px == 2.0 and sim.wrong_mode_highest_prob == 0.3
    (tmp_path / "sim.yaml").write_text("num_samples: 1.5\n")
    with pytest.raises(InputError, match=r"sim.yaml: num_samples: expected an integer, got 1.5"):
        SimulatorConfig.from_file(tmp_path / "sim.yaml")


def test_missing_bases_and_cycles_are_named(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nseed: 1\n")
    with pytest.raises(
        InputError,
        match=r"a.yaml: base: the config's bases form a cycle \(.*a.yaml -> .*b.yaml -> .*a.yaml\)",
    ):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: nowhere.yaml\n")
    with pytest.raises(InputError, match=r"c.yaml: base: no such base config 'nowhere.yaml'"):
        load_config(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("base: [a.yaml]\n")
    with pytest.raises(InputError, match=r"d.yaml: base: expected the path of the config file"):
        load_config(tmp_path / "d.yaml")


DEMO_RANDOM_INIT_BEFORE = """
network: {backbone: convnext_atto, head_init: torch, backbone_kwargs: {ls_init_value: 1.0},
          input_res: 128, output_res: 32, head_channels: 128, pnp_channels: 128}
phase1:
  optimizer: adamw
  batch_size: 32
  max_steps: 1800
  optim: {lr: 0.001, warmup_steps: 50, anneal_point: 0.6}
  val_every: 200
  patience: 0
  checkpoint_every: 50
  log_every: 10
pnp: {relative_delta: 0.4}
phase2:
  optimizer: adamw
  batch_size: 32
  max_steps: 800
  optim: {lr: 0.0002, warmup_steps: 20, anneal_point: 0.5}
  val_every: 100
  patience: 0
  checkpoint_every: 50
  log_every: 5
val_scenes: 3
val_max_rois: 192
num_workers: 1
threads: 1
num_model_points: 1000
channels_last: true
"""
"""configs/demo_random_init.yaml as it was, a copy of demo.yaml, before it named demo.yaml its base (with
demo.yaml's phase 2 as it is now: 800 steps under a Huber threshold of 0.4; the A/B ran phase 1 only, which
neither changes)."""


def test_demo_random_init_inherits_demo_and_resolves_to_what_it_was(tmp_path):
    import yaml

    from eprogdr.config_io import config_to_dict

    assert yaml.safe_load((CONFIGS / "demo_random_init.yaml").read_text())["base"] == "demo.yaml"
    old = tmp_path / "old.yaml"
    old.write_text(DEMO_RANDOM_INIT_BEFORE)
    assert config_to_dict(load_config(CONFIGS / "demo_random_init.yaml")) == config_to_dict(load_config(old))


def test_inference_code_does_not_import_the_training_package():
    import subprocess
    import sys

    code = (
        "import sys; import eprogdr.estimator.estimator, eprogdr.detector.detector, eprogdr.simulate, "
        "sceneopt.runner, eprogdr.checkpoints.contents; "
        "print(sorted(m for m in sys.modules if m.startswith('eprogdr.train')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"
