import json

import numpy as np
import pytest
from recon_helpers import frame_detections, random_rods, truth_rig, visible_rods

from reconstruct.camera import StereoRig, load_calibration
from reconstruct.match import reconstruct_experiment, rod_distance
from tracker import store
from tracker.cli import main
from tracker.config import mixture
from tracker.store import Table


def _experiment_file(tmp_path, *, frames=6, per_color=6, names=("cam1", "cam2"), drop_every=0, seed=20):
    """An experiment file with /detections of two cameras for a drifting set of rods; returns path, truth."""
    rig = truth_rig()
    exp = mixture()
    rng = np.random.default_rng(seed)
    P1, P2, C = [], [], []
    for c in range(8):
        p1, p2 = random_rods(rng, 8 * per_color, half=(0.04, 0.028, 0.028))
        ok = visible_rods(rig, p1, p2, margin=40)
        P1.append(p1[ok][:per_color])
        P2.append(p2[ok][:per_color])
        C += [c] * per_color
    p1, p2, col = np.concatenate(P1), np.concatenate(P2), np.array(C)
    vel = rng.normal(0, 0.02, p1.shape)
    cols = {n: {k: [] for k in ("frame", "color", "x1", "y1", "x2", "y2", "width", "score")} for n in names}
    truth = []
    for f in range(frames):
        q1, q2 = p1 + vel * f / 100, p2 + vel * f / 100
        truth.append((q1, q2))
        dets = frame_detections(rng, rig, q1, q2, col, noise=0.3)
        for (d, order), n in zip(dets, names, strict=True):
            keep = np.ones(len(col), bool)
            if drop_every and n == names[1]:
                keep = (np.arange(len(col)) + f) % drop_every != 0
            for k in ("color", "x1", "y1", "x2", "y2", "width"):
                cols[n][k].append(d[k][keep])
            cols[n]["frame"].append(np.full(keep.sum(), f + 100))
            cols[n]["score"].append(np.ones(keep.sum()))
    path = tmp_path / "exp.h5"
    tables = {f"detections/{n}": Table({k: np.concatenate(v) for k, v in cols[n].items()}) for n in names}
    store.create(path, exp.replace(cameras=tuple(names)), tables=tables)
    return path, rig, truth


def _check_rods(path, rig, truth, names=("cam1", "cam2")):
    rods = store.read_table(path, "rods")
    dets = [store.read_table(path, f"detections/{n}") for n in names]
    assert rods.attrs["cameras"] == list(names)
    assert np.all(rods["particle"] == -1)
    m = np.all(rods["det"] >= 0, axis=1)
    # each matched rod reprojects onto the detections it points at, in both cameras
    for c, cam in enumerate(rig.values()):
        d = dets[c]
        rows = rods["det"][m, c]
        a = np.stack([d["x1"][rows], d["y1"][rows]], 1)
        b = np.stack([d["x2"][rows], d["y2"][rows]], 1)
        q1, q2 = cam.project(rods["p1"][m]), cam.project(rods["p2"][m])
        e = np.minimum(np.linalg.norm(q1 - a, axis=1) + np.linalg.norm(q2 - b, axis=1),
                       np.linalg.norm(q1 - b, axis=1) + np.linalg.norm(q2 - a, axis=1))
        assert np.median(e) < 1.0 and e.max() < 4.0
        assert np.all(d["frame"][rows] == rods["frame"][m])
    # and lies on a true rod of that frame
    for f, (q1, q2) in enumerate(truth):
        sel = m & (rods["frame"] == f + 100)
        d = rod_distance(rods["p1"][sel][:, None], rods["p2"][sel][:, None], q1[None], q2[None]).min(axis=1)
        assert np.median(d) < 0.15e-3
    assert np.all(rods["reproj_err"][m] < 2.0) and np.all(np.isnan(rods["reproj_err"][~m]))
    assert np.all(np.isnan(rods["p1"][~m]))
    return rods


def test_reconstruct_experiment_writes_rods_and_calibration(tmp_path):
    path, rig, truth = _experiment_file(tmp_path, drop_every=5)
    rods = reconstruct_experiment(path, rig, quiet=True, calibration_attrs={"source": "test"})
    back = _check_rods(path, rig, truth)
    assert len(back) == len(rods)
    ndet = [len(store.read_table(path, f"detections/{n}")) for n in ("cam1", "cam2")]
    m = np.all(back["det"] >= 0, axis=1)
    assert m.sum() == ndet[1]  # every camera-2 detection matched; the hidden ones left camera-1 singles
    assert len(back) == ndet[0] + ndet[1] - m.sum()
    cal = StereoRig.from_store_dict(store.read_calibration(path))
    assert cal.names == ["cam1", "cam2"]
    assert np.allclose(cal["cam2"].K, rig["cam2"].K) and np.allclose(cal["cam2"].dist, rig["cam2"].dist)
    assert store.group_attrs(path, "calibration")["source"] == "test"
    assert back.attrs["n_frames"] == 6 and back.attrs["joint"] is True
    assert back.attrs["n_one_end"] == 0  # whole rods: matched on both ends


def test_corrected_rods_are_protected(tmp_path):
    path, rig, truth = _experiment_file(tmp_path, frames=2)
    reconstruct_experiment(path, rig, quiet=True)
    rods = store.read_table(path, "rods")
    store.write_table(path, "rods", rods, attrs={"corrected": True})
    before = path.read_bytes()
    with pytest.raises(store.CorrectedDataError, match="hand corrections"):
        reconstruct_experiment(path, rig, quiet=True)
    assert path.read_bytes() == before  # nothing written, /calibration included
    reconstruct_experiment(path, rig, quiet=True, force=True)
    assert store.group_attrs(path, "rods").get("corrected") is None


def test_workers_and_joint_give_consistent_results(tmp_path):
    path, rig, truth = _experiment_file(tmp_path, frames=8)
    a = reconstruct_experiment(path, rig, quiet=True)
    b = reconstruct_experiment(path, rig, quiet=True, workers=2)
    for k in ("frame", "color", "det", "rodtype"):
        assert np.array_equal(a[k], b[k])
    assert np.allclose(a["p1"], b["p1"], equal_nan=True)
    j1 = reconstruct_experiment(path, rig, quiet=True, joint=True)
    j2 = reconstruct_experiment(path, rig, quiet=True, joint=True, workers=2)
    assert np.array_equal(j1["det"], j2["det"]) and np.allclose(j1["p1"], j2["p1"], equal_nan=True)
    assert store.group_attrs(path, "rods")["joint"] is True
    _check_rods(path, rig, truth)


def test_camera_names_and_errors(tmp_path):
    path, rig, truth = _experiment_file(tmp_path, frames=2, names=("gp1", "gp2"))
    # a two-camera calibration with other names applies in order
    rods = reconstruct_experiment(path, rig, quiet=True)
    assert rods.attrs["cameras"] == ["gp1", "gp2"]
    assert store.read_calibration(path).keys() == {"gp1", "gp2"}
    rods = reconstruct_experiment(path, rig, cams=["gp1", "gp2"], quiet=True)
    assert np.all(rods["det"] >= 0)
    with pytest.raises(ValueError, match="has no /detections/gp3"):
        reconstruct_experiment(path, rig.renamed(["gp1", "gp3"]), cams=["gp1", "gp3"], quiet=True)
    with pytest.raises(ValueError, match="two different camera names"):
        reconstruct_experiment(path, rig, cams=["gp1"], quiet=True)
    with pytest.raises(store.StoreError, match="experiment file not found"):
        reconstruct_experiment(tmp_path / "missing.h5", rig, quiet=True)


def test_unknown_colour_in_detections_is_an_error(tmp_path):
    path, rig, _ = _experiment_file(tmp_path, frames=1)
    det = store.read_table(path, "detections/cam1")
    det["color"] = np.where(np.arange(len(det)) == 3, 42, det["color"])
    store.write_table(path, "detections/cam1", det)
    with pytest.raises(ValueError, match="detections/cam1: unknown colour index 42"):
        reconstruct_experiment(path, rig, quiet=True)
    assert not store.has_group(path, "rods")


def _pt_files(tmp_path, rig):
    """The rig as a ParticleTracking calibration (camera-1 frame, mm) plus its world transform."""
    c1, c2 = rig.values()
    R = c2.R @ c1.R.T
    T = (c2.t - R @ c1.t) * 1000
    rot = c1.R.T  # camera 1 → world
    trans = c1.center * 1000
    (tmp_path / "gp.json").write_text(json.dumps({
        "CM1": c1.K.tolist(), "dist1": [c1.dist.tolist()], "CM2": c2.K.tolist(), "dist2": [c2.dist.tolist()],
        "R": R.tolist(), "T": T.reshape(3, 1).tolist(), "E": np.eye(3).tolist(), "F": np.eye(3).tolist()}))
    (tmp_path / "world.json").write_text(json.dumps({"rotation": rot.tolist(), "translation": trans.tolist()}))
    return tmp_path / "gp.json", tmp_path / "world.json"


def test_cli_reconstruct_native_and_particletracking(tmp_path, capsys):
    path, rig, truth = _experiment_file(tmp_path, frames=3)
    rig.save(tmp_path / "calibration.json")
    assert main(["reconstruct", str(path), "--calib", str(tmp_path / "calibration.json")]) == 0
    out = capsys.readouterr().out
    assert "rods in 3D" in out and "3 frames" in out
    native = store.read_table(path, "rods")
    gp, world = _pt_files(tmp_path, rig)
    assert main(["reconstruct", str(path), "--calib", str(gp), "--world", str(world), "--joint", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    pt = store.read_table(path, "rods")
    assert np.array_equal(native["det"], pt["det"])
    assert np.allclose(native["p1"], pt["p1"], atol=1e-9, equal_nan=True)
    cal = load_calibration(gp, world=world)
    assert np.allclose(cal["cam2"].t, rig["cam2"].t, atol=1e-12)
    _check_rods(path, rig, truth)


def test_cli_reconstruct_bad_input(tmp_path, capsys):
    path, rig, _ = _experiment_file(tmp_path, frames=1)
    assert main(["reconstruct", str(path), "--calib", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope.json" in err and "not found" in err
    (tmp_path / "bad.json").write_text("{")
    assert main(["reconstruct", str(path), "--calib", str(tmp_path / "bad.json")]) == 2
    assert "invalid JSON" in capsys.readouterr().err
    rig.save(tmp_path / "calibration.json")
    assert main(["reconstruct", str(path), "--calib", str(tmp_path / "calibration.json"), "--cams", "a"]) == 2
    assert "--cams" in capsys.readouterr().err
    assert main(["reconstruct", str(path), "--calib", str(tmp_path / "calibration.json"), "--gate", "-1"]) == 2
    assert "gate_px" in capsys.readouterr().err
    assert not store.has_group(path, "rods")
