"""The `rodtrack track` stage: experiment file in, /rods with track ids out."""

import numpy as np
import pytest

from tests.tracker.link_standin import make_drop, make_rig, observe, rod_lengths, triangulated
from tracker import store
from tracker.cli import main
from tracker.config import mixture
from tracker.evaluate import tracking_metrics
from tracker.link import link_rods, pairing_alternatives, single_view_rays, track_experiment
from tracker.store import CorrectedDataError, StoreError, Table

LENGTHS = rod_lengths(mixture())


@pytest.fixture(scope="module")
def drop():
    return make_drop(mixture(), n_frames=150, seed=11)


@pytest.fixture
def exp_file(tmp_path, drop):
    rig = make_rig()
    rods, dets = observe(drop, LENGTHS, noise=0.3e-3, drop=0.02, single_view=0.05, rig=rig, px_noise=3.0, seed=12)
    rods = triangulated(rods, dets, rig)  # as reconstruct makes them from the detections
    truth = rods["truth"]
    rods = Table({k: v for k, v in rods.columns.items() if k != "truth"}, {"stage": "reconstruct",
                                                                          "cameras": ["cam1", "cam2"]})
    path = tmp_path / "exp.h5"
    store.create(path, mixture())
    store.write_calibration(path, rig.to_store_dict())
    store.write_tables(path, {"rods": rods, **{f"detections/{c}": t for c, t in dets.items()},
                              "truth/states": drop})
    return path, rods, truth


def test_track_fills_particle_and_keeps_everything_else(exp_file, capsys):
    path, rods, truth = exp_file
    before = set(store.list_tables(path))
    assert main(["track", str(path), "--memory", "5", "--correct-pairings", "--single-view"]) == 0
    out = capsys.readouterr().out
    assert "96 tracks" in out and "gaps closed" in out and "frames/s" in out
    linked = store.read_table(path, "rods")
    assert set(store.list_tables(path)) == before
    assert len(linked) == len(rods)
    np.testing.assert_array_equal(linked["det"], rods["det"])
    np.testing.assert_array_equal(linked["frame"], rods["frame"])
    sv = ~np.isfinite(rods["p1"][:, 0])
    assert np.all(linked["particle"][~sv] >= 0)
    assert np.mean(linked["particle"][sv] >= 0) > 0.95  # single-view rows linked through their rays
    # the same as the array-level API with the rays of the stored calibration and detections
    rig = make_rig()
    dets = {c: store.read_table(path, f"detections/{c}") for c in rig.names}
    expect, _ = link_rods(rods, fps=100.0, memory=5, rays=single_view_rays(rods, dets, rig),
                          alternatives=pairing_alternatives(rods, dets, rig))
    np.testing.assert_array_equal(linked["particle"], expect["particle"])
    np.testing.assert_array_equal(linked["p1"], expect["p1"])
    m = tracking_metrics(linked, store.read_table(path, "truth/states"), LENGTHS)
    assert m.id_switches <= 4  # two same-colour collisions with a rod missing in them (docs/tracking.md)
    assert m.idf1 >= 0.95  # of all truth, 2 % of which never reached the linker and 5 % only in one view
    attrs = store.group_attrs(path, "rods")
    assert attrs["stage"] == "reconstruct" and attrs["cameras"] == ["cam1", "cam2"]
    assert attrs["link_parameters"]["memory"] == 5 and attrs["link_parameters"]["fps"] == 100.0
    assert attrs["link_summary"]["n_tracks"] == 96
    assert attrs["link_single_view_rays"] is True and attrs["link_pairing_alternatives"] is True
    changed = np.any(linked["p1"] != rods["p1"], axis=1) & np.any(linked["p1"] != rods["p2"], axis=1)
    assert attrs["link_summary"]["pairings_corrected"] == np.sum(changed & ~sv) > 0
    # linking again gives the same result
    assert main(["track", str(path), "--quiet", "--memory", "5", "--correct-pairings", "--single-view"]) == 0
    assert capsys.readouterr().out == ""
    np.testing.assert_array_equal(store.read_table(path, "rods")["particle"], linked["particle"])


def test_options_reach_the_linker(exp_file, capsys):
    path, _, _ = exp_file
    assert main(["track", str(path), "--min-length", "1000", "--max-speed", "2.0"]) == 0
    attrs = store.group_attrs(path, "rods")
    assert attrs["link_parameters"]["min_length"] == 1000 and attrs["link_parameters"]["max_speed"] == 2.0
    assert np.all(store.read_table(path, "rods")["particle"] == -1)
    assert attrs["link_summary"]["stubs_dropped"] == 96
    assert attrs["link_parameters"]["pairing_pass"] is False  # --correct-pairings not given


def test_no_single_view_leaves_single_view_rows_unlinked(exp_file):
    path, rods, _ = exp_file
    track_experiment(path, single_view=False)
    linked = store.read_table(path, "rods")
    sv = ~np.isfinite(rods["p1"][:, 0])
    assert sv.any() and np.all(linked["particle"][sv] == -1)
    assert np.all(linked["particle"][~sv] >= 0)
    attrs = store.group_attrs(path, "rods")
    assert attrs["link_single_view_rays"] is False and attrs["link_summary"]["single_view_linked"] == 0


def test_hand_corrected_rods_are_kept_unless_forced(exp_file, capsys):
    path, rods, _ = exp_file
    corrected = Table(rods.columns, {**rods.attrs, "corrected": True})
    store.write_tables(path, {"rods": corrected})
    raw = path.read_bytes()
    assert main(["track", str(path)]) == 2
    err = capsys.readouterr().err
    assert "hand corrections" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert path.read_bytes() == raw
    with pytest.raises(CorrectedDataError):
        track_experiment(path)
    assert main(["track", str(path), "--force"]) == 0
    assert np.all(store.read_table(path, "rods")["particle"][np.isfinite(rods["p1"][:, 0])] >= 0)


def test_without_calibration_single_view_rows_stay_unlinked(tmp_path, drop):
    rods, _ = observe(drop, LENGTHS, noise=0.3e-3, single_view=0.05, rig=make_rig(), seed=13)
    path = tmp_path / "exp.h5"
    store.create(path, mixture(), tables={"rods": rods})
    summary = track_experiment(path)
    assert summary.single_view_linked == 0 and summary.n_tracks == 96
    assert store.group_attrs(path, "rods")["link_single_view_rays"] is False


def test_bad_files_end_with_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.h5"
    assert main(["track", str(missing)]) == 2
    assert "nope.h5" in capsys.readouterr().err
    path = tmp_path / "exp.h5"
    store.create(path, mixture())
    assert main(["track", str(path)]) == 2
    err = capsys.readouterr().err
    assert "/rods" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(StoreError, match="has no table /rods"):
        track_experiment(path)
    store.write_tables(path, {"rods": Table.empty("rods")})
    assert main(["track", str(path), "--memory", "-2"]) == 2
    assert "memory: must be an integer >= 0" in capsys.readouterr().err


def test_command_defaults_are_memory_30_without_single_view_linking(exp_file):
    """The defaults measured best on the full mixture drop's detected rods (docs/tracking.md)."""
    path, rods, _ = exp_file
    assert main(["track", str(path), "--quiet"]) == 0
    attrs = store.group_attrs(path, "rods")
    assert attrs["link_parameters"]["memory"] == 30
    assert attrs["link_single_view_rays"] is False
    linked = store.read_table(path, "rods")
    sv = ~np.isfinite(rods["p1"][:, 0])
    assert np.all(linked["particle"][sv] == -1) and np.all(linked["particle"][~sv] >= 0)


def test_the_stage_caps_the_gates_by_default(exp_file):
    """`rodtrack track` and the pipeline cap the link gates at STAGE_MAX_SPEED (`link_rods` itself does not);
    ``--max-speed 0`` removes the cap. On the full drop's detected rods the cap takes the identity switches
    from 461 to 280 (docs/tracking.md)."""
    from tracker.commands._common import MAX_SPEED
    from tracker.link import STAGE_MAX_SPEED
    from tracker.pipeline import TrackOptions

    path, _, _ = exp_file
    assert TrackOptions().max_speed == STAGE_MAX_SPEED == MAX_SPEED == 1.5
    assert main(["track", str(path), "--quiet", "--force"]) == 0
    assert store.group_attrs(path, "rods")["link_parameters"]["max_speed"] == STAGE_MAX_SPEED
    assert main(["track", str(path), "--quiet", "--force", "--max-speed", "0"]) == 0
    assert store.group_attrs(path, "rods")["link_parameters"]["max_speed"] is None
