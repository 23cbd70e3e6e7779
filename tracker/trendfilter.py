"""Weighted vector l1 trend filtering: piecewise-linear (order 2) or piecewise-constant (order 1) fits of
noisy trajectories whose kinks (jumps) are shared by all components (PHYSICS.md "Trajectory fitting").

The core problem, for data Y of shape (n, k)::

    minimise over X   ½ Σ_t m_t ‖y_t − x_t‖²  +  Σ_j λ w_j ‖(D X)_j‖₂

with D the order-th difference operator (n − order rows), m_t ≥ 0 data weights (0 = missing frame) and
w_j > 0 penalty weights. The group norm ties the components together, so a kink is a change of the whole
velocity vector. `trend_filter` solves it once; `fit_trend` is the full fit: noise estimate per axis, data in
noise units, λ as a cost per kink, iterative reweighting until the set of kinks is stable, least-squares
polishing with the kinks fixed and sub-frame kink times.

Solvers
-------
``"cvxpy"``
    The reference: one DPP problem per (n, k, order), compiled once and reused (Y, √m and λ·w are
    Parameters), solved by Clarabel on the data scaled to unit noise.
``"fast"``
    numba kernels (`tracker._tf_kernels`): an active-set method whose small restricted problems are solved
    by a primal–dual interior-point method with banded Newton systems (orders 1 and 2), the full-size
    interior-point method as its fallback and for other orders, and the exact O(n) dynamic programme of the
    weighted fused lasso for the scalar order-1 case.

Examples
--------
>>> import numpy as np
>>> t = np.arange(60.0)
>>> y = np.where(t < 30, t, 60 - t)[:, None] * [1.0, 0.5]      # a bounce at t = 30
>>> x = trend_filter(y + 0.01 * np.sin(t)[:, None], lam=1.0)
>>> np.flatnonzero(difference_norms(x) > 1e-3).tolist()         # one kink at frame 30 (D index 29)
[29]
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "SOLVERS",
    "TrendFit",
    "TrendFilterError",
    "difference_norms",
    "fit_trend",
    "kink_indices",
    "noise_level",
    "objective",
    "trend_filter",
]

SOLVERS = ("fast", "cvxpy")

#: Relative duality gap of the fast solvers and the cvxpy reference (Clarabel's gap and feasibility).
_RELTOL = 1e-11
_CLARABEL_TOL = 1e-10
#: Relative duality gap at which a stalled interior-point solve is still accepted (a stall seen: 5e-11).
_STALL_GAP = 1e-9
#: Cold start of the fast solver: the full-size interior point stops at this relative gap, and its rows with a
#: slope change above _COLD_REL of the largest are the active set's first knots.
_COLD_GAP = 1e-8
_COLD_REL = 1e-5


class TrendFilterError(ValueError):
    """Bad input to the trend filter; the message names the parameter and the rule."""


# --------------------------------------------------------------------------------------------------------
# validation and small helpers
# --------------------------------------------------------------------------------------------------------
def _as_data(Y) -> tuple[np.ndarray, bool]:
    y = np.asarray(Y, dtype=np.float64)
    vector = y.ndim == 2
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[1] < 1:
        raise TrendFilterError(f"Y: must have shape (n,) or (n, k), got {np.shape(Y)}")
    return y, vector


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or not 1 <= int(order) <= 3:
        raise TrendFilterError(f"order: must be 1, 2 or 3, got {order!r}")
    return int(order)


def _data_weights(mask, n: int, y: np.ndarray, order: int) -> np.ndarray:
    if mask is None:
        m = np.ones(n)
    else:
        m = np.asarray(mask)
        if m.shape != (n,):
            raise TrendFilterError(f"mask: must have shape ({n},), got {m.shape}")
        m = m.astype(np.float64)
        if not np.all(np.isfinite(m)) or np.any(m < 0):
            raise TrendFilterError("mask: must be booleans or finite data weights >= 0")
    obs = m > 0
    if not np.all(np.isfinite(y[obs])):
        raise TrendFilterError("Y: observed frames (mask > 0) must be finite; mask out the missing ones")
    if int(obs.sum()) < order:
        raise TrendFilterError(f"mask: at least order = {order} frames must be observed, got {int(obs.sum())}")
    return m


def _penalty(lam, weights, p: int) -> np.ndarray:
    try:
        lam_f = float(lam)
    except (TypeError, ValueError):
        raise TrendFilterError(f"lam: must be a number, got {lam!r}") from None
    if not (math.isfinite(lam_f) and lam_f > 0):
        raise TrendFilterError(f"lam: must be a finite number > 0, got {lam!r}")
    if weights is None:
        return np.full(p, lam_f)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (p,):
        raise TrendFilterError(f"weights: must have shape (n - order,) = ({p},), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise TrendFilterError("weights: must be finite and > 0")
    return lam_f * w


def _diff(x: np.ndarray, order: int) -> np.ndarray:
    return np.diff(x, n=order, axis=0)


def difference_norms(X, *, order: int = 2) -> np.ndarray:
    """‖(D^order X)_j‖₂ for each row j.

    Parameters
    ----------
    X : (n,) or (n, k) float ndarray
    order : int

    Returns
    -------
    (n − order,) float ndarray
    """
    x, _ = _as_data(X)
    return np.linalg.norm(_diff(x, _check_order(order)), axis=1)


def kink_indices(X, *, order: int = 2, tol: float = 1e-5) -> np.ndarray:
    """Rows j of D^order X whose norm exceeds ``tol · max(1, max_j ‖(D X)_j‖)``: the kinks (jumps) of a fit.

    A kink at row j of the second difference lies at frame j + 1; a jump at row j of the first difference
    lies between frames j and j + 1.
    """
    a = difference_norms(X, order=order)
    if a.size == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(a > tol * max(1.0, float(a.max())))


def objective(Y, X, *, lam, weights=None, mask=None, order: int = 2) -> float:
    """The trend-filter objective ½ Σ m_t ‖y_t − x_t‖² + Σ λ w_j ‖(D X)_j‖ of a candidate X."""
    y, _ = _as_data(Y)
    x, _ = _as_data(X)
    if x.shape != y.shape:
        raise TrendFilterError(f"X: must have the shape of Y {y.shape}, got {x.shape}")
    order = _check_order(order)
    m = _data_weights(mask, len(y), y, order)
    lw = _penalty(lam, weights, len(y) - order)
    r = np.where(m[:, None] > 0, y - x, 0.0)
    return float(0.5 * np.sum(m[:, None] * r * r) + lw @ np.linalg.norm(_diff(x, order), axis=1))


def noise_level(Y, *, mask=None, order: int = 2) -> np.ndarray:
    """Noise standard deviation per component from the MAD of the order-th differences.

    White noise of standard deviation σ gives differences of variance C(2·order, order) σ² (6 σ² for second
    differences); the median absolute deviation makes the estimate robust to the few kinks and outliers.
    Only windows of order + 1 observed consecutive frames are used.

    Parameters
    ----------
    Y : (n,) or (n, k) float ndarray
    mask : (n,) bool ndarray, optional
        Observed frames.
    order : int

    Returns
    -------
    (k,) float ndarray
        σ per component (0 when the data hold no usable window or no noise).
    """
    y, _ = _as_data(Y)
    order = _check_order(order)
    obs = np.ones(len(y), bool) if mask is None else np.asarray(mask) > 0
    if len(y) <= order:
        return np.zeros(y.shape[1])
    full = np.ones(len(y) - order, bool)
    for i in range(order + 1):
        full &= obs[i: len(y) - order + i]
    d = _diff(np.where(obs[:, None], y, 0.0), order)[full]
    if len(d) == 0:
        return np.zeros(y.shape[1])
    med = np.median(d, axis=0)
    mad = np.median(np.abs(d - med), axis=0)
    return 1.4826 * mad / math.sqrt(math.comb(2 * order, order))


def _detrend(y: np.ndarray, m: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares polynomial of degree order − 1 (the null space of D), removed from y.

    The trend filter is exactly invariant to it (D kills it and the data term is translated), so removing it
    only improves the conditioning.
    """
    n = len(y)
    t = (np.arange(n) - (n - 1) / 2) / max(n, 1)
    A = np.vander(t, order, increasing=True)
    sw = np.sqrt(m)[:, None]
    coef, *_ = np.linalg.lstsq(A * sw, np.where(m[:, None] > 0, y, 0.0) * sw, rcond=None)
    trend = A @ coef
    return np.where(m[:, None] > 0, y - trend, 0.0), trend


def _fill_missing(y: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Linear interpolation over frames with m = 0 (a start point for the interior-point method)."""
    obs = m > 0
    if obs.all():
        return y.copy()
    t = np.arange(len(y))
    return np.column_stack([np.interp(t, t[obs], y[obs, a]) for a in range(y.shape[1])])


# --------------------------------------------------------------------------------------------------------
# solvers
# --------------------------------------------------------------------------------------------------------
def trend_filter(Y, *, lam, weights=None, mask=None, order: int = 2, solver: str = "fast") -> np.ndarray:
    """Solve the weighted vector l1 trend filter once.

    Parameters
    ----------
    Y : (n,) or (n, k) float ndarray
        Data, one row per frame (e.g. centre positions, any unit).
    lam : float
        λ > 0, in the unit of Y (per unit of the order-th difference).
    weights : (n − order,) float ndarray, optional
        Penalty weights w_j > 0 (default 1).
    mask : (n,) bool or float ndarray, optional
        Data weights m_t ≥ 0: True / 1 for observed frames, False / 0 for missing ones (their Y is ignored).
    order : int
        2: piecewise linear (kinks), 1: piecewise constant (jumps), 3: piecewise quadratic.
    solver : {"fast", "cvxpy"}

    Returns
    -------
    X : float ndarray of the shape of Y
        The minimiser (at missing frames: the interpolation the penalty prefers).

    Raises
    ------
    TrendFilterError
        Bad shapes, non-finite observed data, λ ≤ 0, weights ≤ 0, too few observed frames, unknown solver.

    Notes
    -----
    The data are detrended (the null space of D) and scaled by a scalar noise estimate before solving;
    both are exact symmetries of the problem (λ is scaled with the data), so the result is the minimiser of
    the objective as stated, in the units of Y.
    """
    y, vector = _as_data(Y)
    order = _check_order(order)
    n, k = y.shape
    if n <= order:
        raise TrendFilterError(f"Y: needs more than order = {order} frames, got {n}")
    m = _data_weights(mask, n, y, order)
    lw = _penalty(lam, weights, n - order)
    if solver not in SOLVERS:
        raise TrendFilterError(f"solver: must be one of {', '.join(SOLVERS)}, got {solver!r}")
    yd, trend = _detrend(y, m, order)
    s = float(np.max(noise_level(yd, mask=m > 0, order=order)))
    if not s > 0:
        s = float(np.sqrt(np.sum(m[:, None] * yd**2) / max(np.sum(m) * k, 1.0)))
    if not s > 0:
        s = 1.0
    ys = yd / s
    x = _solve_scaled(ys, m, lw / s, order, solver)
    x = x * s + trend
    return x if vector else x[:, 0]


def _solve_scaled(y: np.ndarray, m: np.ndarray, lw: np.ndarray, order: int, solver: str) -> np.ndarray:
    """Dispatch on the solver; y is detrended and in noise units."""
    if solver == "cvxpy":
        return _solve_cvxpy(y, m, lw, order)
    x, _ = _solve_fast(y, m, lw, order)
    return x


def _solve_fast(y: np.ndarray, m: np.ndarray, lw: np.ndarray, order: int,
                warm: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Fast solve; returns X and (for the active-set path) its knots. `warm` = (knots, X) of a previous
    solve of the same data (reweighting).
    """
    from tracker import _tf_kernels as kern

    n, k = y.shape
    y = np.ascontiguousarray(y)
    m = np.ascontiguousarray(m, dtype=np.float64)
    lw = np.ascontiguousarray(lw, dtype=np.float64)
    if order == 1 and k == 1:
        return _fused_lasso(y[:, 0], m, lw)[:, None], None
    if order == 1 and not np.all(m > 0):
        # exact reduction to the observed frames (`_collapse_missing`)
        obs, lw_eff, at = _collapse_missing(m, lw)
        # one observed frame: its value is the optimum (no edge left to solve on)
        xo = y[obs] if len(obs) == 1 else _solve_fast(np.ascontiguousarray(y[obs]), np.ascontiguousarray(m[obs]),
                                                      lw_eff, 1)[0]
        return _expand_missing(xo, obs, at, n), None
    if order in (1, 2):
        if warm is None:
            # cold start: the full-size interior-point method to a moderate gap gives the knots (and a point
            # next to the optimum), and the active set finishes in about one round; this is ~2× faster than
            # growing the knots from none (a first, unweighted solve has a few hundred of them)
            x = _fill_missing(y, m)
            info = kern.pdip_solve(y, m, lw, order, x, _COLD_GAP, 200)
            if info[1] == 0:
                a = np.linalg.norm(_diff(x, order), axis=1)
                # relative to the largest kink, and not below 1e-10 noise units (exact data: none at all)
                active = a > max(_COLD_REL * float(a.max()), 1e-10)
                info = kern.active_set_solve(y, m, lw, order, active, x, True, _RELTOL, 1e-7, 400)
            if info[1] != 0:
                active = np.zeros(n - order, np.bool_)
                x = np.empty_like(y)
                info = kern.active_set_solve(y, m, lw, order, active, x, False, _RELTOL, 1e-7, 400)
        else:
            active = np.array(warm[0], dtype=np.bool_)
            x = np.array(warm[1], dtype=np.float64)
            info = kern.active_set_solve(y, m, lw, order, active, x, True, _RELTOL, 1e-7, 400)
        if info[1] == 0:
            return x, active
    return _solve_interior(y, m, lw, order), None


def _solve_interior(y: np.ndarray, m: np.ndarray, lw: np.ndarray, order: int) -> np.ndarray:
    """The full-size interior-point method to the final tolerance (the fast path's last resort); where it
    stalls at a relative gap above `_STALL_GAP`, the cvxpy + Clarabel reference solves the problem instead.
    """
    from tracker import _tf_kernels as kern

    x = _fill_missing(y, m)
    info = kern.pdip_solve(y, m, lw, order, x, _RELTOL, 200)
    # a stall (status 2) a little short of the tolerance is the optimum to rounding (seen on short pieces of
    # real tracks whose fit is one straight line: relative gap 5e-11 against 1e-11); a stall farther off (a
    # 25-frame piece of a reconstructed track at a relative gap of 7e-9, tests/data/trendfilter_order2_stall.npz)
    # goes to the reference solver, which is slower but rare
    if info[1] == 2 and not info[2] <= _STALL_GAP * max(1.0, abs(info[3])):
        try:
            return _solve_cvxpy(y, m, lw, order)
        except TrendFilterError:
            n, k = y.shape
            raise TrendFilterError(f"trend filter: the interior-point method and cvxpy both failed (n = {n}, "
                                   f"k = {k}, order = {order})") from None
    return x


def _collapse_missing(m: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Order 1: the observed frames, the weight of each edge between consecutive observed frames and the edge
    a jump across them sits at. Between observed frames a < b the free frames cost at least
    min_{a <= e < b} lw_e · ‖x_b − x_a‖ (triangle inequality), which one jump at that edge attains, so the
    problem on the observed frames alone is exact (and well posed: with missing frames the full-size problem
    has a flat direction wherever those weights tie, on which the interior-point method can stall).
    """
    obs = np.flatnonzero(m > 0)
    lw_eff = np.empty(len(obs) - 1)
    at = np.empty(len(obs) - 1, np.int64)
    for i in range(len(obs) - 1):
        seg = lw[obs[i]: obs[i + 1]]
        e = int(np.argmin(seg))
        lw_eff[i] = seg[e]
        at[i] = obs[i] + e
    return obs, lw_eff, at


def _expand_missing(xo: np.ndarray, obs: np.ndarray, at: np.ndarray, n: int) -> np.ndarray:
    """The full-size order-1 solution from the observed frames' (`_collapse_missing`)."""
    x = np.empty((n,) + xo.shape[1:])
    x[: obs[0] + 1] = xo[0]
    for i in range(len(obs) - 1):
        x[obs[i]: at[i] + 1] = xo[i]
        x[at[i] + 1: obs[i + 1] + 1] = xo[i + 1]
    x[obs[-1]:] = xo[-1]
    return x


def _fused_lasso(y: np.ndarray, m: np.ndarray, lw: np.ndarray) -> np.ndarray:
    """Exact scalar order-1 solve: missing frames collapse into one edge of the smallest weight."""
    from tracker import _tf_kernels as kern

    obs, lw_eff, at = _collapse_missing(m, lw)
    xo = np.empty(len(obs))
    kern.fused_lasso_dp(np.ascontiguousarray(y[obs]), np.ascontiguousarray(m[obs]), lw_eff, xo)
    return _expand_missing(xo, obs, at, len(y))


_CVX_CACHE: dict[tuple[int, int, int], tuple] = {}
_CVX_LOCK = threading.Lock()


def _cvxpy_problem(n: int, k: int, order: int):
    """The DPP problem for one (n, k, order), built once per process."""
    key = (n, k, order)
    with _CVX_LOCK:
        if key in _CVX_CACHE:
            return _CVX_CACHE[key]
        import cvxpy as cp
        import scipy.sparse as sp

        D = sp.csr_matrix(np.diff(np.eye(n), n=order, axis=0))
        X = cp.Variable((n, k))
        ym = cp.Parameter((n, k), name="sqrt_m_y")
        sqm = cp.Parameter((n, 1), nonneg=True, name="sqrt_m")
        lw = cp.Parameter(n - order, nonneg=True, name="lam_w")
        obj = 0.5 * cp.sum_squares(ym - cp.multiply(sqm, X)) + lw @ cp.norm(D @ X, 2, axis=1)
        prob = cp.Problem(cp.Minimize(obj))
        assert prob.is_dpp()
        _CVX_CACHE[key] = (prob, X, ym, sqm, lw)
        return _CVX_CACHE[key]


def _solve_cvxpy(y: np.ndarray, m: np.ndarray, lw: np.ndarray, order: int) -> np.ndarray:
    import cvxpy as cp

    n, k = y.shape
    prob, X, ym, sqm, lwp = _cvxpy_problem(n, k, order)
    sq = np.sqrt(m)
    ym.value = y * sq[:, None]
    sqm.value = sq[:, None]
    lwp.value = lw
    try:
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=_CLARABEL_TOL, tol_gap_rel=_CLARABEL_TOL,
                   tol_feas=_CLARABEL_TOL, max_iter=200)
    except cp.error.SolverError as exc:
        raise TrendFilterError(f"trend filter: cvxpy/Clarabel failed ({exc})") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or X.value is None:
        raise TrendFilterError(f"trend filter: cvxpy/Clarabel ended with status {prob.status!r}")
    return np.array(X.value)


# --------------------------------------------------------------------------------------------------------
# the full fit: noise units, reweighting, polishing, sub-frame kinks
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrendFit:
    """A reweighted, polished trend-filter fit of one trajectory.

    Attributes
    ----------
    values : (n, k) float ndarray
        Fitted trajectory in the unit of the data (continuous piecewise linear for order 2, piecewise
        constant for order 1), at every frame including missing ones.
    derivative : (n, k) float ndarray
        Order 2: slope per frame (the unit of the data per frame) of the segment each frame lies in.
        Order 1: equal to `values`.
    knots : (K,) float ndarray
        Sub-frame kink (order 2) or jump (order 1) times, in frames from the first row of the data.
    jumps : (K, k) float ndarray
        Change of the slope (order 2, per frame) or of the value (order 1) at each knot, data units.
    significance : (K,) float ndarray
        Size of each jump in units of its own standard error (from the noise and the segment lengths).
    noise : (k,) float ndarray
        Noise standard deviation per component used to scale the data.
    weights : (n − order,) float ndarray
        The final reweighting weights.
    iterations : int
        Reweighting iterations until the kink set stopped changing.
    raw_kinks : (M,) int ndarray
        Rows j of D with non-zero (D X)_j in the last reweighted solution (before polishing).
    """

    values: np.ndarray
    derivative: np.ndarray
    knots: np.ndarray
    jumps: np.ndarray
    significance: np.ndarray
    noise: np.ndarray
    weights: np.ndarray
    iterations: int
    raw_kinks: np.ndarray = field(repr=False)


def fit_trend(Y, *, kink_cost: float = 12.0, mask=None, order: int = 2, solver: str = "fast",
              eps: float = 0.1, max_iter: int = 12, noise=None, noise_floor=None,
              min_significance: float = 0.0) -> TrendFit:
    """Fit a piecewise-linear (order 2) or piecewise-constant (order 1) trajectory with few kinks.

    Parameters
    ----------
    Y : (n,) or (n, k) float ndarray
        Data (e.g. centre positions in m, one row per frame).
    kink_cost : float
        λ in noise units: the decrease of ½ χ² (squared residuals over the noise variance) a kink must buy.
        With the reweighting each kink costs about λ whatever its size (a log-type penalty).
    mask : (n,) bool ndarray, optional
        Observed frames (missing frames are fitted by the model, not by data).
    order : int
        2 for kinks (velocity changes), 1 for jumps (piecewise constant).
    solver : {"fast", "cvxpy"}
    eps : float
        Reweighting ε in noise units: w_j ← 1 / (‖(D X)_j‖ + ε) with X in noise units.
    max_iter : int
        Reweighting iterations at most (the loop stops earlier when the kink set is stable).
    noise : float or (k,) float ndarray, optional
        Noise standard deviation per component; estimated from the data (`noise_level`) when omitted.
    noise_floor : float or (k,) float ndarray, optional
        Smallest noise level used (guards exact or nearly exact data); default 1e-9 of the data range.
    min_significance : float
        Knots whose jump is smaller than this many standard errors are removed after polishing.

    Returns
    -------
    TrendFit

    Raises
    ------
    TrendFilterError
        Bad input (see `trend_filter`), kink_cost ≤ 0, eps ≤ 0.
    """
    y, _ = _as_data(Y)
    order = _check_order(order)
    if order == 3:
        raise TrendFilterError("order: fit_trend supports 1 and 2")
    n, k = y.shape
    if n <= order + 1:
        raise TrendFilterError(f"Y: needs more than order + 1 = {order + 1} frames, got {n}")
    m = _data_weights(mask, n, y, order)
    obs = m > 0
    for name, val in (("kink_cost", kink_cost), ("eps", eps)):
        if not (isinstance(val, int | float) and math.isfinite(val) and val > 0):
            raise TrendFilterError(f"{name}: must be a finite number > 0, got {val!r}")
    if solver not in SOLVERS:
        raise TrendFilterError(f"solver: must be one of {', '.join(SOLVERS)}, got {solver!r}")
    sigma = noise_level(y, mask=obs, order=order) if noise is None else np.broadcast_to(
        np.asarray(noise, dtype=np.float64), (k,)).copy()
    if noise_floor is None:
        yo = y[obs]
        rng_ = yo.max(axis=0) - yo.min(axis=0) if obs.any() else np.zeros(k)
        floor = 1e-9 * np.maximum(rng_, 1e-300)
    else:
        floor = np.broadcast_to(np.asarray(noise_floor, dtype=np.float64), (k,))
    sigma = np.maximum(np.nan_to_num(sigma, nan=0.0), floor)
    if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise TrendFilterError("noise: must be finite and > 0")

    yd, trend = _detrend(y, m, order)
    ys = yd / sigma
    p = n - order
    w = np.ones(p)
    prev: tuple | None = None
    warm = None
    x = ys
    it = 0
    for it in range(1, max_iter + 1):
        if solver == "cvxpy":
            x = _solve_cvxpy(ys, m, kink_cost * w, order)
            kinks = kink_indices(x, order=order, tol=1e-7)
        else:
            x, act = _solve_fast(ys, m, kink_cost * w, order, warm)
            warm = None if act is None else (act, x)
            kinks = kink_indices(x, order=order, tol=1e-7) if act is None else np.flatnonzero(act)
        d = _diff(x, order)
        a = np.sqrt(np.einsum("ij,ij->i", d, d))
        w = 1.0 / (a + eps)
        key = tuple(kinks.tolist())
        if key == prev:
            break
        prev = key
    raw = np.asarray(prev if prev is not None else (), dtype=np.int64)
    values, deriv, knots, jumps, sig = _polish(ys, m, raw, order, cost=kink_cost,
                                               bends=_diff(x, order)[raw] if order == 2 else None)
    if min_significance > 0 and len(knots):
        keep = sig >= min_significance
        if not keep.all():
            values, deriv, knots, jumps, sig = _polish(ys, m, raw, order, times=knots[keep])
    return TrendFit(
        values=values * sigma + trend,
        derivative=(deriv * sigma + _trend_slope(trend, order)) if order == 2 else values * sigma + trend,
        knots=knots,
        jumps=jumps * sigma,
        significance=sig,
        noise=sigma,
        weights=w,
        iterations=it,
        raw_kinks=raw,
    )


def _trend_slope(trend: np.ndarray, order: int) -> np.ndarray:
    if len(trend) < 2:
        return np.zeros_like(trend)
    return np.gradient(trend, axis=0)


def _clusters(kinks: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive kink rows (a kink between two frames shows in two neighbouring rows)."""
    if len(kinks) == 0:
        return []
    breaks = np.flatnonzero(np.diff(kinks) > 1) + 1
    return np.split(kinks, breaks)


def _runs(kinks: np.ndarray, bends: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """First and last row (float) of each run of consecutive kink rows (`_clusters` without the split).

    With `bends` (the rows of D X at the kinks), a run also ends where the next row bends the other way
    (negative dot product): one kink between two frames shows in two neighbouring rows bending alike, while
    two rows bending against each other are two kinks a frame apart (the ramp of a jump in the positions, the
    two sides of a spike), which one knot cannot fit.
    """
    kinks = np.asarray(kinks, dtype=np.float64)
    if len(kinks) == 0:
        return np.zeros(0), np.zeros(0)
    split = np.diff(kinks) > 1
    if bends is not None:
        split |= np.einsum("ij,ij->i", bends[:-1], bends[1:]) < 0
    br = np.flatnonzero(split)
    return kinks[np.r_[0, br + 1]], kinks[np.r_[br, len(kinks) - 1]]


def _polish(y: np.ndarray, m: np.ndarray, kinks: np.ndarray, order: int, *, times: np.ndarray | None = None,
            cost: float | None = None, bends: np.ndarray | None = None):
    """Least squares with the kinks fixed; sub-frame kink times from the adjoining lines (order 2).

    Kinks in neighbouring rows of D form one kink, unless they bend against each other (`bends`, the rows of
    D X at the kinks; `_runs`). With `cost`, kinks whose removal raises ½ χ² by less than
    `cost` are removed one at a time (weakest first), so that every kink kept pays for itself.

    Returns values, derivative (order 2) or values (order 1), knot times, jumps, significance — all in the
    units of `y` (noise units here).
    """
    n, k = y.shape
    t = np.arange(n, dtype=np.float64)
    obs = m > 0
    if order == 1:
        if times is None:
            times = np.array([c.mean() + 0.5 for c in _clusters(kinks)])
            if cost is not None:
                times = _prune_constant(y, m, times, cost)
        return _polish_constant(y, m, times)
    if times is None:
        first, last = _runs(kinks, bends)
        # a row j of D² is centred on frame j + 1 (the mean of a run of consecutive rows is its midpoint)
        times = 0.5 * (first + last) + 1.0
        lo = first - 1.0
        hi = last + 3.0
        # the observed frames, selected once (contiguous copies, as the kernels take them)
        to, yo, mo = (np.ascontiguousarray(a[obs], dtype=np.float64) for a in (t, y, m))
        for _ in range(6):
            for _ in range(2):
                times = _refine_times(to, yo, mo, times, lo, hi)
            if cost is None:
                break
            keep = _prune_linear(to, yo, mo, times, cost, n)
            merged = False
            if keep.all():
                times, lo, hi, merged = _merge_close(to, yo, mo, times, lo, hi, cost)
                if not merged:
                    break
            else:
                times, lo, hi = times[keep], lo[keep], hi[keep]
    values, deriv, jumps, sig = _spline_fit(t[obs], y[obs], m[obs], times, n, t)
    return values, deriv, times, jumps, sig


def _spline_fit(t, y, m, times, n, t_eval):
    """The final spline of `_polish` by the kernel ``spline_fit`` (reference: `_Spline`): values and slopes at
    t_eval, slope changes at the knots and their significance.
    """
    from tracker import _tf_kernels as kern

    K, k = len(times), y.shape[1]
    theta, jumps, var = np.empty((K + 2, k)), np.empty((K, k)), np.empty(K)
    times = np.ascontiguousarray(times, dtype=np.float64)
    kern.spline_fit(np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                    np.ascontiguousarray(m, dtype=np.float64), times, int(n), theta, jumps, var)
    sp = _Spline(np.concatenate([[0.0], np.clip(times, 1e-3, n - 1 - 1e-3), [float(n - 1)]]), theta, None, None,
                 None)
    values, deriv = sp.evaluate(t_eval)
    with np.errstate(divide="ignore", invalid="ignore"):
        sig = np.linalg.norm(jumps, axis=1) / np.sqrt(var * k)
    return values, deriv, jumps, np.where(np.isfinite(sig), sig, 0.0)


def _prune_linear(t, y, m, times, cost, n):
    """`_prune_linear_numpy` by the kernel ``prune_linear``."""
    from tracker import _tf_kernels as kern

    keep = np.ones(len(times), np.bool_)
    if len(times):
        kern.prune_linear(np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                          np.ascontiguousarray(m, dtype=np.float64), np.asarray(times, dtype=np.float64),
                          float(cost), int(n), keep)
    return keep


def _prune_linear_numpy(t, y, m, times, cost, n):
    """Mask of the kinks kept by backward elimination: drop the kink whose removal costs least in ½ χ²
    while that is below `cost`. Removing kink i imposes C_i θ = 0 on the spline's node values, which raises
    the RSS by Σ_c (C_i θ_c)² / (C_iᵀ H⁻¹ C_i) (H: the normal matrix).
    """
    keep = np.ones(len(times), bool)
    while keep.any():
        idx = np.flatnonzero(keep)
        sp = _Spline.fit(t, y, m, times[idx], n)
        gain = 0.5 * sp.removal_cost()
        i = int(np.argmin(gain))
        if gain[i] >= cost:
            break
        keep[idx[i]] = False
    return keep


def _merge_close(t, y, m, times, lo, hi, cost, max_gap: float = 12.0):
    """`_merge_close_numpy` by the kernel ``merge_first``."""
    from tracker import _tf_kernels as kern

    if len(times) < 2:
        return times, lo, hi, False
    tau = np.empty(1)
    i = kern.merge_first(np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                         np.ascontiguousarray(m, dtype=np.float64), np.asarray(times, dtype=np.float64),
                         float(cost), float(max_gap), tau)
    if i < 0:
        return times, lo, hi, False
    times = np.concatenate([times[:i], tau, times[i + 2:]])
    lo = np.concatenate([lo[:i], [min(lo[i], tau[0])], lo[i + 2:]])
    hi = np.concatenate([hi[:i], [max(hi[i + 1], tau[0])], hi[i + 2:]])
    return times, lo, hi, True


def _merge_close_numpy(t, y, m, times, lo, hi, cost, max_gap: float = 12.0):
    """Replace two neighbouring kinks closer than `max_gap` frames by one when the single kink, at its best
    time between them, fits the data between their neighbours within `cost` of ½ χ² (a kink between two
    frames sometimes comes out of the reweighting as two). Returns times, lo, hi, whether any merged.
    """
    from tracker import _tf_kernels as kern

    for i in range(len(times) - 1):
        if times[i + 1] - times[i] >= max_gap:
            continue
        left = times[i - 1] if i > 0 else -np.inf
        right = times[i + 2] if i + 2 < len(times) else np.inf
        sel = (t > left) & (t < right)
        if sel.sum() < 6:
            continue
        ts, ys, ws = t[sel], y[sel], m[sel]
        A = np.column_stack([np.ones_like(ts), ts - times[i], np.maximum(ts - times[i], 0),
                             np.maximum(ts - times[i + 1], 0)]) * np.sqrt(ws)[:, None]
        coef, *_ = np.linalg.lstsq(A, ys * np.sqrt(ws)[:, None], rcond=None)
        rss2 = float(np.sum((ys * np.sqrt(ws)[:, None] - A @ coef) ** 2))
        grid = np.arange(max(times[i] - 1.0, left + 0.5), min(times[i + 1] + 1.0, right - 0.5) + 1e-9, 0.05)
        if len(grid) == 0:
            continue
        rss1 = np.empty(len(grid))
        kern.hinge_rss_grid(np.ascontiguousarray(ts), np.ascontiguousarray(ys), np.ascontiguousarray(ws), grid,
                            rss1)
        j = int(np.argmin(rss1))
        if 0.5 * (rss1[j] - rss2) < cost:
            times = np.concatenate([times[:i], [grid[j]], times[i + 2:]])
            lo = np.concatenate([lo[:i], [min(lo[i], grid[j])], lo[i + 2:]])
            hi = np.concatenate([hi[:i], [max(hi[i + 1], grid[j])], hi[i + 2:]])
            return times, lo, hi, True
    return times, lo, hi, False


def _prune_constant(y, m, times, cost):
    """Backward elimination of jumps (order 1): merging two neighbouring segments raises the RSS by
    W₁W₂/(W₁ + W₂) ‖μ₁ − μ₂‖².
    """
    times = np.asarray(times, dtype=np.float64)
    t = np.arange(len(y), dtype=np.float64)
    while len(times):
        edges = np.concatenate([[-np.inf], times, [np.inf]])
        W = np.empty(len(times) + 1)
        mu = np.empty((len(times) + 1, y.shape[1]))
        for i in range(len(times) + 1):
            sel = (t >= edges[i]) & (t < edges[i + 1])
            W[i] = m[sel].sum()
            mu[i] = (m[sel, None] * y[sel]).sum(axis=0) / W[i] if W[i] > 0 else 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = 0.5 * W[:-1] * W[1:] / (W[:-1] + W[1:]) * np.sum(np.diff(mu, axis=0) ** 2, axis=1)
        gain = np.where(np.isfinite(gain), gain, 0.0)
        i = int(np.argmin(gain))
        if gain[i] >= cost:
            break
        times = np.delete(times, i)
    return times


def _refine_times(t, y, m, times, lo, hi):
    """Sub-frame kink times (kernel ``refine_times``; the steps are those of `_refine_times_numpy`)."""
    from tracker import _tf_kernels as kern

    out = np.empty(len(times))
    if len(times):
        kern.refine_times(np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                          np.ascontiguousarray(m, dtype=np.float64), np.asarray(times, dtype=np.float64),
                          np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), out)
    return out


def _refine_times_numpy(t, y, m, times, lo, hi):
    """Sub-frame kink times: each kink moves to where the two lines adjoining it, fitted on the data between
    its neighbours and joined at the kink, fit best (the joined lines intersect at the kink time).

    A grid search in steps of 0.2 frame over [lo, hi] (kept inside the neighbours), then in steps of 0.02
    around the best point and a parabola through the best three points; the kinks are visited left to right.
    The residual sums come from the kernel ``hinge_rss_grid`` (reference: `_hinge_rss`).
    """
    from tracker import _tf_kernels as kern

    out = times.copy()
    for i in range(len(out)):
        left = out[i - 1] if i > 0 else -np.inf
        right = out[i + 1] if i + 1 < len(out) else np.inf
        a = max(lo[i], left + 0.5, t[0] + 0.5)
        b = min(hi[i], right - 0.5, t[-1] - 0.5)
        sel = (t > left) & (t < right)
        if b <= a or sel.sum() < 4:
            continue
        ts, ys, ws = np.ascontiguousarray(t[sel]), np.ascontiguousarray(y[sel]), np.ascontiguousarray(m[sel])
        best = a
        for step, half in ((0.2, None), (0.02, 0.2)):
            grid = np.arange(a, b + 1e-9, step) if half is None else np.arange(
                max(a, best - half), min(b, best + half) + 1e-9, step)
            rss = np.empty(len(grid))
            kern.hinge_rss_grid(ts, ys, ws, grid, rss)
            j = int(np.argmin(rss))
            best = grid[j]
        if 0 < j < len(grid) - 1:
            d2 = rss[j - 1] - 2 * rss[j] + rss[j + 1]
            if d2 > 0:
                best = grid[j] + 0.02 * 0.5 * (rss[j - 1] - rss[j + 1]) / d2
        out[i] = best
    return out


def _hinge_rss(t, y, m, taus):
    """Weighted residual sum of squares of y ≈ a + b (t − τ) + c (t − τ)₊ for each τ in `taus` (all
    components), from the 3×3 normal equations.
    """
    u = t[None, :] - taus[:, None]
    h = np.maximum(u, 0.0)
    cols = (np.ones_like(u), u, h)
    G = np.empty((len(taus), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            G[:, i, j] = G[:, j, i] = (cols[i] * cols[j]) @ m
    rhs = np.stack([(c * m) @ y for c in cols], axis=1)          # (T, 3, k)
    G = G + 1e-12 * np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    sol = np.linalg.solve(G, rhs)
    return float(m @ np.sum(y * y, axis=1)) - np.sum(sol * rhs, axis=(1, 2))


class _Spline:
    """Continuous piecewise-linear least squares with knots at sub-frame times, in node values.

    Nodes: the first frame, the knots, the last frame; x(t) interpolates the node values θ linearly, so the
    normal matrix H is tridiagonal (shared by the k components) and a fit costs O(n + K).
    """

    def __init__(self, nodes, theta, h0, h1, ridge):
        self.nodes, self.theta, self.h0, self.h1, self.ridge = nodes, theta, h0, h1, ridge

    @classmethod
    def fit(cls, t, y, m, times, n):
        nodes = np.concatenate([[0.0], np.clip(times, 1e-3, n - 1 - 1e-3), [float(n - 1)]])
        N = len(nodes)
        seg = np.clip(np.searchsorted(nodes, t, side="right") - 1, 0, N - 2)
        al = (t - nodes[seg]) / (nodes[seg + 1] - nodes[seg])
        h0 = np.bincount(seg, m * (1 - al) ** 2, N) + np.bincount(seg + 1, m * al**2, N)
        h1 = np.bincount(seg, m * al * (1 - al), N)[: N - 1]
        B = np.empty((N, y.shape[1]))
        for a in range(y.shape[1]):
            B[:, a] = np.bincount(seg, m * (1 - al) * y[:, a], N) + np.bincount(seg + 1, m * al * y[:, a], N)
        ridge = 1e-12 * max(float(h0.max()), 1e-300)
        sp = cls(nodes, None, h0, h1, ridge)
        sp.theta = sp.solve(B)
        return sp

    def solve(self, rhs):
        from scipy.linalg import solveh_banded

        ab = np.zeros((2, len(self.nodes)))
        ab[0, 1:] = self.h1
        ab[1] = self.h0 + self.ridge
        return solveh_banded(ab, rhs)

    def _constraints(self):
        """C (K, N): slope change at each interior node."""
        h = np.diff(self.nodes)
        K = len(self.nodes) - 2
        C = np.zeros((K, len(self.nodes)))
        i = np.arange(K)
        C[i, i] = 1 / h[:-1]
        C[i, i + 1] = -1 / h[:-1] - 1 / h[1:]
        C[i, i + 2] = 1 / h[1:]
        return C

    def jumps(self):
        """Slope changes at the knots, (K, k) (data units per frame)."""
        return self._constraints() @ self.theta

    def _jump_variance(self):
        C = self._constraints()
        if len(C) == 0:
            return np.zeros(0)
        return np.einsum("ij,ji->i", C, self.solve(C.T))

    def removal_cost(self):
        """Rise of the RSS when each knot is removed alone, (K,)."""
        var = self._jump_variance()
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.sum(self.jumps() ** 2, axis=1) / var
        return np.where(np.isfinite(g), g, 0.0)

    def significance(self):
        """‖jump‖ over its standard error (unit noise, per component), (K,)."""
        var = self._jump_variance()
        k = self.theta.shape[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.linalg.norm(self.jumps(), axis=1) / np.sqrt(var * k)
        return np.where(np.isfinite(s), s, 0.0)

    def evaluate(self, t):
        """Values and slopes (per frame) at times t; a time on a knot takes the slope after it."""
        N = len(self.nodes)
        seg = np.clip(np.searchsorted(self.nodes, t, side="right") - 1, 0, N - 2)
        h = self.nodes[seg + 1] - self.nodes[seg]
        al = ((t - self.nodes[seg]) / h)[:, None]
        values = (1 - al) * self.theta[seg] + al * self.theta[seg + 1]
        slopes = (self.theta[seg + 1] - self.theta[seg]) / h[:, None]
        return values, slopes


def _polish_constant(y, m, times):
    """Piecewise-constant least squares with jumps at `times` (between frames)."""
    n, k = y.shape
    t = np.arange(n, dtype=np.float64)
    edges = np.concatenate([[-np.inf], times, [np.inf]])
    values = np.empty_like(y)
    means = []
    var = []
    for i in range(len(times) + 1):
        sel = (t >= edges[i]) & (t < edges[i + 1])
        ws = m[sel]
        if ws.sum() > 0:
            mu = (ws[:, None] * y[sel]).sum(axis=0) / ws.sum()
            var.append(1.0 / ws.sum())
        else:
            mu = means[-1] if means else np.zeros(k)
            var.append(np.inf)
        means.append(mu)
        values[sel] = mu
    means_a = np.array(means)
    jumps = np.diff(means_a, axis=0) if len(times) else np.zeros((0, k))
    var_a = np.array(var)
    se = np.sqrt(var_a[:-1] + var_a[1:]) if len(times) else np.zeros(0)
    sig = np.linalg.norm(jumps, axis=1) / (se * math.sqrt(k)) if len(times) else np.zeros(0)
    return values, values, np.asarray(times, dtype=np.float64), jumps, sig


def _band_solve_numpy(ub: np.ndarray, bw: int, b: np.ndarray) -> np.ndarray:
    """Reference for the kernels' band Cholesky + solve: scipy's solveh_banded on the same upper band."""
    from scipy.linalg import solveh_banded

    n = ub.shape[0]
    ab = np.zeros((bw + 1, n))
    for d in range(bw + 1):
        ab[bw - d, d:] = ub[: n - d, d]
    return solveh_banded(ab, b)
