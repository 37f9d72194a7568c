"""``stlfleet certs``: a fleet CA and one certificate per process, for trials of the secure
profile (:mod:`protocol.security`). ECDSA P-256 keys, written with ``cryptography``.

Each process certificate has its role as common name (what the access-control rules match),
the fleet name as organisation, both server and client use (every peer listens and dials),
and subject alternative names ``<role>``, ``localhost``, ``127.0.0.1`` and ``::1``.
Private keys are written 0600, the directory 0700.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from stlfleet.protocol.security import (
    MANIFEST,
    MANIFEST_FORMAT,
    RobotKeys,
    SecurityError,
    fleet_roles,
)

__all__ = ["write_fleet_certs"]


def _name(common_name: str, fleet: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, fleet),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # also when the file existed (--force) or the umask was wider


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _ca(
    fleet: str, now: dt.datetime, days: int
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"stlfleet CA {fleet}", fleet)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _leaf(
    role: str,
    fleet: str,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    now: dt.datetime,
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = [
        x509.DNSName(role),
        x509.DNSName("localhost"),
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
        x509.IPAddress(ipaddress.ip_address("::1")),
    ]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(role, fleet))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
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
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _check_target(directory: Path, force: bool) -> None:
    """Refuse a file, a directory of something else, or (without ``force``) existing certs."""
    if directory.exists() and not directory.is_dir():
        raise SecurityError(f"{directory} exists and is not a directory")
    if not directory.exists():
        return
    entries = sorted(p.name for p in directory.iterdir())
    if not entries:
        return
    if MANIFEST not in entries:
        shown = ", ".join(entries[:5]) + (", …" if len(entries) > 5 else "")
        raise SecurityError(
            f"{directory} is not empty and holds no {MANIFEST} ({shown}): it is not a "
            f"certificate directory of `stlfleet certs`; give an empty or new directory"
        )
    if not force:
        raise SecurityError(
            f"{directory} already holds fleet certificates; use --force to replace them "
            f"(every process then needs the new ones)"
        )


def write_fleet_certs(
    directory: Path,
    fleet: str,
    agents: Sequence[int],
    *,
    robots: Sequence[RobotKeys] = (),
    days: int = 365,
    force: bool = False,
) -> list[Path]:
    """Write the CA, one certificate and key per role (:func:`protocol.security.fleet_roles`)
    and the manifest into ``directory``; return the files written. ``robots``: the ROS 2
    robots' keys (a deployment file's), which add their drivers' and the bridge's roles and go
    into the manifest for the access rules. SecurityError when ``directory`` holds something
    else, or already holds certificates and not ``force``."""
    if not isinstance(fleet, str) or not fleet.strip() or len(fleet) > 64:
        raise SecurityError(f"fleet name must be 1..64 characters, got {fleet!r}")
    if days < 1:
        raise SecurityError(f"certificate validity must be at least 1 day, got {days}")
    roles = fleet_roles(agents, robots)  # validates the ids
    if any(r.agent not in agents for r in robots):
        raise SecurityError(f"robots of agents {[r.agent for r in robots]} not all in {agents}")
    directory = Path(directory)
    _check_target(directory, force)
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    now = dt.datetime.now(dt.UTC)
    ca_key, ca_cert = _ca(fleet, now, days)
    written = [directory / "ca.pem", directory / "ca.key"]
    _write(written[0], ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    _write(written[1], _key_pem(ca_key), 0o600)
    for role in roles:
        key, cert = _leaf(role, fleet, ca_key, ca_cert, now, days)
        _write(directory / f"{role}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(directory / f"{role}.key", _key_pem(key), 0o600)
        written += [directory / f"{role}.pem", directory / f"{role}.key"]
    manifest = {
        "format": MANIFEST_FORMAT,
        "fleet": fleet,
        "agents": sorted(set(agents)),
        "roles": list(roles),
        **({"robots": [r.to_json() for r in robots]} if robots else {}),
        "not_after": (now + dt.timedelta(days=days)).isoformat(timespec="seconds"),
    }
    _write(directory / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode(), 0o644)
    written.append(directory / MANIFEST)
    return written
