"""`dronestab certs DIR`: the certificate authority and one key + certificate per identity of the secure bus.

The secure profile (`--secure DIR`, see dronestab/security.py) runs Zenoh over TLS with mutual authentication: the
router and every service prove who they are with a certificate signed by this CA, and the router's access control
reads the role from the certificate's common name. So the common name *is* the role (`router`, `link`, `control`,
`operator`, ...); the file name is the identity passed as `--identity` (`operator`, `operator-2`, ... when there
are several operators, all with the common name `operator`, told apart by the organisational unit).

Files written into DIR (keys 0600, the folder 0700): `ca.crt`, `ca.key` (keep it offline once every identity has
its certificate: whoever holds it can mint any role), `<identity>.crt`, `<identity>.key`. Keys are ECDSA P-256 in
PKCS#8 PEM (what rustls, under Zenoh, reads); every certificate names 127.0.0.1 and localhost as subject alternative
names, so a client's name check (`verify_name_on_connect`) passes against the loopback router, and may act as TLS
server and client (a router listens, services connect, peers do both).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dronestab.security import OPERATOR, ROLES, ROUTER

CA_NAME: Final = "ca"
DEFAULT_SERVICES: Final[tuple[str, ...]] = tuple(r for r in ROLES if r != OPERATOR)
DEFAULT_DAYS: Final = 365  # [days] validity of every certificate
MAX_DAYS: Final = 3650  # [days]
MAX_OPERATORS: Final = 100
SAN_DNS: Final = ("localhost",)
SAN_IP: Final = ("127.0.0.1",)
ORGANISATION: Final = "dronestab"
KEY_MODE: Final = 0o600
DIR_MODE: Final = 0o700


class CertError(ValueError):
    """Bad arguments to `dronestab certs` or an unusable folder."""


@dataclass(frozen=True)
class Identity:
    """One key + certificate: `name` is the file stem (`--identity`), `role` the certificate's common name."""

    name: str
    role: str


def identities(services: Sequence[str] = DEFAULT_SERVICES, operators: int = 1) -> list[Identity]:
    """The identities to issue: the router always, each service once, `operators` operators (`operator`,
    `operator-2`, ...). Unknown or repeated roles are refused with the list of known ones."""
    if not 0 <= operators <= MAX_OPERATORS:
        raise CertError(f"--operators must be in [0, {MAX_OPERATORS}], got {operators}")
    out = [Identity(ROUTER, ROUTER)]
    for s in services:
        if s not in ROLES or s == OPERATOR:
            known = ", ".join(r for r in ROLES if r != OPERATOR)
            raise CertError(f"unknown service role {s!r} (known: {known}; operators come from --operators)")
        if any(i.name == s for i in out):
            if s == ROUTER:
                continue  # always issued
            raise CertError(f"service role {s!r} given twice")
        out.append(Identity(s, s))
    out += [Identity(OPERATOR if k == 1 else f"{OPERATOR}-{k}", OPERATOR) for k in range(1, operators + 1)]
    return out


def _name(common_name: str, unit: str | None = None) -> x509.Name:
    attrs = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANISATION)]
    if unit is not None:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit))
    attrs.append(x509.NameAttribute(NameOID.COMMON_NAME, common_name))
    return x509.Name(attrs)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(path, KEY_MODE)  # O_CREAT's mode is masked by umask and ignored for an existing file


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _prepare_dir(out_dir: Path, force: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise CertError(f"{out_dir} exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise CertError(f"{out_dir} is not empty: pass --force to overwrite the certificates in it")
    out_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(out_dir, DIR_MODE)


def make_certs(
    out_dir: Path,
    services: Sequence[str] = DEFAULT_SERVICES,
    operators: int = 1,
    days: int = DEFAULT_DAYS,
    force: bool = False,
    now: datetime.datetime | None = None,
) -> list[Path]:
    """Write a new CA and one key + certificate per identity into `out_dir`; return the files written."""
    if not 1 <= days <= MAX_DAYS:
        raise CertError(f"--days must be in [1, {MAX_DAYS}], got {days}")
    who = identities(services, operators)
    _prepare_dir(out_dir, force)
    start = (now or datetime.datetime.now(datetime.UTC)) - datetime.timedelta(minutes=5)  # clock skew margin
    end = start + datetime.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = _name("dronestab CA")
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    written = [out_dir / f"{CA_NAME}.crt", out_dir / f"{CA_NAME}.key"]
    _write_cert(written[0], ca_cert)
    _write_key(written[1], ca_key)

    san = x509.SubjectAlternativeName(
        [*(x509.DNSName(d) for d in SAN_DNS), *(x509.IPAddress(ipaddress.ip_address(a)) for a in SAN_IP)]
    )
    for ident in who:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(ident.role, ident.name))
            .issuer_name(ca_subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=False,
                    crl_sign=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(san, critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        crt, kf = out_dir / f"{ident.name}.crt", out_dir / f"{ident.name}.key"
        _write_cert(crt, cert)
        _write_key(kf, key)
        written += [crt, kf]
    return written
