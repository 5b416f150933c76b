"""QTM in the daemon end to end: poses over UDP (``lab.qtm.transport: udp``) in ``demo`` and in
``run --with-sim``, and a QTM capture recorded alongside a run (``lab.qtm.capture``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

from drivers.qtm_capture import QtmCapture, QtmCaptureError
from drivers.qtm_mocap import QtmDriverSpec
from mamba_core.config import CONFIG_DIR
from mamba_core.config.scenario import MocapSim, QtmServerSim
from mamba_hil.run_log import log_reader
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run
from support.run_support import DAEMON_PROCESSES, free_port
from test_qtm_server import spec

pytestmark = DAEMON_PROCESSES

GUIDANCE_FIGURES = ("r_s_violated", "min_clearance_m", "mode_switches", "final_cross_track_m", "max_abs_phi0_deg",
                    "final_state", "stop_reason", "poses")


def lab_file(tmp_path: Path, name: str, **qtm) -> Path:
    lab = yaml.safe_load((CONFIG_DIR / "lab" / "loopback.yaml").read_text())
    lab["qtm"].update(qtm)
    lab["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    lab["runs_dir"] = str(tmp_path / "runs")
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(lab))
    return path


def scenario_file(tmp_path: Path, name: str, lab: Path, duration_s: float, server: dict | None = None) -> Path:
    scenario = yaml.safe_load((CONFIG_DIR / "scenarios" / "hil_short.yaml").read_text())
    scenario.update(robot=str(CONFIG_DIR / "robot" / "mamba.yaml"), lab=str(lab), duration_s=duration_s)
    scenario["sim"] = {"mocap": {"server": {"discovery_port": None, **(server or {})}}}
    path = tmp_path / f"{name}-scenario.yaml"
    path.write_text(yaml.safe_dump(scenario))
    return path


def mamba_hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mamba_hil.cli", *args], capture_output=True, text=True, timeout=600)


def test_demo_over_udp_is_the_same_run_as_over_tcp(tmp_path) -> None:
    summaries = {}
    for transport in ("tcp", "udp"):
        scenario = scenario_file(tmp_path, transport, lab_file(tmp_path, transport, transport=transport), 15.0)
        out = tmp_path / f"runs-{transport}"
        done = mamba_hil("demo", "--no-figures", "--scenario", str(scenario), "--out", str(out), "--quiet")
        summaries[transport] = json.loads(next(out.glob("*/summary.json")).read_text())
        # 15 s of a 60 s mission: it ends by duration, short of the goal (an honest "incomplete")
        assert done.returncode == summaries[transport]["outcome"]["exit_code"], done.stderr[-2000:]
    tcp, udp = summaries["tcp"], summaries["udp"]
    assert {k: udp[k] for k in GUIDANCE_FIGURES} == {k: tcp[k] for k in GUIDANCE_FIGURES}
    assert udp["outcome"] == tcp["outcome"]
    assert udp["mocap"]["received"] == tcp["mocap"]["received"] > 100
    assert udp["mocap"]["rejected"] == udp["mocap"]["late"] == udp["mocap"]["duplicates"] == 0


def test_run_with_sim_over_udp_records_a_qtm_capture(tmp_path) -> None:
    lab = lab_file(tmp_path, "lab", transport="udp", capture=True, password="secret")
    scenario = scenario_file(tmp_path, "capture", lab, 4.0,
                             server={"password": "secret", "save_dir": str(tmp_path / "qtm")})
    done = mamba_hil("run", "--config", str(scenario), "--with-sim", "--qtm-port", str(free_port()))
    (run_dir,) = (tmp_path / "runs").glob("*/")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert done.returncode == summary["outcome"]["exit_code"], done.stderr[-3000:]
    assert summary["qtm_capture"] == {"file": f"{run_dir.name}.qtm", "error": None}
    saved = json.loads((tmp_path / "qtm" / f"{run_dir.name}.qtm").read_text())
    assert len(saved["frames"]) > 300  # > 3 s of the 100 Hz capture
    log = log_reader.load(run_dir)
    assert [(m["event"], m.get("file")) for m in log.channel("/qtm_capture")] == [
        ("started", None), ("saved", f"{run_dir.name}.qtm")]
    # The capture is a new measurement, numbered afresh as QTM does; begun this early, its first frame can
    # repeat the number and time of the last one delivered and, over UDP, come before QTM's event says so:
    # that one frame is refused as a duplicate (docs/protocols/qtm.md), never more.
    mocap = summary["mocap"]
    assert mocap["received"] > 30 and mocap["rejected"] == mocap["duplicates"] <= 1, mocap
    assert summary["final_state"] == "stopped"


def test_a_failed_capture_is_a_warning_and_the_run_goes_on(tmp_path) -> None:
    lab = lab_file(tmp_path, "lab", capture=True, password="wrong")
    scenario = scenario_file(tmp_path, "refused", lab, 3.0, server={"password": "secret"})
    done = mamba_hil("run", "--config", str(scenario), "--with-sim", "--qtm-port", str(free_port()))
    (run_dir,) = (tmp_path / "runs").glob("*/")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert done.returncode == summary["outcome"]["exit_code"], done.stderr[-3000:]
    assert summary["final_state"] == "stopped"
    assert summary["qtm_capture"]["file"] is None and "Wrong or missing password" in summary["qtm_capture"]["error"]
    assert "QTM capture not started" in done.stderr
    assert [m["event"] for m in log_reader.load(run_dir).channel("/qtm_capture")] == ["failed"]


def test_control_is_released_when_a_capture_step_fails(tmp_path) -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(server=QtmServerSim(discovery_port=None, save_dir=None)))
        await server.start()
        capture = QtmCapture(QtmDriverSpec(port=server.port), timeout_s=2.0)
        await capture.start()
        assert server._control.master is None  # released after the start step
        try:
            await capture.stop_and_save("run.qtm")  # refused: the emulator has no save directory
        except QtmCaptureError as exc:
            error = str(exc)
        else:
            error = None
        released = server._control.master is None
        await server.stop()
        return error, released

    error, released = run(scenario())
    assert error is not None and "Saving is off" in error
    assert released
