"""``mamba-hil gait``: swim the open-loop gait on the dynamic plant and report its steady motion."""

from __future__ import annotations

import argparse
import json
import math
import sys

from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.config.scenario import ControlSpec, SimSpec
from mamba_hil.arguments import number
from mamba_vocabulary import ExitCode
from sim_plant.gait_study import Gait, characterise
from sim_plant.params import PlantParams
from sim_plant.stability import StepTooLong, check_step

DEFAULT_ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"


MAX_STEPS = 200_000  # --duration-s / --step-s: the study keeps every step (about 180 bytes each)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gait", help="characterise a lateral-undulation gait on the dynamic plant",
                       description="Swim an open-loop lateral-undulation gait on the dynamic plant from rest and "
                                   "print its steady motion, averaged over the last gait cycles: forward speed, "
                                   "turning rate, the CM's lateral amplitude, joint tracking and peak torque.")
    p.add_argument("--alpha-deg", type=number(-90.0, 90.0, "deg"), required=True, help="amplitude alpha (deg)")
    p.add_argument("--omega-deg-s", type=number(0.0, 720.0, "deg/s", low_open=True), required=True,
                   help="angular frequency omega (deg/s)")
    p.add_argument("--delta-deg", type=number(-360.0, 360.0, "deg"), required=True,
                   help="phase offset between joints delta (deg)")
    p.add_argument("--phi0-deg", type=number(-90.0, 90.0, "deg"), default=0.0,
                   help="joint offset phi_0 (deg, + turns clockwise)")
    p.add_argument("--duration-s", type=number(0.0, 3600.0, "s", low_open=True), default=60.0,
                   help="simulated time from rest (default 60 s)")
    p.add_argument("--robot", default=str(DEFAULT_ROBOT), help="robot YAML (default: config/robot/mamba.yaml)")
    p.add_argument("--step-s", type=number(1e-4, 0.1, "s"), default=SimSpec().step_s,
                   help="integrator step (default: sim.step_s; at most the robot's RK4 bound)")
    p.add_argument("--rate-hz", type=number(1.0, 200.0, "Hz"), default=ControlSpec().rate_hz,
                   help="references per second, as the daemon sends them (its control.rate_hz; default %(default)s)")
    p.add_argument("--ideal-servos", action="store_true", help="joints follow the gait exactly (prescribed motion)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot)
    params = PlantParams.from_robot(robot, step_s=args.step_s)
    problem = None
    if args.duration_s / args.step_s > MAX_STEPS:
        problem = f"--duration-s / --step-s = {args.duration_s / args.step_s:.3g} steps: at most {MAX_STEPS}"
    elif not args.ideal_servos:
        try:
            check_step(params)
        except StepTooLong as exc:
            problem = f"--step-s {exc}"
    if problem is not None:
        print(f"mamba-hil gait: {problem}", file=sys.stderr)
        return ExitCode.USAGE
    limit = robot.joints.limit_deg
    if abs(args.alpha_deg) + abs(args.phi0_deg) > limit:
        print(f"mamba-hil gait: note: |alpha| + |phi0| exceeds the joint limit {limit:g} deg; references are clamped",
              file=sys.stderr)
    gait = Gait(
        math.radians(args.alpha_deg), math.radians(args.omega_deg_s), math.radians(args.delta_deg), math.radians(args.phi0_deg)
    )
    try:
        result = characterise(params, gait, args.duration_s, args.ideal_servos, args.rate_hz)
    except ValueError as exc:
        print(f"mamba-hil gait: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    out = {
        "forward_speed_m_s": float(result.forward_speed[0]),
        "turn_rate_deg_s": math.degrees(float(result.turn_rate[0])),
        "cm_lateral_amplitude_m": float(result.cm_lateral_amplitude[0]),
        "joint_tracking_rms_deg": math.degrees(float(result.tracking_rms[0])),
        "peak_joint_torque_nm": float(result.peak_torque[0]),
        "cycles_averaged": result.cycles,
        "ideal_servos": bool(args.ideal_servos),
        "params": params.summary(),
    }
    if not all(math.isfinite(v) for v in out.values() if isinstance(v, float)):
        print("mamba-hil gait: the plant's motion is not finite (NaN): no result", file=sys.stderr)
        return ExitCode.FAULT
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        servos = "ideal (prescribed joint motion)" if args.ideal_servos else "servo P+D, torque-limited"
        print(
            f"gait alpha {args.alpha_deg:g} deg, omega {args.omega_deg_s:g} deg/s, delta {args.delta_deg:g} deg, "
            f"phi0 {args.phi0_deg:g} deg; joints: {servos}; mean over the last {result.cycles} cycles\n"
            f"forward speed:        {out['forward_speed_m_s']:.4f} m/s\n"
            f"turning rate:         {out['turn_rate_deg_s']:+.3f} deg/s\n"
            f"CM lateral amplitude: {out['cm_lateral_amplitude_m']:.4f} m\n"
            f"joint tracking RMS:   {out['joint_tracking_rms_deg']:.2f} deg, peak torque {out['peak_joint_torque_nm']:.2f} N·m"
        )
    return 0
