"""Command dispatch: COMMAND_LONG and COMMAND_INT to a handler, every one answered with COMMAND_ACK.

A handler takes the seven parameters (COMMAND_INT's x, y, z as params 5-7, the way PX4 and ArduPilot
read them) and the sender's address and returns a MAV_RESULT. A command with no handler goes to
the ``fallback`` (UNSUPPORTED without one); a handler that raises gives FAILED. Counted in ``stats``:
``commands``, ``commands_accepted``, ``commands_refused``, ``handler_errors``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavlink_bridge")

Address = tuple[str, int]
CommandHandler = Callable[[list[float], Address], int]
Fallback = Callable[[int, list[float], Address], int]
COMMAND_STATS = ("commands", "commands_accepted", "commands_refused")


def command_params(m: mavlink.MAVLink_message) -> list[float]:
    """The seven parameters of a COMMAND_LONG, or of a COMMAND_INT (x, y as numbers, z)."""
    if m.get_type() == "COMMAND_INT":
        return [float(m.param1), float(m.param2), float(m.param3), float(m.param4),
                float(m.x), float(m.y), float(m.z)]  # fmt: skip
    return [float(m.param1), float(m.param2), float(m.param3), float(m.param4),
            float(m.param5), float(m.param6), float(m.param7)]  # fmt: skip


def as_int(value: float, lo: int, hi: int) -> int | None:
    """A command parameter that must hold an integer in [lo, hi]; None if it does not."""
    if not math.isfinite(value) or value != math.floor(value) or not lo <= value <= hi:
        return None
    return int(value)


class CommandServer:
    """The commands one server component answers (module docstring)."""

    def __init__(self, stats: dict[str, int], name: str) -> None:
        self.stats = stats
        self.name = name
        self.handlers: dict[int, CommandHandler] = {}
        self.fallback: Fallback | None = None

    def on(self, command: int, handler: CommandHandler) -> None:
        self.handlers[command] = handler

    def dispatch(self, m: mavlink.MAVLink_message, addr: Address) -> mavlink.MAVLink_command_ack_message:
        """Run the command's handler; the COMMAND_ACK to send back to ``addr``."""
        command = int(m.command)
        self.stats["commands"] += 1
        params = command_params(m)
        handler = self.handlers.get(command)
        try:
            if handler is not None:
                result = handler(params, addr)
            elif self.fallback is not None:
                result = self.fallback(command, params, addr)
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("%s: command %d failed", self.name, command)
            result = mavlink.MAV_RESULT_FAILED
        self.stats["commands_accepted" if result == mavlink.MAV_RESULT_ACCEPTED else "commands_refused"] += 1
        return mavlink.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
