"""Linking (tracker.link) against drops simulated by the DEM, projected into the two cameras and triangulated.

Truth comes from `simulate.dem` (Hertz–Mindlin spherocylinders: real contacts between rods of the real
shapes, black rods included, vibrating walls). Each truth rod is projected into the default rig, its endpoint
pixels get 3 px of noise (≈ 0.3 mm per coordinate along the viewing directions) and it is triangulated with
`reconstruct.triangulate.triangulate_rod`, endpoint pairing between the views included
(`tests.tracker.link_standin.observe_stereo`). The drops are short so that the file runs in seconds: a
softer Young modulus (3e8 Pa instead of 2.6e9 Pa) stretches a contact from ~0.05 to ~0.12 ms, still far
below a frame, so the motion seen at 100 fps is the same while the DEM takes 3× fewer steps.

IDF1 "on the well-reconstructed rods" scores against the truth rows whose triangulated rod lies within the
metric's 2 mm gate of the truth rod: a rod that two-view reconstruction got wrong (a wrong endpoint pairing,
~1 % of the rows at 3 px) can be matched to no truth rod whatever the linker does, and counting it caps
IDF1 below 0.99. The IDF1 against all truth is checked against that cap. The 900-frame figures on a whole
DEM drop of the mixture are in docs/tracking.md (the DEM needs minutes for it, too long for a test).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.tracker.link_standin import make_rig, observe_stereo, rod_lengths
from tracker.config import Box, Excitation, Group, mixture
from tracker.evaluate import rod_distance, tracking_metrics, truth_endpoints
from tracker.link import link_rods, pairing_alternatives, single_view_rays
from tracker.store import Table

dem = pytest.importorskip("simulate.dem", reason="the DEM (simulate.dem) is not built yet")

FPS = 100.0
YOUNG = 3e8
LENGTHS = rod_lengths(mixture())
TRACKED = list(mixture().palette.tracked)


def tracked_states(res) -> Table:
    st = res.tables["truth/states"]
    return st.select(np.isin(st["color"], TRACKED))


def same_colour_contacts(res, states: Table) -> int:
    """Rod–rod contacts of two tracked rods of one colour in the DEM's collision table."""
    col = res.tables["truth/collisions"]
    colour = dict(zip(states["particle"].tolist(), states["color"].tolist(), strict=False))
    rr = col["j"] >= 0
    return sum(1 for i, j in zip(col["i"][rr].tolist(), col["j"][rr].tolist(), strict=True)
               if i in colour and j in colour and colour[i] == colour[j])


@pytest.fixture(scope="module")
def mixture_drop():
    """The mixture preset (384 rods, 96 tracked, 11.2 × 8 × 8 cm, walls vibrating) for 0.5 s, fast start."""
    res = dem.simulate_drop(mixture(), duration=0.5, seed=1, init_speed=0.3, young=YOUNG)
    return res, tracked_states(res)


@pytest.fixture(scope="module")
def dense_drop():
    """A stress case: 4 colours × 8 rods and 16 black rods in a 5 × 3.6 × 3.6 cm box, vibrated for 1 s and
    cooling for 0.5 s: ~6× the same-colour encounters per rod of the mixture."""
    base = mixture()
    pal = base.palette
    black = pal.index("black")
    t = TRACKED
    comp = (Group(1, t[0], 8), Group(1, t[1], 8), Group(2, t[4], 8), Group(2, t[5], 8), Group(1, black, 8),
            Group(2, black, 8))
    exp = base.replace(composition=comp, box=Box(0.05, 0.036, 0.036), cooling_start_frame=100,
                       excitation=Excitation(axis=0, amplitude=2.4e-3, frequency=30.0, duration=1.0))
    res = dem.simulate_drop(exp, duration=1.5, seed=1, init_speed=0.3, young=YOUNG)
    return res, tracked_states(res)


def reconstruction_error(rods: Table, states: Table) -> np.ndarray:
    """Symmetric endpoint distance of each row of `rods` from its own truth rod, m (NaN for single-view)."""
    key = states["frame"].astype(np.int64) * 100000 + states["particle"]
    order = np.argsort(key)
    idx = order[np.searchsorted(key[order], rods["frame"].astype(np.int64) * 100000 + rods["truth"])]
    t1, t2 = truth_endpoints(states.select(idx), LENGTHS)
    return rod_distance(rods["p1"], rods["p2"], t1, t2)


def well_reconstructed(states: Table, rods: Table, linked: Table) -> tuple[Table, Table]:
    """The linked rows within 2 mm of their truth rod, and the truth rows they stand for."""
    good = reconstruction_error(rods, states) <= 2e-3
    key = rods["frame"][good].astype(np.int64) * 100000 + rods["truth"][good]
    truth = states.select(np.isin(states["frame"].astype(np.int64) * 100000 + states["particle"], key))
    return linked.select(good), truth


def continuous_order(linked: Table) -> bool:
    ok = (linked["particle"] >= 0) & np.all(np.isfinite(linked["p1"]), axis=1)
    t = linked.select(ok).sort("particle", "frame")
    u = t["p2"] - t["p1"]
    same = t["particle"][1:] == t["particle"][:-1]
    return bool(np.all(np.sum(u[1:] * u[:-1], axis=1)[same] > 0))


def test_observation_has_the_noise_of_the_brief(mixture_drop):
    # 3 px per pixel coordinate through triangulation: ≈ 0.3 mm per coordinate, i.e. a symmetric endpoint
    # error of ≈ 0.45 mm (the mean norm of a 3-D Gaussian endpoint error), plus ~1 % of wrong pairings
    _, states = mixture_drop
    rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, seed=3)
    err = reconstruction_error(rods, states)
    assert 0.35e-3 < np.median(err) < 0.6e-3
    assert 0.002 < np.mean(err > 2e-3) < 0.03


def test_mixture_drop_no_identity_switch(mixture_drop):
    res, states = mixture_drop
    rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, seed=3)
    linked, summary = link_rods(rods, fps=FPS)
    m = tracking_metrics(linked, states, LENGTHS)
    assert m.id_switches == 0
    assert summary.n_tracks == 96 and summary.n_linked == len(rods)
    assert summary.mean_track_length == 51
    good, truth = well_reconstructed(states, rods, linked)
    assert tracking_metrics(good, truth, LENGTHS).idf1 == pytest.approx(1.0, abs=1e-4)
    assert continuous_order(linked)
    assert same_colour_contacts(res, states) >= 3  # same-colour rods did touch


@pytest.mark.parametrize("missing, idf1_min", [(0.02, 0.99), (0.05, 0.98)])
def test_mixture_drop_missing_rods(mixture_drop, missing, idf1_min):
    _, states = mixture_drop
    rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, drop=missing, seed=4)
    linked, summary = link_rods(rods, fps=FPS, memory=5)
    good, truth = well_reconstructed(states, rods, linked)
    m = tracking_metrics(good, truth, LENGTHS)
    assert m.idf1 >= idf1_min
    assert m.id_switches == 0
    assert summary.n_tracks == 96  # no track broken in two
    t = rods.sort("truth", "frame")
    n_gaps = np.sum((t["truth"][1:] == t["truth"][:-1]) & (np.diff(t["frame"]) > 1))
    assert n_gaps > 0 and summary.gaps_closed == n_gaps
    # against all truth: missing rods and the wrongly paired ones are lost, nothing else
    full = tracking_metrics(linked, states, LENGTHS)
    n_good = len(good)
    assert full.idf1 >= 2 * n_good / (len(states) + len(rods)) - 2e-3
    assert continuous_order(linked)


def test_dense_drop_stress(dense_drop):
    # 55 same-colour contacts in 1.5 s at 0.1–0.5 m/s; rods turn by up to a radian per frame at 100 fps
    res, states = dense_drop
    assert same_colour_contacts(res, states) >= 40
    rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, seed=3)
    linked, summary = link_rods(rods, fps=FPS)
    m = tracking_metrics(linked, states, LENGTHS)
    assert summary.n_tracks == 32
    assert m.id_switches <= 2  # measured 0 (docs/tracking.md: 0–6 over other DEM and noise seeds)
    good, truth = well_reconstructed(states, rods, linked)
    assert tracking_metrics(good, truth, LENGTHS).idf1 >= 0.97
    assert continuous_order(linked)


def test_dense_drop_single_view_rods(dense_drop):
    _, states = dense_drop
    rig = make_rig()
    rods, dets = observe_stereo(states, LENGTHS, px_noise=3.0, single_view=0.05, rig=rig, seed=5)
    linked, summary = link_rods(rods, fps=FPS, rays=single_view_rays(rods, dets, rig))
    sv = ~np.isfinite(rods["p1"][:, 0])
    assert summary.single_view_linked >= 0.97 * sv.sum()
    assert summary.n_tracks == 32
    good, truth = well_reconstructed(states, rods, linked)
    assert tracking_metrics(good, truth, LENGTHS).idf1 >= 0.95


# --------------------------------------------------------------------------------------------------------
# constructed collisions of two same-colour rods, simulated by the DEM
# --------------------------------------------------------------------------------------------------------
def _quat_to(axis) -> np.ndarray:
    """Quaternion (w, x, y, z) turning body z onto the unit vector `axis`."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ a)
    if c < -1 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    v = np.cross(z, a)
    q = np.array([1 + c, *v])
    return q / np.linalg.norm(q)


def two_rod_collision(*, speed: float, angle: float, spin: float, offset: float, rodtype: int = 1) -> Table:
    """Two rods of one colour shot at each other along x, meeting at the box centre after 4 cm of flight
    (at most 20 frames), followed for 20 frames more.

    Their axes lean 50° from x (a rod normal to x would lie in an epipolar plane of the default rig, where
    two views cannot tell which endpoints pair up), turned by `angle` against each other about x; `offset`
    shifts rod B along z (0: centres collide); both spin at `spin` rad/s about x.
    """
    base = mixture()
    red = base.palette.index("red")
    exp = base.replace(composition=(Group(rodtype, red, 2),), excitation=Excitation(amplitude=0.0, duration=0.0),
                       cooling_start_frame=0)
    sim = dem.Simulation(exp, seed=0, init_speed=0.0, young=YOUNG)
    t_meet = min(0.2, 0.04 / speed)
    gap = speed * t_meet + 1e-3  # each rod flies `gap` − 1 mm before it reaches the other's axis
    pos = np.array([[-gap, 0.0, 0.0], [gap, 0.0, offset]])
    lean = np.radians(50.0)
    quat = np.array([_quat_to([np.cos(lean), np.sin(lean) * np.cos(phi), np.sin(lean) * np.sin(phi)])
                     for phi in (0.4, 0.4 + angle)])
    sim.set_state(pos=pos, quat=quat, vel=np.array([[speed, 0, 0], [-speed, 0, 0]]),
                  omega=np.array([[spin, 0.0, 0.0], [-spin, 0.0, 0.0]]))
    sim.run_frames(int(round(t_meet * FPS)) + 20)
    tabs = sim.tables()
    return tabs["truth/states"], tabs["truth/collisions"]


@pytest.mark.parametrize("speed, angle, spin, offset", [
    (0.3, np.pi / 2, 0.0, 0.0),  # crossed rods, head on: they bounce back
    (0.3, np.pi / 9, 0.0, 0.0),  # nearly parallel rods, head on
    (0.1, np.pi / 3, 40.0, 0.0),  # slow, spinning
    (0.6, np.pi / 4, 40.0, 2e-3),  # fast, spinning, a glancing contact
    (0.3, np.pi / 2, 0.0, 2e-3),  # a glancing contact
    (0.3, np.pi / 6, 20.0, 9e-3),  # a near miss: the paths cross 9 mm apart
])
def test_dem_collision_of_two_same_colour_rods_keeps_identities(speed, angle, spin, offset):
    states, events = two_rod_collision(speed=speed, angle=angle, spin=spin, offset=offset)
    touched = bool(np.any(events["j"] >= 0))
    assert touched or offset > 0  # head on, they always touch; 9 mm apart, never
    assert not (touched and offset > 5e-3)
    for seed in (0, 1, 2):
        rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, seed=seed)
        linked, summary = link_rods(rods, fps=FPS)
        m = tracking_metrics(linked, states, LENGTHS)
        assert summary.n_tracks == 2, seed
        assert m.id_switches == 0, seed
        for k in (0, 1):
            assert len(np.unique(linked["particle"][rods["truth"] == k])) == 1, seed
        assert continuous_order(linked)


@pytest.mark.slow
def test_dem_collisions_of_two_same_colour_rods_grid():
    # 36 collisions × 3 noise seeds: speeds 0.1, 0.3, 0.6 m/s, axes 90°, 45°, 20° apart, spin 0 or 40 rad/s,
    # head on or glancing (2 mm). What fails is known (docs/tracking.md): head-on bounces at ≥ 0.3 m/s where
    # the rods' turn over the contact frame is as large as the angle between them, so that neither the
    # centre paths nor the axes tell the two stories apart at 100 fps — 3 of the 36 collisions, every seed.
    failed = set()
    n = 0
    for speed in (0.1, 0.3, 0.6):
        for angle in (np.pi / 2, np.pi / 4, np.pi / 9):
            for spin in (0.0, 40.0):
                for offset in (0.0, 2e-3):
                    states, _ = two_rod_collision(speed=speed, angle=angle, spin=spin, offset=offset)
                    for seed in (0, 1, 2):
                        rods, _ = observe_stereo(states, LENGTHS, px_noise=3.0, seed=seed)
                        linked, _ = link_rods(rods, fps=FPS)
                        n += 1
                        if tracking_metrics(linked, states, LENGTHS).id_switches:
                            failed.add((speed, round(float(np.degrees(angle))), spin, offset))
    assert n == 108
    assert len(failed) <= 3, failed
    assert all(offset == 0.0 and speed >= 0.3 for speed, _, _, offset in failed), failed


@pytest.mark.parametrize("missing, idf1_min", [(0.0, 0.9925), (0.05, 0.9595)])
def test_mixture_drop_other_pairing(mixture_drop, missing, idf1_min):
    # the other endpoint pairing of each rod offered to the linker (pairing_alternatives): identities kept,
    # and wrongly paired rods get their right reading back
    _, states = mixture_drop
    rig = make_rig()
    rods, dets = observe_stereo(states, LENGTHS, rig=rig, px_noise=3.0, drop=missing, seed=5)
    plain, _ = link_rods(rods, fps=FPS)
    linked, summary = link_rods(rods, fps=FPS, alternatives=pairing_alternatives(rods, dets, rig))
    m0 = tracking_metrics(plain, states, LENGTHS)
    m = tracking_metrics(linked, states, LENGTHS)
    # measured: IDF1 0.9900 -> 0.9929 (0 % missing), 0.9593 -> 0.9597 (5 %); 104 / 136 pairings corrected
    assert m.id_switches == 0 and summary.n_tracks == 96
    assert m.idf1 >= idf1_min and m.idf1 > m0.idf1 and summary.pairings_corrected > 50
    assert continuous_order(linked)


@pytest.mark.parametrize("missing", [0.0, 0.05])
def test_stage_gates_keep_the_targets_with_the_other_pairings(mixture_drop, dense_drop, missing):
    # the stage's slow-track gates (chord over gaps, 0.4 quantile speed floor), which it uses where it
    # offers the other endpoint pairings: the mixture and the dense box keep their identities
    from tracker.link import STAGE_POP_QUANTILE, STAGE_SPEED_WINDOW

    rig = make_rig()
    kw = {"speed_window": STAGE_SPEED_WINDOW, "pop_quantile": STAGE_POP_QUANTILE}
    _, states = mixture_drop
    rods, dets = observe_stereo(states, LENGTHS, rig=rig, px_noise=3.0, drop=missing, seed=5)
    linked, summary = link_rods(rods, fps=FPS, alternatives=pairing_alternatives(rods, dets, rig), **kw)
    assert tracking_metrics(linked, states, LENGTHS).id_switches == 0 and summary.n_tracks == 96
    _, states = dense_drop
    rods, dets = observe_stereo(states, LENGTHS, rig=rig, px_noise=3.0, drop=missing, seed=3)
    linked, summary = link_rods(rods, fps=FPS, alternatives=pairing_alternatives(rods, dets, rig), **kw)
    assert tracking_metrics(linked, states, LENGTHS).id_switches <= 2 and summary.n_tracks == 32
