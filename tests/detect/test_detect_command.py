"""``rodtrack detect`` and ``rodtrack palette learn`` on rendered frames; the detection stage API."""

import csv

import cv2
import h5py
import numpy as np
import pytest

from detect.stage import detect_experiment, detect_frames
from tracker import store
from tracker.cli import main
from tracker.config import Color, Palette, mixture


@pytest.fixture(scope="module")
def frame_dir(tmp_path_factory, mixture_frames):
    d = tmp_path_factory.mktemp("frames") / "cam1"
    d.mkdir()
    for k, (im, _) in enumerate(mixture_frames):
        cv2.imwrite(str(d / f"{k:06d}.png"), im)
    return d


def test_rodtrack_detect_writes_the_table(frame_dir, mixture_frames, tmp_path):
    from tracker.evaluate import detection_metrics

    out = tmp_path / "exp.h5"
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--tips", "--quiet"]) == 0
    t = store.read_table(out, "detections/cam1")
    assert set(np.unique(t["frame"])) == {0, 1}
    assert t["x1"].dtype == np.float32 and t["color"].dtype == np.int16
    attrs = store.group_attrs(out, "detections/cam1")
    assert attrs["method"] == "color" and attrs["n_frames"] == 2 and attrs["camera"] == "cam1"
    truth = store.Table.concat([tr for _, tr in mixture_frames])
    m = detection_metrics(truth, t, tracked=mixture().palette.tracked)
    assert m.recall >= 0.75  # the same figure as the in-memory test (PNG is lossless)
    # two worker processes give the same rows
    out2 = tmp_path / "exp2.h5"
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out2), "--tips", "--quiet",
                 "--workers", "2"]) == 0
    t2 = store.read_table(out2, "detections/cam1")
    for col in ("frame", "color", "x1", "y2", "width", "score"):
        np.testing.assert_array_equal(t[col], t2[col])
    # --expected keeps at most N per colour and frame
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--expected", "2", "--quiet"]) == 0
    t3 = store.read_table(out, "detections/cam1")
    for f in (0, 1):
        assert np.bincount(t3["color"][t3["frame"] == f]).max() <= 2


def test_rodtrack_detect_bad_input_exits_2_and_keeps_the_file(frame_dir, tmp_path, capsys):
    out = tmp_path / "exp.h5"
    assert main(["detect", str(tmp_path / "missing"), "--cam", "cam1", "--out", str(out), "--quiet"]) == 2
    assert not out.exists()
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--quiet"]) == 0
    before = out.read_bytes()
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--expected", "0"]) == 2
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--palette",
                 str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err
    assert "--expected" in err and "nope.json" in err
    assert out.read_bytes() == before


def test_rodtrack_detect_refuses_a_greyscale_frame_before_detecting(frame_dir, tmp_path, capsys, monkeypatch):
    """A greyscale frame among colour ones: one line naming it, exit 2, before any frame is decoded; the
    experiment file is left as it was."""
    from detect import frames

    out = tmp_path / "exp.h5"
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--quiet"]) == 0
    before = out.read_bytes()
    mixed = tmp_path / "cam1"
    mixed.mkdir()
    for f in sorted(frame_dir.iterdir()):
        (mixed / f.name).write_bytes(f.read_bytes())
    last = sorted(mixed.iterdir())[-1]
    cv2.imwrite(str(last), cv2.cvtColor(cv2.imread(str(last)), cv2.COLOR_BGR2GRAY))
    capsys.readouterr()
    decoded = []
    real = frames.decode_image
    monkeypatch.setattr(frames, "decode_image", lambda data: decoded.append(1) or real(data))
    assert main(["detect", str(mixed), "--cam", "cam1", "--out", str(out), "--force", "--quiet"]) == 2
    assert decoded == []  # refused from the headers, before any frame was decoded
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and last.name in err[0] and "greyscale" in err[0]
    assert out.read_bytes() == before


def test_corrected_detections_are_kept_unless_force(frame_dir, tmp_path):
    out = tmp_path / "exp.h5"
    detect_experiment(frame_dir, cam="cam1", out=out)
    with h5py.File(out, "a") as f:
        f["detections/cam1"].attrs["corrected"] = True
    with pytest.raises(store.CorrectedDataError, match="corrected"):
        detect_experiment(frame_dir, cam="cam1", out=out)
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--quiet"]) == 2
    detect_experiment(frame_dir, cam="cam1", out=out, force=True)
    assert store.group_attrs(out, "detections/cam1").get("corrected") is not True


@pytest.mark.parametrize("extra, word", [
    ({"geometry": {"bias_px": {"linear": [[2.0, 0.0], [0.0, 1.0]]}}}, "linear"),
    ({"geometry": {"bias_px": {"end_stopped": "far"}}}, "end_stopped"),
    ({"geometry": {"bias_px": {"end": 0.2, "end_stopped": float("nan")}}}, "end_stopped"),
    ({"geometry": {"bias_px": [1, 2]}}, "bias_px"),
    ({"geometry": "here"}, "geometry"),
    ({"geometry": {"roi": 5}}, "roi"),
    ({"geometry": {"roi": "abc"}}, "roi"),
    ({"geometry": {"max_length_px": -3}}, "max_length"),
    ({"background": {"priors": [float("nan")] * 10}}, "priors"),
    ({"background": {"max_mahalanobis": [1, 2]}}, "max_mahalanobis"),
    ({"background": {"wall_rgb": [1, 2]}}, "wall_rgb"),
])
def test_a_palette_with_a_bad_learned_field_is_refused_before_detecting(frame_dir, tmp_path, capsys, extra, word):
    """Malformed learned fields of a palette: one line naming the palette file and the field, exit 2, before
    any frame is read, the detections already in the experiment file kept (NaN priors once detected nothing
    and replaced them)."""
    out = tmp_path / "exp.h5"
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--quiet"]) == 0
    before = store.read_table(out, "detections/cam1")
    pal = tmp_path / "bad.json"
    Palette(mixture().palette.colors, extra=extra).save(pal)
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(out), "--palette", str(pal), "--quiet",
                 "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(pal) in err[0] and word in err[0], err
    after = store.read_table(out, "detections/cam1")
    assert len(after) == len(before) > 0 and np.array_equal(after["x1"], before["x1"])


def test_detect_into_a_folder_is_refused(frame_dir, tmp_path, capsys):
    assert main(["detect", str(frame_dir), "--cam", "cam1", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0], err


def test_detect_frames_validates(frame_dir):
    with pytest.raises(ValueError, match="workers"):
        detect_frames(frame_dir, palette=mixture().palette, workers=0)
    with pytest.raises(ValueError, match="min_length"):
        detect_frames(frame_dir, palette=mixture().palette, min_length=0)
    with pytest.raises(ValueError, match="cam"):
        detect_experiment(frame_dir, cam="a/b", out=frame_dir.parent / "x.h5")


def test_rodtrack_palette_learn_from_a_flat_csv(frame_dir, mixture_frames, tmp_path, capsys):
    exp = mixture()
    path = tmp_path / "rods.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "color", "particle", "x1", "y1", "x2", "y2"])
        for k, (_, tr) in enumerate(mixture_frames):
            for i in np.nonzero(tr["visible"] >= 0.8)[0]:
                w.writerow([k, exp.palette.names[tr["color"][i]], tr["particle"][i],
                            *(f"{tr[c][i]:.3f}" for c in ("x1", "y1", "x2", "y2"))])
    out = tmp_path / "learned.json"
    pal_json = tmp_path / "mixture_palette.json"
    exp.palette.save(pal_json)
    assert main(["palette", "learn", str(frame_dir), "--csv", str(path), "--palette", str(pal_json),
                 "--frames-range", "0:1", "--out", str(out), "--quiet"]) == 0
    from tracker.config import load_palette

    learned = load_palette(out)
    assert learned.names == exp.palette.names
    assert learned.extra["learned"]["frame_numbers"] == [0]
    assert learned.extra["geometry"]["bias_px"]["tips"] is False
    # for `rodtrack detect --tips`: the mixture preset's aspect ratios (the CSV's ends are the rendered tips)
    tips = tmp_path / "tips.json"
    capsys.readouterr()
    assert main(["palette", "learn", str(frame_dir), "--csv", str(path), "--palette", str(pal_json),
                 "--frames-range", "0:1", "--tips", "--out", str(tips)]) == 0
    bias = load_palette(tips).extra["geometry"]["bias_px"]
    # measured on this frame: end offsets -0.27 px (silhouette ends) and +0.32 px (tips)
    assert bias["tips"] is True and abs(bias["end"]) < 0.6
    # the summary line gives the end offset; one frame has too few ends stopped at an object for their own
    # (`STOPPED_ENDS`; the real frames' test reads both)
    out_line = capsys.readouterr().out
    assert "end_stopped" not in bias and 0 < load_palette(tips).extra["learned"]["stopped_ends"] < 100
    assert f"ends beyond the detector's (px): {bias['end']:+.2f}" in out_line and "where a rod stops" not in out_line
    # the aspect ratios from an experiment JSON: the same as the preset's
    exp_json = tmp_path / "mixture.json"
    exp.save(exp_json)
    tips2 = tmp_path / "tips2.json"
    assert main(["palette", "learn", str(frame_dir), "--csv", str(path), "--palette", str(pal_json),
                 "--frames-range", "0:1", "--tips", "--experiment", str(exp_json), "--out", str(tips2),
                 "--quiet"]) == 0
    assert load_palette(tips2).extra["geometry"]["bias_px"] == bias
    # --experiment without --tips, or with --truth; a colour the experiment does not know
    for extra in (["--csv", str(path), "--experiment", str(exp_json)],
                  ["--truth", str(tmp_path / "sim.h5"), "--tips", "--experiment", str(exp_json)]):
        assert main(["palette", "learn", str(frame_dir), *extra, "--out", str(tmp_path / "e.json"), "--quiet"]) == 2
        assert "--experiment" in capsys.readouterr().err
    teal = tmp_path / "teal.json"
    Palette((*exp.palette.colors, Color("teal", (0, 128, 128), True))).save(teal)
    assert main(["palette", "learn", str(frame_dir), "--csv", str(path), "--palette", str(teal), "--tips",
                 "--out", str(tmp_path / "e.json"), "--quiet"]) == 2
    assert "teal" in capsys.readouterr().err
    assert not (tmp_path / "e.json").exists()
    # an unknown colour in the CSV without --palette
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,color,x1,y1,x2,y2\n0,teal,1,2,3,4\n")
    assert main(["palette", "learn", str(frame_dir), "--csv", str(bad), "--out", str(tmp_path / "b.json")]) == 2
    assert not (tmp_path / "b.json").exists()


def test_palette_learn_refuses_bad_rods_and_frames(frame_dir, mixture_frames, tmp_path, capsys):
    """Known rods that are not finite, lie far outside their image, have no colour or a colour the palette
    lacks, an empty CSV, and learning frames of different sizes: one line naming the file, exit 2, an existing
    palette untouched."""
    import cv2

    exp = mixture()
    good = "\n".join(f"0,{exp.palette.names[c]},{x1:.2f},{y1:.2f},{x2:.2f},{y2:.2f}" for c, x1, y1, x2, y2 in zip(
        mixture_frames[0][1]["color"], *(mixture_frames[0][1][k] for k in ("x1", "y1", "x2", "y2")), strict=True))
    out = tmp_path / "kept.json"
    exp.palette.save(out)
    before = out.read_bytes()
    pal_json = tmp_path / "mixture.json"
    exp.palette.save(pal_json)
    cases = {"nan": ("0,red,nan,2,3,4", "line 2"), "inf": ("0,red,1,2,inf,4", "finite"),
             "outside": ("0,red,1e9,1e9,2e9,2e9", "outside"), "negative": ("0,red,-500,10,-450,20", "outside"),
             "nocolour": ("0, ,1,2,3,4", "no colour"), "teal": ("0,teal,1,2,3,4", "teal")}
    for name, (row, word) in cases.items():
        path = tmp_path / f"{name}.csv"
        path.write_text(f"frame,color,x1,y1,x2,y2\n{row}\n{good}\n")
        assert main(["palette", "learn", str(frame_dir), "--csv", str(path), "--palette", str(pal_json),
                     "--frames-range", "0:1", "--out", str(out), "--quiet"]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(path) in err[0] and word in err[0], (name, err)
        assert out.read_bytes() == before
    # a palette with no tracked colour
    none = tmp_path / "none.json"
    Palette(tuple(Color(c.name, c.rgb, False, c.rodtype) for c in exp.palette.colors)).save(none)
    assert main(["palette", "learn", str(frame_dir), "--csv", str(tmp_path / "nan.csv"), "--palette", str(none),
                 "--out", str(out), "--quiet"]) == 2
    assert f"{none}: no colour is tracked" in capsys.readouterr().err
    # a reversed frame range is named by its option
    assert main(["palette", "learn", str(frame_dir), "--csv", str(tmp_path / "nan.csv"), "--frames-range", "5:3",
                 "--out", str(out), "--quiet"]) == 2
    assert "--frames-range: expected 0 <= A < B" in capsys.readouterr().err
    # an --out in a missing folder, or a folder: refused before learning
    for bad_out in (tmp_path / "nowhere" / "p.json", tmp_path):
        assert main(["palette", "learn", str(frame_dir), "--csv", str(tmp_path / "nan.csv"), "--out", str(bad_out),
                     "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and ("folder not found" in err[0] or "is a folder" in err[0]), err
    empty = tmp_path / "empty.csv"
    empty.write_text("frame,color,x1,y1,x2,y2\n")
    assert main(["palette", "learn", str(frame_dir), "--csv", str(empty), "--out", str(out), "--quiet"]) == 2
    assert "no rods" in capsys.readouterr().err and out.read_bytes() == before
    # a learning frame of another size
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "000000.png"), mixture_frames[0][0])
    cv2.imwrite(str(mixed / "000001.png"), cv2.resize(mixture_frames[1][0], (640, 480)))
    rows = good.splitlines()
    both = tmp_path / "both.csv"
    both.write_text("frame,color,x1,y1,x2,y2\n" + "\n".join(rows + ["1" + r[1:] for r in rows]) + "\n")
    assert main(["palette", "learn", str(mixed), "--csv", str(both), "--palette", str(pal_json), "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "000001.png" in err[0] and "640 x 480" in err[0], err
    assert out.read_bytes() == before


def test_import_detect_is_light():
    import subprocess
    import sys

    code = ("import sys, detect, detect.frames, detect.stage; "
            "assert 'numba' not in sys.modules and 'torch' not in sys.modules, sorted(sys.modules); "
            "assert detect.aspect_ratios(__import__('tracker.config').config.mixture())[0] > 13; "
            "assert 'numba' not in sys.modules; detect.ColorDetector; assert 'numba' in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_worker_tasks_keep_every_worker_busy():
    """About four tasks per worker, at most CHUNK frames each (8 frames and 2 workers were one task: one
    worker did everything)."""
    from detect.stage import CHUNK, _chunk_size

    assert _chunk_size(8, 2) == 1
    assert _chunk_size(17, 2) == 3
    assert _chunk_size(10_000, 2) == CHUNK == 8
    assert _chunk_size(0, 2) == CHUNK  # a video of unknown length
    assert _chunk_size(1, 4) == 1


@pytest.fixture(scope="module")
def video(tmp_path_factory, mixture_frames):
    """The two rendered frames, each twice, as a Motion-JPEG video (decoded the same way every time)."""
    path = tmp_path_factory.mktemp("video") / "cam1.avi"
    h, w = mixture_frames[0][0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 100.0, (w, h))
    for im, _ in mixture_frames * 2:
        vw.write(im)
    vw.release()
    return path


def test_a_video_in_worker_processes_gives_the_rows_of_one_process(video):
    # the frames are decoded here and sent to the workers in batches (`detect.stage.submit_batches`)
    one = detect_frames(video, palette=mixture().palette)
    two = detect_frames(video, palette=mixture().palette, workers=2)
    assert set(np.unique(one["frame"])) == {0, 1, 2, 3} and len(one) > 40
    for col in one.columns:
        np.testing.assert_array_equal(one[col], two[col])


def test_the_pipeline_detects_a_video_in_a_pool_as_in_this_process(video, tmp_path):
    from concurrent.futures import ProcessPoolExecutor

    from detect.frames import FrameSource
    from tracker.pipeline.detection import DetectJob, detect_camera

    job = DetectJob(cam="cam1", source=FrameSource(video), palette=mixture().palette, method="color",
                    options={}, key="video")
    results = []
    for k, pool in enumerate((None, ProcessPoolExecutor(max_workers=2))):
        out = tmp_path / f"exp{k}.h5"
        store.create(out, mixture())
        table, info = detect_camera(out, job, pool=pool)
        if pool is not None:
            pool.shutdown()
        assert info["n_frames"] == 4
        results.append(table)
    for col in results[0].columns:
        np.testing.assert_array_equal(results[0][col], results[1][col])
