"""Sessions: one policy per robot, stepped once per control cycle (docs/design.md §7).

Two kinds of answer, chosen at session creation (:class:`CorrectionAnswers` for the
correction policies, :class:`SkillAnswers` for the human-skill policy); everything else —
the seq rules, the never-crash rule, latency — is the one :meth:`LiveSession.step`.

The registry lives in memory in the event loop's thread; a step touches no database, no
disk and no lock. Per cycle:

- ``seq`` must increase. A repeat of the last ``seq`` is answered again from a cache and
  not integrated twice; an older ``seq`` gets the last correction flagged ``stale``.
- A gap (missed cycles) is integrated over the elapsed ``t`` by the policy itself, up to
  its ``limits.max_gap_cycles`` (flag ``gap`` beyond).
- A ``t`` more than :attr:`LiveSession.max_time_jump` s after the last cycle's is refused
  (422 naming ``t``) and changes nothing: one bad clock value cannot leave the session
  answering ``stale`` for ever. The first cycle is held to the same window from the clock's
  start 0 (its ``t`` within ±``max_time_jump``).
- Corrections are bounded by the policy's output clamp (flag ``clamped``), whatever the
  policy: :mod:`lfd_deburr.control.limits`.
- Never crash: the policy's own guarded step (:class:`lfd_deburr.control.base.GuardedStep`)
  answers a failing or non-finite law with the last answer flagged ``model_error``; the
  session only catches a policy object that raises despite that contract (same answer).

Messages are read and answers written with orjson (C, shortest round-trip floats: the
numbers a client reads back are the policy's, bit for bit); a message orjson refuses is read
again by the standard library, whose errors name what is wrong.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import secrets
import time
from array import array

import numpy as np
import orjson
from starlette.concurrency import run_in_threadpool

from lfd_deburr.control import Flag, Measurement, flag_names
from lfd_deburr.control.base import FLAG_SETS
from lfd_deburr.learning.ilc import beyond_range_report
from service.problems import Problem, title
from service.schemas import MAX_SEQ, StepIn

__all__ = [
    "LiveSession",
    "SessionRegistry",
    "StepError",
    "parse_step",
    "parse_step_full",
    "mark_lost_sessions",
    "error_message",
    "readable_seq",
    "CorrectionAnswers",
    "SkillAnswers",
    "flag_totals",
    "may_close",
]

log = logging.getLogger("service")

#: The policy-step latency histogram of a session: 256 ns bins up to 4.19 ms, then one bin
#: per power of two. A cycle adds one count (no allocation); a summary reads the percentiles
#: off the cumulative counts in O(bins), whatever the session's size — a summary must never
#: cost time in proportion to the cycles served (the event loop serves the other cells).
LATENCY_SHIFT = 8
LATENCY_FINE = 1 << 14
LATENCY_BINS = LATENCY_FINE + 64
_COARSE_SHIFT = LATENCY_SHIFT + 14
#: flag names by bit set (the answers' ``flags``)
_FLAG_NAMES = tuple(flag_names(bits) for bits in range(FLAG_SETS))
_STALE = int(Flag.STALE)
_MODEL_ERROR = int(Flag.MODEL_ERROR)
_FLAG_BITS = [(f.name.lower(), int(f)) for f in Flag if f]
#: (flags, bit sets) 0/1: which bit sets carry each flag (one product counts them all)
_FLAG_MATRIX = np.array(
    [[1 if bits & bit else 0 for bits in range(FLAG_SETS)] for _, bit in _FLAG_BITS],
    dtype=np.int64,
)


def latency_bin_value_ns(b: int) -> float:
    """The latency (ns) a histogram bin stands for: the middle of a fine bin, the lower
    edge of a coarse one."""
    if b < LATENCY_FINE:
        return (b + 0.5) * (1 << LATENCY_SHIFT)
    return float(1 << (_COARSE_SHIFT + b - LATENCY_FINE - 1))


#: the step message's fields: those of the documented schema, one definition of both
_ALLOWED = frozenset(StepIn.model_fields)
#: the values of the optional message tag ``type``
_STEP_TYPES = ("step",)
_loads = orjson.loads
_dumps = orjson.dumps
_JSONDecodeError = orjson.JSONDecodeError
# tuple.__new__ builds the same object as NamedTuple's slower __new__ (benchmarks/README.md).
_new_measurement = functools.partial(tuple.__new__, Measurement)
_perf_ns = time.perf_counter_ns
_monotonic = time.monotonic
_NAN = math.nan


class StepError(Exception):
    """A step message that cannot be used: 422 with the offending field."""

    def __init__(self, field: str, detail: str, seq=None):
        self.field = field
        self.detail = detail
        self.seq = seq
        super().__init__(detail)

    def as_json(self) -> str:
        """The error as a stream message (problem fields plus ``type`` and ``seq``)."""
        return error_message(422, self.detail, self.field, self.seq)


def error_message(status: int, detail: str, field: str | None = None, seq=None) -> str:
    """A stream's error message: the problem+json fields of the same error over HTTP
    (``status``, ``title``, ``detail``, ``field``) plus ``type: "error"`` and the ``seq`` of
    the message refused (null when it could not be read)."""
    return json.dumps(
        {
            "type": "error",
            "seq": seq,
            "status": status,
            "title": title(status),
            "field": field,
            "detail": detail,
        }
    )


def readable_seq(d) -> int | None:
    """The ``seq`` of a decoded message when it is a valid one, else None."""
    seq = d.get("seq") if type(d) is dict else None
    return seq if type(seq) is int and 0 <= seq <= MAX_SEQ else None


def _reject_constant(name: str):
    raise StepError("body", f"{name} is not valid JSON (numbers must be finite)")


_decode = json.JSONDecoder(parse_constant=_reject_constant).decode


def _number(d: dict, key: str, seq) -> float:
    v = d[key]
    tv = type(v)
    if tv is float:
        if v - v != 0.0:  # inf (NaN cannot come from strict JSON)
            raise StepError(key, "must be a finite number", seq)
        return v
    if tv is int:
        try:
            return float(v)
        except OverflowError:
            raise StepError(key, "is too large", seq) from None
    raise StepError(key, f"must be a number, got {tv.__name__ if v is not None else 'null'}", seq)


def parse_step(raw) -> tuple:
    """Check one step message (JSON text or bytes).

    Returns
    -------
    (seq, t, fn, ft, wrench, orientation)
        ``fn``/``ft`` (N) or ``wrench`` (6 numbers) + ``orientation``; ``t`` in s.

    Raises
    ------
    StepError
        Naming the field.
    """
    return parse_step_full(raw)[:6]


def parse_step_full(raw) -> tuple:
    """:func:`parse_step` plus the optional path coordinate.

    Returns
    -------
    (seq, t, fn, ft, wrench, orientation, y)
        As :func:`parse_step`; ``y`` (mm) or NaN when the message has none.
    """
    try:
        d = _loads(raw)
    except _JSONDecodeError:  # read again for an error that says what is wrong
        d = _strict_decode(raw)
    if type(d) is not dict:
        raise StepError("body", "must be a JSON object {seq, t, fn, ft}")
    # Fast path for the message every cycle sends: exactly seq, t, fn (and ft), an int and
    # finite floats. Anything else takes the full checks below, which name the field.
    seq = d.get("seq")
    t = d.get("t")
    fn = d.get("fn")
    ft = d.get("ft", 0.0)
    y = d.get("y", 0.0)
    if (
        type(seq) is int
        and type(t) is float
        and type(fn) is float
        and type(ft) is float
        and type(y) is float
        and len(d) == 3 + ("ft" in d) + ("y" in d)
        and 0 <= seq <= MAX_SEQ
        and (t - t) + (fn - fn) + (ft - ft) + (y - y) == 0.0
    ):
        return seq, t, fn, ft, None, None, (y if "y" in d else _NAN)
    seq = readable_seq(d)  # named in every error below when it is readable
    if not d.keys() <= _ALLOWED:
        extra = sorted(set(d) - _ALLOWED)[0]
        raise StepError(extra, "unknown field", seq)
    if seq is None:  # an out-of-range integer is still named, so the client can match it
        bad = d.get("seq")
        raise StepError(
            "seq",
            "must be an integer 0 .. 2^63-1",
            bad if type(bad) is int and abs(bad) < 2**64 else None,
        )
    if "type" in d and d["type"] not in _STEP_TYPES:
        raise StepError("type", "must be 'step' (or be left out)", seq)
    if "t" not in d:
        raise StepError("t", "field required", seq)
    t = _number(d, "t", seq)
    y = _number(d, "y", seq) if "y" in d else _NAN
    if "fn" in d:
        fn = _number(d, "fn", seq)
        ft = _number(d, "ft", seq) if "ft" in d else 0.0
        if "wrench" in d or "orientation" in d:
            raise StepError("wrench", "give fn/ft or wrench + orientation, not both", seq)
        return seq, t, fn, ft, None, None, y
    if "wrench" not in d:
        raise StepError("fn", "field required (or wrench + orientation)", seq)
    if "ft" in d:
        raise StepError("ft", "give fn/ft or wrench + orientation, not both", seq)
    if "orientation" not in d:
        raise StepError("orientation", "field required with wrench", seq)
    wrench = d["wrench"]
    if type(wrench) is not list or len(wrench) != 6:
        raise StepError("wrench", "must be 6 numbers fx, fy, fz (N), tx, ty, tz (N·m)", seq)
    for i in range(6):
        _check_finite(wrench[i], f"wrench[{i}]", seq)
    orientation = d["orientation"]
    if type(orientation) is not list or len(orientation) != 3:
        raise StepError("orientation", "must be a 3×3 rotation or a 3-vector", seq)
    rows = [type(row) is list for row in orientation]
    if any(rows) and not all(rows):
        raise StepError("orientation", "must be a 3×3 rotation or a 3-vector, not a mix", seq)
    for i, row in enumerate(orientation):
        if type(row) is list:
            if len(row) != 3:
                raise StepError(f"orientation[{i}]", "must have 3 numbers", seq)
            for j in range(3):
                _check_finite(row[j], f"orientation[{i}][{j}]", seq)
        else:
            _check_finite(row, f"orientation[{i}]", seq)
    return seq, t, None, None, wrench, orientation, y


def _strict_decode(raw):
    """The standard library's reading of a message orjson refused (its error is clearer;
    it also takes integers beyond 64 bits, which the field checks then refuse by name)."""
    try:
        if type(raw) is not str:
            raw = raw.decode("utf-8")
        return _decode(raw)
    except StepError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise StepError("body", f"malformed JSON ({exc})") from None


def _check_finite(v, field: str, seq) -> None:
    if type(v) not in (int, float) or (type(v) is float and v - v != 0.0):
        raise StepError(field, "must be a finite number", seq)
    if type(v) is int and abs(v) > 1e300:
        raise StepError(field, "is too large", seq)


def _time_jump(t: float, t_last: float, window: float) -> str:
    """The detail of a step refused for its ``t`` (s): too far from the last cycle's, or,
    for the first cycle, from the session clock's start 0."""
    if t_last != t_last:
        return (
            f"is {t:.6g} s on the session's first cycle; a session's clock starts at 0 and "
            f"its first t must be within ±{window:g} s of it (a clock fault?)"
        )
    return (
        f"is {t - t_last:.6g} s after the last cycle's t = {t_last!r} "
        f"s; more than {window:g} s ahead is refused "
        "(a clock fault?): open a new session for a new pass"
    )


class CorrectionAnswers:
    """Answers of a correction policy (:class:`lfd_deburr.control.Policy`).

    ``advance(t, fn, ft, y)`` steps the policy (t in s, forces in N, y in mm or NaN) and
    returns ``(values, flag bits)``, ``values[:3]`` being ``(dz, dv, dx)``; ``render(seq,
    values, bits)`` is the answer text ``{seq, dz, dv, dx, flags}`` (dz, dx in mm, dv in
    deg). The values are finite: the policy's output clamp holds the last answer otherwise.
    A policy with a feedforward u(y) (:class:`lfd_deburr.learning.IteratePolicy`) is
    stepped at ``y``.
    """

    __slots__ = ("advance", "initial")

    #: the session's per-cycle log holds these answers (pass-log columns dz, dv, dx)
    logged = True

    def __init__(self, policy):
        policy_step = policy.step
        step_at = getattr(policy, "step_at", None)

        if step_at is None:

            def advance(t, fn, ft, y):
                c = policy_step(_new_measurement((t, fn, ft)))
                return c, c[3]  # flags: an IntFlag of the 8 bits, indexes like its int

        else:

            def advance(t, fn, ft, y):
                c = step_at(_new_measurement((t, fn, ft)), y)
                return c, c[3]

        self.advance = advance
        #: held before the first cycle: no correction
        self.initial = (0.0, 0.0, 0.0)

    @staticmethod
    def render(seq: int, values: tuple, bits: int) -> str:
        return _dumps(
            {
                "seq": seq,
                "dz": values[0],
                "dv": values[1],
                "dx": values[2],
                "flags": _FLAG_NAMES[bits],
            }
        ).decode()


class SkillAnswers:
    """Answers of the human-skill policy (:class:`lfd_deburr.skills.SkillPolicy`).

    ``advance(t, fn, ft, y)`` steps the skill (t in s, forces in N; y unused) and returns
    ``((p, dc, p_rate, dc_rate), flag bits)``; ``render`` gives ``{seq, p, dc, p_rate,
    dc_rate, flags}`` (p, dc in mm; rates in mm/s). The values are finite: the policy's
    reference clamp holds the last answer otherwise.
    """

    __slots__ = ("advance", "initial")

    #: a reference, not a correction: not in the pass-log format
    logged = False

    def __init__(self, policy):
        policy_step = policy.step

        def advance(t, fn, ft, y):
            p, dc, p_rate, dc_rate, flags, _phase = policy_step(t, fn, ft)
            return (p, dc, p_rate, dc_rate), int(flags) & (FLAG_SETS - 1)

        self.advance = advance
        #: held before the first cycle: the start of the movement, at rest
        self.initial = (float(policy.position), float(policy.depth), 0.0, 0.0)

    @staticmethod
    def render(seq: int, values: tuple, bits: int) -> str:
        return _dumps(
            {
                "seq": seq,
                "p": values[0],
                "dc": values[1],
                "p_rate": values[2],
                "dc_rate": values[3],
                "flags": _FLAG_NAMES[bits],
            }
        ).decode()


class LiveSession:
    """One open session: its policy, owner and per-cycle bookkeeping.

    Parameters
    ----------
    session_id : str
    policy : lfd_deburr.control.Policy or lfd_deburr.skills.SkillPolicy
    key_hash, key_id : str
        The key that opened the session; only it may step or close it.
    profile : calibration.profile.CalibrationProfile
        For ``wrench`` + ``orientation`` steps.
    info : dict
        Set-up facts returned to the client (policy, dt, tool offset, ...).
    answers : CorrectionAnswers or SkillAnswers, optional
        How the policy is stepped and its answer shaped; default
        ``CorrectionAnswers(policy)``.
    log_rows : int, optional
        Keep a per-cycle log of this many rows (:class:`lfd_deburr.learning.SessionLog`;
        correction policies only); None: no log.
    needs_y : bool
        Every step must send ``y`` (a session with learning ``iterate``): 422 naming ``y``.
    """

    __slots__ = (
        "id",
        "policy",
        "key_hash",
        "key_id",
        "profile",
        "info",
        "last_seq",
        "last_answer",
        "last",
        "cycles",
        "repeats",
        "stale",
        "flag_counts",
        "latency",
        "max_ns",
        "sum_ns",
        "opened",
        "last_active",
        "open",
        "status",
        "_advance",
        "_render",
        "t_last",
        "max_time_jump",
        "streaming",
        "log",
        "_log_write",
        "needs_y",
        "cell",
    )

    #: default for :attr:`max_time_jump` (s): a pause longer than this is a new pass
    MAX_TIME_JUMP_S = 60.0

    def __init__(
        self,
        session_id,
        policy,
        key_hash,
        key_id,
        profile,
        info,
        answers=None,
        log_rows: int | None = None,
        needs_y: bool = False,
    ):
        self.id = session_id
        self.policy = policy
        self.key_hash = key_hash
        self.key_id = key_id
        self.profile = profile
        self.info = info
        if answers is None:
            answers = CorrectionAnswers(policy)
        self._advance = answers.advance
        self._render = answers.render
        self.last_seq = -1
        self.last_answer = ""
        self.last = answers.initial
        self.cycles = 0
        self.repeats = 0
        self.stale = 0
        self.flag_counts = array("q", bytes(8 * FLAG_SETS))
        self.latency = array("q", bytes(8 * LATENCY_BINS))  # the histogram (counts)
        self.max_ns = 0
        self.sum_ns = 0
        self.opened = time.time()
        self.last_active = _monotonic()
        self.open = True
        self.status = "open"
        #: t (s) of the newest cycle the policy advanced to; NaN before the first
        self.t_last = math.nan
        #: largest accepted step of t ahead of :attr:`t_last` (s)
        self.max_time_jump = self.MAX_TIME_JUMP_S
        #: a WebSocket stream drives the session now (one at a time; HTTP steps refused)
        self.streaming = False
        #: the per-cycle log (docs/design.md §10), or None
        self.log = None
        if log_rows is not None and answers.logged:
            from lfd_deburr.learning.passlog import SessionLog

            self.log = SessionLog(log_rows)
        self._log_write = None if self.log is None else self.log.write
        self.needs_y = bool(needs_y)
        #: the cell it runs on (its calibration's cell_name; service.events' topics)
        self.cell = info.get("cell") or "default"

    def handle(self, raw) -> str:
        """One step message in (JSON text/bytes), the answer out (JSON text).

        Raises
        ------
        StepError
            For a message that cannot be used (422).
        """
        seq, t, fn, ft, wrench, orientation, y = parse_step_full(raw)
        if wrench is not None:
            fn, ft = self._forces(wrench, orientation, seq)
        return self.step(seq, t, fn, ft, y)

    def _forces(self, wrench, orientation, seq):
        from calibration.ft import process_forces_from_raw
        from lfd_deburr.errors import InputError

        try:
            fn, ft = process_forces_from_raw(wrench, orientation, self.profile)
            return float(fn), float(ft)
        except InputError as exc:
            raise StepError(
                exc.field if exc.field in ("wrench", "orientation") else "orientation",
                exc.message,
                seq,
            ) from None
        except (ValueError, TypeError, ArithmeticError) as exc:
            raise StepError("orientation", f"cannot use wrench/orientation ({exc})", seq) from None

    def step(self, seq: int, t: float, fn: float, ft: float, y: float = _NAN) -> str:
        """Advance one cycle (or answer a repeat / stale ``seq``); the answer's JSON text.

        ``t`` in s, ``fn``/``ft`` in N, ``y`` (mm, the path coordinate) or NaN."""
        self.last_active = _monotonic()
        if seq <= self.last_seq:
            if seq == self.last_seq:
                self.repeats += 1
                return self.last_answer
            self.stale += 1
            self.flag_counts[_STALE] += 1
            return self._render(seq, self.last, _STALE)
        t_last = self.t_last
        # the first cycle (t_last NaN) is held to the same window, from the clock's start 0
        if t - t_last > self.max_time_jump or (t_last != t_last and abs(t) > self.max_time_jump):
            raise StepError("t", _time_jump(t, t_last, self.max_time_jump), seq)
        if y != y and self.needs_y:
            raise StepError(
                "y",
                "field required: this session uses learning 'iterate', which reads the "
                "feedforward u(y) at the path coordinate y (mm) of every step",
                seq,
            )
        t0 = _perf_ns()
        try:
            values, bits = self._advance(t, fn, ft, y)
        except Exception:  # a policy raising despite its contract: hold the last answer
            values = self.last
            bits = _MODEL_ERROR
        elapsed = _perf_ns() - t0
        n = self.cycles
        b = elapsed >> LATENCY_SHIFT
        if b >= LATENCY_FINE:
            b = LATENCY_FINE + min(63, (elapsed >> _COARSE_SHIFT).bit_length())
        self.latency[b] += 1
        self.sum_ns += elapsed
        if elapsed > self.max_ns:
            self.max_ns = elapsed
        self.cycles = n + 1
        self.flag_counts[bits] += 1
        log_write = self._log_write
        if log_write is not None:
            log_write(seq, t, y, fn, ft, values[0], values[1], values[2], bits, elapsed)
        self.last = values
        self.last_seq = seq
        if not t <= t_last:  # advanced (or the first cycle: t_last is NaN)
            self.t_last = t
        answer = self._render(seq, values, bits)
        self.last_answer = answer
        return answer

    def summary(self) -> dict:
        """Cycles, repeats, flag counts and policy-step latency p50/p99/max (µs; the
        percentiles to the histogram's 0.256 µs below 4 ms). O(1) in the session's size."""
        counts = np.frombuffer(self.latency, dtype=np.int64)
        cumulative = np.cumsum(counts)
        n = int(cumulative[-1])
        if n:
            top = self.max_ns
            p50, p99 = (
                min(latency_bin_value_ns(int(np.searchsorted(cumulative, math.ceil(q * n)))), top)
                / 1000.0
                for q in (0.50, 0.99)
            )
            latency = {"p50": p50, "p99": p99, "max": top / 1000.0, "samples": n}
        else:
            latency = {"p50": 0.0, "p99": 0.0, "max": 0.0, "samples": 0}
        flags = flag_totals(self)
        return {
            "id": self.id,
            "status": self.status,
            "cycles": self.cycles,
            "repeats": self.repeats,
            "flags": flags,
            "latency_us": latency,
            "duration_s": time.time() - self.opened,
            **self.info,
            **(
                {}
                if self.log is None
                else {"log": {"rows": self.log.n, "dropped": self.log.dropped}}
            ),
            **(
                {}
                if self.info.get("beyond_range") is None
                else {
                    "beyond_range_share": beyond_range_report(
                        flags.get("extrapolating", 0), self.cycles, self.info["beyond_range"]
                    )
                }
            ),
        }


def flag_totals(session: LiveSession) -> dict[str, int]:
    """Cycles carrying each flag so far (flag name → count; flags never seen left out).
    O(flags × bit sets), whatever the session's size."""
    per_flag = _FLAG_MATRIX @ np.frombuffer(session.flag_counts, dtype=np.int64)
    return {name: int(c) for (name, _), c in zip(_FLAG_BITS, per_flag) if c}


def may_close(who, session: LiveSession) -> bool:
    """Whether the key ``who`` (a :class:`service.auth.Principal`) may close ``session``:
    the key that opened it, or an admin key (``DELETE /v1/sessions/{id}``, and OPC UA's
    ``CloseSession``)."""
    return who.role == "admin" or session.key_hash == who.key_hash


class SessionRegistry:
    """Open sessions by id (event-loop thread only).

    Parameters
    ----------
    idle_s : float
        Idle time (s) after which a session expires.
    max_sessions : int
        Most sessions open at once.
    max_per_key : int
        Most sessions one key may have open at once (one cell cannot lock out the others).
    """

    def __init__(self, idle_s: float, max_sessions: int, max_per_key: int | None = None):
        self.idle_s = idle_s
        self.max_sessions = max_sessions
        self.max_per_key = max_sessions if max_per_key is None else max_per_key
        self.sessions: dict[str, LiveSession] = {}
        #: summaries of closed sessions not stored yet (database down): id -> (status, summary)
        self.unsaved: dict[str, tuple[str, dict]] = {}
        #: the per-cycle logs of those sessions (stored as blobs with the summary)
        self.unsaved_logs: dict = {}

    def __len__(self) -> int:
        return len(self.sessions)

    @staticmethod
    def new_id() -> str:
        """A fresh unguessable session id."""
        return "ss_" + secrets.token_hex(12)

    def check_room(self, key_hash: str) -> None:
        """409 when the registry is full, 429 when this key has its quota open."""
        if len(self.sessions) >= self.max_sessions:
            raise Problem(409, f"{self.max_sessions} sessions are open already; close one first")
        mine = sum(1 for s in self.sessions.values() if s.key_hash == key_hash)
        if mine >= self.max_per_key:
            raise Problem(
                429,
                f"this key has {mine} sessions open, its quota is "
                f"{self.max_per_key}; close one first",
                "Authorization",
            )

    def add(self, session: LiveSession) -> None:
        """Register an open session (409/429 when there is no room, see :meth:`check_room`)."""
        self.check_room(session.key_hash)
        self.sessions[session.id] = session

    def owned(self, session_id: str, key_hash: str) -> LiveSession | None:
        """The open session if ``key_hash`` opened it, else None."""
        s = self.sessions.get(session_id)
        if s is None or s.key_hash != key_hash:
            return None
        return s

    async def close(self, state, session: LiveSession, status: str) -> dict:
        """Close ``session``; store and return its summary.

        The summary is returned even when the database cannot take it now: it is kept in
        :attr:`unsaved` and stored by :meth:`flush` (the sweeper retries)."""
        self.sessions.pop(session.id, None)
        session.open = False
        session.status = status
        summary = session.summary()
        self.unsaved[session.id] = (status, summary)
        if session.log is not None:
            self.unsaved_logs[session.id] = session.log
        await self.flush(state)
        return summary

    async def flush(self, state) -> None:
        """Store the summaries kept in :attr:`unsaved`; those that fail stay for later."""
        for session_id, (status, summary) in list(self.unsaved.items()):
            try:
                await run_in_threadpool(
                    _store_summary,
                    state,
                    session_id,
                    status,
                    summary,
                    self.unsaved_logs.get(session_id),
                )
            except Exception as exc:  # database down: keep it, say so once per attempt
                log.warning(
                    "session %s summary not stored yet (%s); will retry",
                    session_id,
                    type(exc).__name__,
                )
                return
            self.unsaved.pop(session_id, None)
            self.unsaved_logs.pop(session_id, None)

    async def expire(self, state) -> None:
        """Close sessions idle for longer than ``idle_s``; retry unsaved summaries."""
        now = _monotonic()
        for s in [s for s in self.sessions.values() if now - s.last_active > self.idle_s]:
            log.info("session %s expired after %.1f s idle", s.id, now - s.last_active)
            await self.close(state, s, "expired")
        if self.unsaved:
            await self.flush(state)

    async def close_all(self, state, reason: str) -> None:
        """Close every session (at shut-down)."""
        for s in list(self.sessions.values()):
            try:
                await self.close(state, s, "closed")
            except Exception:
                log.exception("closing session %s (%s)", s.id, reason)


def _store_summary(state, session_id: str, status: str, summary: dict, log=None) -> None:
    # the log first: a blob no row names yet is harmless, a row naming no blob is not
    from service import events
    from service.storage.models import SessionRow, utcnow

    log_sha = state.blobs.put_bytes(log.csv()) if log is not None else None
    publish = events.enabled(state.settings)
    # ordered with the alarm watcher's state events: the cell's idle comes last
    with events.ordered() if publish else contextlib.nullcontext(), state.db() as db:
        row = db.get(SessionRow, session_id)
        if row is not None:
            row.status = status
            row.summary = summary
            row.cycles = summary["cycles"]
            row.closed = utcnow()
            if log_sha is not None:
                row.log_sha256 = log_sha
            # the plant's session/closed and cell state, with the summary that says it
            if publish:
                for event in events.closed_events(state, session_id, status, summary):
                    events.record(db, state.settings, event)
            db.commit()


def mark_lost_sessions(state) -> None:
    """At start-up: sessions a previous server left open are gone; say so in the DB."""
    from sqlalchemy import select, update

    from service import events
    from service.storage.models import SessionRow, utcnow

    with state.db() as db:
        if events.enabled(state.settings):  # their cells are idle now (the retained state)
            cells = db.scalars(select(SessionRow.settings).where(SessionRow.status == "open"))
            for cell in sorted({(s or {}).get("cell") or "default" for s in cells}):
                events.record(db, state.settings, events.idle_state(cell))
        db.execute(
            update(SessionRow)
            .where(SessionRow.status == "open")
            .values(status="lost", closed=utcnow())
        )
        db.commit()
