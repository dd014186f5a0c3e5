"""Identification of the robot from its trials: the signals, the inertial parameters
(log-Cholesky), the regression (:class:`~.regression.Identification`) and the validation of
what it identified."""
