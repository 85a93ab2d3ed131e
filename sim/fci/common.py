"""What the FCI server's parts share: its logger (``sim.fci_server``), the defaults of its
command line and ``[emulator]`` keys, its timing and connection constants, its socket helpers."""

from __future__ import annotations

import ipaddress
import logging
import socket
import struct
import sys
import time
from typing import Optional

from drivers.config import EmulatorConfig

LOG = logging.getLogger("sim.fci_server")

#: Defaults of the command line (and of the config keys the server would need).
_EM = EmulatorConfig()  # the defaults live in the config schema (the [emulator] section)
DEFAULT_HOST = _EM.host
DEFAULT_PORT = _EM.port
DEFAULT_FAULT_PORT = _EM.fault_port
DEFAULT_MAX_COMMAND_LAG = _EM.max_command_lag
DEFAULT_COMMAND_WINDOW_S = _EM.command_window_s
DEFAULT_BUSY_GRACE_S = _EM.busy_grace_s
#: A new connection must complete its Connect request (header and payload) within this, s,
#: or it is logged and closed. libfranka sends Connect right after the TCP connect, so a real
#: client needs well under a millisecond (tens of ms when this machine is loaded); 2 s is a
#: wide margin above that. A connection in its handshake blocks no other client, so the
#: timeout only bounds how long a stalled one keeps its socket.
HANDSHAKE_TIMEOUT_S = 2.0
#: At most this many connections may be in their handshake at once; a new one beyond it
#: closes the oldest (a flood of idle connections cannot exhaust the server's sockets, and
#: their descriptors stay below select()'s limit of 1024).
MAX_HANDSHAKES = 256
#: Backlog of the listening socket (the kernel caps it at net.core.somaxconn, 4096 by
#: default): a burst of connects while this process waits for a core must not overflow it,
#: or the client's SYN is dropped and retried only 1 s later.
LISTEN_BACKLOG = socket.SOMAXCONN
#: At most this many connections are accepted per pass of the loop (the rest at the next).
ACCEPT_BATCH = 64
#: A tick that starts later than this after its due time restarts the 1 ms schedule from
#: itself (s); smaller lateness (the loop's wake-up jitter) is absorbed by the next tick.
LATE_RESTART_S = 0.25e-3
#: During a pause of the stream the last state is resent this often, s.
KEEPALIVE_S = 0.1
#: Connect status sent to a refused second client (not a protocol value; libfranka
#: raises "Protocol error during connection attempt").
CONNECT_STATUS_BUSY = 2


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _close_quietly(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass


#: Linux's SO_TIMESTAMPNS (the old, 64-bit-time value; Python's socket module does not name it).
_SO_TIMESTAMPNS = 35
_STAMP = struct.Struct("qq")  # struct timespec: s, ns (CLOCK_REALTIME)
_ANCILLARY_BYTES = socket.CMSG_SPACE(_STAMP.size) if hasattr(socket, "CMSG_SPACE") else 0


def _stamp_arrivals(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival on ``sock`` (Linux); False where it
    cannot, and the reader then takes the time it reads a datagram."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _recv_stamped(sock: socket.socket, stamped: bool) -> tuple[bytes, tuple, float]:
    """One datagram from non-blocking ``sock``: (data, sender, arrival time.time() s). The
    arrival is the kernel's stamp when ``stamped`` (``_stamp_arrivals``), else now. Raises
    BlockingIOError when none is waiting."""
    if not stamped:
        data, addr = sock.recvfrom(4096)
        return data, addr, time.time()
    data, ancillary, _flags, addr = sock.recvmsg(4096, _ANCILLARY_BYTES)
    arrival: Optional[float] = None
    for level, kind, raw in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= _STAMP.size:
            sec, nsec = _STAMP.unpack_from(raw)
            arrival = sec + nsec * 1e-9
    return data, addr, time.time() if arrival is None else arrival
