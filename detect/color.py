"""Colour-segmentation rod detection: the default detector, no training needed (docs/detection.md).

One frame goes through these steps:

1. **Exposure**: the frame's wall colour (the median of the brighter half of a sparse grid of background
   pixels) against the model's gives per-channel gains, so that ±20 % exposure or a white-balance drift
   changes nothing (the gains go into per-channel tables in front of the look-up table).
2. **Pixel classes**: every pixel is labelled background or one palette colour through a look-up table over
   colours quantised to 5 bits per channel, tabulated from Gaussian mixtures in CIELAB
   (`detect._colormodel`): learned ones (`rodtrack palette learn`) or defaults around the palette's rgb.
3. **Components**: 8-connected components of equal labels, with their pixel lists (numba).
4. **Lines**: a component that one straight band of the rod's width explains is one rod (principal axis,
   extent); otherwise it is decomposed by a Hough search for the best-supported band, whose pixels are
   removed before the next search (crossing, touching and side-by-side rods of one colour); a piece longer
   than the longest rod is cut at its narrowest point.
5. **Joining**: collinear pieces of one colour across a short gap (an occluding rod, a shadow, glare)
   become one rod with the outer ends.
6. **Sub-pixel refinement**: across the rod, the share of the rod colour in each pixel (projection on the
   line from the local background colour to the rod colour) integrates to the width and its centroid gives
   the centre line; along the axis past a free end it integrates to the end.
7. **Selection**: length, width and support limits, a score, and optionally the N best per colour.

Coordinates are px with the origin at the centre of the top-left pixel, x right, y down (DESIGN.md).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from detect import _color_kernels as _k
from detect._colormodel import ColorModel
from detect.frames import check_image
from tracker.config import ConfigError, Palette
from tracker.store import Table

__all__ = ["ColorDetector", "channel_tables", "detect_rods", "estimate_wall"]

#: Most rods one component may be decomposed into.
MAX_SEGMENTS = 12
#: Largest distance (0-255 units) of a colour past a free rod end from the rod-background mixing line.
END_RESIDUAL = 30.0
#: Cosine of the largest angle between two long pieces joined into one rod (8°).
JOIN_COS = math.cos(math.radians(8.0))
#: Share of a gap between two collinear pieces that must be on foreground for them to be joined (was 0.6: on
#: real frames the stretch between the pieces of one rod is often shadow, glare or a faded part of the rod
#: and reads as background; a gap of bare wall is two rods).
JOIN_COVER = 0.15
#: Narrowest apparent width (px) a component must have to count as a width sample of its colour.
MIN_WIDTH = 3.0
#: Median of sin θ for isotropic rod directions (cos θ uniform): √3 / 2.
MEDIAN_SIN = math.sqrt(3.0) / 2.0
#: Fewest rods with two free ends in a frame for their lengths to place hidden ends (`_length_prior`).
PRIOR_MIN = 8
#: Longest dark seam (px of background) that a hidden end's run goes on across with `_length_prior`: between
#: the rod's last pixels and the object it dives under, and between touching objects.
BRIDGE = 3
#: A seam is darker than this share of the wall's mean brightness (`_extend_hidden` with lengths).
DARK = 0.8
#: Half-width (px) of the length window of `_length_prior`.
PRIOR_TOL = 5.0
#: A hidden end whose axis shows the rod's own colour again past the objects it dives under (read as wall
#: by the pixel classes: a lighter or shaded stretch) goes to that stretch's end when it is at least
#: CONTINUE widths long, and 3 samples (on the mixing line from the local wall to the rod's colour, share ≥ 0.5).
CONTINUE = 0.25
#: A hidden end (one not refined as free) with its own class right past it on the axis (a rod of its colour
#: there: the arm of a V found first ran past the apex, a same-colour rod across it) goes to where that class
#: stops, when the stretch is at least OWN_RUN widths (and 3 px) long and the rod stays within the frame's
#: longest rod with two free ends, or with `aspect` its longest projected length (`_own_run`; rods long
#: enough to be reported only).
OWN_RUN = 0.5
#: White objects and glare in front of rods (background brighter than GLARE times the wall's brightness,
#: `_color_reference.bright_background`) hide longer stretches than a rod does: a second join bridges gaps up
#: to GLARE_GAP times the usual longest one that are at least GLARE_COVER on such pixels.
GLARE = 1.3
GLARE_GAP = 2.5
GLARE_COVER = 0.5
#: Longest component decomposed, in longest rods (a longer one is clutter and gives no rods).
EXTENT = 5.0
#: A rod seen nearly end-on, shorter than `min_length` or 1.5 widths, is reported when it is a solid blob of its
#: colour with two free ends: width within COMPACT_WIDTH times its colour's expected width, score at least
#: COMPACT_SCORE, at least COMPACT_AREA expected widths squared of pixels (a disc holds 0.79).
COMPACT_WIDTH = 1.25
COMPACT_SCORE = 0.8
COMPACT_AREA = 0.7
#: Columns of the table `detect_rods` returns.
COLUMNS = ("color", "x1", "y1", "x2", "y2", "width", "score")


def _positive(value: Any, name: str, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


def channel_tables(gains: Sequence[float], bits: int) -> np.ndarray:
    """Per-channel tables (3, 256) int32 from an 8-bit B, G, R value to its quantised level after the
    gains: ``min(255, round(v · gain)) >> (8 - bits)``.
    """
    v = np.arange(256, dtype=np.float64)
    g = np.asarray(gains, dtype=np.float64).reshape(3, 1)
    return (np.minimum(np.rint(v[None] * g), 255).astype(np.int32) >> (8 - bits)).astype(np.int32)


def estimate_wall(image: np.ndarray, lut: np.ndarray, *, bits: int = 5, gains: Sequence[float] = (1.0, 1.0, 1.0),
                  step: int = 16) -> np.ndarray | None:
    """The wall colour of a frame: the per-channel median of the brighter half of the background pixels
    on a sparse grid.

    Parameters
    ----------
    image : (H, W, 3) uint8 ndarray, BGR
    lut : (2 ** (3 bits),) uint8 ndarray
        Pixel classes (0 = background).
    bits : int
        Bits per channel of `lut`.
    gains : (3,) float
        B, G, R gains applied to the pixels before the look-up.
    step : int
        Grid spacing, px.

    Returns
    -------
    (3,) float ndarray or None
        B, G, R (0–255) of the frame as it is (before the gains); None when fewer than 50 grid pixels
        are background.
    """
    # one numba pass over the grid (`_color_kernels.wall_colour`; numpy reference:
    # `_color_reference.wall_colour`, the former body of this function)
    image = np.ascontiguousarray(image)
    out = np.zeros(3)
    if _k.wall_colour(image, np.ascontiguousarray(lut), channel_tables(gains, bits), int(bits), int(step),
                      out) < 50:
        return None
    return out


class ColorDetector:
    """The colour detector of one palette, reusable over the frames of a camera.

    Parameters
    ----------
    palette : tracker.config.Palette
        Colours to detect (only ``tracked`` ones are reported; the others are still classified, so that
        black rods occlude). Learned colour models and geometry (`detect.palette_learn`) are used when
        present.
    min_length : float
        Shortest rod reported, px (tip to tip); a rod seen nearly end-on, a solid blob of its colour's width
        with two free ends, is reported however short (`COMPACT_WIDTH`).
    max_length : float, optional
        Longest rod, px: a piece longer than 1.12 × this is cut in two. Default: the palette's learned
        ``geometry.max_length_px``, else no limit.
    width : float, optional
        Expected apparent width of every rod, px. Default: the colour's learned ``width_px``, else the
        median width of the frame's clean components of that colour.
    expected : int, optional
        Keep at most this many rods per colour, the best scores first.
    roi : (K, 2) array_like, optional
        Polygon (x, y px) outside which rod centres are dropped. Default: the palette's learned
        ``geometry.roi``, else the whole frame. Pass an empty list to disable a learned one.
    min_score : float
        Smallest score (0–1) reported.
    refine : bool
        Sub-pixel refinement of ends, centre line and width.
    bits : int
        Bits per channel of the colour look-up table (4–7).
    max_mahalanobis : float, optional
        Override of the palette's outlier distance of the pixel classifier (standard deviations).
    aspect : float or sequence of float, optional
        Aspect ratio ℓ/d of the rods (one value, or one per palette colour; 0 for none): free ends are
        then moved from the silhouette's end to the projected tip of the capsule (the ends of
        ``/truth/detections``). Default: the silhouette's ends, as a person marks them. A palette's
        learned end offset (``geometry.bias_px``) applies only to ends of the kind it was learned on
        (``tips``: learned with `aspect`, `learn_palette`'s own option); ends stopped at an object take
        the palette's ``end_stopped`` where it has one, with either kind.
    hidden : float
        An end that stops at an occluder moves this share (0–1) of the occluder's run along the axis
        into it (0.5: the middle; 0: ends stay where the rod disappears).
    width_profiles : bool
        Report the apparent width measured by `_color_kernels.profile_widths` (shaded edges, edge pixels
        read as another class and rods lying along another object read right: thin and thick rods of one
        colour are told apart by it). False: the refined band width that the ends, limits and score use,
        on which a palette's learned ``width_px`` (the fit's expected band width) is measured. Only with
        `refine` (without it the band width is reported). Rods within 0.75 w + 5 px of the image border
        and parallel to it keep the band width (their profiles leave the image).
    """

    def __init__(self, palette: Palette, *, min_length: float = 12.0, max_length: float | None = None,
                 width: float | None = None, expected: int | None = None,
                 roi: Sequence[Sequence[float]] | None = None, min_score: float = 0.4, refine: bool = True,
                 bits: int = 5, max_mahalanobis: float | None = None,
                 aspect: float | Sequence[float] | None = None, hidden: float = 0.5,
                 width_profiles: bool = True):
        if not isinstance(palette, Palette):
            raise TypeError(f"palette: must be a tracker.config.Palette, got {type(palette).__name__}")
        if not palette.tracked:
            raise ConfigError("palette: no colour is tracked")
        self.palette = palette
        self.min_length = float(_positive(min_length, "min_length"))
        geometry = palette.extra.get("geometry", {})
        if not isinstance(geometry, Mapping):
            raise ConfigError("palette: geometry must be a JSON object")
        if max_length is None and geometry.get("max_length_px") is not None:
            max_length = geometry["max_length_px"]
        self.max_length = _positive(max_length, "max_length", allow_none=True)
        self.width = _positive(width, "width", allow_none=True)
        self.width_profiles = bool(width_profiles)
        if expected is not None and (isinstance(expected, bool) or not isinstance(expected, int | np.integer)
                                     or expected < 1):
            raise ValueError(f"expected: must be an integer >= 1, got {expected!r}")
        self.expected = None if expected is None else int(expected)
        what = "roi"
        if roi is None:
            roi = geometry.get("roi")
            what = "palette: geometry.roi"
        self.roi = None
        try:
            r = None if roi is None else np.asarray(roi, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: must be a polygon of >= 3 finite (x, y) points, got {roi!r:.60}") from None
        if r is not None and r.size > 0:
            if r.ndim != 2 or r.shape[1] != 2 or len(r) < 3 or not np.all(np.isfinite(r)):
                raise ValueError(f"{what}: must be a polygon of >= 3 finite (x, y) points, got shape {r.shape}")
            self.roi = r
        if not (isinstance(min_score, int | float) and 0 <= min_score <= 1):
            raise ValueError(f"min_score: must be a number in [0, 1], got {min_score!r}")
        self.min_score = float(min_score)
        self.refine = bool(refine)
        if not (isinstance(hidden, int | float) and 0 <= hidden <= 1):
            raise ValueError(f"hidden: must be a number in [0, 1], got {hidden!r}")
        self.hidden = float(hidden)
        if not isinstance(bits, int) or not 4 <= bits <= 7:
            raise ValueError(f"bits: must be an integer 4-7, got {bits!r}")
        self.bits = bits
        self.aspect = None
        if aspect is not None:
            a = np.broadcast_to(np.asarray(aspect, dtype=np.float64), (len(palette),))
            if not np.all(np.isfinite(a)) or np.any((a != 0) & (a <= 1)):
                raise ValueError(f"aspect: must be 0 or > 1 for every colour, got {aspect!r}")
            self.aspect = np.zeros(256)
            self.aspect[1:len(palette) + 1] = a
        self.model = ColorModel.from_palette(palette, max_mahalanobis=max_mahalanobis)
        self.lut = self.model.lut(bits=bits)
        ncls = len(palette) + 1
        self._tracked = np.zeros(256, bool)
        self._tracked[[i + 1 for i in palette.tracked]] = True
        # colours that may hold thin and thick rods: a single rod may be up to 2.2 times the expected width
        self._multi = np.zeros(256)
        self._multi[[i + 1 for i, c in enumerate(palette.colors) if c.rodtype is None]] = 2.2
        self._learned_width = np.zeros(ncls)
        for i, c in enumerate(palette.colors):
            w = c.extra.get("width_px")
            if w is not None:
                self._learned_width[i + 1] = float(_positive(w, f"palette: colour '{c.name}': width_px"))
        ref = reference_frame(palette)
        self._linear, self._shift, self._end_bias = ref.linear, ref.shift, ref.end
        if ref.tips != (self.aspect is not None):
            # the end offset was measured on ends of the other kind (silhouette ends against tips, or the
            # reverse): it holds the tips' own correction, which `aspect` applies or leaves out here (ends
            # stopped at an object are no tips either way: their own offset stays, where one was learned)
            self._end_bias = 0.0
        self._stopped_bias = self._end_bias if ref.end_stopped is None else ref.end_stopped
        # whether detections move into the reference rods' frame at all (most palettes: no)
        self._to_reference = bool(self._end_bias != 0.0 or self._stopped_bias != 0.0 or np.any(self._shift != 0.0)
                                  or np.any(self._linear != np.eye(2)))

    # ---- parameters ------------------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        """The detector's parameters (stored in the attrs of ``/detections/<cam>``)."""
        return {
            "method": "color",
            "min_length": self.min_length,
            "max_length": self.max_length,
            "width": self.width,
            "expected": self.expected,
            "roi": None if self.roi is None else self.roi.tolist(),
            "min_score": self.min_score,
            "refine": self.refine,
            "bits": self.bits,
            "max_mahalanobis": self.model.max_mahalanobis,
            "hidden": self.hidden,
            "width_profiles": self.width_profiles,
            "aspect": None if self.aspect is None else self.aspect[1:len(self.palette) + 1].tolist(),
            "palette": self.palette.to_dict(),
        }

    # ---- classification --------------------------------------------------------------------------------
    def gains(self, image: np.ndarray) -> np.ndarray:
        """Per-channel gains (B, G, R) that map the frame's wall colour onto the model's (1 when the wall
        cannot be measured).
        """
        wall = estimate_wall(image, self.lut, bits=self.bits)
        if wall is None:
            return np.ones(3)
        g = self.model.wall_bgr / np.maximum(wall, 1.0)
        # a second look with the gains applied: the first labels were taken at the model's exposure
        wall2 = estimate_wall(image, self.lut, bits=self.bits, gains=np.clip(g, 0.5, 2.0))
        if wall2 is not None:
            g = self.model.wall_bgr / np.maximum(wall2, 1.0)
        return np.clip(g, 0.5, 2.0)

    def classify(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel classes of a frame.

        Returns
        -------
        labels : (H, W) uint8 ndarray
            0 background, 1 + palette index otherwise.
        wall : (3,) float ndarray
            The frame's wall colour, B, G, R.
        """
        image = check_image(image)
        g = self.gains(image)
        labels = np.empty(image.shape[:2], np.uint8)
        _k.classify(image, self.lut, channel_tables(g, self.bits), self.bits, labels)
        return labels, self.model.wall_bgr / g

    # ---- detection -------------------------------------------------------------------------------------
    def _label_widths(self, shapes: np.ndarray, labels: np.ndarray | None = None,
                      comps: tuple | None = None) -> np.ndarray:
        """Expected width per label: given, learned, or from the widths of the frame's clean one-class
        components of that class: their 40th percentile when the colour holds one rod type (composite
        components read wider), else their upper quartile (a thick rod must not pass for two thin ones side
        by side); for a class with fewer than two, the ridge width of its pixels (`_ridge_width`; with
        `comps`, the frame's components from `_components`, the same figure from each component's box).
        """
        widths = np.zeros(256)
        if len(shapes):
            n, length, wrms, dom, share = shapes.T
        else:
            n = length = wrms = dom = share = np.zeros(0)
        # slivers of mixed pixels along other rods' edges (and along the box's edges) are long and thin:
        # not a width sample; no rod is narrower than MIN_WIDTH
        big = (n >= 40) & (wrms >= MIN_WIDTH)
        typical = _median(wrms[big]) if big.sum() >= 3 else 6.0
        clean = big & (length >= 3 * np.maximum(wrms, 1.0)) & (wrms >= 0.5 * typical) & (share >= 0.8)
        ridge = {}  # class -> percentile of its ridge widths: classes with few clean rods
        for lbl in range(1, len(self.palette) + 1):
            if self.width is not None:
                widths[lbl] = self.width
            elif self._learned_width[lbl] > 0:
                widths[lbl] = self._learned_width[lbl]
            else:
                sel = clean & (dom == lbl)
                single = self.palette.colors[lbl - 1].rodtype is not None
                if sel.sum() >= 2:
                    widths[lbl] = _percentile(wrms[sel], 40 if single else 75)
                elif labels is not None and np.any(dom == lbl):
                    # few clean rods of this colour (a sparse frame, or all of them crossing others): the
                    # ridge of the distance transform measures the width through crossings
                    ridge[lbl] = 40.0 if single else 75.0
                elif clean.sum() >= 2:
                    widths[lbl] = _percentile(wrms[clean], 40 if single else 75)
                else:
                    widths[lbl] = typical
        if ridge:
            if comps is None:
                found = [_ridge_width(labels == lbl, pct) for lbl, pct in ridge.items()]
            else:
                found = _ridge_widths_components(labels, list(ridge), list(ridge.values()), comps)
            for lbl, w in zip(ridge, found, strict=True):
                widths[lbl] = w or typical
        return widths

    def _components(self, labels: np.ndarray) -> tuple:
        """8-connected components of the tracked classes with their pixel lists, from the rows' runs
        (`_color_kernels.label_runs`; the same result as scipy's and OpenCV's labellings gathered,
        `_color_reference.label_components` and `gather_components`, 3-4 times faster than OpenCV's).
        Returns comp_label, start, xs, ys and each component's box.
        """
        return _k.label_runs(labels, self._tracked, 8)

    def __call__(self, image: np.ndarray) -> Table:
        """Detect the rods of one frame; see `detect_rods`."""
        return self._detect(image)[0]

    def _detect(self, image: np.ndarray) -> tuple[Table, np.ndarray]:
        """The rods of one frame, and for each row whether its ends (x1, y1 and x2, y2) stopped at an object:
        (N, 2) bool, the ends neither refined as free against the wall nor carried under an occluder or
        across their own class (their own learned offset, `reference_frame`'s ``end_stopped``).
        """
        image = check_image(image)
        labels, wall = self.classify(image)
        # components of the tracked classes (untracked ones, black rods, occlude: `_join` bridges them)
        comps = self._components(labels)
        _, start, xs, ys = comps[:4]
        shapes, axes = _k.component_shapes_axes(start, xs, ys, labels)
        widths = self._label_widths(shapes, labels, comps)
        fit_widths = np.where(self._tracked, widths, 0.0)
        # an occluder is at most the widest rod, crossed at a shallow angle
        max_gap = 4.0 * float(widths[1:len(self.palette) + 1].max()) + 4.0
        max_len = self.max_length
        if max_len is None and self.aspect is not None:
            # a capsule's projected length is at most its aspect ratio times its apparent width
            top = self.aspect[1:len(self.palette) + 1] * widths[1:len(self.palette) + 1] * np.maximum(
                self._multi[1:len(self.palette) + 1] / 1.6, 1.0)
            max_len = float(top.max()) if top.max() > 0 else None
        rows = _k.fit_components(start, xs, ys, labels, fit_widths, fit_widths * self._multi,
                                 float(max_len or 0.0), 8, 3.0,
                                 MAX_SEGMENTS, EXTENT * max_len if max_len else 400.0, max_gap, axes)
        _k.trim_junctions(rows, labels, fit_widths)
        lab = rows[:, 8].astype(np.int64)
        c = rows[:, 0:2]
        u = rows[:, 2:4]
        p1 = c + rows[:, 4:5] * u
        p2 = c + rows[:, 5:6] * u
        npix = rows[:, 6]
        wrms = rows[:, 7]
        if max_len is not None:
            limit = np.full(len(lab), max_len)
            if self.aspect is not None:
                own = self.aspect[lab] * np.maximum(wrms, widths[lab])
                limit = np.where(own > 0, np.minimum(limit, own), limit)
            p1, p2, lab, npix, wrms = _cut_long(p1, p2, lab, npix, wrms, limit)
        p1, p2, lab, npix, wrms = _k.join_pieces(np.ascontiguousarray(p1), np.ascontiguousarray(p2), lab, npix, wrms,
                                                 labels, widths, float(max_len or 0.0), JOIN_COS, max_gap, JOIN_COVER)
        if GLARE_GAP > 0 and len(p1) > 1:
            # the cover is `_color_reference.bright_background`'s, read at the gaps' pixels only
            p1, p2, lab, npix, wrms = _k.join_pieces_bright(np.ascontiguousarray(p1), np.ascontiguousarray(p2), lab,
                                                            npix, wrms, image, labels, GLARE * float(np.sum(wall)),
                                                            widths, float(max_len or 0.0), JOIN_COS,
                                                            GLARE_GAP * max_gap, GLARE_COVER)
        w_exp = widths[lab]
        width0 = np.where(wrms > 0.5, np.minimum(wrms, 1.5 * w_exp), w_exp)
        rods = np.column_stack([p1, p2, width0]).astype(np.float64)
        out = np.zeros((len(rods), 8))
        if len(rods):
            _k.refine_rods(image, labels, np.ascontiguousarray(rods), lab.astype(np.uint8), wall, END_RESIDUAL, out)
            if not self.refine:
                out[:, :5] = rods
        q1 = out[:, 0:2]
        q2 = out[:, 2:4]
        width = out[:, 4]
        coverage = out[:, 5]
        occluded = out[:, 6]
        flags = out[:, 7].astype(np.int64)
        stopped = np.column_stack([(flags & 2) == 0, (flags & 4) == 0])
        if self.aspect is not None and len(out):
            q1, q2, tip_shift = _tips(q1, q2, width, self.aspect[lab], flags)
        # the reported widths (profiles that read a rod's shaded edges and stop at its neighbours; see below),
        # here already where they give the hidden ends' length limit
        profiles = self.refine and self.width_profiles and len(out) > 0
        prof = None
        if profiles and self.aspect is not None and self.hidden > 0:
            prof = np.zeros(len(out))
            _k.profile_widths(image, labels, np.ascontiguousarray(out[:, :5]), lab.astype(np.uint8), prof)
        if self.hidden > 0 and len(out):
            limit = np.full(len(out), np.inf)
            if self.aspect is not None:
                a = self.aspect[lab]
                if prof is not None:
                    # the profile widths are the rods' apparent diameters (within 2 % on rendered frames): the
                    # longest projected length is the aspect ratio times that, and at least times its colour's
                    # median here (a rod partly covered along its length reads narrow)
                    med = np.zeros(len(self._tracked))
                    for c in np.unique(lab):
                        med[c] = _median(prof[lab == c])
                    limit = np.where(a > 0, a * np.maximum(prof, med[lab]), np.inf)
                else:
                    # the band widths read a little wide (blur, shading): the rods with two free ends calibrate
                    # the longest projected length per apparent width of this frame (the median of sin θ is
                    # √3/2)
                    span = a * np.maximum(width, 1.0)
                    free = ((out[:, 7].astype(np.int64) & 6) == 6) & (a > 0)
                    ratio = np.linalg.norm(q2 - q1, axis=1)[free] / span[free]
                    k = float(np.clip(_median(ratio) / MEDIAN_SIN, 0.7, 1.2)) if len(ratio) >= 8 else 1.0
                    limit = np.where(a > 0, k * a * np.maximum(width, w_exp), np.inf)
            if max_len is not None:
                limit = np.minimum(limit, 1.12 * max_len)
            lengths = None
            if self.aspect is None:
                # no aspect ratios: the lengths of the frame's rods with two free ends are the distribution
                # a rod with hidden ends is drawn from
                both_free = (flags & 6) == 6
                if both_free.sum() >= PRIOR_MIN:
                    lengths = np.sort(np.linalg.norm(q2 - q1, axis=1)[both_free])
            if OWN_RUN > 0:
                # within the frame's longest rod with two free ends, else the rod's longest projected length
                top = np.minimum(limit, lengths[-1] + PRIOR_TOL) if lengths is not None else limit
                # only rods long enough to be reported already (a sliver beside a rod of its colour stays one)
                ln0 = np.linalg.norm(q2 - q1, axis=1)
                top = np.where((ln0 >= self.min_length) & (ln0 >= 1.5 * width), top, 0.0)
                o1, o2 = q1, q2
                q1, q2 = _own_run(q1, q2, flags, labels, lab, width, top)
                stopped &= np.column_stack([np.all(q1 == o1, axis=1), np.all(q2 == o2, axis=1)])
            c1, c2 = q1, q2
            q1, q2 = _extend_hidden(q1, q2, flags, labels, lab, width, limit, self.hidden, lengths=lengths,
                                    dark=(image, wall) if DARK > 0 else None)
            stopped &= np.column_stack([np.all(q1 == c1, axis=1), np.all(q2 == c2, axis=1)])
            if self.aspect is not None:
                q1, q2 = _retip(q1, q2, width, self.aspect[lab], flags, tip_shift)
        if len(out) and self._to_reference:
            # the reference rods' convention: their frame (a similarity, or a shift), then their ends (those
            # stopped at an object by their own offset)
            q1 = q1 @ self._linear.T + self._shift
            q2 = q2 @ self._linear.T + self._shift
            d = q2 - q1
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            e = np.where(stopped, self._stopped_bias, self._end_bias)
            q1 = q1 - e[:, :1] * d
            q2 = q2 + e[:, 1:] * d
        length = np.linalg.norm(q2 - q1, axis=1)
        ratio = np.log(np.maximum(width, 0.1) / np.maximum(w_exp, 0.1))
        support = np.clip(coverage + 0.5 * occluded, 0.0, 1.0)
        score = support * np.exp(-0.5 * (ratio / 0.5) ** 2)
        ok = (length >= self.min_length) & (length >= 1.5 * width) & (score >= self.min_score)
        ok &= (npix >= 0.3 * length * np.minimum(width, w_exp))
        # a rod seen nearly end-on (shorter than the limits above): a solid blob of its colour with two free
        # ends, of its colour's width (its tips lie within a width of each other)
        ok |= ((length < self.min_length) | (length < 1.5 * width)) & ((flags & 6) == 6) & \
            (np.abs(ratio) < np.log(COMPACT_WIDTH)) & (score >= max(COMPACT_SCORE, self.min_score)) & \
            (npix >= COMPACT_AREA * w_exp ** 2) & (width >= MIN_WIDTH)
        if self.roi is not None and len(ok):
            ok &= _inside(self.roi, (q1 + q2) / 2)
        # the reported width: profiles that read a rod's shaded edges and stop at its neighbours
        # (`_color_kernels.profile_widths`; the width above, which the ends, limits and score use, reads
        # the pixel fit's band and misses them)
        reported = width[ok]
        if prof is not None:
            reported = prof[ok]
        elif profiles and ok.any():
            reported = np.zeros(int(ok.sum()))
            _k.profile_widths(image, labels, np.ascontiguousarray(out[ok, :5]), lab[ok].astype(np.uint8), reported)
        res = Table({
            "color": (lab.astype(np.int16) - 1)[ok],
            "x1": q1[ok, 0].astype(np.float32), "y1": q1[ok, 1].astype(np.float32),
            "x2": q2[ok, 0].astype(np.float32), "y2": q2[ok, 1].astype(np.float32),
            "width": reported.astype(np.float32), "score": score[ok].astype(np.float32),
        })
        stopped = stopped[ok]
        if self.expected is not None:
            res, keep = _best_per_color(res, self.expected)
            stopped = stopped[keep]
        return res, stopped


def _ridge_width(mask: np.ndarray, pct: float) -> float | None:
    """Apparent width (px) of the rods in a mask: twice the distance transform along its ridge (local
    maxima at least MIN_WIDTH / 2 deep; crossings and touching rods leave the ridge of each rod as it is),
    the `pct` percentile; None when the mask has no ridge.
    """
    import cv2

    if np.count_nonzero(mask) < 40:
        return None
    # the bounding box from row and column occupancy (np.nonzero of the whole frame costs more)
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = max(rows[0] - 2, 0), rows[-1] + 3, max(cols[0] - 2, 0), cols[-1] + 3
    m = mask[y0:y1, x0:x1].view(np.uint8) if mask.dtype == np.bool_ else mask[y0:y1, x0:x1].astype(np.uint8)
    m = np.ascontiguousarray(m)
    dt = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    ridge = _k.ridge_values(dt, MIN_WIDTH / 2)
    if len(ridge) < 10:
        return None
    # a pixel centre at depth d from the edge sits in a band of width 2 d (about one pixel less)
    return _percentile(2.0 * ridge, pct)


def _ridge_widths_components(labels: np.ndarray, lbls: list[int], pcts: list[float],
                             comps: tuple) -> list[float | None]:
    """`_ridge_width` of ``labels == lbl`` for each class of `lbls` (at its percentile in `pcts`) from the
    boxes of the components that hold the class (`_color_kernels.class_ridges`, one pass over the
    components for all of them: much less area than the class's box in a frame of scattered rods); the
    same figures (the percentile does not depend on the order of the values).
    """
    _, start, xs, ys, _ = comps
    if len(set(lbls)) != len(lbls) or not all(0 <= lbl < 256 for lbl in lbls):
        raise ValueError(f"ridge widths: the classes must be distinct labels 0-255, got {lbls!r}")
    ridge, offsets, counts = _k.class_ridges(labels, start, xs, ys, np.asarray(lbls, np.int64), MIN_WIDTH / 2)
    out: list[float | None] = []
    for q, (lbl, pct) in enumerate(zip(lbls, pcts, strict=True)):
        values = ridge[offsets[q]:offsets[q + 1]]
        if (counts[q] < 40 and np.count_nonzero(labels == lbl) < 40) or len(values) < 10:
            out.append(None)
        else:
            out.append(_percentile(2.0 * values, pct))
    return out


def _percentile(values: np.ndarray, q: float) -> float:
    """The `q`-th percentile (a Python number) of finite `values` by linear interpolation, numpy's default
    method: the figure of ``float(np.percentile(values, q))`` to the bit with numpy 2.4 (tested; numpy 2.0-2.3
    and 1.26 interpolate float32 values a little otherwise), without numpy's general machinery, which costs
    25 times as much on the few dozen values of a frame; the same figure whatever numpy's version.
    """
    s = np.sort(values)
    n = s.shape[0]
    vi = (n - 1) * (q / 100.0)
    if vi >= n - 1:
        return float(s[-1])
    i = math.floor(vi)
    g = vi - i
    # in the values' dtype throughout, as numpy 2.4 interpolates (its Python-float weight is cast to it)
    a, b = s[i], s[i + 1]
    d = b - a
    cast = s.dtype.type
    return float(b - d * cast(1.0 - g)) if g >= 0.5 else float(a + d * cast(g))


def _median(values: np.ndarray) -> float:
    """``float(np.median(values))`` of a non-empty 1-D array of finite values (the same figure, tested),
    without numpy's general machinery.
    """
    s = np.sort(values)
    m = s.shape[0] // 2
    return float(s[m]) if s.shape[0] % 2 else float((s[m - 1] + s[m]) / 2)


def _mean_sin(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mean of sin θ over lo <= sin θ <= hi for isotropic directions (cos θ uniform on [0, 1]):
    the density of s = sin θ is s / sqrt(1 - s²).
    """
    lo = np.clip(lo, 0.0, 1.0)
    hi = np.clip(hi, 0.0, 1.0)
    num = (np.arcsin(hi) - hi * np.sqrt(1 - hi * hi) - np.arcsin(lo) + lo * np.sqrt(1 - lo * lo)) / 2
    den = np.sqrt(1 - lo * lo) - np.sqrt(1 - hi * hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 1e-12, num / den, (lo + hi) / 2)


def _extend_hidden(q1: np.ndarray, q2: np.ndarray, refined: np.ndarray, labels: np.ndarray, lab: np.ndarray,
                   width: np.ndarray, limit: np.ndarray, share: float, *,
                   lengths: np.ndarray | None = None, dark: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Carry ends that stop at an occluder (not refined as free ends) into it.

    The tip of a rod that dives under another object lies somewhere under the occluder's crossing of the
    rod's axis (its run along the axis beyond the end). Each hidden end moves `share` of its run (0.5: the
    middle, which halves the worst error; 0: nothing), and less where the rod's longest projected length is
    known (`limit`, px: its aspect ratio times its apparent width): then the rod's length is at most the
    mean length of isotropic rods (L = limit · sin θ, cos θ uniform) between the visible length and the
    visible length plus the runs, that extension shared by the hidden ends in proportion to their runs.
    Where more of the rod's own class follows the occluder on the axis (a piece beyond it too short to be
    fitted and joined), the end goes to that piece's end instead, within `limit`. With `lengths` (sorted,
    px: the frame's rods with two free ends, used when the aspect ratios are unknown) the extension is the
    one that gives the rod the commonest of those lengths within its reach (`_length_prior`) instead; then
    the run also starts after, and goes on across, up to BRIDGE px of background that is darker than DARK
    times the mean of the wall colour (`dark` = (image (H, W, 3) uint8, wall (3,)); without it any
    background counts as seam): the dark outlines and shadows between real rods.
    """
    m = len(q1)
    d = q2 - q1
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    reach = np.clip(3.0 * np.maximum(width, 2.0), 8.0, 48.0)
    ts = np.arange(0.5, 48.0, 1.0)
    runs = []
    fars = []
    conts = []
    cont = lengths is not None and dark is not None and CONTINUE > 0
    lin = np.linspace(0.1, 0.9, 17)
    # the kernel reads the image at points clamped to the labels' shape, with bounds checks off: the image
    # must be at least that large (the placeholder without `dark` is never read: dark and cont are off)
    image = dark[0] if dark is not None else np.zeros((1, 1, 3), np.uint8)
    if dark is not None and image.shape[:2] != labels.shape:
        raise ValueError(f"image: shape {image.shape[:2]} is not the labels' {labels.shape}")
    bright_min = 3.0 * DARK * float(np.mean(dark[1])) if dark is not None else 0.0
    for end, bit in ((0, 2), (1, 4)):
        e = np.ascontiguousarray(q1 if end == 0 else q2)
        v = np.ascontiguousarray(-u if end == 0 else u)
        run, far, con = np.empty(m), np.empty(m), np.empty(m)
        # the axis samples past the end (numba; numpy reference: `_color_reference.hidden_ends`)
        _k.hidden_ends(e, v, u, q1, d, lab, reach, width, (refined & bit) == 0, labels, image, ts, lin,
                       lengths is not None and BRIDGE > 0, dark is not None, bright_min, BRIDGE, cont, CONTINUE,
                       2.0 * END_RESIDUAL, run, far, con)
        runs.append(run)
        fars.append(far)
        if cont:
            conts.append(con)
    r1, r2 = runs
    total = r1 + r2
    known = np.isfinite(limit) & (limit > 0)
    safe = np.where(known, limit, 1.0)
    hi = np.minimum(ln + total, safe)
    guess = safe * _mean_sin(ln / safe, hi / safe)
    ext_prior = np.clip(guess, ln, np.maximum(hi, ln)) - ln
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = np.where(total > 0, r1 / total, 0.0)
    cap = np.where(known, np.maximum(limit - ln, 0.0), np.inf)
    e1 = np.minimum(share * r1, np.where(known, ext_prior * w1, cap))
    e2 = np.minimum(share * r2, np.where(known, ext_prior * (1 - w1), np.maximum(cap - e1, 0.0)))
    if lengths is not None:
        # the frame's rod lengths instead of the share or the isotropic prior
        ext = _length_prior(ln, np.minimum(total, np.maximum(cap, 0.0)), lengths)
        e1 = np.where(total > 0, ext * w1, e1)
        e2 = np.where(total > 0, ext * (1 - w1), e2)
    f1, f2 = fars
    room = np.where(known, limit, np.inf) - ln
    if lengths is not None:
        # a far piece past the objects keeps the rod within the frame's longest rod with two free ends
        room = np.minimum(room, lengths[-1] + PRIOR_TOL - ln)
    use1 = (f1 > 0) & (f1 <= room)
    e1 = np.where(use1, f1, e1)
    use2 = (f2 > 0) & (f2 <= room - e1)
    e2 = np.where(use2, f2, e2)
    if conts:
        # the rod's colour seen again past the objects: the end goes to where it stops, within the frame's
        # longest rod
        c1, c2 = conts
        top = lengths[-1] + PRIOR_TOL
        use1 = (c1 > e1) & (ln + c1 + e2 <= np.minimum(top, np.where(known, limit, np.inf)))
        e1 = np.where(use1, c1, e1)
        use2 = (c2 > e2) & (ln + e1 + c2 <= np.minimum(top, np.where(known, limit, np.inf)))
        e2 = np.where(use2, c2, e2)
    if share <= 0:
        e1 = e2 = np.zeros(m)
    return q1 - e1[:, None] * u, q2 + e2[:, None] * u


def _own_run(q1: np.ndarray, q2: np.ndarray, refined: np.ndarray, labels: np.ndarray, lab: np.ndarray,
             width: np.ndarray, top: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Carry ends that are not free across their own class right past them.

    Where two rods of one colour meet (a V whose arm found first ran on past the apex and took the other
    arm's pixels, a T or a crossing), an end of the other rod stops inside its own class: the end is not
    free, and no other object follows it for `_extend_hidden`. Each end not refined as free (bits 2 and 4 of
    `refined`) whose axis sample 0.5 px past it is of the rod's class `lab` moves to where that class stops
    along the axis (single missing samples bridged, at most 48 px), when the stretch is at least
    max(3, OWN_RUN · width) px and the rod stays within `top` px (one value or one per rod; the second end
    only within what the first left; an infinite `top`, no length known, moves nothing).
    """
    d = q2 - q1
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    top = np.broadcast_to(np.asarray(top, dtype=np.float64), ln.shape)
    top = np.ascontiguousarray(np.where(np.isfinite(top), top, 0.0))
    ext = np.zeros((len(ln), 2))
    # the axis samples read by one numba kernel (`_color_kernels.own_runs`; numpy reference:
    # `_color_reference.own_runs`, the former body of this function)
    _k.own_runs(np.ascontiguousarray(q1, dtype=np.float64), np.ascontiguousarray(q2, dtype=np.float64), u, ln,
                np.ascontiguousarray(refined, dtype=np.int64), labels, np.ascontiguousarray(lab, dtype=np.int64),
                np.ascontiguousarray(width, dtype=np.float64), top, OWN_RUN, ext)
    return q1 - ext[:, 0:1] * u, q2 + ext[:, 1:2] * u


def _length_prior(ln: np.ndarray, room: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Extension (px, 0 … `room`, in 1 px steps) of rods of visible length `ln` whose hidden tips lie within
    `room` px more: the one that holds the most of the sample `lengths` (sorted, px; the frame's rods with
    two free ends) between ln and ln + room within PRIOR_TOL px of ln + extension; ties take the middle of
    the best extensions, and without a sample in that range the middle of the room.
    """
    steps = np.arange(0.0, 97.0)
    lo = ln[:, None]
    hi = (ln + room)[:, None]
    t = lo + steps[None, :]
    a = np.maximum(t - PRIOR_TOL, lo)
    b = np.minimum(t + PRIOR_TOL, hi)
    cnt = np.searchsorted(lengths, b, side="right") - np.searchsorted(lengths, a, side="left")
    cnt = np.where(steps[None, :] <= room[:, None], cnt, -1)
    top = cnt.max(axis=1)
    at = cnt == top[:, None]
    first = np.argmax(at, axis=1)
    last = len(steps) - 1 - np.argmax(at[:, ::-1], axis=1)
    return np.minimum(0.5 * (steps[first] + steps[last]), room)


class ReferenceFrame(NamedTuple):
    """A palette's learned offset between detected and reference rods (`reference_frame`)."""

    linear: np.ndarray  # (2, 2): p -> linear @ p + shift
    shift: np.ndarray  # (2,) px
    end: float  # px along the rod, > 0 lengthens: free ends and ends carried under an object
    tips: bool  # `end` was learned on the capsules' tips (`ColorDetector(aspect=)`)
    end_stopped: float | None  # px, the same for ends stopped at an object (None: not learned, `end` holds)


def reference_frame(palette: Palette) -> ReferenceFrame:
    """A palette's learned offset between detected and reference rods (``geometry.bias_px``, learned by
    `detect.palette_learn.learn_palette`): the reference rods' frame p -> linear @ p + shift, the end
    offsets along the rods (px, > 0 lengthens) of free or carried ends and of ends stopped at an object
    (None in palettes learned before it), and whether the first was learned on the capsules' tips. The
    identity, (0, 0), 0, False and None without one.

    Raises
    ------
    tracker.config.ConfigError
        Fields that are not numbers of the right shape, a `linear` farther than 0.05 from the identity, a
        `tips` that is not a bool.
    """
    geometry = palette.extra.get("geometry", {}) or {}
    if not isinstance(geometry, Mapping):
        raise ConfigError("palette: geometry must be a JSON object")
    bias = geometry.get("bias_px", {}) or {}
    if not isinstance(bias, Mapping):
        raise ConfigError("palette: geometry.bias_px must be a JSON object")
    try:
        shift = np.asarray(bias.get("shift", (0.0, 0.0)), dtype=np.float64)
        end = float(bias.get("end", 0.0))
        stopped = None if bias.get("end_stopped") is None else float(bias["end_stopped"])
        linear = np.asarray(bias.get("linear", np.eye(2)), dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError("palette: geometry.bias_px: shift, end, end_stopped and linear must be numbers") from None
    if shift.shape != (2,) or not np.all(np.isfinite(shift)) or not math.isfinite(end) or not (
            stopped is None or math.isfinite(stopped)):
        raise ConfigError("palette: geometry.bias_px must hold shift [dx, dy], end and end_stopped (px)")
    if linear.shape != (2, 2) or not np.all(np.isfinite(linear)) or np.max(np.abs(linear - np.eye(2))) > 0.05:
        raise ConfigError("palette: geometry.bias_px.linear must be a 2 x 2 matrix within 0.05 of the identity")
    tips = bias.get("tips", False)
    if not isinstance(tips, bool):
        raise ConfigError("palette: geometry.bias_px.tips must be true or false")
    return ReferenceFrame(linear, shift, end, tips, stopped)


def _tips(q1: np.ndarray, q2: np.ndarray, width: np.ndarray, aspect: np.ndarray, refined: np.ndarray):
    """Move free silhouette ends to the projected tips of a capsule.

    A capsule of aspect ratio a = ℓ/d at angle θ to the line of sight shows a silhouette of length
    (a − 1) w sinθ + w (w = d in px); its projected tips lie (w/2)(1 − sinθ) inside the silhouette's ends.
    Only ends the profile refined (free ends, bits 2 and 4 of `refined`) move; aspect 0 leaves a rod alone.
    """
    d = q2 - q1
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    w = np.maximum(width, 0.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        sin = np.clip((ln - w) / ((aspect - 1.0) * w), 0.0, 1.0)
    shift = np.where(aspect > 1.0, 0.5 * w * (1.0 - sin), 0.0)
    shift = np.minimum(shift, 0.25 * ln)
    s1 = np.where((refined & 2) > 0, shift, 0.0)
    s2 = np.where((refined & 4) > 0, shift, 0.0)
    return q1 + s1[:, None] * u, q2 - s2[:, None] * u, shift


def _retip(q1: np.ndarray, q2: np.ndarray, width: np.ndarray, aspect: np.ndarray, refined: np.ndarray,
           shift: np.ndarray):
    """The tip of a rod's one free end again, from its length once the other end is carried under the
    occluder (`_extend_hidden`): `_tips` took sinθ from the visible stretch, shorter than the rod, and moved
    the free end too far in (on rendered frames 0.6 px short, median, against 0.08 px with both ends free).

    With the tips' length ℓ_t = a w sinθ and the free end's shift (w/2)(1 − sinθ) from its silhouette end
    (`shift`, where `_tips` put it), the rod's tip-to-tip length is the current one plus `shift` less the new
    shift: s' = (w/2 − (ℓ + shift) / (2a)) / (1 − 1/(2a)), clipped to [0, w/2] and to a quarter of the length.
    """
    one = ((refined & 6) == 2) | ((refined & 6) == 4)
    ok = one & (aspect > 1.0)
    if not ok.any():
        return q1, q2
    d = q2 - q1
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    w = np.maximum(width, 0.5)
    a = np.where(ok, aspect, 2.0)
    new = (0.5 * w - (ln + shift) / (2.0 * a)) / (1.0 - 1.0 / (2.0 * a))
    new = np.clip(new, 0.0, 0.5 * w)
    new = np.minimum(new, 0.25 * (ln + shift))
    move = np.where(ok, shift - new, 0.0)  # > 0: the free end moves out
    m1 = np.where((refined & 2) > 0, move, 0.0)
    m2 = np.where((refined & 4) > 0, move, 0.0)
    return q1 - m1[:, None] * u, q2 + m2[:, None] * u


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) inside the polygon (K, 2) (even-odd rule)."""
    x = pts[:, 0][:, None]
    y = pts[:, 1][:, None]
    x1, y1 = poly[:, 0][None], poly[:, 1][None]
    x2, y2 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = ((y1 > y) != (y2 > y)) & (x < (x2 - x1) * (y - y1) / (y2 - y1) + x1)
    return (np.sum(cross, axis=1) % 2) == 1


def _best_per_color(t: Table, n: int) -> tuple[Table, np.ndarray]:
    """The `n` best-scored rows of each colour, and the mask of those rows."""
    keep = np.zeros(len(t), bool)
    for c in np.unique(t["color"]):
        rows = np.nonzero(t["color"] == c)[0]
        keep[rows[np.argsort(-t["score"][rows], kind="stable")[:n]]] = True
    return t.select(keep), keep


def _cut_long(p1, p2, lab, npix, wrms, max_length):
    """Cut pieces longer than 1.12 × max_length (px, one per piece or one for all; rods touching end to end)
    into equal parts.
    """
    length = np.linalg.norm(p2 - p1, axis=1)
    max_length = np.broadcast_to(np.asarray(max_length, dtype=np.float64), length.shape)
    long_ = length > 1.12 * max_length
    if not np.any(long_):
        return p1, p2, lab, npix, wrms
    # all long pieces at once, piece by piece in order: part j of k runs from t = j / k to (j + 1) / k along
    # the piece (np.linspace(0, 1, k + 1)'s values: j · (1 / k), the last one 1)
    idx = np.nonzero(long_)[0]
    k = np.ceil(length[idx] / (1.12 * max_length[idx])).astype(np.int64)
    rep = np.repeat(idx, k)
    kr = np.repeat(k, k)
    j = np.arange(len(rep)) - np.repeat(np.cumsum(k) - k, k)
    step = 1.0 / kr
    ta = j * step
    tb = np.where(j + 1 == kr, 1.0, (j + 1) * step)
    d = p2[rep] - p1[rep]
    a = p1[rep] + ta[:, None] * d
    b = p1[rep] + tb[:, None] * d
    keep = ~long_
    return (np.concatenate([p1[keep], a]), np.concatenate([p2[keep], b]), np.concatenate([lab[keep], lab[rep]]),
            np.concatenate([npix[keep], npix[rep] / kr]), np.concatenate([wrms[keep], wrms[rep]]))


@functools.lru_cache(maxsize=8)
def _cached_detector(palette_json: str, options: str) -> ColorDetector:
    return ColorDetector(Palette.from_dict(json.loads(palette_json)), **json.loads(options))


def detect_rods(image: np.ndarray, *, palette: Palette, min_length: float = 12.0, max_length: float | None = None,
                width: float | None = None, expected: int | None = None,
                roi: Sequence[Sequence[float]] | None = None, min_score: float = 0.4, refine: bool = True,
                bits: int = 5) -> Table:
    """Detect the rods of the palette's tracked colours in one image.

    Parameters
    ----------
    image : (H, W, 3) uint8 ndarray
        BGR (as OpenCV reads it).
    palette : tracker.config.Palette
        Learned colour models (``rodtrack palette learn``) are used when present, else defaults around
        each colour's rgb.
    min_length, max_length, width, expected, roi, min_score, refine, bits
        See `ColorDetector`.

    Returns
    -------
    tracker.store.Table
        One row per rod: color (i2, palette index), x1, y1, x2, y2 (f4, px, origin at the centre of the
        top-left pixel; endpoint order arbitrary), width (f4, apparent width, px), score (f4, 0–1).

    Examples
    --------
    >>> import numpy as np, cv2
    >>> from tracker.config import default_palette
    >>> img = np.full((120, 160, 3), (152, 150, 145), np.uint8)           # the wall, BGR
    >>> _ = cv2.line(img, (30, 60), (120, 40), (65, 48, 118), 6)          # a red rod
    >>> t = detect_rods(img, palette=default_palette())
    >>> default_palette().names[int(t["color"][0])], len(t)
    ('red', 1)
    """
    options = {"min_length": min_length, "max_length": max_length, "width": width, "expected": expected,
               "roi": None if roi is None else np.asarray(roi, dtype=float).tolist(), "min_score": min_score,
               "refine": refine, "bits": bits}
    try:
        key = json.dumps(options)
    except TypeError:
        raise ValueError("detect_rods: options must be numbers, lists or None") from None
    det = _cached_detector(json.dumps(palette.to_dict(), sort_keys=True), key)
    return det(image)
