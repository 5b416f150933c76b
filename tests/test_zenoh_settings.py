"""From the lab file's zenoh section to zenoh's config, judged on the effective config.

Whatever makes a session reach beyond loopback (an endpoint in any spelling, from the typed fields
or from ``extra`` in any path form, scouting) is refused unless access control and authentication
are on; ``extra`` never touches the access-control, auth or TLS sections. Hypothesis generates the
settings; the oracle is the address families they are drawn from, not the code under test.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.zenoh_exposure import endpoint_reach
from drivers.zenoh_link import ZenohLink
from drivers.zenoh_settings import SessionSpec, ZenohKeys, access_control_section, build_config, zenoh_entries
from mamba_core.config import CONFIG_DIR, ConfigError, LabConfig, load_lab
from mamba_core.config.lab import ZenohSpec
from mamba_core.config.loader import validate
from mamba_hil.zenoh_session import check_lab, session_spec

LAB = Path("lab.yaml")
PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def spec(**fields) -> ZenohSpec:
    return validate(ZenohSpec, fields, LAB)


def check(**fields) -> SessionSpec:
    """The load-time check of a lab file whose zenoh section is ``fields``."""
    return check_lab(LabConfig(zenoh=spec(**fields)), LAB)


@pytest.fixture(scope="module")
def users(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("zenoh-users") / "users.txt"
    path.write_text("operator:op-secret\n")
    return str(path)


@pytest.fixture(scope="module")
def root_ca(tmp_path_factory) -> str:
    """A file in the form of a PEM root CA (the load-time check reads the form; zenoh reads the certificate)."""
    path = tmp_path_factory.mktemp("pki") / "ca.pem"
    path.write_text("-----BEGIN CERTIFICATE-----\nMIIBszCCAVmgAwIBAgIU\n-----END CERTIFICATE-----\n")
    return str(path)


def protected(users: str, **fields) -> dict:
    """``fields`` with access control and authentication on."""
    return {"access_control": {"enabled": True, "commanders": {"usernames": ["operator"]}},
            "auth": {"dictionary_file": users}, **fields}


@pytest.mark.parametrize("lab", sorted((CONFIG_DIR / "lab").glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_lab_files_stay_on_loopback_without_scouting(lab):
    config = build_config(check_lab(load_lab(lab), lab))
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("scouting/gossip/enabled") == "false"
    for key in ("listen/endpoints", "connect/endpoints"):
        for endpoint in json.loads(config.get_json(key)):
            host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
            assert ipaddress.ip_address(host).is_loopback, endpoint


def test_default_spec_maps_onto_zenoh_keys_zenoh_accepts():
    config = build_config(SessionSpec())
    assert config.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("mode") == '"peer"'
    assert '"enabled":false' in config.get_json("access_control")


# --- the examples of issue 11 ------------------------------------------------------------------

@pytest.mark.parametrize("fields, field", [
    ({"listen": ["tcp/0.0.0.0:7447"]}, "zenoh.listen"),
    ({"listen": ["tcp/[::]:7447"]}, "zenoh.listen"),
    ({"connect": ["tls/192.168.0.20:7447"]}, "zenoh.connect"),
    ({"connect": ["tcp/robot-pc.lab:7447"]}, "zenoh.connect"),
    ({"multicast_scouting": True}, "zenoh.multicast_scouting"),
    ({"gossip_scouting": True}, "zenoh.gossip_scouting"),
    ({"extra": {"listen/endpoints": ["tcp/0.0.0.0:7448"]}}, "zenoh.extra.listen/endpoints"),
    ({"extra": {"scouting/multicast/enabled": True}}, "zenoh.extra.scouting/multicast/enabled"),
    ({"extra": {"scouting": {"timeout": 3000}}}, "zenoh.extra.scouting"),  # a section reset to zenoh's defaults
    ({"extra": {"scouting/multicast": {"ttl": 1}}}, "zenoh.extra.scouting/multicast"),  # enabled: zenoh's default
    ({"extra": {"scouting/gossip": {"multihop": False}}}, "zenoh.extra.scouting/gossip"),
])
def test_what_reaches_beyond_loopback_is_refused_without_access_control_and_auth(fields, field, users):
    with pytest.raises(ConfigError) as refused:
        check(**fields)
    assert refused.value.field == field and str(refused.value).startswith("lab.yaml: ")
    assert "\n" not in str(refused.value)
    with pytest.raises(ConfigError, match="authentication"):  # access control alone is not enough
        check(**fields, access_control={"enabled": True})
    check(**protected(users, **fields))


def test_mutual_tls_is_authentication_too(root_ca):
    check(listen=["tls/0.0.0.0:7447", "quic/0.0.0.0:7448"], access_control={"enabled": True},
          tls={"root_ca_certificate": root_ca, "enable_mtls": True,
               "listen_certificate": "/pki/d.pem", "listen_private_key": "/pki/d.key"})


@pytest.mark.parametrize("root_ca_file", [None, "missing", "no certificate"])
def test_mutual_tls_without_a_root_ca_is_no_authentication(tmp_path, root_ca_file):
    """Nothing to check a certificate against: refused at load, naming the field (a missing or certificate-less
    root CA file passed before: zenoh found out only when it opened the link)."""
    tls = {"enable_mtls": True, "listen_certificate": "/pki/d.pem", "listen_private_key": "/pki/d.key"}
    if root_ca_file is not None:
        tls["root_ca_certificate"] = str(tmp_path / "ca.pem")
    if root_ca_file == "no certificate":
        (tmp_path / "ca.pem").write_text("-----BEGIN PRIVATE KEY-----\n")
    with pytest.raises(ConfigError) as refused:
        check(listen=["tls/0.0.0.0:7447"], access_control={"enabled": True}, tls=tls)
    if root_ca_file is None:
        assert refused.value.field == "zenoh.listen" and "root_ca_certificate" in str(refused.value)
    else:
        assert refused.value.field == "zenoh.tls.root_ca_certificate"
    assert "\n" not in str(refused.value)


@pytest.mark.parametrize("exposure", [{"listen": ["tcp/0.0.0.0:7447"]}, {"listen": ["tls/0.0.0.0:7447", "ws/0.0.0.0:8000"]},
                                      {"connect": ["udp/192.168.0.20:7447"]}, {"multicast_scouting": True}])
def test_mutual_tls_authenticates_only_the_links_tls_secures(root_ca, users, exposure):
    """transport/link/tls secures tls/ and quic/ links: a tcp/, udp/ or ws/ endpoint or scouting beside
    mutual TLS lets anyone in unauthenticated (accepted before); user/password covers every link."""
    mtls = {"root_ca_certificate": root_ca, "enable_mtls": True}
    with pytest.raises(ConfigError, match="mutual TLS authenticates tls/ and quic/ links only") as refused:
        check(access_control={"enabled": True}, tls=mtls, **exposure)
    assert refused.value.field == f"zenoh.{next(iter(exposure))}"
    check(**protected(users, tls=mtls, **exposure))


def test_a_grant_by_network_interface_alone_is_refused_on_an_exposed_session(users):
    with pytest.raises(ConfigError, match="no authentication") as refused:
        check(**protected(users, listen=["tcp/0.0.0.0:7447"]) | {
            "access_control": {"enabled": True, "commanders": {"interfaces": ["eth0"]}}})
    assert refused.value.field == "zenoh.listen"
    check(access_control={"enabled": True, "commanders": {"interfaces": ["lo"]}})  # loopback only: fine


@pytest.mark.parametrize("endpoint", ["tcp/localhost:7447", "tcp/[::1]:7447", "tcp/127.0.0.2:1",
                                      "unixsock-stream//tmp/mamba.sock", "tcp/127.0.0.1:7447#iface=lo"])
def test_loopback_endpoints_need_no_access_control(endpoint):
    assert check(listen=[endpoint]).listen == (endpoint,)


@pytest.mark.parametrize("fields", [
    {"listen": ["7447"]},
    {"key_prefix": "mamba/*"},
    {"key_prefix": "/mamba"},
    {"key_prefix": ""},
    {"auth": {"user": "daemon"}},
    {"access_control": {"enabled": True, "commanders": {"users": ["x"]}}},
    {"extra": {"no/such/key": 1}},
])
def test_bad_zenoh_fields_are_config_errors(fields):
    with pytest.raises(ConfigError, match="zenoh|key_prefix|auth|access_control"):
        check(**fields)


# --- generated endpoints -----------------------------------------------------------------------

_PORT = st.integers(0, 65535)
_LOOPBACK_HOSTS = st.one_of(
    st.builds(lambda a, b, c: f"127.{a}.{b}.{c}", st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
    st.sampled_from(["[::1]", "localhost", "LOCALHOST", "[0:0:0:0:0:0:0:1]"]),
)
TRICKY_REMOTE_HOSTS = ["0.0.0.0", "[::]", "224.0.0.224", "[ff02::1]", "robot-pc.lab", "127.1", "127.0.0.1.nip.io",
                       "[::ffff:127.0.0.1]", "localhost.", "localhost.example.com", "[fe80::1%eth0]", "10.0.0.2",
                       "0x7f000001", "2130706433", "127.0.0.1 ", "[127.0.0.1]"]
_REMOTE_HOSTS = st.one_of(
    st.sampled_from(TRICKY_REMOTE_HOSTS),
    st.ip_addresses(v=4).filter(lambda ip: not ip.is_loopback).map(str),
    st.ip_addresses(v=6).filter(lambda ip: not ip.is_loopback).map(lambda ip: f"[{ip}]"),
    st.from_regex(r"[a-z][a-z0-9-]{0,20}(\.[a-z][a-z0-9-]{0,10}){0,3}", fullmatch=True)
    .filter(lambda h: h != "localhost"),
)
_PROTO = st.sampled_from(["tcp", "udp", "tls", "quic"])
_SUFFIX = st.sampled_from(["", "?prio=1-7", "#rel=1"])


@st.composite
def endpoints(draw, hosts):
    return f"{draw(_PROTO)}/{draw(hosts)}:{draw(_PORT)}{draw(_SUFFIX)}"


_REMOTE_ENDPOINTS = st.one_of(
    endpoints(_REMOTE_HOSTS),
    endpoints(_LOOPBACK_HOSTS).map(lambda e: e.split("#")[0] + "#iface=eth0"),
    st.sampled_from(["serial//dev/ttyUSB0#baudrate=115200", "vsock/VMADDR_CID_ANY:7447", "ws/0.0.0.0:8000"]),
)


@given(st.lists(endpoints(_LOOPBACK_HOSTS), max_size=3), st.lists(endpoints(_LOOPBACK_HOSTS), max_size=3))
@PROPERTY
def test_any_loopback_spelling_is_judged_local(listen, connect):
    for endpoint in listen + connect:
        assert endpoint_reach(endpoint) is None, endpoint


@pytest.mark.parametrize("host", TRICKY_REMOTE_HOSTS)
def test_spellings_that_are_not_certainly_loopback_count_as_remote(host):
    with pytest.raises(ConfigError) as refused:
        check(listen=[f"tcp/{host}:7447"])
    assert refused.value.field == "zenoh.listen"


@given(remote=_REMOTE_ENDPOINTS, local=st.lists(endpoints(_LOOPBACK_HOSTS), max_size=2),
       section=st.sampled_from(["listen", "connect"]), at=st.integers(0, 2))
@PROPERTY
def test_any_remote_spelling_is_judged_remote(remote, local, section, at):
    assert endpoint_reach(remote) is not None
    endpoints_ = [*local[:at], remote, *local[at:]]
    with pytest.raises(ConfigError) as refused:
        check(**{section: endpoints_})
    assert refused.value.field == f"zenoh.{section}"


# --- generated extras --------------------------------------------------------------------------

def _path_forms(path: str) -> st.SearchStrategy[str]:
    """Spellings zenoh reads as the same path: leading, trailing and doubled slashes."""
    segments = path.split("/")

    def spelled(lead: str, seps: list[str], trail: str) -> str:
        return lead + "".join(s + sep for s, sep in zip(segments, seps, strict=True))[:-len(seps[-1]) or None] + trail

    return st.builds(spelled,
                     st.sampled_from(["", "/"]), st.lists(st.sampled_from(["/", "//"]), min_size=len(segments),
                                                          max_size=len(segments)), st.sampled_from(["", "/"]))


def _nested(path: str, value: object, depth: int) -> tuple[str, object]:
    """The entry ``path: value`` written as a dict ``depth`` levels up: {"listen": {"endpoints": [...]}}."""
    segments = path.split("/")
    depth = min(depth, len(segments) - 1)
    for key in reversed(segments[len(segments) - depth:]):
        value = {key: value}
    return "/".join(segments[:len(segments) - depth]), value


@st.composite
def exposing_extras(draw) -> tuple[str, object]:
    endpoint = draw(_REMOTE_ENDPOINTS.filter(lambda e: e.split("/")[0] in ("tcp", "udp", "tls", "quic")))
    path, value = draw(st.sampled_from([
        ("listen/endpoints", [endpoint]),
        ("connect/endpoints", [endpoint]),
        ("listen/endpoints", {"peer": [endpoint]}),
        ("connect/endpoints", {"peer": [endpoint], "router": []}),
        ("scouting/multicast/enabled", True),
        ("scouting/gossip/enabled", True),
    ]))
    path, value = _nested(path, value, draw(st.integers(0, 2)))
    return draw(_path_forms(path)), value


_HARMLESS = st.dictionaries(st.sampled_from(["transport/link/tx/lease", "transport/unicast/max_links",
                                             "scouting/timeout", "queries_default_timeout"]),
                            st.integers(1, 10_000), max_size=2)


@given(exposing=exposing_extras(), harmless=_HARMLESS)
@PROPERTY
def test_an_extra_that_reaches_beyond_loopback_is_refused_and_named(exposing, harmless):
    path, value = exposing
    extra = {**harmless, path: value}
    with pytest.raises(ConfigError) as refused:
        check(extra=extra)
    assert refused.value.field == f"zenoh.extra.{path}", refused.value


@given(exposing=exposing_extras())
@PROPERTY
def test_an_exposing_extra_is_accepted_with_access_control_and_auth(exposing, users):
    path, value = exposing
    check(**protected(users, extra={path: value}))


_WEAKENING = st.sampled_from([
    ("access_control/enabled", False),
    ("access_control", {"enabled": False}),
    ("access_control/default_permission", "allow"),
    ("access_control/rules", []),
    ("transport/auth/usrpwd/dictionary_file", None),
    ("transport/auth/usrpwd", {}),
    ("transport/auth", {"usrpwd": {}}),
    ("transport", {"auth": {"usrpwd": {}}}),
    ("transport/link/tls/enable_mtls", False),
    ("transport/link", {"tls": {}}),
    ("adminspace/permissions/write", True),
    ("adminspace", {"enabled": True}),
    ("plugins_loading/enabled", True),
    ("plugins", {"rest": {"http_port": 8000}}),
])


@given(weakening=_WEAKENING, form=st.data())
@PROPERTY
def test_extra_never_touches_access_control_auth_or_tls(weakening, form, users):
    path, value = weakening
    spelled = form.draw(_path_forms(path))
    with pytest.raises(ConfigError) as refused:
        check(**protected(users, extra={spelled: value}))
    assert refused.value.field == f"zenoh.extra.{spelled}"
    assert "may not set" in refused.value.message


def test_the_effective_comparison_catches_a_spelling_the_prefix_rule_misses(monkeypatch, users):
    """The second line of defence: protected sections read back equal to the typed ones."""
    import drivers.zenoh_settings as zs

    monkeypatch.setattr(zs, "protected_overlap", lambda path: None)
    with pytest.raises(zs.ZenohSettingsError, match="may not change access_control"):
        build_config(session_spec(spec(**protected(users, extra={"access_control/enabled": False}))))


def test_acl_grants_puts_on_control_keys_only_to_named_subjects():
    s = session_spec(spec(access_control={"enabled": True,
                                          "commanders": {"usernames": ["operator"], "interfaces": ["lo"]},
                                          "pose_sources": {"cert_common_names": ["mocap-bridge"]}},
                          key_prefix="lab/mamba1"))
    section = access_control_section(s)
    assert section["default_permission"] == "deny"
    rules = {r["id"]: r for r in section["rules"]}
    everyone_rules = next(p["rules"] for p in section["policies"] if p["subjects"] == ["everyone"])
    ingress_put_for_everyone = [k for r in everyone_rules for k in rules[r]["key_exprs"]
                                if "ingress" in rules[r]["flows"] and {"put", "query"} & set(rules[r]["messages"])]
    assert ingress_put_for_everyone == ["lab/mamba1/telemetry/**"]
    assert rules["commanders-in"]["key_exprs"] == ["lab/mamba1/cmd", "lab/mamba1/mission"]  # ctl mission too
    assert rules["commanders-in"]["messages"] == ["put", "query"]
    assert rules["pose_sources-in"]["key_exprs"] == ["lab/mamba1/mocap/pose"]
    assert "obstacle_sources-in" not in rules  # no grant: nobody may put sensed obstacles
    subjects = {s["id"]: s for s in section["subjects"]}
    assert subjects["commanders"] == {"id": "commanders", "usernames": ["operator"], "interfaces": ["lo"]}
    assert ZenohKeys("lab/mamba1").cmd == "lab/mamba1/cmd"


def test_an_empty_grant_allows_nobody_rather_than_everyone():
    section = access_control_section(SessionSpec(access_control=True))
    granted = [k for r in section["rules"] for k in r["key_exprs"] if "ingress" in r["flows"]
               and {"put", "query"} & set(r["messages"])]
    assert granted == ["mamba/telemetry/**"]


def test_auth_reads_the_password_from_its_file(tmp_path):
    (tmp_path / "pw").write_text("s3cret\n")
    entries = zenoh_entries(session_spec(spec(auth={"user": "bridge", "password_file": str(tmp_path / "pw"),
                                                    "dictionary_file": "/etc/users.txt"})))
    assert entries["transport/auth/usrpwd"] == {"user": "bridge", "password": "s3cret",
                                                "dictionary_file": "/etc/users.txt"}


def test_missing_password_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="password") as refused:
        check(auth={"user": "bridge", "password_file": str(tmp_path / "none")})
    assert refused.value.field == "zenoh.auth.password_file"


def test_tls_fields_map_onto_zenoh_tls_section_and_extra_sets_other_keys(root_ca):
    s = session_spec(spec(tls={"root_ca_certificate": root_ca, "enable_mtls": True},
                          extra={"transport/link/tx/lease": 5000}))
    config = build_config(s)
    assert f'"root_ca_certificate":"{root_ca}"' in config.get_json("transport/link/tls")
    assert '"enable_mtls":true' in config.get_json("transport/link/tls")
    assert config.get_json("transport/link/tx/lease") == "5000"


def _own_inet_sockets() -> dict[str, tuple[str, str, str]]:
    """inode -> (protocol, local address, state) for this process's IP sockets, from /proc."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                found[cols[9]] = (proto, cols[1].split(":")[0], cols[3])
    return found


def _address(hex_address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    raw = bytes.fromhex(hex_address)
    # /proc prints each 32-bit word in host (little-endian) order
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(words)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc")
def test_a_default_session_binds_nothing_but_loopback():
    before = _own_inet_sockets()
    link = ZenohLink(SessionSpec())
    try:
        opened = {k: v for k, v in _own_inet_sockets().items() if k not in before}
    finally:
        link.close()
    listening = [v for v in opened.values() if v[0].startswith("tcp") and v[2] == "0A"]
    assert listening, "the session should listen on its loopback endpoint"
    for proto, address, _state in opened.values():
        assert _address(address).is_loopback, (proto, _address(address))


def test_the_lab_snippets_in_docs_zenoh_md_are_valid_lab_files(tmp_path, root_ca):
    text = (CONFIG_DIR.parent / "docs" / "zenoh.md").read_text()
    snippets = [block.split("```", 1)[0] for block in text.split("```yaml\n")[1:]]
    assert len(snippets) >= 2
    for k, snippet in enumerate(snippets):
        path = tmp_path / f"snippet{k}.yaml"
        path.write_text(snippet.replace("/etc/mamba/pki/ca.pem", root_ca))  # the root CA is read at load
        check_lab(load_lab(path), path)


def multicast_scouting_sockets(users: str) -> list[tuple[str, str, str]]:
    """The IP sockets a protected session opens whose extra resets scouting/multicast."""
    before = _own_inet_sockets()
    # a free port: the default 7447 is the daemon tests' (another worker's daemon may hold it)
    link = ZenohLink(check(**protected(users, extra=MULTICAST_RESET, listen=["tcp/127.0.0.1:0"])))
    try:
        return [v for k, v in _own_inet_sockets().items() if k not in before]
    finally:
        link.close()


MULTICAST_RESET = {"scouting/multicast": {"ttl": 1}}
SCOUTING_PROBE = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                  "from test_zenoh_settings import multicast_scouting_sockets as probe; "
                  "print(json.dumps(probe(sys.argv[1])))")


@pytest.mark.skipif(not Path("/proc/net/udp").exists(), reason="needs Linux /proc")
def test_zenohs_default_for_a_reset_multicast_section_is_on(users):
    """Why null counts as 'on': a session whose extra resets scouting/multicast binds zenoh's
    multicast scouting socket (224.0.0.224); the check refuses that config without protection. The
    session runs in a network namespace of its own (loopback only): its scouting reaches no real interface."""
    with pytest.raises(ConfigError, match="multicast scouting"):
        check(extra=MULTICAST_RESET)
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare(1): multicast scouting is kept off real interfaces in a namespace")
    proc = subprocess.run(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" -c "$1" "$2"',
                           sys.executable, SCOUTING_PROBE, users], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    opened = json.loads(proc.stdout.strip().splitlines()[-1])
    assert any(proto == "udp" and _address(address) == ipaddress.ip_address("224.0.0.224")
               for proto, address, _ in opened), opened
