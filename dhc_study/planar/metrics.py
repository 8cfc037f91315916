r"""Table I metrics of the paper, per trial, vectorised over trials.

Definitions used (the paper gives only the formulas in Table I's header):

* **steady state** :math:`x_{steady}`: per axis (y, z), the mean of the position over the last
  ``ss_window`` samples of the run.
* **steady-state error** ``sse_y``, ``sse_z``: :math:`|x_{desired} - x_{steady}|` per axis.
* **settling time** :math:`T_s`: per axis, the first time after which the position stays
  inside the band :math:`|x/x_{steady} - 1| < 0.02` (2 % of the final value, as
  :func:`control.step_info` defines it for a step from 0); the trial's :math:`T_s` is the
  larger of the two axes.
* **overshoot**: per axis :math:`\max(0, x_{max} - x_{steady}) / |x_{steady}|` with
  :math:`x_{max}` the largest position reached (the step is in +y and +z), i.e.
  :func:`control.step_info`'s ``Overshoot`` / 100; the trial's value is the larger of the two.
* **total control effort** :math:`\Sigma|u|`: the sum over samples :math:`0 \le k < k_s` (until
  settled) of :math:`|u_{1,k} - m_{ff} g| + |u_{2,k}|`, the controller's deviation input in
  N and N m (the :math:`u_2` term is of order :math:`10^{-6}` and matters little).
* **stable**: all states finite, :math:`|y|, |z| <` ``bound`` throughout, the last
  ``ss_window`` samples inside the 2 % band of each axis (the run has settled), and the
  final pitch below ``bound`` rad. An unstable (diverged) trial gets NaN metrics.
"""
from __future__ import annotations

import numpy as np

__all__ = ["settling", "trial_metrics", "tracking_metrics"]


def settling(t, y, final, threshold: float = 0.02):
    """Settling index and time of signals ``y`` (..., T) about ``final`` (...), step_info's rule.

    Returns ``(index, time)``; index ``T`` (time NaN) when never settled inside the record.

    Parameters
    ----------
    t : array_like, shape (T,)
        Sample times (s).
    y : array_like, shape (..., T)
        Signals.
    final : array_like, shape (...)
        Final values.
    threshold : float, default 0.02
        Relative band (2 %).
    """
    y = np.asarray(y, float)
    final = np.asarray(final, float)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        outside = ~(np.abs(y / final - 1.0) < threshold)
    T = y.shape[-1]
    # Last index outside the band, +1 (0 if never outside).
    rev = outside[..., ::-1]
    any_out = rev.any(axis=-1)
    last_out = T - 1 - np.argmax(rev, axis=-1)
    idx = np.where(any_out, last_out + 1, 0)
    tt = np.asarray(t, float)
    time = np.where(idx < T, tt[np.minimum(idx, T - 1)], np.nan)
    return idx, time


def trial_metrics(t, X, U, target, ss_window: int = 20, threshold: float = 0.02,
                  bound: float = 1e3, require_settled: bool = True):
    """Table I metrics for a batch of trials.

    Parameters
    ----------
    t : ndarray, shape (T,)
        Sample times (s) of the states ``X[:, k]`` (k = 0..T-1).
    X : ndarray, shape (N, T, 6)
        State trajectories.
    U : ndarray, shape (N, T, 2)
        Deviation inputs :math:`[u_1 - m_{ff} g, u_2]` applied at each sample.
    target : sequence of 2 floats
        Desired position [y_d, z_d].
    ss_window : int, default 20
        Samples averaged for the steady state (and required inside the band for "stable").
    threshold : float, default 0.02
    bound : float, default 1e3
        Divergence bound on |y|, |z| (m) and the final |phi| (rad).
    require_settled : bool, default True
        Count a bounded trial that has not settled into the band by the end as unstable (Table I's
        definition). False: every bounded trial gets its metrics (used to read the steady state
        before convergence, one reading of the paper's numbers).

    Returns
    -------
    dict of ndarray, shape (N,)
        ``stable, diverged, settling_time, effort, sse_y, sse_z, overshoot, end_error_m`` (the distance
        from the target at the last sample, inf once non-finite). ``stable`` is False for a
        trial that diverged *or* did not settle into the band by the end; ``diverged`` marks the first
        (non-finite, or beyond ``bound``).
    """
    X = np.asarray(X, float)
    U = np.asarray(U, float)
    N, T, _ = X.shape
    pos = X[:, :, :2]                                       # (N, T, 2)
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(U), axis=(1, 2))
        bounded = finite & (np.nanmax(np.abs(np.nan_to_num(pos, nan=np.inf)), axis=(1, 2)) < bound)
        xs = pos[:, -ss_window:, :].mean(axis=1)            # (N, 2)
        idx, ts = settling(t, np.moveaxis(pos, 1, 2), xs, threshold)   # (N, 2)
        settled = np.all(idx <= T - ss_window, axis=1)
        stable = bounded & (settled | (not require_settled)) & (np.abs(np.nan_to_num(X[:, -1, 2], nan=np.inf)) < bound)
        ts_trial = np.max(ts, axis=1)
        k_s = np.max(idx, axis=1)
        mag = np.abs(U[:, :, 0]) + np.abs(U[:, :, 1])
        csum = np.concatenate([np.zeros((N, 1)), np.cumsum(mag, axis=1)], axis=1)
        effort = csum[np.arange(N), np.minimum(k_s, T)]
        target = np.asarray(target, float)
        sse = np.abs(target[None, :] - xs)
        xmax = pos.max(axis=1)
        os = np.maximum(0.0, xmax - xs) / np.abs(xs)
        overshoot = os.max(axis=1)
        # Distance from the target at the last sample, for every trial (inf once non-finite): where a
        # bounded loop that never settles ends up, and the quantity that shows a loop amplifying rounding.
        end = np.hypot(pos[:, -1, 0] - target[0], pos[:, -1, 1] - target[1])
        end = np.where(finite, end, np.inf)
    nan = np.full(N, np.nan)
    # "Unstable" (Table I) is diverged *or* not settled by the end; "diverged" separates the first.
    diverged = ~(bounded & (np.abs(np.nan_to_num(X[:, -1, 2], nan=np.inf)) < bound))
    out = dict(stable=stable, diverged=diverged,
               settling_time=np.where(stable, ts_trial, nan),
               effort=np.where(stable, effort, nan),
               sse_y=np.where(stable, sse[:, 0], nan),
               sse_z=np.where(stable, sse[:, 1], nan),
               overshoot=np.where(stable, overshoot, nan), end_error_m=end)
    return out


def tracking_metrics(X, r, bound: float = 1e3, from_fraction: float = 0.5):
    """Tracking error of trajectories ``X`` (N, T+1, 6) against a position reference ``r`` (T, 2).

    Parameters
    ----------
    X : ndarray, shape (N, T+1, 6)
        States; ``X[:, k + 1]`` is the response to the reference ``r[k]``.
    r : ndarray, shape (T, 2)
        Position reference [y_r, z_r] (m).
    bound : float, default 1e3
        Divergence bound on |y|, |z| (m).
    from_fraction : float, default 0.5
        The RMS is taken over samples from this fraction of the run to its end.

    Returns
    -------
    dict of ndarray, shape (N,)
        ``rms`` (m, Euclidean position error) and ``diverged``.
    """
    X = np.asarray(X, float)
    r = np.asarray(r, float)
    pos = X[:, 1:, :2]
    with np.errstate(invalid="ignore", over="ignore"):
        diverged = ~np.all(np.isfinite(pos), axis=(1, 2)) | (np.nanmax(np.abs(np.nan_to_num(pos, nan=np.inf)),
                                                                         axis=(1, 2)) >= bound)
        k0 = int(from_fraction * r.shape[0])
        e = pos[:, k0:] - r[None, k0:]
        rms = np.sqrt(np.mean(np.sum(e * e, axis=-1), axis=1))
    return dict(rms=np.where(diverged, np.nan, rms), diverged=diverged)
