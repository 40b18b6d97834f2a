"""A minimal Viser websocket client that keeps the scene tree and GUI state as a browser would.

Tests and the benchmark use it to see what a real client receives (which nodes exist, which are
visible, how many voxel instances each batched mesh carries) and to move GUI inputs the way a browser
does (a ``GuiUpdateMessage``), without a browser. It speaks viser's wire format as of viser 1.1:

  server -> client  [8 B msgpack size][8 B zstd size][zstd(msgpack {messages, binaryBufferLengths})]
                    then the binary buffers, each 8-byte aligned; arrays inside messages are
                    placeholders {"__binary_index": i, "dtype": "<f4"} into those buffers
  client -> server  plain msgpack of one message dict with its "type"
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages as vm  # the message classes name the wire types; no public alias exists
from websockets.sync.client import connect

_SCENE_CREATE = {c.__name__ for c in vm.Message.get_subclasses() if issubclass(c, vm._CreateSceneNodeMessage)}
_GUI_CREATE = {c.__name__ for c in vm.Message.get_subclasses() if issubclass(c, vm._CreateGuiComponentMessage)}


@dataclass
class NodeState:
    """One scene node as the client holds it."""

    type: str
    visible: bool = True
    instances: int | None = None  # batched meshes: number of instances (voxels)
    created: float = 0.0  # perf_counter() when the create message arrived
    virtual: bool = False


@dataclass
class GuiState:
    type: str
    label: str | None
    value: Any = None
    props: dict = field(default_factory=dict)


def _buffers(raw: bytes, start: int, lengths: list[int]) -> list[memoryview]:
    out, off, view = [], start, memoryview(raw)
    for n in lengths:
        off += (8 - off % 8) % 8
        out.append(view[off : off + n])
        off += n
    return out


def decode_frame(raw: bytes, zstd: zstandard.ZstdDecompressor | None = None) -> tuple[list[dict], list[memoryview]]:
    """One websocket frame from the server -> (message dicts, binary buffers)."""
    zstd = zstd or zstandard.ZstdDecompressor()
    n_inner = int.from_bytes(raw[:8], "little")
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(zstd.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner))
    return inner["messages"], _buffers(raw, 16 + n_comp, inner["binaryBufferLengths"])


class ViserProbe:
    """Connects to ``ws://host:port`` and mirrors the scene tree and GUI while open.

    ``nodes``: name -> NodeState; ``gui``: uuid -> GuiState. Thread-safe reads via ``snapshot()``.
    """

    def __init__(self, host: str, port: int, timeout_s: float = 10.0):
        self._ws = connect(f"ws://{host}:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=timeout_s)
        self._lock = threading.Condition()
        self.nodes: dict[str, NodeState] = {}
        self.gui: dict[str, GuiState] = {}
        self.frames_received = 0
        self.bytes_received = 0
        self.replayed = False  # the server's backlog (state at connect time) has arrived
        self.error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="viser-probe", daemon=True)
        self._thread.start()
        # A browser reports its camera first; viser counts a client as connected (and runs GUI
        # callbacks for its input) only from that message on.
        self._send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (-18.0, 0.0, 14.0), "fov": 1.3,
                    "near": 0.01, "far": 1000.0, "image_height": 720, "image_width": 1280, "look_at": (12.0, 0.0, 0.0),
                    "up_direction": (0.0, 0.0, 1.0)})

    # --- receiving ---------------------------------------------------------------------------
    def _run(self) -> None:
        zstd = zstandard.ZstdDecompressor()
        try:
            while True:
                try:
                    raw = self._ws.recv()
                except Exception:
                    if self._closed:
                        return
                    raise
                messages, buffers = decode_frame(raw, zstd)
                now = time.perf_counter()
                with self._lock:
                    self.frames_received += 1
                    self.bytes_received += len(raw)
                    for m in messages:
                        self._apply(m, buffers, now)
                    self._lock.notify_all()
        except BaseException as e:  # surfaced to the test through .error / wait_for
            with self._lock:
                self.error = e
                self._lock.notify_all()

    def _apply(self, m: dict, buffers: list[memoryview], now: float) -> None:
        t = m["type"]
        if t in _SCENE_CREATE:
            props = m.get("props") or {}
            inst = None
            pos = props.get("batched_positions") if isinstance(props, dict) else None
            if isinstance(pos, dict) and "__binary_index" in pos:
                inst = len(buffers[pos["__binary_index"]]) // (3 * np.dtype(pos["dtype"]).itemsize)
            self.nodes[m["name"]] = NodeState(t, True, inst, now, bool(m.get("virtual", False)))
        elif t == "RemoveSceneNodeMessage":
            self.nodes.pop(m["name"], None)
        elif t == "SetSceneNodeVisibilityMessage":
            if m["name"] in self.nodes:
                self.nodes[m["name"]].visible = bool(m["visible"])
        elif t == "SceneNodeUpdateMessage":
            if m["name"] in self.nodes and "visible" in m["updates"]:
                self.nodes[m["name"]].visible = bool(m["updates"]["visible"])
        elif t in _GUI_CREATE:
            props = m.get("props") or {}
            self.gui[m["uuid"]] = GuiState(t, props.get("label"), m.get("value"), props)
        elif t == "GuiUpdateMessage":
            g = self.gui.get(m["uuid"])
            if g is not None:
                for k, v in m["updates"].items():
                    if k == "value":
                        g.value = v
                    else:
                        g.props[k] = v
                        if k == "label":
                            g.label = v
        elif t == "GuiRemoveMessage":
            self.gui.pop(m["uuid"], None)
        elif t == "ReplayDoneMessage":
            self.replayed = True

    # --- reading -----------------------------------------------------------------------------
    def wait_for(self, predicate: Callable[["ViserProbe"], bool], timeout_s: float = 10.0) -> bool:
        """Wait until ``predicate(self)`` holds (evaluated under the lock after every frame)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not predicate(self):
                if self.error is not None:
                    raise RuntimeError(f"viser probe connection failed: {self.error!r}") from self.error
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(left)
            return True

    def snapshot(self) -> dict[str, NodeState]:
        """A copy of the real (non-virtual) scene nodes."""
        with self._lock:
            return {k: NodeState(**vars(v)) for k, v in self.nodes.items() if not v.virtual}

    def gui_uuid(self, label: str) -> str:
        with self._lock:
            found = [u for u, g in self.gui.items() if g.label == label]
        if len(found) != 1:
            raise KeyError(f"expected one GUI element labelled {label!r}, found {len(found)}")
        return found[0]

    # --- sending -----------------------------------------------------------------------------
    def set_gui_value(self, label_or_uuid: str, value: Any) -> None:
        """Change a GUI input as a browser does."""
        uuid = label_or_uuid if label_or_uuid in self.gui else self.gui_uuid(label_or_uuid)
        with self._lock:  # the page shows its own edit at once; the server echoes it only to the others
            if self.gui[uuid].type != "GuiButtonMessage":
                self.gui[uuid].value = value
        self._send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def _send(self, message: dict) -> None:
        self._ws.send(msgspec.msgpack.encode(message))

    def close(self) -> None:
        self._closed = True
        self._ws.close()
        self._thread.join(timeout=5)

    def __enter__(self) -> "ViserProbe":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
