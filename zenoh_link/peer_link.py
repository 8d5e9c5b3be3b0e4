"""The :class:`~flightstack.peer.PeerLink` between the two flight stacks over a real Zenoh session.

Key expressions (``<formation>`` is one key chunk, e.g. ``"ycable"``; ``<vid>`` is 1 or 2)::

    ycable/<formation>/<vid>/state   PeerPacket of vehicle <vid>, encoded by zenoh_link.codec
    ycable/<formation>/<vid>/alive   liveliness token of vehicle <vid>'s link

Vehicle ``vid`` publishes on its own ``state`` key and declares its own ``alive`` token; it subscribes
to the state key and the liveliness of its peer ``3 - vid``.

Delivery rule, identical to :class:`~flightstack.peer.InProcessPeerBus`: at position tick k a vehicle
asks ``receive(k - 1)`` and gets exactly the peer's packet of tick k-1, or None. The link keeps the
peer's last :data:`RING_SIZE` accepted packets by seq. Every received sample is decoded and checked;
a bad one is counted (``rejected_<reason>``, ``wrong_sender``, ``out_of_order``) and never returned.
Lockstep (SITL) callers wait for the packet (``receive(seq)``, up to ``receive_timeout_s``); a
real-time caller passes ``wait=False``. A peer known to be lost (its liveliness token was deleted)
is not waited for.

Start-up order does not matter: when the peer's token appears the link re-puts its last packet
(e.g. a tick -1 packet put before the peer was connected, which zenoh does not keep); if the peer had
it already it drops the copy as ``out_of_order``. When the peer is lost the accepted-seq history is
reset, so a restarted peer's packets (from seq -1 again) are accepted.

Liveliness: a closed session or a killed process closes the TCP link, so the peer's token is deleted
within milliseconds. A frozen process keeps its socket open and is only seen lost after its lease
(``lease_ms``; zenoh's default is 10 s, and the lease the lost side announces is the one that counts).

Configuration: ``mode="peer"`` with explicit listen/connect endpoints and multicast scouting off needs
no router (vehicle 2 connects to vehicle 1, see :func:`peer_endpoints`); ``mode="client"`` connects
to a ``zenohd`` router given in ``connect``. Samples go express (no batching) at REAL_TIME priority.
A full tx queue drops the sample (``block_when_congested=False``, for real-time loops) or blocks the
sender (lockstep: lossless).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from ground.peer_packet import PeerPacket
from ground.runconfig import RunConfigs
from zenoh_link.certs import member_name
from zenoh_link.codec import REASONS, PacketError, decode, encode
from zenoh_link.security import session_settings

log = logging.getLogger(__name__)

RING_SIZE = 4  # accepted packets of the peer kept, by seq
_BAD_CHUNK_CHARS = set("/*$?# ")

_COUNTERS = (
    "published",
    "received",
    "accepted",
    *(f"rejected_{r}" for r in REASONS),
    "wrong_sender",
    "out_of_order",
    "timeouts",
    "missed",
    "peer_lost_events",
    "peer_returns",
    "republished",
    "callback_errors",
)


def _check_formation(formation: str) -> None:
    if not formation or _BAD_CHUNK_CHARS & set(formation):
        raise ValueError(f"formation must be one non-empty key chunk without {sorted(_BAD_CHUNK_CHARS)}: {formation!r}")


def key_state(formation: str, vid: int) -> str:
    """Key expression vehicle ``vid`` publishes its packets on."""
    _check_formation(formation)
    return f"ycable/{formation}/{vid}/state"


def key_alive(formation: str, vid: int) -> str:
    """Key expression of vehicle ``vid``'s liveliness token."""
    _check_formation(formation)
    return f"ycable/{formation}/{vid}/alive"


@dataclass
class ZenohConfig:
    """How one vehicle's link joins the Zenoh network; :meth:`to_zenoh` builds the session config."""

    formation: str = "ycable"
    mode: str = "peer"  # "peer" (no router, explicit endpoints) or "client" (via a zenohd router)
    listen: list[str] = field(default_factory=list)  # e.g. ["tcp/127.0.0.1:7450"]
    connect: list[str] = field(default_factory=list)  # peer's or router's endpoints
    receive_timeout_s: float = 2.0  # lockstep wait for the peer's packet
    multicast_scouting: bool = False  # off: only the explicit endpoints are used
    connect_retry_ms: int = 100  # first retry period while the connect endpoint is not up (doubles to 1 s)
    lease_ms: int | None = None  # announced lease: a frozen process is declared lost after it (zenoh: 10 s)
    block_when_congested: bool = True  # lossless (lockstep); False: a full tx queue drops the sample (real time)
    extra: dict[str, Any] = field(default_factory=dict)  # further config keys, e.g. TLS, auth (JSON values)

    def __post_init__(self) -> None:
        _check_formation(self.formation)
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode must be 'peer' or 'client', not {self.mode!r}")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ValueError("client mode needs the router's endpoint in connect")
        if self.receive_timeout_s < 0:
            raise ValueError("receive_timeout_s must be >= 0")

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh session config: the mode switch, endpoints, scouting, retry, lease and extras."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        if self.mode == "peer" or self.listen:
            c.insert_json5("listen/endpoints", json.dumps(self.listen))
        c.insert_json5("connect/endpoints", json.dumps(self.connect))
        retry = {"period_init_ms": self.connect_retry_ms, "period_max_ms": 1000, "period_increase_factor": 2}
        c.insert_json5("connect/retry", json.dumps(retry))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.lease_ms is not None:
            c.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        for key, value in self.extra.items():
            c.insert_json5(key, json.dumps(value))
        return c


def _endpoint(host: str, port: int, scheme: str = "tcp") -> str:
    return f"{scheme}/[{host}]:{port}" if ":" in host else f"{scheme}/{host}:{port}"


def peer_endpoints(
    base_port: int, host: str = "127.0.0.1", formation: str = "ycable", tls_dir: Path | None = None, **kwargs: Any
) -> tuple[ZenohConfig, ZenohConfig]:
    """Peer-mode configs of vehicles 1 and 2: 1 listens on base_port, 2 on base_port+1 and connects to 1.

    ``tls_dir``: the formation's certificates (``ycable certs``): mutual TLS and access control
    (:mod:`zenoh_link.security`); None: plain TCP."""
    scheme = "tcp" if tls_dir is None else "tls"
    ep1, ep2 = _endpoint(host, base_port, scheme), _endpoint(host, base_port + 1, scheme)
    extra = [{} if tls_dir is None else session_settings(tls_dir, member_name(v), formation, True) for v in (1, 2)]
    return (
        ZenohConfig(formation=formation, mode="peer", listen=[ep1], connect=[], extra=extra[0], **kwargs),
        ZenohConfig(formation=formation, mode="peer", listen=[ep2], connect=[ep1], extra=extra[1], **kwargs),
    )


class ZenohPeerLink:
    """Vehicle ``vehicle_id``'s end of the peer link over Zenoh (implements ``PeerLink``).

    Threads: zenoh calls the subscriber callbacks on its own threads; the ring, counters and peer
    state are guarded by one condition variable that ``receive`` waits on. ``on_peer_lost`` runs on
    a zenoh thread too: keep it short (closing the link from it works).
    """

    def __init__(
        self,
        vehicle_id: int,
        config: ZenohConfig,
        on_peer_lost: Callable[[], None] | None = None,
    ) -> None:
        if vehicle_id not in (1, 2):
            raise ValueError(f"vehicle_id must be 1 or 2, not {vehicle_id!r}")
        self.vehicle_id = vehicle_id
        self.peer_id = 3 - vehicle_id
        self.config = config
        self.on_peer_lost = on_peer_lost
        self._cond = threading.Condition()
        self._ring = [PeerPacket() for _ in range(RING_SIZE)]
        self._ring_seq: list[int | None] = [None] * RING_SIZE
        self._scratch = PeerPacket()  # decode target; swapped into the ring when accepted
        self._out = PeerPacket()  # what receive returns, reused every call
        self._last_seq: int | None = None  # highest accepted seq since start or the last peer loss
        self._last_rx_s = -math.inf  # time.monotonic() of the last accepted packet
        self._fresh = False  # next accepted packet comes from a (re)started peer: forget the old ring
        self._counters = dict.fromkeys(_COUNTERS, 0)
        self._peer_alive = False
        self._peer_lost = False
        self._peer_lost_wall_time: float | None = None
        self._closed = False
        self._last_sent: bytes | None = None  # re-put when the peer (re)appears: it missed it

        secured = "transport/link/tls" in config.extra
        log.info("vehicle %d: zenoh %s, listen %s, connect %s%s", vehicle_id, config.mode, config.listen,
                 config.connect, (" (mutual TLS, access control)" if "access_control" in config.extra else
                                  " (mutual TLS)") if secured else "")  # fmt: skip
        self._session = zenoh.open(config.to_zenoh())
        try:
            cc = zenoh.CongestionControl.BLOCK if config.block_when_congested else zenoh.CongestionControl.DROP
            self._pub = self._session.declare_publisher(
                key_state(config.formation, vehicle_id),
                congestion_control=cc,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )
            self._sub = self._session.declare_subscriber(key_state(config.formation, self.peer_id), self._on_sample)
            self._token = self._session.liveliness().declare_token(key_alive(config.formation, vehicle_id))
            self._alive_sub = self._session.liveliness().declare_subscriber(
                key_alive(config.formation, self.peer_id), self._on_liveliness, history=True
            )
        except Exception:
            self._session.close()
            raise

    # -- PeerLink ----------------------------------------------------------------------------------
    def publish(self, packet: PeerPacket) -> None:
        """Encode and put ``packet`` on this vehicle's state key (not validated: the receiver does)."""
        if self._closed:
            raise RuntimeError("publish on a closed ZenohPeerLink")
        data = encode(packet)
        self._last_sent = data
        self._pub.put(data)
        self._counters["published"] += 1  # only the publishing thread writes this one

    def receive(self, seq: int, wait: bool = True, timeout_s: float | None = None) -> PeerPacket | None:
        """The peer's packet of tick ``seq`` (a link-owned copy, overwritten by the next call), or None.

        With ``wait`` it blocks up to ``timeout_s`` (default ``config.receive_timeout_s``) for the
        packet, except when it can never come: the peer is known lost, the link is closed, or a later
        seq was already accepted.
        """
        idx = seq % RING_SIZE
        with self._cond:
            if self._ring_seq[idx] != seq:
                if not wait:
                    return None
                timeout = self.config.receive_timeout_s if timeout_s is None else timeout_s
                deadline = time.monotonic() + timeout
                while self._ring_seq[idx] != seq:
                    if self._peer_lost or self._closed:
                        return None
                    if self._last_seq is not None and seq <= self._last_seq:
                        self._counters["missed"] += 1  # lost or overwritten: it will not come any more
                        return None
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        self._counters["timeouts"] += 1
                        return None
                    self._cond.wait(remaining)
            self._out.copy_from(self._ring[idx])
        return self._out

    def latest(self) -> tuple[PeerPacket | None, float]:
        """The newest accepted packet (a link-owned copy, as ``receive``) and its age in wall seconds.

        For a peer on its own clock (``ycable offboard``): no tick rule, the caller judges the age.
        (None, inf) before the first packet and after the peer was lost.
        """
        with self._cond:
            if self._last_seq is None or self._fresh:
                return None, math.inf
            idx = self._last_seq % RING_SIZE
            if self._ring_seq[idx] != self._last_seq:
                return None, math.inf
            self._out.copy_from(self._ring[idx])
            return self._out, time.monotonic() - self._last_rx_s

    # -- liveliness and status ---------------------------------------------------------------------
    @property
    def peer_alive(self) -> bool:
        """True while the peer's liveliness token is present."""
        return self._peer_alive

    @property
    def peer_lost_wall_time(self) -> float | None:
        """``time.time()`` when the peer's token was last deleted (None if it never was)."""
        return self._peer_lost_wall_time

    def wait_for_peer(self, timeout_s: float) -> bool:
        """Wait until the peer's liveliness token is seen (start-up); True if it is."""
        with self._cond:
            self._cond.wait_for(lambda: self._peer_alive or self._closed, timeout_s)
            return self._peer_alive

    def stats(self) -> dict[str, int]:
        """Snapshot of the counters (received, accepted, rejected_<reason>, wrong_sender, ...)."""
        with self._cond:
            return dict(self._counters)

    # -- zenoh callbacks (zenoh's threads) -------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            data = sample.payload.to_bytes()
            with self._cond:
                if self._closed:
                    return
                c = self._counters
                c["received"] += 1
                try:
                    p = decode(data, self._scratch)
                except PacketError as e:
                    c["rejected_" + e.reason] += 1
                    return
                if p.vehicle_id != self.peer_id:
                    c["wrong_sender"] += 1
                    return
                if self._last_seq is not None and p.seq <= self._last_seq:
                    c["out_of_order"] += 1
                    return
                if self._fresh:
                    self._ring_seq = [None] * RING_SIZE
                    self._fresh = False
                idx = p.seq % RING_SIZE
                self._scratch, self._ring[idx] = self._ring[idx], p  # swap, no copy
                self._ring_seq[idx] = p.seq
                self._last_seq = p.seq
                self._last_rx_s = time.monotonic()
                c["accepted"] += 1
                self._cond.notify_all()
        except Exception:  # never let an exception escape into zenoh's thread
            self._counters["callback_errors"] += 1
            log.exception("vehicle %d: error handling a peer sample", self.vehicle_id)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        now = time.time()
        if self._closed:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._cond:
                returned = self._peer_lost
                self._peer_alive = True
                self._peer_lost = False
                if returned:
                    self._counters["peer_returns"] += 1
                self._cond.notify_all()
            if returned:
                log.warning("vehicle %d: peer vehicle %d is back", self.vehicle_id, self.peer_id)
            else:
                log.info("vehicle %d: peer vehicle %d is up", self.vehicle_id, self.peer_id)
            # a packet put before the peer was connected went nowhere (e.g. the tick -1 packet of a
            # stack that started first); the receiver drops it as out_of_order if it did arrive
            last = self._last_sent
            if last is not None and not self._closed:
                self._pub.put(last)
                self._counters["republished"] += 1
            return
        with self._cond:
            self._peer_alive = False
            self._peer_lost = True
            self._peer_lost_wall_time = now
            self._counters["peer_lost_events"] += 1
            self._last_seq = None  # a restarted peer starts again at seq -1
            self._fresh = True
            self._cond.notify_all()
        log.warning("vehicle %d: peer vehicle %d lost (liveliness token deleted)", self.vehicle_id, self.peer_id)
        if self.on_peer_lost is not None:
            try:
                self.on_peer_lost()
            except Exception:
                log.exception("vehicle %d: on_peer_lost callback failed", self.vehicle_id)

    # -- teardown ----------------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the session (the peer sees this link lost); idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        # not under the lock: undeclaring may wait for a callback that wants the lock
        for entity in (self._alive_sub, self._token, self._sub, self._pub):
            try:
                entity.undeclare()
            except Exception:
                log.debug("vehicle %d: undeclare failed", self.vehicle_id, exc_info=True)
        self._session.close()

    def __enter__(self) -> ZenohPeerLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def zenoh_config(cfgs: RunConfigs, vehicle_id: int, lockstep: bool) -> ZenohConfig:
    """Peer mode on explicit endpoints (vehicle 2 connects to vehicle 1), or client mode via routers.

    ``lockstep``: the flight stack waits for the peer's packet of every tick, so the link must be
    lossless and a full tx queue blocks the sender: with one busy process alongside, zenoh's drop
    policy lost 44 of 60 300 samples, blocking none (bench/zenoh_loss.py), and a lost sample changes
    the run. A real-time loop (``ycable offboard``) must never block on the network: a full queue
    drops the sample.
    """
    s = cfgs.sitl
    common: dict[str, Any] = {"formation": s.formation, "receive_timeout_s": s.receive_timeout_s,
                              "block_when_congested": lockstep}  # fmt: skip
    tls = Path(s.zenoh_tls_dir) if s.zenoh_tls_dir else None
    if s.zenoh_mode == "client":  # the router enforces the access control: the vehicle's only remote is it
        if tls is not None:
            common["extra"] = session_settings(tls, member_name(vehicle_id), s.formation, enforce=False)
        return ZenohConfig(mode="client", listen=[], connect=list(s.router_endpoints), **common)
    scheme = "tcp" if tls is None else "tls"
    if tls is not None:
        common["extra"] = session_settings(tls, member_name(vehicle_id), s.formation, enforce=True)
    own = _endpoint(s.zenoh_host, s.zenoh_ports[vehicle_id - 1], scheme)
    peer = _endpoint(s.zenoh_host, s.zenoh_ports[2 - vehicle_id], scheme)
    return ZenohConfig(mode="peer", listen=[own], connect=[peer] if vehicle_id == 2 else [], **common)
