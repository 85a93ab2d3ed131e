"""A lab's script, for tests/test_lab_control.py: a RunEngine runs our acquisition plan with the
Channel Access detector (``drivers.ophyd_devices.ChannelAccessDetector``) and writes every
Bluesky document it emitted to a JSON file. Run with the IOC's EPICS environment.

    python -m tests.bluesky_ca_run SCENARIO RUN_DIR PREFIX DOCS_JSON [--resume]

Exit code 0 when the plan finished, 1 when it raised (the error on stderr).
"""

from __future__ import annotations

import json
import sys

import numpy as np
from bluesky import RunEngine

from drivers.ophyd_devices import ChannelAccessDetector
from hil.lab_control import acquisition_plan, lab_run


def _plain(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def main() -> int:
    scenario, run_dir, prefix, out = sys.argv[1:5]
    resume = "--resume" in sys.argv[5:]
    docs: list = []
    RE = RunEngine({})
    RE.subscribe(lambda name, doc: docs.append([name, _plain(dict(doc))]))
    detector = ChannelAccessDetector(prefix, name="xray")
    detector.wait_for_connection(timeout=10)
    detector.acquire_time.put(0.02)
    code = 0
    try:
        with lab_run(scenario, run_dir, resume=resume, overrides=("faults=[]",)) as arm:
            RE(acquisition_plan(arm, detector, timeout_s=2.0))
    except Exception as exc:  # noqa: BLE001 - the test reads the message
        print(f"plan failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 1
    with open(out, "w") as f:
        json.dump(docs, f)
    return code


if __name__ == "__main__":
    sys.exit(main())
