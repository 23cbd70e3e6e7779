"""The keypoint detector on the real drop-tower frames of ../shared/realdata (skipped when absent), with a
palette learned from frames 500-502 and their hand-corrected rods: the shipped model (trained on rendered
frames only) on frames 503-510 with and without the colour check, and the model fine-tuned on the
hand-corrected frames 500-509 (the detect -> correct -> retrain loop) on frames 510-519.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detect.frames import FrameSource  # noqa: E402
from detect.keypoint.infer import detect_frames_keypoint  # noqa: E402
from detect.keypoint.io import load_model  # noqa: E402
from tracker.cli import main  # noqa: E402
from tracker.config import load_palette  # noqa: E402
from tracker.evaluate import detection_metrics  # noqa: E402
from tracker.store import Table  # noqa: E402

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata"
pytestmark = [pytest.mark.realdata, pytest.mark.slow, pytest.mark.keypoint,
              pytest.mark.skipif(not (REAL / "rods_gp3.csv").is_file(), reason="../shared/realdata is absent")]

#: Measured (docs/keypoint.md), the seven colours (black apart): recall 0.721 -> 0.769, precision 0.704 ->
#: 0.724, median endpoint error 1.83 -> 1.75 px; black: precision 0.358 -> 0.622 at the same recall (0.75)
#: (ends in the palette's frame of the hand rods; 0.710 -> 0.750, 0.693 -> 0.706, 2.37 -> 2.28 px before).
GAIN_RECALL = 0.025
GAIN_BLACK_PRECISION = 0.15
#: Fine-tuning the shipped model on frames 500-509 (50 epochs, 250 steps; the labels mapped back to the image's
#: frame with the palette), measured on frames 510-519 (docs/keypoint.md): the seven colours' precision
#: 0.724 -> 0.793 at about the same recall (0.783 -> 0.775), black 0.656 -> 0.819 (recall 0.784 -> 0.796),
#: median endpoint error 1.60 -> 1.46 px (without --palette the tuned model reads 0.773 / 0.787 / 2.04 px).
TUNED_GAIN_PRECISION = 0.05
TUNED_GAIN_BLACK_PRECISION = 0.1


@pytest.fixture(scope="module")
def palette(tmp_path_factory):
    out = tmp_path_factory.mktemp("palette") / "gp3.json"
    assert main(["palette", "learn", str(REAL / "gp3"), "--csv", str(REAL / "rods_gp3.csv"),
                 "--frames-range", "500:503", "--out", str(out), "--quiet"]) == 0
    return load_palette(out)


def _scores(palette, first, stop, **options):
    """Metrics of the seven colours and of black on frames first … stop − 1 for each set of detector options."""
    src = FrameSource(REAL / "gp3", frame_range=(first, stop))
    numbers = list(src.numbers)
    with open(REAL / "rods_gp3.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["frame"]) in set(numbers)]
    truth = Table({"frame": np.array([int(r["frame"]) for r in rows], np.int32),
                   "color": np.array([palette.index(r["color"]) for r in rows], np.int16),
                   **{k: np.array([float(r[k]) for r in rows]) for k in ("x1", "y1", "x2", "y2")},
                   "visible": np.ones(len(rows))})
    images = [src.read(n) for n in numbers]
    colours = [i for i, n in enumerate(palette.names) if n != "black"]
    black = [palette.index("black")]
    res = {}
    for name, kw in options.items():
        dets = detect_frames_keypoint(images, palette=palette, device="cpu", **kw)
        det = Table.concat([Table({"frame": np.full(len(t), n, np.int32), **t.columns})
                            for n, t in zip(numbers, dets, strict=True)])
        res[name] = [detection_metrics(truth, det, tracked=tr) for tr in (colours, black)]
    return res


def test_the_colour_check_on_real_frames(palette):
    res = _scores(palette, 503, 511, before={"color_check": False}, after={"color_check": True})
    (before, before_black), (after, after_black) = res["before"], res["after"]
    assert before.n_truth == 8 * 175
    assert after.recall >= before.recall + GAIN_RECALL, (after, before)
    assert after.precision >= before.precision, (after, before)
    assert after.err_median <= before.err_median, (after, before)
    assert after_black.recall >= before_black.recall - 0.02, (after_black, before_black)
    assert after_black.precision >= before_black.precision + GAIN_BLACK_PRECISION, (after_black, before_black)


def test_fine_tuning_on_hand_corrected_frames(palette, tmp_path):
    tuned = tmp_path / "tuned.pt"
    # the hand rods mapped back from the palette's frame of the reference rods (0.22 % larger than the image),
    # in which both models' ends are reported
    palette.save(tmp_path / "gp3.json")
    assert main(["train-detector", "--csv", str(REAL / "rods_gp3.csv"), "--frames-dir", str(REAL / "gp3"),
                 "--frames-range", "500:510", "--epochs", "50", "--threads", "1", "--palette",
                 str(tmp_path / "gp3.json"), "--out", str(tuned), "--quiet"]) == 0
    assert load_model(tuned).training["labels"] == "image"
    res = _scores(palette, 510, 520, shipped={}, tuned={"model": tuned})
    (before, before_black), (after, after_black) = res["shipped"], res["tuned"]
    assert before.n_truth == 10 * 175
    assert after.precision >= before.precision + TUNED_GAIN_PRECISION, (after, before)
    assert after.recall >= before.recall - 0.01, (after, before)
    assert after.err_median <= before.err_median, (after, before)
    assert after_black.precision >= before_black.precision + TUNED_GAIN_BLACK_PRECISION, (after_black, before_black)
    assert after_black.recall >= before_black.recall - 0.02, (after_black, before_black)
