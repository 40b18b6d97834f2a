"""nuScenes table files -> typed rows, read in chunks so a 1 GB table never sits in memory twice.

Each table is a JSON list of flat objects. Only the fields this tool reads are declared below;
msgspec decodes straight into these small structs and skips every other field, which is what
makes trainval-size tables (2.6M sample_data and ego_pose rows) fit in a few seconds and a
fraction of the memory ``json.load`` needs.

Chunking: the file is read in blocks; each block is cut after its last ``}`` and the piece is
decoded as its own JSON array. A cut that fell inside a string or a nested object leaves a piece
that is not valid JSON (an unterminated string or object), so it cannot be decoded into wrong rows;
on any failure the whole file is decoded in one go, which either succeeds (the cut was the only
problem) or gives the precise error: not UTF-8, not a list, or a row missing a field, named by the
row's token.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator, TypeVar

import msgspec
import numpy as np

from occmodel.runtime.errors import DataError

CHUNK_BYTES = 32 << 20


class SceneRow(msgspec.Struct, gc=False):
    token: str
    name: str
    nbr_samples: int
    first_sample_token: str
    description: str = ""
    log_token: str = ""


class SampleRow(msgspec.Struct, gc=False):
    token: str
    scene_token: str
    next: str
    timestamp: int | None = None  # only box velocities need it (the devkit's box_velocity times samples)


class SampleDataRow(msgspec.Struct, gc=False):
    """Most of trainval's 2.6M rows are radar and camera sweeps the index drops: their strings stay
    raw JSON (no str objects made) until :func:`raw_strings` decodes the kept rows' in one go."""

    token: msgspec.Raw
    sample_token: msgspec.Raw
    ego_pose_token: msgspec.Raw
    calibrated_sensor_token: str
    timestamp: int
    is_key_frame: bool
    filename: msgspec.Raw
    prev: msgspec.Raw
    width: int
    height: int


# Fixed-length tuples: msgspec checks the lengths, and they decode twice as fast as lists.
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class CalibratedSensorRow(msgspec.Struct, gc=False):
    token: str
    sensor_token: str
    translation: Vec3
    rotation: Quat
    camera_intrinsic: list[list[float]]


class EgoPoseRow(msgspec.Struct, gc=False):
    """As for sample_data, most poses belong to dropped rows: :func:`raw_poses` decodes the kept."""

    token: str
    translation: msgspec.Raw
    rotation: msgspec.Raw


class SensorRow(msgspec.Struct, gc=False):
    token: str
    channel: str


class SampleAnnotationRow(msgspec.Struct, gc=False):
    token: str
    sample_token: str
    instance_token: str
    attribute_tokens: list[str]
    visibility_token: str
    translation: Vec3
    size: Vec3
    rotation: Quat
    prev: str
    next: str
    num_lidar_pts: int
    num_radar_pts: int


class InstanceRow(msgspec.Struct, gc=False):
    token: str
    category_token: str


class NamedRow(msgspec.Struct, gc=False):
    """category and attribute rows: a token and its name."""

    token: str
    name: str


class VisibilityRow(msgspec.Struct, gc=False):
    token: str
    level: str = ""


ROW_TYPES: dict[str, type] = {
    "scene": SceneRow,
    "sample": SampleRow,
    "sample_data": SampleDataRow,
    "calibrated_sensor": CalibratedSensorRow,
    "ego_pose": EgoPoseRow,
    "sensor": SensorRow,
    "sample_annotation": SampleAnnotationRow,
    "instance": InstanceRow,
    "category": NamedRow,
    "attribute": NamedRow,
    "visibility": VisibilityRow,
}
T = TypeVar("T")


_SPACE = re.compile(rb"\s*")


def iter_rows(path: Path, shown: str, table: str, chunk_bytes: int = CHUNK_BYTES) -> Iterator[list]:
    """Yield the rows of ``table`` (a name of :data:`ROW_TYPES`) in file order, a chunk at a time.
    Raw fields of a chunk's rows point into that chunk: decode what you keep before the next one."""
    row_type = ROW_TYPES[table]
    decoder = msgspec.json.Decoder(list[row_type])
    done = 0
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise DataError(f"{shown}: table missing; a nuScenes version folder holds {table}.json") from None
    except OSError as e:
        raise DataError(f"{shown}: cannot be read ({e.strerror})") from None
    with f:
        lead, rest = ord("["), b""
        while True:
            block = f.read(chunk_bytes)
            if not block:
                if lead == ord(",") and rest.strip() == b"]":
                    return
                break  # an empty list, or not the end of a list: the whole-file decode says which
            buf = bytearray(rest)
            buf += block
            cut = buf.rfind(b"}")
            if cut < 0:
                rest = bytes(buf)
                continue
            start = _SPACE.match(buf).end()
            if buf[start] != lead:
                break
            # Decode buf[start:cut+2] in place as "[" + rows + "]": the lead char ("[" or the
            # comma before this chunk's first row) becomes "[", the char after the cut "]".
            rest = bytes(buf[cut + 1 :])
            buf[start] = ord("[")
            if cut + 1 < len(buf):
                buf[cut + 1] = ord("]")
            else:
                buf.append(ord("]"))
            try:
                rows = decoder.decode(memoryview(buf)[start : cut + 2])
            except (msgspec.DecodeError, msgspec.ValidationError):
                break
            lead = ord(",")
            done += len(rows)
            yield rows
            del rows
    # The chunked path could not go on: decode the whole file, which is right or says what is wrong.
    rows = decode_whole(path, shown, table)
    yield rows[done:]


def raw_strings(rows: list, field: str, shown: str) -> list[str]:
    """The ``field`` of each row (a msgspec.Raw holding a JSON string) as str, in one decode."""
    try:
        return msgspec.json.decode(b"[" + b",".join(getattr(r, field) for r in rows) + b"]", type=list[str])
    except (msgspec.ValidationError, msgspec.DecodeError):
        for r in rows:
            try:
                msgspec.json.decode(getattr(r, field), type=str)
            except (msgspec.ValidationError, msgspec.DecodeError):
                token = bytes(r.token).decode("utf-8", "replace") if field != "token" else "?"
                raise DataError(f"{shown}: row {token}: '{field}' is not a string") from None
        raise


def raw_poses(rows: list, shown: str) -> np.ndarray:
    """(N,7) translation + rotation of ego_pose rows whose fields are still raw JSON."""
    out = []
    for field, typ in (("translation", Vec3), ("rotation", Quat)):
        try:
            vals = msgspec.json.decode(b"[" + b",".join(getattr(r, field) for r in rows) + b"]", type=list[typ])
        except (msgspec.ValidationError, msgspec.DecodeError):
            for r in rows:
                try:
                    msgspec.json.decode(getattr(r, field), type=typ)
                except (msgspec.ValidationError, msgspec.DecodeError) as e:
                    raise DataError(f"{shown}: row {r.token}: '{field}' is wrong ({str(e).split(' - at ')[0]})") from None
            raise
        out.append(np.array(vals, np.float64).reshape(-1, len(typ.__args__)))
    return np.concatenate(out, axis=1)


def decode_whole(path: Path, shown: str, table: str) -> list:
    raw = path.read_bytes()
    if not raw.strip():
        raise DataError(f"{shown}: empty file; a nuScenes table is a JSON list of {table} records")
    try:
        return msgspec.json.decode(raw, type=list[ROW_TYPES[table]])
    except msgspec.ValidationError as e:
        raise DataError(_explain(raw, shown, table, str(e))) from None
    except msgspec.DecodeError as e:
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError as u:
            raise DataError(
                f"{shown}: not UTF-8 text (byte 0x{raw[u.start]:02x} at offset {u.start}); nuScenes tables are UTF-8 JSON"
            ) from None
        raise DataError(f"{shown}: not valid JSON ({e})") from None


def _explain(raw: bytes, shown: str, table: str, msg: str) -> str:
    """A msgspec validation message -> one line naming the table, the field and the row's token."""
    m = re.search(r"at `\$\[(\d+)\](?:\.(\w+))?", msg)
    if m is None:  # the top level is not a list
        return f"{shown}: expected a JSON list of {table} records ({msg})"
    i = int(m.group(1))
    try:
        row = msgspec.json.decode(raw)[i]
    except Exception:  # noqa: BLE001 - only for naming the row
        row = None
    token = row.get("token") if isinstance(row, dict) else None
    who = f"row {token}" if isinstance(token, str) else f"row {i} (0-based)"
    missing = re.search(r"missing required field `(\w+)`", msg)
    if missing:
        need = ", ".join(f.name for f in msgspec.structs.fields(ROW_TYPES[table]) if f.required)
        return f"{shown}: {who} has no '{missing.group(1)}' (every {table} row needs {need})"
    if not isinstance(row, dict):
        return f"{shown}: {who} is not a JSON object"
    field = m.group(2) or "?"
    return f"{shown}: {who}: '{field}' is wrong ({msg.split(' - at ')[0]})"
