"""The cell bridge: one robot controller (RSI or EGM) + one F/T sensor (Net F/T) over UDP,
the policy in-process, one pass log.

Per controller packet (the controller's cycle is the bridge's cycle):

1. every F/T datagram waiting is read first (the newest sample wins), so a sample sent
   before the controller's packet is the one this cycle uses;
2. the packet is decoded; a malformed one, or one from another address than the
   controller's first packet, is dropped and counted — never answered;
3. a repeated counter (IPOC / seqno) is answered again with the same bytes (not stepped
   twice);
4. F/T watchdog: a sample older than ``ft_hold_s`` → the last correction is held, flag
   ``stale``; older than ``ft_ramp_s`` → the correction goes to zero at the rate limit;
   otherwise the policy steps on (t, fn, ft);
5. whatever is sent, holds and ramps included, passes the policy's own output clamp
   (:meth:`Policy.hold <lfd_deburr.control.Policy.hold>`, :meth:`~lfd_deburr.control.Policy.release`);
6. the correction is mapped into the controller's frame (:class:`CorrectionFrame`), as the
   full value (absolute) or the increment since the last answer (relative), and sent;
7. one row of the pass log is written (flushed every ``flush_every`` cycles).

The pass's state and steps 4–6 are :mod:`lfd_deburr.cell.cycle`'s; on RSI or EGM (pose
answers) with a Net F/T sensor and a DMP-L / DMP-AL policy its compiled twin serves the
common cycle (a canonical packet from the controller with a new counter) from receive to
send, steps 1–6, in one call; everything else comes here.

No controller packet for ``controller_timeout_s`` after the first → the pass ends and the
log is closed. A bridge restarted mid-pass starts from a zero correction: with relative
corrections the controller keeps what it had and only the increments resume; with absolute
ones the first answers step back to zero (at most ``max_dz``), so cells that must survive a
bridge restart run relative corrections (or let RSI's ``Timeout`` stop the pass). RSI's own ``Timeout`` (late packets the controller tolerates before it stops)
is on the controller's side: set it so that the controller stops well before the bridge's
``controller_timeout_s`` would, e.g. a handful of packets at 4 ms against the default 0.5 s.
"""

from __future__ import annotations

import gc
import json
import math
import os
import selectors
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from lfd_deburr.cell import netft, wire
from lfd_deburr.cell.cycle import (
    HOLD,
    JUMP,
    OLD,
    RELEASE,
    RESYNC,
    STEP,
    WRONG,
    PassState,
    compiled_cycle,
    counter_verdict,
)
from lfd_deburr.cell.frames import CorrectionFrame, WrenchToForces
from lfd_deburr.cell.modewatch import ModeWatch, euler_zyx_of_quaternion
from lfd_deburr.cell.rsi import (
    RsiConfig,
    RsiError,
    RsiForceMap,
    SenEncoder,
    SensorRangeError,
    parse_rob,
)
from lfd_deburr.control.base import Correction, Flag, Policy
from lfd_deburr.errors import InputError
from lfd_deburr.learning.ilc import beyond_range_report
from lfd_deburr.learning.passlog import format_pass_log_row, pass_log_columns

__all__ = [
    "BridgeConfig",
    "Bridge",
    "PassLog",
    "PASS_LOG_COLUMNS",
    "parse_address",
    "check_calibration",
    "enter_realtime",
    "EGM_ANSWERS",
]

#: EGM answers: ``"pose"`` (``EgmSensor``, position guidance) or ``"path"``
#: (``EgmSensorPathCorr``, path correction: position only).
EGM_ANSWERS = ("pose", "path")
#: SCHED_FIFO priority of a ``realtime`` bridge: above ordinary tasks, below the kernel's
#: interrupt threads (50) so the network stack still runs first.
RT_PRIORITY = 40

#: Columns of the pass log's CSV without a path coordinate (units: s, N, mm, deg, mm, bit
#: set, µs); with ``path_feed`` a ``y`` column (mm) follows ``t``. One format with the
#: service's session logs: :mod:`lfd_deburr.learning.passlog`.
PASS_LOG_COLUMNS = pass_log_columns(False)
_STALE = int(Flag.STALE)
_KORR_TAGS = tuple(f"RKorr.{axis}" for axis in "XYZABC")
_POSE_TAGS = tuple(f"RIst.{axis}" for axis in "XYZABC")
_ZERO = Correction()
#: Linux's PM QoS interface: while a process holds it open with a value written, no CPU
#: enters an idle state slower to leave than that many µs (see :func:`enter_realtime`).
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


def parse_address(
    text: str, scheme: str, default_port: int | None = None, field_name: str = "address"
) -> tuple[str, int]:
    """``"rsi://HOST:PORT"`` → ``(HOST, PORT)``; :class:`InputError` naming ``field_name``."""
    prefix = f"{scheme}://"
    if not text.startswith(prefix):
        raise InputError(field_name, f"must look like {prefix}HOST:PORT, got {text!r}")
    rest = text[len(prefix) :]
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, ""
    if not host:
        raise InputError(field_name, f"no host in {text!r}")
    if not port:
        if default_port is None:
            raise InputError(field_name, f"no port in {text!r}")
        return host, default_port
    # ASCII digits only: str.isdigit() and int() also take '²' or '٤'
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and 0 < int(port) < 65536):
        raise InputError(field_name, f"port must be 1..65535, got {port!r}")
    return host, int(port)


def check_calibration(model_hash: str | None, profile_hash: str, accept_mismatch: bool) -> str:
    """Refuse a model trained for another calibration (``InputError``) unless accepted.

    Returns a note for the operator ("" when the hashes agree)."""
    if model_hash is None:
        return "note: the model records no calibration profile; its hash cannot be checked"
    if model_hash == profile_hash:
        return ""
    if accept_mismatch:
        return (
            f"warning: the model was trained with calibration {model_hash}, the cell "
            f"runs {profile_hash} (accepted by --accept-calibration-mismatch)"
        )
    raise InputError(
        "calibration",
        f"the model was trained with calibration {model_hash} "
        f"but --calibration is {profile_hash}; recalibrate, retrain, or pass "
        f"--accept-calibration-mismatch",
    )


@dataclass
class BridgeConfig:
    """Everything one bridge needs about its cell (units: s, mm, deg, N, counts).

    Attributes
    ----------
    protocol : {"rsi", "egm"}
    robot : (host, port)
        Where the bridge listens for the controller.
    ft : (host, port) or None
        The Net F/T sensor (None: ``--ft robot``, forces in the controller's message:
        EGM's ``measuredForce``, or for RSI the SEND elements ``rsi_force`` names).
    dt : float
        Nominal controller cycle (s).
    relative : bool
        Send per-cycle increments (True) or the full correction (False).
    frame : CorrectionFrame
    forces : WrenchToForces
    counts_per_force, counts_per_torque : float
        Net F/T counts per N and per N·m.
    ft_hold_s, ft_ramp_s : float
        F/T sample age (s) above which the correction is held (``stale``), then ramped to 0.
    controller_timeout_s : float
        No controller packet for this long after the first → the pass ends.
    start_timeout_s : float
        How long to wait for the first controller packet.
    rsi : RsiConfig or None
        The cell's RSI configuration (RSI only).
    rsi_values : dict
        Values of the other RECEIVE elements (``{"DiO": 0}``); zero/empty when absent.
    rsi_force : RsiForceMap or None
        RSI with ``ft=None``: which SEND elements carry fn and ft, and their scale.
    egm_answer : {"pose", "path"}
        EGM: answer with a pose (position guidance) or a path correction (position only:
        the tilt dv is not sent, and cycles whose policy asked for one are counted as
        ``tilt_dropped``).
    realtime : bool
        Serve the pass with :func:`enter_realtime` (SCHED_FIFO and no deep CPU idle states,
        where permitted).
    cpu : int or None
        With ``realtime``: the CPU the bridge runs on.
    log_dir : Path
        Where the pass log goes (``pass.csv`` + ``manifest.json``).
    flush_every : int
        Cycles between flushes of the log.
    meta : dict
        Recorded in the log's manifest (policy, model, calibration hash, ...).
    path_feed : float or None
        Feed along the path (mm/s): the bridge then knows each cycle's path coordinate
        ``y = path_start + path_feed · t`` (mm), logs it, and steps a policy with a
        feedforward u(y) (:class:`lfd_deburr.learning.IteratePolicy`) at it. None: no y.
    path_start : float
        y (mm) at the controller's first packet.
    compiled : bool or None
        The per-packet wire work (:mod:`lfd_deburr.cell.wire`) compiled (True), in Python
        (False), or compiled where it is built (None).
    ipoc_step : int or None
        RSI: how much IPOC advances per controller cycle (ms; None: ``round(dt · 1000)``,
        KUKA's +4 per 4 ms). A packet whose IPOC does not continue by a multiple of it is
        answered with a hold and not stepped (docs/cell.md, faults).
    beyond_range : {"hold", "extrapolate", "slope"} or None
        The rule of the policy's model above its training force range: the pass's summary
        (and the log's manifest) then has ``beyond_range_share``, the share of the logged
        cycles flagged ``extrapolating`` with a warning above 10 %
        (:func:`~lfd_deburr.learning.beyond_range_report`). None: a policy without a model,
        no share.
    """

    protocol: str
    robot: tuple
    ft: tuple | None
    dt: float = 0.004
    relative: bool = False
    frame: CorrectionFrame = field(default_factory=CorrectionFrame)
    forces: WrenchToForces = field(default_factory=WrenchToForces)
    counts_per_force: float = 1_000_000.0
    counts_per_torque: float = 1_000_000.0
    ft_hold_s: float = 0.012
    ft_ramp_s: float = 0.1
    controller_timeout_s: float = 0.5
    start_timeout_s: float = 60.0
    rsi: RsiConfig | None = None
    rsi_values: dict = field(default_factory=dict)
    rsi_force: RsiForceMap | None = None
    egm_answer: str = "pose"
    realtime: bool = False
    cpu: int | None = None
    log_dir: Path = Path("pass-log")
    flush_every: int = 25
    meta: dict = field(default_factory=dict)
    path_feed: float | None = None
    path_start: float = 0.0
    compiled: bool | None = None
    ipoc_step: int | None = None
    beyond_range: str | None = None

    def __post_init__(self):
        if self.protocol not in ("rsi", "egm"):
            raise InputError("protocol", f"must be 'rsi' or 'egm', got {self.protocol!r}")
        if self.protocol == "rsi":
            if self.rsi is None:
                raise InputError("rsi-config", "RSI needs the cell's RSI configuration")
            self.rsi.check(self.relative, self.frame.needed_axes())
            self.rsi.check_port(self.robot[1])
            if self.ft is None and self.rsi_force is None:
                raise InputError(
                    "ft",
                    "RSI with --ft robot needs [rsi.force] in the cell file (the SEND "
                    "elements that carry fn and ft); or give --ft netft://HOST",
                )
            if self.ft is not None and self.rsi_force is not None:
                raise InputError(
                    "rsi.force", "is for --ft robot; the force comes from --ft netft://…"
                )
            if self.rsi_force is not None:
                self.rsi_force.check(self.rsi)
        elif self.rsi_force is not None:
            raise InputError("rsi.force", "RSI only: EGM carries the force in measuredForce")
        if self.egm_answer not in EGM_ANSWERS:
            raise InputError(
                "egm_answer", f"must be one of {', '.join(EGM_ANSWERS)}, got {self.egm_answer!r}"
            )
        if self.egm_answer != "pose" and self.protocol != "egm":
            raise InputError("egm_answer", "EGM only")
        for name in (
            "ft_hold_s",
            "ft_ramp_s",
            "controller_timeout_s",
            "start_timeout_s",
            "counts_per_force",
            "counts_per_torque",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(name, f"must be > 0, got {value!r}")
        if self.ft_ramp_s < self.ft_hold_s:
            raise InputError("ft_ramp_s", "must be >= ft_hold_s")
        if self.path_feed is not None and not (
            isinstance(self.path_feed, (int, float)) and math.isfinite(self.path_feed)
        ):
            raise InputError("path_feed", f"must be a finite number (mm/s), got {self.path_feed!r}")
        if not (isinstance(self.path_start, (int, float)) and math.isfinite(self.path_start)):
            raise InputError("path_start", f"must be a finite number (mm), got {self.path_start!r}")
        if self.ipoc_step is not None and (
            isinstance(self.ipoc_step, bool)
            or not isinstance(self.ipoc_step, int)
            or not 1 <= self.ipoc_step <= 1000
        ):
            raise InputError(
                "ipoc_step", f"must be an integer 1..1000 (ms), got {self.ipoc_step!r}"
            )
        if self.compiled and not wire.COMPILED:
            raise InputError("compiled", "the compiled wire module is not built (pip install -e .)")


def enter_realtime(
    priority: int = RT_PRIORITY, cpu: int | None = None, qos_path: str = CPU_DMA_LATENCY
) -> tuple[Callable[[], None], str]:
    """Move this process to SCHED_FIFO at ``priority`` where the OS permits it, onto ``cpu``
    if given (a cell PC keeps a core for its real-time process; on the core that also runs
    the process talking to the bridge, a wake-up needs no inter-processor interrupt), and
    lock its memory (``mlockall``: no page of the bridge is ever reclaimed or faulted in
    on the per-packet path), and hold a PM QoS request of 0 µs on ``qos_path`` (as
    ``cyclictest`` does): no CPU then
    sleeps in an idle state that is slow to leave, and on a virtual machine a waiting
    vCPU polls instead of being halted, so the first instructions after a packet do not
    run on cold caches (measured: the bridge's own work per packet, p50, halves).

    Returns ``(restore, note)``: ``restore()`` puts the old policy and CPU set back,
    unlocks the memory and drops the QoS request; ``note`` says why something was not done ("" on success), for
    the operator. A real-time bridge must not spin: its loop blocks in ``recv`` between
    packets, so it cannot starve the machine (the idle polling yields to any task at once).
    """
    notes = []
    undo = []
    lock = wire.lock_memory_functions()
    if lock is None:
        notes.append("note: --realtime: memory not locked (the compiled wire module is not built)")
    else:
        try:
            lock[0]()
            undo.append(lock[1])
        except OSError as exc:
            notes.append(
                f"note: --realtime: memory not locked ({exc.strerror}; raise RLIMIT_MEMLOCK)"
            )
    try:
        qos = os.open(qos_path, os.O_WRONLY)
    except OSError as exc:
        notes.append(f"note: --realtime: no PM QoS request ({qos_path}: {exc.strerror})")
    else:
        try:
            os.write(qos, struct.pack("i", 0))
            undo.append(lambda: os.close(qos))
        except OSError as exc:
            os.close(qos)
            notes.append(f"note: --realtime: no PM QoS request ({qos_path}: {exc.strerror})")
    if cpu is not None:
        try:
            old_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            undo.append(lambda: os.sched_setaffinity(0, old_cpus))
        except (OSError, AttributeError, ValueError) as exc:
            notes.append(f"note: --cpu {cpu}: not applied ({getattr(exc, 'strerror', exc)})")
    if not hasattr(os, "sched_setscheduler"):
        notes.append("note: --realtime: this OS has no SCHED_FIFO; ordinary scheduling")
    else:
        try:
            old_policy = os.sched_getscheduler(0)
            old_param = os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
        except (OSError, AttributeError) as exc:
            notes.append(
                f"note: --realtime: SCHED_FIFO not permitted "
                f"({getattr(exc, 'strerror', exc)}); ordinary scheduling (give the user "
                "CAP_SYS_NICE or an rtprio limit)"
            )

    def restore() -> None:
        for step in reversed(undo):
            try:
                step()
            except OSError:
                pass

    return restore, "; ".join(notes)


_EXTRAPOLATING = int(Flag.EXTRAPOLATING)


class PassLog:
    """The pass log: ``pass.csv`` (one row per answered cycle) + ``manifest.json``
    (dataset format, kind ``pass-log``). The manifest is written first (``status: open``)
    and rewritten atomically when the pass ends. Rows are handed to the OS in whole lines
    (one ``write`` every ``flush_every`` rows), so a killed bridge leaves a readable log up
    to its last flushed row, never half a row.

    Beside the columns of :func:`~lfd_deburr.learning.passlog.pass_log_columns` the
    bridge's log has ``wire_us`` (µs): the packet's arrival (kernel stamp) → the answer
    sent, what the robot waited; ``answer_us`` is the bridge's own work (reads done →
    sent)."""

    def __init__(self, folder: Path, meta: dict, flush_every: int = 25, with_y: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta)
        self.rows = 0
        self.extrapolating = 0  # rows flagged extrapolating: the share beyond the force range
        self.with_y = bool(with_y)
        self.columns = (*pass_log_columns(self.with_y), "wire_us")
        self._flush_every = max(1, int(flush_every))
        self._pending: list[str] = []
        self._fd = os.open(self.folder / "pass.csv", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        header = ",".join(self.columns) + "\n"
        os.write(self._fd, header.encode("ascii"))
        self._write_manifest({"status": "open"})

    def _write_manifest(self, extra: dict) -> None:
        from lfd_deburr.learning.passlog import pass_log_manifest

        manifest = pass_log_manifest(
            self.meta.get("name", self.folder.name), {**self.meta, **extra}, self.with_y
        )
        manifest["columns"] = list(self.columns)
        tmp = self.folder / ".manifest.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=2, allow_nan=False), encoding="utf-8")
        os.replace(tmp, self.folder / "manifest.json")

    def row(
        self,
        counter: int,
        t: float,
        fn: float,
        ft: float,
        c: Correction,
        answer_us: float,
        y: float | None = None,
        flags: int | None = None,
        wire_us: float = math.nan,
    ) -> None:
        """Append one cycle (s, N, N, correction in mm/deg/mm + flags, µs; y in mm when the
        log has a y column; ``flags`` the row's bits when not the correction's; ``wire_us``
        arrival → sent, µs)."""
        bits = c[3] if flags is None else flags
        if bits & _EXTRAPOLATING:
            self.extrapolating += 1
        line = format_pass_log_row(
            counter, t, fn, ft, c[0], c[1], c[2], bits, answer_us, y if self.with_y else None
        )
        wire = wire_us if math.isfinite(wire_us) else 0.0
        self._pending.append(f"{line[:-1]},{wire:.4g}\n")
        self.rows += 1
        if len(self._pending) >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        if self._pending and self._fd is not None:
            os.write(self._fd, "".join(self._pending).encode("ascii"))
            self._pending.clear()

    def close(self, summary: dict) -> None:
        if self._fd is None:
            return
        self.flush()
        os.fsync(self._fd)
        os.close(self._fd)
        self._fd = None
        self._write_manifest({"status": "closed", "cycles": self.rows, **summary})


class Bridge:
    """Run one pass between a controller and an F/T sensor (see the module doc).

    Parameters
    ----------
    config : BridgeConfig
    policy : Policy
        Reset at the start; its limits also bound what the bridge sends. A DMP-L / DMP-AL
        policy runs as its compiled twin (:mod:`lfd_deburr.cell.cycle`, with ``compiled``;
        not for EGM path corrections): the pass then steps the twin, not this object.
    status : callable, optional
        ``status(counters)`` about 4 times a second (the CLI's live line).
    """

    def __init__(
        self, config: BridgeConfig, policy: Policy, status: Callable[[dict], None] | None = None
    ):
        self.config = config
        self.policy = policy
        self.status = status
        # a feedforward u(y) policy is stepped at the path coordinate, when the bridge
        # knows it (docs/design.md §10)
        step_at = getattr(policy, "step_at", None)
        if step_at is not None and config.path_feed is None:
            raise InputError("path_feed", "a policy with a feedforward u(y) needs --path-feed")
        self._step_at = step_at
        self.counters = {
            "cycles": 0,
            "malformed": 0,
            "foreign": 0,
            "repeated": 0,
            "stale": 0,
            "ramped": 0,
            "ft_samples": 0,
            "ft_malformed": 0,
            "sensor_error": 0,  # records (or force elements) the sensor marked unusable
            "counter_old": 0,  # controller counters behind the sequence: held, not cycles
            "counter_wrong": 0,  # ahead by a non-multiple of the step (EGM: tm backwards)
            "counter_jump": 0,  # far ahead of the clock
            "counter_resync": 0,  # a new sequence taken over
            "serve_errors": 0,  # anything else a packet raised while served
            "general_parser": 0,  # RSI packets the compiled recogniser left to expat
            "compiled_cycles": 0,  # cycles the compiled cycle served from receive to send
            "late_answers": 0,  # left more than a period after the packet came (robot's view)
            "lost_answers": 0,  # the controller's next packet came before the answer left
            "slow_work": 0,  # the bridge's own work (reads done → sent) over a period
            "tilt_dropped": 0,
            "mode_mismatch": 0,  # 1: the pass ended because the pose showed the other mode
            "last_fn": 0.0,
            "flags": 0,
        }
        if config.rsi is not None:  # the answer's fixed parts, built once
            values = {e.tag: ("" if e.type == "STRING" else 0) for e in config.rsi.receive}
            unknown = set(config.rsi_values) - set(values)
            if unknown:
                raise InputError(
                    f"rsi.values.{sorted(unknown)[0]}",
                    "not a RECEIVE element of the RSI configuration",
                )
            values.update(config.rsi_values)
            # the correction axes the controller expects, in X … C order
            self._korr_index = [i for i, tag in enumerate(_KORR_TAGS) if tag in values]
            self._sen = SenEncoder(
                config.rsi.sentype,
                config.rsi.layout(),
                values,
                tuple(_KORR_TAGS[i] for i in self._korr_index),
            )
            # the compiled renderer takes the frame's 6 values, in the template's order
            self._render_order = tuple(self._korr_index[j] for j in self._sen.order)
        compiled = wire.COMPILED if config.compiled is None else config.compiled
        self.compiled = compiled
        self._force_tags = config.rsi_force.tags() if config.rsi_force is not None else ()
        self._ft_addr = None
        if config.ft is not None:
            try:  # datagrams from the sensor are recognised by address: resolve it once
                self._ft_addr = (socket.gethostbyname(config.ft[0]), config.ft[1])
            except OSError as exc:
                raise InputError("ft", f"cannot resolve {config.ft[0]!r}: {exc}") from None
        self.robot_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.robot_sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.robot_sock.bind(config.robot)
        self.ft_sock = None
        if config.ft is not None:
            self.ft_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.ft_sock.bind((config.robot[0], 0))
            self.ft_sock.setblocking(False)
            try:  # a fast sensor between two controller packets must not overflow the buffer
                self.ft_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            except OSError:
                pass
            # With kernel receive time stamps the sensor's datagrams are read when the
            # controller's packet comes (one wake-up per cycle, not two) and still aged by
            # their arrival; without them the socket wakes the loop itself.
            try:  # (wire.Datagrams reads back whether it took)
                for sock in (self.ft_sock, self.robot_sock):
                    sock.setsockopt(socket.SOL_SOCKET, wire.SO_TIMESTAMPNS, 1)
            except (OSError, TypeError):
                pass
        self._robot_io = wire.Datagrams(self.robot_sock, compiled)
        self._ft_io = wire.Datagrams(self.ft_sock, compiled) if self.ft_sock else None
        self._ft_key = wire.address_key(self._ft_addr) if self._ft_addr else None
        self._forces_of_counts = config.forces.of_counts(config.counts_per_force)
        self.log: PassLog | None = None
        from lfd_deburr.cell import egm  # protobuf: imported once, not in the first cycle

        self._egm = egm
        self._path = config.egm_answer == "path"
        self._decode = self._decoder()
        self._encode = self._encoder()
        # IPOC counts ms (KUKA: +4 per 4 ms cycle, +12 per 12 ms); EGM's seqno counts packets
        self._counter_step = (
            1 if config.protocol == "egm" else (config.ipoc_step or max(1, round(config.dt * 1e3)))
        )
        self._state, self._fast = self._pass_state()
        # the controller's pose vs the configured relative / absolute mode (bookkeeping)
        self._mode_watch = ModeWatch(config.relative, config.protocol)
        self._mismatch: str | None = None  # the message, once the watch decided
        self._released = False  # after a mismatch: the correction is back at zero
        self.realtime_note = ""
        # warm the per-cycle path (first calls allocate), so cycle 0 answers in time
        self.config.frame.to_frame(0.0, 0.0, 0.0)

    @property
    def address(self) -> tuple:
        """The bound controller address (host, port)."""
        return self.robot_sock.getsockname()

    def close(self) -> None:
        for sock in (self.robot_sock, self.ft_sock):
            if sock is not None:
                sock.close()

    # -- F/T -------------------------------------------------------------------------------
    def _start_ft(self) -> None:
        if self.ft_sock is not None:
            # a new stream may count its rdt_sequence from 1 again (ATI restarts it)
            self._state.rdt_seq = None
            try:
                self.ft_sock.sendto(netft.encode_request(netft.CMD_START, 0), self._ft_addr)
            except OSError:
                pass  # the sensor is not up yet: asked again while no sample arrives

    def _drain_ft(self) -> None:
        """Read every F/T datagram waiting; the newest record is the force from now on."""
        if self._ft_io is not None:
            self._take_ft(*self._ft_io.drain_newest(self._ft_key, netft.RECORD_SIZE))

    def _take_ft(
        self, newest: bytes | None, arrived: float, n_ok: int, n_foreign: int, n_wrong: int
    ) -> None:
        """A drained F/T socket (:meth:`~lfd_deburr.cell.wire.Datagrams.drain_newest`)."""
        if n_foreign:
            self.counters["foreign"] += n_foreign
        if n_wrong:  # a record is exactly RECORD_SIZE bytes (netft.decode_record)
            self.counters["ft_malformed"] += n_wrong
        if newest is not None:
            st = self._state
            self.counters["ft_samples"] += n_ok
            if netft.record_fault(newest, st.rdt_seq) is not None:
                # not a force: the watchdog ages the last good one (hold → ramp)
                self.counters["sensor_error"] += 1
                st.sensor_ok = False
                return
            st.rdt_seq = netft.record_sequence(newest)
            st.sensor_ok = True
            st.fn, st.ft = self._forces_of_counts(*netft.decode_force_counts(newest))
            st.ft_time = arrived

    def _pass_state(self) -> tuple:
        """``(state, fast)``: the pass's state and answers (:mod:`lfd_deburr.cell.cycle`),
        compiled where the cell runs the common cycle (RSI or EGM pose answers, a DMP-L /
        DMP-AL policy), and its ``fast`` path where the force comes from a Net F/T socket
        (else None)."""
        cfg = self.config
        if self.compiled and not self._path and self._step_at is None:
            fd = self.robot_sock.fileno() if self.ft_sock is not None else -1
            template = (self._sen.parts, self._render_order) if cfg.protocol == "rsi" else None
            twin = compiled_cycle(
                self.policy,
                cfg.frame,
                cfg.forces,
                cfg.counts_per_force,
                template,
                cfg.relative,
                fd,
                cfg.ft_hold_s,
                cfg.ft_ramp_s,
                self._counter_step,
                cfg.dt,
            )
            if twin is not None:
                return twin, (twin.fast if fd >= 0 else None)
        path_start, path_feed = cfg.path_start, cfg.path_feed
        path = None
        if self._step_at is not None and path_feed is not None:
            path = lambda t: path_start + path_feed * t  # noqa: E731
        state = PassState(
            self.policy,
            cfg.frame.to_frame,
            self._encode,
            cfg.relative,
            self.counters,
            path,
            self._path,
            cfg.dt,
        )
        return state, None

    # -- the pass ---------------------------------------------------------------------------
    def run(self) -> dict:
        """Serve one pass; returns the summary written to the manifest."""
        cfg = self.config
        restore = None
        if cfg.realtime:
            restore, self.realtime_note = enter_realtime(cpu=cfg.cpu)
        gc_enabled = gc.isenabled()
        # the collector off the answer path: everything alive now is frozen out of future
        # collections, and the young generation is collected after an answer (below)
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            return self._run()
        finally:
            gc.unfreeze()
            if gc_enabled:
                gc.enable()
            if restore is not None:
                restore()

    def _run(self) -> dict:
        cfg = self.config
        st = self._state
        st.reset()  # the policy too
        # With kernel time stamps (or no sensor socket) the controller socket is the only
        # thing to wait on: one blocking recv per packet (a timeout, so the watchdogs run).
        # Otherwise a selector wakes on either socket.
        blocking = self._ft_io is None or self._ft_io.stamped
        sel = None
        if not blocking:
            self.robot_sock.setblocking(False)
            sel = selectors.DefaultSelector()
            sel.register(self.robot_sock, selectors.EVENT_READ, "robot")
            sel.register(self.ft_sock, selectors.EVENT_READ, "ft")
        read = wire.cycle_reader(self._robot_io, self._ft_io, self._ft_key or 0, netft.RECORD_SIZE)
        now_ns = time.perf_counter_ns
        no_ft = (None, -math.inf, 0, 0, 0)
        sock = self.robot_sock
        self._start_ft()
        started = time.monotonic()
        last_ft_request = started
        last_status = started
        self._last_packet = None
        self._mismatch, self._released = None, False
        self.counters["mode_mismatch"] = 0
        reason = "controller timeout"
        # opened before the first packet, so cycle 0 does not wait for the file system
        self.log = PassLog(
            cfg.log_dir,
            {**cfg.meta, "protocol": cfg.protocol, "relative": cfg.relative, "dt": cfg.dt},
            cfg.flush_every,
            with_y=cfg.path_feed is not None,
        )
        serve, fast, after_fast = self._compile_serve()
        errors = self.counters
        serve_next = None
        if fast is not None and blocking:
            serve_next_ = st.serve_next
            ft_fd, ft_key = self.ft_sock.fileno(), self._ft_key

            def serve_next(timeout_s: float) -> tuple | None:
                return serve_next_(timeout_s, ft_fd, ft_key)

        try:
            while True:
                if self._released:  # a mode mismatch, and the correction is zero again
                    reason = f"mode mismatch: {self._mismatch}"
                    break
                now = time.monotonic()
                last_packet = self._last_packet
                limit = cfg.start_timeout_s if last_packet is None else cfg.controller_timeout_s
                since = now - (started if last_packet is None else last_packet)
                if since >= limit:
                    reason = "no controller packet" if last_packet is None else reason
                    break
                if (
                    self.ft_sock is not None
                    and now - st.ft_time > 1.0
                    and now - last_ft_request > 1.0
                ):
                    self._start_ft()
                    last_ft_request = now
                if self.status is not None and now - last_status > 0.25:
                    self.status(self.counters)
                    last_status = now
                wait = min(0.05, limit - since)
                if blocking:
                    # No exception a packet causes leaves this loop: it is counted, and the
                    # next packet is served (a bridge that stops is a robot that stops).
                    # Compiled, the common cycle is answered inside serve_next (not after a
                    # mode mismatch: serve releases the correction).
                    compiled_now = serve_next is not None and self._mismatch is None
                    try:
                        got = serve_next(wait) if compiled_now else read(wait)
                        if got is None:
                            self._drain_ft()  # no controller packet: keep the sensor short
                            continue
                        if compiled_now:
                            row, got = got
                            if row is not None:
                                after_fast(row, got)  # answered: the bookkeeping
                                continue
                        serve(got, now_ns())
                    except OSError:
                        continue
                    except Exception:
                        errors["serve_errors"] += 1
                    continue
                events = sel.select(wait)
                if not events:
                    self._drain_ft()
                for key, _ in events:
                    if key.data == "ft":
                        self._drain_ft()
                        continue
                    while True:
                        try:
                            data, addr = sock.recvfrom(65536)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:
                            break
                        ft = (
                            no_ft
                            if self._ft_io is None
                            else self._ft_io.drain_newest(self._ft_key, netft.RECORD_SIZE)
                        )
                        got = (data, wire.address_key(addr), time.monotonic(), *ft)
                        t_in = now_ns()
                        try:
                            if (
                                fast is not None
                                and self._mismatch is None
                                and (row := fast(got)) is not None
                            ):
                                after_fast(row, data)
                            else:
                                serve(got, t_in)
                        except Exception:
                            errors["serve_errors"] += 1
        finally:
            if sel is not None:
                sel.close()
            summary = {
                "end": reason,
                **{k: v for k, v in self.counters.items() if k not in ("last_fn", "flags")},
            }
            if self.log is not None and cfg.beyond_range is not None:
                summary["beyond_range_share"] = beyond_range_report(
                    self.log.extrapolating, self.log.rows, cfg.beyond_range
                )
            if self.log is not None:
                self.log.close(summary)
        return summary

    def _decoder(self) -> Callable[[bytes], tuple]:
        """The packet decoder for this bridge, chosen once: ``decode(data) → (counter,
        packet)`` (RSI: ``packet`` is the texts of the force tags, or None);
        :class:`RsiError` / ``EgmError`` if it is not a controller packet. Compiled, an RSI
        packet goes to the recogniser first and only what it leaves to expat."""
        if self.config.protocol != "rsi":
            parse_robot = self._egm.parse_robot

            def egm(data: bytes) -> tuple:
                msg = parse_robot(data)
                return msg.header.seqno, msg

            return egm
        tags, counters = self._force_tags, self.counters

        def general(data: bytes) -> tuple:
            packet = parse_rob(data)  # the general parser decides
            counters["general_parser"] += 1
            if not tags:
                return packet.ipoc, None
            try:
                return packet.ipoc, tuple(packet.text(tag) for tag in tags)
            except KeyError:
                return packet.ipoc, None  # answered all the same; the force is malformed

        if not self.compiled:
            return general
        scan = wire.scan_rob
        if tags:

            def canonical_with_force(data: bytes) -> tuple:
                hit = scan(data, tags)  # (ipoc, texts)
                return general(data) if hit is None else hit

            return canonical_with_force

        def canonical(data: bytes) -> tuple:
            ipoc = scan(data)
            return general(data) if ipoc is None else (ipoc, None)

        return canonical

    def _compile_serve(self) -> tuple[Callable[[tuple, int], None], Callable | None, Callable]:
        """Steps 1–7 of the module doc for one pass, as closures over this configuration:
        ``(serve, fast, after_fast)``. ``serve(got, t_in)`` handles one cycle's reads
        (:func:`~lfd_deburr.cell.wire.cycle_reader`) done at ``t_in`` (ns, perf counter).
        Where the pass runs the compiled cycle, ``fast(got)`` first serves the common case
        (a canonical packet from the controller that continues its counter, with a valid
        record or none) from receive to send and returns ``row`` for ``after_fast(row,
        data)``, the bookkeeping after the answer is out, or None for ``serve`` to decide;
        the blocking loop uses its twin ``serve_next``, which also does the reads (``fast``
        is None without a compiled cycle). Everything the configuration fixes is decided
        here once; the pass's state is the :mod:`~lfd_deburr.cell.cycle` state both paths
        share."""
        cfg, counters, log, st = self.config, self.counters, self.log, self._state
        assert log is not None
        decode, sendto = self._decode, self.robot_sock.sendto
        rsi, force_in_packet = cfg.protocol == "rsi", cfg.ft is None
        rsi_force, forces = cfg.rsi_force, cfg.forces
        hold_s, ramp_s = cfg.ft_hold_s, cfg.ft_ramp_s
        answer = st.answer
        step, egm, dt = self._counter_step, cfg.protocol == "egm", cfg.dt
        path_start, path_feed = cfg.path_start, cfg.path_feed
        log_row, now_ns = log.row, time.perf_counter_ns
        take_ft, key_address, monotonic = self._take_ft, wire.key_address, time.monotonic
        verdict_counter = {OLD: "counter_old", WRONG: "counter_wrong", JUMP: "counter_jump"}
        sensor_error = int(Flag.SENSOR_ERROR)
        reply_to = None  # (host, port) of the controller
        watch, pose_of, to_frame = self._mode_watch, self._pose_reader(), cfg.frame.to_frame
        watch.reset()
        relative, path_only = cfg.relative, self._path
        last_values = (0.0,) * 6  # relative: the frame values of the last answer

        def finish(
            counter: int,
            t: float,
            fn: float,
            ft: float,
            mode: int,
            answer_us: float,
            wire_us: float,
            lost: int,
            data: bytes | None = None,
        ) -> None:
            """The bookkeeping after the answer is out (``answer_us``: reads done → sent,
            the bridge's own work; ``wire_us``: the packet's arrival → sent, what the robot
            waited; ``lost``: the previous answer left after this packet came; ``data``:
            the controller's packet, whose pose the mode watch compares with what was
            sent; None: no pose this cycle)."""
            nonlocal last_values
            self._last_packet = monotonic()
            if mode != STEP:
                counters["stale"] += 1
                if mode == RELEASE:
                    counters["ramped"] += 1
            period_us = st.period * 1e6
            if answer_us > period_us:
                counters["slow_work"] += 1
            if wire_us > period_us:
                counters["late_answers"] += 1
            if lost:
                counters["lost_answers"] += 1
            counters["cycles"] += 1
            counters["last_fn"] = fn
            c = st.correction
            flags = int(c[3]) if st.sensor_ok else int(c[3]) | sensor_error
            counters["flags"] = flags
            y = None if path_feed is None else path_start + path_feed * t
            log_row(counter, t, fn, ft, c, answer_us, y, flags, wire_us)
            if self._mismatch is None:
                # what went on the wire: the frame values, or their increment
                values = to_frame(c[0], 0.0 if path_only else c[1], c[2])
                sent = values
                if relative:
                    sent = tuple(v - p for v, p in zip(values, last_values))
                    last_values = values
                message = watch.observe(sent, None if data is None else pose_of(data))
                if message is not None:  # from now on serve releases the correction
                    self._mismatch = message
                    counters["mode_mismatch"] = 1
            elif c[0] == 0.0 and c[1] == 0.0 and c[2] == 0.0:
                self._released = True  # released: the pass ends
            if counters["cycles"] % 64 == 0:
                gc.collect(0)  # after the answer: the young generation only, microseconds

        def send(out: bytes, to) -> float:
            """Send an answer; the monotonic s it left, read just before the send (a
            preemption after it would make it look later than it was); the controller
            gone: the watchdog ends the pass."""
            sent = monotonic()
            st.last_sent = sent
            try:
                sendto(out, to)
            except OSError:
                pass
            return sent

        def serve(got: tuple, t_in: int) -> None:
            nonlocal reply_to
            data, source, arrival, newest = got[0], got[1], got[2], got[3]
            # the F/T sample's age is taken against the packet's arrival, so a bridge
            # delayed by its host does not call a sample that came with the packet stale
            st.packet_time = arrival
            if newest is not None or got[6] or got[7]:  # a record, or foreign / wrong ones
                take_ft(newest, got[4], got[5], got[6], got[7])
            controller = st.controller
            if source != controller:
                if controller is not None:
                    counters["foreign"] += 1
                    return
                to = key_address(source)
            else:
                to = reply_to
            try:
                counter, packet = decode(data)
            except Exception:  # whatever a datagram does to a decoder, it is not a packet
                counters["malformed"] += 1
                return
            if controller is None:
                # the first well-formed packet names the controller; junk arriving first
                # does not
                st.controller, reply_to = source, to
            lost = 1 if arrival < st.last_sent else 0
            if counter == st.last_counter:  # answered again with the same bytes, not stepped
                counters["repeated"] += 1
                send(st.last_answer, to)
                self._last_packet = monotonic()
                return
            tm = packet.header.tm if egm else 0
            verdict, t = counter_verdict(st, counter, arrival, tm, step, egm, dt)
            if verdict > RESYNC:  # not the sequence: answered safely, not a cycle
                counters[verdict_counter[verdict]] += 1
                send(answer(HOLD, counter, packet, t, st.fn, st.ft), to)
                self._last_packet = monotonic()
                return
            if verdict == RESYNC:
                counters["counter_resync"] += 1
            if force_in_packet:
                try:
                    if rsi:
                        if packet is None:
                            raise RsiError("no force element")
                        st.fn, st.ft = rsi_force.read_texts(packet)
                        st.ft_time = arrival
                        st.sensor_ok = True
                    elif len(packet.measuredForce.force) >= 3:
                        st.fn, st.ft = forces(list(packet.measuredForce.force) + [0.0] * 3)
                        st.ft_time = arrival
                except SensorRangeError:  # a saturated channel: not a force
                    counters["sensor_error"] += 1
                    st.sensor_ok = False
                except RsiError:  # answered all the same: the watchdog ages the last force
                    counters["ft_malformed"] += 1
            age = arrival - st.ft_time
            fn, ft = st.fn, st.ft
            mode = RELEASE if age > ramp_s else (HOLD if age > hold_s else STEP)
            if self._mismatch is not None:  # the controller runs the other mode
                mode = RELEASE
            out = answer(mode, counter, packet, t, fn, ft)
            st.last_answer = out
            sent = send(out, to)
            answer_us = (now_ns() - t_in) / 1000.0
            finish(counter, t, fn, ft, mode, answer_us, (sent - arrival) * 1e6, lost, data)

        def after_fast(row: tuple, data: bytes | None = None) -> None:
            counter, t, fn, ft, mode, n_ok, answer_us, wire_us, lost = row
            counters["compiled_cycles"] += 1
            if n_ok:
                counters["ft_samples"] += n_ok
            finish(counter, t, fn, ft, mode, answer_us, wire_us, lost, data)

        return serve, self._fast, after_fast

    def _pose_reader(self) -> Callable[[bytes], tuple | None]:
        """``pose(data)``: the pose a controller packet reports (X, Y, Z mm; A, B, C deg,
        ZYX Euler angles) — RSI ``RIst``, EGM ``feedBack.cartesian`` (its quaternion, else
        its Euler angles) — or None when it has none, or not in plain ASCII numbers. Never
        raises: it runs in the bookkeeping after the answer."""
        if self.config.protocol == "rsi":
            scan = wire.scan_rob if self.compiled else None

            def rsi(data: bytes) -> tuple | None:
                try:
                    hit = None if scan is None else scan(data, _POSE_TAGS)
                    if hit is not None:
                        texts = hit[1]
                    else:
                        packet = parse_rob(data)
                        texts = tuple(packet.text(tag) for tag in _POSE_TAGS)
                    if not all(text.isascii() for text in texts):
                        return None  # Python's float() takes any Unicode digit
                    pose = tuple(float(text) for text in texts)
                except Exception:  # no pose this cycle; the answer is out already
                    return None
                return pose if all(math.isfinite(v) for v in pose) else None

            return rsi
        parse_robot = self._egm.parse_robot

        def egm(data: bytes) -> tuple | None:
            try:
                msg = parse_robot(data)
                if not (msg.HasField("feedBack") and msg.feedBack.HasField("cartesian")):
                    return None
                cart = msg.feedBack.cartesian
                if not cart.HasField("pos"):
                    return None
                if cart.HasField("orient"):
                    q = cart.orient
                    abc = euler_zyx_of_quaternion(q.u0, q.u1, q.u2, q.u3)
                elif cart.HasField("euler"):
                    abc = (cart.euler.z, cart.euler.y, cart.euler.x)
                else:
                    abc = (0.0, 0.0, 0.0)
                pose = (cart.pos.x, cart.pos.y, cart.pos.z, *abc)
            except Exception:  # no pose this cycle; the answer is out already
                return None
            return pose if all(math.isfinite(v) for v in pose) else None

        return egm

    def _encoder(self) -> Callable[[int, object, tuple], bytes]:
        """The answer's encoder for this bridge, chosen once: ``encode(counter, packet,
        out)`` with ``out`` the six frame values (mm, deg) to send."""
        if self.config.protocol == "rsi":
            sen = self._sen
            if self.compiled:
                render, parts, order = wire.render, sen.parts, self._render_order
                return lambda counter, _packet, out: render(parts, out, order, counter)
            index = self._korr_index
            return lambda counter, _packet, out: sen(counter, [out[i] for i in index])
        egm = self._egm
        if self._path:

            def path_correction(counter, packet, out):
                age_ms = (self._state.packet_time - self._state.ft_time) * 1000.0
                return egm.encode_path_correction(counter, packet.header.tm, out[:3], age_ms)

            return path_correction
        return lambda counter, packet, out: egm.encode_sensor(
            counter, packet.header.tm, out[:3], (out[5], out[4], out[3])
        )
