"""``mamba-hil kinematic`` and ``mamba-hil dynamic``: preview a scenario in seconds and print its summary.

``kinematic`` runs the guidance on a constant-speed vehicle whose heading follows the reference
(the level of Theorem 1); ``dynamic`` runs the daemon's control loop on the plant simulator (the
Kelasidi model with the joint servos) in one process, without wires.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

from mamba_core.config import DEFAULT_SCENARIO, Mission, load_mission
from mamba_hil.summary import format_outcome, format_summary, judge
from mamba_vocabulary import Stop, StopReason


def _kinematic(mission: Mission) -> dict:
    """The kinematic vehicle has no lifecycle: it runs until the path end or the scenario's duration."""
    from mamba_hil.runners.kinematic_preview import run_kinematic

    summary = run_kinematic(mission)[0]
    stop = Stop(StopReason.PATH_END if summary["path_end_reached"] else StopReason.DURATION_REACHED)
    summary.update(stop_reason=stop.text, stop=stop.as_dict())
    summary["outcome"] = judge(summary, stop, started=True).as_dict()
    return summary


def _dynamic(mission: Mission) -> dict:
    from mamba_hil.runners.dynamic import run_closed_loop

    return run_closed_loop(mission)[0]


PREVIEWS: dict[str, tuple[str, Callable[[Mission], dict]]] = {
    "kinematic": ("preview a scenario on a kinematic vehicle (seconds, no plant)", _kinematic),
    "dynamic": ("preview a scenario on the dynamic plant (the control loop, no wires)", _dynamic),
}
_OUTPUT = " It prints the run summary; exit status: the run's outcome (the README's table)."
DESCRIPTIONS = {
    "kinematic": "The guidance on a constant-speed vehicle whose heading follows the reference through a first-order "
                 "lag (the level of Theorem 1): tune r_m and the gains in seconds before a wet run." + _OUTPUT,
    "dynamic": "The daemon's control loop on the plant simulator (the Kelasidi model with the joint servos) in one "
               "process, without wires or real time." + _OUTPUT,
}


def register(sub: argparse._SubParsersAction) -> None:
    for name, (text, runner) in PREVIEWS.items():
        p = sub.add_parser(name, help=text, description=DESCRIPTIONS[name])
        p.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario YAML (default: fig7)")
        p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
        p.set_defaults(func=lambda args, runner=runner: run(args, runner))


def run(args: argparse.Namespace, runner: Callable[[Mission], dict]) -> int:
    """Exit status: the run's outcome (``summary["outcome"]``, README "Exit status")."""
    mission = load_mission(args.scenario)
    summary = {"scenario": mission.name, **runner(mission)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"scenario {mission.name}\nended:              {summary['stop_reason']}\n{format_summary(summary)}\n"
              f"{format_outcome(summary['outcome'])}")
    return summary["outcome"]["exit_code"]
