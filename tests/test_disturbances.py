"""The disturbance models against their definitions (issue 12): Dryden turbulence's variance and spectrum,
the 1-cosine gust, drag on the air-relative velocity, measurement noise, bias and delay, actuation delay,
the faulty peer link, model mismatch, and the [disturbances] table's validation. Pure logic, in memory."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import welch

from flightstack.peer import InProcessPeerBus
from ground.config import load_gains, load_vehicle
from ground.config_file import ConfigError
from ground.disturbances import FT_M, Gust, MeasurementErrors, Wind, format_override, parse_override
from ground.peer_packet import PeerPacket
from ground.scenario import load_scenario
from sim_plant import dynamics as dyn
from sim_plant.measurement_errors import MeasurementErrors as Errors
from sim_plant.plant import Plant
from sim_plant.wind import WindField, first_order_psd, gust_fraction, low_altitude_parameters, second_order_psd
from ycable.harness.sim import Simulation

VEHICLE = load_vehicle()
GAINS = load_gains()


# -- Dryden ---------------------------------------------------------------------------------------


def test_low_altitude_intensities_and_scale_lengths_follow_mil_f_8785c() -> None:
    """At h = 100 ft: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, sigma_w = 0.1 W20,
    sigma_u = sigma_w / (0.177 + 0.000823 h)^0.4; below 10 ft the 10 ft values."""
    sig, lengths = low_altitude_parameters(10.0, 100 * FT_M)
    base = 0.177 + 0.0823
    assert lengths[2] == pytest.approx(100 * FT_M)
    assert lengths[0] == pytest.approx(100 / base**1.2 * FT_M) == lengths[1]
    assert sig[2] == pytest.approx(1.0)
    assert sig[0] == pytest.approx(1.0 / base**0.4) == sig[1]
    assert low_altitude_parameters(10.0, 0.5) == low_altitude_parameters(10.0, 10 * FT_M)


def _aliased(psd, f_hz: np.ndarray, fs: float, *args: float) -> np.ndarray:  # noqa: ANN001
    """The one-sided PSD per Hz of the process sampled at fs: the continuous one folded about Nyquist."""
    out = np.zeros_like(f_hz)
    for m in range(-200, 201):
        out += psd(2 * np.pi * np.abs(f_hz + m * fs), *args)
    return out * 2 * np.pi  # per Hz: S_f(f) = 2 pi S_omega(2 pi f); one-sided, so the sum runs over |f + m fs|


@pytest.mark.parametrize("component", [0, 1, 2])
def test_dryden_turbulence_has_the_models_variance_and_spectrum(component: int) -> None:
    """Over 2e6 samples (~1e4 correlation times) the variance is within 3 % of sigma^2 and the Welch PSD's
    mean over 0.002-1 Hz within 5 % of the model's (the sampled process's, i.e. aliased at 5 Hz)."""
    dt = 0.2
    f = WindField(Wind(mean_ned_m_s=(4.0, 0.0, 0.0), w20_m_s=7.7), 2.0, seed=1, dt_s=dt)
    series = f.turbulence_series(2_000_000, seed=5)[:, component]
    sigma, length = f.sigmas[component], f.lengths[component]
    assert series.var() == pytest.approx(sigma**2, rel=0.03)
    fr, p = welch(series, fs=1 / dt, nperseg=2**14)
    band = (fr > 0.002) & (fr < 1.0)
    psd = first_order_psd if component == 0 else second_order_psd
    model = _aliased(psd, fr[band], 1 / dt, sigma, length, f.airspeed)
    assert np.mean(p[band] / model) == pytest.approx(1.0, abs=0.05)
    # the other form's shape is measurably wrong at this precision: the check can fail
    other = second_order_psd if component == 0 else first_order_psd
    assert abs(np.mean(p[band] / _aliased(other, fr[band], 1 / dt, sigma, length, f.airspeed)) - 1.0) > 0.1


def test_turbulence_is_rotated_into_the_mean_wind_axes_and_is_seeded() -> None:
    wind = Wind(mean_ned_m_s=(0.0, 5.0, 0.0), w20_m_s=10.0)  # from the west: u along +east
    a = WindField(wind, 2.0, seed=3, dt_s=0.004)
    b = WindField(wind, 2.0, seed=3, dt_s=0.004)
    c = WindField(wind, 2.0, seed=4, dt_s=0.004)
    sa = np.array([a.sample(k).copy() for k in range(20000)])
    sb = np.array([b.sample(k).copy() for k in range(20000)])
    sc = np.array([c.sample(k).copy() for k in range(20000)])
    np.testing.assert_array_equal(sa, sb)
    assert not np.array_equal(sa, sc)
    np.testing.assert_allclose(sa.mean(axis=0), [0.0, 5.0, 0.0], atol=1.5)
    with pytest.raises(RuntimeError, match="in order"):
        a.sample(3 * 4096 + 5)


def test_the_gust_is_one_minus_cosine_up_hold_and_down() -> None:
    g = Gust(start_s=2.0, amplitude_ned_m_s=(3.0, 0.0, -1.0), rise_s=1.0, hold_s=0.5)
    t = np.array([0.0, 2.0, 2.5, 3.0, 3.2, 3.5, 4.0, 4.5, 5.0])
    np.testing.assert_allclose(gust_fraction(g, t), [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0], atol=1e-12)
    # a quarter into the rise: (1 - cos(pi/4)) / 2
    assert gust_fraction(g, np.array([2.25]))[0] == pytest.approx((1 - math.cos(math.pi / 4)) / 2)
    f = WindField(Wind(mean_ned_m_s=(1.0, 0.0, 0.0), gusts=(g,)), 2.0, seed=0, dt_s=0.004)
    w = np.array([f.sample(k).copy() for k in range(1500)])
    np.testing.assert_allclose(w[625], [1.0 + 1.5, 0.0, -0.5], atol=1e-12)  # t = 2.5 s: half the amplitude
    np.testing.assert_allclose(w[800], [4.0, 0.0, -1.0], atol=1e-12)  # t = 3.2 s: held at full amplitude
    np.testing.assert_allclose(w[1300], [1.0, 0.0, 0.0], atol=1e-12)  # t = 5.2 s: gone


def test_drag_acts_on_the_air_relative_velocity_of_vehicles_and_payload() -> None:
    """Held still in a steady 4 m/s wind, each vehicle feels 0.5 K |w| w and the payload swings downwind
    until its drag and weight balance: tan(alpha) = 0.5 K_p w^2 / (m_p g)."""
    wind = WindField(Wind(mean_ned_m_s=(4.0, 0.0, 0.0)), 1.0, seed=0, dt_s=0.004)
    vp = replace(VEHICLE, payload_drag_coeff_kg_m=0.01)
    plant = Plant(vp, (0.0, 0.0, -2.0), (0.0, -1.0, -2.0), 1000.0, fix_quads=True, wind=wind)
    for _ in range(5000):  # 20 s: the swing damps (its own drag) to the equilibrium
        plant.step(4)
    drag = plant.diag[dyn.D_DRAG1 : dyn.D_DRAG1 + 3]
    np.testing.assert_allclose(drag, [0.5 * VEHICLE.drag_coeff_kg_m * 4.0 * 4.0, 0, 0], rtol=1e-9, atol=1e-12)
    # the knot and payload swing as one about the line between the vehicles (alpha): drag and weight balance
    mid = (plant.pos_ned(0) + plant.pos_ned(1)) / 2
    lean = math.atan2(*(plant.payload_pos_ned - mid)[[0, 2]])
    want = math.atan(0.5 * 0.01 * 4.0 * 4.0 / (vp.payload_mass_kg * vp.gravity_m_s2))
    assert lean == pytest.approx(want, abs=1e-3) and plant.alpha == pytest.approx(want, abs=1e-3)
    assert want > 0.15  # the check has something to see


# -- measurement and actuation ---------------------------------------------------------------------


def _truth_rows(n: int) -> np.ndarray:
    k = np.arange(n)[:, None]
    return np.sin(0.01 * k * np.arange(1, 13)[None, :])


def test_white_noise_and_bias_have_the_set_sigma_and_mean() -> None:
    spec = MeasurementErrors(pos_noise_m=0.01, vel_noise_m_s=0.05, att_noise_rad=0.002, rate_noise_rad_s=0.02,
                             pos_bias_m=(0.1, -0.2, 0.0), rate_bias_rad_s=(0.0, 0.0, 0.3))  # fmt: skip
    e = Errors(spec, seed=2, vehicle_index=0, dt_s=0.004, delay_ticks=0)
    truth = np.zeros(12)
    out = np.array([e.apply(k, truth).copy() for k in range(60000)])
    np.testing.assert_allclose(out.std(axis=0), np.repeat([0.01, 0.05, 0.002, 0.02], 3), rtol=0.02)
    np.testing.assert_allclose(out.mean(axis=0)[[0, 1, 2, 11]], [0.1, -0.2, 0.0, 0.3], atol=3 * 0.05 / 245)
    # white: neighbouring samples uncorrelated
    assert abs(np.corrcoef(out[1:, 0], out[:-1, 0])[0, 1]) < 0.02


def test_correlated_noise_keeps_its_sigma_and_decorrelates_over_corr_s() -> None:
    spec = MeasurementErrors(pos_noise_m=0.02, corr_s=0.4)
    e = Errors(spec, seed=7, vehicle_index=1, dt_s=0.004, delay_ticks=0)
    x = np.array([e.apply(k, np.zeros(12))[0] for k in range(400000)])
    assert x.std() == pytest.approx(0.02, rel=0.05)
    lag = 100  # 0.4 s
    assert np.corrcoef(x[lag:], x[:-lag])[0, 1] == pytest.approx(math.exp(-1), abs=0.05)


def test_drawn_biases_differ_per_vehicle_and_follow_the_seed() -> None:
    spec = MeasurementErrors(pos_bias_sigma_m=0.01, att_bias_sigma_rad=0.001)
    b = [Errors(spec, 5, i, 0.004, 0).bias for i in (0, 1)]
    assert not np.array_equal(b[0], b[1])
    np.testing.assert_array_equal(Errors(spec, 5, 0, 0.004, 0).bias, b[0])
    biases = np.array([Errors(spec, s, 0, 0.004, 0).bias for s in range(2000)])
    assert biases[:, 0].std() == pytest.approx(0.01, rel=0.06)
    assert biases[:, 6].std() == pytest.approx(0.001, rel=0.06)


@pytest.mark.parametrize("delay", [0, 1, 5])
def test_the_measurement_delay_is_exact_in_ticks(delay: int) -> None:
    rows = _truth_rows(50)
    e = Errors(MeasurementErrors(delay_s=delay * 0.004), 0, 0, 0.004, delay)
    for k in range(50):
        got = e.apply(k, rows[k]).copy()
        want = rows[max(k - delay, 0)].copy()
        want[8] = math.atan2(math.sin(want[8]), math.cos(want[8]))
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(e.apply(k, rows[k]), got)  # asked twice (reset, first tick): the same


@pytest.mark.parametrize("delay", [0, 3])
def test_the_actuation_delay_is_exact_in_ticks(delay: int) -> None:
    ideal = replace(VEHICLE, rotor=replace(VEHICLE.rotor, model="ideal"))
    plant = Plant(ideal, (0.0, 0.0, -2.0), (0.0, -1.0, -2.0), 1000.0, fix_quads=True, actuation_delay_ticks=delay)
    hover = plant.hover_command
    cmds = [np.full(4, 0.3 + 0.01 * k) for k in range(12)]
    for k, c in enumerate(cmds):
        plant.set_motor_commands(0, c)
        plant.step(4)
        applied = plant.quad_state(0)[dyn.ROTOR : dyn.ROTOR + 4] / VEHICLE.rotor.max_speed_rad_s
        want = cmds[k - delay] if k >= delay else np.full(4, hover)
        np.testing.assert_allclose(applied, want, rtol=0, atol=1e-12)


def test_the_faulty_link_delays_by_whole_ticks_and_loses_the_set_share() -> None:
    bus = InProcessPeerBus(loss=0.0, delay_ticks=3, seed=0)
    a, b = bus.link(1), bus.link(2)
    for k in range(-1, 20):
        p = PeerPacket()
        p.vehicle_id, p.seq = 1, k
        a.publish(p)
        got = b.receive(k)  # at tick k+1 vehicle 2 asks for tick k
        if k - 3 >= -1:
            assert got is not None and got.seq == k - 3
        else:
            assert got is None
    lossy = InProcessPeerBus(loss=0.2, delay_ticks=0, seed=4)
    a = lossy.link(1)
    arrived = 0
    for k in range(20000):
        p = PeerPacket()
        p.vehicle_id, p.seq = 1, k
        a.publish(p)
        arrived += lossy.link(2).receive(k) is not None
    assert 1 - arrived / 20000 == pytest.approx(0.2, abs=0.01)
    assert lossy.lost[1] == 20000 - arrived


# -- mismatch and the run ----------------------------------------------------------------------


def test_the_mismatch_is_applied_to_the_plant_and_not_to_the_controllers() -> None:
    sc = load_scenario("scenario4", {"mismatch.payload_mass": 1.5, "mismatch.upper_cable": 1.02,
                                     "mismatch.thrust_coeff": 0.9, "mismatch.inertia": 1.2})  # fmt: skip
    sim = Simulation(sc.with_duration(0.1), VEHICLE, GAINS)
    truth = sim.plant.vehicle
    assert truth.payload_mass_kg == pytest.approx(1.5 * VEHICLE.payload_mass_kg)
    assert truth.upper_cable_m == pytest.approx(1.02 * VEHICLE.upper_cable_m)
    assert truth.rotor.thrust_coeff == pytest.approx(0.9 * VEHICLE.rotor.thrust_coeff)
    assert truth.inertia_kg_m2 == pytest.approx(tuple(1.2 * j for j in VEHICLE.inertia_kg_m2))
    assert sim.plant.prm[dyn.P_MP] == truth.payload_mass_kg
    assert sim.plant.prm[dyn.P_LQ] == truth.upper_cable_m
    for fs in sim.stacks:
        assert fs.vehicle is VEHICLE


def test_each_vehicle_can_have_its_own_mass_inertia_drag_and_rotor_constants() -> None:
    sc = load_scenario("scenario4", {"mismatch.vehicle_mass": 1.1, "mismatch.vehicle2.vehicle_mass": 1.5,
                                     "mismatch.vehicle1.thrust_coeff": 0.9, "mismatch.vehicle2.inertia": 2.0,
                                     "mismatch.vehicle2.drag": 3.0, "mismatch.vehicle1.torque_coeff": 1.2})  # fmt: skip
    plant = Simulation(sc.with_duration(0.1), VEHICLE, GAINS).plant
    v1, v2 = plant.vehicles
    assert v1.mass_kg == pytest.approx(1.1 * VEHICLE.mass_kg) and v2.mass_kg == pytest.approx(1.65 * VEHICLE.mass_kg)
    assert v1.rotor.thrust_coeff == pytest.approx(0.9 * VEHICLE.rotor.thrust_coeff)
    assert v2.rotor.thrust_coeff == VEHICLE.rotor.thrust_coeff
    assert v1.rotor.torque_coeff == pytest.approx(1.2 * VEHICLE.rotor.torque_coeff)
    assert v2.inertia_kg_m2 == pytest.approx(tuple(2 * j for j in VEHICLE.inertia_kg_m2))
    assert v1.inertia_kg_m2 == VEHICLE.inertia_kg_m2
    prm = plant.prm
    assert (prm[dyn.P_MQ], prm[dyn.P_V2 + dyn.V_MQ]) == (v1.mass_kg, v2.mass_kg)
    assert (prm[dyn.P_KF], prm[dyn.P_V2 + dyn.V_KF]) == (v1.rotor.thrust_coeff, v2.rotor.thrust_coeff)
    assert prm[dyn.P_V2 + dyn.V_KDRAG] == pytest.approx(3 * prm[dyn.P_KDRAG])
    assert prm[dyn.P_V2 + dyn.V_JX] == 2 * prm[dyn.P_JX]


def test_the_kernel_flies_each_vehicle_on_its_own_mass_and_thrust_constant() -> None:
    """Payload released, level, equal rotor speeds: a_z = g - k_f,i sum(w^2) / m_i for each vehicle."""
    ideal = replace(VEHICLE, rotor=replace(VEHICLE.rotor, model="ideal"), drag_coeff_kg_m=0.0)
    heavy = replace(ideal, mass_kg=1.7, rotor=replace(ideal.rotor, thrust_coeff=1.3 * ideal.rotor.thrust_coeff))
    plant = Plant(ideal, (0.0, 0.0, -5.0), (0.0, -1.0, -5.0), 1000.0, vehicle2=heavy)
    plant.release_payload()
    for i in (0, 1):
        plant.set_motor_commands(i, np.full(4, 0.5))
    plant.step(1)
    thrust = 4 * (0.5 * VEHICLE.rotor.max_speed_rad_s) ** 2
    for i, v in enumerate((ideal, heavy)):
        want = VEHICLE.gravity_m_s2 - v.rotor.thrust_coeff * thrust / v.mass_kg
        assert plant.accel_ned(i)[2] == pytest.approx(want, rel=1e-6)
    assert abs(plant.accel_ned(0)[2] - plant.accel_ned(1)[2]) > 0.5


def _run(overrides: dict, duration: float = 3.0) -> np.ndarray:
    sc = load_scenario("scenario4", overrides).with_duration(duration)
    return Simulation(sc, VEHICLE, GAINS).run().data


ALL = {
    "wind.speed_m_s": 3.0,
    "wind.from_deg": 45.0,
    "wind.turbulence": "light",
    "mismatch.payload_mass": 1.3,
    "measurement.pos_noise_m": 0.002,
    "measurement.corr_s": 0.2,
    "measurement.delay_s": 0.008,
    "measurement.actuation_delay_s": 0.004,
    "link.loss": 0.05,
    "link.delay_s": 0.008,
}


def test_a_seeded_disturbed_run_repeats_bit_for_bit_and_another_seed_differs() -> None:
    a = _run({**ALL, "seed": 11})
    np.testing.assert_array_equal(a, _run({**ALL, "seed": 11}))
    assert not np.array_equal(a, _run({**ALL, "seed": 12}))


def test_an_empty_disturbances_table_is_the_nominal_run_bit_for_bit() -> None:
    nominal = _run({})
    zero = {"seed": 9, "wind.mean_ned_m_s": [0.0, 0.0, 0.0], "mismatch.payload_mass": 1.0,
            "measurement.pos_noise_m": 0.0, "link.loss": 0.0}  # fmt: skip
    np.testing.assert_array_equal(nominal, _run(zero))
    assert not np.array_equal(nominal, _run({"wind.mean_ned_m_s": [0.5, 0.0, 0.0]}))


# -- the table's validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        ({"wind.speed": 3.0}, "disturbances.wind.speed", "unknown key"),
        ({"wind.w20_m_s": 5.0}, "disturbances.wind.airspeed_m_s", "airspeed"),
        ({"wind.turbulence": "strong"}, "disturbances.wind.turbulence", "must be one of"),
        ({"mismatch.payload_mass": -1.0}, "disturbances.mismatch.payload_mass", "must be >"),
        ({"measurement.pos_noise_m": "0.1"}, "disturbances.measurement.pos_noise_m", "must be a number"),
        ({"link.loss": 1.5}, "disturbances.link.loss", "must be <= 1"),
        ({"wind.speed_m_s": 3.0, "wind.mean_ned_m_s": [1, 0, 0]}, "disturbances.wind.speed_m_s", "not both"),
        ({"colour": 1}, "disturbances.colour", "unknown key"),
        ({"mismatch.vehicle2.payload_mass": 2.0}, "disturbances.mismatch.vehicle2.payload_mass", "unknown key"),
    ],
)
def test_a_bad_disturbance_names_the_file_and_the_key(overrides: dict, key: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words) as info:
        load_scenario("scenario4", overrides)
    assert info.value.key == key and info.value.file.endswith("scenario4.toml")


def test_a_delay_that_is_not_whole_ticks_is_refused_when_the_run_is_built() -> None:
    sc = load_scenario("scenario4", {"measurement.delay_s": 0.005})
    with pytest.raises(ConfigError, match="whole number of 4 ms ticks") as info:
        Simulation(sc, VEHICLE, GAINS)
    assert info.value.key == "disturbances.measurement.delay_s"


@pytest.mark.parametrize("value", [3, 2.5, -1e-7, True, "light", [1, 2.5, 0], {"a": 1}, 'say "hi"'])
def test_an_override_survives_being_written_for_another_process(value: object) -> None:
    assert parse_override(format_override("wind.x", value)) == ("wind.x", value)


@pytest.mark.parametrize("text", ["wind", "=3", "wind..x=1", "wind.x=light", "wind.x=[1,"])
def test_a_malformed_override_is_an_error(text: str) -> None:
    with pytest.raises(ValueError, match="--disturb"):
        parse_override(text)
