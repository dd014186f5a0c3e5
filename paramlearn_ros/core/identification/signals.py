"""A record's signals as the regression takes them: as recorded, resampled, or filtered as a
controller would (zero-phase Savitzky-Golay), and the recorded command's rates through a
first-order actuator lag. Pure numpy and scipy."""

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter, savgol_coeffs, savgol_filter


LAG_CANDIDATES = tuple(0.002 * 1.2 ** k for k in range(21))  # [s] lags regressed, 2-77 ms
SIGNALS = ('raw', 'midpoint', 'filtered')  # the treatments of a record (regression's doc)
LAG_SUBSTEPS = 10  # the lag integrated over a tenth of the samples' spacing: the cubic
# spline of the command is within 1e-3 of linear there at the records' 10 ms


# ------------------------------------------------------------ signals
def _uniform(t, values):
    """``values`` (rows at times ``t``) linearly resampled on a uniform grid of as many rows."""
    grid = np.linspace(t[0], t[-1], len(t))
    if np.allclose(np.diff(t), grid[1] - grid[0], rtol=1e-6, atol=0.0):
        return grid, values
    return grid, np.column_stack([np.interp(grid, t, column) for column in values.T])


def _window_samples(t, window):
    """Odd number of samples in ``window`` [s] (at least 5), or None when the record is too
    short to drop half a window at each end and keep one."""
    step = (t[-1] - t[0]) / (len(t) - 1)
    samples = max(5, int(round(window / step)) | 1)
    return samples if len(t) >= 2 * samples else None


def raw_signals(record):
    """(t [s], q [rad], qd [rad/s], qdd [rad/s^2], tau [N m]) of a simulation.TrialRecord as
    recorded, checked; the last row (the final state with the previous torque) left out."""
    t = np.asarray(record.t, dtype=float)
    arrays = [np.asarray(getattr(record, name), dtype=float)
              for name in ('q', 'qd', 'qdd', 'tau')]
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError('a record needs at least two rows at strictly increasing times')
    width = arrays[0].shape[1] if arrays[0].ndim == 2 else -1
    if any(a.shape != (len(t), width) for a in arrays):
        raise ValueError('record q, qd, qdd and tau must have one row per time')
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise ValueError('a record must be finite')
    return (t[:-1], *(a[:-1] for a in arrays))


def lag_rates(t, tau, held, lags=LAG_CANDIDATES):
    """(tau - tau_a) / L [N m/s] (rows at times ``t``, one column per lag ``L`` [s] of
    ``lags``: shape (K, n, len(lags))) of the torque ``tau_a`` that an actuator with the
    first-order lag ``L tau_a' + tau_a = tau`` applies when commanded ``tau`` [N m], from
    ``tau_a = held`` [N m] (the torque holding the arm before the trial), the command between
    its samples the cubic spline through them: integrated exactly for the command linear
    over each tenth of the samples' spacing. The command is ``tau_a + L`` times this column
    of the right lag."""
    lags = np.asarray(lags, dtype=float)
    if len(t) < 2:
        return np.zeros(tau.shape + (len(lags),))
    fine_step = float(np.min(np.diff(t))) / LAG_SUBSTEPS
    fine = t[0] + fine_step * np.arange(int(np.floor((t[-1] - t[0]) / fine_step + 1e-9)) + 1)
    command = CubicSpline(t, tau, axis=0)(fine)
    at = np.clip((t - t[0]) / fine_step, 0, len(fine) - 1)  # the samples on the fine grid
    below = np.minimum(np.floor(at + 1e-9).astype(int), len(fine) - 2)
    part = (at - below)[:, None]
    held = np.asarray(held, dtype=float)
    rates = np.empty(tau.shape + (len(lags),))
    for i, lag in enumerate(lags):
        a = np.exp(-fine_step / lag)
        # exact for a linear command: y+ = a y + (1 - a) u + ramp (u+ - u)
        ramp = 1.0 - lag * (1.0 - a) / fine_step
        b, state = [ramp, 1.0 - a - ramp], held - ramp * command[0]
        applied = lfilter(b, [1.0, -a], command, axis=0, zi=state[None, :])[0]
        sampled = (1.0 - part) * applied[below] + part * applied[below + 1]
        rates[..., i] = (tau - sampled) / lag
    return rates


def filtered_signals(record, held, smoothing=0.15, rates=None):
    """(q, qd, qdd, tau, lag rates, gain) of a record as a controller would estimate them:
    q smoothed and differentiated by a zero-phase cubic Savitzky-Golay filter over
    ``smoothing`` [s] (after linear resampling on a uniform grid if need be), tau and its
    :func:`lag_rates` (``held`` [N m] the torque applied before the trial) filtered alike
    (both sides of the dynamics see the same filter), half a window dropped at each end;
    ``gain`` is the smoother's white-noise variance gain (sum of its squared coefficients).
    ``rates``: the record's :func:`lag_rates` at its own samples when the caller has them
    (used where the samples are uniform already). A record too short for the window is
    returned as recorded, gain 1."""
    t, q, qd, qdd, tau = raw_signals(record)
    samples = _window_samples(t, smoothing) if len(t) > 1 else None
    if samples is None:
        return q, qd, qdd, tau, lag_rates(t, tau, held) if rates is None else rates, 1.0
    grid, resampled = _uniform(t, q)
    if resampled is not q:
        rates = None  # the rates of other samples
    q, (_, tau) = resampled, _uniform(t, tau)
    step = grid[1] - grid[0]
    kept = slice(samples // 2, len(grid) - samples // 2)
    # the samples kept are those whose window lies inside the record: the filter's values
    # there do not depend on how it extends the record at its ends ('constant': none)
    q_s, qd_s, qdd_s = (savgol_filter(q, samples, 3, deriv=d, delta=step, axis=0,
                                      mode='constant')[kept] for d in range(3))
    rates = lag_rates(grid, tau, held) if rates is None else rates
    tau_s, rates = (savgol_filter(values, samples, 3, delta=step, axis=0, mode='constant')[kept]
                    for values in (tau, rates))
    gain = float(np.sum(savgol_coeffs(samples, 3) ** 2))
    return q_s, qd_s, qdd_s, tau_s, rates, gain
