"""Parameterized control structures (Lunde & Balchen 1989, §2 and §3.1).

A :class:`Structure` maps a parameter vector ``theta`` to joint accelerations
``u(theta, t) = S(t) theta`` (eqn 6) on ``[0, T]``. Every joint has its own block of
``size`` basis functions, so ``theta`` is ordered joint-major as in the paper's example:
``[th_11, th_21, th_31, th_12, ...]`` (coefficient index first, joint second).

Pure numpy: no ROS here.
"""

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.polynomial import chebyshev, laguerre, legendre

FAMILIES = (
    'monomial', 'legendre', 'chebyshev', 'laguerre', 'fourier', 'blockpulse', 'minjerk',
    'resttorest',
)
# Families whose every motion from rest ends at rest: qd(T) = 0 and qdd(T) = 0 for any theta
# (what a joint_trajectory_controller needs of its last point), given qd0 = 0.
REST_TO_REST_FAMILIES = ('resttorest',)
# Laguerre functions l_j(x) = exp(-x/2) L_j(x) are mapped onto [0, T] by x = LAGUERRE_SPAN t/T.
LAGUERRE_SPAN = 4.0
_QUADRATURE_EXTRA_NODES = 24
_SERIES = {'legendre': legendre.Legendre, 'chebyshev': chebyshev.Chebyshev}
_SERIES_VALUES = {'legendre': legendre.legval, 'chebyshev': chebyshev.chebval}


@lru_cache(maxsize=64)
def _leggauss(nodes):
    return legendre.leggauss(nodes)


def _gauss_legendre(a, b, nodes):
    """Gauss-Legendre nodes and weights on [a, b]."""
    x, w = _leggauss(nodes)
    half = 0.5 * (b - a)
    return a + half * (x + 1.0), half * w


@dataclass(frozen=True)
class Structure:
    """An immutable control structure: one basis ``family`` of ``size`` functions per joint.

    ``T`` is the final time [s]; accelerations are in [rad/s^2] per unit ``theta``.
    The ``minjerk`` family is the acceleration of the quintic of §3.1.1,
    ``x(s) = sum_j theta_j s^(j+2)`` with ``s = t/T``, so ``u = d^2x/dt^2``.
    The ``resttorest`` family is the acceleration of the velocity profiles
    ``v_j(s) = s^(j+1) (1 - s)^2 / T``: each starts at rest and ends with zero velocity and
    zero acceleration (a double root at s = 1), so from ``qd0 = 0`` every theta moves rest to
    rest, and the endpoint ``q_T = q0 + B theta`` stays free (``B`` has the entries
    ``T int_0^1 v_j = B(j + 2, 3)``, the beta function).
    """

    family: str
    size: int
    T: float
    n_joints: int

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f'unknown basis family {self.family!r}; expected one of {FAMILIES}')
        if int(self.size) != self.size or self.size < 1:
            raise ValueError(f'basis size must be a positive integer, got {self.size!r}')
        if not (np.isfinite(self.T) and self.T > 0):
            raise ValueError(f'final time T must be positive and finite, got {self.T!r}')
        if int(self.n_joints) != self.n_joints or self.n_joints < 1:
            raise ValueError(f'n_joints must be a positive integer, got {self.n_joints!r}')
        object.__setattr__(self, 'size', int(self.size))
        object.__setattr__(self, 'n_joints', int(self.n_joints))
        object.__setattr__(self, 'T', float(self.T))

    # ----------------------------------------------------------------- identity
    @property
    def dim(self):
        """Number of parameters d = n_joints * size."""
        return self.n_joints * self.size

    @property
    def rest_to_rest(self):
        """True when every theta ends at rest (qd(T) = qdd(T) = 0 from qd0 = 0)."""
        return self.family in REST_TO_REST_FAMILIES

    @property
    def key(self):
        """A short text identity, e.g. ``monomial:3:T=1``."""
        return f'{self.family}:{self.size}:T={self.T:g}:n={self.n_joints}'

    def as_dict(self):
        return {'family': self.family, 'size': self.size, 'T': self.T,
                'n_joints': self.n_joints}

    @classmethod
    def from_dict(cls, data):
        return cls(str(data['family']), int(data['size']), float(data['T']),
                   int(data['n_joints']))

    # --------------------------------------------------------- basis functions
    @cached_property
    def _power_coefficients(self):
        """Monomial, min-jerk and rest-to-rest: coefficients in s = t/T, shape
        (size, degree + 1)."""
        k = self.size
        if self.family == 'monomial':  # f_j = t^j = T^j s^j
            return np.diag(self.T ** np.arange(k))
        if self.family == 'minjerk':  # f_j = d^2/dt^2 s^(j+2) = (j+2)(j+1) s^j / T^2
            j = np.arange(k)
            return np.diag((j + 2) * (j + 1) / self.T ** 2)
        if self.family == 'resttorest':
            # f_j = d/ds [s^(j+1) (1-s)^2] / T^2 = ((j+1) s^j - 2 (j+2) s^(j+1)
            #        + (j+3) s^(j+2)) / T^2
            coefficients = np.zeros((k, k + 2))
            for j in range(k):
                coefficients[j, j:j + 3] = (j + 1, -2 * (j + 2), j + 3)
            return coefficients / self.T ** 2
        return None

    def power_series(self, order=0):
        """The basis (``order`` 0) or its ``order``-th integral from t = 0 (1 or 2) as
        polynomials in s = t/T: coefficients (size, terms), lowest power first, such that
        :meth:`basis` (:meth:`integral`, :meth:`double_integral`) is ``sum_p c[:, p] s^p``
        at every t; None for a family that is not polynomial (monomial, min-jerk and
        rest-to-rest are)."""
        coefficients = self._power_coefficients
        if coefficients is None:
            return None
        if order == 0:
            return coefficients.copy()
        series = np.zeros((self.size, coefficients.shape[1] + order))
        series[:, order:] = self.T ** order * self._integrated_powers(order)
        return series

    def _integrated_powers(self, order):
        """The power coefficients of the ``order``-th integral (1 or 2) from t = 0, less its
        factor T^order: the coefficient of s^p moved to s^(p + order), over (p + 1) or
        (p + 1)(p + 2)."""
        coefficients = self._power_coefficients
        p = np.arange(coefficients.shape[1])
        divisor = (p + 1.0) if order == 1 else (p + 1.0) * (p + 2.0)
        return coefficients / divisor

    @cached_property
    def _series_coefficients(self):
        """Legendre / Chebyshev P_j(2t/T - 1) and its integrals from t = 0 in the family's own
        series (stable at any degree, unlike a power series): order -> (size, terms) array."""
        kind = _SERIES[self.family]
        return {order: np.array([kind.basis(j, domain=[0.0, self.T]).integ(order, lbnd=0.0)
                                 .coef.tolist() + [0.0] * (self.size - 1 - j)
                                 for j in range(self.size)]) for order in range(3)}

    def _orthogonal_series(self, t, order):
        evaluate = _SERIES_VALUES[self.family]  # the series in x = 2t/T - 1
        return evaluate(2.0 * t / self.T - 1.0, self._series_coefficients[order].T).T

    def _check_times(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError('times must be a finite 1-D array')
        return t

    def basis(self, t):
        """Basis values f_j(t), shape (len(t), size)."""
        t = self._check_times(t)
        s = t / self.T
        k = self.size
        coefficients = self._power_coefficients
        if coefficients is not None:
            return np.vander(s, coefficients.shape[1], increasing=True) @ coefficients.T
        if self.family in _SERIES:
            return self._orthogonal_series(t, order=0)
        if self.family == 'laguerre':
            x = LAGUERRE_SPAN * s
            return np.stack([np.exp(-x / 2) * laguerre.lagval(x, np.eye(k)[j])
                             for j in range(k)], axis=1)
        if self.family == 'fourier':
            return self._fourier(s, order=0)
        return self._blockpulse(t, order=0)

    def integral(self, t):
        """First integral int_0^t f_j, shape (len(t), size) (eqn 17)."""
        return self._integrate(t, order=1)

    def double_integral(self, t):
        """Double integral int_0^t int_0^tau f_j, shape (len(t), size) (eqn 18)."""
        return self._integrate(t, order=2)

    def _integrate(self, t, order):
        t = self._check_times(t)
        s = t / self.T
        coefficients = self._power_coefficients
        if coefficients is not None:
            powers = np.vander(s, coefficients.shape[1] + order, increasing=True)[:, order:]
            return self.T ** order * powers @ self._integrated_powers(order).T
        if self.family in _SERIES:
            return self._orthogonal_series(t, order)
        if self.family == 'fourier':
            return self._fourier(s, order)
        if self.family == 'blockpulse':
            return self._blockpulse(t, order)
        return self._quadrature_integral(t, order)

    def _fourier(self, s, order):
        """Closed forms for [1, cos(w t), sin(w t), cos(2 w t), ...], w = 2 pi / T."""
        t = s * self.T
        out = np.empty((len(s), self.size))
        for j in range(self.size):
            harmonic = (j + 1) // 2
            if harmonic == 0:
                out[:, j] = t ** order / (1.0 if order < 2 else 2.0)
                continue
            w = 2 * np.pi * harmonic / self.T
            cos, sin = np.cos(w * t), np.sin(w * t)
            if j % 2 == 1:  # cosine
                out[:, j] = (cos, sin / w, (1 - cos) / w ** 2)[order]
            else:  # sine
                out[:, j] = (sin, (1 - cos) / w, t / w - sin / w ** 2)[order]
        return out

    def _blockpulse(self, t, order):
        """Closed forms for the unit pulses on [j h, (j + 1) h), h = T / size."""
        h = self.T / self.size
        if order == 0:  # one pulse per time, right-continuous up to round-off
            index = np.floor(np.round(t / h, 9))
            index[np.isclose(t, self.T)] = self.size - 1
            return (index[:, None] == np.arange(self.size)).astype(float)
        inside = t[:, None] - h * np.arange(self.size)[None, :]
        clipped = np.clip(inside, 0.0, h)
        if order == 1:
            return clipped
        return np.where(inside <= h, 0.5 * clipped ** 2, 0.5 * h ** 2 + h * (inside - h))

    def _quadrature_integral(self, t, order):
        """int_0^t (t - tau)^(order-1)/(order-1)! f(tau) d tau by Gauss-Legendre."""
        nodes = self.size + _QUADRATURE_EXTRA_NODES * 2
        out = np.empty((len(t), self.size))
        for i, ti in enumerate(t):
            tau, w = _gauss_legendre(0.0, ti, nodes)
            kernel = np.ones_like(tau) if order == 1 else (ti - tau)
            out[i] = (w * kernel) @ self.basis(tau)
        return out

    # --------------------------------------------------------------- quadrature
    def breakpoints(self):
        """Quadrature panel edges in [0, T]: where the basis is not smooth, and for Fourier
        one panel per period of the highest harmonic (so the rule stays exact at any size)."""
        if self.family == 'blockpulse':
            return np.linspace(0.0, self.T, self.size + 1)
        if self.family == 'fourier':
            return np.linspace(0.0, self.T, max(1, self.size // 2) + 1)
        return np.array([0.0, self.T])

    def quadrature(self, extra_breakpoints=(), nodes_per_panel=None):
        """Composite Gauss-Legendre rule on [0, T] exact for this basis' products.

        Returns times [s] and weights [s].
        """
        extra = np.asarray(extra_breakpoints, dtype=float)
        edges = np.unique(np.concatenate([self.breakpoints(), extra]))
        nodes = nodes_per_panel or (self.size + _QUADRATURE_EXTRA_NODES)
        rules = [_gauss_legendre(a, b, nodes) for a, b in zip(edges[:-1], edges[1:])]
        return np.concatenate([r[0] for r in rules]), np.concatenate([r[1] for r in rules])

    @cached_property
    def gram(self):
        """G = int_0^T f f^T dt, shape (size, size)."""
        t, w = self.quadrature()
        f = self.basis(t)
        return (f * w[:, None]).T @ f

    def weighted_gram(self, Q):
        """S_Q = int_0^T S^T Q S dt for a constant symmetric Q (n x n) (eqn 29)."""
        Q = np.asarray(Q, dtype=float)
        if Q.shape != (self.n_joints, self.n_joints):
            raise ValueError(f'Q must be {self.n_joints}x{self.n_joints}, got {Q.shape}')
        if not np.allclose(Q, Q.T):
            raise ValueError('Q must be symmetric')
        return np.kron(Q, self.gram)

    # ------------------------------------------------------- trajectories of theta
    def check_theta(self, theta):
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.dim,):
            raise ValueError(f'theta must have {self.dim} elements, got shape {theta.shape}')
        if not np.all(np.isfinite(theta)):
            raise ValueError('theta must be finite')
        return theta

    def coefficients(self, theta):
        """theta as a (n_joints, size) matrix, one row per joint."""
        return self.check_theta(theta).reshape(self.n_joints, self.size)

    def acceleration(self, theta, t):
        """u(theta, t) = S(t) theta [rad/s^2], shape (len(t), n_joints) (eqn 6)."""
        return self.basis(t) @ self.coefficients(theta).T

    def velocity(self, theta, t, qd0):
        """qd(t) = qd0 + (int S) theta [rad/s] (eqn 17)."""
        return np.asarray(qd0, dtype=float) + self.integral(t) @ self.coefficients(theta).T

    def position(self, theta, t, q0, qd0):
        """q(t) = q0 + t qd0 + (int int S) theta [rad] (eqn 18)."""
        t = self._check_times(t)
        return (np.asarray(q0, dtype=float) + t[:, None] * np.asarray(qd0, dtype=float)
                + self.double_integral(t) @ self.coefficients(theta).T)

    def state_map(self, t):
        """Matrices (A, B) with q(t) = q0 + t qd0 + B theta and qd(t) = qd0 + A theta.

        For several times the rows are time-major: row ``k n + i`` is joint i at t_k.
        """
        identity = np.eye(self.n_joints)

        def stacked(values):  # (len(t), size) -> (len(t) n, d)
            return np.einsum('ij,km->kijm', identity, values).reshape(-1, self.dim)
        return stacked(self.integral(t)), stacked(self.double_integral(t))

    @cached_property
    def endpoint_matrix(self):
        """B (n x d) with q_T = q0 + T qd0 + B theta (eqn 18)."""
        return self.state_map(self.T)[1]

    # ------------------------------------------------------------ curve fitting
    def fit(self, t, u, weights=None):
        """Least-squares theta for sampled accelerations u (len(t) x n) (eqn 14).

        ``weights`` are quadrature weights [s]; without them the samples are equally weighted.
        For a basis orthogonal with weight 1 this equals the projection of eqn 15.
        """
        t = self._check_times(t)
        u = np.asarray(u, dtype=float)
        if u.shape != (len(t), self.n_joints) or not np.all(np.isfinite(u)):
            raise ValueError(f'u must be a finite array of shape ({len(t)}, {self.n_joints})')
        w = np.ones(len(t)) if weights is None else np.asarray(weights, dtype=float)
        f = self.basis(t) * np.sqrt(w)[:, None]
        coefficients, *_ = np.linalg.lstsq(f, u * np.sqrt(w)[:, None], rcond=None)
        return coefficients.T.reshape(-1)

    def project(self, signal):
        """theta minimizing int_0^T |signal(t) - u(theta, t)|^2 dt for a callable signal."""
        t, w = self.quadrature(nodes_per_panel=self.size + 2 * _QUADRATURE_EXTRA_NODES)
        moments = (self.basis(t) * w[:, None]).T @ np.asarray(signal(t), dtype=float)
        return np.linalg.solve(self.gram, moments).T.reshape(-1)


def transform(source, target):
    """The transform P_AB taking theta of ``source`` to ``target`` (§3.2), and its residual.

    P minimizes int_0^T |S_A theta - S_B P theta|^2 for every theta; it is exact (residual
    0) when span(source) is contained in span(target). The residual is the worst relative
    L2 error over the source's basis functions.
    """
    if source.n_joints != target.n_joints or not np.isclose(source.T, target.T):
        raise ValueError(f'structures {source.key} and {target.key} differ in joints or T')
    t, w = target.quadrature(extra_breakpoints=source.breakpoints(),
                             nodes_per_panel=max(source.size, target.size)
                             + _QUADRATURE_EXTRA_NODES)
    fa, fb = source.basis(t), target.basis(t)
    cross = (fb * w[:, None]).T @ fa
    block = np.linalg.solve((fb * w[:, None]).T @ fb, cross)
    error = fa - fb @ block
    norms = np.sqrt(w @ fa ** 2)
    residual = float(np.max(np.sqrt(w @ error ** 2) / norms))
    return np.kron(np.eye(source.n_joints), block), residual


SIMILARITY_TOLERANCE = 1e-8


def is_similar(learned, new, tol=SIMILARITY_TOLERANCE):
    """Definition 1: ``new`` is similar to ``learned`` when span(learned) lies in span(new)."""
    try:
        return transform(learned, new)[1] < tol
    except ValueError:
        return False


def structurally_equal(a, b, tol=SIMILARITY_TOLERANCE):
    """Definition 2: each structure is similar to the other."""
    return is_similar(a, b, tol) and is_similar(b, a, tol)
