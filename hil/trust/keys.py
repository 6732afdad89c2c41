"""Certificates for ``--secure`` runs: one certificate authority, one certificate per identity.

Every Zenoh link of a secure run is mutual TLS (docs/security.md): each session shows a
certificate signed by the run's CA, and the access-control policy
(:mod:`shared.security`) grants rights by the certificate's common name, which is the identity
name (``plant``, ``harness``, ``monitor``, a device's own name). A key folder holds

* ``ca.pem`` (the CA certificate, given to every session) and ``ca.key`` (the CA's private key,
  needed only to enrol more identities: keep it off the devices);
* ``NAME.pem`` and ``NAME.key`` per identity.

Keys are ECDSA P-256 (fast to make: an ephemeral set for one run takes well under a second).
Every certificate carries the subjectAltNames ``localhost`` and ``127.0.0.1`` (each session
may listen, and the peer that connects checks the name it dialled) plus any ``hosts`` given
(a lab address the run's router or a device listens on).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.security import IDENTITY_RE, all_identities

LOOPBACK_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
CA_NAME = "hil-ca"
DEFAULT_DAYS = 365


class KeysError(RuntimeError):
    """A key folder is missing, incomplete or not writable; the message names the file."""


@dataclass(frozen=True)
class Identity:
    """The files of one identity in a key folder."""

    name: str
    cert: Path
    key: Path


def identity_files(keys_dir: Path, name: str) -> Identity:
    return Identity(name, keys_dir / f"{name}.pem", keys_dir / f"{name}.key")


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    # Created 0600 from the start: a private key is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):  # keep order, drop repeats
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _validity(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    now = datetime.datetime.now(datetime.UTC)
    # A minute back: a device whose clock is slightly behind still accepts a fresh certificate.
    return now - datetime.timedelta(minutes=1), now + datetime.timedelta(days=days)


def _make_ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    start, end = _validity(days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    name: str,
    hosts: Sequence[str],
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    start, end = _validity(days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_san((*LOOPBACK_HOSTS, *hosts)), critical=False)
        # Every session both listens and connects: server and client authentication.
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def check_name(name: str) -> str:
    """``name`` if it can be an identity (it becomes a certificate common name and an ACL
    subject), else :class:`KeysError` saying why."""
    if not IDENTITY_RE.fullmatch(name):
        raise KeysError(
            f"{name!r} cannot be an identity name: use letters, digits, '-' and '_' "
            "(start with a letter, at most 64 characters)"
        )
    return name


def init_keys(
    keys_dir: Path,
    names: Iterable[str] = (),
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    force: bool = False,
) -> list[str]:
    """Make a CA and a certificate for every identity of :func:`all_identities` plus ``names``
    in ``keys_dir``; returns the identity names. Refuses a folder that already holds a CA
    unless ``force`` (a new CA invalidates every certificate enrolled before)."""
    wanted = [check_name(n) for n in dict.fromkeys((*all_identities(), *names))]
    try:
        keys_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise KeysError(f"cannot create the key folder {keys_dir}: {exc}") from None
    ca_pem = keys_dir / "ca.pem"
    if ca_pem.exists() and not force:
        raise KeysError(
            f"{ca_pem} already exists: use `hil keys add NAME --keys {keys_dir}` to enrol "
            "another identity, or --force to replace the CA (every enrolled device then needs "
            "a new certificate)"
        )
    ca_key, ca_cert = _make_ca(days)
    try:
        _write_key(keys_dir / "ca.key", ca_key)
        _write_cert(ca_pem, ca_cert)
        for name in wanted:
            key, cert = _issue(ca_key, ca_cert, name, hosts, days)
            files = identity_files(keys_dir, name)
            _write_key(files.key, key)
            _write_cert(files.cert, cert)
    except OSError as exc:
        raise KeysError(f"cannot write into {keys_dir}: {exc}") from None
    return wanted


def add_key(
    keys_dir: Path, name: str, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS
) -> Identity:
    """Enrol ``name``: a certificate signed by the folder's CA (``ca.key`` must be there)."""
    check_name(name)
    ca_key_path, ca_pem = keys_dir / "ca.key", keys_dir / "ca.pem"
    try:
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    except FileNotFoundError as exc:
        raise KeysError(
            f"{exc.filename} is missing: make the folder with `hil keys init {keys_dir}` first"
        ) from None
    except ValueError as exc:
        raise KeysError(f"cannot read the CA in {keys_dir}: {exc}") from None
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise KeysError(f"{ca_key_path} is not an EC key made by `hil keys init`")
    key, cert = _issue(ca_key, ca_cert, name, hosts, days)
    files = identity_files(keys_dir, name)
    try:
        _write_key(files.key, key)
        _write_cert(files.cert, cert)
    except OSError as exc:
        raise KeysError(f"cannot write into {keys_dir}: {exc}") from None
    return files


def require_identity(keys_dir: Path, name: str) -> Identity:
    """The files of ``name`` in ``keys_dir``, or :class:`KeysError` naming what is missing."""
    files = identity_files(keys_dir, name)
    for p in (keys_dir / "ca.pem", files.cert, files.key):
        if not p.is_file():
            raise KeysError(
                f"{p} is missing: enrol the identity with `hil keys add {name} --keys {keys_dir}`"
                if p != keys_dir / "ca.pem"
                else f"{p} is missing: make the key folder with `hil keys init {keys_dir}`"
            )
    return files


def cert_common_name(path: Path) -> str:
    """The common name of the certificate in ``path`` (the identity it proves)."""
    cert = x509.load_pem_x509_certificate(path.read_bytes())
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""
