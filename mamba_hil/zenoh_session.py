"""The lab file's ``zenoh`` section as a driver session spec, judged at load time.

The driver (:mod:`drivers.zenoh_settings`) takes its own :class:`SessionSpec` and judges the
effective zenoh config with :mod:`drivers.zenoh_exposure`; the config core (:mod:`mamba_core.config`)
imports no driver. This module of the application, below ``commands/`` and ``runners/`` (both use it),
joins the two: :func:`session_spec` converts, and :func:`check_lab` runs the driver's whole check when a
command loads its configuration, re-raising a refusal as the config error of the lab file, naming the
field (``zenoh.extra.listen/endpoints``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.wire_json import CommandReply, CommandRequest
from drivers.zenoh_settings import Grant, SessionSpec, ZenohSettingsError, build_config
from mamba_core.config import ConfigError, LabConfig
from mamba_core.config.lab import ZenohGrant, ZenohSpec
from mamba_hil.lifecycle import refusal


def _grant(grant: ZenohGrant) -> Grant:
    return Grant(tuple(grant.usernames), tuple(grant.cert_common_names), tuple(grant.interfaces))


def session_spec(zenoh: ZenohSpec, **changes: object) -> SessionSpec:
    """The driver's spec for a lab file's zenoh section (``changes``: e.g. other endpoints)."""
    fields: dict[str, Any] = dict(  # SessionSpec's fields, of their several types
        mode=zenoh.mode, listen=tuple(zenoh.listen), connect=tuple(zenoh.connect),
        multicast_scouting=zenoh.multicast_scouting, gossip_scouting=zenoh.gossip_scouting,
        key_prefix=zenoh.key_prefix, access_control=zenoh.access_control.enabled,
        commanders=_grant(zenoh.access_control.commanders),
        pose_sources=_grant(zenoh.access_control.pose_sources),
        obstacle_sources=_grant(zenoh.access_control.obstacle_sources),
        user=zenoh.auth.user, password_file=zenoh.auth.password_file,
        dictionary_file=zenoh.auth.dictionary_file,
        tls={k: v for k, v in zenoh.tls.model_dump().items() if v is not None} if zenoh.tls.is_set() else {},
        extra=dict(zenoh.extra),
    )
    fields.update(changes)
    return SessionSpec(**fields)


def check_lab(lab: LabConfig, lab_file: Path | str | None, **changes: object) -> SessionSpec:
    """The checked session spec of ``lab``; a ConfigError naming ``lab_file`` and the zenoh field."""
    spec = session_spec(lab.zenoh, **changes)
    try:
        build_config(spec)
    except ZenohSettingsError as exc:
        raise ConfigError(lab_file or "<lab defaults>", f"zenoh.{exc.field}", exc.why) from None
    return spec


def command_answer(command: CommandRequest, state: Callable[[], str], act: Callable[[CommandRequest], bool]) -> CommandReply:
    """Act on ``command`` and say how it went: accepted, or refused in which state."""
    before = state()
    accepted = act(command)
    return CommandReply(command.name, accepted, state(), command.id,
                        None if accepted else refusal(command.name, before))
