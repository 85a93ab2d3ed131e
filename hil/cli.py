"""The ``hil`` command line.

    hil run  [--config FILE] [--set key=value ...] [--gui]   the main job
    hil demo [--config FILE] [--set key=value ...] [--gui]   the timed multi-segment demo
    hil config check|show|keys [--config FILE] [--set ...]   validate, print, list keys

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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop robotic X-ray CT")
    sub = p.add_subparsers(dest="command", required=True)

    def scenario_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="scenario TOML file")
        sp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (TOML value), e.g. --set speed_factor=0.3")
        sp.add_argument("--gui", action="store_true", help="open the pybullet GUI (sim driver)")

    for name, text in (("run", "the main job (for now: the demo motion)"), ("demo", "the demo motion")):
        scenario_args(sub.add_parser(name, help=text))
    cp = sub.add_parser("config", help="validate or print a scenario, or list every key")
    cp.add_argument("action", choices=("check", "show", "keys"))
    scenario_args(cp)
    return p


def _load(args: argparse.Namespace) -> Scenario:
    overrides = list(args.overrides)
    if getattr(args, "gui", False):
        overrides.append("sim.gui=true")
    return load_scenario(args.config, tuple(overrides))


def _cmd_demo(args: argparse.Namespace) -> int:
    from drivers.factory import make_arm
    from hil.demo import run_demo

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


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command in ("run", "demo"):
            return _cmd_demo(args)
        return _cmd_config(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ArmError as exc:
        print(f"arm error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
