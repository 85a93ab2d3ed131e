"""ophyd devices of our own, for ``detector.backend = "ophyd"``.

``ChannelAccessDetector(prefix)``: a detector served over EPICS Channel Access with the PV
names of an areaDetector camera (``cam1:``) and its image plugin (``image1:``), the common
EPICS layout of X-ray flat panels: ``cam1:Acquire``, ``cam1:AcquireTime``,
``image1:ArrayCounter_RBV``, ``image1:ArraySize0_RBV`` (columns), ``image1:ArraySize1_RBV``
(rows) and ``image1:ArrayData``. A trigger puts 1 to Acquire and is done when the array
counter has moved on (a new image); reading returns the image as a (rows, cols) array under
``<name>_image`` and the counter. Its control layer is ophyd's (caproto where pyepics is not
installed, as here; ``OPHYD_CONTROL_LAYER`` chooses).

A lab with ophyd's own areaDetector classes can name those instead; this one needs no
plugin configuration and is what our tests serve from a caproto IOC.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ophyd import Component as Cpt
from ophyd import Device, EpicsSignal, EpicsSignalRO, Signal
from ophyd.status import DeviceStatus


class ChannelAccessDetector(Device):
    """An areaDetector-style detector over Channel Access (see the module docstring)."""

    acquire = Cpt(EpicsSignal, "cam1:Acquire", kind="omitted")
    acquire_time = Cpt(EpicsSignal, "cam1:AcquireTime", kind="config")
    counter = Cpt(EpicsSignalRO, "image1:ArrayCounter_RBV", kind="normal")
    cols = Cpt(EpicsSignalRO, "image1:ArraySize0_RBV", kind="config")
    rows = Cpt(EpicsSignalRO, "image1:ArraySize1_RBV", kind="config")
    array = Cpt(EpicsSignalRO, "image1:ArrayData", kind="omitted")
    image = Cpt(Signal, value=np.zeros((0, 0)), kind="normal")

    def trigger(self) -> DeviceStatus:
        status = DeviceStatus(self)
        start = int(self.counter.get())

        def moved_on(value: Any = None, **_kw: Any) -> None:
            if value is not None and int(value) > start and not status.done:
                self.counter.clear_sub(moved_on)
                status.set_finished()

        self.counter.subscribe(moved_on, run=False)
        self.acquire.put(1)
        return status

    def read(self) -> dict:
        rows, cols = int(self.rows.get()), int(self.cols.get())
        data = np.asarray(self.array.get())
        if data.size < rows * cols:
            raise RuntimeError(f"{self.name}: image1:ArrayData has {data.size} elements, ArraySize1_RBV x "
                               f"ArraySize0_RBV = {rows} x {cols}")
        self.image.put(data[:rows * cols].reshape(rows, cols))
        return super().read()
