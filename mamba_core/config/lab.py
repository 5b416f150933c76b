"""Schema of a lab file (``config/lab/*.yaml``): where the buses, the mocap and zenoh are."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from mamba_core.config.base import (
    MAX_ITEMS,
    ONE_LINE,
    AngleDeg,
    FilePath,
    Name,
    StrictModel,
    TimeoutS,
    Vec3,
    bounded,
    bounded_int,
    text,
)
from mamba_vocabulary import LostObstacleResponse

MAX_OBSTACLE_BODIES = 16  # obstacle bodies streamed with the robot's (each one's fixes are judged every frame)
MAX_RADIUS_M = 100.0


class CanBusSpec(StrictModel):
    interface: Literal["socketcan", "virtual"] = "socketcan"
    channel: Name = "vcan0"
    bitrate: int = Field(default=1_000_000, ge=10_000, le=1_000_000)  # classic CAN: 10 kbit/s .. 1 Mbit/s
    # Transmit queue (frames) of the in-process bus that stands in for the interface (lockstep, run --with-sim);
    # 10 is Linux's default for a CAN interface. A real one's is set with ip link; run checks it at start.
    txqueuelen: int = Field(default=10, ge=1, le=100_000)


class QtmTransform(StrictModel):
    """World frame from QTM's frame: p_world = Rz(yaw) * p_qtm + translation (SI units)."""

    translation_m: Vec3[Annotated[float, bounded(-10_000.0, 10_000.0)]] = (0.0, 0.0, 0.0)
    yaw_deg: AngleDeg = 0.0


class ObstacleBodySpec(StrictModel):
    """A QTM 6D body that is an obstacle: ``name`` is the body's in QTM and the scenario obstacle's it stands for
    (whose ``center`` says where it is expected at the start, and, in simulation, whose track the emulated QTM
    serves). A radius given here (the body's own size) replaces the scenario's."""

    name: Name
    r_s: Annotated[float, bounded(0.0, MAX_RADIUS_M, low_open=True)] | None = None
    r_o: Annotated[float, bounded(0.0, MAX_RADIUS_M)] | None = None
    r_m: Annotated[float, bounded(0.0, MAX_RADIUS_M, low_open=True)] | None = None

    @model_validator(mode="after")
    def _one_radius(self) -> "ObstacleBodySpec":
        if self.r_s is not None and self.r_o is not None:
            raise ValueError("give at most one of r_s and r_o")
        return self


class ObstacleBodiesSpec(StrictModel):
    """Obstacles tracked by QTM (``lab.qtm.obstacles``, issue 26): streamed with the robot's body; each one's
    position and a velocity estimate from its fixes (mamba_hil.obstacle_tracker)."""

    bodies: list[ObstacleBodySpec] = Field(default=[], max_length=MAX_OBSTACLE_BODIES)
    lost_after_s: TimeoutS = 1.0  # not tracked this long: lost, held where last seen, flagged
    # hold: held where last seen, flagged; stop: the run stops in order (a mocap fault)
    on_lost: Annotated[LostObstacleResponse, Field(strict=False)] = LostObstacleResponse.HOLD
    max_speed_m_s: Annotated[float, bounded(0.01, 5.0)] = 0.5  # a fix that would move a body faster is refused (a teleport)
    velocity_window_s: Annotated[float, bounded(0.1, 10.0)] = 1.0  # the velocity: least-squares slope of the fixes this recent
    still_below_m_s: Annotated[float, bounded(0.0, 1.0)] = 0.01  # an estimate slower than this is a body standing still

    @model_validator(mode="after")
    def _distinct(self) -> "ObstacleBodiesSpec":
        names = [b.name for b in self.bodies]
        for k, name in enumerate(names):
            if name in names[:k]:
                raise ValueError(f"bodies[{k}].name {name!r} is named twice")
        return self


class QtmSpec(StrictModel):
    """Where QTM is and how the daemon streams from it (``lab.qtm``)."""

    host: Annotated[str, text(253), ONE_LINE] = "127.0.0.1"  # a DNS name is at most 253 characters
    port: int = Field(default=22223, ge=1, le=65535)
    body: Name = "mamba_head"
    version: Annotated[str, text(16), ONE_LINE] = "1.25"
    stream_rate_hz: Annotated[float, bounded(0.1, 1000.0)] = 10.0  # rate of poses into the guidance (the lab used 10 Hz)
    components: Literal["6deuler", "6d"] = "6deuler"
    # tcp: frames on the command connection; udp: StreamFrames ... UDP:<port> to a socket the driver owns
    transport: Literal["tcp", "udp"] = "tcp"
    udp_port: int | None = Field(default=None, ge=1, le=65535)  # the driver's UDP port; None: any free one
    world_from_qtm: QtmTransform = QtmTransform()
    reconnect_s: TimeoutS = 1.0
    # Record a QTM measurement alongside every run (take control, new, start; at the stop: stop, save).
    capture: bool = False
    password: Annotated[str, text(256)] = ""  # TakeControl password for capture
    obstacles: ObstacleBodiesSpec = ObstacleBodiesSpec()

    @model_validator(mode="after")
    def _obstacles_are_not_the_robot(self) -> "QtmSpec":
        for k, b in enumerate(self.obstacles.bodies):
            if b.name == self.body:
                raise ValueError(f"obstacles.bodies[{k}].name {b.name!r} is the robot's body")
        return self


class ZenohGrant(StrictModel):
    """Which remote zenoh sessions may put on one protected key (zenoh ACL subject).

    A remote matches when it satisfies every list that is not empty: one of the ``usernames``
    (user/password auth), one of the ``cert_common_names`` (mutual TLS) and arrives on one of the
    network ``interfaces`` (e.g. ``lo``). All three empty: nobody (never zenoh's "everyone").
    """

    usernames: list[Name] = Field(default=[], max_length=MAX_ITEMS)
    cert_common_names: list[Name] = Field(default=[], max_length=MAX_ITEMS)
    interfaces: list[Name] = Field(default=[], max_length=MAX_ITEMS)

    def is_empty(self) -> bool:
        return not (self.usernames or self.cert_common_names or self.interfaces)


class ZenohAccessControl(StrictModel):
    """zenoh access control (default deny): who may command the daemon and inject poses.

    Every session that can connect may read telemetry and poses; puts on ``<prefix>/cmd`` are
    accepted only from ``commanders`` (and queries on ``<prefix>/mission``), on ``<prefix>/mocap/pose`` only
    from ``pose_sources``, on ``<prefix>/obstacles/sensed`` only from ``obstacle_sources``.
    """

    enabled: bool = False
    commanders: ZenohGrant = ZenohGrant()  # also ``<prefix>/mission`` (ctl mission)
    pose_sources: ZenohGrant = ZenohGrant()
    obstacle_sources: ZenohGrant = ZenohGrant()  # puts on ``<prefix>/obstacles/sensed`` (a sonar or camera node)


class ZenohAuth(StrictModel):
    """zenoh user/password authentication (``transport/auth/usrpwd``).

    ``user`` + ``password_file`` are this session's credentials; ``dictionary_file`` (lines
    ``user:password``) lists the credentials this session accepts from others.
    """

    user: Name | None = None
    password_file: FilePath | None = None
    dictionary_file: FilePath | None = None

    @model_validator(mode="after")
    def _user_with_password(self) -> "ZenohAuth":
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file must be given together")
        return self


class ZenohTls(StrictModel):
    """zenoh TLS link settings (``transport/link/tls``) for ``tls/host:port`` endpoints (PEM files)."""

    root_ca_certificate: FilePath | None = None
    listen_certificate: FilePath | None = None
    listen_private_key: FilePath | None = None
    connect_certificate: FilePath | None = None
    connect_private_key: FilePath | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True

    def is_set(self) -> bool:
        return self != ZenohTls()


Endpoint = Annotated[str, text(1024), ONE_LINE]
_KEY_PREFIX = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")


class ZenohSpec(StrictModel):
    """zenoh session settings. Defaults: loopback only, no multicast or gossip scouting.

    A session that can reach or be reached from another machine (an endpoint not on loopback,
    scouting, whatever ``extra`` sets) needs ``access_control.enabled`` and ``auth`` or mutual
    ``tls``: the effective zenoh config is judged when a command loads the file
    (``mamba_hil/zenoh_session.py``), so that no remote machine commands the daemon by default.
    """

    mode: Literal["peer", "client"] = "peer"
    listen: list[Endpoint] = Field(default=["tcp/127.0.0.1:7447"], max_length=MAX_ITEMS)  # fixed: ctl finds the daemon
    connect: list[Endpoint] = Field(default=[], max_length=MAX_ITEMS)
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    key_prefix: Name = "mamba"
    access_control: ZenohAccessControl = ZenohAccessControl()
    auth: ZenohAuth = ZenohAuth()
    tls: ZenohTls = ZenohTls()
    # Raw zenoh config entries {path: value} (e.g. "transport/link/tx/lease"), inserted as JSON5
    # after the typed fields above, so they override them; never access_control, auth or tls.
    extra: dict[Name, object] = Field(default={}, max_length=MAX_ITEMS)

    @field_validator("key_prefix")
    @classmethod
    def _plain_key(cls, value: str) -> str:
        if not _KEY_PREFIX.fullmatch(value):
            raise ValueError("must be a zenoh key without wildcards, e.g. 'mamba' or 'lab/mamba1'")
        return value


MAX_SENSED_SLOTS = 16  # sensed obstacles held at once (each is judged at every guidance update)


class SensedObstaclesSpec(StrictModel):
    """Obstacles another process (a sonar or camera node) publishes on ``<prefix>/obstacles/sensed`` (issue 26):
    each with its sender's timestamp and a position uncertainty; treated as mocap obstacles are, bounded in
    count, rate and staleness (mamba_hil.sensed_obstacles). ``slots`` 0: not listened to."""

    slots: Annotated[int, bounded_int(0, MAX_SENSED_SLOTS)] = 0  # at most this many at once; more are refused
    stale_after_s: TimeoutS = 1.0  # one not sensed again this long is dropped
    max_age_s: Annotated[float, bounded(0.0, 10.0)] = 0.5  # a message stamped this far from the daemon's clock: refused
    max_rate_hz: Annotated[float, bounded(0.1, 100.0)] = 20.0  # messages a second beyond this are refused (a flood)
    sigma_factor: Annotated[float, bounded(0.0, 5.0)] = 2.0  # r_s grows by this many standard deviations of the position
    max_sigma_m: Annotated[float, bounded(0.0, 10.0)] = 1.0  # a position less certain than this is refused
    max_r_s_m: Annotated[float, bounded(0.01, MAX_RADIUS_M)] = 10.0  # a larger safe radius (with its uncertainty) is refused


class LabConfig(StrictModel):
    name: Name = "loopback"
    can: CanBusSpec = CanBusSpec()
    qtm: QtmSpec = QtmSpec()
    pose_source: Literal["qtm", "zenoh"] = "qtm"
    zenoh: ZenohSpec = ZenohSpec()
    runs_dir: FilePath = "runs"
    sensed_obstacles: SensedObstaclesSpec = SensedObstaclesSpec()
