"""tracker.evaluate on constructed cases (one identity switch, one missed rod, one false collision change the
metrics by the expected amount), and `evaluate_experiment` / ``rodtrack evaluate`` on a hand-made drop.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_analysis import make_truth_drop, measured_copy

from tracker import store
from tracker.cli import main
from tracker.evaluate import (
    collision_frames,
    collision_metrics,
    detection_metrics,
    evaluate_experiment,
    tracking_metrics,
    truth_endpoints,
    truth_events,
)
from tracker.store import Table

N_RODS, N_FRAMES = 4, 20
LENGTHS = np.array([0.01, 0.01])


def _truth():
    """4 rods (two share colour 0, two colour 1) moving in straight lines, ≥ 1 cm apart."""
    frames = np.repeat(np.arange(N_FRAMES), N_RODS)
    particle = np.tile(np.arange(N_RODS), N_FRAMES)
    start = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.02, 0.0], [0.02, 0.02, 0.0]])
    vel = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1], [-0.1, 0.0, 0.0]])
    center = start[particle] + vel[particle] * frames[:, None] / 100.0
    axis = np.tile([0.0, 0.0, 1.0], (len(frames), 1))
    return Table({"frame": frames, "particle": particle, "rodtype": np.tile([1, 1, 2, 2], N_FRAMES),
                  "color": np.tile([0, 0, 1, 1], N_FRAMES), "center": center, "axis": axis,
                  "quat": np.tile([1.0, 0, 0, 0], (len(frames), 1)), "velocity": vel[particle],
                  "omega": np.zeros((len(frames), 3))})


def _tracked(states, offset=10):
    p1, p2 = truth_endpoints(states, LENGTHS)
    return Table({"frame": states["frame"], "particle": states["particle"] + offset, "color": states["color"],
                  "rodtype": states["rodtype"], "p1": p1, "p2": p2})


def test_perfect_tracks_score_perfectly():
    st = _truth()
    m = tracking_metrics(_tracked(st), st, LENGTHS)
    assert (m.idf1, m.mota, m.id_switches) == (1.0, 1.0, 0)
    assert m.track_to_truth == {10: 0, 11: 1, 12: 2, 13: 3}


def test_one_identity_switch():
    st = _truth()
    rods = _tracked(st)
    late = (rods["particle"] == 10) & (rods["frame"] >= 10)
    rods["particle"] = np.where(late, 20, rods["particle"])  # rod 0 continues as a new track from frame 10
    m = tracking_metrics(rods, st, LENGTHS)
    gt = N_RODS * N_FRAMES
    assert m.id_switches == 1
    assert m.mota == pytest.approx(1 - 1 / gt)
    # IDTP loses the 10 frames of the second track of rod 0: 2 · 70 / (80 + 80)
    assert m.idf1 == pytest.approx(2 * (gt - 10) / (2 * gt))
    assert (m.false_negatives, m.false_positives) == (0, 0)


def test_two_tracks_swapping_identities_are_two_switches():
    st = _truth()
    rods = _tracked(st)
    late = rods["frame"] >= 15
    swap = {10: 11, 11: 10}
    rods["particle"] = np.where(late, [swap.get(int(p), int(p)) for p in rods["particle"]], rods["particle"])
    m = tracking_metrics(rods, st, LENGTHS)
    assert m.id_switches == 2
    assert m.mota == pytest.approx(1 - 2 / (N_RODS * N_FRAMES))


def test_one_missed_rod():
    st = _truth()
    rods = _tracked(st)
    rods = rods.select(~((rods["particle"] == 12) & (rods["frame"] == 5)))
    m = tracking_metrics(rods, st, LENGTHS)
    gt = N_RODS * N_FRAMES
    assert (m.false_negatives, m.false_positives, m.id_switches) == (1, 0, 0)
    assert m.mota == pytest.approx(1 - 1 / gt)
    assert m.idf1 == pytest.approx(2 * (gt - 1) / (gt + gt - 1))


def _truth_detections():
    rng = np.random.default_rng(0)
    n = 30
    x1, y1 = rng.uniform(100, 1100, n), rng.uniform(100, 800, n)
    ang = rng.uniform(0, np.pi, n)
    return Table({"frame": np.repeat(np.arange(3), 10), "particle": np.tile(np.arange(10), 3),
                  "color": np.tile(np.arange(10) % 3, 3), "x1": x1, "y1": y1,
                  "x2": x1 + 60 * np.cos(ang), "y2": y1 + 60 * np.sin(ang), "visible": np.ones(n)})


def test_one_missed_detection():
    truth = _truth_detections()
    det = Table({k: truth[k] for k in ("frame", "color", "x1", "y1", "x2", "y2")})
    m = detection_metrics(truth, det)
    assert (m.recall, m.precision) == (1.0, 1.0)
    m = detection_metrics(truth, det.select(np.arange(len(det)) != 7))
    assert m.recall == pytest.approx(29 / 30)
    assert m.precision == 1.0


def _truth_collisions():
    # particle 0 meets 1 at frames 3 and 12, particle 2 hits wall -1 at frame 8 (time in s at 100 fps)
    return Table({"time": np.array([0.03, 0.12, 0.08]), "i": np.array([0, 0, 2]), "j": np.array([1, 1, -1])})


def test_one_false_collision():
    tev = truth_events(_truth_collisions(), fps=100.0)
    mapping = {10 + p: p for p in range(N_RODS)}
    det = Table({"frame": tev["frame"], "particle": tev["particle"] + 10, "kind": tev["kind"]})
    m = collision_metrics(det, tev, mapping)
    assert (m.particle_precision, m.particle_recall, m.wall_f1) == (1.0, 1.0, 1.0)
    n = m.n_truth_particle
    assert n == 4  # two contacts, each an event of both partners
    # one detected particle collision of rod 3 at frame 16, where nothing happened
    false = Table({"frame": np.append(det["frame"], 16.0), "particle": np.append(det["particle"], 13),
                   "kind": np.append(det["kind"], 0)})
    m = collision_metrics(false, tev, mapping)
    assert m.particle_precision == pytest.approx(n / (n + 1))
    assert m.particle_recall == 1.0
    assert m.particle_f1 == pytest.approx(2 * n / (2 * n + 1))
    assert (m.wall_precision, m.wall_recall) == (1.0, 1.0)


# --------------------------------------------------------------------------------------------------------
# evaluate_experiment and the command
# --------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    sim = d / "sim.h5"
    exp, _ = make_truth_drop(sim, n_rods=48, seed=9, cooling_frames=150, energy_table=False)
    # truth detections of cam1 for the tracked rods, and a perfect copy of them as detections
    st = store.read_table(sim, "truth/states")
    st = st.select(np.isin(st["color"], exp.palette.tracked))
    p1, p2 = truth_endpoints(st, np.array([r.length for r in exp.rod_types]))
    px1, px2 = 640 + p1[:, :2] * 1e4, 640 + p2[:, :2] * 1e4
    td = Table({"frame": st["frame"], "particle": st["particle"], "x1": px1[:, 0], "y1": px1[:, 1],
                "x2": px2[:, 0], "y2": px2[:, 1], "visible": np.ones(len(st))})
    store.write_table(sim, "truth/detections/cam1", td)
    meas = d / "exp.h5"
    measured_copy(sim, meas)
    det = Table({"frame": st["frame"], "color": st["color"], "x1": px1[:, 0], "y1": px1[:, 1], "x2": px2[:, 0],
                 "y2": px2[:, 1], "width": np.full(len(st), 6.0), "score": np.ones(len(st))})
    store.write_table(meas, "detections/cam1", det)
    return sim, meas, len(st)


def test_evaluate_experiment_of_a_perfect_measurement(files):
    sim, meas, n_rows = files
    m = evaluate_experiment(meas, sim)
    assert m["files"] == {"exp": str(meas), "truth": str(sim)}
    assert m["detection"]["cam1"]["recall"] == 1.0 and m["detection"]["cam1"]["precision"] == 1.0
    assert m["reconstruction"]["err_median_mm"] == pytest.approx(0.0, abs=1e-9)
    assert (m["tracking"]["idf1"], m["tracking"]["mota"], m["tracking"]["id_switches"]) == (1.0, 1.0, 0)
    assert m["tracking"]["n_truth"] == n_rows
    assert m["velocity"]["velocity_rmse"] == pytest.approx(0.0, abs=1e-12)
    assert m["velocity"]["omega_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert m["velocity"]["velocity_rmse_away"] == pytest.approx(0.0, abs=1e-12)
    assert 0 < m["velocity"]["n_away"] < m["velocity"]["n"]
    assert m["collisions"]["particle_f1"] == 1.0 and m["collisions"]["wall_f1"] == 1.0
    ph = m["physics"]
    for name in ("thin", "thick"):
        for kind in ("total", "trans", "rot"):
            assert ph["haff_tau"][name][kind]["rel_error"] == pytest.approx(0.0, abs=1e-9)
            assert ph["haff_tau"][name][kind]["truth_all"] > 0
    assert ph["E1_E2"]["rel_error"] == pytest.approx(0.0, abs=1e-9)
    assert m["skipped"] == {}
    json.dumps(m, allow_nan=False)  # strict JSON


def test_evaluate_experiment_sees_one_identity_switch(files, tmp_path):
    sim, meas, n_rows = files
    bad = tmp_path / "exp.h5"
    bad.write_bytes(meas.read_bytes())
    rods = store.read_table(bad, "rods")
    pid = int(rods["particle"][0])
    late = (rods["particle"] == pid) & (rods["frame"] > 100)
    n_late = int(late.sum())
    rods["particle"] = np.where(late, 999, rods["particle"])
    store.write_table(bad, "rods", rods)
    m = evaluate_experiment(bad, sim)
    assert m["tracking"]["id_switches"] == 1
    assert m["tracking"]["mota"] == pytest.approx(1 - 1 / n_rows)
    assert m["tracking"]["idf1"] == pytest.approx(1 - n_late / n_rows)


def test_evaluate_skips_what_the_file_lacks(files, tmp_path):
    sim, _, _ = files
    empty = tmp_path / "e.h5"
    store.create(empty, store.read_experiment(sim))
    m = evaluate_experiment(empty, sim)
    assert set(m) == {"files", "skipped"}
    assert "no /rods" in m["skipped"]["tracking"] and "no /fit" in m["skipped"]["physics"]
    with pytest.raises(store.StoreError, match="no /truth/states"):
        evaluate_experiment(sim, empty)


def test_cli_evaluate_json_table_and_report(files, tmp_path, capsys):
    sim, meas, _ = files
    assert main(["evaluate", str(meas), "--truth", str(sim), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert set(m) >= {"detection", "reconstruction", "tracking", "velocity", "collisions", "physics"}
    assert m["tracking"]["idf1"] == 1.0
    rep = tmp_path / "rep"
    assert main(["evaluate", str(meas), "--truth", str(sim), "--report", str(rep)]) == 0
    out = capsys.readouterr().out
    assert "tracking.idf1" in out and "physics.haff_tau.thin.total.rel_error" in out
    assert f"report: {rep / 'report.html'}" in out
    page = (rep / "report.html").read_text(encoding="utf-8")
    assert "Accuracy against the simulator" in page and "id_switches" in page
    assert main(["evaluate", str(meas), "--truth", str(tmp_path / "none.h5")]) == 2
    assert "none.h5" in capsys.readouterr().err


def test_collision_frames_round_outwards():
    ev = Table({"frame": np.array([10.4, 3.0]), "particle": np.array([3, 5])})
    got = collision_frames(ev, tol_frames=2.0)
    assert got.tolist() == [[f, 3] for f in range(8, 14)] + [[f, 5] for f in range(1, 6)]
    assert collision_frames(ev.select(np.zeros(2, bool))).shape == (0, 2)


def test_velocity_away_from_collisions_leaves_out_only_their_frames(files, tmp_path):
    # the fitted velocities wrong by 0.1 m/s within ±2 frames of every true collision of a rod, right elsewhere
    sim, meas, _ = files
    bad = tmp_path / "exp.h5"
    bad.write_bytes(meas.read_bytes())
    exp = store.read_experiment(sim)
    tev = truth_events(store.read_table(sim, "truth/collisions"), fps=exp.fps)
    near = {(int(f), int(p)) for f, p in collision_frames(tev)}
    fit = store.read_table(bad, "fit")
    # track id = truth id + 100 (measured_copy)
    hit = np.array([(int(f), int(p) - 100) in near for f, p in zip(fit["frame"], fit["particle"], strict=True)])
    assert 0 < hit.mean() < 0.9
    fit["velocity"] = fit["velocity"] + 0.1 * hit[:, None]
    store.write_table(bad, "fit", fit)
    m = evaluate_experiment(bad, sim)["velocity"]
    assert m["velocity_rmse"] > 0.1
    assert m["velocity_rmse_away"] == pytest.approx(0.0, abs=1e-12)
    assert m["n_away"] == int((~hit).sum())
