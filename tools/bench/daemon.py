#!/usr/bin/env python3
"""Benchmarks of the daemon: the lockstep field run, and the real-time loop beside the plant.

    python3 tools/bench/daemon.py lockstep [--scenario FILE] [--repeat N] [--profile OUT]
    python3 tools/bench/daemon.py realtime --bus inprocess [--seconds S] [--repeat N]
                                           [--rt-priority P] [--no-gc-freeze] [--busy-wait] [--foxglove]
                                           [--foxglove-pairs] [--idle-viewer] [--loop-cpu CPU]
    tools/vcan-run -- python3 tools/bench/daemon.py realtime --bus vcan   # sim and run, two processes

``--baseline-ref REF`` runs the same benchmark on the code of commit REF too, alternating with this
tree's, run by run: REF is checked out with ``git worktree`` into ``--baseline-dir`` (default
/tmp/mamba-hil-bench-REF) with its own venv (made once, then reused). The real-time toggles apply to
this tree only (REF runs its own defaults). Every run is a fresh process; ``calibration_s`` (a fixed
piece of cantools work, the same code for both) is measured before and after each, since the shared
machine's speed drifts: compare runs at a similar calibration.

Prints one JSON object with every run's figures and the machine it ran on.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve()
ROOT = HERE.parents[2]
SCENARIOS = {"lockstep": "fig7.yaml", "realtime": "hil_short.yaml"}


def machine() -> dict:
    return {"cpus": os.cpu_count(), "cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
            "kernel": platform.release(), "load_avg": os.getloadavg()}


def calibration() -> float:
    """Process seconds for 20,000 joint status frames encoded and decoded by cantools with the DBC: the
    library's code, not the project's, so that it measures the machine for old and new code alike."""
    import cantools

    db = cantools.database.load_file(ROOT / "drivers" / "mamba_joints.dbc")
    message = next(m for m in db.messages if m.senders and len(m.signals) > 3)
    values = {s.name: (s.minimum if s.minimum is not None else 0) for s in message.signals}
    start = time.process_time()
    for _ in range(20_000):
        db.decode_message(message.frame_id, db.encode_message(message.frame_id, values))
    return round(time.process_time() - start, 3)


# ----- one run, in the code tree this process imports (a child of main) --------------------------------

def lockstep_once(scenario: Path, profile: Path | None) -> dict:
    try:
        from mamba_core.config import load_mission
    except ImportError:  # a baseline tree from before the core package (issue 25)
        from mamba_hil.config import load_mission
    try:
        from mamba_hil.runners.lockstep import field_run
    except ImportError:  # a baseline tree from before the runners moved (issue 16)
        from sim_plant.lockstep import field_run

    with tempfile.TemporaryDirectory() as out:
        mission = load_mission(scenario)
        start = time.perf_counter()
        if profile is None:
            result = asyncio.run(field_run(mission, Path(out)))
        else:
            import cProfile

            with cProfile.Profile() as prof:
                result = asyncio.run(field_run(mission, Path(out)))
            prof.dump_stats(profile)
        wall = time.perf_counter() - start
    s = result.summary
    return {"scenario": scenario.name, "sim_time_s": s["sim_time_s"], "wall_time_s": round(wall, 2),
            "sim_wall_ratio": round(s["sim_time_s"] / wall, 2), "r_s_violated": s["r_s_violated"],
            "compute_ms_p50": s["loop_timing"]["compute_ms_p50"]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def foxglove_viewer(port: int, stop, idle: bool = False, avoid_cpu: int | None = None) -> dict:
    """A viewer on the live view: subscribes to every channel the server advertises and counts what comes
    (the Foxglove WebSocket protocol, websockets package). Runs until ``stop`` is set. ``idle``: under
    SCHED_IDLE, standing in for a Foxglove on another machine (the operator's laptop), whose decoding
    then takes no CPU time from the daemon; ``avoid_cpu``: never on that CPU (the loop's)."""
    import websockets
    import websockets.sync.client as ws_client

    if idle:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # this thread only
    if avoid_cpu is not None:
        os.sched_setaffinity(0, os.sched_getaffinity(0) - {avoid_cpu})  # this thread only

    counts = {"messages": 0, "bytes": 0}
    deadline = time.monotonic() + 30
    while True:
        try:
            ws = ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    with ws:
        next_id = 0
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except websockets.exceptions.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = [{"id": next_id + k, "channelId": c["id"]} for k, c in enumerate(msg["channels"])]
                    next_id += len(subs)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                counts["messages"] += 1
                counts["bytes"] += len(frame)
    return counts


def realtime_once(scenario: Path, bus: str, seconds: float, run_options: list[str], foxglove: bool = False,
                  idle_viewer: bool = False) -> dict:
    import threading

    cli = [sys.executable, "-m", "mamba_hil.cli"]
    port = str(free_port())
    viewer: dict = {}
    with tempfile.TemporaryDirectory() as out:
        sim = None
        args = ["run", "--config", str(scenario), "--runs-dir", out, "--qtm-port", port, *run_options]
        if foxglove:
            view_port = free_port()
            args += ["--foxglove", str(view_port)]
            stop = threading.Event()
            avoid = int(run_options[run_options.index("--loop-cpu") + 1]) if "--loop-cpu" in run_options else None
            watcher = threading.Thread(target=lambda: viewer.update(foxglove_viewer(view_port, stop, idle_viewer, avoid)))
        if bus == "vcan":
            sim = subprocess.Popen([*cli, "sim", "--config", str(scenario), "--qtm-port", port],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(3.0)
        else:
            args.append("--with-sim")
        daemon = subprocess.Popen([*cli, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if foxglove:
            watcher.start()
        time.sleep(seconds)
        daemon.terminate()
        _, err = daemon.communicate(timeout=60)
        if foxglove:
            stop.set()
            watcher.join(timeout=30)
        if sim is not None:
            sim.terminate()
            sim.communicate(timeout=30)
        summary_file = next(Path(out).glob("*/summary.json"), None)
        if summary_file is None:
            raise SystemExit(f"the daemon left no summary: {err[-2000:]}")
        s = json.loads(summary_file.read_text())
    return {"bus": bus, "scenario": scenario.name, "seconds": seconds, "final_state": s["final_state"],
            "stop_reason": s["stop_reason"], "options": run_options, **s["loop_timing"], **s["process"],
            **({"foxglove_viewer": viewer} if foxglove else {})}


def child_main(argv: list[str]) -> int:
    """``--one KIND ...``: one run in the code tree of the current directory, its JSON on stdout."""
    p = argparse.ArgumentParser()
    p.add_argument("kind", choices=tuple(SCENARIOS))
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--bus", default="inprocess")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--profile", type=Path, default=None)
    p.add_argument("--foxglove", action="store_true")
    p.add_argument("--idle-viewer", action="store_true")
    a, run_options = p.parse_known_args(argv)
    sys.path.insert(0, os.getcwd())
    figures = (lockstep_once(a.scenario, a.profile) if a.kind == "lockstep"
               else realtime_once(a.scenario, a.bus, a.seconds, run_options, a.foxglove, a.idle_viewer))
    print(json.dumps(figures))
    return 0


# ----- the benchmark: runs in fresh processes, alternating between code trees ---------------------------

def baseline_tree(ref: str, where: Path | None) -> tuple[Path, Path]:
    """A worktree of ``ref`` and the python of its own venv (made on first use)."""
    commit = subprocess.run(["git", "rev-parse", "--short", f"{ref}^{{commit}}"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout.strip()
    tree = where or Path(tempfile.gettempdir()) / f"mamba-hil-bench-{commit}"
    if not tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), commit], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL)
    python = tree / ".venv" / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(tree / ".venv")], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", "-e", str(tree)], check=True)
    return tree, python


def one_run(label: str, tree: Path, python: Path, kind: str, child_args: list[str]) -> dict:
    before = calibration()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([str(python), str(HERE), "--one", kind, *child_args], cwd=tree, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{label}: the benchmark run failed:\n{proc.stderr[-3000:]}")
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"code": label, **figures, "calibration_s": [before, calibration()]}


def main() -> int:
    if sys.argv[1:2] == ["--one"]:
        return child_main(sys.argv[2:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=tuple(SCENARIOS))
    p.add_argument("--scenario", type=Path, default=None)
    p.add_argument("--bus", choices=("inprocess", "vcan"), default="inprocess")
    p.add_argument("--seconds", type=float, default=60.0, help="realtime: how long the daemon runs")
    p.add_argument("--repeat", type=int, default=1, help="runs of each code tree, alternating")
    p.add_argument("--baseline-ref", default=None, metavar="REF", help="also run the code of this commit")
    p.add_argument("--baseline-dir", type=Path, default=None, help="where its worktree goes (and stays)")
    p.add_argument("--profile", type=Path, default=None, help="lockstep: cProfile of this tree's last run, to OUT")
    p.add_argument("--rt-priority", type=int, default=None, help="realtime: SCHED_FIFO priority (this tree)")
    p.add_argument("--no-gc-freeze", action="store_true", help="realtime: no gc.freeze (this tree)")
    p.add_argument("--busy-wait", action="store_true", help="realtime: spin between ticks (this tree)")
    p.add_argument("--foxglove", action="store_true",
                   help="realtime: the live view on, with a viewer subscribed to every channel (this tree)")
    p.add_argument("--foxglove-pairs", action="store_true",
                   help="realtime: this tree alternately without and with the live view (its cost)")
    p.add_argument("--idle-viewer", action="store_true",
                   help="realtime: the viewer under SCHED_IDLE (a Foxglove on another machine)")
    p.add_argument("--loop-cpu", type=int, default=None,
                   help="realtime: mamba-hil run --loop-cpu CPU (this tree); the viewer stays off that CPU")
    a = p.parse_args()
    scenario = (a.scenario or ROOT / "config" / "scenarios" / SCENARIOS[a.kind]).resolve()
    common = ["--scenario", str(scenario), "--bus", a.bus, "--seconds", str(a.seconds)]
    own = [*(["--rt-priority", str(a.rt_priority)] if a.rt_priority is not None else []),
           *(["--no-gc-freeze"] if a.no_gc_freeze else []), *(["--busy-wait"] if a.busy_wait else []),
           *(["--foxglove"] if a.foxglove else []), *(["--idle-viewer"] if a.idle_viewer else []),
           *(["--loop-cpu", str(a.loop_cpu)] if a.loop_cpu is not None else [])]
    trees = [("this tree", ROOT, Path(sys.executable), own)]
    if a.foxglove_pairs:
        trees = [("this tree", ROOT, Path(sys.executable), own), ("this tree", ROOT, Path(sys.executable), [*own, "--foxglove"])]
    if a.baseline_ref is not None:
        tree, python = baseline_tree(a.baseline_ref, a.baseline_dir)
        trees.insert(0, (a.baseline_ref, tree, python, []))
    runs = []
    for k in range(a.repeat):
        for label, tree, python, options in trees:
            profile = ["--profile", str(a.profile.resolve())] if a.profile and label == "this tree" and k == a.repeat - 1 else []
            runs.append(one_run(label, tree, python, a.kind, [*common, *profile, *options]))
            print(json.dumps(runs[-1]), file=sys.stderr)
    print(json.dumps({"benchmark": a.kind, "runs": runs, "machine": machine()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
