"""The FCI emulator under stalled and rapid connections (issue 11, item 7), against the
unmodified pylibfranka client, over loopback only (the server binds a random 127.x.y.z).

A connection that has not sent its Connect holds nothing: a client that stalls inside the
header of its first message blocks no other client and is closed after the handshake
timeout (``sim.fci_server.HANDSHAKE_TIMEOUT_S``), and a burst of connects is accepted at once
(the listen backlog never overflows, which would cost the client a 1 s SYN retry).
"""

from __future__ import annotations

import gc
import random
import socket
import time

import pytest

from fci_server_process import ServerProcess  # tests/fci_server_process.py
from sim import fci_protocol as fp
from sim.fci_server import HANDSHAKE_TIMEOUT_S
from test_fci_server import BRIDGE, Client, fresh_state, quintic_motion

import pylibfranka as pl  # noqa: E402  (a project dependency)

#: 200 connects (connect + close, or connect + garbage) must finish within this, s: they take
#: about 0.02 s (over 30 s before the fix, when the listen backlog of 4 overflowed and every
#: dropped SYN was retried 1 s later).
RAPID_CONNECTS_BOUND_S = 20.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("fci_robust"), ("faults=[]", f"box.bridge_cycles={BRIDGE}"),
                        ("--no-lab",)).start()
    yield srv
    rc = srv.stop()
    assert rc == 0, f"exit code {rc}\n{srv.stderr()}"


@pytest.fixture
def srv(server):
    server.wait_for(lambda s: s["client"] is None)
    yield server
    gc.collect()  # drop any pylibfranka object, so its connection closes before the next test
    server.wait_for(lambda s: s["client"] is None)


def stalled_socket(host: str) -> socket.socket:
    """A TCP connection that sent 5 of the 12 bytes of a Connect header, then nothing."""
    s = socket.create_connection((host, fp.COMMAND_PORT), timeout=5.0)
    s.sendall(fp.pack_header(fp.Command.CONNECT, 0, fp.HEADER_SIZE + 4)[:5])
    return s


def closed_by_server(s: socket.socket, timeout_s: float) -> bool:
    """True when the server closes ``s`` within ``timeout_s`` (it sends nothing before)."""
    s.settimeout(timeout_s)
    try:
        return s.recv(64) == b""
    except (socket.timeout, TimeoutError):
        return False
    except ConnectionResetError:
        return True


def still_open(s: socket.socket) -> bool:
    """True when the server has not closed ``s`` (nothing to read, no EOF)."""
    s.setblocking(False)
    try:
        return s.recv(64) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        s.setblocking(True)


def test_a_stalled_handshake_blocks_no_real_client(srv):
    stalled = stalled_socket(srv.host)
    t_stall = time.monotonic()
    c = None
    try:
        c = Client(srv.host)  # before the fix: "Protocol error during connection attempt" after 1 s
        assert fresh_state(c).robot_mode == pl.RobotMode.Idle
        assert time.monotonic() - t_stall < HANDSHAKE_TIMEOUT_S, "the client connected only after the timeout"
        assert still_open(stalled)
        stalled2 = stalled_socket(srv.host)  # another one stalls during the session: no effect either
        try:
            run = quintic_motion(c, [0.02, 0, 0, 0, 0, 0, 0], 0.3)
            assert run.error is None, run.error
            assert fresh_state(c).robot_mode == pl.RobotMode.Idle
        finally:
            stalled2.close()
    finally:
        if c is not None:
            c.close()
        stalled.close()


def test_a_stalled_handshake_is_closed_after_the_timeout(srv):
    stalled = stalled_socket(srv.host)
    t0 = time.monotonic()
    try:
        port = stalled.getsockname()[1]
        assert closed_by_server(stalled, HANDSHAKE_TIMEOUT_S + 3.0), "the server kept the stalled connection"
        waited = time.monotonic() - t0
    finally:
        stalled.close()
    assert HANDSHAKE_TIMEOUT_S - 0.05 <= waited <= HANDSHAKE_TIMEOUT_S + 1.0, waited
    assert (f"127.0.0.1:{port}) sent no complete Connect within {HANDSHAKE_TIMEOUT_S:g} s "
            "(received a truncated header (5 of 12 bytes))") in srv.stderr()


def test_a_stalled_connection_is_never_handed_control(srv):
    """A connection that stalled while a client was served does not become the session when
    that client leaves: the next real client is served at once."""
    first = Client(srv.host)
    stalled = stalled_socket(srv.host)
    try:
        assert fresh_state(first).robot_mode == pl.RobotMode.Idle
        first.close()
        srv.wait_for(lambda s: s["client"] is None)
        second = Client(srv.host)  # before the fix the stalled one held control: refused
        try:
            assert fresh_state(second).robot_mode == pl.RobotMode.Idle
        finally:
            second.close()
    finally:
        stalled.close()


def test_200_rapid_connects_take_seconds_and_the_server_still_serves(srv):
    rng = random.Random(7)
    t0 = time.monotonic()
    done = 0
    for i in range(200):
        if time.monotonic() - t0 > RAPID_CONNECTS_BOUND_S:
            break  # bounded: before the fix 200 took over 30 s
        s = socket.create_connection((srv.host, fp.COMMAND_PORT), timeout=RAPID_CONNECTS_BOUND_S)
        try:
            if i % 3 == 1:
                s.sendall(rng.randbytes(64))  # garbage (a huge size field)
            elif i % 3 == 2:
                s.sendall(b"\x00\x00\x00")  # a truncated header, then the client leaves
        finally:
            s.close()
        done += 1
    elapsed = time.monotonic() - t0
    assert done == 200 and elapsed < RAPID_CONNECTS_BOUND_S, f"{done} connects in {elapsed:.1f} s"
    c = Client(srv.host)
    try:
        assert fresh_state(c).robot_mode == pl.RobotMode.Idle
    finally:
        c.close()
    assert srv.status()["mode"] == "IDLE"
