"""Ports the viewer servers listen on: checked free before the work starts, and waited for.

A port in use is bad input (one line, exit 2), not a server error printed after the recording was
made. The check binds the port the way a server does (SO_REUSEADDR, so a port left in TIME_WAIT by
an earlier run counts as free) and lets it go at once.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import time

from occmodel.runtime.errors import DataError


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def is_free(host: str, port: int) -> bool:
    with socket.socket(_family(host), socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def require_free(host: str, port: int, what: str) -> None:
    """DataError unless ``host:port`` can be bound; ``what`` says which option chose the port."""
    try:
        socket.getaddrinfo(host, port)
    except socket.gaierror:
        raise DataError(f"--host {host}: not an address of this machine; use 127.0.0.1 or an interface's address") from None
    if not is_free(host, port):
        raise DataError(f"{what}: {host}:{port} is in use (another server is listening there); choose another --port")


def accepts(host: str, port: int, timeout_s: float = 0.5) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout_s):
        return True
    return False


def wait_listening(proc: subprocess.Popen, host: str, ports: list[int], what: str, timeout_s: float = 60.0) -> None:
    """Wait until ``proc`` accepts connections on every port; DataError if it exits or times out first."""
    connect_to = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DataError(f"{what} stopped before it listened on {host}:{', '.join(map(str, ports))} "
                            f"(exit code {proc.returncode}); is a port in use? choose another --port")
        if all(accepts(connect_to, p) for p in ports):
            return
        time.sleep(0.2)
    raise DataError(f"{what} did not listen on {host}:{', '.join(map(str, ports))} within {timeout_s:.0f} s")
