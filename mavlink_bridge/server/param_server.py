"""The MAVLink parameter protocol served from a :class:`~mavlink_bridge.params.ParamTable`.

* PARAM_REQUEST_LIST: every PARAM_VALUE with its index and the count, ``PARAMS_PER_SERVICE`` per tick
  and requester (a new request restarts that requester's list);
* PARAM_REQUEST_READ: by index, or by id when the index is -1; an unknown one is ignored (counted);
* PARAM_SET: always answered with a PARAM_VALUE, holding the new value or, when refused, the old
  one; a refusal also sends a WARNING STATUSTEXT with the reason. An accepted gain change is handed
  to the gains' owner at once (``apply_gains``, bumpless); if the owner refuses, the table rolls back.
  The answer goes to the sender and to every ground station, so each keeps its cache in sync.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink

from ground.config import Gains
from mavlink_bridge.params import PARAM_ID_LEN, ParamTable
from mavlink_bridge.server.component import Address, ServerComponent

log = logging.getLogger("mavlink_bridge")

PARAMS_PER_SERVICE = 10
PARAM_STATS = ("param_sets_accepted", "param_sets_refused")


class GainsOwner(Protocol):
    """Whoever flies the gains (a flight stack): the table follows it and hands it accepted changes."""

    @property
    def gains(self) -> Gains: ...

    def apply_gains(self, gains: Gains) -> None: ...


def decode_id(raw: object) -> str:
    """A char[16] field as text: up to the first NUL, trailing NULs of exactly-16 ids handled."""
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


class ParamServer:
    """Serves ``table`` on ``server`` (module docstring); ``service()`` once per tick sends the queued lists."""

    def __init__(self, server: ServerComponent, table: ParamTable, owner: GainsOwner) -> None:
        self.server = server
        self.table = table
        self.owner = owner
        self._queues: dict[Address, deque[int]] = {}
        for key in PARAM_STATS:
            server.stats.setdefault(key, 0)
        server.handlers["PARAM_REQUEST_LIST"] = self._on_request_list
        server.handlers["PARAM_REQUEST_READ"] = self._on_request_read
        server.handlers["PARAM_SET"] = self._on_set

    def service(self) -> None:
        for addr, queue in list(self._queues.items()):
            for _ in range(min(PARAMS_PER_SERVICE, len(queue))):
                self.server.send(self._value(queue.popleft()), addr)

    def _sync(self) -> None:
        if self.table.gains is not self.owner.gains:  # someone applied gains behind our back
            self.table.rebind(self.owner.gains)

    def _value(self, index: int) -> mavlink.MAVLink_param_value_message:
        name = self.table.name_at(index)
        spec = self.table.spec(name)
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii")[:PARAM_ID_LEN], self.table.get(name), spec.mav_type, len(self.table), index
        )

    def _on_request_list(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self.server.for_us(m.target_system, m.target_component):
            return
        self._sync()
        self._queues[addr] = deque(range(len(self.table)))
        self.service()

    def _on_request_read(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self.server.for_us(m.target_system, m.target_component):
            return
        self._sync()
        index = int(m.param_index)
        if index < 0:
            name = decode_id(m.param_id)
            if name not in self.table:
                self.server.stats["ignored_messages"] += 1
                log.info("%s: PARAM_REQUEST_READ of unknown %r", self.server.name, name)
                return
            index = self.table.index(name)
        elif index >= len(self.table):
            self.server.stats["ignored_messages"] += 1
            log.info("%s: PARAM_REQUEST_READ of index %d (only %d)", self.server.name, index, len(self.table))
            return
        self.server.send(self._value(index), addr)

    def _on_set(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        srv = self.server
        if not srv.for_us(m.target_system, m.target_component):
            return
        self._sync()
        name = decode_id(m.param_id)
        if name not in self.table:
            srv.stats["param_sets_refused"] += 1
            srv.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param rejected: {name!r}: unknown parameter")
            return
        if m.param_type != self.table.spec(name).mav_type:
            ok, reason = False, f"{name}: type {m.param_type}, expected REAL32 ({self.table.spec(name).mav_type})"
        else:
            old = self.table.gains
            ok, reason, new = self.table.set(name, float(m.param_value))
            if ok and new is not None:
                try:
                    self.owner.apply_gains(new)  # bumpless: the flight stack rescales its UDE integrals
                except Exception as exc:
                    self.table.rebind(old)
                    self.owner.apply_gains(old)
                    ok, reason = False, f"{name}: flight stack refused: {exc}"
        if ok:
            srv.stats["param_sets_accepted"] += 1
            log.info("%s: %s set to %g by %s:%d", srv.name, name, self.table.get(name), *addr)
        else:
            srv.stats["param_sets_refused"] += 1
            srv.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param rejected: {reason}")
        answer = self._value(self.table.index(name))
        if addr not in srv.endpoint.peers.targets():  # the sender is known by now unless it was just evicted
            srv.send(answer, addr)
        srv.broadcast(answer)
