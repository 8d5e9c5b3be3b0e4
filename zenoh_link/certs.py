"""The formation's certificates for Zenoh over mutual TLS (``ycable certs``), made with ``cryptography``.

One formation CA signs one certificate per member: ``vehicle1``, ``vehicle2`` (each vehicle's link) and
``router`` (a zenohd router, for client mode). The member's name is its certificate's common name:
Zenoh's access control names its subjects by it (``zenoh_link.security``), so the certificate decides
what a session may publish. Keys are ECDSA P-256, written mode 600; the CA's key too (it is needed only
to add or replace a member: keep it off the vehicles).

Files in the folder: ``ca.pem`` (the CA certificate, every member's trust root), ``ca.key``, and
``<name>.pem`` / ``<name>.key`` per member.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

MEMBERS = ("vehicle1", "vehicle2", "router")
CA_NAME = "ycable formation CA"
DEFAULT_DAYS = 365
CLOCK_SKEW = datetime.timedelta(minutes=5)  # valid from a little before now: clocks of two vehicles differ
CA_USAGE = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                         key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
                         decipher_only=False)  # fmt: skip


def member_name(vehicle_id: int) -> str:
    """The common name of vehicle ``vehicle_id``'s certificate."""
    return f"vehicle{vehicle_id}"


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    path.chmod(0o600)


def make_formation_certs(
    folder: Path, hosts: tuple[str, ...] = ("127.0.0.1", "localhost"), days: int = DEFAULT_DAYS, force: bool = False
) -> list[Path]:
    """A new CA and a certificate per member in ``folder``; the files written. ``hosts`` go into each
    certificate's subject alternative names (for a client that checks the name it connected to)."""
    if not days > 0:
        raise ValueError(f"days must be > 0, got {days}")
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "ca.pem").exists() and not force:
        raise FileExistsError(f"{folder}: holds a formation CA already (--force replaces every certificate)")
    now = datetime.datetime.now(datetime.UTC)
    until = now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name(CA_NAME))
        .issuer_name(_name(CA_NAME))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW)
        .not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(CA_USAGE, critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    written = [folder / "ca.pem", folder / "ca.key"]
    written[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(written[1], ca_key)
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for member in MEMBERS:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(member))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - CLOCK_SKEW)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )  # fmt: skip
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        pem, kpath = folder / f"{member}.pem", folder / f"{member}.key"
        pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(kpath, key)
        written += [pem, kpath]
    return written
