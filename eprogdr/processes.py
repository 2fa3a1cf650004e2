"""Child processes that die with their parent, however the parent ends (SIGTERM, SIGKILL, a crash).

On Linux the kernel does it (``prctl(PR_SET_PDEATHSIG)``), set in the child: by a pool worker's
initializer (:func:`die_with_parent`) or, for a program started with ``subprocess``, in the forked
child before it runs the program (:func:`dies_with_parent` as ``preexec_fn``). Elsewhere these are
no-ops beyond the check that the parent is still there.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """In a child: have ``sig`` sent to this process when its parent dies; exit now if it is gone."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)


def dies_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` for ``subprocess.Popen``: the program gets ``sig`` when this process dies."""
    parent = os.getpid()
    return lambda: die_with_parent(parent, sig)
