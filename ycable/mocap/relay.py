"""The mocap relay: each PX4 SIH instance's ground truth back to it as external-vision ODOMETRY.

Per instance N the relay owns UDP 127.0.0.1:19410+N, where PX4's SIH link (``mavlink start -u
19450+N -m custom -o 19410+N``, ROMFS px4-rc.mavlink) sends HIL_STATE_QUATERNION, and answers from
that same socket. Why this link and not the offboard (14580+N) or GCS (18570+N) link: a PX4 UDP link
takes the *first* address that sends to it as its partner for good (mavlink_receiver.cpp: the source
address is set once, when not yet initialised) and sends all its telemetry there. A relay that sent
first on 14580+N would take the offboard controller's telemetry; on 18570+N the ground station's.
On the SIH link the relay *is* the partner PX4 already sends to (127.0.0.1:19410+N), so nothing
changes for anyone. PX4 parses ODOMETRY on any link (the mode only picks what it streams). The SIH
link forwards (``-x``): PX4 passes the ODOMETRY on to its other forwarding links (offboard, GCS),
from system N+1 component 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY); the offboard controller takes
only the autopilot's own component.

The truth rate is raised with MAV_CMD_SET_MESSAGE_INTERVAL on that link (stock 25 Hz), asked again
until acknowledged and whenever the measured rate falls below ``min_rate_fraction`` of it (a PX4
restart resets it). Bad truth (non-finite, no attitude) and stale truth (older than
``stale_timeout_s`` when due) is dropped and logged, never forwarded.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import select
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ground.mocap_config import MocapConfig
from mavlink_bridge.vision_odometry import odometry_fields
from ycable.mocap.imperfections import MocapChannel, Timed
from ycable.mocap.lab_frame import BadTruth, Truth, lab_sample

log = logging.getLogger("ycable.mocap")

SIH_REMOTE_PORT_BASE = 19410  # PX4 instance N's SIH link sends to 19410+N (from 19450+N)
MOCAP_COMPID = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, on the vehicle's system id
MSG_ID_HIL_STATE_QUATERNION = 115
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
ORIGIN_TOLERANCE_E7 = 1  # GPS_GLOBAL_ORIGIN within this many 1e-7 deg of the lab origin: set
REQUEST_RETRY_S = 1.0  # an unanswered SET_MESSAGE_INTERVAL is sent again after this long
RATE_WINDOW_S = 2.0  # the truth rate is judged over this window
REPORT_S = 10.0  # a rate line per instance in the log this often
LOG_EVERY_S = 1.0  # at most one log line per kind of drop per instance and second
POLL_S = 0.02  # the select timeout when nothing is due
RECORD_COLUMNS = ("arrived_s", "sent_s", "instance", "lat_e7", "lon_e7", "alt_mm", "truth_n_m", "truth_e_m",
                  "truth_d_m", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "vx_m_s", "vy_m_s", "vz_m_s")  # fmt: skip


@dataclass
class LinkStats:
    truth: int = 0
    sent: int = 0
    bad: int = 0
    stale: int = 0
    decimated: int = 0
    first_s: float = math.nan
    last_s: float = math.nan
    window: list[float] = field(default_factory=list)  # arrival times within RATE_WINDOW_S

    def rate_hz(self, now_s: float) -> float:
        self.window = [t for t in self.window if now_s - t <= RATE_WINDOW_S]
        return len(self.window) / RATE_WINDOW_S


class RelayLink:
    """One PX4 instance: its SIH link's socket, its mocap channel, its counters."""

    def __init__(self, instance: int, cfg: MocapConfig, host: str = "127.0.0.1") -> None:
        from pymavlink import mavutil  # here: the dialect is chosen (MAVLink 2) before the first import

        self.instance = instance
        self.sysid = instance + 1
        self.cfg = cfg
        self.port = SIH_REMOTE_PORT_BASE + instance
        self.conn = mavutil.mavlink_connection(
            f"udpin:{host}:{self.port}", source_system=self.sysid, source_component=MOCAP_COMPID
        )
        self.conn.mav.robust_parsing = True
        self.channel = MocapChannel(cfg.imperfections, instance)
        self.stats = LinkStats()
        self.peer_seen = False
        self.rate_acked = False
        self.next_request_s = 0.0
        self.rate_check_s = math.inf
        # altitude 0, not the lab's AMSL altitude: PX4 v1.16's EKF2 starts vision height with its altitude
        # state = -z (EV) whatever the origin altitude, so an origin altitude A set before that start shifts
        # LOCAL_POSITION_NED z by +A (measured: z = +489.4 m on the ground). With 0, z is the vision z in
        # either order; GLOBAL_POSITION_INT's altitude is then the height above the lab origin, not AMSL.
        self.origin_e7 = (round(cfg.origin.lat_deg * 1e7), round(cfg.origin.lon_deg * 1e7), 0)
        self.origin_set = not cfg.set_global_origin
        self.next_origin_s = 0.0
        self.last_log: dict[str, float] = {}
        self.truth_stale_logged = False

    def fileno(self) -> int:
        return self.conn.port.fileno()

    def close(self) -> None:
        self.conn.close()

    def _log_limited(self, kind: str, now_s: float, msg: str, *args: object) -> None:
        if now_s - self.last_log.get(kind, -math.inf) >= LOG_EVERY_S:
            self.last_log[kind] = now_s
            log.warning("instance %d: " + msg, self.instance, *args)

    def request_rate(self, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL of HIL_STATE_QUATERNION on this link (PX4 answers with COMMAND_ACK)."""
        interval_us = 1e6 / self.cfg.truth_rate_hz
        self.conn.mav.command_long_send(self.sysid, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        MSG_ID_HIL_STATE_QUATERNION, interval_us, 0, 0, 0, 0, 0)  # fmt: skip
        self.next_request_s = now_s + REQUEST_RETRY_S

    def send_origin(self, now_s: float) -> None:
        """SET_GPS_GLOBAL_ORIGIN = the lab origin; PX4 answers with GPS_GLOBAL_ORIGIN on this link."""
        lat, lon, alt = self.origin_e7
        self.conn.mav.set_gps_global_origin_send(self.sysid, lat, lon, alt, int(now_s * 1e6))
        self.next_origin_s = now_s + REQUEST_RETRY_S

    def receive(self, now_s: float, record: Any | None) -> None:
        """Everything waiting on the socket: truth samples, acknowledgements."""
        while (m := self.conn.recv_msg()) is not None:
            kind = m.get_type()
            if kind == "BAD_DATA" or m.get_srcSystem() != self.sysid:
                continue
            if not self.peer_seen:
                self.peer_seen = True
                log.info("instance %d: PX4 SIH link on UDP %d, asking %g Hz truth", self.instance, self.port,
                         self.cfg.truth_rate_hz)  # fmt: skip
                self.request_rate(now_s)
            if kind == "COMMAND_ACK" and m.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                if m.result == MAV_RESULT_ACCEPTED:
                    if not self.rate_acked:
                        log.info("instance %d: truth rate %g Hz accepted", self.instance, self.cfg.truth_rate_hz)
                    self.rate_acked = True
                    self.rate_check_s = now_s + RATE_WINDOW_S
                else:
                    self._log_limited("nack", now_s, "SET_MESSAGE_INTERVAL refused (result %d)", m.result)
            elif kind == "HIL_STATE_QUATERNION":
                self._on_truth(m, now_s, record)
            elif kind == "GPS_GLOBAL_ORIGIN" and not self.origin_set:
                lat, lon, _alt = self.origin_e7
                if abs(m.latitude - lat) <= ORIGIN_TOLERANCE_E7 and abs(m.longitude - lon) <= ORIGIN_TOLERANCE_E7:
                    self.origin_set = True
                    log.info("instance %d: EKF global origin = the lab origin", self.instance)

    def _on_truth(self, m: Any, now_s: float, record: Any | None) -> None:
        self.stats.truth += 1
        self.stats.window.append(now_s)
        if math.isnan(self.stats.first_s):
            self.stats.first_s = now_s
        self.stats.last_s = now_s
        if self.truth_stale_logged:
            log.info("instance %d: truth resumed", self.instance)
            self.truth_stale_logged = False
        try:
            raw = Truth.from_message(m)
            sample = lab_sample(raw, self.cfg.origin)
        except (BadTruth, ValueError, TypeError) as exc:
            self.stats.bad += 1
            self._log_limited("bad", now_s, "truth dropped: %s", exc)
            return
        if not self.channel.push(sample, now_s, tag=(raw, sample)):
            self.stats.decimated += 1

    def send_due(self, now_s: float, record: Any | None) -> None:
        for item in self.channel.pop_due(now_s):
            self._send(item, now_s, record)

    def _send(self, item: Timed, now_s: float, record: Any | None) -> None:
        age_s = now_s - item.arrived_s
        if age_s > self.cfg.stale_timeout_s:
            self.stats.stale += 1
            self._log_limited("stale", now_s, "truth %.0f ms old at send: dropped", age_s * 1e3)
            return
        try:
            fields = odometry_fields(item.sample, int(item.arrived_s * 1e6), self.cfg)
        except ValueError as exc:
            self.stats.bad += 1
            self._log_limited("bad", now_s, "sample dropped: %s", exc)
            return
        self.conn.mav.odometry_send(**fields)
        self.stats.sent += 1
        if record is not None:
            raw, exact = item.tag
            s = item.sample
            record.writerow([f"{item.arrived_s:.6f}", f"{now_s:.6f}", self.instance, raw.lat_e7, raw.lon_e7, raw.alt_mm,
                             *(f"{v:.5f}" for v in exact.pos_ned_m), *(f"{v:.5f}" for v in s.pos_ned_m),
                             *(f"{v:.6f}" for v in s.q_wxyz), *(f"{v:.3f}" for v in s.vel_ned_m_s)])  # fmt: skip

    def housekeeping(self, now_s: float) -> None:
        """Re-ask the rate until acknowledged or when it has fallen; note a silent truth stream."""
        if self.peer_seen and not self.rate_acked and now_s >= self.next_request_s:
            self.request_rate(now_s)
        if self.peer_seen and self.stats.sent and not self.origin_set and now_s >= self.next_origin_s:
            self.send_origin(now_s)  # once vision flows: EKF2 takes the origin best with a local position
        if self.rate_acked and now_s >= self.rate_check_s:
            self.rate_check_s = now_s + RATE_WINDOW_S
            rate = self.stats.rate_hz(now_s)
            if rate < self.cfg.min_rate_fraction * self.cfg.truth_rate_hz:
                log.warning("instance %d: truth at %.1f Hz, asking %g Hz again", self.instance, rate,
                            self.cfg.truth_rate_hz)  # fmt: skip
                self.request_rate(now_s)
        if self.stats.truth and not self.truth_stale_logged and now_s - self.stats.last_s > self.cfg.stale_timeout_s:
            self.truth_stale_logged = True
            log.warning("instance %d: no truth for %.0f ms: nothing is sent", self.instance,
                        (now_s - self.stats.last_s) * 1e3)  # fmt: skip

    def summary(self) -> str:
        s = self.stats
        span = s.last_s - s.first_s if s.truth > 1 else math.nan
        hz = (s.truth - 1) / span if span and span > 0 else math.nan
        return (f"instance {self.instance}: truth {s.truth} ({hz:.1f} Hz), sent {s.sent}, dropped bad {s.bad}, "
                f"stale {s.stale}, decimated {s.decimated}")  # fmt: skip


def run_relay(
    cfg: MocapConfig,
    instances: list[int],
    *,
    duration_s: float | None = None,
    record_path: Path | None = None,
    host: str = "127.0.0.1",
) -> list[str]:
    """Relay until ``duration_s`` has passed (None: until interrupted); returns one summary per instance."""
    if "MAVLINK20" not in os.environ:
        os.environ["MAVLINK20"] = "1"  # ODOMETRY is MAVLink 2 only; mavutil reads this when it loads a dialect
    links: list[RelayLink] = []
    record_file: TextIO | None = None
    record = None
    try:
        for i in instances:
            links.append(RelayLink(i, cfg, host))
        if record_path is not None:
            record_file = record_path.open("w", newline="")
            record = csv.writer(record_file)
            record.writerow(RECORD_COLUMNS)
        o = cfg.origin
        log.info("lab origin %.9f, %.9f, %.3f m; instances %s; UDP %s", o.lat_deg, o.lon_deg, o.alt_m,
                 instances, [link.port for link in links])  # fmt: skip
        t_end = time.monotonic() + duration_s if duration_s is not None else math.inf
        next_report = time.monotonic() + REPORT_S
        while (now := time.monotonic()) < t_end:
            dues = [d for link in links if (d := link.channel.next_due_s()) is not None]
            timeout = max(0.0, min([POLL_S, *(d - now for d in dues)]))
            ready, _, _ = select.select(links, [], [], timeout)
            now = time.monotonic()
            for link in ready:
                link.receive(now, record)
            for link in links:
                link.send_due(now, record)
                link.housekeeping(now)
            if now >= next_report:
                next_report = now + REPORT_S
                for link in links:
                    log.info("%s; last %gs %.1f Hz", link.summary(), RATE_WINDOW_S, link.stats.rate_hz(now))
    finally:
        summaries = [link.summary() for link in links]
        for line in summaries:
            log.info("summary: %s", line)
        for link in links:
            link.close()
        if record_file is not None:
            record_file.close()
    return summaries
