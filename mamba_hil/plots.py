"""The three figures of a run, drawn from its log alone (the panels (a), (b), (c) of the paper's
Figs. 6-8): ``trajectory.png``, ``heading.png`` and ``phi0.png``.

Figures are plain :class:`matplotlib.figure.Figure` objects rendered by Agg: no pyplot state, so
drawing is safe from any thread and never opens a window.
"""

from __future__ import annotations

import io
import math
import multiprocessing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log.log_reader import RunLog

FIGURE_NAMES = ("trajectory.png", "heading.png", "phi0.png")
# A value beyond this (m, s, rad) is no lab's, and matplotlib cannot place ticks near 1e308: not drawn
PLOTTABLE_MAX = 1e9
_LEGEND_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}  # off the data
_DPI = 120
_SWITCH_STYLE: dict[str, Any] = {"color": "0.35", "linestyle": "--", "linewidth": 0.9}
_MODE2_SHADE: dict[str, Any] = {"color": "tab:orange", "alpha": 0.08, "linewidth": 0}


def _column(log: RunLog, channel: str, key: str) -> np.ndarray:
    """``log.column``, with numbers beyond PLOTTABLE_MAX as gaps (NaN)."""
    values = log.column(channel, key)
    if values.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            values = np.where(np.abs(values) <= PLOTTABLE_MAX, values, np.nan)
    return values


def _plottable(*values: object) -> bool:
    return all(isinstance(v, (int, float)) and abs(v) <= PLOTTABLE_MAX for v in values)


def _obstacles(mission: dict) -> list[dict]:
    """The mission's obstacles that can be drawn."""
    return [o for o in mission.get("obstacles", []) if _plottable(*o["center"], o["r_s"], o["r_m"])]


def switch_times(log: RunLog) -> np.ndarray:
    """Times of the guidance mode switches: flagged ``switched`` or a change of ``mode``."""
    t = _column(log, ch.GUIDANCE, "t")
    if t.size == 0:
        return t
    flagged = _column(log, ch.GUIDANCE, "switched").astype(bool)
    mode = _column(log, ch.GUIDANCE, "mode")
    changed = np.zeros(t.size, dtype=bool)
    changed[1:] = mode[1:] != mode[:-1]
    return np.unique(t[flagged | changed])


def mode2_spans(log: RunLog) -> list[tuple[float, float]]:
    """(start, end) time intervals during which the guidance was in Mode 2 (obstacle avoidance)."""
    t = _column(log, ch.GUIDANCE, "t")
    in_mode2 = _column(log, ch.GUIDANCE, "mode") == 2
    spans, start = [], None
    for time, active in zip(t, in_mode2, strict=True):
        if active and start is None:
            start = time
        elif not active and start is not None:
            spans.append((start, time))
            start = None
    if start is not None:
        spans.append((start, t[-1]))
    return spans


def cm_track(log: RunLog) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(t, x, y, label) of the best CM trajectory in the log: the plant's truth, else the estimate."""
    if log.count(ch.TRUTH):
        return _column(log, ch.TRUTH, "t"), _column(log, ch.TRUTH, "cm_x"), _column(log, ch.TRUTH, "cm_y"), "true CM"
    return _column(log, ch.CM, "t"), _column(log, ch.CM, "x"), _column(log, ch.CM, "y"), "estimated CM"


def obstacle_positions(obstacle: dict, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a ``/mission`` obstacle's centre is at the times ``t``: its centre, or along its ``track``
    (knots [t, x, y] joined by straight legs, then ``final_velocity``: mamba_core.config.motion)."""
    t = np.asarray(t, dtype=float)
    track = obstacle.get("track")
    if not track:
        cx, cy = obstacle["center"]
        return np.full(t.shape, float(cx)), np.full(t.shape, float(cy))
    knots = np.asarray(track["knots"], dtype=float).reshape(-1, 3)
    vx, vy = track["final_velocity"]
    tt = np.maximum(t, 0.0)
    x = np.interp(tt, knots[:, 0], knots[:, 1])
    y = np.interp(tt, knots[:, 0], knots[:, 2])
    beyond = np.maximum(tt - knots[-1, 0], 0.0)
    return x + vx * beyond, y + vy * beyond


def min_clearance(x: np.ndarray, y: np.ndarray, obstacles: list[dict], t: np.ndarray | None = None) -> float:
    """Smallest distance of the track to any obstacle's safe circle (negative: r_s was violated); a moving
    obstacle is taken where it was at each time of ``t``."""
    best = math.inf
    for obstacle in obstacles:
        if obstacle.get("track") and t is not None:
            cx, cy = obstacle_positions(obstacle, t)
        else:
            cx, cy = obstacle["center"]
        dist = np.hypot(x - cx, y - cy) - obstacle["r_s"]
        if dist.size and np.isfinite(dist).any():
            best = min(best, float(np.nanmin(dist)))
    return best


def _draw_moving_obstacle(ax: Axes, obstacle: dict, t: np.ndarray, x: np.ndarray, y: np.ndarray, first: bool) -> None:
    """A moving obstacle: its track over the run (dotted), and its circles where it was at the closest approach."""
    if not t.size:
        t = np.zeros(1)
    ox, oy = obstacle_positions(obstacle, t)
    ax.plot(ox, oy, color="0.4", linestyle=":", linewidth=1.0, zorder=1, label="obstacle track" if first else None)
    k = 0
    if x.size == t.size and x.size:
        dist = np.hypot(x - ox, y - oy)
        if np.isfinite(dist).any():
            k = int(np.nanargmin(dist))
    center = (float(ox[k]), float(oy[k]))
    ax.add_patch(Circle(center, obstacle["r_s"], facecolor="0.75", edgecolor="0.5", zorder=1,
                        label=r"$r_s$ at the closest approach" if first else None))
    ax.add_patch(Circle(center, obstacle["r_m"], fill=False, edgecolor="0.3", linestyle="--", zorder=1))
    ax.plot(*center, marker="+", color="0.3", zorder=2)
    if x.size:
        ax.plot([x[k], center[0]], [y[k], center[1]], color="0.3", linewidth=0.6, zorder=2)


def trajectory_figure(log: RunLog) -> Figure:
    """(a): the path, the obstacles (r_s grey, r_m dashed), the CM track with start, end and switches."""
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    ax = fig.add_subplot()
    mission = log.mission or {}
    obstacles = _obstacles(mission)
    waypoints = np.asarray(mission.get("waypoints", []), dtype=float).reshape(-1, 2)
    waypoints = waypoints[np.all(np.abs(waypoints) <= PLOTTABLE_MAX, axis=1)]
    if len(waypoints):
        ax.plot(waypoints[:, 0], waypoints[:, 1], color="k", linewidth=1.2, label="path", zorder=2)
    t, x, y, label = cm_track(log)
    moving = [o for o in obstacles if o.get("track")]
    for k, obstacle in enumerate(moving):
        _draw_moving_obstacle(ax, obstacle, t, x, y, first=k == 0)
    for k, obstacle in enumerate(o for o in obstacles if not o.get("track")):
        center = tuple(obstacle["center"])
        ax.add_patch(Circle(center, obstacle["r_s"], facecolor="0.75", edgecolor="0.5", zorder=1,
                            label=r"$r_s$ (safe radius)" if k == 0 else None))
        ax.add_patch(Circle(center, obstacle["r_m"], fill=False, edgecolor="0.3", linestyle="--", zorder=1,
                            label=r"$r_m$ (mode change)" if k == 0 else None))
        ax.plot(*center, marker="+", color="0.3", zorder=2)

    if log.count(ch.TRUTH) and log.count(ch.CM):
        ax.plot(_column(log, ch.CM, "x"), _column(log, ch.CM, "y"), color="tab:cyan", linewidth=0.7,
                label="estimated CM", zorder=3)
    if t.size:
        ax.plot(x, y, color="tab:blue", linewidth=1.2, label=label, zorder=4)
        ax.plot(x[0], y[0], "o", color="tab:green", markersize=7, label="start", zorder=5)
        ax.plot(x[-1], y[-1], "s", color="tab:red", markersize=7, label="end", zorder=5)
        switches = switch_times(log)
        if switches.size:
            ax.plot(np.interp(switches, t, x), np.interp(switches, t, y), "D", color="tab:orange",
                    markersize=5, label="mode switch", zorder=5, linestyle="none")
        clearance = min_clearance(x, y, obstacles, t)
        if math.isfinite(clearance):  # above the axes, off the data
            verdict = "r_s VIOLATED" if clearance < 0 else "r_s respected"
            ax.set_title(f"min clearance to r_s: {clearance:.2f} m ({verdict})", loc="right", fontsize=9,
                         color="tab:red" if clearance < 0 else "black")
    else:
        _no_data(ax, "no CM data in the log")

    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"(a) trajectory, {mission.get('scenario', 'run')}", loc="left")
    ax.grid(True, linewidth=0.4, alpha=0.6)
    _legend(ax, fontsize=8, **_LEGEND_OUTSIDE)
    return fig


def heading_figure(log: RunLog) -> Figure:
    """(b): theta_ref raw, smoothed and filtered and the measured heading, in degrees; with the current's
    correction (docs/guidance.md) in the log, the crab angle there too, and below, one quantity per axis,
    the observer's current estimate [m/s] and the integral LOS offset [m]."""
    t = _column(log, ch.GUIDANCE, "t")
    current = _current(log, t)
    fig = Figure(figsize=(9, 4 if current is None else 7), layout="constrained")
    if current is None:
        axes = [fig.add_subplot()]
    else:
        axes = list(fig.subplots(3, 1, sharex=True, height_ratios=[3, 1.2, 1.2]))
    ax = axes[0]
    control_t = _column(log, ch.CONTROL, "t")
    if not t.size and not control_t.size:
        _no_data(ax, "no guidance or control data in the log")
    series: list[tuple[np.ndarray, np.ndarray, str, dict[str, Any]]] = [
        (t, _column(log, ch.GUIDANCE, "theta_ref_raw"), r"$\theta_{ref}$ raw", {"color": "0.6", "linewidth": 0.8}),
        (t, _column(log, ch.GUIDANCE, "theta_ref_smoothed"), r"$\theta_{ref}$ smoothed", {"color": "tab:blue"}),
        (t, _column(log, ch.GUIDANCE, "theta_ref_filtered"), r"$\theta_{ref}$ filtered",
         {"color": "tab:green", "linestyle": "-."}),
        (control_t, _column(log, ch.CONTROL, "heading"), r"heading $\theta_N$",
         {"color": "tab:red", "linewidth": 0.8, "alpha": 0.8}),
    ]
    anchor = _first_finite(_column(log, ch.GUIDANCE, "theta_ref_smoothed"))
    for times, angles, label, style in series:
        if times.size and angles.shape == times.shape and np.isfinite(angles).any():
            ax.plot(times, np.degrees(_unwrap_near(angles, anchor)), label=label, **style)
    ax.set_ylabel("angle [deg]")
    ax.set_title("(b) heading reference and heading")
    if current is not None:
        crab, estimate, offset = current
        ax.plot(t, np.degrees(crab), color="tab:purple", linewidth=0.9, linestyle=":",
                label="current correction (crab)")
        if estimate is not None:
            axes[1].plot(t, estimate[:, 0], color="tab:brown", linewidth=0.8, label=r"$\hat c_x$")
            axes[1].plot(t, estimate[:, 1], color="tab:olive", linewidth=0.8, label=r"$\hat c_y$")
        else:
            _no_data(axes[1], "no current estimate in the log")
        axes[1].set_ylabel("current estimate\n[m/s]")
        if offset is not None:
            axes[2].plot(t, offset, color="tab:gray", linewidth=0.8, linestyle="--", label=r"$\sigma y_{int}$")
        else:
            _no_data(axes[2], "no integral offset in the log")
        axes[2].set_ylabel("integral LOS offset\n[m]")
    for k, panel in enumerate(axes):
        _mark_switches(panel, log, labelled=k == 0)
        panel.grid(True, linewidth=0.4, alpha=0.6)
        _legend(panel, fontsize=8, **_LEGEND_OUTSIDE)
    axes[-1].set_xlabel("t [s]")
    return fig


def _current(log: RunLog, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None] | None:
    """The current's correction when the log has it: (crab [rad], estimate (n, 2) [m/s] or None,
    integral offset [m] or None)."""
    crab = _column(log, ch.GUIDANCE, "crab")
    if not t.size or crab.shape != t.shape or not np.isfinite(crab).any():
        return None
    estimate = _column(log, ch.GUIDANCE, "current_estimate")
    offset = _column(log, ch.GUIDANCE, "ilos_offset")
    return (crab, estimate if estimate.shape == (t.size, 2) else None,
            offset if offset.shape == t.shape and offset.dtype.kind == "f" else None)


def phi0_figure(log: RunLog) -> Figure:
    """(c): the heading controller's joint offset phi0 in degrees, with its saturation limits."""
    fig = Figure(figsize=(9, 3.4), layout="constrained")
    ax = fig.add_subplot()
    t = _column(log, ch.CONTROL, "t")
    if t.size:
        ax.plot(t, np.degrees(_column(log, ch.CONTROL, "phi0")), color="tab:blue", linewidth=1.0, label=r"$\phi_0$")
    else:
        _no_data(ax, "no control data in the log")
    limit = (log.mission or {}).get("phi0_max_rad")
    if isinstance(limit, (int, float)) and _plottable(limit):
        for sign in (1, -1):
            ax.axhline(sign * math.degrees(limit), color="tab:red", linestyle=":", linewidth=1.0,
                       label=r"$\pm\phi_{0,max}$" if sign > 0 else None)
    _mark_switches(ax, log)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\phi_0$ [deg]")
    ax.set_title(r"(c) heading control input $\phi_0$")
    ax.grid(True, linewidth=0.4, alpha=0.6)
    _legend(ax, fontsize=8, **_LEGEND_OUTSIDE)
    return fig


def prepare() -> None:
    """Load what the first figure would load (fonts, the text layout, the PNG writer): a process that
    draws a run's figures at its end calls it while the run goes on."""
    fig = Figure(figsize=(2, 1), layout="constrained")
    ax = fig.add_subplot()
    ax.plot([0.0, 1.0], [0.0, 1.0], label=r"$\phi_0$")
    ax.set_xlabel("t [s]")
    ax.set_title("prepare")
    ax.legend(fontsize=8)
    fig.savefig(io.BytesIO(), format="png", dpi=_DPI)


def save_figures(log: RunLog, out_dir: Path | str, processes: int = 1) -> list[Path]:
    """Draw the three figures into ``out_dir``; returns their paths.

    With ``processes`` > 1 they are drawn side by side: this process draws its share, forked copies of
    it draw the rest from the log they inherit (no copy of it is sent). Fork only a process that runs no
    other thread (the log writer's process, not the run's)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(draw, out / name) for name, draw in zip(FIGURE_NAMES, (trajectory_figure, heading_figure, phi0_figure), strict=True)]
    shares = [jobs[k::processes] for k in range(max(1, min(processes, len(jobs))))]
    fork = multiprocessing.get_context("fork")
    children = [fork.Process(target=_draw_all, args=(log, share), name=f"draw {share[0][1].name}", daemon=True)
                for share in shares[1:]]
    for child in children:
        child.start()
    _draw_all(log, shares[0])
    for child in children:
        child.join()
    failed = [child.name for child in children if child.exitcode != 0]
    if failed:
        raise RuntimeError(f"{', '.join(failed)}: the drawing process failed (its traceback is on stderr)")
    return [path for _, path in jobs]


def _draw_all(log: RunLog, share: Sequence[tuple[Callable[[RunLog], Figure], Path]]) -> None:
    for draw, path in share:
        draw(log).savefig(path, dpi=_DPI)


def _mark_switches(ax: Axes, log: RunLog, labelled: bool = True) -> None:
    for k, (start, end) in enumerate(mode2_spans(log)):
        if math.isfinite(start) and math.isfinite(end):
            ax.axvspan(start, end, label="Mode 2" if k == 0 and labelled else None, **_MODE2_SHADE)
    for k, time in enumerate(switch_times(log)):
        if math.isfinite(time):
            ax.axvline(time, label="mode switch" if k == 0 and labelled else None, **_SWITCH_STYLE)


def _legend(ax: Axes, **kwargs: object) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _first_finite(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)] if values.size else values
    return float(finite[0]) if finite.size else 0.0


def _unwrap_near(angles: np.ndarray, anchor: float) -> np.ndarray:
    """Continuous angles, shifted by a multiple of 2 pi so they start near ``anchor``.

    Gaps (NaN) are kept; unwrapping runs over the finite samples only."""
    out = np.array(angles, dtype=float)
    finite = np.isfinite(out)
    if not finite.any():
        return out
    unwrapped = np.unwrap(out[finite])
    unwrapped += 2 * math.pi * round((anchor - unwrapped[0]) / (2 * math.pi))
    out[finite] = unwrapped
    return out
