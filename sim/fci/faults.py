"""The FCI server's side channel (UDP on loopback, one JSON object per datagram): faults
injected into the box, and the status it reports, with the tick timing and missing-command
counters kept for it."""

from __future__ import annotations

import dataclasses
import json
from typing import TYPE_CHECKING, Any

from drivers.config import ConfigError, FaultConfig, scenario_from_dict
from sim.box import DT
from sim.fci.common import LATE_RESTART_S, _is_loopback

if TYPE_CHECKING:  # the type checker sees the server's other parts (sim.fci.interface)
    from sim.fci.interface import ServerParts
else:
    ServerParts = object


class _SideChannel(ServerParts):
    """The fault side channel and the status of ``FciServer``.

    A part of ``FciServer`` (``sim.fci.server``), not used alone: it works on the server's
    attributes, set in ``FciServer.__init__``.
    """

    # ------------------------------------------------------------------ fault side channel
    def _read_fault(self) -> None:
        assert self._fault is not None
        while True:
            try:
                data, addr = self._fault.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.warn(f"fault port receive: {exc}")
                return
            if not _is_loopback(addr[0]):
                self.warn(f"fault datagram from non-loopback {addr[0]} ignored")
                continue
            reply = self.handle_fault_message(data)
            try:
                self._fault.sendto(json.dumps(reply).encode(), addr)
            except OSError as exc:
                self.warn(f"cannot answer the fault datagram from {addr}: {exc}")

    def _count_tick(self, due: float, start: float) -> None:
        """Count one tick for status(): ``due`` is when it was due on the 1 ms schedule,
        ``start`` when it started (time.monotonic(), s). A motion tick is one that fed the box
        a cycle of a running motion (its ``_Motion.ticks`` moved)."""
        m = self.motion if self.motion is not None and self.motion.phase == "running" else self._timed_motion
        if m is not self._timed_motion:  # a new motion: add the previous one to the totals
            old, tot = self._timed_motion, self._missing_before
            if old is not None:
                tot["motions"] += 1
                tot["ticks"] += old.ticks
                tot["missing"] += old.missing
                tot["longest_run"] = max(tot["longest_run"], old.max_missing_run)
            self._timed_motion, self._timed_motion_ticks = m, 0
        in_motion = m is not None and m.ticks != self._timed_motion_ticks
        if m is not None:
            self._timed_motion_ticks = m.ticks
        late = start - due
        sent_late = self._state_time - due if self._state_time >= start else None  # None: no state sent
        for scope in ("all", "motion") if in_motion else ("all",):
            c = self._timing[scope]
            c["ticks"] += 1
            if late > LATE_RESTART_S:
                c["late_ticks"] += 1
            c["max_late_s"] = max(c["max_late_s"], late)
            if sent_late is not None:
                if sent_late > DT:
                    c["overdue_ticks"] += 1
                c["max_sent_late_s"] = max(c["max_sent_late_s"], sent_late)

    def status(self) -> dict:
        """The box's state for the side channel: time (s), cycle, mode, errors, motion index,
        joint positions (rad), whether a client is connected and a motion running; and the
        server's timing since it started:

        * ``timing``: over all ticks (``all``) and over the ticks of running motions
          (``motion``): ``ticks``; ``late_ticks``, ticks that started more than
          ``late_after_ms`` (LATE_RESTART_S, 0.25 ms) after their due time on the 1 ms schedule
          (each restarted the schedule), and ``max_late_ms``, the largest start lateness;
          ``max_sent_late_ms``, the largest time from a tick's due time to sending its state
          datagram (this includes the tick's wait for the client's command, up to
          ``command_window_s`` after the previous state, and its computation, a few hundred
          microseconds), and ``overdue_ticks``, ticks whose state left more than 1 ms after
          their due time, i.e. after the next tick was due.
        * ``commands``: over all motions so far (the running one included): ``motions``,
          ``ticks`` (motion ticks), ``missing`` commands (ticks without a fresh command, which
          the box bridged) and ``longest_missing_run`` (most consecutive missing ones).
        """
        st = self.box.state()
        tot, m = self._missing_before, self._timed_motion
        timing: dict[str, Any] = {"late_after_ms": LATE_RESTART_S * 1e3}
        for scope, c in self._timing.items():
            timing[scope] = {"ticks": c["ticks"], "late_ticks": c["late_ticks"], "max_late_ms": c["max_late_s"] * 1e3,
                             "overdue_ticks": c["overdue_ticks"], "max_sent_late_ms": c["max_sent_late_s"] * 1e3}
        commands = {"motions": tot["motions"] + (m is not None), "ticks": tot["ticks"] + (m.ticks if m else 0),
                    "missing": tot["missing"] + (m.missing if m else 0),
                    "longest_missing_run": max(tot["longest_run"], m.max_missing_run if m else 0)}
        return {"time_s": st.time_s, "cycle": self.box.cycle, "mode": st.robot_mode.name,
                "errors": list(st.current_errors.names), "last_motion_errors": list(st.last_motion_errors.names),
                "motion_index": self.box.motion_index, "moving": self.motion is not None,
                "q": [float(v) for v in st.q],
                "client": self.session.name if self.session is not None else None,
                "timing": timing, "commands": commands}

    def handle_fault_message(self, data: bytes) -> dict:
        """Decode one side-channel datagram and act on it; returns the JSON-able answer."""
        try:
            msg = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.warn(f"fault port: not JSON: {exc}")
            return {"ok": False, "error": f"not a JSON object: {exc}"}
        if not isinstance(msg, dict):
            return {"ok": False, "error": f"expected a JSON object, got {type(msg).__name__}"}
        if msg.get("cmd") == "status":
            return {"ok": True, "status": self.status()}
        if "cmd" in msg:
            return {"ok": False, "error": f"unknown cmd {msg['cmd']!r}; allowed: status (or send a fault object)"}
        spec = dict(msg)
        if spec.get("motion") in ("next", "current"):
            running = self.motion is not None and self.motion.phase == "running"
            if spec["motion"] == "current":
                if not running:
                    return {"ok": False, "error": "motion = 'current' but no motion is running"}
                spec["motion"] = self.box.motion_index
            else:
                spec["motion"] = self.box.motion_index + 1
        try:
            fault = scenario_from_dict({"faults": [spec]}, source="fault").faults[0]
        except ConfigError as exc:
            self.warn(f"fault port: invalid fault {spec}: {'; '.join(exc.problems)}")
            return {"ok": False, "error": "; ".join(exc.problems)}
        self.box.inject(fault)
        desc = {k: v for k, v in dataclasses.asdict(fault).items() if v != getattr(FaultConfig(), k)}
        self.info(f"fault injected via the side channel: {desc}")
        return {"ok": True, "fault": dataclasses.asdict(fault), "status": self.status()}
