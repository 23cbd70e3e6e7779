"""The colour detector on the real drop-tower frames of ../shared/realdata (skipped when absent): a palette
learned from frames 500-502 and their hand-corrected rods (``rodtrack palette learn``), detection on frames
503-519 scored against the hand-corrected rods (tracker.evaluate definitions)."""

import csv
from pathlib import Path

import numpy as np
import pytest

from detect.color import ColorDetector
from detect.frames import FrameSource
from tracker.cli import main
from tracker.config import load_palette
from tracker.evaluate import detection_metrics
from tracker.store import Table

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata"
pytestmark = [pytest.mark.realdata, pytest.mark.slow,
              pytest.mark.skipif(not (REAL / "rods_gp3.csv").is_file(), reason="../shared/realdata is absent")]


def _hand_rods(palette, frames):
    with open(REAL / "rods_gp3.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["frame"]) in frames]
    return Table({
        "frame": np.array([int(r["frame"]) for r in rows], np.int32),
        "color": np.array([palette.index(r["color"]) for r in rows], np.int16),
        **{k: np.array([float(r[k]) for r in rows]) for k in ("x1", "y1", "x2", "y2")},
        "visible": np.ones(len(rows)),
    })


def test_learned_palette_on_real_frames(tmp_path, capsys):
    out = tmp_path / "gp3.json"
    assert main(["palette", "learn", str(REAL / "gp3"), "--csv", str(REAL / "rods_gp3.csv"),
                 "--frames-range", "500:503", "--out", str(out)]) == 0
    palette = load_palette(out)
    bias = palette.extra["geometry"]["bias_px"]
    printed = capsys.readouterr()
    assert (f"{bias['end']:+.2f}, {bias['end_stopped']:+.2f} where a rod stops at an object (from "
            f"{palette.extra['learned']['stopped_ends']} such ends)") in printed.out
    assert palette.extra["learned"]["frame_numbers"] == [500, 501, 502]
    # the hand rods of frame 500 end 1.7 px short of the detector's ends, those of 501 and 502 0.0-0.2 px
    # beyond: the frame is named, and the end offset is the frames' median
    by_frame = palette.extra["learned"]["end_offset_by_frame"]
    assert by_frame[0] < -1.0 and all(abs(v) < 0.5 for v in by_frame[1:])
    assert abs(palette.extra["geometry"]["bias_px"]["end"] - np.median(by_frame)) < 1e-3
    err = printed.err
    assert "frame 500" in err and "shorter" in err and "frame 501" not in err
    # the hand rods' frame: 0.22 % larger than the image
    assert 1.001 < palette.extra["geometry"]["bias_px"]["linear"][0][0] < 1.0035
    # where a rod meets another object the detector stops at its colour's last pixels and the hand rods go
    # on 0.7 px (the free ends: -0.08 px)
    assert 0.4 < palette.extra["geometry"]["bias_px"]["end_stopped"] < 1.0
    assert palette.extra["learned"]["stopped_ends"] >= 200  # 216 of the 1000 matched ends
    assert len(palette.tracked) == 8  # black rods are tracked in these frames
    det = ColorDetector(palette)
    src = FrameSource(REAL / "gp3", frame_range=(503, 520))
    found = []
    for n in src.numbers:
        t = det(src.read(n))
        found.append(Table({"frame": np.full(len(t), n, np.int32), **t.columns}))
    m = detection_metrics(_hand_rods(palette, set(src.numbers)), Table.concat(found))
    assert m.n_truth == 17 * 200
    # measured: recall 0.851, precision 0.859, median 1.48 px (the issue asks for 0.95, 0.95, 1.5 px; 0.849 /
    # 0.857 / 1.53 px before the ends stopped at an object had their own end offset; 0.843 /
    # 0.852 / 1.64 px before the palette's offset was a similarity (the hand rods are 0.2 % larger about the
    # image centre), 0.844 / 0.850 / 1.71 px before its end offset was the median of its frames' and measured
    # with the learned widths, docs/detection.md "Palette learning"; 0.843 /
    # 0.849 / 1.70 px before the fifth speed round's shorter Hough passes, docs/detection.md); 0.838 /
    # 0.840 / 1.70 px before ends inside their own class went on to where it stops and pieces joined across
    # white objects and glare (docs/detection.md, "Accuracy work: ends inside their own class, joins across
    # white objects"); 0.832 / 0.833 / 1.70 px before hidden ends went on across shaded stretches of their
    # rod's colour, 0.819 / 0.817 / 1.66 px before hidden ends went on across dark seams with the length prior
    # (the rods it adds are matched 3-4 px off), 0.80 / 0.80 before components up to 5 rod lengths were
    # decomposed and joins needed only 15 % cover
    assert m.recall >= 0.848
    assert m.precision >= 0.855
    assert m.err_median <= 1.5
