"""``mamba-hil plot RUN_DIR``: redraw a run's three figures from its ``run.mcap`` alone."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcap.exceptions import McapError

from mamba_hil import log_channels as ch
from mamba_hil import runlog
from mamba_hil.commands.startup import check_writable_dir


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot", help="redraw trajectory.png, heading.png and phi0.png from a run's log",
        description=__doc__,
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder, or a run.mcap file")
    parser.add_argument("--out", type=Path, default=None, help="where to write the PNGs (default: the run folder)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mamba_hil import plots  # matplotlib: imported by the one command that draws in its own process

    if args.out is not None:
        check_writable_dir(args.out, "the figures", "--out")
    path = runlog.log_path(args.run_dir)
    try:
        log = runlog.load(path, ch.FIGURE_CHANNELS)
    except FileNotFoundError:
        print(f"mamba-hil plot: no run log at {path}", file=sys.stderr)
        return 1
    except (OSError, McapError) as exc:
        print(f"mamba-hil plot: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    out = args.out if args.out is not None else path.parent
    for figure in plots.save_figures(log, out):
        print(figure)
    if not log.complete:
        print(f"note: {path} was not closed properly (killed run?): plotted what it holds", file=sys.stderr)
    return 0
