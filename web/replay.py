"""The web UI's replay controls: a time slider, play/pause and speed for a ``teleop replay`` player.

A player (:class:`shared.transport.player.Player`) publishes its position on ``<prefix>/replay/clock``
(10 Hz) and obeys JSON puts on ``<prefix>/replay/control``. The page shows the Replay folder
whenever such a clock arrives under its prefix and hides it two seconds after the last one; the
controls only put commands (a put does not block), and the UI thread moves the slider to the
clock's position. This is the one implementation of the slider: ``teleop replay`` serves this
page rather than one of its own.
"""

from __future__ import annotations

import math
import time
from typing import Any

import viser

from teleop_lab.web.bus import Bus

#: Speeds offered in the page (the player takes any positive speed over Zenoh).
SPEEDS = ("0.1", "0.25", "0.5", "1", "2", "5", "10")
#: A replay is over for the page when no clock came for this long (the player sends 10 a second).
GONE_S = 2.0
# A clock further than this from where the last one predicts is a jump (a seek by any UI): the
# page then clears its plots, whose time axis would otherwise join two moments of the run.
_JUMP_S = 0.5


class ReplayPanel:
    """The Replay folder of the page, fed by the player's clock.

    Args:
        server: The viser server.
        bus: The page's bus (its replay clock and replay control).
    """

    def __init__(self, server: viser.ViserServer, bus: Bus) -> None:
        self.bus = bus
        g = server.gui
        self.folder = g.add_folder("Replay", expand_by_default=True, visible=False)
        with self.folder:
            self.info = g.add_markdown("*no replay*")
            self.slider = g.add_slider("Time (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.play_button = g.add_button("Play")
            self.speed = g.add_dropdown("Speed", SPEEDS, initial_value="1")
        self.slider.on_update(self._on_slider)
        self.play_button.on_click(self._on_play)
        self.speed.on_update(self._on_speed)
        self.active = False
        self.jumps = 0  # bumped on every seek or jump of the clock (the UI clears its plots)
        self.clock: dict[str, Any] = {}
        self._seen = -math.inf  # arrival (monotonic) of the clock last shown
        self._user_until = 0.0  # the slider follows the clock again after this (monotonic)
        # The value this page last gave the slider. viser sets a person's value on the handle before
        # it runs _on_slider, so a slider that differs from it was moved by a person: the UI thread
        # leaves it alone, or it would put the clock's position back before the callback reads it
        # and the seek would go to where the clock was.
        self._shown = 0.0

    # --- GUI callbacks: validate and put, nothing else ----------------------------------------

    def _on_slider(self, event: viser.GuiEvent) -> None:
        if event.client is None:  # the UI thread moving the slider to the clock, not a person
            return
        self._user_until = time.monotonic() + 0.5  # let the player's clock catch up with the seek
        self._shown = float(self.slider.value)
        self.bus.replay_control({"seek": self._shown})
        self.jumps += 1

    def _on_play(self, _: viser.GuiEvent) -> None:
        self.bus.replay_control({"play": not bool(self.clock.get("playing"))})

    def _on_speed(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.bus.replay_control({"speed": float(self.speed.value)})

    # --- the UI thread -----------------------------------------------------------------------

    def update(self) -> bool:
        """Follow the newest clock; returns whether a replay is being shown."""
        entry = self.bus.replay_clock()
        now = time.monotonic()
        active = entry is not None and now - entry[0] < GONE_S
        if active != self.active:
            self.active = active
            self.folder.visible = active
        if not active or entry is None or entry[0] == self._seen:
            return active
        seen, clock = entry
        try:
            t, duration = float(clock["t"]), float(clock["duration"])
            playing, speed = bool(clock.get("playing")), float(clock.get("speed", 1.0))
        except (KeyError, TypeError, ValueError):
            return active  # not a clock this page understands: show nothing new
        last = self.clock
        if last and self._seen > -math.inf:
            predicted = float(last["t"]) + ((seen - self._seen) * float(last["speed"]) if last["playing"] else 0.0)
            if abs(t - predicted) > _JUMP_S:
                self.jumps += 1
        self._seen = seen
        self.clock = {"t": t, "duration": duration, "playing": playing, "speed": speed,
                      "file": str(clock.get("file", ""))}
        # Up to the next hundredth: the slider's step, so its end reads 5.26, not 5.254522.
        top = max(math.ceil(duration * 100.0) / 100.0, 0.01)
        if self.slider.max != top:
            self.slider.max = top
        value = float(self.slider.value)
        if now >= self._user_until and value == self._shown and abs(value - t) >= 0.01:
            self._shown = round(min(t, top), 2)
            self.slider.value = self._shown
        label = "Pause" if playing else "Play"
        if self.play_button.label != label:
            self.play_button.label = label
        if f"{speed:g}" in SPEEDS and self.speed.value != f"{speed:g}":
            self.speed.value = f"{speed:g}"
        state = f"playing at {speed:g}×" if playing else "paused"
        text = (f"**REPLAY** of `{self.clock['file']}`: {t:.1f} / {duration:.1f} s, {state}. "
                "Not live: the operator, network and slave controls are hidden while it plays.")
        if self.info.content != text:
            self.info.content = text
        return active
