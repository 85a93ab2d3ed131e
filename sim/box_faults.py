"""The emulated box's fault schedule (the scenario's ``[[faults]]`` and injected ones): when
each fault acts, what it does while no motion runs, how a killed run's box is restored, and
the lab events (obstacles appearing, moving, leaving) an obstacle fault becomes. A mixin of
``sim.box.ControllerBox``, which holds the state named below. Times in s, cycles of 1 ms."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import FiredFault, RobotMode
from drivers.config import FaultConfig
from drivers.errors import CommandRejected
from sim.box_records import DT


#: Fault kinds that need a running motion (a control loop) to act. Due while none runs
#: (idle, braking, automatic error recovery), they act at the first command of the next motion.
MOTION_KINDS = ("reflex", "lost_commands", "external_force")


_NO_ROWS = np.zeros((0, 7))  # what _pass_time(rows=False) returns


@dataclass
class ScheduledFault:
    spec: FaultConfig
    index: int  # position in the schedule (the scenario's [[faults]], then injected ones)
    cycle: int = -1  # absolute cycle the fault acts at, once known
    due: int = -1  # the cycle it was scheduled for (differs from ``cycle`` once deferred)
    deferred: bool = False  # due while no motion ran: acts at the next motion's first command
    done: bool = False
    started: bool = False  # lost_commands / external_force: some of its cycles have passed
    fired_cycle: int = -1

    def schedule(self, cycle: int) -> None:
        self.cycle = self.due = cycle


class FaultSchedule:
    """The fault bookkeeping of the controller box (see the module docstring)."""

    # state of ``sim.box.ControllerBox`` these methods use
    faults: list[ScheduledFault]
    fired: list[FiredFault]
    restored: list[FiredFault]
    offset: np.ndarray
    cycle: int
    mode: RobotMode
    errors: Any
    motion_index: int
    events: list[str]
    lab: Any
    _motion_start: int
    _user_stop_until: int
    _user_stop_pending: bool
    _lab_events: list[tuple[int, int, str, tuple]]
    _event_seq: int

    @property
    def time_s(self) -> float:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def log(self, text: str) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def _log_at(self, cycle: int, text: str) -> None:  # pragma: no cover - ControllerBox's
        raise NotImplementedError

    def inject(self, fault: FaultConfig) -> None:
        """Add a fault to the schedule (same semantics as a [[faults]] entry)."""
        f = ScheduledFault(fault, len(self.faults))
        if fault.at_s >= 0:
            f.schedule(int(round(fault.at_s / DT)))
        elif fault.motion == self.motion_index and self.mode == RobotMode.MOVE:
            f.schedule(self._motion_cycle(fault.after_s))
        self.faults.append(f)
        self._schedule_obstacle(f)

    def _motion_cycle(self, after_s: float) -> int:
        """The cycle of the command due ``after_s`` into the current motion (at least its first)."""
        return self._motion_start + max(1, int(round(after_s / DT)))

    # ------------------------------------------------------------------ fault bookkeeping
    def _fire(self, f: ScheduledFault, cycle: int, detail: str) -> None:
        """Mark ``f`` as having acted at ``cycle``; log it there, with its due time if later."""
        f.done, f.fired_cycle = True, cycle
        late = f" (due at t={f.due * DT:.3f} s)" if f.due >= 0 and cycle != f.due else ""
        self._log_at(cycle, f"fault #{f.index} {f.spec.kind}: {detail}{late}")
        self.fired.append(FiredFault(f.index, f.spec.kind, f.due * DT, cycle * DT, detail))

    def _pass_time(self, first: int, last: int, phase: str, rows: bool = True) -> np.ndarray:
        """Act on the faults due in cycles ``first``..``last`` while no motion runs (``phase``:
        idle, braking or recovery). Joint offsets apply at their cycle; a user stop is pressed
        there; the motion kinds (``MOTION_KINDS``) are deferred to the next motion's first
        command. Returns the joint offset of each of those cycles, (last - first + 1, 7) (with
        ``rows=False``, for idle time, an empty array: nobody needs them)."""
        out = np.tile(self.offset, (max(last - first + 1, 0), 1)) if rows else _NO_ROWS
        for f in self.faults:
            if f.done or f.deferred or f.cycle < 0 or f.cycle > last:
                continue
            at = max(f.cycle, first)
            k = f.spec.kind
            if k == "joint_offset":
                self.offset[f.spec.joint - 1] += f.spec.offset_rad
                if rows:
                    out[at - first:, f.spec.joint - 1] += f.spec.offset_rad
                self._fire(f, at, f"joint {f.spec.joint} offset {f.spec.offset_rad:+.4f} rad (during {phase})")
            elif k == "user_stop":
                until = at + int(round(f.spec.duration_s / DT))
                self._user_stop_until = max(self._user_stop_until, until)
                self._user_stop_pending = True
                self._fire(f, at, f"user stop pressed for {f.spec.duration_s:g} s (during {phase})")
            elif k in MOTION_KINDS:
                f.deferred = True
                self._log_at(at, f"fault #{f.index} {k} due during {phase}: no motion is running, it acts at "
                                 f"the first command of the next motion")
        return out

    def _settle_user_stop(self) -> None:
        """After a non-motion phase: a user stop pressed in it holds the arm until released."""
        if not self._user_stop_pending:
            return
        self._user_stop_pending = False
        if self._user_stop_until > self.cycle:
            self.mode = RobotMode.USER_STOPPED
            self.log(f"UserStopped until t={self._user_stop_until * DT:.3f} s")
        else:
            self._log_at(self._user_stop_until, "user stop released")

    def restore(self, time_s: float, motions: int, fired: list[FiredFault]) -> None:
        """Continue a killed run's box (``--resume``): the clock at ``time_s``, ``motions``
        motions already started, and the faults in ``fired`` (by index) already acted, so none
        acts twice; joint offsets that fired stay applied and obstacles that appeared are back
        as they would be now. Only before the first motion of this box."""
        if self.motion_index >= 0 or self.mode != RobotMode.IDLE:
            raise CommandRejected("restore after a motion", self.mode.name, self.errors)
        self.cycle = max(self.cycle, int(round(time_s / DT)))
        self.motion_index = motions - 1
        by_index = {f.index: f for f in self.faults}
        for rec in fired:
            f = by_index.get(rec.index)
            if f is None or f.spec.kind != rec.kind:
                raise ValueError(f"fault #{rec.index} ({rec.kind}) is not in this box's schedule")
            if f.spec.kind == "obstacle" and f.cycle < 0:
                f.schedule(int(round(rec.fired_s / DT)))  # comes back where it would be now
                self._schedule_obstacle(f)
            f.done, f.fired_cycle = True, int(round(rec.fired_s / DT))
            if f.spec.kind == "joint_offset":
                self.offset[f.spec.joint - 1] += f.spec.offset_rad
            self.restored.append(rec)
        self.log(f"restored: clock t={self.time_s:.3f} s, {motions} motion(s) done, "
                 f"{len(fired)} fault(s) already fired: {sorted(r.index for r in fired)}")
        self._pass_time(self.cycle, self.cycle, "idle")

    # ------------------------------------------------------------------ lab events
    def _schedule_obstacle(self, f: ScheduledFault) -> None:
        """Turn an obstacle fault with a known trigger cycle into lab events: it appears,
        moves every 10 cycles with its velocity for ``move_s`` (then stays where it got to),
        and leaves after its duration (0: stays)."""
        if f.spec.kind != "obstacle" or f.cycle < 0 or f.done:
            return
        f.done = True
        if self.lab is None:
            self.log("fault: obstacle ignored (no lab)")
            return
        sp = f.spec
        name = f"intruder{self._event_seq}"
        self._add_event(f.cycle, "add", (name, sp.shape, sp.size_m, sp.position_m))
        span = int(round(sp.duration_s / DT)) if sp.duration_s > 0 else 0
        if any(sp.velocity_m_s):
            moving = span if span > 0 else int(round(10.0 / DT))  # a moving obstacle without end: 10 s
            if sp.move_s > 0:
                moving = min(moving, int(round(sp.move_s / DT)))
            for k in list(range(10, moving, 10)) + [moving]:
                pos = tuple(np.add(sp.position_m, np.multiply(sp.velocity_m_s, k * DT)))
                self._add_event(f.cycle + k, "move", (name, pos))
        if span > 0:
            self._add_event(f.cycle + span, "remove", (name,))

    def _add_event(self, cycle: int, action: str, args: tuple) -> None:
        self._lab_events.append((cycle, self._event_seq, action, args))
        self._event_seq += 1
        self._lab_events.sort()

    def _next_event_cycle(self) -> int:
        return self._lab_events[0][0] if self._lab_events else 1 << 62

    def _apply_lab_events(self, upto_cycle: int) -> None:
        """Carry out every lab event due at or before ``upto_cycle``."""
        while self._lab_events and self._lab_events[0][0] <= upto_cycle:
            cycle, _, action, args = self._lab_events.pop(0)
            name = args[0]
            if action == "add":
                _, shape, size, pos = args
                if shape == "box":
                    self.lab.add_box(name, tuple(0.5 * np.asarray(size)), tuple(pos))
                else:
                    self.lab.add_cylinder(name, size[0] / 2, size[1], tuple(pos))
                self.events.append(f"[t={cycle * DT:9.3f} s] fault: obstacle {name} ({shape} {list(size)} m) "
                                   f"appears at {np.round(pos, 3).tolist()} m")
            elif action == "move":
                if name in self.lab.obstacles:
                    self.lab.move_body(name, tuple(args[1]))
            elif action == "remove":
                if name in self.lab.obstacles:
                    self.lab.remove_body(name)
                    self.events.append(f"[t={cycle * DT:9.3f} s] fault: obstacle {name} removed")
