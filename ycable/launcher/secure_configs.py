"""A config folder with issue 13's security turned on (for the tests and the fuzz bench): a fresh signing key
and fresh formation certificates, named in its sitl.toml and offboard.toml (docs/security.md)."""

from __future__ import annotations

from pathlib import Path

from ground.signing_key import write_key_file
from zenoh_link.certs import make_formation_certs


def secure_configs(cfg: Path, *, sitl_key: bool = True, tls: bool = True, offboard_keys: tuple[str, ...] = ()) -> str:
    """Turn issue 13's security on in the config folder ``cfg`` (a copy of configs/): a fresh signing key
    in sitl.toml's [signing] (``sitl_key``) and in offboard.toml's ``offboard_keys`` (gcs_key_file,
    autopilot_key_file), fresh certificates in [zenoh] tls_dir (``tls``). Returns the passphrase."""
    write_key_file(cfg / "formation.key")
    edits = [("sitl.toml", "key_file", "formation.key")] if sitl_key else []
    edits += [("offboard.toml", k, "formation.key") for k in offboard_keys]
    if tls:
        make_formation_certs(cfg / "zenoh_certs")
        edits.append(("sitl.toml", "tls_dir", "zenoh_certs"))
    for name, key, value in edits:
        text = (cfg / name).read_text()
        assert f'{key} = ""' in text, (name, key)
        (cfg / name).write_text(text.replace(f'{key} = ""', f'{key} = "{value}"', 1))
    return (cfg / "formation.key").read_text().strip()
