"""Structures (§2, §3.1) against scipy quadrature and textbook formulas."""

import numpy as np
import pytest
from scipy import integrate

from core_fixtures import numeric_jacobian, reference_basis
from paramlearn_ros.core.structure.basis import (FAMILIES, LAGUERRE_SPAN, Structure, is_similar,
                                                 structurally_equal, transform)

T = 1.7
SIZES = {family: 4 for family in FAMILIES}
SIZES['blockpulse'] = 5
SIZES['fourier'] = 5
TIMES = (0.0, 0.23, 0.85, 1.31, T)


def single(family, size=None, T=T):
    return Structure(family, size or SIZES[family], T, 1)


def quad(function, a, b, *structures):
    """Adaptive quadrature that is told where the structures' block pulses jump."""
    points = sorted({p for s in structures for p in s.breakpoints() if a < p < b})
    value, _ = integrate.quad(function, a, b, points=points or None, limit=200,
                              epsabs=1e-13, epsrel=1e-12)
    return value


@pytest.mark.parametrize('family,size', [(f, SIZES[f]) for f in FAMILIES] + [
    ('legendre', 30), ('chebyshev', 30), ('laguerre', 20), ('blockpulse', 40)])
def test_basis_values_match_textbook_formulas(family, size):
    s = single(family, size)
    t = np.linspace(0.0, T, 37)
    expected = np.stack([reference_basis(family, j, t, T, s.size) for j in range(s.size)], 1)
    np.testing.assert_allclose(s.basis(t), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('family,size', [(f, SIZES[f]) for f in FAMILIES] + [
    ('legendre', 20), ('chebyshev', 20), ('laguerre', 12), ('fourier', 21), ('minjerk', 8)])
def test_integrals_match_adaptive_quadrature(family, size):
    s = single(family, size)
    first, second = s.integral(TIMES), s.double_integral(TIMES)
    for i, t in enumerate(TIMES):
        for j in range(s.size):
            f = lambda tau, j=j: reference_basis(family, j, tau, T, s.size)  # noqa: E731
            assert first[i, j] == pytest.approx(quad(f, 0.0, t, s), abs=1e-10)
            # int_0^t int_0^tau f = int_0^t (t - tau) f(tau) d tau
            kernel = lambda tau, j=j, t=t: (t - tau) * f(tau)  # noqa: E731
            assert second[i, j] == pytest.approx(quad(kernel, 0.0, t, s), abs=1e-10)


@pytest.mark.parametrize('family', FAMILIES)
def test_gram_matches_adaptive_quadrature(family):
    s = single(family)
    expected = np.empty((s.size, s.size))
    for i in range(s.size):
        for j in range(s.size):
            expected[i, j] = quad(lambda t: reference_basis(family, i, t, T, s.size)
                                  * reference_basis(family, j, t, T, s.size), 0.0, T, s)
    np.testing.assert_allclose(s.gram, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize('family,size,norms', [
    ('legendre', 7, lambda j, size: T / (2 * j + 1)),  # int_0^T P_j(2t/T - 1)^2 dt
    ('legendre', 25, lambda j, size: T / (2 * j + 1)),
    ('fourier', 7, lambda j, size: T if j == 0 else T / 2),
    ('fourier', 41, lambda j, size: T if j == 0 else T / 2),  # 20 harmonics
    ('blockpulse', 5, lambda j, size: T / size),
    ('blockpulse', 64, lambda j, size: T / size),
])
def test_unit_weight_families_are_orthogonal_on_0_T(family, size, norms):
    s = Structure(family, size, T, 1)
    np.testing.assert_allclose(s.gram, np.diag([norms(j, size) for j in range(size)]),
                               atol=1e-11)


def test_chebyshev_is_orthogonal_in_its_weight():
    s = Structure('chebyshev', 6, T, 1)
    expected = np.diag([np.pi] + [np.pi / 2] * (s.size - 1))
    # Gauss-Chebyshev: int_-1^1 g(x) / sqrt(1 - x^2) dx = pi/N sum g(x_k), exact here.
    nodes = 16
    x = np.cos((2 * np.arange(1, nodes + 1) - 1) * np.pi / (2 * nodes))
    f = s.basis(T * (x + 1) / 2)
    np.testing.assert_allclose(np.pi / nodes * f.T @ f, expected, atol=1e-12)
    # and by adaptive quadrature with the algebraic weight (1 + x)^-1/2 (1 - x)^-1/2
    for i in range(s.size):
        for j in range(s.size):
            value, _ = integrate.quad(
                lambda x: (s.basis(T * (x + 1) / 2)[0, i] * s.basis(T * (x + 1) / 2)[0, j]),
                -1.0, 1.0, weight='alg', wvar=(-0.5, -0.5))
            assert value == pytest.approx(expected[i, j], abs=1e-10)


def test_laguerre_functions_are_orthonormal_on_the_half_line():
    s = Structure('laguerre', 8, T, 1)
    # Gauss-Laguerre: int_0^inf e^-x g(x) dx exact for polynomials g of degree < 2N; here
    # l_i l_j = e^-x L_i L_j with x = LAGUERRE_SPAN t / T.
    x, w = np.polynomial.laguerre.laggauss(12)
    f = s.basis(x * T / LAGUERRE_SPAN)
    np.testing.assert_allclose((f * (w * np.exp(x))[:, None]).T @ f, np.eye(s.size),
                               atol=1e-11)
    # and one entry by adaptive quadrature in t
    value, _ = integrate.quad(lambda t: s.basis(t)[0, 3] ** 2 * LAGUERRE_SPAN / T, 0.0, np.inf)
    assert value == pytest.approx(1.0, abs=1e-9)


def test_weighted_gram_is_the_kronecker_product_and_matches_quadrature():
    s = Structure('legendre', 3, T, 3)
    rng = np.random.default_rng(1)
    root = rng.normal(size=(3, 3))
    Q = root @ root.T + np.eye(3)
    S_Q = s.weighted_gram(Q)
    np.testing.assert_allclose(S_Q, np.kron(Q, s.gram), rtol=1e-13)
    # int S(t)^T Q S(t) dt with S(t) written out joint by joint
    x, w = np.polynomial.legendre.leggauss(20)
    t, w = T * (x + 1) / 2, T / 2 * w
    expected = np.zeros((s.dim, s.dim))
    for tk, wk in zip(t, w):
        S = np.zeros((3, s.dim))
        for joint in range(3):
            S[joint, joint * s.size:(joint + 1) * s.size] = [
                reference_basis('legendre', j, tk, T, 3) for j in range(3)]
        expected += wk * S.T @ Q @ S
    np.testing.assert_allclose(S_Q, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('Q', [np.eye(2), np.array([[1.0, 0.2, 0], [0.3, 1, 0], [0, 0, 1]])])
def test_weighted_gram_rejects_bad_weights(Q):
    with pytest.raises(ValueError):
        Structure('monomial', 3, T, 3).weighted_gram(Q)


@pytest.mark.parametrize('family', FAMILIES)
def test_position_velocity_acceleration_are_consistent(family):
    s = Structure(family, SIZES[family], T, 2)
    rng = np.random.default_rng(2)
    theta, q0, qd0 = rng.normal(size=s.dim), rng.normal(size=2), rng.normal(size=2)
    np.testing.assert_allclose(s.position(theta, 0.0, q0, qd0)[0], q0, atol=1e-14)
    np.testing.assert_allclose(s.velocity(theta, 0.0, qd0)[0], qd0, atol=1e-14)
    # between the block-pulse edges every family is smooth
    for t in (0.11, 0.52, 0.91, 1.46):
        position = lambda x: s.position(theta, x, q0, qd0)[0]  # noqa: E731
        velocity = lambda x: s.velocity(theta, x, qd0)[0]  # noqa: E731
        np.testing.assert_allclose(numeric_jacobian(position, [t])[:, 0], velocity(t),
                                   rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(numeric_jacobian(velocity, [t])[:, 0],
                                   s.acceleration(theta, t)[0], rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize('family', FAMILIES)
def test_endpoint_and_state_maps(family):
    s = Structure(family, SIZES[family], T, 2)
    rng = np.random.default_rng(3)
    theta, q0, qd0 = rng.normal(size=s.dim), rng.normal(size=2), rng.normal(size=2)
    np.testing.assert_allclose(q0 + T * qd0 + s.endpoint_matrix @ theta,
                               s.position(theta, T, q0, qd0)[0], atol=1e-12)
    t = np.array([0.77, 0.1, 1.5])
    A, B = s.state_map(t)  # time-major rows
    np.testing.assert_allclose(qd0 + (A @ theta).reshape(3, 2), s.velocity(theta, t, qd0),
                               atol=1e-12)
    np.testing.assert_allclose(q0 + t[:, None] * qd0 + (B @ theta).reshape(3, 2),
                               s.position(theta, t, q0, qd0), atol=1e-12)
    # joint i of q_T only sees its own block: B = I kron [int_0^T (T - tau) f_j]
    moments = [quad(lambda tau, j=j: (T - tau) * reference_basis(family, j, tau, T, s.size),
                    0.0, T, s) for j in range(s.size)]
    np.testing.assert_allclose(s.endpoint_matrix, np.kron(np.eye(2), moments), atol=1e-10)


@pytest.mark.parametrize('family', FAMILIES)
def test_fit_and_project_are_exact_in_the_span(family):
    s = Structure(family, SIZES[family], T, 2)
    theta = np.random.default_rng(4).normal(size=s.dim)
    t = np.linspace(0.0, T, 201)
    np.testing.assert_allclose(s.fit(t, s.acceleration(theta, t)), theta, atol=1e-9)
    np.testing.assert_allclose(s.project(lambda x: s.acceleration(theta, x)), theta,
                               atol=1e-9)


def outside_signal(t):
    """A smooth signal in no structure's span, two joints [rad/s^2]."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    return np.stack([np.exp(t) * np.sin(3 * t), 1.0 / (1.0 + t ** 2)], axis=1)


@pytest.mark.parametrize('family', ['legendre', 'fourier', 'blockpulse'])
def test_projection_is_eqn15_and_least_squares_for_orthogonal_families(family):
    s = Structure(family, SIZES[family], T, 2)
    # eqn (15): theta_ij = int f_j u_i / int f_j^2, integrated independently
    expected = np.empty((2, s.size))
    for joint in range(2):
        for j in range(s.size):
            f = lambda tau, j=j: reference_basis(family, j, tau, T, s.size)  # noqa: E731
            expected[joint, j] = (quad(lambda tau: f(tau) * outside_signal(tau)[0, joint],
                                       0.0, T, s)
                                  / quad(lambda tau: f(tau) ** 2, 0.0, T, s))
    np.testing.assert_allclose(s.project(outside_signal), expected.reshape(-1), atol=1e-9)
    t, w = s.quadrature(nodes_per_panel=40)
    np.testing.assert_allclose(s.fit(t, outside_signal(t), w), expected.reshape(-1),
                               atol=1e-9)


def test_fit_rejects_bad_samples():
    s = Structure('monomial', 3, T, 2)
    t = np.linspace(0, T, 5)
    with pytest.raises(ValueError):
        s.fit(t, np.zeros((5, 3)))
    with pytest.raises(ValueError):
        s.fit(t, np.full((5, 2), np.nan))


def test_blockpulse_sample_belongs_to_exactly_one_pulse():
    # times on the pulse edges, as produced by linspace, used to fall in 0 or 2 pulses
    s = Structure('blockpulse', 1000, 1.0, 1)
    f = s.basis(np.linspace(0.0, 1.0, 1001))
    np.testing.assert_array_equal(f.sum(axis=1), 1.0)
    assert np.all(f.sum(axis=0) >= 1)


def test_transform_pads_monomial_3_to_4_as_in_the_paper():
    P, residual = transform(Structure('monomial', 3, T, 4), Structure('monomial', 4, T, 4))
    np.testing.assert_allclose(P, np.kron(np.eye(4), np.vstack([np.eye(3), np.zeros(3)])),
                               atol=1e-10)
    assert residual < 1e-10


def test_transform_blockpulse_2_to_4_duplicates_pulses():
    P, residual = transform(Structure('blockpulse', 2, T, 1), Structure('blockpulse', 4, T, 1))
    np.testing.assert_allclose(P, [[1, 0], [1, 0], [0, 1], [0, 1]], atol=1e-12)
    assert residual < 1e-12


@pytest.mark.parametrize('source,target', [
    (('monomial', 3), ('legendre', 3)), (('legendre', 3), ('chebyshev', 4)),
    (('minjerk', 3), ('monomial', 5)), (('blockpulse', 2), ('blockpulse', 6)),
])
def test_transform_is_exact_for_nested_spans(source, target):
    a, b = Structure(*source, T, 2), Structure(*target, T, 2)
    P, residual = transform(a, b)
    assert residual < 1e-9
    theta = np.random.default_rng(5).normal(size=a.dim)
    t = np.linspace(0.0, T, 41)
    np.testing.assert_allclose(b.acceleration(P @ theta, t), a.acceleration(theta, t),
                               atol=1e-9)


@pytest.mark.parametrize('source,target', [
    (('legendre', 4), ('monomial', 2)), (('fourier', 3), ('monomial', 4)),
    (('blockpulse', 4), ('blockpulse', 2)), (('monomial', 2), ('blockpulse', 8)),
])
def test_transform_is_least_squares_with_residual_when_not_nested(source, target):
    a, b = Structure(*source, T, 1), Structure(*target, T, 1)
    P, residual = transform(a, b)
    assert residual > 1e-3
    # normal equations of min int |f_A - f_B P|^2, integrated independently
    g_b = np.array([[quad(lambda t: reference_basis(b.family, i, t, T, b.size)
                          * reference_basis(b.family, j, t, T, b.size), 0, T, b)
                     for j in range(b.size)] for i in range(b.size)])
    cross = np.array([[quad(lambda t: reference_basis(b.family, i, t, T, b.size)
                            * reference_basis(a.family, j, t, T, a.size), 0, T, a, b)
                       for j in range(a.size)] for i in range(b.size)])
    np.testing.assert_allclose(P, np.linalg.solve(g_b, cross), atol=1e-8)


def test_transform_rejects_different_time_or_joints():
    with pytest.raises(ValueError):
        transform(Structure('monomial', 3, 1.0, 2), Structure('monomial', 3, 2.0, 2))
    with pytest.raises(ValueError):
        transform(Structure('monomial', 3, 1.0, 2), Structure('monomial', 3, 1.0, 3))


def test_similarity_is_span_inclusion_and_asymmetric():
    small, large = Structure('monomial', 3, T, 4), Structure('monomial', 4, T, 4)
    assert is_similar(small, large)  # Definition 1: what was learned on 3 fits in 4
    assert not is_similar(large, small)
    assert not structurally_equal(small, large)
    assert is_similar(Structure('blockpulse', 2, T, 1), Structure('blockpulse', 4, T, 1))
    assert not is_similar(Structure('blockpulse', 3, T, 1), Structure('blockpulse', 4, T, 1))
    assert not is_similar(small, Structure('monomial', 4, 2 * T, 4))


def test_structural_equality_is_equal_span():
    monomial = Structure('monomial', 3, T, 4)
    for other in ('legendre', 'chebyshev', 'minjerk'):
        assert structurally_equal(monomial, Structure(other, 3, T, 4))
        assert structurally_equal(Structure(other, 3, T, 4), monomial)
    assert not structurally_equal(monomial, Structure('fourier', 3, T, 4))
    assert not structurally_equal(monomial, Structure('laguerre', 3, T, 4))


@pytest.mark.parametrize('arguments', [
    ('spline', 3, 1.0, 4), ('monomial', 0, 1.0, 4), ('monomial', 2.5, 1.0, 4),
    ('monomial', 3, 0.0, 4), ('monomial', 3, np.inf, 4), ('monomial', 3, -1.0, 4),
    ('monomial', 3, 1.0, 0), ('monomial', 3, 1.0, 1.5),
])
def test_bad_structures_raise(arguments):
    with pytest.raises(ValueError):
        Structure(*arguments)


def test_bad_theta_and_times_raise():
    s = Structure('monomial', 3, 1.0, 2)
    with pytest.raises(ValueError):
        s.acceleration(np.zeros(5), [0.5])
    with pytest.raises(ValueError):
        s.acceleration(np.full(6, np.nan), [0.5])
    with pytest.raises(ValueError):
        s.basis([0.1, np.nan])
    with pytest.raises(ValueError):
        s.integral(np.zeros((2, 2)))


def test_dict_round_trip():
    s = Structure('chebyshev', 5, 1.25, 3)
    assert Structure.from_dict(s.as_dict()) == s


@pytest.mark.parametrize('family', FAMILIES)
def test_power_series_are_the_basis_and_its_integrals(family):
    """A polynomial family's power series in s = t/T give basis(t), integral(t) and
    double_integral(t); the others have none."""
    structure = single(family)
    t = np.array(TIMES)
    values = (structure.basis(t), structure.integral(t), structure.double_integral(t))
    for order, expected in enumerate(values):
        series = structure.power_series(order)
        if family not in ('monomial', 'minjerk', 'resttorest'):
            assert series is None
            continue
        powers = np.vander(t / T, series.shape[1], increasing=True)
        assert np.allclose(powers @ series.T, expected, rtol=1e-13, atol=1e-13)
