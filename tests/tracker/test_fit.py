"""tracker.fit and `rodtrack fit`: one track (centre, velocity, axis, angular velocity, events), the helpers
against direct computations, the file stage (schema, attrs, workers, hand corrections, bad input)."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

from tracker import fit as fit_mod
from tracker import store
from tracker.analysis import analyze_file
from tracker.cli import main
from tracker.config import mixture
from tracker.fit import FitError, FitParams, angular_velocity, fit_file, fit_rods, fit_track, moving_average
from tracker.store import Table

FPS = 100.0
# the checks for jumps and excursions off (`FitParams.jump_ratio`, `excursion_ratio`)
RAW = {"jump_ratio": 0.0, "excursion_ratio": 0.0}


def rotating_rod(n=200, *, seed=0, noise=2e-4, kink=None, ell=0.01, w=8.0):
    """A rod moving at constant velocity (one velocity kink at frame `kink`), turning at a constant rate w
    rad/s about z (axis in the xy plane). Returns frames, p1, p2, true centre velocity per frame, true ω."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    v0, v1 = np.array([0.1, -0.05, 0.02]), np.array([-0.08, 0.04, 0.06])
    c = v0 * t[:, None]
    vel = np.repeat(v0[None], n, axis=0)
    if kink is not None:
        tk = kink / FPS
        after = t > tk
        c[after] = v0 * tk + v1 * (t[after] - tk)[:, None]
        vel[after] = v1
    ang = w * t
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
    p1 = c - ell / 2 * u + rng.normal(size=(n, 3)) * noise
    p2 = c + ell / 2 * u + rng.normal(size=(n, 3)) * noise
    return np.arange(n), p1, p2, vel, np.array([0.0, 0.0, w])


def test_angular_velocity_of_a_uniform_rotation_is_exact():
    n, w = 50, 60.0                         # 0.6 rad per frame: the chord formula would be 1.5 % low
    ang = w * np.arange(n) / FPS
    u = np.column_stack([np.cos(ang), np.zeros(n), np.sin(ang)])     # about −y
    om = angular_velocity(u, fps=FPS)
    assert np.all(np.isnan(om[[0, -1]]))
    np.testing.assert_allclose(om[1:-1], np.tile([0.0, -w, 0.0], (n - 2, 1)), atol=1e-9)
    mask = np.ones(n, bool)
    mask[10] = False
    om = angular_velocity(u, fps=FPS, mask=mask)
    assert np.all(np.isnan(om[9:12])) and np.all(np.isfinite(om[12:-1]))


def test_moving_average_matches_a_direct_loop():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 3))
    mask = rng.random(40) > 0.3
    mask[20:27] = False
    out = moving_average(x, 5, mask=mask)
    for i in range(40):
        sel = [j for j in range(i - 2, i + 3) if 0 <= j < 40 and mask[j]]
        if sel:
            np.testing.assert_allclose(out[i], x[sel].mean(axis=0))
        else:
            assert np.all(np.isnan(out[i]))


def test_fit_track_recovers_velocity_kink_and_rotation():
    frames, p1, p2, vel, w = rotating_rod(kink=83.4)
    f = fit_track(frames, p1, p2, fps=FPS)
    assert len(f.kink_frames) == 1 and abs(f.kink_frames[0] - 83.4) < 0.5
    np.testing.assert_allclose(f.kink_dv[0], [-0.18, 0.09, 0.04], atol=0.01)
    away = np.abs(frames - 83.4) > 2
    rel = np.sqrt(np.mean(np.sum((f.velocity - vel) ** 2, axis=1)[away])) / np.mean(np.linalg.norm(vel, axis=1))
    assert rel < 0.03
    np.testing.assert_allclose(f.omega[5:-5], np.tile(w, (len(frames) - 10, 1)), atol=0.3)
    assert len(f.omega_frames) == 0                        # constant ω: no jumps
    np.testing.assert_allclose(np.linalg.norm(f.axis, axis=1), 1.0)
    u_true = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1)[:, None]
    assert np.all(np.sum(f.axis * u_true, axis=1) > 0.99)
    np.testing.assert_allclose(f.noise, 2e-4 / math.sqrt(2), rtol=0.3)   # centre noise = endpoint noise / √2


def test_fit_track_with_missing_frames_and_swapped_endpoints():
    frames, p1, p2, vel, w = rotating_rod(kink=120.0, seed=3)
    rng = np.random.default_rng(3)
    keep = rng.random(len(frames)) > 0.15
    keep[50:58] = False                                    # an 8-frame gap
    keep[[0, -1]] = True
    swap = rng.random(len(frames)) > 0.5                   # endpoint order is arbitrary in the data
    a = np.where(swap[:, None], p2, p1)[keep]
    b = np.where(swap[:, None], p1, p2)[keep]
    f = fit_track(frames[keep], a, b, fps=FPS)
    assert len(f.frames) == len(frames) and f.observed.sum() == keep.sum()
    assert np.all(np.isfinite(f.center)) and np.all(np.isfinite(f.velocity))
    assert len(f.kink_frames) == 1 and abs(f.kink_frames[0] - 120.0) < 1.0
    away = np.abs(frames - 120.0) > 2
    assert np.sqrt(np.mean(np.sum((f.velocity - vel) ** 2, axis=1)[away])) < 0.03 * 0.12
    # the axis sign is continuous along the track although the data swap endpoints
    assert np.all(np.sum(f.axis[1:] * f.axis[:-1], axis=1) > 0.9)
    np.testing.assert_allclose(np.abs(f.omega[10:-10, 2]), 8.0, atol=0.5)


def test_event_axis_is_the_observed_axis_not_the_smoothed_one():
    """A rod whose rotation reverses at its velocity kink (a wall hit at one end): the 5-frame moving average
    lags the turn, the axis given to the collision classifier is the observed one at the event time."""
    n, k, w = 120, 60, 40.0
    t = np.arange(n) - k
    ang = 0.5 + np.abs(t) * w / FPS            # turning at w rad/s, reversed at frame k
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
    _, p1, p2, _, _ = rotating_rod(n, kink=k, noise=0.0, w=0.0)
    c = (p1 + p2) / 2
    rng = np.random.default_rng(3)
    p1 = c - 0.01 * u + rng.normal(size=(n, 3)) * 1e-4
    p2 = c + 0.01 * u + rng.normal(size=(n, 3)) * 1e-4
    prm = FitParams()
    fit = fit_track(np.arange(n), p1, p2, fps=FPS, params=prm)
    ev = fit_mod._events_of(fit, 0, 1, prm)
    assert len(ev["frame"]) == 1 and abs(ev["frame"][0] - k) < 0.5
    true_u = np.array([math.cos(0.5), math.sin(0.5), 0.0])
    err = math.degrees(math.acos(min(1.0, abs(float(ev["axis"][0] @ true_u)))))
    smooth = fit.axis[k]
    err_smooth = math.degrees(math.acos(min(1.0, abs(float(smooth @ true_u)))))
    print(f"event axis error {err:.2f} deg, smoothed axis {err_smooth:.2f} deg")
    assert err < 2.0 and err_smooth > 8.0
    # a missing frame at the event: the observed neighbour is used
    p1[k] = np.nan
    fit = fit_track(np.arange(n), p1, p2, fps=FPS, params=prm)
    ev = fit_mod._events_of(fit, 0, 1, prm)
    e = int(np.argmin(np.abs(ev["frame"] - k)))
    assert abs(ev["frame"][e] - k) < 0.5
    err = math.degrees(math.acos(min(1.0, abs(float(ev["axis"][e] @ true_u)))))
    assert err < math.degrees(w / FPS) + 2.0       # at most one frame's turn off


def test_axis_noise_of_noisy_unit_vectors():
    rng = np.random.default_rng(5)
    n, sig = 400, 0.02
    ang = np.linspace(0, 2.0, n)                  # a slow turn does not count as noise
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)]) + rng.normal(size=(n, 3)) * sig
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    est = fit_mod.axis_noise(u)
    # normalising removes the radial part: the tangential components carry σ, the radial one ~0
    assert 0.6 * sig < est < 1.1 * sig
    u[::7] = np.nan
    assert 0.6 * sig < fit_mod.axis_noise(u) < 1.1 * sig
    assert math.isnan(fit_mod.axis_noise(u[:4]))
    # event_axis_noise = 0: events get the smoothed axis
    fr, p1, p2, _, _ = rotating_rod(100, kink=50, w=20.0)
    prm = FitParams(event_axis_noise=0.0)
    fit = fit_track(fr, p1, p2, fps=FPS, params=prm)
    ev = fit_mod._events_of(fit, 0, 1, prm)
    t = ev["frame"] - fit.frames[0]
    sm = np.column_stack([np.interp(t, np.arange(len(fit.frames)), fit.axis[:, a]) for a in range(3)])
    np.testing.assert_allclose(ev["axis"], sm)


def test_short_tracks_get_a_line_and_no_events():
    frames, p1, p2, vel, _ = rotating_rod(n=5, noise=0.0)
    f = fit_track(frames, p1, p2, fps=FPS)
    np.testing.assert_allclose(f.velocity, vel, atol=1e-12)
    assert len(f.kink_frames) == 0 and np.all(f.omega == 0)


def test_a_short_track_is_not_bridged_across_a_gap():
    """A fragment of two rows linked across 5 missing frames to three rows 70 mm away (ghosts of wrong stereo
    pairs in the full simulated drop): fewer rods than `min_frames`, so the line is fitted over the longest run
    without a gap of more than 2 frames only, and the other rows get no velocity. Fitted whole (`min_frames`
    5), the track runs across the gap at about 1 m/s. Gaps of one frame are bridged."""
    frames, p1, p2, vel, _ = rotating_rod(n=10, noise=0.0)
    keep = np.isin(frames, [0, 1, 7, 8, 9])
    off = np.where((frames >= 7)[:, None], np.array([-0.07, 0.0, 0.0]), 0.0)
    f = fit_track(frames[keep], (p1 + off)[keep], (p2 + off)[keep], fps=FPS)
    assert f.frames[np.isfinite(f.velocity[:, 0])].tolist() == [7, 8, 9]
    np.testing.assert_allclose(f.velocity, vel[7:], atol=1e-12)
    every_other = np.arange(0, 10, 2)
    g = fit_track(frames[every_other], p1[every_other], p2[every_other], fps=FPS)
    np.testing.assert_allclose(g.velocity, vel[:9], atol=1e-12)
    whole = fit_track(frames[keep], (p1 + off)[keep], (p2 + off)[keep], fps=FPS, params=FitParams(min_frames=5))
    assert np.all(np.isfinite(whole.velocity)) and np.max(np.linalg.norm(whole.velocity, axis=1)) > 0.5


def test_a_gap_longer_than_max_gap_splits_the_fit():
    """A wrong link across a 25-frame gap (after it the track follows a rod 7 mm away): bridged, the fit
    invents two kinks and a fast segment through the gap; split (max_gap 10), each piece keeps its own
    velocity, /fit has no rows in the gap and only the true kink is left. An 8-frame gap is still bridged
    (test_fit_track_with_missing_frames_and_swapped_endpoints)."""
    frames, p1, p2, vel, _ = rotating_rod(n=200, seed=4, kink=150.2)
    keep = (frames < 60) | (frames >= 85)
    off = np.where((frames >= 85)[:, None], np.array([0.006, -0.004, 0.002]), 0.0)
    a, b = (p1 + off)[keep], (p2 + off)[keep]
    bridged = fit_track(frames[keep], a, b, fps=FPS, params=FitParams(max_gap=30, **RAW))
    split = fit_track(frames[keep], a, b, fps=FPS)
    assert len(bridged.kink_frames) == 3 and np.all(np.isfinite(bridged.center))
    err = np.linalg.norm(bridged.velocity - vel, axis=1)
    assert np.max(err[55:91]) > 0.02
    assert len(split.kink_frames) == 1 and abs(split.kink_frames[0] - 150.2) < 0.5
    np.testing.assert_array_equal(split.frames, frames)
    assert np.all(np.isnan(split.center[60:85])) and not split.observed[60:85].any()
    fin = np.isfinite(split.center[:, 0])
    assert fin.sum() == 175 and np.max(np.linalg.norm(split.velocity - vel, axis=1)[fin]) < 0.01
    rods = Table({"frame": frames[keep].astype(np.int32), "particle": np.zeros(keep.sum(), np.int32),
                  "rodtype": np.ones(keep.sum(), np.int16), "p1": a, "p2": b})
    fit, _ = fit_rods(rods, mixture())
    np.testing.assert_array_equal(fit["frame"], frames[keep])            # no /fit rows inside the gap



def slow_rod(n=160, *, seed=0, noise=1e-4):
    """A slow rod (20 mm/s, as in the cooling), not turning; frames, p1, p2, true velocity per frame."""
    rng = np.random.default_rng(seed)
    v = np.array([0.02, -0.01, 0.005])
    c = v * (np.arange(n) / FPS)[:, None]
    u = np.array([1.0, 0.0, 0.0])
    p1 = c - 0.005 * u + rng.normal(size=(n, 3)) * noise
    p2 = c + 0.005 * u + rng.normal(size=(n, 3)) * noise
    return np.arange(n), p1, p2, np.repeat(v[None], n, axis=0)


def test_a_spike_is_left_out_of_the_fit():
    """Two frames 3 mm off (one camera's end found wrong): unchecked, the fit follows them with three kinks and
    segments at about 15 times the rod's speed. The jump test (default) finds the step out and the step back
    and leaves the two frames out; the excursion test alone (`jump_ratio` 0) finds the fit's kinks and leaves
    the frames between them out. Either way no kink is left and the velocity is right everywhere."""
    frames, p1, p2, vel = slow_rod(seed=1)
    off = np.zeros((len(frames), 3))
    off[70:72] = [0.0, 0.003, -0.0009]
    raw = fit_track(frames, p1 + off, p2 + off, fps=FPS, params=FitParams(**RAW))
    assert len(raw.kink_frames) == 3 and np.max(np.linalg.norm(raw.velocity - vel, axis=1)) > 0.25
    for prm, left_out in ((FitParams(), {70, 71}), (FitParams(jump_ratio=0.0), {69, 70, 71})):
        f = fit_track(frames, p1 + off, p2 + off, fps=FPS, params=prm)
        assert len(f.kink_frames) == 0
        np.testing.assert_array_equal(f.frames, frames)
        assert set(np.flatnonzero(~f.observed)) == left_out
        assert np.all(np.isnan(f.center_raw[sorted(left_out)]))
        assert np.max(np.linalg.norm(f.velocity - vel, axis=1)) < 0.003


def test_an_axis_spike_is_left_out_of_the_fit():
    """Frames 100–101 of a rod turning at 8 rad/s have their axis 70° off (frames 120–122: nearly square to
    it), at the right centre and length (the full simulated drop's rods with an end found wrong): unchecked,
    the ω fit follows the turn out and back, off by twice the rod's rate for six frames (on the full drop
    plateaus of 12 frames at 6 times the rod's rate doubled the thick rods' rotational energy over a quarter
    second). The jump test on the axes leaves those frames out and ω is right everywhere.
    A fast rod (60 rad/s, 0.6 rad a frame) loses no frame to it."""
    frames, p1, p2, _, w_true = rotating_rod(n=200, w=8.0, seed=4)
    c, half = (p1 + p2) / 2, (p2 - p1) / 2
    a = np.radians(70.0)
    tilted = math.cos(a) * half + math.sin(a) * np.linalg.norm(half, axis=1)[:, None] * [0.0, 0.0, 1.0]
    q1, q2 = p1.copy(), p2.copy()
    q1[100:102] = c[100:102] - tilted[100:102]
    q2[100:102] = c[100:102] + tilted[100:102]
    raw = fit_track(frames, q1, q2, fps=FPS, params=FitParams(**RAW))
    assert np.max(np.linalg.norm(raw.omega - w_true, axis=1)) > 15.0
    f = fit_track(frames, q1, q2, fps=FPS)
    assert np.flatnonzero(~f.observed).tolist() == [100, 101]
    assert np.max(np.linalg.norm(f.omega[3:-3] - w_true, axis=1)) < 2.0
    # nearly square to the rod for three frames, leaning against its turn: the rod turns on past 90° from it,
    # so the sign-continuous axes would come back reversed
    th = 8.0 * 121 / FPS - math.pi / 2
    e = math.sin(math.radians(30.0))
    square = 0.005 * np.array([e * math.cos(th), e * math.sin(th), math.sqrt(1 - e * e)])
    q1, q2 = p1.copy(), p2.copy()
    q1[120:123] = c[120:123] - square
    q2[120:123] = c[120:123] + square
    f = fit_track(frames, q1, q2, fps=FPS)
    assert np.flatnonzero(~f.observed).tolist() == [120, 121, 122]
    assert np.max(np.linalg.norm(f.omega[3:-3] - w_true, axis=1)) < 2.0
    frames, p1, p2, _, w_true = rotating_rod(n=200, w=60.0, seed=4)
    fast = fit_track(frames, p1, p2, fps=FPS)
    assert fast.observed.all()
    assert np.median(np.linalg.norm(fast.omega - w_true, axis=1)) < 3.0


def test_a_spike_next_to_missing_frames_is_left_out():
    """A spike beside missing frames: its step across them is no longer than the rod's steps over the frames
    it spans, but the error does not grow with them, so it is a side of the spike (against the rod's step of
    one frame), and the rod's motion over them is allowed for in the return (8 missing frames: the rod moves
    2.5 mm in the 11 frames from before the spike to after it, the spike is 3.1 mm). Taken for a lone jump
    instead, the track was split with the spike frames at a piece's end, where they bent the fit (a kink,
    0.1 m/s off on a rod at 23 mm/s; 0.03 m/s with the 8-frame gap)."""
    frames, p1, p2, vel = slow_rod(seed=1)
    for spike, missing in (([70], [68, 69]), ([70, 71], [72]), ([70], [69, 71]), ([70, 71], range(72, 80))):
        off = np.zeros((len(frames), 3))
        off[spike] = [0.0, 0.003, -0.0009]
        keep = ~np.isin(frames, missing)
        f = fit_track(frames[keep], (p1 + off)[keep], (p2 + off)[keep], fps=FPS)
        assert len(f.kink_frames) == 0 and f.splits is None, spike
        assert set(np.flatnonzero(~f.observed)) == set(spike) | set(missing)
        assert np.all(np.isfinite(f.center)) and np.max(np.linalg.norm(f.velocity - vel, axis=1)) < 0.003


def test_frames_left_out_next_to_a_gap_do_not_bridge_more_than_max_gap():
    """A spike of two frames right after a 3-frame gap, found by the excursion test (`jump_ratio` 0): the
    frames it leaves out join the gap, and a run of missing frames longer than `max_gap` splits the fit as
    it does when the frames were missing from the start (no /fit rows in it, no kink, each side its velocity)."""
    frames, p1, p2, vel = slow_rod(seed=1)
    off = np.zeros((len(frames), 3))
    off[70:72] = [0.0, 0.003, -0.0009]
    keep = (frames < 67) | (frames >= 70)
    a, b = (p1 + off)[keep], (p2 + off)[keep]
    for max_gap in (3, 10):
        f = fit_track(frames[keep], a, b, fps=FPS, params=FitParams(jump_ratio=0.0, max_gap=max_gap))
        fin = np.all(np.isfinite(f.center), axis=1)
        bridged = np.diff(np.flatnonzero(np.r_[True, f.observed | ~fin, True])) - 1
        assert bridged.max() <= max_gap and len(f.kink_frames) == 0
        assert np.max(np.linalg.norm(f.velocity[fin] - vel[fin], axis=1)) < 0.003
    assert fin.all() and f.splits is None
    np.testing.assert_array_equal(np.flatnonzero(~f.observed), np.arange(66, 72))


def test_a_jump_splits_the_track():
    """From frame 80 on the track follows another rod 8 mm away (a wrong link without a gap): unchecked, the
    fit bridges the step by a ramp over 13 frames at 3 times the rod's speed with kinks at its ends (and one 40
    frames before it); the jump test splits the track between frames 79 and 80, each side keeps its velocity
    and no kink, and the kink tests of `tracker.collisions` stop there."""
    frames, p1, p2, vel = slow_rod(seed=2)
    off = np.where((frames >= 80)[:, None], np.array([0.006, -0.005, 0.002]), 0.0)
    raw = fit_track(frames, p1 + off, p2 + off, fps=FPS, params=FitParams(**RAW))
    assert len(raw.kink_frames) == 3 and np.max(np.linalg.norm(raw.velocity - vel, axis=1)) > 0.03
    f = fit_track(frames, p1 + off, p2 + off, fps=FPS)
    assert len(f.kink_frames) == 0 and f.observed.all()
    np.testing.assert_array_equal(f.frames, frames)
    np.testing.assert_allclose(f.splits, [79.5])
    assert np.max(np.linalg.norm(f.velocity - vel, axis=1)) < 0.003
    np.testing.assert_allclose(fit_mod.track_data([(0, 1, f)])[0].knots, [79.5])


def test_a_fast_end_is_cut_off():
    """The last 4 frames of a track run off at 0.6 m/s (it took a wrong rod before it was lost): unchecked, they
    end in a fast segment; each of their steps is a jump, and the fragments left are too short for a fit, so
    those frames get no rows."""
    frames, p1, p2, vel = slow_rod(seed=3)
    off = np.zeros((len(frames), 3))
    off[-4:] = np.outer(np.arange(1, 5), [0.006, 0.0, 0.0])
    raw = fit_track(frames, p1 + off, p2 + off, fps=FPS, params=FitParams(**RAW))
    assert np.linalg.norm(raw.velocity[-1]) > 0.3
    f = fit_track(frames, p1 + off, p2 + off, fps=FPS)
    assert len(f.kink_frames) == 0 and f.frames[-1] == frames[-5]
    assert np.max(np.linalg.norm(f.velocity - vel[: len(f.frames)], axis=1)) < 0.003


def test_a_far_link_across_a_gap_is_cut_off_on_a_slow_noisy_rod():
    """After 10 missing frames the track's last row is another rod 35 mm away (a wrong link across the gap). The
    rod moves 0.23 mm a frame under 0.4 mm of noise, so its median step of one frame (0.5 mm, mostly noise)
    times the 11 frames the step spans (46 mm) would excuse the link; the rod's chord speed over the rows
    beside it does not, so the far row starts a piece of its own, too short for a fit, and gets no row
    (unchecked: a segment at 0.3 m/s). The same gap on a rod at 0.5 m/s, whose step across it is longer, is
    bridged."""
    frames, p1, p2, vel = slow_rod(n=161, seed=7, noise=4e-4)
    keep = (frames < 150) | (frames == 160)
    off = np.where((frames == 160)[:, None], np.array([0.028, 0.021, 0.0]), 0.0)
    a, b, fr = (p1 + off)[keep], (p2 + off)[keep], frames[keep]
    raw = fit_track(fr, a, b, fps=FPS, params=FitParams(**RAW))
    assert np.linalg.norm(raw.velocity[-1]) > 0.25
    f = fit_track(fr, a, b, fps=FPS)
    assert f.frames[-1] == 149 and len(f.kink_frames) == 0
    assert np.max(np.linalg.norm(f.velocity - vel[:150], axis=1)) < 0.01
    fast = np.array([0.5, 0.0, 0.0])
    move = np.outer(frames / FPS, fast - vel[0])
    f = fit_track(fr, (p1 + move)[keep], (p2 + move)[keep], fps=FPS)
    assert f.frames[-1] == 160 and f.splits is None and len(f.kink_frames) == 0
    np.testing.assert_allclose(f.velocity[-1], fast, atol=0.01)


@pytest.mark.parametrize(("first", "last", "left_out", "before"),
                         [(69, 76, range(69, 77), {"excursion_ratio": 4.0}),
                          (67, 77, range(67, 77), {"excursion_frames": 8})],
                         ids=["three-times-the-speed", "over-ten-frames"])
def test_a_wandering_error_is_left_out(first, last, left_out, before):
    """Frames `first`–`last` drift off and back at 67 mm/s (an end placed wrong over a few frames, growing and
    shrinking; 2 mm off at the middle of 7 frames, 3.35 mm of 10), on a rod at 22 mm/s: no step is a jump. The
    fit follows it with three kinks (0.065 m/s off) under the defaults before — excursions 4 times the rod's
    speed, kinks at most 8 frames apart — and with `excursion_ratio` 2.5 and `excursion_frames` 12 (the
    defaults) the excursion is found and its frames left out: no kink, the velocity right everywhere."""
    frames, p1, p2, vel = slow_rod(seed=8)
    k = np.arange(len(frames))
    off = np.outer(np.clip(np.minimum(k - first, last - k), 0, None) * 0.67e-3, [0.0, 1.0, 0.0])
    old = fit_track(frames, p1 + off, p2 + off, fps=FPS, params=FitParams(**before))
    assert len(old.kink_frames) == 3 and np.max(np.linalg.norm(old.velocity - vel, axis=1)) > 0.05
    f = fit_track(frames, p1 + off, p2 + off, fps=FPS)
    assert len(f.kink_frames) == 0 and set(np.flatnonzero(~f.observed)) == set(left_out)
    assert np.max(np.linalg.norm(f.velocity - vel, axis=1)) < 0.003


def test_two_real_collisions_a_few_frames_apart_are_kept():
    """A rod sent back (−v) and, 5 frames later, forward again (+v), as between two rods: the velocity returns,
    but the excursion is 2 times the rod's speed, not more than 2.5: both kinks and the reversed segment stay."""
    rng = np.random.default_rng(4)
    v = np.array([0.08, -0.04, 0.02])
    t = np.arange(160.0)
    s_ = np.where(t < 80, t, np.where(t < 85, 160 - t, t - 10))          # path length in frames
    c = v * (s_ / FPS)[:, None]
    u = np.array([0.0, 1.0, 0.0])
    p1 = c - 0.005 * u + rng.normal(size=c.shape) * 5e-5
    p2 = c + 0.005 * u + rng.normal(size=c.shape) * 5e-5
    f = fit_track(t.astype(int), p1, p2, fps=FPS)
    assert len(f.kink_frames) == 2 and np.all(np.abs(np.sort(f.kink_frames) - [80, 85]) < 0.6)
    assert f.observed.all() and np.all(np.isfinite(f.center))
    np.testing.assert_allclose(f.velocity[82], -v, atol=0.005)


def test_a_fragment_between_two_long_gaps_is_left_out():
    frames, p1, p2, _, _ = rotating_rod(n=120, seed=6)
    keep = (frames < 40) | ((frames >= 60) & (frames < 64)) | (frames >= 80)
    f = fit_track(frames[keep], p1[keep], p2[keep], fps=FPS)
    fin = np.isfinite(f.center[:, 0])
    np.testing.assert_array_equal(f.frames[fin], frames[(frames < 40) | (frames >= 80)])
    assert np.all(np.isfinite(f.noise))


def test_unmeasured_rows_are_not_fitted():
    """Rows without a finite rod (single-view rows linked into a track, rows with p1 = p2) are missing frames:
    at a track's ends they give no /fit rows (nothing is extrapolated), in a long run they split it, and a
    track without one measured rod gives none at all."""
    frames, p1, p2, _, _ = rotating_rod(n=120, seed=2)
    a, b = p1.copy(), p2.copy()
    a[:10] = b[:10] = np.nan
    a[100:] = np.nan
    f = fit_track(frames, a, b, fps=FPS)
    assert f.frames[0] == 10 and f.frames[-1] == 99 and np.all(np.isfinite(f.center))
    a, b = p1.copy(), p2.copy()
    a[40:60] = b[40:60]                                      # zero length: no rod
    f = fit_track(frames, a, b, fps=FPS)
    assert np.all(np.isnan(f.center[40:60])) and np.all(np.isfinite(f.center[:40]))
    rods = rods_table(n_rods=3)
    gone = rods["particle"] == 1
    rods.columns["p1"][gone] = np.nan
    fit, _ = fit_rods(rods, mixture())
    assert set(np.unique(fit["particle"])) == {0, 2}


def test_the_kink_tests_stop_at_a_split_gap():
    """The partner completion's and the wall probe's windows (`tracker.collisions`) end at a gap the fit was
    split at: a wrong link across a 5-frame gap (max_gap 3) shows no kink to them either."""
    from tracker.collisions import _free_kink, _window

    frames, p1, p2, _, _ = rotating_rod(n=200, seed=4)
    keep = (frames < 60) | (frames >= 65)
    off = np.where((frames >= 65)[:, None], np.array([0.006, -0.004, 0.002]), 0.0)
    f = fit_track(frames[keep], (p1 + off)[keep], (p2 + off)[keep], fps=FPS, params=FitParams(max_gap=3))
    assert len(f.kink_frames) == 0
    tr = fit_mod.track_data([(0, 1, f)])[0]
    np.testing.assert_allclose(tr.knots, [62.0])
    for t0 in (57.0, 68.0):
        ts, _ = _window(tr, t0, 10.0, 8)
        assert np.all(ts < 62) or np.all(ts > 62)
    assert _free_kink(tr, 66.0, fps=FPS)[0] < 9.0


def test_omega_events_next_to_a_split_gap_have_a_velocity_change():
    """An ω jump two frames before a split gap (omega_events on) takes its velocity change inside its piece."""
    n = 140
    t = np.arange(n) / FPS
    c = np.array([0.1, -0.05, 0.02]) * t[:, None]
    prm = FitParams(omega_events=True)
    keep = (np.arange(n) < 40) | (np.arange(n) >= 60)
    rng = np.random.default_rng(1)
    ang = np.where(t * FPS < 37.25, 8 * t, 8 * 0.3725 + 80 * (t - 0.3725))
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
    p1 = c - 0.005 * u + rng.normal(size=(n, 3)) * 2e-4
    p2 = c + 0.005 * u + rng.normal(size=(n, 3)) * 2e-4
    f = fit_track(np.arange(n)[keep], p1[keep], p2[keep], fps=FPS, params=prm)
    ev = fit_mod._events_of(f, 0, 1, prm)
    assert len(ev["frame"]) and np.all(np.isfinite(ev["dv"]))
    fit_mod.assemble([(0, 1, f)], mixture(), params=prm)


def correlated_track(seed, rho, n=300, sigma=2e-4, kink=150.3):
    """A rod along x with one velocity kink, its two ends sharing AR(1) position errors (lag-1 correlation
    rho, standard deviation sigma per axis): errors that persist over frames, as a partly hidden end or a
    stereo pair that is off for a while give."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    v0, v1 = np.array([0.05, -0.03, 0.02]), np.array([-0.05, 0.03, 0.06])
    tk = kink / FPS
    c = np.where((t > tk)[:, None], v0 * tk + v1 * (t - tk)[:, None], v0 * t[:, None])
    e = np.zeros((n, 3))
    e[0] = rng.normal(size=3) * sigma
    w = rng.normal(size=(n, 3)) * sigma * math.sqrt(1 - rho**2)
    for i in range(1, n):
        e[i] = rho * e[i - 1] + w[i]
    half = np.array([0.005, 0.0, 0.0])
    return np.arange(n), c - half + e, c + half + e


def test_residual_noise_scale_tells_white_from_correlated_noise():
    """White noise: about 1 on every axis. AR(1) noise with ρ = 0.6: second differences see σ √(1 − 4ρ/3 +
    ρ²/3) = 0.57 σ, a long stretch σ √((1 + ρ)/(1 − ρ)) = 2 σ, so the scale the residuals ask for is 3.5;
    fitted at scale 1 the fit takes up much of it (about 1.6), at scale 3 the residuals show it."""
    def scale(rho, sc):
        res = [(s, 1, fit_track(*correlated_track(s, rho), fps=FPS, params=FitParams(noise_scale=sc)))
               for s in range(8)]
        return fit_mod.residual_noise_scale(res, sc)

    white = scale(0.0, 1.0)
    assert np.all((white > 0.9) & (white < 1.1)), white
    assert np.all(scale(0.6, 1.0) > 1.4)
    g3 = scale(0.6, 3.0)
    assert np.all((g3 > 3.0) & (g3 < 4.0)), g3
    assert np.all(np.isnan(fit_mod.residual_noise_scale([])))


def test_noise_scale_removes_the_kinks_of_correlated_noise():
    """AR(1) errors (ρ = 0.6) buy 26–32 kinks per 300-frame track at scale 1; at scale 3 (the residual scale
    above) each track has its one true kink, as white noise has at scale 1 and 3."""
    for rho, sc, lo, hi in ((0.6, 1.0, 20, 40), (0.6, 3.0, 1, 1), (0.0, 1.0, 1, 2), (0.0, 3.0, 1, 1)):
        for s in range(8):
            f = fit_track(*correlated_track(s, rho), fps=FPS, params=FitParams(noise_scale=sc))
            assert lo <= len(f.kink_frames) <= hi, (rho, sc, s, len(f.kink_frames))
            assert np.min(np.abs(f.kink_frames - 150.3)) < 1.5
    # per axis: three numbers scale the three axes
    f = fit_track(*correlated_track(0, 0.0), fps=FPS, params=FitParams(noise_scale=(1.0, 2.0, 3.0)))
    g = fit_track(*correlated_track(0, 0.0), fps=FPS)
    np.testing.assert_allclose(f.noise / g.noise, [1.0, 2.0, 3.0])


def ends_apart_track(seed, rho, n=300, sigma=2e-4, drop=0.0):
    """`correlated_track`'s rod with the two ends' AR(1) errors drawn independently (so its length carries
    them too, as a rod's length does when one end is found wrong for a few frames), a fraction `drop` of the
    frames missing."""
    frames, p1, _ = correlated_track(seed, rho, n=n, sigma=sigma)
    _, _, p2 = correlated_track(seed + 1000, rho, n=n, sigma=sigma)   # the same motion, its own errors
    rng = np.random.default_rng(seed + 2000)
    keep = rng.random(n) >= drop
    keep[[0, -1]] = True
    return frames[keep], p1[keep], p2[keep]


def tracks_table(rows):
    """A /rods table of (frames, p1, p2) tracks, particle ids 0, 1, ..., rod type 1."""
    return Table({"frame": np.concatenate([r[0] for r in rows]),
                  "particle": np.repeat(np.arange(len(rows)), [len(r[0]) for r in rows]),
                  "rodtype": np.ones(sum(len(r[0]) for r in rows), np.int16),
                  "p1": np.concatenate([r[1] for r in rows]), "p2": np.concatenate([r[2] for r in rows])})


def ar1_length_scale(rho, window=12):
    """`length_noise_scale` of AR(1) errors of lag-1 correlation rho: the kink statistic's standard deviation
    (disjoint half-windows, no frame missing) in units of white noise at the second-difference level."""
    w = window
    x = np.arange(w) - (w - 1) / 2
    slope = x / np.sum(x**2)
    k = np.r_[-slope, slope] / math.sqrt(2 / np.sum(x**2))
    lag = np.abs(np.subtract.outer(np.arange(2 * w), np.arange(2 * w)))
    sd_stat = math.sqrt(k @ rho**lag @ k)
    sd_d2 = math.sqrt((6 - 8 * rho + 2 * rho**2) / 6)
    return sd_stat / sd_d2


def test_length_noise_scale_tells_persisting_errors_from_white_noise():
    """White errors give about 1 (frames missing or not); AR(1) errors of ρ = 0.6 on each end give what
    the AR(1) model says (2.9 at window 12); ends sharing their errors (`correlated_track`: a rigid shift)
    leave the length exact, so there is nothing to measure there."""
    def scale(rho, drop=0.0):
        tracks = [(s, 1, *ends_apart_track(s, rho, drop=drop)) for s in range(12)]
        return fit_mod.length_noise_scale(tracks)

    assert 0.9 < scale(0.0) < 1.15
    assert 0.9 < scale(0.0, drop=0.15) < 1.15
    want = ar1_length_scale(0.6)
    assert 2.8 < want < 3.0
    assert abs(scale(0.6) / want - 1) < 0.12, (scale(0.6), want)
    assert abs(scale(0.6, drop=0.15) / want - 1) < 0.15
    assert math.isnan(fit_mod.length_noise_scale([(s, 1, *ends_apart_track(s, 0.6)) for s in range(4)]))
    assert math.isnan(fit_mod.length_noise_scale([(s, 1, *ends_apart_track(s, 0.6, n=30)) for s in range(8)]))
    with pytest.raises(FitError, match="window"):
        fit_mod.length_noise_scale([], window=0)


def test_wrong_ends_in_white_noise_do_not_read_as_persisting_errors():
    """White endpoint noise (0.3 mm) with runs of 3 frames whose end 2 is 3 mm short, 6 % of the rows: counted,
    those rows would put the factor above the 1.3 from which it is applied; the rows the fit leaves out for
    their length are left out of the measurement too (the stage's factor stays about 1)."""
    rng = np.random.default_rng(7)
    tracks = []
    for s in range(20):
        frames, p1, p2, _, _ = rotating_rod(n=300, w=0.0, seed=s, noise=3e-4)
        u = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1)[:, None]
        for a in rng.choice(np.arange(10, 290, 5), size=6, replace=False):
            p2[a:a + 3] -= 0.003 * u[a:a + 3]
        tracks.append((s, 1, frames, p1, p2))
    assert fit_mod.length_noise_scale(tracks) > 1.3
    assert 0.9 < fit_mod.length_noise_scale(tracks, length_tolerance=0.15) < 1.1
    _, info = fit_mod.params_for(tracks, FitParams())
    assert info["noise_scale_used"] == [1.0, 1.0, 1.0] and info["length_noise_scale"] < 1.1


def test_fit_rods_scales_the_noise_by_the_length_factor():
    """Tracks whose ends carry persisting errors are fitted with the noise times the factor measured on their
    lengths: one kink each instead of tens; white errors keep scale 1 (the fit is the one with
    correlated_noise off), and so do the DEM tests (test_fit_dem.py)."""
    def rods_of(rho):
        return tracks_table([ends_apart_track(s, rho) for s in range(8)])

    rods = rods_of(0.6)
    fit, _ = fit_rods(rods, mixture())
    k = fit.attrs["length_noise_scale"]
    assert 2.5 < k < 3.5 and fit.attrs["noise_scale_used"] == [k, k, k]
    assert fit.attrs["omega_noise_scale_used"] == k
    tracks = fit_mod.tracks_of(rods)
    used, _ = fit_mod.params_for(tracks, FitParams(noise_scale=(1.0, 2.0, 1.0), omega_noise_scale=0.5))
    np.testing.assert_allclose(used.noise_scale, (k, 2 * k, k))
    assert used.omega_noise_scale == pytest.approx(0.5 * k)
    for _, _, fr, a, b in tracks:
        n_white = len(fit_track(fr, a, b, fps=FPS).kink_frames)   # fit_track fits with what it is given
        n_scaled = len(fit_track(fr, a, b, fps=FPS, params=FitParams(noise_scale=k)).kink_frames)
        assert n_white >= 6 and n_scaled <= 2, (n_white, n_scaled)
    white = rods_of(0.0)
    f1, c1 = fit_rods(white, mixture())
    f0, c0 = fit_rods(white, mixture(), params=FitParams(correlated_noise=False))
    assert f1.attrs["length_noise_scale"] < 1.3 and f1.attrs["noise_scale_used"] == [1.0, 1.0, 1.0]
    np.testing.assert_array_equal(f1["velocity"], f0["velocity"])
    np.testing.assert_array_equal(c1["frame"], c0["frame"])
    assert math.isnan(f0.attrs["length_noise_scale"])


def test_the_centre_noise_is_calibrated_in_the_residuals_tails(tmp_path):
    """Errors common to both ends (a stereo pair off in depth for a few frames) move the centre, not the length:
    bumps of 1.2 mm over 4 frames in y every ~37 frames, on rods whose ends carry independent AR(1) errors (the
    length factor, about 3.1, applies). Fitted with the length factor, the bumps give about 30 false kinks on 8
    tracks; `calibrated_params` raises y's factor from the residuals' tails (x and z stay at the length factor)
    and leaves about one, with every true kink kept. Pure AR(1) errors keep the length factor on every axis."""
    def bumpy(seed, amp=1.2e-3):
        fr, p1, p2 = ends_apart_track(seed, 0.6)
        rng = np.random.default_rng(seed + 5000)
        b = np.zeros(len(fr))
        for s0 in range(10, len(fr) - 10, 37):
            if abs(s0 - 150) >= 15:
                k = s0 + rng.integers(0, 10)
                b[k:k + 4] += amp * rng.choice([-1, 1]) * np.array([0.5, 1, 1, 0.5])
        off = np.column_stack([np.zeros(len(fr)), b, np.zeros(len(fr))])
        return fr, p1 + off, p2 + off

    rods = tracks_table([bumpy(s) for s in range(8)])
    fit, _ = fit_rods(rods, mixture())
    k = fit.attrs["length_noise_scale"]
    used = fit.attrs["noise_scale_used"]
    assert 2.5 < k < 3.5 and used[0] == used[2] == k and used[1] > 1.6 * k
    assert 2 <= fit.attrs["tail_rounds"] < fit_mod._TAIL_ROUNDS and fit.attrs["tail_converged"]
    assert fit.attrs["tail_noise_scale"][1] > 1.6 * k
    tracks = fit_mod.tracks_of(rods)
    for prm, most in ((fit_mod.params_for(tracks, FitParams())[0], None), (FitParams(noise_scale=tuple(used)), 3)):
        kinks = [f.kink_frames for _, _, f in fit_mod.fit_batch(tracks, FPS, prm)]
        assert all(np.any(np.abs(kf - 150.3) < 1.5) for kf in kinks)
        n = sum(len(kf) for kf in kinks) - len(kinks)
        assert (n >= 20) if most is None else (n <= most), n
    plain = fit_rods(tracks_table([ends_apart_track(s, 0.6) for s in range(8)]), mixture())[0]
    assert plain.attrs["noise_scale_used"] == [plain.attrs["length_noise_scale"]] * 3
    # the analysis says what the centres were fitted with
    n = len(rods)
    rods["color"] = np.zeros(n, np.int16)
    rods["reproj_err"] = np.zeros(n, np.float32)
    rods["det"] = -np.ones((n, 2), np.int32)
    path = tmp_path / "exp.h5"
    store.create(path, mixture(), tables={"rods": rods})
    fit_file(path)
    notes = analyze_file(path, n_boot=0).notes
    assert any(f"calibrated in the residuals' tails: × {k:.2f} / {used[1]:.2f} / {k:.2f}" in t for t in notes), notes


def test_cli_fit_prints_the_noise_factor(tmp_path, capsys):
    """`rodtrack fit` (without --quiet) says the factor it measured and the scale it fitted with, and that
    --white-noise leaves it out."""
    rows = [ends_apart_track(s, 0.6) for s in range(6)]
    n = sum(len(r[0]) for r in rows)
    rods = Table({"frame": np.concatenate([r[0] for r in rows]).astype(np.int32),
                  "particle": np.repeat(np.arange(6), [len(r[0]) for r in rows]).astype(np.int32),
                  "color": np.zeros(n, np.int16), "rodtype": np.ones(n, np.int16),
                  "p1": np.concatenate([r[1] for r in rows]), "p2": np.concatenate([r[2] for r in rows]),
                  "reproj_err": np.zeros(n, np.float32), "det": -np.ones((n, 2), np.int32)})
    path = tmp_path / "exp.h5"
    store.create(path, mixture(), tables={"rods": rods})
    assert main(["fit", str(path)]) == 0
    out = capsys.readouterr().out
    k = store.read_table(path, "fit").attrs["length_noise_scale"]
    assert k > 1.3 and f"noise factor from the rod lengths {k:.2f} (white noise 1, applied from 1.3)" in out
    assert f"noise scale {k:.2f} / {k:.2f} / {k:.2f}" in out
    from tracker.analysis import analyze_file

    note = f"noise level × {k:.2f}, the factor measured on the rod lengths"
    assert any(note in n for n in analyze_file(path, n_boot=0).notes)   # the report says it too
    assert main(["fit", str(path), "--white-noise"]) == 0
    assert "noise factor" not in capsys.readouterr().out
    assert not any("rod lengths" in n for n in analyze_file(path, n_boot=0).notes)


def test_omega_noise_scale_weighs_the_angular_velocity_jumps():
    """A rod whose rotation speeds up from 8 to 14 rad/s at frame 70 (0.2 mm endpoint noise): the ω fit finds
    the jump at its noise level (scale 1) and not with the noise taken 4 times larger."""
    n = 140
    t = np.arange(n) / FPS
    ang = np.where(t * FPS < 70.25, 8 * t, 8 * 0.7025 + 14 * (t - 0.7025))
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
    c = np.array([0.1, -0.05, 0.02]) * t[:, None]
    for seed in range(3):
        rng = np.random.default_rng(seed)
        p1 = c - 0.005 * u + rng.normal(size=(n, 3)) * 2e-4
        p2 = c + 0.005 * u + rng.normal(size=(n, 3)) * 2e-4
        jumps = [fit_track(np.arange(n), p1, p2, fps=FPS, params=FitParams(omega_noise_scale=k)).omega_frames
                 for k in (1.0, 4.0)]
        assert len(jumps[0]) == 1 and abs(jumps[0][0] - 70.25) < 2.5 and len(jumps[1]) == 0


def test_rows_with_a_wrong_rod_length_are_left_out():
    """Frames 60–62 of a straight-moving rod have end 2 found 3 mm short (the rod's length 7 mm instead of
    10): their centres are 1.5 mm off. With the length test they are missing frames (interpolated rows) and
    the fit is one line; without it (0) the fit follows them with kinks; white noise alone leaves out
    nothing."""
    frames, p1, p2, vel, _ = rotating_rod(n=150, w=0.0, seed=3)
    clean = fit_mod._length_outliers(p1, p2, fit_mod._measured(p1, p2), 0.15)
    assert not clean.any()
    # 1 mm endpoint noise on a 1 cm rod: 15 % of the length is one standard deviation of it, and the 5 robust
    # standard deviations keep every row
    _, q1, q2, _, _ = rotating_rod(n=150, w=0.0, seed=3, noise=1e-3)
    assert fit_mod._length_outliers(q1, q2, fit_mod._measured(q1, q2), 0.15).sum() == 0
    u = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1)[:, None]
    bad = p2.copy()
    bad[60:63] -= 0.003 * u[60:63]
    off = fit_mod._length_outliers(p1, bad, fit_mod._measured(p1, bad), 0.15)
    assert np.flatnonzero(off).tolist() == [60, 61, 62]
    f = fit_track(frames, p1, bad, fps=FPS)
    assert len(f.kink_frames) == 0 and not f.observed[60:63].any() and np.all(np.isfinite(f.velocity))
    np.testing.assert_allclose(f.velocity, vel, atol=0.05 * np.linalg.norm(vel[0]))
    g = fit_track(frames, p1, bad, fps=FPS, params=FitParams(length_tolerance=0.0))
    assert len(g.kink_frames) >= 2
    assert np.max(np.linalg.norm(g.velocity - vel, axis=1)) > 0.2 * np.linalg.norm(vel[0])


def test_fit_track_rejects_repeated_frames_and_bad_shapes():
    frames, p1, p2, _, _ = rotating_rod(n=20)
    with pytest.raises(FitError, match="two rows in frame 3"):
        fit_track(np.r_[frames[:4], 3, frames[5:]], p1, p2, fps=FPS)
    with pytest.raises(FitError, match="p1 and p2"):
        fit_track(frames, p1[:, :2], p2, fps=FPS)


@pytest.mark.parametrize(("kwargs", "match"), [({"kink_cost": 0.0}, "kink_cost"), ({"window": 4}, "window"),
                                               ({"solver": "scs"}, "solver"), ({"min_frames": 2}, "min_frames"),
                                               ({"eps": float("inf")}, "eps"),
                                               ({"event_axis_noise": -1.0}, "event_axis_noise"),
                                               ({"noise_scale": 0.0}, "noise_scale"),
                                               ({"noise_scale": (1.0, 2.0)}, "noise_scale"),
                                               ({"noise_scale": (1.0, 2.0, float("nan"))}, "noise_scale"),
                                               ({"max_gap": -1}, "max_gap"), ({"max_gap": 2.5}, "max_gap"),
                                               ({"excursion_ratio": -1.0}, "excursion_ratio"),
                                               ({"excursion_frames": math.nan}, "excursion_frames"),
                                               ({"jump_ratio": True}, "jump_ratio"),
                                               ({"correlated_noise": 1}, "correlated_noise"),
                                               ({"omega_noise_scale": 0.0}, "omega_noise_scale"),
                                               ({"length_tolerance": -0.1}, "length_tolerance")])
def test_fit_params_are_validated(kwargs, match):
    with pytest.raises(FitError, match=match):
        FitParams(**kwargs)


# --------------------------------------------------------------------------------------------------------
# the file stage and the command line
# --------------------------------------------------------------------------------------------------------
def rods_table(n_rods=4, n=120, seed=0):
    rows = []
    for i in range(n_rods):
        frames, p1, p2, _, _ = rotating_rod(n=n, seed=seed + i, kink=40.5 + 7 * i)
        mid = (p1 + p2) / 2
        off = np.array([0.0, 0.015 * i - 0.02, 0.0]) - (mid.max(axis=0) + mid.min(axis=0)) / 2   # inside the box
        rows.append((frames + 3 * i, p1 + off, p2 + off))
    N = sum(len(r[0]) for r in rows)
    return Table({
        "frame": np.concatenate([r[0] for r in rows]).astype(np.int32),
        "particle": np.concatenate([np.full(len(r[0]), i) for i, r in enumerate(rows)]).astype(np.int32),
        "color": np.zeros(N, np.int16), "rodtype": np.concatenate([np.full(len(r[0]), 1 + i % 2)
                                                                   for i, r in enumerate(rows)]).astype(np.int16),
        "p1": np.concatenate([r[1] for r in rows]), "p2": np.concatenate([r[2] for r in rows]),
        "reproj_err": np.zeros(N, np.float32), "det": -np.ones((N, 2), np.int32),
    })


@pytest.fixture
def exp_file(tmp_path):
    path = tmp_path / "exp.h5"
    store.create(path, mixture(), tables={"rods": rods_table()})
    return path


def test_fit_file_writes_fit_and_collisions(exp_file):
    s = fit_file(exp_file)
    fit = store.read_table(exp_file, "fit")
    coll = store.read_table(exp_file, "collisions")
    assert s["tracks"] == 4 and s["rows"] == len(fit) == 4 * 120 and s["collisions"] == len(coll) == 4
    for col, (dtype, shape) in store.SCHEMAS["fit"].items():
        assert fit[col].dtype == dtype and fit[col].shape[1:] == shape, col
    for col, (dtype, shape) in store.SCHEMAS["collisions"].items():
        assert coll[col].dtype == dtype, col
    np.testing.assert_allclose(np.sort(coll["frame"]), np.sort([40.5 + 7 * i + 3 * i for i in range(4)]), atol=0.5)
    assert fit.attrs["stage"] == "fit" and fit.attrs["fit_kink_cost"] == FitParams().kink_cost
    assert fit.attrs["fit_max_gap"] == 10 and np.all(np.asarray(fit.attrs["fit_noise_scale"]) == 1.0)
    g = np.asarray(fit.attrs["residual_noise_scale"])
    assert g.shape == (3,) and np.all((g > 0.7) & (g < 1.2)) and s["residual_noise_scale"] == list(g)
    assert coll.attrs["collision_wall_tol"] == 2.5e-3


def test_workers_give_identical_tables():
    rods = rods_table(n_rods=6, seed=10)
    f1, c1 = fit_rods(rods, mixture(), workers=1)
    f2, c2 = fit_rods(rods, mixture(), workers=2)
    for col in f1.columns:
        np.testing.assert_array_equal(f1[col], f2[col])
    for col in c1.columns:
        np.testing.assert_array_equal(c1[col], c2[col])


def test_batch_api_gives_the_tables_of_fit_rods():
    """tracks_of → fit_batch on any split of the tracks → assemble is fit_rods (what the pipeline's cluster fit
    does); track_data carries the measured centres (NaN on missing frames) for the partner completion."""
    rods = rods_table(n_rods=5, seed=3)
    rods = rods.select(np.arange(len(rods)) % 17 != 5)                 # a few missing frames
    tracks = fit_mod.tracks_of(rods)
    assert [t[0] for t in tracks] == [0, 1, 2, 3, 4] and [t[1] for t in tracks] == [1, 2, 1, 2, 1]
    prm = FitParams()
    results = fit_mod.fit_batch(tracks[3:], FPS, prm) + fit_mod.fit_batch(tracks[:3], FPS, prm)
    results.sort(key=lambda r: r[0])
    fit, coll = fit_mod.assemble(results, mixture(), params=prm)
    f0, c0 = fit_rods(rods, mixture(), params=prm)
    for a, b in ((fit, f0), (coll, c0)):
        assert list(a.columns) == list(b.columns)
        for col in a.columns:
            np.testing.assert_array_equal(a[col], b[col])
    td = fit_mod.track_data(results)
    assert sorted(td) == [0, 1, 2, 3, 4]
    _, _, fr, p1, p2 = tracks[2]
    d = td[2]
    np.testing.assert_array_equal(d.frames, np.arange(fr[0], fr[-1] + 1))
    seen = np.isin(d.frames, fr)
    assert not seen.all() and np.all(np.isnan(d.observed[~seen]))
    np.testing.assert_allclose(d.observed[seen], (p1 + p2) / 2)
    assert d.rodtype == 1 and np.array_equal(d.knots, results[2][2].kink_frames)


def test_untracked_rows_are_ignored_and_untracked_files_refused(tmp_path):
    rods = rods_table(n_rods=2)
    rods.columns["particle"][:10] = -1
    fit, _ = fit_rods(rods, mixture())
    assert np.all(fit["particle"] >= 0) and set(np.unique(fit["particle"])) == {0, 1}
    path = tmp_path / "untracked.h5"
    r = rods_table(n_rods=1)
    r.columns["particle"][:] = -1
    store.create(path, mixture(), tables={"rods": r})
    with pytest.raises(FitError, match="no tracked rows"):
        fit_file(path)


def test_cli_fit_and_its_errors(exp_file, tmp_path, capsys):
    assert main(["fit", str(exp_file), "-q", "--solver", "fast", "--workers", "2"]) == 0
    before = store.read_table(exp_file, "fit")
    # bad options: one line, exit code 2, the file untouched
    assert main(["fit", str(exp_file), "-q", "--kink-cost", "-3"]) == 2
    assert "kink_cost" in capsys.readouterr().err
    after = store.read_table(exp_file, "fit")
    np.testing.assert_array_equal(before["velocity"], after["velocity"])
    assert main(["fit", str(tmp_path / "missing.h5"), "-q"]) == 2
    for bad in (["--noise-scale", "1,2"], ["--noise-scale", "x"], ["--noise-scale", "-1"], ["--max-gap", "-2"],
                ["--jump-ratio", "-1"], ["--excursion-ratio", "nan"]):
        with pytest.raises(SystemExit) if bad[1] in ("1,2", "x") else contextlib.nullcontext():
            assert main(["fit", str(exp_file), "-q", *bad]) == 2
    np.testing.assert_array_equal(before["velocity"], store.read_table(exp_file, "fit")["velocity"])
    assert main(["fit", str(exp_file), "-q", "--noise-scale", "1,2,2", "--max-gap", "5"]) == 0
    assert list(store.read_table(exp_file, "fit").attrs["fit_noise_scale"]) == [1.0, 2.0, 2.0]
    assert main(["fit", str(exp_file), "-q", "--jump-ratio", "0", "--excursion-ratio", "6"]) == 0
    attrs = store.read_table(exp_file, "fit").attrs
    assert attrs["fit_jump_ratio"] == 0.0 and attrs["fit_excursion_ratio"] == 6.0
    assert attrs["fit_correlated_noise"] is True
    assert main(["fit", str(exp_file), "-q", "--white-noise", "--length-tolerance", "0"]) == 0
    attrs = store.read_table(exp_file, "fit").attrs
    assert not attrs["fit_correlated_noise"] and math.isnan(attrs["length_noise_scale"])
    assert attrs["fit_length_tolerance"] == 0.0
    # hand-corrected /collisions are kept unless --force
    coll = store.read_table(exp_file, "collisions")
    coll.attrs["corrected"] = True
    store.write_table(exp_file, "collisions", coll, force=True)
    assert main(["fit", str(exp_file), "-q"]) == 2
    assert "corrected" in capsys.readouterr().err
    assert main(["fit", str(exp_file), "-q", "--force"]) == 0
    assert not store.read_table(exp_file, "collisions").attrs.get("corrected", False)
