"""Every figure type (experiment, report, sweep, reproduce) read from its matplotlib Figures, not pixels.

For each: every axis that shows tick labels is labelled with a unit in parentheses or brackets;
within one axes no two labelled lines share colour, line style and marker; every labelled line is in
a legend, and no legend overlaps the data area of any axes; the sweep marks the P+d condition iff pd
ran (Llewellyn's ``T_max`` iff an ismc law ran); the force panel of a run without contact is titled
as sensor noise. Short runs (0.5–1.5 s), one process.
"""

from __future__ import annotations

import json
import re
import runpy
from collections.abc import Iterator
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from teleop_lab.shared import experiment, reproduce, sweep  # noqa: E402
from teleop_lab.shared.analysis import figures  # noqa: E402
from teleop_lab.shared.record.report import write_report  # noqa: E402
from teleop_lab.shared.results import Result  # noqa: E402
from teleop_lab.shared.scenario import load  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# Every unit the figures use; "dimensionless" for ratios (NRMSE, eq. 39's margin).
UNITS = {"s", "rad", "rad/s", "rad/s²", "N", "N m", "N m s", "J", "Hz", "dimensionless", "count"}
UNIT = re.compile(r"[(\[]([^()\[\]]+)[)\]]")

# A wall the slave reaches within 1 s: the 2-DOF push starts at once, the 1-DOF stop is moved in.
CONTACT_2DOF = {"duration": 1.0, "operator.start_s": 0.0, "operator.stop_s": 1.0, "channel.delay": 0.05}
NO_WALL = {"duration": 0.5}  # paper-2dof-sine has no wall


# --- the checks -----------------------------------------------------------------------------------


def units(label: str) -> set[str]:
    """The known units in parentheses or brackets in ``label``."""
    return {u.strip() for u in UNIT.findall(label)} & UNITS


def labelled_lines(ax: Axes) -> list:
    # "_..." labels are matplotlib's own or deliberately unlabelled helpers (a zero line, bars).
    return [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]


def legend_texts(fig: Figure) -> set[str]:
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
    return {t.get_text() for leg in legends for t in leg.get_texts()}


def overlap(a, b) -> bool:  # noqa: ANN001
    # Strict: touching edges (within a pixel) do not count.
    return a.x0 < b.x1 - 1 and b.x0 < a.x1 - 1 and a.y0 < b.y1 - 1 and b.y0 < a.y1 - 1


def check_figure(name: str, fig: Figure) -> int:
    """Assert the conventions on one Figure; returns how many labelled lines it holds."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert axes, name
    total = 0
    for i, ax in enumerate(axes):
        where = f"{name}, axes {i}"
        for axis, label in ((ax.xaxis, ax.get_xlabel()), (ax.yaxis, ax.get_ylabel())):
            shows_ticks = any(t.get_visible() and t.get_text() for t in axis.get_ticklabels())
            if shows_ticks:
                assert units(label), f"{where}: axis label {label!r} has no unit"
        lines = labelled_lines(ax)
        looks = [(to_rgba(ln.get_color()), ln.get_linestyle(), ln.get_marker()) for ln in lines]
        same = [ln.get_label() for ln, look in zip(lines, looks, strict=True) if looks.count(look) > 1]
        assert not same, f"{where}: lines {same} share colour and style"
        missing = {ln.get_label() for ln in lines} - legend_texts(fig)
        assert not missing, f"{where}: {missing} in no legend"
        total += len(lines)
    legends = [ax.get_legend() for ax in axes if ax.get_legend() is not None] + list(fig.legends)
    assert legends or total == 0, f"{name}: labelled lines but no legend"
    for leg in legends:
        box = leg.get_window_extent(renderer)
        for i, ax in enumerate(axes):
            assert not overlap(box, ax.get_window_extent(renderer)), f"{name}: a legend covers axes {i}'s data"
    assert total > 0, f"{name}: no labelled line at all"
    return total


def title(ax: Axes) -> str:
    """The panel's title (the figures put it on the left)."""
    return ax.get_title(loc="left") + ax.get_title()


def force_axes(fig: Figure) -> Axes:
    """The axes whose y label names a force (the last panel of positions.png)."""
    found = [ax for ax in fig.axes if "force" in ax.get_ylabel() or "noise" in ax.get_ylabel()]
    assert len(found) == 1, [ax.get_ylabel() for ax in fig.axes]
    return found[0]


@pytest.fixture(autouse=True)
def _close_figures() -> Iterator[None]:
    yield
    plt.close("all")


# --- experiment and report ----------------------------------------------------------------------


def _experiment(tmp: Path, name: str, over: dict) -> tuple[Result, dict[str, Figure], dict[str, list[str]]]:
    res = experiment.run(scenario=load(name, over), keep_messages=True)
    keep: dict[str, Figure] = {}
    sc = res.scenario
    drawn = figures.paper_figures(res.series, title=sc.name, delay_s=sc.channel.delay, dt=sc.dt, out=tmp,
                                  keep=keep)
    experiment.write(res, tmp / "run")  # the command's own path, for the record the report reads
    return res, keep, drawn


EXPERIMENT_PNGS = {"positions.png", "velocities.png", "accelerations.png", "controls.png",
                   "estimation_errors.png", "manifold.png"}


def test_experiment_figures_with_contact(tmp_path: Path) -> None:
    res, keep, drawn = _experiment(tmp_path, "paper-2dof-contact", CONTACT_2DOF)
    assert res.metrics["contact_time_s"] > 0.1  # the case this test is about: the wall was pressed
    assert set(keep) == EXPERIMENT_PNGS == set(drawn)
    counts = {name: check_figure(name, fig) for name, fig in keep.items()}
    # Two joints: per joint panel 3 position lines; the force panel 2 true + 2 reflected components.
    assert counts["positions.png"] == 2 * 3 + 4
    assert counts["controls.png"] == 4 and counts["estimation_errors.png"] == 2 + 2 + 2
    ax = force_axes(keep["positions.png"])
    assert ax.get_ylabel() == "contact force (N)" and "noise" not in title(ax)
    assert drawn["positions.png"] == ["q_m", "q_s", "f_e_true", "f_e_echo"]
    # The two components of each force differ in colour and in dash.
    f = {ln.get_label(): ln for ln in labelled_lines(ax)}
    a, b = f["contact $f_e$[1]"], f["contact $f_e$[2]"]
    assert to_rgba(a.get_color()) != to_rgba(b.get_color()) and a.get_linestyle() != b.get_linestyle()


def test_experiment_without_a_wall_titles_its_force_panel_as_noise(tmp_path: Path) -> None:
    res, keep, drawn = _experiment(tmp_path, "paper-2dof-sine", NO_WALL)
    assert not res.scenario.wall.enabled
    for name, fig in keep.items():
        check_figure(name, fig)
    ax = force_axes(keep["positions.png"])
    assert "noise" in title(ax) and "no contact" in title(ax)
    assert ax.get_ylabel() == "sensor noise (N)"
    assert {ln.get_label() for ln in labelled_lines(ax)} == {"measured $f_e$[1]", "measured $f_e$[2]"}
    # What figures.json says was drawn follows: no true contact force, which is 0 throughout.
    assert drawn["positions.png"] == ["q_m", "q_s", "f_e"]
    assert json.loads((tmp_path / "run" / "figures.json").read_text())["positions.png"] == drawn["positions.png"]


def test_a_one_dof_force_is_a_torque() -> None:
    assert figures.force_unit(1) == "N m" and figures.force_unit(2) == figures.force_unit(3) == "N"


def test_report_figures_of_a_record(tmp_path: Path) -> None:
    _experiment(tmp_path, "paper-2dof-sine", NO_WALL)
    keep: dict[str, Figure] = {}
    write_report(tmp_path / "run" / "record.mcap", tmp_path / "report", keep=keep)
    assert set(keep) == EXPERIMENT_PNGS
    assert {p.name for p in (tmp_path / "report").glob("*.png")} == EXPERIMENT_PNGS
    for name, fig in keep.items():
        check_figure(name, fig)
    # The record has the scenario: the report knows there was no wall at all.
    assert title(force_axes(keep["positions.png"])).startswith("no wall in this scenario")


def test_report_of_a_record_with_contact(tmp_path: Path) -> None:
    _experiment(tmp_path, "paper-1dof", {"duration": 1.0, "wall.position": 0.02})
    keep: dict[str, Figure] = {}
    write_report(tmp_path / "run" / "record.mcap", tmp_path / "report", keep=keep)
    ax = force_axes(keep["positions.png"])
    assert ax.get_ylabel() == "contact force (N m)" and title(ax) == ""
    assert check_figure("positions.png", keep["positions.png"]) == 3 + 2


# --- sweep ----------------------------------------------------------------------------------------


def _rows(controllers: list[str], unstable: str | None = None) -> list[dict[str, object]]:
    # Rows as run_grid returns them, made up: plot() draws rows, it does not judge them.
    rows = []
    for k, c in enumerate(controllers):
        for d in (0.0, 0.25, 1.0):
            bad = c == unstable and d == 1.0
            row: dict[str, object] = {"scenario": "paper-1dof", "controller": c, "delay_s": d, "jitter_s": 0.0,
                                      "loss": 0.0, "mass_mismatch": 0.0, "seed": 0, "status": "ok",
                                      "stable": not bad, "error": ""}
            row |= {key: 0.1 * (k + 1) + d for key in sweep.METRICS}
            rows.append(row)
    return rows


def _plot(tmp: Path, rows: list[dict[str, object]]) -> dict[str, Figure]:
    keep: dict[str, Figure] = {}
    drawn = sweep.plot(rows, tmp, sweep.limits("paper-1dof"), "paper-1dof", keep=keep)
    assert set(keep) == set(drawn) == {"tracking.png", "force.png", "energy.png"}
    return keep


def marks(fig: Figure) -> list[set[str]]:
    return [{ln.get_label() for ln in labelled_lines(ax)} & {"Llewellyn $T_{max}$ (ismc, eq. 39)",
                                                           "P+d condition $\\bar T$"} for ax in fig.axes]


@pytest.mark.parametrize(("controllers", "llewellyn", "pd"), [
    (["ismc", "wave", "tdpa"], True, False),
    (["pd", "wave"], False, True),
    (["ismc-fd", "pd"], True, True),
    (["wave"], False, False),
])
def test_sweep_marks_only_what_ran(tmp_path: Path, controllers: list[str], llewellyn: bool, pd: bool) -> None:
    keep = _plot(tmp_path, _rows(controllers))
    want = {"Llewellyn $T_{max}$ (ismc, eq. 39)"} if llewellyn else set()
    want |= {"P+d condition $\\bar T$"} if pd else set()
    for name, fig in keep.items():
        assert marks(fig) == [want] * len(fig.axes), name
        check_figure(name, fig)


def test_sweep_figures_of_a_real_grid(tmp_path: Path) -> None:
    rows = sweep.run_grid("paper-1dof", ["ismc", "pd"], [0.1], [0], duration=1.5, jobs=1, progress=False)
    assert len(rows) == 4 and all(r["stable"] for r in rows)
    keep = _plot(tmp_path, rows)
    counts = {name: check_figure(name, fig) for name, fig in keep.items()}
    assert counts == {"tracking.png": 3 * 4, "force.png": 4, "energy.png": 2 * 4}  # 2 laws + 2 marks per axes
    assert keep["force.png"].axes[0].get_ylabel() == "force error RMS (N m)"
    tracking = keep["tracking.png"]
    # One legend, right of the top panel, holding every entry once.
    assert tracking.axes[0].get_legend() is not None and all(ax.get_legend() is None for ax in tracking.axes[1:])
    texts = [t.get_text() for t in tracking.axes[0].get_legend().get_texts()]
    assert sorted(texts) == sorted(set(texts)) and {"ismc", "pd"} <= set(texts)


def test_sweep_draws_an_unstable_run_as_its_own_entry(tmp_path: Path) -> None:
    keep = _plot(tmp_path, _rows(["ismc", "wave"], unstable="wave"))
    for name, fig in keep.items():
        check_figure(name, fig)
        for ax in fig.axes:
            crosses = [ln for ln in labelled_lines(ax) if ln.get_label() == "wave: unstable"]
            assert len(crosses) == 1 and list(crosses[0].get_xdata()) == [1.0]


def test_sweep_draws_a_reference_on_every_line_of_its_channel_axes(tmp_path: Path) -> None:
    """A delay-free reference has no jitter, T2 or profile: it is the T = 0 point of each jitter's line,
    not a line of its own."""
    rows = []
    for d, j in ((0.0, 0.0), (0.25, 0.02), (1.0, 0.02), (0.25, 0.05), (1.0, 0.05)):
        row: dict[str, object] = {"scenario": "paper-1dof", "controller": "ismc", "delay_s": d, "delay_back_s": d,
                                  "profile": "constant", "jitter_s": j, "loss": 0.0, "mass_mismatch": 0.0,
                                  "hand": "none", "seed": 0, "status": "ok", "stable": True, "error": ""}
        rows.append(row | {key: 0.1 + d + j for key in sweep.METRICS})
    keep = _plot(tmp_path, rows)
    ax = keep["tracking.png"].axes[0]
    got = {ln.get_label(): list(ln.get_xdata()) for ln in labelled_lines(ax) if ln.get_label().startswith("ismc")}
    assert got == {"ismc, jitter 0.02": [0.0, 0.25, 1.0], "ismc, jitter 0.05": [0.0, 0.25, 1.0]}
    check_figure("tracking.png", keep["tracking.png"])


def test_compare_figures_follow_the_conventions(tmp_path: Path) -> None:
    """teleop compare's figures from a real (tiny) grid: units on every axis, each line in a legend,
    no legend over data; a line per law and operator in each channel's panel."""
    import numpy as np

    from teleop_lab.shared import compare, dispatch
    from teleop_lab.shared.analysis import seedstats

    grid = compare.make_grid(["ismc", "wave"], [0.2], [0, 1], 2.0)  # ref_nrmse needs more than its 1 s settling
    res = sweep.run_sweep(grid, dispatch.InlineBackend(), progress=False,
                          energy=lambda t: compare.kind_of(sweep.axes_of(t))[1] == 0.2)
    cmp = compare.Comparison(seedstats.summarize(res.rows, sweep.CELL, sweep.METRICS), ["ismc", "wave"], [0.2])
    keep: dict[str, Figure] = {}
    compare.plot_metric(cmp, compare.COMPARED[0], tmp_path / "ref_nrmse.png", keep=keep)
    lowest = compare.plot_energy(res.energy, 0.2, tmp_path / "energy_time.png", keep=keep)
    assert check_figure("ref_nrmse.png", keep["ref_nrmse.png"]) == len(compare.KINDS) * 2 * 2
    assert check_figure("energy_time.png", keep["energy_time.png"]) == len(compare.KINDS) * 2 * 2
    assert len(lowest) == len(compare.KINDS) * 2 * 2 and all(np.isfinite(v.mean) for v in lowest.values())


def test_sweep_force_unit_follows_the_scenario() -> None:
    assert sweep.force_unit_of([{"scenario": "paper-1dof"}]) == "N m"
    assert sweep.force_unit_of([{"scenario": "paper-2dof-sine"}]) == "N"
    with pytest.raises(ValueError, match="2 scenarios"):
        sweep.force_unit_of([{"scenario": "paper-1dof"}, {"scenario": "paper-2dof-sine"}])


# --- reproduce ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_runs() -> dict[tuple[str, str], Result]:
    # Every case and feed-forward of reproduce, 0.6 s each (its --quick overrides kept): the figures'
    # look is judged here; their data, on the --quick runs, by tests/test_compare.py.
    runs = {}
    for case in reproduce.CASES:
        for ff in ("exact", "paper"):
            over = {"feedforward": ff, "controller": "ismc", "duration": 0.6, **dict(case.quick)}
            runs[(case.key, ff)] = sweep.run_case(load(case.scenario, over))
    return runs


# A panel whose run is no longer than T has no positive error to put on a log axis: said on the
# panel, not warned about by matplotlib.
@pytest.mark.filterwarnings("error::UserWarning")
def test_reproduce_figures(short_runs: dict[tuple[str, str], Result], tmp_path: Path) -> None:
    keep: dict[str, Figure] = {}
    entries = reproduce.draw_paper_figures(short_runs, tmp_path, keep=keep)
    reproduce.draw_feedforward(short_runs, tmp_path, keep=keep)
    reproduce.draw_llewellyn(tmp_path, keep=keep)
    assert set(keep) == set(entries) | {"feedforward.png", "llewellyn.png"}
    assert set(entries) == {f"fig{k:02d}.png" for k in (3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14)} | {"fig10_zoom.png"}
    counts = {name: check_figure(name, fig) for name, fig in keep.items()}
    # fig11: u_m[1], u_m[2] and u_s[1], u_s[2], each pair in its own colours and dashes.
    assert counts["fig11.png"] == 4
    for ax in keep["fig11.png"].axes:
        a, b = labelled_lines(ax)
        assert to_rgba(a.get_color()) != to_rgba(b.get_color()) and a.get_linestyle() != b.get_linestyle()
    # fig13/14's velocity panel: 2 slave joints and 2 observer joints, four looks.
    assert [len(labelled_lines(ax)) for ax in keep["fig13.png"].axes] == [2, 2, 4, 2]


def test_reproduce_titles_a_force_panel_without_contact(short_runs: dict[tuple[str, str], Result],
                                                        tmp_path: Path) -> None:
    # In 0.6 s at T = 2 s the slave has not moved: no contact, so fig08's reflected force is noise.
    assert short_runs[("2dof-T2", "exact")].metrics["contact_time_s"] == 0
    keep: dict[str, Figure] = {}
    reproduce.draw_paper_figures(short_runs, tmp_path, keep=keep)
    ax = keep["fig08.png"].axes[-1]
    assert "noise" in title(ax) and ax.get_ylabel() == "contact force, x (N)"
    assert keep["fig03.png"].axes[-1].get_ylabel() == "force (N m)"


# --- the examples in the docs -----------------------------------------------------------------------


def test_figure_examples_script_writes_what_the_docs_show(tmp_path: Path) -> None:
    script = runpy.run_path(str(ROOT / "scripts" / "figure_examples.py"))
    assert script["main"](["--quick", "--out", str(tmp_path)]) == 0
    written = {p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.png")}
    assert written == ({f"experiment/{n}" for n in EXPERIMENT_PNGS} | {f"report/{n}" for n in EXPERIMENT_PNGS}
                       | {f"sweep/{n}" for n in ("tracking.png", "force.png", "energy.png")})
    doc = (ROOT / "docs" / "figures.md").read_text()
    assert "scripts/figure_examples.py" in doc and "teleop reproduce" in doc
    shown = set(re.findall(r"\]\((figures/[^)]+\.png)\)", doc))
    # Every example and every figure reproduce writes is shown, and each shown file is in the repository.
    assert {f"figures/examples/{w}" for w in written} <= shown
    assert {f"figures/{n}" for n in json.loads((ROOT / "docs" / "figures" / "figures.json").read_text())} <= shown
    assert all((ROOT / "docs" / s).is_file() for s in shown), [s for s in shown if not (ROOT / "docs" / s).is_file()]
