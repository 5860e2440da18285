"""Key expressions of every stream, under one configurable prefix.

One place names the keys so that a typo cannot make a service publish where nobody listens.
The proxy is the only bridge between a raw key (``master/state``) and its link key
(``link/master/state``): master and slave never subscribe to each other's raw keys, so no
Zenoh topology (gossip, direct peer links) can route traffic around the delay.
"""

from __future__ import annotations

from dataclasses import dataclass

_FORBIDDEN = ("*", "$", "?", "#", "//")


@dataclass(frozen=True)
class Keys:
    """The key expressions of one deployment.

    Attributes:
        prefix: First chunk(s) of every key, e.g. ``teleop`` or ``lab2/teleop``; several
            deployments share one Zenoh network by using different prefixes.
    """

    prefix: str = "teleop"

    def __post_init__(self) -> None:
        p = self.prefix
        if not p or p.startswith("/") or p.endswith("/") or any(s in p for s in _FORBIDDEN):
            raise ValueError(f"prefix {p!r}: must be a non-empty key without wildcards or edge slashes")

    def _k(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def master_state(self) -> str:
        """Raw master state, as published by the master."""
        return self._k("master/state")

    @property
    def link_master_state(self) -> str:
        """Master state after the channel: what the slave subscribes to."""
        return self._k("link/master/state")

    @property
    def slave_state(self) -> str:
        """Raw slave state, as published by the slave."""
        return self._k("slave/state")

    @property
    def slave_truth(self) -> str:
        """The simulated slave's ground truth (evaluation only: no controller or proxy reads it)."""
        return self._k("slave/truth")

    @property
    def link_slave_state(self) -> str:
        """Slave state after the channel: what the master subscribes to."""
        return self._k("link/slave/state")

    @property
    def operator_command(self) -> str:
        """Operator commands to the master (web UI or scripts)."""
        return self._k("operator/command")

    @property
    def netem_config(self) -> str:
        """Queryable (get/put JSON) of the delay proxy's settings."""
        return self._k("netem/config")

    @property
    def all_stats(self) -> str:
        """Matches every service's statistics stream."""
        return self._k("*/stats")

    @property
    def all_alive(self) -> str:
        """Matches every service's liveliness token."""
        return self._k("alive/*")

    def stats(self, service: str) -> str:
        """Once-a-second statistics of ``service`` (``master``, ``slave``, ``netem``...)."""
        return self._k(f"{_chunk(service)}/stats")

    @property
    def slave_config(self) -> str:
        """Run-time settings of the slave (JSON: wall, observer, controller, reset)."""
        return self._k("slave/config")

    @property
    def master_config(self) -> str:
        """Run-time settings of the master (JSON: controller, reset)."""
        return self._k("master/config")

    @property
    def replay_clock(self) -> str:
        """A player's position (JSON at 10 Hz) while ``teleop replay`` plays under this prefix."""
        return self._k("replay/clock")

    @property
    def replay_control(self) -> str:
        """Commands to a player (JSON put: ``play``, ``seek``, ``speed``)."""
        return self._k("replay/control")

    def step(self, site: str) -> str:
        """Lockstep clock: the proxy's ``Step`` messages to ``site`` (``master`` or ``slave``)."""
        return self._k(f"clock/{_chunk(site)}")

    def last_step(self, site: str) -> str:
        """Lockstep clock: queryable of the last step ``site`` has done (a restarted proxy asks)."""
        return self._k(f"clock/{_chunk(site)}/last")

    def alive(self, service: str) -> str:
        """Liveliness token key of ``service``."""
        return self._k(f"alive/{_chunk(service)}")


def _chunk(name: str) -> str:
    if not name or "/" in name or any(s in name for s in _FORBIDDEN):
        raise ValueError(f"service name {name!r}: must be one key chunk without wildcards")
    return name
