"""``teleop compare``: the grid it runs (every channel kind as defined, both operators, the delay-free
references), the verdict rule, and a report whose verdicts and numbers follow from its summary.csv.

In process on a small grid (``--quick``, two laws): seeded runs, values and counts only.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import pytest

from teleop_lab.shared import compare, sweep
from teleop_lab.shared.analysis import seedstats
from teleop_lab.shared.analysis.seedstats import Interval


def _iv(mean: float, half: float) -> Interval:
    return Interval(5, mean, half, mean - half, mean + half)


def test_verdict_names_a_law_only_where_its_interval_separates_from_every_other() -> None:
    apart = {"a": _iv(1.0, 0.1), "b": _iv(2.0, 0.1), "c": _iv(3.0, 0.5)}
    assert compare.verdict(apart) == ("a", [])
    overlap = {"a": _iv(1.0, 0.6), "b": _iv(2.0, 0.5), "c": _iv(3.0, 0.1)}
    assert compare.verdict(overlap) == ("a", ["b"])  # c's interval lies above a's: c is not tied
    # Higher is better (energy_min): the highest mean wins, ties by the same rule.
    assert compare.verdict(apart, lower_is_better=False) == ("c", [])
    assert compare.verdict({"a": _iv(-1.0, 0.1), "b": _iv(-0.95, 0.1)}, lower_is_better=False) == ("b", ["a"])
    # A law with one stable seed has no interval and is not ranked; none with one: no verdict.
    one = Interval(1, 0.0, math.nan, math.nan, math.nan)
    assert compare.verdict({"a": one, "b": _iv(5.0, 0.1)}) == ("b", [])
    assert compare.verdict({"a": one}) == ("", [])


def test_a_law_that_never_reached_the_wall_is_not_ranked_on_its_metrics() -> None:
    depth = next(m for m in compare.COMPARED if m.key == "max_depth")
    zero = Interval(20, 0.0, 0.0, 0.0, 0.0)
    cmp = compare.Comparison([], [], [])
    cmp.intervals = lambda metric, *_: {"ismc": _iv(0.05, 0.01), "pd": zero, "tdpa": zero}  # type: ignore
    ivs, untouched = cmp.judged(depth, "constant", 2.0, "none")
    assert set(ivs) == {"ismc"} and untouched == ["pd", "tdpa"]
    entry, sentence, won = compare.verdict_sentence(depth, ivs, untouched)
    assert entry == "**ismc**" and won and sentence.endswith("reached the wall in no run: pd, tdpa.")
    assert compare.verdict_sentence(depth, {}, ["pd"])[0] == "no law reached the wall"
    # Not a contact metric: every law is ranked, a 0 included.
    drift = next(m for m in compare.COMPARED if m.key == "drift")
    assert cmp.judged(drift, "constant", 2.0, "none") == ({"ismc": _iv(0.05, 0.01), "pd": zero, "tdpa": zero}, [])


def test_the_contact_sentence_counts_stable_runs_that_met_the_wall_and_says_most_only_over_half() -> None:
    rows = [{"controller": "ismc", "stable": True, "max_depth": 0.01},
            {"controller": "ismc", "stable": True, "max_depth": 0.0},
            {"controller": "ismc", "stable": False, "max_depth": 0.5},  # unstable: not counted
            {"controller": "pd", "stable": True, "max_depth": 0.02},
            {"controller": "other", "stable": True, "max_depth": 0.02}]  # not compared: not counted
    shares = compare.contact_shares(rows, ["ismc", "pd"])
    assert shares == {"ismc": (1, 2), "pd": (1, 1)}
    assert compare.contact_sentence(shares) == (
        "the slave met it in 2 of 3 stable runs (67%: most of them, the criterion being over half; "
        "per law: ismc 1 of 2, pd 1 of 1)")
    assert "(50%: not most of them" in compare.contact_sentence({"ismc": (1, 2)})
    assert compare.contact_sentence({"ismc": (0, 0)}) == "no run was stable, so none is known to have met the wall"


def test_each_channel_kind_is_the_case_it_says(tmp_path: Path) -> None:
    grid = compare.make_grid(["ismc"], [0.4], [0, 1], 1.0)
    assert {(r.hand, r.seed) for r in grid.references} == {(h, s) for h in sweep.HANDS for s in (0, 1)}
    assert all(r.delay == 0.0 and r.operator_seed for r in grid.references)
    kinds = {compare.kind_of(sweep.axes_of(t)): t for t in grid.delayed[grid.references[0]]}
    assert set(kinds) == {(k.name, 0.4) for k in compare.KINDS}
    asym = kinds[("asymmetric", 0.4)]
    assert (asym.delay, asym.delay_back) == pytest.approx((0.6, 0.2))
    sine = sweep.scenario_of(kinds[("time-varying", 0.4)])
    assert (sine.channel.delay, sine.channel.profile.kind, sine.channel.profile.amplitude) == (0.4, "sine", 0.2)
    lossy = sweep.scenario_of(kinds[("jitter + loss", 0.4)])
    assert (lossy.channel.jitter, lossy.channel.loss) == (compare.JITTER_S, compare.LOSS)
    # The wall moved in for every case, the delay-free references too.
    assert {sweep.scenario_of(t).wall.position for t in [*grid.references, *kinds.values()]} == {
        compare.OVERRIDES["wall.position"]}
    plain = sweep.scenario_of(kinds[("constant", 0.4)])
    assert (plain.channel.forward, plain.channel.back, plain.channel.profile.kind, plain.channel.jitter) == (
        0.4, 0.4, "constant", 0.0)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    assert compare.main(["--quick", "--controllers", "ismc", "wave", "--jobs", "1", "--no-progress",
                         "--out", str(out)]) == 0
    return out


def _summary(out: Path) -> list[dict[str, object]]:
    # As written: strings (kind_of and seedstats.interval_of read the numbers from them); the counts as ints.
    with (out / "figures" / "compare" / "summary.csv").open() as f:
        rows: list[dict[str, object]] = list(csv.DictReader(f))
    return [r | {k: int(r[k]) for k in ("seeds", "stable", "failed")} for r in rows]  # type: ignore[call-overload]


def test_compare_writes_the_report_every_figure_and_the_summary(quick: Path) -> None:
    text = (quick / "compare.md").read_text()
    figdir = quick / "figures" / "compare"
    for m in compare.COMPARED:
        assert (figdir / f"{m.key}.png").stat().st_size > 10_000, m.key
        assert f"![{m.key}](figures/compare/{m.key}.png)" in text
    assert (figdir / "energy_time.png").stat().st_size > 10_000
    cells = _summary(quick)
    # Two laws x two operators x (the reference + four kinds at T = 0.5 s), two seeds each, every one stable.
    assert len(cells) == 2 * 2 * 5 and all(c["seeds"] == 2 and c["stable"] == 2 for c in cells)
    assert "- Every run of every cell stayed stable." in text
    assert "Generated by `teleop compare --quick` (code at commit" in text
    # The contact counts: of each law's stable runs (summary.csv's, summed), some met the wall exactly where
    # one of its cells has a depth above 0.
    said = re.search(r"per law: ([^)]*)\)", text)
    assert said is not None
    for part in said.group(1).split(", "):
        law, touched, _, total = part.split(" ")
        mine = [c for c in cells if c["controller"] == law]
        assert int(total) == sum(int(c["stable"]) for c in mine)  # type: ignore[call-overload]
        assert (int(touched) > 0) == any(seedstats.interval_of(c, "max_depth").mean > 0 for c in mine)


def test_every_verdict_and_table_entry_follows_from_summary_csv(quick: Path) -> None:
    text = (quick / "compare.md").read_text().splitlines()
    cmp = compare.Comparison(_summary(quick), ["ismc", "wave"], [0.5])
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text if line.startswith("| ")}
    made = won = 0
    for k in compare.KINDS:
        for h in ("none", "arm"):
            entries = rows[f"{k.name}, {compare.HAND_NAMES[h]}"].strip("| ").split(" | ")[1:]
            for m, entry in zip(compare.COMPARED, entries, strict=True):
                ivs, untouched = cmp.judged(m, k.name, 0.5, h)
                assert not untouched or m.contact  # only the wall's metrics leave laws out
                best, tied = compare.verdict(ivs, m.lower_is_better)
                want = (f"**{best}**" if best and not tied else
                        f"not resolved: {', '.join([best, *tied])}" if best else
                        "no law reached the wall" if untouched else "no interval")
                assert entry == want, (k.name, h, m.key)
                made += 1
                won += bool(best and not tied)
                # Its sentence names the best law's interval and every tied law's, as summary.csv has them.
                sentence = compare.verdict_sentence(m, ivs, untouched)[1]
                assert f"- {m.key}: {sentence}" in text
                for law in [best, *tied] if best else []:
                    iv = ivs[law]
                    assert f"{iv.mean:.3g} [{iv.lo:.3g}, {iv.hi:.3g}]" in sentence, (k.name, h, m.key, law)
    assert f"{won} of {made} verdicts name one law; the rest are not resolved by the intervals." in text
    # Each metric's table: the mean [interval] of its cell in summary.csv, as printed.
    start = text.index(f"## ref_nrmse: {compare.COMPARED[0].label}")
    ismc = next(line for line in text[start:] if line.startswith("| ismc |"))
    cell = cmp.cell("ismc", "constant", 0.5, "none")
    assert cell is not None
    iv = seedstats.interval_of(cell, "ref_nrmse")
    assert ismc.split(" | ")[1] == f"{iv.mean:.3g} [{iv.lo:.3g}, {iv.hi:.3g}]"


def test_bad_input_is_one_error_line_exit_2_and_writes_nothing(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmp"
    for flags, says in ((["--delays", "0"], "--delays 0: each must be finite and > 0"),
                        (["--seeds", "3:1"], "--seeds 3:1: an empty range"),
                        (["--duration", "-1"], "--duration -1: must be > 0 s")):
        assert compare.main(["--quick", "--no-progress", "--out", str(out), *flags]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("error: ") and says in err[0], err
    assert not out.exists()
