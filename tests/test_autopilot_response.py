"""The lag-aware UDE: the autopilot model (flightstack/autopilot_response.py) and the flight stack using it.

The closed-loop tests fly vehicle 1's position loop (``FlightStack.position_step``, the offboard path)
on a linear stand-in for PX4: the commanded acceleration arrives through PX4's measured response
(delay + second order for x, y; delay + first order for z), plus a disturbance.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flightstack.autopilot_response import AutopilotResponse, delay_ticks
from flightstack.peer import InProcessPeerBus
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import load_gains, load_vehicle
from ground.offboard_config import load_offboard
from ground.offboard_gains import load_offboard_gains
from ground.reference import ReferenceSpec
from ycable.tools.offboard_analysis import disturbance_rejection, loops

OG = load_offboard_gains()
PX4 = OG.models["px4"]
OCFG = load_offboard()
HZ = OCFG.setpoint_hz
DT = 1.0 / HZ


def test_delay_and_steady_state_of_each_channel() -> None:
    r = AutopilotResponse(PX4, DT)
    out = np.zeros(4)
    seen = []
    for _ in range(200):
        r.step(np.array([0.3, 1.0, -2.0, 0.5]), np.zeros(3), out)
        seen.append(out.copy())
    a = np.array(seen)
    n_att, n_thr = delay_ticks(PX4.attitude_delay_s, DT), delay_ticks(PX4.thrust_delay_s, DT)
    assert n_att == 5 and n_thr == 4  # 45.5 ms + half a tick, 30 ms + half a tick, at 100 Hz
    assert np.all(a[: n_att + 1, 1] == 0.0) and a[n_att + 1, 1] > 0.0
    assert np.all(a[: n_thr + 1, 3] == 0.0) and a[n_thr + 1, 3] > 0.0
    assert np.allclose(a[-1], [0.3, 1.0, -2.0, 0.5], atol=1e-6)  # psi passes through; unit DC gain
    assert np.all(a[:, 0] == 0.3)


def test_drag_is_subtracted_at_the_measured_velocity() -> None:
    r, out = AutopilotResponse(PX4, DT), np.zeros(4)
    r.step(np.zeros(4), np.array([0.5, -1.0, 0.2]), out)
    assert np.allclose(out[1:], -PX4.drag_per_s * np.array([0.5, -1.0, 0.2]))
    assert out[0] == 0.0


def test_attitude_channel_matches_the_continuous_step_response() -> None:
    """The ZOH discretisation of w^2 / (s^2 + 2 zeta w s + w^2) at the sample times, after the delay."""
    r = AutopilotResponse(PX4, DT)
    out = np.zeros(4)
    ys = []
    for _ in range(60):
        r.step(np.array([0.0, 1.0, 0.0, 0.0]), np.zeros(3), out)
        ys.append(out[1])
    w, z = PX4.attitude_natural_freq_rad_s, PX4.attitude_damping
    wd = w * math.sqrt(1 - z * z)
    n = delay_ticks(PX4.attitude_delay_s, DT)
    for k in range(n + 1, 60):
        t = (k - n) * DT  # tick k delivers what the command of tick k - n has become after (k - n) ticks
        exact = 1 - math.exp(-z * w * t) * (math.cos(wd * t) + z * w / wd * math.sin(wd * t))
        assert ys[k] == pytest.approx(exact, abs=1e-9)


def fly(lag_aware: bool, disturbance, seconds: float = 20.0, t_star_s: float | None = None):  # type: ignore[no-untyped-def]
    """Vehicle 1 holding a fixed point; returns (t, position error [n, 3], f_hat [n, 4])."""
    gains = OG.apply(load_gains())
    if t_star_s is not None:
        chans = {c: replace(gains.channels[c], t_star_s=t_star_s) for c in ("x", "y", "z")}
        gains = replace(gains, channels={**gains.channels, **chans})
    gains = OCFG.position_gains(gains)
    spec = ReferenceSpec(0.0, 0.0, -5.0, 0.0, 1.0)
    bus = InProcessPeerBus()
    fs = FlightStack(1, load_vehicle(), gains, bus.link(1), Trajectory(spec))
    if lag_aware:
        fs.use_autopilot_response(AutopilotResponse(PX4, DT))
    plant = AutopilotResponse(replace(PX4, attitude_delay_s=PX4.attitude_delay_s + DT), DT)  # + hold/sample, drag
    meas = Measurements()
    meas.pos_ned_m[:] = (0.0, 0.0, -5.0)
    fs.reset(meas)
    pos, vel = meas.pos_ned_m.copy(), np.zeros(3)
    delivered = np.zeros(4)
    ts, errs, fhats = [], [], []
    for k in range(int(seconds * HZ)):
        t = k * DT
        meas.t_s = t
        meas.pos_ned_m[:], meas.vel_ned_m_s[:] = pos, vel
        assert fs.position_step(meas)
        plant.step(fs.u_xi, vel, delivered)
        acc = delivered[1:] + disturbance(t)
        pos += vel * DT + 0.5 * acc * DT * DT
        vel += acc * DT
        ts.append(t)
        errs.append(pos - (0.0, 0.0, -5.0))
        fhats.append(fs.f_hat_xi.copy())
    return np.array(ts), np.array(errs), np.array(fhats)


def test_lag_aware_ude_estimates_a_constant_disturbance_and_holds_position() -> None:
    d = np.array([0.3, -0.2, 0.5])
    t, err, fhat = fly(True, lambda _t: d)
    late = t > 5.0
    assert np.allclose(fhat[late][-1, 1:], d, atol=1e-3)  # f_hat -> the disturbance
    assert np.max(np.abs(err[late])) < 0.01  # and the position holds within 1 cm after 5 s
    assert np.max(np.abs(err)) < 0.2


def test_the_paper_ude_with_the_same_short_t_cannot_hold_on_px4() -> None:
    """Same gains, same T = 100 ms, the paper's UDE: the autopilot's lag taken for a disturbance."""
    d = np.array([0.3, -0.2, 0.5])
    t, err, _ = fly(False, lambda _t: d, seconds=10.0)
    assert not np.max(np.abs(err[t > 5.0])) < 0.05


@pytest.mark.parametrize("w_rad_s", [0.3, 1.0])
def test_the_analysis_predicts_the_error_a_sinusoidal_disturbance_leaves(w_rad_s: float) -> None:
    """The flown x error amplitude matches 1 / |s^2 (1 + L)| of the linear analysis within 15 %."""
    amp = 0.5
    t, err, _ = fly(True, lambda tt: np.array([amp * math.sin(w_rad_s * tt), 0.0, 0.0]), seconds=60.0)
    late = t > 30.0
    flown = 0.5 * np.ptp(err[late, 0])
    x_loop = loops(OCFG.position_gains(OG.apply(load_gains())), PX4, HZ, 0.0, OCFG.ude_min_ticks, True)[0]
    predicted = amp * float(disturbance_rejection(x_loop, np.array([w_rad_s]))[0])
    assert flown == pytest.approx(predicted, rel=0.15)
