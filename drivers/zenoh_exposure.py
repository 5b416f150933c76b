"""Whether a zenoh session config reaches beyond this machine, and whether it is then protected.

Pure functions over plain data: the *effective* zenoh config as zenoh itself reports it (a dict of
its top-level sections, read back with ``zenoh.Config.get_json``), never over the fields that a lab
file happened to spell. So whatever route a setting took (typed fields, raw ``extra`` entries in any
path spelling, a whole section as a nested dict, zenoh's own defaults), the judgement is on what
the session will do.

A session is *exposed* when anything makes it reachable from, or makes it reach out to, another
machine: an endpoint whose address is not certainly loopback (``0.0.0.0``, ``::``, a LAN or
multicast address, a host name, an interface other than ``lo``, a serial line or any protocol not
known to be local), multicast scouting, or gossip scouting that may autoconnect to what neighbours
tell it. An exposed session must have zenoh's access control enabled with default deny, and a way
to authenticate the other side: user/password (``transport/auth/usrpwd``, on every link) or mutual TLS
with a root CA to check the other side's certificate against (on ``tls/`` and ``quic/`` links only: a
``tcp/`` endpoint or scouting beside it would let anyone in unauthenticated). A grant by network
interface alone is no authentication and is refused on an exposed session (``lo`` aside).

Layering: this module imports nothing (neither zenoh nor the daemon). ``drivers/zenoh_settings.py``
feeds it the effective config, and the application layer (``mamba_hil/commands``) turns a finding
into the lab file's config error, naming the file and the field, at load time.
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

# zenoh's defaults for settings it reports as null (zenoh 1.x DEFAULT_CONFIG.json5).
_DEFAULT_MODE = "peer"
_DEFAULT_MULTICAST = True
_DEFAULT_GOSSIP = True
_DEFAULT_GOSSIP_AUTOCONNECT = {"router": [], "peer": ["router", "peer"], "client": []}

LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")  # cannot leave the machine
TLS_PROTOCOLS = ("tls", "quic")  # the links that transport/link/tls secures: mutual TLS authenticates these alone
LOOPBACK_INTERFACES = frozenset({"lo"})

# The sections only the typed lab fields may set: ``extra`` must not replace, switch off or
# weaken them. Given as path segments; an ``extra`` path at, below or above one of them is refused.
PROTECTED_PATHS: tuple[tuple[str, ...], ...] = (
    ("access_control",),
    ("transport", "auth"),
    ("transport", "link", "tls"),
    ("adminspace",),  # with write permission, a remote session could rewrite this config
    ("plugins_loading",),
    ("plugins",),  # e.g. a REST or remote-API plugin listening on the network
)

# The top-level sections the judgement reads.
SECTIONS = ("mode", "listen", "connect", "scouting", "transport", "access_control", "adminspace",
            "plugins_loading", "plugins")


@dataclass(frozen=True)
class Finding:
    """One reason: ``path`` is the zenoh config path it is about, ``why`` says what to do; ``protocol``:
    the endpoint's, for an exposure by an endpoint."""

    path: str
    why: str
    protocol: str | None = None


def path_segments(path: str) -> tuple[str, ...]:
    """A zenoh config path as zenoh reads it: '/'-separated, empty segments ignored."""
    return tuple(segment for segment in path.split("/") if segment)


def protected_overlap(path: str) -> str | None:
    """The protected section that an ``extra`` entry at ``path`` would set (at, below or above it)."""
    segments = path_segments(path)
    for protected in PROTECTED_PATHS:
        n = min(len(segments), len(protected))
        if segments[:n] == protected[:n]:
            return "/".join(protected)
    return None


# --- endpoints ---------------------------------------------------------------------------------

_CONFIG_SPLIT = re.compile(r"[;&]")


def endpoint_reach(endpoint: object) -> str | None:
    """None if ``endpoint`` can only reach this machine, else why it may reach another one.

    Anything not certainly local counts as remote: a host name (it may resolve anywhere), an
    address zenoh might read differently than Python (``127.1``), an unknown protocol.
    """
    if not isinstance(endpoint, str):
        return f"{endpoint!r} is not an endpoint string"
    locator, _, config = endpoint.partition("#")
    proto, sep, rest = locator.partition("/")
    if not sep or not rest:
        return f"{endpoint!r} is not of the form proto/address"
    for option in _CONFIG_SPLIT.split(config):
        key, _, value = option.partition("=")
        if key.strip() == "iface" and value.strip() not in LOOPBACK_INTERFACES:
            return f"{endpoint} is bound to the network interface {value.strip()!r}"
    if proto in LOCAL_PROTOCOLS:
        return None
    if proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return f"{endpoint} uses {proto!r}, which may leave this machine"
    address = rest.partition("?")[0]
    host, colon, _port = address.rpartition(":")
    if not colon:
        return f"{endpoint} has no port"
    if host.lower() == "localhost":
        return None
    bracketed = host.startswith("[") and host.endswith("]")
    try:  # IPv6 only in brackets, IPv4 only without: any other spelling is not certainly loopback
        ip = ipaddress.IPv6Address(host[1:-1]) if bracketed else ipaddress.IPv4Address(host)
    except ValueError:
        return f"{endpoint}: {host!r} is not a loopback address (a host name may resolve to any machine)"
    if ip.is_loopback:
        return None
    if ip.is_unspecified:
        return f"{endpoint} listens on every network interface"
    return f"{endpoint} is not on loopback"


def _endpoints(section: Any, mode: str) -> Iterator[Any]:
    """The endpoints of a listen/connect section for ``mode`` (a list, or a per-mode dict)."""
    endpoints = section.get("endpoints") if isinstance(section, Mapping) else None
    if isinstance(endpoints, Mapping):
        endpoints = endpoints.get(mode)
    if endpoints is None:
        return
    if isinstance(endpoints, list):
        yield from endpoints
    else:
        yield endpoints


def _mode(effective: Mapping[str, Any]) -> str:
    mode = effective.get("mode")
    return mode if isinstance(mode, str) else _DEFAULT_MODE


def _get(section: Any, *keys: str) -> Any:
    for key in keys:
        if not isinstance(section, Mapping):
            return None
        section = section.get(key)
    return section


def _per_mode(value: Any, mode: str, default: Any) -> Any:
    if value is None:
        value = default
    if isinstance(value, Mapping):
        value = value.get(mode)
    return value


# --- the judgement -----------------------------------------------------------------------------

def exposures(effective: Mapping[str, Any]) -> list[Finding]:
    """Everything in ``effective`` that makes the session reach, or be reached from, another machine."""
    mode = _mode(effective)
    found = []
    for section in ("listen", "connect"):
        for endpoint in _endpoints(effective.get(section), mode):
            why = endpoint_reach(endpoint)
            if why is not None:
                protocol = endpoint.partition("/")[0] if isinstance(endpoint, str) else None
                found.append(Finding(f"{section}/endpoints", why, protocol))
    scouting = effective.get("scouting")
    multicast = _get(scouting, "multicast", "enabled")
    if multicast is True or (multicast is None and _DEFAULT_MULTICAST):
        found.append(Finding("scouting/multicast/enabled",
                             "multicast scouting announces this session to, and connects it to, other machines"))
    gossip = _get(scouting, "gossip", "enabled")
    autoconnect = _per_mode(_get(scouting, "gossip", "autoconnect"), mode, _DEFAULT_GOSSIP_AUTOCONNECT)
    if (gossip is True or (gossip is None and _DEFAULT_GOSSIP)) and autoconnect not in ([], "", None):
        found.append(Finding("scouting/gossip/enabled",
                             "gossip scouting connects this session to whatever its neighbours announce"))
    return found


def _password_auth(effective: Mapping[str, Any]) -> bool:
    usrpwd = _get(effective.get("transport"), "auth", "usrpwd")
    return isinstance(usrpwd, Mapping) and bool(usrpwd.get("dictionary_file")
                                                or (usrpwd.get("user") and usrpwd.get("password")))


def _mutual_tls(effective: Mapping[str, Any]) -> bool:
    """mTLS with a root CA: without one, nothing says whose certificates to trust."""
    tls = _get(effective.get("transport"), "link", "tls")
    if not isinstance(tls, Mapping) or tls.get("enable_mtls") is not True:
        return False
    root_ca = tls.get("root_ca_certificate")
    return isinstance(root_ca, str) and bool(root_ca.strip())


def _unauthenticated(effective: Mapping[str, Any], exposure: Finding) -> str | None:
    """Why whoever comes in through ``exposure`` is not authenticated (None: they are)."""
    if _password_auth(effective):
        return None
    if not _mutual_tls(effective):
        return "configure authentication: auth (user/password) or tls with enable_mtls and a root_ca_certificate"
    if exposure.protocol not in TLS_PROTOCOLS:
        return ("mutual TLS authenticates tls/ and quic/ links only: use those endpoints (and no scouting), "
                "or auth (user/password)")
    return None


def protection_gaps(effective: Mapping[str, Any]) -> list[Finding]:
    """What an exposed session lacks besides authentication (:func:`refusal` judges that per exposure): ACL with
    default deny, no interface-only grant."""
    acl = effective.get("access_control")
    gaps = []
    if not isinstance(acl, Mapping) or acl.get("enabled") is not True:
        gaps.append(Finding("access_control/enabled", "enable zenoh access_control"))
    elif acl.get("default_permission") != "deny":
        gaps.append(Finding("access_control/default_permission", "access control must deny by default"))
    for subject in (acl.get("subjects") or []) if isinstance(acl, Mapping) else []:
        if not isinstance(subject, Mapping):
            continue
        interfaces = set(subject.get("interfaces") or [])
        if interfaces - LOOPBACK_INTERFACES and not (subject.get("usernames") or subject.get("cert_common_names")):
            gaps.append(Finding(f"access_control/subjects/{subject.get('id')}",
                                "a network interface is no authentication: grant usernames or "
                                "cert_common_names too"))
    return gaps


def refusal(effective: Mapping[str, Any]) -> Finding | None:
    """Why this effective config must not be opened, or None: the first exposure, if unprotected (no access
    control, or nobody authenticated on the way it opens)."""
    exposed = exposures(effective)
    gaps = protection_gaps(effective)
    for exposure in exposed:
        why = gaps[0].why if gaps else _unauthenticated(effective, exposure)
        if why is not None:
            return Finding(exposure.path, f"{exposure.why}: {why} (docs/zenoh.md)")
    return None
