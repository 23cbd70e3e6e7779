"""tracker.collisions: wall / particle classification, partners, moving walls, double wall hits, segment
geometry, and input validation — on hand-made events with a known answer."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tracker.collisions import (
    CollisionParams,
    classify_events,
    closest_points,
    segment_distance,
    wall_positions,
)
from tracker.config import Excitation, mixture
from tracker.store import KIND_PARTICLE, KIND_WALL, PARTNER_UNKNOWN, Table

EXP = mixture()                         # box 11.2 × 8 × 8 cm, thin rods 22 mg, thick 37.5 mg, 100 fps
HALF = np.array(EXP.box.half)


def events(rows):
    """rows: (particle, frame, dv, center, axis, rodtype)."""
    cols = list(zip(*rows, strict=True))
    return Table({"particle": np.array(cols[0], np.int64), "frame": np.array(cols[1], float),
                  "dv": np.array(cols[2], float).reshape(-1, 3), "center": np.array(cols[3], float).reshape(-1, 3),
                  "axis": np.array(cols[4], float).reshape(-1, 3), "rodtype": np.array(cols[5], np.int64)})


def static(exp=EXP):
    return exp.replace(excitation=Excitation(axis=0, amplitude=0.0, frequency=30.0, duration=0.0))


def test_two_rods_in_contact_with_cancelling_momenta_are_partners():
    # thin rod 3 along x at the origin, thick rod 7 along y just above it (axes 1.1 mm apart: at contact)
    m1, m2 = EXP.rod_types[0].mass, EXP.rod_types[1].mass
    dv1 = np.array([0.0, 0.0, -0.05])
    dv2 = -m1 * dv1 / m2
    ev = events([(3, 500.3, dv1, [0, 0, 0], [1, 0, 0], 1),
                 (7, 500.8, dv2, [0, 0, 0.0011], [0, 1, 0], 2),
                 (9, 500.5, [0.03, 0, 0], [0.02, 0.0, 0.0], [0, 0, 1], 1)])   # simultaneous but 2 cm away
    out = classify_events(ev, static())
    assert out["particle"].tolist() == [3, 7, 9]
    assert out["kind"].tolist() == [KIND_PARTICLE] * 3
    assert out["partner"].tolist() == [7, 3, PARTNER_UNKNOWN]
    np.testing.assert_allclose(out["frame"], [500.3, 500.8, 500.5])
    np.testing.assert_allclose(out["time"], (out["frame"] - EXP.cooling_start_frame) / EXP.fps)


def test_pairs_need_contact_and_time_and_a_push_apart():
    dv = np.array([0.0, 0.0, 0.05])
    base = [(1, 300.0, -dv, [0, 0, 0], [1, 0, 0], 1)]
    # too far in time (time_tol = 2.5 frames)
    out = classify_events(events(base + [(2, 302.6, dv, [0, 0, 0.0011], [0, 1, 0], 1)]), static())
    assert out["partner"].tolist() == [PARTNER_UNKNOWN] * 2
    # at contact, momenta do not cancel but each rod is pushed away from the other: a pair (a third contact)
    out = classify_events(events([(1, 300.0, [0.01, 0, -0.05], [0, 0, 0], [1, 0, 0], 1),
                                  (2, 300.5, [0, 0.02, 0.01], [0, 0, 0.0011], [0, 1, 0], 1)]), static())
    assert out["partner"].tolist() == [2, 1]
    # at contact but both pushed towards each other: not a pair
    out = classify_events(events([(1, 300.0, dv * 0.3, [0, 0, 0], [1, 0, 0], 1),
                                  (2, 300.5, -dv, [0, 0, 0.0011], [0, 1, 0], 1)]), static())
    assert out["partner"].tolist() == [PARTNER_UNKNOWN] * 2
    # 3 mm surface gap > contact_tol = 2 mm
    out = classify_events(events(base + [(2, 300.5, dv, [0, 0, 0.0041], [0, 1, 0], 1)]), static())
    assert out["partner"].tolist() == [PARTNER_UNKNOWN] * 2


@pytest.mark.parametrize(("axis", "side", "wall_id"), [(0, 0, -1), (0, 1, -2), (1, 0, -3), (1, 1, -4),
                                                       (2, 0, -5), (2, 1, -6)])
def test_each_wall_is_named_by_its_id(axis, side, wall_id):
    """A rod lying parallel to a wall with a surface gap of 1 mm, bounced away from it."""
    sign = 1 if side == 1 else -1
    r = EXP.rod_types[0].diameter / 2
    c = np.zeros(3)
    c[axis] = sign * (HALF[axis] - r - 1e-3)
    u = np.zeros(3)
    u[(axis + 1) % 3] = 1.0
    dv = np.zeros(3)
    dv[axis] = -sign * 0.1
    out = classify_events(events([(4, 400.0, dv, c, u, 1)]), static())
    assert out["kind"].tolist() == [KIND_WALL]
    assert out["partner"].tolist() == [wall_id]
    # the same kick towards the wall (impossible for a wall collision): a particle collision, partner unknown
    out = classify_events(events([(4, 400.0, -dv, c, u, 1)]), static())
    assert out["kind"].tolist() == [KIND_PARTICLE] and out["partner"].tolist() == [PARTNER_UNKNOWN]


def test_wall_tolerance_counts_from_the_end_cap():
    """A rod pointing at the x+ wall: its cap (centre + (ℓ − d)/2 u, radius d/2) sets the gap."""
    rt = EXP.rod_types[1]
    for gap, kind in ((2.0e-3, KIND_WALL), (3.0e-3, KIND_PARTICLE)):
        cx = HALF[0] - rt.length / 2 - gap
        out = classify_events(events([(1, 400.0, [-0.1, 0.02, 0], [cx, 0, 0], [1, 0, 0], 2)]), static())
        assert out["kind"].tolist() == [kind], gap
    out = classify_events(events([(1, 400.0, [-0.1, 0.02, 0], [HALF[0] - rt.length / 2 - 3e-3, 0, 0], [1, 0, 0],
                                   2)]), static(), params=CollisionParams(wall_tol=3.5e-3))
    assert out["kind"].tolist() == [KIND_WALL]


def test_vibrating_wall_position_and_a_hit_during_the_excitation():
    exp = EXP
    ex = exp.excitation
    frames = np.array([0.0, 2.5, 10.0, ex.duration * exp.fps + 5])
    pos = wall_positions(exp, frames)
    t = frames / exp.fps
    expect = -HALF[0] + ex.amplitude * np.sin(2 * math.pi * ex.frequency * t + ex.phase_minus)
    expect[-1] = -HALF[0]                                  # walls at rest after the excitation
    np.testing.assert_allclose(pos[:, 0, 0], expect)
    np.testing.assert_allclose(pos[:, 1], np.tile([-HALF[1], HALF[1]], (4, 1)))
    # the x- wall at its innermost (A inside the box) at a quarter period: a rod 1 mm from it there is a wall
    # hit although it is 2.4 mm + 1 mm from the wall's rest position
    f = exp.fps / ex.frequency / 4 - ex.phase_minus / (2 * math.pi * ex.frequency) * exp.fps
    w = wall_positions(exp, np.array([f]))[0, 0, 0]
    assert w == pytest.approx(-HALF[0] + ex.amplitude)
    r = exp.rod_types[0].diameter / 2
    c = [w + r + 1e-3, 0.0, 0.0]
    out = classify_events(events([(2, f, [0.3, 0, 0], c, [0, 1, 0], 1)]), exp)
    assert out["kind"].tolist() == [KIND_WALL] and out["partner"].tolist() == [-1]
    # the same rod after the walls stopped: 3.4 mm from the resting wall, no wall collision
    f_late = ex.duration * exp.fps + 10
    out = classify_events(events([(2, f_late, [0.3, 0, 0], c, [0, 1, 0], 1)]), exp)
    assert out["kind"].tolist() == [KIND_PARTICLE]


def test_double_wall_hits_count_once():
    r = EXP.rod_types[0].diameter / 2
    c = [0.0, 0.0, -HALF[2] + r + 5e-4]
    dv = [0.0, 0.0, 0.05]
    ev = events([(5, 700.0, dv, c, [1, 0, 0], 1), (5, 701.2, dv, c, [1, 0, 0], 1),   # second cap 1.2 frames later
                 (5, 705.0, dv, c, [1, 0, 0], 1)])                                   # a new hit
    out = classify_events(ev, static())
    np.testing.assert_allclose(out["frame"], [700.0, 705.0])
    assert out["partner"].tolist() == [-5, -5]
    out = classify_events(ev, static(), params=CollisionParams(merge_frames=0.5))
    assert len(out) == 3


def test_empty_events_give_an_empty_table():
    ev = Table({"particle": np.zeros(0, np.int64), "frame": np.zeros(0), "dv": np.zeros((0, 3)),
                "center": np.zeros((0, 3)), "axis": np.zeros((0, 3)), "rodtype": np.zeros(0, np.int64)})
    out = classify_events(ev, EXP)
    assert len(out) == 0 and set(out.columns) >= {"time", "frame", "particle", "kind", "partner"}


def test_segment_distance_against_sampling():
    rng = np.random.default_rng(0)
    s = np.linspace(0, 1, 401)
    for _ in range(60):
        p1, q1, p2, q2 = rng.normal(size=(4, 3))
        if rng.random() < 0.3:                      # parallel and nearly parallel cases
            q2 = p2 + (q1 - p1) * rng.uniform(0.3, 2) + rng.normal(size=3) * 1e-9
        a = p1 + s[:, None] * (q1 - p1)
        b = p2 + s[:, None] * (q2 - p2)
        brute = np.min(np.linalg.norm(a[:, None] - b[None], axis=2))
        d = float(segment_distance(p1, q1, p2, q2))
        assert d <= brute + 1e-12
        assert d == pytest.approx(brute, abs=0.02 * np.linalg.norm(q1 - p1))
        c1, c2 = closest_points(p1, q1, p2, q2)
        assert np.linalg.norm(c1 - c2) == pytest.approx(d)


@pytest.mark.parametrize(("kwargs", "match"), [({"wall_tol": -1.0}, "wall_tol"), ({"time_tol": float("nan")},
                                               "time_tol"), ({"wall_angle": 0.0}, "wall_angle"),
                                               ({"push_cos": 2.0}, "push_cos"), ({"probe_z": -1.0}, "probe_z"),
                                               ({"probe_ratio": 0.5}, "probe_ratio"),
                                               ({"complete_significance": float("inf")}, "complete_significance"),
                                               ({"complete_contact_tol": -1e-3}, "complete_contact_tol"),
                                               ({"wall_probe_gain": float("nan")}, "wall_probe_gain"),
                                               ({"second_wall_angle": -5.0}, "second_wall_angle"),
                                               ({"second_wall_tol": float("inf")}, "second_wall_tol")])
def test_bad_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CollisionParams(**kwargs)


def test_bad_event_tables_are_named():
    ev = events([(1, 10.0, [0, 0, 0.1], [0, 0, 0], [1, 0, 0], 1)])
    with pytest.raises(ValueError, match="rodtype"):
        classify_events(Table({k: ev[k] for k in ev.columns if k != "rodtype"}), EXP)
    bad = Table({**{k: ev[k] for k in ev.columns}, "center": np.array([[np.nan, 0, 0]])})
    with pytest.raises(ValueError, match="center"):
        classify_events(bad, EXP)


def test_a_rod_hit_at_a_wall_gets_both_collisions():
    """Rod 1 lies 0.5 mm above the z− wall and is hit from above by rod 2: a particle collision with 2 and a wall
    collision (−5) at the same time; rod 2 only the particle one. With pair_wall_tol = 0 only the pair."""
    r1 = EXP.rod_types[0].diameter / 2
    z1 = -HALF[2] + r1 + 5e-4
    dv1 = np.array([0.0, 0.0, 0.04])          # the wall's push wins: rod 1 moves up
    dv2 = np.array([0.0, 0.0, 0.05])          # rod 2 bounces up
    ev = events([(1, 200.0, dv1, [0, 0, z1], [1, 0, 0], 1),
                 (2, 200.4, dv2, [0, 0, z1 + 0.0011], [0, 1, 0], 2)])
    out = classify_events(ev, static())      # momenta do not cancel (a third body): paired by the push
    rows = sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(),
                      out["frame"].tolist(), strict=True))
    # rod 1's kink is both hits: its particle row at rod 2's time, which dates the contact (date_by_partner)
    assert rows == [(1, KIND_PARTICLE, 2, 200.4), (1, KIND_WALL, -5, 200.0), (2, KIND_PARTICLE, 1, 200.4)]
    off = classify_events(ev, static(), params=CollisionParams(date_by_partner=False))
    assert sorted(off["frame"].tolist()) == [200.0, 200.0, 200.4]
    out = classify_events(ev, static(), params=CollisionParams(pair_wall_tol=0.0))
    assert len(out) == 2 and set(out["kind"].tolist()) == {KIND_PARTICLE}


def test_pairs_are_compared_at_their_common_time():
    """Rod 2's kink is 2 frames after rod 1's; it slides sideways over rod 1 at 0.3 m/s (3 mm per frame), so at
    its own event time it is 3.2 mm from rod 1 but at the mean time in contact: paired only when the velocities
    before the events are given."""
    dv1 = np.array([0.0, 0.0, -0.05])
    dv2 = -dv1                                 # equal masses
    v2 = np.array([0.0, 0.3, 0.0])
    c2 = np.array([0.0, 0.0, 0.0011]) + v2 * (1.0 / EXP.fps)          # 1 frame after the mean time
    rows = [(1, 100.0, dv1, [0, 0, 0], [1, 0, 0], 1), (2, 102.0, dv2, c2, [1, 0, 0], 1)]
    out = classify_events(events(rows), static())
    assert out["partner"].tolist() == [PARTNER_UNKNOWN] * 2
    ev = events(rows)
    ev.columns["velocity"] = np.array([[0.0, 0.0, 0.0], v2])
    out = classify_events(ev, static())
    assert out["partner"].tolist() == [2, 1]


def test_one_kink_hit_by_two_rods_gets_both_partners():
    """Rod 1 (along x at the origin) is hit from above by rod 2 and from below by rod 3 (4 mm further along
    rod 1, 3.5 mm from rod 2) within one frame: one kink of rod 1 (the impulses nearly cancel), the events of 2
    and 3 pushed away. Rod 1 pairs with the better one, and with the second partner on (the default) its kink
    is a collision with the other as well (two rows)."""
    dv2, dv3 = np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0, -0.03])
    dv1 = -(dv2 + dv3)
    rows = [(1, 400.0, dv1, [0, 0, 0], [1, 0, 0], 1),
            (2, 400.4, dv2, [0, 0, 0.0011], [0, 1, 0], 1),
            (3, 400.9, dv3, [0.004, 0, -0.0011], [0, 1, 0], 1)]
    out = classify_events(events(rows), static())
    assert out["particle"].tolist() == [1, 1, 2, 3]
    assert out["kind"].tolist() == [KIND_PARTICLE] * 4
    assert sorted(out["partner"][:2].tolist()) == [2, 3]
    assert out["partner"][2:].tolist() == [1, 1]
    # rod 1's two rows: the first at its own kink's time, the second partner's at that partner's time
    second = int(out["partner"][1])
    assert out["frame"][:2].tolist() == [400.0, {2: 400.4, 3: 400.9}[second]]
    off = classify_events(events(rows), static(), params=CollisionParams(second_partner=False,
                                                                         complete_partners=False))
    assert off["particle"].tolist() == [1, 2, 3]
    assert off["partner"].tolist() == [2, 1, PARTNER_UNKNOWN]
    # rod 3 is pushed away from rod 1 (along the contact normal), so the partner completion alone pairs it too
    comp = classify_events(events(rows), static(), params=CollisionParams(second_partner=False))
    assert comp["particle"].tolist() == out["particle"].tolist()
    assert comp["partner"].tolist() == out["partner"].tolist()


def _wall_and_lone(dv2):
    """Rod 1 stands on the z− wall (lower cap 0.5 mm above it) and bounces off it (a wall event); rod 2, lying
    against its side 4 mm higher (axes 1.1 mm apart), kinks with dv2 one frame later (no momentum balance: rod
    1's kink is mostly the wall's)."""
    zc = -HALF[2] + EXP.rod_types[0].length / 2 + 5e-4
    return [(1, 200.0, [0.0, 0.0, 0.3], [0, 0, zc], [0, 0, 1], 1),
            (2, 201.0, dv2, [0, 0.0011, zc + 0.004], [1, 0, 0], 1)]


def test_partner_completion_of_a_wall_event():
    """An event left without a partner, pushed away from a rod at contact whose kink is a wall hit, is a
    collision of the two: the wall event's kink gets a particle row as well. Not when the event is not pushed
    away from that rod, when it is weaker than `complete_significance` or with the completion off."""
    up = [0.0, 0.03, 0.02]                   # rod 2 pushed away from rod 1 (+y) and up
    out = classify_events(events(_wall_and_lone(up)), static(), params=CollisionParams(momentum_tol=0.1,
                                                                                       push_cos=0.9))
    rows = sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(), strict=True))
    # push_cos 0.9: rod 2 is pushed away from rod 1 at cos 0.83 only, so the completion (which asks push_cos)
    # does not pair them
    assert rows == [(1, KIND_WALL, -5), (2, KIND_PARTICLE, PARTNER_UNKNOWN)]
    out = classify_events(events(_wall_and_lone(up)), static(), params=CollisionParams(momentum_tol=0.1))
    rows = sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(), strict=True))
    assert rows == [(1, KIND_PARTICLE, 2), (1, KIND_WALL, -5), (2, KIND_PARTICLE, 1)]
    # rod 1's kink stands for the wall hit and the contact: its particle row takes rod 2's time (date_by_partner)
    p1 = out["particle"] == 1
    assert out["frame"][p1 & (out["kind"] == KIND_PARTICLE)].tolist() == [201.0]
    assert out["frame"][p1 & (out["kind"] == KIND_WALL)].tolist() == [200.0]
    off = classify_events(events(_wall_and_lone(up)), static(),
                          params=CollisionParams(momentum_tol=0.1, date_by_partner=False))
    np.testing.assert_allclose(sorted(off["frame"][off["particle"] == 1]), [200.0, 200.0])
    down = [0.0, -0.03, 0.02]                # towards rod 1: not a push from it
    out = classify_events(events(_wall_and_lone(down)), static())
    assert sorted(zip(out["particle"].tolist(), out["partner"].tolist())) == [(1, -5), (2, PARTNER_UNKNOWN)]
    ev = events(_wall_and_lone(up))
    ev.columns["significance"] = np.array([40.0, 3.5])
    for prm, paired in ((CollisionParams(momentum_tol=0.1), False),
                        (CollisionParams(momentum_tol=0.1, complete_significance=3.0), True),
                        (CollisionParams(momentum_tol=0.1, complete_partners=False), False)):
        out = classify_events(ev, static(), params=prm)
        assert (out["partner"][out["particle"] == 2].tolist() == [1]) is paired, prm


def _track(n=40, kink=None, dv=(0.0, 0.0, 0.0), noise=1e-4, seed=0, center=(0.0, 0.0, 0.0), axis=(1, 0, 0)):
    """A straight track at 0.05 m/s along x with an optional kink (velocity change dv, m/s) at frame `kink`,
    Gaussian noise on the measured centres; the fitted centre is the noise-free one."""
    from tracker.collisions import TrackData

    f = np.arange(100, 100 + n)
    t = (f - f[0]) / EXP.fps
    c = np.asarray(center, float) + np.outer(t, [0.05, 0.0, 0.0])
    if kink is not None:
        c = c + np.outer(np.maximum(f - kink, 0) / EXP.fps, dv)
    obs = c + np.random.default_rng(seed).normal(size=c.shape) * noise
    return TrackData(f, c, np.tile(np.asarray(axis, float), (n, 1)), obs, np.full(3, noise), np.zeros(0), 1)


def test_probe_kink_finds_the_predicted_velocity_change():
    """A kink of 20 mm/s at frame 120.4 (0.2 mm per frame against 0.1 mm noise): z well above 3, the amplitude
    near 1 and the time within half a frame; tracks without it give z ≥ 2 in at most 5 % of the seeds and
    amplitudes below 1/4; the opposite kink no positive z; a window with too few frames (0, 0, t0)."""
    from tracker.collisions import probe_kink

    dv = np.array([0.0, 0.0, 0.02])
    z, s, tau = probe_kink(_track(kink=120.4, dv=dv), 120.0, dv, fps=EXP.fps)
    assert z > 5 and 0.7 < s < 1.3 and abs(tau - 120.4) <= 0.5
    # no kink: z is the largest of ~9 correlated standard normals (clipped at 0); amplitudes are small
    zs, ss = np.array([probe_kink(_track(seed=k), 120.0, dv, fps=EXP.fps)[:2] for k in range(100)]).T
    assert np.median(zs) < 1.0 and np.mean(zs >= 2.0) <= 0.05 and np.mean(zs >= 1.5) <= 0.12
    assert np.max(ss) < 0.25                 # below the smallest amplitude the completion accepts
    z, s, _ = probe_kink(_track(kink=120.4, dv=-dv), 120.0, dv, fps=EXP.fps)
    assert z <= 0 and s == 0.0           # the best z over the grid is kept; none is positive
    assert probe_kink(_track(n=7), 104.0, dv, fps=EXP.fps) == (0.0, 0.0, 104.0)


def test_partner_completion_from_the_tracks():
    """Rod 2 kinks (momentum −m Δv given to rod 1, 1.1 mm below it) but rod 1's kink was too weak to be an
    event: with the tracks, rod 1's measured centre shows the predicted kink and both get a particle row;
    without the tracks, without the kink in rod 1's data, with rod 1 not at contact or with rod 2 moving towards
    it, rod 2 stays alone."""
    dv2 = np.array([0.0, 0.0, 0.02])
    ev = events([(2, 120.0, dv2, [0.0, 0.0, 0.0011], [0, 1, 0], 1)])
    rod1 = _track(kink=120.3, dv=-dv2, center=(-0.01, 0.0, 0.0))      # at frame 120 its centre is at x = 0
    other = {2: _track(center=(-0.01, 0.0, 0.0011), axis=(0, 1, 0))}
    out = classify_events(ev, static(), tracks={1: rod1, **other})
    assert out["particle"].tolist() == [1, 2] and out["partner"].tolist() == [2, 1]
    assert out["kind"].tolist() == [KIND_PARTICLE] * 2 and abs(out["frame"][0] - 120.3) <= 1.0
    assert classify_events(ev, static())["partner"].tolist() == [PARTNER_UNKNOWN]
    assert classify_events(ev, static(), params=CollisionParams(probe_z=0.0),
                           tracks={1: rod1, **other})["partner"].tolist() == [PARTNER_UNKNOWN]
    flat = _track(center=(-0.01, 0.0, 0.0))
    assert classify_events(ev, static(), tracks={1: flat, **other})["partner"].tolist() == [PARTNER_UNKNOWN]
    far = _track(kink=120.3, dv=-dv2, center=(-0.01, 0.0, -0.004))
    assert classify_events(ev, static(), tracks={1: far, **other})["partner"].tolist() == [PARTNER_UNKNOWN]
    # momentum balanced, but rod 2 moves towards rod 1: not a push from it
    toward = events([(2, 120.0, -dv2, [0.0, 0.0, 0.0011], [0, 1, 0], 1)])
    rod1_up = _track(kink=120.3, dv=dv2, center=(-0.01, 0.0, 0.0))
    assert classify_events(toward, static(), tracks={1: rod1_up, **other})["partner"].tolist() == [PARTNER_UNKNOWN]


def test_free_kink_finds_a_kink_of_any_direction():
    """`_free_kink` (the wall probe's test, no predicted direction): a kink of 20 mm/s at frame 120.4 against
    0.1 mm of noise gives a χ² gain far above the default `wall_probe_gain` 9 with its velocity change within
    2 mm/s per axis and its time within half a frame; without a kink the gain (the largest over 9 correlated
    χ²(3) values) reaches 9 on at most 3 % of the noise draws; a window with too few frames gives 0."""
    from tracker.collisions import _free_kink

    dv = np.array([0.0, 0.0, 0.02])
    g, dva, tau = _free_kink(_track(kink=120.4, dv=dv), 120.0, fps=EXP.fps)
    assert g > 100 and abs(tau - 120.4) <= 0.5
    np.testing.assert_allclose(dva, dv, atol=2e-3)
    gs = np.array([_free_kink(_track(seed=k), 120.0, fps=EXP.fps)[0] for k in range(200)])
    assert 1.5 < np.median(gs) < 4.0 and np.mean(gs >= CollisionParams().wall_probe_gain) <= 0.03
    assert _free_kink(_track(n=7), 104.0, fps=EXP.fps)[0] == 0.0


def _rod_beside_wall_hit(kink_dv, *, center_y=0.0011, seed=1):
    """Rod 1 bounces off the z− wall at frame 200 (a wall event); rod 2 lies against its side (axes 1.1 mm
    apart) as a track without an event, its measured centre kinked by kink_dv at frame 200.3 (None: no kink)."""
    from tracker.collisions import TrackData

    zc = -HALF[2] + EXP.rod_types[0].length / 2 + 5e-4
    ev = events([(1, 200.0, [0.0, 0.0, 0.3], [0, 0, zc], [0, 0, 1], 1)])
    f = np.arange(180, 221)
    c = np.tile([0.0, center_y, zc + 0.004], (len(f), 1))
    obs = c.copy()
    if kink_dv is not None:
        obs = obs + np.outer(np.maximum(f - 200.3, 0) / EXP.fps, kink_dv)
    obs = obs + np.random.default_rng(seed).normal(size=c.shape) * 1e-4
    rod2 = TrackData(f, c, np.tile([1.0, 0.0, 0.0], (len(f), 1)), obs, np.full(3, 1e-4), np.zeros(0), 1)
    return ev, {2: rod2}


def test_wall_probe_finds_a_rod_pushed_at_a_wall_hit():
    """A wall event whose rod pushes a neighbour at contact that has no event of its own: the neighbour's
    measured centre shows a kink away from the wall rod at that time (χ² gain ≥ `wall_probe_gain`), and both
    get a particle row (the wall rod's kink stands for both hits). Not without the kink, with a kink towards
    the wall rod, with the neighbour 4 mm away, with the probe off, or without the tracks."""
    away = np.array([0.0, 0.03, 0.0])
    ev, tracks = _rod_beside_wall_hit(away)
    out = classify_events(ev, static(), tracks=tracks)
    rows = sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(), strict=True))
    assert rows == [(1, KIND_PARTICLE, 2), (1, KIND_WALL, -5), (2, KIND_PARTICLE, 1)]
    assert abs(out["frame"][out["particle"] == 2][0] - 200.3) <= 0.5
    wall_only = [(1, KIND_WALL, -5)]
    for evs, trs, prm in ((ev, tracks, CollisionParams(wall_probe_gain=0.0)), (ev, None, None),
                          (*_rod_beside_wall_hit(None), None), (*_rod_beside_wall_hit(-away), None),
                          (*_rod_beside_wall_hit(away, center_y=0.0045), None)):
        out = classify_events(evs, static(), params=prm, tracks=trs)
        rows = sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(), strict=True))
        assert rows == wall_only, (prm, trs is None)


def test_completion_reach_is_its_own_tolerance():
    """`complete_contact_tol` is how far the completion looks for the rod a lone event is pushed from (the
    pairs keep `contact_tol`): rod 2 lying 3 mm off rod 1's wall hit (surface gap 2.25 mm) is completed with
    the default 2.5 mm and not with 2 mm."""
    rows = _wall_and_lone([0.0, 0.03, 0.02])
    rows[1] = (2, 201.0, rows[1][2], [0, 0.003, rows[1][3][2]], [1, 0, 0], 1)
    for prm, paired in ((CollisionParams(momentum_tol=0.1, complete_contact_tol=2e-3), False),
                        (CollisionParams(momentum_tol=0.1), True)):
        out = classify_events(events(rows), static(), params=prm)
        assert (out["partner"][out["particle"] == 2].tolist() == [1]) is paired, prm


def test_a_completion_beyond_contact_gets_no_wall_row_of_its_own():
    """Rod 2 lies on the floor 2.25 mm (surface gap) beside rod 1, which bounces off the floor; rod 2 is pushed
    away from rod 1 and slightly up (72° off the floor's normal: not a wall hit of its own). The completion pairs
    them; the rule that gives a paired event at a wall its wall row as well does not apply to a completion
    beyond `contact_tol` (within it, it does)."""
    zc = -HALF[2] + EXP.rod_types[0].length / 2 + 5e-4
    z2 = -HALF[2] + EXP.rod_types[0].diameter / 2 + 5e-4
    rows = [(1, 200.0, [0.0, 0.0, 0.3], [0, 0, zc], [0, 0, 1], 1),
            (2, 201.0, [0.0, 0.03, 0.01], [0, 0.003, z2], [1, 0, 0], 1)]

    def rows_of(prm):
        out = classify_events(events(rows), static(), params=prm)
        sel = out["particle"] == 2
        return sorted(zip(out["kind"][sel].tolist(), out["partner"][sel].tolist(), strict=True))

    assert rows_of(CollisionParams(momentum_tol=0.1)) == [(KIND_PARTICLE, 1)]
    assert rows_of(CollisionParams(momentum_tol=0.1, contact_tol=2.5e-3)) == \
        [(KIND_PARTICLE, 1), (KIND_WALL, -5)]


def test_a_hit_into_an_edge_is_a_collision_with_both_walls():
    """A rod lying along y in the edge of the floor (z−) and the x− wall bounces up and away from the x− wall:
    one kink, two wall collisions. With the velocity change (nearly) along z only (within 65° of the floor's
    normal, 78° off the x− wall's), only the floor; with `second_wall_angle` 0, only the best wall; 2 mm from the
    x− wall, only the floor unless `second_wall_tol` reaches it."""
    rt = EXP.rod_types[0]
    r = rt.diameter / 2
    c = [-HALF[0] + r + 5e-4, 0.0, -HALF[2] + r + 5e-4]
    def rows(dv, prm=None):
        out = classify_events(events([(1, 200.0, dv, c, [0, 1, 0], 1)]), static(), params=prm)
        return sorted(zip(out["kind"].tolist(), out["partner"].tolist(), strict=True))
    assert rows([0.1, 0.0, 0.15]) == [(KIND_WALL, -5), (KIND_WALL, -1)]
    assert rows([0.02, 0.0, 0.1]) == [(KIND_WALL, -5)]
    assert len(rows([0.1, 0.0, 0.15], CollisionParams(second_wall_angle=0.0))) == 1
    c[0] += 1.5e-3                                  # 2 mm from the x− wall: beyond second_wall_tol
    assert rows([0.1, 0.0, 0.15]) == [(KIND_WALL, -5)]
    assert rows([0.1, 0.0, 0.15], CollisionParams(second_wall_tol=2.5e-3)) == [(KIND_WALL, -5), (KIND_WALL, -1)]


def test_two_wall_hits_pushing_apart_are_a_collision_too():
    """Two rods side by side on the floor (axes along x, surface gap 2.3 mm: beyond `contact_tol`, within
    `complete_contact_tol`) both bounce off it within a frame and apart in y: each kink is a floor hit and a
    collision of the two. Not when the relative velocity change leans less than `wall_pair_cos` along the
    contact normal, nor with the step off."""
    r = EXP.rod_types[0].diameter / 2
    z = -HALF[2] + r + 5e-4
    def rows(dv1, dv2, prm=None):
        ev = events([(1, 300.0, dv1, [0, 0, z], [1, 0, 0], 1), (2, 300.6, dv2, [0, 2 * r + 2.3e-3, z], [1, 0, 0], 1)])
        out = classify_events(ev, static(), params=prm)
        return sorted(zip(out["particle"].tolist(), out["kind"].tolist(), out["partner"].tolist(), strict=True))
    apart = ([0.0, -0.1, 0.3], [0.0, 0.1, 0.3])          # relative change along the normal: cos 1
    both = [(1, KIND_PARTICLE, 2), (1, KIND_WALL, -5), (2, KIND_PARTICLE, 1), (2, KIND_WALL, -5)]
    walls = [(1, KIND_WALL, -5), (2, KIND_WALL, -5)]
    assert rows(*apart) == both
    assert rows(*apart, CollisionParams(wall_pair_cos=1.5)) == walls
    assert rows(*apart, CollisionParams(complete_contact_tol=2.0e-3)) == walls
    leaning = ([0.0, -0.03, 0.3], [0.0, 0.03, 0.25])     # cos 0.77
    assert rows(*leaning) == both
    assert rows(*leaning, CollisionParams(wall_pair_cos=0.8)) == walls
    assert rows([0.0, 0.03, 0.3], [0.0, -0.03, 0.3]) == walls   # towards each other


def _pair(seed=0, dv1=None, dv2=None, kink=120.3, z2=0.0011, n=40):
    """Rod 1 (thin, along x) and rod 2 (thin, along y, z2 above it: at contact for 1.1 mm) moving together along x
    at 0.05 m/s, with optional velocity changes (m/s) at frame `kink`; 0.1 mm of noise on the measured centres."""
    t1 = _track(n=n, seed=2 * seed, center=(-0.01, 0.0, 0.0), kink=None if dv1 is None else kink,
                dv=(0.0, 0.0, 0.0) if dv1 is None else dv1)
    t2 = _track(n=n, seed=2 * seed + 1, center=(-0.01, 0.0, z2), axis=(0, 1, 0), kink=None if dv2 is None else kink,
                dv=(0.0, 0.0, 0.0) if dv2 is None else dv2)
    return {1: t1, 2: t2}


def test_hinge_stats_match_the_reference():
    """The pair scan's hinge sums from prefix sums (`_hinge_stats`, all τ at once) equal the direct
    orthogonalisation (`_hinge_at`) on a track with knots and missing frames, and both reject the same τ."""
    from tracker.collisions import TrackData, _hinge_at, _hinge_stats

    tr = _track(n=60, kink=130.0, dv=(0.01, -0.02, 0.005), seed=3)
    obs = tr.observed.copy()
    obs[[5, 6, 21, 40]] = np.nan
    tr = TrackData(tr.frames, tr.center, tr.axis, obs, tr.noise, np.array([118.6, 141.2]), 1)
    taus = np.arange(99.0, 161.0, 0.25)
    for window, cuts in ((6.0, ()), (10.0, ()), (10.0, np.array([150.0, 125.3]))):
        hy, hh, ok = _hinge_stats(tr, taus, window, 8, cuts)
        ref = [_hinge_at(tr, float(t), window, 8, cuts) for t in taus]
        np.testing.assert_array_equal(ok, [r is not None for r in ref])
        assert 0.5 * len(taus) < ok.sum() < len(taus)
        for q in np.flatnonzero(ok):
            np.testing.assert_allclose(hy[q], ref[q][0], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(hh[q], ref[q][1], rtol=1e-9)
    # a cut (an event time without a knot) ends the windows like a knot: 148.5 and 151.5 have two frames on
    # each side within 141.2-161.5 but not within 141.2-150 or 150-161.5; a cut (or knot) at τ leaves nothing
    for cuts, want in (((), [True, True, True]), ([150.0], [False, False, False])):
        ok = _hinge_stats(tr, np.array([148.5, 150.0, 151.5]), 10.0, 8, cuts)[2]
        assert ok.tolist() == want
        assert [_hinge_at(tr, t, 10.0, 8, cuts) is not None for t in (148.5, 150.0, 151.5)] == want
    knot = TrackData(tr.frames, tr.center, tr.axis, obs, tr.noise, np.array([118.6, 141.2, 150.0]), 1)
    assert not _hinge_stats(knot, np.array([150.0]), 10.0, 8)[2][0] and _hinge_at(knot, 150.0, 10.0, 8) is None


def test_pair_impulse_finds_a_shared_impulse():
    """`pair_impulse`: rods 1 and 2 pushed apart by one impulse (±8 mm/s along the normal, 0.08 mm per frame
    against 0.1 mm of noise) at frame 120.3: z ≥ 4, the impulse within 25 % of m Δv, both rods' own z positive
    and the split χ² small; the impulse on one rod only gives a split χ² ≥ the default `pair_scan_split`;
    pushed together, z < 0; without a kink z ≥ 3 on at most 1 % of 300 noise draws (one τ: a standard normal)."""
    from tracker.collisions import pair_impulse

    m = EXP.rod_types[0].mass
    n = np.array([0.0, 0.0, -1.0])                 # from rod 2 (above) to rod 1
    dv = 0.008
    tr = _pair(dv1=(0, 0, -dv), dv2=(0, 0, dv))
    z, s, za, zb = pair_impulse(tr[1], tr[2], 120.25, n, m, m, fps=EXP.fps)
    assert z >= 4 and abs(s - m * dv) <= 0.25 * m * dv and za > 0 and zb > 0 and za * za + zb * zb - z * z < 2
    tr = _pair(dv1=(0, 0, -3 * dv))
    z, _, za, zb = pair_impulse(tr[1], tr[2], 120.25, n, m, m, fps=EXP.fps)
    assert za * za + zb * zb - z * z >= CollisionParams().pair_scan_split
    tr = _pair(dv1=(0, 0, dv), dv2=(0, 0, -dv))
    assert pair_impulse(tr[1], tr[2], 120.25, n, m, m, fps=EXP.fps)[0] < 0
    zs = np.array([pair_impulse(*_pair(seed=k).values(), 120.25, n, m, m, fps=EXP.fps)[0] for k in range(300)])
    assert abs(np.mean(zs)) < 0.2 and 0.8 < np.std(zs) < 1.2 and np.mean(zs >= 3) <= 0.01
    assert pair_impulse(*_pair(n=7).values(), 103.0, n, m, m, fps=EXP.fps) == (0.0, 0.0, 0.0, 0.0)


def test_pair_scan_finds_a_collision_neither_fit_found():
    """Two tracks at contact, neither with an event, pushed apart by one impulse (±20 mm/s along the normal) at
    frame 120.3: the joint pair-impulse scan gives both a particle row (each the other's partner) within half a
    frame of it, with or without other events in the table. Not with the scan off, without the tracks, with the
    kink on one rod only, with opposite kinks along the contact plane (no push along the normal), with the rods
    4 mm apart, or with an event of one rod nearby."""
    far = events([(9, 300.0, [0.03, 0, 0], [0.03, 0.0, 0.0], [0, 0, 1], 1)])
    empty = events([(9, 300.0, [0.03, 0, 0], [0.03, 0.0, 0.0], [0, 0, 1], 1)]).select(np.zeros(1, bool))
    kicked = _pair(dv1=(0, 0, -0.02), dv2=(0, 0, 0.02))
    for ev in (far, empty):
        out = classify_events(ev, static(), tracks=kicked)
        rows = out.select(out["particle"] != 9)
        assert rows["particle"].tolist() == [1, 2] and rows["partner"].tolist() == [2, 1]
        assert rows["kind"].tolist() == [KIND_PARTICLE] * 2
        np.testing.assert_allclose(rows["frame"], 120.3, atol=0.5)
        np.testing.assert_allclose(rows["time"], (rows["frame"] - EXP.cooling_start_frame) / EXP.fps)
    # an event of rod 1 at 121 (0.7 frame after the kink) without a knot of its track, as probe rows, wall-probe
    # rows and ω-only events are: its time ends rod 1's fit windows and no τ within time_tol of it is tried
    # (before, rows at 118.5 and 123.5 on both rods: one impulse seen from both sides of an uncut window)
    near = events([(1, 121.0, [0, 0, -0.02], [0, 0, 0], [1, 0, 0], 1)])
    knotted = {1: dataclasses.replace(kicked[1], knots=np.array([121.0])), 2: kicked[2]}    # the event's knot
    for ev, trs, prm in ((far, kicked, CollisionParams(pair_scan_z=0.0)), (far, None, None),
                         (far, _pair(dv1=(0, 0, -0.04)), None),
                         (far, _pair(dv1=(0, 0.02, 0), dv2=(0, -0.02, 0)), None),
                         (far, _pair(dv1=(0, 0, -0.02), dv2=(0, 0, 0.02), z2=0.0051), None),
                         (near, kicked, CollisionParams(probe_z=0.0)), (near, knotted, CollisionParams(probe_z=0.0))):
        out = classify_events(ev, static(), params=prm, tracks=trs)
        assert not np.any((out["particle"] == 2) | (out["partner"] == 2)), (prm, trs is None)


def test_pair_scan_false_alarms_and_reach():
    """Noise-only pairs in contact for 40 frames (the longest run a scan sees: 140 kink times): the scan adds a
    pair on at most 2 % of 200 noise draws (measured 0.75 % over 400; 1.75 % at z ≥ 3); with ±20 mm/s it finds
    the collision on at least 90 % of 50 draws (94 % of 100), with ±10 mm/s on at least 60 % (74 %)."""
    from tracker.collisions import _pair_scan

    prm, ex = CollisionParams(), static()
    assert sum(len(_pair_scan(prm, ex, _pair(seed=k), {})) for k in range(200)) <= 4
    for dv, share in ((0.02, 0.9), (0.01, 0.6)):
        hit = [any(abs(t - 120.3) <= 1 for _, _, t in _pair_scan(prm, ex, _pair(seed=k, dv1=(0, 0, -dv),
                                                                               dv2=(0, 0, dv)), {}))
               for k in range(50)]
        assert np.mean(hit) >= share, dv


def test_pair_scan_rows_keep_time_tol_from_every_event():
    """The scan's rule "no event or row within `time_tol`" holds on the kink times themselves, not only on
    the frames of the contact runs (padded by half a frame): with an event of rod 1 (no knot) anywhere from
    frame 116 to 126, every scan row lies more than 2.5 frames from it, and the one impulse gives at most one
    row per rod; rows exist on both sides of the event (the scan is not simply off near events)."""
    kicked = _pair(dv1=(0, 0, -0.02), dv2=(0, 0, 0.02))
    tol = CollisionParams().time_tol
    sides = set()
    for t in np.arange(116.0, 126.01, 0.25):
        ev = events([(1, float(t), [0, 0, -0.02], [0, 0, 0], [1, 0, 0], 1)])
        out = classify_events(ev, static(), params=CollisionParams(probe_z=0.0), tracks=kicked)
        rows = out.select(out["partner"] != PARTNER_UNKNOWN)
        assert sorted(rows["particle"].tolist()) in ([], [1, 2]), t
        assert np.all(np.abs(rows["frame"] - t) > tol), (t, rows["frame"])
        sides |= {bool(f > t) for f in rows["frame"]}
    assert sides == {False, True}


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"mass_a": 0.0}, "mass_a"), ({"mass_b": -1e-5}, "mass_b"), ({"mass_a": math.nan}, "mass_a"),
    ({"fps": 0.0}, "fps"), ({"normal": np.zeros(3)}, "normal"), ({"normal": np.ones(2)}, "normal"),
    ({"normal": [0.0, np.inf, 1.0]}, "normal"), ({"min_frames": 2}, "min_frames"), ({"min_frames": 4}, "min_frames"),
    ({"min_frames": 8.0}, "min_frames"), ({"window": 0.0}, "window"), ({"tau": math.nan}, "tau"),
    ({"noise": np.zeros(3)}, "noise"), ({"noise": np.full(3, math.nan)}, "noise"),
])
def test_pair_impulse_and_probe_kink_name_a_bad_argument(kwargs, match):
    """`pair_impulse` (and `probe_kink` for the arguments it shares) checks its arguments at the boundary and
    names the bad one, instead of an IndexError (min_frames < 3), a wrapped index or inf / NaN (mass or noise
    0); a normal of any non-zero length is normalised (z and s unchanged)."""
    from tracker.collisions import pair_impulse, probe_kink

    kw = dict(kwargs)
    tr = _pair(dv1=(0, 0, -0.008), dv2=(0, 0, 0.008))
    if "noise" in kw:
        tr[1] = dataclasses.replace(tr[1], noise=kw.pop("noise"))
    m = EXP.rod_types[0].mass
    args = {"tau": 120.25, "normal": np.array([0.0, 0.0, -1.0]), "mass_a": m, "mass_b": m}
    args.update({k: kw.pop(k) for k in list(kw) if k in args})
    with pytest.raises(ValueError, match=match):
        pair_impulse(tr[1], tr[2], args["tau"], args["normal"], args["mass_a"], args["mass_b"],
                     **{"fps": EXP.fps, **kw})
    if match in ("fps", "min_frames", "window", "noise"):
        with pytest.raises(ValueError, match=match):
            probe_kink(tr[1], 120.0, np.array([0.0, 0.0, 0.02]), **{"fps": EXP.fps, **kw})
    if match == "normal" and np.shape(args["normal"]) == (3,):
        z, s, _, _ = pair_impulse(tr[1], tr[2], 120.25, np.array([0.0, 0.0, -3.0]), m, m, fps=EXP.fps)
        assert (z, s) == pair_impulse(tr[1], tr[2], 120.25, np.array([0.0, 0.0, -1.0]), m, m, fps=EXP.fps)[:2]


def test_segments_at_interpolates_and_skips_cancelling_axes():
    """`_segments_at` (the pair scan's and the probes' fitted segments at sub-frame times): linear between
    frames, with the axis normalised; off the grid, next to a missing frame, or where two consecutive axes cancel
    (u then −u: the mean has no direction) it reports ok = False instead of dividing by ~0 (no warning under
    filterwarnings=error)."""
    from tracker.collisions import _segments_at, _track_grid

    a = _track(n=10)
    flip = a.axis.copy()
    flip[5:] *= -1                                             # the axis turns over between frames 104 and 105
    obs = a.observed.copy()
    obs[7] = np.nan
    b = dataclasses.replace(a, axis=flip, observed=obs)
    center = a.center.copy()
    center[7] = np.nan
    b = dataclasses.replace(b, center=center)
    g = _track_grid({1: a, 2: b}, static())
    c, u, ok = _segments_at(g, np.array([0, 0, 1, 1, 1, 1]), np.array([102.25, 99.5, 102.25, 104.5, 106.5, 103.75]))
    assert ok.tolist() == [True, False, True, False, False, True]
    np.testing.assert_allclose(c[0], 0.75 * a.center[2] + 0.25 * a.center[3], rtol=1e-12)
    np.testing.assert_allclose(u[[0, 2, 5]], np.tile([1.0, 0.0, 0.0], (3, 1)), atol=1e-12)
