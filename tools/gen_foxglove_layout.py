#!/usr/bin/env python3
"""Writes config/foxglove/mamba-hil.json, the Foxglove layout for runs (recorded or live), with
foxglove-sdk's layout types (foxglove.layouts), from the channel names of the code.

    python3 tools/gen_foxglove_layout.py          # rewrite the file
    python3 tools/gen_foxglove_layout.py --check  # exit 1 if the file is not what this writes
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import foxglove.layouts as fl  # noqa: E402

from mamba_hil import foxglove_view as fv  # noqa: E402
from mamba_hil.run_log import log_channels as ch  # noqa: E402

LAYOUT_PATH = ROOT / "config" / "foxglove" / "mamba-hil.json"
JOINTS_SHOWN = (0, 4, 8)  # joints 1, 5 and 9 (tail first): the reference against the measured angle


def plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[fl.PlotSeries(value=v, label=label)
                                                                 for v, label in series]))


def layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(title="pool", config=fl.ThreeDeeConfig(
        follow_tf=fv.CM_ESTIMATE, fixed_frame=fv.WORLD, follow_mode="follow-position",
        topics={fv.SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                fv.HEAD_POSE: fl.BaseRendererPoseTopicSettings(visible=True)}))
    heading = plot("theta_ref raw / smoothed / filtered and heading (rad)", [
        (f"{ch.GUIDANCE}.theta_ref_raw", "theta_ref raw"),
        (f"{ch.GUIDANCE}.theta_ref_smoothed", "theta_ref smoothed"),
        (f"{ch.GUIDANCE}.theta_ref_filtered", "theta_ref filtered"),
        (f"{ch.CONTROL}.heading", "heading")])
    phi0 = plot("phi0 (rad)", [(f"{ch.CONTROL}.phi0", "phi0")])
    track = plot("cross-track error (m) and mode", [(f"{ch.GUIDANCE}.cross_track", "cross-track"),
                                                    (f"{ch.GUIDANCE}.mode", "mode")])
    joints = plot("joint references and measured angles (rad)", [
        series for k in JOINTS_SHOWN for series in (
            (f"{ch.JOINT_REFS}.horizontal[{k}]", f"joint {k + 1} reference"),
            (f"{ch.CM}.joint_angles[{k}]", f"joint {k + 1} measured"))])
    log = fl.LogPanel(title="state log", config=fl.LogConfig(topic_to_render=fv.LOG))
    plots = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in (heading, phi0, track, joints)])
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=3, content=scene),
                                                        fl.SplitItem(proportion=1, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=3, content=left),
                                                                       fl.SplitItem(proportion=2, content=plots)]))


def text() -> str:
    import json

    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    if args.check:
        if not LAYOUT_PATH.exists() or LAYOUT_PATH.read_text() != text():
            print(f"{LAYOUT_PATH} is out of date: run tools/gen_foxglove_layout.py", file=sys.stderr)
            return 1
        return 0
    LAYOUT_PATH.write_text(text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
