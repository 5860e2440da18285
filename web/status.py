"""The status panel's text: delays, rates, losses, loop statistics, watchdog, liveliness, controllers.

Pure formatting over what the bus collected, so it is cheap to test and to call twice a second.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from teleop_lab.shared.messages import MasterState, SlaveState
from teleop_lab.web.bus import Bus, StreamCounter

SERVICES = ("master", "slave", "netem", "router")


@dataclass(frozen=True)
class Delays:
    """One-way delays in ms (nan when unknown).

    Attributes:
        proxy_down, proxy_up: The proxy's measured message age at release, master→slave and back
            (``age_ms`` p50 of ``<prefix>/netem/stats``).
        site_down: At the slave: its send time minus the send time of the master message it used.
        site_up: At the master: the same for the slave message it used.
    """

    proxy_down: float
    proxy_up: float
    site_down: float
    site_up: float


def delays(bus: Bus, master: MasterState | None, slave: SlaveState | None) -> Delays:
    netem = bus.stats("netem")
    down = up = math.nan
    if netem is not None:
        down = _p50(netem[1].get("master/state"))
        up = _p50(netem[1].get("slave/state"))
    site_down = site_up = math.nan
    # The echo fields are on one machine's clocks here; across hosts they add the clock offset.
    if slave is not None and math.isfinite(slave.echo_t_send):
        site_down = (slave.t_send - slave.echo_t_send) * 1e3
    if master is not None and math.isfinite(master.echo_t_send):
        site_up = (master.t_send - master.echo_t_send) * 1e3
    return Delays(down, up, site_down, site_up)


def _p50(direction: dict | None) -> float:
    try:
        v = direction["age_ms"]["p50"]  # type: ignore[index]
        return float(v) if v is not None else math.nan
    except (KeyError, TypeError, ValueError):
        return math.nan


def _num(d: dict, key: str) -> float:
    """A number from a stats JSON object, nan when missing or not a number (null in JSON)."""
    v = d.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


# Stats come once a second: older than this, a site's report no longer says what it runs now.
STALE_S = 3.0


def running(bus: Bus, now: float | None = None) -> dict[str, str | None]:
    """The control law each site reports it runs (``info.controller`` of its stats), per site.

    None for a site with no recent stats (down, not started, or too old to know ``info``).
    """
    now = time.time() if now is None else now
    out: dict[str, str | None] = {}
    for site in ("master", "slave"):
        entry = bus.stats(site)
        info = entry[1].get("info") if entry is not None and now - entry[0] <= STALE_S else None
        kind = info.get("controller") if isinstance(info, dict) else None
        out[site] = kind if isinstance(kind, str) else None
    return out


def controller_text(kinds: dict[str, str | None]) -> str:
    """One line on what the sites run: ``master pd · slave pd``, a mismatch called out."""
    m, s = kinds.get("master"), kinds.get("slave")
    text = f"master **{m or '?'}** · slave **{s or '?'}**"
    if m is not None and s is not None and m != s:
        text += " · ⚠ **MISMATCH**: the sites run different laws (one did not switch; Apply again or reset)"
    return text


# Where a figure turns from fine to degraded, and from degraded to bad (inclusive upper bounds).
# Loss: the share of a stream's messages that never arrived here (the proxy's loss setting drops
# on purpose and counts in it). Overruns: late steps of a 1 kHz loop per second (1/s = 0.1 %).
LOSS_BANDS = (0.1, 1.0)  # %
OVERRUN_BANDS = (1.0, 10.0)  # per second


def verdict(value: float, bands: tuple[float, float]) -> str:
    """``fine``, ``degraded`` or ``bad`` for a figure where less is better (``–`` if unknown)."""
    if not math.isfinite(value):
        return "–"
    fine, degraded = bands
    return "fine" if value <= fine else "degraded" if value <= degraded else "**bad**"


def _band(bands: tuple[float, float], unit: str) -> str:
    return f"fine ≤ {bands[0]:g} {unit}, degraded ≤ {bands[1]:g} {unit}, bad above"


def loss_verdict(missed: int, received: int) -> str:
    """The share lost and its verdict, e.g. ``0.02 %, fine``."""
    sent = missed + received
    if sent == 0:
        return "–"
    pct = 100.0 * missed / sent
    return f"{pct:.2g} %, {verdict(pct, LOSS_BANDS)}"


def overrun_verdict(per_s: float) -> str:
    """The verdict on a loop's overruns in its last second, in brackets."""
    v = verdict(per_s, OVERRUN_BANDS)
    return f"({v})" if v != "–" else ""


def ms(v: float, digits: int = 1) -> str:
    return f"{v:.{digits}f} ms" if math.isfinite(v) else "–"


def network_label(d: Delays) -> str:
    """The 3-D label between the robots: where the delay is, and how big."""
    # Whole milliseconds: the label is redrawn only when it changes.
    return f"network delay (netem proxy)\nmaster → slave {ms(d.proxy_down, 0)} · slave → master {ms(d.proxy_up, 0)}"


def _rate(c: StreamCounter) -> str:
    r = c.rate()
    return f"{r:.0f}/s" if math.isfinite(r) else "–"


def clock_text(netem: tuple[float, dict] | None, expected: str | None = None) -> str:
    """What clock the run is on, from the proxy's stats: real time, or the lockstep step it is at.

    Args:
        netem: The proxy's newest stats (arrival time, JSON), or None.
        expected: The clock the page was started for (``teleop web --clock``); a proxy on another
            one is said, in bold.
    """
    clock = (netem[1].get("clock") if netem is not None else None) or {}
    kind = "lockstep" if clock.get("kind") == "lockstep" else "realtime" if netem is not None else None
    mismatch = ""
    if expected and kind and kind != expected:
        mismatch = (f"; **the page was started for the {expected} clock (--clock {expected}), the proxy runs "
                    f"{'lockstep' if kind == 'lockstep' else 'real time'}**")
    if kind != "lockstep":
        text = "real time (each site ticks on its host's clock)" if netem is not None else "unknown (no proxy stats)"
        return text + mismatch
    step, dt = int(clock.get("step", 0)), float(clock.get("dt", 0.001))
    text = f"lockstep: step {step} (t = {step * dt:.3f} s simulated)"
    if clock.get("done"):
        return text + ", done" + mismatch
    waiting = float(clock.get("waiting_s") or 0.0)
    if clock.get("waiting_for") and waiting >= 1.0:  # a step's own wait is a millisecond: this is a stall
        return text + f", **waiting {waiting:.0f} s for the {clock['waiting_for']}**" + mismatch
    if isinstance(clock.get("realtime_factor"), int | float):
        pace = clock.get("pace")
        paced = f"paced at {pace:g}×" if isinstance(pace, int | float) and pace > 0 else "unpaced"
        text += f", {clock['realtime_factor']:.2f}× real time ({paced})"
    return text + mismatch


def status_markdown(bus: Bus, master: MasterState | None, slave: SlaveState | None, t_master: float,
                    t_slave: float, now: float | None = None, clock: str | None = None) -> str:
    """The whole status panel as markdown (``clock``: the clock the page was started for)."""
    now = time.time() if now is None else now
    alive = bus.alive()
    lines = ["**Services** (Zenoh liveliness)  ",
             " · ".join(f"{s} {'● up' if alive.get(s) else '○ **DOWN**'}" for s in SERVICES)
             + "".join(f" · {s} {'● up' if up else '○ **DOWN**'}" for s, up in sorted(alive.items())
                       if s not in SERVICES),
             ""]

    if slave is None or now - t_slave > 1.0:
        watchdog = "no slave state received" if slave is None else f"slave silent for {now - t_slave:.1f} s"
    elif slave.hold:
        watchdog = "**HOLD**: no fresh master messages, the slave holds its position"
    else:
        watchdog = "tracking the delayed master"
    observer = ""
    if slave is not None:
        observer = " · observer " + ("converged" if slave.observer_converged else "**converging**")
    lines += [f"**Slave watchdog:** {watchdog}{observer}", "",
              f"**Controller** (as each site reports): {controller_text(running(bus, now))}", ""]

    lines += [f"**Clock:** {clock_text(bus.stats('netem'), clock)}", ""]
    d = delays(bus, master, slave)
    lines += ["**Delay, one way**", "",
              "| | master → slave | slave → master |", "|---|---|---|",
              f"| in the proxy (age p50) | {ms(d.proxy_down)} | {ms(d.proxy_up)} |",
              f"| site to site (echo) | {ms(d.site_down)} | {ms(d.site_up)} |", ""]

    netem = bus.stats("netem")
    lines += ["**Messages**", "", "| stream | rate | lost | notes |", "|---|---|---|---|"]
    mc, sc = bus.master_counter, bus.slave_counter
    for name, c in (("master/state", mc), ("slave/state", sc)):
        lines.append(f"| {name} (here) | {_rate(c)} | {c.missed} ({loss_verdict(c.missed, c.total)}) | "
                     f"{c.undecodable} bad, {c.restarts} restarts |")
    if netem is not None:
        for name in ("master/state", "slave/state"):
            s = netem[1].get(name) or {}
            lines.append(f"| proxy {name} | {s.get('window_released', '–')}/s | {s.get('dropped', '–')} | "
                         f"{s.get('held', '–')} held, {s.get('undecodable', 0)} bad |")
        lines += ["", f"proxy settings: {format_netem(netem[1].get('settings'))}"]
    lines.append("")

    rows = []
    for service in bus.services():
        entry = bus.stats(service)
        if entry is None or "loop" not in entry[1]:
            continue
        t, s = entry
        loop = s["loop"]
        if not isinstance(loop, dict):
            continue
        stale = " (stale)" if now - t > STALE_S else ""
        drops = sum(v for v in (s.get("drops") or {}).values() if isinstance(v, int | float))
        rows.append(f"| {service}{stale} | {_num(loop, 'p50_ms'):.2f} / {_num(loop, 'p99_ms'):.2f} / "
                    f"{_num(loop, 'max_ms'):.1f} | {_num(loop, 'overruns'):.0f}/s "
                    f"{overrun_verdict(_num(loop, 'overruns'))} "
                    f"({_num(loop, 'total_overruns'):.0f}) | {_num(loop, 'work_p99_ms'):.2f} | {drops} |")
    if rows:
        lines += ["**1 kHz loops** (last second)", "",
                  "| service | period p50 / p99 / max ms | overruns (total) | work p99 ms | drops |",
                  "|---|---|---|---|---|", *rows, "",
                  f"*Verdicts:* lost messages {_band(LOSS_BANDS, '%')}; overruns {_band(OVERRUN_BANDS, '/s')} "
                  "(a 1 kHz loop that overruns is late for that step: on the lockstep clock a step waits "
                  "instead, so there it means only a slow host)."]
    return "\n".join(lines)


def format_netem(d: dict | None) -> str:
    """The proxy's settings in a line: each direction's delay (one figure when they are equal), jitter,
    loss and, on the lockstep clock, the pace; ``?`` without settings."""
    if not d:
        return "?"
    try:
        pace = "" if "pace" not in d else (f", pace {float(d['pace']):g}× real time" if float(d["pace"]) > 0
                                           else ", unpaced")
        each = {"forward": f"{float(d.get('delay_forward', d['delay'])) * 1e3:g} ms",
                "back": f"{float(d.get('delay_back', d['delay'])) * 1e3:g} ms"}
        profile = d.get("profile") or {}
        if profile:  # the directions that follow it show it instead of a figure
            if profile["kind"] == "sine":
                shape = (f"{float(d['delay']) * 1e3:g} ± {float(profile['amplitude']) * 1e3:g} ms at "
                         f"{float(profile['frequency_hz']):g} Hz")
            else:
                ms = [float(p[1]) * 1e3 for p in profile["points"]]
                shape = f"{'ramps' if profile.get('linear', True) else 'steps'} over {min(ms):g}–{max(ms):g} ms"
            each |= {k: shape for k in profile.get("directions", ())}
        delay = (f"delay {each['forward']}" if each["forward"] == each["back"] else
                 f"delay {each['forward']} master → slave, {each['back']} slave → master")
        return f"{delay}, jitter {float(d['jitter']) * 1e3:g} ms, loss {float(d['loss']) * 100:g} %{pace}"
    except (KeyError, TypeError, ValueError):
        return str(d)
