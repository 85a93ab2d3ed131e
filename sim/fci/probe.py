"""Is an FCI server ready? The client's handshake, done once: TCP connect to port 1337,
a Connect request (protocol version 10, our UDP port), its response, then the first
RobotState datagram. ``probe`` returns when a state has arrived, or says what failed
within ``timeout_s``. It takes no control of the arm (no Move, no setter) and closes the
connection at once, so a server that serves one client at a time is free again right after.

``python -m sim.fci_server --check HOST`` and ``hil emulator --check HOST`` run it and exit
0 (ready) or 1 (not ready, with the reason on stderr).
"""

from __future__ import annotations

import errno
import socket
import time
from dataclasses import dataclass
from typing import Optional

from sim import fci_protocol as fp

#: Exit codes of the check.
CHECK_READY, CHECK_NOT_READY = 0, 1


@dataclass(frozen=True)
class ProbeResult:
    """What the probe found. ``ok``: a robot state arrived. ``message``: one line for a person.
    ``elapsed_s``: from the start of the probe to its answer, s. ``message_id``,
    ``robot_mode``: of the first state (None without one)."""

    ok: bool
    message: str
    elapsed_s: float
    message_id: Optional[int] = None
    robot_mode: Optional[int] = None


def _recv_exactly(sock: socket.socket, n: int, deadline: float) -> bytes:
    data = b""
    while len(data) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"{len(data)} of {n} bytes of the Connect response")
        sock.settimeout(left)
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError(f"the server closed the connection after {len(data)} of {n} bytes "
                                  "of the Connect response")
        data += chunk
    return data


def probe(host: str, timeout_s: float = 5.0, port: int = fp.COMMAND_PORT) -> ProbeResult:
    """Perform the FCI client's handshake against ``host`` and wait for one robot state.

    Args:
        host: the server's address (an emulator's 127.0.0.x, or a robot's).
        timeout_s: the whole probe's budget, s (> 0).
        port: the TCP command port (libfranka always uses 1337).

    Returns:
        A ``ProbeResult``; it never raises for what the server does or does not do.

    Raises:
        ValueError: ``timeout_s`` is not > 0.
    """
    if not timeout_s > 0:
        raise ValueError(f"timeout_s = {timeout_s}: must be > 0 s")
    t0 = time.monotonic()
    deadline = t0 + timeout_s

    def result(ok: bool, msg: str, mid: Optional[int] = None, mode: Optional[int] = None) -> ProbeResult:
        return ProbeResult(ok, msg, time.monotonic() - t0, mid, mode)

    where = f"{host}:{port}"
    try:
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        return result(False, f"cannot open a UDP socket: {exc}")
    tcp: Optional[socket.socket] = None
    try:
        try:
            tcp = socket.create_connection((host, port), timeout=max(deadline - time.monotonic(), 1e-3))
        except socket.timeout:
            return result(False, f"no FCI server at {where}: TCP connect timed out after {timeout_s:g} s")
        except OSError as exc:
            if exc.errno == errno.ECONNREFUSED:
                return result(False, f"no FCI server at {where}: connection refused (nothing listens there)")
            return result(False, f"no FCI server at {where}: {exc.strerror or exc}")
        udp.bind((tcp.getsockname()[0], 0))
        req = fp.pack_request(fp.Command.CONNECT, 1, fp.ConnectRequest(fp.VERSION, udp.getsockname()[1]))
        try:
            tcp.settimeout(max(deadline - time.monotonic(), 1e-3))
            tcp.sendall(req)
            head = _recv_exactly(tcp, fp.HEADER_SIZE, deadline)
            header = fp.parse_header(head)
            payload = _recv_exactly(tcp, header.payload_size, deadline)
            resp = fp.parse_response(header, payload)
        except (TimeoutError, socket.timeout) as exc:
            return result(False, f"the server at {where} accepted the connection but did not answer Connect "
                                 f"within {timeout_s:g} s ({exc}): stalled, busy or not an FCI server")
        except (ConnectionError, OSError) as exc:
            return result(False, f"the server at {where} dropped the handshake: {exc}")
        except fp.ProtocolError as exc:
            return result(False, f"the server at {where} answered Connect with something else: {exc}")
        if header.command != fp.Command.CONNECT:
            return result(False, f"the server at {where} answered Connect with command {header.command}")
        if resp.status != fp.ConnectStatus.SUCCESS:
            try:
                name = fp.ConnectStatus(resp.status).name
            except ValueError:
                name = f"status {resp.status}, not in the protocol (a server busy with another client refuses so)"
            return result(False, f"the server at {where} refused Connect: {name} (server protocol version "
                                 f"{resp.version}, ours {fp.VERSION})")
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return result(False, f"the server at {where} answered Connect but sent no robot state within "
                                     f"{timeout_s:g} s")
            udp.settimeout(left)
            try:
                data = udp.recv(4096)
            except (TimeoutError, socket.timeout):
                continue
            except OSError as exc:
                return result(False, f"receiving the robot state from {where}: {exc}")
            try:
                state = fp.parse_robot_state(data)
            except fp.ProtocolError as exc:
                return result(False, f"the server at {where} sent a datagram that is not a robot state: {exc}")
            mid, mode = int(state["message_id"]), int(state["robot_mode"])
            return result(True, f"FCI server at {where} ready: protocol version {resp.version}, robot state "
                                f"{mid} arrived (robot mode {mode})", mid, mode)
    finally:
        if tcp is not None:
            tcp.close()
        udp.close()
