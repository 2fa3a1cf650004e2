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
    assert load_detector_config(CONFIGS / "demo_detector.yaml").network.pretrained == "efficientnet-lite0"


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
