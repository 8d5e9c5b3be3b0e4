"""Vehicle mode, ArduPilot flavour: the simulated ArduCopter speaks ArduCopter's offboard dialect.

Same rig as tests/test_px4_vehicle.py (the real plant, both vehicles, real UDP sockets, simulated
time); here both vehicles are ``ArduCopterVehicle``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_px4_vehicle import LEVEL_Q, Rig, _trim_roll

from ground.kinematics import quat_from_euler
from sim_plant.arducopter_vehicle import (
    BRAKE,
    GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST,
    GUID_TIMEOUT_S,
    GUIDED,
    GUIDED_NOGPS,
    LOITER,
    PILOT_SPEED_UP_M_S,
    ArduCopterVehicle,
)

pytestmark = pytest.mark.network  # simulated vehicles on real UDP sockets

CLIMB_UP, CLIMB_DOWN = 2.5, 1.5


def make_rig(guid_options: int = 0) -> Rig:
    return Rig(ArduCopterVehicle, guid_options=guid_options, climb_up_m_s=CLIMB_UP, climb_down_m_s=CLIMB_DOWN)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.close()


@pytest.fixture
def thrust_rig() -> Iterator[Rig]:
    r = make_rig(GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST)
    yield r
    r.close()


def guided(rig: Rig, thrust: float, q: tuple[float, float, float, float] = LEVEL_Q, both: bool = False) -> None:
    """Arm both (in GUIDED, the boot mode), switch vehicle 1 (``both``: and 2) to GUIDED_NOGPS at once, stream.

    With ``both`` each vehicle leans against its upper cable's pull (vehicle 2 mirrored), so the
    pair moves together (one vehicle climbing alone would soon stretch the Y cable to its length).
    """
    rig.arm_all()
    for i in (0, 1) if both else (0,):
        assert rig.set_mode(i, GUIDED_NOGPS) == mavlink.MAV_RESULT_ACCEPTED
        phi = _trim_roll() * (1 if i == 0 else -1)
        rig.stream(i, quat_from_euler(phi, 0.0, 0.0) if both else q, thrust)


def test_heartbeat_is_ardupilot_booting_in_guided(rig: Rig) -> None:
    rig.service_only()
    hb = rig.clients[0].of_type("HEARTBEAT")[-1]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == GUIDED
    assert rig.vehicles[0].mode_name == "GUIDED"


def test_mode_numbers_and_no_proof_of_life(rig: Rig) -> None:
    rig.arm_all()
    assert rig.set_mode(0, GUIDED_NOGPS) == mavlink.MAV_RESULT_ACCEPTED  # no setpoint stream needed
    assert rig.vehicles[0].custom_mode == GUIDED_NOGPS
    assert rig.set_mode(0, BRAKE) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.set_mode(0, 6) == mavlink.MAV_RESULT_UNSUPPORTED  # a PX4 main mode means nothing here
    assert rig.vehicles[0].custom_mode == BRAKE


def test_setpoints_only_in_guided_and_only_unit_quaternions(rig: Rig) -> None:
    rig.arm_all()
    c, v = rig.clients[0], rig.vehicles[0]
    assert rig.set_mode(0, BRAKE) == mavlink.MAV_RESULT_ACCEPTED
    c.setpoint(LEVEL_Q, 0.5)
    rig.service_only()
    assert v.stats["accepted_setpoints"] == 0 and v.stats["rejected_setpoints"] == 0  # BRAKE: ignored
    assert rig.set_mode(0, GUIDED_NOGPS) == mavlink.MAV_RESULT_ACCEPTED
    c.setpoint((1.002, 0.0, 0.0, 0.0), 0.5)  # |q| off by 2e-3: ArduPilot refuses (PX4 would normalize)
    rig.service_only()
    assert v.stats["rejected_setpoints"] == 1
    c.setpoint(LEVEL_Q, 0.5)
    rig.service_only()
    assert v.stats["accepted_setpoints"] == 1


@pytest.mark.parametrize("thrust, climb_up", [(0.5, 0.0), (0.7, 0.4 * CLIMB_UP), (0.3, -0.4 * CLIMB_DOWN)])
def test_climb_rate_meaning(rig: Rig, thrust: float, climb_up: float) -> None:
    """Default GUID_OPTIONS: thrust 0.5 holds altitude, above climbs at (t - 0.5) * 2 * WPNAV_SPEED_UP."""
    guided(rig, thrust, both=True)
    rig.run(2.0)  # settle onto the demanded rate
    z0 = rig.plant.pos_ned(0)[2]
    rig.run(1.0)
    measured_up = -(rig.plant.pos_ned(0)[2] - z0) / 1.0
    assert measured_up == pytest.approx(climb_up, abs=0.05)


def test_real_thrust_meaning_with_guid_options_bit_3(thrust_rig: Rig) -> None:
    """GUID_OPTIONS bit 3: thrust is collective thrust (0..1 of the maximum), as on PX4."""
    r = thrust_rig
    guided(r, r.hover_thrust + 0.05)
    r.run(1.5)
    v = np.zeros(3)
    assert r.plant.vel_ned(0, v)[2] < -0.3  # more than hover thrust: it climbs (and keeps accelerating)


def test_attitude_followed_in_guided_nogps(rig: Rig) -> None:
    guided(rig, 0.5, quat_from_euler(0.05, 0.0, 0.0))
    rig.run(1.0)
    assert rig.plant.euler(0)[0] == pytest.approx(0.05, abs=0.01)


def test_guid_timeout_levels_and_holds_altitude_in_mode(rig: Rig) -> None:
    guided(rig, 0.5, quat_from_euler(0.05, 0.0, 0.0))
    rig.run(1.0)
    rig.on_tick.clear()  # the companion falls silent
    rig.run(GUID_TIMEOUT_S + 1.5)
    v = rig.vehicles[0]
    assert v.custom_mode == GUIDED_NOGPS and v.guid_timeouts == 1  # ArduPilot stays in the mode ...
    assert abs(rig.plant.euler(0)[0]) < 0.01  # ... levels out
    vel = np.zeros(3)
    assert abs(rig.plant.vel_ned(0, vel)[2]) < 0.05  # ... and holds its altitude


def test_the_guided_parameters_are_answered_as_ardupilot_encodes_them(thrust_rig: Rig) -> None:
    c = thrust_rig.clients[0]
    for name in ("GUID_TIMEOUT", "GUID_OPTIONS", "MOT_THST_HOVER"):
        c.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
    thrust_rig.service_only()
    got = {str(m.param_id): m.param_value for m in c.of_type("PARAM_VALUE")}
    assert got["GUID_TIMEOUT"] == pytest.approx(3.0)
    assert got["GUID_OPTIONS"] == GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST  # the number itself (C cast), not its bits
    assert 0.05 < got["MOT_THST_HOVER"] < 0.95


def test_guided_flies_attitude_targets_as_real_arducopter_does(rig: Rig) -> None:
    """Real ArduCopter flies SET_ATTITUDE_TARGET in GUIDED as in GUIDED_NOGPS (issue 15: the stand-in ignored
    it): the first target switches GUIDED from its position hold to attitude control."""
    rig.arm_all()
    assert rig.vehicles[0].custom_mode == GUIDED and not rig.vehicles[0].guided_angle
    phi = _trim_roll()
    for i in (0, 1):
        rig.stream(i, quat_from_euler(phi * (1 if i == 0 else -1), 0.0, 0.0), 0.5)
    rig.run(1.0)
    v = rig.vehicles[0]
    assert v.guided_angle and v.stats["accepted_setpoints"] > 0
    assert rig.plant.euler(0)[0] == pytest.approx(phi, abs=0.01)


def test_loiter_without_a_pilot_sinks_and_brake_holds(rig: Rig) -> None:
    """LOITER follows the throttle stick; with none it descends at PILOT_SPEED_UP (real SITL: 2.44 m/s, issue 15).
    BRAKE holds its altitude."""
    rig.arm_all()
    for mode, want_down in ((BRAKE, 0.0), (LOITER, PILOT_SPEED_UP_M_S)):
        for i in (0, 1):
            assert rig.set_mode(i, mode) == mavlink.MAV_RESULT_ACCEPTED
        # the hold's own loop (the project's, not ArduCopter's position controller) overshoots the ramp to 3 m/s
        # in its first 4 s and settles by 8 s; real ArduCopter reached 2.44 m/s 3 s in (still accelerating)
        rig.run(8.0)
        z0 = rig.plant.pos_ned(0)[2]
        rig.run(4.0)
        assert (rig.plant.pos_ned(0)[2] - z0) / 4.0 == pytest.approx(want_down, abs=0.05), mode
