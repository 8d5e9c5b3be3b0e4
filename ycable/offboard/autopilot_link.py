"""The offboard controller's MAVLink link to its autopilot (PX4 or ArduPilot), over any pymavlink connection.

:class:`AutopilotLink` finds the one autopilot it may fly (by system id and autopilot type, never
another vehicle or component on the same link), keeps what its HEARTBEATs and COMMAND_ACKs say
(armed, mode, a DO_SET_MODE that was accepted but not yet reflected), reads back the autopilot's
safety parameters (:mod:`flightstack.autopilot_checks`), feeds position, attitude and
odometry samples to the :class:`~flightstack.telemetry_monitor.TelemetryMonitor` (and the EKF origin
and accuracy messages to its :class:`~flightstack.frame.FormationFrame`), asks for the
telemetry rates it needs (and asks again when a stream falls below them), and sends our HEARTBEAT,
the attitude setpoints and the commands. Everything in and out is recorded in a .tlog. A broken
datagram or a message it cannot handle is counted and logged; it never takes the loop down.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from flightstack.attitude_setpoint import AttitudeSetpoint
from flightstack.autopilot_checks import PARAMS
from flightstack.offboard_supervisor import CMD_ARM, CMD_HOLD, CMD_OFFBOARD, CMD_TAKEOFF
from flightstack.telemetry_monitor import TelemetryMonitor
from ground.offboard_config import OffboardConfig
from mavlink_bridge import autopilot as ap
from mavlink_bridge import signing as sig
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger("offboard")
MAX_RX_PER_TICK = 200
INTERVAL_RECHECK_S = 5.0  # a stream below its rate is re-requested at most this often
COMPANION_HEARTBEAT_PERIOD_S = 1.0
PARAM_RETRY_S = 1.0  # a safety parameter not answered is asked for again this often
ORIGIN_RECHECK_S = 5.0  # [frame] source = "gps": GPS_GLOBAL_ORIGIN is asked for again this often once known
FRAME_MESSAGES = ("GPS_GLOBAL_ORIGIN", "ESTIMATOR_STATUS", "GPS_RAW_INT")
GCS_SYSID = 255  # until the autopilot is found: then we share its system id, as a companion computer does
LINK_COUNTS = ("commands", "acks_accepted", "acks_refused", "rx_messages", "rx_bad", "heartbeats",
               "interval_requests", "foreign_address", *sig.STATS)  # fmt: skip
LINK_ID_AUTOPILOT = 1  # the link id in our signatures on the autopilot link (MAVLink signing)

Event = Callable[[str, str], None]  # (level "info" | "warning" | "error", text)


class AutopilotLink:
    """One vehicle's link to its autopilot (module docstring)."""

    def __init__(
        self,
        vehicle_id: int,
        url: str,
        dialect: ap.Dialect,
        sysid: int,
        ocfg: OffboardConfig,
        tel: TelemetryMonitor,
        tlog_path: Path,
        event: Event,
        on_statustext: Callable[[int, str], None],
        on_release_ack: Callable[[bool, int], None],
        takeoff: bool = False,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.url = url
        self.dialect = dialect
        self.sysid = sysid  # the vehicle to fly, never another
        self.ocfg = ocfg
        self.tel = tel
        self.event = event
        self.on_statustext = on_statustext
        self.on_release_ack = on_release_ack
        self.takeoff = takeoff  # ArduCopter: arm in GUIDED, the one mode its NAV_TAKEOFF works in
        self.target: tuple[int, int] | None = None  # the autopilot's (system, component)
        self.armed = False
        self.custom_mode = 0
        self.mode_ack_offboard = False  # DO_SET_MODE(offboard) ACCEPTED, until a HEARTBEAT says otherwise
        self.mode_ack_until_s = -math.inf  # ... but a HEARTBEAT older than the switch may still be in flight
        self.fatal = ""  # set when the vehicle must not be flown from here (wrong autopilot)
        self.counts = dict.fromkeys(LINK_COUNTS, 0)
        self.acks: list[dict[str, object]] = []
        self.params: dict[str, float] = {}  # the autopilot's safety parameters read back (PARAMS)
        self._param_names = PARAMS[dialect.name]
        self._params_asked_s = -math.inf
        self._params_since_s: float | None = None  # when the autopilot was found: the read timeout runs from here
        self.home_ned_m: tuple[float, float, float] | None = None  # HOME_POSITION in the autopilot's local frame
        self.home_alt_amsl_m = math.nan  # HOME_POSITION's altitude (PX4's take-off altitude is AMSL)
        self.takeoff_accepted = False  # MAV_CMD_NAV_TAKEOFF was ACKed ACCEPTED
        self._home_asked_s = -math.inf
        self._origin_asked_s = -math.inf
        self._origin_seen_s = -math.inf
        self._other_systems: set[int] = set()
        self._last_mode_cmd = ""
        self._interval_checked_s = -math.inf
        self._hb_next_s = 0.0
        self._now_s = 0.0
        # signing (ArduPilot with a stored key): our packer signs; what arrives is checked by our Verifier,
        # not pymavlink's (mavlink_bridge.signing), so the connection's own parser holds no key
        signing = sig.link_signing(ocfg.autopilot_key_file, LINK_ID_AUTOPILOT)
        self._verifier = signing.verifier() if signing is not None else None
        self._signer: Any = None
        if signing is not None:
            self._signer = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=ocfg.component_id)
            signing.sign_outgoing(self._signer)
        os.environ["MAVLINK20"] = "1"  # ODOMETRY needs MAVLink 2; mavutil picks the dialect version from this
        mavutil.set_dialect("ardupilotmega")  # common plus ArduPilot's messages
        self.conn: Any = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=ocfg.component_id)
        # udpin (PX4's offboard port): pymavlink answers every address that ever sent a datagram, and takes
        # messages from any. Once the autopilot is found, only its address is heard and sent to: PX4 cannot
        # sign, and a forged LOCAL_POSITION_NED from elsewhere would otherwise be flown on
        self._udp_server = isinstance(self.conn, mavutil.mavudp) and bool(self.conn.udp_server)
        self.autopilot_addr: tuple[str, int] | None = None
        try:
            self.conn.mav.robust_parsing = True
            self._rx = self._new_parser()
            self.tlog = TlogWriter(tlog_path)
        except BaseException:
            self.conn.close()
            raise

    @property
    def offboard(self) -> bool:
        """The autopilot follows our setpoints (its HEARTBEAT says so, or it just ACKed the switch)."""
        return self.dialect.is_offboard(self.custom_mode) or self.mode_ack_offboard

    @property
    def mode_name(self) -> str:
        return self.dialect.mode_name(self.custom_mode)

    # --- in -----------------------------------------------------------------------------------------
    def drain(self, now_s: float) -> None:
        """Handle everything that has arrived (bounded per tick)."""
        self._now_s = now_s
        for m, addr in self._udp_messages() if self._udp_server else self._stream_messages():
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.counts["rx_bad"] += 1
                continue
            if self.autopilot_addr is not None and addr != self.autopilot_addr:
                self._foreign(addr)  # a datagram read before the autopilot was found, from elsewhere
                continue
            if self._verifier is not None and not self._verified(m):
                continue
            self.counts["rx_messages"] += 1
            self.tlog.write(self._stamp_us(), m.get_msgbuf())
            try:
                self._handle(kind, m, now_s, addr)
            except Exception:
                self.counts["rx_bad"] += 1
                log.exception("vehicle %d: cannot handle %s", self.vehicle_id, kind)

    def _stream_messages(self) -> Iterator[tuple[Any, tuple[str, int] | None]]:
        """What has arrived on a stream connection (TCP, serial, udpout), at most MAX_RX_PER_TICK messages."""
        for _ in range(MAX_RX_PER_TICK):
            try:
                m = self.conn.recv_match(blocking=False)
            except Exception as exc:  # a broken datagram must not take the loop down
                self.counts["rx_bad"] += 1
                log.warning("vehicle %d: bad MAVLink data: %s", self.vehicle_id, exc)
                continue
            if m is None:
                return
            yield m, None

    def _udp_messages(self) -> Iterator[tuple[Any, tuple[str, int] | None]]:
        """udpin: each datagram read here with the address it came from (pymavlink's own receive would not
        say which sender a message came from), at most MAX_RX_PER_TICK datagrams. A datagram from another
        address than the autopilot's is dropped unparsed, and each datagram is parsed whole: a partial
        frame left over is garbage and is discarded, so it cannot swallow the start of the next datagram
        (a truncated or length-lying frame from anyone corrupted the autopilot's next messages)."""
        for _ in range(MAX_RX_PER_TICK):
            try:
                data, raw_addr = self.conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.counts["rx_bad"] += 1
                log.debug("vehicle %d: receive error: %s", self.vehicle_id, exc)
                continue
            addr = (str(raw_addr[0]), int(raw_addr[1]))
            if self.autopilot_addr is not None and addr != self.autopilot_addr:
                self._foreign(addr)
                continue
            try:
                msgs = self._rx.parse_buffer(data) or []
            except Exception as exc:  # whatever arrives must not take the loop down
                self.counts["rx_bad"] += 1
                log.warning("vehicle %d: bad MAVLink data from %s: %s", self.vehicle_id, addr, exc)
                msgs = []
            if self._rx.buf_len() > 0 or not msgs:
                self._rx = self._new_parser()
            for m in msgs:
                yield m, addr

    def _new_parser(self) -> Any:
        parser = type(self.conn.mav)(None)  # the connection's dialect (ardupilotmega: common + ArduPilot's)
        parser.robust_parsing = True
        return parser

    def _foreign(self, addr: tuple[str, int]) -> None:
        self.counts["foreign_address"] += 1
        if self.counts["foreign_address"] == 1:
            log.warning("vehicle %d: ignoring MAVLink from %s on the autopilot link (the autopilot is at %s); "
                        "further ones only counted", self.vehicle_id, addr, self.autopilot_addr)  # fmt: skip

    def _verified(self, m: Any) -> bool:
        assert self._verifier is not None
        reason = self._verifier.check(m.get_msgbuf(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent())
        self.counts[f"signing_{reason}" if reason else "signing_accepted"] += 1
        if reason and self.counts[f"signing_{reason}"] == 1:
            log.warning("vehicle %d: refused %s from %d/%d on the autopilot link: %s (further ones only counted)",
                        self.vehicle_id, m.get_type(), m.get_srcSystem(), m.get_srcComponent(),
                        reason.replace("_", " "))  # fmt: skip
        return not reason

    def _handle(self, kind: str, m: Any, now_s: float, addr: tuple[str, int] | None = None) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(m, src, now_s, addr)
            return
        if src != self.target:
            return  # only the autopilot we fly: not another component or vehicle on the same link
        if kind == "LOCAL_POSITION_NED":
            self.tel.on_position(now_s, m.time_boot_ms * 1e-3, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
        elif kind == "ATTITUDE_QUATERNION":
            self.tel.on_attitude(now_s, (m.q1, m.q2, m.q3, m.q4), (m.rollspeed, m.pitchspeed, m.yawspeed))
        elif kind == "ODOMETRY":
            o = m
            self.tel.on_odometry(now_s, o.time_usec * 1e-6, o.frame_id, o.child_frame_id, (o.x, o.y, o.z),
                                 tuple(o.q), (o.vx, o.vy, o.vz), (o.rollspeed, o.pitchspeed, o.yawspeed))  # fmt: skip
        elif kind == "COMMAND_ACK":
            self._on_ack(m, now_s)
        elif kind == "HOME_POSITION":
            home = (float(m.x), float(m.y), float(m.z))
            if all(math.isfinite(c) for c in home):
                if self.home_ned_m is None:
                    log.info("vehicle %d: home at %.2f, %.2f, %.2f m (local NED)", self.vehicle_id, *home)
                self.home_ned_m = home
                self.home_alt_amsl_m = float(m.altitude) * 1e-3
                if self.tel.frame is not None:
                    self.tel.frame.on_home(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3, home)
        elif kind in FRAME_MESSAGES:
            self._on_frame_message(kind, m, now_s)
        elif kind == "PARAM_VALUE":
            name = str(m.param_id).split("\x00", 1)[0]
            if name in self._param_names:
                self.params[name] = self.dialect.param_value(float(m.param_value), int(m.param_type))
                log.info("vehicle %d: autopilot %s = %g", self.vehicle_id, name, self.params[name])
        elif kind == "STATUSTEXT":
            text = str(m.text).rstrip("\x00")
            log.info("vehicle %d autopilot: %s", self.vehicle_id, text)
            self.on_statustext(int(m.severity), text)

    def _on_frame_message(self, kind: str, m: Any, now_s: float) -> None:
        """GPS_GLOBAL_ORIGIN, ESTIMATOR_STATUS, GPS_RAW_INT: the EKF origin and the accuracy (flightstack.frame)."""
        frame = self.tel.frame
        if frame is None:
            return
        if kind == "GPS_GLOBAL_ORIGIN":
            if self._origin_seen_s == -math.inf:
                log.info("vehicle %d: EKF origin %.7f, %.7f, %.3f m (GPS_GLOBAL_ORIGIN)", self.vehicle_id,
                         m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)  # fmt: skip
            self._origin_seen_s = now_s
            frame.on_ekf_origin(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        elif kind == "ESTIMATOR_STATUS":
            frame.on_estimator_status(now_s, float(m.pos_horiz_accuracy), float(m.pos_vert_accuracy), int(m.flags))
        else:  # GPS_RAW_INT: h_acc, v_acc in mm (0: unknown)
            frame.on_gps_raw(now_s, int(m.fix_type), float(m.h_acc) * 1e-3, float(m.v_acc) * 1e-3)

    def _on_heartbeat(self, m: Any, src: tuple[int, int], now_s: float, addr: tuple[str, int] | None = None) -> None:
        if m.autopilot == M.MAV_AUTOPILOT_INVALID or m.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        if self.target is None:
            if src[0] != self.sysid:
                if src[0] not in self._other_systems:
                    self._other_systems.add(src[0])
                    log.warning("vehicle %d: ignoring autopilot system %d on %s (flying system %d)",
                                self.vehicle_id, src[0], self.url, self.sysid)  # fmt: skip
                return
            if m.autopilot != self.dialect.autopilot_id:
                self.fatal = f"system {src[0]} runs MAV_AUTOPILOT {m.autopilot}, not {self.dialect.name}"
                return
            self.target = src
            self.autopilot_addr = addr  # udpin: from here on only this address is heard and sent to
            self.conn.mav.srcSystem = src[0]  # a companion computer shares its vehicle's system id
            if self._signer is not None:
                self._signer.srcSystem = src[0]
            self.conn.target_system, self.conn.target_component = src
            where = f" at {addr[0]}:{addr[1]}" if addr else ""
            log.info("vehicle %d: %s autopilot %d/%d (%s)%s", self.vehicle_id, self.dialect.name, src[0], src[1],
                     self.dialect.mode_name(int(m.custom_mode)), where)  # fmt: skip
            self.request_intervals()
            self._params_since_s = now_s
        if src != self.target:
            return
        self.counts["heartbeats"] += 1
        armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = int(m.custom_mode)
        if mode != self.custom_mode or armed != self.armed:
            log.info("vehicle %d: %s, %s", self.vehicle_id, "armed" if armed else "disarmed",
                     self.dialect.mode_name(mode))  # fmt: skip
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
        if m.command == M.MAV_CMD_NAV_TAKEOFF and ok:
            self.takeoff_accepted = True
        if m.command == M.MAV_CMD_DO_GRIPPER:
            self.on_release_ack(ok, int(m.result))
        elif not ok:
            log.warning("vehicle %d: command %d refused (result %d)", self.vehicle_id, m.command, m.result)

    # --- out ----------------------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        packer = self.conn.mav if self._signer is None else self._signer
        try:
            if self._signer is not None:
                sig.advance(packer)
            buf = msg.pack(packer)
            packer.seq = (packer.seq + 1) % 256
            if self.autopilot_addr is not None:
                self.conn.port.sendto(buf, self.autopilot_addr)  # udpin: the autopilot only
            else:
                self.conn.write(buf)
            self.tlog.write(self._stamp_us(), buf)
        except OSError as exc:
            log.warning("vehicle %d: send failed: %s", self.vehicle_id, exc)

    def heartbeat(self, now_s: float) -> None:
        """Our own HEARTBEAT (an onboard controller), once a second."""
        if now_s < self._hb_next_s:
            return
        self._hb_next_s = now_s + COMPANION_HEARTBEAT_PERIOD_S
        self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                              M.MAV_STATE_ACTIVE, 3))  # fmt: skip

    def send_setpoint(self, sp: AttitudeSetpoint) -> bool:
        """SET_ATTITUDE_TARGET of ``sp``, stamped with the autopilot's boot time; False if refused (logged)."""
        assert self.target is not None
        t_boot_ms = int(self.tel.pos_boot_s * 1e3) if math.isfinite(self.tel.pos_boot_s) else 0
        try:
            msg = ap.set_attitude_target(t_boot_ms, *self.target, tuple(sp.q), sp.thrust)
        except ValueError as exc:
            log.error("vehicle %d: %s", self.vehicle_id, exc)
            return False
        self.send(msg)
        return True

    def send_command(self, cmd: str) -> None:
        """The supervisor's command: arm, switch to our mode, or hand back to the autopilot's hold."""
        assert self.target is not None
        if cmd == CMD_ARM:
            if self.takeoff and self.dialect.name == "ardupilot":  # processed in order: GUIDED, then the arming
                self.send(ap.command_long(*self.target, M.MAV_CMD_DO_SET_MODE, self.dialect.guided_params()))
                self._last_mode_cmd = "guided"
            msg = ap.command_long(*self.target, M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        elif cmd == CMD_TAKEOFF:
            if not math.isfinite(self.home_alt_amsl_m):
                log.warning("vehicle %d: no HOME_POSITION yet: take-off not sent", self.vehicle_id)
                return
            params = self.dialect.takeoff_params(self.home_alt_amsl_m, self.ocfg.takeoff_height_m)
            msg = ap.command_long(*self.target, M.MAV_CMD_NAV_TAKEOFF, params)
        else:
            params = self.dialect.offboard_params() if cmd == CMD_OFFBOARD else self.dialect.hold_params()
            msg = ap.command_long(*self.target, M.MAV_CMD_DO_SET_MODE, params)
            self._last_mode_cmd = cmd
            if cmd == CMD_HOLD:
                self.mode_ack_offboard = False
        log.info("vehicle %d: -> %s", self.vehicle_id, cmd)
        self.counts["commands"] += 1
        self.send(msg)

    def send_release(self) -> bool:
        """MAV_CMD_DO_GRIPPER release; False before the autopilot is found. Its ACK goes to ``on_release_ack``."""
        if self.target is None:
            return False
        log.info("vehicle %d: -> payload release (DO_GRIPPER)", self.vehicle_id)
        self.counts["commands"] += 1
        self.send(ap.gripper_release(*self.target))
        return True

    def read_params(self, now_s: float) -> str:
        """Ask for the safety parameters not read yet (again every ``PARAM_RETRY_S``); "pending", "read" or
        "timeout" (no answer for some of them within ``params_read_timeout_s`` of finding the autopilot)."""
        missing = [n for n in self._param_names if n not in self.params]
        if not missing:
            return "read"
        if self.target is None or self._params_since_s is None:
            return "pending"
        if now_s - self._params_since_s > self.ocfg.params_read_timeout_s:
            return "timeout"
        if now_s - self._params_asked_s >= PARAM_RETRY_S:
            self._params_asked_s = now_s
            for name in missing:
                self.send(ap.param_request_read(*self.target, name))
        return "pending"

    def request_home(self, now_s: float) -> None:
        """Ask for HOME_POSITION (MAV_CMD_REQUEST_MESSAGE) until it has come, every ``PARAM_RETRY_S``."""
        if self.target is None or self.home_ned_m is not None or now_s - self._home_asked_s < PARAM_RETRY_S:
            return
        self._home_asked_s = now_s
        msg_id = float(M.MAVLINK_MSG_ID_HOME_POSITION)
        self.send(ap.command_long(*self.target, M.MAV_CMD_REQUEST_MESSAGE, (msg_id,)))

    def request_frame(self, now_s: float) -> None:
        """[frame] source = "gps": ask for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE) every ``PARAM_RETRY_S``
        until it has come, then every ``ORIGIN_RECHECK_S`` (an origin that moves is an estimator reset)."""
        if self.target is None or self.tel.frame is None or self.ocfg.frame.source != "gps":
            return
        period = PARAM_RETRY_S if self._origin_seen_s == -math.inf else ORIGIN_RECHECK_S
        if now_s - self._origin_asked_s < period:
            return
        self._origin_asked_s = now_s
        msg_id = float(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        self.send(ap.command_long(*self.target, M.MAV_CMD_REQUEST_MESSAGE, (msg_id,)))

    def missing_params(self) -> list[str]:
        return [n for n in self._param_names if n not in self.params]

    def request_intervals(self) -> None:
        assert self.target is not None
        if self.dialect.heartbeat_rate_settable:
            # HEARTBEAT faster than its stock 1 Hz: it carries armed and mode, so a disarm or a failsafe's mode
            # change ends our control within 1 / autopilot_heartbeat_hz (PX4 refuses the interval: 1 Hz there)
            heartbeat_us = 1e6 / self.ocfg.autopilot_heartbeat_hz
            self.send(ap.command_long(*self.target, M.MAV_CMD_SET_MESSAGE_INTERVAL, (0.0, heartbeat_us)))
            self.counts["interval_requests"] += 1
        for name, hz in self.ocfg.stream_rates_hz:
            msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}")
            self.send(ap.command_long(*self.target, M.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz)))
            self.counts["interval_requests"] += 1
        if self.ocfg.frame.source == "gps":  # the accuracy the frame gate rests on (flightstack.frame)
            interval_us = 1e6 / self.ocfg.frame.accuracy_stream_hz
            for msg_id in (M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT):
                self.send(ap.command_long(*self.target, M.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us)))
                self.counts["interval_requests"] += 1

    def check_rates(self, now_s: float) -> None:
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
            self.event("warning", "low telemetry rate: " + ", ".join(low))
            self.request_intervals()

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass
        self.tlog.close()

    def _stamp_us(self) -> int:
        return int(time.time() * 1e6)  # a real link: wall time, as MAVProxy records
