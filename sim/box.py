"""The emulated Franka controller box.

It takes one joint position command per 1 ms cycle and advances on its own simulated
clock (an integer cycle counter), as fast as the CPU allows. Each cycle it checks what the
real box checks: joint position limits (of the command and of the measured position); the
motion generator's velocity, acceleration and jerk limits, computed from backward finite
differences of the commands (velocity_limits_violation, velocity_discontinuity,
acceleration_discontinuity); the start pose of the first command; self-collision of the
command extrapolated over a short horizon, on the box's own model (Franka's published
self-collision volumes and the holder, each radius plus a safety distance: ``sim.franka_sc``);
contact reflexes from external torques estimated from lab contacts, the arm yielding to a
contact under the joint impedance's stiffness (``sim.contacts``); and missing commands,
bridged by constant-acceleration extrapolation for ``box.bridge_cycles`` cycles before
communication_constraints_violation.

A violation puts the box in Reflex mode: the arm brakes to rest within its acceleration
and jerk limits (Ruckig, velocity interface), the flags are set under libfranka's names and
the motion ends with an outcome carrying them and the last cycles of state. Automatic error
recovery clears the flags and moves the joints slightly, so the arm ends off its path.

Chunked evaluation: commands are processed in blocks; every check is vectorised over the
block, the first failing cycle is found, and only cycles before it are committed. Results
are identical to a cycle-by-cycle evaluation (the tests compare both).
"""

from __future__ import annotations

import hashlib
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.base import ArmState, CollisionBehavior, FiredFault, RobotMode
from drivers.config import BoxConfig, FaultConfig, Payload, RobotConfig
from drivers.errors import ERROR_INDEX, NO_ERRORS, CommandRejected, ErrorFlags
from drivers.robot_model import forward_kinematics, limits_for
from sim.box_faults import FaultSchedule, ScheduledFault
from sim.box_records import DT, CycleLog, CycleRing, MotionOutcome
from sim.box_rest import BrakeAndRecover
from sim.contacts import ContactModel, point_jacobian
from sim.franka_sc import box_self_collision_model

CHUNK = 1000  # cycles evaluated together


class ControllerBox(FaultSchedule, BrakeAndRecover):
    """The emulated box for one arm.

    Args:
        cfg: the ``[box]`` section (checks, thresholds, contact model, recovery).
        robot: the ``[robot]`` section (the model's limits, the home configuration).
        payload: the holder and sample (the box's self-collision model, contacts).
        base: 4x4 lab-from-link0 pose of the robot base, m.
        seed: seed of the box's noise (torque estimate).
        faults: the fault schedule (the scenario's ``[[faults]]``).
        lab: a ``sim.lab.Lab`` for contact torques, or None (no contacts).
        q0: initial joint positions, rad (default: the robot's home).
        record: keep the full per-cycle log in memory (``cycle_log``); otherwise only a
            running sha256 of it and the last ``box.log_tail_cycles`` cycles are kept.
    """

    def __init__(self, cfg: BoxConfig, robot: RobotConfig, payload: Payload, base: np.ndarray, seed: int,
                 faults: Sequence[FaultConfig] = (), lab=None, q0: Optional[np.ndarray] = None, record: bool = False):
        self.cfg = cfg
        self.robot = robot
        self.limits = limits_for(robot.model)
        tol = 1.0 + cfg.limit_tolerance
        lim = self.limits  # what _step_one compares with, as arrays once
        self._fast_limits = tuple(np.asarray(x, dtype=float) for x in
                                  (lim.q_min, lim.q_max, lim.dq_max * tol, lim.ddq_max * tol, lim.dddq_max * tol))
        self.rng = np.random.default_rng(seed)
        self.base = np.array(base, dtype=float)
        # the box's own model: Franka's published self-collision volumes and the holder,
        # every radius plus the safety distance (not the planner's capsules)
        self.self_collision = box_self_collision_model(payload.holder, payload.sample, cfg.self_collision_margin_m)
        self.self_collision_enabled = cfg.self_collision_check
        self.lab = lab
        self.contacts = (ContactModel(lab, payload.holder, payload.sample, self.base, cfg.contact_stiffness_n_per_m)
                         if lab is not None else None)
        self.contact_enabled = cfg.contact_check and lab is not None
        self.behavior = CollisionBehavior(
            tuple(cfg.lower_torque_nm), tuple(cfg.upper_torque_nm), tuple(cfg.lower_torque_nm),
            tuple(cfg.upper_torque_nm), tuple(cfg.lower_force), tuple(cfg.upper_force),
            tuple(cfg.lower_force), tuple(cfg.upper_force))
        q0 = np.radians(np.array(robot.home_deg, dtype=float)) if q0 is None else np.asarray(q0, dtype=float)
        self.cycle = 0
        self.q_c = q0.copy()  # last command (desired position)
        self.offset = np.zeros(7)  # measured minus commanded position (joint offset faults)
        # where the arm is minus where it is commanded (plus offset): it yields to contacts and
        # external forces under the joint impedance's stiffness
        self.deflection = np.zeros(7)
        self.joint_stiffness = np.array(cfg.joint_stiffness_nm_per_rad, dtype=float)  # Nm/rad
        self.dq = np.zeros(7)
        self.ddq = np.zeros(7)
        self._hist = np.tile(q0, (3, 1))  # last three commands, oldest first
        self.tau_ext = np.zeros(7)
        self.mode = RobotMode.IDLE
        self.errors = NO_ERRORS
        self.last_motion_errors = NO_ERRORS
        self.motion_index = -1
        self._motion_start = 0
        self._first_command = False
        self._missing_run = 0
        self._received = np.ones(100, dtype=bool)
        self._user_stop_until = -1
        self._user_stop_pending = False
        self._lab_events: list[tuple[int, int, str, tuple]] = []  # (cycle, seq, action, args)
        self._event_seq = 0
        self.faults = [ScheduledFault(f, i) for i, f in enumerate(faults)]
        self.fired: list[FiredFault] = []  # faults that acted in this box's life
        self.restored: list[FiredFault] = []  # faults a killed run's box fired (``restore``)
        #: what the box did, in order: (phase, first cycle, last cycle, motion index); phase is
        #: "motion", "braking", "recovery" or "idle"
        self.phases: list[tuple[str, int, int, int]] = []
        for f in self.faults:
            if f.spec.at_s >= 0:
                f.schedule(int(round(f.spec.at_s / DT)))
                self._schedule_obstacle(f)
        self.events: list[str] = []
        self.record = record
        self._log_parts: list[CycleLog] = []
        self._tail_ring = CycleRing(cfg.log_tail_cycles)  # the log's newest cycles (``_tail``)
        self._digest = hashlib.sha256()
        self.log(f"box up: model {robot.model}, seed {seed}, self-collision "
                 f"{'on' if self.self_collision_enabled else 'off'} (margin {cfg.self_collision_margin_m} m, "
                 f"look-ahead {cfg.self_collision_lookahead_s} s), contacts {'on' if self.contact_enabled else 'off'}, "
                 f"bridge {cfg.bridge_cycles} cycles")

    # ------------------------------------------------------------------ state and log
    @property
    def time_s(self) -> float:
        return self.cycle * DT

    @property
    def q(self) -> np.ndarray:
        """Measured joint positions, rad: the command, a joint offset fault's and the arm's
        deflection in contact."""
        return self.q_c + self.offset + self.deflection

    @property
    def q_desired(self) -> np.ndarray:
        """The position the joint impedance holds the arm at (the last command plus any joint
        offset), rad; a new motion's first command must match it."""
        return self.q_c + self.offset

    def log(self, text: str) -> None:
        self.events.append(f"[t={self.time_s:9.3f} s] {text}")

    def _log_at(self, cycle: int, text: str) -> None:
        """A log line stamped with its own box time (cycle), not the box's current time."""
        self.events.append(f"[t={cycle * DT:9.3f} s] {text}")

    def _refresh_mode(self) -> None:
        if self.mode != RobotMode.MOVE:
            self._pass_time(self.cycle, self.cycle, "idle", rows=False)  # faults due now (e.g. at_s = 0)
            self._settle_user_stop()
        if self.mode == RobotMode.USER_STOPPED and 0 <= self._user_stop_until <= self.cycle:
            self.mode = RobotMode.REFLEX if self.errors else RobotMode.IDLE
            self._log_at(self._user_stop_until, f"user stop released: {self.mode.name.title()}")

    def state(self) -> ArmState:
        self._refresh_mode()
        return ArmState(self.time_s, self.q, self.dq.copy(), self.q_c.copy(), self.tau_ext.copy(),
                        self.mode, self.errors, self.last_motion_errors,
                        np.count_nonzero(self._received) / len(self._received))

    def _append_log(self, part: CycleLog) -> None:
        if not len(part):
            return
        # row by row, so the digest does not depend on how cycles were grouped into chunks
        rows = np.column_stack([part.time_s, part.q, part.dq, part.q_c, part.tau_ext, part.mode.astype(float)])
        self._digest.update(np.ascontiguousarray(rows).tobytes())
        if self.record:
            self._log_parts.append(part)
        self._tail_ring.append(part)

    @property
    def _tail(self) -> CycleLog:
        """The last ``box.log_tail_cycles`` cycles of state."""
        return self._tail_ring.log()

    @property
    def cycle_log(self) -> CycleLog:
        """The full per-cycle log (only with ``record=True``)."""
        if not self.record:
            raise RuntimeError("the box was built with record=False; use log_digest()")
        return CycleLog.concat(self._log_parts)

    def log_digest(self) -> str:
        """sha256 over every logged cycle (time, q, dq, q_c, tau_ext, mode), hex."""
        return self._digest.copy().hexdigest()

    # ------------------------------------------------------------------ settings
    def set_collision_behavior(self, behavior: CollisionBehavior) -> None:
        if self.mode == RobotMode.MOVE:
            raise CommandRejected("set_collision_behavior during a motion", self.mode.name, self.errors)
        self.behavior = behavior
        self.log(f"collision behavior set: upper torque {list(behavior.upper_torque_nominal)} Nm, "
                 f"upper force {list(behavior.upper_force_nominal)}")

    def set_joint_impedance(self, stiffness: Sequence[float]) -> None:
        """The joint impedance controller's stiffness K_theta, Nm/rad per joint (libfranka's
        ``setJointImpedance``): how far the arm yields to a contact. At rest the arm settles
        anew against what it touches.

        Raises:
            ValueError: not 7 finite values > 0.
            CommandRejected: during a motion.
        """
        k = np.asarray(stiffness, dtype=float)
        if k.shape != (7,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise ValueError(f"joint stiffness {np.asarray(stiffness).tolist()}: needs 7 finite values > 0 Nm/rad")
        if self.mode == RobotMode.MOVE:
            raise CommandRejected("set_joint_impedance during a motion", self.mode.name, self.errors)
        self.joint_stiffness = k
        self._settle_at_rest()
        self.log(f"joint impedance set: K_theta {k.tolist()} Nm/rad")

    def _settle_at_rest(self) -> None:
        """At rest: where the arm yields to against the lab (deflection, contact torque)."""
        if self.contact_enabled and self.contacts is not None:
            tau, _, self.deflection, _ = self.contacts.settle(self.q_desired, self.joint_stiffness)
            self.tau_ext = tau
            self.contacts.reset()
        else:
            self.deflection = np.zeros(7)
            self.tau_ext = np.zeros(7)

    def set_self_collision_check(self, enabled: bool) -> None:
        """Switch the internal self-collision check (for benchmarks and tests)."""
        self.self_collision_enabled = enabled

    # ------------------------------------------------------------------ idle time
    def idle(self, duration_s: float) -> None:
        """Let ``duration_s`` pass at rest without simulating cycles (exposures)."""
        if duration_s < 0:
            raise ValueError(f"duration_s = {duration_s}: must be >= 0")
        if self.mode == RobotMode.MOVE:
            raise CommandRejected("idle during a motion", self.mode.name, self.errors)
        end = self.cycle + int(round(duration_s / DT))
        if self._lab_events:
            self._apply_lab_events(end)
        if end > self.cycle:
            self._pass_time(self.cycle + 1, end, "idle", rows=False)
            last = self.phases[-1] if self.phases else None
            if last is not None and last[0] == "idle" and last[2] == self.cycle and last[3] == self.motion_index:
                self.phases[-1] = ("idle", last[1], end, self.motion_index)  # one idle stretch, one entry
            else:
                self.phases.append(("idle", self.cycle + 1, end, self.motion_index))
        self.cycle = end
        self._refresh_mode()

    # ------------------------------------------------------------------ motions
    def start_motion(self) -> None:
        """Enter Move mode for a joint position motion (libfranka's Move command)."""
        self._refresh_mode()
        if self.mode != RobotMode.IDLE or self.errors:
            raise CommandRejected("cannot start a motion", self.mode.name, self.errors)
        self.motion_index += 1
        self._motion_start = self.cycle
        self.mode = RobotMode.MOVE
        self.last_motion_errors = NO_ERRORS
        self._first_command = True
        self._missing_run = 0
        if np.any(self.offset):
            # a joint offset moved the measured position off the last command; the motion
            # starts from where the sensors say the arm is (the driver plans from there)
            self.log(f"Move: the new motion starts from the measured position (joint offsets "
                     f"{np.round(self.offset, 4).tolist()} rad taken up)")
            self.q_c = self.q_desired.copy()
            self.offset = np.zeros(7)
        self._hist = np.tile(self.q_c, (3, 1))
        self.self_collision.reset()
        if self.contacts is not None:
            self.contacts.reset()
        for f in self.faults:
            if f.done:
                continue
            if f.deferred:
                f.cycle, f.deferred = self._motion_start + 1, False
            elif f.cycle < 0 and f.spec.at_s < 0 and f.spec.motion == self.motion_index:
                f.schedule(self._motion_cycle(f.spec.after_s))
                self._schedule_obstacle(f)
        self.log(f"Move: motion {self.motion_index} started (joint position, joint impedance)")

    def stream(self, commands: np.ndarray, missing: Optional[np.ndarray] = None, finished: bool = True,
               stop_condition: Optional[Callable[[ArmState], Optional[str]]] = None) -> MotionOutcome:
        """Feed commands, one row per cycle.

        Args:
            commands: (n, 7) joint position commands, rad.
            missing: optional (n,) bool; True marks a cycle whose command never arrived.
            finished: the last row carries motion_generation_finished: end the motion there.
            stop_condition: called with the state after each cycle; a returned reason makes
                the box brake to rest and end the motion ("stopped").
        """
        if self.mode != RobotMode.MOVE:
            raise CommandRejected("no motion running", self.mode.name, self.errors)
        commands = np.asarray(commands, dtype=float)
        if commands.ndim != 2 or commands.shape[1] != 7:
            raise ValueError(f"commands must have shape (n, 7), got {commands.shape}")
        n = len(commands)
        miss_all = np.zeros(n, dtype=bool) if missing is None else np.asarray(missing, dtype=bool)
        if finished and n:
            # after motion_generation_finished the box holds the last command: three more
            # cycles at it show whether the motion really ended at rest
            commands = np.vstack([commands, np.repeat(commands[-1:], 3, axis=0)])
            miss_all = np.concatenate([miss_all, np.zeros(3, dtype=bool)])
        total = len(commands)
        if total == 1 and stop_condition is None and self._step_one(commands[0], bool(miss_all[0])):
            return MotionOutcome("running", 1)  # the FCI server's 1 kHz tick: one cycle, nothing to report
        pos = 0
        while pos < total:
            m = min(CHUNK, total - pos)
            if self._lab_events:  # the lab changes at an event: split the block there
                self._apply_lab_events(self.cycle + 1)
                m = max(1, min(m, self._next_event_cycle() - (self.cycle + 1)))
            out = self._chunk(commands[pos:pos + m], miss_all[pos:pos + m], stop_condition)
            if out is not None:
                return MotionOutcome(out.status, min(n, pos + out.consumed), out.errors, out.cycle, out.time_s,
                                     out.detail, out.stop_reason, out.tail)
            pos += m
        if finished:
            self._end_motion()
            self.mode = RobotMode.IDLE
            self.dq[:] = 0.0
            self.ddq[:] = 0.0
            self.log(f"Idle: motion {self.motion_index} finished after {self.cycle - self._motion_start} cycles")
            return MotionOutcome("finished", n, tail=self._tail)
        return MotionOutcome("running", n)  # the tail only with an ending (cheap at 1 kHz)

    def stop_motion(self, reason: str = "stop requested") -> MotionOutcome:
        """Brake a running motion to rest (libfranka's StopMove); the box ends Idle."""
        if self.mode != RobotMode.MOVE:
            return MotionOutcome("stopped", 0, stop_reason=reason, tail=self._tail)
        self._end_motion()
        n = self._brake(RobotMode.MOVE)
        self.mode = RobotMode.IDLE
        self.log(f"Idle: motion {self.motion_index} stopped ({reason}); braked in {n} cycles")
        self._settle_user_stop()
        return MotionOutcome("stopped", 0, stop_reason=reason, tail=self._tail)

    # ------------------------------------------------------------------ one cycle, fast
    def _step_one(self, row: np.ndarray, missing: bool) -> bool:
        """One cycle of a running motion without ``_chunk``'s block machinery (the FCI
        server streams one command per tick). It takes only the common case: no fault due, no
        lab event, not the first command, no noise or success-rate floor, and every check
        passing; then it commits the cycle exactly as ``_chunk`` would (the same arithmetic in
        the same order, so the state log and its digest are bit for bit the same) and returns
        True. Anything else returns False before committing, and ``_chunk`` takes the cycle.
        The checks' models keep only proven clearances, so a cycle seen here first and then
        by ``_chunk`` comes out the same."""
        cfg = self.cfg
        c0 = self.cycle + 1
        if (self._first_command or self._lab_events or cfg.min_success_rate > 0 or cfg.torque_noise_nm > 0
                or any(not f.done and not f.deferred and 0 <= f.cycle <= c0 for f in self.faults)):
            return False
        hist = self._hist
        if missing:
            if self._missing_run + 1 > cfg.bridge_cycles:
                return False
            cmd = 3 * hist[-1] - 3 * hist[-2] + hist[-3]  # constant acceleration, as _chunk
        else:
            cmd = np.array(row, dtype=float)
        h0, h1, h2 = hist
        v1, v2, v = (h1 - h0) / DT, (h2 - h1) / DT, (cmd - h2) / DT
        a1, a = (v2 - v1) / DT, (v - v2) / DT
        j = (a - a1) / DT
        meas = cmd + self.offset
        q_lo, q_hi, vmax, amax, jmax = self._fast_limits
        if ((cmd < q_lo) | (cmd > q_hi) | (meas < q_lo) | (meas > q_hi) | (np.abs(v) > vmax)
                | (np.abs(a) > amax) | (np.abs(j) > jmax)).any():
            return False
        if self.self_collision_enabled:
            hz = cfg.self_collision_lookahead_s
            q_ext = meas + v * hz + 0.5 * a * hz * hz
            if self.self_collision.first_collision(q_ext[None])[0] >= 0:
                return False
        tau = np.zeros(7)
        defl = np.zeros(7)
        if self.contact_enabled and self.contacts is not None:
            t_c, w_c, _touches, d_c = self.contacts.scan(meas[None], self.joint_stiffness)
            if t_c.any() or w_c.any():
                accel = np.abs(a).max() > 1e-3
                b = self.behavior
                up_t = np.asarray(b.upper_torque_acceleration if accel else b.upper_torque_nominal)
                up_f = np.asarray(b.upper_force_acceleration if accel else b.upper_force_nominal)
                if (np.abs(t_c[0]) > up_t).any() or (np.abs(w_c[0]) > up_f).any():
                    return False
            tau = tau + t_c[0]
            defl = defl + d_c[0]
        meas = meas + defl
        # commit, as _chunk does for one row
        self.deflection = defl
        self._hist = np.vstack([hist[1:], cmd])
        self.q_c = cmd.copy()
        self.dq = v.copy()
        self.ddq = a.copy()
        self.tau_ext = tau
        self._missing_run = self._missing_run + 1 if missing else 0
        self._received = np.concatenate([self._received, [not missing]])[-100:]
        self._first_command = False
        self._append_log(CycleLog(np.array([c0 * DT]), meas[None], v[None], cmd[None], tau[None],
                                  np.full(1, int(RobotMode.MOVE), dtype=np.int8)))
        self.cycle = c0
        return True

    # ------------------------------------------------------------------ one chunk
    def _chunk(self, cmd: np.ndarray, miss: np.ndarray, stop_condition) -> Optional[MotionOutcome]:
        cfg, lim = self.cfg, self.limits
        n = len(cmd)
        c0 = self.cycle + 1  # absolute cycle of row 0
        cycles = np.arange(c0, c0 + n)
        cmd = cmd.copy()
        miss = miss.copy()
        events: list[tuple[int, int, str, str]] = []  # (row, priority, flag or kind, detail)

        # faults due in this chunk; which of them acted is decided once the chunk's end is
        # known (a fault after the first failing cycle has not happened yet)
        offsets = np.tile(self.offset, (n, 1))
        forces: list[tuple[int, int, int, np.ndarray]] = []  # (first row, end row, link, force)
        touched: list[tuple[ScheduledFault, int, int]] = []  # (fault, first row, end row)
        for f in self.faults:
            if f.done or f.deferred or f.cycle < 0 or f.cycle >= c0 + n:
                continue
            r = max(f.cycle - c0, 0)
            end = r + 1
            k = f.spec.kind
            if k == "lost_commands":
                end = max(f.cycle + f.spec.cycles - c0, 0)
                miss[r:end] = True
            elif k == "joint_offset":
                offsets[r:, f.spec.joint - 1] += f.spec.offset_rad
            elif k == "external_force":
                end = max(f.cycle + max(1, int(round(f.spec.duration_s / DT))) - c0, 0)
                forces.append((r, end, f.spec.link, np.array(f.spec.force_n)))
            elif k == "reflex":
                events.append((r, 0, f.spec.reflex, f"injected fault #{f.index}"))
            elif k == "user_stop":
                events.append((r, 0, "user_stop", f"injected user stop (fault #{f.index})"))
            else:
                continue
            touched.append((f, r, end))

        # missing commands: constant-acceleration extrapolation, then give up
        if miss.any():
            hist = self._hist.copy()
            run = self._missing_run
            for r in range(n):
                if miss[r]:
                    run += 1
                    cmd[r] = 3 * hist[-1] - 3 * hist[-2] + hist[-3]  # constant acceleration
                    if run > cfg.bridge_cycles:
                        events.append((r, 1, "communication_constraints_violation",
                                       f"{run} consecutive commands missing (bridge {cfg.bridge_cycles})"))
                        cmd[r + 1:] = cmd[r]
                        break
                else:
                    run = 0
                hist = np.vstack([hist[1:], cmd[r]])
        received = ~miss
        if cfg.min_success_rate > 0:
            window = np.concatenate([self._received, received])
            rate = (np.convolve(window.astype(float), np.ones(100), "valid") / 100.0)[1:]
            low = np.flatnonzero(rate < cfg.min_success_rate)
            if len(low):
                events.append((int(low[0]), 1, "communication_constraints_violation",
                               f"control_command_success_rate {rate[low[0]]:.2f} < {cfg.min_success_rate}"))

        # finite differences of the commands, as the box computes them
        h = np.vstack([self._hist, cmd])
        v = np.diff(h, axis=0) / DT  # (n+2)
        a = np.diff(v, axis=0) / DT  # (n+1)
        j = np.diff(a, axis=0) / DT  # (n)
        v, a = v[2:], a[1:]
        tol = 1.0 + cfg.limit_tolerance

        def first(mask2d: np.ndarray, flag: str, what: str, values: np.ndarray, lo, hi, prio: int) -> None:
            if not mask2d.any():  # the common case, cheaply
                return
            rows = np.flatnonzero(mask2d.any(axis=1))
            if len(rows):
                r = int(rows[0])
                jnt = int(np.flatnonzero(mask2d[r])[0])
                lo_r = np.broadcast_to(lo, mask2d.shape)[r, jnt]
                hi_r = np.broadcast_to(hi, mask2d.shape)[r, jnt]
                events.append((r, prio, flag, f"{what} {values[r, jnt]:+.4f} at joint {jnt + 1}, "
                                              f"allowed [{lo_r:.4f}, {hi_r:.4f}]"))

        if self._first_command:
            dev = np.abs(cmd[0] - self.q_desired)  # the real box checks against q_d
            if np.any(dev > cfg.start_pose_tolerance_rad):
                jnt = int(np.argmax(dev))
                return self._abort(0, [(0, 2, "joint_position_motion_generator_start_pose_invalid",
                                        f"first command differs from the desired position q_d by {dev[jnt]:.5f} rad "
                                        f"at joint {jnt + 1} (tolerance {cfg.start_pose_tolerance_rad} rad)")], c0)
        cmd_out = (cmd < lim.q_min) | (cmd > lim.q_max)
        first(cmd_out, "joint_motion_generator_position_limits_violation", "commanded position (rad)", cmd,
              lim.q_min, lim.q_max, 3)
        meas = cmd + offsets
        # the measured position can leave the limits on its own only through an offset; a
        # command beyond them is rejected before the arm gets there
        first(((meas < lim.q_min) | (meas > lim.q_max)) & ~cmd_out.any(axis=1, keepdims=True),
              "joint_position_limits_violation", "measured position (rad)", meas, lim.q_min, lim.q_max, 4)
        vmax, amax, jmax = lim.dq_max * tol, lim.ddq_max * tol, lim.dddq_max * tol
        first(np.abs(v) > vmax, "joint_motion_generator_velocity_limits_violation", "commanded velocity (rad/s)",
              v, -vmax, vmax, 5)
        first(np.abs(a) > amax, "joint_motion_generator_velocity_discontinuity",
              "commanded acceleration (rad/s^2)", a, -amax, amax, 6)
        first(np.abs(j) > jmax, "joint_motion_generator_acceleration_discontinuity", "commanded jerk (rad/s^3)",
              j, -jmax, jmax, 7)

        def earliest(evs) -> int:
            stops = [r for r, p, k, _ in evs if p < 90]
            return min(stops) if stops else n

        e = earliest(events)
        # self-collision of the extrapolated command, on the rows before any earlier event
        if self.self_collision_enabled and e > 0:
            hz = cfg.self_collision_lookahead_s
            # the current (measured) position carried forward with the commanded velocity
            # and acceleration: where the arm is about to be
            q_ext = meas[:e] + v[:e] * hz + 0.5 * a[:e] * hz * hz
            row, dist, pair = self.self_collision.first_collision(q_ext)
            if row >= 0:
                na, nb = self.self_collision.last_pair_names
                m = cfg.self_collision_margin_m
                events.append((row, 8, "self_collision_avoidance_violation",
                               f"links {pair[0]} and {pair[1]} (8 = holder): Franka's volumes {na} and {nb} "
                               f"{(dist + 2 * m) * 1000:.2f} mm apart, closer than twice the {m * 1000:g} mm "
                               f"safety distance, {hz * 1000:g} ms ahead"))
                e = earliest(events)

        # external torques: contacts with the lab, injected forces, noise
        tau = np.zeros((n, 7))
        wrench = np.zeros((n, 6))
        defl = np.zeros((n, 7))  # the arm yields to contacts and forces: where it is minus meas
        if self.contact_enabled and self.contacts is not None and e > 0:  # contact_enabled: contacts exist
            t_c, w_c, _touches, d_c = self.contacts.scan(meas[:e], self.joint_stiffness)
            tau[:e] += t_c
            wrench[:e] += w_c
            defl[:e] += d_c
        if forces and e > 0:  # (with e = 0 no force row is before the first event)
            rb = self.base[:3, :3]
            frames = forward_kinematics(meas[:e], self.base)
            for start, end, link, force in forces:
                for r in range(start, min(end, e)):
                    fr = frames[r]
                    point = fr[link][:3, 3]
                    t_f = point_jacobian(fr, link, point).T @ force
                    tau[r] += t_f
                    defl[r] += t_f / self.joint_stiffness
                    wrench[r, :3] += rb.T @ force
                    wrench[r, 3:] += rb.T @ np.cross(point - fr[8][:3, 3], force)
        meas = meas + defl
        if cfg.torque_noise_nm > 0:
            tau += self.rng.normal(0.0, cfg.torque_noise_nm, size=(n, 7))
        if e > 0:
            accel = np.abs(a[:e]).max(axis=1) > 1e-3
            up_t = np.where(accel[:, None], self.behavior.upper_torque_acceleration, self.behavior.upper_torque_nominal)
            up_f = np.where(accel[:, None], self.behavior.upper_force_acceleration, self.behavior.upper_force_nominal)
            first(np.abs(tau[:e]) > up_t, "joint_reflex", "external torque (Nm)", tau[:e], -up_t, up_t, 9)
            first(np.abs(wrench[:e]) > up_f, "cartesian_reflex", "external wrench (N, Nm; x y z rx ry rz)",
                  wrench[:e], -up_f, up_f, 9)
            e = earliest(events)

        # the caller's stop condition, on the state after each committed cycle
        stop_row, stop_reason = -1, None
        if stop_condition is not None and e > 0:
            for r in range(e):
                st = ArmState((c0 + r) * DT, meas[r], v[r], cmd[r], tau[r], RobotMode.MOVE, NO_ERRORS,
                              NO_ERRORS, 1.0)
                reason = stop_condition(st)
                if reason:
                    stop_row, stop_reason = r, str(reason)
                    break
        ncommit = e if stop_row < 0 else stop_row + 1
        aborting = stop_row < 0 and e < n
        last = e if aborting else ncommit - 1  # the last row whose faults have acted

        # commit rows [0, ncommit)
        if last >= 0:
            self.offset = offsets[last].copy()  # an offset at the failing cycle happened too
        if ncommit > 0:
            self.deflection = defl[ncommit - 1].copy()
        if ncommit > 0:
            self._hist = h[ncommit:ncommit + 3]
            self.q_c = cmd[ncommit - 1].copy()
            self.dq = v[ncommit - 1].copy()
            self.ddq = a[ncommit - 1].copy()
            self.tau_ext = tau[ncommit - 1].copy()
            self._missing_run = _trailing_true(miss[:ncommit], self._missing_run)
            self._received = np.concatenate([self._received, received[:ncommit]])[-100:]
            self._first_command = False
            self._append_log(CycleLog(cycles[:ncommit] * DT, meas[:ncommit], v[:ncommit], cmd[:ncommit],
                                      tau[:ncommit], np.full(ncommit, int(RobotMode.MOVE), dtype=np.int8)))
            self.cycle = int(cycles[ncommit - 1])
        for f, r, end in touched:
            if r > last:
                continue  # not reached: still due
            k = f.spec.kind
            if k == "joint_offset":
                self._fire(f, c0 + r, f"joint {f.spec.joint} offset {f.spec.offset_rad:+.4f} rad")
            elif k in ("lost_commands", "external_force"):
                if not f.started:
                    f.started = True
                    what = (f"{f.spec.cycles} commands lost" if k == "lost_commands" else
                            f"{list(f.spec.force_n)} N on link {f.spec.link} for {f.spec.duration_s:g} s")
                    self._fire(f, c0 + r, what)
                    f.done = False  # until its last cycle has passed, or the motion ends
                if end <= last + 1:
                    f.done = True
            elif k == "reflex":
                self._fire(f, c0 + r, f"{f.spec.reflex} injected")
            elif k == "user_stop":
                self._fire(f, c0 + r, f"user stop pressed for {f.spec.duration_s:g} s")
                self._user_stop_until = max(self._user_stop_until, c0 + r + int(round(f.spec.duration_s / DT)))
        if stop_row >= 0:
            self._end_motion()
            n_brake = self._brake(RobotMode.MOVE)
            self.mode = RobotMode.IDLE
            self.log(f"Idle: motion {self.motion_index} stopped by the stop condition ({stop_reason}); "
                     f"braked in {n_brake} cycles")
            self._settle_user_stop()
            return MotionOutcome("stopped", ncommit, stop_reason=stop_reason, tail=self._tail)
        stops = sorted((r, p, k, d) for r, p, k, d in events if p < 90 and r == e)
        if not stops:
            return None
        return self._abort(e, stops, c0)

    def _abort(self, e: int, stops: list, c0: int) -> MotionOutcome:
        """End the motion at chunk row ``e`` (absolute cycle c0 + e) for the events ``stops``."""
        # the command of row e is not executed
        names = sorted({k for _, _, k, _ in stops if k != "user_stop"}, key=lambda x: ERROR_INDEX[x])
        detail = "; ".join(f"{k}: {d}" for _, _, k, d in stops)
        t_fail = (c0 + e) * DT
        self._end_motion()
        if any(k == "user_stop" for _, _, k, _ in stops) and not names:
            nb = self._brake(RobotMode.USER_STOPPED)
            self.mode = RobotMode.USER_STOPPED
            self.log(f"UserStopped: motion {self.motion_index} aborted by the user stop; braked in {nb} cycles")
            self._user_stop_pending = True
            self._settle_user_stop()
            return MotionOutcome("user_stopped", e, cycle=c0 + e - self._motion_start - 1, time_s=t_fail,
                                 detail=detail, tail=self._tail)
        flags = ErrorFlags.of(names)
        self.errors = flags
        self.last_motion_errors = flags
        self.mode = RobotMode.REFLEX
        self.log(f"Reflex: motion {self.motion_index} aborted at cycle {c0 + e - self._motion_start - 1} "
                 f"{flags}: {detail}")
        nb = self._brake(RobotMode.REFLEX)
        self.log(f"Reflex: braked to rest in {nb} cycles ({nb * DT:.3f} s)")
        self._settle_user_stop()
        return MotionOutcome("aborted", e, flags, c0 + e - self._motion_start - 1, t_fail, detail, tail=self._tail)

    def _end_motion(self) -> None:
        """The motion's control loop ends: a command loss or force under way ends with it."""
        for f in self.faults:
            if f.started and not f.done:
                f.done = True
        self.phases.append(("motion", self._motion_start + 1, self.cycle, self.motion_index))


def _trailing_true(mask: np.ndarray, carry: int) -> int:
    """Length of the run of True at the end of mask (plus ``carry`` if mask is all True)."""
    if len(mask) == 0:
        return carry
    if mask.all():
        return carry + len(mask)
    return int(len(mask) - 1 - np.flatnonzero(~mask)[-1])

