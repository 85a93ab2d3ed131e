"""A detector served over EPICS Channel Access (caproto, pure Python), for the tests: the
PVs of an areaDetector camera and its image plugin that ``drivers.ophyd_detector.
ChannelAccessDetector`` uses. Putting 1 to ``cam1:Acquire`` exposes for ``cam1:AcquireTime``
s, writes a seeded image (``image1:ArrayData``, rows x cols, row-major) and increments
``image1:ArrayCounter_RBV``, then puts ``cam1:Acquire`` back to 0. After ``--answers``
acquisitions it stops answering (Acquire stays 1, no new image), as a hung detector.

    python -m tests.ca_detector_ioc --prefix XRAY: --rows 180 --cols 180 --answers 1000 --interfaces 127.0.0.1
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from caproto import ChannelType
from caproto.server import PVGroup, ioc_arg_parser, pvproperty, run


class DetectorIOC(PVGroup):
    acquire = pvproperty(value=0, name="cam1:Acquire", dtype=ChannelType.LONG)
    acquire_time = pvproperty(value=0.01, name="cam1:AcquireTime", dtype=ChannelType.DOUBLE)
    counter = pvproperty(value=0, name="image1:ArrayCounter_RBV", dtype=ChannelType.LONG, read_only=True)
    size0 = pvproperty(value=0, name="image1:ArraySize0_RBV", dtype=ChannelType.LONG, read_only=True)
    size1 = pvproperty(value=0, name="image1:ArraySize1_RBV", dtype=ChannelType.LONG, read_only=True)
    data = pvproperty(value=[0], name="image1:ArrayData", dtype=ChannelType.LONG, max_length=1024 * 1024,
                      read_only=True)

    def __init__(self, *args, rows: int, cols: int, answers: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.rows, self.cols, self.answers = rows, cols, answers
        self.rng = np.random.default_rng(7)
        self.done = 0

    @size0.startup
    async def size0(self, instance, async_lib):
        await self.size0.write(self.cols)
        await self.size1.write(self.rows)

    @acquire.putter
    async def acquire(self, instance, value):
        if int(value) != 1:
            return 0
        if self.done >= self.answers:
            return 1  # hung: it never finishes
        asyncio.get_event_loop().create_task(self._expose())
        return 1

    async def _expose(self):
        await asyncio.sleep(float(self.acquire_time.value))
        image = self.rng.integers(1000, 20000, size=(self.rows, self.cols), dtype=np.int32)
        self.done += 1
        await self.data.write(image.ravel())
        await self.counter.write(self.done)
        await self.acquire.write(0)


ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CaDetectorIoc:
    """The Channel Access detector IOC (tests/ca_detector_ioc.py) on loopback, on ports of its own."""

    def __init__(self, tmp_path: Path, prefix: str):
        self.prefix = prefix
        port = _free_port()
        self.env = dict(os.environ, EPICS_CA_SERVER_PORT=str(port), EPICS_CA_REPEATER_PORT=str(_free_port()),
                        EPICS_CA_ADDR_LIST="127.0.0.1", EPICS_CA_AUTO_ADDR_LIST="NO")
        self.log = tmp_path / f"ioc-{port}.log"
        self.proc: "subprocess.Popen | None" = None

    def start(self, answers: int) -> "CaDetectorIoc":
        self.stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "tests.ca_detector_ioc", "--prefix", self.prefix,
                                      "--answers", str(answers), "--interfaces", "127.0.0.1"],
                                     cwd=ROOT, env=self.env, stdout=open(self.log, "w"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while "Server startup complete" not in self.log.read_text():
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.1)
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)
        self.proc = None


def main() -> None:
    argv = sys.argv[1:]
    extra = {}
    for key, default in (("--rows", 180), ("--cols", 180), ("--answers", 10**9)):
        if key in argv:
            i = argv.index(key)
            extra[key[2:]] = int(argv[i + 1])
            del argv[i:i + 2]
        else:
            extra[key[2:]] = default
    sys.argv[1:] = argv
    ioc_options, run_options = ioc_arg_parser(default_prefix="XRAY:", desc="test detector IOC")
    ioc = DetectorIOC(**ioc_options, **extra)
    print(f"IOC up: {len(ioc.pvdb)} PVs, prefix {ioc_options['prefix']}", flush=True)
    run(ioc.pvdb, **run_options)


if __name__ == "__main__":
    main()
