"""The hostile cases of training, checkpoints and configuration, kept so that they stay fixed.

Each case checks the outcome and, for a refusal, the one-line message naming the file, field or
argument: ``--out`` inside a dataset or a file (item 3), ``export`` of a detector (4), SIGTERM during a
save and stale temporaries (5), an unbounded batch (6), bad configs before any work (7), ``--init`` of
another network (8), a full disk under ``torch.save`` (9), crafted checkpoints (12), and the "late,
unnamed or misleading" ones: a detector checkpoint given to ``predict``, refused pickles, a pretrained
hub never reached, flipped bytes (checksums), malformed YAML, SIGINT's exit 130 and ``metrics.jsonl``
without repeated steps after a resume. The configuration fields themselves: ``tests/test_train_config.py``.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from eprogdr.checkpoints import DETECTOR, ESTIMATOR, SHIPPED, shipped_path
from eprogdr.checkpoints.io import FORMAT, load_checkpoint, save_checkpoint
from eprogdr.cli import app
from eprogdr.cli_support import write_error
from eprogdr.errors import InputError
from tests.network_fixtures import TINY_CONFIG

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]
DEMO_ESTIMATOR = shipped_path(ESTIMATOR, "demo")
DEMO_DETECTOR = shipped_path(DETECTOR, "demo")
DETECTOR_TINY = REPO / "configs" / "detector_tiny.yaml"


def _flat(text: str) -> str:
    return " ".join(text.split())


def _error_line(res) -> str:
    lines = [x for x in res.output.strip().splitlines() if x.strip()]
    assert len(lines) == 1, res.output
    return lines[0]


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name]


def _train(*args: str):
    return runner.invoke(app, ["train", *map(str, args)])


@pytest.fixture
def full_disk(monkeypatch):
    """Every file write through eprogdr.atomic_io fails half-way with ENOSPC (after ``allow`` writes)."""
    state = {"allow": 0}
    real = Path.write_bytes

    def write_bytes(self, data):
        if state["allow"] > 0:
            state["allow"] -= 1
            return real(self, data)
        real(self, bytes(memoryview(data)[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    return state


# ------------------------------------------------------------------------------------------------
# item 3: --out goes through check_output


@pytest.mark.parametrize("command", ["train", "train-detector"])
def test_out_inside_a_dataset_split_is_refused_before_any_work(tiny_train_dataset, command):
    out = tiny_train_dataset / "train_pbr" / "000099"
    args = [command, "--dataset", str(tiny_train_dataset), "--out", str(out)]
    if command == "train":
        args += ["--config", str(TINY_CONFIG), "--phase", "1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    line = _flat(res.output)
    assert f"{out}: --out: lies inside the dataset's ground truth" in line
    assert not out.exists()


def test_out_that_is_a_file_is_one_line(tiny_train_dataset, tmp_path):
    out = tmp_path / "notes.txt"
    out.write_text("mine")
    res = _train("--config", TINY_CONFIG, "--dataset", tiny_train_dataset, "--phase", 1, "--out", out)
    assert res.exit_code == 2 and res.exception is None or isinstance(res.exception, SystemExit)
    assert f"{out}: --out: exists and is not a folder" in _error_line(res)
    assert out.read_text() == "mine"
    res = _train("--config", TINY_CONFIG, "--dataset", tiny_train_dataset, "--phase", 1, "--out", out / "run")
    assert res.exit_code == 2 and "is not a folder" in _error_line(res)


# ------------------------------------------------------------------------------------------------
# items 6 and 7: a bad config is refused up front and leaves nothing behind


@pytest.mark.parametrize(
    "text, message",
    [
        ("phase1: {batch_size: 1000000000}", "phase1.batch_size: expected an integer in [1, 4096]"),
        ("phase1: {optim: {lr: .nan}}", "phase1.optim.lr: expected a finite number > 0"),
        ("phase1: {losses: {coord: .inf}}", "phase1.losses.coord: expected a finite number >= 0"),
        ("object_ids: [99]", "object_ids: objects [99] have no model"),
        ("val_scenes: 0", "val_scenes: expected the number of scenes held out for validation (>= 1)"),
        ("val_scenes: 3", "split 'train_pbr' has 3 scene(s); 3 are held out for validation"),
        ("phase1: {batch_size: 4\nphase2: [", "malformed YAML at line 2, column 7"),
    ],
)
def test_a_bad_config_is_one_line_before_any_work_and_leaves_no_run_folder(
    tiny_train_dataset, tmp_path, text, message
):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(f"base: {TINY_CONFIG}\n{text}\n" if "malformed" not in message else text)
    out = tmp_path / "run"
    t0 = time.perf_counter()
    res = _train("--config", cfg, "--dataset", tiny_train_dataset, "--phase", 1, "--out", out)
    assert res.exit_code == 2, res.output
    assert message in _error_line(res)
    assert time.perf_counter() - t0 < 30  # refused before building anything large (batch 10^9 hung)
    assert not out.exists()


def test_a_run_stopped_before_its_first_checkpoint_does_not_block_the_retry(tmp_path):
    from eprogdr.train.run import open_run_dir

    run = tmp_path / "run"
    (run / "tb").mkdir(parents=True)
    (run / "config.yaml").write_text("seed: 0\n")
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    (run / ".last.pt.abc123.tmp.pt").write_bytes(b"half")
    assert open_run_dir(run, False) is None
    assert list(run.iterdir()) == []
    (run / "notes.txt").write_text("mine")  # a folder holding anything else is still refused
    with pytest.raises(InputError, match="not empty: pass --resume"):
        open_run_dir(run, False)


# ------------------------------------------------------------------------------------------------
# item 4: export keeps the kind


def test_export_of_a_detector_checkpoint_keeps_its_kind(tmp_path):
    from eprogdr.detector import Detector
    from eprogdr.estimator import Estimator, export_checkpoint

    out = tmp_path / "det.pt"
    res = runner.invoke(app, ["export", "--checkpoint", str(DEMO_DETECTOR), "--out", str(out), "--float32"])
    assert res.exit_code == 0, res.output
    assert "(detector," in res.output
    ck = load_checkpoint(out)
    assert ck["kind"] == DETECTOR and "optimizer" not in ck
    assert Detector.from_checkpoint(out, device="cpu").obj_ids == (1, 2, 3, 4, 5, 6)
    out2 = tmp_path / "est.pt"
    res = runner.invoke(app, ["export", "--checkpoint", str(DEMO_ESTIMATOR), "--out", str(out2)])
    assert res.exit_code == 0 and load_checkpoint(out2)["kind"] == ESTIMATOR
    assert Estimator.from_checkpoint(out2, device="cpu").obj_ids == (1, 2, 3, 4, 5, 6)
    with pytest.raises(InputError, match=r"det.pt: not an estimator checkpoint \(kind 'detector'\)"):
        export_checkpoint(out, tmp_path / "x.pt")


# ------------------------------------------------------------------------------------------------
# item 5: SIGTERM during a save, stale temporaries


def _run(tmp_path: Path):
    from eprogdr.train.distributed import DistInfo
    from eprogdr.train.run import TrainingRun

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    return TrainingRun(run_dir, DistInfo(0, 1, torch.device("cpu")), 10, None), run_dir


def test_sigterm_during_a_checkpoint_save_leaves_no_temporary_and_keeps_last_pt(tmp_path, monkeypatch):
    from eprogdr.train.run import TrainingInterrupted

    run, run_dir = _run(tmp_path)
    run.step = 2
    run.checkpoint({"step": 2, "model": {"w": torch.ones(1000)}})
    before = (run_dir / "last.pt").read_bytes()
    real = Path.write_bytes

    def write_half_then_sigterm(self, data):
        real(self, bytes(memoryview(data)[: len(data) // 2]))
        os.kill(os.getpid(), signal.SIGTERM)  # the handler raises here, half-way through the save
        raise AssertionError("SIGTERM did not interrupt the save")

    previous = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(Path, "write_bytes", write_half_then_sigterm)
    run.step = 4
    with pytest.raises(TrainingInterrupted) as e, run.interrupts():
        run.checkpoint({"step": 4, "model": {"w": torch.zeros(1000)}})
    monkeypatch.undo()
    assert e.value.signum == signal.SIGTERM and e.value.step == 4 and e.value.saved_step == 2
    assert "SIGTERM: training stopped at step 4" in e.value.message and "--resume" in e.value.message
    assert _leftovers(run_dir) == []
    assert (run_dir / "last.pt").read_bytes() == before
    assert signal.getsignal(signal.SIGTERM) == previous  # the handler is the loop's only


def test_a_resume_sweeps_the_temporaries_of_a_killed_save(tmp_path):
    from eprogdr.train.run import open_run_dir

    run = tmp_path / "run"
    save_checkpoint(run / "last.pt", {"step": 2})
    stale = [
        run / ".last.pt.k1l2e3d4.tmp.pt",
        run / ".best.pt.x9y8.tmp.pt",
        run / ".summary.json.ab.tmp.json",
    ]
    for p in stale:
        p.write_bytes(b"\0" * 4096)
    (run / ".mine.tmp").write_text("not a run file")
    assert open_run_dir(run, True)["step"] == 2
    assert not any(p.exists() for p in stale) and (run / ".mine.tmp").exists()


# ------------------------------------------------------------------------------------------------
# item 8: --init from another network


def test_init_from_a_checkpoint_of_another_network_names_the_fields(tiny_train_dataset, tmp_path):
    res = _train(
        "--config",
        TINY_CONFIG,
        "--dataset",
        tiny_train_dataset,
        "--phase",
        2,
        "--init",
        DEMO_ESTIMATOR,
        "--out",
        tmp_path / "p2",
    )
    assert res.exit_code == 2, res.output
    line = _error_line(res)
    assert f"{DEMO_ESTIMATOR}: --init: the checkpoint's network differs from the config's in" in line
    assert "network.backbone (checkpoint 'tf_efficientnet_lite0', config 'resnet18')" in line
    assert "network.input_res (checkpoint 128, config 64)" in line and "size mismatch" not in line
    assert not (tmp_path / "p2").exists()
    res = runner.invoke(
        app,
        [
            "train-detector",
            "--config",
            str(DETECTOR_TINY),
            "--dataset",
            str(tiny_train_dataset),
            "--init",
            str(DEMO_DETECTOR),
            "--out",
            str(tmp_path / "det"),
        ],
    )
    assert res.exit_code == 2, res.output
    line = _error_line(res)
    assert "--init: the checkpoint's network differs" in line and "network.backbone" in line


# ------------------------------------------------------------------------------------------------
# item 9: a full disk under torch.save


def test_a_full_disk_during_a_checkpoint_save_is_an_os_error_and_last_pt_stays(tmp_path, full_disk):
    full_disk["allow"] = 1
    path = tmp_path / "run" / "last.pt"
    save_checkpoint(path, {"step": 1, "model": {"w": torch.ones(10)}})
    with pytest.raises(OSError) as e:
        save_checkpoint(path, {"step": 2, "model": {"w": torch.zeros(10)}})
    assert e.value.errno == errno.ENOSPC and Path(e.value.filename) == path
    assert load_checkpoint(path)["step"] == 1 and _leftovers(tmp_path) == []
    err = write_error(e.value, tmp_path / "run")
    assert str(err) == f"{path}: cannot write the output (No space left on device)"


def test_a_full_disk_during_export_is_one_line(tmp_path, full_disk):
    out = tmp_path / "model.pt"
    res = runner.invoke(app, ["export", "--checkpoint", str(DEMO_DETECTOR), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert _error_line(res) == f"error: {out}: cannot write the output (No space left on device)"
    assert not out.exists() and _leftovers(tmp_path) == []


# ------------------------------------------------------------------------------------------------
# item 12 and the misleading ones: crafted checkpoints, kinds, pickles, checksums, hubs


@pytest.fixture(scope="module")
def demo_estimator_payload() -> dict:
    return load_checkpoint(DEMO_ESTIMATOR)


@pytest.mark.parametrize(
    "change, field, text",
    [
        ({"model": torch.zeros(3)}, "model", "expected a state dict"),
        ({"model": {"w": "not a tensor"}}, "model", "'w' holds a str"),
        ({"n_train_points": float("nan")}, "n_train_points", "expected a positive integer, got nan"),
        ({"n_train_points": -3}, "n_train_points", "expected a positive integer"),
        ({"obj_ids": ["a", "b"]}, "obj_ids", "expected a list of distinct integer object ids"),
        ({"obj_ids": [1, 1, 2, 3, 4, 5]}, "obj_ids", "expected a list of distinct integer object ids"),
        ({"config": [1, 2]}, "config", "expected a mapping, got list"),
        ({"config": {"network": {"input_res": "big"}}}, "config.network.input_res", "expected an integer"),
        ({"config": {"pnp": {"relative_delta": -1}}}, "config.pnp.relative_delta", "expected a number in (0"),
        ({"kind": "teapot"}, "kind", "unknown checkpoint kind 'teapot'"),
    ],
)
def test_a_crafted_estimator_checkpoint_names_the_file_and_the_field(
    demo_estimator_payload, tmp_path, change, field, text
):
    from eprogdr.estimator import Estimator

    path = tmp_path / "crafted.pt"
    save_checkpoint(path, {**demo_estimator_payload, **change})
    with pytest.raises(InputError) as e:
        Estimator.from_checkpoint(path, device="cpu")
    assert str(e.value).startswith(f"{path}: {field}: "), str(e.value)
    assert text in str(e.value) and "\n" not in str(e.value)


def test_a_crafted_detector_checkpoint_names_the_file_and_the_field(tmp_path):
    from eprogdr.detector import Detector

    ck = load_checkpoint(DEMO_DETECTOR)
    for change, field in (({"obj_ids": ["x"]}, "obj_ids"), ({"model": torch.ones(2)}, "model")):
        path = tmp_path / "crafted.pt"
        save_checkpoint(path, {**ck, **change})
        with pytest.raises(InputError, match=rf"crafted.pt: {field}: expected"):
            Detector.from_checkpoint(path, device="cpu")


def test_a_detector_checkpoint_given_to_predict_says_so(tiny_train_dataset, tmp_path):
    out = tmp_path / "d.npz"
    res = runner.invoke(
        app,
        [
            "predict",
            "--dataset",
            str(tiny_train_dataset),
            "--split",
            "train_pbr",
            "--estimator",
            str(DEMO_DETECTOR),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 2, res.output
    line = _error_line(res)
    assert f"{DEMO_DETECTOR}: is a detector checkpoint (kind 'detector')" in line
    assert "unknown option" not in line and not out.exists()


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_a_refused_pickle_says_it_holds_code_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "version": 1, "x": _Payload()}, path)
    with pytest.raises(InputError) as e:
        load_checkpoint(path)
    assert "refused" in str(e.value) and "holds code objects" in str(e.value)
    assert "corrupt pickle data" not in str(e.value) and "system" in str(e.value)
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Payload(), protocol=4))
    with pytest.raises(InputError, match=r"raw.pt: refused: holds code objects or pickle instructions"):
        load_checkpoint(raw)


def _flip(path: Path, marker: bytes, n: int = 4096) -> None:
    data = bytearray(path.read_bytes())
    at = data.find(marker)
    assert at > 0
    for i in range(at, at + n):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def test_flipped_bytes_are_refused_by_the_checksum_and_old_checkpoints_still_load(tmp_path):
    from eprogdr.estimator import Estimator

    w = torch.arange(4096, dtype=torch.float32)
    path = tmp_path / "w.pt"
    save_checkpoint(path, {"model": {"w": w}})
    assert "checksum" in load_checkpoint(path)
    _flip(path, w.numpy().tobytes()[:64])
    with pytest.raises(InputError, match=r"w.pt: checksum: refused: the weights do not match"):
        load_checkpoint(path)
    # a checkpoint written before checksums (no "checksum" entry) loads unchecked, as it was written
    save_checkpoint(path, {"model": {"w": w}})
    before = torch.load(path, weights_only=True)
    before.pop("checksum")
    torch.save(before, tmp_path / "old.pt")
    assert torch.equal(load_checkpoint(tmp_path / "old.pt")["model"]["w"], w)
    # the shipped checkpoints carry theirs, and it holds
    for s in SHIPPED:
        assert "checksum" in torch.load(shipped_path(s.kind, s.name), weights_only=True)
        load_checkpoint(shipped_path(s.kind, s.name))
    assert Estimator.from_checkpoint("demo", device="cpu").obj_ids == (1, 2, 3, 4, 5, 6)


def test_a_trained_checkpoint_never_reaches_for_a_model_hub_or_a_weights_file(tmp_path, monkeypatch):
    import socket

    import timm.models

    from eprogdr.detector import Detector
    from eprogdr.detector.config import DetectorNetConfig
    from eprogdr.detector.model import CenterNet
    from eprogdr.estimator import Estimator
    from eprogdr.net.config import NetworkConfig
    from eprogdr.net.model import EProGDR

    def no_network(*a, **k):
        raise AssertionError("a trained checkpoint reached for the network")

    monkeypatch.setattr(socket, "create_connection", no_network)
    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(timm.models, "load_pretrained", no_network, raising=False)
    tiny = dict(backbone="resnet18", input_res=64, output_res=16, head_channels=32, pnp_channels=32)
    net = EProGDR(NetworkConfig(**tiny), np.zeros((1, 3)), np.ones((1, 3)), load_pretrained=False)
    for pretrained in (True, "timm", str(tmp_path / "nowhere.pth")):
        path = tmp_path / "est.pt"
        save_checkpoint(
            path,
            {
                "kind": ESTIMATOR,
                "config": {"network": {**tiny, "pretrained": pretrained}},
                "obj_ids": [7],
                "n_train_points": 256,
                "model": net.state_dict(),
            },
        )
        assert Estimator.from_checkpoint(path, device="cpu").obj_ids == (7,)
    det = CenterNet(DetectorNetConfig(neck_channels=32, head_channels=32), 1, load_pretrained=False)
    path = tmp_path / "det.pt"
    save_checkpoint(
        path,
        {
            "kind": DETECTOR,
            "config": {
                "network": {"pretrained": "timm", "neck_channels": 32, "head_channels": 32},
                "data": {"input_width": 64, "input_height": 64},
            },
            "obj_ids": [7],
            "model": det.state_dict(),
        },
    )
    assert Detector.from_checkpoint(path, device="cpu").obj_ids == (7,)


# ------------------------------------------------------------------------------------------------
# SIGINT: exit 130 with where it stopped; the resume logs no step twice


def test_sigint_exits_130_with_where_it_stopped_and_the_resume_repeats_no_step(
    tiny_train_dataset, tmp_path, monkeypatch
):
    from eprogdr.train.run import TrainingRun

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"base: {TINY_CONFIG}\nphase1: {{max_steps: 4, val_every: 100, checkpoint_every: 2}}\n")
    out = tmp_path / "run"
    real_log = TrainingRun.log

    def log_then_sigint(self, values):
        real_log(self, values)
        if self.step == 3:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(TrainingRun, "log", log_then_sigint)
    # Python's own SIGINT handling, as a terminal gives it: a shell that starts the suite in the
    # background starts it with SIGINT ignored, and Python then installs no handler of its own
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    args = ["--config", cfg, "--dataset", tiny_train_dataset, "--phase", 1, "--out", out]
    try:
        res = _train(*args)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert res.exit_code == 130, res.output
    assert (
        f"SIGINT: training stopped at step 3; {out / 'last.pt'} holds step 2: run the same command with "
        "--resume to continue from there" in _flat(res.output)
    )
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]
    monkeypatch.setattr(TrainingRun, "log", real_log)
    res = _train(*args, "--resume")
    assert res.exit_code == 0, res.output
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    # one training line per step (the stopped invocation's step 3 is not kept twice), then the validation
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    assert [r["step"] for r in rows if "val/add_s_0.1d" in r] == [4]
    assert load_checkpoint(out / "last.pt")["step"] == 4 and _leftovers(out) == []


def test_a_config_that_is_no_dataclass_is_refused():
    from eprogdr.train.trainer import train

    with pytest.raises(InputError, match="config: expected a TrainConfig, got dict"):
        train({"phase1": {}}, "nowhere", 1, "nowhere")
