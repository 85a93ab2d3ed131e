"""The FCI server: the emulated controller box behind the real Franka Control Interface
protocol (version 10), so the unmodified pylibfranka 0.21.x drives the simulated arm.

This module is its entry point and the names other code imports; the server itself is the
package ``sim.fci`` (whose docstring describes what it does: timing rules, sessions, the
fault side channel, frames on the wire). Run it as its own process::

    python -m sim.fci_server --config configs/default.toml [--set key=value ...]
        [--host 127.0.0.1] [--port 1337] [--fault-port 1338]
"""

from __future__ import annotations

import sys

from sim.fci.cli import EXIT_BIND, EXIT_CONFIG, EXIT_OK, main
from sim.fci.common import (ACCEPT_BATCH, CONNECT_STATUS_BUSY, DEFAULT_BUSY_GRACE_S, DEFAULT_COMMAND_WINDOW_S,
                            DEFAULT_FAULT_PORT, DEFAULT_HOST, DEFAULT_MAX_COMMAND_LAG, DEFAULT_PORT,
                            HANDSHAKE_TIMEOUT_S, KEEPALIVE_S, LATE_RESTART_S, LISTEN_BACKLOG, LOG, MAX_HANDSHAKES)
from sim.fci.description import EndEffector, franka_urdf
from sim.fci.server import FciServer
from sim.fci.state import GRAVITY_M_S2

__all__ = [
    "ACCEPT_BATCH", "CONNECT_STATUS_BUSY", "DEFAULT_BUSY_GRACE_S", "DEFAULT_COMMAND_WINDOW_S", "DEFAULT_FAULT_PORT",
    "DEFAULT_HOST", "DEFAULT_MAX_COMMAND_LAG", "DEFAULT_PORT", "EXIT_BIND", "EXIT_CONFIG", "EXIT_OK", "EndEffector",
    "FciServer", "GRAVITY_M_S2", "HANDSHAKE_TIMEOUT_S", "KEEPALIVE_S", "LATE_RESTART_S", "LISTEN_BACKLOG", "LOG",
    "MAX_HANDSHAKES", "franka_urdf", "main"]

if __name__ == "__main__":
    sys.exit(main())
