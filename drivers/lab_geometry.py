"""The static lab objects as axis-aligned boxes, from the scenario (lab frame, m).

Shared by the pybullet lab (``sim.lab``) and the application's planning scene, so both see
the same table, housings, floor and walls.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.config import LabConfig

#: Gap between the focal spot and the beam-side face of the source housing, m.
SOURCE_FACE_GAP_M = 0.05


@dataclass(frozen=True)
class LabBox:
    """An axis-aligned box: ``size_m`` (x, y, z) full extents, ``centre_m`` in the lab frame;
    ``kind`` groups the boxes (table, source, detector, hutch)."""

    name: str
    kind: str
    size_m: tuple[float, float, float]
    centre_m: tuple[float, float, float]


def static_boxes(lab: LabConfig) -> tuple[LabBox, ...]:
    """The optical table, source and detector housings, hutch floor and four walls."""
    tx, ty, tt = lab.table_size_m
    out = [LabBox("table", "table", (tx, ty, tt),
                  (lab.table_centre_xy_m[0], lab.table_centre_xy_m[1], lab.table_top_z_m - tt / 2))]
    sx, sy, sz = lab.source_housing_size_m
    face_x = -lab.source_to_isocentre_m - SOURCE_FACE_GAP_M
    out.append(LabBox("source_housing", "source", (sx, sy, sz), (face_x - sx / 2, 0.0, 0.0)))
    m = lab.detector_housing_margin_m
    dw = lab.detector_cols * lab.detector_pixel_pitch_m + 2 * m
    dh = lab.detector_rows * lab.detector_pixel_pitch_m + 2 * m
    dd = lab.detector_housing_depth_m
    out.append(LabBox("detector_housing", "detector", (dd, dw, dh), (lab.isocentre_to_detector_m + dd / 2, 0.0, 0.0)))
    hx, hy, hz = lab.hutch_size_m
    cx, cy = lab.hutch_centre_xy_m
    w = lab.wall_thickness_m
    z0 = lab.hutch_floor_z_m
    out.append(LabBox("floor", "hutch", (hx + 2 * w, hy + 2 * w, w), (cx, cy, z0 - w / 2)))
    for sign, tag in ((-1, "minus"), (1, "plus")):
        out.append(LabBox(f"wall_x_{tag}", "hutch", (w, hy + 2 * w, hz), (cx + sign * (hx + w) / 2, cy, z0 + hz / 2)))
        out.append(LabBox(f"wall_y_{tag}", "hutch", (hx, w, hz), (cx, cy + sign * (hy + w) / 2, z0 + hz / 2)))
    return tuple(out)
