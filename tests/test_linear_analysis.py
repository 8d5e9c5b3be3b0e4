"""Remark 3: which attitude-reference derivative option the linearised cascade needs."""

import pytest

from ground.config import load_gains
from ycable.tools.linear_analysis import closed_loop_matrix, spectral_abscissa

EPSILONS = (0.5, 1.0, 2.0, 5.0)


@pytest.mark.parametrize("eps", EPSILONS)
def test_zero_reference_derivatives_destabilise_the_cascade(eps: float) -> None:
    """With eta_d' = eta_d'' = 0 the Table-3 attitude loop (poles -1.06, -18.9) is too slow: unstable."""
    a = spectral_abscissa(closed_loop_matrix(load_gains().with_epsilon(eps), "zero"))
    assert a > 0.1


@pytest.mark.parametrize("eps", EPSILONS)
def test_filtered_derivatives_give_an_exponentially_stable_cascade(eps: float) -> None:
    """Numerical differentiation (eta_d' and eta_d'' from the command filter) is stable for every epsilon."""
    a = spectral_abscissa(closed_loop_matrix(load_gains().with_epsilon(eps), "full"))
    assert a < -0.1


def test_first_derivative_alone_is_not_enough_at_small_epsilon() -> None:
    """Dropping eta_d'' loses stability at epsilon = 0.5: the flight stack needs both derivatives."""
    assert spectral_abscissa(closed_loop_matrix(load_gains().with_epsilon(0.5), "first")) > 0.0
