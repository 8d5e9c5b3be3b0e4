"""The flight-stack process of a SITL run: the same FlightStack class, fed over MAVLink and Zenoh.

It connects to its HIL endpoint (PX4-style: the plant is the TCP server), runs one FlightStack tick
per ODOMETRY sample with the simulated time the plant stamped on it, answers HIL_ACTUATOR_CONTROLS,
and exchanges the peer packet over Zenoh with the delivery rule of ``flightstack.peer``. Its HIL link
is recorded as a .tlog in the run folder.
"""

from __future__ import annotations

import json
import logging
import socket
import time
from pathlib import Path

import numpy as np

from flightstack import laws
from flightstack.external_reference import ExternalReference
from flightstack.peer import PeerPacket
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from mavlink_bridge import hil
from mavlink_bridge.hil import MavlinkStream
from mavlink_bridge.tlog import TlogWriter
from ycable.runconfig import RunConfigs
from ycable.zenoh_peer import ZenohConfig, ZenohPeerLink

log = logging.getLogger("flightstack")
TLOG_EPOCH_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z: tlog stamps = epoch + simulated time
HEARTBEAT_PERIOD_US = 1_000_000


def zenoh_config(cfgs: RunConfigs, vehicle_id: int) -> ZenohConfig:
    """Peer mode on explicit endpoints (vehicle 2 connects to vehicle 1), or client mode via routers."""
    s = cfgs.sitl
    if s.zenoh_mode == "client":
        return ZenohConfig(formation=s.formation, mode="client", listen=[], connect=list(s.router_endpoints),
                           receive_timeout_s=s.receive_timeout_s)  # fmt: skip
    own = f"tcp/{s.zenoh_host}:{s.zenoh_ports[vehicle_id - 1]}"
    peer = f"tcp/{s.zenoh_host}:{s.zenoh_ports[2 - vehicle_id]}"
    return ZenohConfig(formation=s.formation, mode="peer", listen=[own], connect=[peer] if vehicle_id == 2 else [],
                       receive_timeout_s=s.receive_timeout_s)  # fmt: skip


class OffboardInput:
    """Vehicle 1's offboard/API port (PX4: UDP 14540 + instance): SET_POSITION_TARGET_LOCAL_NED in.

    Only setpoints for our system id (or broadcast 0) in MAV_FRAME_LOCAL_NED are used; everything
    else is counted as rejected. Polled once per tick without blocking.
    """

    def __init__(self, host: str, port: int, sysid: int, reference: ExternalReference) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.sysid = sysid
        self.reference = reference
        self.mav = hil.mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.bad_data = 0
        self.ignored = 0
        log.info("vehicle 1: offboard setpoints accepted on udp:%s:%d", host, port)

    def poll(self, t_s: float) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    self.bad_data += 1
                elif m.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                    self.ignored += 1
                elif m.target_system not in (0, self.sysid) or m.coordinate_frame != hil.mavlink.MAV_FRAME_LOCAL_NED:
                    self.reference.rejected += 1
                else:
                    self.reference.update(
                        t_s, int(m.type_mask), (m.x, m.y, m.z), (m.vx, m.vy, m.vz),
                        (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate,
                    )  # fmt: skip

    def stats(self) -> dict[str, int]:
        r = self.reference
        return {"accepted": r.accepted, "rejected": r.rejected, "bad_data": self.bad_data, "ignored": self.ignored}

    def close(self) -> None:
        self.sock.close()


class TimedLink:
    """The PeerLink handed to the FlightStack: the Zenoh link, with the time spent in it accounted."""

    def __init__(self, link: ZenohPeerLink) -> None:
        self.link = link
        self.t_publish_s = 0.0
        self.t_receive_s = 0.0

    def publish(self, packet: PeerPacket) -> None:
        t0 = time.perf_counter()
        self.link.publish(packet)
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
        offboard_port: int | None = None,
    ) -> None:
        self.instance = instance
        self.vehicle_id = instance + 1
        self.cfgs = cfgs
        self.out_dir = out_dir
        self.link = ZenohPeerLink(self.vehicle_id, zenoh_config(cfgs, self.vehicle_id))
        self.link.on_peer_lost = self._peer_lost
        traj: Trajectory | ExternalReference | None = None
        self.offboard: OffboardInput | None = None
        if self.vehicle_id == 1:
            traj = Trajectory(cfgs.scenario.reference)
            if offboard_port is not None:  # real-time mode: an offboard companion may fly vehicle 1
                traj = ExternalReference(traj)
                self.offboard = OffboardInput(cfgs.sitl.hil_host, offboard_port, cfgs.sitl.system_ids[0], traj)
        self.timed_link = TimedLink(self.link)
        self.fs = FlightStack(self.vehicle_id, cfgs.vehicle, cfgs.gains, self.timed_link, traj, ude_enabled)
        self.meas = Measurements()
        self._vel_b = np.zeros(3)
        self._started = False
        self.ticks = 0
        self.overruns = 0
        self.unexpected = 0
        self.stream: MavlinkStream | None = None
        self.t_step_s = 0.0

    def _peer_lost(self) -> None:
        # a parseable line for the launcher and the tests: wall time of the detection
        log.warning("PEER_LOST vehicle=%d wall=%.6f sim_t=%.3f", 3 - self.vehicle_id, time.time(), self.meas.t_s)

    def connect(self) -> None:
        s = self.cfgs.sitl
        if not self.link.wait_for_peer(s.peer_wait_s):
            raise ConnectionError(f"vehicle {3 - self.vehicle_id} did not appear on Zenoh within {s.peer_wait_s} s")
        host, port = s.hil_host, s.hil_ports[self.instance]
        deadline = time.monotonic() + s.connect_timeout_s
        while True:
            try:
                sock = socket.create_connection((host, port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no plant on tcp:{host}:{port} within {s.connect_timeout_s} s") from None
                time.sleep(0.05)
        tlog = TlogWriter(self.out_dir / f"vehicle{self.vehicle_id}_hil.tlog")
        self.stream = MavlinkStream(sock, s.system_ids[self.instance], s.component_id, tlog, self._tlog_clock)
        self.stream.send(hil.heartbeat(armed=True))
        log.info("vehicle %d: connected to the plant on tcp:%s:%d", self.vehicle_id, host, port)

    def _tlog_clock(self) -> int:
        return TLOG_EPOCH_US + int(round(self.meas.t_s * 1e6))

    def run(self) -> dict[str, object]:
        """Serve ticks until the plant closes the link; returns the run's statistics."""
        assert self.stream is not None
        sc = self.cfgs.scenario
        log_every = int(round(self.cfgs.gains.attitude_hz / sc.log_rate_hz))
        n_rows = int(round(sc.duration_s * self.cfgs.gains.attitude_hz)) // log_every + 1
        from ycable.sim import STACK_ROW, stack_row  # the log-row layout shared with the in-process harness

        rows = np.full((n_rows, STACK_ROW), np.nan)
        row = 0
        period_s = 1.0 / self.cfgs.gains.attitude_hz
        last_hb_us = 0
        while not self.stream.closed:
            for m in self.stream.poll(5.0):
                if m.get_type() != "ODOMETRY":
                    if m.get_type() not in ("HIL_SENSOR", "HIL_STATE_QUATERNION"):
                        self.unexpected += 1
                    continue
                t0 = time.perf_counter()
                motors = self._tick(m)
                out = [hil.actuator_controls(int(m.time_usec), motors, armed=True)]
                if int(m.time_usec) - last_hb_us >= HEARTBEAT_PERIOD_US:
                    out.append(hil.heartbeat(armed=True))
                    last_hb_us = int(m.time_usec)
                try:
                    self.stream.send_many(out)
                except OSError:  # the plant has gone: the run is over (or the launcher reports why)
                    self.stream.closed = True
                    break
                if (self.ticks - 1) % log_every == 0 and row < n_rows:
                    stack_row(self.fs, rows[row])
                    row += 1
                if time.perf_counter() - t0 > period_s:
                    self.overruns += 1
        np.save(self.out_dir / f"vehicle{self.vehicle_id}_rows.npy", rows[:row])
        stats = {
            "vehicle_id": self.vehicle_id,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "peer_packets_missing": self.fs.peer_missing,
            "nan_rejects": self.fs.nan_rejects,
            "hil_bad_data": self.stream.bad_data,
            "hil_unexpected": self.unexpected,
            "zenoh": self.link.stats(),
            "offboard": self.offboard.stats() if self.offboard else None,
            "timing_s": {
                "hil_wait": self.stream.t_wait_s,
                "hil_parse": self.stream.t_parse_s,
                "hil_encode_send": self.stream.t_send_s,
                "flightstack_step_incl_zenoh": self.t_step_s,
                "zenoh_publish": self.timed_link.t_publish_s,
                "zenoh_receive": self.timed_link.t_receive_s,
            },
        }
        (self.out_dir / f"vehicle{self.vehicle_id}_stats.json").write_text(json.dumps(stats, indent=2))
        return stats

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
            self._started = True
        if self.offboard is not None:
            self.offboard.poll(meas.t_s)
        self.ticks += 1
        t0 = time.perf_counter()
        motors = self.fs.step(meas)
        self.t_step_s += time.perf_counter() - t0
        return motors

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
        if self.offboard is not None:
            self.offboard.close()
        self.link.close()
