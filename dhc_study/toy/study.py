r"""The paper's toy example: the Monte Carlo runner (trials into one tidy table).

System (the paper's): :math:`\xi_{k+1} = A\xi_k + B u_k`, :math:`A = [[1, 2], [3, 4]]`,
:math:`B = [1, 0.7]^T`, :math:`\xi_1 = [0.01, 0.01]^T`. Each trial observes
:math:`\tilde\xi_i = \xi_i + \sigma z_i`, :math:`z_i \sim N(0, I)` for :math:`i = 1..M` (``n_snapshots``);
:math:`\Xi` and :math:`\Xi_P` are the first and last :math:`M-1` columns of the *same* noisy
trajectory, so :math:`\delta\Xi` and :math:`\delta\Xi_P` share :math:`M-2` columns. Inputs are noise free.

Random draws (all from one :class:`numpy.random.Generator` seeded by ``seed``):

* the input: by default a fresh :math:`u_k \sim N(0, 1)` sequence per trial (``input_kind``), so
  every verdict is over input draws, not about one input sequence;
* the noise: one standard-normal array :math:`z` per trial, scaled by each :math:`\sigma`
  (common random numbers: the curves against :math:`\sigma` are smooth, and per-trial slopes exist);
* the same inputs and noise serve every :math:`M` (a shorter trajectory is the start of a longer
  one), so trials at :math:`M = 4` and :math:`M = 8` are paired.

:func:`run_trials` returns one row per (M, sigma, trial); :mod:`dhc_study.toy.report` turns it into
tables, figures and headlines. :func:`cor24_search` looks for problems that satisfy Cor. 2.4's
hypothesis and violate its bound.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .._checks import as_finite_array, check_choice, check_int, check_positive, check_sigmas
from ..method.bounds import NORMS, dmdc_bounds, matrix_norm
from ..method.dmdc import dmdc, tls_dmdc

__all__ = ["PAPER_A", "PAPER_B", "PAPER_X0", "PAPER_SIGMAS", "PAPER_N_TRIALS", "INPUT_KINDS", "SIGMA_RANGE", "BOUNDS",
           "ToyConfig", "make_inputs", "simulate", "run_trials", "cor24_search"]

PAPER_A = np.array([[1.0, 2.0], [3.0, 4.0]])
PAPER_B = np.array([[1.0], [0.7]])
PAPER_X0 = np.array([0.01, 0.01])
PAPER_SIGMAS = np.round(np.arange(1, 21) * 0.05, 10)  # "sigma in [0.05, 1] in 0.05 increments"
PAPER_N_TRIALS = 10000                                # "a Monte Carlo simulation for 10,000 trials"
#: ``gaussian_per_trial``: a fresh N(0, 1) input sequence per trial (default);
#: ``gaussian_fixed``: one N(0, 1) sequence shared by all trials (only the noise varies);
#: ``step``: u_k = 1 (then the verdicts describe one input).
INPUT_KINDS = ("gaussian_per_trial", "gaussian_fixed", "step")
#: Accepted noise standard deviations (state units). The paper studies 0.05..1; above 1e3 the noise
#: swamps the toy's states at every trajectory length considered here by orders of magnitude and
#: nothing is learned, and values like 1e200 overflow the squared norms.
SIGMA_RANGE = (0.0, 1e3)
#: The bound families, in table order: the paper's two corollaries under three readings, and the
#: rigorous bounds (a-posteriori, a-priori, high-probability a-priori).
#: Relative size of the data change of the TLS rounding probe (:func:`run_trials`).
TLS_PROBE = 1e-13
BOUNDS = ("loose_oracle", "loose_plugin", "loose_data", "tight_oracle", "tight_plugin", "tight_data",
          "rigorous", "apriori", "apriori_hp")
_MAX_SNAPSHOTS = 40  # the unstable toy system grows ~5.4x per snapshot: beyond this, states overflow 1e30


def _check_seed(name, seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"{name} must be a non-negative integer; got {seed!r}")
    return int(seed)


def _check_grid(name, values, need) -> tuple:
    if isinstance(values, (str, bytes)) or np.ndim(values) != 1 or len(values) == 0:
        raise ValueError(f"{name} must be a non-empty list of integers in [{need}, {_MAX_SNAPSHOTS}]; got {values!r}")
    out = tuple(check_int(name, g, minimum=need, maximum=_MAX_SNAPSHOTS) for g in values)
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not repeat a value; got {list(out)}")
    return out


def _check_sigma_range(name, arr):
    lo, hi = SIGMA_RANGE
    bad = arr[(arr < lo) | (arr > hi)]
    if bad.size:
        raise ValueError(f"{name} must lie in the plausibility range [{lo:g}, {hi:g}] (state units; the paper "
                         f"uses 0.05..1); got {bad.tolist()}")


@dataclass(frozen=True)
class ToyConfig:
    """Every parameter of the toy study, validated on construction (a bad value raises ``ValueError``
    naming the parameter and what is accepted, before any work starts).

    Parameters
    ----------
    A : array_like, shape (n, n)
        System matrix (the paper's by default).
    B : array_like, shape (n, m), m >= 1
        Input matrix.
    x0 : array_like, shape (n,)
        Initial state :math:`\\xi_1`.
    sigmas : sequence of float
        Noise standard deviations, strictly increasing, within :data:`SIGMA_RANGE`.
    n_trials : int >= 2
        Trials per (M, sigma) of the main sweep.
    n_snapshots : sequence of int
        Trajectory lengths M of the main sweep (each >= n + m + 1; the paper's Algorithm 1 uses
        n + m + 1). All get the same trials (paired).
    input_kind : one of :data:`INPUT_KINDS`
        How the input is drawn.
    seed : int >= 0
        Seed of every random draw of the sweeps.
    norm : {"2", "fro"}
        Matrix norm of every ratio.
    snapshot_grid : sequence of int
        Trajectory lengths of the second sweep (one sigma).
    snapshot_sigma : float
        Noise level of the second sweep.
    snapshot_trials : int >= 2
        Trials per M of the second sweep.
    hp_delta : float in (0, 1)
        Failure probability of the high-probability a-priori bound.
    cor24_problems : int >= 0
        Random problems for the Cor. 2.4 counterexample search (0 skips it).
    cor24_seed : int >= 0
        Seed of that search.
    """

    A: np.ndarray = field(default_factory=lambda: PAPER_A.copy())
    B: np.ndarray = field(default_factory=lambda: PAPER_B.copy())
    x0: np.ndarray = field(default_factory=lambda: PAPER_X0.copy())
    sigmas: np.ndarray = field(default_factory=lambda: PAPER_SIGMAS.copy())
    n_trials: int = 10000
    n_snapshots: tuple = (4, 8)
    input_kind: str = "gaussian_per_trial"
    seed: int = 0
    norm: str = "2"
    snapshot_grid: tuple = (4, 5, 6, 7, 8, 10, 12, 14, 16)
    snapshot_sigma: float = 0.5
    snapshot_trials: int = 2000
    hp_delta: float = 0.05
    cor24_problems: int = 200000
    cor24_seed: int = 1

    def __post_init__(self):
        A = as_finite_array("A", self.A, ndim=2)
        if A.shape[0] != A.shape[1] or A.shape[0] < 1:
            raise ValueError(f"A must be a square n x n matrix with n >= 1; got shape {A.shape}")
        n = A.shape[0]
        B = as_finite_array("B", self.B)
        if B.ndim == 1:
            B = B[:, None]
        if B.ndim != 2 or B.shape[0] != n or B.shape[1] < 1:
            raise ValueError(f"B must be an n x m matrix with n = {n} rows (like A) and m >= 1 columns; "
                             f"got shape {B.shape}")
        m = B.shape[1]
        x0 = as_finite_array("x0", self.x0, ndim=1)
        if x0.shape != (n,):
            raise ValueError(f"x0 must have n = {n} entries (like A); got {x0.shape[0]}")
        sig = check_sigmas("sigmas", self.sigmas)
        _check_sigma_range("sigmas", sig)
        if np.any(np.diff(sig) <= 0):
            # The tables, the per-trial slopes and the figure read the noise levels as an increasing axis.
            raise ValueError(f"sigmas must be strictly increasing; got {sig.tolist()}")
        need = n + m + 1
        ssig = check_positive("snapshot_sigma", self.snapshot_sigma, allow_zero=True)
        _check_sigma_range("snapshot_sigma", np.array([ssig]))
        delta = float(self.hp_delta) if isinstance(self.hp_delta, numbers.Real) and not isinstance(
            self.hp_delta, bool) else None
        if delta is None or not 0 < delta < 1:
            raise ValueError(f"hp_delta must be a probability in (0, 1); got {self.hp_delta!r}")
        vals = dict(
            A=A, B=B, x0=x0, sigmas=sig,
            n_trials=check_int("n_trials", self.n_trials, minimum=2),
            n_snapshots=_check_grid("n_snapshots", np.atleast_1d(self.n_snapshots).tolist()
                                    if not isinstance(self.n_snapshots, (str, bytes)) else self.n_snapshots, need),
            input_kind=check_choice("input_kind", self.input_kind, INPUT_KINDS),
            seed=_check_seed("seed", self.seed),
            norm=check_choice("norm", str(self.norm), NORMS),
            snapshot_grid=_check_grid("snapshot_grid", self.snapshot_grid, need),
            snapshot_sigma=ssig,
            snapshot_trials=check_int("snapshot_trials", self.snapshot_trials, minimum=2),
            hp_delta=delta,
            cor24_problems=check_int("cor24_problems", self.cor24_problems, minimum=0),
            cor24_seed=_check_seed("cor24_seed", self.cor24_seed),
        )
        for k, v in vals.items():
            object.__setattr__(self, k, v)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def paper_M(self) -> int:
        """Algorithm 1's trajectory length n + m + 1 (the smallest that makes the fit unique)."""
        return self.n + self.m + 1


def make_inputs(kind: str, m: int, n_snapshots: int, n_trials: int, rng: np.random.Generator) -> np.ndarray:
    """Input sequences :math:`u_1..u_{M-1}`, shape (T, m, M - 1), T = n_trials (shared ones broadcast).

    Parameters
    ----------
    kind : one of :data:`INPUT_KINDS`
    m : int
        Number of inputs.
    n_snapshots : int
        Trajectory length M.
    n_trials : int
        Number of trials T.
    rng : numpy.random.Generator
        Source of the draws.
    """
    kind = check_choice("input_kind", kind, INPUT_KINDS)
    k = n_snapshots - 1
    # Drawn time-major and transposed, so that a longer trajectory extends a shorter one's inputs.
    if kind == "gaussian_per_trial":
        return rng.standard_normal((n_trials, k, m)).transpose(0, 2, 1)
    if kind == "gaussian_fixed":
        return np.broadcast_to(rng.standard_normal((1, k, m)).transpose(0, 2, 1), (n_trials, m, k))
    return np.ones((n_trials, m, k))


def simulate(A, B, x0, U) -> np.ndarray:
    """Clean trajectories :math:`\\xi_1..\\xi_M` for inputs U (T, m, M - 1); returns (T, n, M).

    Parameters
    ----------
    A, B : array_like
        System matrices.
    x0 : array_like, shape (n,)
        Initial state.
    U : array_like, shape (T, m, M - 1)
        Inputs.
    """
    A, B, x0, U = (np.asarray(v, float) for v in (A, B, x0, U))
    T, _, k = U.shape
    xi = np.empty((T, A.shape[0], k + 1))
    xi[:, :, 0] = x0
    for i in range(k):
        xi[:, :, i + 1] = xi[:, :, i] @ A.T + U[:, :, i] @ B.T
    return xi


def _one_length(cfg: ToyConfig, M: int, sigmas: np.ndarray, U: np.ndarray, Z: np.ndarray) -> pd.DataFrame:
    """All (sigma, trial) fits and bounds at trajectory length M, from the shared draws U and Z."""
    A, B = cfg.A, cfg.B
    n, m = cfg.n, cfg.m
    S, T = sigmas.size, U.shape[0]
    Um = U[:, :, : M - 1]
    xi = simulate(A, B, cfg.x0, Um)                              # (T, n, M)
    noise = sigmas[:, None, None, None] * Z[None, :, :, :M]      # (S, T, n, M), common random numbers
    obs = xi[None] + noise
    Uf = Um[None]
    fit = dmdc(obs[..., :-1], Uf, obs[..., 1:])
    clean = dmdc(xi[:, :, :-1], Um, xi[:, :, 1:])
    G = np.concatenate([A, B], axis=1)
    b = dmdc_bounds(xi[None, :, :, :-1], Uf, xi[None, :, :, 1:], noise[..., :-1], noise[..., 1:], G, fit.G,
                    norm=cfg.norm, sv_clean=clean.singular_values[None], sv_noisy=fit.singular_values,
                    noise_sigma=sigmas[:, None], hp_delta=cfg.hp_delta)
    # TLS equals LS when k = n + m (the projection is then the identity): skip the work there.
    G_tls = tls_dmdc(obs[..., :-1], Uf, obs[..., 1:]).G if M - 1 > n + m else fit.G
    err_tls = matrix_norm(G_tls - G, cfg.norm) / matrix_norm(G, cfg.norm)
    # A rounding probe of TLS (its SVD can be ill-conditioned here): the same fit on the data changed in
    # their 13th digit, far below the noise and far above rounding. A trial whose TLS error then moves by
    # more than 1e-6 relative is rounding-sensitive (dhc_study.pipeline.rounding).
    tls_moved = np.zeros(err_tls.shape, bool)
    if M - 1 > n + m:
        wiggle = 1 + TLS_PROBE * np.random.default_rng([cfg.seed, M, 7]).standard_normal(obs.shape)
        obs_p = obs * wiggle
        e_p = matrix_norm(tls_dmdc(obs_p[..., :-1], Uf, obs_p[..., 1:]).G - G, cfg.norm) / matrix_norm(G, cfg.norm)
        tls_moved = ~(np.abs(e_p - err_tls) <= 1e-6 * np.abs(err_tls))
    # Relative noise: noise norm over clean-data norm, both over all M observed snapshots (Frobenius).
    eps = (sigmas[:, None] * np.sqrt(np.einsum("tij,tij->t", Z[:, :, :M], Z[:, :, :M]))[None]
           / np.sqrt(np.einsum("tij,tij->t", xi, xi))[None])
    cols = {
        "n_snapshots": np.full(S * T, M), "sigma": np.repeat(sigmas, T), "trial": np.tile(np.arange(T), S),
        "rel_noise": eps.ravel(), "error": b.error.ravel(), "error_tls": err_tls.ravel(),
        "tls_rounding_sensitive": np.broadcast_to(tls_moved, err_tls.shape).ravel(),
    }
    for name in BOUNDS:
        cols[name] = getattr(b, name).ravel()
    for name in ("rigorous_rounding", "kappa_clean", "kappa_noisy", "tan_theta_clean", "tan_theta_noisy", "eta", "first_order_ok", "ds_over_dH",
                 "sigma_hat", "zhat_norm"):
        cols[name] = getattr(b, name).ravel()
    cols["full_rank"] = fit.full_rank.ravel()
    for i in range(n):
        for j in range(n + m):
            cols[f"g{i}{j}"] = fit.G[..., i, j].ravel()
            cols[f"tls_g{i}{j}"] = np.broadcast_to(G_tls[..., i, j], (S, T)).ravel()
    return pd.DataFrame(cols)


def run_trials(cfg: ToyConfig, lengths=None, sigmas=None, n_trials: int | None = None) -> pd.DataFrame:
    """The Monte Carlo: every (M, sigma, trial) is one LS fit, one TLS fit and every bound, vectorised.

    Parameters
    ----------
    cfg : ToyConfig
        The validated parameters.
    lengths : sequence of int, optional
        Trajectory lengths; default ``cfg.n_snapshots`` (use ``cfg.snapshot_grid`` for the second sweep).
    sigmas : sequence of float, optional
        Noise levels; default ``cfg.sigmas``.
    n_trials : int, optional
        Trials; default ``cfg.n_trials``.

    Returns
    -------
    pandas.DataFrame
        One row per (n_snapshots, sigma, trial): ``rel_noise`` (the relative noise
        :math:`\\varepsilon = \\|\\sigma z\\|_F / \\|\\xi_{1..M}\\|_F` of the trial), ``error`` (LS) and
        ``error_tls`` with ``tls_rounding_sensitive`` (its rounding probe moved it), every bound of
        :data:`BOUNDS`, the diagnostics of :class:`~dhc_study.method.bounds.DMDcBounds` (with
        ``rigorous_rounding``), ``full_rank`` and the estimates ``g{i}{j}`` (LS) and ``tls_g{i}{j}``
        (entries of :math:`[\\hat A\\;\\hat B]`).
    """
    if not isinstance(cfg, ToyConfig):
        raise ValueError(f"cfg must be a ToyConfig; got {type(cfg).__name__}")
    need = cfg.paper_M
    lengths = cfg.n_snapshots if lengths is None else _check_grid("lengths", list(lengths), need)
    sig = cfg.sigmas if sigmas is None else check_sigmas("sigmas", sigmas)
    _check_sigma_range("sigmas", sig)
    T = cfg.n_trials if n_trials is None else check_int("n_trials", n_trials, minimum=2)
    rng = np.random.default_rng(cfg.seed)
    Mmax = max(lengths)
    U = make_inputs(cfg.input_kind, cfg.m, Mmax, T, rng)       # inputs first, then the noise
    Z = rng.standard_normal((T, Mmax, cfg.n)).transpose(0, 2, 1)  # time-major: nested across M
    return pd.concat([_one_length(cfg, M, sig, U, Z) for M in lengths], ignore_index=True)


def cor24_search(n_problems: int, seed: int, k_range=(2, 6), log10_scale=(-1.0, 1.0)) -> pd.DataFrame:
    """Random n = m = 1 problems that satisfy Cor. 2.4's hypothesis exactly, with the bound and the error.

    Each problem draws :math:`\\Xi, U \\sim N(0, 1)` (1 x k each, k uniform in ``k_range``),
    :math:`[a\\; b] \\sim N(0, I)`, :math:`\\Xi_P = a\\Xi + bU` (consistent clean data), a noise
    :math:`\\delta\\Xi` of scale :math:`10^{c}`, :math:`c` uniform in ``log10_scale``, and a :math:`\\delta\\Xi_P` of random
    direction rescaled so that :math:`\\|\\delta\\Xi_P\\| = \\|\\delta\\Xi\\|` exactly (Cor. 2.4's hypothesis).
    Everything in the spectral norm (for 1-row matrices it is the vector 2-norm).

    Parameters
    ----------
    n_problems : int >= 1
        Number of random problems.
    seed : int >= 0
        Seed of the draws.
    k_range : (int, int)
        Smallest and largest number of snapshot pairs (k >= 2 = n + m).
    log10_scale : (float, float)
        Range of the decimal logarithm of the noise scale (drawn uniformly per problem).

    Returns
    -------
    pandas.DataFrame
        One row per problem: ``k``, ``error``, ``tight_oracle``, ``tight_plugin``, ``rigorous``,
        ``eta`` (:math:`\\|\\delta H\\|_2/\\sigma_{\\min}(H)`) and ``hypothesis_gap``
        (:math:`|\\|\\delta s\\| - \\|\\delta H\\||/\\|\\delta H\\|`, rounding level).
    """
    n_problems = check_int("n_problems", n_problems, minimum=1)
    seed = _check_seed("seed", seed)
    lo, hi = (check_int("k_range", v, minimum=2, maximum=50) for v in k_range)
    lo_s, hi_s = (float(v) for v in log10_scale)
    if not (np.isfinite(lo_s) and np.isfinite(hi_s) and -10 <= lo_s <= hi_s <= 3):
        raise ValueError(f"log10_scale must be (low, high) with -10 <= low <= high <= 3; got {log10_scale!r}")
    rng = np.random.default_rng(seed)
    ks = rng.integers(lo, hi + 1, n_problems)
    out = []
    for k in range(lo, hi + 1):
        N = int(np.sum(ks == k))
        if N == 0:
            continue
        Xi = rng.standard_normal((N, 1, k))
        U = rng.standard_normal((N, 1, k))
        G = rng.standard_normal((N, 1, 2))
        Om = np.concatenate([Xi, U], axis=1)
        XP = G @ Om
        scale = 10.0 ** rng.uniform(lo_s, hi_s, (N, 1, 1))
        dX = scale * rng.standard_normal((N, 1, k))
        dY = rng.standard_normal((N, 1, k))
        dY *= np.linalg.norm(dX, axis=-1, keepdims=True) / np.linalg.norm(dY, axis=-1, keepdims=True)
        fit = dmdc(Xi + dX, U, XP + dY)
        b = dmdc_bounds(Xi, U, XP, dX, dY, G, fit.G)
        gap = np.abs(np.linalg.norm(dY, axis=-1) - np.linalg.norm(dX, axis=-1))[:, 0] / np.linalg.norm(dX, axis=-1)[:, 0]
        out.append(pd.DataFrame({"k": k, "error": b.error, "tight_oracle": b.tight_oracle,
                                 "tight_plugin": b.tight_plugin, "rigorous": b.rigorous, "eta": b.eta,
                                 "hypothesis_gap": gap}))
    return pd.concat(out, ignore_index=True)

