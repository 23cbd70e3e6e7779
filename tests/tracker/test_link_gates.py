"""The gates of tracker.link on slow, noisy tracks: the chord speed over a gap and the quantile speed floor.

A rod at rest observed with row errors of ~1 mm has a two-point velocity of ~0.1 m/s, which a gap of ten
frames turns into a prediction 10–20 mm off and a gate of ~50 mm, wide enough to take a ghost or another rod
of its colour. `LinkParameters.speed_window` (chord over the last 3D rows) and `pop_quantile` (the colour's
speed floor as a quantile, not the mean that a few fast ghost tracks pull up) are checked here on
constructed cases, and the numba kernel against the numpy reference where both matter. `link_rods` keeps
the previous gates by default (2, the mean); the stage (`track_experiment`) uses these where it offers the
other endpoint pairings; the DEM drops with those settings are in test_link_dem.py.
"""

import numpy as np
import pytest

from tests.tracker.link_standin import make_drop, observe, rod_lengths
from tracker.config import mixture
from tracker.link import STAGE_POP_QUANTILE, STAGE_SPEED_WINDOW, LinkError, LinkParameters, _quantile, link_rods
from tracker.store import Table

FPS = 100.0
LENGTHS = rod_lengths(mixture())


def _rods(rows: list[tuple[int, np.ndarray]]) -> Table:
    """Rows (frame, centre) of x-aligned 10 mm rods of colour 0."""
    n = len(rows)
    c = np.array([r[1] for r in rows], float)
    half = np.array([0.005, 0.0, 0.0])
    return Table({"frame": np.array([r[0] for r in rows], np.int32), "particle": np.full(n, -1, np.int32),
                  "color": np.zeros(n, np.int16), "rodtype": np.ones(n, np.int16), "p1": c - half, "p2": c + half,
                  "reproj_err": np.zeros(n, np.float32), "det": np.zeros((n, 2), np.int32)})


def _slow_rod_then_other_rod() -> Table:
    # a rod at rest for 20 frames, its last two rows 0.8 mm either side of it (two-point speed 0.16 m/s
    # towards -x), then 10 frames missing, and another rod of its colour 30 mm away along -x
    rng = np.random.default_rng(3)
    rows = [(f, rng.normal(scale=1e-4, size=3)) for f in range(18)]
    rows += [(18, np.array([0.8e-3, 0.0, 0.0])), (19, np.array([-0.8e-3, 0.0, 0.0]))]
    rows += [(30 + k, np.array([-0.030, 0.0, 0.0])) for k in range(5)]
    return _rods(rows)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_slow_track_over_a_gap_is_not_carried_onto_a_rod_30_mm_away(backend):
    rods = _slow_rod_then_other_rod()
    other = rods["frame"] >= 30
    # two-point: prediction 17.6 mm towards the other rod, gate 2 + 3 · 0.16 · 0.11 = 55 mm -> taken
    old, _ = link_rods(rods, fps=FPS, memory=15, min_length=1, speed_window=2, backend=backend)
    assert np.all(old["particle"][other] == old["particle"][0])
    # chord over the last 5 rows: 0.02 m/s, prediction 2 mm off, gate 8.6 mm -> a new track
    new, summary = link_rods(rods, fps=FPS, memory=15, min_length=1, speed_window=5, backend=backend)
    assert np.all(new["particle"][other] != new["particle"][0]) and summary.n_tracks == 2
    assert np.all(new["particle"][~other] == new["particle"][0])


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_speed_floor_is_a_quantile_not_the_mean(backend):
    # four rods at rest 0.1 m apart and one at 1 m/s: the mean speed 0.2 m/s, ×3 over the 6 frames
    # since rod 0's last row, makes a 38 mm gate around it; the 0.4 quantile (0 m/s) keeps it at 2 mm
    rows = []
    for f in range(10):
        rows += [(f, np.array([0.1 * k, 0.0, 0.0])) for k in (1, 2, 3)]
        rows.append((f, np.array([-0.3, 0.01 * f, 0.0])))
        if f < 4:
            rows.append((f, np.zeros(3)))
    rows.append((9, np.array([0.0, 0.025, 0.0])))  # a rod 25 mm from rod 0, which is gone since frame 3
    rods = _rods(rows)
    rods = rods.select(np.argsort(rods["frame"], kind="stable"))
    last = len(rods) - 1
    first0 = int(np.flatnonzero(np.all(rods["p1"] == [-0.005, 0, 0], axis=1))[0])
    mean, _ = link_rods(rods, fps=FPS, memory=6, min_length=1, pop_quantile=None, backend=backend)
    assert mean["particle"][last] == mean["particle"][first0]
    q, _ = link_rods(rods, fps=FPS, memory=6, min_length=1, pop_quantile=0.4, backend=backend)
    assert q["particle"][last] != q["particle"][first0]


def test_quantile_is_numpys_linear_quantile():
    from tracker._link_kernels import _quantile_est

    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 17):
        x = rng.random(n)
        est = rng.random(n) < 0.7
        est[0] = True
        for q in (0.0, 0.25, 0.4, 0.5, 1.0):
            want = np.quantile(x[est], q)
            assert _quantile(x[est], q) == pytest.approx(want, rel=1e-12, abs=1e-15)
            assert _quantile_est(x, est, int(est.sum()), q) == pytest.approx(want, rel=1e-12, abs=1e-15)


@pytest.fixture(scope="module")
def cooling():
    states = make_drop(mixture(), n_frames=700, seed=2)
    return states.select(states["frame"] >= 450)


def test_numba_kernel_matches_numpy_with_chord_gates_on_a_slow_noisy_drop(cooling):
    # the cooling phase (rods at ~1-2 cm/s) with 1 mm row noise and 30 % of the rods missing: the chord
    # branch decides there (the ids differ from speed_window=2), and both backends take the same decisions
    rods, _ = observe(cooling, LENGTHS, noise=1e-3, drop=0.30, seed=7)
    kw = {"memory": 15, "speed_window": STAGE_SPEED_WINDOW, "pop_quantile": STAGE_POP_QUANTILE}
    a, sa = link_rods(rods, fps=FPS, **kw, backend="numba")
    b, sb = link_rods(rods, fps=FPS, **kw, backend="numpy")
    np.testing.assert_array_equal(a["particle"], b["particle"])
    np.testing.assert_array_equal(a["p1"], b["p1"])
    assert sa.gaps_closed == sb.gaps_closed and sa.swaps_repaired == sb.swaps_repaired
    two, _ = link_rods(rods, fps=FPS, memory=15, pop_quantile=STAGE_POP_QUANTILE, backend="numba")
    assert np.any(two["particle"] != a["particle"])


@pytest.mark.parametrize("kw, msg", [({"speed_window": 1}, "speed_window"), ({"pop_quantile": 1.5}, "pop_quantile"),
                                     ({"pop_quantile": True}, "pop_quantile"), ({"speed_window": 4.0}, "speed_window")])
def test_bad_gate_options_are_refused(kw, msg):
    with pytest.raises(LinkError, match=msg):
        LinkParameters(fps=FPS, **kw)
