"""The offboard controller's own ground-station link: its parameters, the commands it takes, its events.

A controller started with ``--gcs udpout:HOST:PORT`` serves a :class:`~mavlink_bridge.gcs.GcsLink`
(the flight stack's gains, vehicle 1's FORM_L read-only, and the ``OFB_*`` safety limits below) and
answers:

* ARM (COMPONENT_ARM_DISARM param1 1): an arming *request*, carried out when both vehicles are
  healthy; a disarm is refused (disarm through the autopilot) and hands back to the hold instead;
* DO_PAUSE_CONTINUE param1 0: hand back to the autopilot's hold;
* DO_GRIPPER release: passed on to the autopilot (``release``), whose gripper opens the hook.

``OFB_*`` parameters are ``configs/offboard.toml``'s safety limits, live: OFB_TILTMAX = [limits]
MPC_TILTMAX_AIR, OFB_THR_MIN/MAX = MPC_THR_MIN/MAX, OFB_THR_HOVER = [thrust] hover_thrust,
OFB_XY_VEL_MAX, OFB_Z_VEL_UP/DN = MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN (OFB_: the gains' own
MPC_TILTMAX and MPC_THR_MIN/MAX, which bound (55)-(58) in the position loop, keep their names). A
change lands in :class:`LiveSettings`, the one place the controller reads them from.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from pymavlink.dialects.v20 import common as M

from flightstack.attitude_setpoint import AttitudeSetpoint, SetpointLimits
from flightstack.telemetry_view import StackTelemetry
from flightstack.vehicle import FlightStack, Measurements
from ground.offboard_config import OffboardConfig
from mavlink_bridge.gcs import GcsLink
from mavlink_bridge.params import ParamSpec, ParamTable
from mavlink_bridge.signing import link_signing
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger("offboard")
EPOCH_US = 1_767_225_600_000_000  # tlog stamps of the link: this epoch + the controller's clock
SEVERITY = {"info": M.MAV_SEVERITY_INFO, "warning": M.MAV_SEVERITY_WARNING, "error": M.MAV_SEVERITY_ERROR}


@dataclass
class LiveSettings:
    """What a ground station may change while the controller runs: limits, arming and stop requests."""

    limits: SetpointLimits
    ocfg: OffboardConfig
    arm_requested: bool = False
    stop_reason: str = ""

    def stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason


def parse_udpout(url: str) -> tuple[str, int]:
    """'udpout:host:port' (or 'host:port') -> (host, port) for the ground-station link."""
    text = url[len("udpout:") :] if url.startswith("udpout:") else url
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"ground-station link must be udpout:HOST:PORT, got {url!r}")
    return host, int(port)


# name, unit, range, meaning, the SetpointLimits field, to it from the parameter's unit
OFB_LIMITS = (
    ("OFB_TILTMAX", "deg", 5.0, 89.0, "tilt limit of the attitude setpoint", "tilt_max_rad", math.radians),
    ("OFB_THR_MIN", "", 0.0, 0.5, "normalized thrust floor", "thrust_min", float),
    ("OFB_THR_MAX", "", 0.5, 1.0, "normalized thrust ceiling", "thrust_max", float),
    ("OFB_THR_HOVER", "", 0.05, 0.95, "normalized thrust that holds the vehicle alone", "hover_thrust", float),
)
# name, meaning, the OffboardConfig field (m/s)
OFB_VELOCITIES = (
    ("OFB_XY_VEL_MAX", "horizontal speed that hands back", "vel_xy_max_m_s"),
    ("OFB_Z_VEL_UP", "climb rate that hands back", "vel_z_max_up_m_s"),
    ("OFB_Z_VEL_DN", "descent rate that hands back", "vel_z_max_dn_m_s"),
)
Getter = Callable[[], float]
Setter = Callable[[float], tuple[bool, str]]


def offboard_specs(settings: LiveSettings) -> list[tuple[ParamSpec, Getter, Setter]]:
    """The OFB_* parameters bound to ``settings``: each spec with its getter and its setter."""
    out: list[tuple[ParamSpec, Getter, Setter]] = []
    for name, unit, lo, hi, text, attr, to_internal in OFB_LIMITS:
        back = math.degrees if to_internal is math.radians else float

        def get(a: str = attr, b: Callable[[float], float] = back) -> float:
            return b(getattr(settings.limits, a))

        def put(v: float, a: str = attr, f: Callable[[float], float] = to_internal) -> tuple[bool, str]:
            try:
                settings.limits = replace(settings.limits, **{a: f(v)})  # SetpointLimits checks the whole set
            except ValueError as exc:
                return False, str(exc)
            log.info("limit %s = %g", a, f(v))
            return True, ""

        out.append((ParamSpec(name, unit, lo, hi, text, None, None), get, put))
    for name, text, attr in OFB_VELOCITIES:

        def get_v(a: str = attr) -> float:
            return float(getattr(settings.ocfg, a))

        def put_v(v: float, a: str = attr) -> tuple[bool, str]:
            settings.ocfg = replace(settings.ocfg, **{a: v})
            log.info("limit %s = %g", a, v)
            return True, ""

        out.append((ParamSpec(name, "m/s", 0.1, 20.0, text, None, None), get_v, put_v))
    return out


class OffboardTelemetry(StackTelemetry):
    """The flight stack's view, but the attitude target a ground station sees is the SET_ATTITUDE_TARGET
    the controller sent its autopilot (the offboard path runs no attitude loop of its own, so the stack's
    filtered attitude reference is never written)."""

    def __init__(self, fs: FlightStack, sent: AttitudeSetpoint) -> None:
        super().__init__(fs)
        self.sent = sent

    def attitude_target(self) -> tuple[float, float, float, float]:
        sp = self.sent
        return float(sp.roll_rad), float(sp.pitch_rad), float(sp.yaw_rad), float(sp.thrust)


class GcsHooks:
    """Vehicle ``vehicle_id``'s ground-station link and what it may do (module docstring)."""

    def __init__(
        self,
        vehicle_id: int,
        url: str,
        fs: FlightStack,
        sent: AttitudeSetpoint,
        settings: LiveSettings,
        sysid: int,
        rates_hz: dict[str, float],
        release: Callable[[], str | bool],
        tlog_path: Path,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.settings = settings
        self.params = ParamTable(fs.gains, vehicle_id, form_l_range_m=fs.vehicle.formation_size_bounds_m)
        self._offboard_params()
        if vehicle_id == 1:  # vehicle 1's L_d, read-only: it comes from the mission
            self.params.bind_form_l(lambda: float(fs.formation_size[0]))
        self.last_seen_s: float | None = None
        host, port = parse_udpout(url)
        self.link = GcsLink(OffboardTelemetry(fs, sent), self.params, sysid, settings.ocfg.component_id,
                            gcs_addr=(host, port), bind=("0.0.0.0", 0), on_command=self._on_command,
                            on_release=release, in_air=lambda: True, armed=False, rates_hz=rates_hz,
                            tlog=TlogWriter(tlog_path), tlog_epoch_us=EPOCH_US,
                            signing=link_signing(settings.ocfg.gcs_key_file, 0))  # fmt: skip

    def service(self, now_s: float, armed: bool, meas: Measurements | None) -> None:
        link = self.link
        link.armed = armed
        if meas is not None:
            link.update_state(meas)
        link.service(now_s)

    def event(self, level: str, text: str) -> None:
        self.link.statustext(SEVERITY[level], text)

    def lost(self, now_s: float) -> bool:
        """No ground station heard for ``gcs_timeout_s`` (after one was heard at all)."""
        seen = self.link.gcs_last_seen_s()
        if seen is not None:
            self.last_seen_s = seen if self.last_seen_s is None else max(self.last_seen_s, seen)
        return self.last_seen_s is not None and now_s - self.last_seen_s > self.settings.ocfg.gcs_timeout_s

    def release_acked(self, ok: bool) -> None:
        """The autopilot's answer to a release: a refusal lets the ground station try again."""
        self.link.released = ok

    def close(self) -> None:
        self.link.close()

    def _on_command(self, command: int, params: list[float]) -> tuple[int, str]:
        s = self.settings
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if params[0] == 1.0:
                s.arm_requested = True
                return M.MAV_RESULT_ACCEPTED, "Arming requested: arms when both vehicles are healthy"
            s.stop("the ground station asked to disarm: holding instead")
            return M.MAV_RESULT_DENIED, "Disarm through the autopilot; the controller hands back to hold"
        if command == M.MAV_CMD_DO_PAUSE_CONTINUE and params[0] == 0.0:
            s.stop("paused by the ground station")
            return M.MAV_RESULT_ACCEPTED, "Handing back to the autopilot's hold"
        return M.MAV_RESULT_UNSUPPORTED, ""

    def _offboard_params(self) -> None:
        for spec, get, put in offboard_specs(self.settings):
            self.params.add_hooked(spec, get, put)
