"""``ycable keygen``: a MAVLink signing key file for a formation (or one link).

    ycable keygen ~/.config/ycable/formation.key      # then [signing] key_file in sitl.toml / offboard.toml

The file holds a passphrase of 256 random bits, mode 600; the signing secret is its SHA-256, as in
MAVProxy (``module load signing`` then ``signing key <passphrase>``). The passphrase is never printed.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ground.signing_key import KeyFileError, write_key_file
from ycable.cli.common import EXIT_OK, UsageError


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
