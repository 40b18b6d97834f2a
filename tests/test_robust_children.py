"""occviz.system.children: a child, and what the child starts itself, end when occviz stops it or exits."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from occviz.system import children

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

# A wrapper like the `rerun` script on PATH: it runs the real program as its own child and waits.
WRAPPER = "import subprocess, sys; print(subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']).pid, flush=True); time.sleep(120)"


def alive(pid: int) -> bool:
    try:
        return "\nState:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def until_gone(pid: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and alive(pid):
        time.sleep(0.1)
    return not alive(pid)


def test_stop_ends_the_child_and_its_own_children():
    proc = children.spawn([sys.executable, "-c", "import time; " + WRAPPER], stdout=subprocess.PIPE, text=True)
    grandchild = int(proc.stdout.readline())
    assert alive(grandchild) and proc in children.live()
    children.stop(proc)
    assert until_gone(proc.pid) and until_gone(grandchild), "the wrapper's child outlived stop()"
    assert proc not in children.live()


def test_children_end_when_the_parent_exits_or_is_killed():
    # the parent: spawns through occviz.system.children, prints the child's pid, then exits or waits to be killed
    for how in ("exit", "kill"):
        code = ("import sys, time; from occviz.system import children; "
                "p = children.spawn([sys.executable, '-c', 'import time; time.sleep(120)']); print(p.pid, flush=True); "
                + ("sys.exit(0)" if how == "exit" else "time.sleep(120)"))
        parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        child = int(parent.stdout.readline())
        if how == "kill":
            parent.kill()  # no handler, no atexit: only the kernel's parent-death signal stops the child
        parent.wait(timeout=30)
        assert until_gone(child), f"the child outlived its parent ({how})"
