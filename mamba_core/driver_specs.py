"""The robot and lab files as the drivers' own specs, CAN's and QTM's, built here alone (``drivers/`` import
nothing of the daemon)."""

from __future__ import annotations

import uuid
from typing import TYPE_CHECKING

from drivers.joint_spec import CanChannel, JointBusSpec, JointModule
from mamba_core.config.lab import CanBusSpec, QtmSpec
from mamba_core.config.robot import RobotConfig

if TYPE_CHECKING:
    import can

    from drivers.qtm_mocap import QtmDriverSpec

MAX_NODES = 31  # module node IDs 1..31 (drivers/mamba_joints.dbc)


def joint_bus_spec(robot: RobotConfig) -> JointBusSpec:
    return JointBusSpec(
        modules=tuple(JointModule(m.node_id, m.axis, m.joint) for m in robot.modules),
        n_joints=robot.n_joints,
        limit_rad=robot.joints.limit_rad,
        reference_timeout_s=robot.module_watchdog.reference_timeout_s,
    )


def can_channel(spec: CanBusSpec) -> CanChannel:
    return CanChannel(spec.interface, spec.channel, spec.bitrate)


def inprocess_pair(spec: CanBusSpec) -> tuple[can.BusABC, can.BusABC]:
    """Two ends (the simulated robot's, the daemon's) of a new in-process channel at the lab's bit rate: the bus
    of the lockstep run and of ``run --with-sim``. The daemon's end has the lab's transmit queue; the robot's
    end stands for every module's own controller, each with its status frame to send: a queue of one frame
    per possible node (they queue in node order, which is also the order arbitration gives them)."""
    import can  # python-can: only for the commands that open a bus

    channel = f"mamba-hil-{uuid.uuid4().hex[:8]}"
    return (can.Bus(interface="inprocess", channel=channel, bitrate=spec.bitrate, txqueuelen=MAX_NODES),
            can.Bus(interface="inprocess", channel=channel, bitrate=spec.bitrate, txqueuelen=spec.txqueuelen))


def qtm_driver_spec(qtm: QtmSpec, *, port: int | None = None) -> QtmDriverSpec:
    """The lab's ``qtm`` section as the QTM driver's spec (the client's and the capture's); ``port``: another
    than the lab's (an emulator's, on a free port)."""
    from drivers.qtm_mocap import QtmDriverSpec, QtmTransformSpec  # qtm-rt: only for the commands that stream poses

    transform = qtm.world_from_qtm
    return QtmDriverSpec(
        host=qtm.host, port=qtm.port if port is None else port, body=qtm.body, version=qtm.version,
        stream_rate_hz=qtm.stream_rate_hz, components=qtm.components, transport=qtm.transport,
        udp_port=qtm.udp_port, world_from_qtm=QtmTransformSpec(transform.translation_m, transform.yaw_deg),
        reconnect_s=qtm.reconnect_s, obstacle_bodies=tuple(body.name for body in qtm.obstacles.bodies))
