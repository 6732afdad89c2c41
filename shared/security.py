"""``--secure``: who may say what on the bus, as a Zenoh access-control policy, and the TLS
settings every session of a secure run uses.

The policy is derived from the topic table (:data:`shared.protocol.TOPICS`) and each service's
declared inputs and outputs, the way SROS2 derives DDS-Security permissions from a policy
file: an identity (the common name of its certificate, docs/security.md) may

* **put** only its declared outputs and its own ``clock/done/NAME``;
* **subscribe** only to its inputs, the clock tick and the dones it waits for;
* declare only its own liveliness token, and answer (declare a queryable and reply) only on
  its own status key and the fault-control key;
* the clock identities (:data:`CLOCK_IDENTITIES`: the harness, or a clock master run on its
  own) alone put ``clock/tick``; only the harness queries ``control/*`` (``hil fault``), and it
  may do everything (it is the run's router and forwards what others sent);
* tools (:data:`TOOLS`) only read: subscribe, watch liveliness, query status.

Everything else is denied (``default_permission: deny``). Rules are checked on *ingress*, on
every node that has the policy: the run's router and every service (services are peers that
link to each other directly, so the router alone would not see their traffic). A denied put is
dropped silently by the receiver; it never reaches the recorder, the metrics or a service.

This module is pure (no Zenoh, no files): :func:`access_control` returns the JSON-able
``access_control`` section, :func:`tls_settings` the ``transport/link/tls`` entries, and
:class:`RunAuth` signs and checks the MAC attachments that attribute a run's own messages
without TLS (docs/protocol.md, "Message authentication").
"""

from __future__ import annotations

import functools
import hmac
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from shared.config import require
from shared.names import SERVICES
from shared.protocol import TOPICS

HARNESS = "harness"
"""The launcher's identity: the run's router, the lockstep clock, ``control/*``."""

CLOCK_MASTER = "clock"
"""A clock master run on its own (issue 13): puts ``clock/tick``, reads the dones."""

CLOCK_IDENTITIES: tuple[str, ...] = (HARNESS, CLOCK_MASTER)

TOOLS: tuple[str, ...] = ("monitor", "record", "check", "echo")
"""Read-only identities of the tools (``hil monitor``, ``hil record``, ``hil check``, echo)."""

IDENTITY_RE = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")
"""What an identity name may be: it becomes a certificate CN, an ACL subject and a key chunk."""

MESSAGE_KINDS: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""Zenoh 1.10's access-control message kinds."""


@dataclass(frozen=True)
class Role:
    """What one identity may do, as key suffixes after ``prefix/vehicle/`` (``**`` for all).

    ``answer`` keys get ``declare_queryable`` and ``reply``; ``watch`` keys get
    ``declare_liveliness_subscriber`` and ``liveliness_query``; ``token`` keys get
    ``liveliness_token``.
    """

    name: str
    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    answer: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        require(bool(IDENTITY_RE.fullmatch(self.name)), "name", f"{self.name!r} is no identity")


@dataclass(frozen=True)
class ServiceSpec:
    """A service as the policy sees it: its topic names and the services whose dones it waits
    for (``SAME_TICK`` + ``PREV_TICK``), read from the service class by the caller."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    waits_for: tuple[str, ...] = ()


def _suffix(topic: str) -> str:
    try:
        return TOPICS[topic].suffix
    except KeyError:
        raise ValueError(f"unknown topic {topic!r} in the security policy") from None


def service_role(spec: ServiceSpec) -> Role:
    """The :class:`Role` of a service: its outputs and done; its inputs, the tick and the dones
    it waits for; its liveliness token; its status and fault-control answers."""
    return Role(
        name=spec.name,
        put=(*(_suffix(t) for t in spec.outputs), f"clock/done/{spec.name}"),
        subscribe=(
            *(_suffix(t) for t in spec.inputs),
            _suffix("tick"),
            *(f"clock/done/{s}" for s in spec.waits_for),
        ),
        answer=(f"status/{spec.name}", "control/faults"),
        token=(f"alive/{spec.name}",),
        watch=("run",),  # the harness's run token: its going is the end of the run
    )


def harness_role() -> Role:
    """The harness may do everything: it is the clock, the router and ``control/*``."""
    return Role(
        name=HARNESS,
        put=("**",),
        subscribe=("**",),
        query=("**",),
        answer=("**",),
        token=("**",),
        watch=("**",),
    )


def clock_master_role() -> Role:
    """A clock master of its own: the tick, the dones, its own presence and status."""
    return Role(
        name=CLOCK_MASTER,
        put=(_suffix("tick"),),
        subscribe=("clock/done/*",),
        answer=(f"status/{CLOCK_MASTER}",),
        token=(f"alive/{CLOCK_MASTER}",),
        watch=("alive/*",),
        query=("status/*",),
    )


def tool_role(name: str) -> Role:
    """A read-only tool: every topic, liveliness and status, and the router's admin-space
    summary (the recorder's round trip, hil/observe/recorder.py); it puts nothing."""
    return Role(
        name=name,
        subscribe=("**",),
        query=("status/*", "@/*/router"),
        watch=("alive/*", "run"),
    )


def device_role(name: str) -> Role:
    """A publisher named in the topic table that is not a service (``app``, which feeds the
    modem): put its topics, read the topics that are not ground truth."""
    return Role(
        name=name,
        put=tuple(t.suffix for t in TOPICS.values() if t.publisher == name),
        subscribe=tuple(t.suffix for t in TOPICS.values() if not t.truth and t.name != "tick"),
        token=(f"alive/{name}",),
        watch=("run",),
    )


def table_publishers() -> tuple[str, ...]:
    """Publishers named in the topic table that are not services ("clock" is the harness)."""
    names = {t.publisher for t in TOPICS.values()} - set(SERVICES) - {CLOCK_MASTER}
    return tuple(sorted(names))


def all_identities(services: Sequence[str] = SERVICES) -> tuple[str, ...]:
    """Every identity of a run: the services, the harness, the clock master, the topic
    table's other publishers and the tools (a new service gets a certificate by being in
    :data:`shared.names.SERVICES`)."""
    names = (*services, HARNESS, CLOCK_MASTER, *table_publishers(), *TOOLS)
    return tuple(dict.fromkeys(names))


def run_roles(specs: Iterable[ServiceSpec], devices: Iterable[str] = ()) -> list[Role]:
    """The roles of a run: one per service spec, the harness, the clock master (unless a
    service of that name exists), the table's other publishers, the tools, and ``devices``
    enrolled beyond those (read-only, like a tool)."""
    roles = [service_role(s) for s in specs]
    taken = {r.name for r in roles}
    extra = [harness_role()]
    if CLOCK_MASTER not in taken:
        extra.append(clock_master_role())
    extra += [device_role(n) for n in table_publishers()]
    extra += [tool_role(n) for n in TOOLS]
    for r in extra:
        if r.name not in taken:
            roles.append(r)
            taken.add(r.name)
    for n in devices:
        if n not in taken:
            roles.append(tool_role(n))
            taken.add(n)
    return roles


def _keys(base: str, suffixes: Sequence[str]) -> list[str]:
    return [s if s.startswith("@") else f"{base}/{s}" for s in suffixes]


def _rules_of(role: Role, base: str) -> list[dict[str, Any]]:
    groups: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = [
        ("put", ("put",), role.put),
        ("sub", ("declare_subscriber",), role.subscribe),
        ("query", ("query",), role.query),
        ("answer", ("declare_queryable", "reply"), role.answer),
        ("token", ("liveliness_token",), role.token),
        ("watch", ("declare_liveliness_subscriber", "liveliness_query"), role.watch),
    ]
    rules = []
    for tag, messages, suffixes in groups:
        if not suffixes:
            continue
        keys = ["**"] if suffixes == ("**",) and role.name == HARNESS else _keys(base, suffixes)
        rules.append(
            {
                "id": f"{role.name}.{tag}",
                "messages": list(messages),
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": keys,
            }
        )
    return rules


def access_control(roles: Iterable[Role], prefix: str, vehicle: str) -> dict[str, Any]:
    """The Zenoh ``access_control`` section granting each role its rights, by certificate
    common name, on ingress; everything else is denied.

    Parameters
    ----------
    roles : iterable of Role
        One per identity (see :func:`run_roles`); names must be unique.
    prefix, vehicle : str
        The run's first two key chunks (``prefix/vehicle/...``).
    """
    base = f"{prefix}/{vehicle}"
    # Zenoh's default also applies to what a node sends (egress): allow every identity to be
    # sent anything, so that only the receiver's ingress rules decide (each node checks what
    # arrives; a denied declaration, e.g. a subscription, means nothing is routed to it).
    rules: list[dict[str, Any]] = [
        {
            "id": "egress",
            "messages": list(MESSAGE_KINDS),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": ["**"],
        }
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    seen: set[str] = set()
    for role in roles:
        if role.name in seen:
            raise ValueError(f"identity {role.name!r} has two roles in the security policy")
        seen.add(role.name)
        own = _rules_of(role, base)
        if not own:
            continue
        rules += own
        subjects.append({"id": role.name, "cert_common_names": [role.name]})
        policies.append(
            {"id": role.name, "rules": ["egress", *(r["id"] for r in own)], "subjects": [role.name]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def allowed(
    acl: Mapping[str, Any], identity: str, message: str, key: str, flow: str = "ingress"
) -> bool:
    """Whether a node enforcing ``acl`` accepts ``message`` on ``key`` from ``identity``
    (``flow="egress"``: sends it to them): a pure re-reading of the policy, for tests."""
    subject_ids = {
        s["id"] for s in acl.get("subjects", ()) if identity in s.get("cert_common_names", ())
    }
    rule_ids = {
        r for p in acl.get("policies", ()) if subject_ids & set(p["subjects"]) for r in p["rules"]
    }
    for rule in acl.get("rules", ()):
        if rule["id"] not in rule_ids or message not in rule["messages"]:
            continue
        if flow not in rule.get("flows", ("ingress", "egress")):
            continue
        if any(key_matches(k, key) for k in rule["key_exprs"]):
            return rule["permission"] == "allow"
    return acl.get("default_permission") == "allow"


def key_matches(expr: str, key: str) -> bool:
    """Whether the key expression ``expr`` (``*`` one chunk, ``**`` any number) includes the
    concrete or wildcard key ``key`` chunk by chunk (a ``*``/``**`` in ``key`` is matched only
    by the same or a wider wildcard, as Zenoh's ACL does for declarations)."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    if k[0] == "**":
        return False
    if e[0] == "*":
        return _match(e[1:], k[1:])
    return e[0] == k[0] and _match(e[1:], k[1:])


@dataclass(frozen=True)
class SecurityConfig:
    """The TLS files of one session of a secure run, and the access-control policy it enforces.

    ``ca``: the run's CA certificate; ``cert``/``key``: this identity's certificate and private
    key; ``acl``: the access-control JSON file (empty: enforce none, as a tool does; the
    router and every service enforce it).
    """

    ca: str
    cert: str
    key: str
    acl: str = ""

    def __post_init__(self) -> None:
        for name in ("ca", "cert", "key"):
            require(bool(getattr(self, name)), name, "must name a PEM file")


def tls_settings(sec: SecurityConfig) -> dict[str, Any]:
    """``transport/link/tls/...`` entries for mutual TLS with this identity's files: the same
    certificate serves the listener and the connections, and every peer must show one signed
    by the CA (``enable_mtls``)."""
    tls = "transport/link/tls"
    return {
        f"{tls}/root_ca_certificate": sec.ca,
        f"{tls}/listen_certificate": sec.cert,
        f"{tls}/listen_private_key": sec.key,
        f"{tls}/connect_certificate": sec.cert,
        f"{tls}/connect_private_key": sec.key,
        f"{tls}/enable_mtls": True,
    }


def insecure_endpoints(endpoints: Iterable[str]) -> list[str]:
    """The endpoints that are not ``tls/`` (a secure session refuses every other link)."""
    return [e for e in endpoints if not e.startswith("tls/")]


def beyond_loopback(endpoints: Iterable[str]) -> list[str]:
    """Listen endpoints reachable from outside this host (not 127.x, ::1 or localhost)."""
    out = []
    for ep in endpoints:
        host = ep.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
        if not (host.startswith("127.") or host in ("::1", "localhost")):
            out.append(ep)
    return out


def as_tls(endpoint: str) -> str:
    """``tcp/HOST:PORT`` as ``tls/HOST:PORT`` (other protocols unchanged)."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def policy_table(roles: Iterable[Role]) -> str:
    """A Markdown table of what each identity may put and subscribe to (docs/security.md keeps
    the table of the current services, checked by a test)."""

    def cell(keys: Sequence[str]) -> str:
        return ", ".join(f"`{k}`" for k in keys) or "nothing"

    lines = [
        "| identity | may put | may subscribe to | answers / token |",
        "|---|---|---|---|",
    ]
    for r in roles:
        answers = cell(tuple(dict.fromkeys((*r.answer, *r.token))))
        lines.append(f"| `{r.name}` | {cell(r.put)} | {cell(r.subscribe)} | {answers} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Message authentication without TLS (docs/protocol.md, "Message authentication")

MAC_MAGIC = b"M1"
"""First bytes of a MAC attachment (layout version 1)."""

MAC_BYTES = 16
"""Length of the truncated HMAC-SHA256 tag."""

RUN_KEY_ENV = "HIL_RUN_KEY"
"""Environment variable through which the launcher hands each child the run's secret (hex)."""

RUN_KEY_FILE_ENV = "HIL_RUN_KEY_FILE"
"""Environment variable naming a file with one sender's own key (hex): a device's, or a
tool's (``hil run --external NAME`` writes NAME's, docs/bringup.md)."""

RUN_UNSIGNED_ENV = "HIL_RUN_UNSIGNED"
"""Comma-separated senders whose messages may come without a MAC (external devices that were
not given a key); they are accepted on their own keys and counted as ``unauthenticated``."""

TOOL = "tool"
"""The sender name of the run's tools (``hil fault``) on ``control/*``."""


@functools.lru_cache(maxsize=256)
def sender_key(secret: bytes, sender: str) -> bytes:
    """The MAC key of ``sender``, derived from the run's ``secret`` (HMAC-SHA256 of the
    sender's name): a device can be given its own key without the run's secret.

    Cached: every put and every check needs one, from the same few senders (a run has a
    dozen); the cache holds derived keys only as long as the process that derived them."""
    return hmac.digest(secret, b"hil-run-key\x00" + sender.encode(), "sha256")


def mac_tag(key: bytes, key_expr: str, payload: bytes) -> bytes:
    """The 16-byte tag of ``payload`` put on ``key_expr``: HMAC-SHA256 over the key
    expression, a zero byte and the payload, truncated."""
    # hmac.digest: OpenSSL's one-shot HMAC, without the Python HMAC object of hmac.new.
    return hmac.digest(key, key_expr.encode() + b"\x00" + payload, "sha256")[:MAC_BYTES]


def mac_attachment(key: bytes, sender: str, key_expr: str, payload: bytes) -> bytes:
    """``M1``, the sender's name length (1 byte), its name (ASCII), then the tag."""
    name = sender.encode()
    return MAC_MAGIC + bytes([len(name)]) + name + mac_tag(key, key_expr, payload)


def parse_attachment(att: bytes) -> tuple[str, bytes] | None:
    """(sender, tag) of a MAC attachment, or None when ``att`` is not one."""
    if len(att) < 3 + MAC_BYTES or att[:2] != MAC_MAGIC:
        return None
    n = att[2]
    if len(att) != 3 + n + MAC_BYTES:
        return None
    try:
        return att[3 : 3 + n].decode("ascii"), att[3 + n :]
    except UnicodeDecodeError:
        return None


def expected_senders(suffix: str) -> tuple[str, frozenset[str]] | None:
    """Who may put on a key (after ``PREFIX/VEHICLE/``), and the name its refusals are counted
    under: ``clock/tick`` the harness (``tick``), ``clock/done/NAME`` NAME or the harness (its
    proxy dones, ``done/NAME``), a topic its publisher (the topic's name), ``control/WHAT``
    the harness and the tools. None: a key the run does not authenticate (a topic put by an
    application, status answers)."""
    if suffix == TOPICS["tick"].suffix:
        return "tick", frozenset({HARNESS})
    if suffix.startswith("clock/done/"):
        name = suffix[len("clock/done/") :]
        return f"done/{name}", frozenset({name, HARNESS})
    if suffix.startswith("control/"):
        return suffix, frozenset({HARNESS, TOOL})
    topic = _TOPIC_BY_SUFFIX.get(suffix)
    if topic is None or topic.publisher not in SERVICES:
        return None
    return topic.name, frozenset({topic.publisher})


_TOPIC_BY_SUFFIX = {t.suffix: t for t in TOPICS.values()}


@dataclass(frozen=True)
class RunAuth:
    """One process's MAC keys (docs/protocol.md, "Message authentication").

    ``secret``: the run's secret (the launcher and its services: every sender's key can be
    derived, so they sign as themselves and verify everyone); ``own``: only one sender's key
    (a device or a tool: it signs as that sender and verifies nothing); ``unsigned``: senders
    whose messages without a MAC are accepted (external devices without a key).
    """

    secret: bytes = b""
    own: tuple[str, bytes] | None = None
    unsigned: frozenset[str] = frozenset()

    def key_of(self, sender: str) -> bytes | None:
        if self.secret:
            return sender_key(self.secret, sender)
        if self.own is not None and self.own[0] == sender:
            return self.own[1]
        return None

    @property
    def verifies(self) -> bool:
        """True when this process checks the MACs of what it receives (it holds the secret)."""
        return bool(self.secret)

    def sign(self, sender: str, key_expr: str, payload: bytes) -> bytes | None:
        """The attachment of a message ``sender`` puts, None when it has no key."""
        key = self.key_of(sender)
        return None if key is None else mac_attachment(key, sender, key_expr, payload)

    def check(
        self, key_expr: str, suffix: str, payload: bytes, att: bytes | None
    ) -> tuple[str, str]:
        """Judge a received message: (verdict, counted-as name). Verdicts: ``open`` (a key
        not authenticated, or a process that cannot verify), ``ok`` (a valid MAC from an
        expected sender), ``unsigned`` (no MAC from an expected sender allowed to omit it:
        use it, count it as unauthenticated) and ``refused`` (anything else)."""
        who = expected_senders(suffix)
        if who is None or not self.verifies:
            return "open", ""
        name, senders = who
        parsed = None if att is None else parse_attachment(att)
        if parsed is None:
            allowed = att is None and not senders.isdisjoint(self.unsigned)
            return ("unsigned" if allowed else "refused"), name
        sender, tag = parsed
        if sender not in senders:
            return "refused", name
        good = hmac.compare_digest(tag, mac_tag(sender_key(self.secret, sender), key_expr, payload))
        return ("ok" if good else "refused"), name


def auth_from_environ(environ: Mapping[str, str], key_file_text: str | None) -> RunAuth | None:
    """The :class:`RunAuth` a process's environment describes (``HIL_RUN_KEY``, the text of
    the file ``HIL_RUN_KEY_FILE`` names, ``HIL_RUN_UNSIGNED``), None without any."""
    unsigned = frozenset(n for n in environ.get(RUN_UNSIGNED_ENV, "").split(",") if n)
    secret_hex = environ.get(RUN_KEY_ENV, "")
    if secret_hex:
        return RunAuth(secret=bytes.fromhex(secret_hex), unsigned=unsigned)
    if key_file_text:
        return parse_key_file(key_file_text)
    return None


def parse_key_file(text: str) -> RunAuth:
    """A key file: one line ``SENDER HEXKEY`` (``hil run`` writes them, docs/bringup.md)."""
    parts = text.split()
    if len(parts) != 2:
        raise ValueError("a run key file holds one line: SENDER HEXKEY")
    return RunAuth(own=(parts[0], bytes.fromhex(parts[1])))
