"""Scenes drawn with OpenCV for the colour detector's limits: a long chain of touching rods (one component
several rod lengths long) and the length prior that places hidden ends when the aspect ratios are unknown."""

import math

import cv2
import numpy as np

from detect._color_reference import close_runs
from detect.color import EXTENT, PRIOR_TOL, ColorDetector, _length_prior
from tracker.config import default_palette

WALL = (152, 150, 145)  # BGR
RED = (65, 48, 118)
BLUE = (126, 97, 40)


def _chain(n, length=55.0, angle=25.0):
    """n rods in a zig-zag, each end touching the next rod's start, alternately red and blue."""
    img = np.full((200, 60 + int(n * length), 3), WALL, np.uint8)
    rods = []
    x, y = 30.0, 100.0
    for k in range(n):
        a = math.radians(angle if k % 2 == 0 else -angle)
        x2, y2 = x + length * math.cos(a), y + length * math.sin(a)
        rods.append((2 * (k % 2), x, y, x2, y2))
        x, y = x2, y2
    for c, x1, y1, x2, y2 in rods:
        cv2.line(img, (round(x1), round(y1)), (round(x2), round(y2)), RED if c == 0 else BLUE, 6)
    return img, rods


def test_a_chain_longer_than_three_rods_is_decomposed():
    # 5 touching rods of 55 px: one component about 250 px long, 4 times the longest rod (60 px); before,
    # a component longer than 3 rods was clutter and gave nothing
    img, rods = _chain(5)
    palette = default_palette()
    det = ColorDetector(palette, max_length=60.0)(img)
    assert 3.0 * 60.0 < rods[-1][3] - rods[0][1] < EXTENT * 60.0
    assert len(det) == len(rods)
    for c, x1, y1, x2, y2 in rods:
        d = np.hypot(det["x1"] - x1, det["y1"] - y1) + np.hypot(det["x2"] - x2, det["y2"] - y2)
        d = np.minimum(d, np.hypot(det["x1"] - x2, det["y1"] - y2) + np.hypot(det["x2"] - x1, det["y2"] - y1))
        assert np.min(d[det["color"] == c]) / 2 < 4.0
    assert set(det["color"].tolist()) == {0, 2}


def test_a_chain_longer_than_the_extent_limit_is_clutter():
    img, rods = _chain(12)
    assert rods[-1][3] - rods[0][1] > EXTENT * 60.0
    assert len(ColorDetector(default_palette(), max_length=60.0)(img)) == 0


def test_length_prior_takes_the_length_of_the_frames_rods():
    lengths = np.sort(np.r_[np.linspace(98.0, 102.0, 20), np.linspace(40.0, 60.0, 5)])
    ln = np.array([80.0, 80.0, 99.0, 30.0])
    room = np.array([30.0, 10.0, 20.0, 8.0])
    ext = _length_prior(ln, room, lengths)
    # a rod seen 80 px long with 30 px hidden: 100 px, the lengths' mode
    assert abs(ext[0] - 20.0) <= 1.0
    # no length in reach (80-90 px): the middle of the hidden run
    assert ext[1] == 5.0
    # already at the mode: within the window, not carried through the run
    assert ext[2] <= PRIOR_TOL
    assert ext[3] == 4.0
    assert np.all((ext >= 0) & (ext <= room))


def test_close_runs_bridges_short_gaps_only():
    m = np.array([[1, 0, 0, 1, 0, 0, 0, 0, 1, 1, 0, 1],
                  [0, 0, 1, 0, 0, 0, 1, 0, 1, 0, 0, 0]], bool)
    want = np.array([[1, 1, 1, 1, 0, 0, 0, 0, 1, 1, 1, 1],
                     [0, 0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0]], bool)
    np.testing.assert_array_equal(close_runs(m, 3), want)
    np.testing.assert_array_equal(close_runs(m, 0), m)
