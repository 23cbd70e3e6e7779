import itertools

import numpy as np
import pytest
from recon_helpers import frame_detections, make_rig, random_rods, truth_rig, visible_rods
from scipy.optimize import brentq, least_squares

from reconstruct.match import (
    FrameMatch,
    MatchOptions,
    StereoMatcher,
    _hypotheses_numpy,
    _joint_assignment,
    joint_assignment,
    match_frame,
    rod_distance,
)
from reconstruct.triangulate import triangulate_points
from tracker.config import mixture, mixture_shared_colors

BOX_HALF = (0.051, 0.035, 0.035)  # rod centres: the mixture box less half a rod


def scene(rig, rng, per_color=25, colors=8):
    """200 random rods (8 colours × 25) of length 10 mm, all seen whole by both cameras."""
    P1, P2, C = [], [], []
    for c in range(colors):
        p1, p2 = random_rods(rng, 6 * per_color, half=BOX_HALF)
        ok = visible_rods(rig, p1, p2)
        assert ok.sum() >= per_color
        P1.append(p1[ok][:per_color])
        P2.append(p2[ok][:per_color])
        C += [c] * per_color
    return np.concatenate(P1), np.concatenate(P2), np.array(C)


def score(fm, order1, order2, p1, p2):
    """(correct stereo pairs, correct pairs with the right endpoint pairing, 3D endpoint errors of those)."""
    m = fm.matched
    t1, t2 = order1[fm.det[m, 0]], order2[fm.det[m, 1]]
    good = t1 == t2
    e = rod_distance(fm.p1[m][good], fm.p2[m][good], p1[t1[good]], p2[t1[good]])
    return good.sum(), (e < 1e-3).sum(), e[e < 1e-3]


@pytest.mark.parametrize("make", [truth_rig, make_rig], ids=["default-rig", "tilted-rig"])
def test_200_rods_per_frame_with_noise(make):
    rig = make()
    exp = mixture()
    rng = np.random.default_rng(11)
    matcher = StereoMatcher(rig, exp)
    n = pairs = endpoints = 0
    errs = []
    for _ in range(8):
        p1, p2, col = scene(rig, rng)
        (d1, o1), (d2, o2) = frame_detections(rng, rig, p1, p2, col, noise=0.5)
        fm = matcher.match(d1, d2)
        assert len(fm) == 2 * len(col) - fm.matched.sum()  # every detection once, matched or single-view
        g, ge, e = score(fm, o1, o2, p1, p2)
        n += len(col)
        pairs += g
        endpoints += ge
        errs.append(e)
        assert np.all(fm.rodtype[fm.matched] == np.where(fm.color[fm.matched] < 4, 1, 2))
    assert pairs / n >= 0.995  # issue 6: correct stereo pairs >= 99.5 %
    assert endpoints / n >= 0.995  # and their endpoints paired right
    e = np.concatenate(errs)
    assert np.median(e) <= 0.2e-3


def test_numba_kernel_equals_numpy_reference():
    rig = make_rig()
    exp = mixture()
    rng = np.random.default_rng(12)
    p1, p2, col = scene(rig, rng, per_color=20)
    (d1, _), (d2, _) = frame_detections(rng, rig, p1, p2, col, noise=1.0)
    m = StereoMatcher(rig, exp)
    a = m.match(d1, d2)
    b = StereoMatcher(rig, exp, backend="numpy").match(d1, d2)
    assert np.array_equal(a.det, b.det) and np.array_equal(a.swapped, b.swapped)
    assert np.allclose(a.p1, b.p1, atol=1e-12, equal_nan=True)
    # the hypothesis arrays themselves
    from reconstruct import _kernels

    c1, c2 = rig.values()
    u1 = c1.undistort(np.stack([d1["x1"], d1["y1"], d1["x2"], d1["y2"]], 1).reshape(-1, 2)).reshape(-1, 2, 2)
    u2 = c2.undistort(np.stack([d2["x1"], d2["y1"], d2["x2"], d2["y2"]], 1).reshape(-1, 2)).reshape(-1, 2, 2)
    ii, jj = (g.ravel().astype(np.int64) for g in np.meshgrid(np.arange(len(u1)), np.arange(len(u2)), indexing="ij"))
    lengths = np.full((len(u1), 1), 10e-3)
    args = (ii, jj, u1, u2, m.F, m.P, 6.0, lengths, 0.6, 1.4, 20.0, 40.0)
    hk = _kernels.hypotheses(*args, 3)
    hn = _hypotheses_numpy(*args)
    for x, y in zip(hk, hn, strict=True):
        assert x.shape == y.shape
        assert np.allclose(x, y, rtol=1e-10, atol=1e-12)
    assert len(hk[0]) > len(col)  # cross-colour candidates exist here (all pairs), and pass the gates


def test_single_view_rods_are_kept():
    rig = truth_rig()
    exp = mixture()
    rng = np.random.default_rng(13)
    p1, p2, col = scene(rig, rng, per_color=10)
    (d1, o1), (d2, o2) = frame_detections(rng, rig, p1, p2, col, noise=0.3)
    drop = np.arange(len(col)) % 7 == 3  # rows hidden in camera 2
    d2 = {k: v[~drop] for k, v in d2.items()}
    o2 = o2[~drop]
    fm = match_frame(d1, d2, rig, exp)
    n1, n2 = len(d1["x1"]), len(d2["x1"])
    m = fm.matched
    assert m.sum() == n2
    assert len(fm) == n1 + n2 - m.sum()
    single = ~m
    assert np.all(fm.det[single, 1] == -1) and np.all(fm.det[single, 0] >= 0)
    assert np.all(np.isnan(fm.p1[single])) and np.all(np.isnan(fm.reproj_err[single]))
    # every detection appears exactly once
    assert sorted(fm.det[:, 0][fm.det[:, 0] >= 0]) == list(range(n1))
    assert sorted(fm.det[:, 1][fm.det[:, 1] >= 0]) == list(range(n2))
    g, _, _ = score(fm, o1, o2, p1, p2)
    assert g == n2
    assert np.all(fm.reproj_err[m] < 1.5)
    # single-view rods still get the type of their colour (one type per colour in the mixture)
    assert np.all(fm.rodtype[single] == np.where(fm.color[single] < 4, 1, 2))


def test_rodtype_from_apparent_width():
    rig = truth_rig()
    exp = mixture_shared_colors()
    rng = np.random.default_rng(14)
    p1, p2, col = scene(rig, rng, per_color=16)
    truth_type = np.where(np.arange(len(col)) % 2 == 0, 1, 2)
    dia = np.array([t.diameter for t in exp.rod_types])[truth_type - 1]
    widths = []
    for cam in rig.values():
        z = cam.to_camera((p1 + p2) / 2)[:, 2]
        f = np.sqrt(cam.K[0, 0] * cam.K[1, 1])
        widths.append(f * dia / z * rng.normal(1.0, 0.1, len(col)))  # 10 % width noise
    (d1, o1), (d2, o2) = frame_detections(rng, rig, p1, p2, col, noise=0.3, widths=widths)
    fm = match_frame(d1, d2, rig, exp)
    m = fm.matched
    assert m.all()
    assert np.mean(fm.rodtype == truth_type[o1[fm.det[:, 0]]]) >= 0.98
    # without widths the type of a shared colour is unknown (0)
    d1["width"][:] = np.nan
    d2["width"][:] = np.nan
    fm = match_frame(d1, d2, rig, exp)
    assert np.all(fm.rodtype == 0)


# ---- constructed ambiguities --------------------------------------------------------------------------
def _swap_ambiguous_rod(rig, centre, true_length=9.8e-3, ell=10e-3):
    """A rod in an epipolar plane whose swapped endpoint pairing triangulates to a rod of exactly ℓ.

    Both pairings reproject exactly; the truth is 2 % short (as a partly hidden end makes it), so the length
    prior of the plain mode prefers the wrong pairing.
    """
    c1, c2 = rig.values()
    n = np.cross(c2.center - c1.center, centre - c1.center)
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)

    def rod(th):
        u = np.cos(th) * e1 + np.sin(th) * e2
        return centre - u * true_length / 2, centre + u * true_length / 2

    def excess(th):
        a, b = rod(th)
        X, _ = triangulate_points(rig, c1.project(np.array([a, b])), c2.project(np.array([b, a])))
        return np.linalg.norm(X[1] - X[0]) - ell

    ths = np.linspace(0, np.pi, 73)
    vals = [excess(t) for t in ths]
    k = next(k for k in range(len(ths) - 1) if vals[k] * vals[k + 1] < 0)
    return rod(brentq(excess, ths[k], ths[k + 1], xtol=1e-12))


def _ghost_pair(rig, a1, u1, true_length=9.8e-3, ell=10e-3):
    """Two rods with all four endpoints in two epipolar planes, so that the cross assignment (camera 1's view
    of one with camera 2's view of the other) is consistent too; solved so that both ghosts are exactly ℓ
    long while the true rods are 2 % short.
    """
    c1, c2 = rig.values()
    bh = (c2.center - c1.center) / np.linalg.norm(c2.center - c1.center)
    b1 = a1 + u1 * true_length
    wa = (a1 - c1.center) / np.linalg.norm(a1 - c1.center)
    wb = (b1 - c1.center) / np.linalg.norm(b1 - c1.center)

    def build(x):
        return a1 + x[0] * bh + x[1] * wa, b1 + x[2] * bh + x[3] * wb

    def ghosts(a2, b2):
        P = np.array([a1, b1, a2, b2])
        q1, q2 = c1.project(P), c2.project(P)
        G, _ = triangulate_points(rig, q1[[0, 1]], q2[[2, 3]])
        H, _ = triangulate_points(rig, q1[[2, 3]], q2[[0, 1]])
        return G, H

    def f(x):
        a2, b2 = build(x)
        G, H = ghosts(a2, b2)
        return [np.linalg.norm(b2 - a2) / true_length - 1, np.linalg.norm(G[1] - G[0]) / ell - 1,
                np.linalg.norm(H[1] - H[0]) / ell - 1]

    r = least_squares(f, (0.015, 0.005, 0.0, -0.005), bounds=([-0.04] * 4, [0.04] * 4), xtol=1e-14, ftol=1e-14)
    assert np.abs(r.fun).max() < 1e-6
    a2, b2 = build(r.x)
    return (a1, b1), (a2, b2), ghosts(a2, b2)


def _moved(p1, p2, rng, shift=0.3e-3):
    """The same rods a frame earlier: shifted by about `shift` and turned slightly."""
    c = (p1 + p2) / 2 + rng.normal(0, shift / np.sqrt(3), p1.shape)
    u = (p2 - p1) + rng.normal(0, 0.02 * 10e-3, p1.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = np.linalg.norm(p2 - p1, axis=1, keepdims=True) / 2
    return c - u * h, c + u * h


def test_joint_mode_resolves_constructed_ambiguities():
    rig = truth_rig()
    exp = mixture()
    rng = np.random.default_rng(15)
    # background: 8 colours × 20 random rods
    p1, p2, col = scene(rig, rng, per_color=20)
    amb1, amb2, amb_col = [], [], []
    # endpoint-pairing ambiguities, one per colour 0..3
    for k, centre in enumerate([[0.01, 0.005, -0.01], [-0.03, 0.02, 0.01], [0.025, -0.015, 0.02],
                                [-0.02, 0.0, -0.02]]):
        a, b = _swap_ambiguous_rod(rig, np.array(centre))
        amb1.append(a)
        amb2.append(b)
        amb_col.append(k)
    # a ghost pair (stereo-correspondence ambiguity) in colour 5
    u = np.array([0.3, 0.5, 0.8])
    (a1, b1), (a2, b2), (G, H) = _ghost_pair(rig, np.array([0.005, -0.004, 0.003]), u / np.linalg.norm(u))
    amb1 += [a1, a2]
    amb2 += [b1, b2]
    amb_col += [5, 5]
    for X in (G, H):  # the ghosts would be valid rods inside the box
        assert np.all(np.abs(X) < np.array(exp.box.half))
    q1 = np.concatenate([p1, np.array(amb1)])
    q2 = np.concatenate([p2, np.array(amb2)])
    qc = np.concatenate([col, amb_col])
    special = np.arange(len(col), len(qc))
    assert visible_rods(rig, q1, q2).all()
    (d1, o1), (d2, o2) = frame_detections(rng, rig, q1, q2, qc, noise=0.0)
    prev1, prev2 = _moved(q1, q2, rng)
    prev = {"color": qc, "p1": prev1, "p2": prev2}

    def correct(fm):
        m = fm.matched
        t1, t2 = o1[fm.det[m, 0]], o2[fm.det[m, 1]]
        e = rod_distance(fm.p1[m], fm.p2[m], q1[t1], q2[t1])
        ok = np.zeros(len(qc), bool)
        ok[t1] = (t1 == t2) & (e < 1e-6)
        return ok

    plain = match_frame(d1, d2, rig, exp)
    joint = match_frame(d1, d2, rig, exp, prev=prev, joint=True)
    ok_plain, ok_joint = correct(plain), correct(joint)
    assert not ok_plain[special].any()  # the plain mode falls for every constructed ambiguity
    assert ok_joint.all()  # the joint mode resolves them all, and keeps the rest
    assert ok_plain[: len(col)].all()
    # without a previous frame the joint mode is the plain mode
    again = match_frame(d1, d2, rig, exp, prev=None, joint=True)
    assert np.array_equal(again.det, plain.det) and np.array_equal(again.swapped, plain.swapped)


def _brute_force(hi, hj, cost, dist, u, gate, w):
    """Exhaustive 3-way assignment (reference of joint_assignment) for tiny instances."""
    nh, nk = dist.shape
    best, best_set = 0.0, ()
    for r in range(1, nh + 1):
        for hs in itertools.combinations(range(nh), r):
            if len({hi[h] for h in hs}) < r or len({hj[h] for h in hs}) < r:
                continue
            # the best use of previous rods for this set: each chosen hypothesis takes one distinct rod or none
            opts = [[-1] + [k for k in range(nk) if dist[h, k] < gate] for h in hs]
            for ks in itertools.product(*opts):
                used = [k for k in ks if k >= 0]
                if len(used) != len(set(used)):
                    continue
                val = sum(cost[h] - u for h in hs) - w * sum(gate - dist[h, k] for h, k in zip(hs, ks) if k >= 0)
                if val < best - 1e-12:
                    best, best_set = val, hs
    return best, sorted(best_set)


def test_joint_assignment_is_exact():
    rng = np.random.default_rng(16)
    paths = set()
    for _ in range(80):
        nh, nk = rng.integers(1, 7), rng.integers(0, 4)
        hi = rng.integers(0, 3, nh)
        hj = rng.integers(0, 3, nh)
        cost = rng.uniform(0, 12, nh)
        dist = rng.uniform(0, 8e-3, (nh, nk))
        chosen, used_milp = _joint_assignment(hi, hj, cost, dist, no_match_cost=10.0, prev_gate=5e-3,
                                              prev_weight=1000.0)
        paths.add(used_milp)
        assert np.array_equal(chosen, joint_assignment(hi, hj, cost, dist, no_match_cost=10.0, prev_gate=5e-3,
                                                       prev_weight=1000.0))
        ref_val, ref_set = _brute_force(hi, hj, cost, dist, 10.0, 5e-3, 1000.0)
        # the objective of the MILP's choice equals the exhaustive optimum
        val, _ = _brute_force(hi[chosen], hj[chosen], cost[chosen], dist[chosen], 10.0, 5e-3, 1000.0)
        assert len({*hi[chosen]}) == len(chosen) and len({*hj[chosen]}) == len(chosen)
        assert val == pytest.approx(ref_val, abs=1e-9)
    assert paths == {False, True}  # both the relaxation's certificate and the integer programme were used


def test_rods_shortened_in_one_view_are_matched_on_one_end():
    """A third of the rods shortened in camera 2 by 20–50 % at one end (an occluding rod over it), a sixth run
    on by 20 % in camera 1 (a touching rod of a similar colour): the two-end gate leaves them unmatched; the
    one-end pass matches them to the right partner, with both true endpoints (the far end from the whole
    view; matched rods of the wrong length repaired), and the rods seen whole keep their two-end matches."""
    rig = truth_rig()
    exp = mixture()
    rng = np.random.default_rng(15)
    p1, p2, col = scene(rig, rng, per_color=10)
    n = len(col)
    short = np.arange(n) % 3 == 0
    long_ = np.arange(n) % 6 == 1
    f = rng.uniform(0.2, 0.5, n)[:, None]
    end = rng.random(n) < 0.5  # which end is hidden
    s1 = np.where((short & end)[:, None], p1 + f * (p2 - p1), p1)
    s2 = np.where((short & ~end)[:, None], p2 + f * (p1 - p2), p2)
    l2 = np.where(long_[:, None], p2 + 0.2 * (p2 - p1), p2)
    (d1, o1), _ = frame_detections(rng, rig, p1, l2, col, noise=0.3)
    _, (d2, o2) = frame_detections(rng, rig, s1, s2, col, noise=0.3)
    plain = match_frame(d1, d2, rig, exp, options=MatchOptions(one_end=False))
    fm = match_frame(d1, d2, rig, exp)
    changed = short | long_
    for m in (plain, fm):
        assert np.all(o1[m.det[m.matched, 0]] == o2[m.det[m.matched, 1]])  # no wrong partner either way
    _, ge_plain, _ = score(plain, o1, o2, p1, p2)
    assert ge_plain <= n - 0.6 * changed.sum()  # most changed rods: unmatched or with a wrong end
    g, ge, e = score(fm, o1, o2, p1, p2)
    # 3 rods keep a short end: they lie near an epipolar plane (both endpoint pairings within the gate), where
    # the other view's plane fixes no far end
    assert g == n and ge >= n - 3
    assert np.median(e) <= 0.08e-3 and np.quantile(e, 0.9) <= 0.15e-3  # measured 0.048 / 0.083 mm
    # p1 is the end at camera 1's first endpoint (where camera 1 saw the rod whole)
    m = fm.matched
    whole1 = ~long_[o1[fm.det[m, 0]]]
    a = rig["cam1"].project(fm.p1[m][whole1])
    b = np.stack([d1["x1"], d1["y1"]], 1)[fm.det[m, 0][whole1]]
    assert np.median(np.linalg.norm(a - b, axis=1)) < 1.0
    # FrameMatch.one_end marks the one-end matches: changed rods only, most of them
    t1 = o1[fm.det[m, 0]]
    assert not fm.one_end[m][~changed[t1]].any() and fm.one_end[m][changed[t1]].mean() >= 0.8
    assert not fm.one_end[~m].any() and not plain.one_end.any()
    # the rods seen whole are matched as before
    whole = ~changed[o1[plain.det[plain.matched, 0]]]
    assert np.allclose(np.sort(plain.p1[plain.matched][whole], axis=0),
                       np.sort(fm.p1[m][~changed[o1[fm.det[m, 0]]]], axis=0))
    with pytest.raises(ValueError, match="one_end"):
        MatchOptions(one_end="yes")


def test_validation_errors():
    rig = make_rig()
    exp = mixture()
    det = {"color": np.array([0, 9]), "x1": np.zeros(2), "y1": np.zeros(2), "x2": np.ones(2), "y2": np.ones(2)}
    good = {**det, "color": np.array([0, 1])}
    with pytest.raises(ValueError, match="dets1: unknown colour index 9"):
        match_frame(det, good, rig, exp)
    with pytest.raises(ValueError, match="dets2: lacks column 'y2'"):
        match_frame(good, {k: v for k, v in good.items() if k != "y2"}, rig, exp)
    with pytest.raises(ValueError, match="gate_px"):
        MatchOptions(gate_px=0)
    with pytest.raises(ValueError, match="length_range"):
        MatchOptions(length_range=(1.2, 1.5))
    with pytest.raises(ValueError, match="backend"):
        StereoMatcher(rig, exp, backend="cuda")
    with pytest.raises(ValueError, match="two cameras"):
        StereoMatcher(rig.select(["cam1"]), exp)
    # empty frames and NaN rows
    empty = {k: v[:0] for k, v in good.items()}
    fm = match_frame(empty, good, rig, exp)
    assert isinstance(fm, FrameMatch) and len(fm) == 2 and not fm.matched.any()
    nan = {**good, "x1": np.array([np.nan, 0.0])}
    fm = match_frame(nan, good, rig, exp)
    assert len(fm) >= 2
