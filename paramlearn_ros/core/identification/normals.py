"""The torque regression's per-joint normal equations (:class:`Normals`): sums over samples
of each joint's regressor rows, torques and motion, each joint's Coulomb column per width,
the actuator lag's candidate columns combined into one (:func:`lag_weights`), and the least
squares they give through the data's subspace (:class:`Projection`). Sums of disjoint
samples add, so the data of any number of records take fixed memory.

Pure numpy.
"""

import bisect
import copy

import numpy as np

from .signals import LAG_CANDIDATES

# A lag column adds to a fit only where its part independent of the other columns (its
# Schur complement) exceeds this fraction of its square: below it the column lies in the
# others' span to rounding (the projections keep eigenvalues above 1e-14 of the largest)
SCHUR_RESOLVED = 1e-12


_LOG_LAGS = np.log(LAG_CANDIDATES)
_NODES = _LOG_LAGS.tolist()


def lag_weights(lag):
    """Weights over LAG_CANDIDATES' columns that give the column of ``lag`` [s]: the cubic
    Lagrange interpolation in log L on the four candidates nearest to it (in Python floats:
    the lag search evaluates it a dozen times per regression form)."""
    at = float(np.log(lag))
    first = min(max(bisect.bisect_left(_NODES, at) - 2, 0), len(_NODES) - 4)
    nodes = _NODES[first:first + 4]
    weights = np.zeros(len(_NODES))
    for i, node in enumerate(nodes):
        product = 1.0
        for j, other in enumerate(nodes):
            product *= (at - other) / (node - other) if j != i else 1.0
        weights[first + i] = product
    return weights


def residual_sums(normal, moment, energy, x, product=None):
    """Per-joint residual sum of squares [N^2 m^2] of the parameters x from the normal
    equations (n, p, p), (n, p), (n,) of the rows (floored at 0: rounding); ``product``:
    ``normal @ x`` when the caller has it."""
    product = normal @ x if product is None else product
    return np.maximum((product - 2 * moment) @ x + energy, 0.0)


class Normals:
    """Per-joint normal equations of the torque regression: sums of a a^T, a tau_j, tau_j^2
    over samples (a the joint's regressor row), and of qd_j^2 and qdd_j^2; ``independent``
    counts the samples as independent ones (a filter of noise gain g = sum c^2 correlates
    its output over about 1 / g samples). Each joint's Coulomb column (zero in the rows
    added) has ``laws`` alternatives, one per width: their sums with the rows, with
    themselves and with the torque (:meth:`with_coulomb` puts one in place). Sums of
    disjoint samples add (:meth:`plus`)."""

    ARRAYS = ('normal', 'moment', 'energy', 'qd_energy', 'qdd_energy', 'coulomb_cross',
              'coulomb_square', 'coulomb_moment')

    def __init__(self, joints, width, laws=0):
        self.normal = np.zeros((joints, width, width))
        self.moment = np.zeros((joints, width))
        self.energy = np.zeros(joints)
        self.qd_energy = np.zeros(joints)
        self.qdd_energy = np.zeros(joints)
        self.coulomb_cross = np.zeros((joints, laws, width))
        self.coulomb_square = np.zeros((joints, laws))
        self.coulomb_moment = np.zeros((joints, laws))
        self.samples = 0
        self.independent = 0.0

    def add(self, rows, tau, qd, qdd, noise_gain=1.0, coulomb=None):
        """Add regressor rows (K, n, p) with their torques (K, n), velocities and
        accelerations (K, n), filtered with the given noise gain (1 unfiltered), and each
        joint's Coulomb column for each candidate law (K, n, C; None: no candidates)."""
        by_joint = np.swapaxes(rows, 0, 1)  # (n, K, p): one product per joint
        self.normal += np.swapaxes(by_joint, 1, 2) @ by_joint
        self.moment += np.einsum('kjp,kj->jp', rows, tau)
        if coulomb is not None:
            self.coulomb_cross += np.swapaxes(np.swapaxes(coulomb, 0, 1), 1, 2) @ by_joint
            self.coulomb_square += np.sum(coulomb ** 2, axis=0)
            self.coulomb_moment += np.einsum('kjc,kj->jc', coulomb, tau)
        self.energy += np.sum(tau ** 2, axis=0)
        self.qd_energy += np.sum(qd ** 2, axis=0)
        self.qdd_energy += np.sum(qdd ** 2, axis=0)
        self.samples += len(tau)
        self.independent += len(tau) * noise_gain

    def plus(self, other):
        """The normal equations of these samples and ``other``'s."""
        merged = copy.copy(self)
        for name in self.ARRAYS:
            setattr(merged, name, getattr(self, name) + getattr(other, name))
        merged.samples = self.samples + other.samples
        merged.independent = self.independent + other.independent
        return merged

    def joints_of(self, other, joints):
        """These normal equations with the rows of ``joints`` (a mask) ``other``'s (normal
        equations of the same samples, weighted otherwise)."""
        mixed = copy.copy(self)
        for name in self.ARRAYS:
            mask = np.reshape(joints, (-1,) + (1,) * (getattr(self, name).ndim - 1))
            setattr(mixed, name, np.where(mask, getattr(other, name), getattr(self, name)))
        return mixed

    def residual_variance(self, x):
        """Per-joint mean squared residual torque [N^2 m^2] of the parameters x."""
        return residual_sums(self.normal, self.moment, self.energy, x) / max(self.samples, 1)

    def least_squares(self):
        """The linear least squares parameters of all joints' rows (minimum norm where they
        are not determined, in :class:`Projection`'s scaling)."""
        return Projection(self.normal.sum(axis=0)).solve(self.moment.sum(axis=0))

    def with_coulomb(self, first, laws):
        """These normal equations with the Coulomb column of each joint j (column ``first +
        j``, nonzero in its own rows only) that of its law ``laws[j]``."""
        chosen = copy.copy(self)
        joints = np.arange(self.normal.shape[0])
        columns = first + joints
        chosen.normal, chosen.moment = self.normal.copy(), self.moment.copy()
        chosen.normal[joints, columns, :] = self.coulomb_cross[joints, laws]
        chosen.normal[joints, :, columns] = self.coulomb_cross[joints, laws]
        chosen.normal[joints, columns, columns] = self.coulomb_square[joints, laws]
        chosen.moment[joints, columns] = self.coulomb_moment[joints, laws]
        return chosen

    def combined(self, base, weights):
        """These normal equations with the columns after the first ``base`` replaced by one,
        their combination with ``weights`` (the regressor times T^T, T = diag(I, weights))."""
        combined = copy.copy(self)
        width = base + 1
        combined.normal = np.empty(self.normal.shape[:1] + (width, width))
        combined.normal[:, :base, :base] = self.normal[:, :base, :base]
        cross = self.normal[:, :base, base:] @ weights
        combined.normal[:, :base, base] = combined.normal[:, base, :base] = cross
        combined.normal[:, base, base] = np.einsum('k,jkl,l->j', weights,
                                                   self.normal[:, base:, base:], weights)
        combined.moment = np.concatenate([self.moment[:, :base],
                                          (self.moment[:, base:] @ weights)[:, None]], axis=1)
        return combined

    def lag_fits(self, base):
        """(a function of lag weights (over the columns after the first ``base``) giving the
        relative misfit of :meth:`combined` with them, the misfits of each of those columns
        alone): the RMS residual of the :meth:`least_squares`, referred to unfiltered
        samples (its variance divided by the noise gain, so that filtering white noise alone
        does not count as a better fit), relative to the RMS torque: how well these signals
        fit the regressor at all. The columns' least squares gain over the first ``base``
        ones' is their Schur complement's, the first columns' projection made once."""
        normal, moment = self.normal.sum(axis=0), self.moment.sum(axis=0)
        projection = Projection(normal[:base, :base])
        r0 = projection.coordinates(moment[:base])
        within = projection.coordinates(normal[:base, base:])  # (k, lags)
        inner, own = within.T @ within, normal[base:, base:]
        gain = moment[base:] - within.T @ r0
        energy, fit = np.sum(self.energy), r0 @ r0
        noise = self.independent / self.samples

        def relative(extra):
            return np.sqrt(np.maximum(energy - fit - extra, 0.0) / noise / max(energy, 1e-300))

        def misfit(weights):
            square = weights @ own @ weights
            schur = square - weights @ inner @ weights
            extra = (weights @ gain) ** 2 / schur if schur > SCHUR_RESOLVED * square else 0.0
            return float(relative(extra))

        squares = np.diag(own)
        schurs = squares - np.diag(inner)
        resolved = schurs > SCHUR_RESOLVED * squares
        alone = np.where(resolved, gain ** 2 / np.where(resolved, schurs, 1.0), 0.0)
        return misfit, relative(alone)

    def law_fits(self, first, base, weights, laws, joints):
        """(The residual sum of squares [N^2 m^2] of the :meth:`least_squares` of
        :meth:`with_coulomb` ``laws`` with the Coulomb columns of ``joints`` (indices, which
        share one law in ``laws``) each law in turn, the lag's columns :meth:`combined` by
        ``weights``; each joint's own residual sum of squares with ``laws``.) One projection
        for all laws: only those columns change, their fit is the Schur complement's, and
        the parameters of ``laws`` follow from it."""
        joints = np.asarray(joints)
        law = laws[joints[0]]
        if np.any(laws[joints] != law):
            raise ValueError('the joints whose laws are tried must share one law')
        chosen = self.with_coulomb(first, laws).combined(base, weights)
        normal, moment = chosen.normal.sum(axis=0), chosen.moment.sum(axis=0)
        columns = first + joints
        others = np.setdiff1d(np.arange(len(moment)), columns)
        transform = lag_transform(base, weights, self.normal.shape[1])
        cross = (self.coulomb_cross[joints] @ transform.T)[..., others]  # (m, laws, p)
        projection = Projection(normal[np.ix_(others, others)])
        r0 = projection.coordinates(moment[others])
        within = projection.coordinates(cross.reshape(-1, len(others)).T).reshape(
            len(r0), len(joints), -1)  # (k, m, laws)
        square = self.coulomb_square[joints].T  # (laws, m)
        schur = (np.eye(len(joints)) * square[:, :, None]
                 - np.einsum('kil,kjl->lij', within, within))
        gain = self.coulomb_moment[joints].T - np.einsum('kil,k->li', within, r0)
        coefficients = np.einsum('lij,lj->li', np.linalg.pinv(schur, rcond=1e-10), gain)
        fits = (np.sum(chosen.energy) - r0 @ r0
                - np.einsum('li,li->l', coefficients, gain))
        x = np.zeros(len(moment))
        x[columns] = coefficients[law]
        x[others] = projection.solve(moment[others] - coefficients[law] @ cross[:, law])
        return fits, chosen.residual_variance(x) * self.samples


class Projection:
    """A symmetric positive semi-definite normal matrix N, scaled to a unit diagonal (D^-1 N
    D^-1 = V diag(l) V^T) and restricted to the eigenvectors of l > 1e-14 max(l): the
    subspace the data determine. ``coordinates(b)`` (r with r^T r = b^T N^+ b: R x = r for
    N x = b, R^T R = N there) and ``solve(b)`` (the minimum-norm N^+ b)."""

    def __init__(self, normal):
        scale = np.sqrt(np.diag(normal))
        scale[scale == 0] = 1.0
        eigenvalues, vectors = np.linalg.eigh(normal / np.outer(scale, scale))
        keep = eigenvalues > 1e-14 * max(eigenvalues[-1], 0.0)
        self._scale, self._vectors = scale, vectors[:, keep]
        self._root = np.sqrt(eigenvalues[keep])

    def coordinates(self, b):
        """Lambda^-1/2 V^T D^-1 b (a vector, or one column per right-hand side)."""
        scaled = b / (self._scale if np.ndim(b) == 1 else self._scale[:, None])
        root = self._root if np.ndim(b) == 1 else self._root[:, None]
        return (self._vectors.T @ scaled) / root

    def solve(self, b):
        """N^+ b for a vector b."""
        return (self._vectors @ (self.coordinates(b) / self._root)) / self._scale


def lag_transform(base, weights, width):
    """T = diag(I_base, weights) ((base + 1) x width): the lag candidates' columns combined."""
    transform = np.zeros((base + 1, width))
    transform[:base, :base] = np.eye(base)
    transform[base, base:] = weights
    return transform
