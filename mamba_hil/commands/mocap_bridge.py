"""``mamba-hil mocap-bridge``: one QTM connection, its poses republished on zenoh.

The daemon (with ``pose_source: zenoh``), the logger and dashboards on other machines then share
the poses of ``<key_prefix>/mocap/pose`` instead of each opening its own QTM stream. Every frame
is forwarded, a lost body as an invalid sample, with QTM's timestamp and frame number.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from collections import Counter
from pathlib import Path

from drivers.qtm_mocap import QtmMocap
from drivers.zenoh_link import ZenohLink, ZenohLinkError
from drivers.zenoh_settings import SessionSpec
from mamba_core.config import LabConfig, load_lab
from mamba_core.driver_specs import qtm_driver_spec
from mamba_hil import live_view
from mamba_hil.arguments import RUN_SECONDS
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import service_log
from mamba_hil.stop_signals import STOP_SIGNALS
from mamba_hil.timebase import TimeBase
from mamba_hil.zenoh_session import check_lab
from mamba_vocabulary.samples import PoseSample


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "mocap-bridge",
        help="republish QTM poses on zenoh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", required=True, type=Path, metavar="FILE",
                        help="lab file: its qtm section says where QTM is, its zenoh section where to publish")
    parser.add_argument("--duration", type=RUN_SECONDS, default=None, metavar="S",
                        help="stop after S seconds (default: run until interrupted)")
    live_view.add_arguments(parser)
    service_log.add_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    lab = load_lab(args.config)
    spec = check_lab(lab, args.config)
    service_log.setup(args.log_level)
    view = live_view.open_from_args(args)
    try:
        return asyncio.run(bridge(lab, args.duration, spec, view))
    except ZenohLinkError as exc:
        print(f"mamba-hil mocap-bridge: {exc}", file=sys.stderr)
        return 1
    finally:
        if view is not None:
            view.close()


async def bridge(lab: LabConfig, duration_s: float | None, spec: SessionSpec, view=None) -> int:
    """Forward poses until a stop signal (SIGINT, SIGTERM, SIGHUP) or ``duration_s``; print a one-line summary. ``view``
    (:class:`mamba_hil.live_view.LiveView`) shows every pose."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread/Unix
            loop.add_signal_handler(sig, stop.set)
    forwarded: Counter[str] = Counter()
    link = ZenohLink(spec)

    base = TimeBase.realtime()
    if view is not None:
        view.start_run(base.start_epoch_ns)

    def forward(sample: PoseSample) -> None:
        if link.publish_pose(sample):
            forwarded["valid" if sample.valid else "invalid"] += 1
        if view is not None:
            t = base.now()
            view.write(ch.POSE, ch.pose_message(sample, t, "qtm"), t)

    mocap = QtmMocap(qtm_driver_spec(lab.qtm), on_pose=forward)
    try:
        await mocap.start()
        state = "streaming" if mocap.connected else "not reachable yet, retrying"
        print(f"mocap-bridge: QTM {lab.qtm.host}:{lab.qtm.port} body {lab.qtm.body} ({state})"
              f" -> zenoh {link.keys.pose}", flush=True)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(duration_s):
                await stop.wait()
    finally:
        await mocap.stop()
        link.close()
        for sig in STOP_SIGNALS:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
    qtm, zenoh_stats = mocap.stats, link.stats
    print(f"mocap-bridge: forwarded {forwarded['valid'] + forwarded['invalid']} poses"
          f" ({forwarded['invalid']} invalid); QTM rejected {qtm.rejected}, gaps {qtm.gaps},"
          f" reconnects {qtm.reconnects}; zenoh publish errors {zenoh_stats.publish_errors}", flush=True)
    return 0
