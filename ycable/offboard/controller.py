"""``ycable offboard``: the cooperative position loop on a companion computer, over MAVLink to a real
(or simulated) PX4 or ArduPilot vehicle whose own attitude loop flies the setpoints.

Per vehicle, one :class:`VehicleController` owns the MAVLink connection (pymavlink, any connection
string), a :class:`~flightstack.telemetry_monitor.TelemetryMonitor`, the same
:class:`~flightstack.vehicle.FlightStack` as SITL (position loop only: guidance, UDE, command
conversion), the Zenoh link to the peer, an optional ground-station link and an
:class:`~flightstack.offboard_supervisor.OffboardSupervisor`. Every tick at ``setpoint_hz``:
MAVLink in -> telemetry checks -> supervisor -> position loop and peer packet -> SET_ATTITUDE_TARGET
and commands out. One process may run one vehicle or both (``--instance 0 --instance 1``).

The two controllers run on their own clocks (a real pair does), so the peer rule is "the newest
packet, if younger than ``peer.timeout_s``" rather than SITL's lockstep tick k-1 (docs/model.md).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from flightstack.attitude_setpoint import (
    THRUST_CLIMB_RATE,
    THRUST_PX4,
    AttitudeSetpoint,
    SetpointLimits,
    attitude_setpoint,
)  # fmt: skip
from flightstack.mission_clock import MissionClock
from flightstack.offboard_supervisor import CMD_ARM, CMD_HOLD, CMD_OFFBOARD, Inputs, OffboardSupervisor, Phase
from flightstack.telemetry_monitor import TelemetryMonitor
from flightstack.telemetry_view import StackTelemetry
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import XI_CHANNELS
from ground.log_rows import STACK_ROW
from ground.offboard_config import OffboardConfig
from ground.peer_packet import PeerPacket
from ground.runconfig import RunConfigs
from mavlink_bridge import autopilot as ap
from mavlink_bridge.gcs import GcsLink
from mavlink_bridge.params import ParamSpec, ParamTable
from mavlink_bridge.tlog import TlogWriter
from zenoh_link.peer_link import ZenohPeerLink, zenoh_config

log = logging.getLogger("offboard")
MAX_RX_PER_TICK = 200
INTERVAL_RECHECK_S = 5.0  # a stream below its rate is re-requested at most this often
STATUSTEXT_LEN = 50
PHASES = list(Phase)
ROW = 8  # t_boot_s, t_s, mission_s, phase, thrust, roll, pitch, yaw; then sim.STACK_ROW columns
ROWS_CHUNK = 4096
EPOCH_US = 1_767_225_600_000_000  # tlog stamps of a simulated-time link (as SITL); real links use wall time


class OffboardError(RuntimeError):
    """The vehicle cannot be flown from here (no autopilot, the wrong autopilot)."""


@dataclass
class VehicleOptions:
    instance: int
    vehicle_url: str
    autopilot: str = "px4"
    arm: bool = False
    gcs_url: str | None = None  # udpout:host:port of a ground station for this controller's own link
    exit_at_end: bool = False  # vehicle 1: hand back and stop when the mission's duration has elapsed
    target_system: int | None = None  # the autopilot's system id (default: sitl.toml [mavlink] system_ids)


class VehicleController:
    """One vehicle's offboard controller (module docstring)."""

    def __init__(self, opts: VehicleOptions, cfgs: RunConfigs, ocfg: OffboardConfig, out_dir: Path) -> None:
        if opts.autopilot not in ap.AUTOPILOT_IDS:
            raise ValueError(f"--autopilot must be one of {', '.join(ap.AUTOPILOT_IDS)}, got {opts.autopilot!r}")
        self.opts = opts
        self.ocfg = ocfg
        self.out_dir = out_dir
        self.vehicle_id = opts.instance + 1
        self.dialect = ap.Dialect(opts.autopilot, ocfg.ardupilot_hold_mode)
        self.vehicle = cfgs.vehicle
        # the position loop runs once per setpoint: its discretisations use that rate
        gains = ocfg.position_gains(cfgs.gains)
        for name in XI_CHANNELS:
            if gains.channels[name] != cfgs.gains.channels[name]:
                log.warning("vehicle %d: UDE %s: T raised to %.0f ms (%g ticks of %g Hz)", self.vehicle_id, name,
                            1e3 * gains.ude_time_constant(name), ocfg.ude_min_ticks, ocfg.setpoint_hz)  # fmt: skip
        self.mission = (
            MissionClock(Trajectory(cfgs.scenario.reference), cfgs.scenario.duration_s)
            if self.vehicle_id == 1
            else None
        )
        self.conn: Any = None
        self.tlog: TlogWriter | None = None
        self.gcs: GcsLink | None = None
        self.link = ZenohPeerLink(self.vehicle_id, zenoh_config(cfgs, self.vehicle_id, lockstep=False))
        try:  # from here on a failure must close the Zenoh session, or its threads keep the process alive
            self.peer = LatestPeer(self.link, ocfg.peer_timeout_s)
            self.fs = FlightStack(self.vehicle_id, cfgs.vehicle, gains, self.peer, self.mission)
            meaning = THRUST_PX4 if opts.autopilot == "px4" else ocfg.ardupilot_thrust_meaning
            self.limits = SetpointLimits(
                ocfg.tilt_max_rad, ocfg.thrust_min, ocfg.thrust_max, ocfg.hover_thrust_for(cfgs.vehicle), meaning,
                ocfg.climb_rate_up_m_s, ocfg.climb_rate_down_m_s,
            )  # fmt: skip
            origin = "configs/offboard.toml" if ocfg.hover_thrust is not None else "the vehicle model (vehicle.toml)"
            log.info("vehicle %d: hover thrust %.3f from %s, thrust meaning %s", self.vehicle_id,
                     self.limits.hover_thrust, origin, meaning)  # fmt: skip
            self.kz = gains.channels["z"].kp / gains.channels["z"].kd  # climb-rate meaning: first-order z loop
            if meaning == THRUST_CLIMB_RATE:
                self.fs.close_by_autopilot(XI_CHANNELS.index("z"))  # the autopilot flies the climb rate
            o = ocfg
            self.tel = TelemetryMonitor(dict(o.stream_rates_hz), o.stale_timeout_s, o.rate_window_s,
                                        o.min_rate_fraction, o.max_position_jump_m, o.max_bad_samples)  # fmt: skip
            self.sup = OffboardSupervisor(ocfg.pre_offboard_stream_s, ocfg.mode_retry_s, ocfg.mode_attempts)
            os.environ["MAVLINK20"] = "1"  # ODOMETRY needs MAVLink 2; mavutil picks the dialect version from this
            mavutil.set_dialect("ardupilotmega")  # common plus ArduPilot's messages
            self.conn = mavutil.mavlink_connection(
                opts.vehicle_url, source_system=255, source_component=ocfg.component_id
            )
            self.conn.mav.robust_parsing = True
            self.tlog = TlogWriter(out_dir / f"offboard{self.vehicle_id}_vehicle.tlog")
            if opts.gcs_url is not None:
                host, port = parse_udpout(opts.gcs_url)
                self.params = ParamTable(gains, self.vehicle_id)
                self._offboard_params()
                if self.vehicle_id == 1:  # vehicle 1's L_d, read-only: it comes from the mission
                    self.params.bind_form_l(lambda: float(self.fs.formation_size[0]))
                self.gcs = GcsLink(StackTelemetry(self.fs), self.params, cfgs.sitl.system_ids[opts.instance],
                                   ocfg.component_id, gcs_addr=(host, port), bind=("0.0.0.0", 0),
                                   on_command=self._on_gcs_command, on_release=self._release_payload,
                                   in_air=lambda: True, armed=False, rates_hz=dict(cfgs.sitl.gcs_streams_hz),
                                   tlog=TlogWriter(out_dir / f"offboard{self.vehicle_id}_gcs.tlog"),
                                   tlog_epoch_us=EPOCH_US)  # fmt: skip
        except BaseException:
            self.close()
            raise
        # --- state ---
        self.sysid = opts.target_system or cfgs.sitl.system_ids[opts.instance]  # the vehicle to fly, never another
        self._other_systems: set[int] = set()
        self.target: tuple[int, int] | None = None  # the autopilot's (system, component)
        self.armed = False
        self.custom_mode = 0
        self.mode_ack_offboard = False  # DO_SET_MODE(offboard) ACCEPTED, until a HEARTBEAT says otherwise
        self.mode_ack_until_s = -math.inf  # ... but a HEARTBEAT older than the switch may still be in flight
        self.fatal = ""  # set when the vehicle must not be flown from here (wrong autopilot)
        self._last_mode_cmd = ""
        self._fs_started = False
        # the scenario's scheduled release ([events] release_s, mission time): vehicle 1 keeps the mission
        # clock, so it asks its own autopilot (whose gripper must open the hook, as in vehicle mode)
        self._release_s = cfgs.scenario.release_s if self.mission is not None else None
        self.arm_requested = opts.arm
        self.stop_reason = ""
        self.gcs_last_s: float | None = None
        self.meas = Measurements()
        self.have_meas = False
        self.sp = AttitudeSetpoint()
        self.inp = Inputs()
        self._interval_checked_s = -math.inf
        self._hb_next_s = 0.0
        self._rows = np.full((ROWS_CHUNK, 0), np.nan)
        self._n_rows = 0
        self.counts = dict.fromkeys(
            ("setpoints", "fallback_setpoints", "tilt_limited", "thrust_limited", "refused_setpoints", "commands",
             "acks_accepted", "acks_refused", "rx_messages", "rx_bad", "heartbeats", "interval_requests"),
            0,
        )  # fmt: skip
        self.acks: list[dict[str, object]] = []
        # set by run_controllers: the loop's worst lateness against its schedule while engaged (the
        # first calls, which load the compiled laws, are not counted), and when (controller time)
        self.max_tick_late_wall_s = 0.0
        self.max_tick_late_at_s = 0.0

    # --- the tick -----------------------------------------------------------------------------------
    def tick(self, now_s: float, peer_age_scale: float = 1.0) -> None:
        """One setpoint period at controller time ``now_s`` (seconds, the run's own clock)."""
        self._drain(now_s)
        if self.target is None:
            return  # nothing to talk to yet (the caller enforces heartbeat_wait_s)
        self._heartbeat(now_s)
        ok, problem = self.tel.health(now_s)
        self._check_rates(now_s)
        if ok:
            self.tel.fill(self.meas, now_s)
            self.have_meas = True
        pkt, age = self.peer.latest_scaled(peer_age_scale)
        inp = self.inp
        inp.now_s = now_s
        inp.telemetry_ok, inp.telemetry_problem = ok, problem
        inp.peer_fresh = pkt is not None and age <= self.ocfg.peer_timeout_s
        inp.peer_status = pkt.status if pkt is not None else 0
        inp.gcs_lost = self._gcs_lost(now_s)
        inp.velocity_problem = self._velocity_problem() if ok else ""
        inp.autopilot_armed = self.armed
        inp.autopilot_offboard = self.dialect.is_offboard(self.custom_mode) or self.mode_ack_offboard
        inp.arm_requested = self.arm_requested
        inp.stop_requested = self.stop_reason
        if self.mission is not None and self.opts.exit_at_end and self.mission.finished(now_s):
            inp.stop_requested = self.stop_reason = self.stop_reason or "mission complete"
        act = self.sup.step(inp)
        for level, text in act.messages:
            self._event(level, text)
        if self.have_meas:
            if act.engaged_now or not self._fs_started:
                # engaging: the UDE starts from what the autopilot's own loop has flown (vehicle 1's
                # reference is anchored there too); before that the loop runs only for the peer packet
                if self.mission is not None:
                    self.mission.anchor(self.meas.pos_ned_m)
                self.fs.reset(self.meas, keep_tick=self._fs_started)
                self._fs_started = True
            if self.mission is not None and self.sup.both_engaged(inp) and not self.mission.started:
                self.mission.start(now_s)
                self._event("info", "formation engaged: mission clock started")
            t_release = self._release_due(now_s)
            if t_release is not None:
                self._release_s = None  # once
                self._event("info", f"scenario release_s reached at mission time {t_release:.3f} s")
                self._release_payload()
            self.fs.packet.status = act.status
            self.fs.position_step(self.meas)  # also publishes this tick's packet to the peer
        if act.stream:
            self._send_setpoint(now_s, act.neutral_setpoint)
        for cmd in act.commands:
            self._send_command(cmd)
        if self.gcs is not None:
            self.gcs.armed = self.armed
            if self.have_meas:
                self.gcs.update_state(self.meas)
            self.gcs.service(now_s)
        self._log_row(now_s)

    # --- MAVLink in ---------------------------------------------------------------------------------
    def _drain(self, now_s: float) -> None:
        for _ in range(MAX_RX_PER_TICK):
            try:
                m = self.conn.recv_match(blocking=False)
            except Exception as exc:  # a broken datagram must not take the loop down
                self.counts["rx_bad"] += 1
                log.warning("vehicle %d: bad MAVLink data: %s", self.vehicle_id, exc)
                continue
            if m is None:
                return
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.counts["rx_bad"] += 1
                continue
            self.counts["rx_messages"] += 1
            self.tlog.write(self._stamp_us(now_s), m.get_msgbuf())
            try:
                self._handle(kind, m, now_s)
            except Exception:
                self.counts["rx_bad"] += 1
                log.exception("vehicle %d: cannot handle %s", self.vehicle_id, kind)

    def _handle(self, kind: str, m: Any, now_s: float) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(m, src, now_s)
            return
        if src != self.target:
            return  # only the autopilot we fly: not another component or vehicle on the same link
        if kind == "LOCAL_POSITION_NED":
            self.tel.on_position(now_s, m.time_boot_ms * 1e-3, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
        elif kind == "ATTITUDE_QUATERNION":
            q = (m.q1, m.q2, m.q3, m.q4)
            self.tel.on_attitude(now_s, q, (m.rollspeed, m.pitchspeed, m.yawspeed))
        elif kind == "ODOMETRY":
            o = m
            self.tel.on_odometry(now_s, o.time_usec * 1e-6, o.frame_id, o.child_frame_id, (o.x, o.y, o.z),
                                 tuple(o.q), (o.vx, o.vy, o.vz), (o.rollspeed, o.pitchspeed, o.yawspeed))  # fmt: skip
        elif kind == "COMMAND_ACK":
            self._on_ack(m, now_s)
        elif kind == "STATUSTEXT":
            text = str(m.text).rstrip("\x00")
            log.info("vehicle %d autopilot: %s", self.vehicle_id, text)
            if self.gcs is not None:
                self.gcs.statustext(int(m.severity), f"AP: {text}")

    def _on_heartbeat(self, m: Any, src: tuple[int, int], now_s: float) -> None:
        if m.autopilot == M.MAV_AUTOPILOT_INVALID or m.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        if self.target is None:
            if src[0] != self.sysid:
                if src[0] not in self._other_systems:
                    self._other_systems.add(src[0])
                    log.warning("vehicle %d: ignoring autopilot system %d on %s (flying system %d)",
                                self.vehicle_id, src[0], self.opts.vehicle_url, self.sysid)  # fmt: skip
                return
            if m.autopilot != self.dialect.autopilot_id:
                self.fatal = f"system {src[0]} runs MAV_AUTOPILOT {m.autopilot}, not {self.dialect.name}"
                return
            self.target = src
            self.conn.mav.srcSystem = src[0]  # a companion computer shares its vehicle's system id
            self.conn.target_system, self.conn.target_component = src
            log.info("vehicle %d: %s autopilot %d/%d (%s)", self.vehicle_id, self.dialect.name, src[0], src[1],
                     self.dialect.mode_name(int(m.custom_mode)))  # fmt: skip
            self._request_intervals()
        if src != self.target:
            return
        self.counts["heartbeats"] += 1
        armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = int(m.custom_mode)
        if mode != self.custom_mode or armed != self.armed:
            state = "armed" if armed else "disarmed"
            log.info("vehicle %d: %s, %s", self.vehicle_id, state, self.dialect.mode_name(mode))
        self.armed, self.custom_mode = armed, mode
        if self.dialect.is_offboard(mode) or now_s > self.mode_ack_until_s:
            self.mode_ack_offboard = False  # the HEARTBEAT is the truth from here on

    def _on_ack(self, m: Any, now_s: float) -> None:
        ok = m.result == M.MAV_RESULT_ACCEPTED
        self.counts["acks_accepted" if ok else "acks_refused"] += 1
        self.acks.append({"command": int(m.command), "result": int(m.result)})
        if m.command == M.MAV_CMD_DO_SET_MODE and ok and self._last_mode_cmd == CMD_OFFBOARD:
            self.mode_ack_offboard = True
            self.mode_ack_until_s = now_s + self.ocfg.mode_retry_s
        if m.command == M.MAV_CMD_DO_GRIPPER:
            if ok:
                self._event("info", "the autopilot opened the release hook: payload released")
                if self.gcs is not None:
                    self.gcs.released = True  # also when the scenario's schedule asked
            else:
                self._event("warning", f"the autopilot refused the payload release (MAV_RESULT {m.result})")
                if self.gcs is not None:
                    self.gcs.released = False  # nothing was released: the ground station may try again
            return
        if not ok:
            log.warning("vehicle %d: command %d refused (result %d)", self.vehicle_id, m.command, m.result)

    # --- MAVLink out --------------------------------------------------------------------------------
    def _send(self, msg: Any, now_s: float) -> None:
        try:
            buf = msg.pack(self.conn.mav)
            self.conn.mav.seq = (self.conn.mav.seq + 1) % 256
            self.conn.write(buf)
            self.tlog.write(self._stamp_us(now_s), buf)
        except OSError as exc:
            log.warning("vehicle %d: send failed: %s", self.vehicle_id, exc)

    def _heartbeat(self, now_s: float) -> None:
        if now_s < self._hb_next_s:
            return
        self._hb_next_s = now_s + 1.0
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                         M.MAV_STATE_ACTIVE, 3)  # fmt: skip
        self._send(hb, now_s)

    def _send_setpoint(self, now_s: float, neutral: bool) -> None:
        fs = self.fs
        if neutral or not self.have_meas:  # proof of life only: level at the current yaw, hover / hold altitude
            yaw = float(self.meas.euler_rad[2]) if self.have_meas else 0.0
            force, phi, theta, climb = self.vehicle.mass_kg * self.vehicle.gravity_m_s2, 0.0, 0.0, 0.0
        else:
            yaw = float(fs.xi_d[0])
            force, phi, theta = float(fs.conv[0]), float(fs.conv[1]), float(fs.conv[2])
            climb = -(float(fs.xi_d_dot[3]) + self.kz * (float(fs.xi_d[3]) - float(fs.xi[3])))
        sp = attitude_setpoint(force, phi, theta, yaw, climb, self.vehicle.mass_kg, self.vehicle.gravity_m_s2,
                               self.limits, self.sp)  # fmt: skip
        self.counts["fallback_setpoints"] += sp.fallback
        self.counts["tilt_limited"] += sp.tilt_limited
        self.counts["thrust_limited"] += sp.thrust_limited
        assert self.target is not None
        try:
            msg = ap.set_attitude_target(int(self.tel.pos_boot_s * 1e3) if math.isfinite(self.tel.pos_boot_s) else 0,
                                         *self.target, tuple(sp.q), sp.thrust)  # fmt: skip
        except ValueError as exc:
            self.counts["refused_setpoints"] += 1
            log.error("vehicle %d: %s", self.vehicle_id, exc)
            return
        self._send(msg, now_s)
        self.counts["setpoints"] += 1

    def _send_command(self, cmd: str) -> None:
        assert self.target is not None
        if cmd == CMD_ARM:
            msg = ap.command_long(*self.target, M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        else:
            params = self.dialect.offboard_params() if cmd == CMD_OFFBOARD else self.dialect.hold_params()
            msg = ap.command_long(*self.target, M.MAV_CMD_DO_SET_MODE, params)
            self._last_mode_cmd = cmd
            if cmd == CMD_HOLD:
                self.mode_ack_offboard = False
        log.info("vehicle %d: -> %s", self.vehicle_id, cmd)
        self.counts["commands"] += 1
        self._send(msg, self.inp.now_s)

    def _request_intervals(self) -> None:
        assert self.target is not None
        for name, hz in self.ocfg.stream_rates_hz:
            msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}")
            cmd = ap.command_long(*self.target, M.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz))
            self._send(cmd, self.inp.now_s)
            self.counts["interval_requests"] += 1

    def _check_rates(self, now_s: float) -> None:
        """A stream below its rate is asked for again (an autopilot may have reset its streams)."""
        if now_s - self._interval_checked_s < INTERVAL_RECHECK_S:
            return
        low = []
        for name, hz in self.ocfg.stream_rates_hz:
            rate = self.tel.rate_hz(name, now_s)
            if rate is not None and rate < self.ocfg.min_rate_fraction * hz:
                low.append(f"{name} {rate:.1f}/{hz:g} Hz")
        if low:
            self._interval_checked_s = now_s
            self._event("warning", "low telemetry rate: " + ", ".join(low))
            self._request_intervals()

    # --- safety inputs --------------------------------------------------------------------------------
    def _velocity_problem(self) -> str:
        v = self.tel.vel_ned_m_s
        vxy, vz = math.hypot(float(v[0]), float(v[1])), float(v[2])
        o = self.ocfg
        if vxy > o.vel_xy_max_m_s:
            return f"horizontal speed {vxy:.2f} m/s above MPC_XY_VEL_MAX {o.vel_xy_max_m_s:g}"
        if -vz > o.vel_z_max_up_m_s:
            return f"climb rate {-vz:.2f} m/s above MPC_Z_VEL_MAX_UP {o.vel_z_max_up_m_s:g}"
        if vz > o.vel_z_max_dn_m_s:
            return f"descent rate {vz:.2f} m/s above MPC_Z_VEL_MAX_DN {o.vel_z_max_dn_m_s:g}"
        return ""

    def _gcs_lost(self, now_s: float) -> bool:
        if self.gcs is None:
            return False
        seen = self.gcs.gcs_last_seen_s()
        if seen is not None:
            self.gcs_last_s = seen if self.gcs_last_s is None else max(self.gcs_last_s, seen)
        return self.gcs_last_s is not None and now_s - self.gcs_last_s > self.ocfg.gcs_timeout_s

    def _offboard_params(self) -> None:
        """offboard.toml's safety limits, live on the ground-station link: OFB_TILTMAX = [limits]
        MPC_TILTMAX_AIR, OFB_THR_MIN/MAX = MPC_THR_MIN/MAX, OFB_THR_HOVER = [thrust] hover_thrust,
        OFB_XY_VEL_MAX, OFB_Z_VEL_UP/DN = MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN (OFB_: the gains' own
        MPC_TILTMAX and MPC_THR_MIN/MAX, which bound (55)-(58) in the position loop, keep their names)."""
        lim = (
            ("OFB_TILTMAX", "deg", 5.0, 89.0, "tilt limit of the attitude setpoint", "tilt_max_rad", math.radians),
            ("OFB_THR_MIN", "", 0.0, 0.5, "normalized thrust floor", "thrust_min", float),
            ("OFB_THR_MAX", "", 0.5, 1.0, "normalized thrust ceiling", "thrust_max", float),
            ("OFB_THR_HOVER", "", 0.05, 0.95, "normalized thrust that holds the vehicle alone", "hover_thrust", float),
        )
        for name, unit, lo, hi, text, attr, to_internal in lim:
            back = math.degrees if to_internal is math.radians else float
            self.params.add_hooked(ParamSpec(name, unit, lo, hi, text, None, None),
                                   lambda a=attr, b=back: b(getattr(self.limits, a)),
                                   lambda v, a=attr, f=to_internal: self._set_limit(a, f(v)))  # fmt: skip
        vel = (
            ("OFB_XY_VEL_MAX", "horizontal speed that hands back", "vel_xy_max_m_s"),
            ("OFB_Z_VEL_UP", "climb rate that hands back", "vel_z_max_up_m_s"),
            ("OFB_Z_VEL_DN", "descent rate that hands back", "vel_z_max_dn_m_s"),
        )
        for name, text, attr in vel:
            self.params.add_hooked(ParamSpec(name, "m/s", 0.1, 20.0, text, None, None),
                                   lambda a=attr: float(getattr(self.ocfg, a)),
                                   lambda v, a=attr: self._set_ocfg(a, v))  # fmt: skip

    def _set_limit(self, attr: str, value: float) -> tuple[bool, str]:
        try:
            self.limits = replace(self.limits, **{attr: value})  # SetpointLimits checks the whole set
        except ValueError as exc:
            return False, str(exc)
        log.info("vehicle %d: limit %s = %g", self.vehicle_id, attr, value)
        return True, ""

    def _set_ocfg(self, attr: str, value: float) -> tuple[bool, str]:
        self.ocfg = replace(self.ocfg, **{attr: value})
        log.info("vehicle %d: limit %s = %g", self.vehicle_id, attr, value)
        return True, ""

    def _on_gcs_command(self, command: int, params: list[float]) -> tuple[int, str]:
        """The ground station's ARM is an arming request (carried out only when both are healthy)."""
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if params[0] == 1.0:
                self.arm_requested = True
                return M.MAV_RESULT_ACCEPTED, "Arming requested: arms when both vehicles are healthy"
            self.stop_reason = self.stop_reason or "the ground station asked to disarm: holding instead"
            return M.MAV_RESULT_DENIED, "Disarm through the autopilot; the controller hands back to hold"
        if command == M.MAV_CMD_DO_PAUSE_CONTINUE and params[0] == 0.0:
            self.stop_reason = self.stop_reason or "paused by the ground station"
            return M.MAV_RESULT_ACCEPTED, "Handing back to the autopilot's hold"
        return M.MAV_RESULT_UNSUPPORTED, ""

    def _release_due(self, now_s: float) -> float | None:
        """The mission time, if the scenario's release is due now (engaged, and only on vehicle 1)."""
        m = self.mission
        if self._release_s is None or m is None or not m.started or self.sup.phase != Phase.ENGAGED:
            return None
        t = m.mission_time(now_s)
        return t if t >= self._release_s else None

    def _release_payload(self) -> str | bool:
        """A DO_GRIPPER release (ground station or schedule): passed on to the autopilot, whose gripper
        output opens the hook; its COMMAND_ACK is reported when it arrives (``_on_ack``)."""
        if self.target is None:
            return False
        log.info("vehicle %d: -> payload release (DO_GRIPPER)", self.vehicle_id)
        self.counts["commands"] += 1
        self._send(ap.gripper_release(*self.target), self.inp.now_s)
        return "Payload release sent to the autopilot"

    def _event(self, level: str, text: str) -> None:
        lvl = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}[level]
        log.log(lvl, "vehicle %d: %s", self.vehicle_id, text)
        if self.gcs is not None:
            sev = {"info": M.MAV_SEVERITY_INFO, "warning": M.MAV_SEVERITY_WARNING, "error": M.MAV_SEVERITY_ERROR}
            self.gcs.statustext(sev[level], text)

    # --- records ------------------------------------------------------------------------------------
    def _stamp_us(self, now_s: float) -> int:
        return int(time.time() * 1e6)

    def _log_row(self, now_s: float) -> None:

        if self._rows.shape[1] == 0:
            self._rows = np.full((ROWS_CHUNK, ROW + STACK_ROW), np.nan)
        if self._n_rows == self._rows.shape[0]:
            self._rows = np.vstack([self._rows, np.full_like(self._rows, np.nan)])
        r = self._rows[self._n_rows]
        mission_s = self.mission.mission_time(now_s) if self.mission is not None else math.nan
        r[:ROW] = (self.tel.pos_boot_s, now_s, mission_s, PHASES.index(self.sup.phase), self.sp.thrust,
                   self.sp.roll_rad, self.sp.pitch_rad, self.sp.yaw_rad)  # fmt: skip
        self.fs.log_row(r[ROW:])
        self._n_rows += 1

    def finish(self) -> dict[str, object]:
        """Write rows and stats; close everything."""
        vid = self.vehicle_id
        np.save(self.out_dir / f"offboard{vid}_rows.npy", self._rows[: self._n_rows])
        stats: dict[str, object] = {
            "vehicle_id": vid,
            "autopilot": self.dialect.name,
            "target": self.target,
            "phase": self.sup.phase.value,
            "handed_back_because": self.sup.reason,
            "hold_confirmed": self.sup.hold_confirmed,
            "final_mode": self.dialect.mode_name(self.custom_mode),
            "armed": self.armed,
            "mission_started": bool(self.mission and self.mission.started),
            "peer_packets_missing": self.fs.peer_missing,
            "nan_rejects": self.fs.nan_rejects,
            "telemetry": self.tel.counts,
            "zenoh": self.link.stats(),
            "acks": self.acks,
            "max_tick_late_wall_s": self.max_tick_late_wall_s,
            "max_tick_late_at_s": self.max_tick_late_at_s,
            **self.counts,
        }
        (self.out_dir / f"offboard{vid}_stats.json").write_text(json.dumps(stats, indent=2))
        self.close()
        return stats

    def close(self) -> None:
        try:
            if self.conn is not None:
                self.conn.close()
        except Exception:
            pass
        if self.tlog is not None:
            self.tlog.close()
        if self.gcs is not None:
            self.gcs.close()
            if self.gcs.tlog is not None:
                self.gcs.tlog.close()
        self.link.close()


class LatestPeer:
    """PeerLink for controllers on their own clocks: the newest packet if young enough, whatever its tick."""

    def __init__(self, link: ZenohPeerLink, timeout_s: float) -> None:
        self.link = link
        self.timeout_s = timeout_s
        self.scale = 1.0

    def publish(self, packet: PeerPacket) -> None:
        self.link.publish(packet)

    def receive(self, seq: int) -> PeerPacket | None:
        pkt, age = self.link.latest()
        return pkt if pkt is not None and age * self.scale <= self.timeout_s else None

    def latest_scaled(self, scale: float) -> tuple[PeerPacket | None, float]:
        """The newest packet and its age in controller seconds (wall seconds times the run's speed)."""
        self.scale = scale
        pkt, age = self.link.latest()
        return pkt, age * scale


def parse_udpout(url: str) -> tuple[str, int]:
    """'udpout:host:port' (or 'host:port') -> (host, port) for the ground-station link."""
    text = url[len("udpout:") :] if url.startswith("udpout:") else url
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"ground-station link must be udpout:HOST:PORT, got {url!r}")
    return host, int(port)


def run_controllers(
    controllers: list[VehicleController], ocfg: OffboardConfig, speed: float = 1.0, stop_after_s: float | None = None
) -> int:
    """Tick every controller at ``setpoint_hz`` until each has handed back (or Ctrl-C / SIGTERM).

    The first Ctrl-C or SIGTERM asks each controller to hand back; the loop then runs until every
    autopilot has left OFFBOARD (or gave up being asked), so a clean exit always leaves the vehicles
    in their own hold. Returns the exit code.
    """
    period = 1.0 / ocfg.setpoint_hz
    stop_grace_s = 2.0 * ocfg.mode_retry_s * ocfg.mode_attempts
    wall0 = time.monotonic()
    k = 0
    stopping_since: float | None = None
    code = 0
    while True:
        now_s = (time.monotonic() - wall0) * speed
        try:
            for c in controllers:
                if c.fatal:
                    raise OffboardError(c.fatal)
                if c.target is None and now_s > ocfg.heartbeat_wait_s:
                    raise OffboardError(f"vehicle {c.vehicle_id}: no autopilot HEARTBEAT on {c.opts.vehicle_url} "
                                        f"from system {c.sysid} within {ocfg.heartbeat_wait_s:g} s")  # fmt: skip
                c.tick(now_s, speed)
            stopping = stopping_since is not None
            done = all((c.sup.phase == Phase.HANDED_BACK and c.sup.hold_confirmed) or (stopping and c.target is None)
                       for c in controllers)  # fmt: skip
            if done and (stopping_since is not None or any(c.opts.exit_at_end for c in controllers)):
                break
            if stop_after_s is not None and now_s > stop_after_s and stopping_since is None:
                raise KeyboardInterrupt
            if stopping_since is not None and time.monotonic() - stopping_since > stop_grace_s:
                log.error("hand-back not confirmed in time; exiting (the autopilots' offboard-loss failsafe remains)")
                code = 1
                break
            k += 1
            delay = wall0 + k * period / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                for c in controllers:
                    if c.sup.phase == Phase.ENGAGED and -delay > c.max_tick_late_wall_s:
                        c.max_tick_late_wall_s, c.max_tick_late_at_s = -delay, now_s
        except (KeyboardInterrupt, SystemExit):
            if stopping_since is not None:
                code = 1
                break  # a second Ctrl-C: leave now
            stopping_since = time.monotonic()
            for c in controllers:
                c.stop_reason = c.stop_reason or "stopped (Ctrl-C / SIGTERM)"
            log.warning("stopping: handing the vehicles back to their hold")
    return code
