"""Real faults for the robustness tests: a child process that SIGKILLs itself at a chosen write, or one
whose files may not grow past a size (RLIMIT_FSIZE, as ``ulimit -f`` sets it: a full disk for that
process). The children run the CLI as a user does (``python -m PROGRAM.cli``), with conftest's environment."""

from __future__ import annotations

import resource
import signal
import subprocess
import sys

from conftest import ENV

# Runs PROGRAM's CLI after wrapping os.replace: the NTH publication of a file whose name ends with SUFFIX
# kills the process with SIGKILL first, so that file lies complete under its temporary name, unpublished.
_KILL_AT = r"""
import os, runpy, signal, sys
suffix, nth, program = sys.argv[1], int(sys.argv[2]), sys.argv[3]
real, seen = os.replace, [0]
def replace(src, dst, *a, **k):
    if str(dst).endswith(suffix):
        seen[0] += 1
        if seen[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
sys.argv = [program, *sys.argv[4:]]
runpy.run_module(program + ".cli", run_name="__main__")
"""


def run_killed_at(suffix: str, nth: int, program: str, *args, timeout: float = 600,
                  env: dict | None = None) -> subprocess.CompletedProcess:
    """``PROGRAM ARGS``, SIGKILLed just before its ``nth`` publication of a ``*suffix`` file."""
    return subprocess.run([sys.executable, "-c", _KILL_AT, suffix, str(nth), program, *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env or ENV)


def run_disk_limited(limit_bytes: int, program: str, *args, cwd=None, timeout: float = 600,
                     env: dict | None = None) -> subprocess.CompletedProcess:
    """``PROGRAM ARGS`` in a child that may write no file past ``limit_bytes``: a write beyond it fails with
    EFBIG (SIGXFSZ ignored, as a full disk fails with ENOSPC) instead of killing the process."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", f"{program}.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=env or ENV, preexec_fn=limit)
