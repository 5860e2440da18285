"""The web UI's record button: the same MCAP record as ``teleop record``, started from the page.

The record is a :class:`shared.transport.recorder.LiveRecording` on the page's own Zenoh session: the
same writer, channels, JSON Schemas and metadata as ``teleop record`` (docs/records.md), with
``source = "teleop web"`` and the page's scenario. Its subscriber is a Rust FIFO read by a
thread of its own, its writer another thread that flushes a chunk at least every 0.5 s, so the
file survives a killed page like a killed recorder.

Starting asks the proxy for its settings (up to 2 s) and stopping drains the queue and writes the
summary: both run on a worker thread of this class, so neither a GUI callback nor the UI's update
loop ever waits for them. The UI thread reads :meth:`WebRecorder.status` to show where the file
goes and how far it got.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.recorder import LiveRecording


@dataclass(frozen=True)
class RecordStatus:
    """What the page shows about the record button.

    Attributes:
        state: ``idle``, ``starting``, ``recording``, ``stopping``, ``saved`` or ``failed``.
        path: The file of the current or last record (None before the first).
        text: One line for the page (markdown).
    """

    state: str
    path: Path | None
    text: str

    @property
    def active(self) -> bool:
        """True from the click on *Start* until the file is closed."""
        return self.state in ("starting", "recording", "stopping")


class WebRecorder:
    """Starts and stops live records of the page's session on a worker thread.

    Args:
        session: The page's open Zenoh session.
        keys: The deployment's keys.
        record_dir: Folder for the records (made on the first start).
        scenario: The scenario the page was started with (stored as metadata).
        running: What controller the sites report they run (None if unknown): the record's
            ``controller`` metadata is that one, not the start-up scenario's, after a switch.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, record_dir: Path, scenario: Any = None,
                 running: Callable[[], str | None] | None = None) -> None:
        self.session, self.keys, self.record_dir, self.scenario = session, keys, Path(record_dir), scenario
        self._running = running
        self._lock = threading.Lock()
        self._state = "idle"
        self._path: Path | None = None
        self._text = "not recording"
        self._recording: LiveRecording | None = None
        self._worker: threading.Thread | None = None

    def status(self) -> RecordStatus:
        """The current state, with live counts while recording."""
        with self._lock:
            state, path, text, rec = self._state, self._path, self._text, self._recording
        if state == "recording" and rec is not None and rec.writer is not None:
            counts = rec.recorder.stats if rec.recorder is not None else None
            gaps = sum(c.gaps for c in counts.streams.values()) if counts is not None else 0
            text = f"recording to `{path}`: {rec.writer.messages} messages, {gaps} sequence gaps"
        return RecordStatus(state, path, text)

    def toggle(self) -> tuple[bool, str]:
        """Start a record, or stop the one running; returns ``(ok, what to show)`` at once."""
        with self._lock:
            if self._state in ("starting", "stopping"):
                return False, f"the record is {self._state}; wait a moment"
            if self._state == "recording":
                self._state, self._text = "stopping", f"stopping: finishing `{self._path}`"
                target, path = self._stop, self._path
            else:
                path = (self.record_dir / time.strftime("teleop-%Y%m%d-%H%M%S.mcap")).resolve()
                self._state, self._path, self._text = "starting", path, f"starting a record in `{path}`"
                target = self._start
            self._worker = threading.Thread(target=target, name="web-record", daemon=True)
            self._worker.start()
        verb = "stopping the record" if target == self._stop else "recording to"
        return True, f"{verb} {path}"

    def _start(self) -> None:
        path = self._path
        assert path is not None
        scenario = self.scenario
        kind = self._running() if self._running is not None else None
        if scenario is not None and kind is not None and kind != getattr(scenario, "controller", kind):
            scenario = dataclasses.replace(scenario, controller=kind)
        rec = LiveRecording(self.session, self.keys, path, source="teleop web", scenario=scenario,
                            note="recorded from the web UI's record button", role="web")
        try:
            rec.start()
        except (OSError, zenoh.ZError) as exc:
            rec.stop()
            with self._lock:
                self._state, self._text = "failed", f"cannot record to `{path}`: {exc}"
            return
        with self._lock:
            self._recording, self._state = rec, "recording"

    def _stop(self) -> None:
        with self._lock:
            rec = self._recording
        if rec is None:
            return
        rec.stop()
        size = rec.path.stat().st_size / 1e6 if rec.path.exists() else 0.0
        with self._lock:
            self._recording = None
            self._state = "saved"
            self._text = f"saved `{rec.path}` ({size:.1f} MB): {rec.summary()}"

    def wait(self, timeout: float | None = None) -> None:
        """Wait for a pending start or stop to finish."""
        worker = self._worker
        if worker is not None:
            worker.join(timeout)

    def close(self) -> None:
        """Finish a running record (at shutdown), waiting for it."""
        self.wait()
        with self._lock:
            running = self._state == "recording"
            if running:
                self._state = "stopping"
        if running:
            self._stop()
