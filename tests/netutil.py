"""Network helpers for the server tests: free ports, connection checks, this machine's own
non-loopback address."""

from __future__ import annotations

import contextlib
import ipaddress
import re
import socket
import subprocess


def free_port_pair() -> int:
    """A port P with P and P + 1 both free on 127.0.0.1 (Rerun's web viewer takes P, gRPC P + 1)."""
    for _ in range(50):
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            p = a.getsockname()[1]
            if p >= 65535:
                continue
            with socket.socket() as b:
                try:
                    b.bind(("127.0.0.1", p + 1))
                except OSError:
                    continue
        return p
    raise RuntimeError("no two adjacent free ports on 127.0.0.1")


def connects(host: str, port: int, timeout_s: float = 1.0) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout_s):
        return True
    return False


def refused(host: str, port: int, attempts: int = 3) -> bool:
    """True when every one of a few bounded attempts is refused or unanswered."""
    return not any(connects(host, port, 1.0) for _ in range(attempts))


def _candidates() -> list[str]:
    found = []
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("192.0.2.1", 9))  # a UDP "connect" sends nothing; it picks the outgoing interface
        found.append(s.getsockname()[0])
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        text = subprocess.run(["ip", "-4", "-o", "addr"], capture_output=True, text=True, timeout=5).stdout
        found += re.findall(r"inet (\d+\.\d+\.\d+\.\d+)/", text)
    with contextlib.suppress(OSError):
        found += socket.gethostbyname_ex(socket.gethostname())[2]
    return found


def own_non_loopback_ipv4() -> str | None:
    """An IPv4 address of this machine that is not loopback (it can be bound here), or None."""
    for ip in _candidates():
        if ipaddress.ip_address(ip).is_loopback or ip == "0.0.0.0":
            continue
        with contextlib.suppress(OSError), socket.socket() as s:
            s.bind((ip, 0))  # only an address of this machine can be bound
            return ip
    return None
