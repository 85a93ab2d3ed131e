"""A test helper: the FCI emulator (``python -m sim.fci_server``) as a subprocess on its own
random loopback address (libfranka always connects to TCP port 1337), with its fault side
channel. Used by test_fci_server.py and test_franka_arm.py."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "default.toml"


def _random_loopback(rng: random.Random) -> str:
    return f"127.{rng.randint(100, 250)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"


class ServerProcess:
    """``python -m sim.fci_server`` on a random loopback address, output in files."""

    def __init__(self, tmp: Path, sets: tuple[str, ...] = (), args: tuple[str, ...] = (), config: Path = CONFIG):
        self.tmp, self.sets, self.args, self.config = tmp, sets, args, Path(config)
        self.proc: Optional[subprocess.Popen] = None
        self.host = ""
        self.fault_port = -1

    def start(self, timeout_s: float = 60.0) -> "ServerProcess":
        rng = random.Random(os.getpid() * 1000003 + time.time_ns())
        for attempt in range(5):
            self.host = _random_loopback(rng)
            self.out = self.tmp / f"server{attempt}.out"
            self.err = self.tmp / f"server{attempt}.err"
            cmd = [sys.executable, "-m", "sim.fci_server", "--config", str(self.config), "--host", self.host,
                   "--fault-port", "0"]
            for s in self.sets:
                cmd += ["--set", s]
            cmd += list(self.args)
            with open(self.out, "wb") as out, open(self.err, "wb") as err:
                self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err)
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout_s:
                text = self.out.read_text(errors="replace")
                m = re.search(r"listening on ([\d.]+):1337 .*fault injection on udp [\d.]+:(\d+)", text)
                if m:
                    self.fault_port = int(m.group(2))
                    return self
                if self.proc.poll() is not None:
                    break
                time.sleep(0.05)
            rc = self.proc.poll()
            if rc == 3 and "Address already in use" in self.stderr():
                continue  # that loopback address is taken: try another
            self.stop()
            pytest.fail(f"the FCI server did not start (exit code {rc}):\n{self.stderr()}")
        pytest.fail("no free loopback address for the FCI server after 5 tries")

    def stderr(self) -> str:
        return self.err.read_text(errors="replace") if self.err.exists() else ""

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> Optional[int]:
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"the server ignored signal {sig} for {timeout_s} s")

    def side(self, msg: dict, timeout_s: float = 3.0) -> dict:
        """One request on the fault side channel."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(json.dumps(msg).encode(), (self.host, self.fault_port))
            return json.loads(s.recv(65536))

    def status(self) -> dict:
        reply = self.side({"cmd": "status"})
        assert reply["ok"], reply
        return reply["status"]

    def wait_for(self, pred: Callable[[dict], bool], timeout_s: float = 3.0) -> dict:
        t0 = time.monotonic()
        while True:
            st = self.status()
            if pred(st) or time.monotonic() - t0 > timeout_s:
                return st
            time.sleep(0.02)
