"""Learn a palette's colour models from a few frames with known rods (``rodtrack palette learn``).

Given frames and the rods in them (hand-corrected CSV rods, or the renderer's truth), the pixels near each
rod's axis are samples of its colour and the pixels far from every rod samples of the background. Gaussian
mixtures in CIELAB are fitted to both (EM, k-means++ start, fixed seed), with the samples' brightness
varied by ±8 % so that the classes cover small exposure changes (the detector's wall gains handle larger
ones). A first detection pass with the new models on the same frames then measures what only detection
can: each colour's apparent width, the longest rod, the region where rods appear, and the systematic offset
between the detector's rods and the reference rods (an annotation convention, or a lighting edge).

Fields written (docs/detection.md):

- colour ``extra``: ``lab_gmm`` {means (k, 3), covariances (k, 3, 3), weights (k,)} in CIELAB (L 0–100),
  ``width_px`` (median apparent width), ``samples`` (pixels fitted);
- palette ``extra["background"]``: ``lab_gmm``, ``wall_rgb`` (the wall colour at the learned exposure),
  ``priors`` (per colour and background, the share of the frame), ``max_mahalanobis`` (the outlier
  distance of the classifier that detects best on the learning frames, of `MAHALANOBIS`);
- palette ``extra["geometry"]``: ``max_length_px``, ``roi`` (polygon, px), ``bias_px`` {shift [dx, dy],
  linear (2 x 2: the reference rods' frame is linear @ p + shift), end (px along the rods: free and carried
  ends), end_stopped (the same for ends stopped at an object), tips (end learned on the capsules' tips,
  `aspect`, or on the silhouette's ends)};
- palette ``extra["learned"]``: frames, number of rods, and the detection metrics on the learning frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from detect._colormodel import MODEL_KEY, ColorModel, Gaussians, bgr_to_lab
from tracker.config import Color, ConfigError, Palette
from tracker.store import Table

__all__ = ["fit_gmm", "fit_offset", "learn_palette", "pick_distance", "rod_pixel_samples"]

#: Brightness factors applied to the samples before fitting.
AUGMENT = (0.92, 1.0, 1.08)
#: Outlier distances (standard deviations) of the pixel classifier tried on the learning frames.
MAHALANOBIS = (4.5, 6.0, 8.0, 11.0)
#: Matched rods from which the offset between detected and reference rods is a similarity (scale, rotation
#: and shift; below it a shift): the hand rods of ../shared/realdata are 0.2 % larger about the image centre.
SIMILARITY_RODS = 100
#: Largest scale change or rotation (1 %, 0.01 rad) of that similarity; a larger one is a shift alone.
MAX_SIMILARITY = 0.01
#: Fewest matched ends stopped at an object for their own end offset (``bias_px.end_stopped``): their offsets
#: spread widely (quartiles about 2 px apart), and 100 put the median within about ±0.15 px (one rendered
#: frame's 42 read +1.2 px where three frames' 143 read -0.9 px). With fewer every end takes ``end``.
STOPPED_ENDS = 100


# --------------------------------------------------------------------------------------------------------
# Gaussian mixtures
# --------------------------------------------------------------------------------------------------------
def fit_gmm(x: np.ndarray, k: int, *, seed: int = 0, iterations: int = 80, reg: float = 0.5,
            max_samples: int = 20000) -> Gaussians:
    """Fit a Gaussian mixture with full covariances by EM.

    Parameters
    ----------
    x : (N, 3) float ndarray
        Samples (CIELAB).
    k : int
        Components (fewer when there are few samples: at least 30 samples a component).
    seed : int
        Seed of the subsample and the k-means++ start.
    iterations : int
        EM iterations (stops earlier when the log-likelihood settles).
    reg : float
        Added to the covariance diagonals (variance units), keeps components from collapsing onto the
        quantised values of a JPEG.
    max_samples : int
        Samples used at most (a random subset).

    Returns
    -------
    Gaussians

    Raises
    ------
    ValueError
        Fewer than 10 samples.
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    if len(x) < 10:
        raise ValueError(f"fit_gmm: needs at least 10 samples, got {len(x)}")
    rng = np.random.default_rng(seed)
    if len(x) > max_samples:
        x = x[rng.choice(len(x), max_samples, replace=False)]
    n = len(x)
    k = max(1, min(int(k), n // 30))
    centres = [x[rng.integers(n)]]
    for _ in range(k - 1):
        d2 = np.min(np.sum((x[:, None, :] - np.array(centres)[None]) ** 2, axis=-1), axis=1)
        if d2.sum() <= 0:
            break
        centres.append(x[rng.choice(n, p=d2 / d2.sum())])
    k = len(centres)
    means = np.array(centres)
    covs = np.repeat((np.cov(x.T) / k + reg * np.eye(3))[None], k, axis=0)
    weights = np.full(k, 1.0 / k)
    prev = -np.inf
    for _ in range(iterations):
        g = Gaussians(means, covs, weights)
        logp, _ = g.component_terms(x)
        m = logp.max(axis=1, keepdims=True)
        r = np.exp(logp - m)
        tot = r.sum(axis=1, keepdims=True)
        ll = float(np.mean(np.log(tot[:, 0]) + m[:, 0]))
        r /= tot
        nk = r.sum(axis=0) + 1e-9
        weights = nk / n
        means = (r.T @ x) / nk[:, None]
        for j in range(k):
            dlt = x - means[j]
            covs[j] = (r[:, j, None] * dlt).T @ dlt / nk[j] + reg * np.eye(3)
        if abs(ll - prev) < 1e-5:
            break
        prev = ll
    keep = weights > 1e-4
    return Gaussians(means[keep], covs[keep], weights[keep])


# --------------------------------------------------------------------------------------------------------
# samples from known rods
# --------------------------------------------------------------------------------------------------------
def _distance_maps(shape: tuple[int, int], p1: np.ndarray, p2: np.ndarray, *, reach: float):
    """Per pixel: distance to the nearest rod axis segment (px), that rod's index, the distance to the
    second nearest, and the position along the nearest axis (px from its nearer end, negative outside).
    Only pixels within `reach` of some segment are computed (the rest are inf / -1).
    """
    h, w = shape
    d1 = np.full((h, w), np.inf)
    d2 = np.full((h, w), np.inf)
    arg = np.full((h, w), -1, np.int64)
    along = np.full((h, w), -np.inf)
    for i, (a, b) in enumerate(zip(p1, p2, strict=True)):
        x0 = int(max(0, math.floor(min(a[0], b[0]) - reach)))
        x1 = int(min(w, math.ceil(max(a[0], b[0]) + reach) + 1))
        y0 = int(max(0, math.floor(min(a[1], b[1]) - reach)))
        y1 = int(min(h, math.ceil(max(a[1], b[1]) + reach) + 1))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        d = b - a
        ln = float(np.hypot(*d))
        u = d / ln if ln > 0 else np.array([1.0, 0.0])
        t = (xx - a[0]) * u[0] + (yy - a[1]) * u[1]
        tc = np.clip(t, 0.0, ln)
        dist = np.hypot(xx - a[0] - tc * u[0], yy - a[1] - tc * u[1])
        edge = np.minimum(t, ln - t)
        b1, b2, ar, al = d1[y0:y1, x0:x1], d2[y0:y1, x0:x1], arg[y0:y1, x0:x1], along[y0:y1, x0:x1]
        closer = dist < b1
        b2[...] = np.where(closer, b1, np.minimum(b2, dist))
        ar[...] = np.where(closer, i, ar)
        al[...] = np.where(closer, edge, al)
        b1[...] = np.minimum(b1, dist)
    return d1, arg, d2, along


def rod_pixel_samples(image: np.ndarray, rods: Table, ncolors: int, *, core: float = 1.5, clear: float = 7.0,
                      background: float = 10.0, end_margin: float = 3.0, max_background: int = 40000,
                      region: np.ndarray | None = None, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    """BGR samples of every colour near the axes of known rods, and of the background far from them.

    Parameters
    ----------
    image : (H, W, 3) uint8 ndarray, BGR
    rods : Table
        color (palette index), x1, y1, x2, y2 (px); a ``visible`` column, when present, drops rods less
        than 80 % visible from the colour samples (they still shield their pixels from the background).
    ncolors : int
        Palette size.
    core : float
        Largest distance from the axis of a colour sample, px.
    clear : float
        Smallest distance of a colour sample from any other rod's axis, px (no overlaps).
    background : float
        Smallest distance of a background sample from every rod's axis, px.
    end_margin : float
        Colour samples keep this far from the rod's ends, px.
    max_background : int
        Background samples kept at most (a random subset).
    region : (H, W) bool ndarray, optional
        Background samples only inside it (where rods can be: clutter outside the box would otherwise
        teach the background model the colours of dark rods).
    seed : int

    Returns
    -------
    colors : list of (n_k, 3) float ndarray
        BGR samples per palette colour.
    background : (m, 3) float ndarray
        BGR background samples.
    """
    p1 = np.column_stack([rods["x1"], rods["y1"]]).astype(np.float64)
    p2 = np.column_stack([rods["x2"], rods["y2"]]).astype(np.float64)
    color = np.asarray(rods["color"]).astype(np.int64)
    vis = np.asarray(rods["visible"], dtype=np.float64) if "visible" in rods else np.ones(len(color))
    d1, arg, d2, along = _distance_maps(image.shape[:2], p1, p2, reach=background + 1)
    out = []
    for k in range(ncolors):
        good = np.zeros(len(color) + 1, bool)
        good[:-1] = (color == k) & (vis >= 0.8)
        m = (d1 <= core) & (d2 >= clear) & (along >= end_margin) & good[arg]
        out.append(image[m].astype(np.float64))
    bgm = d1 > background
    if region is not None:
        bgm &= region
    bg = image[bgm].astype(np.float64)
    rng = np.random.default_rng(seed)
    if len(bg) > max_background:
        bg = bg[rng.choice(len(bg), max_background, replace=False)]
    return out, bg


def _augment(bgr: np.ndarray) -> np.ndarray:
    return np.concatenate([np.clip(bgr * f, 0, 255) for f in AUGMENT])


def _match(t1, t2, d1, d2, gate):
    """Hungarian matching on the symmetric endpoint distance (the DESIGN.md definition)."""
    if len(t1) == 0 or len(d1) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    same = np.linalg.norm(t1[:, None] - d1[None], axis=-1) + np.linalg.norm(t2[:, None] - d2[None], axis=-1)
    swap = np.linalg.norm(t1[:, None] - d2[None], axis=-1) + np.linalg.norm(t2[:, None] - d1[None], axis=-1)
    dist = np.minimum(same, swap) / 2
    cost = np.where(dist <= gate, dist, 1e9)
    i, j = linear_sum_assignment(cost)
    ok = cost[i, j] < 1e9
    return i[ok], j[ok]


def _measure(det, frames: Sequence[np.ndarray], rods: Sequence[Table], tracked: Sequence[int]):
    """Detect the learning frames and match the rods (visible >= 0.5) of each tracked colour.

    Returns per colour the matched detections' widths; the matches, (M, 4, 2): the rod's ends and the
    detection's, in the same order; each match's frame index; whether the detection's ends (in that order)
    stopped at an object, (M, 2) bool (`ColorDetector._detect`); and (hits, rods, detections).
    """
    widths: list[list[float]] = [[] for _ in range(len(det.palette))]
    pairs, frame_of, stopped = [], [], []
    n_truth = n_hit = n_det = 0
    for fi, (img, t) in enumerate(zip(frames, rods, strict=True)):
        found, ends = det._detect(img)
        c = np.asarray(t["color"]).astype(np.int64)
        tp1 = np.column_stack([t["x1"], t["y1"]]).astype(np.float64)
        tp2 = np.column_stack([t["x2"], t["y2"]]).astype(np.float64)
        vis = np.asarray(t["visible"], dtype=np.float64) if "visible" in t else np.ones(len(c))
        n_truth += int(np.sum(np.isin(c, list(tracked)) & (vis >= 0.5)))
        n_det += int(np.sum(np.isin(np.asarray(found["color"]), list(tracked))))
        for k in tracked:
            tr = np.nonzero((c == k) & (vis >= 0.5))[0]
            dr = np.nonzero(found["color"] == k)[0]
            d1 = np.column_stack([found["x1"][dr], found["y1"][dr]]).astype(np.float64)
            d2 = np.column_stack([found["x2"][dr], found["y2"][dr]]).astype(np.float64)
            ia, ib = _match(tp1[tr], tp2[tr], d1, d2, 5.0)
            n_hit += len(ia)
            for a, b in zip(ia, ib, strict=True):
                t1, t2, b1, b2 = tp1[tr[a]], tp2[tr[a]], d1[b], d2[b]
                s1, s2 = ends[dr[b]]
                same = np.linalg.norm(t1 - b1) + np.linalg.norm(t2 - b2)
                if same > np.linalg.norm(t1 - b2) + np.linalg.norm(t2 - b1):
                    b1, b2, s1, s2 = b2, b1, s2, s1
                if np.linalg.norm(t2 - t1) < 1e-6:
                    continue
                widths[k].append(float(found["width"][dr[b]]))
                pairs.append((t1, t2, b1, b2))
                frame_of.append(fi)
                stopped.append((s1, s2))
    return (widths, np.array(pairs).reshape(-1, 4, 2), np.array(frame_of, np.int64),
            np.array(stopped, bool).reshape(-1, 2), (n_hit, n_truth, n_det))


def fit_offset(pairs: np.ndarray, frame_of: np.ndarray, *, centre: np.ndarray,
               stopped: np.ndarray | None = None) -> dict[str, Any] | None:
    """The offset between detected and reference rods (an annotation convention): a similarity
    p -> L p + shift (L a scale and a rotation, ``linear``) fitted by least squares to the rods' centres
    across the rods (their normal components; along a rod the ends decide), or a shift alone with fewer than
    `SIMILARITY_RODS` rods, where the rods do not determine the similarity, or where it would change the
    scale or turn by more than `MAX_SIMILARITY`; then the end offset along the rods after it, the median over
    the frames of each frame's median (> 0 lengthens; the rods of one frame may be marked to another
    convention), of the free and carried ends (``end``) and of those stopped at an object (``end_stopped``,
    with `STOPPED_ENDS` of them or more and some of the others; else ``end`` is of every end: the detector
    leaves such an end at its class's last pixels, and a person marks where the rod meets the object or goes
    under it).

    pairs : (M, 4, 2) reference ends and detected ends (as `_measure` gives them); frame_of : (M,) frame index;
    centre : (2,) the image centre, px (the fit's origin); stopped : (M, 2) bool, the detected ends stopped
    at an object (None: no end is). Returns {shift, linear, end, end_stopped (only when measured),
    end_by_frame (frame index -> that frame's median of the ends ``end`` is of, frames with 10 or more)}
    or None when the rods' directions do not determine it (fewer than 20 rods, or nearly all parallel).
    """
    if len(pairs) < 20:
        return None
    t1, t2, b1, b2 = pairs[:, 0], pairs[:, 1], pairs[:, 2], pairs[:, 3]
    u = (t2 - t1) / np.linalg.norm(t2 - t1, axis=1, keepdims=True)
    nv = np.column_stack([-u[:, 1], u[:, 0]])
    p = (b1 + b2) / 2 - centre
    # n . (L p + t - q) with L = I + [[a, -b], [b, a]]: a (n . p) + b (n . (-p_y, p_x)) + n . t - n . (q - p),
    # the first two columns scaled to the rods' spread about the centre (a well-conditioned design)
    r = max(float(np.max(np.abs(p))), 1.0)
    design = np.column_stack([np.sum(nv * p, axis=1) / r, (nv[:, 1] * p[:, 0] - nv[:, 0] * p[:, 1]) / r, nv])
    target = np.sum(nv * ((t1 + t2) / 2 - centre - p), axis=1)
    a = b = 0.0
    sol = None
    if len(pairs) >= SIMILARITY_RODS and np.linalg.cond(design.T @ design) < 1e3:
        sol = np.linalg.lstsq(design, target, rcond=None)[0]
        a, b = sol[0] / r, sol[1] / r
        if max(abs(a), abs(b)) > MAX_SIMILARITY:
            # rods in a small patch fit a scale that holds only there: a shift alone
            sol = None
            a = b = 0.0
    if sol is None:
        if np.linalg.cond(design[:, 2:].T @ design[:, 2:]) >= 1e3:
            return None
        sol = np.linalg.lstsq(design[:, 2:], target, rcond=None)[0]
    lin = np.array([[1.0 + a, 0.0 - b], [b, 1.0 + a]])
    shift = sol[-2:] + centre - lin @ centre
    # the end offsets of the mapped detections
    m1 = b1 @ lin.T + shift
    m2 = b2 @ lin.T + shift
    ends = np.concatenate([np.sum((m1 - t1) * u, axis=1), np.sum((t2 - m2) * u, axis=1)])
    fr = np.concatenate([frame_of, frame_of])
    stop = np.zeros(len(ends), bool) if stopped is None else np.concatenate([stopped[:, 0], stopped[:, 1]])
    # the stopped ends have an offset of their own only when there are enough of them (else `end` moves
    # them too, and is measured on them too)
    own = stop.sum() >= STOPPED_ENDS and (~stop).any()
    other = ~stop if own else np.ones(len(ends), bool)
    end, by_frame = _frames_median(ends[other], fr[other])
    out = {"shift": [round(float(v), 3) for v in shift],
           "linear": [[round(float(v), 6) for v in row] for row in lin],
           "end": round(end, 3), "end_by_frame": {f: round(v, 3) for f, v in by_frame.items()}}
    if own:
        out["end_stopped"] = round(_frames_median(ends[stop], fr[stop])[0], 3)
    return out


def _frames_median(values: np.ndarray, frame: np.ndarray) -> tuple[float, dict[int, float]]:
    """The median over the frames of each frame's median (frames with 10 values or more; all values pooled
    when no frame has that many), and those medians.
    """
    by_frame = {int(f): float(np.median(values[frame == f])) for f in np.unique(frame) if np.sum(frame == f) >= 10}
    return (float(np.median(list(by_frame.values()))) if by_frame else float(np.median(values))), by_frame


# --------------------------------------------------------------------------------------------------------
# learning
# --------------------------------------------------------------------------------------------------------
def _hull(rods: Sequence[Table], margin: float) -> np.ndarray | None:
    """Convex hull (K, 2) of every known rod's ends, grown by `margin` px; None if margin <= 0."""
    if margin <= 0:
        return None
    p = np.concatenate([np.column_stack([t[a], t[b]]) for t in rods for a, b in (("x1", "y1"), ("x2", "y2"))])
    p = p.astype(np.float32)
    if len(p) < 3:
        return None
    hull = cv2.convexHull(p).reshape(-1, 2).astype(np.float64)
    centre = hull.mean(axis=0)
    r = np.linalg.norm(hull - centre, axis=1, keepdims=True)
    return centre + (hull - centre) * (r + margin) / np.maximum(r, 1e-9)


def pick_distance(distances: Sequence[float], f1: Sequence[float], rods: int) -> float:
    """The classifier's outlier distance from the F1 of detection with each on the learning frames: the widest
    within one standard error, sqrt(F1 (1 - F1) / rods), of the best. A few frames tell the distances apart
    only to about that, and the learned classes are fitted to core pixels only, so unseen frames need the
    wider one.
    """
    top = max(f1)
    se = math.sqrt(max(top * (1.0 - top), 0.0) / max(rods, 1))
    return float(max(d for d, f in zip(distances, f1, strict=True) if f >= top - se))


def learn_palette(frames: Sequence[np.ndarray], rods: Sequence[Table], *, palette: Palette,
                  components: int = 2, background_components: int = 10, roi_margin: float = 40.0,
                  seed: int = 0, aspect: float | Sequence[float] | None = None) -> Palette:
    """Fit the colour models (and the detection geometry) of `palette` from frames with known rods.

    Parameters
    ----------
    frames : sequence of (H, W, 3) uint8 ndarray
        BGR frames of one camera.
    rods : sequence of Table
        Per frame the known rods: color (palette index), x1, y1, x2, y2 (px); optional ``visible``.
    palette : tracker.config.Palette
        Names, rgb, tracked and rodtype are kept; learned fields are replaced.
    components : int
        Gaussian components per colour.
    background_components : int
        Gaussian components of the background.
    roi_margin : float
        The learned region is the convex hull of the known rods grown by this many px; 0 or less: none.
    seed : int
    aspect : float or sequence of float, optional
        The rods' aspect ratios, as `detect.color.ColorDetector` takes them, when the palette is for
        detection of the capsules' tips (``rodtrack detect --tips``; the rods are then tips too, as in
        ``/truth/detections``): the detection passes that choose the outlier distance and measure the
        geometry run with them, and the end offset is marked ``tips`` (the detector applies it only to ends
        of the kind it was learned on: without it, the offset of silhouette ends from tips is about
        −0.8 px on the mixture's frames, which `aspect` then corrected a second time).

    Returns
    -------
    tracker.config.Palette
        With ``lab_gmm`` and ``width_px`` per colour and ``background``, ``geometry``, ``learned`` fields.

    Raises
    ------
    ValueError
        No frames, frames and rods of different counts, a colour index outside the palette, or a colour
        with too few samples (say which).
    """
    from detect.color import ColorDetector, estimate_wall

    if len(frames) == 0:
        raise ValueError("learn_palette: needs at least one frame")
    if len(frames) != len(rods):
        raise ValueError(f"learn_palette: {len(frames)} frames but {len(rods)} rod tables")
    n = len(palette)
    hull = _hull(rods, roi_margin)
    samples: list[list[np.ndarray]] = [[] for _ in range(n)]
    bgs = []
    area = np.zeros(n)
    total_px = 0.0
    for fi, (img, t) in enumerate(zip(frames, rods, strict=True)):
        if not (isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8):
            raise ValueError(f"learn_palette: frame {fi} must be an (H, W, 3) uint8 BGR array")
        for col in ("color", "x1", "y1", "x2", "y2"):
            if col not in t:
                raise ValueError(f"learn_palette: rods of frame {fi} lack column '{col}'")
        c = np.asarray(t["color"]).astype(np.int64)
        if len(c) and (c.min() < 0 or c.max() >= n):
            raise ValueError(f"learn_palette: rods of frame {fi} have colour indices outside the palette (0-{n - 1})")
        region = None
        if hull is not None:
            region = np.zeros(img.shape[:2], np.uint8)
            cv2.fillPoly(region, [np.round(hull).astype(np.int32)], 1)
            region = region.astype(bool)
        cs, bg = rod_pixel_samples(img, t, n, region=region, seed=seed + fi)
        for k in range(n):
            samples[k].append(cs[k])
        bgs.append(bg)
        length = np.hypot(np.asarray(t["x2"]) - np.asarray(t["x1"]), np.asarray(t["y2"]) - np.asarray(t["y1"]))
        area += np.bincount(c, weights=length * 7.0, minlength=n)
        total_px += img.shape[0] * img.shape[1]
    bg_all = np.concatenate(bgs)
    background = fit_gmm(bgr_to_lab(_augment(bg_all)), background_components, seed=seed)
    colors = []
    counts = {}
    for k, col in enumerate(palette.colors):
        x = np.concatenate(samples[k]) if samples[k] else np.zeros((0, 3))
        counts[col.name] = len(x)
        if len(x) < 30:
            if col.tracked:
                raise ValueError(f"learn_palette: colour '{col.name}' has {len(x)} clean pixels in the frames "
                                 "(needs >= 30: give frames where its rods are seen)")
            extra = {key: v for key, v in col.extra.items() if key not in (MODEL_KEY, "width_px", "samples")}
            colors.append(Color(col.name, col.rgb, col.tracked, col.rodtype, extra))
            continue
        g = fit_gmm(bgr_to_lab(_augment(x)), components, seed=seed + 1 + k)
        extra = dict(col.extra)
        extra.pop("width_px", None)
        extra[MODEL_KEY] = g.to_dict()
        extra["samples"] = int(len(x))
        colors.append(Color(col.name, col.rgb, col.tracked, col.rodtype, extra))
    priors = np.r_[np.maximum(area, 1.0) / total_px, 1.0]
    priors[-1] = max(1.0 - priors[:-1].sum(), 0.5)
    pal_extra = {k: v for k, v in palette.extra.items() if k not in ("background", "geometry", "learned")}
    pal_extra["background"] = {MODEL_KEY: background.to_dict(), "priors": np.round(priors, 6).tolist()}
    draft = Palette(tuple(colors), extra=pal_extra)
    # the wall at the learned exposure, measured as the detector measures it
    model = ColorModel.from_palette(draft)
    lut = model.lut()
    walls = [w for w in (estimate_wall(img, lut) for img in frames) if w is not None]
    if not walls:
        raise ValueError("learn_palette: the frames show too little background to measure the wall colour")
    wall = np.median(np.array(walls), axis=0)
    pal_extra["background"]["wall_rgb"] = [round(float(v), 2) for v in wall[::-1]]
    draft = Palette(tuple(colors), extra=pal_extra)
    # the outlier distance of the classifier: the learned classes are tight (core pixels only), so the
    # distance that detects best on the learning frames is chosen from a few
    scores = []
    for mm in MAHALANOBIS:
        hits, need, found_n = _measure(ColorDetector(draft, roi=[], max_mahalanobis=mm, aspect=aspect), frames, rods,
                                       palette.tracked)[-1]
        scores.append((2 * hits / max(found_n + need, 1), need))
    pal_extra["background"]["max_mahalanobis"] = pick_distance(MAHALANOBIS, [f for f, _ in scores], scores[0][1])
    draft = Palette(tuple(colors), extra=pal_extra)
    # a detection pass on the learning frames measures the widths (width_px is the expected band width of
    # the fit: measured on the band widths, not the reported ones)
    widths = _measure(
        ColorDetector(draft, roi=[], width_profiles=False, aspect=aspect), frames, rods, palette.tracked)[0]
    out_colors = []
    for k, col in enumerate(colors):
        extra = dict(col.extra)
        if widths[k]:
            extra["width_px"] = round(float(np.median(widths[k])), 3)
        out_colors.append(Color(col.name, col.rgb, col.tracked, col.rodtype, extra))
    geometry: dict[str, Any] = {}
    lengths = []
    for t in rods:
        vis = np.asarray(t["visible"], dtype=np.float64) if "visible" in t else np.ones(len(t["x1"]))
        ln = np.hypot(np.asarray(t["x2"], np.float64) - t["x1"], np.asarray(t["y2"], np.float64) - t["y1"])
        lengths.append(ln[vis >= 0.8])
    all_len = np.concatenate(lengths) if lengths else np.zeros(0)
    if len(all_len) >= 5:
        geometry["max_length_px"] = round(float(np.percentile(all_len, 99)), 2)
    # the offsets (and the recall on the learning frames) from a second pass with the learned widths and
    # longest rod: the ends of the detector that will use the palette (the widths move them)
    pal_extra["geometry"] = dict(geometry)
    _, pairs, frame_of, stopped, (n_hit, n_truth, n_det) = _measure(
        ColorDetector(Palette(tuple(out_colors), extra=pal_extra), roi=[], aspect=aspect), frames, rods,
        palette.tracked)
    h, w = frames[0].shape[:2]
    bias = fit_offset(pairs, frame_of, centre=np.array([(w - 1) / 2.0, (h - 1) / 2.0]), stopped=stopped)
    end_by_frame = {}
    if bias is not None:
        end_by_frame = bias.pop("end_by_frame")
        geometry["bias_px"] = {**bias, "tips": aspect is not None}
    if hull is not None:
        geometry["roi"] = np.round(hull, 1).tolist()
    pal_extra["geometry"] = geometry
    pal_extra["learned"] = {
        "frames": len(frames), "rods": int(sum(len(t) for t in rods)), "samples": counts,
        "recall_on_learning_frames": round(n_hit / n_truth, 4) if n_truth else None,
        "detections_on_learning_frames": n_det,
        # per learning frame (in the order given) the median end offset, px (None: too few rods matched)
        "end_offset_by_frame": [end_by_frame.get(i) for i in range(len(frames))],
        # the matched ends stopped at an object (``bias_px.end_stopped`` from STOPPED_ENDS of them on)
        "stopped_ends": int(stopped.sum()),
    }
    try:
        return Palette(tuple(out_colors), extra=pal_extra)
    except ConfigError as exc:  # pragma: no cover - the fields above are always valid
        raise ValueError(f"learn_palette: {exc}") from None
