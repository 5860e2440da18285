"""What the master site and the slave site say to each other: the only coupling between them.

The same structs travel in process (``teleop experiment``, fields hold numpy arrays) and over
Zenoh (encoded with msgpack, fields become lists). As in Drake's hardware_sim, the line between
simulation and hardware is this message bus: :class:`MasterState` and :class:`SlaveState` hold
what a real master and slave could publish (measurements, the controller's own signals); the
simulator's ground truth travels apart, as :class:`SlaveTruth` on an evaluation stream of its own,
which no controller and no proxy reads.

Every message carries ``version``, a sequence number ``seq`` and the sender's clock ``t_send``.
The ``echo_*`` fields let a site measure the round trip on its own clock, so no clock
synchronisation between hosts is ever assumed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import msgspec

# 2: the slave's ground truth (eval_q, ...) left SlaveState for SlaveTruth.
SCHEMA_VERSION = 2

Vector = Sequence[float]


class MasterState(msgspec.Struct, kw_only=True, array_like=True):
    """Published by the master site every tick (key ``<prefix>/master/state``).

    Attributes:
        q, dq, ddq: Master joint position, velocity, acceleration (rad, rad/s, rad/s^2).
        tau_h: ``J_m^T f_h``, the operator's force mapped to the joints (N m).
        tau_f: ``J_m^T K_f f_e^d``, the reflected force the master applied (N m); its ``f_e^d``
            is what the slave reads back as ``f_e^dd`` (eq. 9).
        f_h: Operator force in task space.
        f_e_echo: The delayed slave force ``f_e^d`` the master used this tick.
        u: Master joint torque ``u_m`` (for evaluation and plots).
        echo_seq, echo_t_send: ``seq``/``t_send`` of the slave message used (-1 / nan if none).
        w: Wave variable ``u_m`` sent to the slave (``wave`` controller; empty otherwise).
        e_in: Energy the master has put into the channel so far, per joint (``tdpa``: the
            reference the slave's passivity controller must not exceed; empty otherwise).
        e_out: Energy the channel has delivered to the master so far, per joint (``tdpa``).
        tau_port: Torque the channel's coupling applied to the master this tick (N m), for the
            two-port energy of the evaluation; every controller fills it.
        f_fb: The force reflected to the operator (task space): what the operator feels from the
            remote side.
    """

    version: int = SCHEMA_VERSION
    seq: int
    t_send: float
    q: Vector
    dq: Vector
    ddq: Vector
    tau_h: Vector
    tau_f: Vector
    f_h: Vector
    f_e_echo: Vector
    u: Vector = ()
    echo_seq: int = -1
    echo_t_send: float = math.nan
    # Added after version 1's first layout, at the end and with defaults, so that decoding by
    # position still reads older messages.
    w: Vector = ()
    e_in: Vector = ()
    e_out: Vector = ()
    tau_port: Vector = ()
    f_fb: Vector = ()


class SlaveState(msgspec.Struct, kw_only=True, array_like=True):
    """Published by the slave site every tick (key ``<prefix>/slave/state``).

    What a real slave could publish: its measurements, what its controller tracked and computed.
    The master reads ``q``, ``dq_hat``, ``f_e`` and the echo; the rest is for plots and records.

    Attributes:
        q: Measured (encoder) joint position.
        f_e: Measured contact force in task space (force sensor), reflected to the master.
        hold: True while the watchdog holds the slave because master messages stopped.
        q_ref: ``K_p q_m^d``, the delayed reference the controller tracked this tick.
        dq_hat, ddq_hat: The estimator's velocity and acceleration (what the controller used).
        dq_fd: The finite-difference + low-pass baseline's velocity, computed alongside.
        u: Slave joint torque applied (after saturation).
        I_e, Omega: Impedance residual (eq. 7) and integral sliding variable (eq. 11).
        observer_converged: The observer's gates of eq. 42 are all on.
        w: Wave variable ``v_s`` sent back to the master (``wave``; empty otherwise).
        e_in, e_out: Energy the slave has put into / taken out of the channel, per joint (``tdpa``).
        tau_port: Torque the channel's coupling applied to the slave this tick (N m).
    """

    version: int = SCHEMA_VERSION
    seq: int
    t_send: float
    q: Vector
    f_e: Vector
    hold: bool = False
    q_ref: Vector
    dq_hat: Vector
    ddq_hat: Vector
    dq_fd: Vector
    u: Vector
    I_e: Vector
    Omega: Vector
    observer_converged: bool = True
    echo_seq: int = -1
    echo_t_send: float = math.nan
    w: Vector = ()
    e_in: Vector = ()
    e_out: Vector = ()
    tau_port: Vector = ()


class SlaveTruth(msgspec.Struct, kw_only=True, array_like=True):
    """The simulator's ground truth at the slave, for evaluation only (key ``<prefix>/slave/truth``).

    No real robot publishes this: it is what the metrics and plots judge the slave's measurements
    and estimates against. ``seq`` and ``t_send`` are those of the :class:`SlaveState` of the same tick.

    Attributes:
        q, dq, ddq: The slave's true joint position, velocity, acceleration.
        f_e: The true contact force in task space (the force sensor measures it with noise).
    """

    version: int = SCHEMA_VERSION
    seq: int
    t_send: float
    q: Vector
    dq: Vector
    ddq: Vector
    f_e: Vector


SignalKind = Literal["off", "coupling", "sine", "random", "step", "chirp"]


class OperatorCommand(msgspec.Struct, kw_only=True, array_like=True):
    """From the operator (web UI or a script) to the master (key ``<prefix>/operator/command``).

    Attributes:
        kind: ``coupling`` pulls the master's end effector to ``target`` through a virtual
            spring-damper; the others select a preset force signal with ``amplitude`` (task
            space, per axis), ``frequency_hz`` and ``seed``; ``off`` applies no force.
        target: Task-space target of the virtual coupling.
    """

    version: int = SCHEMA_VERSION
    seq: int
    t_send: float
    kind: SignalKind = "off"
    target: Vector = ()
    amplitude: Vector = ()
    frequency_hz: float = 0.5
    seed: int = 0
