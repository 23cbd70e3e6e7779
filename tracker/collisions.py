"""Collision events from the kinks of fitted trajectories: wall or particle, and the partner.

Input is one row per candidate event (a kink of a rod's centre trajectory, or a jump of its angular
velocity), with the rod's fitted centre and axis at the event time and its change of velocity. Rules
(PHYSICS.md "Trajectory fitting and collisions"):

- **particle pairs**: two events of different rods within `time_tol` frames whose rods are at contact
  distance (closest distance of the two axis segments ≤ (d_a + d_b)/2 + `contact_tol`) and whose momentum
  changes roughly cancel (‖m_a Δv_a + m_b Δv_b‖ ≤ `momentum_tol` · max ‖m Δv‖) are a collision of the two,
  each the other's partner; pairs are taken best first (smallest momentum residual);
- **second partner**: an event left unpaired whose candidate pairs are all with events already paired to a
  third rod is paired with the best of them too, and that event stands for two collisions (two rows): two
  contacts less than `time_tol` frames apart give one kink at 100 fps;
- **wall**: otherwise an event is a wall collision when an end cap of the rod is within `wall_tol` of a
  wall at that time and the velocity change points away from that wall (within 60° of its normal: a wall
  impulse lies in the friction cone around the normal). The x walls move during the excitation,
  ``x = ∓Lx/2 + A sin(2π f t + φ)`` for simulation time t = frame / fps < excitation duration;
- **partner completion**: an event still without a partner, pushed away from a rod at contact whose event within
  `time_tol` a wall or a third rod took, is a collision with that rod too (its kink gets a particle row); with
  the tracks (`TrackData`), an event still alone tests each rod at contact without an event for the kink that
  momentum conservation predicts, −m Δv / m_rod (`probe_kink`), and pairs with the best one that shows it;
- **wall probe**: with the tracks, a rod at contact with a wall event's rod and without an event of its own is
  tested for a kink of free direction at that time pointing away from the wall rod (χ² gain ≥ `wall_probe_gain`);
  if one shows it, both get a particle row (the wall rod's kink stands for both hits);
- **pair scan**: with the tracks, two rods at contact where neither has an event or a row are tested for one
  impulse pushing them apart along the contact normal, on both rods' measured centres at once (`pair_impulse`,
  z ≥ `pair_scan_z`; each rod's fit window ends at its knots and its event and row times): a collision neither
  rod's fit could afford to find; both get a particle row;
- **particle, partner unknown** (-99): every other event (most partners are untracked black rods);
- **edges and corners**: a wall event whose rod touches a wall of another axis too, with the velocity change
  pointing away from it (within `second_wall_angle`), is a collision with both walls;
- **double wall hits**: wall events of one rod with the same wall closer than `merge_frames` count once.

Times in the output follow DESIGN.md: ``frame`` is the sub-frame event time in camera frames, ``time`` =
(frame − cooling_start_frame) / fps in s.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from tracker.config import Experiment
from tracker.store import KIND_PARTICLE, KIND_WALL, PARTNER_UNKNOWN, Table

__all__ = [
    "CollisionParams",
    "EVENT_COLUMNS",
    "TrackData",
    "classify_events",
    "closest_points",
    "pair_impulse",
    "probe_kink",
    "segment_distance",
    "wall_positions",
]

#: Columns of the candidate-event table `classify_events` reads (N rows).
EVENT_COLUMNS = ("particle", "frame", "dv", "center", "axis", "rodtype")

#: Wall ids of DESIGN.md per (axis, side): side 0 = negative wall, 1 = positive wall.
_WALL_ID = {(0, 0): -1, (0, 1): -2, (1, 0): -3, (1, 1): -4, (2, 0): -5, (2, 1): -6}
_WALL_AXIS = {w: a for (a, _), w in _WALL_ID.items()}


@dataclass(frozen=True)
class CollisionParams:
    """Tolerances of the event classification (SI units; times in frames).

    Attributes
    ----------
    wall_tol : float
        Largest gap between an end cap and a wall for a wall collision, m.
    contact_tol : float
        Largest surface gap of two rods for a particle pair, m.
    time_tol : float
        Largest time difference of the two events of a pair, frames.
    momentum_tol : float
        Largest ‖m_a Δv_a + m_b Δv_b‖ relative to max ‖m Δv‖ of a pair.
    wall_angle : float
        Largest angle between the velocity change and the wall's inward normal, degrees.
    push_cos : float
        Two simultaneous events at contact whose momenta do not cancel are still a pair when each rod's velocity
        change points away from the other along the contact normal by at least this cosine.
    pair_wall_tol : float
        A paired (particle) event whose rod has an end cap within this gap of a wall, with a velocity change
        pointing away from it, is a wall collision as well (two rows), m; 0 turns this off.
    merge_frames : float
        Wall events of one rod with the same wall closer than this are one (double) collision.
    time_window : float
        A moving wall counts at its innermost position (closest to the rod) within ± this many frames.
    second_partner : bool
        An event left unpaired whose only candidate pairs are with events already paired to a third rod is
        paired with the best of them as well (that event then stands for two particle collisions, two rows):
        two contacts within `time_tol` frames give one kink.
    complete_partners : bool
        Partner completion from the events: an event left without a partner whose rod is pushed away (by
        `push_cos`) from a rod at contact whose event within `time_tol` a wall or a third rod took is a
        collision with that rod as well (its kink gets a particle row).
    complete_significance : float
        Smallest kink significance (standard errors, the events' optional ``significance`` column) of the lone
        event for that completion.
    probe_z : float
        Partner completion from the tracks (`classify_events(..., tracks=)`): the smallest z of `probe_kink` for
        the kink a lone event predicts on a rod at contact without an event; 0 turns it off.
    probe_ratio : float
        The probed kink's amplitude must lie within [1/probe_ratio, probe_ratio] of the prediction.
    complete_contact_tol : float
        Largest surface gap, m, at which the completion (from the events and from the tracks) looks for the rod a
        lone event is pushed away from (the pairs use `contact_tol`); an event completed beyond `contact_tol`
        gets no wall row of its own from `pair_wall_tol`.
    wall_probe_gain : float
        Wall probe (needs the tracks): a rod at contact (`contact_tol`) with a wall event's rod, without an event
        of its own within `time_tol`, whose measured centre shows a kink of any direction pointing away from the
        wall rod (`push_cos`) with a χ² gain ≥ this (noise units, 3 degrees of freedom, time within ±1 frame) was
        hit by it: both get a particle row. 0 turns it off.
    second_wall_angle, second_wall_tol : float
        Edges and corners: a wall event whose rod has an end cap within `second_wall_tol` (m) of a wall of
        another axis, with the velocity change within `second_wall_angle` (degrees) of its inward normal, is a
        collision with that wall too (a second wall row); an angle of 0 turns it off.
    pair_scan_z : float
        Joint pair-impulse scan (needs the tracks): two tracks at contact (fitted centres and axes, surface gap
        ≤ `complete_contact_tol` on a frame, ≤ `contact_tol` at the kink time) where neither has an event or a row
        within `time_tol` of the kink time are tested for one impulse that pushes them apart along the contact
        normal (the velocity changes s n / m_a and −s n / m_b, one amplitude s > 0, both rods' measured centres
        between their knots and event times next to the kink, at most ±10 frames, a line per axis and rod;
        `pair_impulse`): z = s / σ_s ≥ this makes a particle collision of the two (a row each). 0 turns it off.
    pair_scan_local_z : float
        The same test on ±6 frames must reach this z as well (a kink, not a slow curvature of a lasting contact
        over the long window). There is no off value: 0 still rejects a negative local z.
    pair_scan_split : float
        Largest χ² (1 degree of freedom) of the two rods' amplitudes fitted separately against the shared one:
        both rods must show the impulse, not one rod's kink alone.
    wall_pair_cos : float
        Wall pairs: two wall events of rods within `complete_contact_tol` (surface gap at their common time)
        whose relative velocity change points along the contact normal, pushing them apart, by at least this
        cosine are also a collision of the two (a particle row on each kink, beside its wall row); pairs best
        first, each event once. A value above 1 turns it off.
    date_by_partner : bool
        A particle row on a kink that stands for more collisions than this one (a wall hit, another rod) is
        put at the time of its partner's kink, when that one stands for this collision alone: the second
        partner's, the completion's and the wall probe's rows, and a pair's row whose kink also gets a wall row
        (`pair_wall_tol`) while the mate's does not. One kink of two contacts lies between them; the partner's
        dates the collision. Off: every row at its own kink's time.
    """

    wall_tol: float = 2.5e-3
    contact_tol: float = 2.0e-3
    time_tol: float = 2.5
    momentum_tol: float = 0.5
    wall_angle: float = 60.0
    push_cos: float = 0.3
    pair_wall_tol: float = 1.0e-3
    merge_frames: float = 2.0
    time_window: float = 1.0
    second_partner: bool = True
    complete_partners: bool = True
    probe_z: float = 1.5
    complete_significance: float = 4.0
    probe_ratio: float = 4.0
    complete_contact_tol: float = 2.5e-3
    wall_probe_gain: float = 9.0
    second_wall_angle: float = 65.0
    second_wall_tol: float = 1.5e-3
    pair_scan_z: float = 3.5
    pair_scan_local_z: float = 2.0
    pair_scan_split: float = 4.0
    wall_pair_cos: float = 0.6
    date_by_partner: bool = True

    def __post_init__(self) -> None:
        for name in ("wall_tol", "pair_wall_tol", "contact_tol", "complete_contact_tol", "time_tol", "momentum_tol",
                     "merge_frames", "time_window", "complete_significance", "probe_z", "wall_probe_gain",
                     "second_wall_angle", "second_wall_tol", "pair_scan_z", "pair_scan_local_z",
                     "pair_scan_split", "wall_pair_cos"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"collisions: {name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.push_cos, int | float) and -1 <= self.push_cos <= 1):
            raise ValueError(f"collisions: push_cos must be in [-1, 1], got {self.push_cos!r}")
        if not (isinstance(self.probe_ratio, int | float) and math.isfinite(self.probe_ratio)
                and self.probe_ratio >= 1):
            raise ValueError(f"collisions: probe_ratio must be a finite number >= 1, got {self.probe_ratio!r}")
        if not (isinstance(self.wall_angle, int | float) and 0 < self.wall_angle <= 180):
            raise ValueError(f"collisions: wall_angle must be in (0, 180] degrees, got {self.wall_angle!r}")


def wall_positions(experiment: Experiment, frame: np.ndarray) -> np.ndarray:
    """Positions of the six walls at (sub-)frame times.

    Parameters
    ----------
    experiment : Experiment
        Box and excitation; simulation time is t = frame / fps.
    frame : (N,) float ndarray

    Returns
    -------
    (N, 3, 2) float ndarray
        [i, axis, side]: coordinate of the negative (side 0) and positive (side 1) wall of each axis, m.
    """
    frame = np.asarray(frame, dtype=np.float64)
    half = np.array(experiment.box.half)
    pos = np.empty((len(frame), 3, 2))
    pos[:, :, 0] = -half
    pos[:, :, 1] = half
    ex = experiment.excitation
    if ex.amplitude > 0 and ex.duration > 0:
        t = frame / experiment.fps
        on = t < ex.duration
        w = 2 * math.pi * ex.frequency
        pos[on, ex.axis, 0] += ex.amplitude * np.sin(w * t[on] + ex.phase_minus)
        pos[on, ex.axis, 1] += ex.amplitude * np.sin(w * t[on] + ex.phase_plus)
    return pos


def closest_points(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments [p1, q1] and [p2, q2] (broadcast over leading axes).

    Parameters
    ----------
    p1, q1, p2, q2 : (..., 3) float ndarray
        Segment end points, m.

    Returns
    -------
    c1, c2 : (..., 3) float ndarray
        The point of each segment closest to the other (Ericson, "Real-Time Collision Detection" 5.1.9,
        with clamping; for parallel segments one of the closest pairs).
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-30 * np.maximum(a * e, 1e-300), (b * f - c * e) / denom, 0.0)
        s = np.clip(s, 0.0, 1.0)
        t = np.where(e > 0, (b * s + f) / e, 0.0)
        # clamp t and recompute s
        s = np.where(t < 0, np.clip(np.where(a > 0, -c / a, 0.0), 0.0, 1.0), s)
        s = np.where(t > 1, np.clip(np.where(a > 0, (b - c) / a, 0.0), 0.0, 1.0), s)
        t = np.clip(t, 0.0, 1.0)
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


def segment_distance(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Closest distance between segments [p1, q1] and [p2, q2] (broadcast over leading axes).

    Parameters
    ----------
    p1, q1, p2, q2 : (..., 3) float ndarray
        Segment end points, m.

    Returns
    -------
    (...) float ndarray
        Distance, m (`closest_points`).
    """
    c1, c2 = closest_points(p1, q1, p2, q2)
    return np.linalg.norm(c1 - c2, axis=-1)


def _rod_properties(experiment: Experiment, rodtype: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Length, diameter and mass per event from its 1-based rod type (unknown types: the mean type)."""
    types = experiment.rod_types
    ell = np.array([r.length for r in types])
    dia = np.array([r.diameter for r in types])
    mass = np.array([r.mass for r in types])
    rt = np.asarray(rodtype, dtype=np.int64)
    ok = (rt >= 1) & (rt <= len(types))
    idx = np.clip(rt - 1, 0, len(types) - 1)
    return (np.where(ok, ell[idx], ell.mean()), np.where(ok, dia[idx], dia.mean()),
            np.where(ok, mass[idx], mass.mean()))


def _centres_at(cen, vel, dv, frame, idx, t, fps):
    """Centres of the rods of events idx at (sub-)frames t: their fitted segments before and after the event
    (the event's centre when no velocity is given).
    """
    if vel is None:
        return cen[idx]
    v = np.where((t < frame[idx])[:, None], vel[idx], vel[idx] + dv[idx])
    return cen[idx] + v * ((t - frame[idx]) / fps)[:, None]


def _check_events(events: Table) -> None:
    missing = [c for c in EVENT_COLUMNS if c not in events]
    if missing:
        raise ValueError(f"collisions: the event table lacks column(s) {', '.join(missing)}")
    n = len(events)
    for c in ("dv", "center", "axis"):
        if events[c].shape != (n, 3):
            raise ValueError(f"collisions: events column {c} must have shape (N, 3), got {events[c].shape}")
    for c in ("frame", "dv", "center", "axis"):
        if not np.all(np.isfinite(events[c])):
            raise ValueError(f"collisions: events column {c} must be finite")


@dataclass(frozen=True)
class TrackData:
    """One track as the partner completion of `classify_events` reads it.

    Attributes
    ----------
    frames : (n,) int ndarray
        Every frame from the track's first to its last.
    center : (n, 3) float ndarray
        Fitted centre, m (NaN inside the gaps a track's fit was split at).
    axis : (n, 3) float ndarray
        Unit axis per frame.
    observed : (n, 3) float ndarray
        Measured centre, m (NaN on missing frames).
    noise : (3,) float ndarray
        Centre noise per axis, m.
    knots : (K,) float ndarray
        Kink times of the fitted centre, and the times its fit was split at (long gaps, jumps), frames (the kink
        tests' windows end at them).
    rodtype : int
        1-based rod type.
    """

    frames: np.ndarray
    center: np.ndarray
    axis: np.ndarray
    observed: np.ndarray
    noise: np.ndarray
    knots: np.ndarray
    rodtype: int


#: The kink tests' fit window (`probe_kink`, `pair_impulse`, the pair scan): the measured centres at most this
#: many frames from the kink time, between the track's knots (and event times) next to it, ...
_KINK_WINDOW = 10.0
#: ... and at least this many of them (τ needs two frames on each side: never fewer than 5).
_KINK_MIN_FRAMES = 8
#: The pair scan's local check (`CollisionParams.pair_scan_local_z`): the same test on ± this many frames.
_LOCAL_WINDOW = 6.0


def _real(name: str, v, *, low: float = 0.0, strict: bool = True) -> float:
    """The number v as a float, finite and > low (≥ low unless strict); else an error naming the parameter."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise TypeError(f"collisions: {name} must be a real number, got {type(v).__name__}")
    f = float(v)
    if not (math.isfinite(f) and (f > low if strict else f >= low)):
        raise ValueError(f"collisions: {name} must be a finite number {'>' if strict else '>='} {low:g}, got {v!r}")
    return f


def _check_kink_test(name: str, tr, *, fps, window, min_frames) -> None:
    """The arguments every kink test shares: a TrackData with a positive noise, fps and window > 0,
    min_frames an integer ≥ 5 (τ two frames inside the window).
    """
    if not isinstance(tr, TrackData):
        raise TypeError(f"collisions: {name} must be a TrackData, got {type(tr).__name__}")
    noise = np.asarray(tr.noise, dtype=np.float64)
    if noise.shape != (3,) or not np.all(np.isfinite(noise) & (noise > 0)):
        raise ValueError(f"collisions: {name}.noise must be 3 finite numbers > 0, got {tr.noise!r}")
    _real("fps", fps)
    _real("window", window)
    if isinstance(min_frames, bool) or not isinstance(min_frames, numbers.Integral) or min_frames < 5:
        raise ValueError(f"collisions: min_frames must be an integer >= 5, got {min_frames!r}")


def _vector3(name: str, v, *, nonzero: bool) -> np.ndarray:
    """The vector v as a finite (3,) float array (and not zero); else a ValueError naming the parameter."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or (nonzero and not np.any(a != 0)):
        raise ValueError(f"collisions: {name} must be 3 finite numbers{', not all 0' if nonzero else ''}, "
                         f"got {v!r}")
    return a


def probe_kink(tr: TrackData, t0: float, dv: np.ndarray, *, fps: float, half_width: float = 1.0,
               window: float = _KINK_WINDOW, min_frames: int = _KINK_MIN_FRAMES) -> tuple[float, float, float]:
    """Test a track for a kink of a given direction near a time: the velocity change a partner predicts.

    The measured centres strictly between the track's knots next to t0 (at most `window` frames away) are
    fitted by a line per axis plus s · dv · (t − τ)₊ (one amplitude s for the predicted velocity change dv),
    in noise units, for τ on a grid of step 0.25 frame within t0 ± `half_width`; the τ of the largest z is
    kept.

    Parameters
    ----------
    tr : TrackData
    t0 : float
        Time of the partner's event, frames.
    dv : (3,) float ndarray
        Predicted velocity change of this track, m/s.
    fps : float
        Frames per second (> 0).
    half_width, window : float
        Frames (≥ 0, > 0).
    min_frames : int
        Fewest measured frames in the window (≥ 5).

    Returns
    -------
    z, s, tau : float
        s over its standard error, the amplitude (1: the predicted velocity change), and the kink time;
        (0, 0, t0) when the window holds too few frames, a knot lies at t0, or dv is zero.

    Raises
    ------
    ValueError, TypeError
        A bad argument, named.
    """
    _check_kink_test("tr", tr, fps=fps, window=window, min_frames=min_frames)
    t0 = _real("t0", t0, low=-math.inf)
    _real("half_width", half_width, strict=False)
    g = _vector3("dv", dv, nonzero=False) / fps / tr.noise
    gg = float(g @ g)
    best = (0.0, 0.0, t0)
    if gg <= 0:
        return best
    for tau, hy, hh in _hinges(tr, t0, half_width, window, min_frames):
        sa = float(g @ hy) / (gg * hh)
        z = sa * math.sqrt(gg * hh)
        if z > best[0]:
            best = (z, sa, tau)
    return best


def _window(tr: TrackData, centre: float, window: float, min_frames: int, cuts=()):
    """The measured centres a kink test at `centre` fits: (ts (m,) frames, Y (m, 3) in noise units) on the
    frames strictly between the cuts next to centre (the track's knots and `cuts`, times in frames; a cut at
    centre leaves nothing) and at most `window` frames from it; None with fewer than `min_frames`.
    """
    cut = np.concatenate([np.asarray(tr.knots, dtype=np.float64).ravel(), np.asarray(cuts, dtype=np.float64).ravel()])
    left = np.max(cut[cut <= centre], initial=-np.inf)
    right = np.min(cut[cut >= centre], initial=np.inf)
    f = tr.frames.astype(np.float64)
    sel = (np.all(np.isfinite(tr.observed), axis=1) & (f > max(left, centre - window))
           & (f < min(right, centre + window)))
    if sel.sum() < min_frames:
        return None
    return f[sel], tr.observed[sel] / tr.noise


def _hinge(ts: np.ndarray, Y: np.ndarray, tau: float):
    """The hinge (t − τ)₊ on the frames ts made orthogonal to a line (ht, in closed form), applied to Y:
    (ht · Y (3,), ‖ht‖²); None when ‖ht‖² ≤ 1e-12 (τ outside the frames). ht is orthogonal to the lines, so
    Y needs no projection.
    """
    u = ts - tau
    h = np.maximum(u, 0.0)
    n = len(u)
    su, suu, sh, suh = u.sum(), u @ u, h.sum(), u @ h
    b1 = (n * suh - su * sh) / (n * suu - su * su)
    b0 = (sh - b1 * su) / n
    ht = h - b0 - b1 * u
    hh = float(ht @ ht)
    if hh <= 1e-12:
        return None
    return ht @ Y, hh


def _hinges(tr: TrackData, t0: float, half_width: float, window: float, min_frames: int):
    """The kinks `probe_kink` and `_free_kink` try: for τ on a 0.25-frame grid within t0 ± half_width (and two
    frames inside the window), τ, ht · Y and ‖ht‖² (`_hinge`) on the window around t0 (`_window`).
    """
    w = _window(tr, t0, window, min_frames)
    if w is None:
        return
    ts, Y = w
    for tau in np.arange(max(t0 - half_width, ts[2]), min(t0 + half_width, ts[-3]) + 1e-9, 0.25):
        hz = _hinge(ts, Y, float(tau))
        if hz is not None:
            yield float(tau), hz[0], hz[1]


def _free_kink(tr: TrackData, t0: float, *, fps: float, half_width: float = 1.0, window: float = _KINK_WINDOW,
               min_frames: int = _KINK_MIN_FRAMES) -> tuple[float, np.ndarray, float]:
    """`probe_kink` without a predicted direction: the largest χ² gain (noise units, 3 degrees of freedom) of
    a kink of free 3D velocity change at τ within t0 ± half_width, that velocity change (m/s) and τ.
    """
    best = (0.0, np.zeros(3), float(t0))
    for tau, hy, hh in _hinges(tr, t0, half_width, window, min_frames):
        g = float(hy @ hy) / hh
        if g > best[0]:
            best = (g, hy / hh * tr.noise * fps, tau)
    return best


def _hinge_at(tr: TrackData, tau: float, window: float, min_frames: int, cuts=()):
    """The hinge at τ on the window around τ (`_window`, `_hinge`), with τ two frames inside it: (ht · Y (3,),
    ‖ht‖²) or None. The slow reference of `_hinge_stats`.
    """
    w = _window(tr, tau, window, min_frames, cuts)
    if w is None:
        return None
    ts, Y = w
    if not ts[2] <= tau <= ts[-3]:
        return None
    return _hinge(ts, Y, tau)


def _pair_z(nrm: np.ndarray, hy_a: np.ndarray, hh_a: np.ndarray, hy_b: np.ndarray, hh_b: np.ndarray,
            scale_a: np.ndarray, scale_b: np.ndarray):
    """The joint impulse test of `pair_impulse` from each rod's hinge sums, vectorised: nrm (m, 3) the unit
    normal from b to a, hy (m, 3) and hh (m,) per rod (`_hinge_stats`), scale (m, 3) = mass · fps · noise per
    rod. Returns z, s, z_a, z_b (m,) and ok (m,) (zeros where a rod's ‖g‖² ‖ht‖² is 0).
    """
    ga, gb = nrm / scale_a, -nrm / scale_b
    nu_a, nu_b = np.sum(ga * hy_a, axis=-1), np.sum(gb * hy_b, axis=-1)
    de_a, de_b = np.sum(ga * ga, axis=-1) * hh_a, np.sum(gb * gb, axis=-1) * hh_b
    ok = (de_a > 0) & (de_b > 0)
    de_a, de_b = np.where(ok, de_a, 1.0), np.where(ok, de_b, 1.0)
    nu, de = nu_a + nu_b, de_a + de_b
    z = np.where(ok, nu / np.sqrt(de), 0.0)
    s = np.where(ok, nu / de, 0.0)
    return z, s, np.where(ok, nu_a / np.sqrt(de_a), 0.0), np.where(ok, nu_b / np.sqrt(de_b), 0.0), ok


def pair_impulse(a: TrackData, b: TrackData, tau: float, normal: np.ndarray, mass_a: float, mass_b: float, *,
                 fps: float, window: float = _KINK_WINDOW, min_frames: int = _KINK_MIN_FRAMES,
                 cuts_a: np.ndarray = (), cuts_b: np.ndarray = ()) -> tuple[float, float, float, float]:
    """Test two tracks for one impulse between them at a given time: a collision neither fit found.

    Both rods' measured centres strictly between their knots (and `cuts_a` / `cuts_b`) next to τ, at most
    `window` frames away, are fitted, in noise units, by a line per axis and rod plus the velocity changes
    s n / m_a (rod a) and −s n / m_b (rod b) from τ on: one amplitude s (the impulse, kg m/s; s > 0 pushes the
    rods apart, n pointing from b to a).

    Parameters
    ----------
    a, b : TrackData
        The two tracks (measured centres ``observed``, ``noise``, ``knots``); n points from b to a.
    tau : float
        Kink time, frames.
    normal : (3,) float ndarray
        Contact normal from b to a (normalised here; not zero).
    mass_a, mass_b : float
        kg (> 0).
    fps : float
        Frames per second (> 0): the velocity change of an impulse is per frame s n / (m fps).
    window : float
        Frames (> 0); the pair scan uses 10 and, for its local check, 6.
    min_frames : int
        Fewest measured frames of each rod in its window (≥ 5).
    cuts_a, cuts_b : (K,) float ndarray, optional
        Further times (frames) that end rod a's / b's window like its knots: its events without a knot (a
        probe's row, an ω-only event), so that the window does not reach across another collision.

    Returns
    -------
    z, s, z_a, z_b : float
        s over its standard error, s, and the z of the same direction on each rod's data alone (the split
        χ², z_a² + z_b² − z², is 1-dof χ² distributed when both rods show the one impulse); all zeros when a
        rod has fewer than `min_frames` measured frames in its window, when τ is not two measured frames
        inside a rod's window, when a knot or cut lies at τ, or when a rod's hinge vanishes (‖ht‖² ≈ 0).

    Raises
    ------
    ValueError, TypeError
        A bad argument, named (masses, fps, window ≤ 0, min_frames < 5, a normal that is not 3 finite
        numbers or is zero, a track's noise not 3 positive numbers).
    """
    _check_kink_test("a", a, fps=fps, window=window, min_frames=min_frames)
    _check_kink_test("b", b, fps=fps, window=window, min_frames=min_frames)
    tau = _real("tau", tau, low=-math.inf)
    n = _vector3("normal", normal, nonzero=True)
    n = n / np.linalg.norm(n)
    mass_a, mass_b = _real("mass_a", mass_a), _real("mass_b", mass_b)
    hza = _hinge_at(a, tau, window, min_frames, cuts_a)
    hzb = _hinge_at(b, tau, window, min_frames, cuts_b)
    if hza is None or hzb is None:
        return 0.0, 0.0, 0.0, 0.0
    z, s, za, zb, _ = _pair_z(n, hza[0], hza[1], hzb[0], hzb[1], mass_a * fps * a.noise, mass_b * fps * b.noise)
    return float(z), float(s), float(za), float(zb)


def _hinge_stats(tr: TrackData, taus: np.ndarray, window: float, min_frames: int, cuts=()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_hinge_at` for many τ at once, from prefix sums: (ht · Y (m, 3), ‖ht‖² (m,), valid (m,))."""
    ok = np.all(np.isfinite(tr.observed), axis=1)
    t = tr.frames[ok].astype(np.float64)
    m = len(taus)
    hy, hh, valid = np.zeros((m, 3)), np.zeros(m), np.zeros(m, bool)
    if len(t) < max(min_frames, 5):
        return hy, hh, valid
    t0 = t[0]
    t = t - t0
    y = tr.observed[ok] / tr.noise
    y = y - y.mean(axis=0)
    tau = np.asarray(taus, dtype=np.float64) - t0
    kn = np.sort(np.concatenate([np.asarray(tr.knots, dtype=np.float64).ravel(),
                                 np.asarray(cuts, dtype=np.float64).ravel()])) - t0
    if len(kn):
        k = np.searchsorted(kn, tau, side="right")            # cuts ≤ τ: kn[:k]
        left = np.where(k > 0, kn[np.maximum(k - 1, 0)], -np.inf)
        k = np.searchsorted(kn, tau, side="left")             # cuts ≥ τ: kn[k:]
        right = np.where(k < len(kn), kn[np.minimum(k, len(kn) - 1)], np.inf)
    else:
        left = np.full(m, -np.inf)
        right = np.full(m, np.inf)
    lo = np.searchsorted(t, np.maximum(left, tau - window), side="right")
    hi = np.searchsorted(t, np.minimum(right, tau + window), side="left")
    n = hi - lo
    valid = n >= max(min_frames, 5)
    valid[valid] = (t[lo[valid] + 2] <= tau[valid]) & (t[hi[valid] - 3] >= tau[valid])
    if not valid.any():
        return hy, hh, valid
    z1 = np.concatenate([[0.0], np.cumsum(t)])
    z2 = np.concatenate([[0.0], np.cumsum(t * t)])
    zy = np.concatenate([np.zeros((1, 3)), np.cumsum(y, axis=0)])
    zty = np.concatenate([np.zeros((1, 3)), np.cumsum(t[:, None] * y, axis=0)])
    lo, hi, tau, nn = lo[valid], hi[valid], tau[valid], n[valid].astype(np.float64)
    mid = np.clip(np.searchsorted(t, tau, side="right"), lo, hi)      # t > τ from mid on
    su = z1[hi] - z1[lo] - nn * tau
    suu = z2[hi] - z2[lo] - 2 * tau * (z1[hi] - z1[lo]) + nn * tau * tau
    hn = (hi - mid).astype(np.float64)
    sh = z1[hi] - z1[mid] - hn * tau
    shh = z2[hi] - z2[mid] - 2 * tau * (z1[hi] - z1[mid]) + hn * tau * tau       # Σ h² = Σ u h
    det = nn * suu - su * su
    b1 = (nn * shh - su * sh) / det
    b0 = (sh - b1 * su) / nn
    sy = zy[hi] - zy[lo]
    suy = zty[hi] - zty[lo] - tau[:, None] * sy
    shy = zty[hi] - zty[mid] - tau[:, None] * (zy[hi] - zy[mid])
    hy[valid] = shy - b0[:, None] * sy - b1[:, None] * suy
    hh[valid] = shh - b0 * sh - b1 * shh
    valid[valid] = hh[valid] > 1e-12
    return hy, hh, valid


class _Grid(NamedTuple):
    """Fitted centres and axes of all tracks on one frame grid (NaN outside a track), with each track's rod."""

    ids: np.ndarray        # (T,) track ids, sorted
    f0: int                # frame of grid column 0
    C: np.ndarray          # (T, F, 3) fitted centre, m
    U: np.ndarray          # (T, F, 3) fitted axis
    hs: np.ndarray         # (T,) half length of the axis segment, m
    dia: np.ndarray        # (T,) diameter, m
    mass: np.ndarray       # (T,) kg
    noise: np.ndarray      # (T, 3) centre noise, m


def _track_grid(tracks: Mapping[int, TrackData], experiment: Experiment) -> _Grid:
    """`_Grid` of the tracks (built once per `classify_events` call)."""
    ids = np.array(sorted(tracks), dtype=np.int64)
    f0 = min(int(tracks[i].frames[0]) for i in ids)
    f1 = max(int(tracks[i].frames[-1]) for i in ids)
    C = np.full((len(ids), f1 - f0 + 2, 3), np.nan)
    U = np.full_like(C, np.nan)
    for r, i in enumerate(ids):
        tr = tracks[int(i)]
        C[r, tr.frames - f0] = tr.center
        U[r, tr.frames - f0] = tr.axis
    ell, dia, mass = _rod_properties(experiment, np.array([tracks[int(i)].rodtype for i in ids]))
    noise = np.array([tracks[int(i)].noise for i in ids], dtype=np.float64).reshape(-1, 3)
    return _Grid(ids, f0, C, U, (ell - dia) / 2, dia, mass, noise)


def _segments_at(g: _Grid, rows: np.ndarray, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres and unit axes of the grid's rows at sub-frame times t (linear between frames; rows (m,), t (m,)
    or a scalar): (c (m, 3), u (m, 3), ok (m,)); ok is False off the grid, next to a missing frame, or where
    consecutive axes (nearly) cancel.
    """
    rows = np.asarray(rows, dtype=np.int64)
    x = np.broadcast_to(np.asarray(t, dtype=np.float64) - g.f0, rows.shape)
    i0 = np.floor(x).astype(np.int64)
    ok = (i0 >= 0) & (i0 + 1 < g.C.shape[1])
    i0 = np.where(ok, i0, 0)
    al = (x - i0)[:, None]
    c = (1 - al) * g.C[rows, i0] + al * g.C[rows, i0 + 1]
    u = (1 - al) * g.U[rows, i0] + al * g.U[rows, i0 + 1]
    nu = np.linalg.norm(u, axis=1)
    ok &= np.all(np.isfinite(c), axis=1) & np.isfinite(nu) & (nu > 1e-9)
    return c, u / np.maximum(nu, 1e-300)[:, None], ok


def _contact(ca, ua, hs_a, dia_a, cb, ub, hs_b, dia_b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface gap (m,), unit normal from rod b to rod a (m, 3; 0 where the axes meet) and axis distance (m,)
    of rods a and b (centres c (m, 3), unit axes u (m, 3), half segment lengths hs and diameters (m,), m).
    """
    q1, q2 = closest_points(ca - hs_a[:, None] * ua, ca + hs_a[:, None] * ua, cb - hs_b[:, None] * ub,
                            cb + hs_b[:, None] * ub)
    d = np.linalg.norm(q1 - q2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = np.where(d[:, None] > 0, (q1 - q2) / d[:, None], 0.0)
    return d - (dia_a + dia_b) / 2, nrm, d


def _near(times: np.ndarray, t, tol: float) -> np.ndarray:
    """Whether each t lies within tol of one of the sorted `times` (bool, the shape of t)."""
    t = np.asarray(t, dtype=np.float64)
    if not len(times):
        return np.zeros(t.shape, bool)
    k = np.searchsorted(times, t)
    d = np.minimum(np.abs(t - times[np.maximum(k - 1, 0)]), np.abs(times[np.minimum(k, len(times) - 1)] - t))
    return d <= tol


def _pair_scan(prm: CollisionParams, experiment: Experiment, tracks: Mapping[int, TrackData] | None,
               busy: Mapping[int, np.ndarray], grid: _Grid | None = None) -> list[tuple[int, int, float]]:
    """The joint pair-impulse scan (`CollisionParams.pair_scan_z`): (a, b, τ) per collision found ([] when
    the scan is off or there are fewer than two tracks).

    The contacts are searched on the frame grid of the fitted centres and axes (surface gap ≤
    `complete_contact_tol`) on frames farther than `time_tol` from both rods' events and rows (`busy`: times
    per track id, frames); each run of such frames of a pair is scanned for the impulse of `pair_impulse` at τ
    on a 0.25-frame grid from half a frame before its first to half a frame after its last frame, τ farther
    than `time_tol` from both rods' busy times too (the normal from the fitted centres and axes at τ). Each
    rod's fit windows end at its knots and its busy times (a kink without a knot is not seen from both sides).
    The best τ of a run is kept when z ≥ `pair_scan_z`, the split χ² ≤ `pair_scan_split`, the gap at τ ≤
    `contact_tol` and the ±`_LOCAL_WINDOW`-frame z ≥ `pair_scan_local_z`. Candidates are taken best first, one
    per rod within `time_tol`. Vectorised over the (run, τ) grid (`_hinge_stats`).
    """
    if prm.pair_scan_z <= 0 or tracks is None or len(tracks) < 2:
        return []
    g = grid if grid is not None else _track_grid(tracks, experiment)
    ids, f0, C, U, hs, dia = g.ids, g.f0, g.C, g.U, g.hs, g.dia
    nt, nf = C.shape[:2]
    fr = np.arange(nf, dtype=np.float64) + f0
    bz = [np.sort(np.asarray(busy.get(int(i), ()), dtype=np.float64).ravel()) for i in ids]
    free = np.all(np.isfinite(C), axis=2) & np.all(np.isfinite(U), axis=2)
    for r in range(nt):
        free[r] &= ~_near(bz[r], fr, prm.time_tol)
    tol = prm.complete_contact_tol
    # contacts: pairs (ra < rb) and frames with the centres within reach, then the segments' gap
    pa, pb, pf = [], [], []
    for r in range(nt - 1):
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(C[r + 1:] - C[r][None], axis=2)                  # (nt - r - 1, nf)
            reach = (hs[r] + hs[r + 1:] + (dia[r] + dia[r + 1:]) / 2 + tol)[:, None]
            q, f = np.nonzero((d <= reach) & free[r][None] & free[r + 1:])
        pa.append(np.full(len(q), r))
        pb.append(q + r + 1)
        pf.append(f)
    pa, pb, pf = np.concatenate(pa), np.concatenate(pb), np.concatenate(pf)
    if not len(pa):
        return []
    touch = _contact(C[pa, pf], U[pa, pf], hs[pa], dia[pa], C[pb, pf], U[pb, pf], hs[pb], dia[pb])[0] <= tol
    pa, pb, pf = pa[touch], pb[touch], pf[touch]
    if not len(pa):
        return []
    o = np.lexsort((pf, pb, pa))
    pa, pb, pf = pa[o], pb[o], pf[o]
    # runs of consecutive frames of one pair, each scanned from half a frame before to half a frame after
    brk = np.flatnonzero((np.diff(pa) != 0) | (np.diff(pb) != 0) | (np.diff(pf) != 1)) + 1
    starts, stops = np.concatenate([[0], brk]), np.concatenate([brk, [len(pa)]])
    nst = 4 * (pf[stops - 1] - pf[starts]) + 5                                  # τ per run
    run = np.repeat(np.arange(len(starts)), nst)
    step = np.arange(len(run)) - np.repeat(np.cumsum(nst) - nst, nst)
    ra, rb = pa[starts][run], pb[starts][run]
    tau = fr[pf[starts]][run] - 0.5 + 0.25 * step
    # no τ within time_tol of either rod's events and rows (the padding reaches half a frame past the runs)
    keep = np.ones(len(tau), bool)
    for r in np.unique(np.concatenate([ra, rb])):
        sel = (ra == r) | (rb == r)
        keep[sel] &= ~_near(bz[r], tau[sel], prm.time_tol)
    ca, ua, oka = _segments_at(g, ra, tau)
    cb, ub, okb = _segments_at(g, rb, tau)
    keep &= oka & okb
    run, ra, rb, tau, ca, ua, cb, ub = (v[keep] for v in (run, ra, rb, tau, ca, ua, cb, ub))
    gap, nrm, dd = _contact(ca, ua, hs[ra], dia[ra], cb, ub, hs[rb], dia[rb])
    sep = dd > 1e-9
    run, ra, rb, tau, gap, nrm = run[sep], ra[sep], rb[sep], tau[sep], gap[sep], nrm[sep]
    if not len(tau):
        return []
    # the hinge sums of each rod at its τ values, its windows cut at its knots and busy times
    hyA, hhA, okA = np.zeros((len(tau), 3)), np.zeros(len(tau)), np.zeros(len(tau), bool)
    hyB, hhB, okB = np.zeros_like(hyA), np.zeros_like(hhA), np.zeros_like(okA)
    for r in np.unique(np.concatenate([ra, rb])):
        tr = tracks[int(ids[r])]
        for sel, hy_, hh_, ok_ in ((ra == r, hyA, hhA, okA), (rb == r, hyB, hhB, okB)):
            if sel.any():
                hy_[sel], hh_[sel], ok_[sel] = _hinge_stats(tr, tau[sel], _KINK_WINDOW, _KINK_MIN_FRAMES, bz[r])
    fps = experiment.fps
    z, _, za, zb, ok = _pair_z(nrm, hyA, hhA, hyB, hhB, g.mass[ra, None] * fps * g.noise[ra],
                               g.mass[rb, None] * fps * g.noise[rb])
    z = np.where(ok & okA & okB, z, -np.inf)
    # the best τ of each run
    o = np.lexsort((-z, run))
    first = o[np.concatenate([[True], np.diff(run[o]) != 0])]
    cands = []
    for q in first[z[first] >= prm.pair_scan_z]:
        a, b = int(ra[q]), int(rb[q])
        if gap[q] > prm.contact_tol or za[q] * za[q] + zb[q] * zb[q] - z[q] * z[q] > prm.pair_scan_split:
            continue
        ta, tb = tracks[int(ids[a])], tracks[int(ids[b])]
        if pair_impulse(ta, tb, float(tau[q]), nrm[q], g.mass[a], g.mass[b], fps=fps, window=_LOCAL_WINDOW,
                        cuts_a=bz[a], cuts_b=bz[b])[0] < prm.pair_scan_local_z:
            continue
        cands.append((float(z[q]), int(ids[a]), int(ids[b]), float(tau[q])))
    cands.sort(key=lambda c: -c[0])
    out: list[tuple[int, int, float]] = []
    taken: dict[int, list[float]] = {}
    for _, a_id, b_id, t_ in cands:
        if any(abs(t - t_) <= prm.time_tol for p in (a_id, b_id) for t in taken.get(p, ())):
            continue
        taken.setdefault(a_id, []).append(t_)
        taken.setdefault(b_id, []).append(t_)
        out.append((a_id, b_id, t_))
    return out


def classify_events(events: Table, experiment: Experiment, *, params: CollisionParams | None = None,
                    tracks: Mapping[int, TrackData] | None = None) -> Table:
    """Turn candidate events into collisions: kind (particle / wall) and partner.

    Parameters
    ----------
    events : Table
        One row per candidate event: particle (track id), frame (sub-frame time, camera frames), dv (N, 3)
        velocity change m/s, center (N, 3) m and axis (N, 3) unit vector of the rod at that time, rodtype
        (1-based; unknown types use the mean rod type); optional velocity (N, 3), m/s, just before the event
        (then the two rods of a candidate pair are compared at their common time).
    experiment : Experiment
        Box, excitation, rod types, fps and cooling start.
    params : CollisionParams, optional
    tracks : mapping of track id → TrackData, optional
        The tracks (the same ids as the events); with them an event left without a partner looks for a rod at
        contact without an event of its own whose measured centre shows the opposite velocity change
        (`probe_kink`; `CollisionParams.probe_z`), a rod at contact with a wall event's rod for a kink of its own
        (`wall_probe_gain`), and two rods at contact without events for one impulse between them
        (`pair_impulse`; `pair_scan_z`).

    Returns
    -------
    Table
        The ``/collisions`` table: time (s from the cooling start), frame (float), particle, kind (0 particle,
        1 wall), partner (track id, wall id < 0, or -99), sorted by particle and frame.
    """
    prm = params or CollisionParams()
    _check_events(events)
    n = len(events)
    grid = _track_grid(tracks, experiment) if tracks else None
    order = np.lexsort((events["frame"], events["particle"]))
    ev = events.select(order)
    part = np.asarray(ev["particle"], dtype=np.int64)
    frame = np.asarray(ev["frame"], dtype=np.float64)
    dv = np.asarray(ev["dv"], dtype=np.float64)
    cen = np.asarray(ev["center"], dtype=np.float64)
    ax = np.asarray(ev["axis"], dtype=np.float64)
    ax = ax / np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-300)
    ell, dia, mass = _rod_properties(experiment, ev["rodtype"])
    half_seg = (ell - dia) / 2

    kind = np.full(n, KIND_PARTICLE, np.int8)
    partner = np.full(n, PARTNER_UNKNOWN, np.int64)
    paired = np.zeros(n, bool)

    vel = np.asarray(ev["velocity"], dtype=np.float64) if "velocity" in ev else None
    signif = np.asarray(ev["significance"], dtype=np.float64) if "significance" in ev else np.full(n, np.inf)

    # ---- particle pairs: simultaneous, at contact, momentum changes that cancel (vectorised over all pairs
    # of events of different rods within time_tol frames)
    fo = np.argsort(frame, kind="stable")
    fs = frame[fo]
    stop = np.searchsorted(fs, fs + prm.time_tol, side="right")
    cnt = stop - np.arange(n) - 1
    ii = np.repeat(np.arange(n), cnt)
    jj = (np.arange(len(ii)) - np.repeat(np.cumsum(cnt) - cnt, cnt)) + ii + 1
    ei, ej = fo[ii], fo[jj]
    other = part[ei] != part[ej]
    ei, ej = ei[other], ej[other]
    # both rods at the common (mean) time: a rod at 0.3 m/s moves 3 mm per frame, and the two kink times of
    # one contact can differ by a frame or two; coarse cut on the centres first
    tm = 0.5 * (frame[ei] + frame[ej])
    ci_, cj_ = _centres_at(cen, vel, dv, frame, ei, tm, experiment.fps), _centres_at(cen, vel, dv, frame, ej, tm,
                                                                                   experiment.fps)
    wide_tol = max(prm.contact_tol, prm.complete_contact_tol)
    reach = half_seg[ei] + half_seg[ej] + (dia[ei] + dia[ej]) / 2 + wide_tol
    near = np.linalg.norm(ci_ - cj_, axis=1) <= reach
    ei, ej, ci_, cj_ = ei[near], ej[near], ci_[near], cj_[near]
    c1, c2 = closest_points(ci_ - half_seg[ei, None] * ax[ei], ci_ + half_seg[ei, None] * ax[ei],
                            cj_ - half_seg[ej, None] * ax[ej], cj_ + half_seg[ej, None] * ax[ej])
    dist = np.linalg.norm(c1 - c2, axis=1)
    # the completion below looks a little farther than the pairs (complete_contact_tol)
    near_w = dist - (dia[ei] + dia[ej]) / 2 <= wide_tol
    ei, ej, c1, c2, dist = ei[near_w], ej[near_w], c1[near_w], c2[near_w], dist[near_w]
    gap_ = dist - (dia[ei] + dia[ej]) / 2
    wei, wej, wgap = ei, ej, gap_
    with np.errstate(invalid="ignore", divide="ignore"):
        wnrm = np.where(dist[:, None] > 0, (c1 - c2) / dist[:, None], 0.0)
    touch = gap_ <= prm.contact_tol
    ei, ej, c1, c2, dist, gap_ = ei[touch], ej[touch], c1[touch], c2[touch], dist[touch], gap_[touch]
    pi, pj = mass[ei, None] * dv[ei], mass[ej, None] * dv[ej]
    big = np.maximum(np.maximum(np.linalg.norm(pi, axis=1), np.linalg.norm(pj, axis=1)), 1e-300)
    res = np.linalg.norm(pi + pj, axis=1) / big
    # a contact pushes the two rods apart along the normal of the closest points; with a third contact at the
    # same time (a wall, an untracked rod) momentum need not cancel, but the relative velocity change still
    # points (roughly) along the normal
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = np.where(dist[:, None] > 0, (c1 - c2) / dist[:, None], 0.0)
    rel = dv[ei] - dv[ej]
    apart = np.sum(rel * nrm, axis=1) >= prm.push_cos * np.linalg.norm(rel, axis=1)
    ok = (res <= prm.momentum_tol) | apart
    cand = list(zip(np.where(res <= prm.momentum_tol, res, 1.0 + res)[ok].tolist(), ei[ok].tolist(),
                    ej[ok].tolist(), strict=True))
    cand.sort()
    mate = np.full(n, -1, np.int64)
    for _, i, j in cand:
        if paired[i] or paired[j]:
            continue
        paired[i] = paired[j] = True
        partner[i], partner[j] = part[j], part[i]
        mate[i], mate[j] = j, i
    # the time of each kink's own row (`date_by_partner` moves some particle rows to their mate's kink)
    row_time = frame.copy()
    # a second partner: an event left unpaired whose candidate pair is an event already paired with a third
    # rod (two contacts within time_tol are one kink at 100 fps): both collisions, the kink gets a second row
    second_i, second_p, second_t = [], [], []
    if prm.second_partner:
        for _, i, j in cand:
            if paired[i] and paired[j]:
                continue
            if paired[i] and partner[i] != part[j]:
                a, b = i, j
            elif paired[j] and partner[j] != part[i]:
                a, b = j, i
            else:
                continue
            paired[b] = True
            partner[b] = part[a]
            second_i.append(a)
            second_p.append(part[b])
            second_t.append(frame[b] if prm.date_by_partner else frame[a])

    # ---- walls: an end cap within wall_tol of a wall, velocity change away from it. A moving wall is
    # taken at its closest approach within ±time_window frames of the event (the event time is known to
    # about a frame, and a wall vibrating at 8 g moves up to ~4 mm per frame)
    def wall_hits(idx: np.ndarray, angle: float, tol: float, exclude: np.ndarray | None = None) -> np.ndarray:
        """Wall id hit by each event in idx (0: none): an end cap within tol of a wall, Δv within angle of
        its inward normal (walls of the axis of the wall id in `exclude` left out).
        """
        out = np.zeros(len(idx), np.int64)
        if not len(idx):
            return out
        offsets = np.linspace(-prm.time_window, prm.time_window, 9) if prm.time_window > 0 else np.zeros(1)
        wall_samples = np.stack([wall_positions(experiment, frame[idx] + o) for o in offsets])  # (S, F, 3, 2)
        walls = np.stack([wall_samples[..., 0].max(axis=0), wall_samples[..., 1].min(axis=0)], axis=-1)
        caps = np.stack([cen[idx] - half_seg[idx, None] * ax[idx],
                         cen[idx] + half_seg[idx, None] * ax[idx]], axis=1)   # (F, 2, 3)
        r = dia[idx] / 2
        lo = caps.min(axis=1) - r[:, None]                                # (F, 3) lowest surface point
        hi = caps.max(axis=1) + r[:, None]
        gap = np.stack([lo - walls[:, :, 0], walls[:, :, 1] - hi], axis=2)  # (F, 3, 2)
        dvn = np.linalg.norm(dv[idx], axis=1)
        cos_min = math.cos(math.radians(angle))
        inward = np.stack([dv[idx], -dv[idx]], axis=2)                    # Δv · n_in per (axis, side)
        ok = (gap <= tol) & (inward >= cos_min * dvn[:, None, None])
        if exclude is not None:
            for f_idx, wid in enumerate(exclude):
                if wid in _WALL_AXIS:
                    ok[f_idx, _WALL_AXIS[wid], :] = False
        score = np.where(ok, gap, np.inf).reshape(len(idx), 6)
        best = np.argmin(score, axis=1)
        hit = np.isfinite(score[np.arange(len(idx)), best])
        for f_idx in np.flatnonzero(hit):
            out[f_idx] = _WALL_ID[divmod(int(best[f_idx]), 2)]
        return out

    free = np.flatnonzero(~paired)
    w = wall_hits(free, prm.wall_angle, prm.wall_tol)
    kind[free[w != 0]] = KIND_WALL
    partner[free[w != 0]] = w[w != 0]

    # ---- wall pairs: two wall events of rods at contact whose relative velocity change pushes them apart
    comp_i, comp_p, comp_t = [], [], []
    if prm.wall_pair_cos <= 1.0 and len(wei):
        rel_w = dv[wei] - dv[wej]
        push_w = np.sum(rel_w * wnrm, axis=1) / np.maximum(np.linalg.norm(rel_w, axis=1), 1e-300)
        both_wall = (kind[wei] == KIND_WALL) & (kind[wej] == KIND_WALL)
        used = np.zeros(n, bool)
        sel = np.flatnonzero(both_wall & (push_w >= prm.wall_pair_cos))
        for q in sel[np.argsort(-push_w[sel], kind="stable")]:       # the strongest push first
            i, j = int(wei[q]), int(wej[q])
            if used[i] or used[j]:
                continue
            used[i] = used[j] = True
            comp_i += [i, j]
            comp_p += [int(part[j]), int(part[i])]
            comp_t += [frame[i], frame[j]]

    # ---- completion: an event still without a partner whose rod is pushed away from a rod at contact that
    # has an event of its own within time_tol, already taken by a wall or by a third rod (one kink of that rod
    # stands for both contacts): the contact is a collision of the two, and that kink gets a particle row
    far_pair = np.zeros(n, bool)      # completed beyond contact_tol: no wall row of its own from the pair rule
    if prm.complete_partners and len(wei):
        lone = np.zeros(n, bool)
        lone[free[w == 0]] = True
        dvn_ = np.maximum(np.linalg.norm(dv, axis=1), 1e-300)
        best: dict[int, tuple[float, int]] = {}
        for b_, a_, sgn in ((wei, wej, 1.0), (wej, wei, -1.0)):
            # wnrm points from wej to wei: sgn · wnrm points from a_ to b_
            away = sgn * np.sum(dv[b_] * wnrm, axis=1) >= prm.push_cos * dvn_[b_]
            taken = (kind[a_] == KIND_WALL) | (paired[a_] & (partner[a_] != part[b_]))
            for q in np.flatnonzero(lone[b_] & away & taken & ~lone[a_] & (signif[b_] >= prm.complete_significance)):
                b, a = int(b_[q]), int(a_[q])
                if b not in best or wgap[q] < best[b][0]:
                    best[b] = (float(wgap[q]), a)
        for b, (g_, a) in sorted(best.items()):
            partner[b] = part[a]
            paired[b] = True
            far_pair[b] = g_ > prm.contact_tol
            comp_i.append(a)
            comp_p.append(part[b])
            comp_t.append(frame[b] if prm.date_by_partner else frame[a])
    ev_frames = {int(p): frame[part == p] for p in np.unique(part)}     # sorted: events by particle, frame
    probe_rows = _probe_partners(prm, experiment, tracks, grid, ev_frames, part, frame, dv, cen, ax, mass, dia,
                                 half_seg, np.flatnonzero((kind == KIND_PARTICLE) & ~paired))
    for b, a_id, tau in probe_rows:
        partner[b] = a_id
        paired[b] = True
    if prm.wall_probe_gain > 0:
        wall_rows = _probe_partners(prm, experiment, tracks, grid, ev_frames, part, frame, dv, cen, ax, mass, dia,
                                    half_seg, np.flatnonzero(kind == KIND_WALL), free=True)
        for b, a_id, tau in wall_rows:
            comp_i.append(int(b))
            comp_p.append(a_id)
            comp_t.append(tau if prm.date_by_partner else frame[b])
        probe_rows = probe_rows + wall_rows
    # ---- joint pair-impulse scan: two tracks at contact where neither has an event or a row
    busy = dict(ev_frames)
    for b, a_id, tau in probe_rows:
        busy[a_id] = np.append(busy.get(a_id, np.zeros(0)), tau)
    scan_rows = []
    for a_id, b_id, tau in _pair_scan(prm, experiment, tracks, busy, grid):
        scan_rows += [(a_id, tau, b_id), (b_id, tau, a_id)]

    # ---- a rod hit by a tracked rod while it touches a wall: the wall event too (the velocity change is the
    # sum of both impulses, so only its sign along the wall normal is asked for)
    extra = np.zeros(0, np.int64)
    extra_wall = np.zeros(0, np.int64)
    if prm.pair_wall_tol > 0:
        both = np.flatnonzero(paired & ~far_pair)
        w2 = wall_hits(both, 90.0 - 1e-9, prm.pair_wall_tol)
        extra, extra_wall = both[w2 != 0], w2[w2 != 0]
        if prm.date_by_partner:
            # a pair's kink that is a wall hit too: its particle row at the time of the mate's kink, when that
            # one stands for the pair alone
            walled_pair = np.zeros(n, bool)
            walled_pair[extra] = True
            m = mate[extra]
            ok_ = (m >= 0) & ~walled_pair[np.maximum(m, 0)]
            row_time[extra[ok_]] = frame[m[ok_]]
    if prm.second_wall_angle > 0:
        walled = np.flatnonzero(kind == KIND_WALL)
        w3 = wall_hits(walled, prm.second_wall_angle, prm.second_wall_tol, exclude=partner[walled])
        extra = np.concatenate([extra, walled[w3 != 0]])
        extra_wall = np.concatenate([extra_wall, w3[w3 != 0]])
    # the extra rows: wall rows at their kink's time, particle rows (second partners, completions, wall
    # probes, wall pairs) at the time `second_t` gives
    second_i, second_p, second_t = second_i + comp_i, second_p + comp_p, second_t + comp_t
    extra_time = np.concatenate([frame[extra], np.array(second_t, np.float64)])
    extra_kind = np.concatenate([np.full(len(extra), KIND_WALL, np.int8), np.full(len(second_i), KIND_PARTICLE,
                                                                               np.int8)])
    extra = np.concatenate([extra, np.array(second_i, np.int64)])
    extra_wall = np.concatenate([extra_wall, np.array(second_p, np.int64)])
    if len(extra) or probe_rows or scan_rows:
        pr = np.array([(a_id, tau, part[b]) for b, a_id, tau in probe_rows] + scan_rows,
                      dtype=np.float64).reshape(-1, 3)
        part = np.concatenate([part, part[extra], pr[:, 0].astype(np.int64)])
        frame = np.concatenate([row_time, extra_time, pr[:, 1]])
        kind = np.concatenate([kind, extra_kind, np.full(len(pr), KIND_PARTICLE, np.int8)])
        partner = np.concatenate([partner, extra_wall, pr[:, 2].astype(np.int64)])
        o = np.lexsort((frame, part))
        part, frame, kind, partner = part[o], frame[o], kind[o], partner[o]
    n = len(part)

    # ---- double wall hits: one collision
    keep = np.ones(n, bool)
    last: dict[tuple[int, int], float] = {}
    for e in range(n):  # sorted by particle, frame
        if kind[e] != KIND_WALL:
            continue
        key = (int(part[e]), int(partner[e]))
        if key in last and frame[e] - last[key] < prm.merge_frames:
            keep[e] = False
            continue
        last[key] = frame[e]
    cols = {
        "time": (frame[keep] - experiment.cooling_start_frame) / experiment.fps,
        "frame": frame[keep],
        "particle": part[keep].astype(np.int32),
        "kind": kind[keep],
        "partner": partner[keep].astype(np.int32),
    }
    return Table(cols)


def _probe_partners(prm, experiment, tracks, grid, ev_frames, part, frame, dv, cen, ax, mass, dia, half_seg, lone,
                    free=False):
    """Partner completion on the tracks: for each event in `lone` (particle, no partner), the rod at contact
    (at the event time, fitted centre and axis) from which the event's rod is pushed away, that has no event
    within time_tol, and whose measured centre shows a kink along −m Δv / m_rod with z ≥ probe_z and an
    amplitude within [1/probe_ratio, probe_ratio] of the prediction (`probe_kink`; the best z per event).
    With ``free``, the wall probe (`_free_kink`). `grid` is the tracks' `_Grid`, `ev_frames` the sorted event
    times per track id. Returns (event index, track id, kink time) per completed event.
    """
    if grid is None or prm.probe_z <= 0 or not len(lone):
        return []
    ids = grid.ids
    rows = np.arange(len(ids))
    noisy = np.all(np.isfinite(grid.noise) & (grid.noise > 0), axis=1)    # short tracks have no noise level
    out = []
    for b in lone:
        tb = frame[b]
        ca, ua, ok = _segments_at(grid, rows, tb)
        ok &= noisy & (ids != part[b])
        if not ok.any():
            continue
        r = np.flatnonzero(ok)
        gap, nrm, _ = _contact(ca[r], ua[r], grid.hs[r], grid.dia[r], cen[b][None], ax[b][None],
                               np.full(len(r), half_seg[b]), np.full(len(r), dia[b]))
        nab = -nrm                                                        # from the track's rod to b's
        dvb = float(np.linalg.norm(dv[b]))
        away = nab @ dv[b] >= prm.push_cos * dvb if not free else np.ones(len(r), bool)
        best = None
        for q in np.flatnonzero((gap <= (prm.contact_tol if free else prm.complete_contact_tol)) & away):
            a_id = int(ids[r[q]])
            if _near(ev_frames.get(a_id, np.zeros(0)), tb, prm.time_tol):
                continue
            tr = tracks[a_id]
            if tb < tr.frames[0] + 2 or tb > tr.frames[-1] - 2:
                continue
            if free:
                g, dva, tau = _free_kink(tr, tb, fps=experiment.fps)
                if g >= prm.wall_probe_gain and -nab[q] @ dva >= prm.push_cos * np.linalg.norm(dva) \
                        and (best is None or g > best[0]):
                    best = (g, a_id, tau)
                continue
            pred = -mass[b] * dv[b] / grid.mass[r[q]]
            z, s_, tau = probe_kink(tr, tb, pred, fps=experiment.fps)
            if z >= prm.probe_z and 1 / prm.probe_ratio <= s_ <= prm.probe_ratio and (best is None or z > best[0]):
                best = (z, a_id, tau)
        if best is not None:
            out.append((int(b), best[1], best[2]))
    return out
