"""``rodtrack train-detector``: training from rendered frames, resume, fine-tuning on corrected frames."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detect.keypoint.data import labels_from_experiment, labels_from_rods_csv, read_frame_folder  # noqa: E402
from detect.keypoint.io import load_model  # noqa: E402
from tests.detect.keypoint_helpers import drawn_frame  # noqa: E402
from tracker import store  # noqa: E402
from tracker.cli import main  # noqa: E402
from tracker.config import mixture  # noqa: E402
from tracker.store import Table  # noqa: E402

pytestmark = pytest.mark.keypoint

REALDATA = Path(__file__).resolve().parents[3] / "shared" / "realdata"
FAST = ["--threads", "1", "--batch", "4", "--crops-per-frame", "4", "--quiet"]


def _write_drawn(folder: Path, n: int = 2) -> list:
    import cv2

    folder.mkdir()
    frames = [drawn_frame(10 + k) for k in range(n)]
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{100 + k:04d}.png"), f.image)
    return frames


def test_train_from_rendered_frames_then_resume(tmp_path, capsys):
    out = tmp_path / "m.pt"
    args = ["train-detector", "--frames", "1", "--epochs", "1", "--out", str(out), "--seed", "5", "--cache",
            str(tmp_path / "cache"), "--eval-frames", "1", *FAST]
    assert main(args) == 0
    m = load_model(out)
    tr = m.training
    assert m.classes == mixture().palette.names and "black" in m.classes
    assert m.net.groups == [0] * 8 + [1]  # the untracked black rods regress in their own group
    assert tr["rendered_frames"] == 1 and tr["epochs"] == 1 and len(tr["render_seeds"]) == 1
    assert tr["command"].startswith("rodtrack train-detector") and "--seed 5" in tr["command"]
    assert set(tr["heldout"]) >= {"recall", "precision", "err_median", "n_truth"} and tr["heldout"]["n_truth"] > 0
    assert len(list((tmp_path / "cache").glob("train_*.png"))) == 1  # kept for the resume
    assert main([*args[:4], "2", *args[5:], "--resume"]) == 0
    again = load_model(out)
    assert again.training["epochs"] == 2 and again.training["steps"] == 2 * tr["steps"]
    # a resume of another run is refused in one line
    assert args[7:9] == ["--seed", "5"]
    assert main([*args[:4], "3", *args[5:8], "6", *args[9:], "--resume"]) == 2
    assert "another run" in capsys.readouterr().err


def test_finetune_from_a_rods_csv(tmp_path):
    frames = _write_drawn(tmp_path / "frames")
    names = mixture().palette.names
    rows = tmp_path / "rods.csv"
    with open(rows, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "color", "particle", "x1", "y1", "x2", "y2"])
        for k, f in enumerate(frames):
            for i in range(len(f.cls)):
                w.writerow([100 + k, names[f.cls[i]], i, *f.p1[i], *f.p2[i]])
    labelled = labels_from_rods_csv(rows, read_frame_folder(tmp_path / "frames"), classes=names)
    assert [len(f.cls) for f in labelled] == [len(f.cls) for f in frames]
    assert np.allclose(labelled[1].p2, frames[1].p2)
    out = tmp_path / "tuned.pt"
    assert main(["train-detector", "--csv", str(rows), "--frames-dir", str(tmp_path / "frames"), "--epochs", "1",
                 "--crop", "96", "--out", str(out), *FAST]) == 0
    m = load_model(out)
    assert m.training["real_frames"] == 2 and m.training["rendered_frames"] == 0
    assert m.training["init"].endswith("model_v1.pt")


def test_a_rods_csv_with_bad_rows_or_a_truncated_frame_is_refused(tmp_path):
    """Rods that are not finite or have no colour, cells missing from a short row, a frame file cut short:
    a TrainingDataError naming the file (and the line), not rods trained on as background or half a frame."""
    from detect.keypoint.data import TrainingDataError

    frames = _write_drawn(tmp_path / "frames")
    names = mixture().palette.names
    good = [f"100,{names[frames[0].cls[i]]},{i},{a},{b},{c},{d}"
            for i, (a, b, c, d) in enumerate(np.hstack([frames[0].p1, frames[0].p2]))]
    folder = read_frame_folder(tmp_path / "frames")
    for name, row, word in (("nan", "100,red,9,nan,2,3,4", "line 2"), ("inf", "100,red,9,1,2,inf,4", "finite"),
                            ("nocolour", "100, ,9,1,2,3,4", "no colour"), ("short", "100,red,9,1,2", "missing")):
        path = tmp_path / f"{name}.csv"
        path.write_text("frame,color,particle,x1,y1,x2,y2\n" + "\n".join([row, *good]) + "\n")
        with pytest.raises(TrainingDataError, match=word) as info:
            labels_from_rods_csv(path, folder, classes=names)
        assert str(path) in str(info.value), name
    ok = tmp_path / "ok.csv"
    ok.write_text("frame,color,particle,x1,y1,x2,y2\n" + "\n".join(good) + "\n")
    first = folder[100]
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 2])
    with pytest.raises(TrainingDataError, match=first.name):
        labels_from_rods_csv(ok, folder, classes=names)


def test_finetune_needs_corrected_detections(tmp_path, capsys):
    frames = _write_drawn(tmp_path / "frames")
    exp = mixture()
    h5 = tmp_path / "exp.h5"
    cols = {k: [] for k in ("frame", "color", "x1", "y1", "x2", "y2", "width", "score")}
    for k, f in enumerate(frames):
        for i in range(len(f.cls)):
            for key, v in zip(("frame", "color", "x1", "y1", "x2", "y2", "width", "score"),
                              (100 + k, f.cls[i], *f.p1[i], *f.p2[i], f.width[i], 1.0), strict=True):
                cols[key].append(v)
    det = Table({k: np.array(v, dtype=store.SCHEMAS["detections"][k][0]) for k, v in cols.items()})
    store.create(h5, exp, tables={"detections/cam1": det})
    args = ["train-detector", "--finetune", str(h5), "--cam", "cam1", "--frames-dir", str(tmp_path / "frames"),
            "--epochs", "1", "--crop", "96", "--out", str(tmp_path / "t.pt"), *FAST]
    assert main(args) == 2
    assert "marked corrected" in capsys.readouterr().err
    assert not (tmp_path / "t.pt").exists()
    store.write_table(h5, "detections/cam1", det, attrs={"corrected": True})
    labelled = labels_from_experiment(h5, read_frame_folder(tmp_path / "frames"), cam="cam1", classes=exp.palette.names)
    # black is not tracked in the mixture: the colour detector leaves it out, so it gets no heatmap loss
    assert labelled[0].known.tolist() == [True] * 8 + [False]
    assert np.allclose(labelled[0].width, frames[0].width)
    assert main(args) == 0
    assert load_model(tmp_path / "t.pt").training["real_frames"] == 2


def test_bad_input_is_one_line(tmp_path, capsys):
    assert main(["train-detector", "--csv", str(tmp_path / "none.csv"), "--frames-dir", str(tmp_path),
                 "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.csv" in err[0]
    assert main(["train-detector", "--frames", "0", "--out", str(tmp_path / "x.pt")]) == 2
    assert "no rendered frames" in capsys.readouterr().err
    assert main(["train-detector", "--out", str(tmp_path / "x.pt"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.realdata
def test_real_frames_and_their_csv_become_labelled_frames():
    if not REALDATA.is_dir():
        pytest.skip("../shared/realdata is absent")
    names = ["red", "green", "blue", "yellow", "orange", "purple", "brown", "lilac", "black"]
    frames = labels_from_rods_csv(REALDATA / "rods_gp3.csv", read_frame_folder(REALDATA / "gp3"), classes=names,
                                  frame_range=(500, 502))
    assert [len(f.cls) for f in frames] == [200, 200]
    assert frames[0].image.shape == (960, 1280, 3)
    assert frames[0].known.tolist() == [True] * 7 + [False, True]  # no lilac in that drop
    # ends covered by another labelled rod are of unknown visibility (no depth in hand labels)
    assert np.isnan(frames[0].end_visible).any() and np.nanmin(frames[0].end_visible) == 1


def test_rodtrack_detect_method_keypoint_writes_the_detections_of_the_api(tmp_path):
    """The ``rodtrack detect --method keypoint`` dispatch gives, per frame, the table of the inference API."""
    import cv2

    from detect.keypoint.infer import detect_frames_keypoint

    exp = mixture()
    folder = tmp_path / "frames"
    folder.mkdir()
    frames = [drawn_frame(20 + k, palette=exp.palette, classes=8, n=10) for k in range(2)]
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{100 + k:04d}.png"), f.image)
    out = tmp_path / "exp.h5"
    assert main(["detect", str(folder), "--cam", "cam1", "--out", str(out), "--method", "keypoint", "--quiet"]) == 0
    got = store.read_table(out, "detections/cam1")
    want = detect_frames_keypoint([f.image for f in frames], palette=exp.palette)
    assert sum(len(t) for t in want) > 0
    for k, t in enumerate(want):
        rows = got.select(got["frame"] == 100 + k)
        assert len(rows) == len(t)
        for col in ("color", "x1", "y1", "x2", "y2", "width", "score"):
            assert np.allclose(np.sort(rows[col]), np.sort(t[col]), atol=1e-4), col
