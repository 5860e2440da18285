"""The web UI: its GUI actions in process, and the whole page in a real headless Chromium.

The browser test runs router, netem (0.25 s), master, slave and ``teleop web`` as processes on a
fresh loopback port, drags the gizmo with the mouse, and checks over Zenoh that the master moved
and the slave followed after the delay; then it changes the delay from the page.
"""

from __future__ import annotations

import bisect
import json
import math
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import viser
import zenoh

from teleop_lab.shared.codec import encode, master_state_decoder, operator_command_decoder, slave_state_decoder
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState
from teleop_lab.shared.record.mcap_reader import read_record
from teleop_lab.shared.scenario import load
from teleop_lab.shared.transport import live_metrics as live
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.web.app import WebApp
from teleop_lab.web.bus import Bus
from teleop_lab.web.status import status_markdown
from tests.harness import procs
from tests.harness.net import free_port, zconf
from tests.harness.web import (
    FLAGS,
    Collector,
    WebStack,
    chromium_or_skip,
    fake_proxy,
    netem_settings,
    step,
    wait_for,
)

ROOT = Path(__file__).resolve().parents[1]
DELAY_S = 0.25  # the proxy's delay in WebStack (tests/harness/web.py)




# --- in process: the GUI's actions on a real Zenoh bus, no browser ----------------------------


def test_actions_publish_validated_commands(web_sessions, tmp_path: Path) -> None:
    """Each GUI action publishes the right message; refused input sends nothing."""
    page_s, test_s = web_sessions
    keys = Keys("webtest")
    seen = Collector(test_s, keys.operator_command, keys.slave_config, keys.master_config)
    proxy = fake_proxy(test_s, keys)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    bus = Bus(page_s, keys, 2, query_timeout=1.0)
    try:
        app = WebApp(server, bus, load("paper-2dof-sine"), record_dir=tmp_path)
        a = app.actions
        time.sleep(0.3)
        decode_cmd = operator_command_decoder(2).decode

        def commands() -> list[OperatorCommand]:
            return [decode_cmd(p) for _, p in seen.items[keys.operator_command]]

        # A preset (the paper's Input 1), then a refused amplitude: nothing more goes out.
        assert a.preset("sine", (1.0, 2.0), 0.5, 3).ok
        wait_for(lambda: len(commands()) == 1, 3.0, "the sine command")
        bad = a.preset("sine", (100.0, 0.0), 0.5, 3)
        assert not bad.ok and "within" in bad.text
        assert not a.preset("random", (1.0, 1.0), 0.5, 1.5).ok  # a seed must be an integer
        # The gizmo: its position in the master's base frame becomes the coupling target.
        assert a.gizmo("start", np.array([0.1, 0.25, 0.0])) is None
        assert a.gizmo("end", np.array([0.12, 0.25, 0.0])).ok
        wait_for(lambda: len(commands()) == 3, 3.0, "two coupling commands")
        c = commands()
        assert (c[0].kind, list(c[0].amplitude), c[0].frequency_hz, c[0].seed) == ("sine", [1.0, 2.0], 0.5, 3)
        assert c[1].kind == "coupling" and c[1].target == [0.1, 0.25]
        assert c[2].target == [0.12, 0.25] and c[2].seq > c[1].seq
        assert a.operator.coupling and not a.operator.dragging

        # The slave: a wall, a refused wall, an estimator, a refused estimator, a reset.
        assert a.set_wall(True, 0.3, 50.0).ok
        assert not a.set_wall(True, 0.3, -5.0).ok
        assert not a.set_wall(True, math.nan, 5.0).ok
        assert a.set_observer("finite-difference").ok
        assert not a.set_observer("kalman").ok
        assert a.reset().ok
        wait_for(lambda: len(seen.items[keys.slave_config]) == 3, 3.0, "three slave configs")
        configs = [json.loads(p) for _, p in seen.items[keys.slave_config]]
        assert configs[0]["wall"] == {"enabled": True, "position": 0.3, "stiffness": 50.0, "damping": 0.0,
                                      "normal": [1.0, 0.0]}
        assert configs[1:] == [{"observer": "finite-difference"}, {"reset": True}]
        wait_for(lambda: len(commands()) == 4, 3.0, "the reset's off command")
        assert commands()[-1].kind == "off" and not a.operator.coupling
        wait_for(lambda: seen.items[keys.master_config], 3.0, "the master's reset")
        assert json.loads(seen.items[keys.master_config][0][1]) == {"reset": True}
        assert a.wall.enabled and a.wall.position == 0.3

        # The proxy: accepted, refused by the page, refused by the proxy (its error is shown).
        ok = a.netem(100.0, 2.0, 1.0)
        assert ok.ok and "delay 100 ms" in ok.text and "loss 1 %" in ok.text
        assert not a.netem(-1.0, 0.0, 0.0).ok
        refused = a.netem(2000.0, 0.0, 0.0)
        assert not refused.ok and "too long for this proxy" in refused.text
        settings, _ = a.netem_settings()
        assert settings is not None and settings.delay_s == 0.1  # the refusal changed nothing

        # What the page shows for a refusal.
        app._show(refused)
        assert "Refused" in app.notice_md.content and "too long" in app.notice_md.content

        # One UI tick with a master and a slave message: scene posed, plots sampled, recorded.
        assert a.toggle_recording().ok
        wait_for(lambda: app.recorder.status().state == "recording", 10.0, "the record to start")
        z2 = [0.0, 0.0]
        m = MasterState(seq=1, t_send=time.time(), q=[0.1, -0.2], dq=z2, ddq=z2, tau_h=z2, tau_f=z2,
                        f_h=[1.0, 0.0], f_e_echo=[0.5, 0.0])
        s = SlaveState(seq=1, t_send=time.time(), q=[0.04, -0.1], f_e=[0.6, 0.0], q_ref=[0.05, -0.1], dq_hat=z2,
                       ddq_hat=z2, dq_fd=z2, u=z2, I_e=z2, Omega=z2)
        test_s.put(keys.master_state, encode(m))
        test_s.put(keys.slave_state, encode(s))

        def ticked() -> bool:
            app.tick(time.time())
            return app.master is not None and app.slave is not None

        wait_for(ticked, 3.0, "the page to receive both states")
        app.tick(time.time())
        assert len(app.pos_plots[0].buffer.ordered()[0]) >= 1
        assert app.pos_plots[1].buffer.ordered()[1][-1].tolist() == [-0.2, -0.1, -0.1]
        time.sleep(0.3)  # the recorder's writer drains every 20 ms
        assert a.toggle_recording().ok
        wait_for(lambda: app.recorder.status().state == "saved", 10.0, "the record to be saved")
        status = app.recorder.status()
        assert status.path is not None and status.path.parent == tmp_path.resolve() and str(status.path) in status.text
        app.status(time.time())
        assert str(status.path) in app.rec_md.content  # the page says where the file went
        rec = read_record(status.path)
        assert rec.finalized and rec.meta("teleop", "source") == "teleop web"
        assert [m.sequence for m in rec.messages["/master/state"]] == [1]
        assert rec.structs("/slave/state")[0].q_ref == [0.05, -0.1]
        assert bus.master_counter.total == 1 and bus.slave_counter.total == 1
    finally:
        bus.close()
        proxy.undeclare()
        seen.undeclare()
        server.stop()


# --- the whole page in a headless Chromium ------------------------------------------------------


# Finds the gizmo's translation arrows, as viser's own e2e tests do: the arrows' hit targets are
# invisible CylinderGeometry meshes under the transform-controls node. For each: its screen point
# and its direction in the parent (/master) frame, plus pixels per 0.1 m along that frame's x.
JS_GIZMO = """
(name) => {
  const m = window.__viserMutable, root = m.nodeRefFromName[name];
  if (!root || !m.camera || !m.canvas) return null;
  root.updateWorldMatrix(true, true);
  const V = root.position.constructor, parent = root.parent;
  const rect = m.canvas.getBoundingClientRect();
  const toScreen = (w) => { const n = w.clone().project(m.camera);
    return [rect.left + (n.x * 0.5 + 0.5) * rect.width, rect.top + (-n.y * 0.5 + 0.5) * rect.height]; };
  const c = new V(); root.getWorldPosition(c);
  const cLocal = parent.worldToLocal(c.clone());
  const handles = [];
  root.traverse((o) => {
    if (o.isMesh && o.geometry && o.geometry.type === 'CylinderGeometry') {
      const w = new V(); o.getWorldPosition(w);
      const d = parent.worldToLocal(w.clone()).sub(cLocal);
      handles.push({screen: toScreen(w), local: d.toArray()});
    }
  });
  const xStep = toScreen(parent.localToWorld(cLocal.clone().add(new V(0.1, 0, 0))));
  const cs = toScreen(c);
  return {centre: cs, local: cLocal.toArray(), perTenthX: [xStep[0] - cs[0], xStep[1] - cs[1]], handles};
}
"""


def test_a_lockstep_page_sets_the_proxys_pace_and_says_when_the_clocks_differ(tmp_path: Path) -> None:
    """``--clock lockstep``: the Network folder sets a real lockstep proxy's pace; the status names it,
    and a page started for the other clock says so."""
    ep, keys = f"tcp/127.0.0.1:{free_port()}", Keys("pacetest")
    proxy = procs.start(tmp_path, "netem", "-l", ep, "--clock", "lockstep", "--prefix", keys.prefix)
    session = zenoh.open(zconf("-e", ep))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    bus = Bus(session, keys, 2, query_timeout=2.0)
    try:
        app = WebApp(server, bus, load("paper-2dof-sine"), record_dir=tmp_path, lighting="simple", clock="lockstep")
        a = app.actions
        wait_for(lambda: a.netem_settings()[0] is not None, 60.0, "the proxy to answer")
        assert float(app.net_pace.value) == 1.0  # the control is there, at real time
        ok = a.set_pace(2.0)
        assert ok.ok and "pace 2× real time" in ok.text, ok
        for bad in (-1.0, math.nan, 1000.0):
            refused = a.set_pace(bad)
            assert not refused.ok and "nothing sent" in refused.text, refused
        assert json.loads(next(iter(session.get(keys.netem_config, timeout=2.0))).ok.payload.to_string())["pace"] == 2.0
        wait_for(lambda: (bus.stats("netem") or (0, {}))[1].get("clock", {}).get("pace") == 2.0, 5.0, "the stats")
        app.status(time.time())
        assert "**Clock:** lockstep: step 0" in app.status_md.content and "paced at 2×" in app.status_md.content
        assert "started for" not in app.status_md.content
        other = status_markdown(bus, None, None, -math.inf, -math.inf, clock="realtime")
        assert "**the page was started for the realtime clock (--clock realtime), the proxy runs lockstep**" in other
    finally:
        bus.close()
        server.stop()
        session.close()
        procs.stop(proxy)



def test_browser_drag_moves_master_and_slave(tmp_path: Path, artifacts: Path) -> None:
    """Drag the gizmo in a real Chromium: the master moves, the slave follows T later."""
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    keys = Keys("teleop")
    stack = WebStack(tmp_path)
    session = zenoh.open(zconf("-e", stack.endpoint))
    seen = Collector(session, keys.master_state, keys.slave_state, keys.operator_command)
    stats = live.StatsRecorder()
    stats_sub = session.declare_subscriber(keys.all_stats, stats)
    try:
        step(f"stack up at {stack.url}")
        wait_for(lambda: seen.items[keys.master_state] and seen.items[keys.slave_state], 120.0,
                 "master and slave states")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=FLAGS, headless=True)
            page = browser.new_page(viewport={"width": 1200, "height": 760})
            page.set_default_timeout(300_000)  # generous: the machine is shared
            step("browser launched")
            page.goto(stack.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')")
            # Both robots are in the scene, drawn as named nodes.
            page.wait_for_function(
                "() => { const n = window.__viserMutable && window.__viserMutable.nodeRefFromName;"
                " return n && n['/master/arm/j1'] && n['/slave/arm/j2'] && n['/slave/ghost/j1']"
                " && n['/master/gizmo'] && window.__viserMutable.camera; }")
            names = page.evaluate("() => Object.keys(window.__viserMutable.nodeRefFromName)")
            assert {"/master/arm/j2/link1", "/slave/arm/j2/link1", "/master/label", "/slave/label"} <= set(names)

            step("scene nodes found")
            def find_gizmo(timeout: float) -> tuple[dict, dict]:
                """The gizmo's screen geometry, once the view holds still, and its x arrow.

                The server frames the view for each browser's canvas once the browser reports it, so
                the camera moves shortly after the page loads: geometry read before that move is
                stale (a press there once landed on the y arrow and dragged y). So: two reads 0.5 s
                apart that agree within half a pixel. The x arrow is the handle furthest along local x.
                """
                last: list[dict] = []
                reads = [0]

                def settled() -> dict | None:
                    reads[0] += 1
                    g = page.evaluate(JS_GIZMO, "/master/gizmo")
                    if not g or not g["handles"]:
                        return None
                    points = np.array([g["centre"]] + [h["screen"] for h in g["handles"]])
                    still = bool(last) and last[-1]["points"].shape == points.shape and \
                        float(np.max(np.abs(last[-1]["points"] - points))) < 0.5
                    last[:] = [{"points": points}]
                    return g if still else None

                found = wait_for(settled, timeout, "the gizmo's arrows, in a view that holds still", step=0.5)
                step(f"gizmo found, the view still after {reads[0]} reads: centre {found['centre']}")
                return found, max(found["handles"], key=lambda h: abs(h["local"][0]))

            gizmo, x_arrow = find_gizmo(120.0)
            t_drag = time.time()
            q_rest = latest_master(seen, keys).q
            # The slave's own rest, and how far it wanders there: an impedance-controlled slave answers
            # its force sensor's noise (0.02 N in this scenario) and drifts ~5 mrad RMS, up to ~12 mrad,
            # with the master dead still (seen in process too). One sample of it is no rest: an onset
            # judged from one once came 40 ms BEFORE the master's. So: the mean over the last second,
            # and a threshold above the wander seen in it.
            rest = [slave_state_decoder(2).decode(p) for t, p in seen.items[keys.slave_state] if t >= t_drag - 1.0]
            rest_q = np.array([m.q for m in rest]) if rest else np.array([q_rest])
            q_rest_slave = rest_q.mean(axis=0)
            wander = float(np.max(np.abs(rest_q - q_rest_slave)))
            q_rest_ref = np.asarray(rest[-1].q_ref) if rest else np.asarray(q_rest)
            # Drag the x arrow by -0.1 m (in the master's base frame): the screen vector of a
            # 0.1 m step along x, reversed. A real mouse gesture: press, 8 moves, release.
            decode_cmd = operator_command_decoder(2).decode

            def couplings() -> list:
                cmds = (decode_cmd(p) for _, p in seen.items[keys.operator_command])
                return [c for c in cmds if c.kind == "coupling"]

            # A person whose drag did not take drags again: on a host slowed several times (2-core, a
            # 10M-step Python loop 2-3 s) one gesture once produced no command in 120 s, the page's
            # pointer handling having missed the press. Up to three gestures, from fresh handle positions.
            for attempt in range(3):
                hx, hy = x_arrow["screen"]
                dx, dy = gizmo["perTenthX"]
                page.mouse.move(hx, hy)
                page.mouse.down()
                page.mouse.move(hx - dx, hy - dy, steps=8)
                page.mouse.up()
                step(f"dragged (gesture {attempt + 1})")
                try:
                    coupling = wait_for(couplings, 40.0, "a coupling command from the page", step=0.2)
                    break
                except AssertionError:
                    if attempt == 2:
                        raise
                    gizmo, x_arrow = find_gizmo(60.0)
            target = coupling[-1].target
            ee0 = gizmo["local"]
            assert target[0] < ee0[0] - 0.03, f"the drag should pull x down from {ee0}, got {target}"
            # Over Zenoh: the master moves, and the slave makes the same move about T later.
            t_m = wait_for(lambda: onset(seen.items[keys.master_state], master_state_decoder(2).decode,
                                         "q", q_rest, t_drag), 60.0, "the master to move", step=0.2)
            # The slave's reference is the delayed master (no noise): it must move T after the master.
            t_r = wait_for(lambda: onset(seen.items[keys.slave_state], slave_state_decoder(2).decode,
                                         "q_ref", q_rest_ref, t_drag), 60.0, "the slave's reference to move", step=0.2)
            # And the slave itself, by more than its wander at rest.
            t_s = wait_for(lambda: onset(seen.items[keys.slave_state], slave_state_decoder(2).decode,
                                         "q", q_rest_slave, t_drag, threshold=0.02 + wander), 60.0,
                           "the slave to follow", step=0.2)
            # The slave's own lag: the shift that best lays its path over the master's. Not from two
            # threshold crossings: the master ramps slowly (0.005 -> 0.02 rad took 0.8 s once) and the
            # slave sits off its rest by its wander, so a crossing could come 0.1 s "after" the master.
            # Each from its own rest (the slave sits up to its wander off the master's: 6.6 mrad once,
            # which pulled a fit on absolute positions to 0.165 s), over 3 s of the master's motion.
            t_end = t_m + 3.0
            # Send times are the lockstep clock's (simulated): the windows are on that clock too.
            wait_for(lambda: slave_state_decoder(2).decode(seen.items[keys.slave_state][-1][1]).t_send > t_end + 2.0,
                     120.0, "the slave's path", step=0.2)
            lag, residual = follow_lag(seen, keys, t_m - 0.2, t_end, q_rest, q_rest_slave)
            lag_ref = t_r - t_m
            trace = drag_trace(seen, keys, t_m - 1.0, t_s + 0.5, q_rest, q_rest_slave, artifacts / "web-drag.csv")
            trace += (f"\nslave's wander at rest {wander * 1e3:.1f} mrad; its reference moved {lag_ref:.3f} s after "
                      f"the master; its path lies {lag:.3f} s behind the master's (RMS {residual * 1e3:.1f} mrad); "
                      f"crossings: slave {t_s - t_m:.3f} s after the master")
            # Send times are the lockstep clock's simulated time, however slowly the host ran the steps:
            # exactly, each slave state used the master's of T = 250 steps before; and the reference's
            # move shows T after the master's (each crossing judged from its own rest: within 10 ms).
            slave_states = [slave_state_decoder(2).decode(p) for _, p in seen.items[keys.slave_state]]
            assert all(x.echo_seq == x.seq - 250 for x in slave_states if x.t_send >= t_m)
            assert 0.24 <= lag_ref <= 0.26, f"the slave's reference moved {lag_ref:.3f} s after " \
                f"the master\n{trace}"
            # The slave itself made the master's move: laid over the master's path T later, what is left
            # is a small part of the move (its wander at rest and its tracking lag). Neither a best-fit
            # shift nor two threshold crossings judge it: over a slow ramp of the master's both are
            # ill-conditioned (fresh clones saw a fit of 0.040 s and a crossing 0.181 s after the master).
            moved, residual_T = made_the_move(seen, keys, t_m - 0.2, t_end, q_rest, q_rest_slave, DELAY_S)
            print(f"the master moved {moved * 1e3:.1f} mrad RMS; T later the slave is {residual_T * 1e3:.1f} mrad off")
            assert residual_T < 0.3 * moved, f"the slave's path lies {residual_T * 1e3:.1f} mrad RMS off the " \
                f"master's T later, for a move of {moved * 1e3:.1f} mrad RMS\n{trace}"
            page.wait_for_function("() => document.body.innerText.includes('coupled to target')")

            step("master and slave moved")
            # Change the delay from the page; the proxy reports it. Clicks are forced: Playwright's
            # "stable" check waits for animation frames, which an idle viser page (rendering on
            # demand) in headless Chromium may not produce for a long time; the click itself is a
            # real mouse click at the button either way.
            # Each direction its own delay (T1 != T2), then both the same again.
            page.get_by_label("Delay master → slave (ms)").fill("120")
            page.get_by_label("Delay slave → master (ms)").fill("60")
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Apply network").click(force=True)
            wait_for(lambda: (netem_settings(session, keys)["delay_forward"],
                              netem_settings(session, keys)["delay_back"]) == pytest.approx((0.12, 0.06)), 120.0,
                     "the proxy to report 0.12 s master -> slave and 0.06 s back", step=0.3)
            page.wait_for_function("() => document.body.innerText.includes("
                                   "'netem now: delay 120 ms master → slave, 60 ms slave → master')")
            page.get_by_label("Delay slave → master (ms)").fill("120")
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Apply network").click(force=True)
            wait_for(lambda: netem_settings(session, keys)["delay_back"] == pytest.approx(0.12), 120.0,
                     "the proxy to report delay 0.12 s each way", step=0.3)
            page.wait_for_function("() => document.body.innerText.includes('netem now: delay 120 ms,')")
            # A refused value: a message in the page, and the proxy unchanged.
            page.get_by_label("Loss (%)").fill("150")
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Apply network").click(force=True)
            page.wait_for_function("() => document.body.innerText.includes('Refused')")
            assert netem_settings(session, keys)["loss"] == 0.0

            step("network settings checked")
            # The screenshot: let the software renderer finish its fade-in first (best effort).
            try:
                page.wait_for_function("() => ['', '1'].includes(window.__viserMutable.canvas.style.opacity)",
                                       timeout=60_000)
            except Exception:  # noqa: BLE001 - a slow machine still gets a screenshot
                print("canvas still fading in; screenshot taken anyway")
            page.screenshot(path=str(artifacts / "web.png"), timeout=120_000)
            browser.close()
        print(f"master moved {t_m - t_drag:.2f} s after the drag; slave {lag:.3f} s behind the master\n{trace}")
    finally:
        stats_sub.undeclare()
        seen.undeclare()
        session.close()
        stack.stop()


def latest_master(seen: Collector, keys: Keys) -> MasterState:
    return master_state_decoder(2).decode(seen.items[keys.master_state][-1][1])


def onset(items: list[tuple[float, bytes]], decode: Callable, field: str, q0, t_from: float,
          threshold: float = 0.02) -> float | None:
    """Send time of the first message after ``t_from`` whose ``field`` left ``q0`` by ``threshold``."""
    start = bisect.bisect_left(items, t_from, key=lambda item: item[0])
    for _, payload in items[start:]:
        msg = decode(payload)
        if np.max(np.abs(np.asarray(getattr(msg, field)) - np.asarray(q0))) > threshold:
            return msg.t_send
    return None


def made_the_move(seen: Collector, keys: Keys, t0: float, t1: float, q_rest, q_rest_slave,
                  delay: float) -> tuple[float, float]:
    """RMS of the master's displacement from its rest over [t0, t1], and RMS of the slave's
    displacement at t + delay minus the master's at t (send times, joints pooled)."""
    dm, ds = master_state_decoder(2).decode, slave_state_decoder(2).decode
    ms = sorted((dm(p) for _, p in seen.items[keys.master_state]), key=lambda x: x.t_send)
    ss = sorted((ds(p) for _, p in seen.items[keys.slave_state]), key=lambda x: x.t_send)
    tm, qm = np.array([x.t_send for x in ms]), np.array([x.q for x in ms], float) - np.asarray(q_rest)
    ts, qs = np.array([x.t_send for x in ss]), np.array([x.q for x in ss], float) - np.asarray(q_rest_slave)
    sel = (tm >= t0) & (tm <= t1)
    err = np.stack([np.interp(tm[sel] + delay, ts, qs[:, j]) - qm[sel, j] for j in range(qm.shape[1])])
    return float(np.sqrt(np.mean(qm[sel] ** 2))), float(np.sqrt(np.mean(err ** 2)))


def follow_lag(seen: Collector, keys: Keys, t0: float, t1: float, q_rest, q_rest_slave,
               max_lag: float = 2.0) -> tuple[float, float]:
    """The shift ``tau`` (s) minimising the RMS of the slave's displacement from its rest at t minus
    the master's from its rest at t - tau, over the master's motion [t0, t1] (send times), on a 5 ms
    grid up to ``max_lag``; returns (tau, that RMS)."""
    def series(key: str, decode: Callable, field: str) -> tuple[np.ndarray, np.ndarray]:
        msgs = sorted((decode(p) for _, p in seen.items[key]), key=lambda x: x.t_send)
        return np.array([x.t_send for x in msgs]), np.array([getattr(x, field) for x in msgs], dtype=float)

    tm, qm = series(keys.master_state, master_state_decoder(2).decode, "q")
    ts, qs = series(keys.slave_state, slave_state_decoder(2).decode, "q")
    qm, qs = qm - np.asarray(q_rest), qs - np.asarray(q_rest_slave)
    best = (math.nan, math.inf)
    for tau in np.arange(0.0, max_lag, 0.005):
        sel = (ts >= t0 + tau) & (ts <= t1 + tau)
        if sel.sum() < 100:
            continue
        err = np.stack([qs[sel, j] - np.interp(ts[sel] - tau, tm, qm[:, j]) for j in range(qm.shape[1])])
        rms = float(np.sqrt(np.mean(err ** 2)))
        if rms < best[1]:
            best = (float(tau), rms)
    return best


def drag_trace(seen: Collector, keys: Keys, t0: float, t1: float, q_rest, q_rest_slave, out: Path) -> str:
    """Both robots' motion around the drag, as a CSV artifact and a few lines of summary.

    For each stream: the first message (by send time, from ``t0``) whose position left its rest by
    0.005, 0.01 and 0.02 rad; for the slave, also what master send time it was following (its echo)
    and whether it was holding, so an onset that does not come from the master can be told apart.
    """
    rows, lines = [], []
    dm, ds = master_state_decoder(2).decode, slave_state_decoder(2).decode
    for _, payload in seen.items[keys.master_state]:
        m = dm(payload)
        if t0 <= m.t_send <= t1:
            rows.append((m.t_send, "master", *m.q, math.nan, math.nan, 0, math.nan))
    for _, payload in seen.items[keys.slave_state]:
        m = ds(payload)
        if t0 <= m.t_send <= t1:
            rows.append((m.t_send, "slave", *m.q, *m.q_ref, int(m.hold), m.echo_t_send))
    rows.sort()
    with out.open("w") as f:
        f.write("t_send,stream,q1,q2,q_ref1,q_ref2,hold,echo_t_send\n")
        f.writelines(",".join(str(v) for v in r) + "\n" for r in rows)
    for stream, rest in (("master", q_rest), ("slave", q_rest_slave)):
        sel = [r for r in rows if r[1] == stream]
        for thr in (0.005, 0.01, 0.02):
            hit = next((r for r in sel if max(abs(r[2] - rest[0]), abs(r[3] - rest[1])) > thr), None)
            if hit is None:
                lines.append(f"{stream}: never left rest by {thr}")
                continue
            extra = (f", following master sent {hit[7] - t0:.3f}, hold {hit[6]}, q_ref {hit[4]:.4f} {hit[5]:.4f}"
                     if stream == "slave" else "")
            lines.append(f"{stream}: left rest by {thr} at {hit[0] - t0:.3f} s (q {hit[2]:.4f} {hit[3]:.4f}{extra})")
    holds = sum(r[6] for r in rows if r[1] == "slave")
    lines.append(f"rest master {np.round(q_rest, 4)}, slave {np.round(q_rest_slave, 4)}; slave holding in {holds} "
                 f"states; times from {t0:.3f} (1 s before the drag); trace in {out}")
    return "\n".join(lines)


# --- the record button: an MCAP record like teleop record's -------------------------------------


def test_record_button_writes_a_complete_mcap(tmp_path: Path) -> None:
    """The page's record button, clicked over viser's websocket, records the real services' streams.

    The file is read with the ``mcap`` library itself: channels with JSON Schemas, the metadata
    ``teleop record`` writes, no sequence gaps at 1 kHz that the recorder caused, chunks on disk
    within a second while it records (crash safety), and the page shows where the file went.
    """
    from mcap.reader import make_reader

    from tests.harness.viser_client import ViserClient

    stack = WebStack(tmp_path)
    client = None
    try:
        keys = Keys("teleop")
        with zenoh.open(zconf("-e", stack.endpoint)) as z:
            seen = Collector(z, keys.master_state, keys.slave_state, keys.link_master_state, keys.link_slave_state)
            wait_for(lambda: all(seen.items.values()), 240.0, "the four state streams")
            seen.undeclare()
        step(f"stack up at {stack.url}")
        client = ViserClient(stack.url)
        button = client.wait_for("Start recording", "GuiButtonMessage")
        client.click(button)
        wait_for(lambda: client.props(button)["label"] == "Stop recording", 30.0, "the button to read Stop")
        line = wait_for(lambda: next((c for c in client.markdown() if c.startswith("Record: recording to `")), None),
                        30.0, "the page to say where it records")
        path = Path(re.search(r"`([^`]+\.mcap)`", line).group(1))
        assert path.parent == (tmp_path / "rec").resolve()
        # Recording until the file holds more than the 1000 steps judged below, however fast this host
        # steps the lockstep stack (a fixed wait would judge the host's speed).
        end = time.monotonic() + 240.0
        while True:
            time.sleep(1.0)
            # Crash safety: what is on disk now, unfinished, reads up to the last second.
            t_read = time.time()
            partial = read_record(path, topics=["/master/state"])
            if len(partial.messages.get("/master/state", [])) > 1100 or time.monotonic() > end:
                break
        assert not partial.finalized
        lag = t_read - partial.messages["/master/state"][-1].publish_time * 1e-9
        # Flushed about once a second; 10 s only fails a recorder that does not flush (on any host).
        assert lag < 10.0, f"the file on disk ends {lag:.2f} s before now (chunks not flushed)"
        client.click(button)
        line = wait_for(lambda: next((c for c in client.markdown() if c.startswith("Record: saved `")), None),
                        30.0, "the page to say the record is saved")
        assert str(path) in line and client.props(button)["label"] == "Start recording"
    finally:
        if client is not None:
            client.close()
        stack.stop()

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finalized: summary and footer written at the stop
        channels = {c.topic: c for c in summary.channels.values()}
        for topic in ("/master/state", "/slave/state", "/link/master/state", "/link/slave/state"):
            schema = summary.schemas[channels[topic].schema_id]
            assert channels[topic].message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["title"] in ("teleop.MasterState", "teleop.SlaveState")
        assert {"/master/stats", "/slave/stats", "/netem/stats", "/record/stats", "/alive"} <= set(channels)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        seqs: dict[str, list[int]] = {t: [] for t in ("/master/state", "/slave/state", "/link/master/state",
                                                      "/link/slave/state")}
        for _, channel, message in reader.iter_messages(topics=[*seqs]):
            seqs[channel.topic].append(message.sequence)
    assert {"teleop", "versions", "hosts", "scenario", "parameters", "controller", "channel",
            "record_stats"} <= set(meta)
    teleop = meta["teleop"]
    assert teleop["kind"] == "live" and teleop["source"] == "teleop web" and teleop["prefix"] == "teleop"
    assert json.loads(meta["channel"]["delay_s"]) == 0.25 and meta["scenario"]["name"] == "web-test"
    assert meta["versions"]["mcap"] and meta["hosts"]["web"] == socket.gethostname()
    stats = json.loads(meta["record_stats"]["overflow"]), json.loads(meta["record_stats"]["undecodable"])
    assert stats == (0, 0)
    # On the lockstep clock every state is published BLOCK: from the click on, every step is there once.
    for topic, seq in seqs.items():
        assert len(seq) > 1000 and seq == list(range(seq[0], seq[0] + len(seq))), (topic, len(seq))

