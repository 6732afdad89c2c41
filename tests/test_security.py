"""--secure, the pure parts: the access-control policy derived from the topic table, and the
certificates of `hil keys` (made here, at test time, in a temporary folder)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from hil.harness.dones import SERVICE_CLASSES
from hil.trust.keys import (
    ACTING_TOOLS,
    KeysError,
    add_key,
    cert_common_name,
    init_keys,
    key_identities,
    require_identity,
)
from hil.trust.secure import policy_for, prepare, run_policy_roles, service_specs
from shared.bus import BusConfig
from shared.config import ConfigError, from_mapping
from shared.names import SERVICES
from shared.protocol import TOPICS, control_key, done_key, status_key
from shared.security import (
    CLOCK_IDENTITIES,
    HARNESS,
    TOOLS,
    SecurityConfig,
    ServiceSpec,
    access_control,
    all_identities,
    allowed,
    as_tls,
    beyond_loopback,
    key_matches,
    run_roles,
)

P, V = "hil", "auv1"


def key(topic: str) -> str:
    return TOPICS[topic].key(P, V)


@pytest.fixture(scope="module")
def acl() -> dict[str, object]:
    return policy_for(None, P, V)


def test_every_service_and_the_harness_and_tools_are_identities() -> None:
    names = all_identities()
    assert set(SERVICES) | {HARNESS} | set(TOOLS) <= set(names)
    assert len(names) == len(set(names))
    assert [s.name for s in service_specs()] == list(SERVICE_CLASSES)


def test_each_service_puts_only_its_outputs_and_its_own_done(acl: dict[str, object]) -> None:
    for name, cls in SERVICE_CLASSES.items():
        for topic in TOPICS:
            want = topic in cls.OUTPUTS
            assert allowed(acl, name, "put", key(topic)) is want, (name, topic)
        for other in SERVICES:
            assert allowed(acl, name, "put", done_key(P, V, other)) is (other == name)
        assert not allowed(acl, name, "put", key("tick"))
        assert not allowed(acl, name, "query", control_key(P, V, "faults"))


def test_each_service_subscribes_only_to_its_inputs_tick_and_awaited_dones(
    acl: dict[str, object],
) -> None:
    for name, cls in SERVICE_CLASSES.items():
        for topic in TOPICS:
            want = topic in cls.INPUTS or topic == "tick"
            assert allowed(acl, name, "declare_subscriber", key(topic)) is want, (name, topic)
        waits = {*cls.SAME_TICK, *cls.PREV_TICK}
        for other in SERVICES:
            got = allowed(acl, name, "declare_subscriber", done_key(P, V, other))
            assert got is (other in waits), (name, other)
        # Nothing wider than what it declared: no wildcard subscription to everything.
        assert not allowed(acl, name, "declare_subscriber", f"{P}/{V}/**")


def test_truth_stays_away_from_the_localizer_and_controller(acl: dict[str, object]) -> None:
    for name in ("localizer", "controller"):
        for t in TOPICS.values():
            if t.truth:
                assert not allowed(acl, name, "declare_subscriber", t.key(P, V)), (name, t.name)


def test_liveliness_and_status_only_for_oneself(acl: dict[str, object]) -> None:
    for name in SERVICES:
        for other in SERVICES:
            mine = other == name
            alive = f"{P}/{V}/alive/{other}"
            assert allowed(acl, name, "liveliness_token", alive) is mine
            assert allowed(acl, name, "reply", status_key(P, V, other)) is mine
        assert allowed(acl, name, "reply", control_key(P, V, "faults"))


def test_only_clock_identities_tick_and_only_the_harness_controls(
    acl: dict[str, object],
) -> None:
    for name in all_identities():
        tick = allowed(acl, name, "put", key("tick"))
        assert tick is (name in CLOCK_IDENTITIES), name
        control = allowed(acl, name, "query", control_key(P, V, "faults"))
        assert control is (name == HARNESS), name


def test_acting_tools_get_only_what_their_verb_needs(acl: dict[str, object]) -> None:
    """`hil fault` joins as `fault`: it may query the fault control key and do nothing else;
    `hil pub` joins as `pub`, which no receiver takes a put from (acting as a topic's owner
    takes --identity OWNER)."""
    assert set(ACTING_TOOLS) == {"pub", "fault"}
    assert allowed(acl, "fault", "query", control_key(P, V, "faults"))
    assert not allowed(acl, "pub", "query", control_key(P, V, "faults"))
    for tool in ACTING_TOOLS:
        for topic in TOPICS:
            assert not allowed(acl, tool, "put", key(topic)), (tool, topic)
        for s in SERVICES:
            assert not allowed(acl, tool, "put", done_key(P, V, s))
            assert not allowed(acl, tool, "liveliness_token", f"{P}/{V}/alive/{s}")
            assert not allowed(acl, tool, "reply", status_key(P, V, s))
        assert not allowed(acl, tool, "declare_subscriber", f"{P}/{V}/**")
        assert not allowed(acl, tool, "query", f"{P}/{V}/control/other")


def test_tools_read_everything_and_put_nothing(acl: dict[str, object]) -> None:
    for tool in TOOLS:
        assert allowed(acl, tool, "declare_subscriber", f"{P}/{V}/**")
        assert allowed(acl, tool, "query", status_key(P, V, "plant"))
        assert allowed(acl, tool, "declare_liveliness_subscriber", f"{P}/{V}/alive/*")
        for topic in TOPICS:
            assert not allowed(acl, tool, "put", key(topic)), (tool, topic)
        for s in SERVICES:
            assert not allowed(acl, tool, "put", done_key(P, V, s))
            assert not allowed(acl, tool, "liveliness_token", f"{P}/{V}/alive/{s}")


def test_unknown_identity_and_other_vehicle_are_denied(acl: dict[str, object]) -> None:
    assert not allowed(acl, "stranger", "declare_subscriber", key("nav"))
    assert not allowed(acl, "plant", "put", TOPICS["nav"].key(P, "auv2"))
    assert not allowed(acl, "plant", "put", "other/auv1/auv/nav")


def test_a_new_service_gets_its_rights_from_its_declaration() -> None:
    """Issue 13's clock master or issue 14's ship-side modem: declared, not hand-written."""
    specs = [*service_specs(), ServiceSpec("shipmodem", ("data_rx",), ("data_tx",), ("modem",))]
    acl = access_control(run_roles(specs), P, V)
    assert allowed(acl, "shipmodem", "put", key("data_tx"))
    assert not allowed(acl, "shipmodem", "put", key("thrust"))
    assert allowed(acl, "shipmodem", "declare_subscriber", done_key(P, V, "modem"))
    assert "shipmodem" in all_identities((*SERVICES, "shipmodem"))


def test_enrolled_devices_beyond_the_known_identities_only_read(tmp_path: Path) -> None:
    init_keys(tmp_path, ["dvl7"])
    acl = policy_for(tmp_path, P, V)
    assert allowed(acl, "dvl7", "declare_subscriber", key("nav"))
    assert not allowed(acl, "dvl7", "put", key("nav"))


def test_duplicate_roles_are_refused() -> None:
    specs = [ServiceSpec("plant", (), ("nav",)), ServiceSpec("plant", (), ("fix",))]
    with pytest.raises(ValueError, match="plant"):
        access_control(run_roles(specs[:1]) + run_roles(specs[1:]), P, V)


def test_egress_is_open_so_the_receiver_decides(acl: dict[str, object]) -> None:
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    assert rules["egress"]["flows"] == ["egress"]
    for r in rules.values():
        if r["id"] != "egress":
            assert r["flows"] == ["ingress"] and r["permission"] == "allow"
    assert acl["default_permission"] == "deny"
    assert allowed(acl, "monitor", "put", key("thrust"), flow="egress")  # (to it)
    json.dumps(acl)  # JSON, as Zenoh reads it


@pytest.mark.parametrize(
    ("expr", "k", "want"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/*/c", "a/b/c", True),
        ("a/**", "a/b/c", True),
        ("a/**", "a", True),
        ("a/*", "a/b/c", False),
        ("a/b", "a/**", False),
        ("a/**", "a/**", True),
        ("a/*/c", "a/*/c", True),
        ("a/b/c", "a/*/c", False),
    ],
)
def test_key_matches(expr: str, k: str, want: bool) -> None:
    assert key_matches(expr, k) is want


def test_endpoint_helpers() -> None:
    assert as_tls("tcp/127.0.0.1:7447") == "tls/127.0.0.1:7447"
    assert as_tls("tls/localhost:1") == "tls/localhost:1"
    wide = ["tcp/127.0.0.1:0", "tls/localhost:1", "tcp/[::1]:2", "tcp/10.0.0.5:7447"]
    assert beyond_loopback(wide) == ["tcp/10.0.0.5:7447"]


def test_a_secure_bus_config_refuses_plain_tcp(tmp_path: Path) -> None:
    sec = {"ca": "ca.pem", "cert": "x.pem", "key": "x.key"}
    with pytest.raises(ConfigError, match="tls/ only"):
        from_mapping(BusConfig, {"connect": ["tcp/127.0.0.1:7447"], "security": sec}, "f", "bus")
    cfg = from_mapping(BusConfig, {"connect": ["tls/127.0.0.1:7447"], "security": sec}, "f", "bus")
    assert cfg.security == SecurityConfig("ca.pem", "x.pem", "x.key")


# -- certificates -----------------------------------------------------------------------------


def test_init_makes_a_ca_and_one_certificate_per_identity(tmp_path: Path) -> None:
    names = init_keys(tmp_path / "k", ["dvl7"], hosts=["10.0.0.5", "lab-router"])
    d = tmp_path / "k"
    assert set(key_identities()) | {"dvl7"} == set(names)
    assert set(all_identities()) | set(ACTING_TOOLS) | {"dvl7"} == set(names)
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for name in names:
        files = require_identity(d, name)
        assert cert_common_name(files.cert) == name
        cert = x509.load_pem_x509_certificate(files.cert.read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", "lab-router"} <= set(san.get_values_for_type(x509.DNSName))
        ips = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        assert {"127.0.0.1", "10.0.0.5"} <= ips
        assert stat.S_IMODE(files.key.stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "ca.key").stat().st_mode) == 0o600


def test_init_refuses_to_replace_a_ca_and_add_enrols_with_it(tmp_path: Path) -> None:
    init_keys(tmp_path)
    with pytest.raises(KeysError, match="already exists"):
        init_keys(tmp_path)
    files = add_key(tmp_path, "sonar-2")
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate(files.cert.read_bytes())
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "sonar-2"


@pytest.mark.parametrize("bad", ["", "a/b", "plant*", "-x", "x" * 65, "a b", "ü"])
def test_bad_identity_names_are_refused(tmp_path: Path, bad: str) -> None:
    init_keys(tmp_path)
    with pytest.raises(KeysError, match="identity name"):
        add_key(tmp_path, bad)


def test_add_without_a_ca_and_missing_identity_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(KeysError, match=r"ca\.key is missing"):
        add_key(tmp_path, "dvl7")
    init_keys(tmp_path / "k")
    with pytest.raises(KeysError, match=r"nobody\.pem is missing"):
        require_identity(tmp_path / "k", "nobody")


def test_prepare_makes_ephemeral_keys_or_checks_an_enrolled_set(tmp_path: Path) -> None:
    specs = service_specs()
    (tmp_path / "a").mkdir()
    s = prepare(tmp_path / "a", specs, P, V)
    try:
        assert s.ephemeral and (s.keys_dir / "ca.pem").is_file()
        assert tmp_path not in s.keys_dir.parents  # apart from the results
        assert s.acl == tmp_path / "a" / "acl.json"
        acl = json.loads(s.acl.read_text())
        assert allowed(acl, "plant", "put", key("nav"))
        assert s.config("plant").cert.endswith("plant.pem") and s.config("plant").acl
    finally:
        s.close()
    assert not s.keys_dir.exists()
    enrolled = tmp_path / "enrolled"
    init_keys(enrolled)
    (enrolled / "localizer.key").unlink()
    with pytest.raises(KeysError, match=r"localizer\.key is missing"):
        prepare(tmp_path / "b", specs, P, V, keys_dir=enrolled)


# -- the command line -------------------------------------------------------------------------


def test_secure_turns_on_beyond_loopback_or_with_keys() -> None:
    from hil.commands.run import decide_secure

    assert decide_secure(None, (), None) is False
    assert decide_secure(None, ("tcp/127.0.0.1:7447",), None) is False
    assert decide_secure(None, ("tcp/10.0.0.5:7447",), None) is True
    assert decide_secure(None, (), Path("keys")) is True
    assert decide_secure(True, (), None) is True
    assert decide_secure(False, ("tcp/10.0.0.5:7447",), None) is False  # with a warning


def test_hil_keys_init_add_policy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    d = tmp_path / "k"
    assert main(["keys", "init", str(d), "--name", "dvl7", "--host", "10.0.0.5"]) == 0
    assert (d / "dvl7.pem").is_file() and (d / "acl.json").is_file()
    assert main(["keys", "init", str(d)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["keys", "add", "sonar", "--keys", str(d)]) == 0
    acl = json.loads((d / "acl.json").read_text())
    assert allowed(acl, "sonar", "declare_subscriber", key("nav"))  # enrolled: read-only
    assert not allowed(acl, "sonar", "put", key("nav"))
    assert main(["keys", "add", "bad/name", "--keys", str(d)]) == 2
    assert "identity name" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["keys", "policy", "--vehicle", "auv2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert allowed(printed, "plant", "put", TOPICS["nav"].key(P, "auv2"))


def test_docs_security_table_is_the_generated_policy() -> None:
    from shared.security import policy_table

    text = (Path(__file__).parents[1] / "docs" / "security.md").read_text(encoding="utf-8")
    begin, end = "<!-- policy-table:begin -->\n", "<!-- policy-table:end -->"
    table = text[text.index(begin) + len(begin) : text.index(end)].strip()
    assert table == policy_table(run_policy_roles(service_specs())), (
        "docs/security.md is out of date: regenerate the table between the policy-table "
        "markers with shared.security.policy_table"
    )
