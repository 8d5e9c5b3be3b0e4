"""MAVLink signing keys and their files (the MAVLink side is :mod:`mavlink_bridge.signing`).

A key file holds one line, a passphrase (``ycable keygen`` writes 256 random bits of it); the 32-byte
secret is its SHA-256, the convention of MAVProxy's ``signing`` module and of ArduPilot's tools, so the
same file serves ``signing key <passphrase>`` in MAVProxy. A key file readable by group or others is
refused, as ssh refuses such a private key. Nothing here logs or prints a key.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
from pathlib import Path

from ground.config_file import Table

KEY_LEN = 32


class KeyFileError(ValueError):
    """A key file that is missing, empty, or readable by others; the message names the file."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret of a passphrase: SHA-256 of its UTF-8 bytes (MAVProxy's ``signing key``)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def write_key_file(path: Path, force: bool = False) -> None:
    """A new passphrase of 256 random bits in ``path``, mode 0600 (``ycable keygen``)."""
    if path.exists() and not force:
        raise KeyFileError(f"{path}: exists (a formation's key is not replaced by accident; --force replaces it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_urlsafe(KEY_LEN) + "\n")
    path.chmod(0o600)


def load_key(path: str | Path) -> bytes:
    """The secret of key file ``path``; KeyFileError if it is missing, empty or readable by group or others."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the signing key file: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{path}: the signing key file is open to group or others (mode {mode & 0o777:o}): "
                           f"chmod 600 {path}")  # fmt: skip
    passphrase = text.strip()
    if not passphrase or "\n" in passphrase:
        raise KeyFileError(f"{path}: a signing key file holds one line, the passphrase")
    return key_from_passphrase(passphrase)


def signing_key_path(t: Table, name: str) -> str:
    """A signing key file named in a config (relative to the config's folder), checked now: it exists, is
    private and holds a passphrase; '' when the key is absent or empty (signing off)."""
    key_path = t.path(name)
    if key_path is None:
        return ""
    try:
        load_key(key_path)
    except KeyFileError as exc:
        raise t.error(name, str(exc)) from None
    return str(key_path)
