"""The ``hil`` command line.

    hil run [--config FILE] [--set key=value ...] [--resume [RUN_DIR]] [--gui]
        the main job: plan the acquisition (or load it from the cache), execute it through
        the arm driver, write the run directory (journal, plan, statistics, coverage map)
    hil plan [--config FILE] [--set ...] [--no-cache]      plan only, print the summary
    hil report RUN_DIR                                    tables and map of a run
    hil view RUN_DIR [--host 127.0.0.1] [--port N] [--follow]   the run in 3D in the browser
    hil reconstruct RUN_DIR [--method fdk|cg|auto] [--size N] [--spacing MM] [--iterations N]
                    [--regularisation X] [--binning N] [--threads N] [--geometry calibrated|reported]
                    [--out DIR] [--set key=value ...]
        the run's volume with RTK (FDK or conjugate gradient) from its calibrated (or the
        sensors' reported) geometry: volume.mha, three slice PNGs, summary.json
    hil reachability [--config FILE] [--set ...] [--out DIR]
        the paper's reachability table: straight/curved x circular/spherical, plus the
        two theoretical variants (planning only)
    hil study views [--config FILE] [--set ...] [--k 50,100,200,400] [--match-pct PCT] [--out DIR]
        circular, even and selected views at each count, and the full reachable sphere: run,
        reconstructed by CG and measured against the phantom's ground truth
    hil demo [--config FILE] [--set ...]                   the timed multi-segment demo motion
    hil emulator [--config FILE] [--set ...] [--host ADDR] the FCI emulator (for driver.arm = franka)
    hil emulator --check HOST [--timeout S]               is an FCI server at HOST ready? (exit 0 / 1)
    hil config check|show|keys [--config FILE] [--set ...] validate, print, list keys

Exit codes: 0 success, 1 the arm or the run failed, 2 bad input (config, arguments).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

from drivers.config import ConfigError, Scenario, key_table_markdown, load_scenario
from drivers.errors import ArmError

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"


class UsageError(Exception):
    """Bad command-line input (exit code 2)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop robotic X-ray CT")
    sub = p.add_subparsers(dest="command", required=True)

    def scenario_args(sp: argparse.ArgumentParser, gui: bool = True) -> None:
        sp.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="scenario TOML file")
        sp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (TOML value), e.g. --set speed_factor=0.3")
        if gui:
            sp.add_argument("--gui", action="store_true", help="open the pybullet GUI (sim driver)")

    rp = sub.add_parser("run", help="plan if needed, then execute the acquisition (the main job)")
    scenario_args(rp)
    rp.add_argument("--resume", nargs="?", const="latest", default=None, metavar="RUN_DIR",
                    help="continue a killed run (default: the newest run of this scenario)")
    rp.add_argument("--view", action="store_true", help="show the run live in the browser (hil view --follow "
                                                        "in a process of its own, on loopback)")
    rp.add_argument("--view-port", type=int, default=8080, metavar="N", help="the live view's port (default 8080)")
    vw = sub.add_parser("view", help="a run in 3D in the browser (viser): replay a finished run, or follow a "
                                     "running one")
    vw.add_argument("run_dir", type=Path)
    vw.add_argument("--host", default="127.0.0.1", help="address to serve on (default loopback; from another "
                                                        "machine use an SSH tunnel, docs/viewer.md)")
    vw.add_argument("--port", type=int, default=8080, help="port (default 8080; 0: any free one)")
    vw.add_argument("--follow", action="store_true", help="reread the journal as the run writes it")
    pp = sub.add_parser("plan", help="plan the acquisition (uses the cache)")
    scenario_args(pp, gui=False)
    pp.add_argument("--no-cache", action="store_true", help="replan even if a cached plan matches")
    rep = sub.add_parser("report", help="statistics and coverage map of a run directory")
    rep.add_argument("run_dir", type=Path)
    rc = sub.add_parser("reconstruct", help="reconstruct a run directory's volume with RTK (FDK or conjugate "
                                            "gradient); settings from the run's [reconstruction], then the flags")
    rc.add_argument("run_dir", type=Path)
    rc.add_argument("--method", choices=("auto", "fdk", "cg"), help="auto: fdk for a circular run, cg otherwise")
    rc.add_argument("--size", type=int, metavar="N", help="voxels along each axis of the cubic volume")
    rc.add_argument("--spacing", type=float, metavar="MM", help="voxel size, mm")
    rc.add_argument("--iterations", type=int, metavar="N", help="cg iterations")
    rc.add_argument("--regularisation", type=float, metavar="X", help="cg: relative Tikhonov weight")
    rc.add_argument("--binning", type=int, metavar="N", help="n x n binning of the projections (0: auto)")
    rc.add_argument("--threads", type=int, metavar="N", help="RTK threads (0: every CPU)")
    rc.add_argument("--geometry", choices=("calibrated", "reported"),
                    help="calibrated (from the helix) or reported (the joint sensors, uncalibrated)")
    rc.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="output directory (default RUN_DIR/reconstruction-<method>-<geometry>)")
    rc.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of the run's scenario, e.g. --set reconstruction.hann_cut=0.5")
    cm = sub.add_parser("compare", help="circular against spherical on one phantom: both acquisitions, the same "
                                        "number of usable views, cg reconstructions, RMSE and line-profile "
                                        "gradients against the ground truth")
    scenario_args(cm, gui=False)
    cm.add_argument("--runs", nargs=2, type=Path, default=None, metavar=("CIRCULAR_DIR", "SPHERICAL_DIR"),
                    help="compare these two existing run directories instead of acquiring")
    cm.add_argument("--views", type=int, default=0, metavar="N",
                    help="usable views per run (default: the smaller run's count)")
    cm.add_argument("--out", type=Path, default=None, metavar="DIR", help="output directory (default "
                                                                           "runs/compare-<time>)")
    rb = sub.add_parser("reachability", help="the paper's reachability table in one command")
    scenario_args(rb, gui=False)
    rb.add_argument("--out", type=Path, default=Path("reachability"), help="output directory")
    rb.add_argument("--plan-only", action="store_true", help="plan, do not execute")
    rb.add_argument("--why", action="store_true",
                    help="instead of the table: plan the configured scenario and report what blocks each "
                         "unreachable way-point (unreachable.csv, unreachable.txt)")
    rb.add_argument("--paddings", default=None, metavar="MM[,MM...]",
                    help="instead of the table: the padding sweep, e.g. 0,5,10,20 (planner padding in mm against "
                         "the box's own reflexes, the four gripper x trajectory cases, executed without faults)")
    rb.add_argument("--gripper-search", action="store_true",
                    help="instead of the table: the curved gripper's design search (legs and bend direction by "
                         "coverage; gripper-search.txt, gripper-grid.csv/.png, gripper-plans.csv)")
    rb.add_argument("--legs-mm", default=None, metavar="MM[,MM...]",
                    help="with --gripper-search: the leg lengths tried for both legs (default 50,75,100,125,150)")
    rb.add_argument("--bends-deg", default=None, metavar="DEG[,DEG...]",
                    help="with --gripper-search: the bend directions tried (default every 45 deg)")
    sw = sub.add_parser("sweep", help="a design space of the lab (layouts, grippers, margins, speeds) on Ray: "
                                      "coverage and scan time per point")
    scenario_args(sw, gui=False)
    sw.add_argument("--space", type=Path, required=True, help="the space file (TOML: [sweep] and [keys])")
    sw.add_argument("--out", type=Path, default=Path("sweep"), help="output directory; rerun with the same to "
                                                                     "resume (default: sweep)")
    sw.add_argument("--address", default=None, help="a running Ray cluster (default: RAY_ADDRESS, else a local "
                                                    "one on this machine's cores)")
    sw.add_argument("--workers", type=int, default=0, help="Ray worker actors (default: one per CPU)")
    sw.add_argument("--serial", action="store_true", help="evaluate in this process, without Ray")
    sw.add_argument("--no-cache", action="store_true", help="replan every point even if a cached plan matches")
    st = sub.add_parser("study", help="studies against the phantom's ground truth: views (circular, even and "
                                      "selected views at several counts, and the full reachable sphere)")
    st.add_argument("study", choices=("views",), help="views: which views matter (docs/view-selection.md)")
    scenario_args(st, gui=False)
    st.add_argument("--k", default="50,100,200,400", metavar="K[,K...]", help="view counts (default 50,100,200,400)")
    st.add_argument("--match-pct", type=float, default=1.0, metavar="PCT",
                    help="a selected set matches the full sphere when its sample RMSE is within this %% of it")
    st.add_argument("--out", type=Path, default=Path("views-study"),
                    help="output directory; rerun with the same to resume (default: views-study)")
    scenario_args(sub.add_parser("demo", help="the timed multi-segment demo motion"))
    em = sub.add_parser("emulator", help="serve the emulated controller box over FCI (for driver.arm = 'franka')")
    scenario_args(em, gui=False)
    em.add_argument("--host", default=None, help="address to bind (default: emulator.host, loopback)")
    em.add_argument("--fault-port", type=int, default=None,
                    help="UDP fault-injection port on loopback (default: emulator.fault_port)")
    em.add_argument("--check", metavar="HOST", default=None,
                    help="do not serve: check that an FCI server (emulator or robot) at HOST is ready (the client's "
                         "handshake until a robot state arrives); exit 0 if so, 1 with the reason otherwise")
    em.add_argument("--timeout", type=float, default=5.0, help="with --check: s the check may take (default 5)")
    cp = sub.add_parser("config", help="validate or print a scenario, or list every key")
    cp.add_argument("action", choices=("check", "show", "keys"))
    scenario_args(cp, gui=False)
    return p


def _load(args: argparse.Namespace) -> Scenario:
    overrides = list(args.overrides)
    if getattr(args, "gui", False):
        overrides.append("sim.gui=true")
    return load_scenario(args.config, tuple(overrides))


def _cmd_demo(args: argparse.Namespace) -> int:
    # local, in every command: each imports its stage when it runs, so `hil --help` and
    # `hil config` load none of them (no pinocchio, ompl, open3d, cv2, itk)
    from drivers.registry import make_arm
    from hil.execution.demo import run_demo

    scenario = _load(args)
    print(f"scenario {scenario.name!r} from {args.config} (seed {scenario.seed}, driver {scenario.driver.arm}, "
          f"speed factor {scenario.speed_factor})")
    with make_arm(scenario) as arm:
        report = None
        try:
            report = run_demo(scenario, arm)
        finally:
            log = arm.event_log()
            if log:
                print("\n--- controller box log ---")
                print("\n".join(log))
                print("--- end of box log ---")
    print(f"\nreached {report.reached}/{report.segments} way-points, {len(report.reflexes)} reflex(es), "
          f"motion time {report.motion_time_s:.2f} s, final error {report.final_error_rad:.2e} rad")
    return 0 if report.reached == report.segments else 1


def _cmd_plan(args: argparse.Namespace) -> int:
    from hil.planning.planner import plan_acquisition

    scenario = _load(args)
    res = plan_acquisition(scenario, use_cache=not args.no_cache)
    p = res.plan
    planned = sum(s == "planned" for s in p.status)
    print(f"{'cached' if res.cached else 'new'} plan env {p.env_id[:12]} request {p.request_id[:12]}: "
          f"{planned}/{len(p.status)} way-points planned, motion {sum(sum(x.durations_s) for x in p.pieces):.1f} s, "
          f"{res.wall_s:.1f} s")
    return 0


def _latest_run(scenario: Scenario) -> Path:
    runs = sorted(Path(scenario.run.output_dir).glob(f"{scenario.name}-*"), key=lambda d: d.stat().st_mtime)
    runs = [d for d in runs if (d / "journal.jsonl").exists()]
    if not runs:
        raise UsageError(f"--resume: no run of scenario {scenario.name!r} under {scenario.run.output_dir}/")
    return runs[-1]


def _run_or_usage(scenario: Scenario, run_dir: Path, resume: bool = False):
    """``hil.wiring.execute_run``, its usage errors (exit 2) as UsageError."""
    from hil.execution.acquisition import RunError
    from hil.wiring import execute_run

    try:
        return execute_run(scenario, run_dir, resume)
    except RunError as exc:
        if exc.exit_code == 2:
            raise UsageError(str(exc)) from None
        raise


def _cmd_run(args: argparse.Namespace) -> int:
    import subprocess

    from hil.execution.acquisition import new_run_dir, write_scenario

    if args.resume:
        first = _load(args)
        run_dir = _latest_run(first) if args.resume == "latest" else Path(args.resume)
        if not (run_dir / "scenario.toml").exists():
            raise UsageError(f"--resume {run_dir}: not a run directory (no scenario.toml)")
        overrides = tuple(args.overrides) + (("sim.gui=true",) if args.gui else ())
        scenario = load_scenario(run_dir / "scenario.toml", overrides)
        print(f"resuming {run_dir}" + (f" with {', '.join(overrides)}" if overrides else ""))
    else:
        scenario = _load(args)
        run_dir = new_run_dir(scenario)
        write_scenario(scenario, run_dir / "scenario.toml")
    viewer = _start_live_view(run_dir, args.view_port) if args.view else None
    try:
        summary = _run_or_usage(scenario, run_dir, bool(args.resume))
    finally:
        if viewer is not None:
            viewer.terminate()
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:  # a view that does not end on SIGTERM
                viewer.kill()
                viewer.wait()
            print(f"live view closed; replay it with: hil view {run_dir}")
    return 0 if summary is not None and summary.complete else 1


def _start_live_view(run_dir: Path, port: int):
    """``hil view RUN_DIR --follow`` in a process of its own: it reads the run directory and
    nothing else, so the run (and the box) never wait for it."""
    import subprocess

    if not 0 <= port <= 65535:
        raise UsageError(f"--view-port {port}: allowed 0..65535")
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "view", str(run_dir), "--follow", "--port", str(port)])


def _cmd_view(args: argparse.Namespace) -> int:
    import signal
    import time

    from hil.reporting.viewer import RunViewer, ViewError

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: allowed 0..65535")
    deadline = time.monotonic() + 600
    while args.follow and not (args.run_dir / "plan.json").exists() and time.monotonic() < deadline:
        time.sleep(0.5)  # a live view started with the run: the plan lands after planning
    if args.follow:
        import os

        os.nice(10)  # beside a running acquisition: the run gets the CPU first
    try:
        viewer = RunViewer(args.run_dir, host=args.host, port=args.port, follow=args.follow)
        viewer.start()
    except ViewError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"--host {args.host} --port {args.port}: cannot serve there ({exc})") from None
    print("Ctrl-C ends the view", flush=True)

    def _end(*_: object) -> None:  # SIGTERM (hil run --view at the end of the run) ends it like Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _end)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
        print(f"view ended: {len(viewer.frames)} frames, {time.process_time():.1f} s of CPU", flush=True)
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from hil.planning.plan_store import PlanFileError, load_plan_file
    from hil.reporting.results import write_run_report

    d = args.run_dir
    if not (d / "scenario.toml").exists() or not (d / "plan.json").exists():
        raise UsageError(f"{d}: not a run directory (needs scenario.toml and plan.json)")
    scenario = load_scenario(d / "scenario.toml")
    try:
        plan = load_plan_file(d / "plan.json")
    except PlanFileError as exc:
        raise UsageError(f"{d}/plan.json: {exc}") from None
    print(write_run_report(d, scenario, plan))
    print(f"wrote {d}/report.txt, stats.csv, coverage.png")
    return 0


#: ``hil reconstruct`` flags and the [reconstruction] keys they set.
RECONSTRUCT_FLAGS = {"method": "method", "size": "size", "spacing": "spacing_mm", "iterations": "iterations",
                     "regularisation": "regularisation", "binning": "binning", "threads": "threads",
                     "geometry": "geometry"}


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from hil.reconstruction import ReconstructionError, reconstruct_run

    overrides = list(args.overrides)
    for flag, key in RECONSTRUCT_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"reconstruction.{key}={value!r}" if isinstance(value, (int, float))
                             else f"reconstruction.{key}={value}")
    try:
        reconstruct_run(args.run_dir, out_dir=args.out, overrides=tuple(overrides))
    except ReconstructionError as exc:
        if exc.exit_code == 2:
            raise UsageError(str(exc)) from None
        print(f"reconstruction failed: {exc}", file=sys.stderr)
        return 1
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    import time

    from hil.reconstruction import ReconstructionError
    from hil.studies.compare import CompareError, compare_runs

    scenario = _load(args)
    if args.views < 0:
        raise UsageError(f"--views {args.views}: must be >= 0 (0: the smaller run's usable views)")
    if args.runs:
        runs = {"circular": args.runs[0], "spherical": args.runs[1]}
    else:
        from hil.execution.acquisition import new_run_dir, write_scenario  # only when it runs them

        runs = {}
        for kind in ("circular", "spherical"):
            sc = load_scenario(args.config, tuple(args.overrides) + (f"trajectory.kind='{kind}'",))
            run_dir = new_run_dir(sc)
            write_scenario(sc, run_dir / "scenario.toml")
            print(f"\n=== {kind} acquisition ===")
            summary = _run_or_usage(sc, run_dir)
            if summary is None or not summary.complete:
                print(f"the {kind} run did not complete: no comparison", file=sys.stderr)
                return 1
            runs[kind] = run_dir
    out = args.out or Path(scenario.run.output_dir) / f"compare-{time.strftime('%Y%m%d-%H%M%S')}"
    print("\n=== reconstruction and comparison ===")
    try:
        compare_runs(runs, scenario, out, views=args.views)
    except (CompareError, ReconstructionError) as exc:
        raise UsageError(str(exc)) from None
    return 0


def _number_list(flag: str, text: "str | None", scale: float, lo: float, hi: float, unit: str,
                 example: str) -> tuple[float, ...]:
    """Numbers in ``unit`` separated by commas, each in [lo, hi], times ``scale``; () when the
    flag was not given."""
    if text is None:
        return ()
    words = {"mm": "millimetres", "deg": "degrees"}.get(unit, unit)
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected {words} separated by commas, e.g. {example}") from None
    if not vals or any(not lo <= v <= hi for v in vals):
        raise UsageError(f"{flag} {text!r}: each value must be in [{lo:g}, {hi:g}] {unit}")
    return tuple(v * scale for v in vals)


def _cmd_reachability(args: argparse.Namespace) -> int:
    from hil.studies.reachability import sweep

    scenario = _load(args)
    if args.why:
        from hil.planning.planner import plan_acquisition
        from hil.studies.reachability import unreachable_report, unreachable_summary

        plan = plan_acquisition(scenario, log=lambda s: print("  " + s)).plan
        rows = unreachable_report(scenario, plan, args.out)
        text = unreachable_summary(rows)
        (args.out / "unreachable.txt").write_text(text + "\n")
        print(text)
        print(f"wrote {args.out}/unreachable.csv, unreachable.txt")
        return 0
    if args.gripper_search:
        from hil.studies import gripper_search as gs

        legs = _number_list("--legs-mm", args.legs_mm, 1e-3, 50.0, 500.0, "mm", "50,100,150") or gs.LEGS_M
        bends = _number_list("--bends-deg", args.bends_deg, 1.0, -180.0, 180.0, "deg", "0,90,180") or gs.BENDS_DEG
        print(gs.gripper_search(scenario, args.out, legs, bends))
        print(f"wrote {args.out}/gripper-search.txt, gripper-grid.csv, gripper-grid.png, gripper-plans.csv")
        return 0
    if (args.legs_mm or args.bends_deg) is not None:
        raise UsageError("--legs-mm and --bends-deg go with --gripper-search")
    if args.paddings is not None:
        from hil.studies.reachability import padding_sweep, padding_table

        paddings = _number_list("--paddings", args.paddings, 1e-3, 0.0, 200.0, "mm", "0,5,10,20")
        rows = padding_sweep(scenario, args.out, paddings)
        print(padding_table(rows))
        print(f"wrote {args.out}/padding.csv, padding.txt, padding.png")
        return 0
    print(sweep(scenario, args.out, execute=not args.plan_only))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from hil.studies.sweep import sweep
    from hil.studies.sweep_space import SpaceError, load_space

    if args.workers < 0:
        raise UsageError(f"--workers {args.workers}: must be >= 0 (0: one per CPU)")
    base = _load(args)
    try:
        space = load_space(args.space)
        sweep(base, space, args.out, serial=args.serial, workers=args.workers, address=args.address,
              use_cache=not args.no_cache)
    except SpaceError as exc:
        raise UsageError(str(exc)) from None
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from hil.studies.view_study import StudyError, study_views

    _load(args)  # bad input: exit code 2 before anything runs
    try:
        ks = [int(w) for w in args.k.split(",") if w.strip()]
    except ValueError:
        raise UsageError(f"--k {args.k!r}: expected view counts separated by commas, e.g. 50,100,200") from None
    if not ks or min(ks) < 2:
        raise UsageError(f"--k {args.k!r}: each view count must be >= 2")
    if args.match_pct < 0:
        raise UsageError(f"--match-pct {args.match_pct}: must be >= 0")
    try:
        study_views(args.config, args.overrides, args.out, ks, args.match_pct)
    except StudyError as exc:
        print(f"study stopped: {exc}", file=sys.stderr)
        return 1
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    if args.action == "keys":
        print(key_table_markdown())
        return 0
    scenario = _load(args)
    if args.action == "show":
        import dataclasses
        import pprint
        pprint.pprint(dataclasses.asdict(scenario), sort_dicts=False, width=110)
    else:
        print(f"{args.config}: ok (scenario {scenario.name!r})")
    return 0


def _cmd_emulator(args: argparse.Namespace) -> int:
    """Replace this process by the FCI server (``python -m sim.fci_server``): the emulator is
    the simulator's, not the application's, so hil does not import it."""
    import os

    if args.check is not None:  # the probe is an FCI client of the simulator package's protocol
        os.execv(sys.executable, [sys.executable, "-m", "sim.fci_server", "--check", args.check,
                                  "--timeout", str(args.timeout)])
    scenario = _load(args)  # validate here: bad input gets exit code 2 before anything starts
    argv = [sys.executable, "-m", "sim.fci_server", "--config", str(args.config)]
    for o in args.overrides:
        argv += ["--set", o]
    if args.host:
        argv += ["--host", args.host]
    if args.fault_port is not None:
        argv += ["--fault-port", str(args.fault_port)]
    print(f"starting the FCI emulator for scenario {scenario.name!r}", flush=True)
    os.execv(sys.executable, argv)
    return 0  # pragma: no cover - execv does not return


COMMANDS = {"run": _cmd_run, "plan": _cmd_plan, "report": _cmd_report, "reconstruct": _cmd_reconstruct,
            "compare": _cmd_compare, "reachability": _cmd_reachability, "sweep": _cmd_sweep,
            "study": _cmd_study, "view": _cmd_view, "demo": _cmd_demo, "config": _cmd_config,
            "emulator": _cmd_emulator}


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ArmError as exc:
        print(f"arm error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # unwritable run or cache directory, full disk, ...
        from hil.common.atomic import FileWriteError

        where = (f" while writing {exc.filename}" if isinstance(exc, FileWriteError)
                 else f": {exc.filename}" if exc.filename else "")
        print(f"error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; the journal keeps everything recorded so far (hil run --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
