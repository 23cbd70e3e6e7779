"""The keypoint detector's colour check on the real drop-tower frames of ../shared/realdata (skipped when
absent): a palette learned from frames 500-502 and their hand-corrected rods, the shipped model (trained on
rendered frames only) on frames 503-510, with and without the colour check.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detect.frames import FrameSource  # noqa: E402
from detect.keypoint.infer import detect_frames_keypoint  # noqa: E402
from tracker.cli import main  # noqa: E402
from tracker.config import load_palette  # noqa: E402
from tracker.evaluate import detection_metrics  # noqa: E402
from tracker.store import Table  # noqa: E402

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata"
pytestmark = [pytest.mark.realdata, pytest.mark.slow, pytest.mark.keypoint,
              pytest.mark.skipif(not (REAL / "rods_gp3.csv").is_file(), reason="../shared/realdata is absent")]

#: Measured (docs/keypoint.md), the seven colours (black apart): recall 0.710 -> 0.750, precision 0.693 ->
#: 0.706, median endpoint error 2.37 -> 2.28 px; black: precision 0.355 -> 0.618 at the same recall (0.75).
GAIN_RECALL = 0.025
GAIN_BLACK_PRECISION = 0.15


def test_the_colour_check_on_real_frames(tmp_path):
    out = tmp_path / "gp3.json"
    assert main(["palette", "learn", str(REAL / "gp3"), "--csv", str(REAL / "rods_gp3.csv"),
                 "--frames-range", "500:503", "--out", str(out), "--quiet"]) == 0
    palette = load_palette(out)
    src = FrameSource(REAL / "gp3", frame_range=(503, 511))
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
    for check in (False, True):
        dets = detect_frames_keypoint(images, palette=palette, device="cpu", color_check=check)
        det = Table.concat([Table({"frame": np.full(len(t), n, np.int32), **t.columns})
                            for n, t in zip(numbers, dets, strict=True)])
        res[check] = [detection_metrics(truth, det, tracked=tr) for tr in (colours, black)]
    (before, before_black), (after, after_black) = res[False], res[True]
    assert before.n_truth == 8 * 175
    assert after.recall >= before.recall + GAIN_RECALL, (after, before)
    assert after.precision >= before.precision, (after, before)
    assert after.err_median <= before.err_median, (after, before)
    assert after_black.recall >= before_black.recall - 0.02, (after_black, before_black)
    assert after_black.precision >= before_black.precision + GAIN_BLACK_PRECISION, (after_black, before_black)
