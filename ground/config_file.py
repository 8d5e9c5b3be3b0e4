"""Reading typed values out of a TOML file in ``configs/``, with errors that name the file and the key.

Every config loader (vehicle, gains, scenarios, SITL, offboard) is built on :class:`Table`: it reads
one table, checks each value's type and range, remembers which keys it read so that ``done()`` can
reject a typo, and raises :class:`ConfigError` with the file and the dotted key path.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A config value is missing, of the wrong type or out of range."""

    def __init__(self, file: str | Path, key: str, message: str) -> None:
        self.file = str(file)
        self.key = key
        super().__init__(f"{file}: {key}: {message}")


REQUIRED = object()  # the default of a key that must be present


class Table:
    """Reads typed values from one TOML table, remembering the file and key path for errors."""

    def __init__(self, data: dict[str, Any], file: str | Path, prefix: str = "") -> None:
        self.data = data
        self.file = file
        self.prefix = prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.file, self.key(name), message)

    def has(self, name: str) -> bool:
        return name in self.data

    def table(self, name: str, required: bool = True) -> Table:
        self.used.add(name)
        value = self.data.get(name)
        if value is None:
            if required:
                raise self.error(name, "missing table")
            value = {}
        if not isinstance(value, dict):
            raise self.error(name, f"must be a table, got {type(value).__name__}")
        return Table(value, self.file, f"{self.key(name)}.")

    def tables(self, name: str) -> list[Table]:
        """An array of tables (``[[name]]``); empty when absent."""
        self.used.add(name)
        value = self.data.get(name, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(name, "must be an array of tables")
        return [Table(v, self.file, f"{self.key(name)}[{i}].") for i, v in enumerate(value)]

    def raw(self, name: str, default: Any = REQUIRED) -> Any:
        """The value as written, of any type (marked read); for the few keys a loader checks itself."""
        self.used.add(name)
        if name not in self.data:
            if default is REQUIRED:
                raise self.error(name, "missing")
            return default
        return self.data[name]

    def number(
        self,
        name: str,
        default: Any = None,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        value = self.raw(name, REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(name, f"must be finite, got {value!r}")
        if gt is not None and not value > gt:
            raise self.error(name, f"must be > {gt:g}, got {value:g}")
        if ge is not None and not value >= ge:
            raise self.error(name, f"must be >= {ge:g}, got {value:g}")
        if lt is not None and not value < lt:
            raise self.error(name, f"must be < {lt:g}, got {value:g}")
        if le is not None and not value <= le:
            raise self.error(name, f"must be <= {le:g}, got {value:g}")
        return value

    def integer(self, name: str, lo: int, hi: int, default: int | None = None) -> int:
        """A whole number in [lo, hi] (TOML may write it 5 or 5.0; 5.5 is an error naming the key)."""
        value = self.number(name, default, ge=lo, le=hi)
        if value != int(value):
            raise self.error(name, f"must be an integer, got {value:g}")
        return int(value)

    def vector(self, name: str, size: int, default: Any = None) -> tuple[float, ...]:
        value = self.raw(name, REQUIRED if default is None else default)
        if not isinstance(value, (list, tuple)) or len(value) != size:
            raise self.error(name, f"must be a list of {size} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise self.error(name, f"must hold finite numbers, got {value!r}")
            out.append(float(v))
        return tuple(out)

    def numbers(self, name: str) -> tuple[float, ...]:
        """A non-empty list of finite numbers, of any length."""
        value = self.raw(name)
        if not isinstance(value, list) or not value:
            raise self.error(name, f"must be a non-empty list of numbers, got {value!r}")
        return self.vector(name, len(value))

    def points(self, name: str) -> tuple[tuple[float, float], ...]:
        value = self.raw(name, REQUIRED)
        if not isinstance(value, list) or len(value) < 2:
            raise self.error(name, "must be a list of at least two [x, y] points")
        pts = []
        for v in value:
            ok = isinstance(v, list) and len(v) == 2
            ok = ok and all(not isinstance(c, bool) and isinstance(c, (int, float)) and math.isfinite(c) for c in v)
            if not ok:
                raise self.error(name, f"each point must be [x, y] with finite numbers, got {v!r}")
            pts.append((float(v[0]), float(v[1])))
        return tuple(pts)

    def string(self, name: str, default: Any = None, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, REQUIRED if default is None else default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def path(self, name: str) -> Path | None:
        """An optional file or folder name: None when absent or empty; relative to the config file's folder."""
        raw = self.string(name, "")
        if not raw:
            return None
        p = Path(raw).expanduser()
        return p if p.is_absolute() else Path(self.file).parent / p

    def boolean(self, name: str, default: Any = None) -> bool:
        value = self.raw(name, REQUIRED if default is None else default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, got {value!r}")
        return value

    def done(self) -> None:
        """Reject keys nobody read: a typo must not silently fall back to a default."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], "unknown key")


def resolve_named(name_or_path: str, folder: Path, what: str) -> Path:
    """``name`` names ``folder/name.toml`` (a scenario, a campaign); a ``.toml`` or an existing file is a path.

    An unknown name is a ConfigError listing the known ones."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return p
    candidate = folder / f"{name_or_path}.toml"
    if not candidate.exists():
        known = ", ".join(sorted(f.stem for f in folder.glob("*.toml")))
        raise ConfigError(candidate, "-", f"no such {what} (known: {known})")
    return candidate


def read_toml(path: Path) -> dict[str, Any]:
    """The file's top-level table; a missing, unreadable or malformed file is a ConfigError naming it."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "-", "file not found") from None
    except OSError as exc:
        raise ConfigError(path, "-", f"cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "-", f"invalid TOML: {exc}") from None
