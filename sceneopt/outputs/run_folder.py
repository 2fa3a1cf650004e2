"""The output folder of ``sceneopt optimize``: written as one unit, finished scenes resumed.

- ``sceneopt run`` keeps its detect and estimate stages there as they finish (:meth:`RunFolder.keep_stage`).
- Each solved scene is saved at once under ``<out>/.sceneopt-run/`` (its estimate as a one-scene
  ``scene.json`` and its timing), with the run's fingerprint (the inputs and options). A run that
  stops (Ctrl-C, a crash, a full disk) and is started again with the same inputs and options
  solves only the scenes not saved yet.
- The outputs (``scene.json``, ``results.csv``, ``scene.rrd``) are written after the last scene;
  the previous run's manifest ``sceneopt_run.json`` is removed before the first of them and the
  new one is written after the last, so a folder whose manifest is missing or lists other files
  is an unfinished run: its outputs are never read as one run's.
- A folder holding another run's outputs or unfinished scenes is refused unless ``overwrite``.
- One run at a time: the folder is held (``eprogdr.locks.FolderLock``, ``<out>/.eprogdr.lock``)
  from the construction of :class:`RunFolder` until :meth:`RunFolder.finish` or
  :meth:`RunFolder.close` (or the end of its ``with`` block); a second run into the same folder, in
  another process, is refused at once with a message naming the first (pid, command, since when),
  even with ``--overwrite``. A run that dies (a crash, SIGKILL) holds nothing.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from eprogdr.atomic_io import atomic_write_text
from eprogdr.errors import InputError
from eprogdr.hashing import sha256_file
from eprogdr.locks import FolderLock

MANIFEST = "sceneopt_run.json"
STATE_DIR = ".sceneopt-run"
OUTPUTS = ("scene.json", "results.csv", "scene.rrd")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def resumable(out: Path, fingerprint: str) -> bool:
    """Whether ``out`` holds an unfinished run with this fingerprint (started again, it resumes)."""
    state = _read_json(Path(out) / STATE_DIR / "run.json")
    return isinstance(state, dict) and state.get("fingerprint") == fingerprint


class RunFolder:
    """``<out>`` of one ``sceneopt optimize`` run (see the module docstring).

    ``outputs``: the names of the run's output files (``sceneopt run`` writes more than ``OUTPUTS``).
    ``command``: what the lock's holder is called in a refused run's message (default: this
    process's command line). The folder is held until :meth:`finish` or :meth:`close`; use it as
    ``with RunFolder(...) as run:`` so that an exception releases it too.
    """

    def __init__(
        self,
        out: Path,
        fingerprint: str,
        *,
        overwrite: bool = False,
        outputs: Iterable[str] = OUTPUTS,
        command: str | None = None,
    ):
        self.out = Path(out)
        self.fingerprint = fingerprint
        self.outputs = tuple(outputs)
        self.state = self.out / STATE_DIR
        # Held before anything is read: what another run is writing is never judged or replaced.
        self._lock = FolderLock(self.out, command=command, field="--out").acquire()
        try:
            self._claim(overwrite)
        except BaseException:
            self._lock.release()
            raise

    def _claim(self, overwrite: bool) -> None:
        fingerprint = self.fingerprint
        manifest = _read_json(self.out / MANIFEST)
        state = _read_json(self.state / "run.json")
        same_done = isinstance(manifest, dict) and manifest.get("fingerprint") == fingerprint
        same_state = isinstance(state, dict) and state.get("fingerprint") == fingerprint
        others = [n for n in self.outputs if (self.out / n).exists()]
        if self.state.exists() and not same_state:
            if not overwrite:
                raise InputError(
                    "holds an unfinished run of other inputs or options (.sceneopt-run); run it again with "
                    "the same ones to resume it, pass --overwrite to replace it, or choose another folder",
                    path=self.out,
                    field="--out",
                )
            shutil.rmtree(self.state)
        if others and not (same_done or same_state) and not overwrite:
            raise InputError(
                f"holds the outputs of another run ({', '.join(others)}); pass --overwrite to replace "
                "them, or choose another folder",
                path=self.out,
                field="--out",
            )
        self.state.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.state / "run.json", json.dumps({"fingerprint": fingerprint}) + "\n")

    def _scene_path(self, scene_id: int) -> Path:
        return self.state / f"scene_{int(scene_id):06d}.json"

    def finished(self, scene_id: int) -> tuple[Any, float] | None:
        """(estimate, seconds) of a scene solved by an earlier start of this run, or None."""
        from sceneopt.outputs.export import load_scene_json

        path = self._scene_path(scene_id)
        meta = _read_json(path.with_suffix(".meta.json"))
        if not path.is_file() or not isinstance(meta, dict):
            return None
        try:
            (estimate,) = load_scene_json(path)
        except (InputError, ValueError):
            return None  # half a file from a crash: solve it again
        return estimate, float(meta.get("seconds", 0.0))

    def save_scene(self, estimate: Any, seconds: float) -> None:
        """Keep one solved scene: the estimate, then its meta, which marks the scene finished (every
        record of the state folder is written data first, marker last)."""
        from sceneopt.outputs.export import save_scene_json

        path = self._scene_path(estimate.scene_id)
        save_scene_json(path, [estimate])
        atomic_write_text(path.with_suffix(".meta.json"), json.dumps({"seconds": seconds}) + "\n")

    def keep_stage(self, name: str, seconds: Mapping[int, float], **files: Any) -> None:
        """Keep a finished stage of ``sceneopt run`` (``detect``: ``detections=``; ``estimate``:
        ``distributions=`` and ``invalid=``) and its seconds per image: the data files first, then
        ``<name>.meta.json``, which marks the stage finished."""
        from eprogdr.bop.detections import write_detections_json
        from eprogdr.distribution import save_distributions

        for key, value in files.items():
            if key == "distributions":
                save_distributions(self.state / "distributions.npz", value)
            else:
                write_detections_json(self.state / f"{key}.json", value)
        atomic_write_text(self.state / f"{name}.meta.json", json.dumps({"seconds": dict(seconds)}) + "\n")

    def read_stage(self, name: str) -> tuple | None:
        """What :meth:`keep_stage` kept — ``detect``: (detections, seconds); ``estimate``: (distributions,
        invalid detections, seconds) — or None (not kept, or half written by a crash: run it again)."""
        from eprogdr.bop.detections import read_detections_json
        from eprogdr.distribution import load_distributions

        meta = _read_json(self.state / f"{name}.meta.json")
        try:
            seconds = {int(k): float(v) for k, v in meta["seconds"].items()}
            if name == "detect":
                return read_detections_json(self.state / "detections.json"), seconds
            return (
                load_distributions(self.state / "distributions.npz"),
                read_detections_json(self.state / "invalid.json"),
                seconds,
            )
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def begin_outputs(self) -> None:
        """Before the first output is written: the folder stops claiming to hold a finished run."""
        (self.out / MANIFEST).unlink(missing_ok=True)

    def finish(self, files: Iterable[str]) -> None:
        """After the last output: remove older outputs this run did not write, write the manifest,
        drop the per-scene state."""
        files = list(files)
        for name in self.outputs:
            if name not in files:
                (self.out / name).unlink(missing_ok=True)
        manifest = {
            "fingerprint": self.fingerprint,
            "files": {name: sha256_file(self.out / name) for name in files},
        }
        atomic_write_text(self.out / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        shutil.rmtree(self.state, ignore_errors=True)
        self.close()

    @property
    def locked(self) -> bool:
        """Whether this run still holds its folder."""
        return self._lock.held

    def close(self) -> None:
        """Give the folder back (after :meth:`finish`, or when the run stops); idempotent."""
        self._lock.release()

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
