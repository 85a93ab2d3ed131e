"""Timing of the FCI emulator under a long motion and a load: period, late ticks, CPU, spurious reflexes.

Each of ``--runs`` runs starts a fresh emulator (``python -m sim.fci_server``, scenario
``--config`` with ``faults=[]``, on its own random loopback address 127.x.y.z: libfranka
always connects to TCP port 1337) and drives one ``--duration`` s joint motion through the
pylibfranka arm driver (``drivers.franka_arm.FrankaArmDriver``, realtime = "ignore"): a
seeded random path from home through way-points within +-``--spread`` rad of home on every
joint, each straight piece timed rest to rest by Ruckig (``hil.planning.timing.time_path``) at the
scenario's speed factor, until the motion lasts ``--duration`` s. Before the runs the path
is streamed once through the in-process box with the lab (``sim.box.ControllerBox``, every
check on, no timing): it must finish there, so any reflex over FCI comes from timing, and
since no fault is injected it is spurious.

Per run: completed, or the reflex flags of the MotionAborted (and the server's warnings);
the emulator's ticks during the motion (side channel ``{"cmd": "status"}``, ``timing.motion``)
and the late ones, started more than 0.25 ms after their due time on the 1 ms schedule
(``late_ticks``: each restarts the schedule, the emulator's own rule) as a % of the
motion's ticks, with the largest lateness; the largest time from a tick's due time to its
state datagram leaving (this includes the tick's computation, a few hundred microseconds,
so every state leaves more than 0.25 ms after due) and the ticks whose state left more
than 1 ms after due (``overdue_ticks``); the client's
``control_command_success_rate`` (the box's fraction of the last 100 cycles with a
command), the minimum over every state of the motion (a stop condition that records it and
never stops) and after the motion (``read_state``); the commands the box missed and the
longest run of them; the client's answer time (the server's log, from sending a state to
its command's arrival) median, p99 and max; the CPU the rest of the machine used during
the motion (cores busy, /proc/stat, minus the emulator's, this process's and the load's own
CPU time). The client's loop period: the time between two states the driver's loop read
(``time.perf_counter()`` in a stop condition that never stops), median, p99 and max over
the motion. The server's CPU (user + system, /proc/PID/stat) as % of one core: during the
motion, and for ``--idle`` s with the client connected and no motion. The server's
scheduling as its log says it (SCHED_FIFO and the pinned core where it may).

The load: ``--load`` busy processes (a Python loop each, default 1) run beside the client
and the server throughout each run, so three processes compete for the two cores, as when
a run shares its machine with other work.

Then a summary, the rows of our column in docs/emulator.md's conformance table, and a last
line (late ticks: the largest % of any run; periods pooled over every run; CPU the median
over runs)

    runs=10 spurious_reflexes=N success_rate_min=MIN missing_commands=TOTAL period_median_ms=...
        period_p99_ms=... period_max_ms=... late_ticks_pct=... server_cpu_pct=... server_idle_cpu_pct=...

    .venv/bin/python benchmarks/emulator_timing.py [--runs 10] [--duration 60] [--seed S] [--spread 0.3]
        [--config configs/default.toml] [--load 1] [--idle 3] [--keep-logs DIR]

Server logs go to a temporary directory, kept (and named) when a run fails, or always with
``--keep-logs``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the server inherits these
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import contextlib
import gc
import json
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from drivers.config import load_scenario  # noqa: E402
from drivers.franka_arm import franka_arm  # noqa: E402
from drivers.errors import MotionAborted  # noqa: E402
from drivers.robot_model import home_rad, limits_for  # noqa: E402
from hil.planning.timing import time_path, time_segment  # noqa: E402

READY = re.compile(r"listening on ([\d.]+):1337 .*fault injection on udp ([\d.]+):(\d+)")
SCHEDULING = re.compile(r"scheduling: (.*)")
ANSWERS = re.compile(r"client answered in median ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------
# the path


def make_path(scenario, duration_s: float, spread_rad: float, seed: int):
    """Way-points (k, 7): home, then random ones within +-spread of home (inside the limits
    by 0.05 rad), until the rest-to-rest pieces last ``duration_s``; and their timed path."""
    lim = limits_for(scenario.robot.model)
    home = home_rad(scenario)
    rng = np.random.default_rng(seed)
    wps, total = [home], 0.0
    while total < duration_s:
        w = np.clip(home + rng.uniform(-spread_rad, spread_rad, 7), lim.q_min + 0.05, lim.q_max - 0.05)
        total += time_segment(wps[-1], w, lim, scenario.speed_factor).duration_s
        wps.append(w)
    wps = np.array(wps)
    return wps, time_path(wps, lim, scenario.speed_factor)


@contextlib.contextmanager
def quiet_stdout():
    """Silence file descriptor 1 (pybullet prints on connecting), so stdout holds the report."""
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def check_path_offline(scenario, traj) -> float:
    """Stream the path through the in-process box with the lab (every check, no timing);
    raise if it trips. Returns the smallest self-collision distance (m, every 10th row)."""
    from sim.backends import box_for, lab_for

    with quiet_stdout():
        lab = lab_for(scenario, gui=False)
    try:
        box = box_for(scenario, lab)
        box.start_motion()
        out = box.stream(traj.positions)
        if out.status != "finished":
            raise SystemExit(f"the benchmark path trips the in-process box ({out.status}: {out.errors} "
                             f"{out.detail}); choose another --seed")
        return min(box.self_collision.min_distance(q)[0] for q in traj.positions[::10])
    finally:
        with quiet_stdout():
            lab.close()


# ---------------------------------------------------------------------------------------
# the emulator process


class Emulator:
    """``python -m sim.fci_server`` on a random loopback address, its output in files."""

    def __init__(self, config: Path, logdir: Path, tag: str):
        self.config, self.logdir, self.tag = config, logdir, tag
        self.proc: Optional[subprocess.Popen] = None
        self.host, self.fault = "", ("", 0)
        self.err = logdir / f"{tag}.err"

    def start(self, timeout_s: float = 60.0) -> "Emulator":
        rng = random.Random(time.time_ns() ^ os.getpid())
        for _attempt in range(5):
            self.host = f"127.{rng.randint(100, 250)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"
            out = self.logdir / f"{self.tag}.out"
            cmd = [sys.executable, "-m", "sim.fci_server", "--config", str(self.config), "--set", "faults=[]",
                   "--host", self.host, "--fault-port", "0"]
            with open(out, "wb") as fo, open(self.err, "wb") as fe:
                self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=fo, stderr=fe)
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout_s and self.proc.poll() is None:
                m = READY.search(out.read_text(errors="replace"))
                if m:
                    self.fault = (m.group(2), int(m.group(3)))
                    return self
                time.sleep(0.05)
            rc = self.proc.poll()
            if rc == 3 and "Address already in use" in self.stderr():
                continue  # that loopback address is taken: another one
            self.stop()
            raise SystemExit(f"the FCI emulator did not start (exit code {rc}):\n{self.stderr()}")
        raise SystemExit("no free loopback address for the FCI emulator after 5 tries")

    def stderr(self) -> str:
        return self.err.read_text(errors="replace") if self.err.exists() else ""

    def status(self, timeout_s: float = 3.0) -> dict:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(json.dumps({"cmd": "status"}).encode(), self.fault)
            reply = json.loads(s.recv(65536))
        if not reply.get("ok"):
            raise RuntimeError(f"status: {reply}")
        return reply["status"]

    def stop(self, timeout_s: float = 10.0) -> Optional[int]:
        """SIGTERM to the process this object started (by its pid), then wait."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


# ---------------------------------------------------------------------------------------
# one run


def process_ticks(pid: int) -> int:
    """Clock ticks of CPU (user + system) process ``pid`` has used (/proc/PID/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime, stime


def cpu_times(server_pid: int, load_pids: tuple[int, ...] = ()) -> Optional[tuple[int, int, int]]:
    """(busy clock ticks of the whole machine, clock ticks of the server, clock ticks of the
    server, this process and the load processes)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        server = process_ticks(server_pid)
        ours = server + sum(process_ticks(pid) for pid in (os.getpid(),) + tuple(load_pids))
    except (OSError, ValueError, IndexError):
        return None
    return sum(v[:3]) + sum(v[5:8]), server, ours  # user nice system + irq softirq steal


class Load:
    """``n`` busy processes (a Python loop each), the load the emulator is measured under."""

    def __init__(self, n: int):
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]

    @property
    def pids(self) -> tuple[int, ...]:
        return tuple(p.pid for p in self.procs)

    def stop(self) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


@dataclass
class Run:
    k: int
    other_cores: float = float("nan")
    result: str = "error"
    reflex: bool = False
    flags: tuple = ()
    detail: str = ""
    ticks: int = 0
    late: int = 0
    max_late_ms: float = float("nan")
    overdue: int = 0
    max_sent_ms: float = float("nan")
    rate_during: float = float("nan")
    rate_after: float = float("nan")
    missing: int = 0
    longest: int = 0
    answers: tuple = ()
    cycles: int = 0
    wall_s: float = 0.0
    periods_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # client loop periods
    server_cpu_pct: float = float("nan")  # during the motion, % of one core
    server_idle_cpu_pct: float = float("nan")  # connected, no motion
    scheduling: str = ""  # what the server says of its scheduling
    warnings: list = field(default_factory=list)

    def pct(self, n: int) -> float:
        return 100.0 * n / self.ticks if self.ticks else float("nan")


def one_run(k: int, args, scenario, traj, home: np.ndarray, logdir: Path) -> Run:

    run = Run(k)
    load = Load(args.load)
    emu = Emulator(Path(args.config), logdir, f"run{k:02d}").start()
    sc = load_scenario(args.config, ("faults=[]", "driver.arm='franka'", f"driver.host='{emu.host}'",
                                     "driver.realtime='ignore'"))
    driver = None
    clk = os.sysconf("SC_CLK_TCK")
    try:
        driver = franka_arm(sc)
        st = driver.read_state()
        if st.robot_mode.name != "IDLE" or st.current_errors or np.abs(st.q - home).max() > 1e-5:
            raise RuntimeError(f"fresh emulator not at rest at home: {st.robot_mode.name} {st.current_errors} "
                               f"q {np.round(st.q, 5).tolist()}")
        # the server's CPU while a client is connected and no motion runs (it streams states)
        c0, t0 = process_ticks(emu.proc.pid), time.perf_counter()
        time.sleep(args.idle)
        run.server_idle_cpu_pct = 100.0 * (process_ticks(emu.proc.pid) - c0) / (clk * (time.perf_counter() - t0))
        stamps = np.zeros(traj.n_cycles + 60_000)  # perf_counter() at each state the loop read
        seen = {"min": 1.0, "n": 0}

        def record(state) -> None:  # a stop condition that never stops
            n = seen["n"]
            if n < len(stamps):
                stamps[n] = time.perf_counter()
            seen["n"] = n + 1
            if state.control_command_success_rate < seen["min"]:
                seen["min"] = state.control_command_success_rate
            return None

        cpu0 = cpu_times(emu.proc.pid, load.pids)
        t0 = time.perf_counter()
        try:
            res = driver.execute(traj, stop_condition=record)
            run.result = "completed" if res.completed else f"stopped: {res.stop_reason}"
            run.cycles = res.cycles
        except MotionAborted as exc:
            run.result, run.reflex = "REFLEX", True
            run.flags = tuple(exc.errors.names)
            run.detail = str(exc)
        except Exception as exc:  # noqa: BLE001 - reported, not hidden
            run.result = f"error: {type(exc).__name__}"
            run.detail = str(exc)
        run.wall_s = time.perf_counter() - t0
        cpu1 = cpu_times(emu.proc.pid, load.pids)
        if cpu0 is not None and cpu1 is not None:
            busy, ours = cpu1[0] - cpu0[0], cpu1[2] - cpu0[2]
            run.other_cores = max(busy - ours, 0.0) / (clk * run.wall_s)
            run.server_cpu_pct = 100.0 * (cpu1[1] - cpu0[1]) / (clk * run.wall_s)
        run.periods_ms = np.diff(stamps[:min(seen["n"], len(stamps))]) * 1e3
        run.rate_during = seen["min"] if seen["n"] else float("nan")
        try:
            run.rate_after = driver.read_state().control_command_success_rate
        except Exception as exc:  # noqa: BLE001
            run.detail += f"; read_state after the motion: {exc}"
        status = emu.status()
        tm, cm = status["timing"]["motion"], status["commands"]
        run.ticks, run.late, run.max_late_ms = tm["ticks"], tm["late_ticks"], tm["max_late_ms"]
        run.overdue, run.max_sent_ms = tm["overdue_ticks"], tm["max_sent_late_ms"]
        run.missing, run.longest = cm["missing"], cm["longest_missing_run"]
    finally:
        if driver is not None:
            driver.close()
        del driver
        gc.collect()  # pylibfranka's connection closes before the server stops
        rc = emu.stop()
        load.stop()
    text = emu.stderr()
    sched = SCHEDULING.search(text)
    run.scheduling = sched.group(1) if sched else "not reported"
    m = ANSWERS.search(text)
    if m:
        run.answers = tuple(float(g) for g in m.groups())
    run.warnings = [ln for ln in text.splitlines() if ln.startswith(("W ", "E "))
                    or "reflex" in ln.lower() or "ended" in ln]
    if rc not in (0, None):
        run.result += f" (server exit {rc})"
    return run


# ---------------------------------------------------------------------------------------


def fmt(v: float, spec: str) -> str:
    return "n/a" if v != v else format(v, spec)


def pctl(values: np.ndarray, q: float) -> float:
    """The q-th percentile of ``values`` (100: the max), NaN when there are none."""
    return float(np.percentile(values, q)) if len(values) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=60.0, help="s of motion per run")
    ap.add_argument("--seed", type=int, default=None, help="of the random path (default: the scenario's seed)")
    ap.add_argument("--spread", type=float, default=0.3, help="way-points within +- this of home, rad")
    ap.add_argument("--config", default=str(REPO / "configs" / "default.toml"))
    ap.add_argument("--keep-logs", default=None, help="directory for the server logs (kept)")
    ap.add_argument("--load", type=int, default=1,
                    help="busy processes (a Python loop each) running beside client and server (default 1)")
    ap.add_argument("--idle", type=float, default=3.0,
                    help="s the server's idle CPU is measured with the client connected (default 3)")
    args = ap.parse_args()
    import pylibfranka  # noqa: F401 - fail early without it
    import importlib.metadata as md

    scenario = load_scenario(args.config, ("faults=[]",))
    seed = scenario.seed if args.seed is None else args.seed
    home = home_rad(scenario)
    log(f"path: seed {seed}, +-{args.spread} rad, {args.duration} s ...")
    wps, traj = make_path(scenario, args.duration, args.spread, seed)
    clearance = check_path_offline(scenario, traj)
    if args.keep_logs:
        logdir = Path(args.keep_logs)
        logdir.mkdir(parents=True, exist_ok=True)
    else:
        logdir = Path(tempfile.mkdtemp(prefix="emulator_timing_"))

    print(f"machine: {describe(f'{args.load} busy process(es) beside the emulator and the client', f'numpy {np.__version__}, pylibfranka ' + md.version('pylibfranka'))}")
    print(f"path: seed {seed}, {len(wps)} way-points within +-{args.spread} rad of home, rest-to-rest pieces at "
          f"speed factor {scenario.speed_factor}: {traj.n_cycles} cycles ({(traj.n_cycles - 1) * 1e-3:.1f} s); "
          f"in-process box with the lab: finished, self-collision clearance >= {clearance * 1e3:.1f} mm")
    print(f"emulator: {args.config} with faults=[], bridge {scenario.box.bridge_cycles} cycles, min success rate "
          f"{scenario.box.min_success_rate}, command window {scenario.emulator.command_window_s * 1e3:g} ms, "
          f"max command lag {scenario.emulator.max_command_lag}, lab {scenario.emulator.lab}; a late tick started more than "
          f"0.25 ms after due, an overdue one sent its state more than 1 ms after due; {args.runs} runs, a fresh "
          f"emulator each\n")

    runs: list[Run] = []
    for k in range(1, args.runs + 1):
        log(f"run {k}/{args.runs}: load average {os.getloadavg()[0]:.2f}, starting the emulator ...")
        r = one_run(k, args, scenario, traj, home, logdir)
        runs.append(r)
        log(f"run {k}/{args.runs}: {r.result}{' ' + ','.join(r.flags) if r.flags else ''} in {r.wall_s:.1f} s; "
            f"{r.ticks} ticks, {r.late} late, {r.overdue} overdue, {r.missing} missing (longest {r.longest}), "
            f"success rate min {fmt(r.rate_during, '.4f')}, other CPU {fmt(r.other_cores, '.2f')} cores; "
            f"client period p99 {fmt(pctl(r.periods_ms, 99), '.3f')} ms, max {fmt(pctl(r.periods_ms, 100), '.2f')} ms; "
            f"server CPU {fmt(r.server_cpu_pct, '.1f')} % in motion, {fmt(r.server_idle_cpu_pct, '.1f')} % idle; "
            f"server scheduling: {r.scheduling}")
        if r.reflex or not r.result.startswith("completed"):
            log(f"  {r.detail}")
            for ln in r.warnings[-30:]:
                log(f"  server: {ln}")

    print("| run | result | other CPU (cores) | client period median / p99 / max ms | server CPU motion / idle % "
          "| motion ticks | late ticks | max late ms | overdue | max sent ms "
          "| success rate min during | after | missing | longest run | answer median / p99 / max ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        res = r.result + (f" ({', '.join(r.flags)})" if r.flags else "")
        ans = " / ".join(f"{v:.2f}" for v in r.answers) if r.answers else "n/a"
        per = " / ".join(fmt(pctl(r.periods_ms, q), ".3f") for q in (50, 99, 100))
        print(f"| {r.k} | {res} | {fmt(r.other_cores, '.2f')} | {per} | {fmt(r.server_cpu_pct, '.1f')} / "
              f"{fmt(r.server_idle_cpu_pct, '.1f')} | {r.ticks} | {r.late} ({fmt(r.pct(r.late), '.3f')} %) "
              f"| {fmt(r.max_late_ms, '.3f')} | {r.overdue} ({fmt(r.pct(r.overdue), '.3f')} %) "
              f"| {fmt(r.max_sent_ms, '.3f')} | {fmt(r.rate_during, '.4f')} | {fmt(r.rate_after, '.4f')} "
              f"| {r.missing} | {r.longest} | {ans} |")

    reflexes = [r for r in runs if r.reflex]
    failed = [r for r in runs if not r.reflex and not r.result.startswith("completed")]
    late_pct = max((r.pct(r.late) for r in runs if r.ticks), default=float("nan"))
    overdue_pct = max((r.pct(r.overdue) for r in runs if r.ticks), default=float("nan"))
    rate_min = min((min(r.rate_during, r.rate_after) for r in runs
                    if r.rate_during == r.rate_during and r.rate_after == r.rate_after), default=float("nan"))
    missing = sum(r.missing for r in runs)
    periods = np.concatenate([r.periods_ms for r in runs]) if runs else np.zeros(0)
    late_pooled = 100.0 * sum(r.late for r in runs) / max(sum(r.ticks for r in runs), 1)
    cpu_motion = float(np.median([r.server_cpu_pct for r in runs])) if runs else float("nan")
    cpu_idle = float(np.median([r.server_idle_cpu_pct for r in runs])) if runs else float("nan")
    print(f"\nclient loop period over every run's motion ({len(periods)} periods): median "
          f"{fmt(pctl(periods, 50), '.3f')} ms, p99 {fmt(pctl(periods, 99), '.3f')} ms, max {fmt(pctl(periods, 100), '.2f')} ms; "
          f"{int(np.sum(periods > 5.0))} periods over 5 ms; late ticks {late_pooled:.3f} % of all motion ticks; "
          f"server CPU (% of one core, median over runs) {cpu_motion:.1f} during the motion, {cpu_idle:.1f} "
          f"connected and idle; server scheduling: {runs[0].scheduling if runs else 'n/a'}")
    print(f"\nsummary: {len(runs) - len(reflexes) - len(failed)}/{len(runs)} completed, {len(reflexes)} spurious "
          f"reflex(es){f', {len(failed)} other failure(s)' if failed else ''}; late ticks at most "
          f"{fmt(late_pct, '.3f')} % of a run's motion ticks (max lateness {fmt(max(r.max_late_ms for r in runs), '.3f')} "
          f"ms), overdue at most {fmt(overdue_pct, '.3f')} % (latest state {fmt(max(r.max_sent_ms for r in runs), '.3f')} ms "
          f"after due); "
          f"success rate min {fmt(rate_min, '.4f')}; {missing} missing commands in "
          f"{sum(r.ticks for r in runs)} motion ticks, longest run {max(r.longest for r in runs)} "
          f"(bridge {scenario.box.bridge_cycles})")
    for r in reflexes + failed:
        print(f"run {r.k}: {r.result} {', '.join(r.flags)}: {r.detail}")
        for ln in r.warnings:
            if "aborted at cycle" in ln or ln.startswith(("W ", "E ")):
                print(f"  server: {ln}")
    if reflexes or failed or args.keep_logs:
        print(f"server logs: {logdir}")
    else:
        shutil.rmtree(logdir, ignore_errors=True)
    print("\nfor docs/emulator.md's conformance table (ours):\n"
          f"| client loop period median / p99 / max (ms) | {pctl(periods, 50):.3f} / {pctl(periods, 99):.3f} / "
          f"{pctl(periods, 100):.2f} |\n| server CPU idle / during a motion (% of one core) | {cpu_idle:.1f} / "
          f"{cpu_motion:.1f} |\n| late ticks, worst run (%) | {fmt(late_pct, '.3f')} |\n")
    print(f"runs={len(runs)} spurious_reflexes={len(reflexes)} success_rate_min={rate_min:.4f} "
          f"missing_commands={missing} period_median_ms={pctl(periods, 50):.3f} period_p99_ms={pctl(periods, 99):.3f} "
          f"period_max_ms={pctl(periods, 100):.2f} late_ticks_pct={late_pct:.3f} server_cpu_pct={cpu_motion:.1f} "
          f"server_idle_cpu_pct={cpu_idle:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
