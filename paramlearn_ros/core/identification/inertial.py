"""Inertial parameters that are physical by construction: each body's pseudo-inertia
``J = [[Sigma, h], [h^T, m]]`` as ``L0 E E^T L0^T`` (a log-Cholesky parameterization
relative to the nominal body, Rucker & Wensing 2022), 10 parameters per body in
Pinocchio's order. Pure numpy."""

import numpy as np


_BODY = 10  # inertial parameters per body
_LOWER = np.tril_indices(4, -1)  # strictly lower entries of E, after the 4 log-diagonals


# ------------------------------------------------------------ pseudo-inertia
def pseudo_inertia(parameters):
    """The 4 x 4 pseudo-inertia J [kg, kg m, kg m^2] of one body's 10 inertial parameters
    ``[m, mc_x, mc_y, mc_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (I about the body frame's
    origin, Pinocchio's order); several bodies (..., 10) give (..., 4, 4)."""
    parameters = np.asarray(parameters, dtype=float)
    m, hx, hy, hz, ixx, ixy, iyy, ixz, iyz, izz = np.moveaxis(parameters, -1, 0)
    half = 0.5 * (ixx + iyy + izz)
    J = np.empty(parameters.shape[:-1] + (4, 4))
    J[..., 0, 0], J[..., 1, 1], J[..., 2, 2] = half - ixx, half - iyy, half - izz
    J[..., 0, 1] = J[..., 1, 0] = -ixy
    J[..., 0, 2] = J[..., 2, 0] = -ixz
    J[..., 1, 2] = J[..., 2, 1] = -iyz
    J[..., :3, 3] = J[..., 3, :3] = np.stack([hx, hy, hz], axis=-1)
    J[..., 3, 3] = m
    return J


def inertial_from_pseudo(J):
    """The 10 inertial parameters of a pseudo-inertia (the inverse of :func:`pseudo_inertia`);
    also maps a pseudo-inertia's derivative to the parameters' (the map is linear). ``J``
    may hold several (..., 4, 4): the parameters are then (..., 10)."""
    J = np.asarray(J, dtype=float)
    sigma = J[..., :3, :3]
    trace = sigma[..., 0, 0] + sigma[..., 1, 1] + sigma[..., 2, 2]
    return np.stack([J[..., 3, 3], J[..., 0, 3], J[..., 1, 3], J[..., 2, 3],
                     trace - sigma[..., 0, 0], -sigma[..., 0, 1], trace - sigma[..., 1, 1],
                     -sigma[..., 0, 2], -sigma[..., 1, 2], trace - sigma[..., 2, 2]], axis=-1)


def is_physical(parameters, tolerance=0.0):
    """True when every body's pseudo-inertia is positive definite (smallest eigenvalue above
    ``tolerance`` times its largest)."""
    parameters = np.asarray(parameters, dtype=float)
    if parameters.ndim != 1 or len(parameters) % _BODY:
        raise ValueError('need 10 inertial parameters per body')
    for body in parameters.reshape(-1, _BODY):
        eigenvalues = np.linalg.eigvalsh(pseudo_inertia(body))
        if not eigenvalues[0] > tolerance * eigenvalues[-1]:
            return False
    return True


def _nominal_factor(parameters):
    """Lower Cholesky factor of a body's pseudo-inertia, eigenvalues floored at 1e-9 of the
    largest (a nominal body may be degenerate: a point mass or a zero-mass link)."""
    eigenvalues, vectors = np.linalg.eigh(pseudo_inertia(parameters))
    floor = max(1e-9 * eigenvalues[-1], 1e-12)
    return np.linalg.cholesky((vectors * np.maximum(eigenvalues, floor)) @ vectors.T)


_ROWS = np.concatenate([np.arange(4), _LOWER[0]])  # the entry of E each coordinate sets
_COLUMNS = np.concatenate([np.arange(4), _LOWER[1]])


def _body_parameters(factor, theta):
    """Inertial parameters (10) of ``J = L0 E E^T L0^T`` and their 10 x 10 derivative: the
    coordinate setting E's entry (i, j) (its log for a diagonal one) moves ``C = L0 E`` by
    ``L0[:, i] e_j^T`` times ``dE_ij``, so J by that outer product with ``C[:, j]``,
    symmetrised. Several bodies at once: ``factor`` (..., 4, 4), ``theta`` (..., 10)."""
    exponent = np.exp(theta[..., :4])
    E = np.zeros(theta.shape[:-1] + (4, 4))
    E[..., range(4), range(4)] = exponent
    E[(...,) + _LOWER] = theta[..., 4:]
    C = factor @ E
    step = np.concatenate([exponent, np.ones(theta.shape[:-1] + (6,))], axis=-1)  # dE_ij
    moved = (np.swapaxes(factor[..., _ROWS] * step[..., None, :], -1, -2)[..., None]
             * np.swapaxes(C[..., _COLUMNS], -1, -2)[..., None, :])
    gradient = np.swapaxes(inertial_from_pseudo(moved + np.swapaxes(moved, -1, -2)), -1, -2)
    return inertial_from_pseudo(C @ np.swapaxes(C, -1, -2)), gradient


def _body_coordinates(factor, parameters):
    """The log-Cholesky coordinates (..., 10) of inertial parameters (..., 10) relative to
    the nominal factors ``factor`` (..., 4, 4): the inverse of :func:`_body_parameters`;
    NaN where a body's pseudo-inertia is not positive definite."""
    parameters = np.asarray(parameters, dtype=float)
    relative = np.linalg.solve(factor, np.swapaxes(np.linalg.solve(
        factor, pseudo_inertia(parameters)), -1, -2))  # L0^-1 J L0^-T
    relative = 0.5 * (relative + np.swapaxes(relative, -1, -2))
    try:
        E = np.linalg.cholesky(relative)
    except np.linalg.LinAlgError:  # some body is not PD: those get NaN
        E = np.full(relative.shape, np.nan)
        flat, out = relative.reshape(-1, 4, 4), E.reshape(-1, 4, 4)
        for i, body in enumerate(flat):
            try:
                out[i] = np.linalg.cholesky(body)
            except np.linalg.LinAlgError:
                pass
    diagonal = np.diagonal(E, axis1=-2, axis2=-1)
    with np.errstate(invalid='ignore'):
        return np.concatenate([np.log(diagonal), E[(...,) + _LOWER]], axis=-1)
