"""An advisory lock on a folder that one writer writes: a second writer is refused, naming the holder.

Two commands writing one folder at once (two ``eprogdr synth`` into one dataset, two ``sceneopt run
--overwrite`` into one run folder) interleave their files: a scene folder marked complete that holds
half its files, a ``dataset_info.md`` that lost one split's section, a run folder with the files of
both runs. Every writer of such a folder holds :class:`FolderLock` on it for its whole run.

- The lock is ``fcntl.flock`` on ``<folder>/.eprogdr.lock``. The holder writes its pid, host,
  command and start time into that file; a second writer reads them for its message.
- **A second writer is refused at once** (``timeout=0``, the default, what the commands use): its
  InputError names the holder (``pid 1234 on host, 'eprogdr synth data', since 12:03:05``). A
  command runs for minutes, and one that silently waits for another looks hung; the user who sees
  the message can wait for it or write elsewhere. ``timeout > 0`` waits up to that many seconds.
- **A dead holder never blocks**: the kernel releases a flock when its process ends (a crash,
  SIGKILL), so a lock file left behind is taken over at once; its text is only informational.
- Released (the file removed) by :meth:`FolderLock.release`, the end of a ``with`` block, or the
  garbage collection of the object. An acquirer checks, once it holds the lock, that the file it
  locked is still the one at the path (a releasing holder removes it), so two writers can never both
  hold it.
- **Re-entrant within one thread**, as ``threading.RLock``: a thread that holds the folder may take
  it again (a writer that stopped with an exception, its lock still referenced by the traceback,
  never blocks the next run in the same thread); other threads and processes are refused. The
  process keeps the lock until every acquisition is released.
- On a filesystem without ``flock`` (some network mounts) the folder is written unlocked.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
import weakref
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from eprogdr.errors import InputError

LOCK_NAME = ".eprogdr.lock"
_POLL_S = 0.1
_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL}


def _command_line() -> str:
    argv = list(sys.argv) or ["python"]
    argv[0] = os.path.basename(argv[0])
    return " ".join(argv)


@dataclass
class _Held:
    """One lock this process holds: its file, and the acquisitions not released yet."""

    fd: int
    path: str
    inode: tuple[int, int]
    thread: int
    pid: int
    count: int = 0


_HELD: dict[str, _Held] = {}
_HELD_GUARD = threading.Lock()


def _decref(key: str) -> None:
    """Drop one acquisition of ``_HELD[key]``; at the last, remove the lock file and release it."""
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is None or held.pid != os.getpid():
            return
        held.count -= 1
        if held.count > 0:
            return
        del _HELD[key]
    try:
        st = os.stat(held.path)
        if (st.st_dev, st.st_ino) == held.inode:  # still ours: remove it before unlocking
            os.unlink(held.path)
    except OSError:
        pass
    try:
        os.close(held.fd)  # releases the flock
    except OSError:
        pass


def read_holder(folder: str | Path) -> dict | None:
    """What the lock file of ``folder`` says about its holder (pid, host, command, since), or None.

    Informational: the file may be a dead process's (see the module docstring)."""
    try:
        data = json.loads((Path(folder) / LOCK_NAME).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process (which one is not recorded yet)"
    parts = [f"pid {holder.get('pid', '?')}"]
    if holder.get("host") and holder.get("host") != socket.gethostname():
        parts[0] += f" on {holder['host']}"
    if holder.get("command"):
        parts.append(repr(str(holder["command"])))
    if holder.get("since"):
        parts.append(f"since {holder['since']}")
    return "another process (" + ", ".join(parts) + ")"


class FolderLock:
    """Hold ``folder`` for one writer (the module docstring); use as ``with FolderLock(folder):``.

    folder: created (with its parents) if missing; ``created`` says whether this lock made it.
    command: recorded for a refused writer's message (default: this process's command line).
    timeout: seconds to wait for a holder to finish; 0 (the default) refuses at once.
    field: the argument a refusal names (``--out``).
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        command: str | None = None,
        timeout: float = 0.0,
        field: str | None = "--out",
    ):
        self.folder = Path(folder)
        self.command = command if command is not None else _command_line()
        self.timeout = float(timeout)
        self.field = field
        self.created = False
        self._key: str | None = None
        self._finalizer: weakref.finalize | None = None

    @property
    def path(self) -> Path:
        return self.folder / LOCK_NAME

    @property
    def held(self) -> bool:
        return self._key is not None

    def acquire(self) -> FolderLock:
        """Take the lock (InputError naming the holder when another writer has it); return self."""
        if self._key is not None:
            return self
        if not self.folder.is_dir():
            self.folder.mkdir(parents=True, exist_ok=True)
            self.created = True
        key = os.path.realpath(self.path)
        me = threading.get_ident()
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is not None and held.pid == os.getpid():
                if held.thread != me:
                    raise self._refusal(read_holder(self.folder), "another thread of this process")
                held.count += 1
                self._hold(key)
                return self
        deadline = time.monotonic() + max(0.0, self.timeout)
        while True:
            fd = os.open(key, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_fd(fd)
                os.close(fd)
                if time.monotonic() >= deadline:
                    raise self._refusal(holder) from None
                time.sleep(_POLL_S)
                continue
            except OSError as e:
                os.close(fd)
                if e.errno in _UNSUPPORTED:
                    return self  # no flock on this filesystem: written unlocked
                raise
            st = os.fstat(fd)
            try:
                now = os.stat(key)
            except FileNotFoundError:
                now = None
            if now is None or (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
                os.close(fd)  # the holder removed the file as we locked it: lock the new one
                continue
            break
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": self.command,
            "since": datetime.now().astimezone().isoformat(timespec="seconds"),
        }
        try:
            data = (json.dumps(info, sort_keys=True) + "\n").encode("utf-8")
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
        except OSError:
            pass  # the holder text is informational (a full disk must not stop the writer here)
        with _HELD_GUARD:
            _HELD[key] = _Held(fd, key, (st.st_dev, st.st_ino), me, os.getpid(), 1)
            self._hold(key)
        return self

    def _hold(self, key: str) -> None:
        self._key = key
        self._finalizer = weakref.finalize(self, _decref, key)

    def _refusal(self, holder: dict | None, who: str | None = None) -> InputError:
        waited = f" (waited {self.timeout:g} s)" if self.timeout > 0 else ""
        return InputError(
            f"is being written by {who or _describe(holder)}{waited}; wait for it to finish, or "
            "write to another folder",
            path=self.folder,
            field=self.field,
        )

    def release(self) -> None:
        """Give the lock back (once; later calls do nothing)."""
        if self._finalizer is not None:
            self._finalizer()  # calls _decref once
        self._finalizer = None
        self._key = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_fd(fd: int) -> dict | None:
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None
