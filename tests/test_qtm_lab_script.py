"""A lab script that starts a QTM capture mid-run through qtm-rt (take_control, new, start) does not stop
the robot (issue 23 §1): the emulator numbers the capture's frames afresh, as QTM does, and the daemon
re-baselines on them. Lockstep, the real drivers, qtm-rt as the lab's independent client."""

from __future__ import annotations

import asyncio

import qtm_rt

from mamba_core.config import load_mission
from mamba_hil.run_log import log_reader
from mamba_hil.runners import lockstep
from mamba_vocabulary import FaultKind
from support.scenario_support import short_scenario

SCRIPT_AT_S = 8.0


def test_a_capture_started_mid_run_by_a_lab_script_does_not_stop_the_robot(tmp_path) -> None:
    replies: list[bytes] = []

    async def lab_script(port: int) -> None:
        connection = await qtm_rt.connect("127.0.0.1", port=port, version="1.25")
        await connection.take_control("")
        replies.append(await connection.new())
        replies.append(await connection.start())
        await connection.await_event(qtm_rt.QRTEvent.EventCaptureStarted, timeout=5)
        connection.disconnect()

    tasks: list[asyncio.Task] = []

    def on_tick(t: float, core, robot) -> None:  # robot: the run's SimulatedRobot, its own QTM emulator
        if not tasks and t >= SCRIPT_AT_S:
            tasks.append(asyncio.ensure_future(lab_script(robot.server.port)))

    mission = load_mission(short_scenario(tmp_path, 20.0))
    result = asyncio.run(lockstep.field_run(mission, tmp_path / "runs", on_tick=on_tick, figures=False))
    assert tasks and tasks[0].done() and tasks[0].exception() is None
    assert replies == [b"Already connected", b"Starting measurement"]
    summary = result.summary
    assert summary["stop"]["reason"] == "duration_reached", summary["stop"]
    assert summary["mocap"]["reconnects"] == 0
    log = log_reader.load(result.run_dir)
    frames = [(m["t"], m["frame"]) for m in log.channel("/pose")]
    restart = next(k for k, (_, f) in enumerate(frames) if k and f < frames[k - 1][1])
    assert frames[restart][1] <= 20 and frames[restart][0] >= SCRIPT_AT_S  # the capture's own numbering
    faults = [m["kind"] for m in log.channel("/faults")]
    assert FaultKind.POSE_REBASELINED in faults and FaultKind.POSE_TIMEOUT not in faults
