"""The fit stage: tracked ``/rods`` → ``/fit`` (centre, velocity, axis, angular velocity per frame) and
``/collisions`` (events from the kinks), `rodtrack fit`.

Per track (rows of ``/rods`` with one particle id ≥ 0):

1. centre c = (p1 + p2)/2 and axis u = (p2 − p1)/|p2 − p1| on every frame from the track's first to its
   last (frames without a finite rod are missing, and so are rows whose rod length is far off the track's,
   `FitParams.length_tolerance`; the axis sign is kept continuous, u·u_prev > 0); a run of more than
   `FitParams.max_gap` missing frames splits the track into pieces fitted on their own, with no ``/fit`` rows
   inside the gap;
2. *jumps* in the measured centres (a frame-to-frame step far longer than the rod's steps around it and than
   the noise: the track went on with another rod, or the reconstruction jumped) split the track there; a jump
   that comes back within a few frames is a spike, whose frames are left out (`FitParams.jump_ratio`); the
   same test on the axes leaves out the frames whose axis turns away and back (an end found wrong at the
   right centre and length);
3. centre: `tracker.trendfilter.fit_trend` of order 2 → continuous piecewise-linear centre, velocity
   (slope · fps), kinks with sub-frame times and velocity changes; *excursions* (kinks a few frames apart
   whose velocity changes cancel, far faster than the rod before and after) are measurement errors the fit
   followed: their frames are left out, or the piece is split where the positions stay shifted, and the
   piece is fitted again (`FitParams.excursion_ratio`);
4. angular velocity ω⊥ = u × du/dt from central differences of the axis (spin about the long axis is not
   observable), a centred moving average, then `fit_trend` of order 1 (piecewise constant) with the noise
   level of the unsmoothed ω; its jumps far from a centre kink can be events too (`omega_events`, off);
5. `tracker.collisions.classify_events` on the events of all tracks: wall / particle and partner. An event
   carries the centre and the *observed* axis at its time (the smoothed axis lags a rod whose rotation
   changes at the hit; `event_axis_noise`), and the tracks themselves for the partner completion
   (`track_data`: an event without a partner looks for the opposite kink in the measured centres of the rods at
   contact).

Tracks are independent and fitted in a process pool with ``workers`` > 1 (results in track order, so the
output does not depend on the number of workers).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from statistics import NormalDist

import numpy as np

from tracker import store
from tracker.collisions import CollisionParams, TrackData, classify_events
from tracker.config import Experiment
from tracker.progress import progress
from tracker.store import Table
from tracker.trendfilter import SOLVERS, fit_trend, noise_level

__all__ = [
    "FitError",
    "FitParams",
    "TrackFit",
    "angular_velocity",
    "assemble",
    "axis_noise",
    "calibrated_params",
    "fit_batch",
    "fit_file",
    "fit_rods",
    "fit_track",
    "length_noise_scale",
    "moving_average",
    "params_for",
    "read_tracked",
    "residual_noise_scale",
    "residual_tail_scale",
    "track_batches",
    "track_data",
    "tracks_of",
    "write_fit",
]


# a jump: a step between two measured frames longer than `jump_ratio` times the median step of the
# _JUMP_WINDOW steps on either side and than _JUMP_NOISE noise levels (of the step); one that returns (the
# positions after it within half a jump of those before, plus the median step for each frame missing in
# between) within _SPIKE_FRAMES frames is a spike (its sides across missing frames against the median step of
# one frame); tracks of fewer than 2 _JUMP_WINDOW + 2 measured frames are not tested
_JUMP_WINDOW = 6
_JUMP_NOISE = 8.0
_SPIKE_FRAMES = 3
# an excursion's velocity changes cancel to at most this fraction of the largest (the velocity returns); one
# that leaves the positions shifted by more than _EXCURSION_SHIFT noise levels but less than _EXCURSION_REACH
# rod lengths splits the piece (a larger shift is motion)
_EXCURSION_CANCEL = 0.5
_EXCURSION_SHIFT = 5.0
_EXCURSION_REACH = 0.25
# fits of a piece again without its excursions, at most
_EXCURSION_ROUNDS = 3
# the noise correlation on the rod lengths (`length_noise_scale`): the kink statistic's half-window, frames;
# tracks with fewer measured frames, or fewer such tracks, tell nothing; below _CORR_MIN_SCALE the errors are
# taken as white (the DEM test drop's draws of white noise give 0.90–1.09)
_CORR_WINDOW = 12
_CORR_MIN_ROWS = 40
_CORR_MIN_TRACKS = 5
_CORR_MIN_SCALE = 1.3
# the tail calibration of a drop's centre noise (`calibrated_params`, when the length factor is applied): the
# kink statistic of the residuals read at this quantile of its spread (95 %: the kink tests act in the tails),
# on the _TAIL_TRACKS tracks with the most measured frames, refitted until the factors move by less than
# _TAIL_TOL (at most _TAIL_ROUNDS refits)
_TAIL_QUANTILE = 0.95
_TAIL_TRACKS = 48
_TAIL_TOL = 0.03
_TAIL_ROUNDS = 12
# a track with fewer rods than `min_frames` gets its line across gaps of at most this many frames only
_SHORT_GAP = 2
# rows with a wrong rod length (`FitParams.length_tolerance`): off by more than this many robust standard
# deviations of the track's lengths too; tracks with fewer measured rows are not tested
_LENGTH_SPREADS = 5.0
_LENGTH_MIN_ROWS = 10


class FitError(ValueError):
    """Bad input to the fit stage; the message names the table or parameter and the problem."""


@dataclass(frozen=True)
class FitParams:
    """Parameters of the fit stage (recorded in the attrs of /fit and /collisions).

    Attributes
    ----------
    kink_cost : float
        Cost of a centre kink in noise units (½ χ² it must explain).
    omega_kink_cost : float
        Cost of a jump of the angular velocity, in the noise units of the unsmoothed ω.
    eps : float
        Reweighting ε in noise units.
    window : int
        Moving-average window of ω, frames (odd).
    omega_events : bool
        Whether ω jumps without a centre kink within `omega_merge` frames are events.
    omega_merge : float
        Frames within which an ω jump belongs to a centre kink.
    min_significance : float
        Smallest centre kink kept, in standard errors of its velocity change.
    min_frames : int
        Tracks with fewer observed frames get a straight-line fit and no events, over their longest run of
        observed frames without a gap of more than 2 frames (no ``/fit`` rows elsewhere).
    event_axis_noise : float
        Events take the observed axis at their time when the track's axis noise (`axis_noise`) is at most
        this, rad, else the smoothed axis: 0 always smoothed, the default 1 rad practically always observed
        (on the DEM tests the observed axis is better at every noise level; lower it for tracks whose
        reconstructed axes are much noisier than their rotation between frames).
    max_iter : int
        Reweighting iterations at most per fit (the polishing removes the kinks that do not pay, so a few
        suffice: on the DEM tests 4, 6 and 12 give the same scores).
    solver : str
        "fast" or "cvxpy".
    noise_scale : float or (3,) tuple of float
        Factor on each track's centre noise level from its second differences (`noise_level`), per axis when
        three. 1 suits white noise (the simulator's tests). Reconstructed rods carry errors that persist over
        several frames (an end hidden for a while, a stereo pair that is off for a while) and heavy tails, so
        the second differences understate the noise a kink test sees and the fit finds kinks in the noise:
        `/fit`'s attrs give the residuals' long-run scale (`residual_noise_scale`, about 0.9 for white
        noise); a larger factor trades small kinks for fewer false ones (docs/trajectories.md has the
        measurements on a whole drop).
    omega_noise_scale : float
        Factor on the noise level of the angular velocity (from the first differences of the unsmoothed ω).
    max_gap : int
        Longest run of missing frames a fit bridges. A track with a longer gap (an occlusion the tracker
        closed, or a link to another rod) is fitted piece by piece: no kink or event spans the gap, and
        ``/fit`` has no rows inside it (the motion there is not measured); a piece with fewer than
        `min_frames` measured rods is left out. 0: every gap is bridged. Frames before a track's first
        measured rod and after its last are never fitted.
    jump_ratio : float
        A step of the measured centre between two measured frames longer than this many times the median of
        the rod's steps over the 6 frames on either side (and than 8 noise levels) is not motion: the track
        went on with another rod (a wrong link without a gap) or the reconstruction jumped. The track is split
        there as at a long gap; a jump that comes back within 3 frames (a spike: an end found wrong for a frame
        or two) leaves those frames out of the fit instead (a side of a spike across missing frames is measured
        against the rod's step of one frame: the error does not grow with the frames missing beside it, while
        the return allows for the rod's steps over them).
        The same test on the measured axes u (the steps |Δu| are the turn in rad for small turns; spikes only:
        a rod's rotation may change at once at a hit) leaves out the frames whose axis turns away and back at
        the right centre and length (an end found wrong in one camera): unchecked, the ω fit follows them
        with plateaus at several times the rod's rate (on the full simulated drop the thick rods' Haff time of
        the rotational energy +44 % → +3 %).
        Unchecked, the fit bridges a jump by a ramp and kinks at many times the rod's speed. Tracks with fewer
        than 14 measured frames are not tested. 0: off.
    excursion_ratio : float
        After the fit: kinks less than `excursion_frames` apart whose velocity changes cancel (their sum is at
        most half the largest: the velocity returns to where it was), with the velocity between them more
        than this many times the rod's speed before and after away from it, are a measurement error the fit
        followed (a spike smaller than a jump, a few frames off). Positions that come back (a shift of at most
        5 noise levels) leave those frames out of the fit; positions that stay shifted by less than a quarter
        of the rod's length (an end found wrong for a few frames) split the piece there, with no ``/fit`` rows
        on those frames; a larger shift is taken for motion. The piece is fitted again (three rounds at most).
        Real motion does this only with two collisions within `excursion_frames` whose impulses cancel, at
        several times the rod's speed: in the dense excitation of a whole simulated drop (96 rods, 9.2 s) 5
        times, each moving the rod about a length, which the quarter-length limit keeps. 0: off.
    excursion_frames : float
        Longest excursion, frames.
    length_tolerance : float
        Rows whose rod length |p2 − p1| is off the track's median length by more than this fraction of it
        (and by more than 5 robust standard deviations of the track's lengths) are left out of the fit, as
        missing frames: a rigid rod's length does not change, so such a row has an end found wrong (on the full
        simulated drop's tracked rods 1.5 % of the rows at 0.15; their centres are off by half the length error
        and the fit followed them with kinks). Their ``/fit`` rows are interpolated, except where they make a
        gap longer than `max_gap` (the track is split there) or lie before a track's first kept row or after
        its last (no rows). Tracks of fewer than 10 measured rows are not tested; white endpoint noise of
        0.3 mm on 1 cm rods leaves out nothing. 0: off.
    correlated_noise : bool
        The stage (`fit_rods`, `fit_file`, ``rodtrack fit``, the pipeline; `params_for`) measures how much
        errors that persist over frames enlarge the noise a kink test sees, on the rod lengths |p2 − p1| of all
        tracks of the drop (a rigid rod's length carries no motion, only the errors; `length_noise_scale`,
        without the rows `length_tolerance` leaves out), and multiplies `noise_scale` and `omega_noise_scale`
        by that factor when it is 1.3 or more (white noise gives 1: the simulator's tests are fitted as
        before). The factor is measured for the centre's kink test; the ω fit takes it too because the axis
        errors come from the same ends and persist at least as long (measured against the truth on the full
        simulated drop; docs/trajectories.md), not from a test of its own. The full simulated drops'
        reconstructed rods give about 3; with it the particle collision F1 goes 0.31 → 0.46 and the Haff
        times come nearer the truth. Where the factor applies, the centre's factor per axis is then calibrated
        in the tails of the fit's residuals (`calibrated_params`: errors common to both ends never show in the
        lengths; on those drops y and z settle at 5.5–6.1, x at 3.1–3.5; particle F1 0.46 → 0.50–0.53). False: the noise
        is taken as white. `fit_track` and `fit_batch` fit with the parameters they are given (the factor is a
        property of the whole drop).
    """

    kink_cost: float = 6.0
    omega_kink_cost: float = 12.0
    eps: float = 0.1
    window: int = 5
    omega_events: bool = False
    omega_merge: float = 2.0
    min_significance: float = 3.0
    min_frames: int = 6
    event_axis_noise: float = 1.0
    max_iter: int = 5
    solver: str = "fast"
    noise_scale: float | tuple[float, float, float] = 1.0
    omega_noise_scale: float = 1.0
    max_gap: int = 10
    jump_ratio: float = 8.0
    excursion_ratio: float = 2.5
    excursion_frames: float = 12.0
    correlated_noise: bool = True
    length_tolerance: float = 0.15

    def __post_init__(self) -> None:
        if not isinstance(self.correlated_noise, bool | np.bool_):
            raise FitError(f"fit: correlated_noise must be True or False, got {self.correlated_noise!r}")
        object.__setattr__(self, "correlated_noise", bool(self.correlated_noise))
        for name in ("jump_ratio", "excursion_ratio", "excursion_frames", "length_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise FitError(f"fit: {name} must be a finite number >= 0, got {v!r}")
        for name in ("kink_cost", "omega_kink_cost", "eps", "omega_noise_scale"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FitError(f"fit: {name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.window, int) and self.window >= 1 and self.window % 2 == 1):
            raise FitError(f"fit: window must be an odd integer >= 1, got {self.window!r}")
        if self.solver not in SOLVERS:
            raise FitError(f"fit: solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if not (isinstance(self.event_axis_noise, int | float) and math.isfinite(self.event_axis_noise)
                and self.event_axis_noise >= 0):
            raise FitError(f"fit: event_axis_noise must be a finite number >= 0, got {self.event_axis_noise!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise FitError(f"fit: max_iter must be an integer >= 1, got {self.max_iter!r}")
        if not (isinstance(self.min_frames, int) and self.min_frames >= 3):
            raise FitError(f"fit: min_frames must be an integer >= 3, got {self.min_frames!r}")
        ns = self.noise_scale
        ok = isinstance(ns, int | float | tuple) and not isinstance(ns, bool) and (
            not isinstance(ns, tuple) or (len(ns) == 3 and all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in ns)))
        if not ok or not np.all(np.isfinite(np.asarray(ns, dtype=np.float64)) & (np.asarray(ns) > 0)):
            raise FitError(f"fit: noise_scale must be a number > 0 or a tuple of three, got {ns!r}")
        if not (isinstance(self.max_gap, int) and not isinstance(self.max_gap, bool) and self.max_gap >= 0):
            raise FitError(f"fit: max_gap must be an integer >= 0, got {self.max_gap!r}")


@dataclass(frozen=True)
class TrackFit:
    """Fit of one track.

    Attributes
    ----------
    frames : (n,) int ndarray
        Every frame from the first to the last measured rod of the track.
    observed : (n,) bool ndarray
    center, velocity, axis, omega : (n, 3) float ndarray
        m, m/s, unit vector, rad/s (world frame); NaN on the frames no fitted piece covers: gaps longer than
        `FitParams.max_gap`, fragments too short for a fit after a jump (`FitParams.jump_ratio`), the frames
        of an excursion that leaves the positions shifted (`FitParams.excursion_ratio`).
    kink_frames : (K,) float ndarray
        Sub-frame times of the centre kinks (camera frames).
    kink_dv : (K, 3) float ndarray
        Velocity changes at the kinks, m/s.
    kink_significance : (K,) float ndarray
    omega_frames : (J,) float ndarray
        Times of the ω jumps.
    omega_jumps : (J, 3) float ndarray
        ω changes, rad/s.
    noise : (3,) float ndarray
        Centre noise per axis, m.
    axis_raw : (n, 3) float ndarray, optional
        Observed (sign-continuous, unsmoothed) axes, NaN on missing frames: the axis at an event. The
        smoothed `axis` lags a rod whose rotation changes at the collision (by 25–40° at wall hits on the
        DEM tests), which puts its end caps millimetres off.
    center_raw : (n, 3) float ndarray, optional
        Measured centres, NaN on missing frames (the partner completion of `classify_events` tests them for
        a kink a partner predicts).
    splits : (S,) float ndarray, optional
        Sub-frame times between the pieces the fit was split into (long gaps, jumps): halfway between one
        piece's last frame and the next one's first.
    """

    frames: np.ndarray
    observed: np.ndarray
    center: np.ndarray
    velocity: np.ndarray
    axis: np.ndarray
    omega: np.ndarray
    kink_frames: np.ndarray
    kink_dv: np.ndarray
    kink_significance: np.ndarray
    omega_frames: np.ndarray
    omega_jumps: np.ndarray
    noise: np.ndarray
    axis_raw: np.ndarray | None = None
    center_raw: np.ndarray | None = None
    splits: np.ndarray | None = None


# --------------------------------------------------------------------------------------------------------
# one track
# --------------------------------------------------------------------------------------------------------
def moving_average(x: np.ndarray, window: int, *, mask: np.ndarray | None = None) -> np.ndarray:
    """Centred moving average over valid samples (masked ones neither count nor get values of their own
    unless a valid neighbour lies within the window).

    Parameters
    ----------
    x : (n, k) float ndarray
    window : int
        Odd window length, samples.
    mask : (n,) bool ndarray, optional
        Valid samples.

    Returns
    -------
    (n, k) float ndarray
        NaN where the window holds no valid sample.
    """
    x = np.asarray(x, dtype=np.float64)
    valid = np.all(np.isfinite(x), axis=1) if mask is None else (np.asarray(mask, bool)
                                                                  & np.all(np.isfinite(x), axis=1))
    h = window // 2
    xv = np.where(valid[:, None], x, 0.0)
    cs = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(xv, axis=0)])
    cn = np.concatenate([[0], np.cumsum(valid)])
    n = len(x)
    lo = np.clip(np.arange(n) - h, 0, n)
    hi = np.clip(np.arange(n) + h + 1, 0, n)
    cnt = cn[hi] - cn[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (cs[hi] - cs[lo]) / cnt[:, None]
    out[cnt == 0] = np.nan
    return out


def angular_velocity(axis: np.ndarray, *, fps: float, mask: np.ndarray | None = None) -> np.ndarray:
    """ω⊥ from unit axis vectors: the mean of the rotation vectors from the previous frame and to the next.

    The rotation vector from u_a to u_b is the unit normal of both times the angle between them,
    atan2(|u_a × u_b|, u_a · u_b), per frame interval; unlike u × du/dt from central differences it stays
    unbiased up to half a turn per frame (a rod at 100 rad/s turns 1 rad per frame at 100 fps). Spin about
    the long axis does not move the axis and is not observable.

    Parameters
    ----------
    axis : (n, 3) float ndarray
        Unit axis per frame (sign continuous).
    fps : float
        Frame rate, Hz.
    mask : (n,) bool ndarray, optional
        Frames where the axis is measured.

    Returns
    -------
    (n, 3) float ndarray
        rad/s, world frame; NaN where a neighbour is missing (and at both ends).
    """
    u = np.asarray(axis, dtype=np.float64)
    n = len(u)
    ok = np.all(np.isfinite(u), axis=1) if mask is None else np.asarray(mask, bool)
    w = np.full((n, 3), np.nan)
    if n < 3:
        return w
    cr = np.cross(u[:-1], u[1:])
    sn = np.linalg.norm(cr, axis=1)
    cs = np.sum(u[:-1] * u[1:], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(sn[:, None] > 0, cr / sn[:, None], 0.0) * (np.arctan2(sn, cs) * fps)[:, None]
    good = ok[:-2] & ok[1:-1] & ok[2:]
    w[1:-1][good] = 0.5 * (rho[:-1] + rho[1:])[good]
    return w


def fit_track(frames: np.ndarray, p1: np.ndarray, p2: np.ndarray, *, fps: float,
              params: FitParams | None = None) -> TrackFit:
    """Fit one track: centre, velocity, axis, angular velocity and candidate events.

    Parameters
    ----------
    frames : (N,) int ndarray
        Frames of the track's rows (unique).
    p1, p2 : (N, 3) float ndarray
        Endpoints, m (non-finite rows are missing frames).
    fps : float
        Frame rate, Hz.
    params : FitParams, optional

    Returns
    -------
    TrackFit

    Raises
    ------
    FitError
        Repeated frames or shapes that do not match.
    """
    prm = params or FitParams()
    frames = np.asarray(frames, dtype=np.int64)
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    if p1.shape != (len(frames), 3) or p2.shape != (len(frames), 3):
        raise FitError(f"fit: p1 and p2 must have shape ({len(frames)}, 3), got {p1.shape} and {p2.shape}")
    order = np.argsort(frames, kind="stable")
    frames, p1, p2 = frames[order], p1[order], p2[order]
    if len(frames) and np.any(np.diff(frames) == 0):
        f = int(frames[np.flatnonzero(np.diff(frames) == 0)[0]])
        raise FitError(f"fit: a track has two rows in frame {f}")
    good = _measured(p1, p2)
    if not good.any():
        return _unmeasured(frames)
    if prm.length_tolerance > 0:
        off = _length_outliers(p1, p2, good, prm.length_tolerance)
        if off.any():
            good = good & ~off
            p1, p2 = p1.copy(), p2.copy()
            p1[off] = p2[off] = np.nan
            if not good.any():
                return _unmeasured(frames)
    starts = np.zeros(0, np.int64)
    if prm.jump_ratio > 0:
        spike, starts = _jumps(frames, (p1 + p2) / 2, good, prm.jump_ratio)
        spike |= _jumps(frames, _axis_products(p1, p2, good & ~spike), good & ~spike, prm.jump_ratio)[0]
        if spike.any():
            good = good & ~spike
            p1, p2 = p1.copy(), p2.copy()
            p1[spike] = p2[spike] = np.nan
    rows = np.flatnonzero(good)
    if len(rows) < prm.min_frames:
        # too few rods for a fit: a line, across gaps of at most _SHORT_GAP frames only (the few rows of fragments
        # linked across a longer gap, mostly ghosts of wrong stereo pairs, made fast straight paths: on the full
        # simulated drops 0.3 % of /fit's rows after 3 s with half its kinetic energy; the analysis leaves most
        # of them out as tracks seen for 0.1 s or less)
        starts = np.union1d(starts, rows[1:][np.diff(frames[rows]) > _SHORT_GAP + 1])
    pieces = _pieces(frames, good, prm.max_gap, starts)
    if len(pieces) > 1:
        # a piece with too few frames for a fit (between two long gaps, or at a track's end) gives no
        # velocity: left out
        kept = [(a, b) for a, b in pieces if good[a:b].sum() >= prm.min_frames]
        pieces = kept or [max(pieces, key=lambda r: int(good[r[0]:r[1]].sum()))]
    fits = [f for a, b in pieces for f in _fit_clean(frames[a:b], p1[a:b], p2[a:b], good[a:b], fps, prm)]
    if not fits:
        return _unmeasured(frames)
    return fits[0] if len(fits) == 1 else _joined(fits)


def _measured(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Rows with a rod: both endpoints finite and apart (the others are missing frames)."""
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1) & (
            np.linalg.norm(p2 - p1, axis=1) > 0)


def _unit_axes(p1: np.ndarray, p2: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Unit axes (p2 − p1)/|p2 − p1| on the `good` rows, NaN elsewhere."""
    u = np.full(p1.shape, np.nan)
    d = p2[good] - p1[good]
    u[good] = d / np.linalg.norm(d, axis=1)[:, None]
    return u


def _continuous_axes(p1: np.ndarray, p2: np.ndarray, good: np.ndarray) -> np.ndarray:
    """`_unit_axes` with the sign kept continuous along the `good` rows (u · u_prev > 0)."""
    u = _unit_axes(p1, p2, good)
    prev = None
    for t in np.flatnonzero(good):
        if prev is not None and np.dot(u[t], prev) < 0:
            u[t] = -u[t]
        prev = u[t]
    return u


def _axis_products(p1: np.ndarray, p2: np.ndarray, good: np.ndarray) -> np.ndarray:
    """The axes as their outer products u uᵀ, flattened: (n, 9), NaN off the `good` rows. They do not depend
    on the sign of u, and ‖u uᵀ − v vᵀ‖ = √2 sin θ for axes θ apart, so that an axis off by nearly 90° for a
    few frames comes back to where it was (the sign-continuous axes would come back reversed).
    """
    u = _unit_axes(p1, p2, good)
    return (u[:, :, None] * u[:, None, :]).reshape(len(u), 9)


def _mad(x: np.ndarray) -> np.ndarray | float:
    """Robust standard deviation along the first axis: 1.4826 × the median absolute deviation (σ for
    Gaussian values).
    """
    return 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)


def _length_outliers(p1: np.ndarray, p2: np.ndarray, good: np.ndarray, tol: float) -> np.ndarray:
    """Rows whose rod length |p2 − p1| is off the track's median by more than `tol` of it and
    `_LENGTH_SPREADS` robust standard deviations of the lengths (`FitParams.length_tolerance`); none for
    tracks of fewer than `_LENGTH_MIN_ROWS` measured rows or with `tol` 0.
    """
    off = np.zeros(len(good), bool)
    if tol <= 0 or good.sum() < _LENGTH_MIN_ROWS:
        return off
    L = np.linalg.norm(p2[good] - p1[good], axis=1)
    med = float(np.median(L))
    off[good] = np.abs(L - med) > max(tol * med, _LENGTH_SPREADS * float(_mad(L)))
    return off


def _jumps(frames: np.ndarray, c: np.ndarray, good: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Jumps in a track's measured centres (`FitParams.jump_ratio`): the rows of spikes (to leave out) and
    the rows after the other jumps (where a piece must start). `c` : (n, k), the centres or the axes'
    products (`_axis_products`).
    """
    rows = np.flatnonzero(good)
    spike = np.zeros(len(frames), bool)
    none = np.zeros(0, np.int64)
    w = _JUMP_WINDOW
    if len(rows) < 2 * w + 2:
        return spike, none
    f, x = frames[rows], c[rows]
    dt = np.diff(f)
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)
    speed = np.r_[np.full(w, np.nan), step / dt, np.full(w, np.nan)]
    around = np.lib.stride_tricks.sliding_window_view(speed, 2 * w + 1)
    ref = np.nanmedian(np.delete(around, w, axis=1), axis=1)
    grid = np.zeros((int(f[-1] - f[0]) + 1, x.shape[1]))
    grid[f - f[0]] = x
    on = np.zeros(len(grid), bool)
    on[f - f[0]] = True
    sigma = noise_level(grid, mask=on, order=2)
    loud = step > _JUMP_NOISE * math.sqrt(2 * np.sum(sigma ** 2))
    # a jump grows with the frames it spans (the rod moves on); the sides of a spike do not (the error does not
    # grow with the frames missing beside it), so a step across missing frames is a side against the rod's
    # step of one frame. For the frames missing beyond the first the rod moves on at most at its chord speed
    # over the _JUMP_WINDOW rows on either side (the faster side: a collision may speed it up), which the
    # noise does not inflate: a slow rod's median step of one frame is mostly noise, and times the frames of a
    # long gap it would excuse a link to another rod far away
    chord = np.full((2, len(step)), np.nan)
    at = np.arange(len(step))
    for side, (u, v) in enumerate(((np.maximum(at - w, 0), at), (at + 1, np.minimum(at + 1 + w, len(f) - 1)))):
        on_side = v - u >= 2
        chord[side, on_side] = (np.linalg.norm(x[v[on_side]] - x[u[on_side]], axis=1)
                                / (f[v[on_side]] - f[u[on_side]]))
    onward = np.fmin(ref, np.fmax(chord[0], chord[1]))  # ref where neither side has a chord
    jump = (step > ratio * (ref + onward * (dt - 1))) & loud
    big = np.flatnonzero((step > ratio * ref) & loud)
    starts = []
    i = 0
    while i < len(big):
        a = big[i]
        # back within half the jump, and the rod's steps over the frames missing in between
        back = next((k for k in range(i + 1, len(big)) if f[big[k]] - f[a + 1] < _SPIKE_FRAMES
                     and np.linalg.norm(x[big[k] + 1] - x[a]) < 0.5 * step[a] + max(ref[a], ref[big[k]]) * (
                         f[big[k] + 1] - f[a] - (big[k] + 1 - a))), None)
        if back is None:
            if jump[a]:
                starts.append(rows[a + 1])
            i += 1
        else:
            spike[rows[a + 1: big[back] + 1]] = True
            i = back + 1
    return spike, np.asarray(starts, np.int64)


def _fit_clean(frames: np.ndarray, p1: np.ndarray, p2: np.ndarray, good: np.ndarray, fps: float,
               prm: FitParams, rounds: int = _EXCURSION_ROUNDS) -> list[TrackFit]:
    """`_fit_piece` on one piece, fitted again without its excursions (`FitParams.excursion_ratio`): their
    frames left out, or the piece split there; the fits of what is left, in frame order (none when no part
    keeps `min_frames` measured rods).
    """
    fit = _fit_piece(frames, p1, p2, fps, prm)
    if rounds == 0 or prm.excursion_ratio == 0 or len(fit.kink_frames) < 2:
        return [fit]
    spike, drop = _excursions(fit, fps, prm, float(np.nanmedian(np.linalg.norm(p2 - p1, axis=1))))
    rel = frames - int(fit.frames[0])
    spike, drop = spike[rel] & good, drop[rel]
    if not (spike.any() or drop.any()):
        return [fit]
    good = good & ~spike & ~drop
    p1, p2 = p1.copy(), p2.copy()
    p1[spike] = p2[spike] = np.nan
    out = []
    # the parts between dropped frames, each from its first measured rod to its last and split where the
    # frames left out make a gap longer than max_gap
    edge = np.diff(np.r_[1, drop.astype(np.int8), 1])
    for a0, b0 in zip(np.flatnonzero(edge == -1), np.flatnonzero(edge == 1), strict=True):
        if not good[a0:b0].any():
            continue
        for a, b in _pieces(frames[a0:b0], good[a0:b0], prm.max_gap):
            a, b = a0 + a, a0 + b
            if good[a:b].sum() >= prm.min_frames:
                out += _fit_clean(frames[a:b], p1[a:b], p2[a:b], good[a:b], fps, prm, rounds - 1)
    return out


def _excursions(fit: TrackFit, fps: float, prm: FitParams, length: float) -> tuple[np.ndarray, np.ndarray]:
    """The frames of a piece's excursions (`FitParams.excursion_ratio`; `length`: the rod's, m): those to
    leave out of the fit (the positions come back) and those to drop, splitting the piece (they stay shifted,
    by less than a quarter of the length); two (n,) bool arrays over `fit.frames`.
    """
    t = fit.frames.astype(np.float64)
    kf, dv = fit.kink_frames, fit.kink_dv
    # segment velocities: before the first kink, then after each
    v = np.concatenate([fit.velocity[:1], fit.velocity[:1] + np.cumsum(dv, axis=0)])
    speed = np.linalg.norm(v, axis=1)
    spike = np.zeros(len(t), bool)
    drop = np.zeros(len(t), bool)
    for p in range(len(kf) - 1):
        for q in range(p + 1, len(kf)):
            if kf[q] - kf[p] >= prm.excursion_frames:
                break
            changes = dv[p:q + 1]
            if np.linalg.norm(changes.sum(axis=0)) > _EXCURSION_CANCEL * np.linalg.norm(changes, axis=1).max():
                continue
            inside = v[p + 1:q + 1] - 0.5 * (v[p] + v[q + 1])
            if np.linalg.norm(inside, axis=1).max() <= prm.excursion_ratio * max(speed[p], speed[q + 1]):
                continue
            frames = (t > kf[p]) & (t < kf[q])
            if not frames.any():
                frames = t == np.round(0.5 * (kf[p] + kf[q]))
            shift = np.sum(inside * np.diff(kf[p:q + 1])[:, None], axis=0) / fps
            if np.linalg.norm(shift / fit.noise) <= _EXCURSION_SHIFT:
                spike |= frames
            elif np.linalg.norm(shift) < _EXCURSION_REACH * length:
                drop |= frames
    return spike, drop


def _pieces(frames: np.ndarray, good: np.ndarray, max_gap: int,
            starts: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Row ranges [a, b) of the pieces of a sorted track: from its first good row to its last (rows without a
    finite rod before and after are not measured), split at runs of more than `max_gap` missing frames (the
    rows inside such a gap belong to no piece; 0: never split) and before the good rows `starts` (jumps).
    `good` has at least one row.
    """
    rows = np.flatnonzero(good)
    cut = np.flatnonzero(np.diff(frames[rows]) - 1 > max_gap) if max_gap > 0 else np.zeros(0, np.int64)
    if starts is not None and len(starts):
        cut = np.union1d(cut, np.searchsorted(rows, starts) - 1)
        cut = cut[(cut >= 0) & (cut < len(rows) - 1)]
    starts_ = np.r_[rows[0], rows[cut + 1]]
    ends = np.r_[rows[cut] + 1, rows[-1] + 1]
    return list(zip(starts_.tolist(), ends.tolist(), strict=True))


def _unmeasured(frames: np.ndarray) -> TrackFit:
    """The fit of a track without one measured rod: NaN on every frame (``/fit`` gets no rows of it)."""
    n = int(frames[-1]) - int(frames[0]) + 1
    nan3 = np.full((n, 3), np.nan)
    empty3 = np.zeros((0, 3))
    return TrackFit(np.arange(int(frames[0]), int(frames[-1]) + 1), np.zeros(n, bool), nan3, nan3.copy(),
                    nan3.copy(), nan3.copy(), np.zeros(0), empty3, np.zeros(0), np.zeros(0), empty3,
                    np.full(3, np.nan), nan3.copy(), nan3.copy())


def _joined(fits: list[TrackFit]) -> TrackFit:
    """One TrackFit of the pieces of a track: every frame from the first piece's first to the last's last, NaN
    (and unobserved) inside the gaps, the splits halfway between the pieces; the noise of the piece with the
    most observed frames that has one.
    """
    f0, f1 = int(fits[0].frames[0]), int(fits[-1].frames[-1])
    n = f1 - f0 + 1
    obs = np.zeros(n, bool)
    arrays = {k: np.full((n, 3), np.nan) for k in ("center", "velocity", "axis", "omega", "axis_raw", "center_raw")}
    for f in fits:
        sl = slice(int(f.frames[0]) - f0, int(f.frames[-1]) - f0 + 1)
        obs[sl] = f.observed
        for k, a in arrays.items():
            a[sl] = getattr(f, k)
    noisy = [f for f in fits if np.all(np.isfinite(f.noise))]
    noise = max(noisy, key=lambda f: int(f.observed.sum())).noise if noisy else np.full(3, np.nan)
    cat = {k: np.concatenate([getattr(f, k) for f in fits]) for k in
           ("kink_frames", "kink_dv", "kink_significance", "omega_frames", "omega_jumps")}
    return TrackFit(np.arange(f0, f1 + 1), obs, arrays["center"], arrays["velocity"], arrays["axis"],
                    arrays["omega"], cat["kink_frames"], cat["kink_dv"], cat["kink_significance"],
                    cat["omega_frames"], cat["omega_jumps"], noise, arrays["axis_raw"], arrays["center_raw"],
                    np.array([(a.frames[-1] + b.frames[0]) / 2.0 for a, b in zip(fits[:-1], fits[1:], strict=True)]))


def _fit_piece(frames: np.ndarray, p1: np.ndarray, p2: np.ndarray, fps: float, prm: FitParams) -> TrackFit:
    """`fit_track` on sorted rows without a gap longer than `max_gap`."""
    f0 = int(frames[0])
    n = int(frames[-1]) - f0 + 1
    all_frames = np.arange(f0, f0 + n)
    idx = frames - f0
    c = np.full((n, 3), np.nan)
    u = np.full((n, 3), np.nan)
    good = _measured(p1, p2)
    c[idx[good]] = (p1[good] + p2[good]) / 2
    u[idx[good]] = _continuous_axes(p1, p2, good)[good]
    obs = np.all(np.isfinite(c), axis=1)

    empty3 = np.zeros((0, 3))
    if obs.sum() < prm.min_frames:
        center, velocity = _line_fit(c, obs, fps)
        axis = _fill_axis(u, obs)
        omega = np.zeros((n, 3))
        return TrackFit(all_frames, obs, center, velocity, axis, omega, np.zeros(0), empty3, np.zeros(0),
                        np.zeros(0), empty3, np.full(3, np.nan), u, c)

    # ---- centre: piecewise linear
    y = np.where(obs[:, None], c, 0.0)
    scale = np.asarray(prm.noise_scale, dtype=np.float64)
    cfit = fit_trend(y, kink_cost=prm.kink_cost, mask=obs, order=2, solver=prm.solver, eps=prm.eps,
                     min_significance=prm.min_significance, max_iter=prm.max_iter,
                     noise=noise_level(y, mask=obs, order=2) * scale)
    center = cfit.values
    velocity = cfit.derivative * fps
    kink_frames = cfit.knots + f0
    kink_dv = cfit.jumps * fps

    # ---- axis and angular velocity: differentiate, smooth, piecewise-constant fit
    axis = _fill_axis(moving_average(u, prm.window, mask=obs), obs, fallback=u)
    w_raw = angular_velocity(u, fps=fps, mask=obs)
    w_ok = np.all(np.isfinite(w_raw), axis=1)
    omega = np.zeros((n, 3))
    om_frames, om_jumps = np.zeros(0), empty3
    if w_ok.sum() >= prm.min_frames:
        sig_w = noise_level(np.where(w_ok[:, None], w_raw, 0.0), mask=w_ok, order=1) * prm.omega_noise_scale
        w_ma = moving_average(w_raw, prm.window, mask=w_ok)
        w_fit_ok = np.all(np.isfinite(w_ma), axis=1)
        wfit = fit_trend(np.where(w_fit_ok[:, None], w_ma, 0.0), kink_cost=prm.omega_kink_cost, mask=w_fit_ok,
                         order=1, solver=prm.solver, eps=prm.eps, noise=sig_w,
                         noise_floor=1e-6, max_iter=prm.max_iter)
        omega = wfit.values
        om_frames, om_jumps = wfit.knots + f0, wfit.jumps
    return TrackFit(all_frames, obs, center, velocity, axis, omega, kink_frames, kink_dv,
                    cfit.significance, om_frames, om_jumps, cfit.noise, u, c)


def _line_fit(c: np.ndarray, obs: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    n = len(c)
    t = np.arange(n, dtype=np.float64)
    if obs.sum() >= 2:
        A = np.column_stack([np.ones(int(obs.sum())), t[obs]])
        coef, *_ = np.linalg.lstsq(A, c[obs], rcond=None)
        return coef[0] + t[:, None] * coef[1], np.repeat(coef[1][None] * fps, n, axis=0)
    return np.repeat(c[obs][:1], n, axis=0), np.zeros((n, 3))


def _fill_axis(u: np.ndarray, obs: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Unit axes on every frame: normalised, gaps filled by interpolation of the neighbours."""
    u = np.array(u, dtype=np.float64)
    ok = np.all(np.isfinite(u), axis=1)
    if fallback is not None:
        fb = np.all(np.isfinite(fallback), axis=1) & ~ok
        u[fb] = fallback[fb]
        ok = ok | fb
    if not ok.any():
        return np.tile([0.0, 0.0, 1.0], (len(u), 1))
    t = np.arange(len(u))
    if not ok.all():
        u = np.column_stack([np.interp(t, t[ok], u[ok, a]) for a in range(3)])
    nrm = np.linalg.norm(u, axis=1, keepdims=True)
    return u / np.maximum(nrm, 1e-300)


def _events_of(fit: TrackFit, particle: int, rodtype: int, prm: FitParams) -> dict[str, np.ndarray]:
    """Candidate events of one track: centre kinks, plus ω jumps far from every kink (optional)."""
    frames = [fit.kink_frames]
    dvs = [fit.kink_dv]
    if prm.omega_events and len(fit.omega_frames):
        far = np.array([np.all(np.abs(fit.kink_frames - f) > prm.omega_merge) for f in fit.omega_frames])
        if far.any():
            fo = fit.omega_frames[far]
            frames.append(fo)
            # the velocity change at an ω-only event is read off the fitted centre velocity around it
            dvs.append(np.array([_dv_at(fit, f) for f in fo]))
    fr = np.concatenate(frames)
    dv = np.concatenate(dvs) if len(fr) else np.zeros((0, 3))
    sig = np.concatenate([fit.kink_significance, np.zeros(len(fr) - len(fit.kink_frames))])
    t = fr - fit.frames[0]
    center = np.column_stack([np.interp(t, np.arange(len(fit.frames)), fit.center[:, a]) for a in range(3)])
    axis = _axis_at(fit, t, prm.event_axis_noise)
    # the velocity of the segment before each event (the fitted centre is continuous at a kink)
    before = np.clip(np.ceil(t).astype(np.int64) - 1, 0, len(fit.frames) - 1)
    velocity = fit.velocity[before] if len(fr) else np.zeros((0, 3))
    return {"particle": np.full(len(fr), particle, np.int64), "frame": fr, "dv": dv, "center": center,
            "axis": axis, "rodtype": np.full(len(fr), rodtype, np.int64), "velocity": velocity,
            "significance": sig}


def axis_noise(u: np.ndarray) -> float:
    """Noise of a sequence of unit axes (NaN rows missing), rad: MAD of the second differences of consecutive
    observed triples, pooled over the components, / (0.6745 √6); NaN with fewer than 3 triples.
    """
    ok = np.all(np.isfinite(u), axis=1)
    tri = ok[:-2] & ok[1:-1] & ok[2:] if len(u) >= 3 else np.zeros(0, bool)
    if tri.sum() < 3:
        return float("nan")
    d2 = (u[2:] - 2 * u[1:-1] + u[:-2])[tri]
    return float(np.median(np.abs(d2)) / (0.6745 * math.sqrt(6.0)))


def _axis_at(fit: TrackFit, t: np.ndarray, max_noise: float = 1.0) -> np.ndarray:
    """Unit axes at sub-frame times t (frames from the track's first): the observed axes of the two frames
    around t interpolated (the nearer one where only one is observed) when the track's axis noise is at most
    `max_noise` rad, else (or where neither is observed) the smoothed axis.
    """
    n = len(fit.frames)
    grid = np.arange(n)
    smooth = np.column_stack([np.interp(t, grid, fit.axis[:, a]) for a in range(3)]) if len(t) else \
        np.zeros((0, 3))
    raw = fit.axis_raw
    if raw is None or not len(t) or not axis_noise(raw) <= max_noise:
        return smooth
    lo = np.clip(np.floor(t).astype(np.int64), 0, n - 1)
    hi = np.clip(lo + 1, 0, n - 1)
    s = np.clip(t - lo, 0.0, 1.0)[:, None]
    ok_lo = np.all(np.isfinite(raw[lo]), axis=1)
    ok_hi = np.all(np.isfinite(raw[hi]), axis=1)
    a_lo = np.where(ok_lo[:, None], raw[lo], 0.0)
    a_hi = np.where(ok_hi[:, None], raw[hi], 0.0)
    both = (ok_lo & ok_hi)[:, None]
    out = np.where(both, (1 - s) * a_lo + s * a_hi, a_lo + a_hi)
    nrm = np.linalg.norm(out, axis=1, keepdims=True)
    good = (ok_lo | ok_hi)[:, None] & (nrm > 1e-6)
    return np.where(good, out / np.maximum(nrm, 1e-300), smooth)


def _dv_at(fit: TrackFit, f: float) -> np.ndarray:
    """Velocity change over ±2 frames around f, within the fitted piece that holds f (a split track has no
    velocity inside its gaps).
    """
    n = len(fit.frames)
    i = int(np.clip(round(f - fit.frames[0]), 1, n - 1))
    fin = np.all(np.isfinite(fit.velocity), axis=1)
    a, b = max(i - 2, 0), min(i + 2, n - 1)
    while a < i and not fin[a]:
        a += 1
    while b > i and not fin[b]:
        b -= 1
    return fit.velocity[b] - fit.velocity[a]


# --------------------------------------------------------------------------------------------------------
# all tracks
# --------------------------------------------------------------------------------------------------------
def fit_batch(batch: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]], fps: float,
              prm: FitParams) -> list[tuple[int, int, TrackFit]]:
    """`fit_track` on each track of a batch (a picklable unit of work for a process pool or a cluster).

    Parameters
    ----------
    batch : list of (particle, rodtype, frames, p1, p2)
        Tracks as `tracks_of` gives them.
    fps : float
    prm : FitParams

    Returns
    -------
    list of (particle, rodtype, TrackFit)
    """
    return [(pid, rt, fit_track(fr, a, b, fps=fps, params=prm)) for pid, rt, fr, a, b in batch]


def residual_noise_scale(results: Iterable[tuple[int, int, TrackFit]], scale=1.0) -> np.ndarray:
    """The long-run scale of the centre residuals of fitted tracks, per axis, in units of each track's white
    noise level (its `TrackFit.noise` divided by the `scale` it was fitted with).

    Pooled over the tracks: s, the robust standard deviation (MAD) of the residuals y − x on observed frames,
    and ρ, their lag-1 correlation from the MADs of the sums and differences of neighbouring residuals
    (ρ = (s₊² − s₋²) / (s₊² + s₋²)); the scale is s √((1 + ρ) / (1 − ρ)), the standard deviation of the
    mean of a long stretch of AR(1) noise relative to white noise of scale s.

    Parameters
    ----------
    results : iterable of (particle, rodtype, TrackFit)
    scale : float or (3,) float
        The `FitParams.noise_scale` the tracks were fitted with.

    Returns
    -------
    (3,) float ndarray
        NaN with fewer than 50 residual pairs. White noise gives about 0.9 (the fit takes up a little of it);
        detected and reconstructed rods 1.3–1.7 at scale 1 (docs/trajectories.md).
    """
    scale = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    res, pairs = [], []
    for _, _, f in results:
        sig = f.noise / scale
        if f.center_raw is None or not np.all(np.isfinite(sig) & (sig > 0)):
            continue
        r = (f.center_raw - f.center) / sig
        ok = np.all(np.isfinite(r), axis=1)
        res.append(r[ok])
        both = ok[1:] & ok[:-1]
        pairs.append(np.stack([r[1:][both], r[:-1][both]]))
    out = np.full(3, np.nan)
    if not res:
        return out
    r = np.concatenate(res)
    a, b = np.concatenate(pairs, axis=1)
    if len(a) < 50:
        return out
    sp, sm = _mad(a + b), _mad(a - b)
    rho = np.clip((sp**2 - sm**2) / np.maximum(sp**2 + sm**2, 1e-300), -0.9, 0.95)
    return _mad(r) * np.sqrt((1 + rho) / (1 - rho))


def residual_tail_scale(results: Iterable[tuple[int, int, TrackFit]], scale=1.0, *,
                        window: int = _CORR_WINDOW, quantile: float = _TAIL_QUANTILE) -> np.ndarray:
    """How many times the white-noise level the kink tests see in the centre residuals of fitted tracks, per
    axis, read in the tails: per track with at least 40 measured frames, the kink statistic of its residuals
    y − x (`_kink_statistic`, half-window `window`) at the `quantile` of its absolute deviation from the
    median, over that quantile of a standard normal's, in units of the track's white-noise level (its
    `TrackFit.noise` over the `scale` it was fitted with); the median over the tracks.

    White noise gives about 0.9 (the fit takes up a little of it). A fit whose kinks follow errors that persist
    takes up their tails too, so the scale reads low until those kinks are gone: `calibrated_params` refits
    with it until it settles.

    Returns
    -------
    (3,) float ndarray
        NaN on an axis with fewer than 5 such tracks.
    """
    scale = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    q = NormalDist().inv_cdf(0.5 + quantile / 2)
    per_axis: list[list[float]] = [[], [], []]
    for _, _, f in results:
        sig = f.noise / scale
        if f.center_raw is None or not np.all(np.isfinite(sig) & (sig > 0)):
            continue
        r = f.center_raw - f.center
        on = np.all(np.isfinite(r), axis=1)
        if on.sum() < _CORR_MIN_ROWS or len(r) < 2 * window + 1:
            continue
        for a in range(3):
            z = _kink_statistic(np.where(on, r[:, a], 0.0), on, window)
            if len(z) >= 10:
                per_axis[a].append(float(np.quantile(np.abs(z - np.median(z)), quantile)) / q / sig[a])
    return np.array([float(np.median(v)) if len(v) >= _CORR_MIN_TRACKS else math.nan for v in per_axis])


def calibrated_params(tracks: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]], params: FitParams,
                      fps: float, fit_all) -> tuple[FitParams, dict]:
    """`params_for`, then, where it applied the length factor, the centre noise calibrated in the tails.

    The rod lengths see only the difference of the two ends' errors; an error common to both (a stereo pair off
    in depth for a few frames) moves the centre and not the length, and the centre's errors are far more
    heavy-tailed than the lengths' (on the full simulated drops the truth's centre errors give a kink
    statistic whose 95th percentile is 3.9 / 7.4 / 7.0 times the white-noise level in x / y / z, the
    lengths' 3.6). So the tracks with the most measured frames (`_TAIL_TRACKS`) are fitted and refitted, each
    axis's noise scale set to `params.noise_scale` times the larger of the length factor and
    `residual_tail_scale` of the previous fit, until no scale moves by more than `_TAIL_TOL` (at most
    `_TAIL_ROUNDS` refits; ``tail_converged`` says whether it settled). The feedback is positive (fewer false
    kinks leave heavier tails in the residuals) and settles because the errors' tails are finite. On the full
    simulated drop of seed 0 the factors settle at 3.5 / 6.0 / 6.1 after 7 refits (the rows those tracks keep
    have lighter tails than the truth's errors over every row), and the Haff times' errors fall from
    +23 / +20 % to +14 / +15 % with particle collision F1 0.46 → 0.53 (docs/trajectories.md).

    Parameters
    ----------
    tracks : list of (particle, rodtype, frames, p1, p2)
    params : FitParams
    fps : float
    fit_all : callable
        fit_all(tracks, params) → list of (particle, rodtype, TrackFit): how the stage fits tracks (a process
        pool, a cluster).

    Returns
    -------
    FitParams, dict
        As `params_for`, the ``noise_scale_used`` calibrated, with ``tail_noise_scale`` (the residuals' tail
        scale of the last fit, per axis; NaN when not calibrated), ``tail_rounds`` (fits of the calibration) and
        ``tail_converged``.
    """
    prm, info = params_for(tracks, params)
    info.update(tail_noise_scale=[math.nan] * 3, tail_rounds=0, tail_converged=False)
    if not info["noise_factor_applied"]:
        return prm, info
    factor = info["length_noise_scale"]
    base = np.broadcast_to(np.asarray(params.noise_scale, dtype=np.float64), (3,))
    used = base * factor
    counts = [int(_measured(a, b).sum()) for _, _, _, a, b in tracks]
    sub = [tracks[i] for i in sorted(np.argsort(counts, kind="stable")[::-1][:_TAIL_TRACKS])]
    tail = np.full(3, np.nan)
    rounds, converged = 0, False
    for rounds in range(1, _TAIL_ROUNDS + 1):
        tail = residual_tail_scale(fit_all(sub, replace(prm, noise_scale=tuple(float(x) for x in used))), used)
        new = base * np.fmax(factor, tail)
        converged = bool(np.max(np.abs(new / used - 1.0)) < _TAIL_TOL)
        used = new
        if converged:
            break
    prm = replace(prm, noise_scale=tuple(float(x) for x in used))
    info.update(noise_scale_used=[float(x) for x in used], tail_noise_scale=[float(x) for x in tail],
                tail_rounds=rounds, tail_converged=converged)
    return prm, info


def _kink_statistic(g: np.ndarray, on: np.ndarray, w: int) -> np.ndarray:
    """The kink statistic of a series on a frame grid (`g` on the frames `on`), in units of its white-noise
    standard deviation per unit noise: at each frame t the least-squares slope over the observed frames of
    [t, t + w) minus that over [t − w, t), divided by √(1/Sₗ + 1/Sᵣ) (Sₗ, Sᵣ: the sums of squared frame
    deviations of the two halves); halves with fewer than max(3, w/2) observed frames give nothing. Disjoint
    halves make it N(0, σ²) for white noise of standard deviation σ whatever frames are missing.
    """
    x = np.arange(len(g), dtype=np.float64)
    m = on.astype(np.float64)
    y = np.where(on, g - np.median(g[on]), 0.0)
    cums = [np.r_[0.0, np.cumsum(v)] for v in (m, m * x, m * x * x, m * y, m * x * y)]

    def half(lo):
        n, sx, sxx, sy, sxy = (c[lo + w] - c[lo] for c in cums)
        sxx_c = sxx - sx * sx / np.maximum(n, 1)
        return n, (sxy - sx * sy / np.maximum(n, 1)) / np.where(sxx_c > 0, sxx_c, np.inf), sxx_c

    t = np.arange(w, len(g) - w + 1)
    nl, bl, sl = half(t - w)
    nr, br, sr = half(t)
    ok = (nl >= max(3, w / 2)) & (nr >= max(3, w / 2)) & (sl > 0) & (sr > 0)
    return (br[ok] - bl[ok]) / np.sqrt(1 / sl[ok] + 1 / sr[ok])


def length_noise_scale(tracks: Iterable[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]], *,
                       window: int = _CORR_WINDOW, length_tolerance: float = 0.0) -> float:
    """How many times larger the noise a kink test sees is than the white-noise level of second differences,
    measured on the rod lengths |p2 − p1| of tracks (the `FitParams.correlated_noise` factor).

    A rigid rod's length does not move, so its series holds the measurement errors alone, with the same
    persistence as the centre's (an end hidden for a few frames, a stereo pair that is off for a while).
    Per track with at least 40 measured frames: the robust spread (MAD) of the kink statistic of the length
    (the least-squares slope over the next `window` frames minus that over the previous `window`, in units of
    its white-noise spread, missing frames allowed), divided by the length's white-noise level from its
    second differences (`noise_level`); the median over the tracks. The rows the fit leaves out for their
    length (`length_tolerance`, `FitParams.length_tolerance`) are left out here too: a few wrong ends in white
    noise would otherwise read as persisting errors (6 % of such rows put white noise at 1.6). A step of the
    length (a wrong link to a rod of another length) moves 2 `window` − 1 values of a track's statistic; the
    median over the tracks keeps such tracks from setting the factor.

    Parameters
    ----------
    tracks : iterable of (particle, rodtype, frames, p1, p2)
        As `tracks_of` gives them.
    window : int
        Half-window of the kink statistic, frames (the stretch over which the fit weighs a kink), ≥ 2.
    length_tolerance : float
        Leave out the rows `_length_outliers` finds at this tolerance (0: none).

    Returns
    -------
    float
        About 1 for white noise (0.90–1.09 over draws of the DEM test drops, also with frames missing), more
        for errors that persist (AR(1) errors of lag-1 correlation 0.3 / 0.6: 1.73 / 3.10, where the AR(1)
        model gives 1.63 / 2.92); the full simulated drops' reconstructed rods about 3. NaN with fewer than
        5 such tracks.

    Raises
    ------
    FitError
        `window` is not an integer ≥ 2.
    """
    if not (isinstance(window, int) and not isinstance(window, bool) and window >= 2):
        raise FitError(f"fit: window must be an integer >= 2, got {window!r}")
    ratios = []
    for _, _, frames, p1, p2 in tracks:
        good = _measured(p1, p2)
        good &= ~_length_outliers(p1, p2, good, length_tolerance)
        if good.sum() < _CORR_MIN_ROWS:
            continue
        f = frames[good]
        g = np.zeros(int(f[-1] - f[0]) + 1)
        on = np.zeros(len(g), bool)
        g[f - f[0]] = np.linalg.norm(p2[good] - p1[good], axis=1)
        on[f - f[0]] = True
        if len(g) < 2 * window + 1:
            continue
        sigma = float(noise_level(g, mask=on, order=2)[0])
        if not sigma > 0:
            continue
        z = _kink_statistic(g, on, window)
        if len(z) >= 10:
            ratios.append(_mad(z) / sigma)
    return float(np.median(ratios)) if len(ratios) >= _CORR_MIN_TRACKS else math.nan


def params_for(tracks: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]],
               params: FitParams) -> tuple[FitParams, dict]:
    """The parameters a drop's tracks are fitted with (the stage's step before `fit_batch`): `params` with
    `noise_scale` and `omega_noise_scale` multiplied by the tracks' `length_noise_scale` where
    `FitParams.correlated_noise` asks for it and the factor is 1.3 or more.

    Parameters
    ----------
    tracks : list of (particle, rodtype, frames, p1, p2)
        All tracks of the drop, as `tracks_of` gives them.
    params : FitParams
        The parameters asked for (recorded in the ``fit_*`` attrs).

    Returns
    -------
    FitParams
    dict
        ``/fit`` attrs: ``length_noise_scale`` (the measured factor, NaN when not measured),
        ``noise_factor_applied``, ``noise_scale_used`` (the three factors the centres were fitted with) and
        ``omega_noise_scale_used``.
    """
    factor = (length_noise_scale(tracks, length_tolerance=params.length_tolerance) if params.correlated_noise
              else math.nan)
    prm = params
    if factor >= _CORR_MIN_SCALE:
        ns = params.noise_scale
        prm = replace(params, noise_scale=tuple(float(x) * factor for x in ns) if isinstance(ns, tuple)
                      else float(ns) * factor, omega_noise_scale=params.omega_noise_scale * factor)
    used = np.broadcast_to(np.asarray(prm.noise_scale, dtype=np.float64), (3,))
    return prm, {"length_noise_scale": factor, "noise_factor_applied": bool(factor >= _CORR_MIN_SCALE),
                 "noise_scale_used": [float(x) for x in used], "omega_noise_scale_used": float(prm.omega_noise_scale)}


def tracks_of(rods: Table) -> list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
    """The tracks of a tracked ``/rods`` table: (particle, rodtype, frames, p1, p2) per track (rows with
    particle ≥ 0; the most frequent rod type), sorted by particle id.

    Raises
    ------
    FitError
        A column is missing, or a track has two rows in one frame.
    """
    for col in ("frame", "particle", "rodtype", "p1", "p2"):
        if col not in rods:
            raise FitError(f"fit: /rods lacks column {col}")
    sel = np.asarray(rods["particle"]) >= 0
    if not sel.any():
        return []
    r = rods.select(sel).sort("particle", "frame")
    pid = np.asarray(r["particle"], dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]])
    ends = np.r_[starts[1:], len(pid)]
    out = []
    for a, b in zip(starts, ends, strict=True):
        fr = np.asarray(r["frame"][a:b], dtype=np.int64)
        if np.any(np.diff(fr) == 0):
            f = int(fr[np.flatnonzero(np.diff(fr) == 0)[0]])
            raise FitError(f"fit: /rods has two rows of particle {int(pid[a])} in frame {f}")
        rt = np.asarray(r["rodtype"][a:b], dtype=np.int64)
        vals, counts = np.unique(rt, return_counts=True)
        out.append((int(pid[a]), int(vals[np.argmax(counts)]), fr, np.asarray(r["p1"][a:b], np.float64),
                    np.asarray(r["p2"][a:b], np.float64)))
    return out


def fit_rods(rods: Table, experiment: Experiment, *, params: FitParams | None = None,
             collision_params: CollisionParams | None = None, workers: int = 1,
             quiet: bool = True) -> tuple[Table, Table]:
    """Fit every track of a tracked ``/rods`` table.

    Parameters
    ----------
    rods : Table
        frame, particle (track id; rows with -1 are ignored), rodtype, p1, p2 (m).
    experiment : Experiment
        fps, cooling start, box, excitation, rod types.
    params : FitParams, optional
    collision_params : CollisionParams, optional
    workers : int
        Processes for the tracks (1: in this process).
    quiet : bool
        No progress bar.

    Returns
    -------
    fit : Table
        ``/fit`` rows for every frame of every track from its first measured rod to its last, except on the
        frames its fit has no piece for (`TrackFit.center`), sorted by particle, frame; attrs
        ``residual_noise_scale`` and those of `calibrated_params` (the noise factor from the rod lengths, the
        centre's calibrated in the residuals' tails).
    collisions : Table
        ``/collisions``.
    """
    prm = params or FitParams()
    if not (isinstance(workers, int) and workers >= 1):
        raise FitError(f"fit: workers must be an integer >= 1, got {workers!r}")
    tracks = tracks_of(rods)
    fps = float(experiment.fps)
    prm, info = calibrated_params(tracks, prm, fps, lambda t, p: _fit_tracks(t, fps, p, workers, True))
    results = _fit_tracks(tracks, fps, prm, workers, quiet)
    fit, coll = assemble(results, experiment, params=prm, collision_params=collision_params)
    fit.attrs.update(info)
    return fit, coll


def track_batches(tracks: list, workers: int) -> list[list]:
    """The tracks dealt round robin into 4 × `workers` batches for `fit_batch` (fewer when there are fewer
    tracks): the stage's batches, in processes or on a cluster.
    """
    nb = max(1, min(len(tracks), 4 * workers))
    return [tracks[i::nb] for i in range(nb)]


def _fit_tracks(tracks: list, fps: float, prm: FitParams, workers: int, quiet: bool) -> list:
    """`fit_batch` over the tracks in batches, in `workers` processes; the results in track order."""
    results: list[tuple[int, int, TrackFit]] = []
    if not tracks:
        return results
    batches = track_batches(tracks, workers)
    if workers == 1:
        for b in progress(batches, desc="fit", unit="batch", quiet=quiet):
            results += fit_batch(b, fps, prm)
    else:
        _warm_up(prm)
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(fit_batch, b, fps, prm) for b in batches]
            for f in progress(futs, desc="fit", unit="batch", quiet=quiet):
                results += f.result()
    results.sort(key=lambda r: r[0])
    return results


def track_data(results: Iterable[tuple[int, int, TrackFit]]) -> dict[int, TrackData]:
    """The tracks as `tracker.collisions.classify_events` reads them for its partner completion (tracks with a
    noise estimate and measured centres only).

    Parameters
    ----------
    results : iterable of (particle, rodtype, TrackFit)

    Returns
    -------
    dict
        Track id → `tracker.collisions.TrackData`.
    """
    return {int(p): TrackData(f.frames, f.center, f.axis, f.center_raw, f.noise,
                              np.sort(np.r_[f.kink_frames, () if f.splits is None else f.splits]), int(rt))
            for p, rt, f in results if f.center_raw is not None and np.all(np.isfinite(f.noise))}


def _warm_up(prm: FitParams) -> None:
    """Compile (or load) the kernels in this process before forking workers."""
    if prm.solver == "fast":
        y = np.cumsum(np.ones((12, 3)), axis=0)
        fit_trend(y, kink_cost=prm.kink_cost, order=2)
        fit_trend(y, kink_cost=prm.kink_cost, order=1)


def _concat_fit(results: Iterable[tuple[int, int, TrackFit]]) -> dict[str, np.ndarray]:
    results = list(results)
    if not results:
        return Table.empty("fit").columns
    cols = {
        "frame": np.concatenate([f.frames for _, _, f in results]).astype(np.int32),
        "particle": np.concatenate([np.full(len(f.frames), p) for p, _, f in results]).astype(np.int32),
        "center": np.concatenate([f.center for _, _, f in results]),
        "velocity": np.concatenate([f.velocity for _, _, f in results]),
        "axis": np.concatenate([f.axis for _, _, f in results]),
        "omega": np.concatenate([f.omega for _, _, f in results]),
    }
    # no rows on the frames no fitted piece covers (`TrackFit.center`: long gaps, fragments, shifted excursions)
    keep = np.all(np.isfinite(cols["center"]), axis=1)
    return cols if keep.all() else {k: v[keep] for k, v in cols.items()}


def assemble(results: Iterable[tuple[int, int, TrackFit]], experiment: Experiment, *,
             params: FitParams | None = None, collision_params: CollisionParams | None = None) -> tuple[Table, Table]:
    """The ``/fit`` and ``/collisions`` tables of fitted tracks (the last step of `fit_rods`).

    Parameters
    ----------
    results : iterable of (particle, rodtype, TrackFit)
        In track order (sorted by particle id), e.g. from `fit_batch` on the batches of `track_batches`.
    experiment : Experiment
    params : FitParams, optional
        The parameters the tracks were fitted with (which events a track gives).
    collision_params : CollisionParams, optional

    Returns
    -------
    fit, collisions : Table
    """
    prm = params or FitParams()
    results = list(results)
    coll = classify_events(_concat_events(results, prm), experiment, params=collision_params,
                           tracks=track_data(results))
    fit = Table(_concat_fit(results))
    fit.attrs["residual_noise_scale"] = [float(x) for x in residual_noise_scale(results, prm.noise_scale)]
    return fit, coll


def _concat_events(results, prm: FitParams) -> Table:
    parts = [_events_of(f, p, rt, prm) for p, rt, f in results]
    if not parts:
        return Table({"particle": np.zeros(0, np.int64), "frame": np.zeros(0), "dv": np.zeros((0, 3)),
                      "center": np.zeros((0, 3)), "axis": np.zeros((0, 3)), "rodtype": np.zeros(0, np.int64),
                      "velocity": np.zeros((0, 3)), "significance": np.zeros(0)})
    return Table({k: np.concatenate([q[k] for q in parts]) for k in parts[0]})


def fit_file(path: str | os.PathLike, *, params: FitParams | None = None,
             collision_params: CollisionParams | None = None, workers: int = 1, quiet: bool = True,
             force: bool = False) -> dict:
    """Read tracked ``/rods`` from an experiment file, write ``/fit`` and ``/collisions`` atomically.

    Parameters
    ----------
    path : path-like
        Experiment file with a tracked ``/rods`` (particle ≥ 0 on the rows that belong to tracks).
    params, collision_params : optional
    workers : int
    quiet : bool
    force : bool
        Replace /fit or /collisions even when they carry hand corrections.

    Returns
    -------
    dict
        Summary: tracks, rows, collisions per kind, the residual noise scale per axis
        (`residual_noise_scale`), the noise factor measured on the rod lengths (`length_noise_scale`), the
        noise scale the tracks were fitted with (`noise_scale_used`) and whether the factor was applied
        (`noise_factor_applied`).

    Raises
    ------
    StoreError
        Not an experiment file, or no ``/rods``.
    FitError
        ``/rods`` holds no tracked rows, or a track repeats a frame.
    """
    prm = params or FitParams()
    cprm = collision_params or CollisionParams()
    exp, rods = read_tracked(path)
    fit, coll = fit_rods(rods, exp, params=prm, collision_params=cprm, workers=workers, quiet=quiet)
    return write_fit(path, fit, coll, prm, cprm, force=force)


def read_tracked(path: str | os.PathLike) -> tuple[Experiment, Table]:
    """The experiment and the tracked ``/rods`` columns the fit reads (the first step of `fit_file` and of the
    pipeline's cluster fit).

    Raises
    ------
    StoreError
        Not an experiment file, or no ``/rods``.
    FitError
        ``/rods`` holds no tracked rows.
    """
    exp = store.read_experiment(path)
    rods = store.read_table(path, "rods", columns=["frame", "particle", "rodtype", "p1", "p2"])
    if not np.any(np.asarray(rods["particle"]) >= 0):
        raise FitError(f"{path}: /rods has no tracked rows (particle >= 0); run `rodtrack track` first")
    return exp, rods


def write_fit(path: str | os.PathLike, fit: Table, coll: Table, params: FitParams, collision_params: CollisionParams,
              *, force: bool = False) -> dict:
    """Write the ``/fit`` and ``/collisions`` of a drop in one atomic write, with the parameters asked for in
    their attrs (``stage``, ``fit_*``, ``collision_*``; `fit_rods` or `assemble` + `params_for` put the rest),
    and return the summary of `fit_file` (the last step of `fit_file` and of the pipeline's cluster fit).
    """
    attrs = {"stage": "fit", **{f"fit_{k}": v for k, v in asdict(params).items()},
             **{f"collision_{k}": v for k, v in asdict(collision_params).items()}}
    fit.attrs.update(attrs)
    coll.attrs.update(attrs)
    store.write_tables(path, {"fit": fit, "collisions": coll}, force=force)
    kinds = np.asarray(coll["kind"])
    return {"tracks": int(len(np.unique(fit["particle"]))) if len(fit) else 0, "rows": len(fit),
            "collisions": len(coll), "wall": int(np.sum(kinds == 1)), "particle": int(np.sum(kinds == 0)),
            "residual_noise_scale": list(fit.attrs["residual_noise_scale"]),
            "length_noise_scale": fit.attrs["length_noise_scale"], "noise_scale_used": fit.attrs["noise_scale_used"],
            "noise_factor_applied": bool(fit.attrs["noise_factor_applied"])}
