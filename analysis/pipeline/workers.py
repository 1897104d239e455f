"""Process pools whose workers die with the process that started them.

Every pool the product starts (the views of the keypoints step, sessions of a batch, the demo's
simulations) is a :func:`worker_pool`: spawned processes (not forked: the parents run threads, PyAV
and MediaPipe, and forking those can deadlock the child) that, on Linux, ask the kernel for SIGKILL
when their parent dies (``prctl(PR_SET_PDEATHSIG)``), so a parent killed by SIGKILL or the OOM killer
leaves no worker running; once the workers are gone, multiprocessing's resource tracker sees its
pipe close and exits too. On other platforms nothing asks for that: a killed parent's workers may
keep running until their task ends.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def die_with_parent(parent_pid: int) -> None:
    """Pool initializer: on Linux, SIGKILL this process when its parent dies (and exit now if it already has).

    ``parent_pid`` is the pid of the process that started the pool: the death signal fires when the
    parent thread exits, so a parent that died before the request leaves this process adopted, which
    the check after it catches.
    """
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os._exit(1)


def worker_pool(max_workers: int) -> ProcessPoolExecutor:
    """A pool of ``max_workers`` spawned processes that die with this one (Linux; see the module docstring)."""
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"), initializer=die_with_parent, initargs=(os.getpid(),))
