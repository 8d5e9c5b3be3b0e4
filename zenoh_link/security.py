"""Zenoh security of the inter-vehicle link: mutual TLS and access control (docs/security.md).

**Mutual TLS.** Every session listens and connects on ``tls/`` endpoints with its member certificate
(``zenoh_link.certs``): a session without a certificate of the formation's CA cannot open a link, so it
can neither publish nor subscribe. The name in the peer's certificate is not compared with the host
it was reached at (``verify_name_on_connect`` off): vehicles move between networks and addresses, and
what a session may do is decided by the access control below from the certificate's common name.

**Access control** (Zenoh's ``access_control``, default deny). Its subjects are the certificates'
common names; for the session on the other end named ``vehicle<k>``, a session lets in only what
vehicle k may say (its own ``ycable/<formation>/<k>/**`` puts and liveliness token, and subscriptions to
the other vehicle's keys) and sends it only the other vehicle's data and subscriptions to its own
keys. So vehicle 2's certificate cannot put a packet on vehicle 1's key, nor declare vehicle 1's token.
In peer mode each vehicle enforces it on the other; in client mode the router does (its config:
``router_config``), since a vehicle's only remote there is the router.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from zenoh_link.certs import member_name

PUBLISH = ["put", "delete", "liveliness_token"]
SUBSCRIBE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
KEY_FILE_MODES = 0o077  # group and others: none


class TlsFilesError(ValueError):
    """A TLS folder without the files a member needs, or with a key readable by others."""


def member_files(tls_dir: Path, member: str) -> tuple[Path, Path, Path]:
    """(CA certificate, the member's certificate, its key); TlsFilesError naming what is wrong."""
    files = (tls_dir / "ca.pem", tls_dir / f"{member}.pem", tls_dir / f"{member}.key")
    for f in files:
        if not f.is_file():
            raise TlsFilesError(f"{f}: missing (make the formation's certificates with `ycable certs {tls_dir}`)")
    if files[2].stat().st_mode & KEY_FILE_MODES:
        raise TlsFilesError(f"{files[2]}: the private key is open to group or others: chmod 600 {files[2]}")
    return files


def tls_settings(tls_dir: Path, member: str) -> dict[str, Any]:
    """``transport/link/tls`` of a session that is ``member`` of the formation (mutual TLS)."""
    ca, cert, key = member_files(tls_dir, member)
    return {
        "root_ca_certificate": str(ca),
        "enable_mtls": True,
        "listen_private_key": str(key),
        "listen_certificate": str(cert),
        "connect_private_key": str(key),
        "connect_certificate": str(cert),
        "verify_name_on_connect": False,
    }


def access_control(formation: str) -> dict[str, Any]:
    """``access_control`` of a session facing vehicles 1 and 2 (module docstring)."""
    rules: list[dict[str, Any]] = []
    for k in (1, 2):
        own, other = f"ycable/{formation}/{k}/**", f"ycable/{formation}/{3 - k}/**"
        rules += [
            {"id": f"from{k}", "messages": PUBLISH, "flows": ["ingress"], "permission": "allow", "key_exprs": [own]},
            {"id": f"from{k}_sub", "messages": SUBSCRIBE, "flows": ["ingress"], "permission": "allow",
             "key_exprs": [other]},
            {"id": f"to{k}", "messages": PUBLISH, "flows": ["egress"], "permission": "allow", "key_exprs": [other]},
            {"id": f"to{k}_sub", "messages": SUBSCRIBE, "flows": ["egress"], "permission": "allow", "key_exprs": [own]},
        ]  # fmt: skip
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": member_name(k), "cert_common_names": [member_name(k)]} for k in (1, 2)],
        "policies": [
            {
                "rules": [f"{r}{k}" for r in ("from", "to")] + [f"{r}{k}_sub" for r in ("from", "to")],
                "subjects": [member_name(k)],
            }
            for k in (1, 2)
        ],  # fmt: skip
    }


def session_settings(tls_dir: Path, member: str, formation: str, enforce: bool) -> dict[str, Any]:
    """The config keys of a secured session (for ``ZenohConfig.extra``): TLS, and the access control where
    this session enforces it (``enforce``: a peer-mode vehicle, or a router)."""
    settings: dict[str, Any] = {"transport/link/tls": tls_settings(tls_dir, member)}
    if enforce:
        settings["access_control"] = access_control(formation)
    return settings


def router_config(tls_dir: Path, formation: str, listen: list[str]) -> dict[str, Any]:
    """The config of a zenohd router for client mode: mutual TLS as ``router``, and the access control."""
    return {"mode": "router", "listen/endpoints": listen, "scouting/multicast/enabled": False,
            **session_settings(tls_dir, "router", formation, enforce=True)}  # fmt: skip
