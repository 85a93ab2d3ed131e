"""A pytest plugin (entry point ``pytest11``: ``franka_emulator``) for projects that test
their own libfranka / pylibfranka code against our emulated controller box.

Installed with this package, pytest loads it by itself. It gives two fixtures:

* ``franka_emulator``: starts ``python -m sim.fci_server`` for a scenario on a loopback
  address of its own, waits until the FCI probe (``sim.fci.probe``) gets a robot state,
  yields an ``Emulator`` (``.host`` for ``pylibfranka.Robot(host, RealtimeConfig.kIgnore)``),
  and stops it after the test. The scenario comes from, in this order: the test's marker
  ``@pytest.mark.franka_emulator(config="my.toml", overrides=["faults=[]"])``, the command
  line ``--franka-emulator-config FILE``, the ini option ``franka_emulator_config``, and
  else the shipped default scenario (all defaults where the package has no ``configs/``).
* ``franka_emulator_factory``: ``start(config=None, overrides=(), timeout_s=60)`` for tests
  that need several emulators or their own scenario each; every one started is stopped at
  the end of the test.

libfranka always connects to TCP port 1337, so every emulator binds its own address of
127.0.0.0/8 (127.0.0.2 to 127.0.0.254, chosen at random per start and retried when taken):
tests run in parallel (pytest-xdist) without seeing each other's box. The emulator's log
(stderr) is kept in pytest's temporary directory; a failed start raises with its tail.

This module imports only the standard library at load time, so it costs the projects that
have it installed nothing when they do not use it.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import pytest

_READY = re.compile(r"listening on ([\d.]+):(\d+) .*fault injection (?:on udp ([\d.]+):(\d+)|off)")
_EXIT_BIND = 3  # sim.fci.cli.EXIT_BIND: the address was taken
#: Overrides every fixture emulator starts with, before the test's own. Normal scheduling:
#: tests run side by side (pytest-xdist), and several SCHED_FIFO emulators pinned to one
#: core would take it from each other and from the tests' own clients. A test that measures
#: timing passes ``overrides=["emulator.realtime=true"]``.
FIXTURE_DEFAULTS: tuple[str, ...] = ("emulator.realtime=false",)


def default_config() -> Path:
    """The shipped default scenario (``configs/default.toml`` beside the package), or an
    empty scenario file (every key at its default) where there is none."""
    shipped = Path(__file__).resolve().parents[2] / "configs" / "default.toml"
    if shipped.is_file():
        return shipped
    empty = Path(tempfile.gettempdir()) / "franka_emulator_defaults.toml"
    if not empty.exists():
        empty.write_text("# every scenario key at its default (sim.fci.pytest_plugin)\n")
    return empty


class Emulator:
    """One running emulator process.

    Attributes:
        host: its loopback address (TCP 1337 there; give it to ``pylibfranka.Robot``).
        fault_port: its fault side channel (UDP on ``host``), or None when off.
        log: the file holding its stderr.
        config: the scenario file it serves.
    """

    def __init__(self, config: Path, overrides: Sequence[str], logdir: Path):
        self.config = Path(config)
        self.overrides = tuple(overrides)
        self.logdir = logdir
        self.host = ""
        self.fault_port: Optional[int] = None
        self.log = logdir / "emulator.err"
        self.proc: Optional[subprocess.Popen[bytes]] = None

    # ------------------------------------------------------------------ start and stop
    def start(self, timeout_s: float = 60.0, attempts: int = 8) -> "Emulator":
        """Start it on a free 127.0.0.x and wait for the probe; raises RuntimeError with the
        log's tail when it does not come up within ``timeout_s`` s."""
        rng = random.Random(f"{os.getpid()}-{time.time_ns()}-{os.environ.get('PYTEST_XDIST_WORKER', '')}")
        for _ in range(attempts):
            self.host = f"127.0.0.{rng.randint(2, 254)}"
            if _port_taken(self.host, 1337):
                continue
            out = self.logdir / "emulator.out"
            cmd = [sys.executable, "-m", "sim.fci_server", "--config", str(self.config), "--host", self.host,
                   "--fault-port", "0"]
            for o in (FIXTURE_DEFAULTS + self.overrides):  # the test's own overrides come last and win
                cmd += ["--set", o]
            with open(out, "wb") as fo, open(self.log, "wb") as fe:
                self.proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and self.proc.poll() is None:
                m = _READY.search(out.read_text(errors="replace"))
                if m:
                    self.fault_port = int(m.group(4)) if m.group(4) else None
                    self._wait_ready(deadline)
                    return self
                time.sleep(0.05)
            rc = self.proc.poll()
            if rc == _EXIT_BIND:
                continue  # taken between our look and its bind: another address
            self.stop()
            raise RuntimeError(f"the FCI emulator for {self.config} did not start within {timeout_s:g} s (exit "
                               f"code {rc}); its log {self.log}:\n{self._tail()}")
        raise RuntimeError(f"no free loopback address for the FCI emulator after {attempts} tries")

    def _wait_ready(self, deadline: float) -> None:
        from sim.fci.probe import probe

        last = None
        while time.monotonic() < deadline:
            last = probe(self.host, min(2.0, max(deadline - time.monotonic(), 0.05)))
            if last.ok:
                return
            if self.proc is not None and self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"the FCI emulator on {self.host} never answered the probe "
                           f"({last.message if last else 'no probe'}); its log {self.log}:\n{self._tail()}")

    def stop(self, timeout_s: float = 10.0) -> Optional[int]:
        """SIGTERM (it brakes a running motion and closes), then SIGKILL after ``timeout_s``.
        Returns the exit code (None if it never started)."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def _tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return "(no log)"

    # ------------------------------------------------------------------ the side channel
    def side_channel(self, message: dict[str, Any], timeout_s: float = 3.0) -> dict[str, Any]:
        """Send one JSON object to the fault side channel; its JSON answer."""
        if self.fault_port is None:
            raise RuntimeError("this emulator runs without its fault side channel")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(json.dumps(message).encode(), (self.host, self.fault_port))
            answer: dict[str, Any] = json.loads(s.recv(65536))
        return answer

    def status(self) -> dict[str, Any]:
        """The box's state: time, mode, errors, joint positions, tick timing."""
        reply = self.side_channel({"cmd": "status"})
        if not reply.get("ok"):
            raise RuntimeError(f"status: {reply}")
        status: dict[str, Any] = reply["status"]
        return status

    def inject(self, **fault: Any) -> dict[str, Any]:
        """Inject a fault (the keys of a ``[[faults]]`` entry, ``motion`` may be ``"next"`` or
        ``"current"``), e.g. ``inject(kind="reflex", reflex="joint_reflex", motion="next",
        after_s=0.1)``. Raises ValueError when the emulator refuses it."""
        reply = self.side_channel(fault)
        if not reply.get("ok"):
            raise ValueError(f"fault {fault} refused: {reply.get('error')}")
        return reply

    def log_text(self) -> str:
        """Everything the emulator logged so far."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def _port_taken(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


# ---------------------------------------------------------------------------------------
# pytest hooks and fixtures


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("franka_emulator", "the FCI emulator of robotic-ct-hil")
    group.addoption("--franka-emulator-config", default=None, metavar="FILE",
                    help="scenario TOML the franka_emulator fixture serves (default: the shipped default)")
    parser.addini("franka_emulator_config", "scenario TOML the franka_emulator fixture serves", default="")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "franka_emulator(config=None, overrides=()): the scenario the franka_emulator fixture serves")


def _configured(config: pytest.Config) -> Optional[Path]:
    opt = config.getoption("--franka-emulator-config")
    ini = config.getini("franka_emulator_config")
    chosen = opt or ini or None
    return Path(chosen) if chosen else None


class _Factory:
    def __init__(self, base: Path, default: Optional[Path]):
        self.base, self.default = base, default
        self.started: list[Emulator] = []

    def start(self, config: Optional[str | Path] = None, overrides: Sequence[str] = (),
              timeout_s: float = 60.0) -> Emulator:
        """Start an emulator for ``config`` (default: the configured scenario) with
        ``overrides`` (``key=value``, TOML values) and wait until it is ready."""
        path = Path(config) if config is not None else (self.default or default_config())
        if not path.is_file():
            raise FileNotFoundError(f"franka_emulator: scenario file {path} does not exist")
        logdir = self.base / f"emulator{len(self.started)}"
        logdir.mkdir(parents=True, exist_ok=True)
        emu = Emulator(path, overrides, logdir)
        self.started.append(emu)
        return emu.start(timeout_s)

    def stop_all(self) -> None:
        for emu in self.started:
            emu.stop()


@pytest.fixture
def franka_emulator_factory(request: pytest.FixtureRequest,
                            tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Factory]:
    """Start emulators with ``start(config=None, overrides=(), timeout_s=60)``; all stop after the test."""
    factory = _Factory(tmp_path_factory.mktemp("franka_emulator"), _configured(request.config))
    try:
        yield factory
    finally:
        factory.stop_all()


@pytest.fixture
def franka_emulator(request: pytest.FixtureRequest, franka_emulator_factory: _Factory) -> Iterator[Emulator]:
    """A running emulator on its own 127.0.0.x for this test (scenario: the test's
    ``franka_emulator`` marker, ``--franka-emulator-config``, the ini option, or the default)."""
    marker = request.node.get_closest_marker("franka_emulator")
    kwargs = dict(marker.kwargs) if marker is not None else {}
    unknown = set(kwargs) - {"config", "overrides", "timeout_s"}
    if unknown:
        raise pytest.UsageError(f"@pytest.mark.franka_emulator: unknown argument(s) {sorted(unknown)}; allowed: "
                                "config, overrides, timeout_s")
    yield franka_emulator_factory.start(kwargs.get("config"), tuple(kwargs.get("overrides", ())),
                                        float(kwargs.get("timeout_s", 60.0)))
