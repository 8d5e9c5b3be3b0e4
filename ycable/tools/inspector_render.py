"""The inspector's display: an :class:`~ycable.tools.inspector_state.InspectorState` as plain text.

``render(state, now_s)`` returns the whole display (no ANSI codes, lines joined by newlines): a
header, one block per vehicle (state, link health, position, attitude, formation, swing, UDE,
message rates, the last STATUSTEXTs) and a line for the other systems (ground stations, ...).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from pymavlink.dialects.v20 import common as mavlink

from ycable.tools.inspector_state import (
    FORMATION_NAMES,
    KNOWN_NAMES,
    RATES_LINE_WIDTH,
    STALE_AFTER_S,
    SWING_NAMES,
    UDE_NAMES,
    InspectorState,
    VehicleView,
)


def _enum_name(enum: str, value: int, prefix: str) -> str:
    """``MAV_STATE`` 3 -> ``STANDBY``; an unknown value as its number."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name.removeprefix(prefix) if entry is not None else str(value)


def mode_flags(base_mode: int) -> list[str]:
    """The MAV_MODE_FLAG names set in ``base_mode`` other than SAFETY_ARMED (shown on its own)."""
    names = []
    for bit in range(7, -1, -1):
        flag = 1 << bit
        if base_mode & flag and flag != mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            names.append(_enum_name("MAV_MODE_FLAG", flag, "MAV_MODE_FLAG_").removesuffix("_ENABLED"))
    return names


def _num(value: float | None, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{format(value, spec)}{unit}"


def _deg(value: float | None, spec: str = "+.2f") -> str:
    return _num(None if value is None else math.degrees(value), spec, " deg")


def render(state: InspectorState, now_s: float) -> str:
    """The whole display at ``now_s`` as plain text (no ANSI codes), lines joined by newlines."""
    lines = [_header(state, now_s)]
    if not state.vehicles:
        lines.append("  waiting for MAVLink messages ...")
    for sysid in state.vehicle_ids():
        lines.append("")
        lines.extend(_vehicle_lines(state, state.vehicles[sysid], now_s))
    others = [v for v in state.vehicles.values() if not v.is_vehicle]
    if others:
        lines.append("")
        items = [
            f"{v.sysid} ({_enum_name('MAV_TYPE', v.mav_type or 0, 'MAV_TYPE_')}, {v.messages} msgs)"
            for v in sorted(others, key=lambda v: v.sysid)
        ]
        lines.append("other systems: " + ", ".join(items))
    return "\n".join(lines)


def _elapsed(state: InspectorState, t_s: float) -> float:
    return t_s - (state.start_s if state.start_s is not None else t_s)


def _header(state: InspectorState, now_s: float) -> str:
    clock = f"t = {_elapsed(state, now_s):.1f} s"
    if state.epoch_clock:
        stamp = datetime.fromtimestamp(now_s, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-5]
        clock = f"log time {stamp} UTC ({clock})"
    n = len(state.vehicle_ids())
    bad = f"{state.bad_data} bad data" + (f" (last: {state.last_bad_reason})" if state.bad_data else "")
    return (
        f"ycable inspect  {state.source}  |  {clock}\n"
        f"{n} vehicle{'s' if n != 1 else ''}  |  {state.messages} msgs, {bad}, {state.unknown} unknown  |  "
        f"rates over the last {state.rate_window_s:g} s  |  lost after {state.lost_after_s:g} s without HEARTBEAT"
    )


def _age(state: InspectorState, t_s: float | None, now_s: float) -> str:
    """`` [7.1 s old]`` when the newest value of a line is stale, else nothing."""
    if t_s is None or now_s - t_s <= STALE_AFTER_S:
        return ""
    return f"  [{now_s - t_s:.1f} s old]"


def _vehicle_lines(state: InspectorState, v: VehicleView, now_s: float) -> list[str]:
    lost = state.is_lost(v.sysid, now_s)
    kind = "?" if v.mav_type is None else _enum_name("MAV_TYPE", v.mav_type, "MAV_TYPE_")
    pilot = "?" if v.autopilot is None else _enum_name("MAV_AUTOPILOT", v.autopilot, "MAV_AUTOPILOT_")
    comps = ",".join(str(c) for c in sorted(v.components))
    title = f"== sysid {v.sysid}  (comp {comps})  {kind} / {pilot}" + ("  ** LOST **" if lost else "")
    out = [title]

    if v.last_heartbeat_s is None:
        armed_state = "no HEARTBEAT yet"
    else:
        status = "?" if v.system_status is None else _enum_name("MAV_STATE", v.system_status, "MAV_STATE_")
        flags = "|".join(mode_flags(v.base_mode)) or "none"
        armed_state = (
            f"{'ARMED' if v.armed else 'disarmed'}  {status}  custom_mode {v.custom_mode}  "
            f"base_mode 0x{v.base_mode:02x} [{flags}]"
        )
    out.append(f"  state      {armed_state}")

    age = state.heartbeat_age_s(v.sysid, now_s)
    health = f"LOST (no heartbeat for {age:.1f} s)" if lost else f"OK (heartbeat {age:.1f} s ago)"
    reported = (
        f"  |  reported: comm errors {v.errors_comm}, drop {v.drop_rate_comm / 100:.1f}%"
        if v.errors_comm is not None and v.drop_rate_comm is not None
        else ""
    )
    out.append(
        f"  link       {health}  |  {v.messages} msgs  |  seq lost {v.seq_lost}  |  non-finite {v.non_finite}{reported}"
    )

    p = v.position
    pos = (
        "-"
        if p is None
        else f"x {p[0]:+.3f}  y {p[1]:+.3f}  z {p[2]:+.3f} m   vx {p[3]:+.2f}  vy {p[4]:+.2f}  vz {p[5]:+.2f} m/s"
    )
    out.append(f"  position   {pos}{_age(state, v.position_s, now_s)}")
    a = v.attitude
    att = "-" if a is None else f"roll {_deg(a[0], '+.1f')}  pitch {_deg(a[1], '+.1f')}  yaw {_deg(a[2], '+.1f')}"
    out.append(f"  attitude   {att}{_age(state, v.attitude_s, now_s)}")

    size, size_d = v.value("L"), v.value("L_D")
    err = "-" if size is None or size_d is None else f"{(size - size_d) * 1e3:+.1f} mm"
    peer_miss, holding = v.value("PEER_MISS"), v.value("HOLDING")
    out.append(
        f"  formation  L {_num(size, '.4f', ' m')}  L_d {_num(size_d, '.4f', ' m')}  L-L_d {err}  "
        f"FYAW {_deg(v.value('FYAW'), '+.1f')}  PEER_MISS {_num(peer_miss, '.0f')}  "
        f"HOLDING {_num(holding, '.0f')}{_age(state, v.newest(FORMATION_NAMES), now_s)}"
    )
    out.append(
        f"  swing      alpha {_deg(v.value('ALPHA'))}  beta {_deg(v.value('BETA'))}  "
        f"tension {_num(v.value('TENSION'), '.3f', ' N')}{_age(state, v.newest(SWING_NAMES), now_s)}"
    )
    ude = [_num(v.value(n), "+.3f") for n in UDE_NAMES]
    out.append(
        f"  UDE        x {ude[0]}  y {ude[1]}  z {ude[2]} m/s^2   "
        f"psi {ude[3]}  phi {ude[4]}  theta {ude[5]} rad/s^2{_age(state, v.newest(UDE_NAMES), now_s)}"
    )
    other = sorted(n for n in v.named if n not in KNOWN_NAMES)
    if other:
        out.append("  other      " + "  ".join(f"{n} {v.named[n][0]:.4g}" for n in other))

    out.extend(_rate_lines(state, v, now_s))
    if v.statustexts:
        for i, st in enumerate(reversed(v.statustexts)):  # newest first
            sev = _enum_name("MAV_SEVERITY", st.severity, "MAV_SEVERITY_")
            label = "  statustext " if i == 0 else " " * 13
            out.append(f"{label}t={_elapsed(state, st.t_s):7.1f} s  {sev:<9} {st.text}")
    else:
        out.append("  statustext -")
    return out


def _rate_lines(state: InspectorState, v: VehicleView, now_s: float) -> list[str]:
    items = []
    for kind in sorted(v.arrivals):
        item = f"{kind} {state.rate_hz(v.sysid, kind, now_s):.1f}"
        if kind == "NAMED_VALUE_FLOAT":
            item += f" ({len(v.named)} names)"
        items.append(item)
    lines: list[str] = []
    label = "  rates Hz   "
    current = label
    for item in items or ["-"]:
        if len(current) + len(item) > RATES_LINE_WIDTH and len(current) > len(label):
            lines.append(current.rstrip())
            current = " " * len(label)
        current += item + "  "
    lines.append(current.rstrip())
    return lines
