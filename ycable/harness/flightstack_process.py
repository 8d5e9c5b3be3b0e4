"""The flight-stack process of a SITL run: the same FlightStack class, fed over MAVLink and Zenoh.

It connects to its HIL endpoint (PX4-style: the plant is the TCP server), runs one FlightStack tick
per ODOMETRY sample with the simulated time the plant stamped on it, answers HIL_ACTUATOR_CONTROLS,
and exchanges the peer packet over Zenoh with the delivery rule of ``flightstack.peer``. Its HIL link
is recorded as a .tlog in the run folder.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import time
from pathlib import Path

import numpy as np

from flightstack import laws
from flightstack.commander import Commander, CommandLimits
from flightstack.telemetry_view import StackTelemetry
from flightstack.trajectory import mission_trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.log_rows import STACK_ROW
from ground.peer_packet import PeerPacket
from ground.runconfig import RunConfigs
from mavlink_bridge import hil
from mavlink_bridge.gcs import TRUTH_KEYS, GcsLink
from mavlink_bridge.hil import MavlinkStream
from mavlink_bridge.params import ParamTable
from mavlink_bridge.signing import link_signing
from mavlink_bridge.tlog import TlogWriter
from zenoh_link.peer_link import ZenohPeerLink, zenoh_config

log = logging.getLogger("flightstack")
LINK_ID_GCS, LINK_ID_API = 0, 1  # the link id in the signatures each link sends (MAVLink signing)
TLOG_EPOCH_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z: tlog stamps = epoch + simulated time
HEARTBEAT_PERIOD_US = 1_000_000


class DeferredLink:
    """The PeerLink handed to the FlightStack: the Zenoh link, with the put held until the answer is out.

    The lockstep rule lets the peer use this tick's packet only at its next tick, so the put need not
    delay this tick's HIL_ACTUATOR_CONTROLS: ``publish`` keeps a copy of the packet and ``flush``,
    called right after the answer is sent, puts it while the plant integrates. Receiving is not
    deferred. The time spent in each is accounted for ``bench/sitl_speed.py``.
    """

    def __init__(self, link: ZenohPeerLink) -> None:
        self.link = link
        self._held = PeerPacket()
        self._holding = False
        self.t_publish_s = 0.0
        self.t_receive_s = 0.0

    def publish(self, packet: PeerPacket) -> None:
        if self._holding:  # two packets in one tick (a reset and a position tick): keep the order
            self.flush()
        self._held.copy_from(packet)
        self._holding = True

    def flush(self) -> None:
        """Put the held packet, if any (after the tick's answer)."""
        if not self._holding:
            return
        self._holding = False
        t0 = time.perf_counter()
        self.link.publish(self._held)
        self.t_publish_s += time.perf_counter() - t0

    def receive(self, seq: int) -> PeerPacket | None:
        t0 = time.perf_counter()
        pkt = self.link.receive(seq)
        self.t_receive_s += time.perf_counter() - t0
        return pkt


class FlightStackProcess:
    """One vehicle's harness: HIL link in, motor commands out, peer packets over Zenoh."""

    def __init__(
        self,
        instance: int,
        cfgs: RunConfigs,
        out_dir: Path,
        ude_enabled: bool = True,
        realtime: bool = False,
        params_file: Path | None = None,
    ) -> None:
        self.instance = instance
        self.vehicle_id = instance + 1
        self.cfgs = cfgs
        self.out_dir = out_dir
        self.realtime = realtime
        s = cfgs.sitl
        self.link = ZenohPeerLink(self.vehicle_id, zenoh_config(cfgs, self.vehicle_id, lockstep=True))
        self.link.on_peer_lost = self._peer_lost
        self.peer = DeferredLink(self.link)
        # vehicle 1 flies the scenario's mission through its commander (hold, take-off, land, formation
        # commands, and in real-time mode offboard setpoints); vehicle 2 never sees a reference
        self.commander = (
            Commander(mission_trajectory(cfgs.scenario, cfgs.vehicle), CommandLimits.for_vehicle(cfgs.vehicle))
            if self.vehicle_id == 1
            else None
        )
        self.fs = FlightStack(self.vehicle_id, cfgs.vehicle, cfgs.gains, self.peer, self.commander, ude_enabled)
        self.params = ParamTable(cfgs.gains, self.vehicle_id, form_l_range_m=cfgs.vehicle.formation_size_bounds_m)
        if params_file is not None:  # QGroundControl .params file, checked as a whole before anything applies
            self.fs.apply_gains(self.params.load(params_file))
        if self.commander is not None:
            commander = self.commander
            self.params.bind_form_l(
                lambda: float(self.fs.formation_size[0]), lambda v: commander.set_formation_size(self.meas.t_s, v)
            )
        sysid = s.system_ids[instance]
        hooks = {"truth": self._truth, "on_command": self._on_command, "on_release": self._release}
        vid = self.vehicle_id
        view = StackTelemetry(self.fs)
        self.gcs = GcsLink(view, self.params, sysid, s.component_id, gcs_addr=(s.hil_host, s.gcs_port),
                           bind=(s.hil_host, 0), in_air=lambda: True, rates_hz=dict(s.gcs_streams_hz),
                           tlog=TlogWriter(out_dir / f"vehicle{vid}_gcs.tlog"), tlog_epoch_us=TLOG_EPOCH_US,
                           signing=link_signing(s.signing_key_file, LINK_ID_GCS), **hooks)  # fmt: skip
        api_remote = (s.hil_host, s.api_remote_ports[instance])
        self.api = GcsLink(view, self.params, sysid, s.component_id, gcs_addr=api_remote,
                           bind=(s.hil_host, s.api_local_ports[instance]), in_air=lambda: True,
                           rates_hz=dict(s.api_streams_hz), tlog=TlogWriter(out_dir / f"vehicle{vid}_api.tlog"),
                           tlog_epoch_us=TLOG_EPOCH_US, signing=link_signing(s.signing_key_file, LINK_ID_API),
                           **hooks)  # fmt: skip
        if self.commander is not None:
            self.api.add_handler("SET_POSITION_TARGET_LOCAL_NED", self._setpoint)
        self.armed = True  # the scenarios start in hover, armed
        self.gcs_every = max(1, int(round(cfgs.gains.attitude_hz / s.gcs_service_hz)))
        self.meas = Measurements()
        self._vel_b = np.zeros(3)
        self._started = False
        self._truth_values: dict[str, float] = {}
        self._payload_released = False
        self._last_overrun_note_s = -math.inf
        self._events: list[tuple[int, str]] = []  # STATUSTEXTs raised off the main thread
        self.setpoints = {"accepted": 0, "rejected": 0}
        self.ticks = 0
        self.overruns = 0
        self.unexpected = 0
        self.stream: MavlinkStream | None = None
        self.t_step_s = 0.0
        self.t_gcs_s = 0.0

    # -- hooks of the GCS / API links ----------------------------------------------------------------
    def _truth(self) -> dict[str, float]:
        """The simulator's payload truth relayed from the HIL link (a real vehicle would estimate it)."""
        return self._truth_values

    def _on_command(self, command: int, params: list[float]) -> tuple[int, str]:
        M = hil.mavlink
        t = self.meas.t_s
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = params[0] == 1.0
            if arm and not self.link.peer_alive:
                return M.MAV_RESULT_DENIED, "Arming refused: the peer vehicle is not on the link"
            self.armed = arm
            return M.MAV_RESULT_ACCEPTED, "Armed" if arm else "Disarmed"
        motion = (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_CONDITION_YAW)
        if command in motion and self.commander is None:
            return M.MAV_RESULT_DENIED, "Vehicle 2 follows vehicle 1: command vehicle 1"
        if self.commander is None:
            return M.MAV_RESULT_UNSUPPORTED, ""
        c = self.commander
        if command == M.MAV_CMD_NAV_TAKEOFF:
            ok, why = c.takeoff(t, params[6])  # param7: altitude above the NED origin [m]
        elif command == M.MAV_CMD_NAV_LAND:
            ok, why = c.land(t)
        elif command == M.MAV_CMD_NAV_LOITER_UNLIM:
            ok, why = c.hold(t)
        elif command == M.MAV_CMD_CONDITION_YAW:  # formation yaw: param1 deg, param4 1 = relative
            target = math.radians(params[0]) + (float(self.fs.xi_d[0]) if params[3] == 1.0 else 0.0)
            ok, why = c.set_formation_yaw(t, target)
        else:
            return M.MAV_RESULT_UNSUPPORTED, ""
        return (M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED), why

    def _release(self) -> bool:
        """DO_GRIPPER release from a ground station: forwarded to the plant over the HIL link."""
        if self.stream is None or self.stream.closed or self._payload_released:
            return False  # the plant reports the hook's state with its ground truth
        self.stream.send(hil.gripper_release(self.cfgs.sitl.plant_system_id))
        return True

    def _setpoint(self, m: object, addr: object) -> None:
        """SET_POSITION_TARGET_LOCAL_NED on the offboard link: vehicle 1, real-time mode, LOCAL_NED only."""
        M = hil.mavlink
        ok = (
            self.realtime
            and self.commander is not None
            and m.target_system in (0, self.cfgs.sitl.system_ids[0])  # type: ignore[attr-defined]
            and m.coordinate_frame == M.MAV_FRAME_LOCAL_NED  # type: ignore[attr-defined]
            and self.commander.offboard_setpoint(
                self.meas.t_s, int(m.type_mask), (m.x, m.y, m.z), (m.vx, m.vy, m.vz),  # type: ignore[attr-defined]
                (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate,  # type: ignore[attr-defined]
            )
        )  # fmt: skip
        self.setpoints["accepted" if ok else "rejected"] += 1

    def _peer_lost(self) -> None:
        # a parseable line for the launcher and the tests: wall time of the detection
        log.warning("PEER_LOST vehicle=%d wall=%.6f sim_t=%.3f", 3 - self.vehicle_id, time.time(), self.meas.t_s)
        self._events.append((hil.mavlink.MAV_SEVERITY_CRITICAL, f"Peer vehicle {3 - self.vehicle_id} lost"))

    def connect(self) -> None:
        """Compile the kernels, wait for the peer on Zenoh, connect to the plant and say hello (HEARTBEAT):
        the plant starts the lockstep once both stacks have, so their start-up is not its first step."""
        self.fs.compile_kernels()
        laws.body_to_ned(self.meas.euler_rad, self._vel_b, np.zeros(3))  # _tick's own kernel
        s = self.cfgs.sitl
        if not self.link.wait_for_peer(s.peer_wait_s):
            raise ConnectionError(f"vehicle {3 - self.vehicle_id} did not appear on Zenoh within {s.peer_wait_s} s")
        family, address = s.hil_address(self.instance)
        endpoint = s.hil_endpoint(self.instance)
        deadline = time.monotonic() + s.connect_timeout_s
        while True:
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.settimeout(1.0)
            try:
                sock.connect(address)
                break
            except OSError:
                sock.close()
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no plant on {endpoint} within {s.connect_timeout_s} s") from None
                time.sleep(0.05)
        tlog = TlogWriter(self.out_dir / f"vehicle{self.vehicle_id}_hil.tlog")
        self.stream = MavlinkStream(sock, s.system_ids[self.instance], s.component_id, tlog, self._tlog_clock)
        self.stream.send(hil.heartbeat(armed=True))
        log.info("vehicle %d: connected to the plant on %s", self.vehicle_id, endpoint)

    def _tlog_clock(self) -> int:
        return TLOG_EPOCH_US + int(round(self.meas.t_s * 1e6))

    def run(self) -> dict[str, object]:
        """Serve ticks until the plant closes the link; returns the run's statistics."""
        assert self.stream is not None
        sc = self.cfgs.scenario
        log_every = int(round(self.cfgs.gains.attitude_hz / sc.log_rate_hz))
        n_rows = int(round(sc.duration_s * self.cfgs.gains.attitude_hz)) // log_every + 1

        rows = np.full((n_rows, STACK_ROW), np.nan)
        row = 0
        period_s = 1.0 / self.cfgs.gains.attitude_hz
        last_hb_us = 0
        while not self.stream.closed:
            for m in self.stream.poll(5.0):
                mtype = m.get_type()
                if mtype != "ODOMETRY":
                    self._from_plant(mtype, m)
                    continue
                t0 = time.perf_counter()
                motors = self._tick(m)
                out = self.stream.frames
                out.reset()
                out.actuator_controls(int(m.time_usec), motors, armed=self.armed)
                if int(m.time_usec) - last_hb_us >= HEARTBEAT_PERIOD_US:
                    out.append_message(hil.heartbeat(armed=True))
                    last_hb_us = int(m.time_usec)
                try:
                    self.stream.send_frames(out)
                except OSError:  # the plant has gone: the run is over (or the launcher reports why)
                    self.stream.closed = True
                    break
                self._after_answer()
                if (self.ticks - 1) % log_every == 0 and row < n_rows:
                    self.fs.log_row(rows[row])
                    row += 1
                if time.perf_counter() - t0 > period_s:
                    self.overruns += 1
                    # only in real time does a slow tick matter; tell the ground station at most once a second
                    if self.realtime and self.meas.t_s - self._last_overrun_note_s >= 1.0:
                        self._last_overrun_note_s = self.meas.t_s
                        self._events.append(
                            (hil.mavlink.MAV_SEVERITY_WARNING, f"Loop overrun ({self.overruns} so far)")
                        )
        np.save(self.out_dir / f"vehicle{self.vehicle_id}_rows.npy", rows[:row])
        self.params.save(self.out_dir / f"vehicle{self.vehicle_id}.params", self.cfgs.sitl.system_ids[self.instance])
        stats = {
            "vehicle_id": self.vehicle_id,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "peer_packets_missing": self.fs.peer_missing,
            "nan_rejects": self.fs.nan_rejects,
            "limit_ticks": self.fs.limits.as_dict(),
            "hil_bad_data": self.stream.bad_data,
            "hil_unexpected": self.unexpected,
            "zenoh": self.link.stats(),
            "offboard_setpoints": self.setpoints,
            "gcs": self.gcs.stats(),
            "api": self.api.stats(),
            "timing_s": {
                "hil_wait": self.stream.t_wait_s,
                "hil_parse": self.stream.t_parse_s,
                "hil_encode_send": self.stream.t_send_s,
                "flightstack_step_incl_peer_receive": self.t_step_s,
                "gcs_and_api_links_after_answer": self.t_gcs_s,
                "zenoh_publish_after_answer": self.peer.t_publish_s,
                "zenoh_receive": self.peer.t_receive_s,
            },
        }
        (self.out_dir / f"vehicle{self.vehicle_id}_stats.json").write_text(json.dumps(stats, indent=2))
        return stats

    def _from_plant(self, mtype: str, m: object) -> None:
        """Simulator-side messages besides ODOMETRY: payload truth, events, the release's ACK."""
        if mtype == "NAMED_VALUE_FLOAT":
            name = m.name.rstrip("\x00")  # type: ignore[attr-defined]
            if name == hil.RELEASED_NAME:
                self._payload_released = m.value > 0.5  # type: ignore[attr-defined]
                return
            key = TRUTH_KEYS.get(name)
            if key is not None and math.isfinite(m.value):  # type: ignore[attr-defined]
                self._truth_values[key] = float(m.value)  # type: ignore[attr-defined]
        elif mtype == "STATUSTEXT":
            self.gcs.statustext(m.severity, m.text.rstrip("\x00"))  # type: ignore[attr-defined]
        elif mtype == "COMMAND_ACK" and m.command == hil.mavlink.MAV_CMD_DO_GRIPPER:  # type: ignore[attr-defined]
            ok = m.result == hil.mavlink.MAV_RESULT_ACCEPTED  # type: ignore[attr-defined]
            self.gcs.statustext(hil.mavlink.MAV_SEVERITY_NOTICE if ok else hil.mavlink.MAV_SEVERITY_WARNING,
                                "Payload released" if ok else "Payload release refused by the plant")  # fmt: skip
        elif mtype not in ("HIL_SENSOR", "HIL_STATE_QUATERNION"):
            self.unexpected += 1

    def _tick(self, m: object) -> np.ndarray:
        meas = self.meas
        meas.t_s = int(m.time_usec) * 1e-6  # type: ignore[attr-defined]
        meas.pos_ned_m[:] = (m.x, m.y, m.z)  # type: ignore[attr-defined]
        hil.euler_from_quat(m.q, meas.euler_rad)  # type: ignore[attr-defined]
        self._vel_b[:] = (m.vx, m.vy, m.vz)  # type: ignore[attr-defined]
        laws.body_to_ned(meas.euler_rad, self._vel_b, meas.vel_ned_m_s)
        meas.omega_b_rad_s[:] = (m.rollspeed, m.pitchspeed, m.yawspeed)  # type: ignore[attr-defined]
        if not self._started:
            self.fs.reset(meas)
            self.peer.flush()  # the tick -1 packet: the peer's tick 0 needs it, not its tick 1
            self._started = True
        self.ticks += 1
        t0 = time.perf_counter()
        motors = self.fs.step(meas)
        self.t_step_s += time.perf_counter() - t0
        return motors

    def _after_answer(self) -> None:
        """What the plant need not wait for: the peer packet's put and, at their own slower rate (like
        PX4's MAVLink module), the ground-station links. A parameter or command they bring in takes
        effect from the next tick on."""
        self.peer.flush()
        if (self.ticks - 1) % self.gcs_every == 0:
            t0 = time.perf_counter()
            for link in (self.gcs, self.api):
                link.armed = self.armed
                link.update_state(self.meas)
                link.service(self.meas.t_s)
            self.t_gcs_s += time.perf_counter() - t0
        while self._events:
            self.gcs.statustext(*self._events.pop(0))

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
        for link in (self.gcs, self.api):
            link.close()
            if link.tlog is not None:
                link.tlog.close()
        self.link.close()
