"""The bridge's per-packet wire work: datagrams in (with their arrival time), the F/T socket
drained to its newest record, a canonical RSI packet recognised, the RSI answer rendered.

At 4 ms a cycle, the bridge's own time between a controller packet and its answer is what
the controller waits for, so this work is compiled (``_wire.c``, built by the package's
install). Nothing compiled decides anything: which packet is valid, what a record means
and what is sent stay in Python (:mod:`~lfd_deburr.cell.rsi`, :mod:`~lfd_deburr.cell.netft`,
:mod:`~lfd_deburr.cell.bridge`). Each compiled function has its Python twin here, used when
the module is not built (``COMPILED`` is False) and held equal to it by the tests.
``LFD_PURE_PYTHON=1`` in the environment forces the twins (and the pass's Python state,
:mod:`~lfd_deburr.cell.cycle`) although the module is built: the switch that measures and
tests the Python path on the same install.

Sources are IPv4 ``(host, port)`` pairs carried as one integer (:func:`address_key`), so a
packet's source is compared without building a string.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable

from lfd_deburr.cell.rsi import render_parts as _render_python

try:
    from lfd_deburr.cell import _wire
except ImportError:  # not built (a source tree without `pip install -e .`)
    _wire = None
if os.environ.get("LFD_PURE_PYTHON") == "1":
    _wire = None

__all__ = [
    "COMPILED",
    "SO_TIMESTAMPNS",
    "address_key",
    "key_address",
    "arrival_from_stamp",
    "Datagrams",
    "cycle_reader",
    "lock_memory_functions",
    "scan_rob",
    "render",
    "scan_egm",
    "render_egm",
    "Cycle",
]

#: Whether the compiled module is in use.
COMPILED = _wire is not None
#: Linux: SO_TIMESTAMPNS (35) stamps each datagram with its arrival (struct timespec).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)
_TIMESPEC = struct.Struct("@qq")
_CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def address_key(address: tuple) -> int:
    """An IPv4 ``(host, port)`` as one integer: ``address << 16 | port``."""
    host, port = address
    return (int.from_bytes(socket.inet_aton(host), "big") << 16) | int(port)


def key_address(key: int) -> tuple[str, int]:
    """The ``(host, port)`` of an :func:`address_key`."""
    return socket.inet_ntoa((key >> 16).to_bytes(4, "big")), key & 0xFFFF


def arrival_from_stamp(ancillary) -> float:
    """Monotonic time (s) a datagram arrived, from its SO_TIMESTAMPNS ancillary data: the
    kernel's stamp is wall-clock, so its age is carried onto the monotonic clock (a negative
    age, a clock step, counts as 0); now when there is no stamp."""
    now = time.monotonic()
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            return now - max(0.0, time.time() - (sec + nsec * 1e-9))
    return now


class Datagrams:
    """Reading one IPv4 UDP socket, compiled where built.

    Parameters
    ----------
    sock : socket.socket
        Bound; with SO_TIMESTAMPNS set, arrivals are the kernel's stamps (else: when read).
    compiled : bool, optional
        Use the compiled module (default: when it is built); False: the Python twin.
    """

    def __init__(self, sock: socket.socket, compiled: bool | None = None):
        self.sock = sock
        self.compiled = COMPILED if compiled is None else bool(compiled)
        if self.compiled and _wire is None:
            raise RuntimeError("lfd_deburr.cell._wire is not built (pip install -e .)")
        try:
            self.stamped = bool(sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS))
        except (OSError, TypeError):
            self.stamped = False
        if self.compiled:
            fd = sock.fileno()
            recv_cycle, drain = _wire.recv_cycle, _wire.drain_newest

            def recv(timeout_s: float, bufsize: int = 65536) -> tuple | None:
                got = recv_cycle(fd, timeout_s, bufsize, -1, 0, 1)  # no F/T socket
                return None if got is None else got[:3]

            self.recv = recv
            self.drain_newest = lambda source_key, size: drain(fd, source_key, size)

    def recv(self, timeout_s: float, bufsize: int = 65536) -> tuple[bytes, int, float] | None:
        """Wait up to ``timeout_s`` (s) for one datagram: ``(data, source_key, arrival_s)``,
        arrival on the monotonic clock; None on timeout or a transient error."""
        sock = self.sock
        sock.settimeout(max(0.0, timeout_s))
        try:
            if self.stamped:
                data, anc, _, addr = sock.recvmsg(bufsize, _CMSG_SPACE)
                arrived = arrival_from_stamp(anc)
            else:
                data, addr = sock.recvfrom(bufsize)
                arrived = time.monotonic()
        except (TimeoutError, BlockingIOError, InterruptedError, ConnectionRefusedError):
            return None
        return data, address_key(addr), arrived

    def drain_newest(self, source_key: int, size: int) -> tuple[bytes | None, float, int, int, int]:
        """Read every datagram waiting (never waits): ``(newest, arrival_s, n_ok,
        n_foreign, n_wrong_size)``. ``newest`` is the last datagram of exactly ``size``
        bytes from ``source_key`` (None if none), ``arrival_s`` its arrival (−inf if none);
        datagrams from elsewhere are counted as foreign, others of the source as wrong size."""
        sock = self.sock
        sock.setblocking(False)
        newest, arrived = None, -float("inf")
        n_ok = n_foreign = n_bad = 0
        while True:
            try:
                if self.stamped:
                    data, anc, _, addr = sock.recvmsg(2048, _CMSG_SPACE)
                else:
                    data, addr = sock.recvfrom(2048)
                    anc = ()
            except InterruptedError:
                continue
            except OSError:  # drained; or ICMP port unreachable while the sensor is down
                break
            if address_key(addr) != source_key:
                n_foreign += 1
            elif len(data) != size:
                n_bad += 1
            else:
                newest, n_ok = data, n_ok + 1
                arrived = arrival_from_stamp(anc) if self.stamped else time.monotonic()
        return newest, arrived, n_ok, n_foreign, n_bad


def lock_memory_functions() -> tuple[Callable[[], None], Callable[[], None]] | None:
    """``(lock, unlock)``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` and ``munlockall()``
    (OSError when not permitted), or None without the compiled module."""
    if _wire is None:
        return None
    return _wire.lock_memory, _wire.unlock_memory


_NO_FT = (None, -math.inf, 0, 0, 0)


def cycle_reader(
    robot: Datagrams, ft: Datagrams | None, ft_key: int, ft_size: int
) -> Callable[[float], tuple | None]:
    """One cycle's reads: ``read(timeout_s)`` waits for a controller datagram on ``robot``
    and, when one came, drains ``ft`` (if any) to its newest record of ``ft_size`` bytes
    from ``ft_key``: ``(data, source_key, arrival_s, newest, ft_arrival_s, n_ok,
    n_foreign, n_wrong)`` (see :meth:`Datagrams.recv` and :meth:`Datagrams.drain_newest`),
    or None on timeout. Compiled: one call for both."""
    if robot.compiled and (ft is None or ft.compiled):
        fd, ft_fd = robot.sock.fileno(), -1 if ft is None else ft.sock.fileno()
        recv_cycle = _wire.recv_cycle

        return lambda timeout_s: recv_cycle(fd, timeout_s, 65536, ft_fd, ft_key, ft_size)

    def read(timeout_s: float) -> tuple | None:
        got = robot.recv(timeout_s)
        if got is None:
            return None
        return got + (_NO_FT if ft is None else ft.drain_newest(ft_key, ft_size))

    return read


def _scan_rob_unbuilt(data: bytes, tags: tuple = ()) -> None:
    """Without the compiled module every packet goes to the general parser (RSI: expat;
    EGM: the protobuf runtime)."""
    return None


#: ``scan_rob(data, tags=())`` → IPOC, ``(ipoc, texts)`` or None: the compiled recogniser of
#: a canonical RSI packet (see ``_wire.c``); None sends the packet to
#: :func:`lfd_deburr.cell.rsi.parse_rob`, which gives the same answer or the error.
scan_rob = _wire.scan_rob if _wire is not None else _scan_rob_unbuilt


#: ``render(parts, values, order, counter)`` → the RSI answer of a compiled template
#: (:class:`lfd_deburr.cell.rsi.SenEncoder`'s ``parts`` and ``order``).
render = _wire.render if _wire is not None else _render_python


#: ``scan_egm(data)`` → ``(seqno, tm)`` or None: the compiled recogniser of a canonical ABB
#: ``EgmRobot`` of type DATA (``_egm.c``); None sends the message to
#: :func:`lfd_deburr.cell.egm.parse_robot`, which gives the same header or the error.
scan_egm = _wire.scan_egm if _wire is not None else _scan_rob_unbuilt


def _render_egm_python(seqno, tm, x, y, z, ex, ey, ez) -> bytes:
    from lfd_deburr.cell import egm

    return egm.encode_sensor(seqno, tm, (x, y, z), (ex, ey, ez))


#: ``render_egm(seqno, tm, x, y, z, ex, ey, ez)`` → the ``EgmSensor`` answer (a planned pose:
#: mm, deg), the bytes of :func:`lfd_deburr.cell.egm.encode_sensor`.
render_egm = _wire.render_egm if _wire is not None else _render_egm_python

#: The compiled cycle (:func:`lfd_deburr.cell.cycle.compiled_cycle` builds it), or None
#: without the compiled module.
Cycle = getattr(_wire, "Cycle", None)
