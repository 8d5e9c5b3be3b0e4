"""The offboard controller's links, built for real (pymavlink connection, Zenoh session, GCS socket) without an
autopilot: what they say about themselves before any vehicle answers."""

from __future__ import annotations

import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from ground.kinematics import euler_from_quat
from ground.offboard_config import load_offboard
from ground.runconfig import load_run_configs
from ycable.launcher.children import free_ports
from ycable.offboard.controller import VehicleController, VehicleOptions

pytestmark = pytest.mark.network  # a Zenoh session, a UDP autopilot link and a GCS socket on loopback
HOST = "127.0.0.1"
RECV_TIMEOUT_S = 2.0  # one HEARTBEAT is sent at the first service; generous for a loaded machine


def _first(sock: socket.socket, msg_type: str) -> mavlink.MAVLink_message:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sock.settimeout(RECV_TIMEOUT_S)
    while True:
        data, _ = sock.recvfrom(65535)
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == msg_type:
                return m


@pytest.mark.parametrize("sysid", [7, 42])
def test_the_ground_station_link_speaks_as_the_vehicle_it_flies(tmp_path: Path, sysid: int) -> None:
    """``--sysid N`` flies system N, and the controller's own GCS link must say N too (it said 1 and 2)."""
    cfgs = load_run_configs("scenario1")
    cfgs = replace(cfgs, sitl=cfgs.sitl.with_all_ports(free_ports(len(cfgs.sitl.all_ports()))))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((HOST, 0))
    vehicle_port = free_ports(1)[0]
    opts = VehicleOptions(0, f"udpin:{HOST}:{vehicle_port}", gcs_url=f"udpout:{HOST}:{gcs.getsockname()[1]}",
                          target_system=sysid)  # fmt: skip
    c = VehicleController(opts, cfgs, load_offboard(), tmp_path)
    try:
        assert c.link.sysid == sysid
        assert c.gcs is not None
        c.gcs.service(0.0, armed=False, meas=None)
        hb = _first(gcs, "HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (sysid, load_offboard().component_id)
    finally:
        c.finish()
        gcs.close()


def test_the_ground_station_sees_the_attitude_target_the_autopilot_was_sent(tmp_path: Path) -> None:
    """ATTITUDE_TARGET on the controller's GCS link is the SET_ATTITUDE_TARGET it sends, not the flight stack's
    attitude reference (which the offboard path never writes: ground stations saw roll = pitch = 0)."""
    cfgs = load_run_configs("scenario1")
    cfgs = replace(cfgs, sitl=cfgs.sitl.with_all_ports(free_ports(len(cfgs.sitl.all_ports()))))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((HOST, 0))
    opts = VehicleOptions(0, f"udpin:{HOST}:{free_ports(1)[0]}", gcs_url=f"udpout:{HOST}:{gcs.getsockname()[1]}")
    c = VehicleController(opts, cfgs, load_offboard(), tmp_path)
    try:
        roll, pitch, yaw, thrust = 0.2, -0.1, 0.5, 0.55
        c.sp.roll_rad, c.sp.pitch_rad, c.sp.yaw_rad, c.sp.thrust = roll, pitch, yaw, thrust  # as a tick leaves it
        assert c.gcs is not None
        c.gcs.service(0.0, armed=True, meas=None)
        m = _first(gcs, "ATTITUDE_TARGET")
        np.testing.assert_allclose(euler_from_quat(*m.q), (roll, pitch, yaw), atol=1e-6)
        assert m.thrust == pytest.approx(thrust)
    finally:
        c.finish()
        gcs.close()
