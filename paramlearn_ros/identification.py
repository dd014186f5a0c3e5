"""Plant identification from trial records (issue 4; issue 7 makes it physical).

Pure numpy and Pinocchio: no ROS here.
"""

import numpy as np


class Identification:
    """Least-squares plant identification from trial records.

    Unknowns are the inertial parameters (10 per body, Pinocchio's order) and one viscous
    friction coefficient per joint [N m s/rad]. Many are not identifiable from any motion
    (or not from the motions seen so far); a ridge towards the nominal values keeps them
    there: ``min |A x - tau|^2 + sum_j w_j (x_j - x_nom_j)^2`` with
    ``w_j = regularisation * (|A_j|^2 + mean_k |A_k|^2)``.
    """

    def __init__(self, nominal, regularisation=1e-10):
        if not regularisation > 0:
            raise ValueError('regularisation must be positive')
        self.nominal = nominal
        self.regularisation = float(regularisation)
        self.x_nominal = np.concatenate([nominal.inertial_parameters(),
                                         nominal.viscous_friction])
        size = len(self.x_nominal)
        self._normal = np.zeros((size, size))
        self._moment = np.zeros(size)
        self.samples = 0

    def rows(self, q, qd, qdd):
        """The regressor rows [Y(q, qd, qdd), diag(qd)] of one sample (n x (10 n_b + n))."""
        return np.hstack([self.nominal.regressor(q, qd, qdd), np.diag(qd)])

    def add(self, record):
        """Add a simulation.TrialRecord; its last row (the final state, with the previous
        step's torque held) is left out."""
        count = len(record.t) - 1
        if count < 1:
            raise ValueError('a record needs at least two rows')
        for k in range(count):
            A = self.rows(record.q[k], record.qd[k], record.qdd[k])
            self._normal += A.T @ A
            self._moment += A.T @ record.tau[k]
        self.samples += count

    def estimate(self):
        """(inertial parameters, viscous friction) of the regularised least squares."""
        if self.samples == 0:
            raise ValueError('no data: add a trial record first')
        column_energy = np.diag(self._normal)
        weight = self.regularisation * (column_energy + np.mean(column_energy))
        x = np.linalg.solve(self._normal + np.diag(weight),
                            self._moment + weight * self.x_nominal)
        split = len(x) - self.nominal.nq
        return x[:split], x[split:]

    def model(self):
        """The identified plant as a RobotModel."""
        inertial, friction = self.estimate()
        return self.nominal.with_inertial_parameters(inertial, friction)
