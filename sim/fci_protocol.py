"""The Franka Control Interface (FCI) network protocol, version 10: message layouts, enums,
packing and parsing.

This is the wire format libfranka 0.18 to 0.21 (pylibfranka 0.21.x) speaks with the
controller box (``/work/shared/docs/FCI_PROTOCOL.md`` has the facts; libfranka-common's
``research_interface/robot/service_types.h`` and ``rbk_types.h`` are the reference). It is
our own implementation: plain ``struct`` for the TCP messages, numpy structured dtypes for
the two UDP datagrams.

Transport. TCP (port 1337) carries commands and their responses: a 12-byte header
(command u32, command_id u32, size u32, where size counts the header too) and a fixed
payload per command (GetRobotModel's response carries variable-length URDF text). UDP
carries the 1 kHz ``RobotState`` (server to client, 1377 bytes) and ``RobotCommand``
(client to server, 371 bytes). Everything is little-endian and packed.

Frames and units on the wire: joint quantities J1..J7 in rad, rad/s, rad/s^2, Nm;
4x4 homogeneous transforms as 16 values in column-major order, lengths in m; Cartesian
twists and wrenches as (x, y, z, rx, ry, rz) in m/s, rad/s, N, Nm; the robot base frame is
O, the flange F, the nominal end effector NE, the end effector EE, the stiffness frame K.
The state's floats are float32 (the client widens them to double), the command's doubles.

Every parser raises ``ProtocolError`` (a ``ValueError``) with a message that says what was
expected and what arrived; nothing here does I/O.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np

#: Protocol version this module speaks (libfranka-common's ``kVersion``).
VERSION = 10
#: TCP port of the command channel (``kCommandPort``); libfranka's Robot(host) always uses it.
COMMAND_PORT = 1337
#: The largest TCP message a server accepts, bytes. The largest request of version 10 is
#: SetCollisionBehavior (428 bytes); anything far above is a corrupt size field.
MAX_REQUEST_SIZE = 64 * 1024


class ProtocolError(ValueError):
    """A message that does not follow the FCI protocol (wrong size, unknown value, truncated)."""


# ---------------------------------------------------------------------------------------
# enums


class Command(enum.IntEnum):
    """TCP command ids (the header's ``command`` field), protocol version 10."""

    CONNECT = 0
    MOVE = 1
    STOP_MOVE = 2
    SET_COLLISION_BEHAVIOR = 3
    SET_JOINT_IMPEDANCE = 4
    SET_CARTESIAN_IMPEDANCE = 5
    SET_GUIDING_MODE = 6
    SET_EE_TO_K = 7
    SET_NE_TO_EE = 8
    SET_LOAD = 9
    AUTOMATIC_ERROR_RECOVERY = 10
    GET_ROBOT_MODEL = 11


class ConnectStatus(enum.IntEnum):
    SUCCESS = 0
    INCOMPATIBLE_LIBRARY_VERSION = 1


class MoveControllerMode(enum.IntEnum):
    """Controller of a Move request (u32)."""

    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2


class MoveMotionGeneratorMode(enum.IntEnum):
    """Motion generator of a Move request (u32); note the state's enum is shifted by one."""

    JOINT_POSITION = 0
    JOINT_VELOCITY = 1
    CARTESIAN_POSITION = 2
    CARTESIAN_VELOCITY = 3
    NONE = 4


class MoveStatus(enum.IntEnum):
    """Statuses of a Move response: MOTION_STARTED at once, then one final status."""

    SUCCESS = 0
    MOTION_STARTED = 1
    PREEMPTED = 2
    PREEMPTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 3
    COMMAND_REJECTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 4
    COMMAND_NOT_POSSIBLE_REJECTED = 5
    START_AT_SINGULAR_POSE_REJECTED = 6
    INVALID_ARGUMENT_REJECTED = 7
    REFLEX_ABORTED = 8
    EMERGENCY_ABORTED = 9
    INPUT_ERROR_ABORTED = 10
    ABORTED = 11


class GetterSetterStatus(enum.IntEnum):
    """Statuses of SetCollisionBehavior, SetJointImpedance, ..., SetLoad (commands 3..9)."""

    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    INVALID_ARGUMENT_REJECTED = 2
    COMMAND_REJECTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 3


class StopMoveStatus(enum.IntEnum):
    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    COMMAND_REJECTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 2
    EMERGENCY_ABORTED = 3
    REFLEX_ABORTED = 4
    ABORTED = 5


class AutomaticErrorRecoveryStatus(enum.IntEnum):
    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    COMMAND_REJECTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 2
    MANUAL_ERROR_RECOVERY_REQUIRED_REJECTED = 3
    REFLEX_ABORTED = 4
    EMERGENCY_ABORTED = 5
    ABORTED = 6


class GetRobotModelStatus(enum.IntEnum):
    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    COMMAND_REJECTED_DUE_TO_ACTIVATED_SAFETY_FUNCTIONS = 2


class StateMotionGeneratorMode(enum.IntEnum):
    """``motion_generator_mode`` of the state datagram (u8)."""

    IDLE = 0
    JOINT_POSITION = 1
    JOINT_VELOCITY = 2
    CARTESIAN_POSITION = 3
    CARTESIAN_VELOCITY = 4
    NONE = 5


class StateControllerMode(enum.IntEnum):
    """``controller_mode`` of the state datagram (u8)."""

    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2
    OTHER = 3


#: The state's robot_mode (u8) uses ``drivers.base.RobotMode``'s numbers (0 Other .. 6
#: AutomaticErrorRecovery); it is not repeated here.

#: Status enum of each command's response.
STATUS_ENUMS: dict[Command, type[enum.IntEnum]] = {
    Command.CONNECT: ConnectStatus,
    Command.MOVE: MoveStatus,
    Command.STOP_MOVE: StopMoveStatus,
    Command.SET_COLLISION_BEHAVIOR: GetterSetterStatus,
    Command.SET_JOINT_IMPEDANCE: GetterSetterStatus,
    Command.SET_CARTESIAN_IMPEDANCE: GetterSetterStatus,
    Command.SET_GUIDING_MODE: GetterSetterStatus,
    Command.SET_EE_TO_K: GetterSetterStatus,
    Command.SET_NE_TO_EE: GetterSetterStatus,
    Command.SET_LOAD: GetterSetterStatus,
    Command.AUTOMATIC_ERROR_RECOVERY: AutomaticErrorRecoveryStatus,
    Command.GET_ROBOT_MODEL: GetRobotModelStatus,
}


# ---------------------------------------------------------------------------------------
# TCP: header

_HEADER = struct.Struct("<III")
HEADER_SIZE = _HEADER.size
assert HEADER_SIZE == 12


@dataclass(frozen=True)
class Header:
    """TCP message header: ``command`` (raw u32, may be unknown), ``command_id`` (the
    client's running counter, repeated in the response), ``size`` (bytes, header included)."""

    command: int
    command_id: int
    size: int

    @property
    def payload_size(self) -> int:
        return self.size - HEADER_SIZE


def pack_header(command: int, command_id: int, size: int) -> bytes:
    """The 12 header bytes."""
    return _HEADER.pack(int(command), int(command_id) & 0xFFFFFFFF, int(size))


def parse_header(data: bytes, max_size: int = MAX_REQUEST_SIZE) -> Header:
    """Parse the first 12 bytes of ``data``.

    Raises:
        ProtocolError: fewer than 12 bytes, a size below 12 (it must count the header), or a
            size above ``max_size`` (a corrupt or hostile size field).
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"truncated header: {len(data)} of {HEADER_SIZE} bytes")
    command, command_id, size = _HEADER.unpack_from(data)
    if size < HEADER_SIZE:
        raise ProtocolError(f"header size field {size} is below the header's own {HEADER_SIZE} bytes "
                            f"(command {command}, id {command_id})")
    if size > max_size:
        raise ProtocolError(f"header size field {size} exceeds the {max_size}-byte limit "
                            f"(command {command}, id {command_id})")
    return Header(command, command_id, size)


class TcpFramer:
    """Splits a TCP byte stream into (Header, payload) messages.

    ``feed`` appends received bytes and returns every complete message; a partial one is
    kept for the next call. A bad header raises ProtocolError and leaves the framer broken
    (the stream cannot be re-synchronised; close the connection).
    """

    def __init__(self, max_size: int = MAX_REQUEST_SIZE):
        self.max_size = max_size
        self._buf = bytearray()
        self.broken = False

    def feed(self, data: bytes) -> list[tuple[Header, bytes]]:
        if self.broken:
            raise ProtocolError("stream already broken by an earlier framing error")
        self._buf += data
        out: list[tuple[Header, bytes]] = []
        while len(self._buf) >= HEADER_SIZE:
            try:
                hdr = parse_header(bytes(self._buf[:HEADER_SIZE]), self.max_size)
            except ProtocolError:
                self.broken = True
                raise
            if len(self._buf) < hdr.size:
                break
            out.append((hdr, bytes(self._buf[HEADER_SIZE:hdr.size])))
            del self._buf[:hdr.size]
        return out

    @property
    def pending(self) -> int:
        """Bytes of an incomplete message waiting for more data."""
        return len(self._buf)

    def describe_pending(self) -> str:
        """What the incomplete data is (for a log line when the peer closes)."""
        n = len(self._buf)
        if n == 0:
            return "nothing"
        if n < HEADER_SIZE:
            return f"a truncated header ({n} of {HEADER_SIZE} bytes)"
        cmd, cid, size = _HEADER.unpack_from(bytes(self._buf[:HEADER_SIZE]))
        return f"a truncated message (command {cmd}, id {cid}: {n} of {size} bytes)"


# ---------------------------------------------------------------------------------------
# TCP: requests


@dataclass(frozen=True)
class ConnectRequest:
    version: int
    udp_port: int


@dataclass(frozen=True)
class MoveRequest:
    """A Move request. Modes are the raw u32 values (see ``MoveControllerMode`` and
    ``MoveMotionGeneratorMode``; an unknown value is kept so the server can reject it).
    Deviations are (translation m, rotation rad, elbow rad); ``maximum_velocity`` (rad/s,
    J1..J7) is only meaningful with ``use_async_motion_generator``."""

    controller_mode: int
    motion_generator_mode: int
    maximum_path_deviation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    maximum_goal_pose_deviation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    use_async_motion_generator: bool = False
    maximum_velocity: tuple[float, ...] = (0.0,) * 7


@dataclass(frozen=True)
class SetCollisionBehaviorRequest:
    """Thresholds: torques in Nm (7, J1..J7), forces/moments in N/Nm (6, x y z rx ry rz)."""

    lower_torque_thresholds_acceleration: tuple[float, ...]
    upper_torque_thresholds_acceleration: tuple[float, ...]
    lower_torque_thresholds_nominal: tuple[float, ...]
    upper_torque_thresholds_nominal: tuple[float, ...]
    lower_force_thresholds_acceleration: tuple[float, ...]
    upper_force_thresholds_acceleration: tuple[float, ...]
    lower_force_thresholds_nominal: tuple[float, ...]
    upper_force_thresholds_nominal: tuple[float, ...]


@dataclass(frozen=True)
class SetJointImpedanceRequest:
    K_theta: tuple[float, ...]  # Nm/rad, J1..J7


@dataclass(frozen=True)
class SetCartesianImpedanceRequest:
    K_x: tuple[float, ...]  # N/m (x y z), Nm/rad (rx ry rz)


@dataclass(frozen=True)
class SetGuidingModeRequest:
    guiding_mode: tuple[bool, ...]  # 6: x y z rx ry rz free
    nullspace: bool  # elbow free


@dataclass(frozen=True)
class SetEEToKRequest:
    EE_T_K: tuple[float, ...]  # 16, column-major, m


@dataclass(frozen=True)
class SetNEToEERequest:
    NE_T_EE: tuple[float, ...]  # 16, column-major, m


@dataclass(frozen=True)
class SetLoadRequest:
    m_load: float  # kg
    F_x_Cload: tuple[float, ...]  # centre of mass in the flange frame, m (3)
    I_load: tuple[float, ...]  # inertia about the centre of mass, kg m^2 (9, column-major)


@dataclass(frozen=True)
class EmptyRequest:
    """StopMove, AutomaticErrorRecovery and GetRobotModel carry no payload."""


Request = Union[ConnectRequest, MoveRequest, SetCollisionBehaviorRequest, SetJointImpedanceRequest,
                SetCartesianImpedanceRequest, SetGuidingModeRequest, SetEEToKRequest, SetNEToEERequest,
                SetLoadRequest, EmptyRequest]

_CONNECT_REQ = struct.Struct("<HH")
_MOVE_REQ = struct.Struct("<II3d3d?7d")
_COLLISION_REQ = struct.Struct("<" + "7d" * 4 + "6d" * 4)
_D7 = struct.Struct("<7d")
_D6 = struct.Struct("<6d")
_GUIDING_REQ = struct.Struct("<6??")
_D16 = struct.Struct("<16d")
_LOAD_REQ = struct.Struct("<d3d9d")

#: Payload size (bytes) of every request of version 10.
REQUEST_PAYLOAD_SIZES: dict[Command, int] = {
    Command.CONNECT: _CONNECT_REQ.size,
    Command.MOVE: _MOVE_REQ.size,
    Command.STOP_MOVE: 0,
    Command.SET_COLLISION_BEHAVIOR: _COLLISION_REQ.size,
    Command.SET_JOINT_IMPEDANCE: _D7.size,
    Command.SET_CARTESIAN_IMPEDANCE: _D6.size,
    Command.SET_GUIDING_MODE: _GUIDING_REQ.size,
    Command.SET_EE_TO_K: _D16.size,
    Command.SET_NE_TO_EE: _D16.size,
    Command.SET_LOAD: _LOAD_REQ.size,
    Command.AUTOMATIC_ERROR_RECOVERY: 0,
    Command.GET_ROBOT_MODEL: 0,
}
assert REQUEST_PAYLOAD_SIZES[Command.MOVE] == 113
assert REQUEST_PAYLOAD_SIZES[Command.SET_COLLISION_BEHAVIOR] == 416


def command_of(header: Header) -> Command:
    """The header's command as a ``Command``; ProtocolError for an unknown id."""
    try:
        return Command(header.command)
    except ValueError:
        raise ProtocolError(f"unknown command id {header.command} (id {header.command_id}, {header.size} bytes); "
                            f"version {VERSION} knows 0..{max(Command)}") from None


def parse_request(header: Header, payload: bytes) -> Request:
    """Decode the payload of a request whose header is ``header``.

    The payload must have exactly the size of the command's request (libfranka always
    sends exactly that). Raises ProtocolError for an unknown command, a wrong size, or a
    Connect/Move whose content cannot be a request at all.
    """
    cmd = command_of(header)
    want = REQUEST_PAYLOAD_SIZES[cmd]
    if len(payload) != want:
        raise ProtocolError(f"{cmd.name} request: payload of {len(payload)} bytes, expected {want} "
                            f"(header size {header.size}, expected {HEADER_SIZE + want})")
    if cmd == Command.CONNECT:
        return ConnectRequest(*_CONNECT_REQ.unpack(payload))
    if cmd == Command.MOVE:
        v = _MOVE_REQ.unpack(payload)
        return MoveRequest(v[0], v[1], tuple(v[2:5]), tuple(v[5:8]), bool(v[8]), tuple(v[9:16]))
    if cmd == Command.SET_COLLISION_BEHAVIOR:
        v = _COLLISION_REQ.unpack(payload)
        parts, pos = [], 0
        for n in (7, 7, 7, 7, 6, 6, 6, 6):
            parts.append(tuple(v[pos:pos + n]))
            pos += n
        return SetCollisionBehaviorRequest(*parts)
    if cmd == Command.SET_JOINT_IMPEDANCE:
        return SetJointImpedanceRequest(_D7.unpack(payload))
    if cmd == Command.SET_CARTESIAN_IMPEDANCE:
        return SetCartesianImpedanceRequest(_D6.unpack(payload))
    if cmd == Command.SET_GUIDING_MODE:
        v = _GUIDING_REQ.unpack(payload)
        return SetGuidingModeRequest(tuple(bool(b) for b in v[:6]), bool(v[6]))
    if cmd == Command.SET_EE_TO_K:
        return SetEEToKRequest(_D16.unpack(payload))
    if cmd == Command.SET_NE_TO_EE:
        return SetNEToEERequest(_D16.unpack(payload))
    if cmd == Command.SET_LOAD:
        v = _LOAD_REQ.unpack(payload)
        return SetLoadRequest(v[0], tuple(v[1:4]), tuple(v[4:13]))
    return EmptyRequest()


def pack_request(command: Command, command_id: int, request: Request) -> bytes:
    """A complete request message (header and payload), as libfranka would send it."""
    command = Command(command)
    r = request
    if command == Command.CONNECT:
        assert isinstance(r, ConnectRequest)
        payload = _CONNECT_REQ.pack(r.version, r.udp_port)
    elif command == Command.MOVE:
        assert isinstance(r, MoveRequest)
        payload = _MOVE_REQ.pack(r.controller_mode, r.motion_generator_mode, *r.maximum_path_deviation,
                                 *r.maximum_goal_pose_deviation, r.use_async_motion_generator,
                                 *r.maximum_velocity)
    elif command == Command.SET_COLLISION_BEHAVIOR:
        assert isinstance(r, SetCollisionBehaviorRequest)
        payload = _COLLISION_REQ.pack(*r.lower_torque_thresholds_acceleration, *r.upper_torque_thresholds_acceleration,
                                      *r.lower_torque_thresholds_nominal, *r.upper_torque_thresholds_nominal,
                                      *r.lower_force_thresholds_acceleration, *r.upper_force_thresholds_acceleration,
                                      *r.lower_force_thresholds_nominal, *r.upper_force_thresholds_nominal)
    elif command == Command.SET_JOINT_IMPEDANCE:
        payload = _D7.pack(*r.K_theta)  # type: ignore[union-attr]
    elif command == Command.SET_CARTESIAN_IMPEDANCE:
        payload = _D6.pack(*r.K_x)  # type: ignore[union-attr]
    elif command == Command.SET_GUIDING_MODE:
        payload = _GUIDING_REQ.pack(*r.guiding_mode, r.nullspace)  # type: ignore[union-attr]
    elif command == Command.SET_EE_TO_K:
        payload = _D16.pack(*r.EE_T_K)  # type: ignore[union-attr]
    elif command == Command.SET_NE_TO_EE:
        payload = _D16.pack(*r.NE_T_EE)  # type: ignore[union-attr]
    elif command == Command.SET_LOAD:
        payload = _LOAD_REQ.pack(r.m_load, *r.F_x_Cload, *r.I_load)  # type: ignore[union-attr]
    else:
        payload = b""
    return pack_header(command, command_id, HEADER_SIZE + len(payload)) + payload


# ---------------------------------------------------------------------------------------
# TCP: responses


def pack_response(command: Command, command_id: int, status: int) -> bytes:
    """A status-only response (every command but Connect and GetRobotModel): 13 bytes."""
    STATUS_ENUMS[Command(command)](status)  # a wrong status for the command is a server bug
    return pack_header(command, command_id, HEADER_SIZE + 1) + struct.pack("<B", int(status))


def pack_connect_response(command_id: int, status: ConnectStatus, version: int = VERSION) -> bytes:
    """Connect's response: status u8 and the server's version u16 (15 bytes)."""
    return pack_header(Command.CONNECT, command_id, HEADER_SIZE + 3) + struct.pack("<BH", int(status), version)


def pack_robot_model_response(command_id: int, status: GetRobotModelStatus, urdf: str) -> bytes:
    """GetRobotModel's response: status u8 then the URDF text (UTF-8, no terminator)."""
    body = struct.pack("<B", int(status)) + urdf.encode("utf-8")
    return pack_header(Command.GET_ROBOT_MODEL, command_id, HEADER_SIZE + len(body)) + body


@dataclass(frozen=True)
class Response:
    """A parsed response: ``status`` (raw u8), ``version`` (Connect only), ``text``
    (GetRobotModel only)."""

    header: Header
    status: int
    version: Optional[int] = None
    text: Optional[str] = None


def parse_response(header: Header, payload: bytes) -> Response:
    """Decode a response (for tests and clients). Raises ProtocolError if it is too short."""
    cmd = command_of(header)
    need = 3 if cmd == Command.CONNECT else 1
    if len(payload) < need:
        raise ProtocolError(f"{cmd.name} response: payload of {len(payload)} bytes, expected at least {need}")
    status = payload[0]
    if cmd == Command.CONNECT:
        return Response(header, status, version=struct.unpack_from("<H", payload, 1)[0])
    if cmd == Command.GET_ROBOT_MODEL:
        return Response(header, status, text=payload[1:].decode("utf-8", errors="replace"))
    return Response(header, status)


# ---------------------------------------------------------------------------------------
# UDP: the state (server to client) and the command (client to server)

_F = "<f4"
ROBOT_STATE_DTYPE = np.dtype([
    ("message_id", "<u8"),
    ("O_T_EE", _F, (16,)), ("O_T_EE_d", _F, (16,)), ("F_T_EE", _F, (16,)), ("EE_T_K", _F, (16,)),
    ("F_T_NE", _F, (16,)), ("NE_T_EE", _F, (16,)),
    ("m_ee", _F), ("I_ee", _F, (9,)), ("F_x_Cee", _F, (3,)),
    ("m_load", _F), ("I_load", _F, (9,)), ("F_x_Cload", _F, (3,)),
    ("elbow", _F, (2,)), ("elbow_d", _F, (2,)),
    ("tau_J", _F, (7,)), ("tau_J_d", _F, (7,)), ("dtau_J", _F, (7,)),
    ("q", _F, (7,)), ("q_d", _F, (7,)), ("dq", _F, (7,)), ("dq_d", _F, (7,)), ("ddq_d", _F, (7,)),
    ("joint_contact", _F, (7,)), ("cartesian_contact", _F, (6,)),
    ("joint_collision", _F, (7,)), ("cartesian_collision", _F, (6,)),
    ("tau_ext_hat_filtered", _F, (7,)), ("O_F_ext_hat_K", _F, (6,)), ("K_F_ext_hat_K", _F, (6,)),
    ("O_dP_EE_d", _F, (6,)), ("O_ddP_O", _F, (3,)),
    ("elbow_c", _F, (2,)), ("delbow_c", _F, (2,)), ("ddelbow_c", _F, (2,)),
    ("O_T_EE_c", _F, (16,)), ("O_dP_EE_c", _F, (6,)), ("O_ddP_EE_c", _F, (6,)),
    ("theta", _F, (7,)), ("dtheta", _F, (7,)),
    ("accelerometer_top", _F, (6, 3)), ("accelerometer_bottom", _F, (6, 3)),
    ("motion_generator_mode", "u1"), ("controller_mode", "u1"),
    ("errors", "?", (41,)), ("reflex_reason", "?", (41,)),
    ("robot_mode", "u1"), ("control_command_success_rate", _F),
])
#: Bytes of one RobotState datagram.
ROBOT_STATE_SIZE = 1377
assert ROBOT_STATE_DTYPE.itemsize == ROBOT_STATE_SIZE, ROBOT_STATE_DTYPE.itemsize

_D = "<f8"
ROBOT_COMMAND_DTYPE = np.dtype([
    ("message_id", "<u8"),
    ("q_c", _D, (7,)), ("dq_c", _D, (7,)), ("O_T_EE_c", _D, (16,)), ("O_dP_EE_c", _D, (6,)),
    ("elbow_c", _D, (2,)), ("valid_elbow", "?"), ("motion_generation_finished", "?"),
    ("tau_J_d", _D, (7,)), ("torque_command_finished", "?"),
])
#: Bytes of one RobotCommand datagram.
ROBOT_COMMAND_SIZE = 371
assert ROBOT_COMMAND_DTYPE.itemsize == ROBOT_COMMAND_SIZE, ROBOT_COMMAND_DTYPE.itemsize


def new_robot_state() -> np.ndarray:
    """A zeroed RobotState record (a 0-d structured array of ``ROBOT_STATE_DTYPE``); set its
    fields by name (``s["q"] = q``) and send ``pack_robot_state(s)``."""
    return np.zeros((), dtype=ROBOT_STATE_DTYPE)


def pack_robot_state(state: np.ndarray) -> bytes:
    """The 1377 bytes of a RobotState record."""
    if state.dtype != ROBOT_STATE_DTYPE:
        raise TypeError(f"expected a ROBOT_STATE_DTYPE record, got dtype {state.dtype}")
    return state.tobytes()


def parse_robot_state(data: bytes) -> np.ndarray:
    """A RobotState datagram as a read-only record. ProtocolError unless exactly 1377 bytes."""
    if len(data) != ROBOT_STATE_SIZE:
        raise ProtocolError(f"RobotState datagram of {len(data)} bytes, expected {ROBOT_STATE_SIZE}")
    return np.frombuffer(data, dtype=ROBOT_STATE_DTYPE, count=1)[0]


@dataclass(frozen=True)
class RobotCommand:
    """One UDP command. ``message_id`` is the id of the last state the client saw; ``q_c``
    rad, ``dq_c`` rad/s (J1..J7); ``O_T_EE_c`` column-major 4x4 (m); ``O_dP_EE_c`` m/s and
    rad/s; ``elbow_c`` (joint-3 position rad, joint-4 sign); ``tau_J_d`` Nm."""

    message_id: int
    q_c: np.ndarray
    dq_c: np.ndarray
    O_T_EE_c: np.ndarray = field(default_factory=lambda: np.zeros(16))
    O_dP_EE_c: np.ndarray = field(default_factory=lambda: np.zeros(6))
    elbow_c: np.ndarray = field(default_factory=lambda: np.zeros(2))
    valid_elbow: bool = False
    motion_generation_finished: bool = False
    tau_J_d: np.ndarray = field(default_factory=lambda: np.zeros(7))
    torque_command_finished: bool = False


def parse_robot_command(data: bytes) -> RobotCommand:
    """Decode a RobotCommand datagram. ProtocolError unless exactly 371 bytes."""
    if len(data) != ROBOT_COMMAND_SIZE:
        raise ProtocolError(f"RobotCommand datagram of {len(data)} bytes, expected {ROBOT_COMMAND_SIZE}")
    r = np.frombuffer(data, dtype=ROBOT_COMMAND_DTYPE, count=1)[0]
    return RobotCommand(int(r["message_id"]), r["q_c"].copy(), r["dq_c"].copy(), r["O_T_EE_c"].copy(),
                        r["O_dP_EE_c"].copy(), r["elbow_c"].copy(), bool(r["valid_elbow"]),
                        bool(r["motion_generation_finished"]), r["tau_J_d"].copy(),
                        bool(r["torque_command_finished"]))


def pack_robot_command(cmd: RobotCommand) -> bytes:
    """The 371 bytes of a RobotCommand (for tests and raw clients)."""
    r = np.zeros((), dtype=ROBOT_COMMAND_DTYPE)
    r["message_id"] = cmd.message_id
    r["q_c"], r["dq_c"], r["O_T_EE_c"] = cmd.q_c, cmd.dq_c, cmd.O_T_EE_c
    r["O_dP_EE_c"], r["elbow_c"], r["tau_J_d"] = cmd.O_dP_EE_c, cmd.elbow_c, cmd.tau_J_d
    r["valid_elbow"], r["motion_generation_finished"] = cmd.valid_elbow, cmd.motion_generation_finished
    r["torque_command_finished"] = cmd.torque_command_finished
    return r.tobytes()


def column_major(t: np.ndarray) -> np.ndarray:
    """A 4x4 transform as the protocol's 16 column-major values."""
    return np.asarray(t, dtype=float).reshape(4, 4).T.reshape(16)


def from_column_major(v) -> np.ndarray:
    """16 column-major values as a 4x4 transform."""
    return np.asarray(v, dtype=float).reshape(4, 4).T.copy()
