"""The real-time simulated robot (mamba_hil.runners.sim.run_sim), as `mamba-hil run --with-sim` embeds it."""

import asyncio
import dataclasses
import os
import signal
import uuid

import can

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.runners.sim import run_sim
from support.run_support import private_scenario


def test_an_embedded_sim_leaves_the_signals_to_its_host(tmp_path):
    """SIGTERM belongs to the daemon beside the sim, even when the sim comes up after the daemon's handler
    (a slow first plant build): the sim keeps running, and the host's handler survives the sim's end."""
    mission = load_mission(private_scenario(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml"))  # no discovery
    qtm = mission.lab.qtm.model_copy(update={"host": "127.0.0.1", "port": 0})
    mission = dataclasses.replace(mission, lab=mission.lab.model_copy(update={"qtm": qtm}))

    async def scenario() -> tuple[int, bool, int]:
        loop = asyncio.get_running_loop()
        seen = []
        loop.add_signal_handler(signal.SIGTERM, lambda: seen.append("host"))
        channel = uuid.uuid4().hex
        bus = can.Bus(interface="virtual", channel=channel)
        stop = asyncio.Event()
        try:
            sim = asyncio.create_task(run_sim(mission, bus=bus, stop=stop))
            await asyncio.sleep(1.0)  # the sim is up and stepping
            os.kill(os.getpid(), signal.SIGTERM)
            await asyncio.sleep(0.3)
            still_running = not sim.done()
            stop.set()
            stats = await sim
            os.kill(os.getpid(), signal.SIGTERM)  # after the sim has ended: still the host's
            await asyncio.sleep(0.1)
            return len(seen), still_running, stats.frames
        finally:
            loop.remove_signal_handler(signal.SIGTERM)
            bus.shutdown()

    handled, still_running, frames = asyncio.run(scenario())
    assert handled == 2 and still_running and frames > 0


def test_the_sim_names_the_bus_it_really_uses(tmp_path, caplog):
    """`run --with-sim` hands the sim an in-process bus while the lab file says socketcan/vcan0: the log
    names the in-process bus, not the lab file's interface."""
    from mamba_core.driver_specs import inprocess_pair

    mission = load_mission(private_scenario(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml"))
    qtm = mission.lab.qtm.model_copy(update={"host": "127.0.0.1", "port": 0})
    mission = dataclasses.replace(mission, lab=mission.lab.model_copy(update={"qtm": qtm}))
    assert mission.lab.can.interface == "socketcan"
    sim_bus, daemon_bus = inprocess_pair(mission.lab.can)
    try:
        with caplog.at_level("INFO", logger="mamba_hil.runners.sim"):
            asyncio.run(run_sim(mission, bus=sim_bus, duration_s=0.1))
    finally:
        daemon_bus.shutdown()
    (line,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("sim: QTM on")]
    assert "in-process" in line and "socketcan" not in line, line
