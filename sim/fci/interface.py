"""What the parts of ``FciServer`` see of each other, for the type checker only.

``FciServer`` (``sim.fci.server``) is assembled from mixins, one module per concern; each
mixin works on the server's attributes (set in ``FciServer.__init__``) and calls methods
another mixin defines. ``ServerParts`` declares those attributes and methods. The mixin
modules derive from it only under ``TYPE_CHECKING``; at run time they derive from ``object``,
so this module is never imported and changes nothing in the server's behaviour or speed.
"""

from __future__ import annotations

import socket
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from drivers.config import Scenario
    from sim import fci_protocol as fp
    from sim.box import ControllerBox, MotionOutcome
    from sim.fci.commands import _Settings
    from sim.fci.description import EndEffector, _Kinematics
    from sim.fci.motion import _Motion
    from sim.fci.sessions import _Session
    from sim.lab import Lab


class ServerParts:
    """The attributes of ``FciServer`` (see its ``__init__``) and the methods one of its parts
    calls on another (stubs: the mixins define them). A plain class, not a ``Protocol``: mypy
    would take a mixin's ``self.x = None`` as a new attribute of the mixin otherwise."""

    # configuration
    scenario: Scenario
    host: str
    port: int
    fault_port: int
    max_command_lag: int
    command_window_s: float
    busy_grace_s: float
    handshake_timeout_s: float
    # the box and the served model
    _lab: Optional[Lab]
    box: ControllerBox
    urdf: str
    ee: EndEffector
    kin: _Kinematics
    settings: _Settings
    # sockets and clients
    _listen: Optional[socket.socket]
    _udp: Optional[socket.socket]
    _fault: Optional[socket.socket]
    session: Optional[_Session]
    _handshaking: dict[socket.socket, _Session]
    _waiting: list[_Session]
    _serial: int
    # the motion and the stream
    motion: Optional[_Motion]
    _ended: Optional[tuple]
    _latest_cmd: Optional[fp.RobotCommand]
    _last_used_cmd_id: int
    _last_state_id: int
    _last_state_bytes: Optional[bytes]
    _last_state_sent: float
    _state_time: float
    _state_wall: float
    _udp_stamped: bool
    _deferred: list[tuple[int, bytes]]
    _anchor: float
    _stop: bool
    _events_seen: int
    _udp_problems: int
    _rec: np.ndarray
    _kin_key: Optional[tuple]
    _kin_vals: dict[str, np.ndarray]
    _flags_cache: dict[tuple[bool, ...], np.ndarray]
    # tick timing and missing commands, for status()
    _timing: dict[str, dict[str, float]]
    _timed_motion: Optional[_Motion]
    _timed_motion_ticks: int
    _missing_before: dict[str, int]

    # sim.fci.server
    def _log(self, level: int, msg: str) -> None: ...
    def info(self, msg: str) -> None: ...
    def warn(self, msg: str) -> None: ...
    def _relay_box_events(self) -> None: ...

    # sim.fci.sessions
    def _end_session(self, reason: str) -> None: ...
    def _send_tcp(self, data: bytes, session: Optional[_Session] = None) -> None: ...

    # sim.fci.commands
    def _on_connect(self, s: _Session, hdr: fp.Header, req: fp.ConnectRequest) -> None: ...
    def _on_move(self, s: _Session, hdr: fp.Header, req: fp.MoveRequest) -> None: ...
    def _on_stop_move(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None: ...
    def _on_set_collision_behavior(self, s: _Session, hdr: fp.Header,
                                   req: fp.SetCollisionBehaviorRequest) -> None: ...
    def _on_setter(self, s: _Session, hdr: fp.Header, req: Any) -> None: ...
    def _on_recovery(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None: ...
    def _on_get_robot_model(self, s: _Session, hdr: fp.Header, req: fp.EmptyRequest) -> None: ...

    # sim.fci.motion
    def _send_move_final(self, out: MotionOutcome, status: fp.MoveStatus) -> None: ...

    # sim.fci.state
    def _fill_static(self) -> None: ...
    def _send_state(self) -> None: ...
    def _send_state_if_new(self) -> None: ...
    def _read_udp(self) -> None: ...
