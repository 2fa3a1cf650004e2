"""The detector stage: network shapes, learning on a fixed batch, exact decoding of hand-made maps, the
letterbox back to the image's pixels, resume, weights-only checkpoints, the commands and their errors."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset, load_rgb
from eprogdr.bop.detections import Detection, read_detections_json
from eprogdr.checkpoints.io import FORMAT, load_checkpoint, save_checkpoint
from eprogdr.cli import app
from eprogdr.detector.config import DetectorNetConfig, load_detector_config
from eprogdr.detector.dataset import DetectorDataset
from eprogdr.detector.detector import KIND, Detector, DetectorOptions, export_checkpoint
from eprogdr.detector.losses import detector_loss, focal_loss
from eprogdr.detector.model import CenterNet, DetectorOutput
from eprogdr.detector.recall import detection_recall
from eprogdr.detector.targets import decode, encode_targets, letterbox
from eprogdr.detector.trainer import train_detector
from eprogdr.errors import InputError

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "detector_tiny.yaml"
TINY_IDS = (1, 3, 5, 6)


@pytest.fixture(scope="module")
def tiny_run(tiny_train_dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("detector_runs") / "tiny"
    train_detector(load_detector_config(TINY), tiny_train_dataset, run)
    return run


def test_network_and_dataset_shapes(tiny_train_dataset):
    cfg = load_detector_config(TINY)
    ds = DetectorDataset(BopDataset(tiny_train_dataset), "train_pbr", TINY_IDS, cfg.data, 8)
    item = ds[(0, 1)]
    assert item["image"].shape == (3, 96, 128) and item["image"].dtype == torch.float32
    assert 0.0 <= float(item["image"].min()) and float(item["image"].max()) <= 1.0
    assert item["heatmap"].shape == (4, 12, 16)
    assert item["size"].shape == item["offset"].shape == (2, 12, 16) and item["reg_mask"].shape == (12, 16)
    assert item["reg_mask"].sum() >= 1 and float(item["heatmap"].max()) == 1.0
    model = CenterNet(cfg.network, 4)
    out = model(torch.rand(2, 3, 96, 128))
    assert out.heatmap.shape == (2, 4, 12, 16) and out.size.shape == out.offset.shape == (2, 2, 12, 16)
    out4 = CenterNet(
        DetectorNetConfig(backbone="resnet18", output_stride=4, neck_channels=16, head_channels=16), 3
    )(torch.rand(1, 3, 64, 96))
    assert out4.heatmap.shape == (1, 3, 16, 24)


def test_a_few_steps_reduce_the_loss_on_a_fixed_batch(tiny_train_dataset):
    cfg = load_detector_config(TINY)
    ds = DetectorDataset(BopDataset(tiny_train_dataset), "train_pbr", TINY_IDS, cfg.data, 8, train=False)
    batch = torch.utils.data.default_collate([ds[i] for i in range(4)])
    torch.manual_seed(0)
    model = CenterNet(cfg.network, 4)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(15):
        loss, _ = detector_loss(cfg.losses, model(batch["image"]), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3]), losses


def test_bfloat16_channels_last_training_runs(tiny_train_dataset, tmp_path):
    cfg = dataclasses.replace(
        load_detector_config(TINY), precision="bfloat16", channels_last=True, max_steps=2, val_every=2
    )
    train_detector(cfg, tiny_train_dataset, tmp_path / "bf16")
    lines = [json.loads(x) for x in (tmp_path / "bf16" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(x["loss"]) for x in lines if "loss" in x) and any("val/recall" in x for x in lines)
    assert all(
        v.dtype == torch.float32
        for v in load_checkpoint(tmp_path / "bf16" / "last.pt")["model"].values()
        if v.is_floating_point()
    )
    with pytest.raises(InputError, match=r"precision: expected one of \['float32', 'bfloat16'\]"):
        dataclasses.replace(cfg, precision="half")


def test_focal_loss_is_zero_for_a_perfect_heatmap_and_counts_peaks():
    target = torch.zeros(1, 2, 4, 4)
    target[0, 0, 1, 2] = 1.0
    perfect = torch.where(target > 0, torch.tensor(30.0), torch.tensor(-30.0))
    assert float(focal_loss(perfect, target)) < 1e-6
    # one peak predicted at p = 0.5, everything else perfect: (1 - 0.5)^2 * log 2 over 1 peak
    half = perfect.clone()
    half[0, 0, 1, 2] = 0.0
    assert float(focal_loss(half, target)) == pytest.approx(0.25 * np.log(2), rel=1e-5)


def test_decoding_recovers_boxes_from_hand_made_maps_exactly():
    # Two objects on an 8-px grid, maps written by hand from the module's definition (not by the encoder).
    stride, Ho, Wo = 8, 30, 40
    heat = torch.zeros(1, 3, Ho, Wo)
    size = torch.zeros(1, 2, Ho, Wo)
    offset = torch.zeros(1, 2, Ho, Wo)
    truth = {0: (100.0, 60.0, 164.0, 108.0), 2: (10.0, 200.0, 58.0, 236.0)}  # x0, y0, x1, y1 input px
    for c, (x0, y0, x1, y1) in truth.items():
        cx, cy = (x0 + x1) / 2 / stride, (y0 + y1) / 2 / stride
        ix, iy = int(cx), int(cy)
        heat[0, c, iy, ix] = 0.9 if c == 0 else 0.8
        heat[0, c, iy, ix + 1] = 0.5  # a shoulder, suppressed by the peak NMS
        size[0, :, iy, ix] = torch.tensor([(x1 - x0) / stride, (y1 - y0) / stride])
        offset[0, :, iy, ix] = torch.tensor([cx - ix, cy - iy])
    (r,) = decode(heat, size, offset, stride, score_threshold=0.3, max_detections=10, top_k_per_object=5)
    assert r.classes.tolist() == [0, 2]
    assert r.scores.tolist() == pytest.approx([0.9, 0.8])
    assert r.boxes.tolist() == [list(truth[0]), list(truth[2])]
    # the encoder gives the same maps' peaks, sizes and offsets
    t = encode_targets(np.array([truth[0], truth[2]]), np.array([0, 2]), 3, (Ho, Wo), stride)
    assert np.argwhere(t["heatmap"] == 1.0).tolist() == [[0, 10, 16], [2, 27, 4]]
    assert np.allclose(t["size"][:, t["reg_mask"] > 0], size[0][:, t["reg_mask"] > 0].numpy())
    assert np.allclose(t["offset"][:, t["reg_mask"] > 0], offset[0][:, t["reg_mask"] > 0].numpy())
    # top_k_per_object and the score threshold
    (r,) = decode(heat, size, offset, stride, score_threshold=0.85, max_detections=10, top_k_per_object=5)
    assert r.classes.tolist() == [0]


class _StandIn(torch.nn.Module):
    """A stand-in network of 2 classes at output stride 8; subclasses make its maps."""

    def __init__(self):
        super().__init__()
        self.config = DetectorNetConfig(output_stride=8)
        self.num_classes = 2


class _FixedMaps(_StandIn):
    """One peak of class 1 at cell (x 10, y 5) with offset (0.5, 0.25), size (4, 2), whatever the input."""

    def forward(self, x):
        b, _, h, w = x.shape
        heat = torch.full((b, 2, h // 8, w // 8), -20.0)
        heat[:, 1, 5, 10] = 3.0
        size = torch.zeros(b, 2, h // 8, w // 8)
        size[:, :, 5, 10] = torch.tensor([4.0, 2.0])
        offset = torch.zeros(b, 2, h // 8, w // 8)
        offset[:, :, 5, 10] = torch.tensor([0.5, 0.25])
        return DetectorOutput(heat, size, offset)


def test_detect_returns_boxes_in_the_original_image_pixels():
    det = Detector(_FixedMaps(), (7, 9), (320, 240), DetectorOptions(flip_test=False))
    image = np.zeros((360, 640, 3), np.uint8)  # letterboxed at scale 0.5 into 320x180 (+ 60 rows of padding)
    (d,) = det.detect(image, scene_id=4, im_id=2)
    assert isinstance(d, Detection) and (d.scene_id, d.im_id, d.obj_id) == (4, 2, 9)
    # input box: centre ((10.5, 5.25) * 8) = (84, 42), size (32, 16) -> [68, 34, 32, 16]; / 0.5 in the image
    assert d.bbox == pytest.approx((136.0, 68.0, 64.0, 32.0))
    assert d.score == pytest.approx(float(torch.sigmoid(torch.tensor(3.0))))
    assert d.time > 0
    tf, resized = letterbox((640, 360), (320, 240))
    assert resized == (320, 180) and tf.scale == (0.5, 0.5)


def test_flip_test_averages_the_mirrored_maps_cell_for_cell():
    # The stand-in ignores its input, so the mirrored pass puts the same peak at the mirrored cell: each
    # of the two peaks is averaged with a background cell. Of 40 cells, cell 10 mirrors onto cell 29;
    # the offsets are the image's own, 0 there, so its centre is 29 * 8 = 232 px (an off-by-one cell
    # would put it at 224 or 240).
    det = Detector(_FixedMaps(), (7, 9), (320, 240), DetectorOptions(score_threshold=0.2))
    assert det.options.flip_test
    image = np.zeros((240, 320, 3), np.uint8)  # the canvas itself: no letterbox scale
    dets = det.detect(image)
    assert len(dets) == 2
    half = float((torch.sigmoid(torch.tensor(3.0)) + torch.sigmoid(torch.tensor(-20.0))) / 2)
    assert [d.score for d in dets] == pytest.approx([half, half])
    centres = sorted(d.bbox[0] + d.bbox[2] / 2 for d in dets)
    assert centres == pytest.approx([84.0, 232.0])
    # the sizes, too, are averaged with the background's zeros: (4, 2) cells become (2, 1), 16 x 8 px
    assert all(d.bbox[2:] == pytest.approx((16.0, 8.0)) for d in dets)


def test_flip_test_keeps_the_detections_of_a_mirror_symmetric_network():
    class Bright(_StandIn):
        # Heatmap logits from the image's brightness per 8 px cell: mirroring commutes with it.
        def forward(self, x):
            cells = torch.nn.functional.avg_pool2d(x.mean(1, keepdim=True), 8)
            heat = torch.cat([cells * 0 - 20.0, 40.0 * cells - 20.0], dim=1)
            size = torch.full((len(x), 2, *cells.shape[2:]), 2.0)
            return DetectorOutput(heat, size, torch.zeros_like(size))

    image = np.zeros((240, 320, 3), np.uint8)
    image[40:48, 80:88] = 255  # one bright cell, (x 10, y 5)
    plain, flipped = (
        Detector(Bright(), (7, 9), (320, 240), DetectorOptions(flip_test=flip)).detect(image)
        for flip in (False, True)
    )
    assert len(plain) == 1 and [d.bbox for d in flipped] == [d.bbox for d in plain]
    assert flipped[0].score == pytest.approx(plain[0].score)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((20, 30, 3), np.float32),
        np.zeros((20, 30), np.uint8),
        np.zeros((20, 30, 4), np.uint8),
        [[0, 0, 0]],
        np.zeros((1, 30, 3), np.uint8),
    ],
)
def test_bad_images_get_a_clear_error(bad):
    det = Detector(_FixedMaps(), (7, 9), (320, 240))
    with pytest.raises(InputError, match=r"^image: expected"):
        det.detect(bad)


def test_options_are_checked():
    with pytest.raises(InputError, match="score_threshold: expected a number in"):
        DetectorOptions(score_threshold=1.5)
    with pytest.raises(InputError, match="peak_kernel: expected an odd window"):
        DetectorOptions(peak_kernel=4)
    with pytest.raises(InputError, match="nms_iou"):
        DetectorOptions(nms_iou=0.0)
    with pytest.raises(InputError, match="flip_test: expected true or false"):
        DetectorOptions(flip_test="yes")


def test_the_trained_detector_detects_in_an_image_of_the_dataset(tiny_run, tiny_multiview_dataset):
    det = Detector.from_checkpoint(
        tiny_run / "best.pt", device="cpu", options=DetectorOptions(score_threshold=0.0)
    )
    assert det.obj_ids == TINY_IDS
    torch.nn.init.constant_(det.model.size[-1].bias, 3.0)  # 4 steps teach no sizes yet: 3 cells, 24 px
    rec = BopDataset(tiny_multiview_dataset).image("test", 0, 0)
    image = load_rgb(rec)
    dets = det.detect(image, scene_id=0, im_id=0)
    assert dets and len(dets) <= det.options.max_detections
    H, W = image.shape[:2]
    for d in dets:
        x, y, w, h = d.bbox
        assert 0 <= x and 0 <= y and x + w <= W + 1e-6 and y + h <= H + 1e-6 and w > 0 and h > 0
        assert d.obj_id in TINY_IDS and 0.0 <= d.score <= 1.0
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)


def test_run_folder_follows_the_training_conventions(tiny_run):
    names = {p.name for p in tiny_run.iterdir()}
    assert {"config.yaml", "metrics.jsonl", "tb", "last.pt", "best.pt", "summary.json"} <= names
    cfg = yaml.safe_load((tiny_run / "config.yaml").read_text())
    assert cfg["network"]["backbone"] == "regnetx_002" and cfg["resolved_for"]["obj_ids"] == list(TINY_IDS)
    lines = [json.loads(x) for x in (tiny_run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "loss" in x] == [1, 2, 3, 4]
    assert any("val/recall" in x for x in lines)
    ck = load_checkpoint(tiny_run / "last.pt")
    assert ck["kind"] == KIND and ck["step"] == 4 and "optimizer" in ck


def test_resume_after_a_kill_continues_at_the_same_step_with_the_same_state(tiny_train_dataset, tmp_path):
    cfg = dataclasses.replace(load_detector_config(TINY), val_every=100)
    train_detector(cfg, tiny_train_dataset, tmp_path / "straight")

    class Killed(Exception):
        pass

    def kill_at_3(step, total, values):
        if step == 3:
            raise Killed

    with pytest.raises(Killed):
        train_detector(cfg, tiny_train_dataset, tmp_path / "killed", on_log=kill_at_3)
    assert load_checkpoint(tmp_path / "killed" / "last.pt")["step"] == 2
    result = train_detector(cfg, tiny_train_dataset, tmp_path / "killed", resume=True)
    assert result.step == 4
    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "killed" / "last.pt")
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.allclose(a["model"][k].float(), b["model"][k].float(), atol=1e-6), k
    with pytest.raises(InputError, match="not empty: pass --resume"):
        train_detector(cfg, tiny_train_dataset, tmp_path / "killed")
    with pytest.raises(InputError, match="no last.pt"):
        train_detector(cfg, tiny_train_dataset, tmp_path / "fresh", resume=True)


def test_the_time_limit_stops_after_a_validation_of_the_last_weights(tiny_train_dataset, tmp_path):
    cfg = dataclasses.replace(load_detector_config(TINY), time_limit_min=1e-6, val_every=100)
    result = train_detector(cfg, tiny_train_dataset, tmp_path / "tl")
    assert result.stopped == "time_limit" and result.step == 1
    assert load_checkpoint(tmp_path / "tl" / "best.pt")["step"] == 1
    assert not load_checkpoint(tmp_path / "tl" / "last.pt")["stopped"]  # resumable


def test_init_starts_from_a_checkpoint_s_weights(tiny_run, tiny_train_dataset, tmp_path):
    cfg = dataclasses.replace(load_detector_config(TINY), max_steps=2, val_every=100)
    train_detector(cfg, tiny_train_dataset, tmp_path / "ft", init=tiny_run / "best.pt")
    ck = load_checkpoint(tmp_path / "ft" / "last.pt")
    assert ck["step"] == 2
    assert yaml.safe_load((tmp_path / "ft" / "config.yaml").read_text())["resolved_for"]["init"] == str(
        tiny_run / "best.pt"
    )
    with pytest.raises(InputError, match="--init: the checkpoint is for objects"):
        train_detector(
            dataclasses.replace(cfg, object_ids=(1, 3)),
            tiny_train_dataset,
            tmp_path / "x",
            init=tiny_run / "best.pt",
        )


def test_a_pickled_checkpoint_is_refused_and_an_estimator_checkpoint_is_named(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "version": 1, "kind": KIND, "x": argparse.Namespace(cmd="rm -rf ~")}, path)
    with pytest.raises(InputError, match=r"evil.pt: refused: the file holds a pickled Python object"):
        Detector.from_checkpoint(path)
    save_checkpoint(tmp_path / "est.pt", {"config": {}, "model": {}})
    with pytest.raises(InputError, match="est.pt: not a detector checkpoint"):
        Detector.from_checkpoint(tmp_path / "est.pt")


def test_export_is_float16_and_loads_back_as_float32(tiny_run, tmp_path):
    export_checkpoint(tiny_run / "best.pt", tmp_path / "small.pt")
    ck = load_checkpoint(tmp_path / "small.pt")
    assert "optimizer" not in ck
    assert all(v.dtype == torch.float16 for v in ck["model"].values() if v.is_floating_point())
    full = Detector.from_checkpoint(tiny_run / "best.pt", device="cpu")
    half = Detector.from_checkpoint(tmp_path / "small.pt", device="cpu")
    assert all(p.dtype == torch.float32 for p in half.model.parameters())
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        assert torch.allclose(
            torch.sigmoid(full.model(x).heatmap), torch.sigmoid(half.model(x).heatmap), atol=2e-2
        )


def test_config_files_name_the_bad_option(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("data: {flip: 0.5}\n")
    with pytest.raises(InputError, match=r"c.yaml: data: unknown option\(s\) \['flip'\]"):
        load_detector_config(p)
    p.write_text("network: {output_stride: 16}\n")
    with pytest.raises(InputError, match="c.yaml: network.output_stride: expected 4 or 8"):
        load_detector_config(p)
    p.write_text("data: {input_width: 100}\n")
    with pytest.raises(InputError, match="data.input_width: expected a multiple of the output stride 8"):
        load_detector_config(p)


def test_recall_counts_matches_at_iou_half(tiny_multiview_dataset):
    ds = BopDataset(tiny_multiview_dataset)
    gt = [
        Detection(r.scene_id, r.im_id, g.obj_id, g.info.bbox_visib, 1.0)
        for r in ds.images("test")
        for g in r.gt
        if g.info.visib_fract >= 0.1
    ]
    report = detection_recall(gt, ds, "test")
    assert report.recall == 1.0 and report.precision == 1.0 and report.overall.instances == len(gt)
    # shifted by 60 % of the width: IoU < 0.5, every instance missed, every detection false
    moved = [dataclasses.replace(d, bbox=(d.bbox[0] + 0.6 * d.bbox[2], *d.bbox[1:])) for d in gt]
    report = detection_recall(moved, ds, "test")
    assert report.recall == 0.0 and report.precision == 0.0
    # a duplicate of each detection, lower score: recall stays 1, precision halves
    dup = gt + [dataclasses.replace(d, score=0.5) for d in gt]
    assert detection_recall(dup, ds, "test").precision == pytest.approx(0.5)
    assert "| all |" in report.table()


def test_commands_train_detect_and_refuse(tiny_run, tiny_train_dataset, tiny_multiview_dataset, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    r = runner.invoke(
        app,
        ["train-detector", "--dataset", str(tiny_train_dataset), "--out", str(run), "--config", str(TINY)],
    )
    assert r.exit_code == 0, r.output
    assert "stopped at step 4" in r.output and (run / "last.pt").is_file()
    out = tmp_path / "dets.json"
    args = [
        "detect",
        "--dataset",
        str(tiny_multiview_dataset),
        "--split",
        "test",
        "--checkpoint",
        str(run / "best.pt"),
        "--out",
        str(out),
        "--score-threshold",
        "0.0",
        "--device",
        "cpu",
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "recall" in r.output and "| all |" in r.output
    dets = read_detections_json(out)
    assert dets and {d.obj_id for d in dets} <= set(TINY_IDS)
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0
    # without the flip test the image's own maps alone: other scores
    assert runner.invoke(app, [*args, "--overwrite", "--no-flip-test"]).exit_code == 0
    plain = read_detections_json(out)
    assert sorted(d.score for d in plain) != sorted(d.score for d in dets)
    # a checkpoint for other objects than the dataset's models
    other = tmp_path / "other.pt"
    cfg = load_detector_config(TINY)
    from eprogdr.detector.config import detector_config_to_dict

    save_checkpoint(
        other,
        {
            "kind": KIND,
            "config": detector_config_to_dict(cfg),
            "obj_ids": [1, 2],
            "model": CenterNet(cfg.network, 2).state_dict(),
        },
    )
    r = runner.invoke(app, [*args[:6], str(other), "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 2
    assert "trained for objects [1, 2]; objects [2] are not among the models [1, 3, 5, 6]" in r.output
    assert not (tmp_path / "o.json").exists()
    # the output inside the dataset's ground truth is refused before any work
    r = runner.invoke(app, [*args[:8], str(tiny_multiview_dataset / "test" / "d.json")])
    assert r.exit_code == 2 and "ground truth" in r.output


@pytest.mark.slow
def test_torchrun_trains_the_detector_with_two_cpu_processes(tiny_train_dataset, tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "eprogdr.cli",
        "train-detector",
        "--config",
        str(TINY),
        "--dataset",
        str(tiny_train_dataset),
        "--out",
        str(out),
    ]
    proc = subprocess.run(
        cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ck = load_checkpoint(out / "last.pt")
    assert ck["step"] == 4 and len(ck["rng"]) == 2
    assert json.loads((out / "summary.json").read_text())["world_size"] == 2
