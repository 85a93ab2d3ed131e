"""The FCI server's command line: ``main`` (``python -m sim.fci_server``, which
``sim/fci_server.py`` runs; ``hil emulator`` execs that)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any, Optional, Sequence

from drivers.config import ConfigError, load_scenario
from sim import fci_protocol as fp
from sim.fci import realtime
from sim.fci.common import LOG
from sim.fci.probe import CHECK_NOT_READY, CHECK_READY, probe
from sim.fci.server import FciServer

#: Exit codes of main().
EXIT_OK, EXIT_CONFIG, EXIT_BIND = 0, 2, 3


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim.fci_server",
        description="Serve the emulated Franka controller box over the FCI protocol (version "
                    f"{fp.VERSION}) so pylibfranka can drive the simulated arm.")
    p.add_argument("--config", default=None, help="scenario TOML file (required to serve)")
    p.add_argument("--check", metavar="HOST", default=None,
                   help="do not serve: perform the FCI client's handshake against HOST and exit 0 once a robot "
                        "state has arrived, 1 otherwise (the reason on stderr)")
    p.add_argument("--timeout", type=float, default=5.0,
                   help="with --check: s the whole check may take (default 5)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), repeatable, e.g. --set 'faults=[]'")
    p.add_argument("--host", default=None,
                   help="address to bind (default: emulator.host, 127.0.0.1; another loopback address such as "
                        "127.0.0.2 runs a second server, since libfranka always uses port 1337)")
    p.add_argument("--port", type=int, default=None, help="TCP command port (default: emulator.port, 1337)")
    p.add_argument("--fault-port", type=int, default=None,
                   help="UDP fault-injection port on loopback (default: emulator.fault_port, 1338; 0 any free "
                        "port, -1 off)")
    p.add_argument("--max-command-lag", type=int, default=None,
                   help="ASSUMPTION: a command answering a state up to this many ids older than the latest "
                        "still counts as received (default: emulator.max_command_lag, 0)")
    p.add_argument("--command-window", type=float, default=None, metavar="MS",
                   help="ASSUMPTION: ms a client has after a state was sent to answer it; a tick waits for "
                        "a late command up to then (default: emulator.command_window_s, 0.9 ms)")
    p.add_argument("--busy-grace", type=float, default=None,
                   help="s a second client waits for the first to leave before it is refused "
                        "(default: emulator.busy_grace_s, 1 s)")
    p.add_argument("--no-lab", action="store_true",
                   help="run the box without the pybullet lab (no contact reflexes, no obstacle faults; "
                        "default: emulator.lab)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def _check(host: str, timeout_s: float, port: Optional[int]) -> int:
    """``--check HOST``: the probe's verdict on stdout (ready) or stderr (not ready)."""
    if not timeout_s > 0:
        print(f"fci_server --check: --timeout {timeout_s}: must be > 0 s", file=sys.stderr)
        return EXIT_CONFIG
    res = probe(host, timeout_s, fp.COMMAND_PORT if port is None else port)
    if res.ok:
        print(f"{res.message} ({res.elapsed_s * 1e3:.0f} ms)", flush=True)
        return CHECK_READY
    print(f"fci_server --check: not ready: {res.message} ({res.elapsed_s:.2f} s)", file=sys.stderr)
    return CHECK_NOT_READY


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the server until SIGINT/SIGTERM. Returns 0, 2 (bad config) or 3 (cannot bind);
    with ``--check HOST``, 0 (a state arrived) or 1 (not ready)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.check is not None:
        return _check(args.check, args.timeout, args.port)
    if args.config is None:
        parser.error("--config is required to serve (or give --check HOST)")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname).1s %(message)s"))
    LOG.addHandler(handler)
    LOG.setLevel(args.log_level)
    LOG.propagate = False
    try:
        try:
            scenario = load_scenario(args.config, tuple(args.overrides))
        except ConfigError as exc:
            print(f"fci_server: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        em = scenario.emulator  # the command line overrides the scenario's [emulator] section

        def pick(value, default):
            return default if value is None else value

        try:
            server = FciServer(scenario, pick(args.host, em.host), pick(args.port, em.port),
                               pick(args.fault_port, em.fault_port), pick(args.max_command_lag, em.max_command_lag),
                               em.command_window_s if args.command_window is None else args.command_window * 1e-3,
                               pick(args.busy_grace, em.busy_grace_s), lab=em.lab and not args.no_lab)
        except ValueError as exc:
            print(f"fci_server: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        try:
            server.open()
        except OSError as exc:
            print(f"fci_server: {exc.strerror or exc}", file=sys.stderr)
            server.close()
            return EXIT_BIND

        def on_signal(signum: int, _frame: Any) -> None:
            LOG.info("[box t=%10.3f s] %s: shutting down", server.box.time_s, signal.Signals(signum).name)
            server.request_stop()

        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            server.info(f"box: model {scenario.robot.model}, seed {scenario.seed}, bridge {scenario.box.bridge_cycles} "
                        f"cycles, min success rate {scenario.box.min_success_rate}, max command lag "
                        f"{server.max_command_lag}, command window {server.command_window_s * 1e3:g} ms, "
                        f"{len(scenario.faults)} scheduled fault(s)")
            server.info("scheduling: " + realtime.set_up(em.realtime, em.rt_priority, em.cpu))
            realtime.quiet_gc()  # the loop collects between motions itself (FciServer.serve)
            line = server.ready_line()
            server.info(line)
            print(line, flush=True)
            server.serve()
        finally:
            server.close()
            for sig, h in old.items():
                signal.signal(sig, h)
        server.info("stopped")
        return EXIT_OK
    finally:
        LOG.removeHandler(handler)
