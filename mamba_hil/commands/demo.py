"""``mamba-hil demo``: a full simulated field run on the embedded default (fig7), in one process."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from tqdm import tqdm

from mamba_core.config import DEFAULT_SCENARIO, load_mission
from mamba_hil import live_view
from mamba_hil.run_log import run_folder, service_log
from mamba_hil.startup import check_writable_dir
from mamba_hil.stop_signals import STOP_SIGNALS
from mamba_hil.summary import format_outcome, format_summary
from mamba_vocabulary import Command, ExitCode


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulated field run: plant, modules, QTM and daemon in one process",
                       description="A whole simulated field run in one process: the plant simulator, the emulated "
                                   "joint modules on an in-process CAN bus, the emulated QTM server and the daemon, "
                                   "through the real drivers, in lockstep (--realtime: on the wall clock). It prints "
                                   "the run folder (config.yaml, run.mcap, can.log, summary.json, the figures) and "
                                   "the summary. Exit status: the run's outcome (the README's table).")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario YAML (default: fig7)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="runs directory (default: ./runs)")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock instead of lockstep")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    run_folder.add_figures_argument(p)
    live_view.add_arguments(p)
    service_log.add_arguments(p)
    p.set_defaults(func=run)


def report(run_dir: Path, s: dict) -> str:
    return (f"run folder:         {run_dir}\n"
            f"ended:              {s['final_state']} ({s['stop_reason']}) after {s['sim_time_s']:.1f} s sim, "
            f"{s['wall_time_s']:.1f} s wall\n{format_summary(s)}\n{format_outcome(s['outcome'])}")


class OrderlyStop:
    """SIGINT/SIGTERM/SIGHUP during the run: the first asks the control loop to stop (the gait winds
    down, the run folder and the summary are written as after any run), a second one aborts."""

    def __init__(self) -> None:
        self.signals: list[str] = []
        self._acted = 0
        # what signal.signal gives back: a handler, SIG_DFL/SIG_IGN, or None (not installed from Python)
        self._previous: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}

    def __enter__(self) -> "OrderlyStop":
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, lambda signum, _frame: self.signals.append(
                signal.Signals(signum).name))
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def on_tick(self, t: float, core, _robot) -> None:
        while self._acted < len(self.signals) and self._acted < 2:
            core.loop.command(Command.STOP if self._acted == 0 else Command.ABORT, t, origin=self.signals[self._acted])
            self._acted += 1


def run(args: argparse.Namespace) -> int:
    from mamba_hil.control_loop import run_time_limit_s
    from mamba_hil.runners.lockstep import field_run

    service_log.setup(args.log_level)
    mission = load_mission(args.scenario)
    if args.foxglove is not None and not args.realtime:
        print("mamba-hil demo: --foxglove needs --realtime (a lockstep run is over before a viewer connects)",
              file=sys.stderr)
        return ExitCode.USAGE
    check_writable_dir(args.out, "run folders", "--out")
    view = live_view.open_from_args(args)
    total = run_time_limit_s(mission.scenario)
    try:
        with tqdm(total=round(total), unit="sim s", disable=args.quiet or not sys.stderr.isatty(), leave=False) as bar:
            def progress(t: float) -> None:
                bar.update(round(t) - bar.n)

            with OrderlyStop() as stop:
                result = asyncio.run(field_run(mission, args.out, realtime=args.realtime, progress=progress,
                                               on_tick=stop.on_tick, live_view=view, figures=not args.no_figures))
    finally:
        if view is not None:
            view.close()
    print(report(result.run_dir, result.summary))
    return result.summary["outcome"]["exit_code"]
