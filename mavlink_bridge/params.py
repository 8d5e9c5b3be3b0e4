"""The flight stack's tunable parameters as a typed, PX4-style table bound to :class:`ground.config.Gains`.

A ground station sees the gains of ``configs/gains.toml`` under PX4-style names (at most 16
characters, the length of MAVLink's ``param_id``), all as ``MAV_PARAM_TYPE_REAL32``. Every change is
checked before it can reach the controller: the name must exist, the value must be a finite number in
the parameter's range, the parameter must be writable, and the resulting gains must still satisfy
Stability Condition 1 (``ground.config.check_stability_condition``) and the table's consistency rules
(thrust bounds ordered, each UDE time constant ``epsilon * T*`` at least ``MIN_UDE_TICKS`` periods of
its loop, so the discrete UDE stays a well-resolved low-pass filter). A refused change leaves the
table as it was. The table never touches the flight stack itself: ``set`` returns the new ``Gains``
and the caller hands them to ``FlightStack.apply_gains`` (bumpless).

``FORM_L`` (vehicle 1 only) is not a gain: vehicle 1's formation-size reference L_d comes from its
trajectory. It reads the live L_d through a getter the owner binds (``bind_form_l``) and is writable
only when the owner also binds a setter that can change the reference smoothly; otherwise it is
read-only.

Files use QGroundControl's ``.params`` text format: ``#`` comments, then one tab-separated line per
parameter ``sysid compid name value type``. ``load`` checks every line before it changes anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from ground.config import ETA_CHANNELS, XI_CHANNELS, Gains, VehicleParams, check_stability_condition
from ground.config_file import ConfigError

PARAM_ID_LEN = 16  # MAVLink param_id: char[16], not null-terminated when exactly 16 long
MAV_PARAM_TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
MIN_UDE_TICKS = 2.0  # epsilon * T* must span at least this many loop periods (dt/T <= 0.5)
FORM_L = "FORM_L"
DEFAULT_FORM_L_M = 1.0  # every scenario's initial formation size; reported until a getter is bound
DEFAULT_FORM_L_RANGE_M = VehicleParams().formation_size_bounds_m  # FORM_L's range: the vehicle's bounds
QGC_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1

# ranges: the physical sanity window of each kind of parameter (Stability Condition 1 is checked apart)
GAIN_MAX = 1000.0
T_STAR_MIN_S, T_STAR_MAX_S = 1e-3, 10.0
EPSILON_MIN, EPSILON_MAX = 0.01, 10.0
OBSERVER_GAIN_MIN, OBSERVER_GAIN_MAX = 0.1, 1e4
ATT_REF_W_MIN, ATT_REF_W_MAX = 1.0, 200.0
ATT_REF_ZETA_MIN, ATT_REF_ZETA_MAX = 0.1, 5.0
RATE_MIN_HZ, RATE_MAX_HZ = 1.0, 10000.0
TILT_MIN_DEG, TILT_MAX_DEG = 5.0, 80.0
THR_MIN_LO, THR_MIN_HI = 0.0, 0.5
THR_MAX_LO, THR_MAX_HI = 0.5, 1.0

GainGetter = Callable[[Gains], float]
GainPutter = Callable[[Gains, float], Gains]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its name, unit, closed range [min, max], meaning and how it maps onto ``Gains``.

    ``put`` is None for a read-only parameter. ``FORM_L`` has neither ``get`` nor ``put``: the table
    serves it through the hooks bound with ``ParamTable.bind_form_l``.
    """

    name: str
    unit: str
    min: float
    max: float
    description: str
    get: GainGetter | None
    put: GainPutter | None
    mav_type: int = MAV_PARAM_TYPE_REAL32

    @property
    def read_only(self) -> bool:
        return self.put is None


class ParamFileError(ValueError):
    """A parameter file that cannot be applied; names the file and the line."""

    def __init__(self, path: str | Path, line: int, message: str) -> None:
        self.path = str(path)
        self.line = line
        super().__init__(f"{path}:{line}: {message}" if line else f"{path}: {message}")


# ----------------------------------------------------------------------------------------------
# the specs


def _channel_get(channel: str, attr: str) -> GainGetter:
    return lambda g: float(getattr(g.channels[channel], attr))


def _channel_put(channel: str, attr: str) -> GainPutter:
    def put(g: Gains, v: float) -> Gains:
        channels = dict(g.channels)
        channels[channel] = replace(channels[channel], **{attr: v})
        return replace(g, channels=channels)

    return put


def _field_get(attr: str, scale: float = 1.0) -> GainGetter:
    return lambda g: float(getattr(g, attr)) * scale


def _field_put(attr: str, scale: float = 1.0) -> GainPutter:
    return lambda g, v: replace(g, **{attr: v / scale})


_XI_UNITS = {"psi": ("rad", "yaw"), "x": ("m", "x"), "y": ("m", "y"), "z": ("m", "z (down)")}
_ETA_WHAT = {"phi": "roll", "theta": "pitch"}


def _channel_specs() -> list[ParamSpec]:
    specs: list[ParamSpec] = []
    for ch in XI_CHANNELS:
        p = ch.upper()
        _, what = _XI_UNITS[ch]
        specs += [
            ParamSpec(f"{p}_KP", "1/s^2", 0.0, GAIN_MAX, f"{what}: tracking gain k_p (42), (44)",
                      _channel_get(ch, "kp"), _channel_put(ch, "kp")),
            ParamSpec(f"{p}_KD", "1/s", 0.0, GAIN_MAX, f"{what}: tracking gain k_d (42), (44)",
                      _channel_get(ch, "kd"), _channel_put(ch, "kd")),
            ParamSpec(f"{p}_ALPHA", "1/s^2", 0.0, GAIN_MAX, f"{what}: cooperative gain alpha on the offset error (46)",
                      _channel_get(ch, "alpha"), _channel_put(ch, "alpha")),
            ParamSpec(f"{p}_BETA", "1/s", 0.0, GAIN_MAX, f"{what}: cooperative gain beta on the rate error (46)",
                      _channel_get(ch, "beta"), _channel_put(ch, "beta")),
            ParamSpec(f"{p}_TSTAR", "s", T_STAR_MIN_S, T_STAR_MAX_S, f"{what}: UDE filter time T* (59), T = eps T*",
                      _channel_get(ch, "t_star_s"), _channel_put(ch, "t_star_s")),
        ]  # fmt: skip
    for ch in ETA_CHANNELS:
        p = ch.upper()
        what = _ETA_WHAT[ch]
        specs += [
            ParamSpec(f"{p}_KP", "1/s^2", 0.0, GAIN_MAX, f"{what}: attitude gain k_p (43), (45)",
                      _channel_get(ch, "kp"), _channel_put(ch, "kp")),
            ParamSpec(f"{p}_KD", "1/s", 0.0, GAIN_MAX, f"{what}: attitude gain k_d (43), (45)",
                      _channel_get(ch, "kd"), _channel_put(ch, "kd")),
            ParamSpec(f"{p}_TSTAR", "s", T_STAR_MIN_S, T_STAR_MAX_S, f"{what}: UDE filter time T* (59), T = eps T*",
                      _channel_get(ch, "t_star_s"), _channel_put(ch, "t_star_s")),
        ]  # fmt: skip
    return specs


def build_specs(vehicle_id: int, form_l_range_m: tuple[float, float] = DEFAULT_FORM_L_RANGE_M) -> list[ParamSpec]:
    """The parameter list of vehicle ``vehicle_id`` in index order (PARAM_VALUE.param_index); FORM_L's range
    is the vehicle's formation bounds (``VehicleParams.formation_size_bounds_m``)."""
    specs = [
        ParamSpec("UDE_EPS", "-", EPSILON_MIN, EPSILON_MAX, "UDE singular-perturbation parameter epsilon (59)",
                  _field_get("epsilon"), _field_put("epsilon")),
        *_channel_specs(),
        ParamSpec("LSO_L1", "1/s", OBSERVER_GAIN_MIN, OBSERVER_GAIN_MAX, "yaw-rate observer gain l1 (38), vehicle 2",
                  _field_get("observer_l1"), _field_put("observer_l1")),
        ParamSpec("LSO_L2", "1/s^2", OBSERVER_GAIN_MIN, OBSERVER_GAIN_MAX, "yaw-rate observer gain l2 (38), vehicle 2",
                  _field_get("observer_l2"), _field_put("observer_l2")),
        ParamSpec("ATT_REF_W", "rad/s", ATT_REF_W_MIN, ATT_REF_W_MAX, "attitude command filter natural frequency",
                  _field_get("att_ref_freq_rad_s"), _field_put("att_ref_freq_rad_s")),
        ParamSpec("ATT_REF_ZETA", "-", ATT_REF_ZETA_MIN, ATT_REF_ZETA_MAX, "attitude command filter damping",
                  _field_get("att_ref_damping"), _field_put("att_ref_damping")),
        ParamSpec("RATE_ATT_HZ", "Hz", RATE_MIN_HZ, RATE_MAX_HZ, "attitude loop rate (read-only)",
                  _field_get("attitude_hz"), None),
        ParamSpec("RATE_POS_HZ", "Hz", RATE_MIN_HZ, RATE_MAX_HZ, "position loop and peer rate (read-only)",
                  _field_get("position_hz"), None),
        ParamSpec("MPC_TILTMAX", "deg", TILT_MIN_DEG, TILT_MAX_DEG, "tilt limit on abs(phi_d), abs(theta_d)",
                  _field_get("max_tilt_rad", math.degrees(1.0)), _field_put("max_tilt_rad", math.degrees(1.0))),
        ParamSpec("MPC_THR_MIN", "-", THR_MIN_LO, THR_MIN_HI, "minimum collective thrust, fraction of the maximum",
                  _field_get("min_thrust_ratio"), _field_put("min_thrust_ratio")),
        ParamSpec("MPC_THR_MAX", "-", THR_MAX_LO, THR_MAX_HI, "maximum collective thrust, fraction of the maximum",
                  _field_get("max_thrust_ratio"), _field_put("max_thrust_ratio")),
    ]  # fmt: skip
    if vehicle_id == 1:
        specs.append(ParamSpec(FORM_L, "m", form_l_range_m[0], form_l_range_m[1],
                               "formation size reference L_d (vehicle 1; read-only unless a setter is bound)",
                               None, None))  # fmt: skip
    return specs


def check_consistency(gains: Gains) -> str:
    """Rules across parameters (besides Stability Condition 1); returns why they fail, '' if they hold."""
    if not gains.min_thrust_ratio < gains.max_thrust_ratio:
        return f"MPC_THR_MIN {gains.min_thrust_ratio:g} must be below MPC_THR_MAX {gains.max_thrust_ratio:g}"
    for ch in XI_CHANNELS + ETA_CHANNELS:
        dt = 1.0 / (gains.position_hz if ch in XI_CHANNELS else gains.attitude_hz)
        t = gains.ude_time_constant(ch)
        if t < MIN_UDE_TICKS * dt:
            return f"{ch} UDE T = eps*T* = {t:.4g} s is under {MIN_UDE_TICKS:g} loop periods ({MIN_UDE_TICKS * dt:g} s)"
    return ""


def _config_why(exc: ConfigError) -> str:
    """The message of a ConfigError without its file and key prefix."""
    return str(exc).split(": ", 2)[-1]


def _number(value: object) -> float | None:
    """The value as a float, or None if it is not a real number (bools and strings are not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


# ----------------------------------------------------------------------------------------------
# the table


class ParamTable:
    """The parameters of one vehicle, bound to its current ``Gains``.

    ``set`` validates and returns the new gains; the table adopts them at once (the caller applies
    them to the flight stack). ``rebind`` follows gains changed by someone else.
    """

    def __init__(
        self,
        gains: Gains,
        vehicle_id: int,
        *,
        form_l_get: Callable[[], float] | None = None,
        form_l_set: Callable[[float], tuple[bool, str]] | None = None,
        form_l_range_m: tuple[float, float] = DEFAULT_FORM_L_RANGE_M,
    ) -> None:
        if vehicle_id not in (1, 2):
            raise ValueError(f"vehicle_id must be 1 or 2, got {vehicle_id}")
        self.vehicle_id = vehicle_id
        self.gains = gains
        self.specs = build_specs(vehicle_id, form_l_range_m)
        self._by_name = {s.name: s for s in self.specs}
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self._form_l_value = DEFAULT_FORM_L_M
        self._form_l_get = form_l_get
        self._form_l_set = form_l_set
        self._hooks: dict[str, tuple[Callable[[], float], Callable[[float], tuple[bool, str]] | None]] = {}
        for s in self.specs:
            if len(s.name) > PARAM_ID_LEN:
                raise AssertionError(f"parameter name {s.name!r} is longer than {PARAM_ID_LEN} characters")

    # --- lookup -------------------------------------------------------------------------------
    def names(self) -> list[str]:
        """All names in index order."""
        return [s.name for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._by_name

    def spec(self, name: str) -> ParamSpec:
        return self._by_name[name]

    def index(self, name: str) -> int:
        """Position of ``name`` in the list (MAVLink ``param_index``); KeyError if unknown."""
        return self._index[name]

    def name_at(self, index: int) -> str:
        return self.specs[index].name

    def add_hooked(
        self, spec: ParamSpec, get: Callable[[], float], set_: Callable[[float], tuple[bool, str]] | None = None
    ) -> None:
        """Serve a parameter that is not a gain (e.g. an offboard safety limit) through its owner's hooks.

        The table checks name, type, finiteness and ``spec``'s range; ``set_`` decides the rest and
        returns (ok, why). Without ``set_`` the parameter is read-only.
        """
        if spec.name in self._by_name or len(spec.name) > PARAM_ID_LEN:
            raise ValueError(f"parameter name {spec.name!r} is taken or longer than {PARAM_ID_LEN} characters")
        self._index[spec.name] = len(self.specs)
        self.specs.append(spec)
        self._by_name[spec.name] = spec
        self._hooks[spec.name] = (get, set_)

    def is_read_only(self, name: str) -> bool:
        if name in self._hooks:
            return self._hooks[name][1] is None
        if name == FORM_L:
            return self._form_l_set is None
        return self._by_name[name].read_only

    def get(self, name: str) -> float:
        """Current value in the parameter's unit; KeyError if unknown."""
        spec = self._by_name[name]
        if name in self._hooks:
            return float(self._hooks[name][0]())
        if spec.name == FORM_L:
            if self._form_l_get is not None:
                return float(self._form_l_get())
            return self._form_l_value
        assert spec.get is not None
        return spec.get(self.gains)

    def bind_form_l(
        self, get: Callable[[], float] | None, set_: Callable[[float], tuple[bool, str]] | None = None
    ) -> None:
        """Serve FORM_L from ``get`` (the live L_d) and, if given, accept changes through ``set_``."""
        self._form_l_get = get
        self._form_l_set = set_

    @property
    def form_l_bound(self) -> bool:
        return self._form_l_get is not None

    def rebind(self, gains: Gains) -> None:
        """Adopt gains that were applied elsewhere (e.g. the flight stack's own ``apply_gains``)."""
        self.gains = gains

    # --- change -------------------------------------------------------------------------------
    def check(self, name: object, value: object, gains: Gains | None = None) -> tuple[str, Gains | None, float]:
        """Validate one change against ``gains`` (default: the current ones) without adopting it.

        Returns (reason, new_gains, value): reason is '' when acceptable; new_gains is None for
        FORM_L, whose change goes through its setter.
        """
        base = self.gains if gains is None else gains
        if not isinstance(name, str) or name not in self._by_name:
            return f"{name!r}: unknown parameter", None, math.nan
        v = _number(value)
        if v is None:
            return f"{name}: value must be a number, got {type(value).__name__}", None, math.nan
        if not math.isfinite(v):
            return f"{name}: value must be finite, got {v!r}", None, v
        spec = self._by_name[name]
        if self.is_read_only(name):
            return f"{name}: read-only", None, v
        if not spec.min <= v <= spec.max:
            return f"{name}: {v:g} out of range [{spec.min:g}, {spec.max:g}] {spec.unit}", None, v
        if name == FORM_L or name in self._hooks:
            return "", None, v
        assert spec.put is not None
        new = spec.put(base, v)
        try:
            check_stability_condition(new, name)
        except ConfigError as exc:
            return f"{name}: breaks Stability Condition 1: {_config_why(exc)}", None, v
        why = check_consistency(new)
        if why:
            return f"{name}: {why}", None, v
        return "", new, v

    def set(self, name: object, value: object) -> tuple[bool, str, Gains | None]:
        """Change one parameter; returns (ok, reason, new_gains).

        On success the table holds the new gains and returns them (None for FORM_L, which its setter
        has applied); on refusal nothing changes and ``reason`` says why.
        """
        reason, new, v = self.check(name, value)
        if reason:
            return False, reason, None
        if name in self._hooks:
            setter = self._hooks[name][1]
            assert setter is not None
            try:
                ok, why = setter(v)
            except Exception as exc:  # the owner's hook must not take the link down
                return False, f"{name} setter failed: {exc}", None
            return (True, "", None) if ok else (False, why or f"{name} change refused", None)
        if name == FORM_L:
            assert self._form_l_set is not None
            try:
                ok, why = self._form_l_set(v)
            except Exception as exc:  # the owner's hook must not take the link down
                return False, f"FORM_L setter failed: {exc}", None
            if not ok:
                return False, why or "FORM_L change refused", None
            self._form_l_value = v
            return True, "", None
        assert new is not None
        self.gains = new
        return True, "", new

    # --- files --------------------------------------------------------------------------------
    def save(self, path: str | Path, sysid: int | None = None, compid: int = QGC_COMPONENT_ID) -> None:
        """Write every parameter in QGroundControl's .params format (values exact: Python repr)."""
        sysid = self.vehicle_id if sysid is None else sysid
        lines = [
            f"# Onboard parameters for vehicle {self.vehicle_id} (ycable flight stack)",
            "#",
            "# Read-only parameters are written for information; load() does not apply them.",
            "#",
            "# Vehicle-Id\tComponent-Id\tName\tValue\tType",
        ]
        for s in self.specs:
            lines.append(f"{sysid}\t{compid}\t{s.name}\t{self.get(s.name)!r}\t{s.mav_type}")
        Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")

    def load(self, path: str | Path) -> Gains:
        """Apply a .params file all-or-nothing; returns the new gains (to hand to ``apply_gains``).

        Every line must have five fields (sysid, compid, name, value, type), a known name, type
        REAL32, a finite value in range and no duplicate; read-only parameters are checked for form
        and otherwise ignored. Stability Condition 1 and the consistency rules are checked on the
        final set, so a file may move two coupled parameters together. Raises ParamFileError.
        """
        try:
            text = Path(path).read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as exc:
            raise ParamFileError(path, 0, f"cannot read: {exc}") from None
        candidate = self.gains
        seen: set[str] = set()
        form_l: float | None = None
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split("\t") if "\t" in line else line.split()
            if len(fields) != 5:
                raise ParamFileError(path, lineno, f"expected 5 fields (sysid compid name value type), got {line!r}")
            sys_s, comp_s, name, value_s, type_s = (f.strip() for f in fields)
            try:
                int(sys_s), int(comp_s)
                mav_type = int(type_s)
                value = float(value_s)
            except ValueError:
                raise ParamFileError(path, lineno, f"malformed line {line!r}") from None
            if name not in self._by_name:
                raise ParamFileError(path, lineno, f"unknown parameter {name!r}")
            if name in seen:
                raise ParamFileError(path, lineno, f"{name} appears twice")
            seen.add(name)
            if mav_type != self._by_name[name].mav_type:
                raise ParamFileError(path, lineno, f"{name}: type {mav_type}, expected {self._by_name[name].mav_type}")
            if not math.isfinite(value):
                raise ParamFileError(path, lineno, f"{name}: value must be finite, got {value_s}")
            if self.is_read_only(name):
                continue
            if name in self._hooks:
                raise ParamFileError(path, lineno, f"{name} is not a gain: its owner's config file sets it")
            spec = self._by_name[name]
            if not spec.min <= value <= spec.max:
                raise ParamFileError(
                    path, lineno, f"{name} = {value:g} out of range [{spec.min:g}, {spec.max:g}] {spec.unit}"
                )
            if name == FORM_L:
                form_l = value
                continue
            assert spec.put is not None
            candidate = spec.put(candidate, value)
        try:
            check_stability_condition(candidate, str(path))
        except ConfigError as exc:
            raise ParamFileError(path, 0, f"{exc.key}: breaks Stability Condition 1: {_config_why(exc)}") from None
        why = check_consistency(candidate)
        if why:
            raise ParamFileError(path, 0, why)
        if form_l is not None and form_l != self.get(FORM_L):
            assert self._form_l_set is not None
            ok, why = self._form_l_set(form_l)
            if not ok:
                raise ParamFileError(path, 0, f"FORM_L refused: {why}")
            self._form_l_value = form_l
        self.gains = candidate
        return candidate
