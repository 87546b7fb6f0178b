"""The pass's state and one cycle's answer, after the reads (bridge module doc, steps 4–6).

:class:`PassState` holds what a pass remembers between controller packets — the
controller's address, its first and last counter, the bytes answered last, the force
now — and turns a cycle into the answer's bytes: the policy's step (or the F/T watchdog's
hold or release, :data:`STEP`, :data:`HOLD`, :data:`RELEASE`), the mapping into the
controller's frame, the relative increment, the encoder. Every protocol and policy runs
through it.

For the cycle most cells run — RSI or EGM pose answers, a Net F/T sensor and a DMP-L /
DMP-AL compensator — :func:`compiled_cycle` builds the compiled twin (``_cycle.c``, in the same
extension as :mod:`~lfd_deburr.cell.wire`): the same state and :meth:`PassState.answer`,
plus ``fast(got)``, which serves a canonical packet with a fresh record from receive to
send without entering the interpreter. The twin is built from the very numbers the Python
objects use (:meth:`~lfd_deburr.control.compensator.DeflectionCompensator.law_constants`,
:meth:`~lfd_deburr.control.limits.OutputClamp.bounds`, :meth:`~lfd_deburr.force_models.table.ForceTable.tabulated`,
:meth:`~lfd_deburr.cell.frames.WrenchToForces.count_coefficients`) and transcribes their
arithmetic operation for operation; ``tests/test_cell_cycle.py`` holds it to them bit for
bit, clamp included. While a pass runs on the twin, the policy object itself is not
stepped (its state is the twin's); the bridge resets both at the start of a pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from lfd_deburr.cell import wire
from lfd_deburr.cell.frames import CorrectionFrame, WrenchToForces
from lfd_deburr.control.base import Correction, Measurement, Policy
from lfd_deburr.control.compensator import DeflectionCompensator
from lfd_deburr.force_models.table import ForceTable

__all__ = [
    "STEP",
    "HOLD",
    "RELEASE",
    "PassState",
    "compiled_cycle",
    "ACCEPT",
    "RESYNC",
    "OLD",
    "WRONG",
    "JUMP",
    "JUMP_SLACK",
    "PERIOD_GAIN",
    "counter_verdict",
]

#: :meth:`PassState.answer` modes: the policy steps; the last correction is held (the F/T
#: sample is older than ``ft_hold_s``); the correction is released toward 0 at the rate
#: limit (older than ``ft_ramp_s``).
STEP, HOLD, RELEASE = 0, 1, 2

#: :func:`counter_verdict`'s verdicts on a new controller counter (IPOC / seqno): stepped
#: (continues the sequence; RESYNC: continues a new sequence the last packet began), or
#: answered with a hold and neither stepped nor logged: older than the last accepted one,
#: ahead by a non-multiple of the step (EGM: ``tm`` ran backwards), far ahead of the clock.
ACCEPT, RESYNC, OLD, WRONG, JUMP = 0, 1, 2, 3, 4
#: A counter more than ``2·n + JUMP_SLACK`` steps ahead while the clock saw n cycles is a
#: jump (100 ms of IPOC at 4 ms beyond twice the time that passed).
JUMP_SLACK = 25
#: The measured period follows single-step arrival intervals with this gain (≈ 256 cycles,
#: 1 s at 4 ms: a busy host's jitter moves it by far less than the 5 % that matter).
PERIOD_GAIN = 1.0 / 256.0
_HALF32 = 1 << 31


def _ahead(counter: int, base: int, egm: bool) -> int:
    """How far ``counter`` is ahead of ``base`` (negative: behind); EGM's seqno is uint32
    and wraps."""
    if egm:
        d = (counter - base) & 0xFFFFFFFF
        return d - (1 << 32) if d >= _HALF32 else d
    return counter - base


def counter_verdict(
    st, counter: int, arrival: float, tm: int, step: int, egm: bool, dt: float
) -> tuple:
    """Judge a controller packet's counter against the pass's sequence, and advance the
    pass's clock when it is stepped: ``(verdict, t)`` with ``t`` the law's time (s).

    The counter (IPOC in ms, +``step`` per cycle; EGM seqno, +1) is data, not the clock:
    the law's time advances per stepped cycle by n cycles, n = max(1, min(the cycles the
    arrival clock saw, the steps the counter made)), a cycle being the configured ``dt``
    (s) while the measured packet period (``st.period``) agrees with it to 5 %, else the
    measured period (a controller running another cycle than configured). So the time
    never runs backwards, no counter can freeze it, and on a controller that keeps its
    cycle the law integrates exactly what it does in the simulator. A packet that does not continue the sequence (:data:`OLD`,
    :data:`WRONG`, :data:`JUMP`) leaves the state as it was except ``st.pending``: when the
    next packet continues from it, the sequence is taken over (:data:`RESYNC`). The same
    arithmetic, operation for operation, is ``_cycle.c``'s ``continues`` (its fast path
    takes only :data:`ACCEPT` with nothing pending).

    ``st`` is a :class:`PassState` or the compiled twin (``last_counter``, ``last_arrival``
    s, ``law_t`` s, ``period`` s, ``last_tm`` ms, ``pending``). ``tm``: EGM's header.tm (ms;
    0 for RSI).
    """
    last = st.last_counter
    if last is None:  # the pass's first packet: t = 0
        st.last_counter, st.last_arrival, st.law_t, st.last_tm = counter, arrival, 0.0, tm
        st.pending = None
        return ACCEPT, 0.0
    period = st.period
    cycles = math.floor((arrival - st.last_arrival) / period + 0.5)
    verdict = _judge(_ahead(counter, last, egm), cycles, step)
    if verdict == ACCEPT and egm and _ahead(tm, st.last_tm, True) < 0:
        verdict = WRONG
    steps = _ahead(counter, last, egm) // step
    if verdict != ACCEPT:
        pending = st.pending
        if pending is not None:
            p_counter, p_arrival, p_tm = pending
            p_cycles = math.floor((arrival - p_arrival) / period + 0.5)
            if _judge(_ahead(counter, p_counter, egm), p_cycles, step) == ACCEPT and not (
                egm and _ahead(tm, p_tm, True) < 0
            ):
                verdict, steps = RESYNC, cycles  # the old sequence says nothing of time
        if verdict != RESYNC:
            st.pending = (counter, arrival, tm)
            return verdict, st.law_t
    n = max(1, min(cycles, steps))
    t = st.law_t + n * (dt if abs(period - dt) <= 0.05 * dt else period)
    if steps == 1 and verdict == ACCEPT:
        interval = arrival - st.last_arrival
        if 0.5 * period < interval < 1.5 * period:
            st.period = period + (interval - period) * PERIOD_GAIN
    st.last_counter, st.last_arrival, st.law_t, st.last_tm = counter, arrival, t, tm
    st.pending = None
    return verdict, t


def _judge(ahead: int, cycles: int, step: int) -> int:
    if ahead <= 0:
        return OLD
    if ahead % step:
        return WRONG
    if ahead // step > 2 * max(cycles, 1) + JUMP_SLACK:
        return JUMP
    return ACCEPT


class PassState:
    """A pass's state and its answers, in Python (any protocol, any policy).

    Parameters
    ----------
    policy : Policy
        Stepped on (t s, fn N, ft N); its hold / release serve the watchdog's modes.
    to_frame : callable
        ``(dz mm, dv deg, dx mm) → (X, Y, Z, A, B, C)`` (:meth:`CorrectionFrame.to_frame`).
    encode : callable
        ``(counter, packet, out) → bytes``, ``out`` the six frame values to send.
    relative : bool
        Send the increment since the last answer (rounded to the wire's 1e-6) rather than
        the full value.
    counters : dict
        The bridge's counters (``tilt_dropped`` counted here).
    path : callable, optional
        ``t (s) → y (mm)``: a policy with ``step_at`` (feedforward u(y)) is stepped there.
    path_only : bool
        The answer carries no orientation (EGM path correction): dv is not sent.
    dt : float
        The configured controller cycle (s): the measured period's start.

    Attributes
    ----------
    controller : int or None
        :func:`~lfd_deburr.cell.wire.address_key` of the controller (set by its first
        well-formed packet).
    last_counter : int or None
        The counter (IPOC / seqno) of the last stepped packet.
    last_answer : bytes
        What was answered to ``last_counter`` (a repeat is answered with it again).
    fn, ft : float
        The force now (N; NaN before the first sample).
    ft_time, packet_time : float
        Monotonic s the force and the controller's last packet came.
    correction : Correction
        What the last cycle answered (process frame).
    last_arrival, law_t, period : float
        Monotonic s the last stepped packet came, the law's time then (s) and the measured
        packet period (s; the configured ``dt`` at the start): :func:`counter_verdict`.
    last_tm : int
        EGM: ``header.tm`` (ms) of the last stepped packet.
    pending : tuple or None
        ``(counter, arrival s, tm)`` of a packet that broke the sequence (a resync
        candidate).
    rdt_seq : int or None
        ``rdt_sequence`` of the last valid Net F/T record (None: the next one is taken).
    sensor_ok : bool
        False from an invalid sensor record until the next valid one (flag
        ``sensor_error``).
    last_sent : float
        Monotonic s the last answer left (−inf before the first).
    """

    __slots__ = (
        "controller",
        "last_counter",
        "last_answer",
        "fn",
        "ft",
        "ft_time",
        "packet_time",
        "correction",
        "last_arrival",
        "law_t",
        "period",
        "last_tm",
        "pending",
        "rdt_seq",
        "sensor_ok",
        "last_sent",
        "_dt",
        "_policy",
        "_to_frame",
        "_encode",
        "_relative",
        "_counters",
        "_path",
        "_path_only",
        "_sent",
    )

    def __init__(
        self,
        policy: Policy,
        to_frame: Callable[[float, float, float], tuple],
        encode: Callable[[int, Any, tuple], bytes],
        relative: bool,
        counters: dict,
        path: Callable[[float], float] | None = None,
        path_only: bool = False,
        dt: float = 0.004,
    ) -> None:
        self._dt = float(dt)
        self._policy = policy
        self._to_frame = to_frame
        self._encode = encode
        self._relative = bool(relative)
        self._counters = counters
        self._path = path
        self._path_only = bool(path_only)
        self.packet_time = 0.0
        self.reset()

    def reset(self) -> None:
        """The start of a pass: the policy reset, no controller, no force, nothing sent."""
        self._policy.reset()
        self.controller = self.last_counter = None
        self.last_answer = b""
        self.fn = self.ft = float("nan")
        self.ft_time = -float("inf")
        self.correction = Correction()
        self.last_arrival = self.law_t = 0.0
        self.period = self._dt
        self.last_tm = 0
        self.pending = self.rdt_seq = None
        self.sensor_ok = True
        self.last_sent = -float("inf")
        self._sent = (0.0,) * 6  # relative: the sum of what was sent, at the wire's resolution

    def answer(self, mode: int, counter: int, packet: Any, t: float, fn: float, ft: float) -> bytes:
        """The answer's bytes for one cycle: ``mode`` (:data:`STEP` at (t s, fn N, ft N),
        :data:`HOLD`, :data:`RELEASE`), mapped into the frame, relative or absolute, encoded
        with ``counter`` (and the controller's ``packet``, for EGM)."""
        policy = self._policy
        if mode == RELEASE:
            c = policy.release()
        elif mode == HOLD:
            c = policy.hold()
        elif self._path is not None:
            c = policy.step_at(Measurement(t, fn, ft), self._path(t))  # type: ignore[attr-defined]
        else:
            c = policy.step_values(t, fn, ft)
        self.correction = c
        if self._path_only:  # a path correction carries no orientation
            if c[1] != 0.0:
                self._counters["tilt_dropped"] += 1
            values = self._to_frame(c[0], 0.0, c[2])
        else:
            values = self._to_frame(c[0], c[1], c[2])
        if self._relative:
            # the increment as the wire carries it (1e-6), measured from the sum of what
            # was sent, so the controller's running sum never drifts from the correction
            out = tuple(round(v - p, 6) for v, p in zip(values, self._sent))
            self._sent = tuple(p + o for p, o in zip(self._sent, out))
        else:
            out = values
        return self._encode(counter, packet, out)


def _table(table: ForceTable) -> tuple:
    values, n, scale, std = table.tabulated()
    return values, n, scale, std, table.two_inputs


def compiled_cycle(
    policy: Policy,
    frame: CorrectionFrame,
    forces: WrenchToForces,
    counts_per_force: float,
    template: tuple | None,
    relative: bool,
    fd: int,
    ft_hold_s: float,
    ft_ramp_s: float,
    counter_step: int = 4,
    dt: float = 0.004,
) -> Any | None:
    """The compiled twin of :class:`PassState` for an RSI or EGM (pose answers) cell with
    a DMP-L / DMP-AL ``policy``, or None where there is none (the module not built, another
    policy or a subclass, a table that is not a :class:`ForceTable`).

    Parameters
    ----------
    policy, frame, relative
        As for :class:`PassState`; the twin copies the policy's numbers and limits.
    forces, counts_per_force
        The Net F/T record's counts → (fn, ft) (N).
    template : (parts, order) or None
        RSI: the answer's template (:class:`~lfd_deburr.cell.rsi.SenEncoder`'s ``parts``,
        and the frame value each slot takes, 0..5 for X … C). None: EGM, whose answers are
        ``EgmSensor`` poses (:func:`~lfd_deburr.cell.egm.encode_sensor`).
    fd : int
        The controller socket ``fast`` answers on; −1: no fast path (the force comes in
        the controller's packet, or no F/T socket).
    ft_hold_s, ft_ramp_s : float
        The F/T watchdog's ages (s): hold, then release.
    counter_step, dt : int, float
        The counter's step per cycle (IPOC ms; EGM 1) and the configured cycle (s), for
        :func:`counter_verdict`.
    """
    if wire.Cycle is None or type(policy) is not DeflectionCompensator:
        return None
    tables = (policy.deflection, policy.deviation)
    if any(t is not None and type(t) is not ForceTable for t in tables):
        return None
    clamp = policy.output_clamp.bounds()
    r = frame.process_to_frame
    scale, f0, rz, ry = forces.count_coefficients(counts_per_force)
    parts, order = template if template is not None else ((b"", b""), ())
    return wire.Cycle(
        guard=(policy.dt, policy.max_elapsed),
        law=policy.law_constants(),  # by name: the twin refuses a key it does not read
        table_z=_table(policy.deflection),
        table_v=None if policy.deviation is None else _table(policy.deviation),
        clamp=clamp,
        frame=(*r[0], *r[1], *r[2], 1.0 if frame.tcp == "tip" else 0.0, *frame.tool_offset),
        forces=(scale, *f0, *rz, *ry),
        parts=tuple(parts),
        order=tuple(order),
        relative=bool(relative),
        fd=int(fd),
        watchdog=(float(ft_hold_s), float(ft_ramp_s)),
        counting=(int(counter_step), float(dt), JUMP_SLACK, PERIOD_GAIN),
        egm=template is None,
    )
