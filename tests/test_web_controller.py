"""Switching the control law at run time: the sites, the services over Zenoh, and the page.

The fast tests drive :meth:`SlaveSite.configure` / :meth:`MasterSite.configure` and the page's
formatting directly. The slow ones run real processes on a fresh loopback port (router, netem at
0.25 s, slave, master; and ``teleop web`` for the page), send ``{"controller": ...}`` over the
config keys or from the page's dropdown through viser's websocket, and read back what each service
reports it runs from its stats (``info.controller``). The services run on the lockstep clock, so the
tracking after a switch is the run's, not the host's.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleop_lab.shared.blocks.ismc import IsmcMaster, IsmcSlave
from teleop_lab.shared.blocks.pd_controller import PDMaster, PDSlave
from teleop_lab.shared.blocks.plant import PlantState
from teleop_lab.shared.codec import peek_header
from teleop_lab.shared.factory import with_controller
from teleop_lab.shared.scenario import load
from teleop_lab.shared.sites import MasterSite, SlaveSite
from teleop_lab.shared.transport import live_metrics as live
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.web.status import controller_text, running
from tests.harness.net import free_port, wait_for
from tests.harness.stack import DELAY, K, Stack
from tests.harness.web import Collector, WebStack, netem_settings, step, zconf
from tests.harness.web import wait_for as wait_for_what


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Callable[..., Stack]]:
    made: list[Stack] = []

    def make() -> Stack:
        made.append(Stack(tmp_path))
        return made[-1].boot()

    try:
        yield make
    finally:
        for s in made:
            s.close()

# --- fast: the sites' configure ---------------------------------------------------------------


@pytest.fixture(scope="module")
def scenario():  # noqa: ANN201 - a Scenario
    return load("paper-2dof-sine")


def _run(site, ticks: int = 50) -> None:  # noqa: ANN001 - a MasterSite or SlaveSite
    for k in range(ticks):
        site.step(k * site.scenario.dt)


def test_slave_configure_controller_restarts_with_the_new_law(scenario) -> None:  # noqa: ANN001
    site = SlaveSite(scenario)
    site.seq = 1000
    _run(site)
    site.x = PlantState(site.x.q + 0.3, site.x.dq + 1.0, site.x.ddq)  # somewhere, moving
    fresh = site.configure(0.05, json.dumps({"controller": "pd", "observer": "finite-difference"}))
    assert fresh is not site and isinstance(fresh.controller, PDSlave)
    assert fresh.scenario.controller == "pd" and fresh.scenario.observer.kind == "finite-difference"
    assert fresh.seq == site.seq  # the stream's numbering goes on (the master's freshness check)
    assert fresh.hold and fresh._ref is None  # from rest: holds until the master's next message
    rest = SlaveSite(scenario).x
    assert np.allclose(fresh.x.q, rest.q) and not fresh.x.dq.any() and fresh.counters.accepted == 0
    back = fresh.configure(0.06, b'{"controller": "ismc"}')
    assert isinstance(back.controller, IsmcSlave) and back.scenario.observer.kind == "finite-difference"
    # A wall change made before a switch is kept across it (the merged scenario is the new site's).
    walled = back.configure(0.07, b'{"wall": {"position": 0.31}}')
    assert walled is back and walled.configure(0.08, b'{"controller": "tdpa"}').scenario.wall.position == 0.31


@pytest.mark.parametrize("payload, names", [
    (b'{"controller": "kalman"}', "controller = 'kalman'"),
    (b'{"controller": 5}', "controller = 5"),
    (b'{"controller": ["pd"]}', "controller = ['pd']"),
    (b'{"controller": "pd", "reset": "yes"}', "config.reset"),
    (b'{"observer": "finite-difference", "controller": "PD"}', "controller = 'PD'"),
    (b'{"controler": "pd"}', "config.controler"),
    (b"[" * 100_000, "nested too deeply"),
])
def test_slave_configure_refuses_a_bad_controller(scenario, payload: bytes, names: str) -> None:  # noqa: ANN001
    site = SlaveSite(scenario)
    before = (site.scenario, site.controller, site.estimator)
    with pytest.raises(ValueError, match=names.replace("[", r"\[").replace("]", r"\]")):
        site.configure(0.0, payload)
    assert (site.scenario, site.controller, site.estimator) == before  # nothing changed, not even the observer


def test_master_configure_controller_and_reset(scenario) -> None:  # noqa: ANN001
    site = MasterSite(scenario)
    site.seq = 5000
    _run(site)
    site.x = PlantState(site.x.q + 0.3, site.x.dq + 1.0, site.x.ddq)
    assert site.configure(0.05, b"{}") is site  # nothing to do: the same site
    fresh = site.configure(0.05, b'{"controller": "pd"}')
    assert isinstance(fresh.controller, PDMaster) and fresh.scenario.controller == "pd" and fresh.seq == site.seq
    assert np.allclose(fresh.x.q, MasterSite(scenario).x.q) and not fresh.x.dq.any()  # from rest
    # A reset after a switch keeps the new law (the site's scenario, not the one it started with).
    again = fresh.configure(0.06, b'{"reset": true}')
    assert again is not fresh and isinstance(again.controller, PDMaster)
    assert isinstance(again.configure(0.07, b'{"controller": "ismc"}').controller, IsmcMaster)
    for bad, names in ((b'{"controller": "kalman"}', "controller = 'kalman'"), (b'{"reset": 1}', "config.reset"),
                       (b'{"observer": "finite-difference"}', "config.observer"), (b"[]", "JSON object")):
        with pytest.raises(ValueError, match=names):
            site.configure(0.0, bad)
    assert isinstance(site.controller, IsmcMaster) and site.scenario.controller == "ismc"


def test_with_controller_checks_what_the_laws_need(scenario) -> None:  # noqa: ANN001
    assert with_controller(scenario, "wave", 2).controller == "wave"
    scaled = load("paper-2dof-sine", {"slave.K_p": 2.0})
    assert with_controller(scaled, "ismc-fd", 2).controller == "ismc-fd"  # ISMC scales by K_p (eq. 8)
    with pytest.raises(ValueError, match="slave.K_p = 2.0: controller 'pd' needs K_p = I"):
        with_controller(scaled, "pd", 2)
    with pytest.raises(ValueError, match="slave.K_p"):  # a site refuses it the same way, before a teardown
        SlaveSite(scaled).configure(0.0, b'{"controller": "pd"}')


class _StatsBus:
    """Just the part of :class:`web.bus.Bus` that :func:`web.status.running` reads."""

    def __init__(self, stats: dict[str, tuple[float, dict]]) -> None:
        self._stats = stats

    def stats(self, service: str) -> tuple[float, dict] | None:
        return self._stats.get(service)


def test_page_shows_what_each_site_reports() -> None:
    now = 1000.0
    both = _StatsBus({"master": (now, {"info": {"controller": "pd"}}), "slave": (now, {"info": {"controller": "pd"}})})
    assert running(both, now) == {"master": "pd", "slave": "pd"}
    assert controller_text(running(both, now)) == "master **pd** · slave **pd**"
    split = _StatsBus({"master": (now, {"info": {"controller": "pd"}}),
                       "slave": (now, {"info": {"controller": "ismc"}})})
    assert "MISMATCH" in controller_text(running(split, now))
    # Stale stats, an old service without "info", or none at all: unknown, not a guess.
    old = _StatsBus({"master": (now - 10.0, {"info": {"controller": "pd"}}), "slave": (now, {"counters": {}})})
    assert running(old, now) == {"master": None, "slave": None}
    assert controller_text(running(old, now)) == "master **?** · slave **?**"


def test_page_labels_follow_the_sites_reports(web_sessions, tmp_path: Path) -> None:  # noqa: ANN001
    """In process on a real bus: the labels and the Run folder show what each site's stats say, a
    mismatch called out; the Apply button's action sends to both sites, a refused kind sends nothing."""
    import viser

    from teleop_lab.web.app import WebApp
    from teleop_lab.web.bus import Bus

    page_s, test_s = web_sessions
    keys = Keys("ctrltest")
    configs = Collector(test_s, keys.master_config, keys.slave_config, keys.operator_command)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    bus = Bus(page_s, keys, 2, query_timeout=0.5)
    try:
        app = WebApp(server, bus, load("paper-2dof-sine"), record_dir=tmp_path)
        time.sleep(0.3)

        def report(master: str, slave: str) -> None:
            for site, kind in (("master", master), ("slave", slave)):
                test_s.put(keys.stats(site), json.dumps({"loop": {}, "drops": {}, "counters": {},
                                                         "info": {"controller": kind}}))
            wait_for_what(lambda: running(bus) == {"master": master, "slave": slave}, 5.0, "the stats")
            app.status(time.time())

        report("pd", "ismc")
        assert app.master_label.text.endswith("· pd") and "MISMATCH" in app.controller_md.content
        assert "MISMATCH" in app.status_md.content
        report("pd", "pd")
        assert "MISMATCH" not in app.controller_md.content and app.controller_md.content.endswith("slave **pd**")
        assert app.master_label.text == "MASTER · your side · pd"
        assert app.slave_label.text.startswith("SLAVE")  # no slave state yet: "no data", not a law

        resets = app.actions.resets
        assert not app.actions.set_controller("kalman").ok
        assert app.actions.set_controller("wave").ok and app.actions.resets == resets + 1  # plots clear
        wait_for_what(lambda: all(configs.items[k] for k in (keys.master_config, keys.slave_config)), 3.0,
                          "the configs")
        time.sleep(0.3)
        assert [json.loads(p) for _, p in configs.items[keys.master_config]] == [{"controller": "wave"}]
        assert [json.loads(p) for _, p in configs.items[keys.slave_config]] == [{"controller": "wave"}]
        assert len(configs.items[keys.operator_command]) == 1  # the operator off, as a reset does
    finally:
        bus.close()
        configs.undeclare()
        server.stop()


# --- slow: the services over Zenoh ------------------------------------------------------------


def reported(s: Stack, site: str) -> str | None:
    """The controller ``site`` reported in its newest stats."""
    ws = s.stats.get(site)
    return ws[-1].get("info", {}).get("controller") if ws else None


def newest(s: Stack, site: str) -> dict:
    ws = s.stats.get(site)
    assert ws, f"no stats from {site}"
    return ws[-1]


def switch(s: Stack, payload: dict) -> float:
    """Put ``payload`` on both sites' config keys, as the page does; returns the wall time."""
    text = json.dumps(payload)
    s.session.put(K.master_config, text)
    s.session.put(K.slave_config, text)
    return time.time()


def tracks_after(s: Stack, k_switch: int, seconds: float) -> dict:
    """The slave's tracking over ``seconds`` of simulated time from when the restarted master's
    stream reaches it (``T`` after step ``k_switch``); :func:`live.tracking` skips its first second.

    The restarted slave takes what is in flight at once (the old master's last ``T`` of messages);
    the fresh master's, from rest, arrive ``T`` after the switch.
    """
    k_from = k_switch + round(DELAY / 1e-3)
    assert s.wait_steps(k_from + round(seconds / 1e-3) - len(s.slave_seq))
    series = live.slave_series([(0.0, p) for p in s.slave_seq.messages()[k_from:]])
    assert not series["hold"][-100:].any(), "the slave holds after the switch"
    return live.tracking(series)


def test_services_switch_controller_and_refuse_a_bad_one(stack: Callable[..., Stack]) -> None:
    s = stack()
    assert wait_for(lambda: reported(s, "master") == "ismc" and reported(s, "slave") == "ismc", 10), \
        "the services do not report their controller"
    # The same law before any switch: the yardstick for "tracks again" after switching back.
    assert s.wait_steps(3000)
    before = live.tracking(live.slave_series([(0.0, p) for p in s.slave_seq.messages()]))
    seq_before = peek_header(s.slave_stream.payloads[-1][1]).seq
    lines = [f"ismc before any switch: tracking nrmse {before['tracking_nrmse']:.4f}, max error "
             f"{before['tracking_max_error']:.4f} rad"]

    # ismc -> pd: both restart from rest with the new law, report it, and the slave tracks again.
    t_pd, k_pd = switch(s, {"controller": "pd"}), len(s.slave_seq)
    assert wait_for(lambda: reported(s, "master") == "pd" and reported(s, "slave") == "pd", 15), \
        f"reported after the switch: master {reported(s, 'master')}, slave {reported(s, 'slave')}"
    pd_track = tracks_after(s, k_pd, 4.0)
    seq_after = peek_header(s.slave_stream.since(t_pd)[0][1]).seq
    assert seq_after > seq_before  # the restarted slave numbers on: receivers keep "newest wins"
    assert newest(s, "master")["counters"]["resets"] == 1 and newest(s, "slave")["counters"]["resets"] == 1
    lines.append(f"pd: tracking nrmse "
                 f"{pd_track['tracking_nrmse']:.4f}, max error {pd_track['tracking_max_error']:.4f} rad "
                 f"({pd_track['samples']:.0f} samples)")

    # A bad kind: refused by both, counted as a config drop, logged (rate-limited), nothing changed.
    drops0 = {n: newest(s, n)["drops"].get("config", 0) for n in ("master", "slave")}
    configs0 = {n: newest(s, n)["counters"]["configs"] for n in ("master", "slave")}
    switch(s, {"controller": "kalman"})
    assert wait_for(lambda: all(newest(s, n)["drops"].get("config", 0) == drops0[n] + 1
                                for n in ("master", "slave")), 10), "the bad controller was not counted"
    time.sleep(1.0)
    for n in ("master", "slave"):
        st = newest(s, n)
        assert st["info"]["controller"] == "pd", (n, st["info"])
        assert (st["counters"]["resets"], st["counters"]["configs"]) == (1, configs0[n]), (n, st["counters"])
        assert any("controller = 'kalman'" in line for line in s.log_lines(n)), f"{n} did not log the refusal"

    # pd -> ismc: back to the paper's law, tracking as before.
    switch(s, {"controller": "ismc"})
    k_ismc = len(s.slave_seq)
    assert wait_for(lambda: reported(s, "master") == "ismc" and reported(s, "slave") == "ismc", 15)
    ismc_track = tracks_after(s, k_ismc, 4.0)
    lines.append(f"ismc: tracking nrmse "
                 f"{ismc_track['tracking_nrmse']:.4f}, max error {ismc_track['tracking_max_error']:.4f} rad")
    for n in ("master", "slave"):
        assert s.procs[n].poll() is None, f"{n} died: {s.log_lines(n)[-5:]}"

    print("\n" + "\n".join(lines))
    # In process, paper-2dof-sine at T = 0.25 s: nrmse pd 0.17, ismc 0.007 (teleop experiment). Each
    # switch here restarts both sites from rest into a sine already under way (at whichever step the
    # switch landed), so the bounds say "tracks", not "as in process".
    assert pd_track["tracking_nrmse"] < 0.4, lines[1]
    assert ismc_track["tracking_nrmse"] < max(3.0 * before["tracking_nrmse"], 0.05), "\n".join(lines)


# --- slow: the page's dropdown, over viser's websocket ----------------------------------------


def test_page_dropdowns_switch_both_sites_and_set_the_proxys_delay_profile(tmp_path: Path) -> None:
    """Pick ``pd`` in the page's Controller dropdown and Apply: both services report it, and so does
    the page; an unknown kind is refused in the page and nothing is sent. Then a delay profile
    through the Network folder: netem reports it and the page shows it; points the page cannot read
    and points netem refuses change nothing; *constant* ends it."""
    from tests.harness.viser_client import ViserClient

    keys = Keys("teleop")
    web = WebStack(tmp_path)
    client = None
    try:
        with zenoh.open(zconf("-e", web.endpoint)) as z:
            stats: dict[str, dict] = {}
            configs: list[tuple[str, bytes]] = []

            def on_stats(sample: zenoh.Sample) -> None:
                stats[str(sample.key_expr).split("/")[-2]] = json.loads(sample.payload.to_bytes())

            def seen(site: str) -> Callable[[zenoh.Sample], None]:
                return lambda sample: configs.append((site, sample.payload.to_bytes()))

            subs = [z.declare_subscriber(keys.all_stats, on_stats),
                    z.declare_subscriber(keys.master_config, seen("master")),
                    z.declare_subscriber(keys.slave_config, seen("slave"))]

            def law(n: str) -> str | None:
                return (stats.get(n) or {}).get("info", {}).get("controller")

            assert wait_for(lambda: law("master") == "ismc" and law("slave") == "ismc", 240), "services not up"
            step(f"stack up at {web.url}")
            client = ViserClient(web.url)
            dropdown = client.wait_for("Controller", "GuiDropdownMessage")
            apply = client.wait_for("Apply (resets the run)", "GuiButtonMessage")
            assert tuple(client.props(dropdown)["options"]) == ("ismc", "ismc-fd", "pd", "pf", "wave", "tdpa")

            def page_says(text: str) -> Callable[[], bool]:
                return lambda: any(text in md for md in client.markdown())

            assert wait_for(page_says("Running: master **ismc** · slave **ismc**"), 30)
            # The server applies a client's messages in order: the value, then the click that reads it.
            client.set_value(dropdown, "pd")
            t_click = time.monotonic()
            client.click(apply)
            assert wait_for(lambda: law("master") == "pd" and law("slave") == "pd", 30), \
                f"after Apply: master {law('master')}, slave {law('slave')}"
            took = time.monotonic() - t_click
            assert sorted(configs) == [("master", b'{"controller": "pd"}'), ("slave", b'{"controller": "pd"}')]
            # The page shows what the sites report (their stats), within a stats period and a status refresh.
            assert wait_for(page_says("Running: master **pd** · slave **pd**"), 30)
            assert wait_for(page_says("controller pd: master and slave restarted"), 10)

            # An unknown kind (a client can send any value): refused in the page, nothing sent.
            client.set_value(dropdown, "kalman")
            client.click(apply)
            assert wait_for(page_says("Refused:** controller = 'kalman': must be one of"), 10)
            time.sleep(2.5)  # two stats periods: nothing may have reached the sites
            assert len(configs) == 2 and law("master") == "pd" and law("slave") == "pd"
            assert all(stats[n]["drops"].get("config", 0) == 0 for n in ("master", "slave"))
            step(f"page switched both sites to pd; the services reported it {took:.2f} s after the click")

            kind = client.wait_for("Delay profile", "GuiDropdownMessage")
            points = client.wait_for("Profile points (s: ms)", "GuiTextMessage")
            apply_profile = client.wait_for("Apply profile", "GuiButtonMessage")
            assert tuple(client.props(kind)["options"]) == ("constant", "steps", "ramps", "sine")
            assert netem_settings(z, keys)["profile"] is None
            client.set_value(kind, "ramps")
            client.set_value(points, "0: 300, 2: 500")
            client.click(apply_profile)
            ramps = {"kind": "points", "points": [[0.0, 0.3], [2.0, 0.5]], "linear": True,
                     "directions": ["forward", "back"]}
            assert wait_for(lambda: netem_settings(z, keys)["profile"] == ramps, 30), netem_settings(z, keys)
            assert wait_for(page_says("ramps over 300–500 ms"), 10)
            client.set_value(points, "0: 300, 2")  # not t: ms: the page refuses, nothing is sent
            client.click(apply_profile)
            assert wait_for(page_says("profile point '2': must be 't: ms'"), 10)
            client.set_value(points, "2: 300, 0: 500")  # netem refuses: times must increase
            client.click(apply_profile)
            assert wait_for(page_says("must be later than the one before"), 10)
            assert netem_settings(z, keys)["profile"] == ramps
            client.set_value(kind, "sine")
            client.click(apply_profile)  # the page's initial sine: 50 ms at 0.2 Hz around the set delay
            assert wait_for(lambda: (netem_settings(z, keys)["profile"] or {}).get("kind") == "sine", 30)
            assert netem_settings(z, keys)["profile"]["amplitude"] == pytest.approx(0.05)
            client.set_value(kind, "constant")
            client.click(apply_profile)
            assert wait_for(lambda: netem_settings(z, keys)["profile"] is None, 30)
            step("page set, refused and ended a delay profile")
            for s in subs:
                s.undeclare()
    finally:
        if client is not None:
            client.close()
        web.stop()


def test_web_record_names_the_controller_the_sites_run(web_sessions, scenario, tmp_path: Path) -> None:  # noqa: ANN001
    """After a switch, the record button's metadata says what runs (pd), not the start-up scenario's law."""
    from mcap.reader import make_reader

    from teleop_lab.web.record import WebRecorder

    page, _ = web_sessions
    rec = WebRecorder(page, Keys("teleop"), tmp_path, scenario, running=lambda: "pd")
    ok, _text = rec.toggle()
    assert ok
    assert wait_for(lambda: rec.status().state == "recording", 10), rec.status()
    time.sleep(0.3)
    assert rec.toggle()[0]
    assert wait_for(lambda: rec.status().state == "saved", 10), rec.status()
    with open(rec.status().path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["controller"]["slave"] == "pd" and json.loads(meta["scenario"]["json"])["controller"] == "pd", meta
    assert scenario.controller == "ismc"  # the page's own scenario is left as it was
