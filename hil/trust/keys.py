"""Certificates for ``--secure`` runs: one certificate authority, one certificate per identity.

Every Zenoh link of a secure run is mutual TLS (docs/security.md): each session shows a
certificate signed by the run's CA, and the access-control policy
(:mod:`shared.security`) grants rights by the certificate's common name, which is the identity
name (``plant``, ``harness``, ``monitor``, a device's own name). A key folder holds

* ``ca.pem`` (the CA certificate, given to every session) and ``ca.key`` (the CA's private key,
  needed only to enrol more identities: keep it off the devices; an ephemeral set, made for one
  run, has none: its CA key lives only in memory while the set is made);
* ``NAME.pem`` and ``NAME.key`` per identity.

The folder is made 0700 and every private key 0600, whatever the umask and whatever mode a file
being replaced had (the modes are set explicitly).

Keys are ECDSA P-256 (fast to make: an ephemeral set for one run takes well under a second).
Every certificate carries the subjectAltNames ``localhost`` and ``127.0.0.1`` (each session
may listen, and the peer that connects checks the name it dialled) plus any ``hosts`` given
(a lab address the run's router or a device listens on).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import stat
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.types import PublicKeyTypes
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.names import SERVICES
from shared.security import CLOCK_MASTER, IDENTITY_RE, all_identities

LOOPBACK_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
CA_NAME = "hil-ca"
DEFAULT_DAYS = 365
FOLDER_MODE = 0o700
KEY_MODE = 0o600
CERT_MODE = 0o644

ACTING_TOOLS: tuple[str, ...] = ("pub", "fault")
"""Identities of the tools that act on a run rather than only read it (``hil pub``, ``hil
fault``): each joins as its own, with only the rights that tool needs
(:func:`hil.trust.secure.run_policy_roles`), so that no tool acts as a service or as the
harness unless ``--identity NAME`` says so."""


def key_identities(
    services: Sequence[str] = SERVICES, clock_master: bool = True
) -> tuple[str, ...]:
    """The identities a key folder holds: :func:`shared.security.all_identities` and the
    acting tools; without ``clock_master`` no ``clock`` identity (unless a service is so named):
    only a deployment that runs the realtime clock master (``python -m services.clock``,
    compose.yaml) needs it, ``hil run``'s harness is its own clock."""
    names = [
        n for n in all_identities(services) if clock_master or n != CLOCK_MASTER or n in services
    ]
    return tuple(dict.fromkeys((*names, *ACTING_TOOLS)))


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
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
    with os.fdopen(fd, "wb") as f:
        # os.open's mode applies only to a new file: one being replaced keeps its own mode.
        os.fchmod(f.fileno(), KEY_MODE)
        f.write(data)


def _key_folder(path: Path) -> None:
    """Create ``path`` if needed and make it 0700 (mkdir's mode is cut by the umask and leaves
    an existing folder's mode alone, so the mode is set explicitly)."""
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, FOLDER_MODE)


def private_folder() -> Path:
    """A new, empty 0700 folder for a run's ephemeral keys, away from the run's results.

    Under ``$XDG_RUNTIME_DIR`` (a per-user tmpfs, emptied at logout) when it is a folder of
    this user that others cannot enter, else in the system's temporary folder. The caller
    removes it (:class:`hil.trust.secure.SecureSet`)."""
    base = os.environ.get("XDG_RUNTIME_DIR", "")
    parent: str | None = None
    if base:
        try:
            st = os.stat(base)
        except OSError:
            st = None
        if (
            st is not None
            and stat.S_ISDIR(st.st_mode)
            and st.st_uid == os.getuid()
            and not st.st_mode & 0o077
        ):
            parent = base
    try:
        path = Path(tempfile.mkdtemp(prefix="hil-keys-", dir=parent))
    except OSError as exc:
        raise KeysError(f"cannot create a private key folder: {exc}") from None
    os.chmod(path, FOLDER_MODE)  # mkdtemp's 0700 already; said here, not assumed
    return path


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    # Public, but nobody else may replace it (whatever the umask): 0644.
    os.chmod(path, CERT_MODE)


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
    *,
    clock_master: bool = True,
    keep_ca_key: bool = True,
) -> list[str]:
    """Make a CA and a certificate for every identity of :func:`key_identities` plus ``names``
    in ``keys_dir``; returns the identity names. Refuses a folder that already holds a CA
    unless ``force`` (a new CA invalidates every certificate enrolled before).

    Parameters
    ----------
    clock_master : bool
        Also enrol the realtime clock master (``clock``).
    keep_ca_key : bool
        Write ``ca.key`` (needed to enrol more identities later). Without it the CA's private
        key exists only in this call's memory: an ephemeral set that nobody can extend.
    """
    wanted = [
        check_name(n) for n in dict.fromkeys((*key_identities(clock_master=clock_master), *names))
    ]
    try:
        _key_folder(keys_dir)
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
        if keep_ca_key:
            _write_key(keys_dir / "ca.key", ca_key)
        else:  # a CA key left from an earlier set in this folder is not this set's
            (keys_dir / "ca.key").unlink(missing_ok=True)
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


def _public_der(key: PublicKeyTypes) -> bytes:
    return key.public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )


def pair_problem(
    cert: str | os.PathLike[str], key: str | os.PathLike[str], ca: str | os.PathLike[str] | None
) -> str | None:
    """What keeps ``cert`` and ``key`` (and ``ca``, when given) from working as one TLS
    identity, in words, or None when they do: a file that cannot be read or is no PEM
    certificate or key, a private key that is not the certificate's, a certificate that
    ``ca`` did not sign. Zenoh only says that it cannot create the TLS listener."""
    cert_p, key_p = Path(cert), Path(key)
    try:
        private = serialization.load_pem_private_key(key_p.read_bytes(), password=None)
    except OSError as exc:
        return f"cannot read the private key {key_p}: {exc.strerror or exc}"
    except (ValueError, TypeError) as exc:  # not PEM, or encrypted
        return f"{key_p} is not a readable PEM private key ({exc})"
    try:
        certificate = x509.load_pem_x509_certificate(cert_p.read_bytes())
    except OSError as exc:
        return f"cannot read the certificate {cert_p}: {exc.strerror or exc}"
    except ValueError as exc:
        return f"{cert_p} is not a PEM certificate ({exc})"
    if _public_der(private.public_key()) != _public_der(certificate.public_key()):
        return (
            f"certificate/key mismatch: {key_p} is not the private key of {cert_p} (the "
            "certificate was issued for another key; copy the pair from the same folder)"
        )
    if ca is None:
        return None
    ca_p = Path(ca)
    try:
        ca_cert = x509.load_pem_x509_certificate(ca_p.read_bytes())
    except OSError as exc:
        return f"cannot read the CA certificate {ca_p}: {exc.strerror or exc}"
    except ValueError as exc:
        return f"{ca_p} is not a PEM certificate ({exc})"
    try:
        certificate.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        return f"{cert_p} is not signed by the CA in {ca_p} (a certificate of another key set)"
    return None
