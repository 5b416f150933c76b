"""``mamba-hil sweep SPEC --out DIR``: run every point of a sweep spec on dask.distributed, one row each
in DIR/results.parquet; ``mamba-hil sweep plot DIR --x AXIS --y AXIS``: its figures (docs/sweep.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mamba_hil.arguments import integer
from mamba_hil.startup import check_writable_dir
from mamba_vocabulary import ExitCode

RUN_DOC = """Run every point of a sweep spec (docs/sweep.md) and write DIR/results.parquet (one row per point)
and DIR/spec.yaml (the resolved spec). `mamba-hil sweep plot DIR --x AXIS --y AXIS` draws its figures.
Exit status: 0 when every point ran (whatever its outcome column says), 1 (fault) when some point failed to run,
2 when the sweep cannot start (a bad spec, a scheduler that does not answer, a folder in use), 130 on Ctrl-C
(the finished points are kept: --resume continues)."""


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _dashboard(text: str) -> str | None:
    return None if text.lower() in ("off", "none", "") else text


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value < 1e7:
        raise argparse.ArgumentTypeError(f"must be above 0 s and below 10^7 s, got {text}")
    return value


def _run_parser() -> argparse.ArgumentParser:
    from mamba_hil.sweep.cluster import DEFAULT_DASHBOARD
    from mamba_hil.sweep.spec import MAX_POINTS, MAX_POINTS_CONFIRMED

    p = argparse.ArgumentParser(prog="mamba-hil sweep", description=RUN_DOC)
    p.add_argument("spec", type=Path, metavar="SPEC", help="the sweep spec YAML")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="the folder for results.parquet and spec.yaml")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing dask scheduler (tcp://host:8786); default: a local cluster")
    p.add_argument("--workers", type=_positive, metavar="N", help="local cluster workers (default: one per core)")
    p.add_argument("--resume", action="store_true", help="keep the points already in DIR/results.parquet, run the rest")
    p.add_argument("--yes", action="store_true",
                   help=f"run a spec of more than {MAX_POINTS} points (at most {MAX_POINTS_CONFIRMED} even so)")
    p.add_argument("--dashboard", type=_dashboard, default=DEFAULT_DASHBOARD, metavar="ADDRESS|off",
                   help=f"where the local cluster serves the dask dashboard (default {DEFAULT_DASHBOARD}; "
                        "its link is printed); off: none")
    p.add_argument("--wait-workers", type=_seconds, metavar="S",
                   help="give up after S seconds when the scheduler has no worker (default: wait, showing the count)")
    p.add_argument("--batch", type=integer(1, MAX_POINTS), metavar="N",
                   help="dynamic points run together on one plant per task (default: about 4 tasks per worker, at most 100)")
    return p


def _plot_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mamba-hil sweep plot",
                                description="Draw min_clearance.png, violations.png and final_cross_track.png of a sweep.")
    p.add_argument("out", type=Path, metavar="DIR", help="a sweep's --out folder")
    p.add_argument("--x", required=True, metavar="AXIS", help="the axis along x (a scalar axis path)")
    p.add_argument("--y", required=True, metavar="AXIS", help="the axis along y")
    p.add_argument("--figures", type=Path, metavar="DIR", help="where to write the PNGs (default: the sweep folder)")
    return p


def register(sub: argparse._SubParsersAction) -> None:
    # Two commands under one name: `sweep SPEC ...` and `sweep plot DIR ...`, each with its own parser.
    p = sub.add_parser("sweep", help="run a parameter sweep on dask (sweep plot DIR: its figures)",
                       add_help=False, prefix_chars="\0")
    p.add_argument("argv", nargs=argparse.REMAINDER)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.argv[:1] == ["plot"]:
        return plot(_plot_parser().parse_args(args.argv[1:]))
    try:
        return sweep(_run_parser().parse_args(args.argv))
    except KeyboardInterrupt:  # before the sweep began (its imports, the spec)
        print("mamba-hil sweep: interrupted before any point ran", file=sys.stderr)
        return ExitCode.INTERRUPTED


def sweep(a: argparse.Namespace) -> int:
    from mamba_hil.sweep.engine import SweepError, SweepInterrupted, run_sweep
    from mamba_hil.sweep.spec import load_spec

    spec = load_spec(a.spec, allow_huge=a.yes)  # a ConfigError is the CLI's one-line config error
    check_writable_dir(a.out, "the sweep results", "--out")
    try:
        report = run_sweep(spec, a.out, scheduler=a.scheduler, workers=a.workers, resume=a.resume, batch=a.batch,
                           dashboard=a.dashboard, wait_workers_s=a.wait_workers)
    except SweepError as exc:
        print(f"mamba-hil sweep: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except SweepInterrupted as exc:
        print(f"mamba-hil sweep: interrupted: {exc}", file=sys.stderr)
        return ExitCode.INTERRUPTED
    print(f"{report.ran} points run ({report.failed} failed), {report.skipped} kept from before, "
          f"in {report.wall_s:.1f} s -> {a.out / 'results.parquet'}")
    return ExitCode.FAULT if report.failed else ExitCode.OK


def plot(a: argparse.Namespace) -> int:
    from mamba_hil.sweep.plots import save_sweep_figures

    try:
        paths = save_sweep_figures(a.out, a.x, a.y, a.figures)
    except (OSError, ValueError) as exc:
        print(f"mamba-hil sweep plot: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    for p in paths:
        print(p)
    return 0
