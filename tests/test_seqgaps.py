"""The sequence logs and the per-seq attribution of losses (``shared.transport.seqgaps``)."""

from __future__ import annotations

import json

from teleop_lab.shared.transport.seqgaps import PLACES, Log, SeqGaps, SeqRanges, attribute


def log_of(seen: list[int], *, windows: int = 1) -> Log:
    """The log a receiver that got ``seen`` publishes, in ``windows`` stats windows, through JSON."""
    g, out = SeqGaps(), []
    per = max(1, len(seen) // windows)
    for i, s in enumerate(seen):
        g.see(s)
        if (i + 1) % per == 0:
            out.append(json.loads(json.dumps(g.take())))
    out.append(json.loads(json.dumps(g.take())))
    return Log.of(out)


def test_gaps_are_the_seqs_between_received_ones() -> None:
    g = SeqGaps()
    for s in [10, 11, 13, 17, 16, 18]:
        g.see(s)
    w = g.take()
    assert (w["first"], w["last"], w["received"], w["missing"], w["backwards"]) == (10, 18, 6, 4, 1)
    assert w["ranges"] == [[12, 12], [14, 16]]
    # A later window lists only its own ranges; the totals go on.
    g.see(20)
    assert (g.take()["ranges"], g.missed.count) == ([[19, 19]], 5)


def test_ranges_beyond_the_bound_are_counted_not_listed() -> None:
    r = SeqRanges(max_ranges=2)
    for a in (1, 3, 5, 6, 9):
        r.add(a)
    w = r.take()
    assert w == {"ranges": [[1, 1], [3, 3]], "unlisted": 3} and r.count == 5


def test_windows_join_to_the_live_log() -> None:
    seen = [s for s in range(1000) if s % 7 and s % 11]
    live = SeqGaps()
    for s in seen:
        live.see(s)
    joined = log_of(seen, windows=9)
    assert joined.missing == Log.of([live.as_dict()]).missing == {s for s in range(1, 999) if not (s % 7 and s % 11)}
    assert (joined.first, joined.last) == (1, 999)


def test_each_loss_lands_in_the_one_place_the_logs_point_to() -> None:
    span = range(100)
    # seq 10: nobody got it; 20: only the proxy missed it; 30: the proxy's configured loss; 40: the
    # proxy had it, nobody downstream; 50: the monitor had it on the link, the site not; 60: only the
    # monitor missed it (on the source stream).
    site = log_of([s for s in span if s not in (10, 20, 30, 40, 50)])
    proxy_in = log_of([s for s in span if s not in (10, 20)])
    dropped = Log(missing={30})
    src = log_of([s for s in span if s not in (10, 60)])
    link = log_of([s for s in span if s not in (10, 20, 30, 40)])
    w = attribute(site, proxy_in, dropped, src, link)
    assert w["span"] == (0, 99) and w["messages"] == 100
    assert w["places"] == {"publisher": 1, "to proxy": 1, "proxy loss (configured)": 1, "proxy publisher": 1,
                           "to site": 1, "monitor only": 1, "inconsistent": 0}
    assert w["lost"] == 4  # the configured drop is not a loss
    # Without a monitor, what it told apart merges: before the proxy, or after it.
    w = attribute(site, proxy_in, dropped)
    assert (w["places"]["publisher"], w["places"]["proxy publisher"], w["places"]["to site"]) == (2, 2, 0)


def test_a_log_that_contradicts_the_path_is_flagged() -> None:
    site = log_of(list(range(50)))  # got everything, yet the proxy says it dropped 7 and never had 9
    proxy_in = log_of([s for s in range(50) if s != 9])
    w = attribute(site, proxy_in, Log(missing={7}))
    assert w["places"]["inconsistent"] == 2 and sum(w["places"].values()) == 2


def test_only_the_span_every_log_covers_is_judged() -> None:
    site = log_of([s for s in range(20, 80) if s != 50])
    proxy_in = log_of([s for s in range(0, 100) if s not in (5, 50, 95)])
    w = attribute(site, proxy_in, Log(missing={3}))
    # 5, 95 and the drop of 3 lie outside 20..79; 50 is inside: the proxy and the site both missed it.
    assert w["span"] == (20, 79) and w["messages"] == 60 and w["lost"] == 1
    assert w["places"] == {**dict.fromkeys(PLACES, 0), "publisher": 1}
