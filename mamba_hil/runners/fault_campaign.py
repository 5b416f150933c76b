"""Lockstep fault campaigns: many seeded runs, one injected fault each, every outcome checked.

Each run is the field run of :mod:`mamba_hil.runners.lockstep` (real drivers, lockstep) on a scenario, with one
fault while the robot avoids the obstacle, given to the run as its scenario's one ``sim.faults`` entry
(:class:`mamba_core.config.scenario.SimFault`: the simulated robot applies it as it applies a rehearsal's):
the fault starts inside Mode 2, whose span is taken from a
fault-free closed loop of the same mission (the daemon's control loop on the plant) and checked in each
run's own log. The kind cycles with the seed (any ``len(KINDS)`` consecutive seeds cover every kind), the
length with the seed's round (``seed // len(KINDS)``: :func:`covering_seeds` runs every kind with every
length once); the time and module are drawn from the seed. The runs go in parallel on the sweep's dask
cluster (:mod:`mamba_hil.sweep.cluster`). The kinds:

* ``pose_dropout``: the head body is lost for a length on either side of both pose timeouts;
* ``latency_spike``: the mocap stream stalls for such a length, then delivers the frames late;
* ``leak``, ``over_temperature``, ``silent``: a module fault (emulated firmware: fault bits, no status);
* ``stuck``: a horizontal joint locks (no fault bit: the daemon must see it in the measured angles);
* ``can_burst``: every CAN frame lost, both ways, for a length around the modules' reference timeout
  and the daemon's module timeout;
* ``can_random``: a fifth of the CAN frames lost at random for ten seconds.

The expected outcome is the one the daemon and the modules define (``control`` timeouts,
``fault_response``, ``module_watchdog``), checked from the run log within its bound, together with the
fault entry that names the cause; the true CM must never enter r_s while the guidance is active; and
no module may have received a reference out of the joint limits (or a repeated one), by its own decoding
of the bus frames.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mamba_core.config import Mission
from mamba_core.config.scenario import SimFault
from mamba_hil.run_log import log_reader
from mamba_hil.runners.dynamic import run_closed_loop
from mamba_hil.runners.lockstep import field_run
from mamba_hil.sweep.cluster import dask_client
from mamba_vocabulary import FaultKind, Mode, StopReason
from mamba_vocabulary import SimFaultKind as K
from sim_plant.joint_modules import INJECTABLE

POSE_FAULTS = (K.POSE_DROPOUT, K.LATENCY_SPIKE)
MODULE_FAULTS = tuple(INJECTABLE)  # the daemon logs each on /faults as its kind's reported_as
BUS_FAULTS = (K.CAN_BURST, K.CAN_RANDOM)
KINDS = (*POSE_FAULTS, *MODULE_FAULTS, *BUS_FAULTS)
RANDOM_LOSS_S = 10.0
TICK_SLACK_S = 0.05  # the outcome's time is read at control ticks (20 ms) and status frames
MODE2_MARGIN_S = 1.0  # a fault starts this far inside the fault-free run's Mode 2 span (the lockstep run's
# mocap and bus delays shift its switches by fractions of a second)


@dataclass(frozen=True)
class Expectation:
    outcome: str  # "running", "pose_timeout", "stopping" or "aborted"
    bound_s: float | None  # within how long after the fault starts (None: nothing must happen)
    logged: frozenset[str] = frozenset()  # /faults kinds of which one must name the cause


@dataclass
class RunOutcome:
    seed: int
    fault: SimFault
    expected: str
    observed: str
    delay_s: float | None
    bound_s: float | None
    min_clearance_m: float
    mode_at_fault: int | None  # the guidance mode in force when the fault started (from the run's log)
    violations: list[str] = field(default_factory=list)

    @property
    def as_expected(self) -> bool:
        return not self.violations


def fault_lengths(kind: K, mission: Mission) -> tuple[float | None, ...]:
    """The lengths a kind is run with (the rows of docs/safety.md's campaign table); (None,) for the module faults."""
    c, r = mission.scenario.control, mission.robot
    if kind in POSE_FAULTS:  # on both sides of both timeouts
        return (0.5 * c.pose_timeout_s, 1.5 * c.pose_timeout_s, 0.9 * c.pose_lost_timeout_s, 1.5 * c.pose_lost_timeout_s)
    if kind is K.CAN_BURST:  # below the modules' reference timeout, between it and the module timeout, beyond
        ref_timeout = r.module_watchdog.reference_timeout_s
        return (0.5 * ref_timeout, 0.5 * (ref_timeout + c.module_timeout_s), 2.0 * c.module_timeout_s)
    if kind is K.CAN_RANDOM:
        return (RANDOM_LOSS_S,)
    return (None,)


def covering_seeds(mission: Mission) -> list[int]:
    """The fewest seeds that run every kind with every one of its lengths."""
    return sorted(k + len(KINDS) * i for k, kind in enumerate(KINDS) for i in range(len(fault_lengths(kind, mission))))


def draw_fault(seed: int, mission: Mission, t_start: float, t_end: float) -> SimFault:
    rng = np.random.default_rng(seed)
    r = mission.robot
    kind = KINDS[seed % len(KINDS)]
    t = float(rng.uniform(t_start, t_end))
    lengths = fault_lengths(kind, mission)
    length = lengths[(seed // len(KINDS)) % len(lengths)]
    if length is not None:
        return SimFault(at_s=t, kind=kind, value=float(length))
    modules = r.horizontal_modules() if kind.horizontal else r.modules  # a vertical joint has nothing to lock
    return SimFault(at_s=t, kind=kind, node=int(rng.choice([m.node_id for m in modules])))


def expected_outcome(fault: SimFault, mission: Mission) -> Expectation:
    c, r = mission.scenario.control, mission.robot
    status_period = 1.0 / r.can.status_rate_hz
    if fault.kind in POSE_FAULTS:
        assert fault.value is not None  # a pose fault's length (SimFault's validator)
        if fault.value >= c.pose_lost_timeout_s:
            return Expectation("stopping", c.pose_lost_timeout_s, frozenset({FaultKind.POSE_TIMEOUT}))
        if fault.value >= c.pose_timeout_s:
            return Expectation("pose_timeout", c.pose_timeout_s, frozenset({FaultKind.POSE_TIMEOUT}))
        return Expectation("running", None)
    if fault.kind is K.CAN_RANDOM:
        return Expectation("running", None)
    if fault.kind is K.CAN_BURST:
        assert fault.value is not None  # a burst's length (SimFault's validator)
        if fault.value < c.module_timeout_s:
            # Beyond reference_timeout_s the modules hold and flag it, but each status they send in the burst
            # is lost with it, and the first reference after it reaches them before their next status.
            return Expectation("running", None)
        return Expectation("stopping", c.module_timeout_s + 2 * status_period,
                           frozenset({FaultKind.MODULE_SILENT, FaultKind.REFERENCE_TIMEOUT}))
    reported = fault.kind.reported_as
    assert reported is not None  # the module faults are reported as a fault of their own
    response = getattr(c.fault_response, reported)
    delay = {FaultKind.MODULE_SILENT: c.module_timeout_s, FaultKind.JOINT_STUCK: c.stuck_joint.window_s}.get(reported, 0.0)
    state = "aborted" if response == "abort" else "stopping"
    return Expectation(state, delay + 2 * status_period, frozenset({reported}))


def observe(log: log_reader.RunLog, fault: SimFault) -> tuple[str, float | None]:
    """The first reaction after the fault, and its delay (measured from the last valid pose for pose faults)."""
    # StopReason(value) is a lookup by value: mypy takes the members' __new__ (value, exit_code, ...) for its
    # signature
    states = [m for m in log.channel("/state")
              if m["t"] >= fault.at_s and not ("stop" in m and StopReason(m["stop"]).mission_end)]  # type: ignore[call-arg]
    if fault.kind in POSE_FAULTS:
        # The daemon's timeouts run from the last valid pose it received; one captured just before the
        # fault may arrive (be logged) a tick after fault.at_s, so look for it before the reaction itself.
        def since_last_valid(t: float) -> float:
            return t - max((m["t"] for m in log.channel("/pose") if m["valid"] and m["t"] <= t), default=fault.at_s)

        stopping = next((m for m in states if m["state"] == "stopping" and m.get("stop") == StopReason.POSE_LOST), None)
        if stopping is not None:
            return "stopping", since_last_valid(stopping["t"])
        warn = next((f for f in log.channel("/faults") if f["kind"] == FaultKind.POSE_TIMEOUT and f["t"] >= fault.at_s), None)
        if warn is not None:
            return "pose_timeout", since_last_valid(warn["t"])
        return "running", None
    reaction = next((m for m in states if m["state"] in ("stopping", "aborted")), None)
    if reaction is None:
        return "running", None
    return reaction["state"], reaction["t"] - fault.at_s


def with_faults(mission: Mission, *faults: SimFault) -> Mission:
    """``mission`` with ``faults`` as its scenario's ``sim.faults`` (checked against its robot and run)."""
    s = mission.scenario
    return mission.with_scenario(s.model_copy(update={"sim": s.sim.model_copy(update={"faults": list(faults)})}))


def mode2_span(mission: Mission) -> tuple[float, float]:
    """When the fault-free closed loop of ``mission`` is in Mode 2 (first span; to the end if it never leaves)."""
    switches = run_closed_loop(mission)[0]["mode_switches"]
    t_in = next((s["t"] for s in switches if s["to"] == Mode.OBSTACLE_AVOIDANCE), None)
    if t_in is None:
        raise ValueError(f"{mission.name}: the robot never enters Mode 2: no obstacle to avoid within the mission")
    t_out = next((s["t"] for s in switches if s["from"] == Mode.OBSTACLE_AVOIDANCE and s["t"] > t_in),
                 mission.scenario.duration_s)
    return t_in, t_out


def fault_window(mission: Mission) -> tuple[float, float]:
    """Where a fault may start: inside Mode 2, early enough for the longest fault and its outcome to
    show before the mission ends."""
    t_in, t_out = mode2_span(mission)
    start = max(t_in + MODE2_MARGIN_S, mission.scenario.control.start_ramp_s + 5.0)
    end = min(t_out - MODE2_MARGIN_S, mission.scenario.duration_s - 10.0 - RANDOM_LOSS_S)
    if end <= start:
        raise ValueError(f"{mission.name}: Mode 2 spans {t_in:.1f}-{t_out:.1f} s of {mission.scenario.duration_s:g} s: "
                         f"no room for a fault and its outcome (lengthen duration_s)")
    return start, end


def _mode_at(log: log_reader.RunLog, t: float) -> int | None:
    return next((m["mode"] for m in reversed(log.channel("/guidance")) if m["t"] <= t), None)


def run_one(mission: Mission, seed: int, window: tuple[float, float]) -> RunOutcome:
    fault = draw_fault(seed, mission, *window)
    with tempfile.TemporaryDirectory(prefix="mamba-hil-fault-") as runs:
        result = asyncio.run(field_run(with_faults(mission, fault), Path(runs), figures=False))
        log = log_reader.load(result.run_dir)
    mode = _mode_at(log, fault.at_s)
    expected = expected_outcome(fault, mission)
    observed, delay = observe(log, fault)
    violations = []
    if observed != expected.outcome:
        violations.append(f"expected {expected.outcome}, observed {observed}")
    elif expected.bound_s is not None and delay is not None and delay > expected.bound_s + TICK_SLACK_S:
        violations.append(f"{observed} after {delay:.3f} s, bound {expected.bound_s:.3f} s")
    logged = {f["kind"] for f in log.channel("/faults") if f["t"] >= fault.at_s}
    if expected.logged and not expected.logged & logged:
        violations.append(f"no /faults entry of {sorted(expected.logged)} (logged: {sorted(logged)})")
    clearance = min(result.summary["min_clearance_m"]) if result.summary["min_clearance_m"] else math.inf
    if result.summary["r_s_violated"]:
        violations.append(f"the CM entered r_s (clearance {clearance:.3f} m)")
    if result.summary["modules"]["rejected"]:  # judged by the modules, from the frames on the bus
        violations.append(f"{result.summary['modules']['rejected']} references reached a module out of range or repeated")
    if not log.complete:
        violations.append("the log is not complete")
    if mode != Mode.OBSTACLE_AVOIDANCE:
        violations.append(f"the fault started in mode {mode}, not in Mode 2")
    return RunOutcome(seed, fault, expected.outcome, observed, delay, expected.bound_s, clearance, mode, violations)


def campaign(mission: Mission, seeds, *, workers: int | None = None,
             scheduler: str | None = None) -> tuple[dict, list[RunOutcome]]:
    """Run every seed in parallel on a dask cluster; the counts for docs/safety.md and each run's outcome."""
    window = fault_window(mission)
    with dask_client(scheduler, workers) as client:
        futures = [client.submit(run_one, mission, seed, window, key=f"fault-seed-{seed}", pure=False) for seed in seeds]
        outcomes = client.gather(futures)
    counts = {
        "runs": len(outcomes),
        "faults_injected": len(outcomes),
        "by_kind": {k: sum(o.fault.kind == k for o in outcomes) for k in KINDS},
        "by_kind_and_length": {f"{k} {length:g} s" if length is not None else k:
                               sum(o.fault.kind == k and o.fault.value == length for o in outcomes)
                               for k in KINDS for length in fault_lengths(k, mission)},
        "window_s": [round(window[0], 2), round(window[1], 2)],
        "outcomes_as_expected": sum(o.as_expected for o in outcomes),
        "violations": sum(len(o.violations) for o in outcomes),
        "r_s_entered": sum(any("r_s" in v for v in o.violations) for o in outcomes),
    }
    return counts, outcomes
