"""tracker.trendfilter: the fast solvers against cvxpy + Clarabel, the kernels against numpy references, the
full reweighted fit on piecewise-linear stand-ins with known kinks, and input validation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracker import _tf_kernels as kern
from tracker import trendfilter as tf


def standin(n: int, k: int, n_kinks: int, seed: int, *, noise: float = 1.0, speed: float = 0.5):
    """Piecewise-linear trajectory with kinks at known sub-frame times, plus white noise.

    Returns the noisy data (n, k), the noiseless trajectory, the kink times and the true slope per frame.
    """
    rng = np.random.default_rng(seed)
    kt = np.sort(rng.uniform(8, n - 8, n_kinks))
    while n_kinks > 1 and np.min(np.diff(kt)) < 6:
        kt = np.sort(rng.uniform(8, n - 8, n_kinks))
    v = rng.normal(size=(n_kinks + 1, k)) * speed
    t = np.arange(n, dtype=np.float64)
    seg = np.searchsorted(kt, t)
    x = np.zeros((n, k))
    pos = np.zeros(k)
    for i in range(n_kinks + 1):
        lo = kt[i - 1] if i > 0 else 0.0
        sel = seg == i
        x[sel] = pos + v[i] * (t[sel] - lo)[:, None]
        hi = kt[i] if i < n_kinks else float(n)
        pos = pos + v[i] * (hi - lo)
    return x + rng.normal(size=x.shape) * noise, x, kt, v[seg]


def rel_gap(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


SUITE = [(seed, n, k) for seed, (n, k) in enumerate([(150, 3), (220, 3), (180, 2), (260, 3), (120, 1), (200, 3)])]


# --------------------------------------------------------------------------------------------------------
# fast vs cvxpy
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("seed", "n", "k"), SUITE)
def test_fast_and_cvxpy_agree_on_one_solve(seed, n, k):
    y, _, _, _ = standin(n, k, 5, seed)
    for weights in (None, np.random.default_rng(seed).uniform(0.2, 5.0, n - 2)):
        xf = tf.trend_filter(y, lam=6.0, weights=weights, solver="fast")
        xc = tf.trend_filter(y, lam=6.0, weights=weights, solver="cvxpy")
        of = tf.objective(y, xf, lam=6.0, weights=weights)
        oc = tf.objective(y, xc, lam=6.0, weights=weights)
        assert rel_gap(of, oc) < 1e-6
        np.testing.assert_array_equal(tf.kink_indices(xf, tol=1e-4), tf.kink_indices(xc, tol=1e-4))


@pytest.mark.parametrize(("seed", "n", "k"), SUITE[:4])
def test_fast_and_cvxpy_agree_on_the_reweighted_fit(seed, n, k):
    y, _, _, _ = standin(n, k, 5, seed, noise=0.7)
    ff = tf.fit_trend(y, kink_cost=12.0, solver="fast")
    fc = tf.fit_trend(y, kink_cost=12.0, solver="cvxpy")
    np.testing.assert_array_equal(ff.raw_kinks, fc.raw_kinks)
    np.testing.assert_allclose(ff.knots, fc.knots, atol=1e-6)
    np.testing.assert_allclose(ff.values, fc.values, atol=1e-6 * np.ptp(y))
    assert ff.iterations == fc.iterations


@pytest.mark.parametrize("k", [1, 3])
def test_order_one_fast_and_cvxpy_agree(k):
    rng = np.random.default_rng(7)
    steps = np.repeat(rng.normal(size=(6, k)) * 3, 40, axis=0)
    y = steps + rng.normal(size=steps.shape)
    w = rng.uniform(0.5, 2.0, len(y) - 1)
    xf = tf.trend_filter(y, lam=8.0, weights=w, order=1, solver="fast")
    xc = tf.trend_filter(y, lam=8.0, weights=w, order=1, solver="cvxpy")
    assert rel_gap(tf.objective(y, xf, lam=8.0, weights=w, order=1),
                   tf.objective(y, xc, lam=8.0, weights=w, order=1)) < 1e-6
    np.testing.assert_array_equal(tf.kink_indices(xf, order=1, tol=1e-4),
                                  tf.kink_indices(xc, order=1, tol=1e-4))


def test_scalar_dynamic_programme_is_exact():
    """The O(n) DP gives the minimiser: no solver finds a lower objective, and it satisfies the optimality
    conditions of the fused lasso exactly."""
    rng = np.random.default_rng(3)
    y = np.repeat(rng.normal(size=8) * 2, 25) + rng.normal(size=200) * 0.5
    m = rng.uniform(0.5, 2.0, 200)
    lw = rng.uniform(0.5, 3.0, 199)
    x = np.empty(200)
    kern.fused_lasso_dp(y, m, lw, x)
    # optimality: u = cumulative sum of m (y − x) obeys |u_j| ≤ lw_j, and u_j = −lw_j sign(jump) at jumps
    u = np.cumsum(m * (y - x))[:-1]
    jump = np.diff(x)
    assert np.all(np.abs(u) <= lw * (1 + 1e-9))
    on = np.abs(jump) > 1e-9
    assert on.sum() >= 5
    np.testing.assert_allclose(u[on], -lw[on] * np.sign(jump[on]), rtol=1e-8)
    xc = tf.trend_filter(y[:, None], lam=1.0, weights=lw, mask=m, order=1, solver="cvxpy")[:, 0]
    oc = tf.objective(y, xc, lam=1.0, weights=lw, mask=m, order=1)
    od = tf.objective(y, x, lam=1.0, weights=lw, mask=m, order=1)
    assert od <= oc * (1 + 1e-9)
    assert rel_gap(od, oc) < 1e-6


def test_masked_frames_are_handled_by_every_solver():
    y, _, _, _ = standin(200, 3, 4, 11, noise=0.6)
    rng = np.random.default_rng(11)
    mask = rng.random(200) > 0.15
    mask[60:75] = False                        # a long gap
    y_bad = y.copy()
    y_bad[~mask] = np.nan                      # missing frames may hold anything
    for order in (1, 2):
        xf = tf.trend_filter(y_bad, lam=5.0, mask=mask, order=order, solver="fast")
        xc = tf.trend_filter(y_bad, lam=5.0, mask=mask, order=order, solver="cvxpy")
        assert np.all(np.isfinite(xf))
        of = tf.objective(y_bad, xf, lam=5.0, mask=mask, order=order)
        oc = tf.objective(y_bad, xc, lam=5.0, mask=mask, order=order)
        assert rel_gap(of, oc) < 1e-6
        np.testing.assert_allclose(xf[mask], xc[mask], atol=1e-4 * np.ptp(y))
    # scalar order 1: the DP path with the gaps collapsed
    xf = tf.trend_filter(y_bad[:, 0], lam=5.0, mask=mask, order=1, solver="fast")
    xc = tf.trend_filter(y_bad[:, 0], lam=5.0, mask=mask, order=1, solver="cvxpy")
    assert rel_gap(tf.objective(y_bad[:, 0], xf, lam=5.0, mask=mask, order=1),
                   tf.objective(y_bad[:, 0], xc, lam=5.0, mask=mask, order=1)) < 1e-6


def test_interior_point_and_active_set_kernels_agree():
    y, _, _, _ = standin(300, 3, 8, 5)
    m = np.ones(300)
    lw = np.full(298, 4.0)
    x_ip = y.copy()
    info = kern.pdip_solve(y, m, lw, 2, x_ip, 1e-12, 200)
    assert info[1] == 0
    x_as = np.empty_like(y)
    active = np.zeros(298, np.bool_)
    info = kern.active_set_solve(y, m, lw, 2, active, x_as, False, 1e-12, 1e-8, 400)
    assert info[1] == 0
    o_ip = tf.objective(y, x_ip, lam=4.0)
    o_as = tf.objective(y, x_as, lam=4.0)
    assert rel_gap(o_ip, o_as) < 1e-9
    # the active-set solution is exactly piecewise linear off its knots
    a = tf.difference_norms(x_as)
    assert np.all(a[~active] < 1e-9 * a.max())
    np.testing.assert_array_equal(np.flatnonzero(active), tf.kink_indices(x_ip, tol=1e-6))
    # warm start from the solution: one round by Newton's method, same answer
    x2 = x_as.copy()
    act2 = active.copy()
    info = kern.active_set_solve(y, m, lw, 2, act2, x2, True, 1e-12, 1e-8, 400)
    assert info[0] == 1 and info[3] >= 1
    np.testing.assert_allclose(x2, x_as, atol=1e-8)


def test_band_cholesky_matches_the_numpy_reference():
    rng = np.random.default_rng(0)
    n, bw = 60, 5
    A = np.zeros((n, n))
    for d in range(1, bw + 1):
        v = rng.normal(size=n - d)
        A += np.diag(v, d) + np.diag(v, -d)
    A += np.eye(n) * (2 * bw + 1) * 2
    ub = np.zeros((n, bw + 1))
    for d in range(bw + 1):
        ub[: n - d, d] = np.diag(A, d)
    b = rng.normal(size=n)
    ref = tf._band_solve_numpy(ub, bw, b)
    fac = ub.copy()
    assert kern.band_cholesky(fac, bw)
    x = b.copy()
    kern.band_solve(fac, bw, x)
    np.testing.assert_allclose(x, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(A @ x, b, atol=1e-10)
    xi = b.copy()
    kern.band_solve_inv(fac, bw, 1.0 / fac[:, 0], xi)          # the interior point's solve
    np.testing.assert_allclose(xi, ref, rtol=1e-12, atol=1e-12)
    bad = ub.copy()
    bad[10, 0] = -1.0
    assert not kern.band_cholesky(bad, bw)


@pytest.mark.parametrize("n", [5, 9, 12, 61])
def test_bandwidth_8_kernels_are_bit_identical_to_the_general_loops(n):
    # the written-out half-bandwidth-8 factor and solve (the k = 3, order-2 Newton matrix) against the general
    # loops, run on the same matrix stored with one more (zero) diagonal: the same operations in the same order
    rng = np.random.default_rng(n)
    ub = rng.normal(size=(n, 9)) * 0.4
    ub[:, 0] = 6.0 + rng.random(n)
    for d in range(1, 9):
        ub[n - d:, d] = 0.0
    pad = np.zeros((n, 10))
    pad[:, :9] = ub
    b = rng.normal(size=n)
    A = np.diag(ub[:, 0])
    for d in range(1, min(9, n)):
        A += np.diag(ub[: n - d, d], d) + np.diag(ub[: n - d, d], -d)
    fac, fac9 = ub.copy(), pad.copy()
    assert kern.band_cholesky(fac, 8) and kern.band_cholesky(fac9, 9)
    assert np.array_equal(fac, fac9[:, :9]) and not fac9[:, 9].any()
    fac8, dinv = ub.copy(), np.empty(n)                         # the interior point's call: with 1 / R[j, j]
    assert kern._band_cholesky8(fac8, dinv)
    assert np.array_equal(fac8, fac) and np.array_equal(dinv, 1.0 / fac[:, 0])
    x, x9 = b.copy(), b.copy()
    kern.band_solve_inv(fac, 8, 1.0 / fac[:, 0], x)
    kern.band_solve_inv(fac9, 9, 1.0 / fac9[:, 0], x9)
    assert np.array_equal(x, x9)
    np.testing.assert_allclose(A @ x, b, rtol=1e-12, atol=1e-12)
    xd, xd9 = b.copy(), b.copy()                                # Newton's solve (divisions)
    kern.band_solve(fac, 8, xd)
    kern.band_solve(fac9, 9, xd9)
    assert np.array_equal(xd, xd9)
    np.testing.assert_allclose(xd, x, rtol=1e-12, atol=1e-12)
    bad = ub.copy()
    bad[n // 2, 0] = -1.0
    assert not kern.band_cholesky(bad, 8)


def test_k3_interior_point_kernels_are_bit_identical_to_the_general_ones():
    # the k = 3 loops of `pdip_general` written out (scaling, Newton matrix, corrector, Newton solve, step
    # lengths) against the general-k kernels on random interior points of the cones
    rng = np.random.default_rng(3)
    p, k, nn = 40, 3, 42
    cc = np.tile(kern.diff_coeffs(2), (p, 1)) * rng.uniform(0.5, 2.0, (p, 1))

    def interior():
        u1 = rng.normal(size=(p, k))
        return np.linalg.norm(u1, axis=1) + rng.uniform(0.01, 2.0, p), u1

    s0, s1 = interior()
    z0, z1 = interior()
    out = [[np.empty(p), np.empty((p, k + 1)), np.empty((p, k + 1)), np.empty((p, k + 1)), np.empty(p),
            np.empty((p, k))] for _ in range(2)]
    ib2s, cs, cz = np.empty(p), np.empty(p), np.empty(p)
    kern._nt_scaling(s0, s1, z0, z1, *out[0])
    kern._nt_scaling3(s0, s1, z0, z1, *out[1], ib2s, cs, cz)
    for a, b in zip(*out, strict=True):
        assert np.array_equal(a, b)
    beta, wb, vv, lam, h00, h01 = out[0]
    assert np.array_equal(ib2s, 1.0 / (beta * beta))
    np.testing.assert_allclose(cs, s0 ** 2 - (s1 ** 2).sum(axis=1), rtol=1e-9)
    np.testing.assert_allclose(cz, z0 ** 2 - (z1 ** 2).sum(axis=1), rtol=1e-9)

    ab = np.zeros((nn * k, 9))
    ab[:, 0] = 1.0
    ab3 = ab.copy()
    kern._assemble(ab, cc, beta, wb, np.empty((k, k)))
    kern._assemble3(ab3, cc, wb, ib2s)
    assert np.array_equal(ab, ab3)
    assert kern.band_cholesky(ab, 8)
    dinv = 1.0 / ab[:, 0]

    rx = rng.normal(size=(nn, k))
    rt, rp, rs = rng.normal(size=p), rng.normal(size=(p, k + 1)), -lam
    res = []
    for three in (False, True):
        dx, dt, ds, dz = np.empty((nn, k)), np.empty(p), np.empty((p, k + 1)), np.empty((p, k + 1))
        g, tmpn, tmpp, rhs = np.empty((p, k + 1)), np.empty((nn, k)), np.empty((p, k)), np.empty(nn * k)
        if three:
            kern._kkt_solve3(cc, ab, 8, dinv, beta, vv, wb, h00, h01, ib2s, rx, rt, rp, rs, g, tmpn, tmpp, rhs,
                             dx, dt, ds, dz)
        else:
            kern._kkt_solve(cc, k, ab, 8, dinv, beta, vv, wb, h00, h01, rx, rt, rp, rs, g, np.empty((p, k + 1)),
                            tmpn, tmpp, rhs, dx, dt, ds, dz)
        res.append((dx, dt, ds, dz, g))
    for a, b in zip(*res, strict=True):
        assert np.array_equal(a, b)
    dx, dt, ds, dz, g = res[0]
    step = kern._max_step3(s0, s1, cs, ds, z0, z1, cz, dz)
    assert step == min(kern._max_step(s0, s1, ds), kern._max_step(z0, z1, dz)) and 0.0 < step < np.inf

    rsc, rsc3, g3 = np.empty((p, k + 1)), np.empty((p, k + 1)), g.copy()
    kern._corrector(vv, ds, dz, beta, lam, g, rsc, 0.3, 0.7)
    kern._corrector3(vv, ds, dz, beta, lam, g3, rsc3, 0.3, 0.7)
    assert np.array_equal(rsc, rsc3) and np.array_equal(g[:, 1:], g3[:, 1:])


def test_newton_hessian_kernel_matches_the_numpy_reference():
    # Σ_q C_qᵀ (lw_q/‖v_q‖)(I − v̂ v̂ᵀ) C_q and Σ_q C_qᵀ lw_q v̂_q for k = 3, order 2, in upper band storage
    rng = np.random.default_rng(5)
    nk, k = 30, 3
    nn = nk + 2
    cc = rng.normal(size=(nk, 3))
    lwk = rng.uniform(0.5, 3.0, nk)
    v = rng.normal(size=(nk, k))
    nvs = np.linalg.norm(v, axis=1)
    grad0, ub0 = rng.normal(size=(nn, k)), rng.normal(size=(nn * k, 9))
    grad, ub = grad0.copy(), ub0.copy()
    kern._newton_hessian3(nk, cc, lwk, v, nvs, grad, ub)
    Hd = np.zeros((nn * k, nn * k))
    gd = np.zeros((nn, k))
    for q in range(nk):
        C = np.kron(cc[q][None, :], np.eye(k))                  # (k, 3k) on nodes q … q + 2
        vh = v[q] / nvs[q]
        sl = slice(q * k, (q + 3) * k)
        Hd[sl, sl] += C.T @ ((lwk[q] / nvs[q]) * (np.eye(k) - np.outer(vh, vh))) @ C
        gd[q:q + 3] += np.outer(cc[q], lwk[q] * vh)
    np.testing.assert_allclose(grad - grad0, gd, rtol=1e-10, atol=1e-12)
    for d in range(9):
        np.testing.assert_allclose(ub[: nn * k - d, d] - ub0[: nn * k - d, d], np.diag(Hd, d), rtol=1e-10,
                                   atol=1e-12)


def test_soc_step_length():
    # (u0, u1) = (1, 0) moving along (0, 1): boundary where 1 = alpha
    assert kern._soc_step(1.0, np.array([0.0, 0.0]), 0.0, np.array([1.0, 0.0])) == pytest.approx(1.0)
    # moving into the cone: no boundary
    assert kern._soc_step(1.0, np.array([0.5, 0.0]), 1.0, np.array([0.0, 0.0])) == np.inf
    # towards the apex from (2, 1): u0 + a d0 = |u1 + a d1| at a = 1 for d = (−1, −1)... (1, 0): inside;
    # boundary at 2 − a = |1 − a|·… solve numerically
    a = kern._soc_step(2.0, np.array([1.0]), -1.0, np.array([0.0]))
    assert 2.0 - a == pytest.approx(1.0)


# --------------------------------------------------------------------------------------------------------
# the full fit
# --------------------------------------------------------------------------------------------------------
def test_noise_level_recovers_sigma_per_axis():
    rng = np.random.default_rng(1)
    y, x, _, _ = standin(2000, 3, 20, 1, noise=0.0)
    y = x + rng.normal(size=x.shape) * np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(tf.noise_level(y), [0.5, 1.0, 2.0], rtol=0.08)
    np.testing.assert_allclose(tf.noise_level(y - x, order=1), [0.5, 1.0, 2.0], rtol=0.08)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_kinks_and_slopes(seed):
    """Kinks of ~1-σ slope changes per frame are found to a fraction of a frame and the slope error is a few
    % of the mean speed away from them."""
    y, x, kt, slope = standin(400, 3, 6, seed, noise=1.0, speed=0.7)
    fit = tf.fit_trend(y, kink_cost=12.0)
    assert len(fit.knots) == len(kt)
    dt = np.abs(fit.knots - kt)
    assert np.median(dt) < 0.3 and np.max(dt) < 1.0
    t = np.arange(400)
    away = np.min(np.abs(t[:, None] - kt[None, :]), axis=1) > 2
    err = np.sqrt(np.mean(np.sum((fit.derivative - slope) ** 2, axis=1)[away]))
    assert err < 0.05 * np.mean(np.linalg.norm(slope, axis=1))
    # the fitted trajectory is continuous and piecewise linear with exactly those kinks
    d2 = tf.difference_norms(fit.values)
    assert np.sum(d2 > 1e-8 * d2.max()) <= 2 * len(kt)
    np.testing.assert_allclose(fit.noise, 1.0, rtol=0.25)    # MAD of 400 differences


def test_fit_with_missing_frames_and_units():
    """Data in metres at sub-millimetre noise, with gaps: the same kinks as without gaps."""
    y, x, kt, slope = standin(300, 3, 4, 4, noise=1.0, speed=0.8)
    scale = 2e-4                                   # 0.2 mm noise
    rng = np.random.default_rng(4)
    mask = rng.random(300) > 0.1
    mask[100:104] = False
    ym = np.where(mask[:, None], y * scale + 0.01, np.nan)
    fit = tf.fit_trend(ym, kink_cost=12.0, mask=mask)
    assert len(fit.knots) == len(kt)
    assert np.max(np.abs(fit.knots - kt)) < 1.0
    assert np.all(np.isfinite(fit.values)) and np.all(np.isfinite(fit.derivative))
    np.testing.assert_allclose(fit.noise, scale, rtol=0.2)
    t = np.arange(300)
    away = np.min(np.abs(t[:, None] - kt[None, :]), axis=1) > 2
    err = np.abs(fit.derivative - slope * scale)[away]
    assert np.sqrt(np.mean(err**2)) < 0.05 * np.mean(np.abs(slope * scale))


def test_straight_line_has_no_kinks_and_exact_data_are_fine():
    t = np.arange(100.0)
    y = np.column_stack([0.1 * t, -0.2 * t + 3, 0.05 * t])
    fit = tf.fit_trend(y, kink_cost=12.0)
    assert len(fit.knots) == 0
    np.testing.assert_allclose(fit.values, y, atol=1e-9)
    rng = np.random.default_rng(0)
    fit = tf.fit_trend(y + rng.normal(size=y.shape) * 0.01, kink_cost=12.0)
    assert len(fit.knots) == 0
    np.testing.assert_allclose(fit.derivative, [[0.1, -0.2, 0.05]] * 100, atol=2e-3)


def test_piecewise_constant_fit_finds_jumps():
    rng = np.random.default_rng(5)
    levels = rng.normal(size=(5, 3)) * 4
    y = np.repeat(levels, 30, axis=0) + rng.normal(size=(150, 3))
    fit = tf.fit_trend(y, kink_cost=12.0, order=1)
    np.testing.assert_allclose(fit.knots, [29.5, 59.5, 89.5, 119.5])
    np.testing.assert_allclose(fit.jumps, np.diff(levels, axis=0), atol=1.0)


# --------------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"lam": 0.0}, "lam"),
    ({"lam": float("nan")}, "lam"),
    ({"lam": 1.0, "weights": np.zeros(18)}, "weights"),
    ({"lam": 1.0, "weights": np.ones(3)}, "weights"),
    ({"lam": 1.0, "order": 4}, "order"),
    ({"lam": 1.0, "mask": np.ones(3, bool)}, "mask"),
    ({"lam": 1.0, "solver": "scs"}, "solver"),
])
def test_trend_filter_rejects_bad_input(kwargs, match):
    y = np.arange(20.0)
    with pytest.raises(tf.TrendFilterError, match=match):
        tf.trend_filter(y, **kwargs)


def test_non_finite_observed_data_and_too_few_frames_are_rejected():
    y = np.arange(20.0)
    y[3] = np.nan
    with pytest.raises(tf.TrendFilterError, match="finite"):
        tf.trend_filter(y, lam=1.0)
    mask = np.zeros(20, bool)
    mask[0] = True
    with pytest.raises(tf.TrendFilterError, match="observed"):
        tf.trend_filter(np.arange(20.0), lam=1.0, mask=mask)
    with pytest.raises(tf.TrendFilterError, match="kink_cost"):
        tf.fit_trend(np.arange(20.0), kink_cost=-1.0)
    with pytest.raises(tf.TrendFilterError, match="Y"):
        tf.trend_filter(np.zeros((4, 3, 2)), lam=1.0)


def test_piecewise_constant_polish_covers_frames_on_a_jump_time():
    """A jump time on a whole frame (a two-row cluster) belongs to the segment after it, not to none."""
    y = np.repeat([[0.0], [3.0]], 50, axis=0) + np.linspace(-0.1, 0.1, 100)[:, None]
    values, _, times, jumps, _ = tf._polish_constant(y, np.ones(100), np.array([50.0]))
    assert np.all(np.isfinite(values))
    np.testing.assert_allclose(values[:50, 0], y[:50, 0].mean())
    np.testing.assert_allclose(values[50:, 0], y[50:, 0].mean())
    np.testing.assert_allclose(jumps, [[y[50:, 0].mean() - y[:50, 0].mean()]])


def test_hinge_rss_kernel_matches_the_numpy_reference():
    rng = np.random.default_rng(2)
    t = np.sort(rng.uniform(0, 40, 60))
    y = np.column_stack([np.abs(t - 17.3), 0.5 * t, np.maximum(t - 17.3, 0)]) + rng.normal(size=(60, 3)) * 0.1
    m = rng.uniform(0.2, 1.0, 60)
    taus = np.linspace(2, 38, 91)
    out = np.empty(91)
    kern.hinge_rss_grid(t, y, m, taus, out)
    ref = tf._hinge_rss(t, y, m, taus)
    np.testing.assert_allclose(out, ref, rtol=1e-9, atol=1e-9)
    assert abs(taus[np.argmin(out)] - 17.3) < 0.5
    # the O(n + G) version for sorted times, also far from the time origin (t ~ 450 frames)
    m[5] = 0.0
    for shift in (0.0, 450.0):
        ref = tf._hinge_rss(t + shift, y, m, taus + shift)
        kern.hinge_rss_sorted(t + shift, y, m, taus + shift, out)
        np.testing.assert_allclose(out, ref, rtol=1e-9, atol=1e-7)
        assert np.argmin(out) == np.argmin(ref)
    # τ in any order, on and off the data's times (the kernel walks to each τ's split point from the last one)
    tq = np.concatenate([taus, t[::7], [t[0] - 1.0, t[-1] + 1.0]])
    perm = rng.permutation(tq.shape[0])
    srt, shuf = np.empty(tq.shape[0]), np.empty(tq.shape[0])
    kern.hinge_rss_sorted(t, y, m, np.sort(tq), srt)
    kern.hinge_rss_sorted(t, y, m, tq[perm], shuf)
    assert np.array_equal(shuf, srt[np.argsort(np.argsort(tq))][perm])
    np.testing.assert_allclose(shuf, tf._hinge_rss(t, y, m, tq[perm]), rtol=1e-9, atol=1e-7)


def test_spline_and_prune_kernels_match_the_numpy_reference():
    """spline_fit (node values, slope changes, their variances via the Takahashi band of H⁻¹) against
    `_Spline`, and the backward elimination prune_linear against `_prune_linear_numpy`, with missing frames,
    unequal weights and knots of every size (some too small to pay a cost of 6)."""
    y, _, kt, _ = standin(300, 3, 11, 5, noise=0.5)
    t = np.arange(300.0)
    m = np.random.default_rng(4).uniform(0.5, 1.5, 300)
    m[::9] = 0.0
    obs = m > 0
    times = np.sort(np.concatenate([kt, [40.3, 41.9, 150.6, 299.5]]))     # extra knots the data do not need
    for tk in (times, times[:1], np.zeros(0)):
        sp = tf._Spline.fit(t[obs], y[obs], m[obs], tk, 300)
        K = len(tk)
        theta, jumps, var = np.empty((K + 2, 3)), np.empty((K, 3)), np.empty(K)
        kern.spline_fit(t[obs], np.ascontiguousarray(y[obs]), m[obs], tk, 300, theta, jumps, var)
        np.testing.assert_allclose(theta, sp.theta, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(jumps, sp.jumps(), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(var, sp._jump_variance(), rtol=1e-8)
        values, deriv, jumps2, sig = tf._spline_fit(t[obs], y[obs], m[obs], tk, 300, t)
        v0, d0 = sp.evaluate(t)
        np.testing.assert_allclose(values, v0, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(deriv, d0, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(sig, sp.significance(), rtol=1e-8)
    keep = tf._prune_linear(t[obs], y[obs], m[obs], times, 6.0, 300)
    ref = tf._prune_linear_numpy(t[obs], y[obs], m[obs], times, 6.0, 300)
    np.testing.assert_array_equal(keep, ref)
    assert 0 < keep.sum() < len(times) and keep[np.searchsorted(times, kt)].all()


def test_refine_times_kernel_matches_the_numpy_reference():
    y, _, kt, _ = standin(300, 3, 6, 9, noise=0.5)
    t = np.arange(300.0)
    m = np.ones(300)
    m[::7] = 0.0                                  # some missing frames
    obs = m > 0
    start = np.round(kt) + 0.5
    lo, hi = start - 2.0, start + 2.0
    ref = tf._refine_times_numpy(t[obs], y[obs], m[obs], start, lo, hi)
    out = tf._refine_times(t[obs], y[obs], m[obs], start, lo, hi)
    # the kernel sums the normal equations from suffix sums, the reference point by point: the residual sums
    # agree to ~1e-15 of Σ y², which moves a parabola vertex by far less than 1e-6 frame
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)
    assert np.max(np.abs(out - kt)) < 0.5


def test_merge_kernel_matches_the_numpy_reference():
    """Two kinks 1.5 frames apart that one kink explains merge (the same pair and time in both versions);
    two real kinks 8 frames apart do not."""
    rng = np.random.default_rng(4)
    t = np.arange(120.0)
    x = np.column_stack([np.abs(t - 40.3) * 0.8, np.maximum(t - 80.0, 0) * 0.6,
                         0.1 * t + 0.8 * np.maximum(t - 48.3, 0)])
    y = x + rng.normal(size=x.shape) * 0.3
    m = np.ones(120)
    for times, merges in ((np.array([39.6, 41.1, 48.3, 80.0]), True), (np.array([40.3, 48.3, 80.0]), False)):
        lo, hi = times - 1.0, times + 1.0
        ref = tf._merge_close_numpy(t, y, m, times, lo, hi, 6.0)
        out = tf._merge_close(t, y, m, times, lo, hi, 6.0)
        assert ref[3] == out[3] == merges
        for a, b in zip(ref[:3], out[:3], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-9)
        if merges:
            assert len(out[0]) == 3 and abs(out[0][0] - 40.3) < 0.6


@pytest.mark.parametrize("seed", [0, 1])
def test_cold_finish_by_newton_reaches_the_cvxpy_objective(seed):
    # the cold start (full-size interior point to a gap of 1e-8, knots above 1e-5 of the largest) is finished
    # by Newton's method alone, and its point is not above cvxpy's objective (the line search and decrement
    # use the objective's change, which does not cancel against ½ Σ m y²)
    y, _, _, _ = standin(400, 3, 12, seed)
    y = np.ascontiguousarray(y - y.mean(axis=0))
    m, lw = np.ones(400), np.full(398, 8.0)
    x = y.copy()
    kern.pdip_solve(y, m, lw, 2, x, 1e-8, 200)
    a = np.linalg.norm(np.diff(x, 2, axis=0), axis=1)
    active = a > 1e-5 * a.max()
    info = kern.active_set_solve(y, m, lw, 2, active, x, True, 1e-11, 1e-7, 400)
    assert info[1] == 0 and info[2] == 0 and info[3] >= 1
    oc = tf.objective(y, tf._solve_cvxpy(y, m, lw, 2), lam=1.0, weights=lw)
    assert (tf.objective(y, x, lam=1.0, weights=lw) - oc) / oc < 1e-9


def test_a_stall_just_short_of_the_tolerance_is_accepted():
    """A short piece of a real track (14 frames, 4 missing, one weak knot weight) whose optimum is one straight
    line: the interior-point method stalls at a relative gap of ~5e-11 against 1e-11. That is the optimum to
    rounding (the cvxpy objective), not a failure."""
    y = np.array([[-0.02, -0.07, 0.1], [1.47, -0.08, 0.1], [-0.79, -0.1, -0.72], [0.0, 0.0, 0.0],
                  [1.0, -0.05, -0.06], [1.23, -0.1, 0.11], [0.0, 0.0, 0.0], [-5.21, 0.43, 0.35],
                  [-1.52, 0.51, 0.43], [1.59, -0.11, 0.14], [1.65, -0.18, 0.08], [0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0], [0.59, -0.26, -0.53]])
    m = np.array([1, 1, 1, 0, 1, 1, 0, 1, 1, 1, 1, 0, 0, 1], dtype=np.float64)
    lw = np.full(12, 60.0)
    lw[6] = 11.42
    x0 = tf._fill_missing(y, m)
    info = kern.pdip_solve(y, m, lw, 2, x0, tf._RELTOL, 200)
    assert info[1] == 2 and info[2] <= 1e-10 * abs(info[3])          # the stall this guards
    x = tf._solve_interior(y, m, lw, 2)
    xc = tf.trend_filter(y, lam=1.0, weights=lw, mask=m, order=2, solver="cvxpy")
    obj = tf.objective(y, x, lam=1.0, weights=lw, mask=m, order=2)
    assert obj <= tf.objective(y, xc, lam=1.0, weights=lw, mask=m, order=2) * (1 + 1e-6)


def test_a_stall_far_from_the_tolerance_goes_to_the_reference_solver():
    """A 25-frame piece of a reconstructed track fitted at noise scale 3.07 (the stage's reweighted weights):
    the interior-point method stalls at a relative gap of 7e-9, beyond what rounding explains; `rodtrack fit`
    stopped with a TrendFilterError. The fast path now hands such a solve to cvxpy + Clarabel."""
    d = np.load(Path(__file__).parents[1] / "data" / "trendfilter_order2_stall.npz")
    y, m, lw = d["y"], d["m"], d["lw"]
    x0 = tf._fill_missing(y, m)
    info = kern.pdip_solve(y, m, lw, 2, x0, tf._RELTOL, 200)
    assert info[1] == 2 and info[2] > tf._STALL_GAP * abs(info[3])    # the stall this guards
    x = tf._solve_interior(y, m, lw, 2)
    o_stalled, o_x = (tf.objective(y, v, lam=1.0, weights=lw, mask=m, order=2) for v in (x0, x))
    assert o_x <= o_stalled and (o_stalled - o_x) < 1e-7 * o_stalled    # no worse than the stalled point
    assert not np.array_equal(x, x0)                                    # and not that point
    fast = tf.trend_filter(y, lam=1.0, weights=lw, mask=m, order=2, solver="fast")
    ref = tf.trend_filter(y, lam=1.0, weights=lw, mask=m, order=2, solver="cvxpy")
    o_fast, o_ref = (tf.objective(y, v, lam=1.0, weights=lw, mask=m, order=2) for v in (fast, ref))
    assert abs(o_fast - o_ref) <= 1e-6 * abs(o_ref)


def test_order_one_with_missing_frames_is_solved_on_the_observed_frames():
    """The ω fit of a real track (228 frames, three runs of 5, 3 and 23 missing frames, reweighted penalty):
    the full-size interior-point problem has a flat direction inside the runs and stalled at a relative gap
    of 3e-9 (`rodtrack fit` stopped with a TrendFilterError). Collapsing each run into its edge of smallest
    weight is exact (`_collapse_missing`) and the reduced problem is well posed."""
    d = np.load(Path(__file__).parents[1] / "data" / "trendfilter_order1_stall.npz")
    y, m, lw = d["y"], d["m"], d["lw"]
    x0 = tf._fill_missing(y, m)
    info = kern.pdip_solve(y, m, lw, 1, x0, tf._RELTOL, 200)
    assert info[1] == 2 and info[2] > tf._STALL_GAP * abs(info[3])    # the stall this guards
    x, _ = tf._solve_fast(y, m, lw, 1)
    xc = tf.trend_filter(y, lam=1.0, weights=lw, mask=m, order=1, solver="cvxpy")
    obj = tf.objective(y, x, lam=1.0, weights=lw, mask=m, order=1)
    oc = tf.objective(y, xc, lam=1.0, weights=lw, mask=m, order=1)
    assert obj <= oc * (1 + 1e-9) and rel_gap(obj, oc) < 1e-6
    np.testing.assert_allclose(x[m > 0], xc[m > 0], atol=1e-4 * np.ptp(y))
    # each run's jump sits at its edge of smallest weight: constant on either side of it
    obs = np.flatnonzero(m > 0)
    for a, b in zip(obs[:-1], obs[1:], strict=True):
        if b - a > 1:
            e = a + int(np.argmin(lw[a:b]))
            assert np.all(x[a:e + 1] == x[a]) and np.all(x[e + 1:b + 1] == x[b])


def test_neighbouring_kink_rows_bending_against_each_other_are_two_knots():
    """One kink between two frames shows in two neighbouring rows of D² X bending alike (one knot); two rows
    bending against each other are two kinks a frame apart (the sides of a spike, the ramp of a jump). A
    2-frame spike of 40 noise levels: with one knot per run the fit puts one knot on the spike and two 30
    frames away from it (at 41 and 126: the spike pulls the least squares); with the runs split by direction
    it has its three knots at the spike."""
    first, last = tf._runs(np.array([10, 11, 30, 31, 32]), np.array([[1.0, 0.0], [0.5, 0.1], [1.0, 0.0],
                                                                         [-1.0, 0.2], [0.8, 0.0]]))
    np.testing.assert_array_equal(first, [10, 30, 31, 32])
    np.testing.assert_array_equal(last, [11, 30, 31, 32])
    np.testing.assert_array_equal(np.c_[tf._runs(np.array([3, 4, 9]))], [[3, 4], [9, 9]])
    rng = np.random.default_rng(3)
    y = np.outer(np.arange(160.0), [0.2, -0.1, 0.05]) + rng.normal(size=(160, 3))
    y[70:72] += [0.0, 40.0, -12.0]
    fit = tf.fit_trend(y, kink_cost=6.0, order=2, noise=1.0, min_significance=3.0)
    assert len(fit.knots) == 3 and np.all(np.abs(fit.knots - [69.0, 70.5, 72.0]) < 0.6)


@pytest.mark.parametrize("k", [1, 3])
def test_order_one_with_one_observed_frame_is_that_frame(k):
    """All frames but one missing: the order-1 fit is the one observed value everywhere (objective 0), for a
    vector as for a scalar (the collapse to the observed frames leaves a problem of one frame)."""
    rng = np.random.default_rng(5)
    y = np.cumsum(rng.normal(size=(40, k)), axis=0)
    m = np.zeros(40)
    m[17] = 1.0
    x = tf.trend_filter(y, lam=1.0, mask=m, order=1)
    np.testing.assert_allclose(x, np.repeat(y[17:18], 40, axis=0), rtol=1e-12)
