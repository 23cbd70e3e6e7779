"""numba kernels of the trend filter (`tracker.trendfilter`).

Problem::

    minimise  ½ Σ_t m_t ‖y_t − x_t‖²  +  Σ_j lw_j ‖(D x)_j‖₂

with ``D`` the order-th difference operator of shape (n − order, n) applied to each of the k columns.

- `pdip_general`: a primal–dual interior-point method (Mehrotra predictor–corrector, Nesterov–Todd scaling,
  Vandenberghe 2010 "The CVXOPT linear and quadratic cone program solvers") for the more general problem
  ``min ½ θᵀ(H ⊗ I_k)θ − Bᵀθ + Σ_q lw_q ‖C_q θ‖`` with H tridiagonal and each C_q acting on the
  order + 1 consecutive nodes q … q + order. The cones' scalar parts are eliminated, which leaves
  ``(H ⊗ I + Σ_q C_qᵀ S_q C_q) dθ = b`` with S_q = (I − c_q g_q g_qᵀ)/β_q²: a band matrix of half-bandwidth
  k (order + 1) − 1 in the interleaved ordering, factored by a banded Cholesky in O(N k² order²).
- `active_set_solve`: the knots (indices j where (D x)_j ≠ 0) as an active set. With the knots fixed, x is a
  spline with nodes at the knots (piecewise linear for order 2, piecewise constant for order 1) and the
  problem in the node values is small; it is solved by `pdip_general`. The dual vector u of Dᵀu = M(y − x)
  certifies optimality (‖u_j‖ ≤ lw_j off the knots); the strongest violator of each run of violations
  becomes a knot, knots whose slope change vanishes are dropped, and the small problem is solved again.
  Each round costs O(n k) plus O(K) interior-point iterations for K knots, and a warm start from the
  previous reweighting step's knots usually needs one or two rounds. The solution is exactly zero in
  (D x) off its knots.
- `fused_lasso_dp`: the exact O(n) dynamic programme for k = 1, order 1 (Johnson 2013).

For k = 3 and order 2 (the tracker's case) the hot loops are also written out with k and the bandwidth (8)
literal (`_nt_scaling3`, `_assemble3`, `_corrector3`, `_kkt_solve3`, `_max_step3`, `_newton_hessian3`,
`_band_cholesky8`, `_band_solve8`): the same floating-point operations in the same order as
the general loops, so the results are bit-identical (the tests compare them kernel by kernel), about twice as
fast.

The pure-numpy references are in `tracker.trendfilter` (``_band_solve_numpy``) and the tests compare every
kernel with cvxpy + Clarabel.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def diff_coeffs(order):
    """Coefficients c_0 … c_order of (D x)_j = Σ_i c_i x_{j+i} (alternating binomials)."""
    c = np.empty(order + 1)
    for i in range(order + 1):
        b = 1.0
        for q in range(i):
            b = b * (order - q) / (q + 1)
        c[i] = b if (order - i) % 2 == 0 else -b
    return c


@njit(cache=True, error_model="numpy")
def band_cholesky(ub, bw):
    """In-place Cholesky A = Rᵀ R of a symmetric positive definite band matrix (right-looking).

    ``ub[j, d]`` holds A[j, j + d] for d = 0 … bw on entry and R[j, j + d] on exit. Returns False when a
    pivot is not positive (the matrix is not positive definite).
    """
    n = ub.shape[0]
    if bw == 8:
        return _band_cholesky8(ub, np.empty(n))
    for j in range(n):
        piv = ub[j, 0]
        if not piv > 0.0:
            return False
        r = math.sqrt(piv)
        ub[j, 0] = r
        inv = 1.0 / r
        dmax = min(bw, n - 1 - j)
        for d in range(1, dmax + 1):
            ub[j, d] *= inv
        for d in range(1, dmax + 1):
            f = ub[j, d]
            row = j + d
            for e in range(0, dmax - d + 1):
                ub[row, e] -= f * ub[j, d + e]
    return True


@njit(cache=True, error_model="numpy")
def _band_cholesky8(ub, dinv):
    """`band_cholesky` for half-bandwidth 8 (k = 3, order 2: the interior point's Newton matrix), the update
    of the 8 rows below each pivot written out: the same operations in the same order (bit-identical factor),
    about twice as fast. Also stores the pivots' reciprocals 1 / R[j, j] in dinv (for `band_solve_inv`).
    """
    n = ub.shape[0]
    for j in range(n):
        piv = ub[j, 0]
        if not piv > 0.0:
            return False
        r = math.sqrt(piv)
        ub[j, 0] = r
        inv = 1.0 / r
        dinv[j] = inv
        if j + 8 < n:
            u1 = ub[j, 1] * inv
            ub[j + 1, 0] -= u1 * u1                 # the next pivot first: it is on the critical path
            u2 = ub[j, 2] * inv
            u3 = ub[j, 3] * inv
            u4 = ub[j, 4] * inv
            u5 = ub[j, 5] * inv
            u6 = ub[j, 6] * inv
            u7 = ub[j, 7] * inv
            u8 = ub[j, 8] * inv
            ub[j, 1] = u1
            ub[j, 2] = u2
            ub[j, 3] = u3
            ub[j, 4] = u4
            ub[j, 5] = u5
            ub[j, 6] = u6
            ub[j, 7] = u7
            ub[j, 8] = u8
            ub[j + 1, 1] -= u1 * u2
            ub[j + 1, 2] -= u1 * u3
            ub[j + 1, 3] -= u1 * u4
            ub[j + 1, 4] -= u1 * u5
            ub[j + 1, 5] -= u1 * u6
            ub[j + 1, 6] -= u1 * u7
            ub[j + 1, 7] -= u1 * u8
            ub[j + 2, 0] -= u2 * u2
            ub[j + 2, 1] -= u2 * u3
            ub[j + 2, 2] -= u2 * u4
            ub[j + 2, 3] -= u2 * u5
            ub[j + 2, 4] -= u2 * u6
            ub[j + 2, 5] -= u2 * u7
            ub[j + 2, 6] -= u2 * u8
            ub[j + 3, 0] -= u3 * u3
            ub[j + 3, 1] -= u3 * u4
            ub[j + 3, 2] -= u3 * u5
            ub[j + 3, 3] -= u3 * u6
            ub[j + 3, 4] -= u3 * u7
            ub[j + 3, 5] -= u3 * u8
            ub[j + 4, 0] -= u4 * u4
            ub[j + 4, 1] -= u4 * u5
            ub[j + 4, 2] -= u4 * u6
            ub[j + 4, 3] -= u4 * u7
            ub[j + 4, 4] -= u4 * u8
            ub[j + 5, 0] -= u5 * u5
            ub[j + 5, 1] -= u5 * u6
            ub[j + 5, 2] -= u5 * u7
            ub[j + 5, 3] -= u5 * u8
            ub[j + 6, 0] -= u6 * u6
            ub[j + 6, 1] -= u6 * u7
            ub[j + 6, 2] -= u6 * u8
            ub[j + 7, 0] -= u7 * u7
            ub[j + 7, 1] -= u7 * u8
            ub[j + 8, 0] -= u8 * u8
        else:
            dmax = n - 1 - j
            for d in range(1, dmax + 1):
                ub[j, d] *= inv
            for d in range(1, dmax + 1):
                f = ub[j, d]
                row = j + d
                for e in range(0, dmax - d + 1):
                    ub[row, e] -= f * ub[j, d + e]
    return True


@njit(cache=True, error_model="numpy")
def band_solve(ub, bw, b):
    """Solve Rᵀ R x = b in place of `b` with the factor of `band_cholesky`."""
    n = ub.shape[0]
    if bw == 8 and n > 8:
        _band_solve8(ub, ub[:, 0], b, True)
        return
    for j in range(n):
        b[j] /= ub[j, 0]
        f = b[j]
        for d in range(1, min(bw, n - 1 - j) + 1):
            b[j + d] -= ub[j, d] * f
    for j in range(n - 1, -1, -1):
        s = b[j]
        for d in range(1, min(bw, n - 1 - j) + 1):
            s -= ub[j, d] * b[j + d]
        b[j] = s / ub[j, 0]


@njit(cache=True, error_model="numpy")
def band_solve_inv(ub, bw, inv, b):
    """`band_solve` with the reciprocals of the factor's diagonal given (inv[j] = 1 / R[j, j]): no division on
    the substitutions' critical path (about 25 % faster).
    """
    n = ub.shape[0]
    if bw == 8 and n > 8:
        _band_solve8(ub, inv, b, False)
        return
    for j in range(n):
        f = b[j] * inv[j]
        b[j] = f
        for d in range(1, min(bw, n - 1 - j) + 1):
            b[j + d] -= ub[j, d] * f
    for j in range(n - 1, -1, -1):
        s = b[j]
        for d in range(1, min(bw, n - 1 - j) + 1):
            s -= ub[j, d] * b[j + d]
        b[j] = s * inv[j]


@njit(cache=True, error_model="numpy")
def _band_solve8(ub, inv, b, divide):
    """`band_solve` (`divide`: by the factor's diagonal) and `band_solve_inv` (else: times its reciprocals
    `inv`) for half-bandwidth 8 and n > 8: the 8 entries of b next to the substitution's row held in locals (no
    store-to-load round trip on the critical path); the same operations in the same order (bit-identical),
    about a third faster.
    """
    n = ub.shape[0]
    j0 = n - 8
    c0 = b[0]
    c1 = b[1]
    c2 = b[2]
    c3 = b[3]
    c4 = b[4]
    c5 = b[5]
    c6 = b[6]
    c7 = b[7]
    for j in range(j0):
        c8 = b[j + 8]
        f = c0 / ub[j, 0] if divide else c0 * inv[j]
        b[j] = f
        c0 = c1 - ub[j, 1] * f
        c1 = c2 - ub[j, 2] * f
        c2 = c3 - ub[j, 3] * f
        c3 = c4 - ub[j, 4] * f
        c4 = c5 - ub[j, 5] * f
        c5 = c6 - ub[j, 6] * f
        c6 = c7 - ub[j, 7] * f
        c7 = c8 - ub[j, 8] * f
    b[j0] = c0
    b[j0 + 1] = c1
    b[j0 + 2] = c2
    b[j0 + 3] = c3
    b[j0 + 4] = c4
    b[j0 + 5] = c5
    b[j0 + 6] = c6
    b[j0 + 7] = c7
    for j in range(j0, n):
        f = b[j] / ub[j, 0] if divide else b[j] * inv[j]
        b[j] = f
        for d in range(1, n - j):
            b[j + d] -= ub[j, d] * f
    for j in range(n - 1, j0 - 1, -1):
        s = b[j]
        for d in range(1, n - j):
            s -= ub[j, d] * b[j + d]
        b[j] = s / ub[j, 0] if divide else s * inv[j]
    x1 = b[j0]
    x2 = b[j0 + 1]
    x3 = b[j0 + 2]
    x4 = b[j0 + 3]
    x5 = b[j0 + 4]
    x6 = b[j0 + 5]
    x7 = b[j0 + 6]
    x8 = b[j0 + 7]
    for j in range(j0 - 1, -1, -1):
        s = b[j]
        s -= ub[j, 1] * x1
        s -= ub[j, 2] * x2
        s -= ub[j, 3] * x3
        s -= ub[j, 4] * x4
        s -= ub[j, 5] * x5
        s -= ub[j, 6] * x6
        s -= ub[j, 7] * x7
        s -= ub[j, 8] * x8
        s = s / ub[j, 0] if divide else s * inv[j]
        b[j] = s
        x8 = x7
        x7 = x6
        x6 = x5
        x5 = x4
        x4 = x3
        x3 = x2
        x2 = x1
        x1 = s


@njit(cache=True, error_model="numpy", inline="always")
def _ray_exit(a2, b, c):
    """Where the ray u + α d (u inside) leaves a second-order cone: the first α ≥ 0 at which
    (u0 + α d0)² − ‖u1 + α d1‖² = a2 α² + 2 b α + c falls to 0, inf if it never leaves; a2 = d0² − ‖d1‖²,
    b = u0 d0 − u1·d1, c = u0² − ‖u1‖² (`_soc_step`, `_cone_step3`).
    """
    if a2 < 0.0:
        sq = math.sqrt(max(b * b - a2 * c, 0.0))
        return c / (sq - b) if b < 0.0 else (b + sq) / (-a2)
    if b >= 0.0:
        return np.inf
    disc = b * b - a2 * c
    if disc < 0.0:
        return np.inf
    return c / (math.sqrt(disc) - b)


@njit(cache=True, error_model="numpy")
def _soc_step(u0, u1, d0, d1):
    """Largest α ≥ 0 with (u0, u1) + α (d0, d1) in the second-order cone (u strictly inside); inf if none."""
    nu = 0.0
    nd = 0.0
    ud = 0.0
    for a in range(u1.shape[0]):
        nu += u1[a] * u1[a]
        nd += d1[a] * d1[a]
        ud += u1[a] * d1[a]
    nu = math.sqrt(nu)
    c = (u0 - nu) * (u0 + nu)
    return _ray_exit(d0 * d0 - nd, u0 * d0 - ud, c)


@njit(cache=True, error_model="numpy")
def _max_step(u0, u1, d):
    """Largest α ≥ 0 keeping every cone point (u0[j], u1[j]) + α (d[j, 0], d[j, 1:]) in its cone."""
    p, k = u1.shape
    best = np.inf
    for j in range(p):
        nu = 0.0
        nd = 0.0
        ud = 0.0
        for a in range(k):
            nu += u1[j, a] * u1[j, a]
            nd += d[j, a + 1] * d[j, a + 1]
            ud += u1[j, a] * d[j, a + 1]
        nu = math.sqrt(nu)
        c = (u0[j] - nu) * (u0[j] + nu)
        d0 = d[j, 0]
        a2 = d0 * d0 - nd
        b = u0[j] * d0 - ud
        if a2 < 0.0:
            sq = math.sqrt(max(b * b - a2 * c, 0.0))
            st = c / (sq - b) if b < 0.0 else (b + sq) / (-a2)
        elif b >= 0.0:
            continue
        else:
            disc = b * b - a2 * c
            if disc < 0.0:
                continue
            st = c / (math.sqrt(disc) - b)
        if st < best:
            best = st
    return best


@njit(cache=True, error_model="numpy")
def _jnorm(u0, u1):
    """sqrt(u0² − ‖u1‖²) for u strictly inside the cone (computed as a product to keep precision)."""
    nu = 0.0
    for a in range(u1.shape[0]):
        nu += u1[a] * u1[a]
    nu = math.sqrt(nu)
    return math.sqrt(max((u0 - nu) * (u0 + nu), 1e-300))


@njit(cache=True, error_model="numpy")
def _hmul(h0, h1, order_h, theta, out):
    """Compute out = (H ⊗ I) θ for H with diagonal h0 and superdiagonal h1 (order_h = 1) or diagonal only (0)."""
    nn, k = theta.shape
    for i in range(nn):
        for a in range(k):
            s = h0[i] * theta[i, a]
            if order_h == 1:
                if i < nn - 1:
                    s += h1[i] * theta[i + 1, a]
                if i > 0:
                    s += h1[i - 1] * theta[i - 1, a]
            out[i, a] = s


@njit(cache=True, error_model="numpy")
def _cmul(cc, theta, out):
    """out_q = C_q θ = Σ_i cc[q, i] θ_{q+i}."""
    p, k = out.shape
    w = cc.shape[1]
    if w == 3:                  # order 2, unrolled (about twice as fast)
        for q in range(p):
            c0 = cc[q, 0]
            c1 = cc[q, 1]
            c2 = cc[q, 2]
            for a in range(k):
                out[q, a] = c0 * theta[q, a] + c1 * theta[q + 1, a] + c2 * theta[q + 2, a]
        return
    for q in range(p):
        for a in range(k):
            s = 0.0
            for i in range(w):
                s += cc[q, i] * theta[q + i, a]
            out[q, a] = s


@njit(cache=True, error_model="numpy")
def _ctmul(cc, u, out):
    """Compute out = Σ_q C_qᵀ u_q."""
    p, k = u.shape
    w = cc.shape[1]
    out[:, :] = 0.0
    if w == 3:                  # order 2, unrolled
        for q in range(p):
            c0 = cc[q, 0]
            c1 = cc[q, 1]
            c2 = cc[q, 2]
            for a in range(k):
                uq = u[q, a]
                out[q, a] += c0 * uq
                out[q + 1, a] += c1 * uq
                out[q + 2, a] += c2 * uq
        return
    for q in range(p):
        for i in range(w):
            for a in range(k):
                out[q + i, a] += cc[q, i] * u[q, a]


@njit(cache=True, error_model="numpy")
def _h_solve(h0, h1, order_h, bb, theta, ub):
    """θ = H⁻¹ B per component, with a relative ridge of 1e-12 (H may be singular in degenerate cases)."""
    nn, k = bb.shape
    scale = 0.0
    for i in range(nn):
        scale = max(scale, h0[i])
    ridge = 1e-12 * max(scale, 1e-300)
    for i in range(nn):
        ub[i, 0] = h0[i] + ridge
        ub[i, 1] = h1[i] if (order_h == 1 and i < nn - 1) else 0.0
    band_cholesky(ub[:nn, :2], 1)
    col = np.empty(nn)
    for a in range(k):
        for i in range(nn):
            col[i] = bb[i, a]
        band_solve(ub[:nn, :2], 1, col)
        for i in range(nn):
            theta[i, a] = col[i]


@njit(cache=True, error_model="numpy")
def _nt_scaling(s0, s1, z0, z1, beta, wb, vv, lam, h00, h01):
    """Nesterov–Todd scaling of each cone (any k): β, w̄, v, λ = W z and the eliminated scalar's h00, h01."""
    p, k = s1.shape
    for j in range(p):
        sn = _jnorm(s0[j], s1[j])
        zn = _jnorm(z0[j], z1[j])
        beta[j] = math.sqrt(sn / zn)
        dot = s0[j] * z0[j]
        for a in range(k):
            dot += s1[j, a] * z1[j, a]
        gam = math.sqrt(max((1.0 + dot / (sn * zn)) / 2.0, 1e-300))
        wb[j, 0] = (s0[j] / sn + z0[j] / zn) / (2.0 * gam)
        for a in range(k):
            wb[j, a + 1] = (s1[j, a] / sn - z1[j, a] / zn) / (2.0 * gam)
        den = math.sqrt(2.0 * (wb[j, 0] + 1.0))
        vv[j, 0] = (wb[j, 0] + 1.0) / den
        for a in range(k):
            vv[j, a + 1] = wb[j, a + 1] / den
        vz = vv[j, 0] * z0[j]
        for a in range(k):
            vz += vv[j, a + 1] * z1[j, a]
        lam[j, 0] = beta[j] * (2.0 * vv[j, 0] * vz - z0[j])
        for a in range(k):
            lam[j, a + 1] = beta[j] * (2.0 * vv[j, a + 1] * vz + z1[j, a])
        ib2 = 1.0 / (beta[j] * beta[j])
        h00[j] = ib2 * (2.0 * wb[j, 0] * wb[j, 0] - 1.0)
        for a in range(k):
            h01[j, a] = -ib2 * 2.0 * wb[j, 0] * wb[j, a + 1]


@njit(cache=True, error_model="numpy")
def _assemble(ab, cc, beta, wb, sm):
    """Add Σ_q C_qᵀ S_q C_q to the band `ab` (any k, w; `sm` a k × k work array)."""
    p, w = cc.shape
    k = sm.shape[0]
    for j in range(p):
        ib2 = 1.0 / (beta[j] * beta[j])
        cj = 2.0 / (2.0 * wb[j, 0] * wb[j, 0] - 1.0)
        for a in range(k):
            for b in range(k):
                sm[a, b] = ib2 * ((1.0 if a == b else 0.0) - cj * wb[j, a + 1] * wb[j, b + 1])
        for i1 in range(w):
            r0 = (j + i1) * k
            for i2 in range(i1, w):
                f = cc[j, i1] * cc[j, i2]
                off = (i2 - i1) * k
                if i1 == i2:
                    for a in range(k):
                        for b in range(a, k):
                            ab[r0 + a, b - a] += f * sm[a, b]
                else:
                    for a in range(k):
                        for b in range(k):
                            ab[r0 + a, off + b - a] += f * sm[a, b]


@njit(cache=True, error_model="numpy")
def _corrector(vv, dsa, dza, beta, lam, g, rs, sigma, mu):
    """The corrector's right-hand side rs = λ ⦸ (−λ∘λ − (W⁻¹ds_a)∘(W dz_a) + σ μ e) (any k)."""
    p, kk = vv.shape
    k = kk - 1
    for j in range(p):
        jvd = vv[j, 0] * dsa[j, 0]
        vd = vv[j, 0] * dza[j, 0]
        for a in range(k):
            jvd -= vv[j, a + 1] * dsa[j, a + 1]
            vd += vv[j, a + 1] * dza[j, a + 1]
        ib = 1.0 / beta[j]
        as0 = ib * (2.0 * vv[j, 0] * jvd - dsa[j, 0])
        az0 = beta[j] * (2.0 * vv[j, 0] * vd - dza[j, 0])
        ll = lam[j, 0] * lam[j, 0]
        sz = as0 * az0
        for a in range(k):
            asa = ib * (-2.0 * vv[j, a + 1] * jvd + dsa[j, a + 1])
            aza = beta[j] * (2.0 * vv[j, a + 1] * vd + dza[j, a + 1])
            ll += lam[j, a + 1] * lam[j, a + 1]
            sz += asa * aza
            g[j, a + 1] = -2.0 * lam[j, 0] * lam[j, a + 1] - (as0 * aza + az0 * asa)
        b0 = -ll - sz + sigma * mu
        l0 = lam[j, 0]
        nl = 0.0
        lb1 = 0.0
        for a in range(k):
            nl += lam[j, a + 1] * lam[j, a + 1]
            lb1 += lam[j, a + 1] * g[j, a + 1]
        nl = math.sqrt(nl)
        x0 = (l0 * b0 - lb1) / ((l0 - nl) * (l0 + nl))
        rs[j, 0] = x0
        for a in range(k):
            rs[j, a + 1] = (g[j, a + 1] - x0 * lam[j, a + 1]) / l0


@njit(cache=True, error_model="numpy")
def _cone_step3(u0, u10, u11, u12, c, d0, d1, d2, d3):
    """`_max_step` for one cone of a k = 3 problem (inf when the ray stays inside); c = (u0 − ‖u1‖)(u0 + ‖u1‖)
    as `_max_step` computes it (`_nt_scaling3` keeps it for both step lengths of an iteration).
    """
    nd = 0.0 + d1 * d1 + d2 * d2 + d3 * d3
    ud = 0.0 + u10 * d1 + u11 * d2 + u12 * d3
    return _ray_exit(d0 * d0 - nd, u0 * d0 - ud, c)


@njit(cache=True, error_model="numpy")
def _max_step3(s0, s1, cs, ds, z0, z1, cz, dz):
    """min(`_max_step`(s0, s1, ds), `_max_step`(z0, z1, dz)) for k = 3 in one pass (the same value), with the
    cones' c = s0² − ‖s1‖² (cs, cz) of `_nt_scaling3`.
    """
    p = s0.shape[0]
    best_s = np.inf
    best_z = np.inf
    for j in range(p):
        st = _cone_step3(s0[j], s1[j, 0], s1[j, 1], s1[j, 2], cs[j], ds[j, 0], ds[j, 1], ds[j, 2], ds[j, 3])
        if st < best_s:
            best_s = st
        st = _cone_step3(z0[j], z1[j, 0], z1[j, 1], z1[j, 2], cz[j], dz[j, 0], dz[j, 1], dz[j, 2], dz[j, 3])
        if st < best_z:
            best_z = st
    return min(best_s, best_z)


@njit(cache=True, error_model="numpy")
def _nt_scaling3(s0, s1, z0, z1, beta, wb, vv, lam, h00, h01, ib2s, cs, cz):
    """The Nesterov–Todd scaling of `pdip_general` for k = 3, written out (the same operations); also keeps
    1/β² (ib2s) and the cones' (u0 − ‖u1‖)(u0 + ‖u1‖) of s and z (cs, cz) for the step lengths.
    """
    p = s0.shape[0]
    for j in range(p):
        s0j = s0[j]
        s10 = s1[j, 0]
        s11 = s1[j, 1]
        s12 = s1[j, 2]
        z0j = z0[j]
        z10 = z1[j, 0]
        z11 = z1[j, 1]
        z12 = z1[j, 2]
        nu = math.sqrt(0.0 + s10 * s10 + s11 * s11 + s12 * s12)
        c = (s0j - nu) * (s0j + nu)
        cs[j] = c
        sn = math.sqrt(max(c, 1e-300))
        nu = math.sqrt(0.0 + z10 * z10 + z11 * z11 + z12 * z12)
        c = (z0j - nu) * (z0j + nu)
        cz[j] = c
        zn = math.sqrt(max(c, 1e-300))
        bj = math.sqrt(sn / zn)
        beta[j] = bj
        dot = s0j * z0j + s10 * z10 + s11 * z11 + s12 * z12
        gam = math.sqrt(max((1.0 + dot / (sn * zn)) / 2.0, 1e-300))
        w0 = (s0j / sn + z0j / zn) / (2.0 * gam)
        w1 = (s10 / sn - z10 / zn) / (2.0 * gam)
        w2 = (s11 / sn - z11 / zn) / (2.0 * gam)
        w3 = (s12 / sn - z12 / zn) / (2.0 * gam)
        wb[j, 0] = w0
        wb[j, 1] = w1
        wb[j, 2] = w2
        wb[j, 3] = w3
        den = math.sqrt(2.0 * (w0 + 1.0))
        v0 = (w0 + 1.0) / den
        v1 = w1 / den
        v2 = w2 / den
        v3 = w3 / den
        vv[j, 0] = v0
        vv[j, 1] = v1
        vv[j, 2] = v2
        vv[j, 3] = v3
        vz = v0 * z0j + v1 * z10 + v2 * z11 + v3 * z12
        lam[j, 0] = bj * (2.0 * v0 * vz - z0j)
        lam[j, 1] = bj * (2.0 * v1 * vz + z10)
        lam[j, 2] = bj * (2.0 * v2 * vz + z11)
        lam[j, 3] = bj * (2.0 * v3 * vz + z12)
        ib2 = 1.0 / (bj * bj)
        ib2s[j] = ib2
        h00[j] = ib2 * (2.0 * w0 * w0 - 1.0)
        h01[j, 0] = -ib2 * 2.0 * w0 * w1
        h01[j, 1] = -ib2 * 2.0 * w0 * w2
        h01[j, 2] = -ib2 * 2.0 * w0 * w3


@njit(cache=True, inline="always")
def _add_diag3(ub, r, ff, p00, p01, p02, p11, p12, p22):
    """Add ff · P to the diagonal 3 × 3 block of rows r … r + 2 of the upper band `ub` (P symmetric)."""
    ub[r, 0] += ff * p00
    ub[r, 1] += ff * p01
    ub[r, 2] += ff * p02
    ub[r + 1, 0] += ff * p11
    ub[r + 1, 1] += ff * p12
    ub[r + 2, 0] += ff * p22


@njit(cache=True, inline="always")
def _add_off3(ub, r, c, ff, p00, p01, p02, p10, p11, p12, p20, p21, p22):
    """Add ff · P to the off-diagonal 3 × 3 block of rows r … r + 2 and columns r + c … r + c + 2 of the
    upper band `ub` (band column of entry (i, j) is j − i).
    """
    ub[r, c] += ff * p00
    ub[r, c + 1] += ff * p01
    ub[r, c + 2] += ff * p02
    ub[r + 1, c - 1] += ff * p10
    ub[r + 1, c] += ff * p11
    ub[r + 1, c + 1] += ff * p12
    ub[r + 2, c - 2] += ff * p20
    ub[r + 2, c - 1] += ff * p21
    ub[r + 2, c] += ff * p22


@njit(cache=True, error_model="numpy")
def _assemble3(ab, cc, wb, ib2s):
    """Add Σ_q C_qᵀ S_q C_q to the band `ab` for k = 3, order 2 (w = 3), written out: each entry receives the
    same terms in the same order (q ascending) as the loops of `pdip_general`.
    """
    p = cc.shape[0]
    for j in range(p):
        ib2 = ib2s[j]
        w0 = wb[j, 0]
        w1 = wb[j, 1]
        w2 = wb[j, 2]
        w3 = wb[j, 3]
        cj = 2.0 / (2.0 * w0 * w0 - 1.0)
        m00 = ib2 * (1.0 - cj * w1 * w1)
        m01 = ib2 * (0.0 - cj * w1 * w2)
        m02 = ib2 * (0.0 - cj * w1 * w3)
        m10 = ib2 * (0.0 - cj * w2 * w1)
        m11 = ib2 * (1.0 - cj * w2 * w2)
        m12 = ib2 * (0.0 - cj * w2 * w3)
        m20 = ib2 * (0.0 - cj * w3 * w1)
        m21 = ib2 * (0.0 - cj * w3 * w2)
        m22 = ib2 * (1.0 - cj * w3 * w3)
        c0 = cc[j, 0]
        c1 = cc[j, 1]
        c2 = cc[j, 2]
        r = 3 * j
        _add_diag3(ab, r, c0 * c0, m00, m01, m02, m11, m12, m22)
        _add_off3(ab, r, 3, c0 * c1, m00, m01, m02, m10, m11, m12, m20, m21, m22)
        _add_off3(ab, r, 6, c0 * c2, m00, m01, m02, m10, m11, m12, m20, m21, m22)
        _add_diag3(ab, r + 3, c1 * c1, m00, m01, m02, m11, m12, m22)
        _add_off3(ab, r + 3, 3, c1 * c2, m00, m01, m02, m10, m11, m12, m20, m21, m22)
        _add_diag3(ab, r + 6, c2 * c2, m00, m01, m02, m11, m12, m22)


@njit(cache=True, error_model="numpy")
def _corrector3(vv, dsa, dza, beta, lam, g, rs, sigma, mu):
    """The corrector's right-hand side rs of `pdip_general` for k = 3, written out (the same operations)."""
    p = beta.shape[0]
    for j in range(p):
        bj = beta[j]
        v0 = vv[j, 0]
        v1 = vv[j, 1]
        v2 = vv[j, 2]
        v3 = vv[j, 3]
        ds0 = dsa[j, 0]
        ds1 = dsa[j, 1]
        ds2 = dsa[j, 2]
        ds3 = dsa[j, 3]
        dz0 = dza[j, 0]
        dz1 = dza[j, 1]
        dz2 = dza[j, 2]
        dz3 = dza[j, 3]
        l0 = lam[j, 0]
        l1 = lam[j, 1]
        l2 = lam[j, 2]
        l3 = lam[j, 3]
        jvd = v0 * ds0 - v1 * ds1 - v2 * ds2 - v3 * ds3
        vd = v0 * dz0 + v1 * dz1 + v2 * dz2 + v3 * dz3
        ib = 1.0 / bj
        as0 = ib * (2.0 * v0 * jvd - ds0)
        az0 = bj * (2.0 * v0 * vd - dz0)
        as1 = ib * (-2.0 * v1 * jvd + ds1)
        az1 = bj * (2.0 * v1 * vd + dz1)
        as2 = ib * (-2.0 * v2 * jvd + ds2)
        az2 = bj * (2.0 * v2 * vd + dz2)
        as3 = ib * (-2.0 * v3 * jvd + ds3)
        az3 = bj * (2.0 * v3 * vd + dz3)
        ll = l0 * l0 + l1 * l1 + l2 * l2 + l3 * l3
        sz = as0 * az0 + as1 * az1 + as2 * az2 + as3 * az3
        g1 = -2.0 * l0 * l1 - (as0 * az1 + az0 * as1)
        g2 = -2.0 * l0 * l2 - (as0 * az2 + az0 * as2)
        g3 = -2.0 * l0 * l3 - (as0 * az3 + az0 * as3)
        g[j, 1] = g1
        g[j, 2] = g2
        g[j, 3] = g3
        b0 = -ll - sz + sigma * mu
        nl = math.sqrt(0.0 + l1 * l1 + l2 * l2 + l3 * l3)
        lb1 = 0.0 + l1 * g1 + l2 * g2 + l3 * g3
        x0 = (l0 * b0 - lb1) / ((l0 - nl) * (l0 + nl))
        rs[j, 0] = x0
        rs[j, 1] = (g1 - x0 * l1) / l0
        rs[j, 2] = (g2 - x0 * l2) / l0
        rs[j, 3] = (g3 - x0 * l3) / l0


@njit(cache=True, error_model="numpy")
def _kkt_solve3(cc, lb, bw, dinv, beta, vv, wb, h00, h01, ib2s, rx, rt, rp, rs, g, tmpn, tmpp, rhs, dx, dt, ds, dz):
    """`_kkt_solve` for k = 3, written out (the same operations in the same order)."""
    nn = rx.shape[0]
    p = rt.shape[0]
    for j in range(p):
        bj = beta[j]
        v0 = vv[j, 0]
        v1 = vv[j, 1]
        v2 = vv[j, 2]
        v3 = vv[j, 3]
        r0 = rs[j, 0]
        r1 = rs[j, 1]
        r2 = rs[j, 2]
        r3 = rs[j, 3]
        vr = 0.0 + v0 * r0 + v1 * r1 + v2 * r2 + v3 * r3
        g0 = rp[j, 0] + bj * (2.0 * v0 * vr - r0)
        g1 = rp[j, 1] + bj * (2.0 * v1 * vr + r1)
        g2 = rp[j, 2] + bj * (2.0 * v2 * vr + r2)
        g3 = rp[j, 3] + bj * (2.0 * v3 * vr + r3)
        g[j, 0] = g0
        g[j, 1] = g1
        g[j, 2] = g2
        g[j, 3] = g3
        w0 = wb[j, 0]
        w1 = wb[j, 1]
        w2 = wb[j, 2]
        w3 = wb[j, 3]
        wg = w0 * g0 - w1 * g1 - w2 * g2 - w3 * g3
        ib2 = ib2s[j]
        q0 = ib2 * (2.0 * w0 * wg - g0)
        bt = -rt[j] + q0
        dt[j] = bt
        hj = h00[j]
        tmpp[j, 0] = ib2 * (-2.0 * w1 * wg + g1) - h01[j, 0] * bt / hj
        tmpp[j, 1] = ib2 * (-2.0 * w2 * wg + g2) - h01[j, 1] * bt / hj
        tmpp[j, 2] = ib2 * (-2.0 * w3 * wg + g3) - h01[j, 2] * bt / hj
    if cc.shape[1] == 3:
        # rhs = −rx + Σ C_qᵀ tmpp_q, each node's terms gathered in the order (q ascending, from 0.0) in
        # which `_ctmul` adds them
        for i in range(nn):
            for a in range(3):
                s = 0.0
                if 2 <= i < p + 2:
                    s += cc[i - 2, 2] * tmpp[i - 2, a]
                if 1 <= i < p + 1:
                    s += cc[i - 1, 1] * tmpp[i - 1, a]
                if i < p:
                    s += cc[i, 0] * tmpp[i, a]
                rhs[3 * i + a] = -rx[i, a] + s
    else:
        _ctmul(cc, tmpp, tmpn)
        for i in range(nn):
            rhs[3 * i] = -rx[i, 0] + tmpn[i, 0]
            rhs[3 * i + 1] = -rx[i, 1] + tmpn[i, 1]
            rhs[3 * i + 2] = -rx[i, 2] + tmpn[i, 2]
    band_solve_inv(lb, bw, dinv, rhs)
    for i in range(nn):
        dx[i, 0] = rhs[3 * i]
        dx[i, 1] = rhs[3 * i + 1]
        dx[i, 2] = rhs[3 * i + 2]
    _cmul(cc, dx, tmpp)
    for j in range(p):
        t0 = tmpp[j, 0]
        t1 = tmpp[j, 1]
        t2 = tmpp[j, 2]
        hd = 0.0 + h01[j, 0] * t0 + h01[j, 1] * t1 + h01[j, 2] * t2
        dtj = (dt[j] - hd) / h00[j]
        dt[j] = dtj
        ds[j, 0] = dtj - rp[j, 0]
        ds[j, 1] = t0 - rp[j, 1]
        ds[j, 2] = t1 - rp[j, 2]
        ds[j, 3] = t2 - rp[j, 3]
        e0 = g[j, 0] - dtj
        e1 = g[j, 1] - t0
        e2 = g[j, 2] - t1
        e3 = g[j, 3] - t2
        w0 = wb[j, 0]
        w1 = wb[j, 1]
        w2 = wb[j, 2]
        w3 = wb[j, 3]
        we = w0 * e0 - w1 * e1 - w2 * e2 - w3 * e3
        ib2 = ib2s[j]
        dz[j, 0] = ib2 * (2.0 * w0 * we - e0)
        dz[j, 1] = ib2 * (-2.0 * w1 * we + e1)
        dz[j, 2] = ib2 * (-2.0 * w2 * we + e2)
        dz[j, 3] = ib2 * (-2.0 * w3 * we + e3)


@njit(cache=True, error_model="numpy")
def pdip_general(h0, h1, order_h, bb, c0, cc, lw, theta, reltol, maxiter):
    """``min ½ θᵀ(H ⊗ I)θ − Bᵀθ + c0 + Σ_q lw_q ‖C_q θ‖`` by a primal–dual interior-point method.

    Parameters
    ----------
    h0, h1 : (N,) float ndarray
        Diagonal and superdiagonal of the positive semidefinite H (h1 used when order_h = 1).
    order_h : int
        0 for a diagonal H, 1 for a tridiagonal one.
    bb : (N, k) float ndarray
    c0 : float
        Constant of the objective (only for the relative gap).
    cc : (N − w + 1, w) float ndarray
        Row q: coefficients of C_q on nodes q … q + w − 1 (w = order + 1).
    lw : (N − w + 1,) float ndarray, > 0
    theta : (N, k) float ndarray
        On entry the start point (any; the dual residual Hθ − B is carried); on exit the minimiser.
    reltol : float
        Stop when the duality gap ≤ reltol · max(1, |objective|).
    maxiter : int

    Returns
    -------
    info : (4,) float ndarray
        iterations, status (0 converged, 1 iteration limit, 2 numerical failure), duality gap, objective.
    """
    nn, k = bb.shape
    p = lw.shape[0]
    w = cc.shape[1]
    K = k + 1
    N = nn * k
    bw = k * w - 1
    if order_h == 1:
        bw = max(bw, 2 * k - 1)
    info = np.zeros(4)
    if p == 0:
        ub0 = np.empty((nn, 2))
        _h_solve(h0, h1, order_h, bb, theta, ub0)
        return info

    dv = np.empty((p, k))
    _cmul(cc, theta, dv)
    t = np.empty(p)
    s0 = np.empty(p)
    s1 = np.empty((p, k))
    z0 = np.empty(p)
    z1 = np.zeros((p, k))
    for j in range(p):
        nrm = 0.0
        for a in range(k):
            nrm += dv[j, a] * dv[j, a]
            s1[j, a] = dv[j, a]
        t[j] = math.sqrt(nrm) + 1.0
        s0[j] = t[j]
        z0[j] = lw[j]
    rx = np.zeros((nn, k))
    rt = np.zeros(p)
    rp = np.zeros((p, K))
    beta = np.empty(p)
    wb = np.empty((p, K))     # w̄: W² = β² (2 w̄ w̄ᵀ − J)
    vv = np.empty((p, K))     # v: W = β (2 v vᵀ − J)
    lam = np.empty((p, K))    # λ = W z = W⁻¹ s
    h00 = np.empty(p)
    h01 = np.empty((p, k))
    ab = np.empty((N, bw + 1))
    rs = np.empty((p, K))
    g = np.empty((p, K))
    q = np.empty((p, K))
    tmpn = np.empty((nn, k))
    tmpn2 = np.empty((nn, k))
    tmpp = np.empty((p, k))
    dxa = np.empty((nn, k))
    dta = np.empty(p)
    dsa = np.empty((p, K))
    dza = np.empty((p, K))
    dxc = np.empty((nn, k))
    dtc = np.empty(p)
    dsc = np.empty((p, K))
    dzc = np.empty((p, K))
    rhs = np.empty(N)
    dinv = np.empty(N)
    sm = np.empty((k, k))
    ib2s = np.empty(p)
    cs = np.empty(p)
    cz = np.empty(p)

    it = 0
    status = 1
    gap = 0.0
    pcost = 0.0
    while True:
        # ---- residuals, gap, objective
        pcost = c0
        gap = 0.0
        if k == 3 and w == 3:
            # the general loops below with Hθ, Σ C_qᵀ z1_q (gathered: each node's terms in the order q
            # ascending, from 0.0 as `_ctmul` adds them) and C θ computed in place; the same operations
            for i in range(nn):
                for a in range(3):
                    hx = h0[i] * theta[i, a]
                    if order_h == 1:
                        if i < nn - 1:
                            hx += h1[i] * theta[i + 1, a]
                        if i > 0:
                            hx += h1[i - 1] * theta[i - 1, a]
                    ctz = 0.0
                    if 2 <= i < p + 2:
                        ctz += cc[i - 2, 2] * z1[i - 2, a]
                    if 1 <= i < p + 1:
                        ctz += cc[i - 1, 1] * z1[i - 1, a]
                    if i < p:
                        ctz += cc[i, 0] * z1[i, a]
                    pcost += 0.5 * hx * theta[i, a] - bb[i, a] * theta[i, a]
                    rx[i, a] = hx - bb[i, a] - ctz
            for j in range(p):
                pcost += lw[j] * t[j]
                rt[j] = lw[j] - z0[j]
                rp[j, 0] = s0[j] - t[j]
                gap += s0[j] * z0[j]
                for a in range(3):
                    dva = cc[j, 0] * theta[j, a] + cc[j, 1] * theta[j + 1, a] + cc[j, 2] * theta[j + 2, a]
                    rp[j, a + 1] = s1[j, a] - dva
                    gap += s1[j, a] * z1[j, a]
        else:
            _cmul(cc, theta, dv)
            _ctmul(cc, z1, tmpn)
            _hmul(h0, h1, order_h, theta, tmpn2)
            for i in range(nn):
                for a in range(k):
                    pcost += 0.5 * tmpn2[i, a] * theta[i, a] - bb[i, a] * theta[i, a]
                    rx[i, a] = tmpn2[i, a] - bb[i, a] - tmpn[i, a]
            for j in range(p):
                pcost += lw[j] * t[j]
                rt[j] = lw[j] - z0[j]
                rp[j, 0] = s0[j] - t[j]
                gap += s0[j] * z0[j]
                for a in range(k):
                    rp[j, a + 1] = s1[j, a] - dv[j, a]
                    gap += s1[j, a] * z1[j, a]
        if gap <= reltol * max(1.0, abs(pcost)):
            status = 0
            break
        if it >= maxiter:
            status = 1
            break
        it += 1
        mu = gap / p

        # ---- Nesterov–Todd scaling per cone (k = 3: the same loop written out)
        if k == 3:
            _nt_scaling3(s0, s1, z0, z1, beta, wb, vv, lam, h00, h01, ib2s, cs, cz)
        else:
            _nt_scaling(s0, s1, z0, z1, beta, wb, vv, lam, h00, h01)

        # ---- banded Newton matrix  H ⊗ I + Σ C_qᵀ S_q C_q  (upper band storage)
        ab[:, :] = 0.0
        for i in range(nn):
            for a in range(k):
                ab[i * k + a, 0] = h0[i]
                if order_h == 1 and i < nn - 1:
                    ab[i * k + a, k] = h1[i]
        if k == 3 and w == 3:
            _assemble3(ab, cc, wb, ib2s)
        else:
            _assemble(ab, cc, beta, wb, sm)
        if bw == 8:
            if not _band_cholesky8(ab, dinv):      # the reciprocals 1 / R[i, i] come with the factor
                status = 2
                break
        else:
            if not band_cholesky(ab, bw):
                status = 2
                break
            for i in range(N):
                dinv[i] = 1.0 / ab[i, 0]

        # ---- predictor (affine) direction: rs = −λ
        for j in range(p):
            for a in range(K):
                rs[j, a] = -lam[j, a]
        if k == 3:
            _kkt_solve3(cc, ab, bw, dinv, beta, vv, wb, h00, h01, ib2s, rx, rt, rp, rs, g, tmpn, tmpp, rhs,
                        dxa, dta, dsa, dza)
            alpha = min(1.0, _max_step3(s0, s1, cs, dsa, z0, z1, cz, dza))
        else:
            _kkt_solve(cc, k, ab, bw, dinv, beta, vv, wb, h00, h01, rx, rt, rp, rs, g, q, tmpn, tmpp, rhs,
                       dxa, dta, dsa, dza)
            alpha = min(1.0, _max_step(s0, s1, dsa), _max_step(z0, z1, dza))
        sigma = (1.0 - alpha) ** 3

        # ---- corrector: rs = λ ⦸ (−λ∘λ − (W⁻¹ds_a)∘(W dz_a) + σ μ e)
        if k == 3:
            _corrector3(vv, dsa, dza, beta, lam, g, rs, sigma, mu)
            _kkt_solve3(cc, ab, bw, dinv, beta, vv, wb, h00, h01, ib2s, rx, rt, rp, rs, g, tmpn, tmpp, rhs,
                        dxc, dtc, dsc, dzc)
            alpha = min(1.0, 0.99 * _max_step3(s0, s1, cs, dsc, z0, z1, cz, dzc))
        else:
            _corrector(vv, dsa, dza, beta, lam, g, rs, sigma, mu)
            _kkt_solve(cc, k, ab, bw, dinv, beta, vv, wb, h00, h01, rx, rt, rp, rs, g, q, tmpn, tmpp, rhs,
                       dxc, dtc, dsc, dzc)
            alpha = min(1.0, 0.99 * min(_max_step(s0, s1, dsc), _max_step(z0, z1, dzc)))

        # ---- update
        for i in range(nn):
            for a in range(k):
                theta[i, a] += alpha * dxc[i, a]
        for j in range(p):
            t[j] += alpha * dtc[j]
            s0[j] += alpha * dsc[j, 0]
            z0[j] += alpha * dzc[j, 0]
            for a in range(k):
                s1[j, a] += alpha * dsc[j, a + 1]
                z1[j, a] += alpha * dzc[j, a + 1]
        if alpha < 1e-12:
            status = 2
            break
    info[0] = it
    info[1] = status
    info[2] = gap
    info[3] = pcost
    return info


@njit(cache=True, error_model="numpy")
def _kkt_solve(cc, k, lb, bw, dinv, beta, vv, wb, h00, h01, rx, rt, rp, rs, g, q, tmpn, tmpp, rhs, dx, dt, ds,
               dz):
    """One Newton solve with the factored reduced matrix; see `pdip_general`."""
    nn = rx.shape[0]
    p = rt.shape[0]
    K = k + 1
    # g = r_p + W rs ;  q = W⁻² g = (2 ŵ (ŵᵀ g) − J g)/β²,  ŵ = J w̄
    for j in range(p):
        vr = 0.0
        for a in range(K):
            vr += vv[j, a] * rs[j, a]
        g[j, 0] = rp[j, 0] + beta[j] * (2.0 * vv[j, 0] * vr - rs[j, 0])
        for a in range(k):
            g[j, a + 1] = rp[j, a + 1] + beta[j] * (2.0 * vv[j, a + 1] * vr + rs[j, a + 1])
        wg = wb[j, 0] * g[j, 0]
        for a in range(k):
            wg -= wb[j, a + 1] * g[j, a + 1]
        ib2 = 1.0 / (beta[j] * beta[j])
        q[j, 0] = ib2 * (2.0 * wb[j, 0] * wg - g[j, 0])
        for a in range(k):
            q[j, a + 1] = ib2 * (-2.0 * wb[j, a + 1] * wg + g[j, a + 1])
    # rhs = −rx + Σ C_qᵀ (q1 − h01 bt / h00),  bt = −rt + q0
    for j in range(p):
        bt = -rt[j] + q[j, 0]
        dt[j] = bt
        for a in range(k):
            tmpp[j, a] = q[j, a + 1] - h01[j, a] * bt / h00[j]
    _ctmul(cc, tmpp, tmpn)
    for i in range(nn):
        for a in range(k):
            rhs[i * k + a] = -rx[i, a] + tmpn[i, a]
    band_solve_inv(lb, bw, dinv, rhs)
    for i in range(nn):
        for a in range(k):
            dx[i, a] = rhs[i * k + a]
    _cmul(cc, dx, tmpp)
    for j in range(p):
        hd = 0.0
        for a in range(k):
            hd += h01[j, a] * tmpp[j, a]
        dtj = (dt[j] - hd) / h00[j]
        dt[j] = dtj
        # ds = E dv − r_p ;  dz = W⁻² (g − E dv)
        ds[j, 0] = dtj - rp[j, 0]
        for a in range(k):
            ds[j, a + 1] = tmpp[j, a] - rp[j, a + 1]
        e0 = g[j, 0] - dtj
        we = wb[j, 0] * e0
        for a in range(k):
            we -= wb[j, a + 1] * (g[j, a + 1] - tmpp[j, a])
        ib2 = 1.0 / (beta[j] * beta[j])
        dz[j, 0] = ib2 * (2.0 * wb[j, 0] * we - e0)
        for a in range(k):
            ea = g[j, a + 1] - tmpp[j, a]
            dz[j, a + 1] = ib2 * (-2.0 * wb[j, a + 1] * we + ea)


@njit(cache=True, error_model="numpy")
def pdip_solve(y, m, lw, order, x, reltol, maxiter):
    """The trend filter on the full grid by `pdip_general` (H = diag(m), C_j = D's rows).

    `x` is the start on entry (use y, with masked frames interpolated) and the minimiser on exit.
    """
    n, k = y.shape
    c = diff_coeffs(order)
    p = n - order
    cc = np.empty((p, order + 1))
    for j in range(p):
        for i in range(order + 1):
            cc[j, i] = c[i]
    bb = np.empty((n, k))
    c0 = 0.0
    for t in range(n):
        for a in range(k):
            bb[t, a] = m[t] * y[t, a]
            c0 += 0.5 * m[t] * y[t, a] * y[t, a]
    return pdip_general(m, m, 0, bb, c0, cc, lw, x, reltol, maxiter)


@njit(cache=True, error_model="numpy")
def _nodes(order, n, knots, nk, nodes):
    """Node frames of the restricted spline; returns the number of nodes (nk + order)."""
    if order == 2:
        nodes[0] = 0
        for q in range(nk):
            nodes[q + 1] = knots[q] + 1
        nodes[nk + 1] = n - 1
        return nk + 2
    # order 1: segment starts, and n as the end sentinel
    nodes[0] = 0
    for q in range(nk):
        nodes[q + 1] = knots[q] + 1
    nodes[nk + 1] = n
    return nk + 1


@njit(cache=True, error_model="numpy")
def _restricted_data(y, m, order, nodes, nn, h0, h1, bb):
    """Quadratic data term in node values: diagonal h0, superdiagonal h1 (order 2) and linear term bb."""
    n, k = y.shape
    for i in range(nn):
        h0[i] = 0.0
        h1[i] = 0.0
        for a in range(k):
            bb[i, a] = 0.0
    if order == 2:
        for i in range(nn - 1):
            lo = nodes[i]
            hi = nodes[i + 1]
            h = hi - lo
            for t in range(lo, hi):
                al = (t - lo) / h
                w = m[t]
                if w == 0.0:
                    continue
                h0[i] += w * (1.0 - al) * (1.0 - al)
                h1[i] += w * al * (1.0 - al)
                h0[i + 1] += w * al * al
                for a in range(k):
                    bb[i, a] += w * (1.0 - al) * y[t, a]
                    bb[i + 1, a] += w * al * y[t, a]
        t = n - 1
        h0[nn - 1] += m[t]
        for a in range(k):
            bb[nn - 1, a] += m[t] * y[t, a]
    else:
        for i in range(nn):
            for t in range(nodes[i], nodes[i + 1]):
                w = m[t]
                h0[i] += w
                for a in range(k):
                    bb[i, a] += w * y[t, a]


@njit(cache=True, error_model="numpy")
def _knot_coefs(order, nodes, nk, cc):
    """C_q: coefficients of knot q on nodes q … q + order."""
    for q in range(nk):
        if order == 2:
            hl = nodes[q + 1] - nodes[q]
            hr = nodes[q + 2] - nodes[q + 1]
            cc[q, 0] = 1.0 / hl
            cc[q, 1] = -1.0 / hl - 1.0 / hr
            cc[q, 2] = 1.0 / hr
        else:
            cc[q, 0] = -1.0
            cc[q, 1] = 1.0


@njit(cache=True, error_model="numpy")
def _theta_to_x(order, nodes, nn, theta, x):
    n, k = x.shape
    if order == 2:
        for i in range(nn - 1):
            lo = nodes[i]
            hi = nodes[i + 1]
            h = hi - lo
            for t in range(lo, hi):
                al = (t - lo) / h
                for a in range(k):
                    x[t, a] = (1.0 - al) * theta[i, a] + al * theta[i + 1, a]
        for a in range(k):
            x[n - 1, a] = theta[nn - 1, a]
    else:
        for i in range(nn):
            for t in range(nodes[i], nodes[i + 1]):
                for a in range(k):
                    x[t, a] = theta[i, a]


@njit(cache=True, error_model="numpy")
def _dual(c, r, u):
    """Solve Dᵀu = r by forward substitution (consistent r: the last `order` equations hold)."""
    p, k = u.shape
    order = c.shape[0] - 1
    for t in range(p):
        for a in range(k):
            s = r[t, a]
            for i in range(1, order + 1):
                if t - i >= 0:
                    s -= c[i] * u[t - i, a]
            u[t, a] = s / c[0]


@njit(cache=True, error_model="numpy")
def _unorm(u, j):
    s = 0.0
    for a in range(u.shape[1]):
        s += u[j, a] * u[j, a]
    return math.sqrt(s)


@njit(cache=True, error_model="numpy")
def _x_to_theta(order, nodes, nn, x, m, theta):
    """Node values from a full-grid x (order 2: samples at the nodes; order 1: weighted segment means)."""
    k = x.shape[1]
    if order == 2:
        for i in range(nn):
            for a in range(k):
                theta[i, a] = x[nodes[i], a]
        return
    for i in range(nn):
        w = 0.0
        for a in range(k):
            theta[i, a] = 0.0
        for t in range(nodes[i], nodes[i + 1]):
            wt = m[t] + 1e-12
            w += wt
            for a in range(k):
                theta[i, a] += wt * x[t, a]
        for a in range(k):
            theta[i, a] /= w


@njit(cache=True, error_model="numpy")
def _local_start(order, y, m, x, nodes, q, lwq, lw, theta):
    """Give a new knot q a non-zero slope change.

    Order 2: the value at the new node moves along the hat function between its neighbour nodes by the
    minimiser of the local model (the data term along the hat, the neighbouring knots' penalties to first
    order, the new knot's own penalty: a soft threshold, at least 1e-3 of the least-squares step); order 1:
    the two segments it separates move halfway towards their own weighted means. Returns False when the
    neighbourhood holds no data.
    """
    k = y.shape[1]
    g = np.zeros(k)
    if order == 2:
        lo = nodes[q]
        mid = nodes[q + 1]
        hi = nodes[q + 2]
        qq = 0.0
        for t in range(lo + 1, hi):
            h = (t - lo) / (mid - lo) if t <= mid else (hi - t) / (hi - mid)
            qq += m[t] * h * h
            for a in range(k):
                g[a] += m[t] * (y[t, a] - x[t, a]) * h
        if qq <= 0.0:
            return False
        # moving the new node also changes the slope changes of the neighbouring knots (by δ/h): their
        # penalty's gradient, lw v̂ / h, counts against the data's
        n = y.shape[0]
        for side in range(2):
            node = lo if side == 0 else hi
            if node <= 0 or node >= n - 1:
                continue
            h = (mid - lo) if side == 0 else (hi - mid)
            nv = 0.0
            for a in range(k):
                d2 = x[node + 1, a] - 2.0 * x[node, a] + x[node - 1, a]
                nv += d2 * d2
            nv = math.sqrt(nv)
            if nv > 0.0:
                for a in range(k):
                    d2 = x[node + 1, a] - 2.0 * x[node, a] + x[node - 1, a]
                    g[a] -= lw[node - 1] * d2 / (nv * h)
        # the minimiser of the local model ½ qq δ² − g·δ + lw (1/h_l + 1/h_r) ‖δ‖ (a soft threshold: the
        # knot's slope change sized by how much the data gradient exceeds its cost), at least 1e-3 of the
        # plain least-squares step so that the knot moves
        gn = 0.0
        for a in range(k):
            gn += g[a] * g[a]
        gn = math.sqrt(gn)
        if gn <= 0.0:
            return False
        f = max(1.0 - lwq * (1.0 / (mid - lo) + 1.0 / (hi - mid)) / gn, 1e-3)
        for a in range(k):
            theta[q + 1, a] += f * g[a] / qq
        return True
    moved = False
    for side in range(2):
        i = q + side
        w = 0.0
        for a in range(k):
            g[a] = 0.0
        for t in range(nodes[i], nodes[i + 1]):
            w += m[t]
            for a in range(k):
                g[a] += m[t] * (y[t, a] - theta[i, a])
        if w > 0.0:
            moved = True
            for a in range(k):
                theta[i, a] += 0.5 * g[a] / w
    return moved


@njit(cache=True, error_model="numpy")
def _restricted_objective(order_h, nn, nk, h0, h1, bb, cc, lwk, theta, v):
    """½ θᵀ(H ⊗ I)θ − Bᵀθ + Σ lw_q ‖C_q θ‖ (without the constant); v receives C θ."""
    k = theta.shape[1]
    g = 0.0
    for i in range(nn):
        for a in range(k):
            g += 0.5 * h0[i] * theta[i, a] * theta[i, a] - bb[i, a] * theta[i, a]
            if order_h == 1 and i < nn - 1:
                g += h1[i] * theta[i, a] * theta[i + 1, a]
    _cmul(cc[:nk], theta, v[:nk])
    for q in range(nk):
        g += lwk[q] * _unorm(v, q)
    return g


@njit(cache=True, error_model="numpy")
def _newton_hessian3(nk, cc, lwk, v, nvs, grad, ub):
    """The penalty's part of `_newton_restricted`'s gradient and Hessian for k = 3, order 2 (w = 3), written
    out: the same operations, each entry's terms in the same order (q ascending); nvs[q] = ‖v_q‖.
    """
    for q in range(nk):
        nv = nvs[q]
        f = lwk[q] / nv
        v0 = v[q, 0]
        v1 = v[q, 1]
        v2 = v[q, 2]
        c0 = cc[q, 0]
        c1 = cc[q, 1]
        c2 = cc[q, 2]
        grad[q, 0] += c0 * f * v0
        grad[q, 1] += c0 * f * v1
        grad[q, 2] += c0 * f * v2
        grad[q + 1, 0] += c1 * f * v0
        grad[q + 1, 1] += c1 * f * v1
        grad[q + 1, 2] += c1 * f * v2
        grad[q + 2, 0] += c2 * f * v0
        grad[q + 2, 1] += c2 * f * v1
        grad[q + 2, 2] += c2 * f * v2
        n2 = nv * nv
        p00 = -v0 * v0 / n2 + 1.0
        p01 = -v0 * v1 / n2
        p02 = -v0 * v2 / n2
        p11 = -v1 * v1 / n2 + 1.0
        p12 = -v1 * v2 / n2
        p22 = -v2 * v2 / n2 + 1.0
        r = 3 * q
        _add_diag3(ub, r, c0 * c0 * f, p00, p01, p02, p11, p12, p22)
        _add_off3(ub, r, 3, c0 * c1 * f, p00, p01, p02, p01, p11, p12, p02, p12, p22)
        _add_off3(ub, r, 6, c0 * c2 * f, p00, p01, p02, p01, p11, p12, p02, p12, p22)
        _add_diag3(ub, r + 3, c1 * c1 * f, p00, p01, p02, p11, p12, p22)
        _add_off3(ub, r + 3, 3, c1 * c2 * f, p00, p01, p02, p01, p11, p12, p02, p12, p22)
        _add_diag3(ub, r + 6, c2 * c2 * f, p00, p01, p02, p11, p12, p22)


@njit(cache=True, error_model="numpy")
def _newton_restricted(order_h, nn, nk, h0, h1, bb, c0, cc, lwk, theta, tol, maxit, ub, rhs, grad, v, v_new,
                       dv, vdv, dvv, collapse):
    """Damped Newton on the smooth restricted objective from a start where every knot moves (v_q ≠ 0).

    Returns 1 on convergence, −(q + 1) when slope changes collapse or reverse (the restricted minimiser has
    them at zero: drop them and try again; `collapse` marks every such knot, q is one of them), 0 on any
    other failure (use the interior-point method).
    """
    k = theta.shape[1]
    w = cc.shape[1]
    nvar = nn * k
    bw = k * w - 1
    if order_h == 1:
        bw = max(bw, 2 * k - 1)
    gval = _restricted_objective(order_h, nn, nk, h0, h1, bb, cc, lwk, theta, v)
    for q in range(nk):
        collapse[q] = _unorm(v, q) == 0.0
    for q in range(nk):
        if collapse[q]:
            return -(q + 1)
    nvs = np.empty(nk)          # ‖v_q‖ of the current point
    for _ in range(maxit):
        for q in range(nk):
            nvs[q] = _unorm(v, q)
        # gradient and Hessian  H ⊗ I + Σ C_qᵀ (lw/‖v‖)(I − v̂ v̂ᵀ) C_q
        for i in range(nvar):
            for d in range(bw + 1):
                ub[i, d] = 0.0
        scale = 0.0
        for i in range(nn):
            scale = max(scale, h0[i])
            for a in range(k):
                ub[i * k + a, 0] = h0[i]
                gg = h0[i] * theta[i, a] - bb[i, a]
                if order_h == 1:
                    if i < nn - 1:
                        ub[i * k + a, k] = h1[i]
                        gg += h1[i] * theta[i + 1, a]
                    if i > 0:
                        gg += h1[i - 1] * theta[i - 1, a]
                grad[i, a] = gg
        if k == 3 and w == 3:
            _newton_hessian3(nk, cc, lwk, v, nvs, grad, ub)
        else:
            for q in range(nk):
                nv = nvs[q]
                f = lwk[q] / nv
                for i in range(w):
                    for a in range(k):
                        grad[q + i, a] += cc[q, i] * f * v[q, a]
                for i1 in range(w):
                    r0 = (q + i1) * k
                    for i2 in range(i1, w):
                        ff = cc[q, i1] * cc[q, i2] * f
                        off = (i2 - i1) * k
                        for a in range(k):
                            b0 = a if i1 == i2 else 0
                            for b in range(b0, k):
                                pab = -v[q, a] * v[q, b] / (nv * nv)
                                if a == b:
                                    pab += 1.0
                                ub[r0 + a, off + b - a] += ff * pab
        for i in range(nvar):
            ub[i, 0] += 1e-13 * max(scale, 1e-300)
        if not band_cholesky(ub[:nvar], bw):
            return 0
        for i in range(nn):
            for a in range(k):
                rhs[i * k + a] = -grad[i, a]
        band_solve(ub[:nvar], bw, rhs[:nvar])
        dec = 0.0
        for i in range(nn):
            for a in range(k):
                dec -= grad[i, a] * rhs[i * k + a]
        # the change of the objective along θ + s d from its parts (no cancellation against c0, whose
        # rounding is ~1e-16 · ½ Σ m y², far above the decrease near the optimum in noise units):
        # Δf(s) = s (∇q·d) + ½ s² dᵀ(H ⊗ I)d + Σ_q lw_q (‖v_q + s Δv_q‖ − ‖v_q‖)
        dhd = 0.0
        for i in range(nn):
            for a in range(k):
                di = rhs[i * k + a]
                hd = h0[i] * di
                if order_h == 1:
                    if i < nn - 1:
                        hd += h1[i] * rhs[(i + 1) * k + a]
                    if i > 0:
                        hd += h1[i - 1] * rhs[(i - 1) * k + a]
                dhd += di * hd
        gpen = 0.0
        for q in range(nk):
            nv = nvs[q]
            vd = 0.0
            dd = 0.0
            for a in range(k):
                s_ = 0.0
                for i in range(w):
                    s_ += cc[q, i] * rhs[(q + i) * k + a]
                dv[q, a] = s_
                vd += v[q, a] * s_
                dd += s_ * s_
            vdv[q] = vd
            dvv[q] = dd
            gpen += lwk[q] * vd / nv
        gq = -dec - gpen
        fabs = abs(gval + c0)
        floor = 2.2e-16 * max(1.0, fabs)
        if dec <= max(tol * max(1.0, fabs), 1e2 * floor):
            return 1
        step = 1.0
        accepted = False
        df = 0.0
        for _ls in range(40):
            df = step * gq + 0.5 * step * step * dhd
            for q in range(nk):
                nv = nvs[q]
                d2 = 2.0 * step * vdv[q] + step * step * dvv[q]        # ‖v + s Δv‖² − ‖v‖²
                nn2 = nv * nv + d2
                nnew = math.sqrt(nn2) if nn2 > 0.0 else 0.0
                df += lwk[q] * d2 / (nnew + nv)
            if df <= -1e-4 * step * dec:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            return 1 if dec <= 1e4 * floor else _smallest_knot(v, nk, collapse)
        for q in range(nk):
            for a in range(k):
                v_new[q, a] = v[q, a] + step * dv[q, a]
        worst = -1
        for q in range(nk):
            dot = 0.0
            for a in range(k):
                dot += v[q, a] * v_new[q, a]
            collapse[q] = dot <= 0.0 or _unorm(v_new, q) < 1e-6 * nvs[q]
            if collapse[q]:
                worst = q
        if worst >= 0:
            return -(worst + 1)
        for i in range(nn):
            for a in range(k):
                theta[i, a] += step * rhs[i * k + a]
        for q in range(nk):
            for a in range(k):
                v[q, a] = v_new[q, a]
        gval += df
        if step < 1e-3:
            return _smallest_knot(v, nk, collapse)
    return 0


@njit(cache=True, error_model="numpy")
def _smallest_knot(v, nk, collapse):
    """After short Newton steps: a knot whose slope change has become tiny (below 1e-3 of the largest) is
    vanishing slowly (the norm is not smooth at zero); mark the smallest as collapsed and return −(q + 1),
    else 0 (leave the problem to the interior-point method).
    """
    q_min = -1
    n_min = math.inf
    vmax = 0.0
    for q in range(nk):
        nv = _unorm(v, q)
        vmax = max(vmax, nv)
        collapse[q] = False
        if nv < n_min:
            n_min = nv
            q_min = q
    if q_min < 0 or n_min >= 1e-3 * vmax:
        return 0
    collapse[q_min] = True
    return -(q_min + 1)


@njit(cache=True, error_model="numpy")
def active_set_solve(y, m, lw, order, active, x, warm, reltol, dual_tol, max_outer):
    """Weighted vector l1 trend filter (order 1 or 2) by the active-set method of the module docstring.

    Parameters
    ----------
    y : (n, k) float ndarray
    m : (n,) float ndarray, ≥ 0
    lw : (n − order,) float ndarray, > 0
    order : int, 1 or 2
    active : (n − order,) bool ndarray
        Initial knots (a warm start, may be empty); on exit the knots of the solution.
    x : (n, k) float ndarray
        On entry the warm-start solution when `warm`; on exit the minimiser.
    warm : bool
        Start the first restricted problem from `x` by Newton's method.
    reltol : float
        Relative duality gap of the restricted interior-point solves (and Newton decrement).
    dual_tol : float
        A non-knot j violates optimality when ‖u_j‖ > lw_j (1 + dual_tol).
    max_outer : int

    Returns
    -------
    info : (4,) float ndarray
        rounds, status (0 converged, 1 round limit, 2 numerical failure), interior-point iterations,
        restricted solves done by Newton's method.
    """
    n, k = y.shape
    p = n - order
    c = diff_coeffs(order)
    info = np.zeros(4)
    knots = np.empty(p, np.int64)
    nodes = np.empty(p + 2, np.int64)
    h0 = np.empty(p + 2)
    h1 = np.empty(p + 2)
    bb = np.empty((p + 2, k))
    cc = np.empty((p, order + 1))
    lwk = np.empty(p)
    theta = np.empty((p + 2, k))
    dv = np.empty((p, k))
    vdv = np.empty(p)
    dvv = np.empty(p)
    grad = np.empty((p + 2, k))
    ub2 = np.empty((p + 2, 2))
    bw = k * (order + 1) - 1
    ubn = np.empty(((p + 2) * k, bw + 1))
    rhs = np.empty((p + 2) * k)
    v = np.empty((p, k))
    v_new = np.empty((p, k))
    r = np.empty((n, k))
    u = np.empty((p, k))
    count = np.zeros(p, np.int64)
    fresh = np.zeros(p, np.bool_)
    newton_dropped = np.zeros(p, np.bool_)
    collapse = np.zeros(p, np.bool_)
    c0 = 0.0
    for t in range(n):
        for a in range(k):
            c0 += 0.5 * m[t] * y[t, a] * y[t, a]
    order_h = 1 if order == 2 else 0
    total_it = 0
    newton_ok = 0
    status = 1
    rounds = 0
    have_x = warm
    while rounds < max_outer:
        rounds += 1
        # ---- restricted problem on the current knots; drop knots that vanish, and solve again
        tries = 0
        while True:
            nk = 0
            for j in range(p):
                if active[j]:
                    knots[nk] = j
                    nk += 1
            nn = _nodes(order, n, knots, nk, nodes)
            _restricted_data(y, m, order, nodes, nn, h0, h1, bb)
            _knot_coefs(order, nodes, nk, cc)
            for q in range(nk):
                lwk[q] = lw[knots[q]]
            solved = False
            if have_x and nk > 0 and tries < 20:
                _x_to_theta(order, nodes, nn, x, m, theta)
                for q in range(nk):
                    if fresh[knots[q]]:
                        _local_start(order, y, m, x, nodes, q, lwk[q], lw, theta)
                res_n = _newton_restricted(order_h, nn, nk, h0[:nn], h1[:nn], bb[:nn], c0, cc[:nk], lwk[:nk],
                                           theta[:nn], reltol, 30, ubn, rhs, grad, v, v_new, dv, vdv, dvv,
                                           collapse)
                again = False
                if res_n < 0:
                    # knots collapsed: drop them and solve again from the current point (once per knot;
                    # a knot dropped so and added back later is left to the interior-point method)
                    again = True
                    for q in range(nk):
                        if collapse[q] and newton_dropped[knots[q]]:
                            again = False
                if again:
                    tries += 1
                    for q in range(nk):
                        fresh[knots[q]] = False
                        if collapse[q]:
                            newton_dropped[knots[q]] = True
                            active[knots[q]] = False
                    _theta_to_x(order, nodes, nn, theta, x)
                    continue
                solved = res_n == 1
                if solved:
                    newton_ok += 1
            for q in range(nk):
                fresh[knots[q]] = False
            if not solved:
                _h_solve(h0[:nn], h1[:nn], order_h, bb[:nn], theta[:nn], ub2)
                res = pdip_general(h0[:nn], h1[:nn], order_h, bb[:nn], c0, cc[:nk], lwk[:nk], theta[:nn],
                                   reltol, 200)
                total_it += int(res[0])
                if res[1] == 2 or (res[1] == 1 and res[2] > 1e3 * reltol * max(1.0, abs(res[3]))):
                    info[0] = rounds
                    info[1] = 2
                    info[2] = total_it
                    info[3] = newton_ok
                    return info
            _cmul(cc[:nk], theta[:nn], v[:nk])
            vmax = 0.0
            for q in range(nk):
                vmax = max(vmax, _unorm(v, q))
            dropped = 0
            for q in range(nk):
                if _unorm(v, q) <= 1e-7 * max(vmax, 1e-300):
                    active[knots[q]] = False
                    dropped += 1
            _theta_to_x(order, nodes, nn, theta, x)
            have_x = True
            if dropped == 0:
                break
        # ---- dual certificate
        for t in range(n):
            for a in range(k):
                r[t, a] = m[t] * (y[t, a] - x[t, a])
        _dual(c, r, u)
        added = 0
        j = 0
        while j < p:
            if active[j] or _unorm(u, j) <= lw[j] * (1.0 + dual_tol):
                j += 1
                continue
            best = j
            bestv = 0.0
            while j < p and not active[j] and _unorm(u, j) > lw[j] * (1.0 + dual_tol):
                val = _unorm(u, j) / lw[j]
                if val > bestv:
                    best = j
                    bestv = val
                j += 1
            active[best] = True
            fresh[best] = True
            count[best] += 1
            added += 1
            if count[best] > 8:  # cycling between adding and dropping: give up
                info[0] = rounds
                info[1] = 2
                info[2] = total_it
                info[3] = newton_ok
                return info
        if added == 0:
            status = 0
            break
    info[0] = rounds
    info[1] = status
    info[2] = total_it
    info[3] = newton_ok
    return info


@njit(cache=True, error_model="numpy")
def fused_lasso_dp(y, m, lw, x):
    """Exact O(n) dynamic programme for ``min ½ Σ m_t (y_t − x_t)² + Σ_t lw_t |x_{t+1} − x_t|``.

    The derivative of each forward message is piecewise linear and nondecreasing; it is kept as knots in a
    double-ended array, and each step clips it at ±lw_t (Johnson 2013, "A dynamic programming algorithm for
    the fused lasso and L0-segmentation"). All `m` must be > 0 (missing frames are removed beforehand).

    Parameters
    ----------
    y, m : (n,) float ndarray
    lw : (n − 1,) float ndarray, ≥ 0
    x : (n,) float ndarray
        Output.
    """
    n = y.shape[0]
    if n == 1:
        x[0] = y[0]
        return
    kx = np.empty(2 * n)
    ka = np.empty(2 * n)
    kb = np.empty(2 * n)
    tm = np.empty(n - 1)
    tp = np.empty(n - 1)
    # step 0: derivative m0 (x − y0), clipped at ±lw0
    afirst = m[0]
    bfirst = -m[0] * y[0]
    alast = -m[0]
    blast = m[0] * y[0]
    tm[0] = (-lw[0] - bfirst) / afirst
    tp[0] = (lw[0] + blast) / (-alast)
    lo = n - 1
    hi = n
    kx[lo] = tm[0]
    ka[lo] = afirst
    kb[lo] = bfirst + lw[0]
    kx[hi] = tp[0]
    ka[hi] = alast
    kb[hi] = blast + lw[0]
    for t in range(1, n - 1):
        afirst = m[t]
        bfirst = -m[t] * y[t] - lw[t - 1]
        left = lo
        while left <= hi and afirst * kx[left] + bfirst < -lw[t]:
            afirst += ka[left]
            bfirst += kb[left]
            left += 1
        alast = -m[t]
        blast = m[t] * y[t] - lw[t - 1]
        right = hi
        while right >= left and alast * kx[right] + blast < -lw[t]:
            alast += ka[right]
            blast += kb[right]
            right -= 1
        tm[t] = (-lw[t] - bfirst) / afirst
        lo = left - 1
        kx[lo] = tm[t]
        ka[lo] = afirst
        kb[lo] = bfirst + lw[t]
        tp[t] = (lw[t] + blast) / (-alast)
        hi = right + 1
        kx[hi] = tp[t]
        ka[hi] = alast
        kb[hi] = blast + lw[t]
    afirst = m[n - 1]
    bfirst = -m[n - 1] * y[n - 1] - lw[n - 2]
    left = lo
    while left <= hi and afirst * kx[left] + bfirst < 0.0:
        afirst += ka[left]
        bfirst += kb[left]
        left += 1
    x[n - 1] = -bfirst / afirst
    for t in range(n - 2, -1, -1):
        v = x[t + 1]
        if v > tp[t]:
            v = tp[t]
        if v < tm[t]:
            v = tm[t]
        x[t] = v




@njit(cache=True, error_model="numpy")
def hinge_rss_grid(t, y, m, taus, out):
    """Weighted RSS of y ≈ a + b (t − τ) + c (t − τ)₊ for each τ (all components), from the 3×3 normal
    equations with a relative ridge of 1e-12 (reference: ``tracker.trendfilter._hinge_rss``).

    Parameters
    ----------
    t : (n,) float ndarray
    y : (n, k) float ndarray
    m : (n,) float ndarray
    taus : (G,) float ndarray
    out : (G,) float ndarray
        Output.
    """
    n, k = y.shape
    syy = 0.0
    for i in range(n):
        for a in range(k):
            syy += m[i] * y[i, a] * y[i, a]
    G = np.empty((3, 3))
    b = np.empty((3, k))
    for g in range(taus.shape[0]):
        tau = taus[g]
        G[:, :] = 0.0
        b[:, :] = 0.0
        for i in range(n):
            w = m[i]
            if w == 0.0:
                continue
            u = t[i] - tau
            h = u if u > 0.0 else 0.0
            G[0, 0] += w
            G[0, 1] += w * u
            G[0, 2] += w * h
            G[1, 1] += w * u * u
            G[1, 2] += w * u * h
            G[2, 2] += w * h * h
            for a in range(k):
                b[0, a] += w * y[i, a]
                b[1, a] += w * u * y[i, a]
                b[2, a] += w * h * y[i, a]
        ridge = 1e-12 * (G[0, 0] + G[1, 1] + G[2, 2])
        # Cholesky of the symmetric 3×3 (upper triangle filled)
        l00 = math.sqrt(G[0, 0] + ridge)
        l10 = G[0, 1] / l00
        l20 = G[0, 2] / l00
        l11 = math.sqrt(max(G[1, 1] + ridge - l10 * l10, 1e-300))
        l21 = (G[1, 2] - l20 * l10) / l11
        l22 = math.sqrt(max(G[2, 2] + ridge - l20 * l20 - l21 * l21, 1e-300))
        fit = 0.0
        for a in range(k):
            # ‖L⁻¹ b‖² = bᵀ G⁻¹ b
            z0 = b[0, a] / l00
            z1 = (b[1, a] - l10 * z0) / l11
            z2 = (b[2, a] - l20 * z0 - l21 * z1) / l22
            fit += z0 * z0 + z1 * z1 + z2 * z2
        out[g] = syy - fit


@njit(cache=True, error_model="numpy")
def _grid_rss(start, stop, step, grid, rss, t, c0, c1, c2, cy0, cy1, syy, k):
    """`_hinge_rss_ws` on the grid np.arange(start, stop, step) would give (start + i · step), from the suffix
    sums of `_hinge_sums`, written into grid and rss (new arrays when they are too short): (grid, rss, grid
    length).
    """
    g_n = max(int(math.ceil((stop - start) / step)), 0)
    if g_n > grid.shape[0]:
        grid = np.empty(g_n)
        rss = np.empty(g_n)
    for i in range(g_n):
        grid[i] = start + i * step
    _hinge_eval(t, grid, g_n, rss, c0, c1, c2, cy0, cy1, syy, k)
    return grid, rss, g_n


@njit(cache=True, error_model="numpy")
def refine_times(t, y, m, times, lo, hi, out):
    """Sub-frame kink times by grid search on the joined two-line fits, all kinks in one call (reference:
    ``tracker.trendfilter._refine_times_numpy``, the same steps).

    Each kink i, left to right, moves to the τ in [max(lo_i, τ_{i−1} + ½, t_0 + ½), min(hi_i, τ_{i+1} − ½,
    t_end − ½)] that minimises `hinge_rss_grid` on the data strictly between its neighbours: a grid of step 0.2,
    then of step 0.02 within ±0.2 of the best point, then the vertex of the parabola through the best three
    (residual sums by `hinge_rss_sorted`).

    Parameters
    ----------
    t : (n,) float ndarray
        Sorted observation times, frames.
    y : (n, k) float ndarray
    m : (n,) float ndarray
    times, lo, hi : (K,) float ndarray
        Start times and search bounds.
    out : (K,) float ndarray
        Output: the refined times.
    """
    n, k = y.shape
    K = times.shape[0]
    for i in range(K):
        out[i] = times[i]
    c0 = np.empty(n + 1)
    c1 = np.empty(n + 1)
    c2 = np.empty(n + 1)
    cy0 = np.empty((n + 1, k))
    cy1 = np.empty((n + 1, k))
    grid = np.empty(32)
    rss = np.empty(32)
    for i in range(K):
        left = out[i - 1] if i > 0 else -np.inf
        right = out[i + 1] if i + 1 < K else np.inf
        a = max(lo[i], left + 0.5, t[0] + 0.5)
        b = min(hi[i], right - 0.5, t[n - 1] - 0.5)
        # the data strictly between the neighbours (t is sorted)
        s0 = np.searchsorted(t, left, side="right")
        s1 = np.searchsorted(t, right, side="left")
        if b <= a or s1 - s0 < 4:
            continue
        ts = t[s0:s1]
        ys = y[s0:s1]
        ws = m[s0:s1]
        syy = _hinge_sums(ts, ys, ws, c0, c1, c2, cy0, cy1)     # once for both grids (the same data)
        grid, rss, g_n = _grid_rss(a, b + 1e-9, 0.2, grid, rss, ts, c0, c1, c2, cy0, cy1, syy, k)
        best = grid[np.argmin(rss[:g_n])]
        grid, rss, g_n = _grid_rss(max(a, best - 0.2), min(b, best + 0.2) + 1e-9, 0.02, grid, rss, ts,
                                   c0, c1, c2, cy0, cy1, syy, k)
        j = np.argmin(rss[:g_n])
        best = grid[j]
        if 0 < j < g_n - 1:
            d2 = rss[j - 1] - 2 * rss[j] + rss[j + 1]
            if d2 > 0:
                best = grid[j] + 0.02 * 0.5 * (rss[j - 1] - rss[j + 1]) / d2
        out[i] = best


@njit(cache=True, error_model="numpy")
def merge_first(t, y, m, times, cost, max_gap, out):
    """The first pair of neighbouring kinks closer than `max_gap` frames that one kink explains within
    `cost` of ½ χ² (reference: ``tracker.trendfilter._merge_close_numpy``, the same steps).

    For kinks i, i + 1 the data strictly between kinks i − 1 and i + 2 are fitted by two joined lines with
    kinks at both times (4 × 4 normal equations) and by one kink at the best τ of a 0.05-frame grid over
    [max(τ_i − 1, τ_{i−1} + ½), min(τ_{i+1} + 1, τ_{i+2} − ½)]; the pair merges when ½ (RSS₁ − RSS₂) < cost.

    Parameters
    ----------
    t : (n,) float ndarray
        Sorted observation times.
    y : (n, k) float ndarray
    m : (n,) float ndarray
    times : (K,) float ndarray
    cost, max_gap : float
    out : (1,) float ndarray
        Output: the merged kink time.

    Returns
    -------
    int
        i of the pair that merges, −1 when none does.
    """
    n, k = y.shape
    K = times.shape[0]
    G = np.empty((4, 4))
    b = np.empty((4, k))
    col = np.empty(4)
    for i in range(K - 1):
        if times[i + 1] - times[i] >= max_gap:
            continue
        left = times[i - 1] if i > 0 else -np.inf
        right = times[i + 2] if i + 2 < K else np.inf
        s0 = np.searchsorted(t, left, side="right")
        s1 = np.searchsorted(t, right, side="left")
        if s1 - s0 < 6:
            continue
        G[:, :] = 0.0
        b[:, :] = 0.0
        syy = 0.0
        for q in range(s0, s1):
            w = m[q]
            u = t[q] - times[i]
            col[0] = 1.0
            col[1] = u
            col[2] = u if u > 0.0 else 0.0
            u2 = t[q] - times[i + 1]
            col[3] = u2 if u2 > 0.0 else 0.0
            for r in range(4):
                for c in range(r, 4):
                    G[r, c] += w * col[r] * col[c]
                for a in range(k):
                    b[r, a] += w * col[r] * y[q, a]
            for a in range(k):
                syy += w * y[q, a] * y[q, a]
        ridge = 1e-12 * (G[0, 0] + G[1, 1] + G[2, 2] + G[3, 3])
        for r in range(4):
            G[r, r] += ridge
            for c in range(r):
                G[r, c] = G[c, r]
        # Cholesky G = L Lᵀ in the lower triangle
        ok = True
        for r in range(4):
            for c in range(r + 1):
                s = G[r, c]
                for q in range(c):
                    s -= G[r, q] * G[c, q]
                if r == c:
                    if not s > 0.0:
                        ok = False
                        break
                    G[r, r] = math.sqrt(s)
                else:
                    G[r, c] = s / G[c, c]
            if not ok:
                break
        if not ok:
            continue
        fit = 0.0
        z = np.empty(4)
        for a in range(k):
            for r in range(4):
                s = b[r, a]
                for q in range(r):
                    s -= G[r, q] * z[q]
                z[r] = s / G[r, r]
                fit += z[r] * z[r]
        rss2 = syy - fit
        g0 = max(times[i] - 1.0, left + 0.5)
        g1 = min(times[i + 1] + 1.0, right - 0.5) + 1e-9
        grid = np.arange(g0, g1, 0.05)
        if grid.shape[0] == 0:
            continue
        rss1 = np.empty(grid.shape[0])
        hinge_rss_sorted(t[s0:s1], y[s0:s1], m[s0:s1], grid, rss1)
        j = np.argmin(rss1)
        if 0.5 * (rss1[j] - rss2) < cost:
            out[0] = grid[j]
            return i
    return -1


@njit(cache=True, error_model="numpy")
def hinge_rss_sorted(t, y, m, taus, out):
    """`hinge_rss_grid` for sorted t in O(n k + G k): the normal equations of a + b (t − τ) + c (t − τ)₊ are
    polynomials in τ whose coefficients are sums over all points and over the points right of τ (suffix sums),
    with t measured from its first value to keep the sums well conditioned (reference:
    ``tracker.trendfilter._hinge_rss``).

    Parameters
    ----------
    t : (n,) float ndarray
        Sorted.
    y : (n, k) float ndarray
    m : (n,) float ndarray
    taus : (G,) float ndarray
    out : (G,) float ndarray
        Output.
    """
    n, k = y.shape
    _hinge_rss_ws(t, y, m, taus, taus.shape[0], out, np.empty(n + 1), np.empty(n + 1), np.empty(n + 1),
                  np.empty((n + 1, k)), np.empty((n + 1, k)))


@njit(cache=True, error_model="numpy")
def _hinge_rss_ws(t, y, m, taus, G, out, c0, c1, c2, cy0, cy1):
    """`hinge_rss_sorted` on the first G taus with caller-provided work arrays (c0, c1, c2 of length ≥ n + 1,
    cy0, cy1 of shape ≥ (n + 1, k)): no allocation per call.
    """
    n = y.shape[0]
    if n == 0:
        for g in range(G):
            out[g] = 0.0
        return
    syy = _hinge_sums(t, y, m, c0, c1, c2, cy0, cy1)
    _hinge_eval(t, taus, G, out, c0, c1, c2, cy0, cy1, syy, y.shape[1])


@njit(cache=True, error_model="numpy")
def _hinge_sums(t, y, m, c0, c1, c2, cy0, cy1):
    """The suffix sums of `_hinge_rss_ws` (n ≥ 1 points, t measured from t[0]); returns Σ m y²."""
    n, k = y.shape
    t0 = t[0]
    # suffix sums: index i holds the sum over points i … n − 1
    c0[n] = 0.0
    c1[n] = 0.0
    c2[n] = 0.0
    for a in range(k):
        cy0[n, a] = 0.0
        cy1[n, a] = 0.0
    syy = 0.0
    for i in range(n - 1, -1, -1):
        w = m[i]
        s = t[i] - t0
        c0[i] = c0[i + 1] + w
        c1[i] = c1[i + 1] + w * s
        c2[i] = c2[i + 1] + w * s * s
        for a in range(k):
            cy0[i, a] = cy0[i + 1, a] + w * y[i, a]
            cy1[i, a] = cy1[i + 1, a] + w * s * y[i, a]
            syy += w * y[i, a] * y[i, a]
    return syy


@njit(cache=True, error_model="numpy")
def _hinge_eval(t, taus, G, out, c0, c1, c2, cy0, cy1, syy, k):
    """The residual sums of `_hinge_rss_ws` at the first G taus from the suffix sums of `_hinge_sums`."""
    n = t.shape[0]
    t0 = t[0]
    r = 0
    for g in range(G):
        tau = taus[g] - t0
        # r = np.searchsorted(t, τ, side="right"), the points with t > τ (t = τ adds h = 0), by moving on
        # from the previous τ's r (the grids are increasing: a step or two instead of a binary search)
        x = taus[g]
        if x == x:
            while r < n and t[r] <= x:
                r += 1
            while r > 0 and t[r - 1] > x:
                r -= 1
        else:
            r = np.searchsorted(t, x, side="right")
        g00 = c0[0]
        g01 = c1[0] - tau * c0[0]
        g11 = c2[0] - 2.0 * tau * c1[0] + tau * tau * c0[0]
        g02 = c1[r] - tau * c0[r]
        g22 = c2[r] - 2.0 * tau * c1[r] + tau * tau * c0[r]
        g12 = g22
        ridge = 1e-12 * (g00 + g11 + g22)
        l00 = math.sqrt(g00 + ridge)
        l10 = g01 / l00
        l20 = g02 / l00
        l11 = math.sqrt(max(g11 + ridge - l10 * l10, 1e-300))
        l21 = (g12 - l20 * l10) / l11
        l22 = math.sqrt(max(g22 + ridge - l20 * l20 - l21 * l21, 1e-300))
        fit = 0.0
        for a in range(k):          # the right-hand side b_a = (Σ w y, Σ w (t − τ) y, Σ_{t > τ} w (t − τ) y)
            z0 = cy0[0, a] / l00
            z1 = (cy1[0, a] - tau * cy0[0, a] - l10 * z0) / l11
            z2 = (cy1[r, a] - tau * cy0[r, a] - l20 * z0 - l21 * z1) / l22
            fit += z0 * z0 + z1 * z1 + z2 * z2
        out[g] = syy - fit


@njit(cache=True, error_model="numpy")
def spline_fit(t, y, m, times, n, theta, jumps, var):
    """Continuous piecewise-linear least squares with knots at `times`, in node values (reference:
    ``tracker.trendfilter._Spline``: the same nodes, normal matrix, relative ridge of 1e-12 on its diagonal).

    Nodes: 0, the knots clipped to [1e-3, n − 1 − 1e-3], n − 1. The tridiagonal normal matrix H is factored
    as L D Lᵀ; the band of H⁻¹ that the slope changes need comes from the Takahashi recursion, O(n + K).

    Parameters
    ----------
    t : (N,) float ndarray
        Sorted times of the observed samples.
    y : (N, k) float ndarray
    m : (N,) float ndarray
    times : (K,) float ndarray
        Sorted knot times.
    n : int
        Frames (the last node is n − 1).
    theta : (K + 2, k) float ndarray
        Output: node values.
    jumps : (K, k) float ndarray
        Output: slope changes at the knots (data units per frame).
    var : (K,) float ndarray
        Output: variance of each slope change for unit noise (cᵢᵀ H⁻¹ cᵢ).
    """
    K = times.shape[0]
    N = K + 2
    k = y.shape[1]
    nodes = np.empty(N)
    nodes[0] = 0.0
    nodes[N - 1] = n - 1.0
    for i in range(K):
        v = times[i]
        nodes[i + 1] = min(max(v, 1e-3), n - 1 - 1e-3)
    h0 = np.zeros(N)
    h1 = np.zeros(N)
    B = np.zeros((N, k))
    seg = 0
    for s in range(t.shape[0]):
        ts = t[s]
        while seg < N - 2 and ts >= nodes[seg + 1]:
            seg += 1
        al = (ts - nodes[seg]) / (nodes[seg + 1] - nodes[seg])
        w = m[s]
        h0[seg] += w * (1 - al) * (1 - al)
        h0[seg + 1] += w * al * al
        h1[seg] += w * al * (1 - al)
        for a in range(k):
            B[seg, a] += w * (1 - al) * y[s, a]
            B[seg + 1, a] += w * al * y[s, a]
    hmax = 0.0
    for i in range(N):
        hmax = max(hmax, h0[i])
    ridge = 1e-12 * max(hmax, 1e-300)
    # L D Lᵀ of the tridiagonal H (diagonal h0 + ridge, off-diagonal h1)
    d = np.empty(N)
    lo = np.zeros(N)            # lo[i] = L[i + 1, i]
    d[0] = h0[0] + ridge
    for i in range(1, N):
        lo[i - 1] = h1[i - 1] / d[i - 1]
        d[i] = h0[i] + ridge - lo[i - 1] * h1[i - 1]
    for a in range(k):
        z = np.empty(N)
        z[0] = B[0, a]
        for i in range(1, N):
            z[i] = B[i, a] - lo[i - 1] * z[i - 1]
        theta[N - 1, a] = z[N - 1] / d[N - 1]
        for i in range(N - 2, -1, -1):
            theta[i, a] = z[i] / d[i] - lo[i] * theta[i + 1, a]
    # the band of Σ = H⁻¹ (Takahashi): Σ_ii, Σ_i,i+1, Σ_i,i+2
    s0 = np.empty(N)
    s1 = np.zeros(N)
    s2 = np.zeros(N)
    s0[N - 1] = 1.0 / d[N - 1]
    for i in range(N - 2, -1, -1):
        s1[i] = -lo[i] * s0[i + 1]
        if i + 2 < N:
            s2[i] = -lo[i] * s1[i + 1]
        s0[i] = 1.0 / d[i] - lo[i] * s1[i]
    for i in range(K):
        ha = nodes[i + 1] - nodes[i]
        hb = nodes[i + 2] - nodes[i + 1]
        c0 = 1.0 / ha
        c1 = -1.0 / ha - 1.0 / hb
        c2 = 1.0 / hb
        for a in range(k):
            jumps[i, a] = c0 * theta[i, a] + c1 * theta[i + 1, a] + c2 * theta[i + 2, a]
        var[i] = (c0 * c0 * s0[i] + c1 * c1 * s0[i + 1] + c2 * c2 * s0[i + 2]
                  + 2 * (c0 * c1 * s1[i] + c1 * c2 * s1[i + 1] + c0 * c2 * s2[i]))


@njit(cache=True, error_model="numpy")
def prune_linear(t, y, m, times, cost, n, keep):
    """Backward elimination of knots (reference: ``tracker.trendfilter._prune_linear_numpy``): while the knot
    whose removal raises ½ RSS least (½ ‖jump‖² / var, `spline_fit`) costs less than `cost`, drop it.

    Parameters
    ----------
    t, y, m : as in `spline_fit`
    times : (K,) float ndarray
    cost : float
    n : int
    keep : (K,) bool ndarray
        Output: the knots kept.
    """
    K = times.shape[0]
    k = y.shape[1]
    for i in range(K):
        keep[i] = True
    left = K
    while left > 0:
        idx = np.empty(left, np.int64)
        q = 0
        for i in range(K):
            if keep[i]:
                idx[q] = i
                q += 1
        tk = times[idx]
        theta = np.empty((left + 2, k))
        jumps = np.empty((left, k))
        var = np.empty(left)
        spline_fit(t, y, m, tk, n, theta, jumps, var)
        best = -1
        bg = np.inf
        for i in range(left):
            g = 0.0
            for a in range(k):
                g += jumps[i, a] * jumps[i, a]
            g = g / var[i]
            if not np.isfinite(g):
                g = 0.0
            g *= 0.5
            if g < bg:
                bg = g
                best = i
        if bg >= cost:
            break
        keep[idx[best]] = False
        left -= 1
