"""One writer per folder (``eprogdr.locks``): a second writer, in another process, is refused at once
with a message naming the holder; a dead holder never blocks; the lock goes with the run (a normal end
or an exception). Real processes: a child holds the folder while the parent tries."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from eprogdr.errors import InputError
from eprogdr.locks import LOCK_NAME, FolderLock, read_holder

REPO = Path(__file__).resolve().parents[1]

_HOLD = """
import sys
from eprogdr.locks import FolderLock
lock = FolderLock(sys.argv[1], command="eprogdr synth data --split test").acquire()
print("held", flush=True)
if sys.stdin.readline().strip() == "die":
    import os
    os._exit(0)  # as a crash: no release, the lock file stays behind
lock.release()
print("released", flush=True)
"""

_TRY = """
import sys
from eprogdr.errors import InputError
from eprogdr.locks import FolderLock
try:
    FolderLock(sys.argv[1]).acquire().release()
    print("acquired")
except InputError as e:
    print("refused:", e)
"""


def _child(script: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script), *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )


def _holder(folder: Path) -> subprocess.Popen:
    """A child process holding ``folder`` until it reads a line."""
    p = _child(_HOLD, str(folder))
    assert p.stdout.readline().strip() == "held"
    return p


def _let_go(p: subprocess.Popen, how: str = "release") -> None:
    p.stdin.write(how + "\n")
    p.stdin.flush()
    p.wait(timeout=30)


def _try_elsewhere(folder: Path) -> str:
    """What another process gets when it tries to take ``folder``."""
    p = _child(_TRY, str(folder))
    out, _ = p.communicate(timeout=30)
    return out.strip()


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    folder = tmp_path / "data"
    p = _holder(folder)
    try:
        info = read_holder(folder)
        assert info["pid"] == p.pid and info["command"] == "eprogdr synth data --split test"
        with pytest.raises(InputError) as e:
            FolderLock(folder).acquire()
        msg = str(e.value)
        assert msg.startswith(f"{folder}: --out: is being written by another process (pid {p.pid}, ")
        assert "'eprogdr synth data --split test', since " in msg and info["since"] in msg
        assert "wait for it to finish, or write to another folder" in msg
    finally:
        _let_go(p)
    assert p.returncode == 0
    assert not (folder / LOCK_NAME).exists()  # released: the lock file is gone
    with FolderLock(folder) as lock:
        assert lock.held and read_holder(folder)["pid"] == os.getpid()
    assert not (folder / LOCK_NAME).exists()


def test_a_dead_holder_does_not_block(tmp_path):
    folder = tmp_path / "data"
    p = _holder(folder)
    _let_go(p, "die")
    assert (folder / LOCK_NAME).is_file() and read_holder(folder)["pid"] == p.pid  # stale text
    with FolderLock(folder):
        assert read_holder(folder)["pid"] == os.getpid()
    # also a holder killed outright
    p = _holder(folder)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert _try_elsewhere(folder) == "acquired"


def test_waiting_with_a_timeout(tmp_path):
    folder = tmp_path / "data"
    p = _holder(folder)
    timer = threading.Timer(0.3, lambda: (p.stdin.write("go\n"), p.stdin.flush()))
    try:
        with pytest.raises(InputError, match=r"another process \(pid \d+, .*\(waited 0\.2 s\)"):
            FolderLock(folder, timeout=0.2).acquire()
        timer.start()
        with FolderLock(folder, timeout=20) as lock:  # the holder lets go while this one waits
            assert lock.held and read_holder(folder)["pid"] == os.getpid()
    finally:
        if not timer.is_alive() and not timer.finished.is_set():
            p.stdin.write("go\n")
            p.stdin.flush()
        timer.join()
        p.wait(timeout=30)


def test_released_after_a_normal_end_and_after_an_exception(tmp_path):
    folder = tmp_path / "data"
    with FolderLock(folder):
        assert _try_elsewhere(folder).startswith(f"refused: {folder}: --out: is being written by")
    assert _try_elsewhere(folder) == "acquired"
    with pytest.raises(RuntimeError), FolderLock(folder):
        raise RuntimeError("the writer failed")
    assert _try_elsewhere(folder) == "acquired" and not (folder / LOCK_NAME).exists()


def test_reentrant_in_one_thread_refused_in_another(tmp_path):
    folder = tmp_path / "data"
    outer = FolderLock(folder).acquire()
    stale = FolderLock(folder).acquire()  # e.g. a run that failed, still referenced by its traceback
    got: list[str] = []

    def other_thread() -> None:
        try:
            FolderLock(folder).acquire()
            got.append("acquired")
        except InputError as e:
            got.append(str(e))

    t = threading.Thread(target=other_thread)
    t.start()
    t.join()
    assert "is being written by another thread of this process" in got[0]
    outer.release()
    assert _try_elsewhere(folder).startswith("refused:")  # the stale acquisition still holds it
    del stale  # ... until it is collected
    assert _try_elsewhere(folder) == "acquired"


# --------------------------------------------------------------------------------------------- synth

_SLOW_SYNTH = """
import sys
from pathlib import Path
import eprogdr.synth.generator as g
from eprogdr.synth.config import SynthConfig

real = g.write_scene

def slow(*a, **k):
    print("writing", flush=True)
    sys.stdin.readline()
    return real(*a, **k)

g.write_scene = slow
cfg = SynthConfig(split="test", n_scenes=1, views=2, width=48, height=36, seed=1, object_ids=(3, 6),
                  objects_per_scene=(2, 2), distractors_per_scene=(0, 0))
stats = g.generate_dataset_stats(Path(sys.argv[1]), cfg, show_progress=False, command="eprogdr synth first")
print("wrote", stats.scenes_written, flush=True)
"""

TINY = ["--width", "48", "--height", "36", "--objects", "3,6", "--seed", "1", "--scenes", "1"]


def test_two_synth_runs_into_one_dataset(tmp_path):
    from typer.testing import CliRunner

    from eprogdr.cli import app

    out = tmp_path / "ds"
    first = _child(_SLOW_SYNTH, str(out))
    try:
        assert first.stdout.readline().strip() == "writing"  # inside its first scene
        # Another split at the same time would rewrite dataset_info.md: refused, naming the first run.
        r = CliRunner().invoke(
            app, ["synth", str(out), "--split", "train_pbr", "--images-per-scene", "2", *TINY]
        )
        flat = " ".join(r.output.split())
        assert r.exit_code == 2, r.output
        assert f"is being written by another process (pid {first.pid}, 'eprogdr synth first', since" in flat
        # The same split too (it would have replaced the scene being written).
        r = CliRunner().invoke(app, ["synth", str(out), "--split", "test", "--views", "2", *TINY])
        assert r.exit_code == 2 and f"(pid {first.pid}, " in " ".join(r.output.split())
    finally:
        first.stdin.write("\n")
        first.stdin.flush()
        rest, _ = first.communicate(timeout=120)
    assert first.returncode == 0 and "wrote 1" in rest
    scene = out / "test" / "000000"
    assert (scene / ".synth_scene.json").is_file() and len(list((scene / "rgb").iterdir())) == 2
    assert not (out / LOCK_NAME).exists()
    # Once the first is done, the second split goes in and both splits keep their section.
    r = CliRunner().invoke(app, ["synth", str(out), "--split", "train_pbr", "--images-per-scene", "2", *TINY])
    assert r.exit_code == 0, r.output
    info = (out / "dataset_info.md").read_text()
    assert "split `test`" in info and "split `train_pbr`" in info
    assert not (out / LOCK_NAME).exists()


def test_synth_releases_the_dataset_after_a_refusal(tmp_path):
    from eprogdr.synth.config import SynthConfig
    from eprogdr.synth.generator import generate_dataset_stats

    out = tmp_path / "ds"
    (out / "test" / "000000").mkdir(parents=True)  # a foreign scene folder: refused after the lock
    cfg = SynthConfig(split="test", n_scenes=1, views=2, width=48, height=36, object_ids=(3,))
    with pytest.raises(InputError, match="not completed by the synthetic generator"):
        generate_dataset_stats(out, cfg, show_progress=False)
    assert _try_elsewhere(out) == "acquired" and not (out / LOCK_NAME).exists()


# ------------------------------------------------------------------------------------- sceneopt run

_HOLD_RUN = """
import sys
from pathlib import Path
from sceneopt.outputs.run_folder import RunFolder
run = RunFolder(Path(sys.argv[1]), "first", command="sceneopt run scene --out o --overwrite")
print("held", flush=True)
sys.stdin.readline()
run.close()
"""


def test_a_second_run_into_one_run_folder_is_refused_even_with_overwrite(tmp_path):
    from sceneopt.outputs.run_folder import STATE_DIR, RunFolder

    out = tmp_path / "o"
    p = _child(_HOLD_RUN, str(out))
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(InputError) as e:
            RunFolder(out, "second", overwrite=True)
        assert str(e.value).startswith(f"{out}: --out: is being written by another process (pid {p.pid}, ")
        assert "'sceneopt run scene --out o --overwrite', since" in str(e.value)
        # nothing of the first run was touched
        assert '"first"' in (out / STATE_DIR / "run.json").read_text()
    finally:
        _let_go(p)
    run = RunFolder(out, "second", overwrite=True)
    assert run.locked and _try_elsewhere(out).startswith("refused:")
    run.begin_outputs()
    (out / "scene.json").write_text("[]\n")
    run.finish(["scene.json"])
    assert not run.locked and _try_elsewhere(out) == "acquired"  # released after a normal run


def test_run_folder_released_after_an_exception(tmp_path):
    from sceneopt.outputs.run_folder import RunFolder

    out = tmp_path / "o"
    with pytest.raises(RuntimeError), RunFolder(out, "a"):
        assert _try_elsewhere(out).startswith("refused:")
        raise RuntimeError("the optimizer failed")
    assert _try_elsewhere(out) == "acquired"
    # a run refused by the folder's contents does not keep it either
    with pytest.raises(InputError, match="holds an unfinished run of other inputs"):
        RunFolder(out, "b")
    assert _try_elsewhere(out) == "acquired"
