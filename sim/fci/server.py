"""The FCI server's core: ``FciServer``, its construction, sockets and single-threaded loop
(``select`` between ticks on the 1 ms schedule). The behaviour is described in the package
docstring (``sim.fci``)."""

from __future__ import annotations

import logging
import select
import socket
import time
from typing import Callable, Optional

import numpy as np

from drivers.config import Scenario, scenario_from_dict
from sim import fci_protocol as fp
from sim.box import DT, MotionOutcome
from sim.backends import box_for, lab_for
from sim.fci.commands import _CommandHandlers, _Settings
from sim.fci.common import (DEFAULT_BUSY_GRACE_S, DEFAULT_COMMAND_WINDOW_S, DEFAULT_FAULT_PORT, DEFAULT_HOST,
                            DEFAULT_MAX_COMMAND_LAG, DEFAULT_PORT, HANDSHAKE_TIMEOUT_S, KEEPALIVE_S,
                            LATE_RESTART_S, LISTEN_BACKLOG, LOG, _close_quietly, _is_loopback,
                            _stamp_arrivals)
from sim.fci.description import EndEffector, _Kinematics, franka_urdf
from sim.fci import realtime
from sim.fci.faults import _SideChannel
from sim.fci.motion import _Motion, _MotionTicks
from sim.fci.sessions import _Session, _TcpSessions
from sim.fci.state import _StateStream

#: How often the loop collects garbage while no motion runs, s (``sim.fci.realtime``).
GC_PERIOD_S = 1.0


class FciServer(_TcpSessions, _CommandHandlers, _MotionTicks, _StateStream, _SideChannel):
    """The emulated controller box served over FCI (TCP + UDP) on ``host``.

    Args:
        scenario: the run's scenario (the box's limits, checks, faults, seed).
        host: address to bind, default 127.0.0.1 (keep it on loopback: there is no
            authentication).
        port: TCP command port (libfranka always uses 1337).
        fault_port: UDP fault-injection port on the loopback interface; 0 picks a free one,
            -1 disables the side channel.
        max_command_lag: a command answering a state at most this many ids older than the
            latest still counts (default 0: only an answer to the latest state counts).
        command_window_s: a client always has at least this long after a state was sent to
            answer it (s): a tick whose command has not arrived yet waits for it up to then.
            The real box needs microseconds per cycle and gives its client nearly the whole
            millisecond; this box needs a few hundred microseconds of Python, and the window
            keeps that from being charged to the client.
        busy_grace_s: how long a second client waits for the first to leave before it is
            refused, s.
        handshake_timeout_s: a new connection must send a complete Connect within this, s, or
            it is closed.
        lab: build the pybullet lab (contact reflexes, obstacle faults), as the in-process
            sim driver does; False runs the box without contacts.

    Use ``open()`` (binds; raises OSError), then ``serve()`` (returns after ``request_stop()``,
    e.g. from a signal handler), then ``close()``.

    The protocol's parts are mixins, one module each (``sim.fci``'s docstring lists them):
    TCP sessions, request handlers, the 1 kHz tick, the state datagram, the side channel.
    """

    def __init__(self, scenario: Scenario, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 fault_port: int = DEFAULT_FAULT_PORT, max_command_lag: int = DEFAULT_MAX_COMMAND_LAG,
                 command_window_s: float = DEFAULT_COMMAND_WINDOW_S, busy_grace_s: float = DEFAULT_BUSY_GRACE_S,
                 handshake_timeout_s: float = HANDSHAKE_TIMEOUT_S, lab: bool = True):
        if not 0 <= port <= 65535:
            raise ValueError(f"port = {port}: must be in 0..65535")
        if not -1 <= fault_port <= 65535:
            raise ValueError(f"fault_port = {fault_port}: must be -1 (off) or in 0..65535")
        if max_command_lag < 0:
            raise ValueError(f"max_command_lag = {max_command_lag}: must be >= 0")
        if not 0.0 <= command_window_s <= 0.01:
            raise ValueError(f"command_window_s = {command_window_s}: must be in [0, 0.01] s")
        self.scenario = scenario
        self.host, self.port, self.fault_port = host, port, fault_port
        self.max_command_lag = int(max_command_lag)
        self.command_window_s = float(command_window_s)
        self.busy_grace_s, self.handshake_timeout_s = float(busy_grace_s), float(handshake_timeout_s)
        self._lab = None
        if lab:
            self._lab = lab_for(scenario)
        self.box = box_for(scenario, self._lab)
        if self._lab is not None:
            self._lab.set_joint_positions(self.box.q)
        self.urdf = franka_urdf(scenario)
        self.ee = EndEffector.of(scenario)
        self.kin = _Kinematics(self.urdf, self.ee)
        self.settings = _Settings(K_theta=tuple(float(k) for k in self.box.joint_stiffness))
        self.kin.set_frames(self.ee.F_T_NE @ self.settings.NE_T_EE, self.settings.EE_T_K)
        scenario_from_dict({})  # warm the config machinery: the first validation is slow

        self._listen: Optional[socket.socket] = None
        self._udp: Optional[socket.socket] = None
        self._fault: Optional[socket.socket] = None
        self.session: Optional[_Session] = None
        self._handshaking: dict[socket.socket, _Session] = {}  # accepted, no complete Connect yet (oldest first)
        self._waiting: list[_Session] = []  # sent Connect, wait for control (oldest first)
        self._serial = 0
        self.motion: Optional[_Motion] = None
        self._ended: Optional[tuple] = None  # (motion, outcome, Move status, index) to log after the state
        self._latest_cmd: Optional[fp.RobotCommand] = None
        self._last_used_cmd_id = -1
        self._last_state_id = -1
        self._last_state_bytes: Optional[bytes] = None
        self._last_state_sent = 0.0  # time.monotonic() of the last datagram (state or keepalive)
        self._state_time = 0.0  # time.monotonic() when the state _last_state_id was sent
        self._state_wall = 0.0  # time.time() then: a command's kernel arrival stamp is on that clock
        self._udp_stamped = False  # the kernel stamps each command's arrival (SO_TIMESTAMPNS)
        self._deferred: list[tuple[int, bytes]] = []  # (box cycle, TCP bytes) sent when that cycle is due
        self._anchor = 0.0
        self._next_gc = 0.0  # time.monotonic() of the next garbage collection (between motions)
        self._stop = False
        self._events_seen = 0
        self._udp_problems = 0
        self._rec = fp.new_robot_state()
        self._kin_key: Optional[tuple] = None
        self._kin_vals: dict[str, np.ndarray] = {}
        self._flags_cache: dict[tuple[bool, ...], np.ndarray] = {}
        # tick timing and missing commands for status(), kept by _count_tick
        self._timing = {scope: {"ticks": 0, "late_ticks": 0, "max_late_s": 0.0, "overdue_ticks": 0,
                                "max_sent_late_s": 0.0} for scope in ("all", "motion")}
        self._timed_motion: Optional[_Motion] = None  # the latest motion that ran
        self._timed_motion_ticks = 0  # its ticks when last counted
        self._missing_before = {"motions": 0, "ticks": 0, "missing": 0, "longest_run": 0}  # of earlier motions
        self._fill_static()

    # ------------------------------------------------------------------ logging
    def _log(self, level: int, msg: str) -> None:
        LOG.log(level, "[box t=%10.3f s] %s", self.box.time_s, msg)

    def info(self, msg: str) -> None:
        self._log(logging.INFO, msg)

    def warn(self, msg: str) -> None:
        self._log(logging.WARNING, msg)

    def _relay_box_events(self) -> None:
        ev = self.box.events
        while self._events_seen < len(ev):
            LOG.info("box %s", ev[self._events_seen])
            self._events_seen += 1

    # ------------------------------------------------------------------ sockets
    def open(self) -> None:
        """Bind the TCP command port, the UDP state socket and the fault port.

        Raises:
            OSError: a port is taken or the address is not local; the message says which.
        """
        try:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                ls.bind((self.host, self.port))
            except OSError as exc:
                ls.close()
                raise OSError(exc.errno, f"cannot listen on TCP {self.host}:{self.port}: {exc.strerror}"
                              + (" (another FCI server or robot emulator is running there; libfranka always "
                                 "uses port 1337, so give this server its own loopback address, e.g. "
                                 "--host 127.0.0.2)" if exc.errno == 98 else "")) from None
            ls.listen(LISTEN_BACKLOG)
            ls.setblocking(False)
            self._listen = ls
            self.port = ls.getsockname()[1]
            us = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            us.bind((self.host, 0))
            us.setblocking(False)
            self._udp_stamped = _stamp_arrivals(us)
            self._udp = us
            if self.fault_port >= 0:
                fhost = self.host if _is_loopback(self.host) else "127.0.0.1"
                fs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    fs.bind((fhost, self.fault_port))
                except OSError as exc:
                    fs.close()
                    raise OSError(exc.errno, f"cannot bind the fault port UDP {fhost}:{self.fault_port}: "
                                  f"{exc.strerror} (choose another with --fault-port, 0 for any free one, "
                                  "-1 to disable)") from None
                fs.setblocking(False)
                self._fault = fs
                self.fault_port = fs.getsockname()[1]
        except OSError:
            self.close()
            raise

    @property
    def fault_address(self) -> Optional[tuple[str, int]]:
        """(host, port) of the fault side channel, or None when it is off."""
        return self._fault.getsockname() if self._fault is not None else None

    def ready_line(self) -> str:
        """The line printed when the server is ready."""
        if self._udp is None:
            raise RuntimeError("fci_server: not open (ready_line needs the sockets of open())")
        fault = (f"fault injection on udp {self.fault_address[0]}:{self.fault_address[1]}"
                 if self.fault_address else "fault injection off")
        return (f"fci_server: listening on {self.host}:{self.port} (FCI protocol version {fp.VERSION}, "
                f"state udp {self._udp.getsockname()[0]}:{self._udp.getsockname()[1]}, {fault})")

    def request_stop(self) -> None:
        """Make ``serve()`` return after the current iteration (signal-handler safe)."""
        self._stop = True

    def close(self) -> None:
        """Brake a running motion, close every socket and the lab. Idempotent."""
        if self.motion is not None:
            out = (self.box.stop_motion("server shutting down") if self.motion.phase == "running"
                   else MotionOutcome("stopped", 0))
            self._send_move_final(out, fp.MoveStatus.ABORTED)
        self.motion = None
        for s in [self.session] + self._waiting + list(self._handshaking.values()):
            if s is not None:
                _close_quietly(s.sock)
        self.session, self._waiting, self._handshaking = None, [], {}
        for sock in (self._listen, self._udp, self._fault):
            if sock is not None:
                _close_quietly(sock)
        self._listen = self._udp = self._fault = None
        self._relay_box_events()
        if self._lab is not None:
            self._lab.close()
            self._lab = None

    # ------------------------------------------------------------------ main loop
    def serve(self, should_stop: Optional[Callable[[], bool]] = None) -> None:
        """Run until ``request_stop()`` (or ``should_stop()`` returns True)."""
        if self._listen is None:
            raise RuntimeError("call open() before serve()")
        self._anchor = time.monotonic() - self.box.cycle * DT
        while not self._stop and not (should_stop is not None and should_stop()):
            # the sockets are served between every two ticks, also when ticks are overdue
            due = self._anchor + (self.box.cycle + 1) * DT
            timeout = min(max(due - time.monotonic(), 0.0), 0.05)
            rlist = [s.sock for s in ([self.session] if self.session else [])] + list(self._handshaking)
            # during a motion the tick reads the commands itself (_await_command): a command
            # arriving between ticks wakes nobody, so the loop wakes once a cycle, not twice
            udp = self._udp if self.motion is None else None
            rlist += [sock for sock in (udp, self._fault, self._listen) if sock is not None]
            try:
                readable, _, _ = select.select(rlist, [], [], timeout)
            except InterruptedError:
                readable = []
            for sock in readable:
                try:
                    self._dispatch(sock)
                except Exception as exc:  # noqa: BLE001 - the server must outlive any client
                    LOG.exception("[box t=%10.3f s] internal error handling a socket: %s", self.box.time_s, exc)
                    if self.session is not None and sock is self.session.sock:
                        self._end_session(f"internal error: {exc}")
                    elif sock in self._handshaking:
                        self._drop_handshake(self._handshaking[sock], f"internal error: {exc}")
            self._housekeeping()
            now = time.monotonic()
            due = self._anchor + (self.box.cycle + 1) * DT  # a handler may have moved the box's clock
            if now >= due:
                late = now - due
                if late > LATE_RESTART_S:  # this tick starts the schedule anew: no burst of catch-up ticks
                    self._anchor += late
                try:
                    self._tick()
                except Exception as exc:  # noqa: BLE001 - a box bug must not take the server down
                    self._tick_failed(exc)
                self._count_tick(due, now)

    def _dispatch(self, sock: socket.socket) -> None:
        if self.session is not None and sock is self.session.sock:
            self._read_session()
        elif sock is self._udp:
            self._read_udp()
        elif sock is self._fault:
            self._read_fault()
        elif sock is self._listen:
            self._accept()
        elif sock in self._handshaking:
            self._read_handshake(self._handshaking[sock])

    def _housekeeping(self) -> None:
        now = time.monotonic()
        for h in list(self._handshaking.values()):
            if now - h.opened > self.handshake_timeout_s:
                self.warn(f"{h.name} sent no complete Connect within {self.handshake_timeout_s:g} s "
                          f"(received {h.framer.describe_pending()}); closing the connection")
                self._drop_handshake(h, "handshake timeout")
        if self.session is None:
            self._promote_waiting()
        now = time.monotonic()
        for w in list(self._waiting):
            if now - w.waiting_since > self.busy_grace_s:
                self._waiting.remove(w)
                self._refuse(w)
        while self._deferred and self._anchor + self._deferred[0][0] * DT <= now:
            _, data = self._deferred.pop(0)
            self._send_tcp(data)
        if self._last_state_bytes is not None and now - self._last_state_sent > KEEPALIVE_S:
            self._send_udp(self._last_state_bytes)
        if self.motion is None and now >= self._next_gc:  # between motions only: never inside the ticks of one
            realtime.collect()
            self._next_gc = time.monotonic() + GC_PERIOD_S
