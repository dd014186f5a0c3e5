"""Shared references for the core tests: the paper's example and independent formulas.

Nothing here calls the code under test except :func:`paper_setup`, which builds the
example from ``config/planar4.yaml`` as the product does.
"""

import functools
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest
from scipy import special

from paramlearn_ros.core.structure.basis import LAGUERRE_SPAN
from paramlearn_ros.core.config import build_setup, config_path, node_parameters, resolve_urdf

# The paper's example (Lunde & Balchen 1989, §5).
THETA0 = np.array([-1, -1, -1, 1, 1, 1, -1, -1, -1, 1, 1, 1], dtype=float)
THETA0_ENDPOINT = np.array([1.89, -0.74])
TABLE2_GOALS = ((2.0, 1.5), (2.0, 1.0), (1.5, 1.2), (1.0, 1.5), (1.5, 1.8))
REFERENCE_COSTS = (6.942, 4.686, 2.650, 2.742, 5.582)


@functools.lru_cache(maxsize=None)
def paper_setup():
    """The TaskSetup of config/planar4.yaml (robot, monomial 3, q0, Q = diag(4, 3, 2, 1))."""
    return build_setup(node_parameters('planar4.yaml', 'learner'))


def spatial_setup(config):
    """(TaskSetup, learner parameters) of a spatial arm's params file; the test is skipped
    when its URDF package (example-robot-data) is not installed."""
    values = node_parameters(config, 'learner')
    try:
        resolve_urdf(values['urdf'])
    except ValueError:
        pytest.skip("example-robot-data is not installed (pip install '.[robots]')")
    return build_setup(values), values


def planar4_urdf():
    return config_path('urdf/planar4.urdf')


def urdf_links_and_joints(path):
    """Masses, z inertias and joint limits read straight from the URDF text."""
    root = ElementTree.parse(path).getroot()
    links = {}
    for link in root.iter('link'):
        inertial = link.find('inertial')
        if inertial is not None:
            links[link.get('name')] = (float(inertial.find('mass').get('value')),
                                       float(inertial.find('inertia').get('izz')),
                                       float(inertial.find('origin').get('xyz').split()[0]))
    joints = {}
    for joint in root.iter('joint'):
        limit = joint.find('limit')
        if limit is not None:
            joints[joint.get('name')] = {key: float(limit.get(key)) for key in
                                         ('lower', 'upper', 'effort', 'velocity')}
    return links, joints


# ------------------------------------------------------------ planar arm, closed form
def planar_fk(q, lengths=1.0):
    """Tip of a planar serial arm: p = sum_k l_k (cos phi_k, sin phi_k), phi_k = sum q_i."""
    phi = np.cumsum(q)
    lengths = np.broadcast_to(lengths, phi.shape)
    return np.array([lengths @ np.cos(phi), lengths @ np.sin(phi)])


def planar_jacobian(q, lengths=1.0):
    """dp/dq of :func:`planar_fk`: column j sums the links from j outward."""
    phi = np.cumsum(q)
    lengths = np.broadcast_to(lengths, phi.shape)
    n = len(q)
    jac = np.zeros((2, n))
    for j in range(n):
        jac[0, j] = -lengths[j:] @ np.sin(phi[j:])
        jac[1, j] = lengths[j:] @ np.cos(phi[j:])
    return jac


def planar_rod_inertia(q, masses, izz, com, lengths=1.0):
    """M(q) of planar links from the kinetic energy of each link (point COM + spin).

    Link k has length l_k, mass m_k at distance com_k along it, and inertia izz_k about
    its COM.
    """
    phi = np.cumsum(q)
    n = len(q)
    inertia = np.zeros((n, n))
    for k in range(n):
        arms = np.where(np.arange(n) < k, lengths, 0.0)
        arms[k] = com[k]
        jac_com = np.zeros((2, n))
        for j in range(k + 1):
            jac_com[0, j] = -arms[j:k + 1] @ np.sin(phi[j:k + 1])
            jac_com[1, j] = arms[j:k + 1] @ np.cos(phi[j:k + 1])
        spin = (np.arange(n) <= k).astype(float)
        inertia += masses[k] * jac_com.T @ jac_com + izz[k] * np.outer(spin, spin)
    return inertia


def numeric_jacobian(function, x, step=1e-6):
    """Central differences of a vector function, one column per component of x."""
    x = np.asarray(x, dtype=float)
    columns = []
    for i in range(len(x)):
        delta = np.zeros_like(x)
        delta[i] = step
        columns.append((np.asarray(function(x + delta)) - np.asarray(function(x - delta)))
                       / (2 * step))
    return np.stack(columns, axis=-1)


# -------------------------------------------------------------- basis, by the book
def reference_basis(family, j, t, T, size):
    """f_j(t) of Table 1 on [0, T], from scipy.special and textbook formulas."""
    t = np.asarray(t, dtype=float)
    s = t / T
    if family == 'monomial':
        return t ** j
    if family == 'legendre':
        return special.eval_legendre(j, 2 * s - 1)
    if family == 'chebyshev':
        return special.eval_chebyt(j, 2 * s - 1)
    if family == 'laguerre':
        x = LAGUERRE_SPAN * s
        return np.exp(-x / 2) * special.eval_laguerre(j, x)
    if family == 'fourier':
        harmonic = (j + 1) // 2
        if harmonic == 0:
            return np.ones_like(t)
        trig = np.cos if j % 2 == 1 else np.sin
        return trig(2 * np.pi * harmonic * t / T)
    if family == 'blockpulse':
        h = T / size
        return ((t >= j * h) & ((t < (j + 1) * h) | ((j == size - 1) & (t <= T)))).astype(float)
    if family == 'minjerk':
        return (j + 2) * (j + 1) * s ** j / T ** 2
    if family == 'resttorest':  # d/ds [s^(j+1) (1-s)^2] / T^2, by the product rule
        return ((j + 1) * s ** j * (1 - s) ** 2 - 2 * s ** (j + 1) * (1 - s)) / T ** 2
    raise ValueError(family)
