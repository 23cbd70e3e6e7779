"""Pure numpy (and scipy.ndimage) versions of the kernels in `detect._color_kernels`, step for step, for the
tests that hold the two against each other. Slow: not for production use.

Sums that decide a pixel's membership are taken left to right (``np.cumsum``) as the kernels take them.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import ndimage

#: How far past a rod's silhouette end (beyond half its width, px) an end is checked to be free.
TOUT_PX = 5.0
#: `_color_kernels.FAR_OWN`.
FAR_OWN = 3
#: `_color_kernels.WIDTH_PROFILES`, `_color_kernels.WIDTH_STEP`, `_color_kernels.CHROMA_MIN`.
WIDTH_PROFILES = 9
WIDTH_STEP = 1.0
#: `_color_kernels.FINE_STEPS`, `_color_kernels.COARSE_POINTS`.
FINE_STEPS = 7
COARSE_POINTS = 300
CHROMA_MIN = 0.02

def _seqsum(a: np.ndarray) -> float:
    """Left-to-right sum (the kernels' order)."""
    return float(np.cumsum(a)[-1]) if len(a) else 0.0


# --------------------------------------------------------------------------------------------------------
# classification and components
# --------------------------------------------------------------------------------------------------------
def wall_colour(image: np.ndarray, lut: np.ndarray, chan: np.ndarray, bits: int, step: int):
    """`_color_kernels.wall_colour` (the former numpy body of `detect.color.estimate_wall`): (B, G, R)
    float64 or None below 50 background grid pixels.
    """
    grid = np.ascontiguousarray(image[step // 2::step, step // 2::step]).reshape(-1, 3)
    idx = (chan[0][grid[:, 0]] << (2 * bits)) | (chan[1][grid[:, 1]] << bits) | chan[2][grid[:, 2]]
    bg = grid[lut[idx] == 0].astype(np.float64)
    if len(bg) < 50:
        return None
    grey = bg.sum(axis=1)
    bright = bg[grey >= np.median(grey)]
    return np.median(bright, axis=0)


def classify(image: np.ndarray, lut: np.ndarray, chan: np.ndarray, bits: int) -> np.ndarray:
    """`_color_kernels.classify`: (H, W) uint8 labels."""
    b = chan[0][image[..., 0]]
    g = chan[1][image[..., 1]]
    r = chan[2][image[..., 2]]
    return lut[(b << (2 * bits)) | (g << bits) | r]


def bright_background(image: np.ndarray, labels: np.ndarray, bright_min: float) -> np.ndarray:
    """Background brighter than the wall (white objects and glare; what `_color_kernels.join_pieces_bright`
    reads at a gap's pixels): (H, W) uint8, 255 where labels is 0 and the sum of B, G and R exceeds
    `bright_min`.
    """
    bright = image.astype(np.int32).sum(axis=2) > bright_min
    return np.where((labels == 0) & bright, 255, 0).astype(np.uint8)


def label_components(labels: np.ndarray, active: np.ndarray, min_area: int):
    """`_color_kernels.label_runs` (its first four outputs) with scipy.ndimage.label: the 8-connected
    components of the active classes numbered by their first pixel in raster order, pixels in raster order.
    """
    lab, n = ndimage.label(active[labels], structure=np.ones((3, 3), bool))
    comps = [np.flatnonzero(lab == k) for k in range(1, n + 1)]
    comps = [c for c in comps if len(c) >= min_area]
    comps.sort(key=lambda c: c[0])
    w = labels.shape[1]
    flat = labels.ravel()
    comp_label = np.array([flat[c[-1]] for c in comps], np.uint8)
    start = np.r_[0, np.cumsum([len(c) for c in comps])].astype(np.int64)
    allpix = np.concatenate(comps) if comps else np.zeros(0, np.int64)
    return comp_label, start, (allpix % w).astype(np.int32), (allpix // w).astype(np.int32)


def ridge_values(dt: np.ndarray, floor: float) -> np.ndarray:
    """As `_color_kernels.ridge_values`: a 3 × 3 maximum filter (outside the image counts as -inf)."""
    top = ndimage.maximum_filter(dt, size=3, mode="constant", cval=-np.inf)
    return dt[(dt >= top) & (dt >= floor)].astype(np.float32)


def gather_components(ids: np.ndarray, n: int, labels: np.ndarray, min_area: int):
    """The components of a label image `ids` (0 = none; OpenCV's ``connectedComponents``, any numbering)
    numbered by their first pixel in raster order, with their `ids` number and box: comp_label, start, xs, ys
    as `_color_kernels.label_runs`, comp_id, boxes (x0, y0, x1, y1 inclusive).
    """
    flat = ids.ravel()
    fg = np.flatnonzero(flat)
    comps = [fg[flat[fg] == i] for i in np.unique(flat[fg])]
    comps = sorted((c for c in comps if len(c) >= min_area), key=lambda c: c[0])
    w = ids.shape[1]
    comp_label = np.array([labels.ravel()[c[-1]] for c in comps], np.uint8)
    start = np.r_[0, np.cumsum([len(c) for c in comps])].astype(np.int64)
    allpix = np.concatenate(comps) if comps else np.zeros(0, np.int64)
    comp_id = np.array([flat[c[0]] for c in comps], np.int32)
    boxes = np.array([(np.min(c % w), c[0] // w, np.max(c % w), c[-1] // w) for c in comps], np.int32).reshape(-1, 4)
    return comp_label, start, (allpix % w).astype(np.int32), (allpix // w).astype(np.int32), comp_id, boxes


def chamfer_distance(mask: np.ndarray) -> np.ndarray:
    """`_color_kernels.chamfer_distance`: the 5 × 5 chamfer distance to the nearest zero pixel as the minimum
    over all zero pixels of the cheapest combination of steps (1, 1.4, 2.1969; float32), found by a
    Dijkstra-free relaxation until nothing changes (slow; small masks only). Outside the image is not zero.
    """
    a, b, c = (np.float32(v) for v in (1.0, 1.4, 2.1969))
    steps = [(0, 1, a), (1, 0, a), (1, 1, b), (1, -1, b), (1, 2, c), (2, 1, c), (1, -2, c), (2, -1, c)]
    h, w = mask.shape
    big = np.float32(1e30)
    d = np.where(mask == 0, np.float32(0), big).astype(np.float32)
    while True:
        old = d.copy()
        for dy, dx, cost in steps:
            for sy, sx in ((dy, dx), (-dy, -dx)):
                src = np.full((h, w), big, np.float32)
                ys = slice(max(sy, 0), h + min(sy, 0))
                yd = slice(max(-sy, 0), h + min(-sy, 0))
                xs_ = slice(max(sx, 0), w + min(sx, 0))
                xd = slice(max(-sx, 0), w + min(-sx, 0))
                src[yd, xd] = d[ys, xs_]
                d = np.minimum(d, (src + cost).astype(np.float32))
        if np.array_equal(d, old):
            return d


def class_ridge(labels: np.ndarray, ids: np.ndarray, start, xs, ys, comp_id, lbl: int, floor: float,
                dt: np.ndarray):
    """`_color_kernels.class_ridges` for one class, from `dt`, the distance transform of the whole mask
    ``labels == lbl`` (the boxes' shortcut is what the kernel adds): the sorted ridge values of the listed
    components, and their pixels of the class.
    """
    top = ndimage.maximum_filter(dt, size=3, mode="constant", cval=-np.inf)
    ridge = (dt >= top) & (dt >= floor) & np.isin(ids, comp_id)
    count = 0
    for c in range(len(start) - 1):
        count += int(np.sum(labels[ys[start[c]:start[c + 1]], xs[start[c]:start[c + 1]]] == lbl))
    return np.sort(dt[ridge].astype(np.float32)), count


def _pca(x: np.ndarray, y: np.ndarray, sel: np.ndarray):
    n = int(np.sum(sel))
    if n == 0:
        return 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0
    xs, ys = x[sel], y[sel]
    cx = _seqsum(xs) / n
    cy = _seqsum(ys) / n
    dx, dy = xs - cx, ys - cy
    sxx = _seqsum(dx * dx) / n
    sxy = _seqsum(dx * dy) / n
    syy = _seqsum(dy * dy) / n
    tr = sxx + syy
    det = sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
    l1 = tr / 2.0 + disc
    l2 = max(tr / 2.0 - disc, 0.0)
    ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return cx, cy, math.cos(ang), math.sin(ang), l1, l2, n


def trim_junctions(rows: np.ndarray, labels: np.ndarray, width_of_label: np.ndarray) -> np.ndarray:
    """`_color_kernels.trim_junctions`: returns the rows with the ends moved (a copy)."""
    rows = rows.copy()
    m = len(rows)
    for i in range(m):
        if rows[i, 10] < 0.5:
            continue
        for j in range(i + 1, m):
            if rows[j, 9] != rows[i, 9] or rows[j, 8] != rows[i, 8]:
                continue
            lbl = int(rows[i, 8])
            w = max(float(width_of_label[lbl]), 2.0)
            ui, uj = rows[i, 2:4], rows[j, 2:4]
            sin = ui[0] * uj[1] - ui[1] * uj[0]
            if abs(sin) < math.sin(math.radians(8.0)):
                continue
            d = rows[j, 0:2] - rows[i, 0:2]
            s_at = ((d[0] * uj[1] - d[1] * uj[0]) / sin, (d[0] * ui[1] - d[1] * ui[0]) / sin)
            reach = (w + 2.0) / abs(sin) + 1.0
            near = []
            for k, sp in zip((i, j), s_at, strict=True):
                t0, t1 = rows[k, 4], rows[k, 5]
                near.append(5 if abs(t1 - sp) <= abs(sp - t0) else 4)
            if any(abs(rows[k, e] - sp) > min(reach, 0.25 * (rows[k, 5] - rows[k, 4]), 3.0 * w)
                   for k, e, sp in zip((i, j), near, s_at, strict=True)):
                continue
            p = rows[i, 0:2] + s_at[0] * ui
            new = []
            for q, (k, o) in enumerate(((i, j), (j, i))):
                sp, e = s_at[q], near[q]
                u = rows[k, 2:4]
                sg = 1.0 if e == 5 else -1.0
                past = sg * (rows[k, e] - sp)
                val = rows[k, e]
                if past >= max(2.0, 0.5 * w / abs(sin) + 1.0):
                    so = 1.0 if near[1 - q] == 5 else -1.0
                    arm = -so * rows[o, 2:4]
                    nrm = np.array([-u[1], u[0]])
                    if nrm @ arm > 0:
                        nrm = -nrm
                    st = np.arange(1.0, past - 0.5, 1.0)
                    pts = p + (w / 2.0 - 1.0) * nrm + st[:, None] * sg * u
                    dist = np.abs(-(pts[:, 0] - rows[o, 0]) * rows[o, 3] + (pts[:, 1] - rows[o, 1]) * rows[o, 2])
                    far = pts[dist > w / 2.0 + 1.0]
                    hit = int(np.sum(_label_at(labels, far[:, 0], far[:, 1]) != 0))
                    if hit <= 0.3 * len(far):
                        val = sp
                elif past <= -1.0:
                    st = np.arange(0.5, -past, 1.0)
                    pts = rows[k, 0:2] + rows[k, e] * u + st[:, None] * sg * u
                    share = np.mean(_label_at(labels, pts[:, 0], pts[:, 1]) == lbl) if len(st) else 0.0
                    if share >= 0.8:
                        val = sp
                new.append(val)
            rows[i, near[0]] = new[0]
            rows[j, near[1]] = new[1]
    return rows


def component_shapes_axes(start: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                          labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_color_kernels.component_shapes_axes`: shapes (K, 5) and axes (K, 7)."""
    out = np.empty((len(start) - 1, 5))
    axes = np.empty((len(start) - 1, 7))
    for c in range(len(start) - 1):
        x = xs[start[c]:start[c + 1]].astype(np.float64)
        y = ys[start[c]:start[c + 1]].astype(np.float64)
        cx, cy, ux, uy, _, vperp, n = _pca(x, y, np.ones(len(x), bool))
        t = (x - cx) * ux + (y - cy) * uy
        counts = np.bincount(labels[ys[start[c]:start[c + 1]], xs[start[c]:start[c + 1]]], minlength=256)
        dom = int(np.argmax(counts))
        out[c] = (n, t.max() - t.min() + 1.0, math.sqrt(12.0 * vperp), dom, counts[dom] / max(n, 1))
        axes[c] = (cx, cy, ux, uy, vperp, t.min(), t.max())
    return out, axes


# --------------------------------------------------------------------------------------------------------
# rods of one component
# --------------------------------------------------------------------------------------------------------
def _label_at(labels: np.ndarray, x, y):
    """Label of the pixel nearest each (x, y); 255 outside the image (vectorised)."""
    xi = np.floor(np.asarray(x, dtype=np.float64) + 0.5).astype(np.int64)
    yi = np.floor(np.asarray(y, dtype=np.float64) + 0.5).astype(np.int64)
    inside = (xi >= 0) & (yi >= 0) & (yi < labels.shape[0]) & (xi < labels.shape[1])
    out = np.full(xi.shape, 255, np.int64)
    out[inside] = labels[yi[inside], xi[inside]]
    return out


def _scan(x, y, cls, idx, cidx, bands, angles, x0, y0, rmax, nbins):
    """Best (score, angle, offset, slot) as `_color_kernels._scan`: the first maximum in the order angle,
    class slot, bin.
    """
    nslot = len(bands)
    off = 4 + int(math.ceil(bands.max()))
    flank = 2
    nx = -np.sin(angles)[:, None]
    ny = np.cos(angles)[:, None]
    r = (x[idx][None] - x0) * nx + (y[idx][None] - y0) * ny + rmax
    bins = r.astype(np.int64) + off
    hist = np.zeros((len(angles), nslot, nbins))
    ai = np.repeat(np.arange(len(angles)), len(idx))
    np.add.at(hist, (ai, np.tile(cidx[cls[idx]], len(angles)), bins.ravel()), 1.0)
    cum = np.concatenate([np.zeros((len(angles), nslot, 1)), np.cumsum(hist, axis=2)], axis=2)
    score = np.full((len(angles), nslot, nbins), -np.inf)
    for c in range(nslot):
        nb = int(math.ceil(bands[c]))
        j = np.arange(flank, nbins - nb - flank + 1)
        if len(j) == 0:
            continue
        inside = cum[:, c, j + nb] - cum[:, c, j]
        side = (cum[:, c, j] - cum[:, c, j - flank]) + (cum[:, c, j + nb + flank] - cum[:, c, j + nb])
        score[:, c, j] = inside - 1.0 * side
    k = int(np.argmax(score))
    ia, c, j = np.unravel_index(k, score.shape)
    if not np.isfinite(score[ia, c, j]):
        return -1e18, 0.0, 0.0, -1
    nb = int(math.ceil(bands[c]))
    return float(score[ia, c, j]), float(angles[ia]), (j - off) + nb / 2.0 - rmax, int(c)


def _best_line(x, y, cls, sel, cidx, bands):
    idx = np.flatnonzero(sel)
    x0 = 0.5 * (x[idx].min() + x[idx].max())
    y0 = 0.5 * (y[idx].min() + y[idx].max())
    rmax = math.hypot(x[idx].max() - x[idx].min(), y[idx].max() - y[idx].min()) / 2.0 + 2.0
    nb = int(math.ceil(bands.max()))
    nbins = int(2 * rmax) + 1 + 2 * nb + 10
    step = max(1, (len(idx) + COARSE_POINTS - 1) // COARSE_POINTS)
    coarse = np.arange(36) * (math.pi / 36)
    s, a, r, c = _scan(x, y, cls, idx[::step], cidx, bands, coarse, x0, y0, rmax, nbins)
    if c < 0:
        return s, 0.0, 0.0, c
    nx, ny = -math.sin(a), math.cos(a)
    reach = bands.max() / 2.0 + math.sin(FINE_STEPS * math.pi / 360) * rmax + 1.5
    near = idx[np.abs((x[idx] - x0) * nx + (y[idx] - y0) * ny - r) <= reach]
    fine = a + (np.arange(2 * FINE_STEPS + 1) - FINE_STEPS) * (math.pi / 360)
    s, a, r, c = _scan(x, y, cls, near, cidx, bands, fine, x0, y0, rmax, nbins)
    nx, ny = -math.sin(a), math.cos(a)
    return s, a, r + x0 * nx + y0 * ny, c


def _side_by_side(x, y, cls, cand, lbl, w, a, rho):
    """`_color_kernels._side_by_side`: returns (angle, offset, found)."""
    nx, ny, ux, uy = -math.sin(a), math.cos(a), math.cos(a), math.sin(a)
    r = x * nx + y * ny - rho
    sel = cand & (cls == lbl) & (np.abs(r) <= 1.5 * w)
    if not np.any(sel):
        return a, rho, False
    t = x[sel] * ux + y[sel] * uy
    r = r[sel]
    tmin = t.min()
    if t.max() - tmin < 3.0 * w:
        return a, rho, False
    nb = int(t.max() - tmin) + 1
    b = np.minimum((t - tmin).astype(np.int64), nb - 1)
    lo = np.full(nb, 1e18)
    hi = np.full(nb, -1e18)
    np.minimum.at(lo, b, r)
    np.maximum.at(hi, b, r)
    cnt = np.bincount(b, minlength=nb).astype(float)
    span = hi - lo + 1.0
    dbl = np.flatnonzero((cnt >= 1.6 * w) & (span >= 1.7 * w) & (span <= 2.5 * w))
    if len(dbl) < 3.0 * w:
        return a, rho, False
    tb = dbl.astype(float)
    tm, lm, hm = _seqsum(tb) / len(dbl), _seqsum(lo[dbl]) / len(dbl), _seqsum(hi[dbl]) / len(dbl)
    s = _seqsum((tb - tm) * (lo[dbl] - lm) + (tb - tm) * (hi[dbl] - hm)) / (2.0 * _seqsum((tb - tm) ** 2))
    e1 = lo[dbl] - lm - s * (tb - tm)
    e2 = hi[dbl] - hm - s * (tb - tm)
    if _seqsum(e1 * e1 + e2 * e2) / (2 * len(dbl)) > 1.0:
        return a, rho, False
    t0 = tmin + tm + 0.5
    r0 = lm - 0.5 + w / 2.0
    px = t0 * ux + (rho + r0) * nx
    py = t0 * uy + (rho + r0) * ny
    a2 = a + math.atan(s)
    return a2, px * -math.sin(a2) + py * math.cos(a2), True


def _trim_tails(tt, w):
    """`_color_kernels._trim_tails` on the sorted positions `tt` of a run: the mask of pixels kept."""
    nb = int(tt[-1] - tt[0]) + 1
    cnt = np.bincount(np.minimum((tt - tt[0]).astype(np.int64), nb - 1), minlength=nb)
    solid = np.flatnonzero(cnt >= 0.5 * w)
    if len(solid) == 0:
        return np.ones(len(tt), bool)
    first, last = solid[0], solid[-1]
    lo_cut = tt[0] + first if first >= 3 else -1e18
    hi_cut = tt[0] + last + 1 if nb - 1 - last >= 3 else 1e18
    return (tt >= lo_cut) & (tt < hi_cut)


def fit_component(x, y, cls, labels, width_of_label, max_width_of_label, max_len, min_area, min_len, max_seg,
                  max_extent, max_gap):
    """`_color_kernels.fit_component`: returns (rows (k, 9), decomposed flag)."""
    n = len(x)
    rows: list[list[float]] = []
    counts = np.bincount(cls, minlength=256)
    dom = 1 + int(np.argmax(counts[1:]))
    if int(np.sum(counts[width_of_label > 0])) < min_area:
        return np.zeros((0, 9)), 0
    cx, cy, ux, uy, _, vperp, _ = _pca(x, y, np.ones(n, bool))
    t = (x - cx) * ux + (y - cy) * uy
    tmin, tmax = t.min(), t.max()
    length = tmax - tmin + 1.0
    if length > max_extent:
        return np.zeros((0, 9)), 0
    wdom = width_of_label[dom]
    if counts[dom] >= 0.7 * n and wdom > 0:
        wrms = math.sqrt(12.0 * vperp)
        r = -(x - cx) * uy + (y - cy) * ux

        def one_band(width):
            return np.sum(np.abs(r) <= max(width / 2.0 + 1.0, 2.0)) >= 0.97 * n

        def solid():
            nb = int(r.max() - r.min()) + 1
            if nb < 3:
                return True
            hist = np.bincount(np.minimum((r - r.min()).astype(np.int64), nb - 1), minlength=nb).astype(float)
            return not np.any(hist[1:-1] < 0.5 * np.median(hist[1:-1]))

        one = one_band(wdom) and wrms <= 1.35 * wdom
        if not one and wrms <= max_width_of_label[dom]:
            one = one_band(wrms) and solid()
        if one and (max_len <= 0.0 or length <= 1.12 * max_len):
            if counts[dom] < min_area or length < min_len:
                return np.zeros((0, 9)), 0
            return np.array([[cx, cy, ux, uy, tmin - 0.5, tmax + 0.5, counts[dom], wrms, dom]]), 0
    present = np.flatnonzero((width_of_label > 0) & (counts > 0))
    present = present[present >= 1]
    cidx = np.zeros(256, np.int64)
    cidx[present] = np.arange(len(present))
    bands = np.maximum(width_of_label[present], 2.0)
    avail = np.ones(n, bool)
    tracked = width_of_label[cls] > 0
    for _ in range(2 * max_seg + 2):
        if len(rows) >= max_seg:
            break
        cand = avail & tracked
        if cand.sum() < min_area:
            break
        score, a, rho, slot = _best_line(x, y, cls, cand, cidx, bands)
        if slot < 0 or score < min_area:
            break
        lbl = int(present[slot])
        w = float(bands[slot])
        beside = False
        if max_width_of_label[lbl] <= 0.0:
            a, rho, beside = _side_by_side(x, y, cls, cand, lbl, w, a, rho)
        nx, ny = -math.sin(a), math.cos(a)
        own = cand & (cls == lbl) & (np.abs(x * nx + y * ny - rho) <= w / 2.0 + 0.5)
        cx, cy, ux, uy, _, vperp, cnt = _pca(x, y, own)
        if cnt < 2:
            break
        dx, dy = x - cx, y - cy
        t = dx * ux + dy * uy
        r = -dx * uy + dy * ux
        own = cand & (cls == lbl) & (np.abs(r) <= w / 2.0 + 0.5)
        if not np.any(own):
            break
        lo, hi = t[own].min(), t[own].max()
        nbin = int(hi - lo) + 2
        tq = lo + np.arange(nbin)
        occ = _label_at(labels, cx + tq * ux, cy + tq * uy) != 0
        idx = np.flatnonzero(own)
        order = idx[np.argsort(t[idx], kind="mergesort")]
        tt = t[order]
        brk = np.zeros(len(order) - 1, bool)
        for k in range(len(order) - 1):
            g = tt[k + 1] - tt[k]
            if g > 2.0:
                if g > max_gap:
                    brk[k] = True
                else:
                    ia = int(tt[k] - lo + 0.5)
                    ib = int(tt[k + 1] - lo + 0.5)
                    brk[k] = np.sum(occ[ia + 1:ib]) < 0.8 * (ib - ia - 1)
        starts = np.r_[0, np.flatnonzero(brk) + 1]
        ends = np.r_[np.flatnonzero(brk) + 1, len(order)]
        best = int(np.argmax(ends - starts))  # the first longest run
        own = np.zeros(n, bool)
        run = order[starts[best]:ends[best]]
        if beside:
            run = run[_trim_tails(t[run], w)]
        own[run] = True
        cx, cy, ux, uy, _, vperp, cnt = _pca(x, y, own)
        if cnt < 2:
            break
        dx, dy = x - cx, y - cy
        t = dx * ux + dy * uy
        tmin, tmax = t[own].min(), t[own].max()
        wrms = math.sqrt(12.0 * vperp)
        hw = max(w, wrms) / 2.0 + 1.5
        use = avail & (own | ((np.abs(-dx * uy + dy * ux) <= hw) & (t >= tmin - 1.0) & (t <= tmax + 1.0)))
        if not np.any(use):
            break
        avail &= ~use
        length = tmax - tmin + 1.0
        if cnt < min_area or length < min_len or wrms < 0.4 * w:
            continue
        rows.append([cx, cy, ux, uy, tmin - 0.5, tmax + 0.5, cnt, wrms, lbl])
    return np.array(rows, dtype=np.float64).reshape(-1, 9), 1


# --------------------------------------------------------------------------------------------------------
# sub-pixel refinement
# --------------------------------------------------------------------------------------------------------
def _sample(image: np.ndarray, x: float, y: float):
    h, w = image.shape[:2]
    if not (x >= 0.0 and y >= 0.0 and x <= w - 1.0 and y <= h - 1.0):
        return None
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    im = image.astype(np.float64)
    return ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x0 + 1]
            + (1 - fx) * fy * im[y0 + 1, x0] + fx * fy * im[y0 + 1, x0 + 1])


def _fraction(c, bg, d, dd):
    f = ((c[0] - bg[0]) * d[0] + (c[1] - bg[1]) * d[1] + (c[2] - bg[2]) * d[2]) / dd
    return min(max(float(f), 0.0), 1.0)


def _coverage(c, bg, rodc, d, dd):
    """`_color_kernels._coverage`: the rod's share of a pixel by chromaticity."""
    sc, sb, sr = float(c[0] + c[1] + c[2]), float(bg[0] + bg[1] + bg[2]), float(rodc[0] + rodc[1] + rodc[2])
    if sc < 1.0 or sb < 1.0 or sr < 1.0:
        return _fraction(c, bg, d, dd)
    e = rodc / sr - bg / sb
    dn = float(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if dn < CHROMA_MIN * CHROMA_MIN:
        return _fraction(c, bg, d, dd)
    g = c / sc - bg / sb
    a1 = min(max(float(g[0] * e[0] + g[1] * e[1] + g[2] * e[2]) / dn, 0.0), 1.0)
    a = 1.0 - (1.0 - a1) * sc / sb
    return min(max(a, 0.0), 1.0, 1.5 * a1)


def _axis_labels(labels, x1, y1, ux, uy, length):
    """A rod axis sampled once a pixel: (the count, the distances t from (x1, y1), the pixel classes there)."""
    nsamp = int(length) + 1
    t = (np.arange(nsamp) + 0.5) * length / nsamp
    return nsamp, t, _label_at(labels, x1 + t * ux, y1 + t * uy)


def _axis_colour(image, x1, y1, ux, uy, length, t, v, k):
    """The rod's own colour: the mean of its axis samples on its class k between 15 and 85 % of the length
    (summed in order, as the kernel does), None with fewer than two.
    """
    cols = [_sample(image, x1 + tj * ux, y1 + tj * uy) for tj, vj in zip(t, v, strict=True)
            if vj == k and 0.15 * length < tj < 0.85 * length]
    cols = [c for c in cols if c is not None]
    if len(cols) < 2:
        return None
    return np.cumsum(np.array(cols), axis=0)[-1] / len(cols)


def refine_rods(image, labels, rods, lab, wall, resid) -> np.ndarray:
    """`_color_kernels.refine_rods`: (M, 8) x1, y1, x2, y2, width, coverage, occluded, refined flags."""
    out = np.zeros((len(rods), 8))
    for i in range(len(rods)):
        x1, y1, x2, y2, w0 = (float(v) for v in rods[i])
        w = max(w0, 2.0)
        k = int(lab[i])
        length = math.hypot(x2 - x1, y2 - y1)
        out[i, :5] = (x1, y1, x2, y2, w0)
        if length < 2.0:
            continue
        ux, uy = (x2 - x1) / length, (y2 - y1) / length
        nx, ny = -uy, ux
        nsamp, t, v = _axis_labels(labels, x1, y1, ux, uy, length)
        out[i, 5] = np.sum(v == k) / nsamp
        out[i, 6] = np.sum((v != k) & (v != 0) & (v != 255)) / nsamp
        rodc = _axis_colour(image, x1, y1, ux, uy, length, t, v, k)
        if rodc is None:
            continue
        half = w / 2.0 + 4.0
        ns = int(2 * half / 0.5) + 1
        wid = []
        for p in range(9):
            tp = length * (0.15 + 0.7 * p / 8)
            px, py = x1 + tp * ux, y1 + tp * uy
            if _label_at(labels, px, py) != k:
                continue
            bgs = []
            ok = True
            for side in (-1.0, 1.0):
                for extra in (0.0, 0.5, 1.0):
                    s = side * (half - extra)
                    qx, qy = px + s * nx, py + s * ny
                    c = _sample(image, qx, qy)
                    if _label_at(labels, qx, qy) != 0 or c is None:
                        ok = False
                        break
                    bgs.append(c)
                if not ok:
                    break
            if not ok:
                continue
            bg = np.cumsum(np.array(bgs), axis=0)[-1] / len(bgs)
            d = rodc - bg
            dd = float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dd < 100.0:
                continue
            fs = []
            for j in range(ns):
                s = -half + 0.5 * j
                c = _sample(image, px + s * nx, py + s * ny)
                if c is None:
                    ok = False
                    break
                fs.append(_fraction(c, bg, d, dd) * 0.5)
            area = _seqsum(np.array(fs)) if ok else 0.0
            if not ok or area < 1.0:
                continue
            wid.append(area)
        if wid:
            out[i, 4] = float(np.median(wid))
            w = max(out[i, 4], 2.0)
        tin = min(0.4 * length, max(w, 4.0))
        tout = 0.5 * w + TOUT_PX
        nt = int((tin + tout) / 0.5) + 1
        for end in range(2):
            if end == 0:
                ex, ey, vx, vy = x1, y1, -ux, -uy
            else:
                ex, ey, vx, vy = x2, y2, ux, uy
            pts = [(ex + tout * vx, ey + tout * vy),
                   (ex + 0.5 * vx - (0.5 * w + 3.0) * nx, ey + 0.5 * vy - (0.5 * w + 3.0) * ny),
                   (ex + 0.5 * vx + (0.5 * w + 3.0) * nx, ey + 0.5 * vy + (0.5 * w + 3.0) * ny)]
            bgs = []
            for qx, qy in pts:
                c = _sample(image, qx, qy)
                if _label_at(labels, qx, qy) == 0 and c is not None:
                    bgs.append(c)
            bg = np.asarray(wall, dtype=np.float64) if not bgs else np.cumsum(np.array(bgs), axis=0)[-1] / len(bgs)
            d = rodc - bg
            dd = float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dd < 100.0:
                continue
            free = True
            tt = 0.5
            while tt <= tout - 1.0:
                c = _sample(image, ex + tt * vx, ey + tt * vy)
                if c is None:
                    free = False
                    break
                f = _fraction(c, bg, d, dd)
                e = c - bg - f * d
                if float(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) > resid * resid or (f > 0.9 and tt > 0.5 * w + 1.5):
                    free = False
                    break
                tt += 1.0
            if not free:
                continue
            acc = []
            ok = True
            for j in range(nt):
                tj = -tin + 0.5 * j
                fsum = 0.0
                for latf in (-0.125, 0.0, 0.125):
                    c = _sample(image, ex + tj * vx + latf * w * nx, ey + tj * vy + latf * w * ny)
                    if c is None:
                        ok = False
                        break
                    fsum += _fraction(c, bg, d, dd)
                if not ok:
                    break
                acc.append(fsum / 3.0 * 0.5)
            if not ok:
                continue
            f = 2.0 * np.array(acc)
            tj = -tin + 0.5 * np.arange(len(f))
            down = np.nonzero((f[:-1] >= 0.5) & (f[1:] < 0.5))[0]
            if len(down):
                j = down[0]
                shift = tj[j] + 0.5 * (f[j] - 0.5) / (f[j] - f[j + 1])
            else:
                shift = _seqsum(np.array(acc)) - tin - 0.25
            if abs(shift) > w + 2.0:
                continue
            if end == 0:
                x1, y1 = ex + shift * vx, ey + shift * vy
                out[i, 7] += 2.0
            else:
                x2, y2 = ex + shift * vx, ey + shift * vy
                out[i, 7] += 4.0
        out[i, :4] = (x1, y1, x2, y2)
    return out


def profile_widths(image, labels, rods, lab) -> np.ndarray:
    """`_color_kernels.profile_widths`: (M,) apparent widths, px."""
    out = np.zeros(len(rods))
    for i in range(len(rods)):
        x1, y1, x2, y2, w0 = (float(v) for v in rods[i])
        w = max(w0, 2.0)
        k = int(lab[i])
        out[i] = w0
        length = math.hypot(x2 - x1, y2 - y1)
        if length < 2.0:
            continue
        ux, uy = (x2 - x1) / length, (y2 - y1) / length
        nx, ny = -uy, ux
        nsamp, t, v = _axis_labels(labels, x1, y1, ux, uy, length)
        rodc = _axis_colour(image, x1, y1, ux, uy, length, t, v, k)
        if rodc is None:
            continue
        half = 0.75 * w + 5.0
        # samples every WIDTH_STEP px, the middle one on the axis (a one-sided profile doubles the half from it)
        mid = int(half / WIDTH_STEP)
        ns = 2 * mid + 1
        wid = []
        for p in range(WIDTH_PROFILES):
            tp = length * (0.15 + 0.7 * p / (WIDTH_PROFILES - 1))
            px, py = x1 + tp * ux, y1 + tp * uy
            if _label_at(labels, px, py) != k:
                continue
            free = {}
            inside = True
            for side in (-1.0, 1.0):
                free[side] = True
                for extra in (0.0, 0.5, 1.0):
                    s = side * (half - extra)
                    qx, qy = px + s * nx, py + s * ny
                    if _sample(image, qx, qy) is None:
                        inside = False
                    elif _label_at(labels, qx, qy) != 0:
                        free[side] = False
                if not inside:
                    break
            if not inside or not (free[-1.0] or free[1.0]):
                continue
            bgs = [_sample(image, px + side * (half - extra) * nx, py + side * (half - extra) * ny)
                   for side in (-1.0, 1.0) if free[side] for extra in (0.0, 0.5, 1.0)]
            bg = np.cumsum(np.array(bgs), axis=0)[-1] / len(bgs)
            d = rodc - bg
            dd = float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dd < 100.0:
                continue
            both = free[-1.0] and free[1.0]
            fs = []
            for j in range(ns):
                if (j < mid and not free[-1.0]) or (j > mid and not free[1.0]):
                    continue
                s = WIDTH_STEP * (j - mid)
                c = _sample(image, px + s * nx, py + s * ny)
                if c is None:
                    inside = False
                    break
                fs.append(_coverage(c, bg, rodc, d, dd) * (0.5 * WIDTH_STEP if j == mid and not both else WIDTH_STEP))
            if not inside:
                continue
            area = _seqsum(np.array(fs)) * (1.0 if both else 2.0)
            if area < 1.0:
                continue
            wid.append(area)
        if wid:
            out[i] = float(np.median(wid))
    return out



def cut_long(p1, p2, lab, npix, wrms, max_length):
    """`detect.color._cut_long` as it was, piece by piece (np.linspace per long piece)."""
    length = np.linalg.norm(p2 - p1, axis=1)
    max_length = np.broadcast_to(np.asarray(max_length, dtype=np.float64), length.shape)
    long_ = length > 1.12 * max_length
    if not np.any(long_):
        return p1, p2, lab, npix, wrms
    parts = [(p1[~long_], p2[~long_], lab[~long_], npix[~long_], wrms[~long_])]
    for i in np.nonzero(long_)[0]:
        k = int(math.ceil(length[i] / (1.12 * max_length[i])))
        ts = np.linspace(0.0, 1.0, k + 1)
        a = p1[i] + ts[:-1, None] * (p2[i] - p1[i])
        b = p1[i] + ts[1:, None] * (p2[i] - p1[i])
        parts.append((a, b, np.full(k, lab[i]), np.full(k, npix[i] / k), np.full(k, wrms[i])))
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(5))


# --------------------------------------------------------------------------------------------------------
# joining
# --------------------------------------------------------------------------------------------------------
def _pair(p1, p2, a, b, wexp, amin, max_len, max_gap):
    """Joint line and gap of pieces a, b as `_color_kernels.join_pieces`; None when they do not qualify."""
    la = max(math.hypot(*(p2[a] - p1[a])), 1e-9)
    lb = max(math.hypot(*(p2[b] - p1[b])), 1e-9)
    wa, wb = la / (la + lb), lb / (la + lb)
    c = 0.5 * wa * (p1[a] + p2[a]) + 0.5 * wb * (p1[b] + p2[b])
    pts = np.array([p1[a], p2[a], p1[b], p2[b]])
    wts = np.array([wa, wa, wb, wb])
    dlt = pts - c
    sxx = _seqsum(wts * dlt[:, 0] ** 2)
    sxy = _seqsum(wts * dlt[:, 0] * dlt[:, 1])
    syy = _seqsum(wts * dlt[:, 1] ** 2)
    ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    v = np.array([math.cos(ang), math.sin(ang)])
    if float(((p1[b] + p2[b]) - (p1[a] + p2[a])) @ v) < 0:
        v = -v
    nvec = np.array([-v[1], v[0]])
    for r, ln in ((a, la), (b, lb)):
        tol = min(max(amin, math.atan(2.5 / ln)), math.radians(25.0))
        u = (p2[r] - p1[r]) / ln
        l1 = float((p1[r] - c) @ nvec)
        l2 = float((p2[r] - c) @ nvec)
        if ln >= 2.5 * wexp:
            if abs(float(u @ v)) < math.cos(tol) or max(abs(l1), abs(l2)) > max(1.5, 0.35 * wexp) + 1.25:
                return None
        elif abs(l1 + l2) / 2 > 0.5 * wexp or max(abs(l1), abs(l2)) > wexp:
            return None
    ta = ((p1[a] - c) @ v, (p2[a] - c) @ v)
    tb = ((p1[b] - c) @ v, (p2[b] - c) @ v)
    gap = min(tb) - max(ta)
    if gap > max_gap or gap < -0.5 * min(la, lb):
        return None
    lo, hi = min(ta), max(tb)
    if (max_len > 0.0 and hi - lo > 1.12 * max_len) or hi - lo <= 1e-6:
        return None
    return gap, c + lo * v, c + hi * v, c + max(ta) * v, v


def join_pieces(p1, p2, lab, npix, wrms, labels, widths, max_len, cos_max, max_gap, cover):
    """`_color_kernels.join_pieces`."""
    p1, p2 = p1.astype(np.float64).copy(), p2.astype(np.float64).copy()
    npix, wrms = npix.astype(np.float64).copy(), wrms.astype(np.float64).copy()
    alive = np.ones(len(p1), bool)
    h, w = labels.shape
    amin = math.acos(min(max(cos_max, -1.0), 1.0))
    for _ in range(8):
        merged = False
        for lbl in np.unique(lab[alive]):
            rows = np.flatnonzero(alive & (lab == lbl))
            if len(rows) < 2:
                continue
            cands = []
            for ii in range(len(rows)):
                for jj in range(ii + 1, len(rows)):
                    res = _pair(p1, p2, rows[ii], rows[jj], widths[lbl], amin, max_len, max_gap)
                    if res is not None:
                        cands.append((ii, jj) + res)
            if not cands:
                continue
            used = np.zeros(len(rows), bool)
            for q in np.argsort([cd[2] for cd in cands], kind="mergesort"):
                ii, jj, gap, e1, e2, st, v = cands[q]
                if used[ii] or used[jj]:
                    continue
                if gap > 2.0 and cover > 0.0:
                    ts = np.arange(1.0, gap, 1.0)
                    xi = np.clip(np.floor(st[0] + ts * v[0] + 0.5).astype(int), 0, w - 1)
                    yi = np.clip(np.floor(st[1] + ts * v[1] + 0.5).astype(int), 0, h - 1)
                    if np.sum(labels[yi, xi] != 0) < cover * len(ts):
                        continue
                used[ii] = used[jj] = True
                a, b = rows[ii], rows[jj]
                if npix[b] > npix[a]:
                    a, b = b, a
                p1[a], p2[a] = e1, e2
                wrms[a] = (wrms[a] * npix[a] + wrms[b] * npix[b]) / max(npix[a] + npix[b], 1.0)
                npix[a] += npix[b]
                alive[b] = False
                merged = True
        if not merged:
            break
    return p1[alive], p2[alive], lab[alive], npix[alive], wrms[alive]


# --------------------------------------------------------------------------------------------------------
# own-class ends (`detect.color._own_run`); `close_runs` is also the hidden ends' (below)
# --------------------------------------------------------------------------------------------------------
def close_runs(mask: np.ndarray, gap: int) -> np.ndarray:
    """`mask` (M, T) bool with every run of False of at most `gap` samples between two True set True."""
    t = mask.shape[1]
    idx = np.arange(t)
    prev = np.maximum.accumulate(np.where(mask, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(mask, idx, t)[:, ::-1], axis=1)[:, ::-1]
    return mask | ((prev >= 0) & (nxt < t) & (nxt - prev - 1 <= gap))


def own_runs(q1, q2, u, ln, refined, labels, lab, width, top, own_min) -> np.ndarray:
    """`_color_kernels.own_runs` (the former numpy body of `detect.color._own_run`): extensions (M, 2)."""
    ts = np.arange(0.5, 48.0, 1.0)
    h, w = labels.shape
    exts = []
    for e, v, bit in ((q1, -u, 2), (q2, u, 4)):
        x = np.rint(e[:, None, 0] + ts[None, :] * v[:, None, 0]).astype(np.int64)
        y = np.rint(e[:, None, 1] + ts[None, :] * v[:, None, 1]).astype(np.int64)
        inside = (x >= 0) & (y >= 0) & (x < w) & (y < h)
        own = inside & (labels[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)] == lab[:, None])
        closed = close_runs(own, 1)
        stop = np.where(closed.all(axis=1), len(ts), np.argmin(closed, axis=1)).astype(np.float64)
        ext = np.where(own[:, 0] & ((refined & bit) == 0), stop, 0.0)
        exts.append(np.where(ext >= np.maximum(own_min * width, 3.0), ext, 0.0))
    e1, e2 = exts
    e1 = np.where(ln + e1 <= top, e1, 0.0)
    e2 = np.where(ln + e1 + e2 <= top, e2, 0.0)
    return np.column_stack([e1, e2])


# --------------------------------------------------------------------------------------------------------
# hidden ends (`detect.color._extend_hidden`)
# --------------------------------------------------------------------------------------------------------
def hidden_ends(e, v, u, q1, d, lab, reach, width, move0, labels, image, ts, lin, chain, dark, bright_min,
                bridge, cont, cont_min, resid_max):
    """`_color_kernels.hidden_ends` (the former numpy code of `detect.color._extend_hidden`): returns runs,
    fars, conts (M,) each.
    """
    m = len(e)
    h, w = labels.shape
    pts = e[:, None, :] + ts[None, :, None] * v[:, None, :]
    xi = np.rint(pts[..., 0]).astype(np.int64)
    yi = np.rint(pts[..., 1]).astype(np.int64)
    inside = (xi >= 0) & (yi >= 0) & (xi < w) & (yi < h)
    lv = np.where(inside, labels[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], 0)
    occ = (lv != 0) & (lv != lab[:, None]) & (ts[None, :] <= reach[:, None])
    # the run of the occluder from the end (the first 1.5 px may be the rod's own mixed edge)
    first = np.argmax(occ, axis=1)
    started = occ[np.arange(m), first] & (first <= 1)
    gap = ~occ
    if chain:
        # with the frame's lengths to choose from, the tip may lie under any of the objects the axis runs
        # under next: a chain of touching rods, with seams of up to BRIDGE px between the rod's last pixels
        # and the first object and between the objects (the rod's own pixels between two of them count as
        # seam); a seam is darker than DARK times the wall (the dark outlines and shadows where real rods
        # meet), a stretch of bright wall is where a rod ends
        chain_px = (lv != 0) & (lv != lab[:, None])
        closed = close_runs(chain_px, bridge)
        wall_px = np.zeros_like(occ)
        if dark:
            # the brightness of the background pixels a run would go on across: the seams between the
            # objects and before the first one (of the ends that may move: free ones stay)
            col = np.arange(len(ts))[None, :]
            cand = (lv == 0) & (closed | ((col < first[:, None]) & (first[:, None] <= 1 + bridge))) & \
                move0[:, None]
            r, q = np.nonzero(cand)
            flat = np.clip(yi[r, q], 0, h - 1) * w + np.clip(xi[r, q], 0, w - 1)
            bright = image.reshape(-1, 3)[flat].sum(axis=1, dtype=np.int32)
            wall_px[r, q] = bright > bright_min
        gap = ~(closed & ~wall_px)
        lead = np.cumsum(wall_px, axis=1)
        started = occ[np.arange(m), first] & ((first <= 1) | ((first <= 1 + bridge) &
                                                               (lead[np.arange(m), first] == 0)))
    after = np.where(np.arange(len(ts))[None, :] >= first[:, None], gap, False)
    stop = np.where(after.any(axis=1), np.argmax(after, axis=1), len(ts))
    run = np.where(started, stop - first, 0).astype(np.float64)
    move = move0.copy()
    # a rod that lies on the other object and ends on it has that object on both sides of its last
    # pixels; one that dives under it has the object's straight edge across its band (one side at most)
    occluder = lv[np.arange(m), first]
    nrm = np.column_stack([-u[:, 1], u[:, 0]])
    inner = e - 1.5 * v
    both = np.ones(m, bool)
    for side in (-1.0, 1.0):
        p = inner + side * (0.5 * np.maximum(width, 2.0) + 2.0)[:, None] * nrm
        px = np.rint(p[:, 0]).astype(np.int64)
        py = np.rint(p[:, 1]).astype(np.int64)
        ok = (px >= 0) & (py >= 0) & (px < w) & (py < h)
        both &= ok & (labels[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)] == occluder)
    move &= ~both
    runs = np.where(move & (run >= 2), run, 0.0)
    # more of the rod on the far side of the occluder (a piece too short to be fitted and joined): the
    # end goes to the far piece's end
    idx = np.arange(len(ts))[None, :]
    own = (lv == lab[:, None]) & (idx >= first[:, None])
    # the wall: the first of two background samples in a row from the occluder on
    bg = (lv == 0) & (idx >= first[:, None])
    wall2 = bg[:, :-1] & bg[:, 1:]
    wall_at = np.where(wall2.any(axis=1), np.argmax(wall2, axis=1), len(ts))
    own &= idx < wall_at[:, None]
    own_count = own.sum(axis=1)
    last_own = np.where(own.any(axis=1), len(ts) - 1 - np.argmax(own[:, ::-1], axis=1), -1)
    far = started & move & (own_count >= FAR_OWN) & (last_own + 1 < len(ts))
    far_stop = last_own + 1
    fars = np.where(far, ts[np.minimum(far_stop, len(ts) - 1)] - 0.5, 0.0)
    conts = np.zeros(m)
    if cont:
        conts = continuation(pts, xi, yi, lv, labels, lab, q1, d, width, stop,
                             started & move & ~both & (run >= 2), image, lin, cont_min, resid_max)
    return runs, fars, conts


def continuation(pts, xi, yi, lv, labels, lab, q1, d, width, stop, ok, img, lin, cont_min, resid_max):
    """Distance (px, 0 = none) from an end to where the rod's own colour, seen again on its axis past the
    objects it dives under (samples from `stop` on that the pixel classes read as wall or as its class),
    stops: a run of at least max(3, CONTINUE · w) samples each on the mixing line from the local wall (the
    mean of two samples w/2 + 3 px to either side) to the rod's colour (the median of its axis pixels of its
    class; share ≥ 0.5, residual ≤ 2 END_RESIDUAL: the stretch is lighter or darker than the rod's visible
    part; the rod's colour at least 2 END_RESIDUAL from the wall), single missing samples bridged; the end
    of the run.

    pts (M, T, 2), xi, yi, lv (M, T): the axis samples of the ends, their pixel and class; labels (H, W):
    the pixel classes; lab (M,): the rods' classes; q1, d (M, 2): the rods' first ends and q2 - q1; stop
    (M,): the first sample past the objects; ok (M,): the ends that may move; img (H, W, 3) uint8; lin:
    the positions (share of d) of the rod's colour samples; cont_min: CONTINUE; resid_max: 2 END_RESIDUAL.
    """
    out = np.zeros(len(lab))
    nt = lv.shape[1]
    rows = np.nonzero(ok & (stop < nt))[0]
    if not len(rows):
        return out
    pts, xi, yi, lv, lab, width, stop = pts[rows], xi[rows], yi[rows], lv[rows], lab[rows], width[rows], stop[rows]
    d = d[rows]
    u = d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    hh, ww = img.shape[:2]
    # the rod's own colour: the median of its axis pixels of its class
    ap = q1[rows][:, None, :] + lin[None, :, None] * d[:, None, :]
    at = _nearest(ap, img.shape)
    col = img[at].astype(np.float64)
    col[labels[at] != lab[:, None]] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rods without a pixel of their class: nan
        rodcol = np.nanmedian(col, axis=1)
    t = np.arange(nt)[None, :]
    nrm = np.column_stack([-u[:, 1], u[:, 0]])
    off = (0.5 * np.maximum(width, 2.0) + 3.0)[:, None, None] * nrm[:, None, :]
    sides = []
    for sgn in (-1.0, 1.0):
        sides.append(img[_nearest(pts + sgn * off, img.shape)].astype(np.float64))
    bg = 0.5 * (sides[0] + sides[1])
    c = img[np.clip(yi, 0, hh - 1), np.clip(xi, 0, ww - 1)].astype(np.float64)
    line = rodcol[:, None, :] - bg
    ll = np.maximum(np.sum(line * line, axis=2), 1.0)
    share = np.sum((c - bg) * line, axis=2) / ll
    resid = np.linalg.norm(c - bg - share[..., None] * line, axis=2)
    contrast = np.sqrt(ll)
    good = (share >= 0.5) & (resid <= resid_max) & ((lv == 0) | (lv == lab[:, None])) & \
        (contrast >= resid_max) & np.isfinite(share)
    good &= t >= stop[:, None]
    # close single missing samples
    gap1 = np.zeros_like(good)
    gap1[:, 1:-1] = good[:, :-2] & good[:, 2:]
    good = good | gap1
    # the run of good samples starting at `stop`
    bad = ~good & (t >= stop[:, None])
    first_bad = np.where(bad.any(axis=1), np.argmax(bad, axis=1), nt)
    n = first_bad - stop
    need = np.maximum(3.0, cont_min * np.maximum(width, 2.0))
    use = (n >= need) & (first_bad < nt)
    out[rows] = np.where(use, first_bad.astype(np.float64), 0.0)
    return out


def _nearest(p: np.ndarray, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Indices (rows, columns) of the pixels nearest to the points `p` (..., 2) px, within an image of `shape`."""
    return (np.clip(np.rint(p[..., 1]).astype(np.int64), 0, shape[0] - 1),
            np.clip(np.rint(p[..., 0]).astype(np.int64), 0, shape[1] - 1))
