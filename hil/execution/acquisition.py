"""Execute a planned acquisition through the arm driver, with a journal that survives kills.

At every reached way-point the arm stops and an exposure is recorded. When the box raises a
reflex on the way to way-point j: automatic error recovery, a planned move to the homing
configuration (``robot.home_deg``), an exposure there flagged not for use, and j recorded as
failed; the run then plans from homing to the next scheduled way-point, where the original
plan resumes (the paper's recovery).

Journal records (``journal.jsonl`` in the run directory, one JSON object per line):

- ``start``: scenario name, env_id, request_id, plan file, resumed (bool), box time.
- ``exposure``: ``waypoint`` (index into the plan's way-points, -1 for homing), ``homing``
  (bool), ``use`` (false for homing exposures), ``time_s`` (box time), ``q_cmd`` (planned
  joint configuration, rad), ``q_meas`` (measured, rad), ``sensor_pose`` (4x4 lab-frame pose
  of the sample centre from the measured joints), ``direction`` (view direction, sample frame).
  With a detector also ``exposure`` (0-based image number), ``image`` (TIFF name relative to
  the run directory), ``reported_pose`` (4x4 lab-from-cylinder told to the detector) and, from
  a simulator only, ``sim_true_pose`` (where the holder truly was).
- ``calibration``: ``exposure``, ``ok``, ``reason``, ``pose`` (calibrated 4x4 lab-from-cylinder),
  ``rms_px``, ``detected``, ``rejected``, ``matched``, ``times_ms`` (``hil.imaging.calibration``).
- ``reflex``: ``waypoint`` being approached, ``errors`` (flag names), ``time_s``, ``detail``.
- ``recovery``: ``q_after`` (rad), ``time_s``.
- ``failed``: ``waypoint`` not imaged because of a reflex (or no path back into the plan).
- ``fault``: a scheduled fault of a simulated box fired: ``index`` (in ``[[faults]]``), ``kind``,
  ``due_s`` and ``fired_s`` (box time), ``detail``, ``motions``. A resumed run hands these back
  to the box (``ArmDriver.restore_faults``), so no fault fires twice.
- ``user_stop`` / ``user_stop_released``: the user stop held the arm (``waypoint``, ``time_s``).
- ``done``: counts; a run with ``done`` is complete.

Each way-point gets exactly one ``exposure`` (with use=true) or one ``failed`` record, even
across kills and ``--resume``: a way-point already recorded is never visited again.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import tomli_w

from drivers.base import ArmDriver, FaultProgress, FiredFault, RobotMode
from drivers.config import Scenario
from drivers.detector import Exposure
from drivers.errors import ArmError, DetectorError, MotionAborted, RecoveryFailed, UserStopped
from drivers.robot_model import home_rad, limits_for
from hil.common.atomic import atomic_write_text
from hil.planning.ik import kinematics_for
from hil.common.journal import Journal, read_journal
from hil.planning.plan_store import Plan
from hil.common.progress import Progress
from hil.imaging.projections import write_projection
from hil.planning.scene import PlanningScene, scene_for
from hil.planning.segments import plan_segment
from hil.planning.timing import time_path

Log = Callable[[str], None]


class RunError(Exception):
    """A run cannot go on as asked: ``exit_code`` 2 for bad input (resuming with another
    plan), 1 when the run itself ended (the monitor's abort policy after a stop)."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code


class MonitorStopped(Exception):
    """The collision monitor braked the arm; ``reason`` and ``decision`` say why."""

    def __init__(self, reason: str, decision):
        super().__init__(reason)
        self.reason, self.decision = reason, decision


class NoPath(Exception):
    """No collision-free path from where the arm is to where it must go."""


#: Monitor stops tolerated on the way to one target before the run gives up on it.
MAX_STOPS_PER_TARGET = 5


@dataclass(frozen=True)
class RunSummary:
    """Counts of a run: planned way-points, executed (imaged), failed, reflexes."""

    run_dir: Path
    planned: int
    executed: int
    failed: int
    reflexes: int
    complete: bool


def new_run_dir(scenario: Scenario) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(scenario.run.output_dir) / f"{scenario.name}-{stamp}"
    d, k = base, 1
    while d.exists():
        d = Path(f"{base}-{k}")
        k += 1
    d.mkdir(parents=True)
    return d


def write_scenario(scenario: Scenario, path: Path) -> None:
    """The effective scenario (after --set overrides) as TOML, so a resume uses the same.
    Written atomically (``hil.common.atomic``: never half a file, even on a full disk)."""
    atomic_write_text(path, tomli_w.dumps(_tomlable(dataclasses.asdict(scenario))))


def _tomlable(obj):
    if isinstance(obj, dict):
        return {k: _tomlable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_tomlable(v) for v in obj]
    return obj


def recorded_waypoints(records: list[dict]) -> set[int]:
    """Way-points that already have their exposure or failure record."""
    done = set()
    for r in records:
        if r["type"] == "exposure" and not r.get("homing") and r.get("use"):
            done.add(int(r["waypoint"]))
        elif r["type"] == "failed":
            done.add(int(r["waypoint"]))
    return done


class Acquisition:
    """Runs ``plan`` on ``arm``, journaling into ``run_dir``.

    Args:
        scenario, plan: the run's scenario and its plan.
        arm: any ArmDriver (sim or real: this class cannot tell).
        run_dir: the run directory (journal.jsonl is appended to).
        scene: the planning scene for live plans (recovery, resume); built if None.
    """

    def __init__(self, scenario: Scenario, plan: Plan, arm: ArmDriver, run_dir: Path, scene=None,
                 log: Log = print, progress: bool = True, guard=None, detector=None, pool=None):
        self.scenario, self.plan, self.arm, self.run_dir = scenario, plan, arm, Path(run_dir)
        self.scene = scene or scene_for(scenario)
        self.kin = kinematics_for(scenario)
        self.limits = limits_for(scenario.robot.model)
        self.home = home_rad(scenario)
        self.log, self.progress = log, progress
        self._live_seed = scenario.seed * 7919 + 17
        self.guard = guard  # a hil.execution.guard.MonitorGuard, or None: no collision monitor
        self.stops = 0
        self.detector = detector  # a drivers.detector.Detector, or None: no images
        self.pool = pool  # a hil.imaging.projections.CalibrationPool, or None: no calibration
        self._next_exposure = 0
        self._faults_journaled: set[int] = set()
        self._motions = 0  # motions the box has started, across resumed sessions
        self._last_path: Optional[np.ndarray] = None  # the path of the last motion started (rad)

    # -------------------------------------------------------------- motions
    def _move(self, journal: Journal, waypoint: int, path: np.ndarray) -> None:
        """Time ``path`` piece by piece and execute it, guarded by the monitor if there is one.
        Raises MotionAborted on a reflex and MonitorStopped when the monitor braked the arm."""
        traj = time_path(path, self.limits, self.scenario.speed_factor)
        self._last_path = np.asarray(path, dtype=float)  # the way back, should a reflex stop it
        self._await_release(journal, waypoint)
        try:
            if self.guard is None:
                self.arm.execute(traj)
                return
            res = self.arm.execute(traj, self.guard.condition(traj))
        finally:
            self._sync_faults(journal)
        if not res.completed:
            raise MonitorStopped(res.stop_reason or "stopped", self.guard.last_decision)

    # -------------------------------------------------------------- faults and the user stop
    def _sync_faults(self, journal: Journal) -> None:
        """Journal the simulated box's faults that fired since the last look (none on a real box)."""
        progress = self.arm.fault_progress()
        if progress is None:
            return
        self._motions = progress.motions
        for f in progress.fired:
            if f.index not in self._faults_journaled:
                journal.write("fault", index=f.index, kind=f.kind, due_s=f.due_s, fired_s=f.fired_s,
                              detail=f.detail, motions=progress.motions)
                self._faults_journaled.add(f.index)

    def _restore_faults(self, records: list[dict]) -> None:
        """On resume: the box's clock, motion count and fired faults go on from the journal."""
        fired = [FiredFault(int(r["index"]), str(r["kind"]), float(r["due_s"]), float(r["fired_s"]),
                            str(r.get("detail", ""))) for r in records if r["type"] == "fault"]
        times = [float(r["time_s"]) for r in records if isinstance(r.get("time_s"), (int, float))]
        motions = max((int(r["motions"]) for r in records if isinstance(r.get("motions"), int)), default=0)
        self._faults_journaled = {f.index for f in fired}
        self._motions = motions
        if fired or motions or times:
            self.arm.restore_faults(FaultProgress(max(times, default=0.0), motions, tuple(fired)))

    def _await_release(self, journal: Journal, waypoint: int) -> None:
        """If the user stop holds the arm, wait for its release (``run.user_stop_wait_s``);
        raises RunError (the run stops, resumable) when it is not released in time."""
        st = self.arm.read_state()
        if st.robot_mode != RobotMode.USER_STOPPED:
            return
        t0, limit = st.time_s, self.scenario.run.user_stop_wait_s
        journal.write("user_stop", waypoint=waypoint, time_s=t0, motions=self._motions)
        self.log(f"  user stop pressed on the way to way-point {waypoint}: waiting up to {limit:g} s for its release")
        while st.robot_mode == RobotMode.USER_STOPPED:
            if st.time_s - t0 >= limit:
                journal.write("aborted", reason=f"user stop not released within run.user_stop_wait_s = {limit:g} s")
                raise RunError(f"the user stop was not released within run.user_stop_wait_s = {limit:g} s; run "
                               f"stopped (everything so far is in the journal; hil run --resume continues)")
            self.arm.wait(min(0.1, max(limit - (st.time_s - t0), 1e-3)))
            st = self.arm.read_state()
        journal.write("user_stop_released", waypoint=waypoint, time_s=st.time_s, waited_s=st.time_s - t0)
        self._sync_faults(journal)

    def _move_to(self, journal: Journal, waypoint: int, target: np.ndarray,
                 path: Optional[np.ndarray] = None) -> None:
        """Bring the arm to ``target`` (along ``path`` if given, else a live plan), waiting
        out monitor stops as the config says. Raises NoPath, MotionAborted or RunError."""
        for _ in range(MAX_STOPS_PER_TARGET + 1):
            if path is None:
                path = self._live_path(self.arm.read_state().q, target, self.LIVE_TRIES)
                if path is None:
                    raise NoPath(f"no collision-free path to {'homing' if waypoint < 0 else waypoint}")
            try:
                self._move(journal, waypoint, path)
                return
            except MonitorStopped as stop:
                self._after_stop(journal, waypoint, stop)
                path = None  # resume from where the arm came to rest
            except UserStopped as stop:  # braked, no error: once released, go on to the same target
                self.log(f"  user stop on the way to way-point {waypoint}: {stop.detail}")
                self._await_release(journal, waypoint)
                if self.arm.read_state().current_errors:
                    raise
                path = None
        raise RunError(f"more than {MAX_STOPS_PER_TARGET} monitor stops on the way to way-point {waypoint}")

    def _after_stop(self, journal: Journal, waypoint: int, stop: MonitorStopped) -> None:
        """Journal a monitor stop, write what the monitor saw, wait for the workspace to
        clear (monitor.clear_wait_s), then return to resume, or raise RunError to abort.

        While waiting, a camera (or the monitor) that raises counts as not clear (fail closed);
        its exception is journaled as ``monitor_camera_error`` (waypoint, time_s, error: type
        and message), once per distinct error in a row, and the ``aborted`` record after
        monitor.max_wait_s carries the last one (``camera_error``) and how many reads failed
        (``camera_errors``)."""
        mc = self.scenario.monitor
        self.stops += 1
        st = self.arm.read_state()
        dec = stop.decision
        fields = dict(waypoint=waypoint, reason=stop.reason, time_s=st.time_s, q_rest=st.q)
        if dec is not None:
            fields.update(distance_m=dec.distance_m, link=dec.link, point=dec.point, seen_at_s=dec.time_s)
        # the clearance once at rest, as the monitor sees it now
        try:
            rest = self.guard.check(st, np.asarray(st.q)[None])
            fields["clearance_at_rest_m"] = rest.distance_m
        except Exception as exc:  # the camera that stopped us may still be down
            fields["clearance_at_rest_m"] = None
            fields["rest_check_error"] = f"{type(exc).__name__}: {exc}"
        rec = journal.write("monitor_stop", **fields)
        self.log(f"  monitor stop on the way to way-point {waypoint}: {stop.reason}")
        debug = Path(mc.debug_dir) if mc.debug_dir else self.run_dir / "monitor"
        if dec is not None:
            try:
                self.guard.monitor.write_debug(dec, debug, f"stop{self.stops:03d}")
            except Exception as exc:  # seeing what it saw must never hide the stop itself
                journal.write("monitor_debug_error", error=f"{type(exc).__name__}: {exc}")
        if mc.on_stop == "abort":
            journal.write("aborted", reason=f"monitor stop ({rec['reason']}); monitor.on_stop = abort")
            raise RunError(f"monitor stop ({stop.reason}); monitor.on_stop = 'abort' ends the run "
                           f"(everything so far is in the journal; hil run --resume continues)")
        t0 = st.time_s
        clear_since = None
        last_error, repeated, n_errors = None, None, 0
        while True:
            self.arm.wait(self.guard.period_s)
            now = self.arm.read_state()
            try:
                frames = [c.read() for c in self.guard.cameras]
                clear = self.guard.monitor.workspace_clear(frames, now.q, now.time_s)
                repeated = None
            except Exception as exc:
                clear = False  # fail closed: no picture, no resume
                last_error, n_errors = f"{type(exc).__name__}: {exc}", n_errors + 1
                if last_error != repeated:  # journal it once, not at every period
                    journal.write("monitor_camera_error", waypoint=waypoint, time_s=now.time_s, error=last_error)
                    self.log(f"  monitor: cannot see the workspace while waiting ({last_error})")
                    repeated = last_error
            if clear:
                clear_since = now.time_s if clear_since is None else clear_since
                if now.time_s - clear_since >= mc.clear_wait_s:
                    journal.write("monitor_clear", waypoint=waypoint, time_s=now.time_s,
                                  waited_s=now.time_s - t0)
                    return
            else:
                clear_since = None
            if now.time_s - t0 > mc.max_wait_s:
                seen = {} if last_error is None else {"camera_error": last_error, "camera_errors": n_errors}
                journal.write("aborted", reason=f"workspace not clear after monitor.max_wait_s = {mc.max_wait_s} s",
                              **seen)
                why = "" if last_error is None else (f" ({n_errors} camera read(s) failed, the last with "
                                                     f"{last_error})")
                raise RunError(f"the workspace did not clear within monitor.max_wait_s = {mc.max_wait_s} s{why}; "
                               f"run stopped (hil run --resume continues)")

    def _live_path(self, q0: np.ndarray, q1: np.ndarray, tries: int = 1, scene=None) -> Optional[np.ndarray]:
        """A planned path q0 -> q1 (rad) in ``scene`` (default: the run's), or None. With
        ``tries`` > 1, a failed query is repeated with a new seed and twice the RRTConnect
        budget (iterations and wall-clock safety net) each time."""
        planning = self.scenario.planning
        for k in range(tries):
            self._live_seed += 1
            sp = plan_segment(self.scene if scene is None else scene, q0, q1,
                              dataclasses.replace(planning, rrt_time_s=planning.rrt_time_s * 2 ** k,
                                                  rrt_iterations=planning.rrt_iterations * 2 ** k), self._live_seed)
            if sp is not None:
                return sp.waypoints
        return None

    #: Tries (each with twice the RRTConnect budget of the one before) for a path planned
    #: during the run (to the next way-point after a stop, home after a reflex): skipping a
    #: way-point or stopping the run is the last resort.
    LIVE_TRIES = 3

    def _home_path(self, q_now: np.ndarray, q_stop: np.ndarray) -> np.ndarray:
        """The path home after a reflex's recovery, from ``q_now`` (rad).

        Planned first against the box's own model as well (``planning.box_model_check``: the
        model whose reflex just stopped the arm, so the way home does not trip it again), then
        in the run's scene alone. The recovery moves the arm a little (at most a centiradian
        per joint in the simulation; the real box's motion is undocumented), which can end
        inside the planner's padding, where no plan may start. Then the arm first goes straight
        to where the reflex stopped it (``q_stop``) or to the nearest pose of the stopped motion
        from which a plan may start, if that line is clear of every physical object and of
        itself on the exact geometry without padding, and plans home from there.
        Raises NoPath when nothing works (the run stops: fail closed)."""
        # the retreat's leg: clear of every physical object and of itself, no padding (the beam
        # box is not a physical object: a link may cross it on the way out); in the pass against
        # the box's model also clear of that model at the box's own safety distance
        bare = self._scene_with(beam=False, link_padding_m=0.0, self_collision_padding_m=0.0, box_model_check=False)
        bare_box = self._scene_with(beam=False, link_padding_m=0.0, self_collision_padding_m=0.0,
                                    box_model_check=True,
                                    box_model_distance_m=self.scenario.box.self_collision_margin_m)
        step = self.scenario.planning.verify_step_rad
        back = self._way_back(q_stop)
        for scene, leg in ((self._scene_with(box_model_check=True), bare_box), (self.scene, bare)):
            if scene.is_valid(q_now):
                path = self._live_path(q_now, self.home, self.LIVE_TRIES, scene)
                if path is not None:
                    return path
            # else straight to the stop pose or, nearest first, a pose of the stopped motion
            # (the first one valid in this scene with a clear leg: the effort stays bounded)
            for q in back:
                if scene.is_valid(q) and leg.segment_valid(q_now, q, step):
                    path = self._live_path(q, self.home, self.LIVE_TRIES, scene)
                    if path is not None:
                        return np.vstack([q_now, path])
                    break
        raise NoPath("no collision-free path to homing")

    #: Largest distance (rad, joint space) of the stop pose from the stopped motion for the
    #: retreat to join it: the box brakes each joint on its own, so the arm may leave the line.
    WAY_BACK_RAD = 0.05

    def _way_back(self, q_stop: np.ndarray) -> list:
        """``q_stop`` (rad), then the way-points of the motion the reflex stopped, backwards
        from the segment the arm was on to where the motion started (the arm came that way:
        every piece of it was verified): the poses a retreat may pass, in order. Only
        ``q_stop`` when the arm is farther than ``WAY_BACK_RAD`` from that motion."""
        path = self._last_path
        out = [np.asarray(q_stop, dtype=float)]
        if path is None or len(path) < 2:
            return out
        # the segment the arm was on: the one nearest to q_stop
        a, b = path[:-1], path[1:]
        d = b - a
        t = np.clip(((q_stop - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-18), 0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(a + t[:, None] * d - q_stop, axis=1)))
        if np.linalg.norm(a[k] + t[k] * d[k] - q_stop) > self.WAY_BACK_RAD:  # not on that motion
            return out
        return out + [path[i] for i in range(k, -1, -1)]

    def _scene_with(self, beam: bool = True, **planning):
        """The run's planning scene with these ``planning`` settings, and without the beam box
        for ``beam=False`` (built once each)."""
        cache = self.__dict__.setdefault("_scenes", {})
        key = (beam, *sorted(planning.items()))
        if key not in cache:
            pl = dataclasses.replace(self.scenario.planning, **planning)
            sc = self.scenario
            cache[key] = PlanningScene(pl, sc.lab, sc.robot, sc.payload, self.scene.variant,
                                       self.scene.extra_boxes, beam=beam)
        return cache[key]

    def _expose(self, journal: Journal, waypoint: int, homing: bool) -> None:
        exposure_s = self.scenario.run.exposure_s
        self.arm.wait(exposure_s)
        self._sync_faults(journal)
        fields = self.exposure_fields(waypoint, homing)
        st = self.arm.read_state()
        if self.detector is not None:
            index = self._next_exposure
            reported = self.kin.cylinder_pose(st.q)
            try:
                exp = self.detector.expose(st.time_s, reported, exposure_s, index=index)
            except DetectorError as exc:
                self._detector_failed(journal, waypoint, homing, index, st.time_s, exc)
                return
            self.record_exposure(journal, fields, exp)
            return
        journal.write("exposure", **fields)

    def exposure_fields(self, waypoint: int, homing: bool) -> dict:
        """The journal fields of an exposure taken now at ``waypoint`` (-1 with ``homing``):
        the arm's measured and commanded joints, the sensors' sample pose, the direction."""
        st = self.arm.read_state()
        q_cmd = self.home if homing else self.plan.q[waypoint]
        return dict(waypoint=waypoint, homing=homing, use=not homing, time_s=st.time_s,
                    q_cmd=q_cmd, q_meas=st.q, sensor_pose=self.kin.sample_pose(st.q),
                    direction=(self.plan.directions[waypoint] if waypoint >= 0 else [np.nan] * 3),
                    motions=self._motions)

    def record_exposure(self, journal: Journal, fields: dict, exp: Exposure) -> dict:
        """Write ``exp``'s image (projections/) and journal it with ``fields``
        (``exposure_fields``), numbered ``exp.index``; hand it to the calibration pool.
        Returns the journal record."""
        index, reported = exp.index, exp.reported_pose
        name = write_projection(self.run_dir, index, exp.image, dict(
            exposure=index, waypoint=fields["waypoint"], homing=fields["homing"], time_s=exp.time_s,
            binning=exp.binning, exposure_s=exp.exposure_s, reported_pose=reported))
        self._next_exposure = index + 1
        fields = dict(fields, exposure=index, image=name, reported_pose=reported)
        if "true_pose" in exp.metadata:  # simulation only: the truth, to judge the calibration
            fields["sim_true_pose"] = exp.metadata["true_pose"]
        rec = journal.write("exposure", **fields)
        if self.pool is not None:
            self.pool.submit(index, name, reported)
            self._journal_calibrations(journal)
        return rec

    def _detector_failed(self, journal: Journal, waypoint: int, homing: bool, index: int, time_s: float,
                         exc: DetectorError) -> None:
        """A failed exposure: journaled, then the run stops (resumable: the way-point is not
        done, so a resumed run exposes it again) or goes on with the way-point failed, as
        ``run.on_detector_error`` says."""
        policy = self.scenario.run.on_detector_error
        journal.write("detector_error", waypoint=waypoint, homing=homing, exposure=index, time_s=time_s,
                      error=str(exc), policy=policy, motions=self._motions)
        where = "the homing pose" if homing else f"way-point {waypoint}"
        self.log(f"  detector error at {where}: {exc}")
        if policy == "stop":
            raise RunError(f"{exc} (at {where}); run.on_detector_error = stop: the run stops here, "
                           f"hil run --resume continues" + ("" if homing else f" and exposes way-point {waypoint} again"))
        if not homing:
            journal.write("failed", waypoint=waypoint, reason=f"detector: {exc}", motions=self._motions)

    def _journal_calibrations(self, journal: Journal, wait: bool = False) -> int:
        """Journal the calibrations the pool has finished; returns how many."""
        done = self.pool.finished(wait=wait)
        for index, res in done:
            journal.write("calibration", exposure=index, **res)
        return len(done)

    def _journal_reflex(self, journal: Journal, waypoint: int, exc: MotionAborted) -> None:
        journal.write("reflex", waypoint=waypoint, errors=list(exc.errors.names), time_s=exc.time_s,
                      detail=exc.detail, motions=self._motions)
        self.log(f"  reflex on the way to way-point {waypoint}: {exc.errors} ({exc.detail})")

    def _return_home(self, journal: Journal, waypoint: int) -> None:
        """After a reflex on the way to ``waypoint``: recover, move to homing, expose there (not
        for use) and record ``waypoint`` as failed."""
        for _attempt in range(3):
            self._await_release(journal, waypoint)
            q_stop = self.arm.read_state().q  # where the reflex stopped the arm, before the recovery moves it
            try:
                self.arm.automatic_error_recovery()
            except RecoveryFailed:
                # the user stop pressed during the recovery holds the arm: wait, then go on
                self._sync_faults(journal)
                if self.arm.read_state().robot_mode != RobotMode.USER_STOPPED:
                    raise
                self._await_release(journal, waypoint)
                if self.arm.read_state().current_errors:
                    self.arm.automatic_error_recovery()
            self._sync_faults(journal)
            st = self.arm.read_state()
            journal.write("recovery", q_after=st.q, time_s=st.time_s, motions=self._motions)
            try:
                if not np.allclose(st.q, self.home, atol=1e-5):
                    self._move_to(journal, -1, self.home, path=self._home_path(st.q, q_stop))
            except NoPath:
                raise ArmError(f"no collision-free path from the recovered pose {np.round(st.q, 4).tolist()} "
                               f"to homing; stopping the run") from None
            except MotionAborted as again:
                self._journal_reflex(journal, -1, again)
                continue
            self._expose(journal, -1, homing=True)
            journal.write("failed", waypoint=waypoint, reason="reflex", motions=self._motions)
            return
        raise ArmError("three reflexes in a row on the way to homing; stopping the run")

    # -------------------------------------------------------------- the run
    def run(self, resume: bool = False) -> RunSummary:
        journal_path = self.run_dir / "journal.jsonl"
        records = read_journal(journal_path)
        plan = self.plan
        for r in records:
            if r["type"] == "start" and (r.get("env_id"), r.get("request_id")) != (plan.env_id, plan.request_id):
                raise RunError(f"{journal_path} belongs to another plan (env {str(r.get('env_id'))[:12]}, request "
                               f"{str(r.get('request_id'))[:12]}); it cannot be resumed with this one", exit_code=2)
        done = recorded_waypoints(records)
        order = [int(i) for i in plan.order]
        reflexes = sum(1 for r in records if r["type"] == "reflex")
        # a reflex whose recovery a kill interrupted: its way-point is failed once the arm is home
        interrupted = list(dict.fromkeys(int(r["waypoint"]) for r in records if r["type"] == "reflex"
                                         and int(r["waypoint"]) >= 0 and int(r["waypoint"]) not in done))
        todo = [k for k, i in enumerate(order) if i not in done and i not in interrupted]
        exposures = [r for r in records if r["type"] == "exposure" and "exposure" in r]
        self._next_exposure = 1 + max((int(r["exposure"]) for r in exposures), default=-1)
        if records:
            self._restore_faults(records)
        with Journal(journal_path) as journal:
            journal.write("start", scenario=self.scenario.name, env_id=plan.env_id, request_id=plan.request_id,
                          resumed=resume, remaining=len(todo), time_s=self.arm.read_state().time_s,
                          motions=self._motions)
            if self.pool is not None:  # exposures a killed run did not calibrate
                calibrated = {int(r["exposure"]) for r in records if r["type"] == "calibration"}
                for r in exposures:
                    if int(r["exposure"]) not in calibrated and (self.run_dir / r["image"]).exists():
                        self.pool.submit(int(r["exposure"]), r["image"], np.asarray(r["reported_pose"]))
            for wp in interrupted:
                self.log(f"  way-point {wp}: the recovery from its reflex was interrupted; finishing it (homing)")
                self._return_home(journal, wp)
            on_plan = False  # is the arm where the plan's next piece starts?
            prev_k = None
            with Progress("run", len(todo), self.progress) as bar:
                for k in todo:
                    wp = order[k]
                    piece = plan.pieces[k]
                    q_now = self.arm.read_state().q
                    # (1e-5 rad: the FCI state carries float32 joint positions)
                    if ((on_plan and prev_k == k - 1) or k == 0) and np.allclose(q_now, piece.waypoints[0], atol=1e-5):
                        path = piece.waypoints
                    else:  # after a recovery, on resume, or off the plan's pose: plan into the original plan
                        path = None
                    try:
                        self._move_to(journal, wp, plan.q[wp], path)
                    except NoPath:
                        journal.write("failed", waypoint=wp, reason="no path from the current pose")
                        self.log(f"  way-point {wp}: no path from the current pose; skipped")
                        on_plan = False
                        bar.update()
                        continue
                    except MotionAborted as exc:
                        self._journal_reflex(journal, wp, exc)  # journaled first: a resumed run finishes it
                        reflexes += 1
                        if reflexes > self.scenario.run.max_recoveries:
                            raise ArmError(f"more than run.max_recoveries = {self.scenario.run.max_recoveries} "
                                           f"reflexes; stopping the run (hil run --resume continues)") from exc
                        self._return_home(journal, wp)
                        on_plan = False
                        bar.update()
                        continue
                    self._expose(journal, wp, homing=False)
                    on_plan, prev_k = True, k
                    bar.update()
            if self.pool is not None and self.pool.pending:
                with Progress("calibrate", self.pool.pending, self.progress) as bar:
                    while self.pool.pending:
                        bar.update(self._journal_calibrations(journal, wait=True))
                    self._journal_calibrations(journal)
            records = read_journal(journal_path)
            done = recorded_waypoints(records)
            executed = sum(1 for r in records if r["type"] == "exposure" and r.get("use"))
            failed = sum(1 for r in records if r["type"] == "failed")
            reflexes = sum(1 for r in records if r["type"] == "reflex")  # homing reflexes too, across resumes
            complete = all(i in done for i in order)
            journal.write("done", planned=len(order), executed=executed, failed=failed, reflexes=reflexes,
                          monitor_stops=self.stops)
        return RunSummary(self.run_dir, len(order), executed, failed, reflexes, complete)
