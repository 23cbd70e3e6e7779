"""numba kernels of the colour detector (`detect.color`); `detect._color_reference` holds a pure numpy
version of each, and the tests run both on the same inputs.

Pixel coordinates are (x, y) with the origin at the centre of the top-left pixel (DESIGN.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: How far past a rod's silhouette end (beyond half its width, px) an end is checked to be free.
TOUT_PX = 5.0
# weight of a Hough band's points in its 2 px flanks against the band (so that a band does not straddle two
# parallel rods); _color_reference.hough_scores uses the same
FLANK_PENALTY = 1.0
#: Profiles across a rod whose integrated rod share gives its width (their median); 17 until the fifth speed
#: round (the same thin/thick figures with 9), 9 before that.
WIDTH_PROFILES = 9
#: Spacing of the samples along a width profile, px (0.5 until the fifth speed round: the same widths).
WIDTH_STEP = 1.0
#: Least chromaticity difference (channel shares) between a rod colour and the wall for the chromaticity
#: share of `_coverage`; below it the share on the line between the two colours is used.
CHROMA_MIN = 0.02
#: Least samples (1 px apart) of a rod's class past the objects its end stops at that make a far piece of it
#: (`hidden_ends`).
FAR_OWN = 3

# --------------------------------------------------------------------------------------------------------
# pixel classification
# --------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def classify(image, lut, chan, bits, out):
    """Label every pixel through a look-up table over quantised BGR colours.

    image : (H, W, 3) uint8 BGR; lut : (2**(3 bits),) uint8 classes, index ``b << 2 bits | g << bits | r``
    of the colour quantised to `bits` per channel; chan : (3, 256) int32 per-channel tables from an 8-bit
    value to its quantised level (they carry the frame's gains, see `channel_tables`); out : (H, W) uint8,
    filled with the labels.
    """
    h, w = out.shape
    b2 = 2 * bits
    # the channel tables with their shifts folded in: one look-up and an or per channel
    tb = np.empty(256, np.int32)
    tg = np.empty(256, np.int32)
    tr = np.empty(256, np.int32)
    for v in range(256):
        tb[v] = chan[0, v] << b2
        tg[v] = chan[1, v] << bits
        tr[v] = chan[2, v]
    for y in range(h):
        row = image[y]
        orow = out[y]
        for x in range(w):
            orow[x] = lut[tb[row[x, 0]] | tg[row[x, 1]] | tr[row[x, 2]]]


@njit(cache=True, nogil=True)
def wall_colour(image, lut, chan, bits, step, out):
    """The wall colour of `detect.color.estimate_wall`: the per-channel median of the background pixels
    (class 0 through `lut` and `chan`, as `classify`) on the grid image[step // 2::step, step // 2::step]
    whose grey level (B + G + R) is at least the median of theirs. Writes out (3,) float64 (B, G, R) and
    returns the number of background grid pixels (out is left alone below 50).
    """
    h, w = image.shape[:2]
    b2 = 2 * bits
    s0 = step // 2
    ny = (h - s0 + step - 1) // step if h > s0 else 0
    nx = (w - s0 + step - 1) // step if w > s0 else 0
    px = np.empty((ny * nx, 3), np.int64)
    grey = np.empty(ny * nx, np.int64)
    # the medians of these integers from their histograms (the same values as from the sorted lists)
    hist = np.zeros(766, np.int64)
    m = 0
    for y in range(s0, h, step):
        for x in range(s0, w, step):
            b = image[y, x, 0]
            g = image[y, x, 1]
            r = image[y, x, 2]
            if lut[(chan[0, b] << b2) | (chan[1, g] << bits) | chan[2, r]] == 0:
                px[m, 0] = b
                px[m, 1] = g
                px[m, 2] = r
                v = int(b) + int(g) + int(r)
                grey[m] = v
                hist[v] += 1
                m += 1
    if m < 50:
        return m
    med = _median_hist(hist, m)
    for c in range(3):
        hist[:] = 0
        k = 0
        for i in range(m):
            if grey[i] >= med:
                hist[px[i, c]] += 1
                k += 1
        out[c] = _median_hist(hist, k)
    return m


@njit(cache=True, nogil=True, inline="always")
def _median_hist(hist, n):
    """Median of n integers 0 .. len(hist) - 1 given by their counts `hist` (the mean of the two middle ones
    for even n), as from the sorted list.
    """
    h = n // 2
    # the values of rank h - 1 and h (0-based) in sorted order
    lo = -1
    hi = -1
    acc = 0
    for v in range(hist.shape[0]):
        acc += hist[v]
        if lo < 0 and acc >= h:
            lo = v
        if acc >= h + 1:
            hi = v
            break
    if n % 2 == 1:
        return float(hi)
    return (float(lo) + float(hi)) / 2.0


# --------------------------------------------------------------------------------------------------------
# connected components of the tracked classes
# --------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _number_kept(root, count, min_area):
    """Number the components kept, in the order of their roots (root[i] == i: provisional id i is a root;
    count[i]: its pixels, at least `min_area`): (final: each provisional id's component or -1, k).
    """
    final = np.full(len(root), -1, np.int64)
    k = 0
    for i in range(len(root)):
        if root[i] == i and count[i] >= min_area:
            final[i] = k
            k += 1
    return final, k


@njit(cache=True, nogil=True, inline="always")
def _pixel_lists(final, count, k):
    """The layout of `label_runs`' pixel lists for the k components kept (final[i]: the component of
    provisional id i, -1 dropped; count[i]: its pixels): (start, pos: the next free slot of each, xs, ys,
    comp_label), the lists to be filled in raster order.
    """
    start = np.zeros(k + 1, np.int64)
    for i in range(len(final)):
        if final[i] >= 0:
            start[final[i] + 1] = count[i]
    for i in range(k):
        start[i + 1] += start[i]
    pos = start[:-1].copy()
    xs = np.empty(start[k], np.int32)
    ys = np.empty(start[k], np.int32)
    comp_label = np.zeros(k, np.uint8)
    return start, pos, xs, ys, comp_label


@njit(cache=True, nogil=True)
def _run_root(parent, i):
    """Root of run i in `label_runs`' forest (path halving; a root is its component's first run)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def label_runs(labels, active, min_area):
    """8-connected components of the pixels whose class is `active` (any active classes together), with
    their pixel lists, from the rows' runs: one pass over the frame lists each row's runs of active pixels,
    a union-find joins the runs that touch a run of the row above (8-connected: their columns overlap or
    meet diagonally), and the pixel lists are written from the runs. The same lists as scipy's and
    OpenCV's 8-connected labellings gathered (`_color_reference.label_components`, `gather_components`):
    components numbered by their first pixel in raster order (a component's root is its first run, the
    runs are listed in raster order), pixels in raster order, fewer than `min_area` pixels dropped.

    Returns
    -------
    comp_label : (K,) uint8
        The `labels` value of each component's last pixel.
    start : (K + 1,) int64
        Component k owns pixels ``start[k]:start[k + 1]`` of `xs`, `ys`.
    xs, ys : (P,) int32
        Pixel columns and rows, component by component, in raster order within a component.
    boxes : (K, 4) int32
        x0, y0, x1, y1: the component's pixel bounding box (inclusive).
    """
    h, w = labels.shape
    cap = h * ((w + 1) // 2)
    ry = np.empty(cap, np.int32)
    r0 = np.empty(cap, np.int32)
    r1 = np.empty(cap, np.int32)
    parent = np.empty(cap, np.int64)
    nr = 0
    prev_a = 0
    prev_b = 0
    # background (class 0) is skipped 8 pixels at a time where the frame's bytes allow (aligned words)
    flat = np.ascontiguousarray(labels).reshape(-1)
    words = flat[:(flat.shape[0] // 8) * 8].view(np.uint64)
    for y in range(h):
        row = labels[y]
        cur_a = nr
        x = 0
        p0 = y * w
        while x < w:
            p = p0 + x
            if (p & 7) == 0 and x + 8 <= w and words[p >> 3] == 0:
                x += 8
                continue
            if not active[row[x]]:
                x += 1
                continue
            xa = x
            x += 1
            while x < w and active[row[x]]:
                x += 1
            ry[nr] = y
            r0[nr] = xa
            r1[nr] = x - 1
            parent[nr] = nr
            nr += 1
        # join the row's runs to the runs above that they touch (columns within one of each other)
        q = prev_a
        for r in range(cur_a, nr):
            while q < prev_b and r1[q] < r0[r] - 1:
                q += 1
            j = q
            while j < prev_b and r0[j] <= r1[r] + 1:
                a = _run_root(parent, r)
                b = _run_root(parent, j)
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
                j += 1
        prev_a = cur_a
        prev_b = nr
    # components in the order of their roots (first runs), their pixels and boxes
    comp_of = np.empty(nr, np.int64)
    count = np.zeros(nr, np.int64)
    for r in range(nr):
        p = _run_root(parent, r)
        comp_of[r] = p
        count[p] += r1[r] - r0[r] + 1
    final, k = _number_kept(comp_of, count, min_area)
    start, pos, xs, ys, comp_label = _pixel_lists(final, count, k)
    boxes = np.empty((k, 4), np.int32)
    for r in range(nr):
        f = final[comp_of[r]]
        if f < 0:
            continue
        p = pos[f]
        y = ry[r]
        if p == start[f]:
            boxes[f, 0] = r0[r]
            boxes[f, 1] = y
            boxes[f, 2] = r1[r]
        else:
            boxes[f, 0] = min(boxes[f, 0], r0[r])
            boxes[f, 2] = max(boxes[f, 2], r1[r])
        boxes[f, 3] = y
        for x in range(r0[r], r1[r] + 1):
            xs[p] = x
            ys[p] = y
            p += 1
        pos[f] = p
        comp_label[f] = labels[y, r1[r]]
    return comp_label, start, xs, ys, boxes


#: Steps of the 5 × 5 chamfer distance (OpenCV's DIST_L2, mask 5): along a row or column, diagonal, knight's.
CHAMFER = (1.0, 1.4, 2.1969)


@njit(cache=True, nogil=True)
def chamfer_distance(mask, out):
    """Distance (px) of every pixel of `mask` (H, W) to the nearest zero pixel in the 5 × 5 chamfer metric,
    as ``cv2.distanceTransform(mask, cv2.DIST_L2, 5)`` computes it (two passes, float32 sums; pixels
    outside the image are not zeros); into `out` (H, W) float32.
    """
    h, w = mask.shape
    a = np.float32(CHAMFER[0])
    b = np.float32(CHAMFER[1])
    c = np.float32(CHAMFER[2])
    big = np.float32(1e30)
    t = np.full((h + 4, w + 4), big, np.float32)
    for y in range(h):
        i = y + 2
        for x in range(w):
            j = x + 2
            if mask[y, x] == 0:
                t[i, j] = 0.0
                continue
            t0 = t[i - 2, j - 1] + c
            t0 = min(t0, t[i - 2, j + 1] + c)
            t0 = min(t0, t[i - 1, j - 2] + c)
            t0 = min(t0, t[i - 1, j - 1] + b)
            t0 = min(t0, t[i - 1, j] + a)
            t0 = min(t0, t[i - 1, j + 1] + b)
            t0 = min(t0, t[i - 1, j + 2] + c)
            t0 = min(t0, t[i, j - 1] + a)
            t[i, j] = min(t0, big)
    for y in range(h - 1, -1, -1):
        i = y + 2
        for x in range(w - 1, -1, -1):
            j = x + 2
            t0 = t[i, j]
            if t0 > a:
                t0 = min(t0, t[i + 2, j + 1] + c)
                t0 = min(t0, t[i + 2, j - 1] + c)
                t0 = min(t0, t[i + 1, j + 2] + c)
                t0 = min(t0, t[i + 1, j + 1] + b)
                t0 = min(t0, t[i + 1, j] + a)
                t0 = min(t0, t[i + 1, j - 1] + b)
                t0 = min(t0, t[i + 1, j - 2] + c)
                t0 = min(t0, t[i, j + 1] + a)
                t[i, j] = t0
            out[y, x] = t0


@njit(cache=True, nogil=True)
def class_ridges(labels, start, xs, ys, lbls, floor):
    """The ridge values (`ridge_values`) of the distance transform of ``labels == lbl`` for each class of
    `lbls`, from the boxes of the class's pixels in each component (`label_runs`) that holds it, without the
    class's frame-wide box; a component's ridge pixels are those of its own pixel list (the box may hold
    parts of others). One pass over the components' pixels finds every class's count and box.

    A pixel of component C lies nearer (in the chamfer metric, which is at least the larger coordinate
    difference) to a pixel off the mask inside C's box grown by 1 px than to any pixel outside it (along a
    row or column from it, the first pixel outside C is of no tracked class), and its neighbours lie in that
    box too: its distance and ridge test see only the box (grown by 2 px here). A ridge pixel at least 1.5 px
    deep has its 8 neighbours on the mask, so components with fewer than 9 pixels of the class have none
    (`floor` must be > 1.4).

    Parameters
    ----------
    lbls : (L,) int64
        Distinct classes.

    Returns
    -------
    values : (R,) float32
        Ridge values, class by class in the order of `lbls`, each class's component by component (each in
        raster order).
    offsets : (L + 1,) int64
        Class q's values are ``values[offsets[q]:offsets[q + 1]]``.
    counts : (L,) int64
        Pixels of each class in the components.
    """
    h, w = labels.shape
    k = start.shape[0] - 1
    nl = lbls.shape[0]
    slot = np.full(256, -1, np.int64)
    for q in range(nl):
        slot[lbls[q]] = q
    parts = []
    owner = []
    counts = np.zeros(nl, np.int64)
    cnt = np.zeros(nl, np.int64)
    box = np.empty((nl, 4), np.int64)
    for comp in range(k):
        # the box of the component's pixels of each class: the argument above holds for it too (along a
        # row or column from a pixel of the class, the first pixel that is not of the class in the
        # component is off the mask, and one past the box is of the component only if it is not of the class)
        cnt[:] = 0
        for q in range(nl):
            box[q, 0] = w
            box[q, 1] = -1
            box[q, 2] = h
            box[q, 3] = -1
        for i in range(start[comp], start[comp + 1]):
            q = slot[labels[ys[i], xs[i]]]
            if q >= 0:
                cnt[q] += 1
                box[q, 0] = min(box[q, 0], xs[i])
                box[q, 1] = max(box[q, 1], xs[i])
                box[q, 2] = min(box[q, 2], ys[i])
                box[q, 3] = max(box[q, 3], ys[i])
        for q in range(nl):
            counts[q] += cnt[q]
            if cnt[q] < 9:
                continue
            lbl = lbls[q]
            ya = max(box[q, 2] - 2, 0)
            yb = min(box[q, 3] + 3, h)
            xa = max(box[q, 0] - 2, 0)
            xb = min(box[q, 1] + 3, w)
            m = np.empty((yb - ya, xb - xa), np.uint8)
            for y in range(ya, yb):
                for x in range(xa, xb):
                    m[y - ya, x - xa] = 1 if labels[y, x] == lbl else 0
            dt = np.empty(m.shape, np.float32)
            chamfer_distance(m, dt)
            own = np.zeros(m.shape, np.int32)
            for i in range(start[comp], start[comp + 1]):
                if ya <= ys[i] < yb and xa <= xs[i] < xb:
                    own[ys[i] - ya, xs[i] - xa] = 1
            parts.append(ridge_values_of(dt, own, 1, floor))
            owner.append(q)
    offsets = np.zeros(nl + 1, np.int64)
    for j in range(len(parts)):
        offsets[owner[j] + 1] += parts[j].shape[0]
    for q in range(nl):
        offsets[q + 1] += offsets[q]
    out = np.empty(offsets[nl], np.float32)
    fill = offsets[:nl].copy()
    for j in range(len(parts)):
        q = owner[j]
        out[fill[q]:fill[q] + parts[j].shape[0]] = parts[j]
        fill[q] += parts[j].shape[0]
    return out, offsets, counts


@njit(cache=True, nogil=True)
def ridge_values_of(dt, ids, cid, floor):
    """`ridge_values` of the pixels whose `ids` (H, W) int32 is `cid` only (one component's ridge in a crop
    that may hold parts of others).
    """
    h, w = dt.shape
    out = np.empty(h * w, np.float32)
    k = 0
    for y in range(h):
        for x in range(w):
            v = dt[y, x]
            if v < floor or ids[y, x] != cid:
                continue
            top = True
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= h:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if xx < 0 or xx >= w:
                        continue
                    if dt[yy, xx] > v:
                        top = False
            if top:
                out[k] = v
                k += 1
    return out[:k].copy()


@njit(cache=True, nogil=True)
def ridge_values(dt, floor):
    """Values of the distance transform `dt` (H, W) float32 on its ridge: pixels at least `floor` deep that
    no 8-neighbour inside the image exceeds, in raster order (float32).
    """
    return ridge_values_of(dt, np.zeros(dt.shape, np.int32), 0, floor)


# --------------------------------------------------------------------------------------------------------
# rods of one component
# --------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _label_at(labels, x, y):
    """Label of the pixel nearest (x, y); 255 outside the image."""
    xi = int(math.floor(x + 0.5))
    yi = int(math.floor(y + 0.5))
    if xi < 0 or yi < 0 or yi >= labels.shape[0] or xi >= labels.shape[1]:
        return 255
    return labels[yi, xi]


@njit(cache=True, nogil=True)
def _pca(x, y, sel):
    """Centroid and principal axis of the selected points; returns cx, cy, ux, uy, var_par, var_perp, n."""
    n = 0
    sx = 0.0
    sy = 0.0
    for i in range(x.shape[0]):
        if sel[i]:
            n += 1
            sx += x[i]
            sy += y[i]
    if n == 0:
        return 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0
    cx = sx / n
    cy = sy / n
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for i in range(x.shape[0]):
        if sel[i]:
            dx = x[i] - cx
            dy = y[i] - cy
            sxx += dx * dx
            sxy += dx * dy
            syy += dy * dy
    sxx /= n
    sxy /= n
    syy /= n
    tr = sxx + syy
    det = sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
    l1 = tr / 2.0 + disc
    l2 = max(tr / 2.0 - disc, 0.0)
    ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return cx, cy, math.cos(ang), math.sin(ang), l1, l2, n


@njit(cache=True, nogil=True, inline="always")
def _sweep(hist, row0, lo, hi, bands, total, cum, off, rmax, a, best, best_a, best_r, best_c, tight, wext, wmax):
    """The band sweep of `_scan` at one angle whose histogram is rows row0 .. row0 + ncls of `hist`, over
    the bands that start in lo - band + 1 .. hi; with `tight` per class only those that hold one of its
    points (a band without any scores <= 0, and `_scan` sweeps every bin when nothing scores above 0).
    With `wext` (K,) int64 given (K > 0, only with `tight`), wmax (K, ncls) int64 receives per class the
    most of its points in ceil(band) + wext[k] consecutive bins (its total where the class is not swept).
    """
    ncls = bands.shape[0]
    flank = 2
    nbins = hist.shape[1]
    nw = wext.shape[0]
    for k in range(nw):
        for c in range(ncls):
            wmax[k, c] = total[c]
    for c in range(ncls):
        nb = int(math.ceil(bands[c]))
        if nb <= 0 or total[c] <= best:
            continue
        row = hist[row0 + c]
        clo = lo
        chi = hi
        if tight:
            while clo <= chi and row[clo] == 0:
                clo += 1
            while chi >= clo and row[chi] == 0:
                chi -= 1
            if clo > chi:
                continue
        jlo = max(flank, clo - nb + 1)
        jhi = min(nbins - nb - flank, chi)
        if jlo > jhi:
            continue
        # cum[q - q0]: the class's points in bins q0 .. q - 1 (there are none below clo, and q0 <= clo)
        q0 = jlo - flank
        q1 = jhi + nb + flank
        acc = 0
        cum[0] = 0
        for q in range(q0, q1):
            acc += row[q]
            cum[q - q0 + 1] = acc
        # the class's points all lie in bins q0 .. q1 - 1: windows clipped to them
        end = q1 - q0
        if nw == 2:
            # both windows in one pass (the anchors of COARSE_ANCHOR = 3); a window reaching past the last
            # bin holds no more than the one that ends there
            w1 = nb + wext[0]
            w2 = nb + wext[1]
            top1 = cum[min(w1, end)]
            top2 = cum[min(w2, end)]
            for k in range(1, max(end - min(w1, w2), 0) + 1):
                ck = cum[k]
                top1 = max(top1, cum[min(k + w1, end)] - ck)
                top2 = max(top2, cum[min(k + w2, end)] - ck)
            wmax[0, c] = top1
            wmax[1, c] = top2
        else:
            for kw in range(nw):
                ww = nb + wext[kw]
                top = 0
                for k in range(end):
                    top = max(top, cum[min(k + ww, end)] - cum[k])
                wmax[kw, c] = top
        # `inside` is a count: inside <= best exactly when inside <= floor(best), an integer comparison
        ibest = math.floor(best)
        for j in range(jlo, jhi + 1):
            k = j - q0
            inside = cum[k + nb] - cum[k]
            if inside <= ibest:
                continue
            side = (cum[k] - cum[k - flank]) + (cum[k + nb + flank] - cum[k + nb])
            sc = inside - FLANK_PENALTY * side
            if sc > best:
                best = sc
                ibest = math.floor(best)
                best_a = a
                best_r = (j - off) + nb / 2.0 - rmax
                best_c = c
    for c in range(ncls):
        row = hist[row0 + c]
        for q in range(lo, hi + 1):
            row[q] = 0
    return best, best_a, best_r, best_c


@njit(cache=True, nogil=True, inline="always")
def _slot_rows(slot, ncls, nbins, off):
    """Points per class slot, and each point's row start (plus `off`) in the flat (ncls, nbins) histogram:
    the increments in the loop over the points then need one index (about 2 x faster than hist[slot[i], b]).
    """
    n = slot.shape[0]
    total = np.zeros(ncls, np.int64)
    base = np.empty(n, np.int64)
    for i in range(n):
        total[slot[i]] += 1
        base[i] = slot[i] * nbins + off
    return total, base


@njit(cache=True, nogil=True, inline="always")
def _fill_angle(dx, dy, base, a, rmax, flat, off, nbins):
    """Add the points at (dx, dy) to the flat histogram at angle `a` (each point's row start in `base`);
    returns the lowest and highest bin filled, shifted by `off` (nbins, -1 without points).
    """
    nx = -math.sin(a)
    ny = math.cos(a)
    lo = nbins
    hi = -1
    n = dx.shape[0]
    for i in range(n):
        b = int(dx[i] * nx + dy[i] * ny + rmax)
        flat[base[i] + b] += 1
        lo = min(lo, b)
        hi = max(hi, b)
    if n > 0:
        lo += off
        hi += off
    return lo, hi


@njit(cache=True, nogil=True)
def _scan_bins(dx, dy, slot, bands, angles, rmax, hist, cum, full):
    """Best (score, angle, offset, class slot) over `angles` and classes of points at (dx, dy) from the
    search's centre, the first maximum in the order angle, class slot, bin: over every bin when `full`, else
    per angle over the bins between the lowest and highest occupied one (less a band, plus the flanks).
    `hist` (ncls, nbins) int32 must be zero (it is left so), `cum` (nbins + 1,) int64 is scratch.
    """
    ncls = bands.shape[0]
    best = -1e18
    best_a = 0.0
    best_r = 0.0
    best_c = -1
    nbins = hist.shape[1]
    off = 4 + int(math.ceil(bands.max()))
    flat = hist.reshape(-1)
    total, base = _slot_rows(slot, ncls, nbins, off)
    noext = np.zeros(0, np.int64)
    nomax = np.zeros((0, ncls), np.int64)
    for a in angles:
        lo, hi = _fill_angle(dx, dy, base, a, rmax, flat, off, nbins)
        if full:
            lo = 0
            hi = nbins - 1
        best, best_a, best_r, best_c = _sweep(hist, 0, lo, hi, bands, total, cum, off, rmax, a,
                                              best, best_a, best_r, best_c, not full, noext, nomax)
    return best, best_a, best_r, best_c


@njit(cache=True, nogil=True)
def _scan(dx, dy, slot, bands, angles, rmax, hist, cum):
    """Best (score, angle, offset, class slot) over `angles` and classes of points at (dx, dy) from the
    search's centre, of class slots `slot` (contiguous arrays gathered once per search); see `_best_line`.
    `hist` (ncls, nbins) int32 must be zero (it is left so), `cum` (nbins + 1,) int64 is scratch.

    Only bands that hold a point can score above 0, so the occupied bins are swept first; that gives the
    first maximum of the sweep over every bin whenever it is above 0, otherwise the full sweep runs.
    """
    best, best_a, best_r, best_c = _scan_bins(dx, dy, slot, bands, angles, rmax, hist, cum, False)
    if best_c < 0 or best <= 0.0:
        return _scan_bins(dx, dy, slot, bands, angles, rmax, hist, cum, True)
    return best, best_a, best_r, best_c


#: Every COARSE_ANCHOR-th coarse angle is scanned first; the others are bounded from them (`_scan_coarse`).
COARSE_ANCHOR = 3
#: The fine pass of `_best_line` scans FINE_STEPS angles 0.5° apart on either side of the coarse one (the
#: coarse angles are 5° apart: a rod lies within 2.5° of one); 10 (± 5°) until the fifth speed round.
FINE_STEPS = 7
#: The coarse pass of `_best_line` sees every k-th point, k the least that leaves at most COARSE_POINTS
#: (150-300 points of a larger set); at most 1599 (k = n // 800) until the fifth speed round.
COARSE_POINTS = 300


@njit(cache=True, nogil=True)
def _scan_coarse(dx, dy, slot, bands, angles, rmax, hist, cum):
    """`_scan` over equally spaced `angles` spanning 180° (the coarse pass), with the same result (the first
    maximum over angle, class slot, bin), that skips the angles where no band can beat the best score.

    The anchors (every `COARSE_ANCHOR`-th angle) are scanned first. A point at distance r <= rmax from the
    centre moves across the lines by at most 2 r sin(|a' - a| / 2) from angle a to a', so a band of nb bins
    at a' holds at most the points of some nb + ceil(4 rmax sin(|a' - a| / 2)) + 1 consecutive bins at a
    (and a band's score is at most its points): each other angle is bounded by its two nearest anchors (the
    angles wrap at 180°, where the bins only mirror). They are then scanned in the order of their bound,
    highest first; one whose bound is below the best score (or equal, after the best's angle) is not.
    When nothing scores above 0 the full sweep of `_scan` runs.
    """
    ncls = bands.shape[0]
    n = dx.shape[0]
    na = angles.shape[0]
    per = COARSE_ANCHOR
    if n == 0 or ncls == 0 or na < 2 * per or na % per != 0:
        return _scan(dx, dy, slot, bands, angles, rmax, hist, cum)
    step = math.pi / na
    nbins = hist.shape[1]
    off = 4 + int(math.ceil(bands.max()))
    flat = hist.reshape(-1)
    total, base = _slot_rows(slot, ncls, nbins, off)
    # the extra bins of the window for an anchor d steps away (1e-6 px for the rounding of the projections)
    wext = np.empty(per - 1, np.int64)
    for d in range(1, per):
        wext[d - 1] = int(math.ceil(4.0 * rmax * math.sin(0.5 * d * step) + 1e-6)) + 1
    wmax = np.empty((per - 1, ncls), np.int64)
    nanch = na // per
    amax = np.empty((nanch, per - 1, ncls), np.int64)
    # the best so far: score, offset, class slot and angle index (its angle is angles[best_i])
    best = -1e18
    best_r = 0.0
    best_c = -1
    best_i = na
    for j in range(nanch):
        ia = j * per
        s, sr, sc = _scan_one(dx, dy, base, angles[ia], rmax, flat, hist, bands, total, cum, off, best,
                              wext, wmax)
        amax[j] = wmax
        if sc >= 0:
            best, best_r, best_c, best_i = s, sr, sc, ia
    bound = np.full(na, -1, np.int64)
    for ia in range(na):
        d = ia % per
        if d == 0:
            continue
        jl = ia // per
        jr = (jl + 1) % nanch
        u = 0
        for c in range(ncls):
            if bands[c] <= 0:
                continue
            u = max(u, min(amax[jl, d - 1, c], amax[jr, per - d - 1, c]))
        bound[ia] = u
    order = np.argsort(-bound, kind="mergesort")
    none_e = np.zeros(0, np.int64)
    none_m = np.zeros((0, ncls), np.int64)
    for ia in order:
        if bound[ia] < 0 or bound[ia] < best:
            break
        if bound[ia] <= best and ia > best_i:
            continue
        # an angle before the best one wins a tie: its sweep starts just below the best score
        thr = np.nextafter(best, -np.inf) if ia < best_i else best
        s, sr, sc = _scan_one(dx, dy, base, angles[ia], rmax, flat, hist, bands, total, cum, off, thr,
                              none_e, none_m)
        if sc >= 0:
            best, best_r, best_c, best_i = s, sr, sc, ia
    if best_c < 0 or best <= 0.0:
        return _scan_bins(dx, dy, slot, bands, angles, rmax, hist, cum, True)
    return best, angles[best_i], best_r, best_c


@njit(cache=True, nogil=True)
def _scan_one(dx, dy, base, a, rmax, flat, hist, bands, total, cum, off, thr, wext, wmax):
    """One angle of `_scan_bins` (tight sweep) above the score `thr`: (score, offset, class slot), slot -1
    when no band scores above `thr`; wext, wmax as in `_sweep`.
    """
    lo, hi = _fill_angle(dx, dy, base, a, rmax, flat, off, hist.shape[1])
    s, sa, sr, sc = _sweep(hist, 0, lo, hi, bands, total, cum, off, rmax, a, thr, 0.0, 0.0, -1, True, wext, wmax)
    return s, sr, sc


@njit(cache=True, nogil=True)
def _best_line(x, y, cls, sel, cidx, bands):
    """Hough search, coarse (5°, on every k-th point, at most `COARSE_POINTS`) then fine (0.5°, ± 3.5°,
    `FINE_STEPS`, on all the points near the coarse line), over the selected points of each class: the line and
    class whose band (width ``bands[class slot]`` px) holds the most points of that class, less its
    points in the 2 px flanks on either side (so that a band does not straddle two parallel rods).

    Returns (score, angle of the line, offset along its normal (-sin a, cos a), class slot).
    """
    xmin = 1e18
    ymin = 1e18
    xmax = -1e18
    ymax = -1e18
    for i in range(x.shape[0]):
        if sel[i]:
            xmin = min(xmin, x[i])
            xmax = max(xmax, x[i])
            ymin = min(ymin, y[i])
            ymax = max(ymax, y[i])
    x0 = 0.5 * (xmin + xmax)
    y0 = 0.5 * (ymin + ymax)
    rmax = math.hypot(xmax - xmin, ymax - ymin) / 2.0 + 2.0
    nb = int(math.ceil(bands.max()))
    hist = np.zeros((bands.shape[0], int(2 * rmax) + 1 + 2 * nb + 10), np.int32)
    cum = np.zeros(hist.shape[1] + 1, np.int64)
    # the coarse pass on a subsample of the points when there are many
    idx = np.nonzero(sel)[0]
    step = max(1, (idx.shape[0] + COARSE_POINTS - 1) // COARSE_POINTS)
    coarse = np.arange(36) * (math.pi / 36)
    sub = idx[::step]
    dx = np.empty(sub.shape[0])
    dy = np.empty(sub.shape[0])
    sl = np.empty(sub.shape[0], np.int64)
    for j in range(sub.shape[0]):
        dx[j] = x[sub[j]] - x0
        dy[j] = y[sub[j]] - y0
        sl[j] = cidx[cls[sub[j]]]
    s, a, r, c = _scan_coarse(dx, dy, sl, bands, coarse, rmax, hist, cum)
    if c < 0:
        return s, 0.0, 0.0, c
    # the fine pass only sees points that a line within 3.5° of the coarse one can hold in its band
    nx = -math.sin(a)
    ny = math.cos(a)
    reach = bands.max() / 2.0 + math.sin(FINE_STEPS * math.pi / 360) * rmax + 1.5
    near = np.empty(idx.shape[0], np.int64)
    k = 0
    for i in idx:
        if abs((x[i] - x0) * nx + (y[i] - y0) * ny - r) <= reach:
            near[k] = i
            k += 1
    fine = a + (np.arange(2 * FINE_STEPS + 1) - FINE_STEPS) * (math.pi / 360)
    dx = np.empty(k)
    dy = np.empty(k)
    sl = np.empty(k, np.int64)
    for j in range(k):
        dx[j] = x[near[j]] - x0
        dy[j] = y[near[j]] - y0
        sl[j] = cidx[cls[near[j]]]
    s, a, r, c = _scan(dx, dy, sl, bands, fine, rmax, hist, cum)
    nx = -math.sin(a)
    ny = math.cos(a)
    return s, a, r + x0 * nx + y0 * ny, c


@njit(cache=True, nogil=True)
def _write(out, k, cx, cy, ux, uy, t0, t1, cnt, wrms, lbl):
    out[k, 0] = cx
    out[k, 1] = cy
    out[k, 2] = ux
    out[k, 3] = uy
    out[k, 4] = t0
    out[k, 5] = t1
    out[k, 6] = cnt
    out[k, 7] = wrms
    out[k, 8] = lbl


@njit(cache=True, nogil=True)
def _one_band(x, y, cx, cy, ux, uy, width, n):
    """Whether 97 % of the points lie within width / 2 + 1 px of the line (cx, cy) + t (ux, uy)."""
    half = max(width / 2.0 + 1.0, 2.0)
    inside = 0
    for i in range(n):
        if abs(-(x[i] - cx) * uy + (y[i] - cy) * ux) <= half:
            inside += 1
    return inside >= 0.97 * n


@njit(cache=True, nogil=True)
def _solid(x, y, cx, cy, ux, uy, n):
    """Whether the points' offsets across the line fill their range without a dip: no 1 px bin inside
    the range holds less than half the median bin (two rods side by side leave a seam).
    """
    lo = 1e18
    hi = -1e18
    for i in range(n):
        r = -(x[i] - cx) * uy + (y[i] - cy) * ux
        lo = min(lo, r)
        hi = max(hi, r)
    nb = int(hi - lo) + 1
    if nb < 3:
        return True
    hist = np.zeros(nb)
    for i in range(n):
        r = -(x[i] - cx) * uy + (y[i] - cy) * ux
        hist[min(int(r - lo), nb - 1)] += 1.0
    med = np.median(hist[1:-1])
    for j in range(1, nb - 1):
        if hist[j] < 0.5 * med:
            return False
    return True


@njit(cache=True, nogil=True)
def _side_by_side(x, y, cls, cand, lbl, w, a, rho):
    """The line of one of two rods of class `lbl` lying side by side, where the Hough band (angle `a`,
    offset `rho` along the normal (-sin a, cos a)) runs diagonally across both (the diagonal of their union
    holds more pixels than either rod).

    The candidate pixels of the class within 1.5 w of the line are binned along it (1 px): bins whose
    pixels span 1.7-2.5 w across with at least 1.6 w pixels are two rods wide. When there are at least
    3 w of them and a common slope fits the lower and the upper edge of those bins to 1 px rms (two
    straight parallel edges, not the envelope of a crossing), the result is the line w / 2 inside the
    lower edge (the other rod is found in a later search); otherwise the given line.
    Returns (angle, offset, whether two rods side by side were found).
    """
    nx = -math.sin(a)
    ny = math.cos(a)
    ux = math.cos(a)
    uy = math.sin(a)
    n = x.shape[0]
    reach = 1.5 * w
    tmin = 1e18
    tmax = -1e18
    for i in range(n):
        if cand[i] and cls[i] == lbl and abs(x[i] * nx + y[i] * ny - rho) <= reach:
            tt = x[i] * ux + y[i] * uy
            tmin = min(tmin, tt)
            tmax = max(tmax, tt)
    if tmax - tmin < 3.0 * w:
        return a, rho, False
    nb = int(tmax - tmin) + 1
    lo = np.full(nb, 1e18)
    hi = np.full(nb, -1e18)
    cnt = np.zeros(nb)
    for i in range(n):
        if cand[i] and cls[i] == lbl:
            r = x[i] * nx + y[i] * ny - rho
            if abs(r) <= reach:
                b = min(int(x[i] * ux + y[i] * uy - tmin), nb - 1)
                lo[b] = min(lo[b], r)
                hi[b] = max(hi[b], r)
                cnt[b] += 1.0
    m = 0
    st = 0.0
    sl = 0.0
    sh = 0.0
    for b in range(nb):
        span = hi[b] - lo[b] + 1.0
        if cnt[b] >= 1.6 * w and span >= 1.7 * w and span <= 2.5 * w:
            m += 1
            st += b
            sl += lo[b]
            sh += hi[b]
    if m < 3.0 * w:
        return a, rho, False
    tm = st / m
    lm = sl / m
    hm = sh / m
    stt = 0.0
    stl = 0.0
    for b in range(nb):
        span = hi[b] - lo[b] + 1.0
        if cnt[b] >= 1.6 * w and span >= 1.7 * w and span <= 2.5 * w:
            stt += (b - tm) * (b - tm)
            stl += (b - tm) * (lo[b] - lm) + (b - tm) * (hi[b] - hm)
    s = stl / (2.0 * stt)
    res = 0.0
    for b in range(nb):
        span = hi[b] - lo[b] + 1.0
        if cnt[b] >= 1.6 * w and span >= 1.7 * w and span <= 2.5 * w:
            e1 = lo[b] - lm - s * (b - tm)
            e2 = hi[b] - hm - s * (b - tm)
            res += e1 * e1 + e2 * e2
    if res / (2 * m) > 1.0:
        return a, rho, False
    # the lower rod's centre line: r = lm - 0.5 + w / 2 + s (t - tm - tmin - 0.5) in the band's frame
    t0 = tmin + tm + 0.5
    r0 = lm - 0.5 + w / 2.0
    px = t0 * ux + (rho + r0) * nx
    py = t0 * uy + (rho + r0) * ny
    a2 = a + math.atan(s)
    return a2, px * -math.sin(a2) + py * math.cos(a2), True


@njit(cache=True, nogil=True)
def _trim_tails(t, order, bs, be, w, own):
    """Drop the tails of a run (pixels `order[bs:be]`, sorted by `t`, px along the line) where the band runs
    on along the edge of another rod of its class lying beside it (`_side_by_side`): 3 px or more at
    an end whose 1 px bins hold fewer than w / 2 pixels. A rod's own round end thins over 1-2 px only.
    """
    t0 = t[order[bs]]
    nb = int(t[order[be - 1]] - t0) + 1
    cnt = np.zeros(nb)
    for k in range(bs, be):
        cnt[min(int(t[order[k]] - t0), nb - 1)] += 1.0
    first = 0
    while first < nb and cnt[first] < 0.5 * w:
        first += 1
    last = nb - 1
    while last >= 0 and cnt[last] < 0.5 * w:
        last -= 1
    if last < first:
        return
    lo_cut = t0 + first if first >= 3 else -1e18
    hi_cut = t0 + last + 1 if nb - 1 - last >= 3 else 1e18
    for k in range(bs, be):
        tk = t[order[k]]
        if tk < lo_cut or tk >= hi_cut:
            own[order[k]] = False


@njit(cache=True, nogil=True)
def _order_by(t, sel, lo, nbin):
    """The indices of the selected points in the order of t, ties in index order: what
    ``idx[np.argsort(t[idx], kind="mergesort")]`` gives for idx = np.nonzero(sel)[0] (a stable sort's order
    is unique), by a counting sort into 1 px buckets from `lo` (t - lo in [0, nbin - 1)) and an insertion
    sort (stable) of the few points in each bucket (a rod's width of them).
    """
    n = t.shape[0]
    count = np.zeros(nbin + 1, np.int64)
    m = 0
    for i in range(n):
        if sel[i]:
            count[int(t[i] - lo) + 1] += 1
            m += 1
    for q in range(nbin):
        count[q + 1] += count[q]
    pos = count[:nbin].copy()
    order = np.empty(m, np.int64)
    for i in range(n):
        if sel[i]:
            b = int(t[i] - lo)
            order[pos[b]] = i
            pos[b] += 1
    for q in range(nbin):
        for k in range(count[q] + 1, count[q + 1]):
            i = order[k]
            ti = t[i]
            j = k - 1
            while j >= count[q] and t[order[j]] > ti:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = i
    return order


@njit(cache=True, nogil=True)
def fit_component(x, y, cls, labels, width_of_label, max_width_of_label, max_len, min_area, min_len, max_seg,
                  max_extent, max_gap, out, axis=None):
    """Decompose one foreground component (pixels of any class) into straight rods of tracked classes.

    x, y : (n,) float64 pixel coordinates; cls : (n,) uint8 their classes; labels : (H, W) uint8 the
    frame's pixel classes (for the occupancy of gaps); width_of_label : (256,) expected
    rod width per class, px (0 = untracked class: its pixels only occlude); max_width_of_label : (256,)
    widest single rod of a class that holds thin and thick rods (0 otherwise), px; max_len : longest rod, px
    (0 = no limit); min_area, min_len : smallest rod kept (pixels of its class, px); max_seg : most rods;
    max_extent : a component longer than this (px) is clutter and gives no rods; max_gap : longest gap
    bridged (px).
    out : (max_seg, 9) float64, filled row by row with cx, cy, ux, uy, t0, t1, n_pixels, width_rms, class
    (t0, t1: extent along u from the centre, half a pixel added at each end; width_rms = sqrt(12 var_perp)
    of the rod's pixels). axis : (7,) float64, optional: the component's principal axis as
    `component_shapes_axes` gives it (computed here without it: the same figures).

    A component that is mostly (70 % or more) one class and lies in one band of that class's width is one rod
    (the other classes there are mixed pixels along its edges); so is one that fills a wider band without
    a seam, up to `max_width_of_label`.
    Otherwise rods are taken one by one: the Hough band of one tracked class with the most unused pixels
    of that class, its pixels along the band in one run (gaps bridged when the band is covered by any
    foreground on the line there, an occluding rod, up to `max_gap`), every pixel in the band along the run then
    marked used. Returns (number of rods written, 1 if the component was decomposed else 0).
    """
    n = x.shape[0]
    counts = np.zeros(256, np.int64)
    for i in range(n):
        counts[cls[i]] += 1
    dom = 1 + np.argmax(counts[1:])
    ntracked = 0
    for c in range(1, 256):
        if width_of_label[c] > 0:
            ntracked += counts[c]
    if ntracked < min_area:
        return 0, 0
    if axis is None:
        sel = np.ones(n, np.bool_)
        cx, cy, ux, uy, vpar, vperp, cnt = _pca(x, y, sel)
        tmin = 1e18
        tmax = -1e18
        for i in range(n):
            t = (x[i] - cx) * ux + (y[i] - cy) * uy
            tmin = min(tmin, t)
            tmax = max(tmax, t)
    else:
        cx, cy, ux, uy, vperp, tmin, tmax = axis[0], axis[1], axis[2], axis[3], axis[4], axis[5], axis[6]
    length = tmax - tmin + 1.0
    if length > max_extent:
        return 0, 0
    wdom = width_of_label[dom]
    if counts[dom] >= 0.7 * n and wdom > 0:
        wrms = math.sqrt(12.0 * vperp)
        one = _one_band(x, y, cx, cy, ux, uy, wdom, n) and wrms <= 1.35 * wdom
        if not one and wrms <= max_width_of_label[dom]:
            # a colour of thin and thick rods: one solid band as wide as the component is one thick rod
            one = _one_band(x, y, cx, cy, ux, uy, wrms, n) and _solid(x, y, cx, cy, ux, uy, n)
        if one and (max_len <= 0.0 or length <= 1.12 * max_len):
            if counts[dom] < min_area or length < min_len:
                return 0, 0
            _write(out, 0, cx, cy, ux, uy, tmin - 0.5, tmax + 0.5, counts[dom], wrms, dom)
            return 1, 0
    # tracked classes present, in slots
    cidx = np.zeros(256, np.int64)
    slot_label = np.zeros(256, np.int64)
    nslot = 0
    for c in range(1, 256):
        if width_of_label[c] > 0 and counts[c] > 0:
            cidx[c] = nslot
            slot_label[nslot] = c
            nslot += 1
    bands = np.empty(nslot)
    for k in range(nslot):
        bands[k] = max(width_of_label[slot_label[k]], 2.0)
    # the points not used up yet, in their order: every pass of a search reads only these (a used point
    # is never a candidate, never in a band's pixels and never used up again), so each search after the
    # first runs over fewer points with the same sums in the same order
    x = x.copy()
    y = y.copy()
    cls = cls.copy()
    avail = np.ones(n, np.bool_)
    own = np.zeros(n, np.bool_)
    t = np.empty(n)
    r = np.empty(n)
    nseg = 0
    for it in range(2 * max_seg + 2):
        if nseg >= max_seg:
            break
        if it > 0:
            k = 0
            for i in range(n):
                if avail[i]:
                    x[k] = x[i]
                    y[k] = y[i]
                    cls[k] = cls[i]
                    k += 1
            n = k
            x = x[:n]
            y = y[:n]
            cls = cls[:n]
            avail = np.ones(n, np.bool_)
            own = own[:n]
            t = t[:n]
            r = r[:n]
        # the candidates: the points left (all of them after the first search) of a tracked class
        cand = np.empty(n, np.bool_)
        m = 0
        for i in range(n):
            ci = avail[i] and width_of_label[cls[i]] > 0
            cand[i] = ci
            m += ci
        if m < min_area:
            break
        score, a, rho, slot = _best_line(x, y, cls, cand, cidx, bands)
        if slot < 0 or score < min_area:
            break
        lbl = slot_label[slot]
        w = bands[slot]
        beside = False
        if max_width_of_label[lbl] <= 0.0:
            a, rho, beside = _side_by_side(x, y, cls, cand, lbl, w, a, rho)
        nx = -math.sin(a)
        ny = math.cos(a)
        for i in range(n):
            own[i] = cand[i] and cls[i] == lbl and abs(x[i] * nx + y[i] * ny - rho) <= w / 2.0 + 0.5
        cx, cy, ux, uy, vpar, vperp, cnt = _pca(x, y, own)
        if cnt < 2:
            break
        # the band's pixels about the principal axis, and their extent along it
        lo = 1e18
        hi = -1e18
        anyown = False
        for i in range(n):
            dx = x[i] - cx
            dy = y[i] - cy
            t[i] = dx * ux + dy * uy
            r[i] = -dx * uy + dy * ux
            own[i] = cand[i] and cls[i] == lbl and abs(r[i]) <= w / 2.0 + 0.5
            if own[i]:
                anyown = True
                lo = min(lo, t[i])
                hi = max(hi, t[i])
        if not anyown:
            break
        # occupancy of the centre line by any foreground (any class, tracked or not), 1 px bins
        nbin = int(hi - lo) + 2
        occ = np.zeros(nbin, np.bool_)
        for q in range(nbin):
            tq = lo + q
            if _label_at(labels, cx + tq * ux, cy + tq * uy) != 0:
                occ[q] = True
        # runs of the class's pixels along the line
        order = _order_by(t, own, lo, nbin)
        best_n = 0
        bs = 0
        be = 0
        s0 = 0
        for k in range(1, order.shape[0] + 1):
            brk = k == order.shape[0]
            if not brk:
                ta = t[order[k - 1]]
                tb = t[order[k]]
                g = tb - ta
                if g > 2.0:
                    if g > max_gap:
                        brk = True
                    else:
                        ia = int(ta - lo + 0.5)
                        ib = int(tb - lo + 0.5)
                        filled = 0
                        for q in range(ia + 1, ib):
                            if occ[q]:
                                filled += 1
                        if filled < 0.8 * (ib - ia - 1):
                            brk = True
            if brk:
                if k - s0 > best_n:
                    best_n = k - s0
                    bs = s0
                    be = k
                s0 = k
        own[:] = False
        for k in range(bs, be):
            own[order[k]] = True
        if beside:
            _trim_tails(t, order, bs, be, w, own)
        cx, cy, ux, uy, vpar, vperp, cnt = _pca(x, y, own)
        if cnt < 2:
            break
        tmin = 1e18
        tmax = -1e18
        for i in range(n):
            if own[i]:
                tt = (x[i] - cx) * ux + (y[i] - cy) * uy
                tmin = min(tmin, tt)
                tmax = max(tmax, tt)
        wrms = math.sqrt(12.0 * vperp)
        # use up the band along the run (any class: the crossing of an occluding rod is bridged above)
        hw = max(w, wrms) / 2.0 + 1.5
        used = 0
        for i in range(n):
            if avail[i]:
                dx = x[i] - cx
                dy = y[i] - cy
                tt = dx * ux + dy * uy
                if own[i] or (abs(-dx * uy + dy * ux) <= hw and tt >= tmin - 1.0 and tt <= tmax + 1.0):
                    avail[i] = False
                    used += 1
        if used == 0:
            break
        length = tmax - tmin + 1.0
        if cnt < min_area or length < min_len or wrms < 0.4 * w:
            continue
        _write(out, nseg, cx, cy, ux, uy, tmin - 0.5, tmax + 0.5, cnt, wrms, lbl)
        nseg += 1
    return nseg, 1


@njit(cache=True, nogil=True)
def fit_components(start, xs, ys, labels, width_of_label, max_width_of_label, max_len, min_area, min_len, max_seg,
                   max_extent, max_gap, axes=None):
    """`fit_component` over every component; returns (M, 11) rows cx, cy, ux, uy, t0, t1, n_pixels,
    width_rms, class, component index, decomposed flag. axes : (K, 7), optional: the components' principal
    axes from `component_shapes_axes` (not computed again).
    """
    k = start.shape[0] - 1
    if axes is not None and axes.shape[0] != k:
        raise ValueError("fit_components: axes must hold one row per component")
    rows = np.empty((k * 2 + 16, 11))
    buf = np.empty((max_seg, 9))
    m = 0
    for c in range(k):
        s = start[c]
        e = start[c + 1]
        x = xs[s:e].astype(np.float64)
        y = ys[s:e].astype(np.float64)
        cls = np.empty(e - s, np.uint8)
        for i in range(e - s):
            cls[i] = labels[ys[s + i], xs[s + i]]
        if axes is None:
            nseg, split = fit_component(x, y, cls, labels, width_of_label, max_width_of_label, max_len, min_area,
                                        min_len, max_seg, max_extent, max_gap, buf)
        else:
            nseg, split = fit_component(x, y, cls, labels, width_of_label, max_width_of_label, max_len, min_area,
                                        min_len, max_seg, max_extent, max_gap, buf, axes[c])
        if m + nseg > rows.shape[0]:
            grown = np.empty((2 * rows.shape[0] + nseg, 11))
            grown[:m] = rows[:m]
            rows = grown
        for j in range(nseg):
            rows[m, :9] = buf[j]
            rows[m, 9] = c
            rows[m, 10] = split
            m += 1
    return rows[:m]


#: Smallest sine of the angle between two rods of one component that `trim_junctions` treats as a V (8°).
JUNCTION_SIN = math.sin(math.radians(8.0))


@njit(cache=True, nogil=True)
def _class_share(labels, lbl, px, py, dx, dy, s0, s1):
    """Share of the points (px, py) + s (dx, dy), s = s0, s0 + 1, ... < s1, whose pixel is of class `lbl`."""
    k = 0
    hit = 0
    s = s0
    while s < s1:
        k += 1
        if _label_at(labels, px + s * dx, py + s * dy) == lbl:
            hit += 1
        s += 1.0
    return hit / k if k > 0 else 0.0


@njit(cache=True, nogil=True)
def trim_junctions(rows, labels, width_of_label):
    """Ends of two rods of one class that meet in a V (an apex), in place.

    rows : (M, 11) float64 `fit_components` rows (cx, cy, ux, uy, t0, t1, ..., class, component, decomposed).
    labels : (H, W) uint8 pixel classes; width_of_label : (256,) expected width per class, px.

    The Hough band of the first arm found runs on past the apex through the other arm's pixels (and uses
    them up, so the other arm starts late). For two rods of one class in one decomposed component at 8° or
    more whose centre lines meet within (w + 2) / sin φ + 1 px of one end of each (how far the band of one
    holds pixels of the other), at most a quarter of its length and 3 w, with P the meeting point: an end
    that runs past P beyond the other arm's far edge (by more than w / (2 sin φ) + 1 px, at least 2 px;
    an end within the other arm's band may be a tip hidden under it) is cut at P when the other arm
    explains what lies past P (points w / 2 - 1 to the side of the end's centre line away from the other
    arm, farther than w / 2 + 1 from the other arm's centre line, are background at 70 % or more of them,
    or there are none); an end short
    of P is moved to P when the class covers 80 % of its centre line up to P. Another class past P (an
    occluder) keeps the end.
    """
    m = rows.shape[0]
    for i in range(m):
        if rows[i, 10] < 0.5:
            continue
        for j in range(i + 1, m):
            if rows[j, 9] != rows[i, 9] or rows[j, 8] != rows[i, 8]:
                continue
            lbl = int(rows[i, 8])
            w = max(width_of_label[lbl], 2.0)
            uxi, uyi = rows[i, 2], rows[i, 3]
            uxj, uyj = rows[j, 2], rows[j, 3]
            sin = uxi * uyj - uyi * uxj
            if abs(sin) < JUNCTION_SIN:
                continue
            # c_i + s u_i = c_j + r u_j
            dx = rows[j, 0] - rows[i, 0]
            dy = rows[j, 1] - rows[i, 1]
            si = (dx * uyj - dy * uxj) / sin
            sj = (dx * uyi - dy * uxi) / sin
            reach = (w + 2.0) / abs(sin) + 1.0
            ok = True
            near = np.zeros(2, np.int64)
            for q in range(2):
                k = i if q == 0 else j
                sp = si if q == 0 else sj
                t0, t1 = rows[k, 4], rows[k, 5]
                e = 5 if abs(t1 - sp) <= abs(sp - t0) else 4
                near[q] = e
                if abs(rows[k, e] - sp) > min(reach, 0.25 * (t1 - t0), 3.0 * w):
                    ok = False
            if not ok:
                continue
            px = rows[i, 0] + si * uxi
            py = rows[i, 1] + si * uyi
            new = np.empty(2)
            for q in range(2):
                k = i if q == 0 else j
                o = j if q == 0 else i
                sp = si if q == 0 else sj
                e = near[q]
                ux, uy = rows[k, 2], rows[k, 3]
                sg = 1.0 if e == 5 else -1.0  # the direction of the near end along u
                past = sg * (rows[k, e] - sp)
                new[q] = rows[k, e]
                if past >= max(2.0, 0.5 * w / abs(sin) + 1.0):
                    # the other arm, from P towards its far end
                    eo = near[1 - q]
                    so = 1.0 if eo == 5 else -1.0
                    ax = -so * rows[o, 2]
                    ay = -so * rows[o, 3]
                    # this rod's normal pointing away from the other arm
                    nx, ny = -uy, ux
                    if nx * ax + ny * ay > 0:
                        nx, ny = -nx, -ny
                    # samples where the other arm is not (more than w / 2 + 1 from its centre line)
                    off = w / 2.0 - 1.0
                    cnt = 0
                    hit = 0
                    st = 1.0
                    while st < past - 0.5:
                        qx = px + off * nx + st * sg * ux
                        qy = py + off * ny + st * sg * uy
                        if abs(-(qx - rows[o, 0]) * rows[o, 3] + (qy - rows[o, 1]) * rows[o, 2]) > w / 2.0 + 1.0:
                            cnt += 1
                            if _label_at(labels, qx, qy) != 0:
                                hit += 1
                        st += 1.0
                    if hit <= 0.3 * cnt:
                        new[q] = sp
                elif past <= -1.0:
                    share = _class_share(labels, lbl, rows[k, 0] + rows[k, e] * ux, rows[k, 1] + rows[k, e] * uy,
                                         sg * ux, sg * uy, 0.5, -past)
                    if share >= 0.8:
                        new[q] = sp
            rows[i, near[0]] = new[0]
            rows[j, near[1]] = new[1]



@njit(cache=True, nogil=True)
def component_shapes_axes(start, xs, ys, labels):
    """Per component its shape (K, 5): pixel count, length along the principal axis (px, pixel extent), rms
    width sqrt(12 var_perp) (px), dominant class and its share; and its principal axis (K, 7): cx, cy, ux,
    uy, var_perp, and the pixels' extent tmin, tmax along (ux, uy) from the centroid, as `fit_component`
    computes them (it takes them from `fit_components`' `axes` instead of computing them again).
    """
    k = start.shape[0] - 1
    out = np.empty((k, 5))
    axes = np.empty((k, 7))
    counts = np.zeros(256, np.int64)
    for c in range(k):
        s = start[c]
        e = start[c + 1]
        x = xs[s:e].astype(np.float64)
        y = ys[s:e].astype(np.float64)
        sel = np.ones(e - s, np.bool_)
        cx, cy, ux, uy, vpar, vperp, n = _pca(x, y, sel)
        tmin = 1e18
        tmax = -1e18
        counts[:] = 0
        for i in range(e - s):
            t = (x[i] - cx) * ux + (y[i] - cy) * uy
            tmin = min(tmin, t)
            tmax = max(tmax, t)
            counts[labels[ys[s + i], xs[s + i]]] += 1
        dom = np.argmax(counts)
        out[c, 0] = n
        out[c, 1] = tmax - tmin + 1.0
        out[c, 2] = math.sqrt(12.0 * vperp)
        out[c, 3] = dom
        out[c, 4] = counts[dom] / max(n, 1)
        axes[c, 0] = cx
        axes[c, 1] = cy
        axes[c, 2] = ux
        axes[c, 3] = uy
        axes[c, 4] = vperp
        axes[c, 5] = tmin
        axes[c, 6] = tmax
    return out, axes


# --------------------------------------------------------------------------------------------------------
# sub-pixel refinement along the rod's profile
# --------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _sample(image, x, y, out):
    """Bilinear sample of a (H, W, 3) uint8 image at (x, y) into out (3,); False outside the image."""
    h = image.shape[0]
    w = image.shape[1]
    if not (x >= 0.0 and y >= 0.0 and x <= w - 1.0 and y <= h - 1.0):
        return False
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx = x - x0
    fy = y - y0
    for c in range(3):
        out[c] = ((1 - fx) * (1 - fy) * image[y0, x0, c] + fx * (1 - fy) * image[y0, x0 + 1, c]
                  + (1 - fx) * fy * image[y0 + 1, x0, c] + fx * fy * image[y0 + 1, x0 + 1, c])
    return True


@njit(cache=True, nogil=True, inline="always")
def _rod_axis(rods, i):
    """Rod i of an (M, >= 4) array of x1, y1, x2, y2 rows: its length and unit axis (0, 0 below 2 px)."""
    x1 = rods[i, 0]
    y1 = rods[i, 1]
    x2 = rods[i, 2]
    y2 = rods[i, 3]
    length = math.hypot(x2 - x1, y2 - y1)
    if length < 2.0:
        return length, 0.0, 0.0
    return length, (x2 - x1) / length, (y2 - y1) / length


@njit(cache=True, nogil=True, inline="always")
def _colour_step(rodc, bg, d):
    """The step from the background to the rod colour, d = rodc − bg in place, and its squared length."""
    for q in range(3):
        d[q] = rodc[q] - bg[q]
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


@njit(cache=True, nogil=True)
def _fraction(c, bg, d, dd):
    """Share of the rod colour in a pixel colour `c` mixed from background `bg` and rod colour,
    d = rod - bg, dd = |d|^2; clipped to [0, 1].
    """
    f = ((c[0] - bg[0]) * d[0] + (c[1] - bg[1]) * d[1] + (c[2] - bg[2]) * d[2]) / dd
    return min(max(f, 0.0), 1.0)


@njit(cache=True, nogil=True, inline="always")
def _chroma_step(bg, rodc, e, bgn):
    """The per-profile part of `_coverage`: fills e (3,) with the chromaticity step from the background `bg`
    to the rod colour `rodc` (rodc / |rodc| - bg / |bg|, |.| the channel sum) and bgn (3,) with bg / |bg|;
    returns |e|^2, or -1 where `_coverage` falls back to `_fraction` for every pixel (a channel sum below 1,
    or a step below CHROMA_MIN).
    """
    sb = bg[0] + bg[1] + bg[2]
    sr = rodc[0] + rodc[1] + rodc[2]
    if sb < 1.0 or sr < 1.0:
        return -1.0
    dn = 0.0
    for q in range(3):
        bgn[q] = bg[q] / sb
        e[q] = rodc[q] / sr - bg[q] / sb
        dn += e[q] * e[q]
    if dn < CHROMA_MIN * CHROMA_MIN:
        return -1.0
    return dn


@njit(cache=True, nogil=True, inline="always")
def _coverage(c, bg, d, dd, e, bgn, dn):
    """Share of the rod in a pixel colour `c` between the local background `bg` and the rod colour
    (d = rod - bg, dd = |d|^2; e, bgn, dn from `_chroma_step`), by chromaticity: a pixel a E + (1 - a) bg,
    E the rod's colour darkened or lit by any amount (its shaded edges, its highlight), has the chromaticity
    share a' = a |E| / |c| of the way from bg's to the rod's chromaticity (|.| the channel sum), so
    a = 1 - (1 - a') |c| / |bg|. A grey shadow on the wall (a' = 0) is not rod: a is at most 1.5 a'. Colours
    whose chromaticity is that of the wall (|delta chromaticity| < CHROMA_MIN) fall back to the share on the
    line bg - rod (`_fraction`). Clipped to [0, 1].
    """
    sc = c[0] + c[1] + c[2]
    if sc < 1.0 or dn < 0.0:
        return _fraction(c, bg, d, dd)
    num = 0.0
    for q in range(3):
        num += (c[q] / sc - bgn[q]) * e[q]
    a1 = min(max(num / dn, 0.0), 1.0)
    a = 1.0 - (1.0 - a1) * sc / (bg[0] + bg[1] + bg[2])
    return min(max(a, 0.0), 1.0, 1.5 * a1)


@njit(cache=True, nogil=True, inline="always")
def _axis_samples(image, labels, x1, y1, ux, uy, length, k, c, rodc):
    """Samples of a rod's axis, one a pixel: how many lie on its class k and on another tracked class, and the
    sum of the colours (rodc, filled; c is scratch) of those on k between 15 and 85 % of the length.
    Returns (own, other, ncol).
    """
    nsamp = int(length) + 1
    own = 0
    other = 0
    rodc[:] = 0.0
    ncol = 0
    for j in range(nsamp):
        t = (j + 0.5) * length / nsamp
        px = x1 + t * ux
        py = y1 + t * uy
        v = _label_at(labels, px, py)
        if v == k:
            own += 1
            if t > 0.15 * length and t < 0.85 * length and _sample(image, px, py, c):
                rodc += c
                ncol += 1
        elif v != 0 and v != 255:
            other += 1
    return own, other, ncol


@njit(cache=True, nogil=True)
def refine_rods(image, labels, rods, lab, wall, resid, out):
    """Refine rods to sub-pixel accuracy on the image profile and measure their width and support.

    image : (H, W, 3) uint8; labels : (H, W) uint8 pixel classes; rods : (M, 5) float64 x1, y1, x2, y2,
    width (px); lab : (M,) uint8 class of each rod; wall : (3,) the frame's wall colour; resid : largest
    distance (0-255 units) of a colour past a free end from the line between rod and background colour.
    out : (M, 8) float64, filled with x1, y1, x2, y2, width, coverage (share of the axis on the rod's
    class), occluded (share on another class), refined (bit 2: end 1 moved, bit 4: end 2 moved).

    The share f of the rod colour in a pixel is the projection of its colour on the line from the local
    background colour to the rod colour. Across the rod, sum(f) ds is its width (median over 9 profiles);
    along the axis beyond a free end the end lies at t_in + sum(f) dt. Profiles that run into another object
    are skipped. (The centre line is left as the pixel fit gives it: on rendered rods it is already within
    0.1 px, and the profile centroids of shaded rods pull it towards the highlight.)
    """
    m = rods.shape[0]
    resid2 = resid * resid
    c = np.empty(3)
    rodc = np.empty(3)
    bg = np.empty(3)
    d = np.empty(3)
    nprof = 9
    wid = np.empty(nprof)
    for i in range(m):
        x1 = rods[i, 0]
        y1 = rods[i, 1]
        x2 = rods[i, 2]
        y2 = rods[i, 3]
        w = max(rods[i, 4], 2.0)
        k = lab[i]
        length, ux, uy = _rod_axis(rods, i)
        out[i, 0] = x1
        out[i, 1] = y1
        out[i, 2] = x2
        out[i, 3] = y2
        out[i, 4] = rods[i, 4]
        out[i, 5] = 0.0
        out[i, 6] = 0.0
        out[i, 7] = 0.0
        if length < 2.0:
            continue
        nx = -uy
        ny = ux
        # support of the axis, and the rod's own colour from the samples on its class
        nsamp = int(length) + 1
        own, other, ncol = _axis_samples(image, labels, x1, y1, ux, uy, length, k, c, rodc)
        out[i, 5] = own / nsamp
        out[i, 6] = other / nsamp
        if ncol < 2:
            continue
        rodc /= ncol
        # profiles across the rod
        half = w / 2.0 + 4.0
        ns = int(2 * half / 0.5) + 1
        nv = 0
        for p in range(nprof):
            t = length * (0.15 + 0.7 * p / (nprof - 1))
            px = x1 + t * ux
            py = y1 + t * uy
            if _label_at(labels, px, py) != k:
                continue
            ok = True
            bg[:] = 0.0
            nb = 0
            for side in (-1.0, 1.0):
                for extra in (0.0, 0.5, 1.0):
                    s = side * (half - extra)
                    qx = px + s * nx
                    qy = py + s * ny
                    if _label_at(labels, qx, qy) != 0 or not _sample(image, qx, qy, c):
                        ok = False
                        break
                    bg += c
                    nb += 1
                if not ok:
                    break
            if not ok:
                continue
            bg /= nb
            dd = _colour_step(rodc, bg, d)
            if dd < 100.0:
                continue
            area = 0.0
            for j in range(ns):
                s = -half + 0.5 * j
                if not _sample(image, px + s * nx, py + s * ny, c):
                    ok = False
                    break
                f = _fraction(c, bg, d, dd)
                area += f * 0.5
            if not ok or area < 1.0:
                continue
            wid[nv] = area
            nv += 1
        if nv >= 1:
            out[i, 4] = np.median(wid[:nv])
            w = max(out[i, 4], 2.0)
        # ends: integrate the rod share along the axis from inside the rod to past the end
        tin = min(0.4 * length, max(w, 4.0))
        tout = 0.5 * w + TOUT_PX
        nt = int((tin + tout) / 0.5) + 1
        for end in range(2):
            if end == 0:
                ex = x1
                ey = y1
                vx = -ux
                vy = -uy
            else:
                ex = x2
                ey = y2
                vx = ux
                vy = uy
            # the background next to this end: background-class samples past it on the axis and beside
            # the rod, else the frame's wall colour
            bg[:] = 0.0
            nb = 0
            for q in range(3):
                if q == 0:
                    qx = ex + tout * vx
                    qy = ey + tout * vy
                else:
                    side = -1.0 if q == 1 else 1.0
                    qx = ex + 0.5 * vx + side * (0.5 * w + 3.0) * nx
                    qy = ey + 0.5 * vy + side * (0.5 * w + 3.0) * ny
                if _label_at(labels, qx, qy) == 0 and _sample(image, qx, qy, c):
                    bg += c
                    nb += 1
            if nb == 0:
                bg[:] = wall
            else:
                bg /= nb
            dd = _colour_step(rodc, bg, d)
            if dd < 100.0:
                continue
            # a free end: past it every colour mixes the rod's and the background's (a blurred or faded
            # end, whatever class its pixels got); another object there leaves the mixing line
            free = True
            tt = 0.5
            while tt <= tout - 1.0:
                if not _sample(image, ex + tt * vx, ey + tt * vy, c):
                    free = False
                    break
                f = _fraction(c, bg, d, dd)
                res = 0.0
                for q in range(3):
                    e = c[q] - bg[q] - f * d[q]
                    res += e * e
                if res > resid2 or (f > 0.9 and tt > 0.5 * w + 1.5):
                    free = False
                    break
                tt += 1.0
            if not free:
                continue
            acc = 0.0
            ok = True
            cross = 1e18
            fprev = 0.0
            for j in range(nt):
                tt = -tin + 0.5 * j
                fsum = 0.0
                for lat in (-0.125, 0.0, 0.125):
                    if not _sample(image, ex + tt * vx + lat * w * nx, ey + tt * vy + lat * w * ny, c):
                        ok = False
                        break
                    fsum += _fraction(c, bg, d, dd)
                if not ok:
                    break
                fj = fsum / 3.0
                acc += fj * 0.5
                if j > 0 and cross > 1e17 and fprev >= 0.5 and fj < 0.5:
                    cross = tt - 0.5 + 0.5 * (fprev - 0.5) / (fprev - fj)
                fprev = fj
            if not ok:
                continue
            # the half-rise point along the axis (a faint shadow past the end does not move it), else the
            # integral of the rod share (the midpoint sums cover [-tin - 0.25, tout + 0.25])
            shift = cross if cross < 1e17 else acc - tin - 0.25
            if abs(shift) > w + 2.0:
                continue
            if end == 0:
                x1 = ex + shift * vx
                y1 = ey + shift * vy
                out[i, 7] += 2.0
            else:
                x2 = ex + shift * vx
                y2 = ey + shift * vy
                out[i, 7] += 4.0
        out[i, 0] = x1
        out[i, 1] = y1
        out[i, 2] = x2
        out[i, 3] = y2


@njit(cache=True, nogil=True)
def profile_widths(image, labels, rods, lab, out):
    """Apparent width of each rod (px, the `width` the detector reports) from profiles across it.

    image : (H, W, 3) uint8; labels : (H, W) uint8 pixel classes; rods : (M, 5) float64 x1, y1, x2, y2,
    width (the refined rods of `refine_rods`); lab : (M,) uint8 class of each rod; out : (M,) float64, filled
    with the width (the given one where no profile can be measured).

    sum(a) ds over a profile is the width, a the rod's share of a pixel by chromaticity (`_coverage`: the
    shaded edges of a rod and its edge pixels that read as another class count, a grey shadow on the wall
    does not), median over `WIDTH_PROFILES` profiles between 15 and 85 % of the length, 0.75 w + 5 px to
    either side (wide enough for a rod the pixel fit reads too narrow); a profile that runs into another
    object on one side is measured on its free side (twice the half from the centre line: a rod lying
    along another object), one blocked on both sides is skipped. The rod's colour is the mean of its axis
    samples of its class, as in `refine_rods`.
    """
    m = rods.shape[0]
    c = np.empty(3)
    rodc = np.empty(3)
    bg = np.empty(3)
    d = np.empty(3)
    wid = np.empty(WIDTH_PROFILES)
    e = np.empty(3)
    bgn = np.empty(3)
    for i in range(m):
        x1 = rods[i, 0]
        y1 = rods[i, 1]
        w = max(rods[i, 4], 2.0)
        k = lab[i]
        out[i] = rods[i, 4]
        length, ux, uy = _rod_axis(rods, i)
        if length < 2.0:
            continue
        nx = -uy
        ny = ux
        ncol = _axis_samples(image, labels, x1, y1, ux, uy, length, k, c, rodc)[2]
        if ncol < 2:
            continue
        rodc /= ncol
        # profiles across the rod, each wide enough for a rod the pixel fit reads too narrow (its shaded
        # edges and its edge pixels read as another class); one whose two outer ends are not background is
        # measured on its free side alone (a rod lying along another object), one with neither is skipped
        half = 0.75 * w + 5.0
        # samples every WIDTH_STEP px, the middle one on the axis (a one-sided profile doubles the half from it)
        mid = int(half / WIDTH_STEP)
        ns = 2 * mid + 1
        nv = 0
        for p in range(WIDTH_PROFILES):
            t = length * (0.15 + 0.7 * p / (WIDTH_PROFILES - 1))
            px = x1 + t * ux
            py = y1 + t * uy
            if _label_at(labels, px, py) != k:
                continue
            bg[:] = 0.0
            nb = 0
            free_lo = True
            free_hi = True
            inside = True
            for side in (-1.0, 1.0):
                for extra in (0.0, 0.5, 1.0):
                    s = side * (half - extra)
                    qx = px + s * nx
                    qy = py + s * ny
                    if not _sample(image, qx, qy, c):
                        inside = False
                    elif _label_at(labels, qx, qy) != 0:
                        if side < 0:
                            free_lo = False
                        else:
                            free_hi = False
                if not inside:
                    break
            if not inside or not (free_lo or free_hi):
                continue
            for side in (-1.0, 1.0):
                if (side < 0 and not free_lo) or (side > 0 and not free_hi):
                    continue
                for extra in (0.0, 0.5, 1.0):
                    s = side * (half - extra)
                    _sample(image, px + s * nx, py + s * ny, c)
                    bg += c
                    nb += 1
            bg /= nb
            dd = _colour_step(rodc, bg, d)
            if dd < 100.0:
                continue
            dn = _chroma_step(bg, rodc, e, bgn)
            area = 0.0
            for j in range(ns):
                if (j < mid and not free_lo) or (j > mid and not free_hi):
                    continue
                s = WIDTH_STEP * (j - mid)
                if not _sample(image, px + s * nx, py + s * ny, c):
                    inside = False
                    break
                f = _coverage(c, bg, d, dd, e, bgn, dn)
                area += f * (0.5 * WIDTH_STEP if j == mid and not (free_lo and free_hi) else WIDTH_STEP)
            if not inside:
                continue
            if not (free_lo and free_hi):
                area *= 2.0
            if area < 1.0:
                continue
            wid[nv] = area
            nv += 1
        if nv >= 1:
            out[i] = np.median(wid[:nv])


# --------------------------------------------------------------------------------------------------------
# joining pieces of one rod cut by an occluder
# --------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def join_pieces(p1, p2, lab, npix, wrms, labels, widths, max_len, cos_max, max_gap, cover):
    """Join collinear pieces of one class across a gap (see `_join_pieces`); a gap's pixels are covered
    where `labels` is not 0 (foreground).
    """
    return _join_pieces(p1, p2, lab, npix, wrms, labels, np.zeros((1, 1, 3), np.uint8), -1.0, widths, max_len,
                        cos_max, max_gap, cover)


@njit(cache=True, nogil=True)
def join_pieces_bright(p1, p2, lab, npix, wrms, image, labels, bright_min, widths, max_len, cos_max, max_gap,
                       cover):
    """`join_pieces` where a gap's pixels are covered where they are background brighter than `bright_min`
    (the sum of B, G and R; white objects and glare): the pixels that `_color_reference.bright_background`
    marks, read only where a gap is tested instead of a mask of the whole frame.
    """
    return _join_pieces(p1, p2, lab, npix, wrms, labels, image, float(bright_min), widths, max_len, cos_max,
                        max_gap, cover)


@njit(cache=True, nogil=True, inline="always")
def _covered(labels, image, bright_min, yi, xi):
    """Whether a gap pixel counts as cover: foreground (bright_min < 0), else bright background."""
    if bright_min < 0.0:
        return labels[yi, xi] != 0
    return labels[yi, xi] == 0 and \
        np.int32(image[yi, xi, 0]) + np.int32(image[yi, xi, 1]) + np.int32(image[yi, xi, 2]) > bright_min


@njit(cache=True, nogil=True)
def _join_pieces(p1, p2, lab, npix, wrms, labels, image, bright_min, widths, max_len, cos_max, max_gap, cover):
    """Join collinear pieces of one class across a gap (an occluding rod, a shadow, glare).

    p1, p2 : (M, 2) float64 ends (px); lab : (M,) int64 classes; npix, wrms : (M,) float64 pixel counts and
    rms widths; labels : (H, W) uint8 pixel classes; widths : (256,) expected width per class (px);
    max_len : longest rod (px, 0 = no limit); cos_max : cosine of the largest angle between long pieces;
    max_gap : longest gap bridged (px); cover : the share (0-1) of the line across a gap over 2 px that must be
    on foreground (0: none; real frames have shadows, glare and faded stretches there); image (H, W, 3) uint8
    and bright_min: with bright_min >= 0 the cover is background brighter than that instead (`_covered`).

    For each pair of one class the joint line is the principal axis of the four ends (each piece weighted
    by its length), pointing from the first piece to the second; each piece longer than 2.5 w must be
    parallel to it (within the larger of the angle of `cos_max` and atan(2.5 px / its length), at most 25°)
    with its ends within max(1.5, 0.35 w) + 1.25 px of it, a shorter one (no reliable direction) must have
    its centre within w / 2 and its ends within w of it; and the gap between them along it must be at most
    `max_gap` with a share `cover` of the line across a gap over
    2 px on foreground. The joined rod runs along the joint line over both extents. In rounds (at most 8),
    per class in increasing order, the pairs by increasing gap, each piece joined at most once a round.

    Returns (p1, p2, lab, npix, wrms) of the remaining rods, in their original order.
    """
    m = p1.shape[0]
    p1 = p1.copy()
    p2 = p2.copy()
    npix = npix.copy()
    wrms = wrms.copy()
    alive = np.ones(m, np.bool_)
    h, w = labels.shape
    amin = math.acos(min(max(cos_max, -1.0), 1.0))
    for _ in range(8):
        merged = False
        present = np.zeros(256, np.bool_)
        for i in range(m):
            if alive[i]:
                present[lab[i]] = True
        for lbl in range(256):
            if not present[lbl]:
                continue
            rows = np.nonzero(alive & (lab == lbl))[0]
            n = rows.shape[0]
            if n < 2:
                continue
            wexp = widths[lbl]
            # a pair that passes the tests below has every end within dmax of the joint line and a gap of at
            # most max_gap along it, so its centres lie within max_gap + (la + lb) / 2 along it and 2 dmax
            # across: pairs farther apart (with 1 px to spare against rounding) are skipped untested
            dmax = max(wexp, max(1.5, 0.35 * wexp) + 1.25)
            cen = np.empty((n, 2))
            lens = np.empty(n)
            for ii in range(n):
                a = rows[ii]
                cen[ii, 0] = 0.5 * (p1[a, 0] + p2[a, 0])
                cen[ii, 1] = 0.5 * (p1[a, 1] + p2[a, 1])
                lens[ii] = max(math.hypot(p2[a, 0] - p1[a, 0], p2[a, 1] - p1[a, 1]), 1e-9)
            npair = n * (n - 1) // 2
            pa = np.empty(npair, np.int64)
            pb = np.empty(npair, np.int64)
            gaps = np.empty(npair)
            e1 = np.empty((npair, 2))
            e2 = np.empty((npair, 2))
            st = np.empty((npair, 2))
            vv = np.empty((npair, 2))
            k = 0
            for ii in range(n):
                for jj in range(ii + 1, n):
                    along = max_gap + 0.5 * (lens[ii] + lens[jj]) + 1.0
                    ex = cen[jj, 0] - cen[ii, 0]
                    ey = cen[jj, 1] - cen[ii, 1]
                    if ex * ex + ey * ey > along * along + (2.0 * dmax + 1.0) ** 2:
                        continue
                    a = rows[ii]
                    b = rows[jj]
                    la = lens[ii]
                    lb = lens[jj]
                    # the joint line: principal axis of the four ends, each piece weighted by its length
                    wa = la / (la + lb)
                    wb = lb / (la + lb)
                    cax = 0.5 * wa * (p1[a, 0] + p2[a, 0]) + 0.5 * wb * (p1[b, 0] + p2[b, 0])
                    cay = 0.5 * wa * (p1[a, 1] + p2[a, 1]) + 0.5 * wb * (p1[b, 1] + p2[b, 1])
                    sxx = 0.0
                    sxy = 0.0
                    syy = 0.0
                    for q in range(4):
                        if q == 0:
                            px, py, wq = p1[a, 0], p1[a, 1], wa
                        elif q == 1:
                            px, py, wq = p2[a, 0], p2[a, 1], wa
                        elif q == 2:
                            px, py, wq = p1[b, 0], p1[b, 1], wb
                        else:
                            px, py, wq = p2[b, 0], p2[b, 1], wb
                        sxx += wq * (px - cax) ** 2
                        sxy += wq * (px - cax) * (py - cay)
                        syy += wq * (py - cay) ** 2
                    ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
                    vx = math.cos(ang)
                    vy = math.sin(ang)
                    dcx = (p1[b, 0] + p2[b, 0]) - (p1[a, 0] + p2[a, 0])
                    dcy = (p1[b, 1] + p2[b, 1]) - (p1[a, 1] + p2[a, 1])
                    if dcx * vx + dcy * vy < 0:
                        vx = -vx
                        vy = -vy
                    nx = -vy
                    ny = vx
                    ok = True
                    for piece in range(2):
                        r = a if piece == 0 else b
                        ln = la if piece == 0 else lb
                        # a piece's direction is uncertain by about atan(2.5 px / length)
                        tol = min(max(amin, math.atan(2.5 / ln)), math.radians(25.0))
                        ux = (p2[r, 0] - p1[r, 0]) / ln
                        uy = (p2[r, 1] - p1[r, 1]) / ln
                        l1 = (p1[r, 0] - cax) * nx + (p1[r, 1] - cay) * ny
                        l2 = (p2[r, 0] - cax) * nx + (p2[r, 1] - cay) * ny
                        if ln >= 2.5 * wexp:
                            if abs(ux * vx + uy * vy) < math.cos(tol):
                                ok = False
                            if max(abs(l1), abs(l2)) > max(1.5, 0.35 * wexp) + 1.25:
                                ok = False
                        elif abs(l1 + l2) / 2 > 0.5 * wexp or max(abs(l1), abs(l2)) > wexp:
                            # a short piece has no reliable direction: its centre must be on the line
                            ok = False
                    if not ok:
                        continue
                    ta1 = (p1[a, 0] - cax) * vx + (p1[a, 1] - cay) * vy
                    ta2 = (p2[a, 0] - cax) * vx + (p2[a, 1] - cay) * vy
                    tb1 = (p1[b, 0] - cax) * vx + (p1[b, 1] - cay) * vy
                    tb2 = (p2[b, 0] - cax) * vx + (p2[b, 1] - cay) * vy
                    amax = max(ta1, ta2)
                    bmin = min(tb1, tb2)
                    gap = bmin - amax
                    if gap > max_gap or gap < -0.5 * min(la, lb):
                        continue
                    lo = min(ta1, ta2)
                    hi = max(tb1, tb2)
                    if (max_len > 0.0 and hi - lo > 1.12 * max_len) or hi - lo <= 1e-6:
                        continue
                    pa[k] = ii
                    pb[k] = jj
                    gaps[k] = gap
                    e1[k, 0] = cax + lo * vx
                    e1[k, 1] = cay + lo * vy
                    e2[k, 0] = cax + hi * vx
                    e2[k, 1] = cay + hi * vy
                    st[k, 0] = cax + amax * vx
                    st[k, 1] = cay + amax * vy
                    vv[k, 0] = vx
                    vv[k, 1] = vy
                    k += 1
            if k == 0:
                continue
            used = np.zeros(n, np.bool_)
            order = np.argsort(gaps[:k], kind="mergesort")
            for q in order:
                i = pa[q]
                j = pb[q]
                if used[i] or used[j]:
                    continue
                if gaps[q] > 2.0 and cover > 0.0:
                    cnt = 0
                    fg = 0
                    tt = 1.0
                    while tt < gaps[q]:
                        xi = min(max(int(math.floor(st[q, 0] + tt * vv[q, 0] + 0.5)), 0), w - 1)
                        yi = min(max(int(math.floor(st[q, 1] + tt * vv[q, 1] + 0.5)), 0), h - 1)
                        cnt += 1
                        if _covered(labels, image, bright_min, yi, xi):
                            fg += 1
                        tt += 1.0
                    if fg < cover * cnt:
                        continue
                used[i] = True
                used[j] = True
                a = rows[i]
                b = rows[j]
                if npix[b] > npix[a]:
                    a, b = b, a
                p1[a, 0] = e1[q, 0]
                p1[a, 1] = e1[q, 1]
                p2[a, 0] = e2[q, 0]
                p2[a, 1] = e2[q, 1]
                wrms[a] = (wrms[a] * npix[a] + wrms[b] * npix[b]) / max(npix[a] + npix[b], 1.0)
                npix[a] += npix[b]
                alive[b] = False
                merged = True
        if not merged:
            break
    keep = np.nonzero(alive)[0]
    return p1[keep], p2[keep], lab[keep], npix[keep], wrms[keep]


# --------------------------------------------------------------------------------------------------------
# own-class ends (`detect.color._own_run`)
# --------------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def own_runs(q1, q2, u, ln, refined, labels, lab, width, top, own_min, out):
    """The extensions of `detect.color._own_run` (numpy reference: `_color_reference.own_runs`, the former
    body of that function), into `out` (M, 2): for each rod's ends q1 (backwards along u) and q2 (along u),
    how far the rod's class `lab` goes on along the axis from 0.5 px past the end (samples 1 px apart up to
    47.5 px, rounded to pixels, single missing samples bridged), when the end is not free (bits 2 and 4 of
    `refined`), the first sample is of the class and the stretch is at least max(3, own_min · width) px; the
    first end only while ln + e1 <= top, the second while ln + e1 + e2 <= top (0 otherwise).
    """
    h, w = labels.shape
    nt = 48
    own = np.empty(nt, np.bool_)
    ext = np.zeros(2)
    for i in range(q1.shape[0]):
        for side in range(2):
            ext[side] = 0.0
            bit = 2 if side == 0 else 4
            sg = -1.0 if side == 0 else 1.0
            ex = q1[i, 0] if side == 0 else q2[i, 0]
            ey = q1[i, 1] if side == 0 else q2[i, 1]
            vx = sg * u[i, 0]
            vy = sg * u[i, 1]
            if (refined[i] & bit) != 0:
                continue
            for k in range(nt):
                t = 0.5 + k
                x = int(np.rint(ex + t * vx))
                y = int(np.rint(ey + t * vy))
                own[k] = 0 <= x < w and 0 <= y < h and labels[y, x] == lab[i]
                if k == 0 and not own[0]:
                    break
            if not own[0]:
                continue
            # the first sample that is neither of the class nor a single missing one between two of it
            stop = nt
            for k in range(nt):
                if not own[k] and not (k >= 1 and k + 1 < nt and own[k - 1] and own[k + 1]):
                    stop = k
                    break
            if stop >= max(own_min * width[i], 3.0):
                ext[side] = stop
        e1 = ext[0] if ln[i] + ext[0] <= top[i] else 0.0
        e2 = ext[1] if ln[i] + e1 + ext[1] <= top[i] else 0.0
        out[i, 0] = e1
        out[i, 1] = e2


# --------------------------------------------------------------------------------------------------------
# hidden ends (`detect.color._extend_hidden`)
# --------------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _npmax(a, b):
    """``np.maximum(a, b)`` of two floats (nan when either is)."""
    if a != a or b != b:
        return a + b
    return a if a >= b else b


@njit(cache=True, nogil=True, inline="always")
def _pixel(v, n):
    """The pixel index nearest to the coordinate `v` (round half to even, as ``np.rint``), within 0 .. n - 1."""
    return min(max(int(np.rint(v)), 0), n - 1)


@njit(cache=True, nogil=True)
def hidden_ends(e, v, u, q1, d, lab, reach, width, move0, labels, image, ts, lin, chain, dark, bright_min,
                bridge, cont, cont_min, resid_max, runs, fars, conts):
    """The axis samples past one end of every rod, as `detect.color._extend_hidden` reads them (the numpy
    version: `detect._color_reference.hidden_ends`, the same operations in the same order).

    e, v (M, 2): the ends and the unit directions out of the rod at them; u (M, 2): q2 - q1 normalised;
    q1, d (M, 2): the rods' first ends and q2 - q1; lab (M,) int64 classes; reach (M,): how far (px) an
    occluder may start; width (M,) px; move0 (M,) bool: the ends that may move (not refined as free);
    labels (H, W) uint8; image (H, W, 3) uint8 (read with `dark` or `cont`); ts (T,): the sample
    distances; lin (17,): the positions (share of d) where the rod's colour is read; chain: runs across
    touching objects and seams of up to `bridge` px (`_color_reference.close_runs`); dark: seams brighter
    than `bright_min` (the sum of B, G, R) are wall and end a run; cont: the rod's colour past the objects
    (`detect.color._continuation`; its run at least max(3, cont_min · w) samples, residual ≤ resid_max).

    Fills runs (M,) (the occluder's run, px, 0 where the end does not move), fars (M,) (distance to the end
    of a piece of the rod's class past the objects, 0 = none) and conts (M,) (the continuation's end, a
    sample index, 0 = none).
    """
    m = e.shape[0]
    nt = ts.shape[0]
    h, w = labels.shape
    xi = np.empty(nt, np.int64)
    yi = np.empty(nt, np.int64)
    lv = np.empty(nt, np.int64)
    occ = np.empty(nt, np.bool_)
    other = np.empty(nt, np.bool_)
    closed = np.empty(nt, np.bool_)
    wall_px = np.empty(nt, np.bool_)
    gap = np.empty(nt, np.bool_)
    prev = np.empty(nt, np.int64)
    good = np.empty(nt, np.bool_)
    vals = np.empty((lin.shape[0], 3))
    rodcol = np.empty(3)
    for i in range(m):
        li = lab[i]
        for j in range(nt):
            px = int(np.rint(e[i, 0] + ts[j] * v[i, 0]))
            py = int(np.rint(e[i, 1] + ts[j] * v[i, 1]))
            xi[j] = px
            yi[j] = py
            c = 0
            if px >= 0 and py >= 0 and px < w and py < h:
                c = labels[py, px]
            lv[j] = c
            other[j] = c != 0 and c != li
            occ[j] = other[j] and ts[j] <= reach[i]
        first = 0
        while first < nt and not occ[first]:
            first += 1
        if first == nt:
            first = 0
        started = occ[first] and first <= 1
        if chain:
            # close_runs(other, bridge) of the reference
            last = -1
            for j in range(nt):
                if other[j]:
                    last = j
                prev[j] = last
            nxt = nt
            for j in range(nt - 1, -1, -1):
                if other[j]:
                    nxt = j
                closed[j] = other[j] or (prev[j] >= 0 and nxt < nt and nxt - prev[j] - 1 <= bridge)
            for j in range(nt):
                wall_px[j] = False
                if dark and move0[i] and lv[j] == 0 and (closed[j] or (j < first and first <= 1 + bridge)):
                    yy = min(max(yi[j], 0), h - 1)
                    xx = min(max(xi[j], 0), w - 1)
                    bright = np.int32(image[yy, xx, 0]) + np.int32(image[yy, xx, 1]) + np.int32(image[yy, xx, 2])
                    wall_px[j] = bright > bright_min
                gap[j] = not (closed[j] and not wall_px[j])
            lead = 0
            for j in range(first + 1):
                if wall_px[j]:
                    lead += 1
            started = occ[first] and (first <= 1 or (first <= 1 + bridge and lead == 0))
        else:
            for j in range(nt):
                gap[j] = not occ[j]
        stop = nt
        for j in range(first, nt):
            if gap[j]:
                stop = j
                break
        run = float(stop - first) if started else 0.0
        # a rod that lies on the other object has it on both sides of its last pixels
        occluder = lv[first]
        nx = -u[i, 1]
        ny = u[i, 0]
        ix = e[i, 0] - 1.5 * v[i, 0]
        iy = e[i, 1] - 1.5 * v[i, 1]
        hw = 0.5 * _npmax(width[i], 2.0) + 2.0
        both = True
        for side in (-1.0, 1.0):
            s = side * hw
            px = int(np.rint(ix + s * nx))
            py = int(np.rint(iy + s * ny))
            ok = px >= 0 and py >= 0 and px < w and py < h
            both = both and ok and labels[min(max(py, 0), h - 1), min(max(px, 0), w - 1)] == occluder
        move = move0[i] and not both
        runs[i] = run if (move and run >= 2) else 0.0
        # a piece of the rod's class past the objects: from the occluder on, the samples of its class up to
        # the wall (two samples of background in a row), single background samples and other classes (the
        # blend of the rod's edge with the occluder) between them; at least FAR_OWN of them
        own_count = 0
        last_own = -1
        bg_run = 0
        for j in range(first, nt):
            if lv[j] == li:
                own_count += 1
                last_own = j
                bg_run = 0
            elif lv[j] == 0:
                bg_run += 1
                if bg_run >= 2:
                    break
            else:
                bg_run = 0
        far = started and move and own_count >= FAR_OWN and last_own + 1 < nt
        fars[i] = ts[last_own + 1] - 0.5 if far else 0.0
        conts[i] = 0.0
        if not (cont and started and move and run >= 2 and stop < nt):
            continue
        # the rod's colour: the median of its axis pixels of its class
        k = 0
        for q in range(lin.shape[0]):
            yy = _pixel(q1[i, 1] + lin[q] * d[i, 1], h)
            xx = _pixel(q1[i, 0] + lin[q] * d[i, 0], w)
            if labels[yy, xx] == li:
                for ch in range(3):
                    vals[k, ch] = image[yy, xx, ch]
                k += 1
        if k == 0:
            continue
        for ch in range(3):
            col = np.sort(vals[:k, ch])
            rodcol[ch] = col[k // 2] if k % 2 == 1 else (col[k // 2 - 1] + col[k // 2]) / 2.0
        off = 0.5 * _npmax(width[i], 2.0) + 3.0
        offx = off * nx
        offy = off * ny
        for j in range(nt):
            good[j] = False
            if j < stop or not (lv[j] == 0 or lv[j] == li):
                continue
            px_ = e[i, 0] + ts[j] * v[i, 0]
            py_ = e[i, 1] + ts[j] * v[i, 1]
            ya = _pixel(py_ + -1.0 * offy, h)
            xa = _pixel(px_ + -1.0 * offx, w)
            yb = _pixel(py_ + 1.0 * offy, h)
            xb = _pixel(px_ + 1.0 * offx, w)
            yc = min(max(yi[j], 0), h - 1)
            xc = min(max(xi[j], 0), w - 1)
            ll = 0.0
            dot = 0.0
            for ch in range(3):
                bg = 0.5 * (float(image[ya, xa, ch]) + float(image[yb, xb, ch]))
                line = rodcol[ch] - bg
                ll += line * line
            ll = _npmax(ll, 1.0)
            for ch in range(3):
                bg = 0.5 * (float(image[ya, xa, ch]) + float(image[yb, xb, ch]))
                line = rodcol[ch] - bg
                dot += (float(image[yc, xc, ch]) - bg) * line
            share = dot / ll
            rr = 0.0
            for ch in range(3):
                bg = 0.5 * (float(image[ya, xa, ch]) + float(image[yb, xb, ch]))
                line = rodcol[ch] - bg
                r = float(image[yc, xc, ch]) - bg - share * line
                rr += r * r
            resid = math.sqrt(rr)
            good[j] = share >= 0.5 and resid <= resid_max and math.sqrt(ll) >= resid_max and \
                math.isfinite(share)
        # single missing samples closed; the run of good samples from `stop`
        first_bad = nt
        for j in range(stop, nt):
            g = good[j] or (j >= 1 and j <= nt - 2 and good[j - 1] and good[j + 1])
            if not g:
                first_bad = j
                break
        need = _npmax(3.0, cont_min * _npmax(width[i], 2.0))
        if first_bad - stop >= need and first_bad < nt:
            conts[i] = float(first_bad)
