"""The FCI server's TCP side: accepting connections, their handshake (until a complete
Connect), the queue of clients waiting for control, the served session, reading its
requests and dispatching them to the handlers (``sim.fci.commands``)."""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Optional

from sim import fci_protocol as fp
from sim.fci.common import ACCEPT_BATCH, CONNECT_STATUS_BUSY, LOG, MAX_HANDSHAKES, _close_quietly

if TYPE_CHECKING:  # the type checker sees the server's other parts (sim.fci.interface)
    from sim.fci.interface import ServerParts
else:
    ServerParts = object


@dataclass
class _Session:
    sock: socket.socket
    peer: tuple[str, int]
    opened: float  # time.monotonic() of accept
    framer: fp.TcpFramer = field(default_factory=fp.TcpFramer)
    inbox: list = field(default_factory=list)  # (Header, payload) received before it was served, Connect first
    waiting_since: float = 0.0  # time.monotonic() when its Connect arrived
    queued: bool = False  # its Connect arrived while another client was served
    udp_addr: Optional[tuple[str, int]] = None  # where states go, after Connect
    serial: int = 0

    @property
    def name(self) -> str:
        return f"client #{self.serial} ({self.peer[0]}:{self.peer[1]})"


class _TcpSessions(ServerParts):
    """The client connections of ``FciServer`` (one served at a time).

    A part of ``FciServer`` (``sim.fci.server``), not used alone: it works on the server's
    attributes, set in ``FciServer.__init__``.
    """

    # ------------------------------------------------------------------ TCP sessions
    def _accept(self) -> None:
        """Accept the connections the listening socket holds (up to ACCEPT_BATCH, the rest at the
        next pass); each one is in its handshake until its Connect arrives (``_read_handshake``)."""
        assert self._listen is not None
        for _ in range(ACCEPT_BATCH):
            try:
                sock, peer = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.warn(f"accept failed: {exc}")
                return
            try:
                sock.setblocking(True)
                sock.settimeout(1.0)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError as exc:  # e.g. the peer reset it already
                self.warn(f"cannot set up the connection from {peer[0]}:{peer[1]}: {exc}")
                _close_quietly(sock)
                continue
            self._serial += 1
            s = _Session(sock, peer[:2], time.monotonic(), serial=self._serial)
            if len(self._handshaking) >= MAX_HANDSHAKES:
                old = next(iter(self._handshaking.values()))
                self.warn(f"{MAX_HANDSHAKES} connections without a complete Connect: closing the oldest, "
                          f"{old.name}")
                self._drop_handshake(old, "too many connections in their handshake")
            self._handshaking[sock] = s
            self.info(f"{s.name} connected")

    def _drop_handshake(self, s: _Session, reason: str) -> None:
        """Close a connection that has not sent its Connect yet."""
        self._handshaking.pop(s.sock, None)
        self.info(f"{s.name} disconnected: {reason}")
        _close_quietly(s.sock)

    def _read_handshake(self, s: _Session) -> None:
        """Read a connection in its handshake. When its first message is complete and is a
        Connect, it (with anything sent after it) goes to the queue of clients waiting for
        control (``_promote_waiting`` serves it at once when no client is connected)."""
        try:
            data = s.sock.recv(65536)
        except (BlockingIOError, InterruptedError, socket.timeout):
            return
        except OSError as exc:
            self._drop_handshake(s, f"TCP receive failed: {exc}")
            return
        if not data:
            rest = s.framer.describe_pending()
            if rest != "nothing":
                self.warn(f"{s.name} closed the connection after sending {rest}")
            self._drop_handshake(s, "connection closed by the client before Connect")
            return
        try:
            messages = s.framer.feed(data)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name} sent a malformed message: {exc}; closing the connection")
            self._drop_handshake(s, "protocol error")
            return
        if not messages:
            return
        hdr = messages[0][0]
        if hdr.command != fp.Command.CONNECT:
            name = fp.Command(hdr.command).name if hdr.command in fp.Command._value2member_map_ else \
                f"command id {hdr.command}"
            self.warn(f"{s.name} sent {name} before Connect; closing the connection")
            self._drop_handshake(s, "command before Connect")
            return
        del self._handshaking[s.sock]
        s.inbox = messages
        s.waiting_since = time.monotonic()
        self._waiting.append(s)
        if self.session is not None or len(self._waiting) > 1:
            s.queued = True
            busy = self.session.name if self.session is not None else "another client"
            self.warn(f"{s.name} sent Connect while {busy} is being served: it waits up to "
                      f"{self.busy_grace_s:g} s, then is refused")

    def _promote_waiting(self) -> None:
        """Serve the oldest waiting client (none is connected): handle its Connect and what
        came with it; repeat if that ended it at once (e.g. an incompatible version)."""
        while self.session is None and self._waiting:
            s = self._waiting.pop(0)
            self.session = s
            if s.queued:
                self.info(f"{s.name} (waiting) is now served")
            inbox, s.inbox = s.inbox, []
            try:
                for hdr, payload in inbox:
                    if self.session is not s:
                        break
                    self._handle_message(s, hdr, payload)
            except Exception as exc:  # noqa: BLE001 - the server must outlive any client
                LOG.exception("[box t=%10.3f s] internal error serving %s: %s", self.box.time_s, s.name, exc)
                if self.session is s:
                    self._end_session(f"internal error: {exc}")

    def _refuse(self, s: _Session) -> None:
        """Answer a waiting client's Connect with the busy status and close it."""
        hdr = s.inbox[0][0] if s.inbox else None
        if hdr is not None and hdr.command == fp.Command.CONNECT:
            try:
                s.sock.sendall(fp.pack_header(fp.Command.CONNECT, hdr.command_id, fp.HEADER_SIZE + 3)
                               + bytes([CONNECT_STATUS_BUSY]) + fp.VERSION.to_bytes(2, "little"))
            except OSError:  # gone
                pass
        self.warn(f"{s.name} refused: {self.session.name if self.session else 'another client'} is connected "
                  "(one client at a time)")
        _close_quietly(s.sock)

    def _end_session(self, reason: str) -> None:
        s = self.session
        if s is None:
            return
        self.session = None
        m = self.motion
        if m is not None:
            if m.phase == "running":
                self.box.stop_motion(f"{s.name} gone")
                if self._lab is not None:
                    self._lab.set_joint_positions(self.box.q)
            self.motion = None
            self.warn(f"{s.name} left during a motion: the arm braked to rest, mode {self.box.state().robot_mode.name}")
        self._latest_cmd = None
        self._deferred.clear()
        self._relay_box_events()
        self.info(f"{s.name} disconnected: {reason}")
        _close_quietly(s.sock)  # a waiting client is served by the next _housekeeping

    def _read_session(self) -> None:
        s = self.session
        assert s is not None
        try:
            data = s.sock.recv(65536)
        except (BlockingIOError, InterruptedError, socket.timeout):
            return
        except OSError as exc:
            self._end_session(f"TCP receive failed: {exc}")
            return
        if not data:
            rest = s.framer.describe_pending()
            if rest != "nothing":
                self.warn(f"{s.name} closed the connection after sending {rest}")
            self._end_session("connection closed by the client")
            return
        try:
            messages = s.framer.feed(data)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name} sent a malformed message: {exc}; closing the connection")
            self._end_session("protocol error")
            return
        for hdr, payload in messages:
            if self.session is not s:
                return
            self._handle_message(s, hdr, payload)

    def _send_tcp(self, data: bytes, session: Optional[_Session] = None) -> None:
        s = session or self.session
        if s is None:
            return
        try:
            s.sock.sendall(data)
        except OSError as exc:
            self.warn(f"cannot send to {s.name}: {exc}")
            if s is self.session:
                self._end_session(f"TCP send failed: {exc}")

    def _handle_message(self, s: _Session, hdr: fp.Header, payload: bytes) -> None:
        if s.udp_addr is None and hdr.command != fp.Command.CONNECT:
            name = fp.Command(hdr.command).name if hdr.command in fp.Command._value2member_map_ else \
                f"command id {hdr.command}"
            self.warn(f"{s.name} sent {name} before Connect; closing the connection")
            self._end_session("command before Connect")
            return
        try:
            cmd = fp.command_of(hdr)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name}: {exc}; message skipped")
            return
        try:
            req = fp.parse_request(hdr, payload)
        except fp.ProtocolError as exc:
            self.warn(f"{s.name}: {exc}")
            if cmd == fp.Command.CONNECT:
                self._end_session("malformed Connect")
            else:
                self._reject(cmd, hdr.command_id)
            return
        handlers: dict[fp.Command, Callable[[_Session, fp.Header, Any], None]] = {
            fp.Command.CONNECT: self._on_connect,
            fp.Command.MOVE: self._on_move,
            fp.Command.STOP_MOVE: self._on_stop_move,
            fp.Command.SET_COLLISION_BEHAVIOR: self._on_set_collision_behavior,
            fp.Command.SET_JOINT_IMPEDANCE: self._on_setter,
            fp.Command.SET_CARTESIAN_IMPEDANCE: self._on_setter,
            fp.Command.SET_GUIDING_MODE: self._on_setter,
            fp.Command.SET_EE_TO_K: self._on_setter,
            fp.Command.SET_NE_TO_EE: self._on_setter,
            fp.Command.SET_LOAD: self._on_setter,
            fp.Command.AUTOMATIC_ERROR_RECOVERY: self._on_recovery,
            fp.Command.GET_ROBOT_MODEL: self._on_get_robot_model,
        }
        handlers[cmd](s, hdr, req)

    def _reject(self, cmd: fp.Command, command_id: int) -> None:
        """Answer a request that could not be parsed with the command's rejection status."""
        status = {fp.Command.MOVE: fp.MoveStatus.INVALID_ARGUMENT_REJECTED,
                  fp.Command.STOP_MOVE: fp.StopMoveStatus.COMMAND_NOT_POSSIBLE_REJECTED,
                  fp.Command.AUTOMATIC_ERROR_RECOVERY: fp.AutomaticErrorRecoveryStatus.COMMAND_NOT_POSSIBLE_REJECTED,
                  }.get(cmd, fp.GetterSetterStatus.INVALID_ARGUMENT_REJECTED)
        if cmd == fp.Command.GET_ROBOT_MODEL:
            rejected = fp.GetRobotModelStatus.COMMAND_NOT_POSSIBLE_REJECTED
            self._send_tcp(fp.pack_robot_model_response(command_id, rejected, ""))
        else:
            self._send_tcp(fp.pack_response(cmd, command_id, int(status)))
