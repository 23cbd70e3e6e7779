"""Linking 3D rods into tracks: one identity per rod over the whole drop.

Rods are linked frame by frame and per colour (a red rod only ever continues a red track):

1. *prediction* — every live track predicts its rod at the new frame from its last two observations,
   with constant centre velocity and constant angular rate of the axis;
2. *cost and gates* — the cost of a candidate is the symmetric endpoint distance
   ``min(|a1-b1| + |a2-b2|, |a1-b2| + |a2-b1|) / 2`` between prediction and candidate; a track accepts
   candidates within ``gate_min + gate_factor · s · Δt``, where s is the track's largest endpoint speed
   ``|v| + |ω| ℓ/2`` (at least the mean of its colour, so a slow rod hit by a fast one is not lost) and Δt
   the time since its last 3D observation; a track seen once has no speed yet and uses ``new_track_speed``;
3. *assignment* — Hungarian assignment (largest number of links, then least total cost) of candidates to
   live tracks, tracks missing for up to `memory` frames included (gap closing); unmatched rods start
   new tracks;
   with ``alternatives`` (`pairing_alternatives`: each two-view rod triangulated in its other endpoint
   pairing) an established track whose gate misses a rod's own reading may take the other reading, so a
   rod reconstructed in the wrong pairing for frames in a row keeps its track;
4. *single-view rods* — a rod reconstructed in no 3D position because one camera missed it still has
   its two viewing rays in the other camera; tracks left without a 3D candidate compete for these with the
   distance of the predicted endpoints to the rays as cost, and the points of the rays closest to the
   prediction carry the track through the gap;
5. *repair* — where two tracks of one colour could both have taken a rod (the rod lay inside both
   gates), the stretch around it is re-solved over a window: every exchange of the two tracks' rows over
   an interval of frames (or from a frame on) is scored by the prediction residuals of both tracks, and
   the best one replaces the frame-by-frame decision when it is clearly better;
6. *stubs* — tracks with fewer than `min_length` 3D rods are dropped (particle −1);
   *pairing pass* (with ``alternatives`` and ``pairing_pass``) — along every track each row keeps its own
   reading or takes the other pairing, whichever sequence has the least prediction residuals plus
   ``pairing_penalty`` per other reading (dynamic programming);
7. *endpoint order* — p1 and p2 are swapped where needed so that the axis turns by less than 90° from
   one 3D row of a track to the next (u·u_prev > 0); nothing else in a row changes, so ``det`` stays valid.

The frame-by-frame pass runs in a numba kernel (`tracker._link_kernels`); ``backend="numpy"`` runs the
pure numpy/scipy reference of the same algorithm, which the tests compare it with.

Examples
--------
>>> import numpy as np
>>> from tracker.store import Table
>>> f = np.repeat(np.arange(4), 2)
>>> x = np.where(np.arange(8) % 2 == 0, 0.0, 0.03) + 0.002 * f
>>> p1 = np.column_stack([x, np.zeros(8), np.zeros(8)])
>>> p2 = p1 + [0.0, 0.01, 0.0]
>>> rods = Table({"frame": f, "particle": np.full(8, -1), "color": np.zeros(8, int), "rodtype": np.ones(8, int),
...               "p1": p1, "p2": p2, "reproj_err": np.zeros(8), "det": np.zeros((8, 2), int)})
>>> linked, summary = link_rods(rods, fps=100.0, min_length=1)
>>> linked["particle"].tolist(), summary.n_tracks
([0, 1, 0, 1, 0, 1, 0, 1], 2)
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np

from tracker.store import Table

__all__ = [
    "LinkError",
    "LinkParameters",
    "LinkSummary",
    "link_rods",
    "order_endpoints",
    "pairing_alternatives",
    "single_view_rays",
    "track_experiment",
]

_BIG = 1e6  # cost of a forbidden link, m (far above any gate)
_TIE = 1e-9  # residual sums closer than this, m, are equal (the kernel sums in another order)


class LinkError(ValueError):
    """Bad input to linking; the message names the parameter or column and the rule."""


@dataclass(frozen=True)
class LinkParameters:
    """Options of `link_rods` (recorded in the attrs of ``/rods``); lengths in m, speeds in m/s.

    Parameters
    ----------
    fps : float
        Frame rate, Hz.
    memory : int
        Largest number of consecutive frames a track may miss and still be continued.
    max_speed : float or None
        Caps every search radius at ``gate_min + max_speed · Δt``; None: no cap.
    min_length : int
        Tracks with fewer 3D rods are dropped (particle −1).
    gate_min : float
        Search radius at Δt → 0: the allowance for reconstruction noise, m.
    gate_factor : float
        Search radius per unit of (endpoint speed × Δt): room for the velocity change of a collision.
    new_track_speed : float
        Endpoint speed assumed for a track seen once (its speed is not known yet); default `max_speed`
        when given, else 1.5 m/s.
    single_view_memory : int
        Largest number of consecutive frames a track may be carried by single-view rods alone.
    repair : bool
        Run the repair pass.
    repair_window : int
        Frames on each side of an ambiguous stretch that the repair pass re-solves.
    repair_margin : float
        How much smaller (sum of prediction residuals, m) an exchange must make the residuals to be applied.
    repair_radius : float
        Two tracks are ambiguous at a frame when a rod lay inside both gates and their predicted rods were
        closer than this (symmetric endpoint distance), m.
    repair_axis_weight : float
        Weight of the axis error against the centre error in the repair residuals: collisions bend a
        centre's path at once, but a rod's orientation never jumps, so a swap shows most in the axis.
        The pairing pass weighs its residuals the same way.
    pairing_penalty : float
        Cost (m of prediction residual) of each row that takes its other endpoint pairing in the pairing
        pass (only with `link_rods`'s ``alternatives``).
    pairing_pass : bool
        Run the pairing pass (with ``alternatives``); False: the other pairings only help tracks go on,
        and no row's reading changes.
    speed_window : int
        3D rows over which a slow track's speed is measured as a chord across a gap: a track missing its 3D
        rod for more than one frame, with at least three 3D rows, whose chord endpoint speed (centre
        displacement plus axis turn × ℓ/2 from the oldest to the newest of its last `speed_window` 3D rows,
        over their time apart) is at most ``gate_min · fps`` (it moves less than the noise allowance per
        frame) predicts its centre with the chord velocity and takes the smaller of the chord speed and the
        two-point speed for its gate. The two-point velocity of such a rod is its rows' noise (a 1.6 mm
        error makes 0.16 m/s), and a gap multiplies it. 2: the last two observations only (as before).
    pop_quantile : float or None
        Quantile of its colour's established tracks' endpoint speeds that floors a track's gate speed (so
        a slow rod hit by a fast one is not lost); None: their mean, which a few fast tracks on ghost rows
        pull up.
    """

    fps: float
    memory: int = 5
    max_speed: float | None = None
    min_length: int = 3
    gate_min: float = 2e-3
    gate_factor: float = 3.0
    new_track_speed: float | None = None
    single_view_memory: int = 10
    repair: bool = True
    repair_window: int = 4
    repair_margin: float = 1e-3
    repair_radius: float = 10e-3
    repair_axis_weight: float = 2.0
    pairing_penalty: float = 1.5e-3
    pairing_pass: bool = True
    speed_window: int = 2
    pop_quantile: float | None = None

    def __post_init__(self) -> None:
        def positive(name: str, allow_none: bool = False) -> None:
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating) or \
                    not math.isfinite(v) or v <= 0:
                raise LinkError(f"{name}: must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))

        def count(name: str, low: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
                raise LinkError(f"{name}: must be an integer >= {low}, got {v!r}")
            object.__setattr__(self, name, int(v))

        positive("fps")
        positive("max_speed", allow_none=True)
        positive("gate_min")
        positive("gate_factor")
        positive("new_track_speed", allow_none=True)
        positive("repair_margin")
        positive("repair_radius")
        positive("repair_axis_weight")
        positive("pairing_penalty")
        count("memory", 0)
        count("min_length", 1)
        count("single_view_memory", 0)
        count("repair_window", 2)
        count("speed_window", 2)
        q = self.pop_quantile
        if q is not None:
            if isinstance(q, bool) or not isinstance(q, int | float | np.integer | np.floating) or \
                    not math.isfinite(q) or not 0 <= q <= 1:
                raise LinkError(f"pop_quantile: must be a number in [0, 1] or None, got {q!r}")
            object.__setattr__(self, "pop_quantile", float(q))
        if not isinstance(self.pairing_pass, bool):
            raise LinkError(f"pairing_pass: must be true or false, got {self.pairing_pass!r}")
        if not isinstance(self.repair, bool):
            raise LinkError(f"repair: must be true or false, got {self.repair!r}")

    @property
    def first_speed(self) -> float:
        """The endpoint speed a track seen once is searched with, m/s."""
        if self.new_track_speed is not None:
            return self.new_track_speed
        return self.max_speed if self.max_speed is not None else 1.5


@dataclass(frozen=True)
class LinkSummary:
    """What linking did.

    Attributes
    ----------
    n_rows : int
        Rows of the input.
    n_linked : int
        Rows with a track id.
    n_tracks : int
        Tracks kept.
    gaps_closed : int
        Places where a kept track continues after one or more frames without a rod.
    single_view_linked : int
        Single-view rows given a track id.
    swaps_repaired : int
        Exchanges applied by the repair pass.
    stubs_dropped : int
        Tracks shorter than ``min_length`` 3D rods, whose rows were left unlinked.
    mean_track_length : float
        Mean number of frames from the first to the last rod of a kept track.
    n_frames : int
        Distinct frames in the input.
    seconds : float
        Wall time of linking.
    pairings_corrected : int
        Rows whose endpoints were replaced by their other endpoint pairing (the reading nearer the track's
        prediction; see `pairing_alternatives`).
    """

    n_rows: int
    n_linked: int
    n_tracks: int
    gaps_closed: int
    single_view_linked: int
    swaps_repaired: int
    stubs_dropped: int
    mean_track_length: float
    n_frames: int
    seconds: float
    pairings_corrected: int = 0

    @property
    def frames_per_second(self) -> float:
        """Frames linked per second of wall time."""
        return self.n_frames / self.seconds if self.seconds > 0 else float("inf")

    def as_dict(self) -> dict[str, float]:
        """Plain dict (for attrs and JSON), frames_per_second included."""
        d = asdict(self)
        d["frames_per_second"] = self.frames_per_second
        return d

    def __str__(self) -> str:
        return (f"{self.n_tracks} tracks, {self.n_linked}/{self.n_rows} rods linked, {self.gaps_closed} gaps closed, "
                f"{self.single_view_linked} single-view rods linked, {self.swaps_repaired} swaps repaired, "
                f"{self.stubs_dropped} stubs dropped, {self.pairings_corrected} pairings corrected, "
                f"mean track length {self.mean_track_length:.1f} frames, "
                f"{self.frames_per_second:.0f} frames/s")


# --------------------------------------------------------------------------------------------------------
# small geometry helpers (numpy, vectorised over rows)
# --------------------------------------------------------------------------------------------------------
def _rod_distance(a1, a2, b1, b2):
    same = np.linalg.norm(a1 - b1, axis=-1) + np.linalg.norm(a2 - b2, axis=-1)
    swap = np.linalg.norm(a1 - b2, axis=-1) + np.linalg.norm(a2 - b1, axis=-1)
    return np.minimum(same, swap) / 2


def _rotate(u: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rotate vectors u (N, 3) by rotation vectors (N, 3) (Rodrigues)."""
    ang = np.linalg.norm(rotvec, axis=1)
    out = u.copy()
    m = ang > 1e-12
    if m.any():
        k = rotvec[m] / ang[m, None]
        c, s = np.cos(ang[m])[:, None], np.sin(ang[m])[:, None]
        um = u[m]
        out[m] = um * c + np.cross(k, um) * s + k * np.sum(k * um, axis=1, keepdims=True) * (1 - c)
    return out


def _rotation_rate(u0: np.ndarray, u1: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Angular velocity (N, 3) rad/s that turns unit u0 into unit u1 in dt (about u0 × u1)."""
    cr = np.cross(u0, u1)
    s = np.linalg.norm(cr, axis=1)
    ang = np.arctan2(s, np.sum(u0 * u1, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where((s > 1e-12)[:, None], cr / s[:, None] * (ang / dt)[:, None], 0.0)
    return w


def _ray_distance(q: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance of points q (..., 3) from rays with origins o and unit directions d (..., 3)."""
    r = q - o
    return np.linalg.norm(r - np.sum(r * d, axis=-1, keepdims=True) * d, axis=-1)


def _foot(q: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The point of each ray closest to q."""
    return o + np.sum((q - o) * d, axis=-1, keepdims=True) * d


def _quantile(x: np.ndarray, q: float) -> float:
    """Linear-interpolation quantile q of x (as numpy's default), written out as the kernel computes it."""
    xs = np.sort(x)
    pos = q * (len(xs) - 1)
    k = int(math.floor(pos))
    if k >= len(xs) - 1:
        return float(xs[-1])
    return float(xs[k] + (pos - k) * (xs[k + 1] - xs[k]))


def _chord(T: np.ndarray, hc: np.ndarray, hu: np.ndarray, hf: np.ndarray, hn: np.ndarray, half: np.ndarray,
           fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Chord of tracks T from the oldest to the newest 3D row of their history rings: endpoint speed, m/s
    (inf where a track has fewer than two), and centre velocity (T, 3), m/s (NaN there).
    """
    K = hc.shape[1]
    n = hn[T]
    new = (n - 1) % K
    old = (n - np.minimum(n, K)) % K
    speed = np.full(len(T), np.inf)
    vel = np.full((len(T), 3), np.nan)
    ok = n >= 2
    if ok.any():
        t, a, b = T[ok], old[ok], new[ok]
        dtc = (hf[t, b] - hf[t, a]) / fps
        vel[ok] = (hc[t, b] - hc[t, a]) / dtc[:, None]
        v = np.linalg.norm(hc[t, b] - hc[t, a], axis=1) / dtc
        ua, ub = hu[t, a], hu[t, b]
        ang = np.arctan2(np.linalg.norm(np.cross(ua, ub), axis=1), np.abs(np.sum(ua * ub, axis=1)))
        speed[ok] = v + ang / dtc * half[t]
    return speed, vel


def _assign(cost: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment restricted to valid pairs: most links first, then least cost."""
    from scipy.optimize import linear_sum_assignment

    if cost.size == 0 or not valid.any():
        return np.zeros(0, int), np.zeros(0, int)
    r, c = linear_sum_assignment(np.where(valid, cost, _BIG))
    ok = valid[r, c]
    return r[ok], c[ok]


# --------------------------------------------------------------------------------------------------------
# the frame-by-frame pass of one colour: numpy reference
# --------------------------------------------------------------------------------------------------------
def _link_color_numpy(frame: np.ndarray, p1: np.ndarray, p2: np.ndarray, sv: np.ndarray, origin: np.ndarray,
                      d1: np.ndarray, d2: np.ndarray, alt1: np.ndarray, alt2: np.ndarray, prm: LinkParameters):
    """Link the rows of one colour, sorted by frame.

    An established track (two observations or more) for which a 3D row's own reading (p1, p2) lies outside
    its gate may take the row's other endpoint pairing (alt1, alt2) instead, when that one is nearer its
    prediction; where the other reading is taken, p1 and p2 are overwritten with it **in place**.

    Parameters
    ----------
    frame : (N,) int ndarray
        Sorted.
    p1, p2 : (N, 3) float ndarray
        Endpoints, m; ignored on single-view rows.
    sv : (N,) bool ndarray
        Single-view rows (usable only where origin/d1/d2 are finite).
    origin, d1, d2 : (N, 3) float ndarray
        Camera centre and unit ray directions of the two detected endpoints of single-view rows.
    alt1, alt2 : (N, 3) float ndarray
        The other endpoint pairing of two-view rows, m; NaN where there is none.
    prm : LinkParameters

    Returns
    -------
    track : (N,) int64 ndarray
        Local track id per row, −1 where unlinked.
    n_tracks : int
    amb : (K, 3) int64 ndarray
        Ambiguities (track that got the rod, other track whose gate held it, frame).
    used_alt : (N,) bool ndarray
        Rows whose endpoints were replaced by the other pairing.
    """
    n = len(frame)
    fps = prm.fps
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
    K = prm.speed_window
    hc = np.zeros((n, K, 3))  # ring of each track's last K 3D rows: centre, axis, frame
    hu = np.zeros((n, K, 3))
    hf = np.zeros((n, K), np.int64)
    hn = np.zeros(n, np.int64)
    n_tracks = 0
    active = np.zeros(0, np.int64)
    amb: list[tuple[int, int, int]] = []
    bounds = np.flatnonzero(np.diff(frame)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [n]])
    usable_sv = _usable(sv, origin, d1, d2)
    has_alt = ~sv & np.all(np.isfinite(alt1), axis=1) & np.all(np.isfinite(alt2), axis=1)
    used_alt = np.zeros(n, bool)
    for r0, r1 in zip(starts, stops, strict=True):
        f = int(frame[r0])
        if active.size:
            # single_view_memory bounds only the frames carried by single-view rods (last > last3): a plain
            # gap is bounded by memory alone
            keep = (f - last[active] <= prm.memory + 1) & ((last[active] == last3[active])
                                                           | (f - last3[active] <= prm.single_view_memory + 1))
            active = active[keep]
        rows = np.arange(r0, r1)
        rows3 = rows[~sv[r0:r1]]
        rows_sv = rows[usable_sv[r0:r1]]
        T = active
        matched = np.zeros(len(T), bool)
        born: list[tuple[int, int]] = []  # (track, row of a rod that was close to it and starts a track)
        if len(T):
            dt = (f - last[T]) / fps
            speed = np.linalg.norm(vel[T], axis=1) + np.linalg.norm(omg[T], axis=1) * half[T]
            vp = vel[T]
            if K > 2:
                # a slow track over a gap: centre velocity and gate speed from the chord over its last
                # speed_window 3D rows (the two-point ones are its rows' noise, times the frames missing)
                sc, vc = _chord(T, hc, hu, hf, hn, half, fps)
                chord = (hn[T] >= 3) & (f - last3[T] > 1) & (sc <= prm.gate_min * fps)
                if chord.any():
                    vp = np.where(chord[:, None], vc, vp)
                    speed = np.where(chord, np.minimum(speed, sc), speed)
            c = cen[T] + vp * dt[:, None]
            u = _rotate(ax[T], omg[T] * dt[:, None])
            q1 = c - half[T, None] * u
            q2 = c + half[T, None] * u
            est = nobs[T] >= 2
            if not est.any():
                pop = 0.0
            elif prm.pop_quantile is None:
                pop = speed[est].mean()
            else:
                pop = _quantile(speed[est], prm.pop_quantile)
            reach = np.where(est, prm.gate_factor * np.maximum(speed, pop), prm.first_speed)
            dtg = (f - last3[T]) / fps
            gate = prm.gate_min + reach * dtg
            if prm.max_speed is not None:
                gate = np.minimum(gate, prm.gate_min + prm.max_speed * dtg)
            # 3D candidates
            b1, b2 = p1[rows3], p2[rows3]
            cost = _rod_distance(q1[:, None], q2[:, None], b1[None], b2[None])
            alt = np.full_like(cost, np.inf)
            ha = has_alt[rows3]
            if ha.any():
                alt[np.ix_(est, ha)] = _rod_distance(q1[est][:, None], q2[est][:, None], alt1[rows3[ha]][None],
                                                     alt2[rows3[ha]][None])
            # the other pairing only where the rod's own reading is outside the track's gate: a ghost (the
            # other pairing of a rightly paired rod) moves smoothly too, so a track must not drift onto it
            take_alt = (cost > gate[:, None]) & (alt < cost)
            cost = np.where(take_alt, alt, cost)
            valid = cost <= gate[:, None]
            ti, ci = _assign(cost, valid)
            # ambiguities: a rod that lay in the gate of another track whose prediction was close, or
            # close to the prediction of a track that took another rod (one that starts a new track)
            taken = np.zeros(len(rows3), bool)
            taken[ci] = True
            for i, j in zip(ti, ci, strict=True):
                for k in np.flatnonzero(valid[:, j]):
                    if k != i and _rod_distance(q1[i], q2[i], q1[k], q2[k]) <= prm.repair_radius:
                        amb.append((int(T[i]), int(T[k]), f))
                for jj in np.flatnonzero(valid[i] & ~taken & (cost[i] <= prm.repair_radius)):
                    born.append((int(T[i]), int(rows3[jj])))
            if len(ti):
                tr = T[ti]
                r = rows3[ci]
                sw = take_alt[ti, ci]
                p1[r[sw]], p2[r[sw]] = alt1[r[sw]], alt2[r[sw]]
                used_alt[r[sw]] = True
                a1, a2 = p1[r].copy(), p2[r].copy()
                flip = np.sum((a2 - a1) * u[ti], axis=1) < 0
                a1[flip], a2[flip] = a2[flip], a1[flip].copy()
                _update(tr, f, a1, a2, dt[ti], cen, ax, vel, omg, nobs, last)
                slot = hn[tr] % K
                hc[tr, slot] = cen[tr]
                hu[tr, slot] = ax[tr]
                hf[tr, slot] = f
                hn[tr] += 1
                length = np.linalg.norm(a2 - a1, axis=1)
                half[tr] = (half[tr] * nhalf[tr] + length / 2) / (nhalf[tr] + 1)
                nhalf[tr] += 1
                last3[tr] = f
                track[r] = tr
                matched[ti] = True
            # single-view candidates for the established tracks still without a rod
            left = np.flatnonzero(~matched & est)
            if len(left) and len(rows_sv):
                o, e1, e2 = origin[rows_sv][None], d1[rows_sv][None], d2[rows_sv][None]
                s1, s2 = q1[left][:, None], q2[left][:, None]
                same = _ray_distance(s1, o, e1) + _ray_distance(s2, o, e2)
                swap = _ray_distance(s1, o, e2) + _ray_distance(s2, o, e1)
                cost = np.minimum(same, swap) / 2
                valid = cost <= gate[left][:, None]
                li, ci = _assign(cost, valid)
                if len(li):
                    ti = left[li]
                    tr = T[ti]
                    r = rows_sv[ci]
                    straight = (same <= swap)[li, ci][:, None]
                    f1 = _foot(q1[ti], origin[r], np.where(straight, d1[r], d2[r]))
                    f2 = _foot(q2[ti], origin[r], np.where(straight, d2[r], d1[r]))
                    _update(tr, f, f1, f2, dt[ti], cen, ax, vel, omg, nobs, last)
                    track[r] = tr
        # new tracks for the 3D rods nobody took
        new = rows3[track[rows3] < 0]
        if len(new):
            ids = np.arange(n_tracks, n_tracks + len(new))
            n_tracks += len(new)
            cen[ids] = (p1[new] + p2[new]) / 2
            d = p2[new] - p1[new]
            length = np.linalg.norm(d, axis=1)
            ax[ids] = d / np.maximum(length, 1e-12)[:, None]
            half[ids] = length / 2
            nhalf[ids] = 1
            nobs[ids] = 1
            last[ids] = f
            last3[ids] = f
            hc[ids, 0] = cen[ids]
            hu[ids, 0] = ax[ids]
            hf[ids, 0] = f
            hn[ids] = 1
            track[new] = ids
            active = np.concatenate([active, ids])
        amb += [(t, int(track[r]), f) for t, r in born]
    return track, n_tracks, np.array(amb, np.int64).reshape(-1, 3), used_alt


def _update(tr, f, a1, a2, dt, cen, ax, vel, omg, nobs, last) -> None:
    """New observation (a1, a2) of tracks tr: velocity and angular rate from the previous one."""
    c_new = (a1 + a2) / 2
    d = a2 - a1
    u_new = d / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
    vel[tr] = (c_new - cen[tr]) / dt[:, None]
    omg[tr] = _rotation_rate(ax[tr], u_new, dt)
    cen[tr] = c_new
    ax[tr] = u_new
    nobs[tr] += 1
    last[tr] = f


# --------------------------------------------------------------------------------------------------------
# repair of ambiguous stretches: numpy reference
# --------------------------------------------------------------------------------------------------------
def _residuals(fs: np.ndarray, a1: np.ndarray, a2: np.ndarray, is3: np.ndarray, o: np.ndarray, e1: np.ndarray,
               e2: np.ndarray, lo: int, axis_weight: float) -> float:
    """Prediction residuals of one track's rows (in frame order), m.

    Each row with frame ≥ lo and at least two 3D rows before it is predicted from the last two of them
    (constant velocity and angular rate). The residual of a 3D row is its centre's distance from the
    predicted centre plus ``axis_weight · ℓ/2 · θ``, θ the angle between its axis and the predicted one; that
    of a single-view row (is3 False) the distance of the predicted endpoints from its rays (origin o,
    directions e1, e2). Single-view rows are never used to predict.
    """
    n3 = np.cumsum(is3) - is3  # 3D rows before each row
    k = np.flatnonzero((fs >= lo) & (n3 >= 2))
    if len(k) == 0:
        return 0.0
    pos3 = np.flatnonzero(is3)
    j1, j0 = pos3[n3[k] - 1], pos3[n3[k] - 2]
    c = (a1 + a2) / 2
    d = a2 - a1
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-12)[:, None]
    ratio = ((fs[k] - fs[j1]) / (fs[j1] - fs[j0]))[:, None]
    cp = c[j1] + (c[j1] - c[j0]) * ratio
    u0 = u[j0] * np.where(np.sum(u[j0] * u[j1], axis=1) < 0, -1.0, 1.0)[:, None]
    up = _rotate(u[j1], _rotation_rate(u0, u[j1], np.ones(len(k))) * ratio)
    h = (length[j1] / 2)[:, None]
    q1, q2 = cp - h * up, cp + h * up
    three = is3[k]
    res = np.empty(len(k))
    k3 = k[three]
    # 3D rows: centre error plus the axis error weighted by `axis_weight` (orientation never jumps)
    cr = np.linalg.norm(np.cross(u[k3], up[three]), axis=1)
    theta = np.arctan2(cr, np.abs(np.sum(u[k3] * up[three], axis=1)))
    res[three] = np.linalg.norm(c[k3] - cp[three], axis=1) + axis_weight * h[three, 0] * theta
    one = ~three
    if one.any():
        ks = k[one]
        same = _ray_distance(q1[one], o[ks], e1[ks]) + _ray_distance(q2[one], o[ks], e2[ks])
        swap = _ray_distance(q1[one], o[ks], e2[ks]) + _ray_distance(q2[one], o[ks], e1[ks])
        res[one] = np.minimum(same, swap) / 2
    return float(res.sum())


def _encounters(amb: np.ndarray, gap: int) -> list[tuple[int, int, int, np.ndarray]]:
    """Ambiguity records (track, track, frame) → stretches (a, b, first frame, frames), in time order.

    Records of one pair of tracks less than `gap` frames apart form one stretch; ``frames`` are the frames
    where an exchange may start or end: its ambiguous frames, one before and two after each.
    """
    if len(amb) == 0:
        return []
    a = np.minimum(amb[:, 0], amb[:, 1])
    b = np.maximum(amb[:, 0], amb[:, 1])
    f = amb[:, 2]
    order = np.lexsort((f, b, a))
    a, b, f = a[order], b[order], f[order]
    new = np.ones(len(a), bool)
    new[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1]) | (f[1:] - f[:-1] > gap)
    starts = np.flatnonzero(new)
    stops = np.concatenate([starts[1:], [len(a)]])
    # a wrong link shows up to two frames after the rod lay in both gates (the predictions it corrupts)
    out = [(int(f[s]), int(a[s]), int(b[s]), np.unique(f[s:e, None] + np.arange(-1, 3)))
           for s, e in zip(starts, stops, strict=True)]
    out.sort(key=lambda r: (r[0], r[1], r[2]))
    return [(a_, b_, f0, fr) for f0, a_, b_, fr in out]


def _repair_color_numpy(frame: np.ndarray, p1: np.ndarray, p2: np.ndarray, is3d: np.ndarray, sv_ok: np.ndarray,
                        origin: np.ndarray, d1: np.ndarray, d2: np.ndarray, track: np.ndarray, amb: np.ndarray,
                        prm: LinkParameters) -> tuple[np.ndarray, int]:
    """Re-solve the ambiguous stretches of one colour; returns the new track ids and the exchanges made.

    Rows are sorted by frame; ``sv_ok`` marks single-view rows with usable rays (origin, d1, d2).
    """
    track = track.copy()
    W = prm.repair_window
    H = prm.memory + 2
    applied: list[tuple[int, int, int, int]] = []  # (first frame, stop frame, a, b) of applied exchanges
    scored = is3d | sv_ok

    def current(t: int, f: int) -> int:
        for s, e, a, b in applied:
            if s <= f < e:
                t = b if t == a else a if t == b else t
        return t

    for a0, b0, k0, amb_frames in _encounters(amb, 2 * W):
        A, B = current(a0, k0), current(b0, k0)
        if A == B:
            continue
        lo, hi = int(amb_frames[0]) - W, int(amb_frames[-1]) + W
        rows = np.flatnonzero(((track == A) | (track == B)) & (frame >= lo - H) & (frame <= hi + H))
        fr = frame[rows]
        is_a = track[rows] == A
        use = scored[rows]
        # an identity can only have changed hands near a frame where the rod lay in both gates
        cand = amb_frames
        stops = np.concatenate([cand[1:], [np.iinfo(np.int64).max]])

        def score(s: int, e: int) -> float:
            swap = (fr >= s) & (fr < e)
            mine = is_a ^ swap
            total = 0.0
            for m in (mine, ~mine):
                r = rows[m & use]
                args = (p1[r], p2[r], is3d[r], origin[r], d1[r], d2[r])
                # forward in time from lo, and backward (for a track's first rows) up to hi
                total += _residuals(frame[r], *args, lo, prm.repair_axis_weight)
                total += _residuals(-frame[r][::-1], *(x[::-1] for x in args), -hi, prm.repair_axis_weight)
            return total

        base = score(0, 0)
        best, best_se = base, None
        for i, s in enumerate(cand):
            for e in stops[i:]:
                r = score(int(s), int(e))
                if r < best - _TIE:  # equal scores (the same split of the rows, say): keep the first
                    best, best_se = r, (int(s), int(e))
        if best_se is None or base - best < prm.repair_margin:
            continue
        s, e = best_se
        sel = ((track == A) | (track == B)) & (frame >= s) & (frame < e)
        track[sel] = np.where(track[sel] == A, B, A)
        applied.append((s, e, A, B))
    return track, len(applied)


# --------------------------------------------------------------------------------------------------------
# the pairing pass: numpy reference
# --------------------------------------------------------------------------------------------------------
def _triple_residual(a1, a2, b1, b2, c1, c2, ratio, axis_weight):
    """Residual of reading c predicted from readings a, b (b the nearer), as one term of `_residuals`."""
    def parts(x1, x2):
        d = x2 - x1
        length = np.linalg.norm(d, axis=1)
        return (x1 + x2) / 2, d / np.maximum(length, 1e-12)[:, None], length

    ca, ua, _ = parts(a1, a2)
    cb, ub, lb = parts(b1, b2)
    cc, uc, _ = parts(c1, c2)
    ua = ua * np.where(np.sum(ua * ub, axis=1) < 0, -1.0, 1.0)[:, None]
    up = _rotate(ub, _rotation_rate(ua, ub, np.ones(len(ub))) * ratio[:, None])
    cp = cb + (cb - ca) * ratio[:, None]
    cr = np.linalg.norm(np.cross(uc, up), axis=1)
    theta = np.arctan2(cr, np.abs(np.sum(uc * up, axis=1)))
    return np.linalg.norm(cc - cp, axis=1) + axis_weight * (lb / 2) * theta


def _pairings_numpy(frame: np.ndarray, p1: np.ndarray, p2: np.ndarray, alt1: np.ndarray, alt2: np.ndarray,
                    track: np.ndarray, order: np.ndarray, axis_weight: float, penalty: float) -> np.ndarray:
    """Which 3D rows of each track take their other endpoint pairing (alt1, alt2) instead of (p1, p2).

    Along each track (rows `order`, sorted by track and frame) the readings are chosen by dynamic
    programming (Viterbi over the pairs of consecutive choices) to minimise the sum of the prediction
    residuals of every row from the two before it (constant velocity and angular rate, as in the repair
    pass) plus `penalty` per row that takes the other pairing (reconstruct chose the row's own one). A wrong
    pairing shows as a 4–6 mm jump into and out of its run, so a run of them is replaced as a whole,
    whatever its length; a ghost of a rightly paired rod (which moves smoothly too) is never preferred.
    Ties go to the own reading.
    """
    use = np.zeros(len(frame), bool)
    if len(order) == 0:
        return use
    tr = track[order]
    starts = np.flatnonzero(np.r_[True, tr[1:] != tr[:-1]])
    stops = np.r_[starts[1:], len(order)]
    has = np.all(np.isfinite(alt1), axis=1) & np.all(np.isfinite(alt2), axis=1)
    for s0, s1 in zip(starts, stops, strict=True):
        rows = order[s0:s1]
        m = len(rows)
        allowed = np.column_stack([np.ones(m, bool), has[rows]])
        if m < 3 or not allowed[:, 1].any():
            continue
        R1 = np.stack([p1[rows], np.where(allowed[:, 1:], alt1[rows], p1[rows])])  # (reading, row, xyz)
        R2 = np.stack([p2[rows], np.where(allowed[:, 1:], alt2[rows], p2[rows])])
        f = frame[rows]
        ratio = (f[2:] - f[1:-1]) / (f[1:-1] - f[:-2])
        res = np.empty((m, 2, 2, 2))
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    res[2:, a, b, c] = _triple_residual(R1[a, :-2], R2[a, :-2], R1[b, 1:-1], R2[b, 1:-1], R1[c, 2:],
                                                        R2[c, 2:], ratio, axis_weight)
        pen = penalty
        D = np.full((2, 2), np.inf)
        for a in range(2):
            for b in range(2):
                if allowed[0, a] and allowed[1, b]:
                    D[a, b] = pen * (a + b)
        back = np.zeros((m, 2, 2), np.int64)
        for k in range(2, m):
            E = np.full((2, 2), np.inf)
            for b in range(2):
                for c in range(2):
                    if allowed[k - 1, b] and allowed[k, c]:
                        v = np.array([D[a, b] + res[k, a, b, c] + pen * c for a in range(2)])
                        back[k, b, c] = int(np.argmin(v))
                        E[b, c] = v[back[k, b, c]]
            D = E
        lb, lc = divmod(int(np.argmin(D)), 2)
        lab = np.zeros(m, np.int64)
        lab[m - 1], lab[m - 2] = lc, lb
        for k in range(m - 1, 1, -1):
            lab[k - 2] = back[k, lab[k - 1], lab[k]]
        use[rows[lab == 1]] = True
    return use


# --------------------------------------------------------------------------------------------------------
# endpoint order
# --------------------------------------------------------------------------------------------------------
def order_endpoints(frame: np.ndarray, particle: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Which rows to swap p1/p2 in so that the axis of every track turns continuously (u·u_prev > 0).

    Parameters
    ----------
    frame : (N,) int ndarray
    particle : (N,) int ndarray
        Track ids; rows with −1 are left as they are.
    p1, p2 : (N, 3) float ndarray
        Endpoints, m; rows with non-finite endpoints (single-view rods) are skipped, and the order of a
        track's next 3D row follows its previous 3D row.

    Returns
    -------
    (N,) bool ndarray
        True where p1 and p2 must be swapped. The first 3D row of each track is kept as it is.
    """
    frame = np.asarray(frame)
    particle = np.asarray(particle)
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    flip = np.zeros(len(frame), bool)
    ok = (particle >= 0) & np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    rows = np.flatnonzero(ok)
    if len(rows) < 2:
        return flip
    rows = rows[np.lexsort((frame[rows], particle[rows]))]
    d = p2[rows] - p1[rows]
    same_track = particle[rows][1:] == particle[rows][:-1]
    neg = np.zeros(len(rows), np.int64)
    neg[1:] = (np.sum(d[1:] * d[:-1], axis=1) < 0) & same_track
    cum = np.cumsum(neg)
    first = np.ones(len(rows), bool)
    first[1:] = ~same_track
    start_cum = np.maximum.accumulate(np.where(first, np.arange(len(rows)), 0))
    flip[rows] = (cum - cum[start_cum]) % 2 == 1
    return flip


# --------------------------------------------------------------------------------------------------------
# rays of single-view rods
# --------------------------------------------------------------------------------------------------------
def _det_cameras(rods: Table, rig) -> tuple[np.ndarray, list[str]]:
    """The ``det`` column of `rods`, (N, ncam) int, and the camera name of each of its columns."""
    det = np.asarray(rods["det"])
    if det.ndim != 2:
        raise LinkError(f"rods: det must have shape (N, ncam), got {det.shape}")
    cams = list(rods.attrs.get("cameras") or rig.names)[: det.shape[1]]
    if len(cams) < det.shape[1]:
        raise LinkError(f"rods: det has {det.shape[1]} camera columns, the rig has {len(cams)} cameras")
    return det, cams


def _detected_ends(det: np.ndarray, rows: np.ndarray, k: int, cam: str, rig, detections: Mapping[str, Table],
                   what: str) -> tuple[np.ndarray, np.ndarray]:
    """Pixel endpoints (x1, y1) and (x2, y2), each (len(rows), 2) float, of the detections of camera column k."""
    if cam not in rig or cam not in detections:
        raise LinkError(f"rods: {what} were seen by camera '{cam}', which has no calibration or no /detections/{cam}")
    tab = detections[cam]
    idx = det[rows, k]
    if idx.max() >= len(tab):
        raise LinkError(f"rods: det[:, {k}] points to row {int(idx.max())} of /detections/{cam}, "
                        f"which has {len(tab)} rows")
    x1 = np.column_stack([tab["x1"][idx], tab["y1"][idx]]).astype(np.float64)
    x2 = np.column_stack([tab["x2"][idx], tab["y2"][idx]]).astype(np.float64)
    return x1, x2


def single_view_rays(rods: Table, detections: Mapping[str, Table], rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The viewing rays of the two detected endpoints of every single-view rod.

    Parameters
    ----------
    rods : Table
        ``/rods``; rows with non-finite p1/p2 are single-view, and ``det[:, k]`` ≥ 0 names the row of
        ``detections[cameras[k]]`` that saw them.
    detections : mapping of camera name to Table
        ``/detections/<cam>`` (x1, y1, x2, y2 px).
    rig : reconstruct.camera.StereoRig
        The calibrated cameras, in the order of the ``det`` columns (``rods.attrs["cameras"]`` when
        present names that order).

    Returns
    -------
    origin, d1, d2 : (N, 3) float ndarray
        Camera centre (m) and unit directions of the rays of the detected endpoints (x1, y1) and (x2, y2);
        NaN on rows with a 3D position or without a detection.

    Raises
    ------
    LinkError
        A camera of ``det`` is missing from `rig` or `detections`, or a ``det`` index is out of range.
    """
    n = len(rods)
    origin = np.full((n, 3), np.nan)
    d1 = np.full((n, 3), np.nan)
    d2 = np.full((n, 3), np.nan)
    det, cams = _det_cameras(rods, rig)
    single = ~(np.all(np.isfinite(rods["p1"]), axis=1) & np.all(np.isfinite(rods["p2"]), axis=1))
    todo = single.copy()
    for k, cam in enumerate(cams):
        rows = np.flatnonzero(todo & (det[:, k] >= 0))
        if len(rows) == 0:
            continue
        x1, x2 = _detected_ends(det, rows, k, cam, rig, detections, "single-view rods")
        o, e1 = rig[cam].rays(x1)
        _, e2 = rig[cam].rays(x2)
        origin[rows], d1[rows], d2[rows] = o, e1, e2
        todo[rows] = False
    return origin, d1, d2


# --------------------------------------------------------------------------------------------------------
# the other endpoint pairing of two-view rods
# --------------------------------------------------------------------------------------------------------
def pairing_alternatives(rods: Table, detections: Mapping[str, Table], rig) -> tuple[np.ndarray, np.ndarray]:
    """The rod every two-view row would be with the other endpoint pairing between its two views.

    A rod lying near an epipolar plane of the rig can be triangulated in the wrong pairing (endpoint 1 of
    view 1 with endpoint 2 of view 2) without a large reprojection error, and reconstruct's previous-frame
    prior then keeps the wrong pairing for several frames. `link_rods` takes this second reading of each
    row where it is nearer a track's prediction.

    Both pairings are triangulated (`reconstruct.triangulate.triangulate_rod`) from the detections the row
    came from (``det``; the first two cameras that saw it); the alternative is the one farther from the
    row's own p1/p2.

    Parameters
    ----------
    rods : Table
        ``/rods``; rows with finite p1/p2 seen by two cameras (``det[:, k]`` ≥ 0 for two k) get a reading.
    detections : mapping of camera name to Table
        ``/detections/<cam>`` (x1, y1, x2, y2 px).
    rig : reconstruct.camera.StereoRig
        The calibrated cameras, in the order of the ``det`` columns (``rods.attrs["cameras"]`` when
        present names that order).

    Returns
    -------
    alt1, alt2 : (N, 3) float ndarray
        Endpoints of the other pairing, m; NaN on single-view rows and rows seen by fewer than two cameras.

    Raises
    ------
    LinkError
        A camera of ``det`` is missing from `rig` or `detections`, or a ``det`` index is out of range.
    """
    from reconstruct.triangulate import triangulate_rod

    n = len(rods)
    alt1 = np.full((n, 3), np.nan)
    alt2 = np.full((n, 3), np.nan)
    det, cams = _det_cameras(rods, rig)
    p1 = np.asarray(rods["p1"], dtype=np.float64)
    p2 = np.asarray(rods["p2"], dtype=np.float64)
    seen = det >= 0
    two = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1) & (seen.sum(axis=1) >= 2)
    first = np.argmax(seen, axis=1)
    second = np.argmax(seen & (np.arange(det.shape[1])[None] > first[:, None]), axis=1)
    for ka in range(det.shape[1]):
        for kb in range(ka + 1, det.shape[1]):
            rows = np.flatnonzero(two & (first == ka) & (second == kb))
            if len(rows) == 0:
                continue
            px = []
            for k in (ka, kb):
                px.append(np.stack(_detected_ends(det, rows, k, cams[k], rig, detections, "rods"), axis=1))
            pair = (rig[cams[ka]], rig[cams[kb]])
            d1_, d2_, _, _ = triangulate_rod(pair, px[0], px[1], pairing="direct")
            s1_, s2_, _, _ = triangulate_rod(pair, px[0], px[1], pairing="swapped")
            row_is_direct = _rod_distance(p1[rows], p2[rows], d1_, d2_) <= _rod_distance(p1[rows], p2[rows], s1_, s2_)
            alt1[rows] = np.where(row_is_direct[:, None], s1_, d1_)
            alt2[rows] = np.where(row_is_direct[:, None], s2_, d2_)
    bad = ~(np.all(np.isfinite(alt1), axis=1) & np.all(np.isfinite(alt2), axis=1))
    alt1[bad] = np.nan
    alt2[bad] = np.nan
    return alt1, alt2


# --------------------------------------------------------------------------------------------------------
# the public stage
# --------------------------------------------------------------------------------------------------------
def _check_rods(rods: Table) -> None:
    if not isinstance(rods, Table):
        raise TypeError(f"rods: must be a tracker.store.Table, got {type(rods).__name__}")
    missing = [c for c in ("frame", "particle", "color", "p1", "p2") if c not in rods]
    if missing:
        raise LinkError(f"rods: lacks column(s) {', '.join(missing)}")
    for c in ("p1", "p2"):
        v = np.asarray(rods[c])
        if v.ndim != 2 or v.shape[1] != 3:
            raise LinkError(f"rods: {c} must have shape (N, 3), got {v.shape}")
        if v.dtype.kind not in "iuf":
            raise LinkError(f"rods: {c} must hold numbers, got {v.dtype}")
        if np.isinf(v).any():
            raise LinkError(f"rods: {c} holds infinite values (use NaN for single-view rods)")
    for c in ("frame", "color"):
        v = np.asarray(rods[c])
        if v.ndim != 1 or v.dtype.kind not in "iu":
            raise LinkError(f"rods: {c} must be a 1-D integer column, got {v.dtype} {v.shape}")


def _check_rays(rays, n: int):
    if rays is None:
        nan = np.full((n, 3), np.nan)
        return nan, nan, nan
    if not isinstance(rays, tuple | list) or len(rays) != 3:
        raise LinkError("rays: must be a tuple (origin, d1, d2) of (N, 3) arrays or None")
    out = []
    for name, r in zip(("origin", "d1", "d2"), rays, strict=True):
        r = np.asarray(r, dtype=np.float64)
        if r.shape != (n, 3):
            raise LinkError(f"rays: {name} must have shape ({n}, 3), got {r.shape}")
        out.append(r)
    return tuple(out)


def _check_alternatives(alternatives, n: int):
    if alternatives is None:
        nan = np.full((n, 3), np.nan)
        return nan, nan
    if not isinstance(alternatives, tuple | list) or len(alternatives) != 2:
        raise LinkError("alternatives: must be a tuple (p1, p2) of (N, 3) arrays or None")
    out = []
    for name, r in zip(("p1", "p2"), alternatives, strict=True):
        r = np.asarray(r, dtype=np.float64)
        if r.shape != (n, 3):
            raise LinkError(f"alternatives: {name} must have shape ({n}, 3), got {r.shape}")
        if np.isinf(r).any():
            raise LinkError(f"alternatives: {name} holds infinite values (use NaN where there is none)")
        out.append(r)
    return tuple(out)


def link_rods(rods: Table, *, fps: float, memory: int = 5, max_speed: float | None = None, min_length: int = 3,
              rays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, gate_min: float = 2e-3,
              gate_factor: float = 3.0, new_track_speed: float | None = None, single_view_memory: int = 10,
              repair: bool = True, repair_window: int = 4, repair_margin: float = 1e-3,
              repair_radius: float = 10e-3, repair_axis_weight: float = 2.0,
              alternatives: tuple[np.ndarray, np.ndarray] | None = None, pairing_penalty: float = 1.5e-3,
              pairing_pass: bool = True, speed_window: int = 2, pop_quantile: float | None = None,
              backend: str = "numba") -> tuple[Table, LinkSummary]:
    """Link reconstructed rods into tracks.

    Parameters
    ----------
    rods : Table
        ``/rods``: frame (N,) int, color (N,) int, p1 and p2 (N, 3) m (NaN for single-view rods), and any
        further columns, which are kept.
    fps : float
        Frame rate, Hz.
    memory : int
        Frames a track may miss and still be continued (gap closing).
    max_speed : float, optional
        Largest endpoint speed, m/s: caps every search radius at ``gate_min + max_speed · Δt``.
    min_length : int
        Tracks with fewer 3D rods are dropped (their rows get particle −1).
    rays : tuple of three (N, 3) float ndarray, optional
        Camera centre and unit ray directions of the detected endpoints of single-view rows
        (`single_view_rays`); NaN elsewhere. Without it single-view rows stay unlinked.
    gate_min, gate_factor, new_track_speed, single_view_memory : optional
        See `LinkParameters`.
    repair, repair_window, repair_margin, repair_radius, repair_axis_weight : optional
        See `LinkParameters`.
    alternatives : tuple of two (N, 3) float ndarray, optional
        The other endpoint pairing (p1, p2) of two-view rows (`pairing_alternatives`), NaN elsewhere. An
        established track for which a rod's own reading lies outside its gate may then take the other
        reading when that one is nearer its prediction (so that the track goes on), and after linking the
        pairing pass chooses along every track which reading each row keeps (least prediction residuals
        plus `pairing_penalty` per other reading); a reading chosen replaces p1/p2 in the output
        (`LinkSummary.pairings_corrected` counts them).
    pairing_penalty, pairing_pass, speed_window, pop_quantile : optional
        See `LinkParameters`.
    backend : {"numba", "numpy"}
        The frame-by-frame pass in the numba kernel or in the numpy/scipy reference.

    Returns
    -------
    linked : Table
        The rows of `rods` in their order, particle = track id ≥ 0 (unique over colours, numbered by first
        frame) or −1, p1/p2 replaced by the other pairing where a track took it and swapped where the order
        along a track demands it; attrs gain
        ``link_parameters`` and ``link_summary``.
    summary : LinkSummary

    Raises
    ------
    LinkError
        Missing or malformed columns, infinite endpoints, or an option that breaks its rule.
    """
    t0 = time.perf_counter()
    prm = LinkParameters(fps=fps, memory=memory, max_speed=max_speed, min_length=min_length, gate_min=gate_min,
                         gate_factor=gate_factor, new_track_speed=new_track_speed,
                         single_view_memory=single_view_memory, repair=repair, repair_window=repair_window,
                         repair_margin=repair_margin, repair_radius=repair_radius,
                         repair_axis_weight=repair_axis_weight, pairing_penalty=pairing_penalty,
                         pairing_pass=pairing_pass, speed_window=speed_window, pop_quantile=pop_quantile)
    if backend not in ("numba", "numpy"):
        raise LinkError(f"backend: must be 'numba' or 'numpy', got {backend!r}")
    _check_rods(rods)
    n = len(rods)
    origin, d1, d2 = _check_rays(rays, n)
    alt1, alt2 = _check_alternatives(alternatives, n)
    frame = np.asarray(rods["frame"]).astype(np.int64)
    color = np.asarray(rods["color"]).astype(np.int64)
    p1 = np.array(rods["p1"], dtype=np.float64)
    p2 = np.array(rods["p2"], dtype=np.float64)
    own1, own2 = p1.copy(), p2.copy()
    has_alt = alternatives is not None
    is3d = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    used_alt = np.zeros(n, bool)
    sv = ~is3d
    local = np.full(n, -1, np.int64)
    swaps = 0
    if backend == "numba":
        from tracker import _link_kernels as kern
    for col in np.unique(color):
        rows = np.flatnonzero(color == col)
        rows = rows[np.argsort(frame[rows], kind="stable")]
        args = (frame[rows], p1[rows], p2[rows], sv[rows], origin[rows], d1[rows], d2[rows])
        # the frame pass writes the readings it takes from the other pairing into args' p1/p2 (copies)
        if backend == "numba":
            tr, _, amb, ua = kern.link_color(*args, alt1[rows], alt2[rows], *_kernel_params(prm))
        else:
            tr, _, amb, ua = _link_color_numpy(*args, alt1[rows], alt2[rows], prm)
        p1[rows], p2[rows] = args[1], args[2]
        used_alt[rows] = ua
        if prm.repair and len(amb):
            if backend == "numba":
                tr, k = kern.repair_color(*args, tr, *_flat_encounters(amb, prm), prm.repair_window,
                                          prm.memory + 2, prm.repair_margin, prm.repair_axis_weight)
            else:
                tr, k = _repair_color_numpy(frame[rows], args[1], args[2], is3d[rows], _usable(*args[3:]),
                                            *args[4:], tr, amb, prm)
            swaps += k
        used_alt[rows] = False  # the frame pass's readings only carry the tracks
        if has_alt and prm.pairing_pass:
            # the pairing pass: which reading every 3D row of a track keeps
            lin = np.flatnonzero((tr >= 0) & is3d[rows])
            order = lin[np.lexsort((frame[rows][lin], tr[lin]))]
            pargs = (frame[rows], own1[rows], own2[rows], alt1[rows], alt2[rows], tr, order.astype(np.int64),
                     prm.repair_axis_weight, prm.pairing_penalty)
            used_alt[rows] = kern.choose_pairings(*pargs) if backend == "numba" else _pairings_numpy(*pargs)
        # local ids of different colours must not collide: offset by colour
        local[rows] = np.where(tr >= 0, tr + (int(col) << 32), -1)
    particle, stubs = _finish_ids(frame, local, is3d, prm.min_length)
    out = rods.copy()
    out["particle"] = particle.astype(np.asarray(rods["particle"]).dtype)
    # a reading of the other pairing is kept only on rows that stay linked
    used_alt &= particle >= 0
    src1 = np.where(used_alt[:, None], alt1, np.asarray(rods["p1"]))
    src2 = np.where(used_alt[:, None], alt2, np.asarray(rods["p2"]))
    flip = order_endpoints(frame, particle, src1, src2)
    for c, src in (("p1", src1), ("p2", src2)):
        out[c] = src.astype(np.asarray(rods[c]).dtype)
    out["p1"][flip], out["p2"][flip] = src2[flip].astype(out["p1"].dtype), src1[flip].astype(out["p2"].dtype)
    summary = _summarise(frame, particle, is3d, stubs, swaps, time.perf_counter() - t0, int(used_alt.sum()))
    out.attrs["link_parameters"] = asdict(prm)
    out.attrs["link_summary"] = summary.as_dict()
    return out, summary


def _usable(sv: np.ndarray, origin: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Single-view rows whose rays are known."""
    return sv & np.all(np.isfinite(origin), axis=1) & np.all(np.isfinite(d1), axis=1) & \
        np.all(np.isfinite(d2), axis=1)


def _kernel_params(prm: LinkParameters) -> tuple:
    return (prm.fps, prm.memory, prm.single_view_memory, -1.0 if prm.max_speed is None else prm.max_speed,
            prm.gate_min, prm.gate_factor, prm.first_speed, prm.repair_radius, prm.speed_window,
            -1.0 if prm.pop_quantile is None else prm.pop_quantile)


def _flat_encounters(amb: np.ndarray, prm: LinkParameters) -> tuple[np.ndarray, ...]:
    """`_encounters` as flat arrays for the repair kernel: a, b, first frame, frame pointers, frames."""
    enc = _encounters(amb, 2 * prm.repair_window)
    a = np.array([e[0] for e in enc], np.int64)
    b = np.array([e[1] for e in enc], np.int64)
    k0 = np.array([e[2] for e in enc], np.int64)
    ptr = np.concatenate([[0], np.cumsum([len(e[3]) for e in enc])]).astype(np.int64)
    frames = np.concatenate([e[3] for e in enc]).astype(np.int64) if enc else np.zeros(0, np.int64)
    return a, b, k0, ptr, frames


def _finish_ids(frame: np.ndarray, local: np.ndarray, is3d: np.ndarray, min_length: int) -> tuple[np.ndarray, int]:
    """Drop tracks with fewer than `min_length` 3D rows; number the rest 0… by first frame."""
    particle = np.full(len(local), -1, np.int64)
    linked = np.flatnonzero(local >= 0)
    if len(linked) == 0:
        return particle, 0
    ids, inv = np.unique(local[linked], return_inverse=True)
    inv = inv.ravel()
    n3 = np.bincount(inv, weights=is3d[linked], minlength=len(ids))
    first = np.full(len(ids), np.iinfo(np.int64).max)
    np.minimum.at(first, inv, frame[linked])
    keep = n3 >= min_length
    order = np.lexsort((ids, first))
    order = order[keep[order]]
    new = np.full(len(ids), -1, np.int64)
    new[order] = np.arange(len(order))
    particle[linked] = new[inv]
    return particle, int((~keep).sum())


def _summarise(frame, particle, is3d, stubs, swaps, seconds, corrected=0) -> LinkSummary:
    linked = particle >= 0
    n_tracks = int(particle.max()) + 1 if linked.any() else 0
    gaps = 0
    mean_len = 0.0
    if n_tracks:
        rows = np.flatnonzero(linked)
        rows = rows[np.lexsort((frame[rows], particle[rows]))]
        same = particle[rows][1:] == particle[rows][:-1]
        gaps = int(np.sum(same & (np.diff(frame[rows]) > 1)))
        lo = np.full(n_tracks, np.iinfo(np.int64).max)
        hi = np.full(n_tracks, np.iinfo(np.int64).min)
        np.minimum.at(lo, particle[rows], frame[rows])
        np.maximum.at(hi, particle[rows], frame[rows])
        mean_len = float(np.mean(hi - lo + 1))
    return LinkSummary(
        n_rows=len(frame), n_linked=int(linked.sum()), n_tracks=n_tracks, gaps_closed=gaps,
        single_view_linked=int(np.sum(linked & ~is3d)), swaps_repaired=swaps, stubs_dropped=stubs,
        mean_track_length=mean_len, n_frames=int(len(np.unique(frame))), seconds=seconds,
        pairings_corrected=corrected,
    )


#: The tracking stage's cap on the link gates, m/s (`track_experiment`, ``rodtrack track --max-speed``): a rod may
#: lie at most gate_min + this · Δt from its track's prediction. Rods of these experiments move below it (the full
#: mixture drop: 1.19 m/s at most, in the heating); without a cap, one wrong link widens a track's gates (they
#: scale with its speed) and lets it jump from rod to rod: on the full drop's detected rods the cap takes the
#: identity switches from 461 to 280 and the velocity error from 428 % to 239 % (docs/tracking.md).
STAGE_MAX_SPEED = 1.5
# the stage's gates for slow, noisy tracks when the other endpoint pairings are offered (docs/tracking.md,
# "Gates on slow, noisy tracks"): without them the mean speed floor is what bridges a wrongly paired run
STAGE_SPEED_WINDOW = 5
STAGE_POP_QUANTILE = 0.4


def track_experiment(path: str | os.PathLike, *, memory: int = 30, max_speed: float | None = STAGE_MAX_SPEED,
                     min_length: int | None = None, force: bool = False,
                     correct_pairings: bool = False, single_view: bool = False) -> LinkSummary:
    """The ``rodtrack track`` stage: link ``/rods`` of an experiment file and write it back.

    With `single_view`, single-view rows of ``/rods`` (NaN endpoints) are linked through their rays; two-view
    rows are offered their other endpoint pairing (`pairing_alternatives`), when the file has ``/calibration`` and
    the ``/detections/<cam>`` they came from. The attrs of ``/rods`` record both
    (``link_single_view_rays``, ``link_pairing_alternatives``) and the summary counts the pairings corrected.

    Parameters
    ----------
    path : path-like
        Experiment file with ``/rods`` (and the root attribute ``fps``).
    memory, max_speed : optional
        See `link_rods`. The stage's memory is 30 frames (`link_rods`: 5): detected rods drop out of
        reconstruction for runs of frames far longer than 5; its gates are capped at `STAGE_MAX_SPEED`
        (`link_rods`: no cap; None here: no cap) (docs/tracking.md). Where the other endpoint pairings are
        offered the stage also gates slow tracks with ``speed_window=STAGE_SPEED_WINDOW`` (5) and
        ``pop_quantile=STAGE_POP_QUANTILE`` (0.4) (`link_rods`: 2 and the mean); without them the mean speed
        floor is what bridges a wrongly paired run (docs/tracking.md).
    min_length : int, optional
        Shortest track kept, in 3D rods; None: the default of `link_rods` (3).
    force : bool
        Replace a hand-corrected ``/rods`` (attrs corrected=true).
    correct_pairings : bool
        Also run the pairing pass (`link_rods`'s ``pairing_pass``), which replaces wrongly paired rows by
        their other pairing. Off by default: on the whole DEM drop at 3 px it recovers 0.6–0.8 % of the
        rows, but on the pipeline's coarse 320 × 240 px demo it lowers IDF1 (docs/tracking.md).
    single_view : bool
        Link single-view rows through their rays (when the file allows it). False (the default): they stay
        unlinked (particle −1). On the full mixture drop's detected rods (a quarter of the detections false, half of
        the single-view rows not a tracked rod) the rays carry tracks onto other rods: at memory 5 they
        raise the identity switches from 1132 to 2963 (docs/tracking.md).

    Returns
    -------
    LinkSummary

    Raises
    ------
    tracker.store.StoreError
        Not an experiment file, or no ``/rods``.
    tracker.store.CorrectedDataError
        ``/rods`` holds hand corrections and `force` is False; the file is left unchanged.
    LinkError
        Bad options or a malformed ``/rods``.
    """
    from reconstruct.camera import StereoRig
    from tracker import store

    p = os.fspath(path)
    attrs = store.group_attrs(p, "rods") if store.has_group(p, "rods") else None
    if attrs is None:
        raise store.StoreError(f"{p}: has no table /rods (run `rodtrack reconstruct` first)")
    if attrs.get("corrected") is True and not force:
        raise store.CorrectedDataError(f"{p}: /rods holds hand corrections (corrected=true); use --force to "
                                       "re-link it")
    fps = store.root_attrs(p).get("fps")
    if fps is None:
        fps = store.read_experiment(p).fps
    rods = store.read_table(p, "rods")
    rays = None
    alternatives = None
    single = ~(np.all(np.isfinite(rods["p1"]), axis=1) & np.all(np.isfinite(rods["p2"]), axis=1))
    if "det" in rods and len(rods) and store.has_group(p, "calibration"):
        rig = StereoRig.from_store_dict(store.read_calibration(p))
        det = np.asarray(rods["det"])
        cams = list(rods.attrs.get("cameras") or rig.names)[: det.shape[1]]

        def detections(rows: np.ndarray) -> dict[str, Table] | None:
            seen = [c for k, c in enumerate(cams) if np.any(rows & (det[:, k] >= 0))]
            if not all(store.has_group(p, f"detections/{c}") for c in seen):
                return None
            return {c: store.read_table(p, f"detections/{c}", columns=("x1", "y1", "x2", "y2")) for c in seen}

        if single_view and single.any() and (dets := detections(single)) is not None:
            rays = single_view_rays(rods, dets, rig)
        if det.ndim == 2 and (~single).any() and (dets := detections(~single)) is not None:
            alternatives = pairing_alternatives(rods, dets, rig)
    linked, summary = link_rods(rods, fps=float(fps), memory=memory, max_speed=max_speed,
                                min_length=3 if min_length is None else min_length, rays=rays,
                                alternatives=alternatives, pairing_pass=bool(correct_pairings),
                                **({} if alternatives is None else {"speed_window": STAGE_SPEED_WINDOW,
                                                                   "pop_quantile": STAGE_POP_QUANTILE}))
    linked.attrs["link_single_view_rays"] = rays is not None
    linked.attrs["link_pairing_alternatives"] = alternatives is not None
    store.write_tables(p, {"rods": linked}, force=force)
    return summary
