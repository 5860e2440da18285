"""``teleop web``: the viser virtual human operator and live visualizer, over Zenoh only.

The page is one more participant on the bus: it reads the master's and the slave's state (and a
simulated slave's ground truth, for the plots), the services' stats and liveliness, and publishes
operator commands, master and slave settings and proxy settings. Threads: Zenoh buffers the 1 kHz
streams (no Python on its threads for them); one UI thread drains them at ``--rate`` Hz and updates
the scene, the plots and the status; viser's GUI callbacks only validate and publish
(:mod:`web.actions`).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import viser
import zenoh

from teleop_lab.shared.factory import CONTROLLERS, make_robot
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.robots import Robot
from teleop_lab.shared.scenario import Scenario, ScenarioError, load
from teleop_lab.shared.scenario_flags import PlainHelpFormatter
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import add_clock_argument, clock_from
from teleop_lab.shared.transport.zenoh_cli import (
    add_zenoh_arguments,
    config_from_args,
    install_stop_handlers,
    keys_from_args,
)
from teleop_lab.web import framing
from teleop_lab.web import scene as sc
from teleop_lab.web.actions import OBSERVERS, PRESETS, PROFILE_KINDS, Actions, Notice, Task
from teleop_lab.web.bus import Bus
from teleop_lab.web.export import plots_csv, readout, view_png
from teleop_lab.web.plots import LivePlot, PlotSpec
from teleop_lab.web.record import WebRecorder
from teleop_lab.web.replay import ReplayPanel
from teleop_lab.web.status import controller_text, delays, format_netem, network_label, running, status_markdown

INTRO = """\
**Bilateral teleoperation across a delayed network.**
**Blue: the master**, your side, a virtual haptic device.
**Orange: the slave**, the remote robot, which may touch a red wall.
Every message between them crosses the **netem proxy**, which delays it by *T* each way.

**To push:** drag an arrow of the gizmo at the blue arm's hand. A spring pulls the master
towards it; the slave follows *T* later. The grey **ghost** is where the delayed command tells
the slave to be. Arrows: green = your force; red = the slave's contact force on the wall;
purple = that force reflected back to you (it left the slave *T* ago).
"""

REPLAY_INTRO = """\
**Replay of a recorded run** (not live).
**Blue: the master**, **orange: the slave**, as they were recorded; the grey **ghost** is where
the delayed command told the slave to be. Arrows: green = the operator's force; red = the
slave's contact force on the wall; purple = that force reflected back to the master.

**To move in time:** the *Replay* folder below: drag the time slider, *Play/Pause*, *Speed*.
The plots restart at every seek. Nothing here drives the robots: the controls of a live run are
hidden while the record plays.
"""

HOW = """\
- **Input**: instead of the gizmo, a preset force on the master's hand: *sine* (the paper's
  Input 1), *random* band-limited with a seed (Input 2), *step*, or *off*. **Let go** = off.
- **Network**: the proxy's delay each way (master → slave, slave → master: the paper's T1, T2),
  jitter and loss (both directions). *Delay profile*: the delay in time instead of the set one,
  from the moment you apply it: *steps* or *ramps* through points `t: ms` (seconds from then,
  delay), or a *sine* of an amplitude around the set delay; *constant* ends it. A direction with
  a delay of its own (the two delays differ) keeps it. A refused value is shown here and changes
  nothing.
- **Slave**: the wall (position along its normal, stiffness) and the velocity estimator.
- **Run**: *Controller* picks the control law of both sites (*ismc*: the paper's; *ismc-fd*: the
  same fed by finite differences; *pd*, *pf* (force-reflecting PD), *wave*, *tdpa*: the classic
  delayed-teleoperation laws);
  *Apply* restarts both with it, as a reset does. The labels over the robots show the law each
  site reports it runs. *Reset* restarts master and slave at rest with the operator off. *Record*
  writes an MCAP record of every stream of the run, as `teleop record` does (its path is shown
  below the button; open it in Foxglove, `teleop report` or `teleop replay`).
- **Replay**: shown while `teleop replay` plays a record under this page's prefix: a time slider,
  play/pause and speed; the live-only controls are hidden meanwhile.
- Plots (right): the last 10 s. Position: master now, slave, master delayed (what the slave
  tracks, dash-dotted). Velocity: true, observer estimate, finite difference. Force: contact vs
  reflected. Above them: the tracking error and the delay each way, *Pause plots*, *Export
  plots (CSV)* and *Save view (PNG)* (the 3-D view as this browser shows it, labels included),
  each a download to this browser. *Download recording* (Run) sends the last record.
"""

MASTER_HEX, DELAYED_HEX, SLAVE_HEX = "#2d6edc", "#8a8a8a", "#eb781e"

# The labels' longest texts ("MASTER · your side · ismc-fd", "SLAVE · ismc-fd · HOLD (watchdog)"),
# and the size of one character and of a line at font_screen_scale 1.0 (measured in Chromium at
# 1.3: 8.1 px and 22 px; scaled and rounded up): the camera keeps that much room around each
# label's anchor. At 1.3 the two labels overlapped in the 500 px canvas a 1280x720 screen leaves
# between the panels (tests/test_web_view.py checks that they stand apart).
LABEL_CHARS = {"master": 28, "slave": 33}
LABEL_CHAR_PX, LABEL_HEIGHT_PX = 7.0, 20.0
# How long "Save view (PNG)" waits for the browser's render (software WebGL on a busy host is slow).
RENDER_TIMEOUT_S = 30.0
# The slave reports an applied or refused setting in its stats (once a second): wait this long.
CONFIRM_S = 5.0


class WebApp:
    """The page: scene, GUI and the UI thread, on a viser server and a :class:`Bus`.

    Args:
        server: The viser server.
        bus: The web UI's bus (open session).
        scenario: The scenario the services run (robots, wall, operator defaults).
        rate_hz: UI update rate.
        record_dir: Folder for recordings.
        lighting: ``studio`` (environment map and shadows) or ``simple`` (plain lights, no
            shadows: far cheaper for a browser without a GPU, e.g. headless Chromium in CI).
        clock: The clock the services run on (``realtime`` or ``lockstep``; None: whichever, e.g. a
            replay): on lockstep the Network folder also sets the proxy's pace, and the status says
            when the proxy runs another clock than the one given.
    """

    def __init__(self, server: viser.ViserServer, bus: Bus, scenario: Scenario, rate_hz: float = 30.0,
                 record_dir: Path = Path("recordings"), lighting: str = "studio", clock: str | None = None) -> None:
        self.server, self.bus, self.scenario, self.rate_hz = server, bus, scenario, rate_hz
        self.lighting, self.clock = lighting, clock
        base = Path(scenario.source).parent if scenario.source else None
        self.master_robot: Robot = make_robot(scenario.master.robot, "master", base)
        self.slave_robot: Robot = make_robot(scenario.slave.robot, "slave", base)
        self.n = self.master_robot.n
        size = max(sc.reach(self.master_robot), sc.reach(self.slave_robot))
        self.size = size
        self.task = Task(self.master_robot.task, self.master_robot.task_dim, size)
        self.recorder = WebRecorder(bus.session, bus.keys, record_dir, scenario,
                                    running=lambda: running(bus).get("slave"))
        self.actions = Actions(bus, self.task, scenario, self.recorder, self.n)
        self.master: MasterState | None = None
        self.slave: SlaveState | None = None
        self._t_master = self._t_slave = -math.inf
        self.truth: SlaveTruth | None = None
        self._t_truth = -math.inf
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="web-ui", daemon=True)
        self._last_notice: tuple[str, float] = ("", 0.0)
        self._wall_version = -1
        self._resets = 0
        self._jumps = 0
        self._replaying = False
        # A slave setting sent and not yet confirmed: (what, configs, refusals, sent at, client).
        self._pending: tuple[str, int, int, float, viser.ClientHandle | None] | None = None
        self.plots_paused = False
        self._plot_lock = threading.Lock()
        self._kinds: dict[str, str | None] = {}  # the law each site reports it runs (web.status.running)
        self._build_scene()
        self._build_gui()

    # --- scene ------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        s, R = self.server.scene, self.size
        s.set_up_direction("+z")
        s.world_axes.visible = False
        if self.lighting == "simple":
            # Software WebGL spends minutes on the environment map's prefiltering and shadow
            # passes when the machine is busy; plain lights keep the page responsive.
            s.configure_environment_map(None)
            s.configure_default_lights(enabled=True, cast_shadow=False)
            s.add_light_hemisphere("/light/sky", sky_color=(255, 255, 255), ground_color=(120, 120, 130),
                                   intensity=1.2)
        self.master_base = np.array([-1.45 * R, 0.0, 0.0])
        self.slave_base = np.array([1.05 * R, 0.0, 0.0])
        mid = (self.master_base + self.slave_base) / 2 + np.array([0.5 * R, 0.0, 0.0])
        self.ground = s.add_grid("/ground", width=8 * R, height=5 * R, cell_size=0.1 * R if R < 0.3 else 0.1,
                                 section_size=0.5 * R if R < 0.3 else 0.5, position=(mid[0], 0.2 * R, -0.05 * R),
                                 plane_color=(245, 245, 240), plane_opacity=0.6)
        s.add_frame("/master", show_axes=False, position=tuple(self.master_base))
        s.add_frame("/slave", show_axes=False, position=tuple(self.slave_base))
        self.master_view = sc.RobotView(self.server, self.master_robot, "/master/arm", sc.MASTER_COLOR, size=R)
        self.slave_view = sc.RobotView(self.server, self.slave_robot, "/slave/arm", sc.SLAVE_COLOR, size=R)
        self.ghost_view = sc.RobotView(self.server, self.slave_robot, "/slave/ghost", sc.GHOST_COLOR,
                                       opacity=0.3, size=R)
        q0m = np.asarray(self.scenario.master.robot.q0 or self.master_robot.q0, float)
        q0s = np.asarray(self.scenario.slave.robot.q0 or self.slave_robot.q0, float)
        self.master_view.update(q0m)
        self.slave_view.update(q0s)
        self.ghost_view.update(q0s)
        # Labels over the robots, joined by the network: where the delay is, and how big.
        top = 0.8 * R
        over = np.array([0.2 * R, 0.1 * R, top])
        self._label_offset = over
        self.master_label = s.add_label("/master/label", "MASTER · your side", position=tuple(over),
                                        anchor="bottom-center", font_screen_scale=1.0)
        self.slave_label = s.add_label("/slave/label", "SLAVE · remote robot", position=tuple(over),
                                       anchor="bottom-center", font_screen_scale=1.0)
        a = self.master_base + over + np.array([0.45 * R, 0.0, 0.0])
        b = self.slave_base + over - np.array([0.45 * R, 0.0, 0.0])
        s.add_line_segments("/network/line", np.array([[a, b]]), (130, 130, 130), thickness=0.01 * R)
        self.net_label = s.add_label("/network/label", network_label(delays(self.bus, None, None)),
                                     position=tuple((a + b) / 2 - np.array([0.0, 0.0, 0.03 * R])),
                                     anchor="top-center", font_screen_scale=1.0)
        # Forces. Arrow length: R per 5 N (R per 0.5 N m for the joint, drawn as a tangential force).
        scale = R / (0.5 if self.task.kind == "joint" else 5.0)
        self.f_h_arrow = sc.Arrow(self.server, "/master/f_h", sc.F_OPERATOR_COLOR, scale, R)
        self.f_reflected_arrow = sc.Arrow(self.server, "/master/f_reflected", sc.F_REFLECTED_COLOR, scale, R)
        self.f_e_arrow = sc.Arrow(self.server, "/slave/f_e", sc.F_CONTACT_COLOR, scale, R)
        self.spring = s.add_line_segments("/master/spring", np.zeros((1, 2, 3)), (30, 160, 70),
                                          thickness=0.006 * R, visible=False)
        ee = sc.task_point(self.master_robot, q0m)
        planar = self.task.kind != "cartesian"
        self.gizmo = s.add_transform_controls(
            "/master/gizmo", scale=0.45 * R, position=tuple(ee), disable_rotations=True,
            active_axes=(True, True, not planar), depth_test=False, line_width=3.0)
        self.gizmo.on_update(self._on_gizmo)
        self._wall_handle: viser.BoxHandle | None = None
        self._draw_wall()
        self._fov = 50.0 * math.pi / 180.0
        # Until a browser reports its canvas: framed for a 1280x720 screen's canvas between the
        # panels (about 500x720); then each browser gets its own (see _frame_client).
        position, look_at = self._framing(500, 720)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.fov = self._fov
        self._framed: dict[int, tuple[int, int]] = {}
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda client: self._framed.pop(client.client_id, None))

    def _keep_in_view(self) -> list[framing.Keep]:
        """What every view must show: both robots' workspaces, their labels, the wall."""
        R = self.size
        keep: list[framing.Keep] = []
        for base in (self.master_base, self.slave_base):
            for dx, dy, dz in ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, 0.3)):
                keep.append(framing.Keep(tuple(base + R * np.array([dx, dy, dz]))))
        for base, width in ((self.master_base, LABEL_CHARS["master"]), (self.slave_base, LABEL_CHARS["slave"])):
            # Labels are drawn at a fixed pixel size, anchored at their bottom centre.
            half = 0.5 * width * LABEL_CHAR_PX
            keep.append(framing.Keep(tuple(base + self._label_offset), left=half, right=half, up=LABEL_HEIGHT_PX))
        pos, q, dims = sc.wall_box(self.actions.wall, self.slave_robot, self.size)
        rot = _rotation(q)
        for corner in np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).T.reshape(-1, 3):
            keep.append(framing.Keep(tuple(self.slave_base + pos + rot @ (corner * np.asarray(dims)))))
        return keep

    def _framing(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        R = self.size
        return framing.frame(self._keep_in_view(), (0.0, -3.2 * R, 3.0 * R), self._fov, width, height)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.on_update(self._frame_client)

    def _frame_client(self, camera: viser.CameraHandle) -> None:
        """Frame the scene for this browser's canvas, once per canvas size.

        Only when the size changes (a first report, a resized window): a user who orbits or zooms
        keeps the view they chose.
        """
        size = (camera.image_width, camera.image_height)
        cid = camera.client.client_id
        if size[0] < 2 or size[1] < 2 or self._framed.get(cid) == size:
            return
        self._framed[cid] = size
        position, look_at = self._framing(*size)
        with camera.client.atomic():
            camera.fov = self._fov
            # Position first: viser's position setter moves the look-at point along with it.
            camera.position = tuple(position)
            camera.look_at = tuple(look_at)

    def _draw_wall(self) -> None:
        wall = self.actions.wall
        if self._wall_handle is not None:
            self._wall_handle.remove()
        pos, q, dims = sc.wall_box(wall, self.slave_robot, self.size)
        self._wall_handle = self.server.scene.add_box(
            "/slave/wall", color=sc.WALL_COLOR, dimensions=dims, position=tuple(pos), wxyz=tuple(q),
            opacity=0.35, cast_shadow=False, visible=wall.enabled)

    # --- GUI --------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        g, t = self.server.gui, self.task
        g.configure_theme(control_width="large", show_share_button=False, dark_mode=False,
                          brand_color=(45, 110, 220))
        g.main_panel.dock_left()
        g.main_panel.set_width(370)
        self.intro_md = g.add_markdown(INTRO)
        self.replay = ReplayPanel(self.server, self.bus)
        self.notice_md = g.add_markdown("*Last action: none yet.*")
        self.op_folder = g.add_folder("Operator input", expand_by_default=True)
        with self.op_folder:
            self.let_go = g.add_button("Let go (operator off)", color="gray")
            self.let_go.on_click(lambda e: self._show(self.actions.preset("off", 0.0, 0.5, 0), e.client))
            op = self.scenario.operator
            kind0 = op.kind if op.kind in PRESETS else "off"
            self.in_kind = g.add_dropdown("Input", PRESETS, initial_value=kind0)
            amp0 = np.broadcast_to(np.asarray(op.amplitude or (0.0,), float), (t.dim,))
            label = f"Amplitude ({t.force_unit})"
            if t.dim == 1:
                self.in_amp = g.add_number(label, float(amp0[0]), step=0.01)
            elif t.dim == 2:
                self.in_amp = g.add_vector2(label, tuple(float(x) for x in amp0), step=0.1)
            else:
                self.in_amp = g.add_vector3(label, tuple(float(x) for x in amp0[:3]), step=0.1)
            self.in_freq = g.add_number("Frequency (Hz)", float(op.frequency_hz), step=0.05)
            self.in_seed = g.add_number("Seed", int(op.seed), step=1)
            apply_in = g.add_button("Apply input")
            apply_in.on_click(lambda e: self._show(self.actions.preset(
                self.in_kind.value, self.in_amp.value, float(self.in_freq.value), float(self.in_seed.value)),
                e.client))
        self.net_folder = g.add_folder("Network (netem proxy)", expand_by_default=True)
        with self.net_folder:
            ch = self.scenario.channel
            # Each direction's own delay (the paper's T1, T2); equal values are sent as one "delay".
            self.net_delay = g.add_number("Delay master → slave (ms)", round(ch.forward * 1e3, 3), step=10.0)
            self.net_delay_back = g.add_number("Delay slave → master (ms)", round(ch.back * 1e3, 3), step=10.0)
            self.net_jitter = g.add_number("Jitter (ms)", round(ch.jitter * 1e3, 3), step=1.0)
            self.net_loss = g.add_number("Loss (%)", round(ch.loss * 100, 3), step=1.0)
            apply_net = g.add_button("Apply network")
            apply_net.on_click(lambda e: self._show(self.actions.netem(
                float(self.net_delay.value), float(self.net_jitter.value), float(self.net_loss.value),
                float(self.net_delay_back.value)), e.client))
            prof = ch.profile
            self.net_profile = g.add_dropdown("Delay profile", PROFILE_KINDS, initial_value=prof.kind
                                              if prof.kind in PROFILE_KINDS else "constant")
            self.net_points = g.add_text("Profile points (s: ms)", ", ".join(
                f"{t:g}: {T * 1e3:g}" for t, T in prof.points) or "0: 100, 5: 400, 10: 100")
            sine = prof.kind == "sine"
            self.net_sine_amp = g.add_number("Sine amplitude (ms)", round(prof.amplitude * 1e3, 3) if sine else 50.0,
                                             step=10.0)
            self.net_sine_freq = g.add_number("Sine frequency (Hz)", float(prof.frequency_hz) if sine else 0.2,
                                              step=0.05)
            apply_profile = g.add_button("Apply profile")
            apply_profile.on_click(lambda e: self._show(self.actions.netem_profile(
                self.net_profile.value, self.net_points.value, float(self.net_sine_amp.value),
                float(self.net_sine_freq.value)), e.client))
            if self.clock == "lockstep":
                self.net_pace = g.add_number("Pace (× real time, 0: unpaced)", 1.0, min=0.0, step=0.5)
                apply_pace = g.add_button("Apply pace")
                apply_pace.on_click(lambda e: self._show(self.actions.set_pace(float(self.net_pace.value)), e.client))
            self.net_md = g.add_markdown("*proxy settings: asking…*")
        self.slave_folder = g.add_folder("Slave", expand_by_default=True)
        with self.slave_folder:
            w = self.scenario.wall
            self.wall_on = g.add_checkbox("Wall enabled", w.enabled)
            self.wall_pos = g.add_number(f"Wall position ({t.position_unit})", float(w.position), step=0.01)
            self.wall_k = g.add_number(f"Wall stiffness ({t.stiffness_unit})", float(w.stiffness), step=1.0)
            apply_wall = g.add_button("Apply wall")
            apply_wall.on_click(lambda e: self._await_slave(self.actions.set_wall(
                bool(self.wall_on.value), float(self.wall_pos.value), float(self.wall_k.value)), e.client))
            self.observer = g.add_dropdown("Observer", OBSERVERS, initial_value=self.scenario.observer.kind
                                           if self.scenario.observer.kind in OBSERVERS else OBSERVERS[0])
            self.observer.on_update(lambda e: self._await_slave(self.actions.set_observer(self.observer.value),
                                                                e.client))
        self.run_folder = g.add_folder("Run", expand_by_default=True)
        with self.run_folder:
            self.controller = g.add_dropdown("Controller", CONTROLLERS, initial_value=self.scenario.controller)
            apply_ctrl = g.add_button("Apply (resets the run)")
            apply_ctrl.on_click(lambda e: self._show(self.actions.set_controller(self.controller.value), e.client))
            # What the sites report they run (their stats), not what the page asked for.
            self.controller_md = g.add_markdown(f"Running: {controller_text({})}")
            reset = g.add_button("Reset run", color="red")
            reset.on_click(lambda e: self._show(self.actions.reset(), e.client))
            self.rec_button = g.add_button("Start recording")
            self.rec_button.on_click(self._on_record)
            self.rec_md = g.add_markdown(f"*Record: not recording (MCAP files go to "
                                         f"`{self.recorder.record_dir.resolve()}`)*")
            self.download = g.add_button("Download recording", icon=viser.Icon.DOWNLOAD, disabled=True)
            self.download.on_click(self._on_download)
        with g.add_folder("How to use", expand_by_default=False):
            g.add_markdown(HOW)

        panel = g.add_panel()
        n = self.n
        joint = "joint"
        with panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self.readout_md = g.add_markdown(readout(None, delays(self.bus, None, None)))
            self.pause = g.add_button("Pause plots", icon=viser.Icon.PLAYER_PAUSE)
            self.pause.on_click(lambda e: self._toggle_pause())
            self.csv_button = g.add_button("Export plots (CSV)", icon=viser.Icon.DOWNLOAD)
            self.csv_button.on_click(self._on_csv)
            self.png_button = g.add_button("Save view (PNG)", icon=viser.Icon.PHOTO)
            self.png_button.on_click(self._on_png)
            # The reference last, so uPlot draws it on top of the slave's trace, dash-dotted.
            self.pos_plots = [LivePlot(self.server, PlotSpec(
                f"Position, {joint} {j + 1}", "rad", ("master now", "slave", "master delayed (q_ref)"),
                (MASTER_HEX, SLAVE_HEX, DELAYED_HEX), ((4.0, 4.0), None, (9.0, 3.0, 2.0, 3.0)), (1.6, 1.6, 2.2)),
                rate_hz=self.rate_hz) for j in range(n)]
            self.vel_plots = [LivePlot(self.server, PlotSpec(
                f"Slave velocity, {joint} {j + 1}", "rad/s", ("true (simulator)", "observer", "finite diff."),
                ("#333333", "#d6336c", "#20a0a0"), (None, None, (3.0, 3.0))), rate_hz=self.rate_hz)
                for j in range(n)]
            axes = ("x", "y", "z") if self.task.kind != "joint" else tuple(f"joint {j + 1}" for j in range(n))
            self.force_plots = [LivePlot(self.server, PlotSpec(
                f"Force, {axes[k]}", t.force_unit, ("sensor (slave)", "reflected (master)"),
                ("#d21e1e", "#8c32c8")), rate_hz=self.rate_hz) for k in range(t.dim)]
        with panel.add_tab("Status", viser.Icon.ACTIVITY):
            self.status_md = g.add_markdown("*waiting for the services…*")
        panel.dock_right()
        panel.set_width(400)
        self.panel = panel

    def _show(self, notice: Notice | None, client: viser.ClientHandle | None = None) -> None:
        """Show an action's result in the page (and as a toast to whoever did it)."""
        if notice is None:
            return
        text, t = self._last_notice
        if notice.text == text and time.monotonic() - t < 2.0:
            return  # the same message again (a drag outside the workspace): once is enough
        self._last_notice = (notice.text, time.monotonic())
        icon = "✓" if notice.ok else "✗ **Refused:**"
        self.notice_md.content = f"{icon} {notice.text}"
        if client is not None:
            try:
                client.add_notification("Done" if notice.ok else "Refused", notice.text,
                                        color="green" if notice.ok else "red",
                                        auto_close_seconds=4.0 if notice.ok else 10.0)
            except Exception:  # noqa: BLE001 - the client may have gone; the panel line is enough
                pass

    def _await_slave(self, notice: Notice, client: viser.ClientHandle | None) -> None:
        """Show a slave setting as sent, then (in :meth:`status`) as applied or refused.

        The slave does not answer a config; its stats do: ``counters.configs`` counts each applied
        setting, ``drops.config`` each refused one (its log gives the reason). The counts at the
        click are the baseline.
        """
        self._show(notice, client)
        if not notice.ok:
            return
        entry = self.bus.stats("slave")
        stats = entry[1] if entry is not None else {}
        what = notice.text.split(": sent")[0]
        self._pending = (what, _count(stats, "counters", "configs"), _count(stats, "drops", "config"),
                         time.time(), client)

    def _confirm(self, now: float) -> None:
        if self._pending is None:
            return
        what, configs0, drops0, t_sent, client = self._pending
        entry = self.bus.stats("slave")
        if entry is not None and entry[0] > t_sent:
            stats = entry[1]
            if _count(stats, "counters", "configs") > configs0:
                self._pending = None
                self._show(Notice(True, f"{what}: applied by the slave"), client)
                return
            if _count(stats, "drops", "config") > drops0:
                self._pending = None
                self._show(Notice(False, f"{what}: the slave refused it (its log says why); "
                                         "nothing changed there"), client)
                return
        if now - t_sent > CONFIRM_S:
            self._pending = None
            self._show(Notice(False, f"{what}: no word from the slave within {CONFIRM_S:g} s "
                                     "(its stats did not count it; is it running?)"), client)

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        # async: viser runs it on its event loop, in order (threadpool callbacks may reorder a
        # drag's updates and send a stale target last). It only publishes: a put does not block.
        self._show(self.actions.gizmo(event.phase, np.asarray(event.target.position, float)), event.client)

    def _on_record(self, event: viser.GuiEvent) -> None:
        # Returns at once: the record starts and stops on its own thread; status() shows how it goes.
        self._show(self.actions.toggle_recording(), event.client)
        self._show_record()

    def _show_record(self) -> None:
        st = self.recorder.status()
        label = "Stop recording" if st.active else "Start recording"
        if self.rec_button.label != label:
            self.rec_button.label = label
        saved = st.state == "saved"
        if self.download.disabled == saved:
            self.download.disabled = not saved
        text = f"Record: {st.text}" if st.state != "idle" else self.rec_md.content
        if self.rec_md.content != text:
            self.rec_md.content = text

    @property
    def plots(self) -> list[LivePlot]:
        """Every live plot, in page order (positions, velocities, forces)."""
        return [*self.pos_plots, *self.vel_plots, *self.force_plots]

    def _toggle_pause(self) -> None:
        # Read once per tick by the UI thread, so that every plot stops at the same tick (the CSV
        # export puts them on one time axis). Paused, the plots keep what they show; sampling goes on.
        self.plots_paused = paused = not self.plots_paused
        self.pause.label = "Resume plots" if paused else "Pause plots"
        self.pause.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE

    def _on_csv(self, event: viser.GuiEvent) -> None:
        with self._plot_lock:
            text, rows = plots_csv(self.plots)
        if rows == 0:
            self._show(Notice(False, "no plot data yet; nothing to export"), event.client)
            return
        name = time.strftime("teleop-plots-%Y%m%d-%H%M%S.csv")
        if event.client is not None:
            event.client.send_file_download(name, text.encode(), save_immediately=True)
        self._show(Notice(True, f"sent {name}: {rows} samples of {len(self.plots)} plots"), event.client)

    def _on_png(self, event: viser.GuiEvent) -> None:
        # The browser renders its camera (wherever the user orbited it) at its canvas size: the view
        # as shown, labels included (they are WebGL text), without the page's HTML over it (its
        # notifications) and the orientation widget. tests/test_web_view.py compares it with the canvas.
        client = event.client
        if client is None:
            return
        camera = client.camera
        w, h = camera.image_width, camera.image_height
        if w < 2 or h < 2:
            self._show(Notice(False, "this browser has not reported its view yet; try again"), client)
            return
        try:
            rgba = client.get_render(h, w, wxyz=camera.wxyz, position=camera.position, fov=camera.fov,
                                     transport_format="png", timeout=RENDER_TIMEOUT_S)
        except TimeoutError:
            self._show(Notice(False, f"the browser did not send its view within {RENDER_TIMEOUT_S:g} s"), client)
            return
        png = view_png(rgba)
        name = time.strftime("teleop-view-%Y%m%d-%H%M%S.png")
        client.send_file_download(name, png, save_immediately=True)
        self._show(Notice(True, f"sent {name}: the 3-D view, {w}×{h} px"), client)

    def _on_download(self, event: viser.GuiEvent) -> None:
        # To this browser, not the server's disk: through an SSH tunnel that is the user's machine.
        st = self.recorder.status()
        if st.state != "saved" or st.path is None or not st.path.exists():
            self._show(Notice(False, "no finished recording to download (stop the recording first)"), event.client)
            return
        content = st.path.read_bytes()
        if event.client is not None:
            event.client.send_file_download(st.path.name, content, save_immediately=True)
        self._show(Notice(True, f"sent {st.path.name} ({len(content) / 1e6:.1f} MB) to this browser"),
                   event.client)

    def _set_replaying(self, on: bool) -> None:
        """Hide what only makes sense live (input, network, slave settings, reset, record, gizmo)."""
        self._replaying = on
        for folder in (self.op_folder, self.net_folder, self.slave_folder, self.run_folder):
            folder.visible = not on
        self.gizmo.visible = not on
        self.spring.visible = False
        self.intro_md.content = REPLAY_INTRO if on else INTRO
        self._label_master()

    def _label_master(self) -> None:
        # The law the master reports it runs (its stats), so a site that did not switch shows.
        law = self._kinds.get("master")
        suffix = f" · {law}" if law else ""
        _set_text(self.master_label, f"MASTER · REPLAY{suffix}" if self._replaying else f"MASTER · your side{suffix}")

    # --- the UI thread ----------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()
        threading.Thread(target=self._ask_netem, name="web-netem", daemon=True).start()

    def stop(self) -> None:
        """Stop the UI thread and finish a running record (its summary is written)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.recorder.close()

    def _ask_netem(self) -> None:
        """Fill the network inputs with the proxy's real settings once it answers."""
        while not self._stop.is_set():
            settings, text = self.actions.netem_settings()
            if settings is not None:
                self.net_delay.value = round(settings.delay_s * 1e3, 3)
                self.net_delay_back.value = round(settings.delay_back_s * 1e3, 3)
                self.net_jitter.value = round(settings.jitter_s * 1e3, 3)
                self.net_loss.value = round(settings.loss * 100, 3)
                self.net_md.content = f"proxy settings: {text}"
                return
            self.net_md.content = f"*proxy settings: {text}; retrying*"
            self._stop.wait(2.0)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_status = 0.0
        failures: set[str] = set()
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                now = time.time()
                self.tick(now)
                if t0 >= next_status:
                    self.status(now)
                    next_status = t0 + 0.5
            except Exception as exc:  # noqa: BLE001 - a UI glitch must not end the UI thread
                if repr(exc) not in failures:  # each distinct failure once, not 30 times a second
                    failures.add(repr(exc))
                    print(f"teleop web: UI update failed: {exc!r}", file=sys.stderr)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def tick(self, now: float) -> None:
        """One UI update: drain the buffers, pose the scene, sample and redraw the plots."""
        d = self.bus.drain()
        if d.master is not None:
            self.master, self._t_master = d.master, now
        if d.slave is not None:
            self.slave, self._t_slave = d.slave, now
        if d.truth is not None:
            self.truth, self._t_truth = d.truth, now
        replaying = self.replay.update()
        if replaying != self._replaying:
            self._set_replaying(replaying)
        if self.actions.resets != self._resets or self.replay.jumps != self._jumps:
            self._resets, self._jumps = self.actions.resets, self.replay.jumps
            for p in self.plots:
                p.clear()
        if self.actions.wall_version != self._wall_version:
            self._wall_version = self.actions.wall_version
            self._draw_wall()
        m, s = self.master, self.slave
        if d.master is not None and m is not None:
            self._pose_master(m)
        if d.slave is not None and s is not None:
            self._pose_slave(s)
        fresh = m is not None and s is not None and now - self._t_master < 0.5 and now - self._t_slave < 0.5
        if fresh:
            assert m is not None and s is not None
            # The true velocity only where the simulator publishes it (a real slave has none).
            truth = self.truth if self.truth is not None and now - self._t_truth < 0.5 else None
            for j, p in enumerate(self.pos_plots):
                p.push(now, np.array([m.q[j], s.q[j], s.q_ref[j]]))
            for j, p in enumerate(self.vel_plots):
                p.push(now, np.array([truth.dq[j] if truth is not None else np.nan, s.dq_hat[j], s.dq_fd[j]]))
            for k, p in enumerate(self.force_plots):
                p.push(now, np.array([s.f_e[k], m.f_e_echo[k]]))
        if not self.plots_paused:
            with self._plot_lock:  # an export reads all plots at one tick
                for p in self.plots:
                    p.redraw(now)

    def _pose_master(self, m: MasterState) -> None:
        q = np.asarray(m.q, float)
        self.master_view.update(q)
        ee = sc.task_point(self.master_robot, q)
        self.f_h_arrow.update(ee, sc.task_force_vector(self.master_robot, q, np.asarray(m.f_h)))
        # What the operator feels: the wall pushing back, K_f-scaled in the controller; drawn
        # unscaled and reversed so it reads as "the slave's contact force, T later, against you".
        self.f_reflected_arrow.update(ee, -sc.task_force_vector(self.master_robot, q, np.asarray(m.f_e_echo)))
        op = self.actions.operator
        with op.lock:
            coupling, dragging, target = op.coupling, op.dragging, op.target
        if not coupling and not dragging:
            # The gizmo waits at the hand, ready to be grabbed. Only moved when the hand moved:
            # a master at rest then sends nothing that could race with the start of a drag.
            if np.linalg.norm(np.asarray(self.gizmo.position) - ee) > 1e-4 * self.size:
                self.gizmo.position = ee
            if self.spring.visible:
                self.spring.visible = False
        elif coupling and target:
            points = np.array([[np.asarray(self.gizmo.position, float), ee]], np.float32)
            if np.max(np.abs(points - self.spring.points)) > 2e-3 * self.size:
                self.spring.points = points
            if not self.spring.visible:
                self.spring.visible = True

    def _pose_slave(self, s: SlaveState) -> None:
        # What the slave measured (encoder, force sensor): the view a real robot's page would show.
        q = np.asarray(s.q, float)
        self.slave_view.update(q)
        self.ghost_view.update(np.asarray(s.q_ref, float))
        ee = sc.task_point(self.slave_robot, q)
        self.f_e_arrow.update(ee, sc.task_force_vector(self.slave_robot, q, np.asarray(s.f_e)))

    def status(self, now: float) -> None:
        """Refresh the status panel and the labels (twice a second)."""
        m, s = self.master, self.slave
        self.status_md.content = status_markdown(self.bus, m, s, self._t_master, self._t_slave, now, self.clock)
        # Labels are scene nodes: write them only when their text changes (each write makes the
        # browser re-render the 3-D view).
        _set_text(self.net_label, network_label(delays(self.bus, m, s)))
        self._show_record()
        self._confirm(now)
        text = readout(s if s is not None and now - self._t_slave < 1.0 else None, delays(self.bus, m, s))
        if self.readout_md.content != text:
            self.readout_md.content = text
        kinds = running(self.bus, now)
        self._kinds = kinds
        text = f"Running: {controller_text(kinds)}"
        if self.controller_md.content != text:
            self.controller_md.content = text
        self._label_master()
        law = f" · {kinds['slave']}" if kinds["slave"] else ""
        if self._replaying and (s is None or now - self._t_slave > 1.0):
            _set_text(self.slave_label, "SLAVE · replay paused" if s is not None else "SLAVE · no data")
        elif s is not None and now - self._t_slave < 1.0 and s.hold:
            _set_text(self.slave_label, f"SLAVE{law} · HOLD (watchdog)")
        elif s is None or now - self._t_slave > 1.0:
            _set_text(self.slave_label, "SLAVE · no data")
        else:
            _set_text(self.slave_label, f"SLAVE · remote robot{law}")
        netem = self.bus.stats("netem")
        if netem is not None and isinstance(netem[1].get("settings"), dict):
            self.net_md.content = f"proxy settings: {format_netem(netem[1]['settings'])}"


def _count(stats: dict, group: str, name: str) -> int:
    """A count from a service's stats JSON (0 when missing)."""
    v = (stats.get(group) or {}).get(name, 0)
    return int(v) if isinstance(v, int | float) and not isinstance(v, bool) else 0


def _rotation(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a viser quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _set_text(label: viser.LabelHandle, text: str) -> None:
    if label.text != text:
        label.text = text


def add_page_arguments(ap: argparse.ArgumentParser, *, port: int = 8080) -> None:
    """The page's own flags (``--host``, ``--port``, ``--rate``, ``--record-dir``, ``--lighting``).

    Shared by ``teleop web`` and ``teleop replay`` (which serves the same page for a record).
    """
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to bind (default: %(default)s; 0.0.0.0 exposes the page, see docs/web.md)")
    ap.add_argument("--port", type=int, default=port, help="port (default: %(default)s; busy: the next free one)")
    ap.add_argument("--rate", type=float, default=30.0, help="UI update rate in Hz (default: %(default)s)")
    ap.add_argument("--record-dir", type=Path, default=Path("recordings"),
                    help="folder for MCAP records of the record button (default: %(default)s)")
    ap.add_argument("--lighting", choices=["studio", "simple"], default="studio",
                    help="studio: environment map and shadows; simple: plain lights, for browsers "
                         "without a GPU (default: %(default)s)")


def page_argument_error(args: argparse.Namespace) -> str | None:
    """Why the page's flags cannot be used, or None."""
    if not 1.0 <= args.rate <= 120.0:
        return f"--rate {args.rate:g}: must be in [1, 120] Hz"
    return None


class Page:
    """The page served for one scenario on an open session: viser server, bus and app.

    Args:
        session: An open Zenoh session (closed by its owner, after :meth:`close`).
        keys: The deployment's keys.
        scenario: The scenario whose robots the page draws.
        args: Parsed :func:`add_page_arguments` flags.

    Raises:
        ScenarioError: The scenario's robots cannot be built.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, scenario: Scenario, args: argparse.Namespace) -> None:
        base = Path(scenario.source).parent if scenario.source else None
        n = make_robot(scenario.master.robot, "master", base).n
        self.server = viser.ViserServer(host=args.host, port=args.port, label="teleop-lab", verbose=False)
        self.bus = Bus(session, keys, n)
        try:
            self.app = WebApp(self.server, self.bus, scenario, args.rate, args.record_dir, args.lighting,
                              getattr(args, "clock", None))  # teleop replay: no --clock
        except BaseException:
            self.bus.close()
            self.server.stop()
            raise
        self.app.start()
        self.url = f"http://{args.host}:{self.server.get_port()}"

    def close(self) -> None:
        """Stop the UI (finishing a running record), undeclare, stop the server."""
        try:
            self.app.stop()
            self.bus.close()
        finally:
            self.server.stop()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="teleop web", description=__doc__.splitlines()[0],
                                 formatter_class=PlainHelpFormatter)
    ap.add_argument("--scenario", default="paper-2dof-sine",
                    help="the scenario the services run: a built-in name or a TOML file (default: %(default)s)")
    add_page_arguments(ap)
    add_clock_argument(ap, "the services' clock: realtime, or lockstep (the proxy steps them; the page then "
                           "also sets the proxy's pace) (default: env TELEOP_CLOCK, else realtime)")
    add_zenoh_arguments(ap, default_mode="peer")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if error := page_argument_error(args):
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        scenario = load(args.scenario)
        args.clock = clock_from(args)
        conf = config_from_args(args)
        keys = keys_from_args(args)
    except (ScenarioError, ValueError, zenoh.ZError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    with zenoh.open(conf) as session:
        try:
            page = Page(session, keys, scenario, args)
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        try:
            # The port viser really got (a busy one moves to the next): scripts read this line.
            print(f"teleop web: serving {page.url} (scenario {scenario.name}, keys under {keys.prefix}/)",
                  flush=True)
            stop.wait()
        finally:
            page.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
