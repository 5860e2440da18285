"""A websocket-level viser client for tests: sees the page's GUI as a browser would, and acts on it.

It speaks viser's own wire format (msgpack messages, zstd-compressed windows from the server) with
the version subprotocol the server demands, sends the camera message a browser sends on load
(the server ignores a client until then), keeps every GUI component's props up to date from the
server's messages, and sends the same ``GuiUpdateMessage`` a browser sends for a click or a drag.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.sync.client import connect


class ViserClient:
    """One websocket client of a viser server.

    Args:
        url: The page's address (``http://host:port``).
    """

    def __init__(self, url: str) -> None:
        self.ws = connect(url.replace("http://", "ws://", 1), subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=None, open_timeout=30)
        self._lock = threading.Lock()
        self.gui: dict[str, dict[str, Any]] = {}
        self._zstd = zstandard.ZstdDecompressor()
        self._send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -3.0, 3.0),
                    "fov": 0.9, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                    "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)})
        self._thread = threading.Thread(target=self._receive, name="viser-client", daemon=True)
        self._thread.start()

    def _send(self, message: dict[str, Any]) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def _receive(self) -> None:
        while True:
            try:
                raw = self.ws.recv()
            except Exception:  # noqa: BLE001 - closed
                return
            if not isinstance(raw, bytes):
                continue
            size, csize = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
            window = msgspec.msgpack.decode(self._zstd.decompress(raw[16:16 + csize], max_output_size=size))
            # viser's hybrid format: numpy arrays travel after the msgpack, 8-byte aligned, and
            # the messages hold placeholders ({"__binary_index": i, "dtype": ...}) for them.
            buffers, offset = [], 16 + csize
            for length in window.get("binaryBufferLengths", ()):
                offset += (8 - offset % 8) % 8
                buffers.append(raw[offset:offset + length])
                offset += length
            if buffers:
                window = _resolve(window, buffers)
            with self._lock:
                for m in window["messages"]:
                    self._apply(m)

    def _apply(self, m: dict[str, Any]) -> None:
        kind = m.get("type", "")
        if kind == "GuiUpdateMessage":
            entry = self.gui.get(m["uuid"])
            if entry is not None:
                entry.update(m["updates"])
        elif kind == "GuiRemoveMessage":
            self.gui.pop(m["uuid"], None)
        elif kind.startswith("Gui") and "props" in m and "uuid" in m:
            entry = {"type": kind, **m["props"]}
            if "value" in m:
                entry["value"] = m["value"]
            self.gui[m["uuid"]] = entry

    # --- reading --------------------------------------------------------------------------------

    def find(self, label: str, kind: str | None = None) -> str | None:
        """The uuid of the component labelled ``label`` (of message type ``kind``), or None."""
        with self._lock:
            for uuid, e in self.gui.items():
                if e.get("label") == label and (kind is None or e["type"] == kind):
                    return uuid
        return None

    def props(self, uuid: str) -> dict[str, Any]:
        """A copy of a component's props as the client sees them now."""
        with self._lock:
            return dict(self.gui[uuid])

    def markdown(self) -> list[str]:
        """The content of every markdown component."""
        with self._lock:
            return [e.get("_markdown", "") for e in self.gui.values() if e["type"] == "GuiMarkdownMessage"]

    def wait_for(self, label: str, kind: str | None = None, timeout: float = 60.0) -> str:
        """Wait until the component ``label`` exists; returns its uuid."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            uuid = self.find(label, kind)
            if uuid is not None:
                return uuid
            time.sleep(0.05)
        raise AssertionError(f"no GUI component {label!r} after {timeout:g} s")

    # --- acting, as a browser does --------------------------------------------------------------

    def set_value(self, uuid: str, value: Any) -> None:
        """What a browser sends when a person moves a slider or picks an option."""
        self._send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def click(self, uuid: str) -> None:
        """What a browser sends for a button click."""
        self.set_value(uuid, True)

    def close(self) -> None:
        self.ws.close()


def _resolve(obj: Any, buffers: list[bytes]) -> Any:
    """``obj`` with each binary placeholder replaced by its numpy array (viser's wire format)."""
    if isinstance(obj, dict):
        if "__binary_index" in obj:
            a = np.frombuffer(buffers[obj["__binary_index"]], dtype=np.dtype(obj.get("dtype", "<f8")))
            return a.reshape(obj["shape"]) if "shape" in obj else a
        return {k: _resolve(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_resolve(v, buffers) for v in obj)
    return obj
