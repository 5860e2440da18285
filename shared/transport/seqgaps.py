"""Which numbered messages each receiver missed, and where along the path a lost one was lost.

Every control message carries its sender's ``seq``, one up per step. A receiver that logs the seqs
it did not get (:class:`SeqGaps`, as ranges: a few bytes however long the run) lets a run say not
only how many messages a stream lost but *where*: the proxy logs what reached its input and what
its configured loss dropped, each site logs what reached it, and an outside monitor on the router
logs what it saw of both the sites' and the proxy's streams. :func:`attribute` joins those logs seq
by seq (``bench/soak.py`` prints the result).

The services publish their logs in their stats, once a second (``gaps`` in a site's, ``input_seq``
and ``loss_seq`` per direction in the proxy's), as the ranges of that second (:meth:`SeqGaps.take`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

#: Ranges listed per stats window and log; beyond it they are only counted (``unlisted``), so a
#: stream that loses every other message cannot make a stats message grow without bound.
MAX_RANGES = 256


class SeqRanges:
    """Seqs as sorted inclusive ranges ``[a, b]``, for numbers that come in increasing order."""

    def __init__(self, max_ranges: int = MAX_RANGES) -> None:
        self.max_ranges = max_ranges
        self.ranges: list[list[int]] = []
        self.count = 0  # seqs added, listed or not
        self.unlisted = 0  # seqs in ranges beyond max_ranges

    def add(self, a: int, b: int | None = None) -> None:
        """Add the seqs ``a..b`` (``b`` defaults to ``a``); ``a`` above everything added before."""
        b = a if b is None else b
        self.count += b - a + 1
        if self.ranges and self.ranges[-1][1] + 1 == a:
            self.ranges[-1][1] = b
        elif len(self.ranges) < self.max_ranges:
            self.ranges.append([a, b])
        else:
            self.unlisted += b - a + 1

    def take(self) -> dict[str, Any]:
        """The ranges added since the last call (and how many seqs were not listed); then empty."""
        out = {"ranges": self.ranges, "unlisted": self.unlisted}
        self.ranges, self.unlisted = [], 0
        return out


@dataclass
class SeqGaps:
    """What one receiver saw of one numbered stream: first and last seq, and every seq it missed.

    A seq is missed when a later one arrives first. Zenoh keeps one publisher's order on a path, so
    a seq at or below the newest (``backwards``) is a duplicate or a restarted sender, and does not
    un-miss anything.
    """

    first: int | None = None
    last: int | None = None
    received: int = 0
    backwards: int = 0
    missed: SeqRanges = field(default_factory=SeqRanges)

    def see(self, seq: int) -> None:
        self.received += 1
        last = self.last
        if last is None:
            self.first = self.last = seq
        elif seq == last + 1:
            self.last = seq
        elif seq > last:
            self.missed.add(last + 1, seq - 1)
            self.last = seq
        else:
            self.backwards += 1

    def as_dict(self) -> dict[str, Any]:
        """Totals since start and the missed ranges not yet taken (the log is left as it is)."""
        return {"first": self.first, "last": self.last, "received": self.received, "missing": self.missed.count,
                "backwards": self.backwards, "ranges": self.missed.ranges, "unlisted": self.missed.unlisted}

    def take(self) -> dict[str, Any]:
        """:meth:`as_dict`, for a stats message; the next call lists only the ranges missed after it."""
        out = self.as_dict()
        self.missed.take()
        return out


@dataclass
class Log:
    """One receiver's log, assembled from the windows of :meth:`SeqGaps.take` (or a live one)."""

    first: int | None = None
    last: int | None = None
    missing: set[int] = field(default_factory=set)
    unlisted: int = 0

    @classmethod
    def of(cls, windows: Iterable[dict[str, Any] | None]) -> Log:
        """Join the stats windows of one log (``None`` entries, from windows without it, skipped)."""
        log = cls()
        for w in windows:
            if not w or w.get("first") is None:
                continue
            log.first = w["first"] if log.first is None else min(log.first, w["first"])
            log.last = w["last"] if log.last is None else max(log.last, w["last"])
            log.missing.update(_expand(w.get("ranges", ())))
            log.unlisted += w.get("unlisted", 0)
        return log

    @classmethod
    def dropped(cls, windows: Iterable[dict[str, Any] | None]) -> Log:
        """Join the windows of a :class:`SeqRanges` log (the proxy's ``loss_seq``) into ``missing``."""
        log = cls()
        for w in windows:
            if w:
                log.missing.update(_expand(w.get("ranges", ())))
                log.unlisted += w.get("unlisted", 0)
        return log


def _expand(ranges: Iterable[list[int]]) -> Iterator[int]:
    for a, b in ranges:
        yield from range(a, b + 1)


#: Where :func:`attribute` puts a seq, in the order of the path.
PLACES = ("publisher", "to proxy", "proxy loss (configured)", "proxy publisher", "to site", "monitor only",
          "inconsistent")


def attribute(site: Log, proxy_in: Log, proxy_dropped: Log, monitor_src: Log | None = None,
              monitor_link: Log | None = None) -> dict[str, Any]:
    """Put every seq that some observer missed on one stream's path in one place.

    The path: the sender publishes ``<site>/state``; the proxy receives it (``proxy_in``), drops what
    its configured loss draws (``proxy_dropped``: the seqs it dropped, as a log's ``missing``) and
    republishes the rest on ``link/<site>/state``, which the other site receives (``site``). A monitor
    beside the router may watch both streams (``monitor_src``, ``monitor_link``).

    Places, for a seq in the span every log covers:
        ``publisher``: neither the proxy nor the monitor got it (without a monitor: the proxy did not),
        i.e. it never left the sender's session, or was lost on every hop out of it.
        ``to proxy``: the monitor got it, the proxy did not: lost on the hop to the proxy or at its
        subscriber.
        ``proxy loss (configured)``: dropped by the loss the proxy was told to apply (not a fault).
        ``proxy publisher``: the proxy got and kept it, but neither the site nor the monitor got it
        on the link stream.
        ``to site``: the monitor got it on the link stream, the site did not.
        ``monitor only``: only a monitor missed it (the observer's loss, not the system's).
        ``inconsistent``: a seq the site got that the proxy never had, or the proxy dropped (a log is
        wrong; never expected).

    Returns:
        ``span`` (first, last seq judged), ``messages`` (their number), ``lost`` (seqs the site
        missed, configured drops excluded), ``unlisted`` (seqs beyond the logs' range bound, not
        attributable), a count per place (``places``) and the seqs of each (``seqs``).
    """
    logs = [lg for lg in (site, proxy_in, monitor_src, monitor_link) if lg is not None]
    if any(lg.first is None for lg in logs):
        return {"span": None, "messages": 0, "lost": 0, "unlisted": 0, "places": dict.fromkeys(PLACES, 0),
                "seqs": {p: [] for p in PLACES}}
    lo, hi = max(lg.first for lg in logs), min(lg.last for lg in logs)
    places = dict.fromkeys(PLACES, 0)
    seqs: dict[str, list[int]] = {p: [] for p in PLACES}

    def inside(s: set[int]) -> set[int]:
        return {x for x in s if lo <= x <= hi}

    at_site, at_proxy, dropped = inside(site.missing), inside(proxy_in.missing), inside(proxy_dropped.missing)
    at_src = inside(monitor_src.missing) if monitor_src is not None else None
    at_link = inside(monitor_link.missing) if monitor_link is not None else None
    for seq in sorted(at_site | at_proxy | dropped | (at_src or set()) | (at_link or set())):
        if seq not in at_site:
            place = "inconsistent" if seq in at_proxy or seq in dropped else "monitor only"
        elif seq in at_proxy:
            place = "publisher" if at_src is None or seq in at_src else "to proxy"
        elif seq in dropped:
            place = "proxy loss (configured)"
        elif at_link is None or seq in at_link:
            place = "proxy publisher"
        else:
            place = "to site"
        places[place] += 1
        seqs[place].append(seq)
    unlisted = site.unlisted + proxy_in.unlisted + proxy_dropped.unlisted
    return {"span": (lo, hi), "messages": hi - lo + 1 if hi >= lo else 0,
            "lost": len(at_site) - places["proxy loss (configured)"], "unlisted": unlisted, "places": places,
            "seqs": seqs}


#: The two paths of a run: (name, the proxy's direction, the receiving site, its ``feed`` name for the input).
PATHS = (("master → slave", "master/state", "slave", "master"), ("slave → master", "slave/state", "master", "slave"))


def attribute_paths(stats: dict[str, list[dict[str, Any]]], monitors: dict[str, tuple[Log, Log]] | None = None
                    ) -> dict[str, dict[str, Any]]:
    """:func:`attribute` for both paths, from the services' stats windows (by service name).

    Args:
        stats: Every stats window of ``master``, ``slave`` and ``netem`` received during the run.
        monitors: Per proxy direction (``master/state``, ``slave/state``), a monitor's logs of the
            source and the link stream, if one watched.
    """
    out = {}
    for name, direction, receiver, what in PATHS:
        site = Log.of(w.get("gaps", {}).get(what) for w in stats.get(receiver, []))
        proxy_in = Log.of(w.get(direction, {}).get("input_seq") for w in stats.get("netem", []))
        dropped = Log.dropped(w.get(direction, {}).get("loss_seq") for w in stats.get("netem", []))
        src, link = (monitors or {}).get(direction, (None, None))
        out[name] = attribute(site, proxy_in, dropped, src, link)
    return out
