"""``ycable keygen`` and ``ycable certs``: the formation's secrets (docs/security.md).

    ycable keygen ~/.config/ycable/formation.key      # MAVLink signing: [signing] in sitl.toml / offboard.toml
    ycable certs ~/.config/ycable/zenoh               # Zenoh mutual TLS: [zenoh] tls_dir in sitl.toml

A key file holds a passphrase of 256 random bits, mode 600; the signing secret is its SHA-256, as in
MAVProxy (``module load signing`` then ``signing key <passphrase>``). The passphrase is never printed.
The certificates: a formation CA and one certificate per member (vehicle1, vehicle2, router), keys
mode 600; copy ca.pem and a vehicle's own pair to that vehicle, and keep ca.key off the vehicles.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ground.signing_key import KeyFileError, write_key_file
from ycable.cli.common import EXIT_OK, UsageError
from zenoh_link.certs import DEFAULT_DAYS, make_formation_certs


def _keygen(args: argparse.Namespace) -> int:
    try:
        write_key_file(args.path, force=args.force)
    except KeyFileError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {args.path} (mode 600). Name it in [signing] of configs/sitl.toml or offboard.toml; in MAVProxy:")
    print(f"  module load signing; signing key $(cat {args.path})")
    return EXIT_OK


def register_keygen(sub: Any) -> None:
    p = sub.add_parser("keygen", help="write a new MAVLink signing key file", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("path", type=Path, help="the key file to write")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=_keygen)


def _certs(args: argparse.Namespace) -> int:
    try:
        hosts = tuple(args.host) if args.host else ("127.0.0.1", "localhost")
        files = make_formation_certs(args.folder, hosts, args.days, force=args.force)
    except (FileExistsError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {len(files)} files to {args.folder}: {', '.join(f.name for f in files)}")
    print("Name the folder in [zenoh] tls_dir of configs/sitl.toml; a vehicle needs ca.pem and its own .pem/.key.")
    return EXIT_OK


def register_certs(sub: Any) -> None:
    p = sub.add_parser("certs", help="make the formation's Zenoh TLS certificates", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("folder", type=Path, help="the folder to write ca.pem, ca.key and each member's pair into")
    p.add_argument(
        "--host",
        action="append",
        default=None,
        help="a host name or address in every certificate (repeatable; default 127.0.0.1, localhost)",
    )
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity (default {DEFAULT_DAYS})")
    p.add_argument("--force", action="store_true", help="replace the certificates in the folder")
    p.set_defaults(func=_certs)
