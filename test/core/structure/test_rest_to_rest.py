"""The rest-to-rest structure family: every theta moves from rest to rest (qd(T) = qdd(T) = 0),
checked against numeric integration and its closed-form endpoint matrix."""

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid
from scipy.special import beta

from paramlearn_ros.core.structure.basis import Structure


@pytest.mark.parametrize('size, T', [(1, 1.0), (3, 1.0), (5, 1.5)])
def test_every_theta_ends_at_rest(size, T):
    structure = Structure('resttorest', size, T, 3)
    assert structure.rest_to_rest
    for seed in range(5):
        theta = np.random.default_rng(seed).normal(size=structure.dim)
        assert np.allclose(structure.velocity(theta, [T], np.zeros(3)), 0.0, atol=1e-12)
        assert np.allclose(structure.acceleration(theta, [T]), 0.0, atol=1e-12)
        assert np.allclose(structure.velocity(theta, [0.0], np.zeros(3)), 0.0, atol=1e-15)


def test_integrals_match_numeric_integration_of_the_acceleration():
    structure = Structure('resttorest', 4, 1.5, 2)
    theta = np.random.default_rng(1).normal(size=structure.dim)
    t = np.linspace(0.0, structure.T, 200_001)
    qd = cumulative_trapezoid(structure.acceleration(theta, t), t, axis=0, initial=0.0)
    q = cumulative_trapezoid(qd, t, axis=0, initial=0.0)
    assert np.allclose(structure.velocity(theta, t[::1000], np.zeros(2)), qd[::1000],
                       atol=1e-9)
    assert np.allclose(structure.position(theta, t[::1000], np.zeros(2), np.zeros(2)),
                       q[::1000], atol=1e-9)


def test_endpoint_matrix_is_the_beta_function():
    """q_T = B theta with B_jj = T^2 / T^2 * B(j + 2, 3) per joint: int_0^1 s^(j+1) (1-s)^2."""
    size = 4
    structure = Structure('resttorest', size, 2.0, 1)
    expected = np.array([beta(j + 2, 3) for j in range(size)])
    assert np.allclose(structure.endpoint_matrix[0], expected, rtol=1e-12)


def test_other_families_do_not_end_at_rest():
    assert not Structure('monomial', 3, 1.0, 4).rest_to_rest
    assert not Structure('minjerk', 3, 1.0, 4).rest_to_rest
