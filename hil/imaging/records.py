"""What a run's journal says about its images: the exposure records that have an image, the
calibration of each, the views fit for reconstruction, and the object (sample) frame their
geometry is given in. Read by the reporting (statistics, ``geometry/``) and by the
reconstruction (which checks a run's files against its journal)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from drivers.config import Payload
from drivers.robot_model import holder_frames


def calibrations(records: list[dict]) -> dict[int, dict]:
    """The last ``calibration`` record of each exposure index."""
    return {int(r["exposure"]): r for r in records if r["type"] == "calibration"}


def image_exposures(records: list[dict]) -> list[dict]:
    """The ``exposure`` records that have an image, in exposure order."""
    return sorted((r for r in records if r["type"] == "exposure" and "exposure" in r), key=lambda r: r["exposure"])


def usable_exposures(records: list[dict]) -> list[dict]:
    """Way-point exposures (not homing) whose calibration succeeded, in exposure order: the
    views fit for reconstruction (the "calibrated" of the paper's table)."""
    cal = calibrations(records)
    return [r for r in image_exposures(records) if r.get("use") and not r.get("homing")
            and cal.get(int(r["exposure"]), {}).get("ok")]


def calibrated_count(records: list[dict]) -> Optional[int]:
    """How many way-point images were calibrated; None when the run took no images."""
    return len(usable_exposures(records)) if image_exposures(records) else None


def lab_from_object(payload: Payload, lab_from_cylinder: np.ndarray) -> np.ndarray:
    """4x4 lab-from-object of a 4x4 lab-from-cylinder pose (m): the object frame is the SAMPLE
    frame, the holder's cylinder frame moved along its axis to the sample centre
    (``holder_frames(...)['sample_centre']``), the frame every reconstruction is in."""
    frames = holder_frames(payload.holder, payload.sample)
    cylinder_from_sample = np.linalg.inv(frames["cylinder"]) @ frames["sample_centre"]
    return np.asarray(lab_from_cylinder, float) @ cylinder_from_sample
