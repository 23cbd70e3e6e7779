"""Refining the keypoint detector's rods on the image: the centre line from profiles across the rod.

The network's ends scatter by a pixel or two across the rod (its axis angle is regressed at a stride-4
cell); the image pins the centre line down. For each rod (numpy, all rods of a frame at once):

1. **Colours**: the rod's colour is the median of the image along the middle 60 % of its axis, the
   background's the frame's local background (`local_background`: the frame shrunk 8 × and median
   filtered, so that the thin rods vanish from it) at the rod's centre. A rod whose colour is less than
   `min_contrast` (0–255 units) from the background is left alone.
2. **Profiles**: at `stations` points along the rod (20 % … 80 % of its length) the share f of the rod colour
   in the image (the projection of each colour on the line from the background to the rod colour, clipped
   to [0, 1]) across the rod, ± (w/2 + `margin`) px (6 px by default); its centroid is the centre line
   there. A profile counts only when it is clean: f below 0.25 at both ends (no other object beside the
   rod), above 0.5 in its middle (the rod is there), its area sum(f) ds between 0.5 and 1.6 widths.
3. **Line**: the offsets of the clean profiles (at least 2) are fitted by a straight line along the rod
   (least squares, then once more without the profiles more than max(0.75 px, 2.5 × the median residual)
   off; 2 profiles: their mean offset); each end moves across the rod by the line's offset there, unless
   that exceeds w/2 + 2 px. The positions along the axis (the rod's length) are left as the network gives
   them: on rendered frames the half-rise point of the colour along the axis lies up to several px past the
   true end for the dark rods (their shadow continues their colour), more than the network's error there.

With the frame's pixel labels from the palette's colour model (`detect.color.ColorDetector.classify`: 0
background, 1 + palette index), two checks of the network's rods against the image:

4. **Class** (`check_classes`): a rod whose middle carries its own label on at most 30 % of 15 samples and
   another label (a colour, or the background) on at least 50 % (60 % for the background) takes that label;
   the caller drops it where that is the background or a colour it does not report.
5. **Ends along the rod** (`refine_ends`): the end moves to where the run of the rod's label ends (plus
   the frame's median offset of the network's free ends beyond it), when that is at least 2.5 px farther
   out or 5 px farther in than the network's end and background follows; when another rod follows, the end
   may be hidden under it and is only clipped into that rod. This fixes the network's gross errors along
   the rod (an end carried ~10 px into a rod it touches, or stopped short), not its pixel-level noise: the
   labels are coarser than the network there.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["check_classes", "label_shares", "local_background", "refine_axis", "refine_ends"]

#: Shrink factor of `local_background`.
BG_FACTOR = 8


def local_background(image: np.ndarray, *, factor: int = BG_FACTOR, ksize: int = 9) -> np.ndarray:
    """The frame's background without its rods: (H/factor, W/factor, 3) float32, the frame shrunk by area
    averaging and median filtered (`ksize` × `ksize`).
    """
    import cv2

    h, w = image.shape[:2]
    small = cv2.resize(np.ascontiguousarray(image), (max(1, w // factor), max(1, h // factor)),
                       interpolation=cv2.INTER_AREA)
    return cv2.medianBlur(small, ksize).astype(np.float32)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (..., 3) of a (H, W, 3) image at (x, y) px (pixel centres at integers), and
    whether each point lies inside the image (outside points get the nearest edge's value).
    """
    h, w = img.shape[:2]
    inside = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    xc = np.clip(np.nan_to_num(x), 0, w - 1)
    yc = np.clip(np.nan_to_num(y), 0, h - 1)
    x0 = np.minimum(xc.astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(yc.astype(np.int64), max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (xc - x0)[..., None]
    fy = (yc - y0)[..., None]
    v = ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x1]
         + (1 - fx) * fy * img[y1, x0] + fx * fy * img[y1, x1])
    return v, inside


def _line_fit(t: np.ndarray, o: np.ndarray, wgt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, o ≈ a + b t over the points with wgt 1 (a mean where fewer than 3 points): a, b."""
    n = wgt.sum(1)
    st = (wgt * t).sum(1)
    so = (wgt * o).sum(1)
    stt = (wgt * t * t).sum(1)
    sto = (wgt * t * o).sum(1)
    den = n * stt - st * st
    line = (n >= 3) & (den > 1e-9)
    b = np.where(line, (n * sto - st * so) / np.where(line, den, 1.0), 0.0)
    a = np.where(n > 0, (so - b * st) / np.maximum(n, 1), 0.0)
    return a, b


def refine_axis(image: np.ndarray, p1: np.ndarray, p2: np.ndarray, width: np.ndarray, *, stations: int = 7,
                min_contrast: float = 10.0, margin: float = 6.0, background: np.ndarray | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the rods' ends across the rod onto the centre line the image shows (module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8 ndarray
        The frame (BGR).
    p1, p2 : (M, 2) float ndarray
        Ends, px.
    width : (M,) float ndarray
        Apparent widths, px (the network's; clipped to 3–20 px, NaN: 6 px).
    stations : int
        Profiles across each rod.
    min_contrast : float
        Least distance between the rod's colour and the background's, 0–255 units.
    margin : float
        Reach of the profiles beyond the rod's half width, px.
    background : ndarray, optional
        `local_background(image)`, when the caller has it.

    Returns
    -------
    p1, p2 : (M, 2) float64 ndarray
        The refined ends (new arrays).
    moved : (M,) bool ndarray
        The rods that moved.
    """
    p1 = np.array(p1, dtype=np.float64)
    p2 = np.array(p2, dtype=np.float64)
    if p1.ndim != 2 or p1.shape[1:] != (2,) or p2.shape != p1.shape:
        raise ValueError(f"p1, p2: must both be (M, 2), got {p1.shape} and {p2.shape}")
    width = np.asarray(width, dtype=np.float64)
    if width.shape != (len(p1),):
        raise ValueError(f"width: must be ({len(p1)},), got {width.shape}")
    m = len(p1)
    moved = np.zeros(m, bool)
    if m == 0:
        return p1, p2, moved
    if stations < 2:
        raise ValueError(f"stations: must be >= 2, got {stations!r}")
    img = image.astype(np.float32)
    bgi = local_background(image) if background is None else background
    factor = image.shape[1] / bgi.shape[1], image.shape[0] / bgi.shape[0]

    def bg_at(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _bilinear(bgi, (x + 0.5) / factor[0] - 0.5, (y + 0.5) / factor[1] - 0.5)[0]

    seg = p2 - p1
    length = np.linalg.norm(seg, axis=1)
    u = seg / np.maximum(length, 1e-9)[:, None]
    nrm = np.stack([-u[:, 1], u[:, 0]], 1)
    w = np.clip(np.nan_to_num(width, nan=6.0), 3.0, 20.0)
    # 1. colours
    fr = np.linspace(0.2, 0.8, 13)
    pts = p1[:, None] + fr[None, :, None] * seg[:, None]
    col, inside = _bilinear(img, pts[..., 0], pts[..., 1])
    col = np.where(inside[..., None], col, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a rod whose middle lies outside the frame: NaN
        rodc = np.nanmedian(col, axis=1) if inside.any() else np.full((m, 3), np.nan)
    cen = (p1 + p2) / 2
    d = rodc - bg_at(cen[:, 0], cen[:, 1])
    dd = (d * d).sum(1)
    ok = (length >= 8.0) & np.isfinite(dd) & (dd >= min_contrast ** 2)
    if not ok.any():
        return p1, p2, moved
    d = np.where(ok[:, None], d, 0.0)
    dd = np.where(ok, dd, 1.0)
    # 2. profiles across the rod
    st = np.linspace(0.2, 0.8, stations)
    half = w / 2 + margin
    s = np.linspace(-1.0, 1.0, 33)
    k_mid = slice(14, 19)  # |s| <= 0.125
    centre_pts = p1[:, None] + st[None, :, None] * seg[:, None]  # (M, S, 2)
    q = centre_pts[:, :, None] + (s[None, None, :, None] * half[:, None, None, None]) * nrm[:, None, None]
    c, inside = _bilinear(img, q[..., 0], q[..., 1])
    f = np.clip(((c - bg_at(q[..., 0], q[..., 1])) * d[:, None, None]).sum(-1) / dd[:, None, None], 0.0, 1.0)
    ds = (2 * half / (len(s) - 1))[:, None]
    fsum = f.sum(-1)
    area = fsum * ds
    off = (f * s[None, None] * half[:, None, None]).sum(-1) / np.maximum(fsum, 1e-9)
    clean = (inside.all(-1) & (f[..., :3].max(-1) < 0.25) & (f[..., -3:].max(-1) < 0.25)
             & (f[..., k_mid].min(-1) > 0.5) & (area > 0.5 * w[:, None]) & (area < 1.6 * w[:, None]))
    clean &= ok[:, None]
    # 3. the centre line: a robust straight-line fit of the offsets along the rod
    t = st[None] * length[:, None]
    wgt = clean.astype(np.float64)
    a, b = _line_fit(t, off, wgt)
    res = np.abs(off - (a[:, None] + b[:, None] * t))
    med = np.array([np.median(r[k]) if k.any() else 0.0 for r, k in zip(res, clean, strict=True)])
    good = clean & (res < np.maximum(0.75, 2.5 * med)[:, None])
    again = (good.sum(1) >= 2) & (good.sum(1) < clean.sum(1))
    if again.any():
        a2, b2 = _line_fit(t, off, good.astype(np.float64))
        a = np.where(again, a2, a)
        b = np.where(again, b2, b)
    o1 = a
    o2 = a + b * length
    move = (clean.sum(1) >= 2) & (np.maximum(np.abs(o1), np.abs(o2)) <= w / 2 + 2.0)
    p1[move] += o1[move, None] * nrm[move]
    p2[move] += o2[move, None] * nrm[move]
    moved[move] = True
    return p1, p2, moved


#: Label of `_labels_at` outside the image.
OUTSIDE = 255


def _labels_at(labels: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Labels (uint8) of the pixels nearest to (x, y) px; 255 outside the image (and at NaN)."""
    h, w = labels.shape
    xi = np.rint(np.nan_to_num(x, nan=-1.0)).astype(np.int64)
    yi = np.rint(np.nan_to_num(y, nan=-1.0)).astype(np.int64)
    inside = (xi >= 0) & (yi >= 0) & (xi < w) & (yi < h)
    v = labels[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
    return np.where(inside, v, OUTSIDE).astype(np.uint8)



def label_shares(labels: np.ndarray, p1: np.ndarray, p2: np.ndarray, *, samples: int = 15, lo: float = 0.2,
                 hi: float = 0.8) -> np.ndarray:
    """Share of each pixel label along the middle of each rod.

    Parameters
    ----------
    labels : (H, W) uint8 ndarray
        Pixel classes of the frame (`detect.color.ColorDetector.classify`: 0 background, 1 + palette
        index otherwise).
    p1, p2 : (M, 2) float ndarray
        Ends, px.
    samples : int
        Points on the axis between the fractions `lo` and `hi` of its length.

    Returns
    -------
    (M, 256) float64 ndarray
        Per rod, the share of its samples that carry each label (255: outside the image).
    """
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    t = np.linspace(lo, hi, samples)
    q = p1[:, None] + t[None, :, None] * (p2 - p1)[:, None]
    lb = _labels_at(labels, q[..., 0], q[..., 1]).astype(np.int64)  # (M, S)
    out = np.zeros((len(p1), 256))
    np.add.at(out, (np.repeat(np.arange(len(p1)), samples), lb.ravel()), 1.0 / samples)
    return out


def check_classes(labels: np.ndarray, p1: np.ndarray, p2: np.ndarray, label: np.ndarray, allowed: np.ndarray, *,
                  own_max: float = 0.3, other_min: float = 0.5, background_min: float = 0.6) -> np.ndarray:
    """The pixel label each rod should carry: its own, unless the pixels along its middle say clearly that
    it is something else — its own label on at most `own_max` of the samples of `label_shares` and one
    label of `allowed` on at least `other_min` of them (`background_min` for the background, label 0).

    Parameters
    ----------
    labels : (H, W) uint8 ndarray
        Pixel classes (`label_shares`).
    p1, p2 : (M, 2) float ndarray
        Ends, px.
    label : (M,) int ndarray
        Each rod's pixel label (1 + palette index; 0 or negative: no check).
    allowed : (K,) int ndarray
        Labels a rod may change to (0: the background).

    Returns
    -------
    (M,) int64 ndarray
        The label of each rod (`label` where it stays).
    """
    label = np.asarray(label, dtype=np.int64)
    allowed = np.asarray(allowed, dtype=np.int64).reshape(-1)
    if len(label) == 0 or len(allowed) == 0:
        return label.copy()
    sh = label_shares(labels, p1, p2)
    own = sh[np.arange(len(label)), np.clip(label, 0, 255)]
    need = np.where(allowed == 0, background_min, other_min)
    excess = sh[:, allowed] - need[None, :]
    excess[allowed[None, :] == label[:, None]] = -np.inf
    best = allowed[np.argmax(excess, axis=1)]
    flip = (label > 0) & (own <= own_max) & (excess.max(axis=1) >= 0)
    return np.where(flip, best, label)


def refine_ends(labels: np.ndarray, p1: np.ndarray, p2: np.ndarray, label: np.ndarray, *, reach: float = 32.0,
                step: float = 0.5, min_move: float = 2.5, min_move_in: float = 5.0, gap: float = 1.5,
                after: float = 3.0, min_share: float = 0.5, calibrate: bool = True,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the rods' ends along the rod to where the pixels of its colour end (module docstring, step 5:
    the network's ends are off by ~10 px along the rod for 5–8 % of the rods, carried into a rod they touch
    or stopped short; docs/keypoint.md).

    For each end, the pixel labels on the axis within ± `reach` of the end (every `step` px): the run of the
    rod's own label (gaps up to `gap` px closed) that holds the end, or else the nearest one inside it, ends
    at t_f. When background follows (at least 60 % of the next `after` px) the end is free and moves to
    t_f + b; when another rod follows, the end may lie hidden under it and is only clipped into [t_f, the far
    edge of that rod + b]. b (`calibrate`) is the median over the frame's free ends of the network's end
    beyond t_f (0 with fewer than 10; at most ± 5 px): where the image is blurred the colour's run stops a
    little short of the end. An end moves out only by at least `min_move` px and in by at least
    `min_move_in` px (the network is better than the labels at the pixel level; on real frames the colour
    model often stops short of the tip, so the bar is higher inwards), and not at all when the run reaches
    the end of the window, the window leaves the image, or less than `min_share` of the rod's middle carries
    its label.

    Parameters
    ----------
    labels : (H, W) uint8 ndarray
        Pixel classes (`label_shares`).
    p1, p2 : (M, 2) float ndarray
        Ends, px.
    label : (M,) int ndarray
        Each rod's pixel label (1 + palette index; a negative value: left alone).

    Returns
    -------
    p1, p2 : (M, 2) float64 ndarray
        The ends (new arrays).
    kind : (M, 2) int8 ndarray
        Per end: 0 not moved, 1 moved as a free end, 2 moved against an occluder.
    """
    p1 = np.array(p1, dtype=np.float64)
    p2 = np.array(p2, dtype=np.float64)
    label = np.asarray(label, dtype=np.int64)
    m = len(p1)
    kind = np.zeros((m, 2), np.int8)
    if m == 0:
        return p1, p2, kind
    seg = p2 - p1
    length = np.linalg.norm(seg, axis=1)
    u = seg / np.maximum(length, 1e-9)[:, None]
    cen = (p1 + p2) / 2
    share = label_shares(labels, p1, p2, samples=13)[np.arange(m), np.clip(label, 0, 255)]
    ok = (label > 0) & (length >= 8.0) & (share >= min_share)
    # both ends at once: rows 0..m-1 the p1 ends (outward -u), m..2m-1 the p2 ends (+u)
    uo = np.concatenate([-u, u])
    c2 = np.concatenate([cen, cen])
    te = np.concatenate([length, length]) / 2
    lab2 = np.concatenate([label, label])
    s = np.arange(-round(reach / step), round(reach / step) + 1) * step
    j_e = len(s) // 2
    t = te[:, None] + s[None, :]  # (2M, T) distance from the centre, outward
    q = c2[:, None] + t[..., None] * uo[:, None]
    lb = _labels_at(labels, q[..., 0], q[..., 1]).astype(np.int64)
    lb[t < 0] = OUTSIDE
    own = lb == lab2[:, None]
    n, nt = own.shape
    idx = np.broadcast_to(np.arange(nt), (n, nt))
    last = np.maximum.accumulate(np.where(own, idx, -1), axis=1)  # last own sample at or before j
    nxt = np.minimum.accumulate(np.where(own, idx, nt)[:, ::-1], axis=1)[:, ::-1]  # next at or after j
    g = int(round(gap / step))
    filled = own | ((last >= 0) & (nxt < nt) & (nxt - last - 1 <= g))
    rows = np.arange(n)
    # A: the end lies on the run: its outer end; B: outside: the nearest own sample inside
    not_filled = ~filled
    not_filled[:, :j_e + 1] = False
    first_gap = np.where(not_filled.any(1), np.argmax(not_filled, axis=1), nt)
    j_a = first_gap - 1
    j_b = last[:, j_e]
    on = filled[:, j_e]
    j = np.where(on, j_a, j_b)
    good = np.concatenate([ok, ok]) & (j >= 0) & np.where(on, first_gap < nt, True)
    nb = int(round(after / step))
    jj = np.clip(j, 0, nt - 1)
    win = np.clip(jj[:, None] + 1 + np.arange(nb)[None], 0, nt - 1)
    aft = lb[rows[:, None], win]
    good &= (jj + nb < nt) & ~(aft == OUTSIDE).any(1)
    tf = t[rows, jj]
    free = (aft == 0).mean(1) >= 0.6
    # occluder: the run of other rods' labels after t_f
    stop = (lb == 0) | (lb == OUTSIDE) | own
    stop &= idx > jj[:, None]
    k = np.where(stop.any(1), np.argmax(stop, axis=1), nt)
    occ_end = np.where(k - 1 > jj, t[rows, np.clip(k - 1, 0, nt - 1)], tf)
    # where the colour's run ends against the background may lie a little inside the true end (a blurred
    # image): the offset is the median over the frame's free ends (at least 10) of the network's end beyond
    # the run's (the network has no such bias), at most ± 5 px
    cal = good & free
    bias = float(np.clip(np.median(te[cal] - tf[cal]), -5.0, 5.0)) if calibrate and cal.sum() >= 10 else 0.0
    tnew = np.where(free, tf + bias, np.clip(te, tf, np.maximum(occ_end, tf) + max(bias, 0.0)))
    move = good & np.where(tnew < te, te - tnew >= min_move_in, tnew - te >= min_move)
    new = c2 + np.where(move, tnew, te)[:, None] * uo
    p1 = np.where(move[:m, None], new[:m], p1)
    p2 = np.where(move[m:, None], new[m:], p2)
    kind[:, 0] = np.where(move[:m], np.where(free[:m], 1, 2), 0)
    kind[:, 1] = np.where(move[m:], np.where(free[m:], 1, 2), 0)
    return p1, p2, kind
