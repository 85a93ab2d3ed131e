"""A joint trajectory sampled at the box's 1 kHz command rate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: The controller box's command period, s.
CYCLE_S = 1e-3


@dataclass(frozen=True)
class JointTrajectory:
    """Joint position commands, one row per 1 ms cycle, joint order J1..J7.

    Attributes:
        positions: (N, 7) commanded joint positions, rad. Row 0 is the start pose; the
            last row is held at rest.
        dt: sample period, s (1 ms for the box).
        piece_ends: indices (exclusive) where the straight pieces of the path end, so
            a caller can tell which piece a cycle belongs to.
    """

    positions: np.ndarray
    dt: float = CYCLE_S
    piece_ends: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        q = np.asarray(self.positions, dtype=float)
        if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 1:
            raise ValueError(f"positions must have shape (N>=1, 7), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("positions contain NaN or infinity")
        q.setflags(write=False)
        object.__setattr__(self, "positions", q)

    @property
    def n_cycles(self) -> int:
        return int(self.positions.shape[0])

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, s."""
        return (self.n_cycles - 1) * self.dt

    def velocities(self) -> np.ndarray:
        """Backward finite-difference velocities, rad/s, as the box computes them."""
        return np.diff(self.positions, axis=0, prepend=self.positions[:1]) / self.dt

    @staticmethod
    def concatenate(parts: "list[JointTrajectory]") -> "JointTrajectory":
        """Join trajectories end to start (a part's first row repeats the previous last)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        rows = [parts[0].positions]
        ends = [e for e in parts[0].piece_ends] or [parts[0].n_cycles]
        offset = parts[0].n_cycles
        last = parts[0].positions[-1]
        for p in parts[1:]:
            if not np.allclose(p.positions[0], last, atol=1e-12):
                raise ValueError("trajectory parts do not join: a part must start where the last ended")
            rows.append(p.positions[1:])
            for e in (p.piece_ends or (p.n_cycles,)):
                ends.append(offset + e - 1)
            offset += p.n_cycles - 1
            last = p.positions[-1]
        return JointTrajectory(np.vstack(rows), parts[0].dt, tuple(ends))
