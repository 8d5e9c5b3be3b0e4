"""Typed settings of ``ycable offboard`` from ``configs/offboard.toml``, validated on load."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from ground.config import XI_CHANNELS, Gains, VehicleParams
from ground.config_file import CONFIG_DIR, ConfigError, Table, read_toml
from ground.signing_key import signing_key_path

AUTOPILOTS = ("px4", "ardupilot")
THRUST_MEANINGS = ("climb_rate", "thrust")
MIN_SETPOINT_HZ = 50.0  # the floor; PX4 itself needs > 2 Hz
TELEMETRY_STREAMS = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")
FRAME_SOURCES = ("mocap", "gps")  # [frame] source: one shared external frame, or per-vehicle GPS EKF origins
FRAME_GATES = ("enforce", "warn")  # [frame] gate: refuse to engage on a poor frame, or only warn (research runs)
# [ardupilot] hold_mode: the ArduCopter modes that hold where they are with no pilot input (docs/offboard.md,
# "Hand-back"); LOITER, ALT_HOLD and POSHOLD follow the throttle stick and descend without one.
# Mode numbers as mavlink_bridge.modes (this layer does not import it).
ARDUPILOT_HOLD_MODES = {17: "BRAKE", 4: "GUIDED"}
FORMATION_ORIGIN_VEHICLE1 = "vehicle1"  # [frame] formation_origin: vehicle 1's EKF origin (else [lat, lon, alt])


@dataclass(frozen=True)
class FrameConfig:
    """``[frame]``: which frame the two vehicles' positions share and how good it must be (docs/offboard.md)."""

    source: str = "mocap"
    mocap_accuracy_m: float = 0.005  # per vehicle, each axis: the declared accuracy of the shared frame
    formation_origin: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m; None: vehicle 1's origin
    max_relative_error_fraction: float = 0.05  # of the gate length (flightstack.frame.gate_length_m)
    gate: str = "enforce"
    accuracy_timeout_s: float = 3.0  # gps: an accuracy report older than this is no accuracy
    accuracy_stream_hz: float = 2.0  # gps: ESTIMATOR_STATUS and GPS_RAW_INT requested at this rate
    origin_tolerance_m: float = 0.01  # two origins (or one origin re-sent) this close are the same point


@dataclass(frozen=True)
class OffboardConfig:
    setpoint_hz: float = 50.0
    component_id: int = 191
    heartbeat_wait_s: float = 30.0
    autopilot_heartbeat_hz: float = 50.0  # ArduPilot's HEARTBEAT asked at this rate (PX4 refuses it)
    ude_min_ticks: float = 4.0
    stream_rates_hz: tuple[tuple[str, float], ...] = (("LOCAL_POSITION_NED", 50.0), ("ATTITUDE_QUATERNION", 50.0))
    min_rate_fraction: float = 0.6
    rate_window_s: float = 1.0
    stale_timeout_s: float = 0.3
    max_position_jump_m: float = 1.0
    max_bad_samples: int = 5
    peer_timeout_s: float = 0.5
    gcs_timeout_s: float = 5.0
    pre_offboard_stream_s: float = 1.5
    mode_retry_s: float = 1.0
    mode_attempts: int = 5
    min_engage_height_m: float = 0.5
    takeoff_height_m: float = 2.5
    takeoff_tolerance_m: float = 0.3
    takeoff_settled_m_s: float = 0.3
    tilt_max_rad: float = math.radians(35.0)
    thrust_min: float = 0.12
    thrust_max: float = 0.9
    vel_xy_max_m_s: float = 3.0
    vel_z_max_up_m_s: float = 2.0
    vel_z_max_dn_m_s: float = 1.5
    hover_thrust: float | None = None  # None: from the vehicle model (m_q g / max thrust)
    ardupilot_thrust_meaning: str = "climb_rate"
    climb_rate_up_m_s: float = 2.5
    climb_rate_down_m_s: float = 1.5
    ardupilot_hold_mode: int = 17  # BRAKE
    params_read_timeout_s: float = 5.0
    px4_offboard_loss_max_s: float = 1.0
    px4_loss_actions: tuple[int, ...] = (0, 5)
    ardupilot_guid_timeout_max_s: float = 3.0
    hover_thrust_tolerance: float = 0.08
    frame: FrameConfig = FrameConfig()
    gcs_key_file: str = ""  # MAVLink signing of the ground-station link ("" = off)
    autopilot_key_file: str = ""  # ... and of the autopilot link, where the autopilot signs (ArduPilot)
    source: str = field(default="", compare=False)  # the file it was loaded from ("" when built in code)

    def position_gains(self, gains: Gains) -> Gains:
        """gains.toml's gains for a position loop at ``setpoint_hz``: the loop rates replaced, and each
        xi channel's UDE time constant raised to ``ude_min_ticks`` setpoint periods where it is shorter."""
        t_min = self.ude_min_ticks / self.setpoint_hz
        channels = dict(gains.channels)
        for name in XI_CHANNELS:
            ch = channels[name]
            if gains.epsilon * ch.t_star_s < t_min:
                channels[name] = replace(ch, t_star_s=t_min / gains.epsilon)
        return replace(gains, channels=channels, position_hz=self.setpoint_hz, attitude_hz=self.setpoint_hz)

    def hover_thrust_origin(self) -> str:
        """Where ``hover_thrust_for`` takes the hover thrust from, for the log and the ground station."""
        if self.hover_thrust is None:
            return "the vehicle model (m_q g / maximum thrust, vehicle.toml)"
        return f"{self.source or 'the offboard config'} [thrust] hover_thrust"

    def hover_thrust_for(self, vehicle: VehicleParams) -> float:
        """The normalized thrust that holds ``m_q g``: configured, or exact for the simulated vehicle."""
        if self.hover_thrust is not None:
            return self.hover_thrust
        return vehicle.mass_kg * vehicle.gravity_m_s2 / vehicle.max_thrust_n


def load_offboard(path: str | Path | None = None) -> OffboardConfig:
    path = Path(path) if path else CONFIG_DIR / "offboard.toml"
    root = Table(read_toml(path), path)
    link, tel, peer, gcs = root.table("link"), root.table("telemetry"), root.table("peer"), root.table("gcs")
    loop = root.table("position_loop")
    mode, lim, thr, ap = root.table("mode"), root.table("limits"), root.table("thrust"), root.table("ardupilot")
    chk = root.table("autopilot_checks")
    frame_t = root.table("frame")
    sign = root.table("signing", required=False)
    frame = _frame(frame_t)
    actions = chk.numbers("px4_loss_actions")
    if any(a != int(a) or not 0 <= a <= 255 for a in actions):
        raise chk.error("px4_loss_actions", f"must be a non-empty list of COM_OBL_RC_ACT values, got {actions!r}")
    rates = tuple((name, tel.number(name, gt=0, le=1000)) for name in TELEMETRY_STREAMS)
    hover_raw = thr.raw("hover_thrust", "model")
    if hover_raw == "model":
        hover: float | None = None
    elif isinstance(hover_raw, (str, bool)):
        raise thr.error("hover_thrust", f'must be a number in (0, 1) or "model", got {hover_raw!r}')
    else:
        hover = thr.number("hover_thrust", gt=0, lt=1)
    comp = link.integer("component_id", 1, 255)
    hold = ap.integer("hold_mode", 0, 255)
    if hold not in ARDUPILOT_HOLD_MODES:
        names = ", ".join(f"{n} ({name})" for n, name in ARDUPILOT_HOLD_MODES.items())
        raise ap.error("hold_mode", f"must be an ArduCopter mode that holds without a pilot: {names}; got "
                                    f"{hold}, which follows the sticks (LOITER 5, ALT_HOLD 2, POSHOLD 16) or does "
                                    "not hold")  # fmt: skip
    attempts = mode.integer("mode_attempts", 1, 100)
    bad = tel.integer("max_bad_samples", 1, 1000)
    cfg = OffboardConfig(
        setpoint_hz=link.number("setpoint_hz", ge=MIN_SETPOINT_HZ, le=1000),
        component_id=int(comp),
        heartbeat_wait_s=link.number("heartbeat_wait_s", gt=0),
        autopilot_heartbeat_hz=link.number("autopilot_heartbeat_hz", ge=1, le=1000),
        ude_min_ticks=loop.number("ude_min_ticks", ge=1, le=100),
        stream_rates_hz=rates,
        min_rate_fraction=tel.number("min_rate_fraction", gt=0, le=1),
        rate_window_s=tel.number("rate_window_s", gt=0, le=10),
        stale_timeout_s=tel.number("stale_timeout_s", gt=0, le=10),
        max_position_jump_m=tel.number("max_position_jump_m", gt=0),
        max_bad_samples=int(bad),
        peer_timeout_s=peer.number("timeout_s", gt=0, le=10),
        gcs_timeout_s=gcs.number("timeout_s", gt=0),
        pre_offboard_stream_s=mode.number("pre_offboard_stream_s", gt=1.0, le=10),
        mode_retry_s=mode.number("mode_retry_s", gt=0),
        mode_attempts=int(attempts),
        min_engage_height_m=mode.number("min_engage_height_m", ge=0, le=100),
        takeoff_height_m=mode.number("takeoff_height_m", gt=0, le=100),
        takeoff_tolerance_m=mode.number("takeoff_tolerance_m", gt=0, le=10),
        takeoff_settled_m_s=mode.number("takeoff_settled_m_s", gt=0, le=10),
        tilt_max_rad=math.radians(lim.number("MPC_TILTMAX_AIR", gt=0, le=89)),
        thrust_min=lim.number("MPC_THR_MIN", ge=0, lt=1),
        thrust_max=lim.number("MPC_THR_MAX", gt=0, le=1),
        vel_xy_max_m_s=lim.number("MPC_XY_VEL_MAX", gt=0),
        vel_z_max_up_m_s=lim.number("MPC_Z_VEL_MAX_UP", gt=0),
        vel_z_max_dn_m_s=lim.number("MPC_Z_VEL_MAX_DN", gt=0),
        hover_thrust=hover,
        ardupilot_thrust_meaning=ap.string("thrust_meaning", choices=THRUST_MEANINGS),
        climb_rate_up_m_s=ap.number("climb_rate_up_m_s", gt=0),
        climb_rate_down_m_s=ap.number("climb_rate_down_m_s", gt=0),
        ardupilot_hold_mode=int(hold),
        params_read_timeout_s=chk.number("read_timeout_s", gt=0, le=60),
        px4_offboard_loss_max_s=chk.number("px4_offboard_loss_max_s", gt=0, le=60),
        px4_loss_actions=tuple(int(a) for a in actions),
        ardupilot_guid_timeout_max_s=chk.number("ardupilot_guid_timeout_max_s", gt=0, le=60),
        hover_thrust_tolerance=chk.number("hover_thrust_tolerance", gt=0, lt=1),
        frame=frame,
        gcs_key_file=signing_key_path(sign, "gcs_key_file"),
        autopilot_key_file=signing_key_path(sign, "autopilot_key_file"),
        source=str(path),
    )
    for t in (root, link, loop, tel, peer, gcs, mode, lim, thr, ap, chk, frame_t, sign):
        t.done()
    if cfg.takeoff_height_m - cfg.takeoff_tolerance_m < cfg.min_engage_height_m:
        raise ConfigError(path, "mode.takeoff_height_m", "minus takeoff_tolerance_m must reach min_engage_height_m")
    if cfg.thrust_min >= cfg.thrust_max:
        raise ConfigError(path, "limits.MPC_THR_MIN", f"must be below MPC_THR_MAX ({cfg.thrust_max:g})")
    if cfg.hover_thrust is not None and not cfg.thrust_min < cfg.hover_thrust < cfg.thrust_max:
        raise ConfigError(path, "thrust.hover_thrust", "must lie between MPC_THR_MIN and MPC_THR_MAX")
    return cfg


def _frame(t: Table) -> FrameConfig:
    """``[frame]``, validated: the source, the gate, and the formation origin ("vehicle1" or [lat, lon, alt])."""
    origin_raw = t.raw("formation_origin")
    origin: tuple[float, float, float] | None
    if origin_raw == FORMATION_ORIGIN_VEHICLE1:
        origin = None
    elif isinstance(origin_raw, list):
        lat, lon, alt = t.vector("formation_origin", 3)
        if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10000.0):
            raise t.error(
                "formation_origin", f"must be [lat deg (-90, 90), lon deg [-180, 180], alt m], got {origin_raw!r}"
            )
        origin = (lat, lon, alt)
    else:
        raise t.error(
            "formation_origin", f'must be "{FORMATION_ORIGIN_VEHICLE1}" or [lat, lon, alt], got {origin_raw!r}'
        )
    return FrameConfig(
        source=t.string("source", choices=FRAME_SOURCES),
        mocap_accuracy_m=t.number("mocap_accuracy_m", gt=0, le=10),
        formation_origin=origin,
        max_relative_error_fraction=t.number("max_relative_error_fraction", gt=0, le=1),
        gate=t.string("gate", choices=FRAME_GATES),
        accuracy_timeout_s=t.number("accuracy_timeout_s", gt=0, le=60),
        accuracy_stream_hz=t.number("accuracy_stream_hz", gt=0, le=50),
        origin_tolerance_m=t.number("origin_tolerance_m", gt=0, le=10),
    )
