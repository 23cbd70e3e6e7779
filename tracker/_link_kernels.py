"""numba kernels of `tracker.link`: the frame-by-frame pass, the repair pass and a Hungarian solver.

Each kernel is the loop form of a numpy/scipy reference in `tracker.link` (``_link_color_numpy``,
``_repair_color_numpy``, ``scipy.optimize.linear_sum_assignment``) and takes the same decisions; the tests
compare them. Python prepares the arrays; the kernels fill preallocated outputs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

BIG = 1e6  # cost of a forbidden link, m (as tracker.link._BIG)
TIE = 1e-9  # residual sums closer than this are equal, m (as tracker.link._TIE)


# --------------------------------------------------------------------------------------------------------
# rectangular linear sum assignment (shortest augmenting paths, Crouse 2016 — scipy's algorithm)
# --------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _lsap_tall(cost):
    """Assignment of every row of `cost` (nr <= nc) to a distinct column at least total cost.

    Returns col4row (nr,) int64.
    """
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    shortest = np.empty(nc)
    path = np.full(nc, -1, np.int64)
    col4row = np.full(nr, -1, np.int64)
    row4col = np.full(nc, -1, np.int64)
    sr = np.zeros(nr, np.bool_)
    sc = np.zeros(nc, np.bool_)
    remaining = np.empty(nc, np.int64)
    for cur in range(nr):
        min_val = 0.0
        i = cur
        for it in range(nc):
            remaining[it] = nc - it - 1
        num_remaining = nc
        sr[:] = False
        sc[:] = False
        shortest[:] = np.inf
        sink = -1
        while sink == -1:
            index = -1
            lowest = np.inf
            sr[i] = True
            for it in range(num_remaining):
                j = remaining[it]
                r = min_val + cost[i, j] - u[i] - v[j]
                if r < shortest[j]:
                    path[j] = i
                    shortest[j] = r
                if shortest[j] < lowest or (shortest[j] == lowest and row4col[j] == -1):
                    lowest = shortest[j]
                    index = it
            min_val = lowest
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            sc[j] = True
            num_remaining -= 1
            remaining[index] = remaining[num_remaining]
        u[cur] += min_val
        for i in range(nr):
            if sr[i] and i != cur:
                u[i] += min_val - shortest[col4row[i]]
        for j in range(nc):
            if sc[j]:
                v[j] -= min_val - shortest[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            tmp = col4row[i]
            col4row[i] = j
            j = tmp
            if i == cur:
                break
    return col4row


@njit(cache=True)
def lsap(cost):
    """Linear sum assignment of a finite (nr, nc) cost matrix, as scipy's: (rows, cols) sorted by row."""
    nr, nc = cost.shape
    k = min(nr, nc)
    rows = np.empty(k, np.int64)
    cols = np.empty(k, np.int64)
    if k == 0:
        return rows, cols
    if nr <= nc:
        c4r = _lsap_tall(cost)
        for i in range(nr):
            rows[i] = i
            cols[i] = c4r[i]
    else:
        c4r = _lsap_tall(cost.T.copy())  # rows of the transposed problem are the columns
        order = np.argsort(c4r)
        for a in range(nc):
            rows[a] = c4r[order[a]]
            cols[a] = order[a]
    return rows, cols


# --------------------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _norm3(x, y, z):
    return np.sqrt(x * x + y * y + z * z)


@njit(cache=True)
def _rod_distance(a1, a2, b1, b2):
    same = _norm3(a1[0] - b1[0], a1[1] - b1[1], a1[2] - b1[2]) + _norm3(a2[0] - b2[0], a2[1] - b2[1], a2[2] - b2[2])
    swap = _norm3(a1[0] - b2[0], a1[1] - b2[1], a1[2] - b2[2]) + _norm3(a2[0] - b1[0], a2[1] - b1[1], a2[2] - b1[2])
    return min(same, swap) / 2


@njit(cache=True)
def _rotate3(ux, uy, uz, wx, wy, wz):
    """(ux, uy, uz) rotated by the rotation vector (wx, wy, wz) (Rodrigues), as tracker.link._rotate."""
    ang = _norm3(wx, wy, wz)
    if ang <= 1e-12:
        return ux, uy, uz
    kx, ky, kz = wx / ang, wy / ang, wz / ang
    c, s = np.cos(ang), np.sin(ang)
    cx = ky * uz - kz * uy
    cy = kz * ux - kx * uz
    cz = kx * uy - ky * ux
    kd = kx * ux + ky * uy + kz * uz
    return (ux * c + cx * s + kx * kd * (1 - c), uy * c + cy * s + ky * kd * (1 - c),
            uz * c + cz * s + kz * kd * (1 - c))


@njit(cache=True)
def _rate3(ax, ay, az, bx, by, bz, dt):
    """Angular velocity that turns unit a into unit b in dt, as tracker.link._rotation_rate."""
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    s = _norm3(cx, cy, cz)
    ang = np.arctan2(s, ax * bx + ay * by + az * bz)
    if s > 1e-12:
        return cx / s * (ang / dt), cy / s * (ang / dt), cz / s * (ang / dt)
    return 0.0, 0.0, 0.0


@njit(cache=True)
def _rotate(u, w, out):
    """Rotate u by the rotation vector w (Rodrigues) into out."""
    out[0], out[1], out[2] = _rotate3(u[0], u[1], u[2], w[0], w[1], w[2])


@njit(cache=True)
def _rate(u0, u1, dt, out):
    """Write into out the angular velocity that turns unit u0 into unit u1 in dt."""
    out[0], out[1], out[2] = _rate3(u0[0], u0[1], u0[2], u1[0], u1[1], u1[2], dt)


@njit(cache=True)
def _ray_distance3(qx, qy, qz, o, d):
    rx, ry, rz = qx - o[0], qy - o[1], qz - o[2]
    t = rx * d[0] + ry * d[1] + rz * d[2]
    return _norm3(rx - t * d[0], ry - t * d[1], rz - t * d[2])


@njit(cache=True)
def _ray_distance(q, o, d):
    rx, ry, rz = q[0] - o[0], q[1] - o[1], q[2] - o[2]
    t = rx * d[0] + ry * d[1] + rz * d[2]
    return _norm3(rx - t * d[0], ry - t * d[1], rz - t * d[2])


@njit(cache=True)
def _foot(q, o, d, out):
    t = (q[0] - o[0]) * d[0] + (q[1] - o[1]) * d[1] + (q[2] - o[2]) * d[2]
    for k in range(3):
        out[k] = o[k] + t * d[k]


@njit(cache=True)
def _observe(t, f, a1, a2, dt, cen, ax, vel, omg, nobs, last):
    """New observation (a1, a2) of track t (as tracker.link._update)."""
    c_new = (a1 + a2) / 2
    d = a2 - a1
    ln = max(_norm3(d[0], d[1], d[2]), 1e-12)
    u_new = d / ln
    for k in range(3):
        vel[t, k] = (c_new[k] - cen[t, k]) / dt
    _rate(ax[t], u_new, dt, omg[t])
    for k in range(3):
        cen[t, k] = c_new[k]
        ax[t, k] = u_new[k]
    nobs[t] += 1
    last[t] = f


@njit(cache=True)
def _chord(t, hc, hu, hf, hn, half, fps):
    """Chord of track t from the oldest to the newest 3D row of its history ring (hn[t] >= 2), as
    tracker.link._chord: endpoint speed and centre velocity (vx, vy, vz).
    """
    K = hc.shape[1]
    n = hn[t]
    b = (n - 1) % K
    a = (n - min(n, K)) % K
    dtc = (hf[t, b] - hf[t, a]) / fps
    v = _norm3(hc[t, b, 0] - hc[t, a, 0], hc[t, b, 1] - hc[t, a, 1], hc[t, b, 2] - hc[t, a, 2]) / dtc
    ax, ay, az = hu[t, a, 0], hu[t, a, 1], hu[t, a, 2]
    bx, by, bz = hu[t, b, 0], hu[t, b, 1], hu[t, b, 2]
    cr = _norm3(ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)
    ang = np.arctan2(cr, abs(ax * bx + ay * by + az * bz))
    return (v + ang / dtc * half[t], (hc[t, b, 0] - hc[t, a, 0]) / dtc, (hc[t, b, 1] - hc[t, a, 1]) / dtc,
            (hc[t, b, 2] - hc[t, a, 2]) / dtc)


@njit(cache=True)
def _quantile_est(speed, est, n_est, q):
    """Linear-interpolation quantile q of speed[est], as tracker.link._quantile."""
    xs = np.empty(n_est)
    m = 0
    for i in range(speed.shape[0]):
        if est[i]:
            xs[m] = speed[i]
            m += 1
    xs.sort()
    pos = q * (n_est - 1)
    k = int(np.floor(pos))
    if k >= n_est - 1:
        return xs[n_est - 1]
    return xs[k] + (pos - k) * (xs[k + 1] - xs[k])


# --------------------------------------------------------------------------------------------------------
# the frame-by-frame pass of one colour
# --------------------------------------------------------------------------------------------------------
@njit(cache=True)
def link_color(frame, p1, p2, sv, origin, d1, d2, alt1, alt2, fps, memory, sv_memory, max_speed, gate_min,
               gate_factor, first_speed, repair_radius, speed_window, pop_quantile):
    """Loop form of ``tracker.link._link_color_numpy`` (max_speed < 0: no cap; pop_quantile < 0: the mean).

    Rows whose other endpoint pairing (alt1, alt2; NaN: none) an established track takes get it written
    into p1, p2 in place.

    Returns
    -------
    track : (N,) int64, n_tracks : int, amb : (K, 3) int64, used_alt : (N,) bool
    """
    n = frame.shape[0]
    track = np.full(n, -1, np.int64)
    last = np.zeros(n, np.int64)
    last3 = np.zeros(n, np.int64)
    cen = np.zeros((n, 3))
    ax = np.zeros((n, 3))
    half = np.zeros(n)
    nhalf = np.zeros(n, np.int64)
    vel = np.zeros((n, 3))
    omg = np.zeros((n, 3))
    nobs = np.zeros(n, np.int64)
    K = speed_window
    hc = np.zeros((n, K, 3))
    hu = np.zeros((n, K, 3))
    hf = np.zeros((n, K), np.int64)
    hn = np.zeros(n, np.int64)
    active = np.empty(n, np.int64)
    n_active = 0
    n_tracks = 0
    amb = np.empty((max(16, n // 4), 3), np.int64)
    n_amb = 0
    usable = np.zeros(n, np.bool_)
    for r in range(n):
        ok = sv[r]
        for k in range(3):
            ok = ok and np.isfinite(origin[r, k]) and np.isfinite(d1[r, k]) and np.isfinite(d2[r, k])
        usable[r] = ok
    has_alt = np.zeros(n, np.bool_)
    used_alt = np.zeros(n, np.bool_)
    for r in range(n):
        ok = not sv[r]
        for k in range(3):
            ok = ok and np.isfinite(alt1[r, k]) and np.isfinite(alt2[r, k])
        has_alt[r] = ok
    rows3 = np.empty(n, np.int64)
    rows_sv = np.empty(n, np.int64)
    tmp = np.empty(3)
    vp = np.empty(3)  # a track's predicting velocity: its two-point one, or its chord's
    a1 = np.empty(3)
    a2 = np.empty(3)
    r0 = 0
    while r0 < n:
        f = frame[r0]
        r1 = r0
        while r1 < n and frame[r1] == f:
            r1 += 1
        m = 0
        for a in range(n_active):
            t = active[a]
            # single_view_memory bounds only the frames carried by single-view rods (last > last3)
            if f - last[t] <= memory + 1 and (last[t] == last3[t] or f - last3[t] <= sv_memory + 1):
                active[m] = t
                m += 1
        n_active = m
        n3 = 0
        nsv = 0
        for r in range(r0, r1):
            if not sv[r]:
                rows3[n3] = r
                n3 += 1
            if usable[r]:
                rows_sv[nsv] = r
                nsv += 1
        nt = n_active
        n_born = 0
        if nt > 0:
            born_t = np.empty(nt * max(n3, 1), np.int64)
            born_r = np.empty(nt * max(n3, 1), np.int64)
            q1 = np.empty((nt, 3))
            q2 = np.empty((nt, 3))
            up = np.empty((nt, 3))
            dt = np.empty(nt)
            gate = np.empty(nt)
            speed = np.empty(nt)
            est = np.zeros(nt, np.bool_)
            matched = np.zeros(nt, np.bool_)
            pop_sum = 0.0
            pop_n = 0
            for i in range(nt):
                t = active[i]
                dt[i] = (f - last[t]) / fps
                for k in range(3):
                    tmp[k] = omg[t, k] * dt[i]
                _rotate(ax[t], tmp, up[i])
                # a slow track over a gap: centre velocity and gate speed from the chord over its last
                # speed_window 3D rows (the two-point ones are its rows' noise, times the frames missing)
                chord = K > 2 and hn[t] >= 3 and f - last3[t] > 1
                sc = 0.0
                vp[0], vp[1], vp[2] = vel[t, 0], vel[t, 1], vel[t, 2]
                if chord:
                    sc, vx, vy, vz = _chord(t, hc, hu, hf, hn, half, fps)
                    chord = sc <= gate_min * fps
                    if chord:
                        vp[0], vp[1], vp[2] = vx, vy, vz
                for k in range(3):
                    c = cen[t, k] + vp[k] * dt[i]
                    q1[i, k] = c - half[t] * up[i, k]
                    q2[i, k] = c + half[t] * up[i, k]
                speed[i] = _norm3(vel[t, 0], vel[t, 1], vel[t, 2]) + _norm3(omg[t, 0], omg[t, 1], omg[t, 2]) * half[t]
                if chord:
                    speed[i] = min(speed[i], sc)
                est[i] = nobs[t] >= 2
                if est[i]:
                    pop_sum += speed[i]
                    pop_n += 1
            if pop_n == 0:
                pop = 0.0
            elif pop_quantile < 0:
                pop = pop_sum / pop_n
            else:
                pop = _quantile_est(speed, est, pop_n, pop_quantile)
            for i in range(nt):
                t = active[i]
                reach = gate_factor * max(speed[i], pop) if est[i] else first_speed
                dtg = (f - last3[t]) / fps
                gate[i] = gate_min + reach * dtg
                if max_speed >= 0:
                    gate[i] = min(gate[i], gate_min + max_speed * dtg)
            # 3D candidates
            if n3 > 0:
                cost = np.empty((nt, n3))
                valid = np.zeros((nt, n3), np.bool_)
                take_alt = np.zeros((nt, n3), np.bool_)
                anyvalid = False
                for i in range(nt):
                    for j in range(n3):
                        r = rows3[j]
                        d = _rod_distance(q1[i], q2[i], p1[r], p2[r])
                        if d > gate[i] and est[i] and has_alt[r]:
                            da = _rod_distance(q1[i], q2[i], alt1[r], alt2[r])
                            if da < d:
                                d = da
                                take_alt[i, j] = True
                        if d <= gate[i]:
                            valid[i, j] = True
                            cost[i, j] = d
                            anyvalid = True
                        else:
                            cost[i, j] = BIG
                if anyvalid:
                    ti, ci = lsap(cost)
                    taken = np.zeros(n3, np.bool_)
                    for a in range(ti.shape[0]):
                        if valid[ti[a], ci[a]]:
                            taken[ci[a]] = True
                    for a in range(ti.shape[0]):
                        i, j = ti[a], ci[a]
                        if not valid[i, j]:
                            continue
                        for jj in range(n3):
                            if valid[i, jj] and not taken[jj] and cost[i, jj] <= repair_radius:
                                born_t[n_born] = active[i]
                                born_r[n_born] = rows3[jj]
                                n_born += 1
                        for k in range(nt):
                            if k != i and valid[k, j] and _rod_distance(q1[i], q2[i], q1[k], q2[k]) <= repair_radius:
                                if n_amb == amb.shape[0]:
                                    bigger = np.empty((2 * amb.shape[0], 3), np.int64)
                                    bigger[:n_amb] = amb
                                    amb = bigger
                                amb[n_amb, 0] = active[i]
                                amb[n_amb, 1] = active[k]
                                amb[n_amb, 2] = f
                                n_amb += 1
                    for a in range(ti.shape[0]):
                        i, j = ti[a], ci[a]
                        if not valid[i, j]:
                            continue
                        t = active[i]
                        r = rows3[j]
                        if take_alt[i, j]:
                            for k in range(3):
                                p1[r, k] = alt1[r, k]
                                p2[r, k] = alt2[r, k]
                            used_alt[r] = True
                        dot = 0.0
                        for k in range(3):
                            dot += (p2[r, k] - p1[r, k]) * up[i, k]
                        for k in range(3):
                            if dot < 0:
                                a1[k], a2[k] = p2[r, k], p1[r, k]
                            else:
                                a1[k], a2[k] = p1[r, k], p2[r, k]
                        _observe(t, f, a1, a2, dt[i], cen, ax, vel, omg, nobs, last)
                        slot = hn[t] % K
                        for k in range(3):
                            hc[t, slot, k] = cen[t, k]
                            hu[t, slot, k] = ax[t, k]
                        hf[t, slot] = f
                        hn[t] += 1
                        ln = _norm3(a2[0] - a1[0], a2[1] - a1[1], a2[2] - a1[2])
                        half[t] = (half[t] * nhalf[t] + ln / 2) / (nhalf[t] + 1)
                        nhalf[t] += 1
                        last3[t] = f
                        track[r] = t
                        matched[i] = True
            # single-view candidates for the established tracks still without a rod
            nl = 0
            left = np.empty(nt, np.int64)
            for i in range(nt):
                if not matched[i] and est[i]:
                    left[nl] = i
                    nl += 1
            if nl > 0 and nsv > 0:
                cost = np.empty((nl, nsv))
                valid = np.zeros((nl, nsv), np.bool_)
                straight = np.zeros((nl, nsv), np.bool_)
                anyvalid = False
                for a in range(nl):
                    i = left[a]
                    for j in range(nsv):
                        r = rows_sv[j]
                        same = _ray_distance(q1[i], origin[r], d1[r]) + _ray_distance(q2[i], origin[r], d2[r])
                        swap = _ray_distance(q1[i], origin[r], d2[r]) + _ray_distance(q2[i], origin[r], d1[r])
                        d = min(same, swap) / 2
                        straight[a, j] = same <= swap
                        if d <= gate[i]:
                            valid[a, j] = True
                            cost[a, j] = d
                            anyvalid = True
                        else:
                            cost[a, j] = BIG
                if anyvalid:
                    li, ci = lsap(cost)
                    for b in range(li.shape[0]):
                        a, j = li[b], ci[b]
                        if not valid[a, j]:
                            continue
                        i = left[a]
                        t = active[i]
                        r = rows_sv[j]
                        if straight[a, j]:
                            _foot(q1[i], origin[r], d1[r], a1)
                            _foot(q2[i], origin[r], d2[r], a2)
                        else:
                            _foot(q1[i], origin[r], d2[r], a1)
                            _foot(q2[i], origin[r], d1[r], a2)
                        _observe(t, f, a1, a2, dt[i], cen, ax, vel, omg, nobs, last)
                        track[r] = t
        # new tracks for the 3D rods nobody took
        for j in range(n3):
            r = rows3[j]
            if track[r] >= 0:
                continue
            t = n_tracks
            n_tracks += 1
            for k in range(3):
                cen[t, k] = (p1[r, k] + p2[r, k]) / 2
                tmp[k] = p2[r, k] - p1[r, k]
            ln = _norm3(tmp[0], tmp[1], tmp[2])
            for k in range(3):
                ax[t, k] = tmp[k] / max(ln, 1e-12)
            half[t] = ln / 2
            nhalf[t] = 1
            nobs[t] = 1
            last[t] = f
            last3[t] = f
            for k in range(3):
                hc[t, 0, k] = cen[t, k]
                hu[t, 0, k] = ax[t, k]
            hf[t, 0] = f
            hn[t] = 1
            track[r] = t
            active[n_active] = t
            n_active += 1
        for b in range(n_born):
            if n_amb == amb.shape[0]:
                bigger = np.empty((2 * amb.shape[0], 3), np.int64)
                bigger[:n_amb] = amb
                amb = bigger
            amb[n_amb, 0] = born_t[b]
            amb[n_amb, 1] = track[born_r[b]]
            amb[n_amb, 2] = f
            n_amb += 1
        r0 = r1
    return track, n_tracks, amb[:n_amb].copy(), used_alt


# --------------------------------------------------------------------------------------------------------
# the repair pass of one colour
# --------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _residual(r0, r1, rk, sgn, frame, p1, p2, is3d, origin, d1, d2, axis_weight):
    """Residual of row rk predicted from 3D rows r0, r1 (r1 the nearer; sgn −1: backward in time), as one
    term of tracker.link._residuals.
    """
    l0 = _norm3(p2[r0, 0] - p1[r0, 0], p2[r0, 1] - p1[r0, 1], p2[r0, 2] - p1[r0, 2])
    l1 = _norm3(p2[r1, 0] - p1[r1, 0], p2[r1, 1] - p1[r1, 1], p2[r1, 2] - p1[r1, 2])
    c0x, c0y, c0z = (p1[r0, 0] + p2[r0, 0]) / 2, (p1[r0, 1] + p2[r0, 1]) / 2, (p1[r0, 2] + p2[r0, 2]) / 2
    c1x, c1y, c1z = (p1[r1, 0] + p2[r1, 0]) / 2, (p1[r1, 1] + p2[r1, 1]) / 2, (p1[r1, 2] + p2[r1, 2]) / 2
    n0 = max(l0, 1e-12)
    n1 = max(l1, 1e-12)
    u0x, u0y, u0z = (p2[r0, 0] - p1[r0, 0]) / n0, (p2[r0, 1] - p1[r0, 1]) / n0, (p2[r0, 2] - p1[r0, 2]) / n0
    u1x, u1y, u1z = (p2[r1, 0] - p1[r1, 0]) / n1, (p2[r1, 1] - p1[r1, 1]) / n1, (p2[r1, 2] - p1[r1, 2]) / n1
    if u0x * u1x + u0y * u1y + u0z * u1z < 0:
        u0x, u0y, u0z = -u0x, -u0y, -u0z
    ratio = float(sgn * frame[rk] - sgn * frame[r1]) / float(sgn * frame[r1] - sgn * frame[r0])
    wx, wy, wz = _rate3(u0x, u0y, u0z, u1x, u1y, u1z, 1.0)
    upx, upy, upz = _rotate3(u1x, u1y, u1z, wx * ratio, wy * ratio, wz * ratio)
    h = l1 / 2
    cpx = c1x + (c1x - c0x) * ratio
    cpy = c1y + (c1y - c0y) * ratio
    cpz = c1z + (c1z - c0z) * ratio
    if is3d[rk]:
        lk = max(_norm3(p2[rk, 0] - p1[rk, 0], p2[rk, 1] - p1[rk, 1], p2[rk, 2] - p1[rk, 2]), 1e-12)
        ukx, uky, ukz = (p2[rk, 0] - p1[rk, 0]) / lk, (p2[rk, 1] - p1[rk, 1]) / lk, (p2[rk, 2] - p1[rk, 2]) / lk
        cr = _norm3(uky * upz - ukz * upy, ukz * upx - ukx * upz, ukx * upy - uky * upx)
        theta = np.arctan2(cr, abs(ukx * upx + uky * upy + ukz * upz))
        dx = (p1[rk, 0] + p2[rk, 0]) / 2 - cpx
        dy = (p1[rk, 1] + p2[rk, 1]) / 2 - cpy
        dz = (p1[rk, 2] + p2[rk, 2]) / 2 - cpz
        return _norm3(dx, dy, dz) + axis_weight * h * theta
    e1x, e1y, e1z = cpx - h * upx, cpy - h * upy, cpz - h * upz
    e2x, e2y, e2z = cpx + h * upx, cpy + h * upy, cpz + h * upz
    same = _ray_distance3(e1x, e1y, e1z, origin[rk], d1[rk]) + _ray_distance3(e2x, e2y, e2z, origin[rk], d2[rk])
    swap = _ray_distance3(e1x, e1y, e1z, origin[rk], d2[rk]) + _ray_distance3(e2x, e2y, e2z, origin[rk], d1[rk])
    return min(same, swap) / 2


@njit(cache=True)
def _walk(rw, lab, use, fr, frame, p1, p2, is3d, origin, d1, d2, lo, hi, sgn, axis_weight, prev1, prev2, base,
          fill):
    """Walk the rows rw (frame order) of the track whose rows have lab True, in direction sgn.

    fill True: record each row's two 3D predecessors (positions in rw) in prev1/prev2 and its residual in
    base (0 where it has no two predecessors or lies outside the evaluated frames) and return their sum.
    fill False: return the sum over the rows whose predecessors differ from the recorded ones of
    (residual now − recorded residual): the change of the track's residuals.
    """
    m = rw.shape[0]
    q0 = -1
    q1 = -1
    total = 0.0
    for kk in range(m):
        q = kk if sgn > 0 else m - 1 - kk
        if not (lab[q] and use[q]):
            continue
        evaluated = fr[q] >= lo if sgn > 0 else fr[q] <= hi
        if evaluated:
            if fill:
                prev1[q] = q1
                prev2[q] = q0
                base[q] = 0.0
                if q0 >= 0:
                    base[q] = _residual(rw[q0], rw[q1], rw[q], sgn, frame, p1, p2, is3d, origin, d1, d2,
                                        axis_weight)
                total += base[q]
            elif q0 < 0:
                total -= base[q]
            elif not (q1 == prev1[q] and q0 == prev2[q]):
                total += _residual(rw[q0], rw[q1], rw[q], sgn, frame, p1, p2, is3d, origin, d1, d2,
                                   axis_weight) - base[q]
        if is3d[rw[q]]:
            q0 = q1
            q1 = q
    return total


@njit(cache=True)
def repair_color(frame, p1, p2, sv, origin, d1, d2, track, enc_a, enc_b, enc_k0, enc_ptr, enc_frames, window, hist,
                 margin, axis_weight):
    """Loop form of ``tracker.link._repair_color_numpy`` over the stretches of ``tracker.link._encounters``
    (stretch q has tracks enc_a[q], enc_b[q], first frame enc_k0[q] and ambiguous frames
    enc_frames[enc_ptr[q]:enc_ptr[q + 1]]).

    Returns
    -------
    track : (N,) int64 (a new array), n_applied : int
    """
    track = track.copy()
    n = frame.shape[0]
    is3d = ~sv
    scored = np.empty(n, np.bool_)
    for r in range(n):
        ok = True
        if sv[r]:
            for k in range(3):
                ok = ok and np.isfinite(origin[r, k]) and np.isfinite(d1[r, k]) and np.isfinite(d2[r, k])
        scored[r] = ok
    n_enc = enc_a.shape[0]
    app_s = np.empty(n_enc, np.int64)
    app_e = np.empty(n_enc, np.int64)
    app_a = np.empty(n_enc, np.int64)
    app_b = np.empty(n_enc, np.int64)
    n_app = 0
    endless = np.iinfo(np.int64).max
    rows = np.empty(n, np.int64)
    for q in range(n_enc):
        A, B = enc_a[q], enc_b[q]
        k0 = enc_k0[q]
        for z in range(n_app):
            if app_s[z] <= k0 < app_e[z]:
                if A == app_a[z]:
                    A = app_b[z]
                elif A == app_b[z]:
                    A = app_a[z]
                if B == app_a[z]:
                    B = app_b[z]
                elif B == app_b[z]:
                    B = app_a[z]
        if A == B:
            continue
        cand = enc_frames[enc_ptr[q]:enc_ptr[q + 1]]
        lo = cand[0] - window
        hi = cand[cand.shape[0] - 1] + window
        m = 0
        for r in range(n):
            if (track[r] == A or track[r] == B) and frame[r] >= lo - hist and frame[r] <= hi + hist:
                rows[m] = r
                m += 1
        rw = rows[:m]
        fr = frame[rw]
        is_a = track[rw] == A
        is_b = ~is_a
        use = scored[rw]
        # residuals of the tracks as linked (forward from lo, backward up to hi) ...
        pf1 = np.full(m, -1, np.int64)
        pf2 = np.full(m, -1, np.int64)
        pb1 = np.full(m, -1, np.int64)
        pb2 = np.full(m, -1, np.int64)
        bf = np.zeros(m)
        bb = np.zeros(m)
        for lab in (is_a, is_b):
            _walk(rw, lab, use, fr, frame, p1, p2, is3d, origin, d1, d2, lo, hi, 1, axis_weight, pf1, pf2, bf, True)
            _walk(rw, lab, use, fr, frame, p1, p2, is3d, origin, d1, d2, lo, hi, -1, axis_weight, pb1, pb2, bb, True)
        # ... and how much each exchange changes them (only rows whose predecessors change contribute)
        best = 0.0
        bs, be = -1, -1
        nc = cand.shape[0]
        mine = np.empty(m, np.bool_)
        other = np.empty(m, np.bool_)
        for i in range(nc):
            s = cand[i]
            for jj in range(i + 1, nc + 1):
                e = cand[jj] if jj < nc else endless
                for q in range(m):
                    mine[q] = is_a[q] != (fr[q] >= s and fr[q] < e)
                    other[q] = not mine[q]
                r = 0.0
                for lab in (mine, other):
                    r += _walk(rw, lab, use, fr, frame, p1, p2, is3d, origin, d1, d2, lo, hi, 1, axis_weight,
                               pf1, pf2, bf, False)
                    r += _walk(rw, lab, use, fr, frame, p1, p2, is3d, origin, d1, d2, lo, hi, -1, axis_weight,
                               pb1, pb2, bb, False)
                if r < best - TIE:
                    best = r
                    bs, be = s, e
        if bs < 0 or -best < margin:
            continue
        for r in range(n):
            if (track[r] == A or track[r] == B) and frame[r] >= bs and frame[r] < be:
                track[r] = B if track[r] == A else A
        app_s[n_app] = bs
        app_e[n_app] = be
        app_a[n_app] = A
        app_b[n_app] = B
        n_app += 1
    return track, n_app


# --------------------------------------------------------------------------------------------------------
# the pairing pass: which of its two endpoint pairings each 3D row of a track keeps
# --------------------------------------------------------------------------------------------------------
@njit(cache=True)
def choose_pairings(frame, p1, p2, alt1, alt2, track, order, axis_weight, penalty):
    """Loop form of ``tracker.link._pairings_numpy``.

    ``order``: the rows with track ≥ 0 and finite p1/p2, sorted by (track, frame). Returns (N,) bool: rows
    that take (alt1, alt2).
    """
    n = frame.shape[0]
    use = np.zeros(n, np.bool_)
    inf = np.inf
    s0 = 0
    m_all = order.shape[0]
    while s0 < m_all:
        s1 = s0
        while s1 < m_all and track[order[s1]] == track[order[s0]]:
            s1 += 1
        m = s1 - s0
        allowed = np.ones((m, 2), np.bool_)
        anyalt = False
        for k in range(m):
            r = order[s0 + k]
            ok = True
            for j in range(3):
                ok = ok and np.isfinite(alt1[r, j]) and np.isfinite(alt2[r, j])
            allowed[k, 1] = ok
            anyalt = anyalt or ok
        if m >= 3 and anyalt:
            # readings 2k (own) and 2k + 1 (other pairing) of the track's k-th row
            q1 = np.empty((2 * m, 3))
            q2 = np.empty((2 * m, 3))
            fr = np.empty(2 * m, np.int64)
            one = np.ones(2 * m, np.bool_)
            dummy = np.zeros((2 * m, 3))
            for k in range(m):
                r = order[s0 + k]
                for j in range(3):
                    q1[2 * k, j] = p1[r, j]
                    q2[2 * k, j] = p2[r, j]
                    q1[2 * k + 1, j] = alt1[r, j] if allowed[k, 1] else p1[r, j]
                    q2[2 * k + 1, j] = alt2[r, j] if allowed[k, 1] else p2[r, j]
                fr[2 * k] = frame[r]
                fr[2 * k + 1] = frame[r]
            pen = penalty
            D = np.full((2, 2), inf)  # D[a, b]: best cost with rows k-1, k in readings a, b
            back = np.zeros((m, 2, 2), np.int64)
            for a in range(2):
                for b in range(2):
                    if allowed[0, a] and allowed[1, b]:
                        D[a, b] = pen * (a + b)
            for k in range(2, m):
                E = np.full((2, 2), inf)
                for b in range(2):
                    for c in range(2):
                        if not (allowed[k - 1, b] and allowed[k, c]):
                            continue
                        for a in range(2):
                            if D[a, b] == inf:
                                continue
                            v = D[a, b] + _residual(2 * (k - 2) + a, 2 * (k - 1) + b, 2 * k + c, 1, fr, q1, q2, one,
                                                    dummy, dummy, dummy, axis_weight) + pen * c
                            if v < E[b, c]:
                                E[b, c] = v
                                back[k, b, c] = a
                D = E
            best = inf
            lb, lc = 0, 0
            for b in range(2):
                for c in range(2):
                    if D[b, c] < best:
                        best = D[b, c]
                        lb, lc = b, c
            lab = np.zeros(m, np.int64)
            lab[m - 1] = lc
            lab[m - 2] = lb
            for k in range(m - 1, 1, -1):
                lab[k - 2] = back[k, lab[k - 1], lab[k]]
            for k in range(m):
                if lab[k] == 1:
                    use[order[s0 + k]] = True
        s0 = s1
    return use
