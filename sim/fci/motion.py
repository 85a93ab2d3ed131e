"""The FCI server's 1 kHz tick: advance the box one cycle, feeding it the client's command
during a motion (its phases, the wait for the first command, missing commands), and end the
motion with its final Move status."""

from __future__ import annotations

import logging
import select
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional

import numpy as np

from drivers.base import RobotMode
from drivers.errors import CommandRejected
from sim import fci_protocol as fp
from sim.box import DT, MotionOutcome
from sim.fci.common import LOG

if TYPE_CHECKING:  # the type checker sees the server's other parts (sim.fci.interface)
    from sim.fci.interface import ServerParts
else:
    ServerParts = object


@dataclass
class _Motion:
    command_id: int  # the Move request's id, for its final response
    generator: fp.MoveMotionGeneratorMode
    # "pending": MotionStarted sent, the state still shows the old modes (until the next tick);
    # "waiting": the state shows the motion, the box waits for the client's first command;
    # "running": the box is in Move and takes one command per tick
    phase: str = "pending"
    wait_ticks: int = 0
    ticks: int = 0
    missing: int = 0
    max_missing_run: int = 0
    run: int = 0
    answer_delays: list = field(default_factory=list)  # s from sending a state to its command's arrival


_OUTCOME_STATUS = {
    "finished": fp.MoveStatus.SUCCESS,
    "aborted": fp.MoveStatus.REFLEX_ABORTED,
    "user_stopped": fp.MoveStatus.EMERGENCY_ABORTED,
    "stopped": fp.MoveStatus.PREEMPTED,
}


class _MotionTicks(ServerParts):
    """The tick and the motions of ``FciServer``.

    A part of ``FciServer`` (``sim.fci.server``), not used alone: it works on the server's
    attributes, set in ``FciServer.__init__``.
    """

    # ------------------------------------------------------------------ the 1 kHz tick
    def _tick(self) -> None:
        """Advance the box one cycle (feeding it the client's command during a motion) and
        send the state."""
        m = self.motion
        cmd = self._await_command() if m is not None and m.phase != "pending" else None
        if m is not None and m.phase == "running":
            self._motion_tick(m, cmd)
        elif m is not None and m.phase == "waiting":
            if cmd is not None:
                if self._start_motion(m):
                    self._motion_tick(m, cmd)
            else:
                self.box.idle(DT)
                m.wait_ticks += 1
                if m.wait_ticks > self.box.cfg.bridge_cycles:
                    self.warn(f"no command {m.wait_ticks} ticks after the motion showed: the box starts it "
                              "without one (missing commands from here on)")
                    self._start_motion(m)
        else:
            self.box.idle(DT)
            if m is not None:  # pending: from this state on the client sees the motion
                m.phase = "waiting"
                self._latest_cmd = None
        self._relay_box_events()
        self._send_state()
        if self._ended is not None:  # after the state: the summary's statistics take milliseconds
            self._report_motion(*self._ended)
            self._ended = None

    def _tick_failed(self, exc: Exception) -> None:
        """An exception inside a tick (a bug): log it, end a motion safely, keep serving."""
        LOG.exception("[box t=%10.3f s] internal error in a tick: %s", self.box.time_s, exc)
        m = self.motion
        if m is not None:
            if m.phase == "running" and self.box.mode == RobotMode.MOVE:
                try:
                    self.box.stop_motion("internal error")
                except Exception:  # noqa: BLE001
                    LOG.exception("[box t=%10.3f s] braking failed too", self.box.time_s)
            self.motion = None
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, fp.MoveStatus.ABORTED))
        if self.box.cycle == self._last_state_id:
            try:
                self.box.idle(DT)  # keep the clock moving, so the stream goes on
            except Exception:  # noqa: BLE001
                pass
        try:
            self._send_state_if_new()
        except Exception:  # noqa: BLE001
            LOG.exception("[box t=%10.3f s] cannot build the state", self.box.time_s)

    def _await_command(self) -> Optional[fp.RobotCommand]:
        """The command answering the latest state, waiting for it until ``command_window_s``
        after that state was sent; None if it has not come by then."""
        while True:
            if self._udp is not None:
                self._read_udp()  # also a command that came while this (late) tick was waiting
            cmd = self._take_fresh_command()
            left = self._state_time + self.command_window_s - time.monotonic()
            if cmd is not None or left <= 0 or self._udp is None:
                return cmd
            try:
                select.select([self._udp], [], [], left)
            except InterruptedError:
                pass

    def _start_motion(self, m: _Motion) -> bool:
        """Put the box in Move (at the client's first command); False if it refuses."""
        try:
            self.box.start_motion()
        except CommandRejected as exc:
            self.warn(f"motion could not start after MotionStarted: {exc}")
            self.motion = None
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, fp.MoveStatus.ABORTED))
            return False
        m.phase = "running"
        return True

    def _take_fresh_command(self) -> Optional[fp.RobotCommand]:
        c = self._latest_cmd
        if c is None:
            return None
        if self._last_state_id - self.max_command_lag <= c.message_id <= self._last_state_id \
                and c.message_id > self._last_used_cmd_id:
            self._last_used_cmd_id = c.message_id
            return c
        return None

    def _motion_tick(self, m: _Motion, cmd: Optional[fp.RobotCommand]) -> None:
        box = self.box
        if cmd is not None:
            values = cmd.q_c if m.generator == fp.MoveMotionGeneratorMode.JOINT_POSITION else cmd.dq_c
            if not np.all(np.isfinite(values)):
                self.warn(f"non-finite command for state {cmd.message_id} counted as missing: {values.tolist()}")
                cmd = None
        missing = cmd is None
        if cmd is None:
            if LOG.isEnabledFor(logging.DEBUG):
                lc = self._latest_cmd
                self._log(logging.DEBUG, f"cycle {box.cycle + 1}: no command for state {self._last_state_id} "
                                         f"(latest command answers state {lc.message_id if lc else None})")
            row = box.q_c.copy()  # ignored: the box extrapolates a missing cycle
            m.missing += 1
            m.run += 1
            m.max_missing_run = max(m.max_missing_run, m.run)
        else:
            m.run = 0
            row = (cmd.q_c.copy() if m.generator == fp.MoveMotionGeneratorMode.JOINT_POSITION
                   else box.q_c + cmd.dq_c * DT)
        m.ticks += 1
        finished = cmd is not None and cmd.motion_generation_finished
        out = box.stream(row[None, :], missing=np.array([missing]), finished=finished)
        if out.status == "running":
            return
        self._end_motion(out)

    def _end_motion(self, out: MotionOutcome) -> None:
        m = self.motion
        assert m is not None
        status = _OUTCOME_STATUS.get(out.status, fp.MoveStatus.ABORTED)
        self._ended = (m, out, status, self.box.motion_index)  # logged once this tick's state is out
        self._send_move_final(out, status)
        if self._lab is not None:
            self._lab.set_joint_positions(self.box.q)

    def _report_motion(self, m: _Motion, out: MotionOutcome, status: fp.MoveStatus, index: int) -> None:
        """The log line of an ended motion: its ticks, missing commands and the client's
        answer times."""
        d = np.array(m.answer_delays) * 1e3
        answers = (f"; client answered in median {np.median(d):.2f} ms, p99 {np.percentile(d, 99):.2f} ms, "
                   f"max {d.max():.2f} ms" if len(d) else "")
        self.info(f"motion {index} ended {out.status} -> Move status {status.name}: "
                  f"{m.ticks} ticks, {m.missing} missing commands (longest run {m.max_missing_run}){answers}"
                  + (f"; {out.detail}" if out.detail else ""))

    def _send_move_final(self, out: MotionOutcome, status: fp.MoveStatus) -> None:
        m = self.motion
        self.motion = None
        if m is not None:
            self._send_tcp(fp.pack_response(fp.Command.MOVE, m.command_id, status))
