"""The QTM wire format and frame conventions, checked against qtm-rt's parser and QTM's documentation."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from qtm_rt.packet import QRTComponentType, QRTPacket
from scipy.spatial.transform import Rotation

from drivers import qtm_wire as wire
from drivers.qtm_mocap import heading_from_euler, heading_from_matrix, parse_parameters, world_from_qtm
from mamba_core.config.lab import QtmTransform
from mamba_vocabulary.angles import wrap
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import BodyPose, Component
from sim_plant.qtm_server import qtm_from_world


def _data_packet(bodies: list[BodyPose | None], kinds: list[Component]) -> QRTPacket:
    raw = codec.data(123_456_789, 42, [codec.sixd_component(k, bodies) for k in kinds])
    size, kind = wire.HEADER.unpack_from(raw)
    assert size == len(raw) and kind == codec.PacketType.PacketData.value
    return QRTPacket(raw[wire.HEADER.size:])


def test_qtm_rt_parses_all_four_6d_components() -> None:
    rotation = Rotation.from_euler("XYZ", [10.0, -20.0, 135.0], degrees=True).as_matrix()
    body = BodyPose((1.5, -2.5, 300.0), rotation, residual_mm=0.75)
    packet = _data_packet([None, body], sorted(codec.SIXD_COMPONENTS, key=lambda c: c.value))
    assert (packet.timestamp, packet.framenumber) == (123_456_789, 42)
    assert set(packet.components) == {
        QRTComponentType.Component6d, QRTComponentType.Component6dRes,
        QRTComponentType.Component6dEuler, QRTComponentType.Component6dEulerRes,
    }
    info, bodies = packet.get_6d_euler_residual()
    assert info.body_count == 2
    assert all(math.isnan(v) for v in (*bodies[0][0], *bodies[0][1], bodies[0][2].residual))
    position, euler, residual = bodies[1]
    assert position == pytest.approx((1.5, -2.5, 300.0))
    assert tuple(euler) == pytest.approx((10.0, -20.0, 135.0), abs=1e-4)
    assert residual.residual == pytest.approx(0.75)
    _, bodies6d = packet.get_6d()
    matrix = bodies6d[1][1].matrix
    # Column-major, as Qualisys' own clients read it: m[3*col + row].
    assert matrix == pytest.approx(tuple(rotation[r, c] for c in range(3) for r in range(3)), abs=1e-6)


def test_euler_angles_follow_the_qualisys_standard_decomposition() -> None:
    """QTM manual: R = Rx(roll) Ry(pitch) Rz(yaw); pitch = asin(R13), roll = atan2(-R23, R33),
    yaw = atan2(-R12, R11)."""
    rotation = Rotation.from_euler("ZYX", [70.0, 15.0, -25.0], degrees=True).as_matrix()  # arbitrary
    _, bodies = _data_packet([BodyPose((0.0, 0.0, 0.0), rotation)], [Component.Component6dEuler]).get_6d_euler()
    roll, pitch, yaw = bodies[0][1]
    assert pitch == pytest.approx(math.degrees(math.asin(rotation[0, 2])), abs=1e-4)
    assert roll == pytest.approx(math.degrees(math.atan2(-rotation[1, 2], rotation[2, 2])), abs=1e-4)
    assert yaw == pytest.approx(math.degrees(math.atan2(-rotation[0, 1], rotation[0, 0])), abs=1e-4)


def test_planar_heading_is_yaw_and_tilt_does_not_turn_it() -> None:
    assert heading_from_euler(0.0, 0.0, 120.0) == pytest.approx(math.radians(120.0))
    tilted = Rotation.from_euler("XYZ", [8.0, -6.0, 120.0], degrees=True).as_matrix()
    from_matrix = heading_from_matrix(tuple(tilted.flatten(order="F")))
    assert heading_from_euler(8.0, -6.0, 120.0) == pytest.approx(from_matrix, abs=1e-12)
    assert abs(wrap(from_matrix - math.radians(120.0))) < math.radians(2.0)


def test_a_matrix_that_is_not_a_rotation_has_no_heading() -> None:
    assert math.isnan(heading_from_matrix((0.0,) * 9))
    assert math.isnan(heading_from_matrix((3.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)))


def test_world_from_qtm_by_hand() -> None:
    transform = QtmTransform(translation_m=(1.0, 2.0, -0.5), yaw_deg=90.0)
    x, y, z, heading = world_from_qtm((1000.0, 0.0, 500.0), 0.25, transform)
    assert (x, y, z) == pytest.approx((1.0, 3.0, 0.0))
    assert heading == pytest.approx(0.25 + math.pi / 2)


finite = st.floats(-50.0, 50.0)


@given(finite, finite, st.floats(-2.0, 2.0), st.floats(-10.0, 10.0), finite, finite, st.floats(-360.0, 360.0))
def test_world_and_qtm_transforms_are_inverse(x, y, z, heading, tx, ty, yaw_deg) -> None:
    transform = QtmTransform(translation_m=(tx, ty, 0.3), yaw_deg=yaw_deg)
    position_mm, heading_qtm = qtm_from_world((x, y, z, heading), transform)
    back = world_from_qtm(tuple(position_mm), heading_qtm, transform)
    assert back[:3] == pytest.approx((x, y, z), abs=1e-9)
    assert abs(wrap(back[3] - heading)) < 1e-9


def test_parameters_xml_lists_bodies_where_clients_look() -> None:
    text = codec.parameters_xml((1, 28), {"general", "6d"}, 100.0, ["wand", "mamba_head"])
    root = ET.fromstring(text)
    assert root.tag == "QTM_Parameters_Ver_1.28"
    assert [n.text for n in root.findall("*/Body/Name")] == ["wand", "mamba_head"]  # qfly's query
    assert root.find("General/EulerAngles").attrib == {"First": "Roll", "Second": "Pitch", "Third": "Yaw"}
    assert parse_parameters(text, "mamba_head") == (1, 100.0, ())


@pytest.mark.parametrize(
    ("args", "divisor", "frequency", "udp"),
    [
        (["AllFrames", "6DEuler"], 1, None, (None, None)),
        (["FrequencyDivisor:4", "6D", "6DRes"], 4, None, (None, None)),
        (["frequency:10", "udp:5000", "6deulerres"], None, 10, (None, 5000)),
        (["Frequency:10", "UDP:127.0.0.1:5000", "6DEuler"], None, 10, ("127.0.0.1", 5000)),
    ],
)
def test_stream_frames_arguments(args, divisor, frequency, udp) -> None:
    request = codec.parse_stream_frames(args)
    assert (request.divisor, request.frequency_hz, (request.udp_host, request.udp_port)) == (divisor, frequency, udp)


@pytest.mark.parametrize(
    "args",
    [[], ["AllFrames"], ["Sometimes", "6D"], ["Frequency:0", "6D"], ["AllFrames", "2D"],
     ["AllFrames", "UDP:224.0.0.1:5000", "6D"], ["AllFrames", "UDP:255.255.255.255:5000", "6D"],
     ["AllFrames", "UDP:99999", "6D"]],
)
def test_bad_stream_frames_arguments_are_refused(args) -> None:
    with pytest.raises(ValueError):
        codec.parse_stream_frames(args)


def test_nan_for_a_lost_body_in_every_field() -> None:
    raw = codec.sixd_component(Component.Component6d, [None])
    values = np.frombuffer(raw[wire.COMPONENT_HEADER.size + wire.SIXD_HEADER.size:], dtype="<f4")
    assert values.size == 12 and np.isnan(values).all()
