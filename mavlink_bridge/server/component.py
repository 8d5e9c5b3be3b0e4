"""A MAVLink server component: the part every vehicle-side MAVLink link has in common, written once.

After MAVSDK's ``server_component`` (``mavlink_message_handler``, ``mavlink_command_receiver``,
``mavlink_request_message_handler``): one :class:`ServerComponent` owns a UDP endpoint
(:mod:`~mavlink_bridge.server.endpoint`), its message-interval streams
(:mod:`~mavlink_bridge.server.streams`) and its command dispatch
(:mod:`~mavlink_bridge.server.commands`), and answers on its own:

* HEARTBEAT (a stream, 1 Hz by default): ``mav_type``, ``autopilot``, base_mode CUSTOM_MODE_ENABLED
  (+ SAFETY_ARMED when ``armed``), ``custom_mode``, system_status ACTIVE when armed, else STANDBY;
* MAV_CMD_SET_MESSAGE_INTERVAL (511) and MAV_CMD_GET_MESSAGE_INTERVAL (510, MESSAGE_INTERVAL back);
* MAV_CMD_REQUEST_MESSAGE (512) of any message with a producer (AUTOPILOT_VERSION, PROTOCOL_VERSION,
  HEARTBEAT and each stream's message, plus what the owner adds), MESSAGE_INTERVAL as 510 does;
  DENIED for a message it cannot produce (as PX4), TEMPORARILY_REJECTED when the producer has
  nothing yet (e.g. a position before the first measurement);
* MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520) and MAV_CMD_REQUEST_PROTOCOL_VERSION (519);
* STATUSTEXT out, split into 50-character chunks with an id when longer (MAVLink's chunking).

The owner (a flight stack's GCS link, a simulated autopilot) adds message handlers
(``handlers[type]``), commands (``commands.on``), producers (``producers[id]``) and a ``fallback``
for the commands it forwards, and calls ``receive(t_s)`` / ``send_due(t_s)`` (or ``service``) once
per tick of its own clock. No thread, no clock of its own, no blocking call. Messages for another
system or component are ignored (counted ``not_for_us``); a handler that raises is counted and
logged, and the link goes on.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Self

from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.protocol_version import MSG_PROTOCOL_VERSION, protocol_version
from mavlink_bridge.server.commands import COMMAND_STATS, CommandServer, as_int
from mavlink_bridge.server.endpoint import LINK_STATS, Address, Peers, UdpEndpoint
from mavlink_bridge.server.streams import StreamScheduler
from mavlink_bridge.signing import LinkSigning
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger("mavlink_bridge")

MAVLINK_VERSION_FIELD = 3  # HEARTBEAT.mavlink_version
HEARTBEAT_HZ = 1.0
STATUSTEXT_LEN = 50
MAX_RX_PER_SERVICE = 64  # bounded work per tick: a flood cannot stall the control loop
MAX_MSG_ID = 0xFFFFFF  # MAVLink 2 message ids are 24 bit
UINT16_MAX = 0xFFFF
UINT32_MAX = 0xFFFFFFFF
MS_PER_S = 1e3
HASH_LEN = 8
SEVERITY_MIN, SEVERITY_MAX = mavlink.MAV_SEVERITY_EMERGENCY, mavlink.MAV_SEVERITY_DEBUG
COMPONENT_STATS = ("not_for_us", "ignored_messages", "statustexts", "heartbeats")

MessageHandler = Callable[[mavlink.MAVLink_message, Address], None]
Producer = Callable[[], list[mavlink.MAVLink_message]]


class ServerComponent:
    """One MAVLink server component on one UDP endpoint (module docstring)."""

    def __init__(
        self,
        sysid: int,
        compid: int,
        bind: Address,
        peers: Peers,
        *,
        autopilot: int,
        capabilities: int,
        streams_hz: dict[str, float],
        rates_hz: dict[str, float] | None = None,
        flight_sw_version: int = 0,
        extra_stats: tuple[str, ...] = (),
        interval_refused: int = mavlink.MAV_RESULT_DENIED,
        tlog: TlogWriter | None = None,
        tlog_epoch_us: int = 0,
        name: str = "MAVLink link",
        signing: LinkSigning | None = None,
    ) -> None:
        """``streams_hz``: the streams (message name -> default rate) besides HEARTBEAT; ``rates_hz``
        overrides defaults; ``interval_refused``: the result of a SET_MESSAGE_INTERVAL it cannot do."""
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255 (ground stations ignore 0), got {sysid}")
        if not 1 <= compid <= 255:
            raise ValueError(f"compid must be 1..255, got {compid}")
        self.sysid = sysid
        self.compid = compid
        self.name = name
        self.autopilot = autopilot
        self.capabilities = capabilities
        self.flight_sw_version = flight_sw_version
        self.interval_refused = interval_refused
        self.armed = False
        self.custom_mode = 0
        self.now_s = 0.0
        self.stats: dict[str, int] = dict.fromkeys(LINK_STATS + COMMAND_STATS + COMPONENT_STATS + extra_stats, 0)
        self.streams = StreamScheduler({"HEARTBEAT": HEARTBEAT_HZ, **streams_hz}, rates_hz)
        self.commands = CommandServer(self.stats, name)
        self.producers: dict[int, Producer] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda: [self.heartbeat()],
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda: [self.autopilot_version()],
            MSG_PROTOCOL_VERSION: lambda: [protocol_version()],
        }
        self.handlers: dict[str, MessageHandler] = {
            "HEARTBEAT": lambda m, a: None,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
        }
        self.commands.on(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, self._cmd_set_interval)
        self.commands.on(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, self._cmd_get_interval)
        self.commands.on(mavlink.MAV_CMD_REQUEST_MESSAGE, self._cmd_request_message)
        self.commands.on(mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION,
                         lambda p, a: self.reply_message(MSG_PROTOCOL_VERSION, a))  # fmt: skip
        self.commands.on(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                         lambda p, a: self.reply_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, a))  # fmt: skip
        self._statustext_id = 0
        self.endpoint = UdpEndpoint(sysid, compid, bind, peers, self.stats, tlog=tlog, tlog_epoch_us=tlog_epoch_us,
                                    name=name, signing=signing)  # fmt: skip

    # --- the tick -------------------------------------------------------------------------------
    @property
    def address(self) -> Address:
        return self.endpoint.address

    def set_time(self, t_s: float) -> bool:
        """Advance the link's clock; a non-finite time is refused (logged) and changes nothing."""
        if not math.isfinite(t_s):
            log.error("%s: non-finite time %r ignored", self.name, t_s)
            return False
        self.now_s = self.endpoint.now_s = float(t_s)
        return True

    def receive(self) -> None:
        """Drain and answer what has arrived (bounded), then forget silent ground stations."""
        for m, addr in self.endpoint.receive(MAX_RX_PER_SERVICE):
            kind = m.get_type()
            handler = self.handlers.get(kind)
            if handler is None:
                self.stats["ignored_messages"] += 1
                continue
            try:
                handler(m, addr)
            except Exception:
                self.stats["handler_errors"] += 1
                log.exception("%s: error handling %s from %s", self.name, kind, addr)
        self.endpoint.expire()

    def send_due(self) -> None:
        """Broadcast every stream due at the link's clock."""
        for msg_id in self.streams.due(self.now_s):
            if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self.stats["heartbeats"] += 1
            for msg in self.produce(msg_id):
                self.endpoint.broadcast(msg)

    def service(self, t_s: float) -> None:
        """One tick at ``t_s``: ``receive`` then ``send_due``."""
        if self.set_time(t_s):
            self.receive()
            self.send_due()

    def close(self) -> None:
        self.endpoint.close()

    # --- helpers for the owner ------------------------------------------------------------------
    def for_us(self, target_system: int, target_component: int | None) -> bool:
        """Addressed to this component (0 = broadcast)? Counts ``not_for_us`` when not."""
        ok = target_system in (0, self.sysid) and (target_component is None or target_component in (0, self.compid))
        if not ok:
            self.stats["not_for_us"] += 1
        return ok

    def send(self, msg: mavlink.MAVLink_message, addr: Address) -> None:
        self.endpoint.send(msg, addr)

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        self.endpoint.broadcast(msg)

    def produce(self, msg_id: int) -> list[mavlink.MAVLink_message]:
        """The messages of ``msg_id``'s producer now; [] if it has none yet or fails (counted)."""
        try:
            return self.producers[msg_id]()
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("%s: cannot build message %d", self.name, msg_id)
            return []

    def reply_message(self, msg_id: int, addr: Address) -> int:
        """REQUEST_MESSAGE's answer: the message to ``addr``, and the MAV_RESULT."""
        if msg_id not in self.producers:
            return mavlink.MAV_RESULT_DENIED
        msgs = self.produce(msg_id)
        if not msgs:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        for msg in msgs:
            self.send(msg, addr)
        return mavlink.MAV_RESULT_ACCEPTED

    def time_boot_ms(self, t_s: float | None = None) -> int:
        """time_boot_ms of a message: the link's clock (or the time of a measurement)."""
        t = self.now_s if t_s is None else t_s
        return int(max(0.0, t) * MS_PER_S) & UINT32_MAX

    def statustext(self, severity: int, text: str) -> None:
        """An event for every ground station (split into 50-character chunks when longer)."""
        try:
            sev = int(severity)
        except (TypeError, ValueError):
            sev = mavlink.MAV_SEVERITY_WARNING
        sev = max(SEVERITY_MIN, min(SEVERITY_MAX, sev))
        data = str(text).encode("ascii", errors="replace") or b" "
        chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        msg_id = 0
        if len(chunks) > 1:  # chunked texts carry a non-zero id and their chunk sequence
            self._statustext_id = self._statustext_id % UINT16_MAX + 1
            msg_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self.broadcast(mavlink.MAVLink_statustext_message(sev, chunk, msg_id, seq))
        if len(chunks) > 1 and len(chunks[-1]) == STATUSTEXT_LEN:  # an empty chunk ends an exact fit
            self.broadcast(mavlink.MAVLink_statustext_message(sev, b"", msg_id, len(chunks)))
        self.stats["statustexts"] += 1
        log.log(logging.WARNING if sev <= mavlink.MAV_SEVERITY_WARNING else logging.INFO, "STATUSTEXT %s", text)

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        mode = int(self.custom_mode) & UINT32_MAX
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self.autopilot, base, mode, status, MAVLINK_VERSION_FIELD
        )

    def autopilot_version(self) -> mavlink.MAVLink_autopilot_version_message:
        zero = [0] * HASH_LEN
        return mavlink.MAVLink_autopilot_version_message(
            self.capabilities, self.flight_sw_version, 0, 0, 0, zero, zero, zero, 0, 0, self.sysid
        )

    # --- commands it answers itself -------------------------------------------------------------
    def _on_command(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if self.for_us(m.target_system, m.target_component):
            self.send(self.commands.dispatch(m, addr), addr)

    def _cmd_set_interval(self, params: list[float], addr: Address) -> int:
        msg_id = as_int(params[0], 0, MAX_MSG_ID)
        if msg_id is None or not self.streams.set_interval(msg_id, params[1], self.now_s):
            return self.interval_refused
        log.info("%s: message %d every %d us", self.name, msg_id, self.streams.interval_us(msg_id))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, params: list[float], addr: Address) -> int:
        msg_id = as_int(params[0], 0, MAX_MSG_ID)
        if msg_id is None:
            return mavlink.MAV_RESULT_DENIED
        self.send(mavlink.MAVLink_message_interval_message(msg_id, self.streams.interval_us(msg_id)), addr)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, params: list[float], addr: Address) -> int:
        msg_id = as_int(params[0], 0, MAX_MSG_ID)
        if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:  # param2 names the message whose interval is asked
            return self._cmd_get_interval(params[1:], addr)
        if msg_id is None:
            return mavlink.MAV_RESULT_DENIED
        return self.reply_message(msg_id, addr)


class ServerOwner:
    """What a link built on a :class:`ServerComponent` shows of it (its address, identity, arming and
    mode), and its closing; the GCS link and the simulated vehicles share this."""

    server: ServerComponent

    @property
    def address(self) -> Address:
        """The (host, port) the link listens on."""
        return self.server.address

    @property
    def sysid(self) -> int:
        return self.server.sysid

    @property
    def armed(self) -> bool:
        return self.server.armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self.server.armed = bool(value)

    @property
    def custom_mode(self) -> int:
        return self.server.custom_mode

    def statustext(self, severity: int, text: str) -> None:
        """Send an event to every ground station (split into 50-character chunks when longer)."""
        self.server.statustext(severity, text)

    def close(self) -> None:
        self.server.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
