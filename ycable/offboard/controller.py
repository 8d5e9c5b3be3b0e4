"""``ycable offboard``: the cooperative position loop on a companion computer, over MAVLink to a real
(or simulated) PX4 or ArduPilot vehicle whose own attitude loop flies the setpoints.

Per vehicle, one :class:`VehicleController` composes the link to the autopilot
(:class:`~ycable.offboard.autopilot_link.AutopilotLink`), a
:class:`~flightstack.telemetry_monitor.TelemetryMonitor`, the same
:class:`~flightstack.vehicle.FlightStack` as SITL (position loop only: guidance, UDE, command
conversion), the Zenoh link to the peer (:class:`~ycable.offboard.latest_peer.LatestPeer`), an
optional ground-station link (:class:`~ycable.offboard.gcs_hooks.GcsHooks`), an
:class:`~flightstack.offboard_supervisor.OffboardSupervisor` and a
:class:`~ycable.offboard.recorder.Recorder`. Every tick at ``setpoint_hz``: MAVLink in -> telemetry
checks -> supervisor -> position loop and peer packet -> commands and SET_ATTITUDE_TARGET out ->
ground station -> record. :mod:`ycable.offboard.runner` ticks one or both controllers on the clock.

The two controllers run on their own clocks (a real pair does), so the peer rule is "the newest
packet, if younger than ``peer.timeout_s``" rather than SITL's lockstep tick k-1 (docs/model.md).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

from flightstack import laws
from flightstack.attitude_setpoint import (
    THRUST_CLIMB_RATE,
    THRUST_PX4,
    AttitudeSetpoint,
    SetpointLimits,
    attitude_setpoint,
)  # fmt: skip
from flightstack.autopilot_checks import check
from flightstack.autopilot_response import AutopilotResponse
from flightstack.frame import FormationFrame, gate_length_m
from flightstack.mission_clock import MissionClock
from flightstack.offboard_supervisor import MISSION_COMPLETE, Inputs, OffboardSupervisor, Phase
from flightstack.telemetry_monitor import TelemetryMonitor
from flightstack.trajectory import Trajectory, formation_size_range, mission_trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import XI_CHANNELS
from ground.offboard_config import OffboardConfig
from ground.peer_packet import PeerPacket
from ground.runconfig import RunConfigs
from mavlink_bridge import autopilot as ap
from ycable.offboard.autopilot_link import AutopilotLink
from ycable.offboard.gcs_hooks import GcsHooks, LiveSettings
from ycable.offboard.latest_peer import LatestPeer
from ycable.offboard.recorder import Recorder
from zenoh_link.peer_link import ZenohPeerLink, zenoh_config

log = logging.getLogger("offboard")
CHECKPOINT_PERIOD_S = 1.0  # how often the stats file is rewritten (controller seconds)
LEVELS = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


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
    takeoff: bool = False  # take off with the autopilot's own take-off (PX4 AUTO.TAKEOFF, ArduCopter GUIDED) first
    autopilot_model: str | None = None  # offboard_gains.toml [model.NAME] of the lag-aware UDE (default: autopilot)


class VehicleController:
    """One vehicle's offboard controller (module docstring)."""

    def __init__(self, opts: VehicleOptions, cfgs: RunConfigs, ocfg: OffboardConfig, out_dir: Path) -> None:
        if opts.autopilot not in ap.AUTOPILOT_IDS:
            raise ValueError(f"--autopilot must be one of {', '.join(ap.AUTOPILOT_IDS)}, got {opts.autopilot!r}")
        if opts.autopilot == "px4" and ocfg.autopilot_key_file:
            raise ValueError(f"{ocfg.source or 'offboard.toml'}: signing.autopilot_key_file: PX4 v1.16's MAVLink "
                             "module has no message signing; leave it empty for PX4 (gcs_key_file still signs "
                             "this controller's ground-station link)")  # fmt: skip
        self.opts = opts
        self.vehicle_id = vid = opts.instance + 1
        self.dialect = ap.Dialect(opts.autopilot, ocfg.ardupilot_hold_mode)
        self.vehicle = cfgs.vehicle
        # the offboard path's x, y, z gains (offboard_gains.toml: derived on the autopilot's attitude loop);
        # the position loop runs once per setpoint: its discretisations use that rate
        designed = cfgs.offboard_gains.apply(cfgs.gains)
        gains = ocfg.position_gains(designed)
        log.info("vehicle %d: position gains of the offboard path from %s (epsilon %g)", vid,
                 cfgs.offboard_gains.source, gains.epsilon)  # fmt: skip
        for name in XI_CHANNELS:
            if gains.channels[name] != designed.channels[name]:
                log.warning("vehicle %d: UDE %s: T raised to %.0f ms (%g ticks of %g Hz)", vid, name,
                            1e3 * gains.ude_time_constant(name), ocfg.ude_min_ticks, ocfg.setpoint_hz)  # fmt: skip
        reference = mission_trajectory(cfgs.scenario, cfgs.vehicle)
        self.mission = MissionClock(reference, cfgs.scenario.duration_s) if vid == 1 else None
        meaning = THRUST_PX4 if opts.autopilot == "px4" else ocfg.ardupilot_thrust_meaning
        limits = SetpointLimits.from_config(ocfg, cfgs.vehicle, meaning)
        self.settings = LiveSettings(limits, ocfg, arm_requested=opts.arm)
        log.info("vehicle %d: hover thrust %.3f from %s, thrust meaning %s", vid, limits.hover_thrust,
                 ocfg.hover_thrust_origin(), meaning)  # fmt: skip
        self.kz = gains.channels["z"].kp / gains.channels["z"].kd  # climb-rate meaning: first-order z loop
        o = ocfg
        self.tel = TelemetryMonitor(dict(o.stream_rates_hz), o.stale_timeout_s, o.rate_window_s,
                                    o.min_rate_fraction, o.max_position_jump_m, o.max_bad_samples)  # fmt: skip
        self.frame = self._make_frame(vid, ocfg, reference, cfgs)
        self.tel.frame = self.frame  # the one place positions are mapped into the formation frame: tel.fill
        self.sup = OffboardSupervisor(ocfg.pre_offboard_stream_s, ocfg.mode_retry_s, ocfg.mode_attempts,
                                       self.dialect.streams_before_switch)  # fmt: skip
        self.recorder = Recorder(out_dir, vid)
        self.sp = AttitudeSetpoint()  # filled in place by attitude_setpoint() each tick, shown to the GCS
        self.ap: AutopilotLink | None = None
        self.gcs: GcsHooks | None = None
        self.zenoh = ZenohPeerLink(vid, zenoh_config(cfgs, vid, lockstep=False))
        try:  # from here on a failure must close the Zenoh session, or its threads keep the process alive
            self.peer = LatestPeer(self.zenoh, ocfg.peer_timeout_s)
            self.fs = FlightStack(vid, cfgs.vehicle, gains, self.peer, self.mission)
            if cfgs.offboard_gains.lag_aware:  # the UDE compares with what the autopilot delivers
                model_name = opts.autopilot_model or opts.autopilot
                model = cfgs.offboard_gains.models[model_name]
                self.fs.use_autopilot_response(AutopilotResponse(model, 1.0 / ocfg.setpoint_hz))
                log.info("vehicle %d: lag-aware UDE on the %s model (%s)", vid, model_name, model.source)
            if meaning == THRUST_CLIMB_RATE:
                self.fs.close_by_autopilot(XI_CHANNELS.index("z"))  # the autopilot flies the climb rate
            sysid = opts.target_system or cfgs.sitl.system_ids[opts.instance]
            self.ap = AutopilotLink(vid, opts.vehicle_url, self.dialect, sysid, ocfg, self.tel,
                                    out_dir / f"offboard{vid}_vehicle.tlog", self._event, self._on_autopilot_text,
                                    self._on_release_ack, takeoff=opts.takeoff)  # fmt: skip
            if opts.gcs_url is not None:
                self.gcs = GcsHooks(vid, opts.gcs_url, self.fs, self.sp, self.settings, sysid,
                                    dict(cfgs.sitl.gcs_streams_hz), self._release_payload,
                                    out_dir / f"offboard{vid}_gcs.tlog")  # fmt: skip
        except BaseException:
            self.close()
            raise
        self._fs_started = False
        # the scenario's scheduled release ([events] release_s, mission time): vehicle 1 keeps the mission
        # clock, so it asks its own autopilot (whose gripper must open the hook, as in vehicle mode)
        self._release_s = cfgs.scenario.release_s if self.mission is not None else None
        self.meas = Measurements()
        self.have_meas = False
        self.inp = Inputs()
        self._peer_pkt: PeerPacket | None = None  # this tick's fresh peer packet (the frame gate reads it)
        self._frame_decision = ""  # the frame gate's last decision, logged when it changes
        self.counts = dict.fromkeys(
            ("setpoints", "fallback_setpoints", "tilt_limited", "thrust_limited", "refused_setpoints"), 0
        )
        # set by the runner: the loop's worst lateness against its schedule while engaged (the first
        # calls, which load the compiled laws, are not counted), and when (controller time)
        self.max_tick_late_wall_s = 0.0
        self.max_tick_late_at_s = 0.0
        self._next_checkpoint_s = 0.0
        self._autopilot_verdict: str | None = None  # None until the safety parameters are read and judged

    @property
    def link(self) -> AutopilotLink:
        assert self.ap is not None
        return self.ap

    # --- the tick -----------------------------------------------------------------------------------
    def tick(self, now_s: float, peer_age_scale: float = 1.0) -> None:
        """One setpoint period at controller time ``now_s`` (seconds, the run's own clock)."""
        link = self.link
        link.drain(now_s)
        if link.target is None:
            return  # nothing to talk to yet (the runner enforces heartbeat_wait_s)
        link.heartbeat(now_s)
        ok, problem = self.tel.health(now_s)
        link.check_rates(now_s)
        if ok:
            self.tel.fill(self.meas, now_s)
            self.have_meas = True
        inp = self._inputs(now_s, ok, problem, peer_age_scale)
        inp.autopilot_problem = self._autopilot_problem(now_s)
        inp.height_problem = self._height_problem(now_s) if ok else ""
        inp.takeoff_requested = self.opts.takeoff
        inp.takeoff_accepted = self.link.takeoff_accepted
        inp.takeoff_problem = self._takeoff_problem() if self.opts.takeoff else ""
        inp.frame_problem, inp.frame_fault = self._frame_check(now_s, ok)
        act = self.sup.step(inp)
        for level, text in act.messages:
            self._event(level, text)
        if act.engaged_now:
            self._engaged_on_frame()
        if self.have_meas:
            self._position_loop(now_s, act.engaged_now, act.status)
        for cmd in act.commands:  # before this tick's setpoint: ArduCopter in GUIDED (its take-off) flies one too,
            link.send_command(cmd)  # so the switch to GUIDED_NOGPS must reach it first
        if act.stream:
            self._send_setpoint(act.neutral_setpoint)
        if self.gcs is not None:
            self.gcs.service(now_s, link.armed, self.meas if self.have_meas else None)
        mission_s = self.mission.mission_time(now_s) if self.mission is not None else math.nan
        self.recorder.row(self.tel.pos_boot_s, now_s, mission_s, self.sup.phase, self.sp, self.fs)
        if now_s >= self._next_checkpoint_s:  # a controller killed outright still leaves its stats
            self._next_checkpoint_s = now_s + CHECKPOINT_PERIOD_S
            self.recorder.checkpoint(self.stats())

    def _inputs(self, now_s: float, ok: bool, problem: str, peer_age_scale: float) -> Inputs:
        """The supervisor's inputs of this tick."""
        pkt, age = self.peer.latest_scaled(peer_age_scale)
        s, inp = self.settings, self.inp
        inp.now_s = now_s
        inp.telemetry_ok, inp.telemetry_problem = ok, problem
        inp.peer_fresh = pkt is not None and age <= s.ocfg.peer_timeout_s
        self._peer_pkt = pkt if inp.peer_fresh else None
        inp.peer_status = pkt.status if pkt is not None else 0
        inp.gcs_lost = self.gcs is not None and self.gcs.lost(now_s)
        inp.velocity_problem = self._velocity_problem() if ok else ""
        inp.autopilot_armed = self.link.armed
        inp.autopilot_offboard = self.link.offboard
        inp.arm_requested = s.arm_requested
        if self.mission is not None and self.opts.exit_at_end and self.mission.finished(now_s):
            s.stop(MISSION_COMPLETE)
        inp.stop_requested = s.stop_reason
        return inp

    def _autopilot_problem(self, now_s: float) -> str:
        """Why the autopilot may not be flown from here ("" once its safety parameters passed); decided once."""
        if self._autopilot_verdict is not None:
            return self._autopilot_verdict
        state = self.link.read_params(now_s)
        if state == "pending":
            return "reading its safety parameters"
        if state == "timeout":
            missing = ", ".join(self.link.missing_params())
            verdict = f"no answer for {missing} within {self.settings.ocfg.params_read_timeout_s:g} s"
        else:
            s = self.settings
            refusals, warnings = check(self.dialect.name, self.link.params, s.ocfg, s.limits.hover_thrust,
                                       s.limits.meaning)  # fmt: skip
            for w in warnings:
                self._event("warning", f"autopilot check: {w}")
            verdict = "; ".join(refusals)
        if verdict:
            self._event("error", f"refusing to fly this vehicle: {verdict}")
        else:
            self._event("info", "autopilot safety parameters checked")
        self._autopilot_verdict = verdict
        return verdict

    def _height_problem(self, now_s: float) -> str:
        """Too low above the autopilot's home to open the formation ("" high enough); asks for the home."""
        link = self.link
        link.request_home(now_s)
        if link.home_ned_m is None:
            return "no HOME_POSITION from the autopilot yet"
        height_m = self._height_above_home_m(link.home_ned_m)
        floor_m = self.settings.ocfg.min_engage_height_m
        if height_m < floor_m:
            return f"lower than {floor_m:g} m above home (the engage height): take off first"
        return ""

    # --- the frame (flightstack.frame: one frame for both vehicles, and its gate) ------------------------
    def _make_frame(self, vid: int, ocfg: OffboardConfig, reference: Trajectory, cfgs: RunConfigs) -> FormationFrame:
        """The frame gate's length from the scenario's L_d range and the upper cables (docs/offboard.md)."""
        ld_min, ld_max = formation_size_range(reference, cfgs.scenario.duration_s)
        gate_m = gate_length_m(ld_min, ld_max, cfgs.vehicle.upper_cable_m)
        f = ocfg.frame
        frame = FormationFrame(f, vid, gate_m)
        log.info("vehicle %d: frame %s, gate %s: relative position error bound <= %.3f m (%g x min(L_d %.3f m, "
                 "2 l_q - L_d max %.3f m))", vid, f.source, f.gate, frame.threshold_m, f.max_relative_error_fraction,
                 ld_min, 2 * cfgs.vehicle.upper_cable_m - ld_max)  # fmt: skip
        if f.gate == "warn":
            log.error("vehicle %d: FRAME GATE OFF ([frame] gate = \"warn\" in %s): the formation may engage on "
                      "a frame too poor for it; research runs only", vid, ocfg.source or "offboard.toml")  # fmt: skip
        return frame

    def _frame_check(self, now_s: float, ok: bool) -> tuple[str, str]:
        """(frame_problem, frame_fault) for the supervisor; the decision is logged when it changes."""
        for level, text in self.frame.events:
            self._event(level, f"frame: {text}")
        self.frame.events.clear()
        self.link.request_frame(now_s)
        if not ok:
            return "no position", ""
        problem, fault = self.frame.verdict(now_s, self.meas.pos_ned_m, self._peer_pkt)
        decision = str(self.frame.last.get("decision", ""))
        if decision == "overridden" and self._frame_decision != "overridden":
            self._event("error", f'frame gate overridden ([frame] gate = "warn"): {self.frame.last["problem"]}')
        elif decision == "pass" and self._frame_decision != "pass":
            n = self.frame.last
            self._event("info", f"frame gate passed: relative error bound {n['relative_error_m']:.4f} m <= "
                                f"{n['threshold_m']:.4f} m")  # fmt: skip
        self._frame_decision = decision
        return problem, fault

    def _engaged_on_frame(self) -> None:
        """The frame the vehicle engaged on is fixed from here on (a change trips); its numbers go in the stats."""
        self.frame.lock()
        n = self.frame.last
        if n.get("relative_error_m") is not None:
            log.info("vehicle %d: engaged on the %s frame, relative error bound %.4f m (limit %.4f m), distance to "
                     "the peer %.3f m", self.vehicle_id, n["source"], n["relative_error_m"], n["threshold_m"],
                     n["distance_m"])  # fmt: skip

    def _height_above_home_m(self, home_ned_m: tuple[float, float, float]) -> float:
        """The latest position's height above the autopilot's home, both in the autopilot's own frame."""
        return home_ned_m[2] - float(self.tel.pos_ned_m[2])  # NED: up is -z

    def _takeoff_problem(self) -> str:
        """Not yet steady at the take-off height above home ("" once there)."""
        home, o = self.link.home_ned_m, self.settings.ocfg
        if home is None or not self.have_meas:
            return "no HOME_POSITION or position yet"
        height_m = self._height_above_home_m(home)
        climb_m_s = -float(self.tel.vel_ned_m_s[2])
        if height_m < o.takeoff_height_m - o.takeoff_tolerance_m or abs(climb_m_s) > o.takeoff_settled_m_s:
            return f"climbing to {o.takeoff_height_m:g} m above home"  # one text: the log says it once
        return ""

    def _position_loop(self, now_s: float, engaged_now: bool, status: int) -> None:
        if self.mission is not None and not self.sup.engaged:
            # until vehicle 1 flies the formation its reference stays where it is: the tracking term it
            # publishes, which vehicle 2 flies under (44), must not pull towards a stale anchor (after a
            # take-off, the ground it started on) if vehicle 2 engages first
            self.mission.anchor(self.meas.pos_ned_m)
        if engaged_now or not self._fs_started:
            # engaging: the UDE starts from what the autopilot's own loop has flown (vehicle 1's
            # reference is anchored there too); before that the loop runs only for the peer packet
            if self.mission is not None:
                self.mission.anchor(self.meas.pos_ned_m)
            self.fs.reset(self.meas, keep_tick=self._fs_started)
            self._fs_started = True
        if self.mission is not None and self.sup.both_engaged(self.inp) and not self.mission.started:
            self.mission.start(now_s)
            self._event("info", "formation engaged: mission clock started")
        t_release = self._release_due(now_s)
        if t_release is not None:
            self._release_s = None  # once
            self._event("info", f"scenario release_s reached at mission time {t_release:.3f} s")
            self._release_payload()
        self.fs.packet.status = status
        self.frame.fill_packet(self.fs.packet, now_s)
        self.fs.position_step(self.meas)  # also publishes this tick's packet to the peer

    def _send_setpoint(self, neutral: bool) -> None:
        fs, veh = self.fs, self.vehicle
        law_flags = 0  # what the law's own limits (command_conversion) did to this setpoint
        if neutral or not self.have_meas:  # proof of life only: level at the current yaw, hover / hold altitude
            yaw = float(self.meas.euler_rad[2]) if self.have_meas else 0.0
            force, phi, theta, climb = veh.mass_kg * veh.gravity_m_s2, 0.0, 0.0, 0.0
        else:
            law_flags = fs.conv_flags
            yaw = float(fs.xi_d[0])
            force, phi, theta = float(fs.conv[0]), float(fs.conv[1]), float(fs.conv[2])
            climb = -(float(fs.xi_d_dot[3]) + self.kz * (float(fs.xi_d[3]) - float(fs.xi[3])))
        sp = attitude_setpoint(force, phi, theta, yaw, climb, veh.mass_kg, veh.gravity_m_s2, self.settings.limits,
                               self.sp)  # fmt: skip
        self.counts["fallback_setpoints"] += sp.fallback
        self.counts["tilt_limited"] += sp.tilt_limited or bool(law_flags & laws.CONV_TILT_LIMITED)
        self.counts["thrust_limited"] += sp.thrust_limited or bool(law_flags & laws.CONV_THRUST_LIMITED)
        self.counts["setpoints" if self.link.send_setpoint(sp) else "refused_setpoints"] += 1

    # --- safety inputs and events -------------------------------------------------------------------
    def _velocity_problem(self) -> str:
        v = self.tel.vel_ned_m_s
        vxy, vz = math.hypot(float(v[0]), float(v[1])), float(v[2])
        o = self.settings.ocfg
        if vxy > o.vel_xy_max_m_s:
            return f"horizontal speed {vxy:.2f} m/s above MPC_XY_VEL_MAX {o.vel_xy_max_m_s:g}"
        if -vz > o.vel_z_max_up_m_s:
            return f"climb rate {-vz:.2f} m/s above MPC_Z_VEL_MAX_UP {o.vel_z_max_up_m_s:g}"
        if vz > o.vel_z_max_dn_m_s:
            return f"descent rate {vz:.2f} m/s above MPC_Z_VEL_MAX_DN {o.vel_z_max_dn_m_s:g}"
        return ""

    def _release_due(self, now_s: float) -> float | None:
        """The mission time, if the scenario's release is due now (engaged, and only on vehicle 1)."""
        m = self.mission
        if self._release_s is None or m is None or not m.started or self.sup.phase != Phase.ENGAGED:
            return None
        t = m.mission_time(now_s)
        return t if t >= self._release_s else None

    def _release_payload(self) -> str | bool:
        """A DO_GRIPPER release (ground station or schedule): passed on to the autopilot, whose gripper
        output opens the hook; its COMMAND_ACK is reported when it arrives (``_on_release_ack``)."""
        return "Payload release sent to the autopilot" if self.link.send_release() else False

    def _on_release_ack(self, ok: bool, result: int) -> None:
        if ok:
            self._event("info", "the autopilot opened the release hook: payload released")
        else:
            self._event("warning", f"the autopilot refused the payload release (MAV_RESULT {result})")
        if self.gcs is not None:
            self.gcs.release_acked(ok)  # also when the scenario's schedule asked

    def _on_autopilot_text(self, severity: int, text: str) -> None:
        if self.gcs is not None:
            self.gcs.link.statustext(severity, f"AP: {text}")

    def _event(self, level: str, text: str) -> None:
        log.log(LEVELS[level], "vehicle %d: %s", self.vehicle_id, text)
        if self.gcs is not None:
            self.gcs.event(level, text)

    # --- the end ------------------------------------------------------------------------------------
    def stats(self) -> dict[str, object]:
        """What ``offboard<N>_stats.json`` holds: the hand-back, the counters, the links' figures."""
        link = self.link
        return {
            "vehicle_id": self.vehicle_id,
            "autopilot": self.dialect.name,
            "target": link.target,
            "phase": self.sup.phase.value,
            "handed_back_because": self.sup.reason,
            "hold_confirmed": self.sup.hold_confirmed,
            "final_mode": link.mode_name,
            "armed": link.armed,
            "mission_started": bool(self.mission and self.mission.started),
            "peer_packets_missing": self.fs.peer_missing,
            "nan_rejects": self.fs.nan_rejects,
            "limit_ticks": self.fs.limits.as_dict(),
            "telemetry": self.tel.counts,
            "zenoh": self.zenoh.stats(),
            "acks": link.acks,
            "autopilot_params": link.params,
            "autopilot_refused": self._autopilot_verdict,
            "frame": self.frame.stats(),
            "max_tick_late_wall_s": self.max_tick_late_wall_s,
            "max_tick_late_at_s": self.max_tick_late_at_s,
            **self.counts,
            **link.counts,
        }

    def finish(self) -> dict[str, object]:
        """Write rows and stats; close everything."""
        stats = self.stats()
        self.recorder.save(stats)
        self.close()
        return stats

    def close(self) -> None:
        self.recorder.close()
        if self.ap is not None:
            self.ap.close()
        if self.gcs is not None:
            self.gcs.close()
        self.zenoh.close()
