"""The offboard case of the linear analysis: the cooperative position loop on an autopilot's attitude loop."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ground.config import load_gains
from ground.config_file import ConfigError
from ground.offboard_config import load_offboard
from ground.offboard_gains import load_offboard_gains
from ycable.tools.offboard_analysis import UNITY, Loop, Response, loops, margins, pade, perturbations, shortfalls

GAINS, OG, OCFG = load_gains(), load_offboard_gains(), load_offboard()


def px4_loops(gains=None, eps=None, lag_aware=None, error=None):  # type: ignore[no-untyped-def]
    g = gains or OG.apply(GAINS)
    if eps is not None:
        g = g.with_epsilon(eps)
    aware = OG.lag_aware if lag_aware is None else lag_aware
    kw = {} if error is None else {"error": error}
    return loops(g, OG.models["px4"], OCFG.setpoint_hz, OG.requirements.peer_delay_s, OCFG.ude_min_ticks, aware, **kw)


@pytest.mark.parametrize("index", range(4))
def test_shipped_offboard_gains_meet_the_margins_on_measured_px4(index: int) -> None:
    """Every loop (x and z, vehicle 1 tracking and the formation) on PX4's measured attitude response."""
    loop = px4_loops()[index]
    m = margins(loop)
    assert shortfalls(m, OG) == [], f"{loop.channel} {loop.mode}: {shortfalls(m, OG)}"


@pytest.mark.parametrize("error", perturbations(OG), ids=str)
def test_shipped_offboard_gains_survive_the_model_errors(error) -> None:  # type: ignore[no-untyped-def]
    """PX4 off the model by +-20 ms, +-20 % natural frequency, +-0.2 damping: the weaker margins hold."""
    for loop in px4_loops(error=error):
        assert shortfalls(margins(loop), OG, perturbed=True) == [], f"{loop.channel} {loop.mode}"


@pytest.mark.parametrize("eps", OG.requirements.epsilons)
def test_shipped_offboard_gains_stay_stable_over_epsilon(eps: float) -> None:
    assert all(margins(lp).stable for lp in px4_loops(eps=eps))


def test_the_offboard_gains_need_the_lag_aware_ude() -> None:
    """With the paper's UDE (G_m = 1) the same short T fights the autopilot's lag: the loops fail."""
    assert any(shortfalls(margins(lp), OG) for lp in px4_loops(lag_aware=False))


def test_table3_gains_are_unstable_on_px4_as_real_px4_showed() -> None:
    """Table 3 on PX4: the formation modes grow, x at about 0.75 s period (real PX4 limit-cycled at 0.95 s
    with the tilt limit engaged: saturation lowers the loop gain and the frequency with it)."""
    by_mode = {(lp.channel, lp.mode): lp for lp in px4_loops(gains=GAINS, lag_aware=False)}
    x_rel = by_mode[("x", "relative (formation)")]
    assert not margins(x_rel).stable
    poles = x_rel.closed_loop_poles()
    worst = poles[np.argmax(poles.real)]
    assert 0.5 < 2 * np.pi / abs(worst.imag) < 1.0
    assert not margins(by_mode[("z", "relative (formation)")]).stable
    # and the same gains are fine with the project's own attitude loop: no delay, no lag
    fast = replace(x_rel, plant=Response(0.0, natural_freq_rad_s=1e4, damping=1.0))
    assert margins(fast).stable


def test_delay_margin_is_the_delay_that_destabilises() -> None:
    """Adding 90 % of the reported delay margin keeps the (Pade) closed loop stable, 110 % does not."""
    for loop in (px4_loops()[1], px4_loops(gains=GAINS, lag_aware=False)[0]):
        dm = margins(loop).delay_margin_s
        later = [replace(loop, plant=replace(loop.plant, delay_s=loop.plant.delay_s + f * dm)) for f in (0.9, 1.1)]
        assert margins(later[0]).stable
        assert not margins(later[1]).stable


def test_pade_matches_the_delay_below_its_bandwidth() -> None:
    num, den = pade(0.08, 6)
    w = np.array([0.1, 1.0, 10.0, 30.0])
    approx = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    assert np.allclose(approx, np.exp(-0.08j * w), atol=1e-6)


def test_phase_margin_of_a_textbook_loop() -> None:
    """No lag, no delay, very slow UDE: L ~ (kp + kd s) / s^2; with kp = 1, kd = 1 the crossover is where
    |1 + j w| = w^2 (w = 1.272) and PM = atan(w) = 51.8 deg."""
    loop = Loop(
        "x", "test", 1.0, 1.0, t_ude_s=1e6, plant=Response(0.0, natural_freq_rad_s=1e5, damping=1.0), model=UNITY
    )
    m = margins(loop)
    assert m.crossover_rad_s == pytest.approx(1.272, rel=2e-3)
    assert m.phase_margin_deg == pytest.approx(51.8, abs=0.3)


def test_bad_offboard_gains_name_file_and_key(tmp_path: Path) -> None:
    src = (Path(__file__).parents[1] / "configs" / "offboard_gains.toml").read_text()
    bad = tmp_path / "offboard_gains.toml"
    bad.write_text(src.replace("kd = 1.0", "kd = -1.0", 1))
    with pytest.raises(ConfigError, match=r"offboard_gains\.toml.*channel\.x\.kd"):
        load_offboard_gains(bad)
