"""A reduced lockstep fault campaign (every fault kind with every one of its lengths, each starting inside
Mode 2 while the robot avoids the obstacle), on a dask LocalCluster of 2 workers: every injected fault
gets its defined outcome in time, with the cause in the log, and the CM stays out of r_s.

The full size is ``tools/fault-campaign``; the figures are in docs/safety.md.
"""

import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.scenario import SimFault
from mamba_hil.runners.fault_campaign import (
    KINDS,
    campaign,
    covering_seeds,
    draw_fault,
    expected_outcome,
    fault_lengths,
    fault_window,
    mode2_span,
)
from mamba_vocabulary import Mode
from mamba_vocabulary import SimFaultKind as K


@pytest.fixture(scope="module")
def mission():
    # 40 s: hil_short's robot is in Mode 2 from about 13.5 s; the faults start in it, with time left for
    # the longest fault (can_random, 10 s) and its outcome.
    m = load_mission(CONFIG_DIR / "scenarios" / "hil_short.yaml")
    return m.with_scenario(m.scenario.model_copy(update={"duration_s": 40.0}))


def Fault(kind, at_s, node=None, length_s=None):
    return SimFault(at_s=at_s, kind=kind, node=node, value=length_s)


def test_expected_outcomes_follow_the_configured_timeouts(mission):
    c, w = mission.scenario.control, mission.robot.module_watchdog
    for kind in (K.POSE_DROPOUT, K.LATENCY_SPIKE):
        assert expected_outcome(Fault(kind, 10.0, length_s=0.2), mission).outcome == "running"
        assert expected_outcome(Fault(kind, 10.0, length_s=1.0), mission).bound_s == c.pose_timeout_s
        assert expected_outcome(Fault(kind, 10.0, length_s=5.0), mission).outcome == "stopping"
    assert expected_outcome(Fault(K.LEAK, 10.0, node=3), mission).outcome == "aborted"
    assert expected_outcome(Fault(K.SILENT, 10.0, node=3), mission).logged == {"module_silent"}
    assert expected_outcome(Fault(K.STUCK, 10.0, node=3), mission).bound_s > c.stuck_joint.window_s
    assert expected_outcome(Fault(K.CAN_BURST, 10.0, length_s=0.5 * w.reference_timeout_s), mission).outcome == "running"
    burst = expected_outcome(Fault(K.CAN_BURST, 10.0, length_s=2 * c.module_timeout_s), mission)
    assert burst.outcome == "stopping" and c.module_timeout_s < burst.bound_s < 2 * c.module_timeout_s


def test_every_kind_is_drawn_and_stuck_joints_are_horizontal(mission):
    faults = [draw_fault(seed, mission, 6.0, 10.0) for seed in range(3 * len(KINDS))]
    assert {f.kind for f in faults} == set(KINDS)
    horizontal = {m.node_id for m in mission.robot.horizontal_modules()}
    assert all(f.node in horizontal for f in faults if f.kind is K.STUCK)
    assert all(6.0 <= f.at_s <= 10.0 for f in faults)


def test_covering_seeds_run_every_kind_with_every_length_inside_mode2(mission):
    window = fault_window(mission)
    t_in, t_out = mode2_span(mission)
    assert t_in < window[0] < window[1] < t_out
    faults = [draw_fault(seed, mission, *window) for seed in covering_seeds(mission)]
    rows = {(f.kind, f.value) for f in faults}
    assert len(rows) == len(faults) == sum(len(fault_lengths(k, mission)) for k in KINDS)
    assert {("can_burst", 0.1), ("can_burst", 0.6)} <= {(k, round(x, 6)) for k, x in rows if x is not None}
    assert all(window[0] <= f.at_s <= window[1] for f in faults)


def test_a_reduced_campaign_has_no_violation(mission):
    seeds = covering_seeds(mission)
    counts, outcomes = campaign(mission, seeds, workers=2)
    report = [(o.seed, o.fault, o.observed, o.delay_s, o.mode_at_fault, o.violations) for o in outcomes if not o.as_expected]
    assert counts["violations"] == 0, report
    assert counts["runs"] == len(seeds) == counts["outcomes_as_expected"]
    assert set(counts["by_kind_and_length"].values()) == {1}
    assert all(o.mode_at_fault == Mode.OBSTACLE_AVOIDANCE for o in outcomes)  # also a violation otherwise
