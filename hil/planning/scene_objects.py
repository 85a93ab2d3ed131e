"""What the planning scene is made of: its variants, the link groups each obstacle is checked
against, the box obstacles and the arm's capsules as data. Lab frame, m."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, cast

import numpy as np

#: Scene variants (``planning.scene``).
VARIANTS = ("full", "table_only", "table_only_no_beam")
#: Link index of the holder (its capsules are on the flange frame).
HOLDER_LINK = 8
#: Links that may not enter the beam box.
BEAM_LINKS = tuple(range(1, 8))
#: Links checked against the table (the base, link 0, stands on it).
TABLE_LINKS = tuple(range(1, 9))
ALL_LINKS = tuple(range(0, 9))

#: Link pairs two apart that the exact geometry checks as well (8 = holder): the capsules of
#: links 5 and 7 overlap in a third of all configurations while the link hulls stay apart, so
#: the capsule model had to leave the pair out. The other pairs two apart ((0, 2) .. (4, 6))
#: stay out: their hulls stay at least 59 mm apart over the joint limits (tested on a grid of
#: the two joints between them).
HULL_EXTRA_PAIRS = ((5, 7), (6, 8))


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned box obstacle in the lab frame.

    ``size_m`` full extents (x, y, z) and ``centre_m``, m; ``links``: the link indices that
    may not touch it (8 = holder); ``padding_m``: inflation of the arm's capsules against it.
    """

    name: str
    kind: str
    size_m: tuple[float, float, float]
    centre_m: tuple[float, float, float]
    links: tuple[int, ...]
    padding_m: float

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.centre_m, dtype=float) - 0.5 * np.asarray(self.size_m, dtype=float)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.centre_m, dtype=float) + 0.5 * np.asarray(self.size_m, dtype=float)


@dataclass(frozen=True)
class ArmCapsule:
    """One capsule of the arm: end points ``p0_m``, ``p1_m`` in link ``link``'s frame (8: the
    holder, on the flange frame), m; ``radius_m`` unpadded, m."""

    name: str
    link: int
    p0_m: tuple[float, float, float]
    p1_m: tuple[float, float, float]
    radius_m: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.subtract(self.p1_m, self.p0_m)))


def as_xyz(v: Iterable) -> tuple[float, float, float]:
    """A 3-vector (size, centre, end point) as a tuple of floats."""
    return cast("tuple[float, float, float]", tuple(map(float, v)))


def unique_triples(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct (a, b, c) of three non-negative int arrays (b, c < 64), sorted."""
    key = np.unique((np.asarray(a, dtype=np.int64) << 12) | (np.asarray(b, dtype=np.int64) << 6)
                    | np.asarray(c, dtype=np.int64))
    return key >> 12, (key >> 6) & 63, key & 63
