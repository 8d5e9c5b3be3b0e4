"""PROTOCOL_VERSION (id 300), which pymavlink's ``common`` dialect lacks (a work-in-progress message upstream).

Defined here with its CRC extra from the message definition (mavlink ``minimal.xml``) and registered
in that dialect's ``mavlink_map``, so every pymavlink parser in the process decodes it; MAVSDK and
QGroundControl ask for it (MAV_CMD_REQUEST_PROTOCOL_VERSION) to learn that we speak MAVLink 2.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from pymavlink.dialects.v20 import common as mavlink

MSG_PROTOCOL_VERSION = 300
PROTOCOL_VERSION_CRC_EXTRA = 217
HASH_LEN = 8
ZERO_HASH = [0] * HASH_LEN
MAVLINK2_VERSION = 200  # version * 100
MAVLINK1_VERSION = 100


class MAVLink_protocol_version_message(mavlink.MAVLink_message):  # pymavlink naming
    """PROTOCOL_VERSION (300): the MAVLink versions a system speaks, for the version handshake."""

    id = MSG_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, HASH_LEN, HASH_LEN]
    array_lengths = [0, 0, 0, HASH_LEN, HASH_LEN]
    crc_extra = PROTOCOL_VERSION_CRC_EXTRA
    unpacker = struct.Struct(f"<HHH{HASH_LEN}B{HASH_LEN}B")
    instance_field = None
    instance_offset = -1

    def __init__(
        self,
        version: int,
        min_version: int,
        max_version: int,
        spec_version_hash: Sequence[int],
        library_version_hash: Sequence[int],
    ) -> None:
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash, *self.library_version_hash
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


mavlink.mavlink_map.setdefault(MSG_PROTOCOL_VERSION, MAVLink_protocol_version_message)


def protocol_version() -> MAVLink_protocol_version_message:
    """Ours: MAVLink 2 (and 1 as the minimum), no spec or library hash."""
    return MAVLink_protocol_version_message(MAVLINK2_VERSION, MAVLINK1_VERSION, MAVLINK2_VERSION, ZERO_HASH, ZERO_HASH)
