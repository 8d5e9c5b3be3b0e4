"""The plant as PX4 v1.16's simulator: real PX4 SITL instances fly the Y-cable plant over ``simulator_mavlink``.

PX4 (``PX4_SIM_MODEL=none_iris``, our airframe's parameters: ``ground.px4_airframe``) connects as a TCP
client to 4560 + instance, and this server speaks the Gazebo Classic MAVLink interface's side of the
contract (PX4's ``src/modules/simulation/simulator_mavlink``; docs/px4-plant.md):

* every step (the HIL exchange rate, 250 Hz: PX4's IMU_INTEG_RATE in simulation) one HIL_SENSOR, id 0,
  stamped with simulated ``time_usec``: PX4 sets its lockstep clock from it. IMU every step, the
  magnetometer and barometer at their rates (``fields_updated``); HIL_GPS at the GPS rate;
  HIL_STATE_QUATERNION (ground truth, PX4 logs it) at the truth rate; the sensors of
  :class:`sim_plant.px4_sensors.Px4Sensors`;
* PX4 answers each HIL_SENSOR with HIL_ACTUATOR_CONTROLS stamped with the same time (its clock): motors
  1-4 in controls[0..3] in [0, 1] (PX4's quad-X order, the plant's), the armed bit 128 in ``mode``, the
  lockstep bit in ``flags``, all zero while disarmed; the gripper servo in controls[gripper channel].
  Until an instance has answered once (its boot) the plant does not wait for it; from then on each
  step waits for its answer (lockstep, as Gazebo's ``received_first_actuator``): a slow PX4 slows
  simulated time and never changes it. Simulated time is also paced to the wall clock times ``speed``
  (Gazebo's real-time factor), because the offboard controllers above PX4 run on the wall clock as on
  real vehicles.

The launch stands: the plant has no ground, so each vehicle stands still on a stand at its start point
(``Plant.held``; the payload hangs below, between the stands) until it is armed and the upward part of its
rotor thrust exceeds its weight plus the cable's pull down on it; then it flies (the stand pushes and
never pulls, as the ground would). On the stand the IMU feels gravity only.

With a motion-capture frame (``mocap``: configs/mocap.toml) the plant is also the lab's motion capture:
and sends no HIL_GPS (indoors there is no fix: a GPS home altitude AMSL before the vision origin would
put PX4's home and its take-off altitude hundreds of metres off); at px4_sim.toml's [mocap] rate it sends
each PX4 its true pose and velocity in the plant's NED frame as
external-vision ODOMETRY (:mod:`mavlink_bridge.vision_odometry`; simulator_mavlink publishes it as
``vehicle_visual_odometry``, which EKF2 fuses with mocap.toml's [px4] parameters), with the configured
position noise (``[imperfections] position_sigma_m``; its latency and rate limit are the relay's, not modelled here).

The release hook opens when the hook vehicle's gripper output, armed, goes from grab (+1) to release
(-1): PX4's payload deliverer takes MAV_CMD_DO_GRIPPER from a ground station and drives it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground.config import Gains, VehicleParams
from ground.kinematics import quat_from_euler, rot_body_to_ned
from ground.mocap_config import MocapConfig
from ground.px4_sim_config import Px4SimConfig
from ground.scenario import Scenario
from ground.sitl_config import SitlConfig
from mavlink_bridge import hil
from mavlink_bridge.vision_odometry import odometry_fields
from sim_plant.plant import PlantFault
from sim_plant.px4_sensors import Px4Sensors, steps_per_sample
from sim_plant.records import PlantRows, server_stats, write_records
from sim_plant.server import LockstepError, PlantServer, VehicleLink
from sim_plant.wall_clock import Lateness

log = logging.getLogger("sim_plant")

MOCAP_STREAM = 2_000_003  # the generator key of the motion capture's noise (never a vehicle index)
GRIP_LEVEL = 0.5  # |gripper output| above this is a grab (+) or a release (-) command
ARMED_FLAG = 128  # HIL_ACTUATOR_CONTROLS mode: MAV_MODE_FLAG_SAFETY_ARMED


@dataclass(frozen=True)
class MocapSample:
    """A vehicle's pose and twist in the lab (plant NED) frame, as a motion capture reports it."""

    pos_ned_m: tuple[float, ...]
    q_wxyz: tuple[float, ...]
    vel_ned_m_s: tuple[float, ...]
    rates_rad_s: tuple[float, ...]


@dataclass
class Px4Link:
    """What the plant knows of one PX4 instance beyond its HIL link."""

    sensors: Px4Sensors
    sysid: int = 0
    answered_once: bool = False
    armed: bool = False
    gripper_grabbed: bool = False
    stale: int = 0  # actuator answers for an older step (not applied)
    answers: int = 0
    grab_s: list[float] = field(default_factory=list)  # when its gripper output went to grab (armed)


class Px4PlantServer(PlantServer):
    """Runs a scenario's physics as the simulator of two PX4 SITL instances, until stopped."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        gains: Gains,
        sitl: SitlConfig,
        out_dir: Path,
        px4: Px4SimConfig,
        max_duration_s: float | None = None,
        speed: float = 1.0,
        mocap: MocapConfig | None = None,
    ) -> None:
        if sitl.hil_transport != "tcp":
            raise ValueError(f"PX4 connects to its simulator over TCP only; [hil] transport is {sitl.hil_transport!r}")
        super().__init__(scenario, vehicle, gains, sitl, out_dir, realtime=True, speed=speed)
        self.px4 = px4
        self.max_duration_s = max_duration_s
        self.plant.enter_stand()
        for i in (0, 1):
            self.plant.set_motor_commands(i, np.zeros(4))
        dt_s = self.dt_us * 1e-6
        self.px4_links = [Px4Link(Px4Sensors(px4, i, dt_s)) for i in (0, 1)]
        self.truth_every = steps_per_sample(px4.truth_rate_hz, dt_s)
        self.lateness = Lateness()
        self.lockstep_s: float | None = None
        self._hook = sitl.release_hook_vehicle - 1
        self._acc_ned = np.zeros(3)
        self.mocap = mocap
        self.mocap_every = 0 if mocap is None else steps_per_sample(px4.mocap_rate_hz, dt_s)
        self._mocap_rng = np.random.default_rng([px4.seed, MOCAP_STREAM])

    # -- PX4's messages ---------------------------------------------------------------------------
    def _handle(self, link: VehicleLink, stream: hil.MavlinkStream, m: object) -> None:
        if stream is not link.stream:
            link.rejected += 1
            return
        px = self.px4_links[link.index]
        mtype = m.get_type()  # type: ignore[attr-defined]
        if mtype == "HEARTBEAT":
            if not link.connected:
                link.connected = True
                px.sysid = m.get_srcSystem()  # type: ignore[attr-defined]
                log.info("vehicle %d: PX4 sysid %d connected (autopilot %d)", link.index + 1, px.sysid,
                         m.autopilot)  # type: ignore[attr-defined]  # fmt: skip
            return
        if mtype != "HIL_ACTUATOR_CONTROLS":
            return  # PX4 also asks for HIL_STATE_QUATERNION at 200 Hz (SET_MESSAGE_INTERVAL): sent at truth rate
        controls = np.asarray(m.controls, dtype=float)  # type: ignore[attr-defined]
        if not np.isfinite(controls).all():
            link.rejected += 1
            return
        t_us = int(m.time_usec)  # type: ignore[attr-defined]
        now_us = self._clock_us()
        if t_us > now_us:
            link.rejected += 1  # from the future: not PX4 in lockstep with us
            return
        if px.answered_once and t_us < now_us:
            px.stale += 1
            return
        px.armed = bool(m.mode & ARMED_FLAG)  # type: ignore[attr-defined]
        self.plant.set_motor_commands(link.index, np.clip(controls[:4], 0.0, 1.0) if px.armed else np.zeros(4))
        self._gripper_output(link.index, px, float(controls[self.px4.gripper_channel]))
        px.answers += 1
        if not px.answered_once:
            px.answered_once = True
            log.info("vehicle %d: PX4 answers in lockstep from t = %.3f s", link.index + 1, now_us * 1e-6)
        link.answered_us = now_us

    def _gripper_output(self, index: int, px: Px4Link, value: float) -> None:
        if index != self._hook or not px.armed:
            return
        if value > GRIP_LEVEL and not px.gripper_grabbed:
            px.gripper_grabbed = True
            px.grab_s.append(self.plant.t_s)
        elif value < -GRIP_LEVEL and px.gripper_grabbed and not self.plant.released:
            self.plant.release_payload()
            self.release_t_s = self.plant.t_s
            log.warning("payload released at t = %.3f s (PX4 vehicle %d's gripper output)", self.plant.t_s,
                        index + 1)  # fmt: skip

    # -- sensors -----------------------------------------------------------------------------------
    def _send_sensors(self, k: int) -> None:
        t_us = self._clock_us()
        p = self.plant
        pos, vel_ned, eul, om, acc_b, _ = self._scratch
        R = self._rot
        for link in self.links:
            if link.lost or link.stream is None:
                continue
            i = link.index
            s = self.px4_links[i].sensors
            p.read_vehicle(i, pos, vel_ned, eul, om)
            rot_body_to_ned(eul[0], eul[1], eul[2], R)
            self._acc_ned[:] = p.accel_ned(i)
            self._acc_ned[2] -= p.vehicle.gravity_m_s2  # specific force: what an accelerometer feels
            np.dot(R.T, self._acc_ned, out=acc_b)
            accel, gyro = s.imu(acc_b, om)
            mag = s.mag(R) if k % s.mag_every == 0 else None
            baro = None
            if k % s.baro_every == 0:
                b = s.baro(float(pos[2]))
                baro = (b.abs_pressure_hpa, b.pressure_alt_m, b.temperature_c)
            msgs = [hil.hil_sensor_full(t_us, accel, gyro, mag, baro)]
            if self.mocap is None and k % s.gps_every == 0:  # indoors, under the motion capture: no GPS fix
                g = s.gps(pos, vel_ned)
                c = self.px4
                msgs.append(hil.hil_gps(int(c.utc_start_s * 1e6) + t_us, g.lat_deg, g.lon_deg, g.alt_m,
                                        g.vel_ned_m_s, c.gps_eph_m, c.gps_epv_m, c.gps_fix_type,
                                        c.gps_satellites))  # fmt: skip
            if self.mocap_every and k % self.mocap_every == 0:
                msgs.append(self._vision(t_us, pos, eul, vel_ned, om))
            if k % self.truth_every == 0:
                msgs.append(hil.hil_state_quaternion(t_us, pos, eul, om, vel_ned, acc_b, self.px4.home))
            try:
                link.stream.send_many(msgs)
            except OSError:
                link.lost = True

    def _vision(self, t_us: int, pos: np.ndarray, eul: np.ndarray, vel_ned: np.ndarray, om: np.ndarray) -> object:
        """The motion capture's ODOMETRY of one vehicle: its truth in the plant (lab) frame, plus noise."""
        assert self.mocap is not None
        sigma = self.mocap.imperfections.position_sigma_m
        p = pos + (sigma * self._mocap_rng.standard_normal(3) if sigma > 0 else 0.0)
        sample = MocapSample(tuple(map(float, p)), quat_from_euler(*map(float, eul)),
                             tuple(map(float, vel_ned)), tuple(map(float, om)))  # fmt: skip
        return hil.mavlink.MAVLink_odometry_message(**odometry_fields(sample, t_us, self.mocap))

    # -- the run -----------------------------------------------------------------------------------
    def _stand(self) -> None:
        """Each vehicle leaves its stand once armed and its thrust lifts it (``Plant.release_stands``)."""
        self.plant.release_stands((self.px4_links[0].armed, self.px4_links[1].armed))

    def run(self) -> dict[str, object]:
        """Serve until SIGINT/SIGTERM (KeyboardInterrupt), a plant fault, both links lost or the duration."""
        rows = PlantRows()
        self.wait_for_vehicles()
        wall0 = time.perf_counter()
        k = 0
        try:
            while self.max_duration_s is None or self.plant.t_s < self.max_duration_s:
                self._send_sensors(k)
                if k % self.log_every == 0:
                    rows.append(self.plant)
                self._await_px4(k, wall0)
                if all(link.lost for link in self.links):
                    log.error("both PX4 links lost at t = %.3f s", self.plant.t_s)
                    self.fault = "both PX4 instances disconnected"
                    break
                self._stand()
                try:
                    self.plant.step(self.substeps)
                except PlantFault as exc:
                    self.fault = str(exc)
                    log.error("%s", exc)
                    break
                k += 1
        finally:
            stats = self._finish(rows.array, time.perf_counter() - wall0, k)
        return stats

    def _await_px4(self, k: int, wall0: float) -> None:
        """Lockstep with every instance that has answered once, then wait for the wall clock (times speed)."""
        t_us = self._clock_us()
        booting = [lk for lk in self.links if not lk.lost and not self.px4_links[lk.index].answered_once]
        self.lateness.update(time.perf_counter() - (wall0 + self.plant.t_s / self.speed), self.plant.t_s)
        while (delay := wall0 + self.plant.t_s / self.speed - time.perf_counter()) > 0:
            self._service(delay)
        deadline = time.monotonic() + self.sitl.lockstep_timeout_s
        while True:
            self._service(0.0)
            waiting = [lk for lk in self.links if not lk.lost and self.px4_links[lk.index].answered_once
                       and lk.answered_us != t_us]  # fmt: skip
            if not waiting:
                if self.lockstep_s is None and not booting:
                    self.lockstep_s = self.plant.t_s
                return
            if time.monotonic() > deadline:
                names = ", ".join(f"vehicle {lk.index + 1}" for lk in waiting)
                raise LockstepError(f"no actuator answer from {names} for t = {t_us} us within the lockstep timeout")
            self._service(0.5)

    def _finish(self, rows: np.ndarray, wall_s: float, steps: int) -> dict[str, object]:
        p = self.plant
        stats: dict[str, object] = {
            **server_stats("px4", p, wall_s, steps, self.lateness, self.fault, self.release_t_s),
            "lockstep_from_s": self.lockstep_s,
            "vehicles_lost": [lk.index + 1 for lk in self.links if lk.lost],
            "hil_rejected": [lk.rejected for lk in self.links],
            "hil_bad_data": [(lk.stream.bad_data if lk.stream else 0) for lk in self.links],
            "vehicles": [
                {
                    "sysid": px.sysid,
                    "armed": px.armed,
                    "answers": px.answers,
                    "stale_answers": px.stale,
                    "gripper_grab_s": px.grab_s,
                }
                for px in self.px4_links
            ],  # fmt: skip
            "sensors": {
                "mag_field_ned_gauss": self.px4_links[0].sensors.field_ned_gauss.tolist(),
                "home": list(self.px4.home),
            },  # fmt: skip
        }
        write_records(self.out_dir, rows, stats, p.t_s)
        return stats
