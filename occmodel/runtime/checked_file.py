"""One file format for caches that must never be trusted blindly: an 8-byte magic, a JSON header
(what the cache was made from, and the SHA-256 of the body) and the body. A reader gets the header
and the body only when the magic, the caller's key fields and the digest all match; anything else
(absent, another version, other inputs, truncated, damaged) reads as None and is rebuilt."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def write(path: Path, magic: bytes, header: dict, body: bytes) -> None:
    """Write atomically (a hidden temporary name, renamed when complete)."""
    from occmodel.runtime.atomic import write_bytes

    assert len(magic) == 8
    head = json.dumps({**header, "digest": hashlib.sha256(body).hexdigest()}).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, magic + len(head).to_bytes(8, "little") + head + body)


def read(path: Path, magic: bytes, key: dict) -> tuple[dict, memoryview] | None:
    """(header, body) when ``path`` holds a whole file of this ``magic`` whose header agrees with every
    field of ``key``; else None."""
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    try:
        if raw[:8] != magic:
            return None
        n = int.from_bytes(raw[8:16], "little")
        header = json.loads(raw[16 : 16 + n])
        if not isinstance(header, dict) or any(header.get(k) != v for k, v in key.items()):
            return None
        body = memoryview(raw)[16 + n :]
        if hashlib.sha256(body).hexdigest() != header.get("digest"):
            return None
        return header, body
    except (ValueError, TypeError, UnicodeDecodeError):
        return None


def read_header(path: Path) -> dict | None:
    """The JSON header of a checked file of any magic, read without the body (for listing caches);
    None when it is not one."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
            n = int.from_bytes(head[8:16], "little")
            if len(head) < 16 or n > 1 << 26:
                return None
            header = json.loads(f.read(n))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return header if isinstance(header, dict) else None


def write_arrays(path: Path, magic: bytes, header: dict, parts: dict) -> None:
    """``parts`` ({name: numpy array}) as one body, each array 64-byte aligned, its dtype, shape and place
    listed in the header under ``arrays``; read back with :func:`read_arrays`."""
    import numpy as np

    arrays, body, offset = [], [], 0
    for name, arr in parts.items():
        arr = np.ascontiguousarray(arr)
        pad = (-offset) % 64
        body.append(b"\0" * pad)
        offset += pad
        arrays.append([name, arr.dtype.str, list(arr.shape), offset, arr.nbytes])
        body.append(arr.tobytes())
        offset += arr.nbytes
    write(path, magic, {**header, "arrays": arrays}, b"".join(body))


def read_arrays(path: Path, magic: bytes, key: dict) -> tuple[dict, dict] | None:
    """(header, {name: read-only array viewing the file's bytes}) of a file :func:`write_arrays` wrote whose
    header agrees with ``key``; None for anything else (see :func:`read`)."""
    import numpy as np

    got = read(path, magic, key)
    if got is None:
        return None
    header, body = got
    try:
        parts = {}
        for name, dtype, shape, offset, nbytes in header["arrays"]:
            if offset + nbytes > len(body):
                return None
            parts[name] = np.frombuffer(body[offset : offset + nbytes], dtype=np.dtype(dtype)).reshape(shape)
        return header, parts
    except (ValueError, KeyError, TypeError):
        return None
