"""Stereo correspondence of 2D rods: which rod of camera 1 is which of camera 2, and which endpoints pair.

Per frame and colour every (camera-1 rod, camera-2 rod) pair is a candidate with two *hypotheses*, one per
endpoint pairing (direct: endpoint k ↔ endpoint k, swapped: endpoint k ↔ endpoint 1 − k). A hypothesis

1. passes the *epipolar gate* when both endpoint correspondences lie within `MatchOptions.gate_px` of the
   epipolar constraint (Sampson distance in ideal pixels, both views together);
2. is triangulated (`reconstruct.triangulate.triangulate_ideal`), must lie in front of both cameras and
   have a length L within `MatchOptions.length_range` of a rod type ℓ of its colour (the *length gate*);
3. costs the summed reprojection error of its four observations (2 endpoints × 2 views, px) plus
   ``length_weight · |L/ℓ − 1|``.

A pair costs its cheaper hypothesis. The pairs of one colour form a bipartite graph; each connected
component with one edge is matched directly, larger ones by `scipy.optimize.linear_sum_assignment` with a
no-match option (leaving a camera-1 and a camera-2 rod unmatched costs `MatchOptions.no_match_cost`).
Rods left unmatched are kept as single-view rods.

The *joint* mode also uses the previous frame's 3D rods. Components where some rod has two or more
hypotheses within `MatchOptions.tie_margin` of its best one are *ambiguous*; for them the 3-way ("axial")
assignment of camera-1 rods × camera-2 rods × previous-frame rods, with the cost of each hypothesis lowered
by ``prev_weight · (prev_gate − d)`` for a previous rod at symmetric endpoint distance d < prev_gate, is
solved exactly as a binary integer programme (`scipy.optimize.milp`, HiGHS), all ambiguous components of a
frame in one programme. Unambiguous components are matched as in the plain mode.

Everything is vectorised over all candidate pairs of a frame: one matrix product gives the epipolar
constraint of every endpoint combination, one batched Gauss–Newton triangulates every gated hypothesis.

References
----------
Puzyrev et al., "Cooling of a granular gas mixture in microgravity", npj Microgravity (2024), and the
ParticleTracking code it used (per-colour Hungarian matching on reprojection errors, joint matching
with the previous frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from reconstruct.camera import Camera, StereoRig
from reconstruct.triangulate import epipolar_distance, fundamental_matrix, triangulate_ideal

__all__ = [
    "FrameMatch",
    "MatchError",
    "MatchOptions",
    "StereoMatcher",
    "joint_assignment",
    "match_frame",
    "reconstruct_experiment",
    "rod_distance",
]


class MatchError(ValueError):
    """Bad input to the matcher; the message names the parameter and the rule."""


@dataclass(frozen=True)
class MatchOptions:
    """Gates and weights of the stereo matcher.

    Parameters
    ----------
    gate_px : float
        Epipolar gate: the largest Sampson distance (ideal px, both views together) of each endpoint
        correspondence of a hypothesis.
    no_match_cost : float
        Cost (px) of leaving one camera-1 rod and one camera-2 rod unmatched; a pair is matched only when its
        cost is lower.
    length_range : (float, float)
        Gate on L/ℓ, the triangulated length over the rod type's length.
    length_weight : float
        Cost per unit relative length error |L/ℓ − 1|, px.
    tie_margin : float
        Joint mode: hypotheses of a rod within this cost (px) of its best one make its component ambiguous.
    prev_gate : float
        Joint mode: largest symmetric endpoint distance (m) between a hypothesis and a previous-frame rod for
        the two to be associated.
    prev_weight : float
        Joint mode: cost bonus per m of distance below `prev_gate`, px/m (1000 = 1 px per mm).
    one_end : bool
        Also match the rods left unmatched whose two views agree on one end only (one view shortened by an
        occluding object or run on past the rod's end; `StereoMatcher._one_end`).
    one_end_tolerance : float
        One-end matches: largest |L/ℓ − 1| of the length from the agreeing end to the far end kept.
    one_end_min : float
        One-end matches: shortest reach of the other view's far end from the agreeing end, in ℓ.
    one_end_cost : float
        One-end matches: cost (px) added to each candidate, so that a rod matched on both ends is preferred.
    """

    gate_px: float = 6.0
    no_match_cost: float = 40.0
    length_range: tuple[float, float] = (0.6, 1.4)
    length_weight: float = 20.0
    tie_margin: float = 2.0
    prev_gate: float = 5e-3
    prev_weight: float = 1000.0
    one_end: bool = True
    one_end_tolerance: float = 0.1
    one_end_min: float = 0.4
    one_end_cost: float = 10.0

    def __post_init__(self) -> None:
        for name in ("gate_px", "no_match_cost", "length_weight", "tie_margin", "prev_gate", "prev_weight",
                     "one_end_tolerance", "one_end_min", "one_end_cost"):
            v = getattr(self, name)
            try:
                ok = np.isfinite(float(v)) and float(v) >= 0 and (name not in ("gate_px", "prev_gate") or v > 0)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise MatchError(f"match options: {name} must be a finite number "
                                 f"{'> 0' if name in ('gate_px', 'prev_gate') else '>= 0'}, got {v!r}")
            object.__setattr__(self, name, float(v))
        try:
            lo, hi = (float(x) for x in self.length_range)
        except (TypeError, ValueError):
            raise MatchError(f"match options: length_range must be two numbers, got {self.length_range!r}") from None
        if not (0 <= lo < 1 < hi and np.isfinite(hi)):
            raise MatchError(f"match options: length_range must satisfy 0 <= low < 1 < high, got {self.length_range!r}")
        object.__setattr__(self, "length_range", (lo, hi))
        if not isinstance(self.one_end, bool | np.bool_):
            raise MatchError(f"match options: one_end must be True or False, got {self.one_end!r}")
        object.__setattr__(self, "one_end", bool(self.one_end))


@dataclass
class FrameMatch:
    """The rods of one frame.

    Attributes
    ----------
    color : (M,) int ndarray
        Palette index.
    rodtype : (M,) int ndarray
        1-based rod type, 0 = unknown.
    p1, p2 : (M, 3) float64 ndarray
        Endpoints, world m; NaN for single-view rods. p1 is triangulated from camera 1's first endpoint.
    reproj_err : (M,) float64 ndarray
        RMS reprojection error of the four observations, px (image pixels); NaN for single-view rods.
    det : (M, 2) int ndarray
        Row of each rod in the camera-1 and camera-2 detections given to the matcher, -1 = not seen.
    swapped : (M,) bool ndarray
        Whether camera 2's endpoints pair in swapped order (x2, y2 of camera 2 with p1).
    one_end : (M,) bool ndarray
        Matched on one end (`MatchOptions.one_end`): one view's far endpoint is not on the 3D rod's end.
    """

    color: np.ndarray
    rodtype: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    reproj_err: np.ndarray
    det: np.ndarray
    swapped: np.ndarray
    one_end: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.one_end is None:
            self.one_end = np.zeros(len(self.color), dtype=bool)

    def __len__(self) -> int:
        return len(self.color)

    @property
    def matched(self) -> np.ndarray:
        """(M,) bool: seen by both cameras (3D endpoints known)."""
        return np.all(self.det >= 0, axis=1)


def rod_distance(a1: np.ndarray, a2: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Symmetric endpoint distance ``min(|a1−b1| + |a2−b2|, |a1−b2| + |a2−b1|) / 2`` of rods a and b.

    Parameters
    ----------
    a1, a2, b1, b2 : (..., 3) array_like
        Endpoints, m (broadcast against each other).

    Returns
    -------
    (...) float64 ndarray, m
    """
    d = lambda p, q: np.linalg.norm(np.asarray(p) - np.asarray(q), axis=-1)  # noqa: E731
    return np.minimum(d(a1, b1) + d(a2, b2), d(a1, b2) + d(a2, b1)) / 2.0


# --------------------------------------------------------------------------------------------------------
# the matcher
# --------------------------------------------------------------------------------------------------------
def _segment_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + c)`` for every (s, c), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    first = np.cumsum(counts) - counts
    return np.arange(total) - np.repeat(first, counts) + np.repeat(starts, counts)


class StereoMatcher:
    """Matches the 2D rods of two cameras frame by frame; holds what depends only on the rig and experiment.

    Parameters
    ----------
    rig : StereoRig or (Camera, Camera)
        The two cameras (a rig's first two), camera 1 first.
    experiment : tracker.config.Experiment
        Palette (colour count), rod types (ℓ, d) and composition (`Experiment.types_of_color`).
    options : MatchOptions, optional
    backend : {"numba", "numpy"}
        Kernel of the hypothesis evaluation: compiled (`reconstruct._kernels`, default) or the pure-numpy
        reference.

    Notes
    -----
    Rod type of a 3D rod: the colour's single type when it has one (composition, else the palette's
    ``rodtype``); otherwise the type whose diameter, projected at the rod's depth in each camera
    (``f d / z``), is closest in log ratio to the detections' apparent widths; 0 when no width is known.
    """

    def __init__(self, rig: StereoRig | tuple[Camera, Camera], experiment: Any, *,
                 options: MatchOptions | None = None, backend: str = "numba"):
        if backend not in ("numba", "numpy"):
            raise MatchError(f"backend: must be 'numba' or 'numpy', got {backend!r}")
        self.backend = backend
        if isinstance(rig, StereoRig):
            if len(rig) < 2:
                raise MatchError(f"rig: stereo matching needs two cameras, got {rig.names}")
            self.cams = (rig[rig.names[0]], rig[rig.names[1]])
        else:
            self.cams = tuple(rig)
            if len(self.cams) != 2 or not all(isinstance(c, Camera) for c in self.cams):
                raise MatchError("rig: expected a StereoRig or two Camera objects")
        self.options = options or MatchOptions()
        self.experiment = experiment
        self.F = fundamental_matrix(self.cams)
        self.P = np.stack([c.P for c in self.cams])
        self.focal = np.array([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in self.cams])
        types = experiment.rod_types
        self.diameters = np.array([t.diameter for t in types])
        ncol = len(experiment.palette)
        self.n_colors = ncol
        maxk = len(types)
        # per colour: candidate type numbers (1-based, 0 = padding) and their lengths (NaN = padding)
        self.color_types = np.zeros((ncol, maxk), dtype=np.int64)
        for c in range(ncol):
            ts = list(experiment.types_of_color(c))
            if not ts and experiment.palette[c].rodtype is not None:
                ts = [experiment.palette[c].rodtype]
            if not ts:
                ts = list(range(1, maxk + 1))
            self.color_types[c, : len(ts)] = ts
        lengths = np.array([t.length for t in types])
        self.color_lengths = np.where(self.color_types > 0, lengths[np.maximum(self.color_types - 1, 0)], np.nan)
        self.single_type = np.where((self.color_types > 0).sum(axis=1) == 1, self.color_types[:, 0], 0)

    # ---- public -------------------------------------------------------------------------------------
    def match(self, dets1: Any, dets2: Any, *, prev: Any = None, joint: bool = False) -> FrameMatch:
        """Match one frame's detections.

        Parameters
        ----------
        dets1, dets2 : Table or mapping
            Detections of camera 1 and camera 2 in one frame: ``color`` (N,), ``x1, y1, x2, y2`` (N,) px,
            optionally ``width`` (N,) px (NaN or ≤ 0 = unknown).
        prev : Table, mapping or FrameMatch, optional
            The previous frame's 3D rods: ``color`` (M,), ``p1``, ``p2`` (M, 3) m; rows with NaN are ignored.
            Used only when `joint`.
        joint : bool
            Resolve ambiguous components with the previous frame (module docstring).

        Returns
        -------
        FrameMatch
            ``det`` indexes the rows of `dets1` and `dets2`.
        """
        c1, e1, w1 = _read_dets(dets1, "dets1", self.n_colors)
        c2, e2, w2 = _read_dets(dets2, "dets2", self.n_colors)
        u1 = self.cams[0].undistort(e1.reshape(-1, 2)).reshape(-1, 2, 2)
        u2 = self.cams[1].undistort(e2.reshape(-1, 2)).reshape(-1, 2, 2)
        pv = _read_prev(prev) if joint and prev is not None else None
        return self.match_undistorted(c1, e1, u1, w1, c2, e2, u2, w2, prev=pv, joint=joint)

    def match_undistorted(self, col1: np.ndarray, px1: np.ndarray, und1: np.ndarray, width1: np.ndarray,
                          col2: np.ndarray, px2: np.ndarray, und2: np.ndarray, width2: np.ndarray, *,
                          prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                          joint: bool = False) -> FrameMatch:
        """`match` on prepared arrays (no validation): the stage function undistorts a whole file at once.

        Parameters
        ----------
        col1, col2 : (N1,), (N2,) int ndarray
            Palette indices.
        px1, px2 : (N1, 2, 2), (N2, 2, 2) float ndarray
            Image (distorted) endpoints ``[rod, endpoint, (x, y)]``, px.
        und1, und2 : (N1, 2, 2), (N2, 2, 2) float ndarray
            The same, undistorted (ideal pixels); NaN rows are never matched.
        width1, width2 : (N1,), (N2,) float ndarray
            Apparent widths, px (NaN = unknown).
        prev : (color (M,), p1 (M, 3), p2 (M, 3)), optional
            Previous frame's 3D rods (finite rows only).
        joint : bool
        """
        opt = self.options
        n1, n2 = len(col1), len(col2)
        und1 = np.ascontiguousarray(und1, dtype=np.float64).reshape(n1, 2, 2)
        und2 = np.ascontiguousarray(und2, dtype=np.float64).reshape(n2, 2, 2)
        ok1 = np.all(np.isfinite(und1.reshape(n1, 4)), axis=1)
        ok2 = np.all(np.isfinite(und2.reshape(n2, 4)), axis=1)
        # ---- candidate pairs of equal colour
        idx2 = np.flatnonzero(ok2)
        order2 = idx2[np.argsort(col2[idx2], kind="stable")]
        sc2 = col2[order2]
        idx1 = np.flatnonzero(ok1)
        s = np.searchsorted(sc2, col1[idx1], "left")
        e = np.searchsorted(sc2, col1[idx1], "right")
        cnt = e - s
        ii = np.repeat(idx1, cnt).astype(np.int64)
        jj = order2[_segment_ranges(s, cnt)].astype(np.int64)
        # ---- both endpoint pairings of every pair: epipolar gate, triangulation, length gate, cost
        lengths = np.ascontiguousarray(self.color_lengths[col1])
        args = (ii, jj, und1, und2, self.F, self.P, opt.gate_px, lengths, opt.length_range[0], opt.length_range[1],
                opt.length_weight, opt.no_match_cost)
        if self.backend == "numba":
            from reconstruct import _kernels

            hp, hs, cost, X = _kernels.hypotheses(*args, 3)
        else:
            hp, hs, cost, X = _hypotheses_numpy(*args)
        hi, hj = ii[hp], jj[hp]
        # ---- the best hypothesis of each pair
        pairs, pinv = np.unique(hp, return_inverse=True)
        best = _cheapest_per_key(pinv, cost)  # pinv holds every pair: one hypothesis index per pair
        ei, ej = ii[pairs], jj[pairs]
        chosen = self._assign(ei, ej, best, cost, hi, hj, hp, pinv, X, col1, n1, n2, prev, joint)
        one = np.zeros(len(hi), dtype=bool)
        if opt.one_end:
            chosen, hi, hj, hs, X, one = self._one_end(chosen, hi, hj, hs, X, col1, col2, und1, und2, ok1, ok2)
        return self._build(chosen, hi, hj, hs, X, one, col1, col2, px1, px2, width1, width2, n1, n2)

    def _one_end(self, chosen, hi, hj, hs, X, col1, col2, und1, und2, ok1, ok2):
        """The one-end pass (`MatchOptions.one_end`): rods left unmatched whose two views agree on one end only
        are matched (one Hungarian assignment with the no-match option), and matched rods whose length is off
        by more than `MatchOptions.one_end_tolerance` take their one-end reconstruction when it fits ℓ (a view
        shortened along the epipolar direction passes the two-end gate with a wrong end). Returns `chosen`,
        `hi`, `hj`, `hs`, `X` with the new hypotheses appended and the repaired ones replaced, and which
        hypotheses are one-end ones.
        """
        X = X.copy()
        hs = hs.astype(bool)
        one = np.zeros(len(hi), dtype=bool)
        # matched rods of the wrong length
        ell = self.color_lengths[col1[hi[chosen]]]
        L = np.linalg.norm(X[chosen, 1] - X[chosen, 0], axis=1)
        with np.errstate(invalid="ignore"):
            off = np.nanmin(np.abs(L[:, None] / ell - 1.0), axis=1) > self.options.one_end_tolerance
        if off.any():
            k = chosen[off]
            src, cs, cX, cost = self._one_end_candidates(hi[k], hj[k], col1, und1, und2)
            if len(src):
                pick = _cheapest_per_key(src, cost)
                h = k[src[pick]]
                X[h], hs[h], one[h] = cX[pick], cs[pick], True
        # rods left unmatched
        left1 = ok1.copy()
        left1[hi[chosen]] = False
        left2 = ok2.copy()
        left2[hj[chosen]] = False
        r1, r2 = np.flatnonzero(left1), np.flatnonzero(left2)
        a, b = np.nonzero(col1[r1][:, None] == col2[r2][None, :])
        src, cs, cX, cost = self._one_end_candidates(r1[a], r2[b], col1, und1, und2)
        if len(src):
            ci, cj = r1[a][src], r2[b][src]
            cand = _cheapest_per_key(src, cost)
            pick = cand[self._lsa(np.arange(len(cand)), ci[cand], cj[cand], np.arange(len(cand)), cost[cand])]
            chosen = np.concatenate([chosen, len(hi) + np.arange(len(pick))])
            hi, hj = np.concatenate([hi, ci[pick]]), np.concatenate([hj, cj[pick]])
            hs, X = np.concatenate([hs, cs[pick]]), np.concatenate([X, cX[pick]])
            one = np.concatenate([one, np.ones(len(pick), dtype=bool)])
        return chosen, hi, hj, hs, X, one

    def _one_end_candidates(self, i: np.ndarray, j: np.ndarray, col1: np.ndarray, und1: np.ndarray,
                            und2: np.ndarray) -> tuple[np.ndarray, ...]:
        """One-end reconstructions of the candidate pairs (i, j) (rows of camera 1 and camera 2, same colour).

        Returns
        -------
        src : (m,) int ndarray
            The pair (index into `i`, `j`) of each candidate that passed (a pair may have up to four: anchors ×
            far ends).
        swapped : (m,) bool ndarray
            Camera 2's endpoint pairing (as in `FrameMatch`).
        X : (m, 2, 3) float ndarray
            Endpoints, the first one at camera 1's first endpoint, m.
        cost : (m,) float ndarray
            px.

        Notes
        -----
        A candidate is a pair and one endpoint of each (the *anchor*) within the epipolar gate; the anchor is
        triangulated. Each view's rod line back-projects to a plane; the far endpoint of one view, intersected
        (as a ray) with the other view's plane, is that view's far end in 3D. The far end kept is the one whose
        length from the anchor is within `MatchOptions.one_end_tolerance` of a rod type of the colour (the
        closer of the two), provided both far ends lie on the same side of the anchor and the other view's is
        at least `MatchOptions.one_end_min` ℓ away (a stub fixes no direction). The far ray must meet the plane
        at more than 10° (a rod near an epipolar plane fixes no far end; such rods pass the two-end gate
        anyway). A candidate costs the anchor's reprojection error (both views, px) plus
        ``length_weight · |L/ℓ − 1| + one_end_cost``.
        """
        opt = self.options
        none = (np.zeros(0, np.int64), np.zeros(0, bool), np.zeros((0, 2, 3)), np.zeros(0))
        if len(i) == 0:
            return none
        ea = np.tile([0, 0, 1, 1], len(i))
        eb = np.tile([0, 1, 0, 1], len(i))
        src = np.repeat(np.arange(len(i)), 4)
        i, j = i[src], j[src]
        x1a, x1f = und1[i, ea], und1[i, 1 - ea]
        x2a, x2f = und2[j, eb], und2[j, 1 - eb]
        keep = epipolar_distance(self.F, x1a, x2a) <= opt.gate_px
        if not keep.any():
            return none
        src, i, ea, eb, x1a, x1f, x2a, x2f = (v[keep] for v in (src, i, ea, eb, x1a, x1f, x2a, x2f))
        A, res = triangulate_ideal(self.P[0], self.P[1], x1a, x2a)
        anchor_err = np.sqrt((res ** 2).sum(axis=(1, 2)))
        h = lambda x: np.concatenate([x, np.ones((len(x), 1))], axis=1)  # noqa: E731
        planes = [np.cross(h(x1a), h(x1f)) @ self.P[0], np.cross(h(x2a), h(x2f)) @ self.P[1]]  # (m, 4) each
        far, sin = [], []
        for c, xf in ((0, x1f), (1, x2f)):
            centre = self.cams[c].center
            ray = np.linalg.solve(self.P[c][:, :3], h(xf).T).T  # (m, 3)
            n, d0 = planes[1 - c][:, :3], planes[1 - c][:, 3]
            nr = np.einsum("mk,mk->m", n, ray)
            with np.errstate(invalid="ignore", divide="ignore"):
                far.append(centre - ((n @ centre + d0) / nr)[:, None] * ray)
                sin.append(np.abs(nr) / (np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1)))
        d = [f - A for f in far]
        L = np.stack([np.linalg.norm(x, axis=1) for x in d], axis=1)  # (m, 2 views)
        ell = self.color_lengths[col1[i]]  # (m, types), NaN = padding
        with np.errstate(invalid="ignore"):
            rel = np.nanmin(np.abs(L[:, :, None] / ell[:, None, :] - 1.0), axis=2)  # (m, 2)
            reach = np.nanmax(L[:, :, None] / ell[:, None, :], axis=2)
        good = np.argmin(np.where(np.isfinite(rel), rel, np.inf), axis=1)
        rows = np.arange(len(i))
        Xf = np.where((good == 0)[:, None], far[0], far[1])
        depth = np.stack([p @ self.P[c][2, :3] + self.P[c][2, 3] for c in (0, 1) for p in (A, Xf)], axis=1)
        with np.errstate(invalid="ignore"):
            ok = ((rel[rows, good] <= opt.one_end_tolerance) & (reach[rows, 1 - good] >= opt.one_end_min)
                  & (np.einsum("mk,mk->m", d[0], d[1]) > 0) & (np.minimum(sin[0], sin[1]) > _SIN_10)
                  & np.all(depth > 0, axis=1) & np.isfinite(anchor_err))
        if not ok.any():
            return none
        X = np.where((ea == 0)[:, None, None], np.stack([A, Xf], axis=1), np.stack([Xf, A], axis=1))
        cost = anchor_err + opt.length_weight * rel[rows, good] + opt.one_end_cost
        return src[ok], (ea != eb)[ok], X[ok], cost[ok]

    # ---- assignment ---------------------------------------------------------------------------------
    def _assign(self, ei, ej, best, cost, hi, hj, hp, pinv, X, col1, n1, n2, prev, joint) -> np.ndarray:
        """Chosen hypothesis indices (into the gated hypotheses).

        A pair whose two rods have no other candidate is a component of its own and takes its best
        hypothesis; the other pairs go to one Hungarian assignment (components need no separating: the
        assignment of their union is the union of their assignments). In joint mode the components with an
        ambiguous rod go to `joint_assignment` instead.
        """
        opt = self.options
        npairs = len(ei)
        if npairs == 0:
            return np.zeros(0, dtype=np.int64)
        deg1 = np.bincount(ei, minlength=n1)
        deg2 = np.bincount(ej, minlength=n2)
        single = (deg1[ei] == 1) & (deg2[ej] == 1)
        amb_edge = np.zeros(npairs, dtype=bool)
        if joint and prev is not None and len(prev[0]):
            # a rod with two or more hypotheses within tie_margin of its best one makes its component ambiguous
            amb_rod = []
            for rod, nrod in ((hi, n1), (hj, n2)):
                bestc = np.full(nrod, np.inf)
                np.minimum.at(bestc, rod, cost)
                close = cost <= bestc[rod] + opt.tie_margin
                amb_rod.append(np.bincount(rod[close], minlength=nrod) >= 2)
            touch = amb_rod[0][ei] | amb_rod[1][ej]
            if touch.any():
                lab = np.arange(npairs)  # component label of each pair; single pairs are their own
                rest = np.flatnonzero(~single)
                if len(rest):
                    from scipy.sparse import coo_matrix
                    from scipy.sparse.csgraph import connected_components

                    g = coo_matrix((np.ones(len(rest)), (ei[rest], n1 + ej[rest])), shape=(n1 + n2, n1 + n2))
                    _, node_lab = connected_components(g, directed=False)
                    lab[rest] = npairs + node_lab[ei[rest]]
                amb_edge = np.isin(lab, lab[touch])
        chosen = [best[single & ~amb_edge]]
        multi = np.flatnonzero(~single & ~amb_edge)
        if len(multi):
            chosen.append(self._lsa(multi, ei, ej, best, cost))
        amb = np.flatnonzero(amb_edge)
        if len(amb):
            chosen.append(self._joint(amb, pinv, hi, hj, cost, X, col1, prev))
        return np.concatenate(chosen).astype(np.int64)

    def _lsa(self, edges, ei, ej, best, cost) -> np.ndarray:
        """Hungarian assignment of the given pairs with a no-match option for every rod."""
        from scipy.optimize import linear_sum_assignment

        u = self.options.no_match_cost
        ri, ri_inv = np.unique(ei[edges], return_inverse=True)
        rj, rj_inv = np.unique(ej[edges], return_inverse=True)
        a, b = len(ri), len(rj)
        big = 1e6
        C = np.full((a + b, b + a), big)
        C[ri_inv, rj_inv] = cost[best[edges]]
        C[:a, b:] = np.where(np.eye(a, dtype=bool), u / 2, big)
        C[a:, :b] = np.where(np.eye(b, dtype=bool), u / 2, big)
        C[a:, b:] = 0.0
        rows, cols = linear_sum_assignment(C)
        sel = (rows < a) & (cols < b)
        edge_of = np.full((a, b), -1, dtype=np.int64)
        edge_of[ri_inv, rj_inv] = edges
        e = edge_of[rows[sel], cols[sel]]
        return best[e[e >= 0]]

    def _joint(self, edges, pinv, hi, hj, cost, X, col1, prev) -> np.ndarray:
        """3-way assignment of the ambiguous components with the previous frame's rods (one MILP)."""
        opt = self.options
        in_amb = np.isin(pinv, edges)
        hyp = np.flatnonzero(in_amb)
        pc, pp1, pp2 = prev
        hcol = col1[hi[hyp]]
        # distances of every ambiguous hypothesis to every previous rod of its colour
        same = hcol[:, None] == pc[None, :]
        dist = rod_distance(X[hyp, 0][:, None], X[hyp, 1][:, None], pp1[None], pp2[None])
        dist = np.where(same, dist, np.inf)
        return hyp[joint_assignment(hi[hyp], hj[hyp], cost[hyp], dist, no_match_cost=opt.no_match_cost,
                                    prev_gate=opt.prev_gate, prev_weight=opt.prev_weight)]

    # ---- output -------------------------------------------------------------------------------------
    def _build(self, chosen, hi, hj, hs, X, one, col1, col2, px1, px2, width1, width2, n1, n2) -> FrameMatch:
        ci, cj = hi[chosen], hj[chosen]
        m = len(chosen)
        used1 = np.zeros(n1, dtype=bool)
        used1[ci] = True
        used2 = np.zeros(n2, dtype=bool)
        used2[cj] = True
        r1 = np.flatnonzero(~used1)
        r2 = np.flatnonzero(~used2)
        Xc = X[chosen]  # (m, 2, 3)
        sw = hs[chosen].astype(bool)
        # reprojection error in the image pixels the detections were given in
        pts = Xc.reshape(-1, 3)
        e1 = self.cams[0].project(pts) - px1[ci].reshape(-1, 2)
        b = np.where(sw[:, None, None], px2[cj][:, ::-1], px2[cj])
        e2 = self.cams[1].project(pts) - b.reshape(-1, 2)
        sq = (e1 ** 2).sum(axis=1).reshape(m, 2).sum(axis=1) + (e2 ** 2).sum(axis=1).reshape(m, 2).sum(axis=1)
        err = np.sqrt(sq / 4.0)
        color = np.concatenate([col1[ci], col1[r1], col2[r2]]).astype(np.int64)
        rodtype = np.concatenate([
            self._types(col1[ci], Xc, width1[ci], width2[cj]),
            self.single_type[col1[r1]], self.single_type[col2[r2]],
        ])
        nan3 = np.full((len(r1) + len(r2), 3), np.nan)
        p1 = np.concatenate([Xc[:, 0], nan3])
        p2 = np.concatenate([Xc[:, 1], nan3])
        det = np.concatenate([
            np.stack([ci, cj], axis=1),
            np.stack([r1, np.full(len(r1), -1)], axis=1),
            np.stack([np.full(len(r2), -1), r2], axis=1),
        ]).astype(np.int64)
        reproj = np.concatenate([err, np.full(len(r1) + len(r2), np.nan)])
        swapped = np.concatenate([sw, np.zeros(len(r1) + len(r2), dtype=bool)])
        one_end = np.concatenate([one[chosen], np.zeros(len(r1) + len(r2), dtype=bool)])
        order = np.lexsort((det[:, 1], det[:, 0], det[:, 0] < 0, color))
        return FrameMatch(color[order], rodtype[order], p1[order], p2[order], reproj[order], det[order],
                          swapped[order], one_end[order])

    def _types(self, color: np.ndarray, X: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """Rod type of matched rods: the colour's single type, else by apparent width (class Notes)."""
        t = self.single_type[color].copy()
        todo = np.flatnonzero(t == 0)
        if len(todo) == 0:
            return t
        centre = X[todo].mean(axis=1)  # (k, 3)
        z = np.einsum("cj,kj->kc", self.P[:, 2, :3], centre) + self.P[:, 2, 3]  # (k, 2 cams)
        w = np.stack([w1[todo], w2[todo]], axis=1)
        cand = self.color_types[color[todo]]  # (k, maxtypes), 0 = padding
        dia = np.where(cand > 0, self.diameters[np.maximum(cand - 1, 0)], np.nan)  # (k, maxtypes)
        pred = self.focal[None, :, None] * dia[:, None, :] / z[:, :, None]  # (k, cam, type)
        with np.errstate(invalid="ignore", divide="ignore"):
            lr = np.abs(np.log(w[:, :, None] / pred))
        valid = np.isfinite(lr)
        score = np.where(valid, lr, 0.0).sum(axis=1)
        nvalid = valid.sum(axis=1)
        score = np.where((nvalid > 0) & (cand > 0), score / np.maximum(nvalid, 1), np.inf)
        k = np.argmin(score, axis=1)
        known = np.isfinite(score[np.arange(len(todo)), k])
        t[todo] = np.where(known, cand[np.arange(len(todo)), k], 0)
        return t


_SIN_10 = float(np.sin(np.radians(10.0)))  # one-end matches: least angle of a far ray to the other view's plane


def _cheapest_per_key(key: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Index of the cheapest entry of each distinct `key`, in the order of the keys."""
    order = np.lexsort((cost, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    return order[first]


def _hypotheses_numpy(ii: np.ndarray, jj: np.ndarray, und1: np.ndarray, und2: np.ndarray, F: np.ndarray,
                      P: np.ndarray, gate: float, lengths: np.ndarray, lo: float, hi: float, length_weight: float,
                      max_cost: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Evaluate both endpoint pairings of every candidate pair (numpy reference of `_kernels.hypotheses`).

    Parameters
    ----------
    ii, jj : (Q,) int ndarray
        Camera-1 and camera-2 rod of each candidate pair.
    und1, und2 : (N1, 2, 2), (N2, 2, 2) float ndarray
        Ideal-pixel endpoints.
    F : (3, 3) fundamental matrix; P : (2, 3, 4) ideal projection matrices.
    gate : float
        Epipolar gate, px.
    lengths : (N1, k) float ndarray
        Rod-type lengths ℓ of each camera-1 rod's colour, m (NaN = padding).
    lo, hi, length_weight, max_cost : float
        Length gate on L/ℓ, length cost weight (px), largest cost kept (px).

    Returns
    -------
    pair : (H,) int ndarray
        Candidate pair of each hypothesis that passes the gates.
    swapped : (H,) int ndarray
        1 when camera 2's endpoints pair in swapped order.
    cost : (H,) float ndarray
        Summed reprojection error (4 observations, px) + ``length_weight · |L/ℓ − 1|``.
    X : (H, 2, 3) float ndarray
        Triangulated endpoints, m (the first from camera 1's first endpoint).
    """
    n1, n2 = len(und1), len(und2)
    h1 = np.concatenate([und1.reshape(-1, 2), np.ones((2 * n1, 1))], axis=1)  # rows 2i + a
    h2 = np.concatenate([und2.reshape(-1, 2), np.ones((2 * n2, 1))], axis=1)
    l2 = h1 @ F.T  # epipolar lines in image 2 of camera-1 endpoints
    l1 = h2 @ F  # epipolar lines in image 1 of camera-2 endpoints
    q1 = l2[:, 0] ** 2 + l2[:, 1] ** 2
    q2 = l1[:, 0] ** 2 + l1[:, 1] ** 2
    num = h2 @ l2.T  # (2 N2, 2 N1): x2ᵀ F x1 for every endpoint combination, one matrix product
    ia = np.stack([2 * ii, 2 * ii + 1], axis=1)  # (Q, 2) endpoint rows of camera 1
    jb = np.stack([2 * jj, 2 * jj + 1], axis=1)
    d = np.abs(num[jb[:, None, :], ia[:, :, None]]) / np.sqrt(q1[ia][:, :, None] + q2[jb][:, None, :])  # (Q, a, b)
    epi = np.stack([np.maximum(d[:, 0, 0], d[:, 1, 1]), np.maximum(d[:, 0, 1], d[:, 1, 0])], axis=1)
    hp, hs = np.nonzero(epi <= gate)
    hi_, hj = ii[hp], jj[hp]
    ub = und2[hj]
    ub = np.where(hs[:, None, None] == 1, ub[:, ::-1], ub)
    X, res = triangulate_ideal(P[0], P[1], und1[hi_].reshape(-1, 2), ub.reshape(-1, 2))
    nh = len(hp)
    X = X.reshape(nh, 2, 3)
    cost = np.linalg.norm(res, axis=2).reshape(nh, 4).sum(axis=1)
    z = X @ P[:, 2, :3].T + P[:, 2, 3]  # depths (H, endpoint, camera)
    L = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = L[:, None] / lengths[hi_]  # (H, k), NaN = padding
        rel = np.where((ratio >= lo) & (ratio <= hi), np.abs(ratio - 1.0), np.inf).min(axis=1, initial=np.inf)
    cost = cost + length_weight * rel
    keep = np.all(z.reshape(nh, 4) > 0, axis=1) & np.isfinite(cost) & (cost < max_cost)
    return hp[keep], hs[keep], cost[keep], X[keep]


def joint_assignment(hyp_i: np.ndarray, hyp_j: np.ndarray, cost: np.ndarray, dist: np.ndarray, *,
                     no_match_cost: float, prev_gate: float, prev_weight: float) -> np.ndarray:
    """Exact 3-way assignment of hypotheses to camera-1 rods, camera-2 rods and previous-frame rods.

    Chooses a set of hypotheses and, for each, at most one previous rod, such that every camera-1 rod,
    camera-2 rod and previous rod is used at most once, minimising
    ``Σ (cost_h − no_match_cost) − prev_weight · Σ (prev_gate − d_hk)`` over chosen hypotheses h and their
    associated previous rods k with ``d_hk < prev_gate``.

    Parameters
    ----------
    hyp_i, hyp_j : (H,) int ndarray
        Camera-1 and camera-2 rod of each hypothesis (any integer labels).
    cost : (H,) float ndarray
        Matching cost of each hypothesis, px.
    dist : (H, K) float ndarray
        Symmetric endpoint distance of each hypothesis to each previous rod, m (inf = not comparable).
    no_match_cost, prev_gate, prev_weight : float
        See `MatchOptions`.

    Returns
    -------
    (k,) int ndarray
        Indices of the chosen hypotheses, ascending.

    Notes
    -----
    First the relaxation without the previous-rod constraint is solved: each hypothesis takes its nearest
    previous rod, and a 2D assignment (`scipy.optimize.linear_sum_assignment`) picks the hypotheses. When
    the chosen hypotheses use distinct previous rods, that solution is feasible and so optimal for the 3-way
    problem (the relaxation's optimum is a lower bound); otherwise the binary programme is solved with
    `scipy.optimize.milp` (HiGHS).
    """
    return _joint_assignment(hyp_i, hyp_j, cost, dist, no_match_cost=no_match_cost, prev_gate=prev_gate,
                             prev_weight=prev_weight)[0]


def _joint_assignment(hyp_i: np.ndarray, hyp_j: np.ndarray, cost: np.ndarray, dist: np.ndarray, *,
                      no_match_cost: float, prev_gate: float, prev_weight: float) -> tuple[np.ndarray, bool]:
    """`joint_assignment`, also telling whether the integer programme was needed."""
    from scipy.optimize import Bounds, LinearConstraint, linear_sum_assignment, milp
    from scipy.sparse import coo_matrix

    hyp_i = np.asarray(hyp_i)
    hyp_j = np.asarray(hyp_j)
    cost = np.asarray(cost, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).reshape(len(cost), -1)
    nh = len(cost)
    if nh == 0:
        return np.zeros(0, dtype=np.int64), False
    # ---- the relaxation: every hypothesis with its nearest previous rod, a 2D assignment over (i, j)
    if dist.shape[1]:
        kbest = np.argmin(dist, axis=1)
        dbest = dist[np.arange(nh), kbest]
    else:
        kbest, dbest = np.full(nh, -1), np.full(nh, np.inf)
    near = dbest < prev_gate
    val = cost - no_match_cost - np.where(near, prev_weight * (prev_gate - np.where(near, dbest, 0.0)), 0.0)
    kbest = np.where(near, kbest, -1)
    ui, ri = np.unique(hyp_i, return_inverse=True)
    uj, rj = np.unique(hyp_j, return_inverse=True)
    V = np.zeros((len(ui), len(uj)))
    H = np.full((len(ui), len(uj)), -1, dtype=np.int64)
    order = np.lexsort((val, rj, ri))  # by (i, j), the cheapest hypothesis of each pair first
    first = np.ones(nh, dtype=bool)
    first[1:] = (ri[order][1:] != ri[order][:-1]) | (rj[order][1:] != rj[order][:-1])
    h1 = order[first]
    V[ri[h1], rj[h1]] = np.minimum(val[h1], 0.0)
    H[ri[h1], rj[h1]] = h1
    rows, cols = linear_sum_assignment(V)
    pick = (V[rows, cols] < 0) & (H[rows, cols] >= 0)
    chosen = np.sort(H[rows[pick], cols[pick]])
    used = kbest[chosen]
    used = used[used >= 0]
    if len(np.unique(used)) == len(used):
        return chosen, False
    # variables: one per hypothesis without a previous rod, one per (hypothesis, previous rod < gate)
    vh_pk, vk_pk = np.nonzero(dist < prev_gate)
    var_h = np.concatenate([np.arange(nh), vh_pk])
    var_k = np.concatenate([np.full(nh, -1), vk_pk])
    c = cost[var_h] - no_match_cost
    c[nh:] -= prev_weight * (prev_gate - dist[vh_pk, vk_pk])
    keep = c < 0  # a hypothesis that costs more than no match is never chosen
    var_h, var_k, c = var_h[keep], var_k[keep], c[keep]
    nv = len(c)
    if nv == 0:  # pragma: no cover - the relaxation then chose nothing and was returned above
        return np.zeros(0, dtype=np.int64), True
    _, ri = np.unique(hyp_i[var_h], return_inverse=True)
    _, rj = np.unique(hyp_j[var_h], return_inverse=True)
    rows = [ri, ri.max() + 1 + rj]
    off = ri.max() + rj.max() + 2
    has_k = var_k >= 0
    if has_k.any():
        _, rk = np.unique(var_k[has_k], return_inverse=True)
        rowk = np.full(nv, -1)
        rowk[has_k] = off + rk
        off += rk.max() + 1
    cols = [np.arange(nv), np.arange(nv)]
    if has_k.any():
        rows.append(rowk[has_k])
        cols.append(np.flatnonzero(has_k))
    A = coo_matrix((np.ones(sum(len(r) for r in rows)), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(off, nv)).tocsr()
    res = milp(c, constraints=LinearConstraint(A, -np.inf, 1.0), integrality=np.ones(nv),
               bounds=Bounds(0.0, 1.0))
    if res.x is None:  # pragma: no cover - HiGHS always solves a bounded feasible 0/1 programme
        raise RuntimeError(f"joint assignment: the integer programme failed ({res.message})")
    return np.unique(var_h[res.x > 0.5]), True


# --------------------------------------------------------------------------------------------------------
# input helpers and the functional interface
# --------------------------------------------------------------------------------------------------------
def _col(t: Any, name: str, where: str) -> np.ndarray:
    try:
        return np.asarray(t[name])
    except (KeyError, IndexError):
        raise MatchError(f"{where}: lacks column '{name}'") from None


def _read_dets(t: Any, where: str, n_colors: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Columns color (N,), endpoints (N, 2, 2) px, width (N,) px from a detections table of one frame."""
    color = _col(t, "color", where)
    if color.ndim != 1:
        raise MatchError(f"{where}: color must have shape (N,), got {color.shape}")
    if color.size and (color.dtype.kind not in "iu" and not np.all(color == np.round(color))):
        raise MatchError(f"{where}: color must hold integers (palette indices)")
    color = color.astype(np.int64)
    bad = (color < 0) | (color >= n_colors)
    if bad.any():
        raise MatchError(f"{where}: unknown colour index {int(color[bad][0])} (the palette has {n_colors} colours)")
    xy = np.stack([np.asarray(_col(t, k, where), dtype=np.float64) for k in ("x1", "y1", "x2", "y2")], axis=1)
    if xy.shape[0] != len(color):
        raise MatchError(f"{where}: columns must have equal length")
    try:
        width = np.asarray(t["width"], dtype=np.float64)
    except (KeyError, IndexError):
        width = np.full(len(color), np.nan)
    return color, xy.reshape(-1, 2, 2), width


def _read_prev(prev: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(prev, FrameMatch):
        c, p1, p2 = prev.color, prev.p1, prev.p2
    else:
        c, p1, p2 = (np.asarray(_col(prev, k, "prev")) for k in ("color", "p1", "p2"))
    c = np.asarray(c, dtype=np.int64).ravel()
    p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 3)
    p2 = np.asarray(p2, dtype=np.float64).reshape(-1, 3)
    if not (len(c) == len(p1) == len(p2)):
        raise MatchError("prev: color, p1 and p2 must have equal length")
    ok = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    return c[ok], p1[ok], p2[ok]


def match_frame(dets_cam1: Any, dets_cam2: Any, rig: StereoRig | tuple[Camera, Camera], experiment: Any, *,
                prev: Any = None, joint: bool = False, options: MatchOptions | None = None) -> FrameMatch:
    """Stereo-match one frame's 2D rods into 3D rods (module docstring).

    Parameters
    ----------
    dets_cam1, dets_cam2 : Table or mapping
        One frame's detections of camera 1 and camera 2: ``color`` (N,) palette index, ``x1, y1, x2, y2``
        (N,) px, optionally ``width`` (N,) px.
    rig : StereoRig or (Camera, Camera)
        Camera 1 first.
    experiment : tracker.config.Experiment
    prev : Table, mapping or FrameMatch, optional
        Previous frame's 3D rods (``color``, ``p1``, ``p2``), for `joint`.
    joint : bool
        Break ties between hypotheses of similar cost with the previous frame.
    options : MatchOptions, optional

    Returns
    -------
    FrameMatch
        Matched rods and single-view rods; ``det`` indexes the rows of the two inputs.

    Raises
    ------
    ValueError
        Missing columns, unknown colour indices, a rig without two cameras.

    Notes
    -----
    Building a `StereoMatcher` once and calling its `StereoMatcher.match` saves the per-call set-up.
    """
    return StereoMatcher(rig, experiment, options=options).match(dets_cam1, dets_cam2, prev=prev, joint=joint)


# --------------------------------------------------------------------------------------------------------
# the stage: /detections → /rods (+ /calibration)
# --------------------------------------------------------------------------------------------------------
def _resolve_cameras(rig: StereoRig, cams: list[str] | None, det_cams: list[str], experiment: Any,
                     path: Any) -> tuple[StereoRig, list[str]]:
    """The two cameras to match and the rig under those names (see `reconstruct_experiment`)."""
    if cams is not None:
        cams = [str(c) for c in cams]
        if len(cams) != 2 or len(set(cams)) != 2:
            raise MatchError(f"cams: stereo matching needs two different camera names, got {cams}")
        if all(c in rig for c in cams):
            sel = rig.select(cams)
        elif len(rig) == 2:
            sel = rig.renamed(cams)  # a two-camera calibration applies in order (camera 1 first)
        else:
            raise MatchError(f"cams: {cams} are not cameras of the calibration ({', '.join(rig.names)})")
    else:
        options = [list(experiment.cameras[:2]), rig.names[:2]]
        cams = next((o for o in options if len(o) == 2 and all(c in rig and c in det_cams for c in o)), None)
        if cams is None:
            if len(rig) == 2 and len(det_cams) == 2:
                order = [c for c in experiment.cameras if c in det_cams]
                order += sorted(set(det_cams) - set(order))
                cams = order[:2]
                sel = rig.renamed(cams)
            else:
                raise MatchError(f"{path}: calibration cameras ({', '.join(rig.names)}) do not match the detections "
                                 f"({', '.join(det_cams) or 'none'}); name two with --cams")
        else:
            sel = rig.select(cams)
    missing = [c for c in cams if c not in det_cams]
    if missing:
        raise MatchError(f"{path}: has no /detections/{missing[0]} (it has {', '.join(det_cams) or 'no detections'})")
    return sel, cams


def _iter_frames(matcher: StereoMatcher, data: dict[str, np.ndarray], frames: np.ndarray, joint: bool,
                 warmup: int | None):
    """Match consecutive frames in order, yielding (frame, FrameMatch) with rows of /detections/<cam> in det.

    In joint mode each frame uses the previous frame's matched rods when that frame is ``f − 1``; `warmup`
    is a frame matched first only to serve as the previous frame of the first one (not yielded).
    """
    prev = None
    prev_frame = None
    todo = ([warmup] if warmup is not None else []) + [int(f) for f in frames]
    for k, f in enumerate(todo):
        sl = [slice(*np.searchsorted(data[f"frame{c}"], [f, f + 1])) for c in (0, 1)]
        pv = prev if (joint and prev_frame == f - 1) else None
        fm = matcher.match_undistorted(
            data["color0"][sl[0]], data["px0"][sl[0]], data["und0"][sl[0]], data["width0"][sl[0]],
            data["color1"][sl[1]], data["px1"][sl[1]], data["und1"][sl[1]], data["width1"][sl[1]],
            prev=pv, joint=pv is not None,
        )
        prev = (fm.color[fm.matched], fm.p1[fm.matched], fm.p2[fm.matched])
        prev_frame = f
        if warmup is not None and k == 0:
            continue
        # local rows → rows of the frame-sorted arrays → rows of /detections/<cam>
        det = fm.det.copy()
        for c in (0, 1):
            ok = det[:, c] >= 0
            det[ok, c] = data[f"row{c}"][sl[c]][det[ok, c]]
        fm.det = det
        yield f, fm


def _run_chunk(args: tuple) -> list[tuple[int, FrameMatch]]:
    return list(_iter_frames(*args))


def reconstruct_experiment(path: Any, rig: StereoRig, *, cams: list[str] | None = None, joint: bool = True,
                           options: MatchOptions | None = None, workers: int = 1, scheduler: str | None = None,
                           force: bool = False, quiet: bool = False,
                           calibration_attrs: Mapping[str, Any] | None = None) -> Any:
    """The ``rodtrack reconstruct`` stage: stereo-match ``/detections`` into ``/rods``, store ``/calibration``.

    Parameters
    ----------
    path : path-like
        Experiment file with ``/config`` and ``/detections/<cam>`` of two cameras.
    rig : StereoRig
        Calibration in the experiment's world frame.
    cams : [str, str], optional
        The two cameras, camera 1 first. Default: the experiment's first two cameras, else the rig's first
        two, when the calibration and ``/detections`` both have them; else, when the rig has two cameras and
        the file two detection groups, the rig's cameras in order under the detection names (camera order of
        the experiment). A two-camera rig whose names differ from `cams` is applied in order.
    joint : bool
        Use the previous frame's 3D rods to resolve ambiguous matches (default; frames processed in order; a
        frame without a matched previous frame ``f − 1`` is matched plainly). On the full simulated drop's
        detections it raises tracking IDF1 0.770 → 0.812 (docs/reconstruction.md).
    options : MatchOptions, optional
    workers : int
        Processes over chunks of consecutive frames (joint mode re-matches one frame before each chunk).
    scheduler : str, optional
        A Dask scheduler address (``"local"`` for a local cluster) instead of local processes.
    force : bool
        Replace a hand-corrected ``/rods`` (attrs corrected=true).
    quiet : bool
        No progress bar.
    calibration_attrs : mapping, optional
        Stored in the ``/calibration`` attrs (source file, format).

    Returns
    -------
    tracker.store.Table
        The ``/rods`` table written: frame, particle (-1), color, rodtype, p1, p2 (N, 3) m, reproj_err px,
        det (N, 2) rows in ``/detections/<cam>`` (-1 = not seen). Single-view rods have p1 = p2 = NaN and
        reproj_err = NaN. Attrs: stage, cameras, joint, options, n_matched, n_single_view, n_one_end (rods
        matched on one end, `MatchOptions.one_end`), n_frames, elapsed_s.

    Raises
    ------
    tracker.store.StoreError
        Not an experiment file, no detections of a camera.
    tracker.store.CorrectedDataError
        ``/rods`` holds hand corrections and `force` is False (nothing is written).
    ValueError
        Unknown cameras, colours outside the palette, bad options.
    """
    import time

    from tracker import store
    from tracker.progress import progress
    from tracker.store import Table

    t0 = time.perf_counter()
    path = str(path)
    if not isinstance(rig, StereoRig):
        raise TypeError(f"rig: expected a StereoRig, got {type(rig).__name__}")
    if not isinstance(workers, int) or workers < 1:
        raise MatchError(f"workers: must be an integer >= 1, got {workers!r}")
    experiment = store.read_experiment(path)
    det_cams = [t.split("/", 1)[1] for t in store.list_tables(path) if t.startswith("detections/")]
    rods_corrected = store.has_group(path, "rods") and store.group_attrs(path, "rods").get("corrected") is True
    if rods_corrected and not force:
        raise store.CorrectedDataError(f"{path}: /rods holds hand corrections (corrected=true); use --force to "
                                       "replace it")
    sel, cams = _resolve_cameras(rig, cams, det_cams, experiment, path)
    options = options or MatchOptions()
    matcher = StereoMatcher(sel, experiment, options=options)
    data: dict[str, np.ndarray] = {}
    frames_all = []
    for c, cam in enumerate(cams):
        t = store.read_table(path, f"detections/{cam}")
        missing = [k for k in ("frame", "color", "x1", "y1", "x2", "y2") if k not in t]
        if missing:
            raise store.StoreError(f"{path}: /detections/{cam} lacks column(s) {', '.join(missing)}")
        where = f"{path}: /detections/{cam}"
        color, px, width = _read_dets(t, where, len(experiment.palette))
        frame = np.asarray(t["frame"], dtype=np.int64)
        order = np.argsort(frame, kind="stable")
        und = sel[cam].undistort(px.reshape(-1, 2)).reshape(-1, 2, 2)
        data[f"frame{c}"] = frame[order]
        data[f"color{c}"] = color[order]
        data[f"px{c}"] = np.ascontiguousarray(px[order])
        data[f"und{c}"] = np.ascontiguousarray(und[order])
        data[f"width{c}"] = width[order]
        data[f"row{c}"] = order.astype(np.int64)
        frames_all.append(frame)
    frames = np.unique(np.concatenate(frames_all))
    results: list[tuple[int, FrameMatch]] = []
    if (workers == 1 and scheduler is None) or len(frames) < 2:
        results = list(progress(_iter_frames(matcher, data, frames, joint, None), total=len(frames),
                                desc="reconstruct", unit="frame", quiet=quiet))
    else:
        chunks = np.array_split(frames, min(len(frames), workers * 4))
        jobs = [(matcher, data, ch, joint, int(ch[0]) - 1 if joint and (ch[0] - 1) in frames else None)
                for ch in chunks]
        for part in progress(_map_jobs(jobs, workers, scheduler), total=len(jobs), desc="reconstruct",
                             unit="chunk", quiet=quiet):
            results += part
    results.sort(key=lambda r: r[0])
    table = _rods_table(results, Table)
    table.attrs.update({
        "stage": "reconstruct", "cameras": cams, "joint": bool(joint),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.__dict__.items()},
        "n_matched": int(np.all(table["det"] >= 0, axis=1).sum()) if len(table) else 0,
        "n_single_view": int(np.any(table["det"] < 0, axis=1).sum()) if len(table) else 0,
        "n_one_end": int(sum(int(fm.one_end.sum()) for _, fm in results)),
        "n_frames": len(frames), "elapsed_s": round(time.perf_counter() - t0, 3),
    })
    store.write_calibration(path, sel.to_store_dict(), attrs=dict(calibration_attrs or {}), force=force)
    store.write_tables(path, {"rods": table}, force=force)
    return table


def _map_jobs(jobs: list[tuple], workers: int, scheduler: str | None):
    """Run `_run_chunk` over jobs in worker processes or on a Dask cluster, yielding results in order."""
    if scheduler is not None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - dask is a dependency of the dev install
            raise ImportError("--scheduler needs dask.distributed: pip install 'rodtrack[dask]'") from exc
        if scheduler == "local":
            with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                yield from client.gather(client.map(_run_chunk, jobs, pure=False))
        else:
            with Client(scheduler) as client:
                yield from client.gather(client.map(_run_chunk, jobs, pure=False))
        return
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers) as ex:
        yield from ex.map(_run_chunk, jobs)


def _rods_table(results: list[tuple[int, FrameMatch]], Table: Any) -> Any:
    if not results:
        return Table.empty("rods", ncam=2)
    n = [len(fm) for _, fm in results]
    frame = np.repeat([f for f, _ in results], n).astype(np.int32)
    cat = lambda name: np.concatenate([getattr(fm, name) for _, fm in results])  # noqa: E731
    return Table({
        "frame": frame, "particle": np.full(len(frame), -1, dtype=np.int32),
        "color": cat("color").astype(np.int16), "rodtype": cat("rodtype").astype(np.int16),
        "p1": cat("p1"), "p2": cat("p2"), "reproj_err": cat("reproj_err").astype(np.float32),
        "det": cat("det").astype(np.int32),
    })
