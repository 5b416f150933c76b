"""``mamba-hil plot RUN_DIR``: redraw a run's three figures from its ``run.mcap`` alone.

A file it will not read (not there, not a regular file, not MCAP, beyond the reader's bounds, a record
that does not fit its channel's schema) is one line and exit status 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcap.exceptions import InvalidMagic, McapError

from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader
from mamba_hil.startup import check_writable_dir
from mamba_vocabulary import ExitCode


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
    path = log_reader.log_path(args.run_dir)
    try:
        log = log_reader.load(path, ch.FIGURE_CHANNELS)
    except FileNotFoundError:
        return _refuse(f"no run log at {path}")
    except InvalidMagic:
        return _refuse(f"{path} is not an MCAP file")
    except log_reader.UnreadableLog as exc:
        return _refuse(f"not read: {exc}")
    except (OSError, McapError) as exc:
        return _refuse(f"cannot read {path}: {exc}")
    out = args.out if args.out is not None else path.parent
    for figure in plots.save_figures(log, out):
        print(figure)
    if not log.complete:
        print(f"note: {path} was not closed properly (killed run?) or is damaged: plotted what it holds up to there",
              file=sys.stderr)
    return ExitCode.OK


def _refuse(why: str) -> int:
    print(f"mamba-hil plot: {why}", file=sys.stderr)
    return ExitCode.USAGE
