"""The run summary shared by the kinematic preview, the simulated runs and the daemon, and its verdict.

Accumulated online, one sample at a time, so a long run never has to keep its history in memory. A
sample whose CM is not finite is counted, never used: clearances and cross-track figures come from
finite samples only. :func:`judge` turns a summary and the run's stop into the exit status and the
reasons a run did not do its job (``summary.json`` ``outcome``, the last lines a command prints).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mamba_core.config import Mission, Obstacle
from mamba_hil.guidance_controller import ControlStep
from mamba_hil.obstacles import ObstacleState
from mamba_hil.path import PolylinePath
from mamba_vocabulary import ExitCode, Mode, Stop, StopReason

RETURN_TOLERANCE_M = 0.1
MAX_RECORDS = 256  # obstacles with a record of their own (a sensor may name a new one every second of a long run)
MORE = "(more obstacles)"  # the record that the obstacles beyond MAX_RECORDS share


class RunSummary:
    def __init__(self, path: PolylinePath, obstacles: Sequence[Obstacle], final_window_s: float = 4.0) -> None:
        self.path = path
        # Every obstacle of the run, by name, in the order first met (a mission change adds and removes some:
        # mamba_hil.mission_change); _active: the current mission's, by their index here.
        self.obstacles = list(obstacles)
        self._index = {ob.name: k for k, ob in enumerate(self.obstacles)}
        self._active = list(range(len(self.obstacles)))
        self.final_window_s = final_window_s
        self.min_clearance = [math.inf] * len(self.obstacles)
        self.closest_t = [math.nan] * len(self.obstacles)  # when each obstacle's clearance was smallest
        self.switches: list[dict] = []
        self.max_abs_phi0 = 0.0
        self.samples = 0
        self.non_finite_samples = 0
        self.path_end_reached = False
        self._mode: tuple[int, int | None] | None = None
        self._recent: deque[tuple[float, float]] = deque()  # (t, cross-track) over the final window
        self.t_end = 0.0

    @classmethod
    def for_mission(cls, mission: Mission, path: PolylinePath) -> "RunSummary":
        """The summary of a run of ``mission``: the final cross-track error is the mean over the last gait cycle."""
        return cls(path, mission.obstacles, final_window_s=2 * math.pi / mission.scenario.gait.omega_rad_s)

    def change(self, path: PolylinePath | None, obstacles: Sequence[Obstacle]) -> None:
        """The mission changed (at a safe point, in Mode 1): a new path (None: the same), a new obstacle set. An
        obstacle of a name already met keeps its record (with its new radius from now on); a new one starts
        one; a removed one keeps what it had. The final cross-track window starts anew on a new path."""
        if path is not None and path is not self.path:
            self.path = path
            self._recent.clear()
        active = []
        for ob in obstacles:
            k = self._index.get(ob.name)
            if k is None:
                k = self._new_record(ob)
            else:
                self.obstacles[k] = ob
            active.append(k)
        self._active = active
        self._mode = None if self._mode is None else (self._mode[0], None)

    def _record(self, state: ObstacleState) -> int:
        """The index here of the obstacle named as ``state`` is (a new record the first time)."""
        k = self._index.get(state.name)
        return k if k is not None else self._new_record(Obstacle(state.name, state.position, state.r_s, state.r_m))

    def _new_record(self, ob: Obstacle) -> int:
        """A record for ``ob``; beyond MAX_RECORDS, the one they share (its clearance still judged, r_s_violated
        still told)."""
        if len(self.obstacles) >= MAX_RECORDS:
            more = self._index.get(MORE)
            if more is not None:
                return more
            ob = Obstacle(MORE, ob.center, ob.r_s, ob.r_m)
        self.obstacles.append(ob)
        self.min_clearance.append(math.inf)
        self.closest_t.append(math.nan)
        self._index[ob.name] = len(self.obstacles) - 1
        return len(self.obstacles) - 1

    def add(self, t: float, cm: np.ndarray, step: ControlStep | None, phi0: float | None = None,
            obstacles: Sequence[ObstacleState | None] | None = None) -> None:
        """One sample: the CM (the true one where known) and the control step of that moment. The obstacles
        are where ``obstacles`` has them (what the daemon believed), else where their tracks have them at ``t``
        (the truth; a static obstacle at its centre)."""
        self.samples += 1
        self.t_end = t
        if not (math.isfinite(cm[0]) and math.isfinite(cm[1])):
            self.non_finite_samples += 1
            return
        # per obstacle of the guidance (its index in the step): (record here, where it is, r_s), None: not there
        seen: list[tuple[int, tuple[float, float], float] | None]
        if obstacles is not None:  # what the daemon believed, by name (a sensed obstacle comes and goes)
            seen = [None if o is None else (self._record(o), o.position, o.r_s) for o in obstacles]
        else:
            seen = [(k, self.obstacles[k].position(t), self.obstacles[k].r_s) for k in self._active]
        for item in seen:
            if item is None:
                continue
            k, (x, y), r_s = item
            dist = math.hypot(cm[0] - x, cm[1] - y)
            if dist - r_s < self.min_clearance[k]:
                self.min_clearance[k] = dist - r_s
                self.closest_t[k] = t
        if phi0 is not None:
            self.max_abs_phi0 = max(self.max_abs_phi0, abs(phi0))
        if step is None:
            return
        if phi0 is None:
            self.max_abs_phi0 = max(self.max_abs_phi0, abs(step.phi0))
        self.path_end_reached |= step.finished
        mode = (step.mode, step.obstacle)
        if self._mode is not None and mode != self._mode:
            j = step.obstacle if step.obstacle is not None else self._mode[1]  # the guidance's index
            entry: dict = {"t": round(t, 4), "from": self._mode[0], "to": step.mode, "obstacle": None}
            known = seen[j] if j is not None and j < len(seen) else None  # (a sensed one the truth cannot know)
            if known is not None:
                k, where = known[0], known[1]
                ob = self.obstacles[k]
                dist = math.hypot(cm[0] - where[0], cm[1] - where[1])
                r_m = step.obstacle_r_m if step.obstacle_r_m is not None else ob.r_m  # a moving obstacle's grows
                entry.update(obstacle=ob.name, distance_m=round(dist, 4), inside_r_m=dist < r_m)
            self.switches.append(entry)
        self._mode = mode
        self._recent.append((t, self.path.cross_track(step.segment, cm)))
        while self._recent and self._recent[0][0] < t - self.final_window_s:
            self._recent.popleft()

    def near_misses(self) -> list[dict]:
        """Per obstacle, as MOOS-IvP's encounter reports give them: the closest approach of the CM to its
        centre, that clearance to r_s, when, and whether r_s was entered (None: no finite sample)."""
        out = []
        for ob, clearance, t in zip(self.obstacles, self.min_clearance, self.closest_t, strict=True):
            seen = math.isfinite(clearance)
            out.append({"name": ob.name, "closest_approach_m": round(clearance + ob.r_s, 4) if seen else None,
                        "clearance_m": round(clearance, 4) if seen else None, "t_s": round(t, 3) if seen else None,
                        "r_s_entered": bool(clearance < 0.0) if seen else None})
        return out

    def result(self) -> dict:
        final = self._recent[-1][1] if self._recent else math.nan
        mean = float(np.mean([c for _, c in self._recent])) if self._recent else math.nan
        into_avoidance = [s for s in self.switches if s["to"] == Mode.OBSTACLE_AVOIDANCE]
        return {
            "r_s_violated": any(c < 0.0 for c in self.min_clearance),
            "min_clearance_m": [round(c, 4) for c in self.min_clearance],
            "obstacles": self.near_misses(),
            "mode_switches": self.switches,
            "switches_into_mode2_inside_r_m": all(s.get("inside_r_m", False) for s in into_avoidance),
            "final_cross_track_m": round(final, 4),
            "final_cross_track_mean_m": round(mean, 4),
            "returned_to_path": bool(abs(mean) < RETURN_TOLERANCE_M),
            "max_abs_phi0_deg": round(math.degrees(self.max_abs_phi0), 3),
            "duration_s": round(self.t_end, 3),
            "samples": self.samples,
            "non_finite_samples": self.non_finite_samples,
            "path_end_reached": self.path_end_reached,
        }


@dataclass(frozen=True)
class Outcome:
    """Whether a run did its job: the exit status and, if not, every reason why (one line each)."""

    exit_code: ExitCode
    problems: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {"ok": self.exit_code == ExitCode.OK, "exit_code": int(self.exit_code),
                "exit_name": self.exit_code.name.lower(), "problems": list(self.problems)}


# When several things went wrong, the exit status names the first of these that applies.
_PRECEDENCE = (ExitCode.R_S_VIOLATED, ExitCode.FAULT, ExitCode.ABORTED, ExitCode.NOT_STARTED, ExitCode.INCOMPLETE)


def judge(summary: dict, stop: Stop | None, started: bool) -> Outcome:
    """The verdict on a run from its summary (``r_s_violated``, ``min_clearance_m``, ``non_finite_samples``),
    its stop (None: it never ended by itself) and whether it ever reached the running state."""
    found: list[tuple[ExitCode, str]] = []
    if summary.get("r_s_violated"):
        worst = min(summary["min_clearance_m"])
        found.append((ExitCode.R_S_VIOLATED, f"r_s violated: the CM came {-worst:.3f} m inside a safe radius"))
    if summary.get("non_finite_samples"):
        found.append((ExitCode.FAULT, f"{summary['non_finite_samples']} non-finite CM samples (not used in the figures)"))
    if stop is None:
        found.append((ExitCode.INCOMPLETE, "the run did not end by itself within its time allowance"))
    elif stop.reason.exit_code != ExitCode.OK:
        found.append((stop.reason.exit_code, f"{stop.reason.exit_code.name.lower().replace('_', ' ')}: {stop.text}"))
    # An operator's stop or abort before the start is the operator's choice (systemctl stop between runs).
    if not started and (stop is None or stop.reason not in (StopReason.OPERATOR_STOP, StopReason.OPERATOR_ABORT,
                                                            StopReason.WAIT_TIMEOUT)):
        found.append((ExitCode.NOT_STARTED, "the run never started"))
    if not found:
        return Outcome(ExitCode.OK)
    code = min((c for c, _ in found), key=_PRECEDENCE.index)
    return Outcome(code, tuple(text for _, text in found))


def format_outcome(outcome: dict) -> str:
    """The last lines of a run's report: ``outcome: ok`` or what went wrong (``summary.json`` ``outcome``)."""
    if outcome["ok"]:
        return "outcome:            ok (exit 0)"
    lines = [f"outcome:            FAILED, exit {outcome['exit_code']} ({outcome['exit_name']})"]
    lines += [f"  {p}" for p in outcome["problems"]]
    return "\n".join(lines)


def format_summary(summary: dict) -> str:
    """The few lines a person reads after a run: violation, clearance, switches, cross-track, phi0."""
    lines = [
        f"r_s violated:       {'YES' if summary['r_s_violated'] else 'no'}",
        "min clearance:      " + ", ".join(f"{c:+.3f} m" for c in summary["min_clearance_m"]),
    ]
    for ob in summary.get("obstacles", []):
        if ob["closest_approach_m"] is not None:
            kept = "r_s ENTERED" if ob["r_s_entered"] else "r_s kept"
            lines.append(f"closest approach:   {ob['closest_approach_m']:.3f} m at t = {ob['t_s']:.2f} s from "
                         f"{ob['name']} ({kept})")
    lines.append(f"mode switches:      {len(summary['mode_switches'])}")
    for s in summary["mode_switches"]:
        where = f" at {s['distance_m']:.2f} m from {s['obstacle']}" if s.get("obstacle") else ""
        lines.append(f"  t = {s['t']:7.2f} s  mode {s['from']} -> {s['to']}{where}")
    lines += [
        f"final cross-track:  {summary['final_cross_track_mean_m']:+.3f} m (mean over the last gait cycle)",
        f"max |phi0|:         {summary['max_abs_phi0_deg']:.2f} deg",
    ]
    return "\n".join(lines)
