"""Vehicle 1's offboard reference: SET_POSITION_TARGET_LOCAL_NED semantics (type_mask honoured)."""

from __future__ import annotations

import math

import pytest

from flightstack.external_reference import (
    FORCE_SETPOINT,
    IGNORE_AX,
    IGNORE_AY,
    IGNORE_AZ,
    IGNORE_VX,
    IGNORE_VY,
    IGNORE_VZ,
    IGNORE_X,
    IGNORE_Y,
    IGNORE_YAW_RATE,
    IGNORE_Z,
    ExternalReference,
)
from flightstack.trajectory import Trajectory
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z
from ground.scenario import load_scenario

POSITION_ONLY = IGNORE_VX | IGNORE_VY | IGNORE_VZ | IGNORE_AX | IGNORE_AY | IGNORE_AZ | IGNORE_YAW_RATE
VELOCITY_ONLY = IGNORE_X | IGNORE_Y | IGNORE_Z | IGNORE_AX | IGNORE_AY | IGNORE_AZ | IGNORE_YAW_RATE


def make() -> ExternalReference:
    return ExternalReference(Trajectory(load_scenario("scenario1").reference), timeout_s=0.5)


def test_without_a_stream_the_onboard_mission_is_flown() -> None:
    ref = make()
    onboard = Trajectory(load_scenario("scenario1").reference)
    assert (ref.sample(15.0) == onboard.sample(15.0)).all()


def test_a_position_setpoint_is_held_with_zero_rate() -> None:
    ref = make()
    assert ref.update(1.0, POSITION_ONLY, (0.5, -0.2, -2.0), (0, 0, 0), (0, 0, 0), 0.3, 0.0)
    s = ref.sample(1.2)
    assert (s[CH_X, 0], s[CH_Y, 0], s[CH_Z, 0], s[CH_YAW, 0]) == (0.5, -0.2, -2.0, 0.3)
    assert (s[[CH_X, CH_Y, CH_Z, CH_YAW], 1] == 0).all()


def test_a_velocity_setpoint_integrates_from_where_the_reference_was() -> None:
    """Position ignored: p(t) = p(t0) + v (t - t0), continuous at t0; yaw held."""
    ref = make()
    ref.update(2.0, VELOCITY_ONLY, (math.nan, math.nan, math.nan), (0.2, 0.0, -0.1), (0, 0, 0), 0.0, 0.0)
    s = ref.sample(2.4)
    assert s[CH_X, 0] == pytest.approx(0.08) and s[CH_X, 1] == pytest.approx(0.2)
    assert s[CH_Z, 0] == pytest.approx(-1.04) and s[CH_Z, 1] == pytest.approx(-0.1)


def test_a_stale_stream_freezes_the_reference() -> None:
    """No setpoint for timeout_s: the reference stops where it got to (no runaway velocity)."""
    ref = make()
    ref.update(2.0, VELOCITY_ONLY, (0, 0, 0), (1.0, 0, 0), (0, 0, 0), 0.0, 0.0)
    a, b = ref.sample(3.0).copy(), ref.sample(9.0).copy()
    assert a[CH_X, 0] == pytest.approx(0.5) == b[CH_X, 0]
    assert a[CH_X, 1] == 0.0


def test_formation_size_keeps_coming_from_the_mission() -> None:
    ref = make()
    ref.update(45.0, POSITION_ONLY, (1.0, 0, -4.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    onboard = Trajectory(load_scenario("scenario1").reference).sample(50.0)
    assert (ref.sample(50.0)[CH_L] == onboard[CH_L]).all()


@pytest.mark.parametrize(
    ("mask", "pos"),
    [(POSITION_ONLY, (math.nan, 0.0, -1.0)), (POSITION_ONLY | FORCE_SETPOINT, (0.0, 0.0, -1.0))],
)
def test_unusable_setpoints_are_rejected_and_change_nothing(mask: int, pos: tuple[float, float, float]) -> None:
    ref = make()
    before = ref.sample(5.0).copy()
    assert not ref.update(5.0, mask, pos, (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert ref.rejected == 1 and not ref.active
    assert (ref.sample(5.0) == before).all()
