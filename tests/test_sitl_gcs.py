"""A pymavlink ground station over real UDP against a running SITL (plant + two flight-stack processes)."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_gains
from mavlink_bridge.params import ParamTable
from ycable.launcher.sitl import SitlRun, run_sitl

pytestmark = pytest.mark.processes  # the three SITL processes and a ground station

WAIT_S = 20.0
RCVBUF_BYTES = 8 * 1024 * 1024
UNKNOWN_COMMAND = 31337


class Gcs:
    """A minimal ground station: pymavlink on udpin; like QGC it answers each vehicle at its own address."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        # both vehicles stream ~1600 datagrams/s at 4x real time: a ground station needs a deep receive
        # buffer, or a one-shot STATUSTEXT can be dropped by the kernel while this thread waits for the GIL
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self.addr: dict[int, tuple[str, int]] = {}
        self.backlog: list[mavlink.MAVLink_message] = []  # received, not yet matched (answers may come in any order)

    def wait(self, pred: Callable[[mavlink.MAVLink_message], bool], timeout_s: float = WAIT_S):
        for i, m in enumerate(self.backlog):
            if pred(m):
                return self.backlog.pop(i)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            self.addr[m.get_srcSystem()] = self.conn.last_address
            if pred(m):
                return m
            if m.get_type() not in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE_TARGET"):
                self.backlog.append(m)
        raise TimeoutError("no matching message")

    def to(self, sysid: int) -> mavlink.MAVLink:
        """The MAVLink sender aimed at vehicle ``sysid``'s GCS port."""
        self.conn.last_address = self.addr[sysid]
        return self.conn.mav

    def command(self, sysid: int, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.to(sysid).command_long_send(sysid, 1, cmd, 0, *p)
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd and m.get_srcSystem() == sysid)
        return int(ack.result)


def test_a_ground_station_sees_both_vehicles_tunes_commands_and_releases_the_payload(tmp_path: Path) -> None:
    results: dict[str, object] = {}
    errors: list[BaseException] = []

    def ground_station(run: SitlRun) -> None:
        def go() -> None:
            try:
                gcs = Gcs(run.sitl.gcs_port)
                beats = {}
                while len(beats) < 2:
                    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT")
                    beats[hb.get_srcSystem()] = hb
                results["heartbeats"] = beats
                # the full parameter list of vehicle 1
                gcs.to(1).param_request_list_send(1, 1)
                names: dict[int, str] = {}
                count = None
                while count is None or len(names) < count:
                    pv = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 1)
                    count = pv.param_count
                    names[pv.param_index] = pv.param_id
                results["params"] = names
                # a good and a refused PARAM_SET, each answered with PARAM_VALUE
                gcs.to(1).param_set_send(1, 1, b"UDE_EPS", 2.0, mavlink.MAV_PARAM_TYPE_REAL32)
                ok = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "UDE_EPS")
                gcs.to(1).param_set_send(1, 1, b"X_ALPHA", 0.0, mavlink.MAV_PARAM_TYPE_REAL32)
                bad = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "X_ALPHA")
                why = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "X_ALPHA" in m.text)
                results["param_set"] = (ok.param_value, bad.param_value, why.text)
                # commands, each with its ACK
                acks: dict[str, int] = {}
                results["acks"] = acks  # filled in as the answers come (a hang shows which one)
                for name, sysid, cmd, params in (
                    ("hold", 1, mavlink.MAV_CMD_NAV_LOITER_UNLIM, ()),
                    ("yaw", 1, mavlink.MAV_CMD_CONDITION_YAW, (0.0, 10.0, 1.0, 0.0)),
                    ("takeoff_v2", 2, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2.0)),
                    ("unknown", 1, UNKNOWN_COMMAND, ()),
                    ("disarm_in_flight", 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,)),
                    ("arm", 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)),
                    ("takeoff", 1, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 1.5)),
                    ("takeoff_bad", 1, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -3.0)),
                    ("release", 1, mavlink.MAV_CMD_DO_GRIPPER, (1.0, 0.0)),
                ):
                    acks[name] = gcs.command(sysid, cmd, *params)
                # the plant confirms the release (STATUSTEXT relayed by the stacks); then the hook is open
                gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "released" in m.text)
                time.sleep(0.1)
                acks["release_again"] = gcs.command(2, mavlink.MAV_CMD_DO_GRIPPER, 1.0, 0.0)
                named = gcs.wait(lambda m: m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "TENSION" and m.value == 0)
                results["tension_after"] = named.value
                results["land"] = gcs.command(1, mavlink.MAV_CMD_NAV_LAND)
            except BaseException as exc:  # reported by the test thread below
                errors.append(exc)

        thread = threading.Thread(target=go, daemon=True)
        threads.append(thread)
        thread.start()

    threads: list[threading.Thread] = []
    # real time at 4x: a ground-station conversation takes wall-clock time, lockstep alone would outrun it
    res = run_sitl("scenario4", tmp_path, duration_s=40.0, realtime=True, speed=4.0, on_started=ground_station)
    threads[0].join(1.0)
    assert not errors, errors
    logs = "".join((tmp_path / f).read_text()[-800:] for f in ("plant.stderr.log", "flightstack0.stderr.log"))
    assert not threads[0].is_alive(), f"the ground station did not finish: {results.get('acks')}\n{logs}"
    beats = results["heartbeats"]
    assert set(beats) == {1, 2}
    for hb in beats.values():
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    expected = ParamTable(load_gains(), 1).names()
    assert sorted(results["params"].values()) == sorted(expected)
    good, refused, why = results["param_set"]
    assert good == 2.0 and refused == 5.0 and "Stability" in why  # alpha_1 + alpha_2 > 0 would break
    acks = results["acks"]
    assert acks["hold"] == mavlink.MAV_RESULT_ACCEPTED
    assert acks["yaw"] == mavlink.MAV_RESULT_ACCEPTED
    assert acks["takeoff_v2"] == mavlink.MAV_RESULT_DENIED
    assert acks["unknown"] == mavlink.MAV_RESULT_UNSUPPORTED
    assert acks["disarm_in_flight"] == mavlink.MAV_RESULT_DENIED
    assert acks["arm"] == mavlink.MAV_RESULT_ACCEPTED
    assert acks["takeoff"] == mavlink.MAV_RESULT_ACCEPTED
    assert acks["takeoff_bad"] == mavlink.MAV_RESULT_DENIED
    assert acks["release"] == mavlink.MAV_RESULT_ACCEPTED
    assert acks["release_again"] == mavlink.MAV_RESULT_DENIED
    assert results["tension_after"] == 0.0
    assert results["land"] == mavlink.MAV_RESULT_ACCEPTED
    assert res.col("ref_z_m").max() > -1.0  # the land command took the reference down from -1.5 m
    plant = json.loads((tmp_path / "plant_stats.json").read_text())
    t_rel = plant["payload_released_s"]
    assert t_rel is not None and t_rel < 50.0
    # the formation holds after the release: L back within 1 cm of L_d (and stays) well before the end
    t = res.col("t_s")
    err = np.abs(res.col("L_m") - res.col("L_d_m"))
    late = np.where((t > t_rel) & (err >= 0.01))[0]
    assert len(late) == 0 or t[late[-1]] - t_rel < 8.0  # epsilon was set to 2 above: T = 2 s in x, y
    assert err[-1] < 0.01
