"""Servers: every child ends with occviz (SIGTERM, Ctrl-C, even SIGKILL), ports in use are one
line and exit 2 (or, for Viser's own fallback, said), and the servers answer on 127.0.0.1 only."""

from __future__ import annotations

import queue
import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import run_cli, start_cli
from netutil import connects, free_port_pair, own_non_loopback_ipv4, refused



class Served:
    """An `occviz ...` process that serves, with its output read on a thread."""

    def __init__(self, *args, cwd: Path):
        self.proc = start_cli("occviz", *args, cwd=cwd)
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self._q.put(ln) for ln in self.proc.stdout], daemon=True).start()

    def wait_for(self, pattern: str, timeout_s: float = 180) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None and self._q.empty():
                    break
                continue
            self.lines.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        self.kill()
        raise AssertionError(f"no line matching {pattern!r}:\n" + "".join(self.lines))

    def children(self) -> list[int]:
        pids = []
        for task in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            pids += [int(p) for p in task.read_text().split()]
        return pids

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _gone(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in status  # a zombie listens on nothing; its reaper is not ours


def _until(cond, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.2)
    return cond()


@pytest.fixture()
def web_cwd(tmp_path) -> Path:
    return tmp_path  # `scene --web` writes recordings/<scene>.rrd in the working directory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the child processes")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["SIGTERM", "SIGINT", "SIGKILL"])
def test_web_viewer_server_ends_with_occviz(small_dataset, web_cwd, sig):
    port = free_port_pair()
    s = Served("scene", "--web", "--dataroot", small_dataset, "--no-model", "--frames", 1, "--port", port, cwd=web_cwd)
    try:
        s.wait_for(r"serving .* at http://127\.0\.0\.1:")
        assert connects("127.0.0.1", port) and connects("127.0.0.1", port + 1), "both Rerun ports serve on 127.0.0.1"
        kids = s.children()
        assert kids, "the web viewer runs as a child of occviz"
        s.proc.send_signal(sig)
        code = s.proc.wait(timeout=60)
    finally:
        s.kill()
    if sig != signal.SIGKILL:
        assert code in (0, 128 + sig, -sig, 130), code
    # SIGKILL leaves no handler to run: the kernel's parent-death signal stops the child
    assert _until(lambda: all(_gone(p) for p in kids)), f"children {kids} outlived occviz"
    assert _until(lambda: refused("127.0.0.1", port, 1) and refused("127.0.0.1", port + 1, 1)), "a port still answers"


def test_web_and_viser_ports_refuse_other_addresses(small_dataset, web_cwd):
    ip = own_non_loopback_ipv4()
    if ip is None:
        pytest.skip("this machine has no non-loopback IPv4 address to try")
    port = free_port_pair()
    s = Served("scene", "--web", "--dataroot", small_dataset, "--no-model", "--frames", 1, "--port", port, cwd=web_cwd)
    try:
        s.wait_for(r"serving .* at http://127\.0\.0\.1:")
        assert connects("127.0.0.1", port) and connects("127.0.0.1", port + 1)
        assert refused(ip, port) and refused(ip, port + 1), f"Rerun's ports answer on {ip}"
    finally:
        s.proc.send_signal(signal.SIGTERM)
        s.proc.wait(timeout=60)
        s.kill()
    v = Served("scene", "--backend", "viser", "--dataroot", small_dataset, "--no-model", "--frames", 1, "--port", 0, cwd=web_cwd)
    try:
        vport = int(v.wait_for(r"at http://127\.0\.0\.1:(\d+)").group(1))
        assert connects("127.0.0.1", vport)
        assert refused(ip, vport), f"Viser answers on {ip}"
    finally:
        v.proc.send_signal(signal.SIGTERM)
        v.proc.wait(timeout=60)
        v.kill()


@pytest.mark.parametrize("busy", [0, 1], ids=["web-port", "grpc-port"])
def test_web_port_in_use_is_one_line_and_exit_2(small_dataset, web_cwd, busy):
    port = free_port_pair()
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port + busy))
        holder.listen()
        r = run_cli("occviz", "scene", "--web", "--dataroot", small_dataset, "--no-model", "--frames", 1, "--port", port,
                    cwd=web_cwd, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port + busy} is in use" in lines[0], r.stderr
    assert not (web_cwd / "recordings").exists() or not any((web_cwd / "recordings").iterdir()), "refused before any work"


def test_viser_port_in_use_moves_on_and_says_so(small_dataset, web_cwd):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        v = Served("scene", "--backend", "viser", "--dataroot", small_dataset, "--no-model", "--frames", 1,
                   "--port", taken, cwd=web_cwd)
        try:
            got = int(v.wait_for(r"at http://127\.0\.0\.1:(\d+)").group(1))
            assert got != taken and connects("127.0.0.1", got)
            assert any(f"port {taken} is in use; serving on {got}" in ln for ln in v.lines), "".join(v.lines)
        finally:
            v.proc.send_signal(signal.SIGTERM)
            v.proc.wait(timeout=60)
            v.kill()
