"""Child processes that never outlive occviz.

Three layers, because each covers a way the parent can end that the others miss:
- on Linux the child asks the kernel for SIGTERM when its parent dies (PR_SET_PDEATHSIG), which
  holds even when the parent is killed with SIGKILL;
- ``run`` stops the child when the wait for it is left by an exception (Ctrl-C, or SIGTERM turned
  into ``Terminated`` by ``occmodel.runtime.terminate.install``);
- an ``atexit`` hook stops any child still registered when the interpreter exits normally.
Each child leads its own process group and ``stop`` signals that group, so what the child started
itself (a wrapper's real binary) ends with it.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading

_live: set[subprocess.Popen] = set()
_lock = threading.Lock()
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def spawn(args: list[str], **kw) -> subprocess.Popen:
    """``subprocess.Popen`` for a child that ends with this process."""
    if sys.platform.startswith("linux"):
        kw.setdefault("preexec_fn", _die_with_parent)
    if os.name == "posix":
        kw.setdefault("start_new_session", True)  # its own group: stop() reaches its children too
    proc = subprocess.Popen(args, **kw)
    with _lock:
        _live.add(proc)
    return proc


def stop(proc: subprocess.Popen, grace_s: float = 3.0) -> int | None:
    """Terminate ``proc`` (kill it after ``grace_s``) and forget it; its exit code."""
    with _lock:
        _live.discard(proc)
    if proc.poll() is None:
        _signal(proc, signal.SIGTERM)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            _signal(proc, signal.SIGKILL if hasattr(signal, "SIGKILL") else signal.SIGTERM)
            proc.wait()
    else:
        _signal(proc, signal.SIGTERM)  # the leader is gone; anything it left in its group goes too
    return proc.returncode


def _signal(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError, OSError):
        if os.name == "posix":
            os.killpg(proc.pid, sig)  # the child leads its group (start_new_session)
        else:
            proc.send_signal(sig)


def wait(proc: subprocess.Popen) -> int:
    """Wait for ``proc`` to end by itself; if the wait is interrupted (Ctrl-C, SIGTERM, an error),
    stop it before passing the interruption on."""
    try:
        code = proc.wait()
    except BaseException:
        stop(proc)
        raise
    with _lock:
        _live.discard(proc)
    return code


def run(args: list[str], **kw) -> int:
    """Run a child to its end (or to ours); its exit code."""
    return wait(spawn(args, **kw))


def live() -> list[subprocess.Popen]:
    with _lock:
        return [p for p in _live if p.poll() is None]


@atexit.register
def stop_all() -> None:
    for proc in live():
        stop(proc)
