"""The fit stage on DEM trajectories (simulate.dem) with 0.1–0.3 mm endpoint noise, scored by the metrics of
tracker.evaluate: centre velocity away from collisions, collision precision / recall / F1 per kind within
±2 frames, wall/particle confusion, partners; missing frames; the fast and cvxpy solvers on DEM tracks.

The drop: 48 rods of the mixture (12 thin + 12 thick coloured, the rest black) in a 7 × 5 × 5 cm box, the x
walls vibrating for 0.1 s, 1 s in all (101 frames), seed 5. Every rod is given to the fitter as a track (the
truth states plus Gaussian endpoint noise), so particle events can find their partners.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracker import trendfilter as tf
from tracker.collisions import CollisionParams
from tracker.config import Box, Excitation, mixture
from tracker.evaluate import collision_frames, collision_metrics, truth_events, velocity_metrics
from tracker.fit import fit_rods
from tracker.store import Table

dem = pytest.importorskip("simulate.dem", reason="the DEM (simulate.dem) is not built yet")


@pytest.fixture(scope="module")
def drop():
    exp = mixture().with_counts(48).replace(
        box=Box(0.07, 0.05, 0.05), excitation=Excitation(axis=0, amplitude=2.4e-3, frequency=30.0, duration=0.1))
    res = dem.simulate_drop(exp, duration=1.0, seed=5, init_speed=0.3)
    states = res.tables["truth/states"]
    events = truth_events(res.tables["truth/collisions"], fps=res.experiment.fps)
    return res.experiment, states, events


def noisy_rods(exp, states, noise, seed=0, drop_frac=0.0):
    """Truth states → /rods rows with endpoint noise (m); drop_frac of the rows (and a 6-frame gap per rod)
    missing."""
    rng = np.random.default_rng(seed)
    ell = np.array([r.length for r in exp.rod_types])[states["rodtype"] - 1]
    half = (ell / 2)[:, None] * states["axis"]
    p1 = states["center"] - half + rng.normal(size=half.shape) * noise
    p2 = states["center"] + half + rng.normal(size=half.shape) * noise
    keep = np.ones(len(states), bool)
    if drop_frac:
        keep = rng.random(len(states)) > drop_frac
        f = states["frame"]
        gap0 = 20 + 7 * (states["particle"] % 8)
        keep &= ~((f >= gap0) & (f < gap0 + 6))
        keep |= (f == f.min()) | (f == f.max())
    return Table({"frame": states["frame"], "particle": states["particle"], "rodtype": states["rodtype"],
                  "p1": p1, "p2": p2}).select(keep)


def score(exp, states, events, fit, coll):
    ident = {int(p): int(p) for p in np.unique(states["particle"])}
    last = int(states["frame"].max())
    # ±2 frames around every true collision of a rod are left out of the velocity error
    vm = velocity_metrics(fit, states, ident, exclude=collision_frames(events, tol_frames=2.0))
    # events need data on both sides: truth events in frames 3 … last − 3 are scored, detections in
    # 1 … last − 1 except those that only a truth event outside the scored frames explains (same rod within
    # ±2 frames, none inside): the drop starts with a burst of collisions in frames 0 … 3, and their correct
    # detections are neither hits nor false positives
    det = coll.select((coll["frame"] >= 1) & (coll["frame"] <= last - 1))
    det = det.select(~_explained_outside(det, events, (3, last - 3), 2.0))
    cm = collision_metrics(det, events, ident, frames=(3, last - 3))
    return vm, cm


def _explained_outside(det, events, frames, tol):
    """Detections within ±tol frames of a truth event of their rod outside `frames` and of none inside."""
    inside = (events["frame"] >= frames[0]) & (events["frame"] <= frames[1])
    near = (det["particle"][:, None] == events["particle"][None, :]) & (
        np.abs(det["frame"][:, None] - events["frame"][None, :]) <= tol)
    return np.any(near & ~inside[None, :], axis=1) & ~np.any(near & inside[None, :], axis=1)


def test_explained_outside():
    ev = Table({"frame": np.array([1.0, 5.0, 50.0]), "particle": np.array([0, 0, 1])})
    det = Table({"frame": np.array([2.0, 3.5, 2.0, 49.0, 99.0]), "particle": np.array([0, 0, 1, 1, 1])})
    np.testing.assert_array_equal(_explained_outside(det, ev, (3, 97), 2.0), [True, False, False, False, False])


@pytest.fixture(scope="module")
def fitted(drop):
    exp, states, events = drop
    out = {}
    for noise in (1e-4, 2e-4, 3e-4):
        fit, coll = fit_rods(noisy_rods(exp, states, noise), exp)
        out[noise] = (fit, coll, *score(exp, states, events, fit, coll))
    return out


@pytest.mark.parametrize("noise", [1e-4, 2e-4, 3e-4])
def test_white_noise_is_fitted_as_white(fitted, noise):
    """The stage's noise factor from the rod lengths (`FitParams.correlated_noise`) reads the simulator's white
    endpoint noise as white (0.90–1.09 over the draws measured): the drop is fitted at noise scale 1."""
    fit = fitted[noise][0]
    assert 0.85 < fit.attrs["length_noise_scale"] < 1.15
    assert fit.attrs["noise_scale_used"] == [1.0, 1.0, 1.0] and fit.attrs["omega_noise_scale_used"] == 1.0


@pytest.mark.parametrize("noise", [1e-4, 2e-4, 3e-4])
def test_centre_velocity_error_away_from_collisions(fitted, noise):
    _, _, vm, _ = fitted[noise]
    print(f"noise {noise * 1e3:.1f} mm: velocity RMSE {vm.velocity_rmse:.4f} of the mean speed "
          f"{vm.mean_speed:.3f} m/s over {vm.n} rows")
    assert vm.n > 2500
    assert vm.velocity_rmse <= 0.03


@pytest.mark.parametrize("noise", [1e-4, 2e-4, 3e-4])
def test_collisions_against_truth(fitted, noise):
    """Measured floors (see docs/trajectories.md); the issue's target F1 ≥ 0.9 is the test below."""
    _, _, _, cm = fitted[noise]
    print(f"noise {noise * 1e3:.1f} mm: {cm}")
    assert cm.n_truth_particle > 150 and cm.n_truth_wall > 200
    assert cm.confusion <= 0.05
    assert cm.particle_precision >= 0.9 and cm.wall_precision >= 0.95
    assert cm.particle_f1 >= 0.82 and cm.wall_f1 >= 0.885
    assert cm.confusion <= 0.02


def test_wall_f1_target_at_low_noise(fitted):
    """The issue's wall target F1 ≥ 0.9 is met at 0.1 mm (0.936; 0.911 at 0.2 mm, 0.889 at 0.3 mm)."""
    _, _, _, cm = fitted[1e-4]
    assert cm.wall_f1 >= 0.9


def test_collision_f1_target(fitted):
    """The issue's target F1 ≥ 0.9 for particle and wall collisions: met at 0.2 mm (particle 0.907, wall 0.911;
    with this noise draw: over draws 0–3 the particle F1 at 0.2 mm is 0.872–0.912, see the strict xfail below)
    and at 0.1 mm (0.922, 0.936), not at 0.3 mm (docs/trajectories.md)."""
    for noise in (1e-4, 2e-4):
        _, _, _, cm = fitted[noise]
        assert cm.particle_f1 >= 0.9 and cm.wall_f1 >= 0.9, noise


@pytest.fixture(scope="module")
def batches(drop):
    """The fitted tracks (`fit_batch`) of noise draws 1–3 per (noise, seed), for the draws and the A/B tests of
    single collision steps (`assemble` with other `CollisionParams`)."""
    from tracker.fit import FitParams, fit_batch, tracks_of

    exp, states, _ = drop
    return {(noise, seed): fit_batch(tracks_of(noisy_rods(exp, states, noise, seed=seed)), exp.fps, FitParams())
            for noise in (1e-4, 2e-4, 3e-4) for seed in (1, 2, 3)}


def test_no_jump_or_excursion_on_the_dem_drop(batches):
    """Real motion is never taken for a measurement error (`FitParams.jump_ratio`, `excursion_ratio`): on noise
    draws 1–3 of every noise level no frame of the 48 rods is left out and no track is split, though the drop
    is dense (a collision every few frames per rod, 0.3 m/s at the start)."""
    for key, res in batches.items():
        for _, _, f in res:
            assert f.observed.all() and f.splits is None, key


@pytest.fixture(scope="module")
def draws(drop, fitted, batches):
    """Collision scores of noise draws 0–3 (draw 0 is `fitted`'s) per noise level."""
    from tracker.fit import assemble

    exp, states, events = drop
    out = {}
    for noise in (1e-4, 2e-4, 3e-4):
        out[noise] = [fitted[noise][3]]
        for seed in (1, 2, 3):
            fit, coll = assemble(batches[(noise, seed)], exp)
            out[noise].append(score(exp, states, events, fit, coll)[1])
    return out


def test_collision_scores_over_noise_draws(draws):
    """Measured over noise draws 0–3 (docs/trajectories.md): the target F1 ≥ 0.9 holds for particle and wall
    collisions on every draw at 0.1 mm (particle 0.919–0.939, wall 0.930–0.944); mean particle F1 0.892 at
    0.2 mm and 0.857 at 0.3 mm, wall 0.905 and 0.891; confusion ≤ 3.1 % on every draw (0.84–3.07 %; the issue asks
    ≤ 5 %)."""
    for cm in draws[1e-4]:
        assert cm.particle_f1 >= 0.9 and cm.wall_f1 >= 0.9
    for noise, pf, wf in ((2e-4, 0.888, 0.90), (3e-4, 0.852, 0.885)):
        print(noise, [f"{cm.particle_f1:.3f}/{cm.wall_f1:.3f}" for cm in draws[noise]])
        assert np.mean([cm.particle_f1 for cm in draws[noise]]) >= pf, noise
        assert np.mean([cm.wall_f1 for cm in draws[noise]]) >= wf, noise
    assert max(cm.confusion for d in draws.values() for cm in d) <= 0.031


@pytest.mark.xfail(strict=True, reason="issue 8 target not met at 0.2 mm on every noise draw: particle F1 "
                   "0.872-0.912 (mean 0.892), wall 0.896-0.911 (docs/trajectories.md, Shortfalls)")
def test_collision_f1_target_on_every_draw_at_0_2_mm(draws):
    for cm in draws[2e-4]:
        assert cm.particle_f1 >= 0.9 and cm.wall_f1 >= 0.9


@pytest.mark.xfail(strict=True, reason="issue 8 target not met at 0.3 mm: particle F1 0.849-0.866 (mean 0.857), "
                   "wall 0.889-0.893 over noise draws 0-3 (docs/trajectories.md, Shortfalls)")
def test_collision_f1_target_at_0_3_mm(draws):
    for cm in draws[3e-4]:
        assert cm.particle_f1 >= 0.9 and cm.wall_f1 >= 0.9


def test_partner_completion_raises_particle_recall(drop):
    """The partner completion (`CollisionParams.complete_partners`, `probe_z`) finds particle collisions one
    kink could not pair: at 0.2 mm particle F1 0.879 → 0.900 (recall 0.817 → 0.854) at the same precision
    (0.950 → 0.952) and confusion."""
    exp, states, events = drop
    rods = noisy_rods(exp, states, 2e-4)
    fit, coll = fit_rods(rods, exp, collision_params=CollisionParams(complete_partners=False, probe_z=0.0))
    _, off = score(exp, states, events, fit, coll)
    fit, coll = fit_rods(rods, exp)
    _, on = score(exp, states, events, fit, coll)
    print(f"completion off: {off}\ncompletion on: {on}")
    assert on.particle_recall >= off.particle_recall + 0.03
    assert on.particle_precision >= off.particle_precision - 0.005
    assert on.confusion <= off.confusion + 0.002
    assert on.wall_f1 >= off.wall_f1 - 0.002


def test_partners_of_particle_collisions(fitted, drop):
    """Events paired by the classifier name the rod the truth says they hit."""
    _, states, events = drop
    _, coll, _, _ = fitted[2e-4]
    known = np.flatnonzero((coll["kind"] == 0) & (coll["partner"] >= 0))
    ok = 0
    for i in known:
        t = events.select((events["particle"] == coll["particle"][i]) & (events["kind"] == 0)
                          & (np.abs(events["frame"] - coll["frame"][i]) <= 2))
        ok += int(coll["partner"][i] in set(t["partner"].tolist()))
    print(f"{len(known)} paired events, {ok} with the true partner")
    assert len(known) >= 80
    assert ok / len(known) >= 0.9
    # pairs are symmetric
    for i in known:
        j = np.flatnonzero((coll["particle"] == coll["partner"][i]) & (coll["partner"] == coll["particle"][i])
                           & (np.abs(coll["frame"] - coll["frame"][i]) <= CollisionParams().time_tol))
        assert len(j) >= 1      # two rods may collide twice within time_tol


def test_missing_frames(drop, fitted):
    """12 % of the rows and a 6-frame gap per rod missing: every frame still gets a fit, the velocity error
    stays within the target and the collision scores within a few points of the full data (particle F1 0.80
    against 0.88: an event in a gap has no observed axis)."""
    exp, states, events = drop
    rods = noisy_rods(exp, states, 2e-4, drop_frac=0.12)
    assert len(rods) < 0.85 * len(states)
    fit, coll = fit_rods(rods, exp)
    assert len(fit) == len(states)
    assert np.all(np.isfinite(fit["velocity"])) and np.all(np.isfinite(fit["center"]))
    vm, cm = score(exp, states, events, fit, coll)
    _, _, vm0, cm0 = fitted[2e-4]
    print(f"missing frames: velocity RMSE {vm.velocity_rmse:.4f}, {cm}")
    assert vm.velocity_rmse <= 0.03
    assert cm.particle_f1 >= cm0.particle_f1 - 0.09 and cm.wall_f1 >= cm0.wall_f1 - 0.06
    assert cm.particle_f1 >= 0.78 and cm.wall_f1 >= 0.85


def test_fast_and_cvxpy_agree_on_dem_tracks(drop):
    """Centre tracks of the drop in noise units: one solve (objective gap, kink sets) and the whole reweighted
    fit (raw kinks, knots) are the same with both solvers."""
    exp, states, _ = drop
    rods = noisy_rods(exp, states, 2e-4)
    for pid in (0, 7, 19, 30, 41):
        r = rods.select(rods["particle"] == pid)
        y = (r["p1"] + r["p2"]) / 2
        ys = (y - y.mean(axis=0)) / tf.noise_level(y)
        w = np.random.default_rng(pid).uniform(0.3, 3.0, len(y) - 2)
        xf = tf.trend_filter(ys, lam=6.0, weights=w, solver="fast")
        xc = tf.trend_filter(ys, lam=6.0, weights=w, solver="cvxpy")
        of = tf.objective(ys, xf, lam=6.0, weights=w)
        oc = tf.objective(ys, xc, lam=6.0, weights=w)
        assert abs(of - oc) / oc < 1e-6, pid
        np.testing.assert_array_equal(tf.kink_indices(xf, tol=1e-4), tf.kink_indices(xc, tol=1e-4))
        ff = tf.fit_trend(y, kink_cost=6.0, solver="fast")
        fc = tf.fit_trend(y, kink_cost=6.0, solver="cvxpy")
        np.testing.assert_array_equal(ff.raw_kinks, fc.raw_kinks)
        np.testing.assert_allclose(ff.knots, fc.knots, atol=1e-6)


def test_wall_probe_raises_particle_recall(drop, batches):
    """The wall probe (`CollisionParams.wall_probe_gain`; the pair scan off in both arms): a rod at contact with
    a wall event's rod that shows a kink away from it at that time was hit by it. On noise draw 2 particle
    recall 0.805 → 0.817 at 0.2 mm and 0.780 → 0.793 at 0.3 mm (two true rows each), precision not lower, wall
    F1 and confusion unchanged (over draws 0–3 mean particle F1 +0.004 at 0.2 and 0.3 mm, nothing at 0.1 mm;
    with the pair scan on, +0.002 / +0.004 at 0.2 / 0.3 mm)."""
    from tracker.fit import assemble

    exp, states, events = drop
    for noise in (2e-4, 3e-4):
        res = batches[(noise, 2)]
        fit, coll = assemble(res, exp, collision_params=CollisionParams(wall_probe_gain=0.0, pair_scan_z=0.0))
        _, off = score(exp, states, events, fit, coll)
        fit, coll = assemble(res, exp, collision_params=CollisionParams(pair_scan_z=0.0))
        _, on = score(exp, states, events, fit, coll)
        print(f"{noise * 1e3:.1f} mm: wall probe off {off}\n  on {on}")
        assert on.particle_recall >= off.particle_recall + 0.01, noise
        assert on.particle_precision >= off.particle_precision
        assert on.wall_f1 == off.wall_f1 and on.confusion <= off.confusion + 1e-12


def test_pair_scan_raises_particle_recall(drop, batches):
    """The joint pair-impulse scan (`CollisionParams.pair_scan_z`): two rods at contact, neither with an event,
    whose measured centres show one impulse pushing them apart. Particle recall 0.817 → 0.829 at 0.2 mm on noise
    draw 2, 0.793 → 0.805 at 0.3 mm on draw 3 (two true rows each), precision not lower, wall F1 unchanged,
    confusion not higher (over draws 0–3 mean particle F1 +0.000 / +0.004 / +0.002 at 0.1 / 0.2 / 0.3 mm). At
    0.1 mm on draw 2 it adds nothing since the fit windows end at a rod's event and row times too (before, a
    true pair whose rod has a probe row 3.7 frames after it: its window between the two holds 7 frames, fewer
    than 8)."""
    from tracker.fit import assemble

    exp, states, events = drop
    for noise, seed in ((1e-4, 2), (2e-4, 2), (3e-4, 3)):
        fit, coll = assemble(batches[(noise, seed)], exp, collision_params=CollisionParams(pair_scan_z=0.0))
        _, off = score(exp, states, events, fit, coll)
        fit, coll = assemble(batches[(noise, seed)], exp)
        _, on = score(exp, states, events, fit, coll)
        print(f"{noise * 1e3:.1f} mm, draw {seed}: pair scan off {off}\n  on {on}")
        if noise > 1e-4:
            assert on.particle_recall >= off.particle_recall + 0.01, noise
        else:
            assert on.particle_recall == off.particle_recall
        assert on.particle_precision >= off.particle_precision
        assert on.wall_f1 == off.wall_f1 and on.confusion <= off.confusion + 1e-12


def test_wall_pairs_raise_particle_recall(drop, batches):
    """Wall pairs (`CollisionParams.wall_pair_cos`): two wall hits of rods 2-2.5 mm apart whose relative velocity
    change pushes them apart are a collision of the two as well. One true pair (two rows) each at 0.1 mm on
    noise draw 1 (recall 0.896 → 0.909) and 0.2 mm on draw 1 (0.841 → 0.854), precision not lower, wall F1
    unchanged, confusion not higher (over draws 0–3 mean particle F1 +0.0018 / +0.0018 / +0.0020 at 0.1 / 0.2 /
    0.3 mm; at 0.3 mm the pair is on draw 0, recall 0.756 → 0.768)."""
    from tracker.fit import assemble

    exp, states, events = drop
    for noise, seed in ((1e-4, 1), (2e-4, 1)):
        fit, coll = assemble(batches[(noise, seed)], exp, collision_params=CollisionParams(wall_pair_cos=2.0))
        _, off = score(exp, states, events, fit, coll)
        fit, coll = assemble(batches[(noise, seed)], exp)
        _, on = score(exp, states, events, fit, coll)
        assert on.particle_recall >= off.particle_recall + 0.01, noise
        assert on.particle_precision >= off.particle_precision
        assert on.wall_f1 == off.wall_f1 and on.confusion <= off.confusion + 1e-12


def test_dating_by_the_partner_raises_particle_f1(drop, batches):
    """`CollisionParams.date_by_partner`: a particle row on a kink that also stands for a wall hit or another rod
    takes the time of its partner's kink. The same rows, fewer of them more than 2 frames from their truth: at
    0.3 mm on noise draw 2 particle recall 0.793 → 0.805 and precision 0.922 → 0.936, on draw 3 0.805 → 0.811 and
    0.917 → 0.924; wall F1 unchanged, confusion not higher (over draws 0–3 mean particle F1 +0.000 / +0.0016 /
    +0.0065 at 0.1 / 0.2 / 0.3 mm; the whole drop −0.0008 to +0.0019)."""
    from tracker.fit import assemble

    exp, states, events = drop
    for seed in (2, 3):
        fit, off_coll = assemble(batches[(3e-4, seed)], exp, collision_params=CollisionParams(date_by_partner=False))
        _, off = score(exp, states, events, fit, off_coll)
        fit, on_coll = assemble(batches[(3e-4, seed)], exp)
        _, on = score(exp, states, events, fit, on_coll)
        assert len(on_coll) == len(off_coll)
        assert on.particle_recall >= off.particle_recall + 0.005 and on.particle_precision >= off.particle_precision
        assert on.wall_f1 == off.wall_f1 and on.confusion <= off.confusion + 1e-12


def test_second_wall_raises_wall_f1(drop):
    """Edges and corners (`CollisionParams.second_wall_angle`): a wall hit whose rod touches a wall of another
    axis too, its velocity change pointing away from that wall as well, is a collision with both. On noise draw
    0 wall F1 0.925 → 0.936, 0.902 → 0.911, 0.880 → 0.889 at 0.1 / 0.2 / 0.3 mm (recall +0.018 to +0.023),
    particle scores unchanged, confusion not higher."""
    from tracker.fit import FitParams, assemble, fit_batch, tracks_of

    exp, states, events = drop
    for noise in (1e-4, 2e-4, 3e-4):
        res = fit_batch(tracks_of(noisy_rods(exp, states, noise)), exp.fps, FitParams())
        fit, coll = assemble(res, exp, collision_params=CollisionParams(second_wall_angle=0.0))
        _, off = score(exp, states, events, fit, coll)
        fit, coll = assemble(res, exp)
        _, on = score(exp, states, events, fit, coll)
        print(f"{noise * 1e3:.1f} mm: second wall off {off}\n  on {on}")
        assert on.wall_f1 >= off.wall_f1 + 0.008 and on.wall_recall >= off.wall_recall + 0.015, noise
        assert on.particle_f1 == off.particle_f1 and on.confusion <= off.confusion
