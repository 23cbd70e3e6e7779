"""detect.keypoint.refine: the keypoint detector's rods moved onto the centre line the image shows."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from detect.keypoint.refine import local_background, refine_axis

WALL = (152, 150, 145)  # BGR


def _frame(rods, size=(240, 320)):
    """A wall-coloured frame with rods (p1, p2, width px, BGR) drawn with sub-pixel ends, a little blurred."""
    img = np.empty((*size, 3), np.uint8)
    img[:] = WALL
    for a, b, w, bgr in rods:
        s = 16
        cv2.line(img, tuple(int(round(v * s)) for v in a), tuple(int(round(v * s)) for v in b), bgr, w,
                 cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(img, (5, 5), 0.8)


def _perp(p, a, b):
    """Signed distance of points p from the line a–b, px."""
    u = (b - a) / np.linalg.norm(b - a)
    return (p - a) @ np.array([-u[1], u[0]])


RODS = [
    (np.array([40.3, 50.6]), np.array([130.1, 92.2]), 7, (40, 40, 200)),     # red
    (np.array([200.7, 30.2]), np.array([262.4, 140.9]), 9, (200, 90, 30)),   # blue
    (np.array([60.2, 190.4]), np.array([170.8, 170.1]), 5, (30, 160, 40)),   # green
]


def test_shifted_and_turned_rods_come_back_onto_their_centre_lines():
    img = _frame(RODS)
    a = np.array([r[0] for r in RODS])
    b = np.array([r[1] for r in RODS])
    u = (b - a) / np.linalg.norm(b - a, axis=1)[:, None]
    n = np.stack([-u[:, 1], u[:, 0]], 1)
    # the network's kind of error: ends off the line by up to 2 px, differently at the two ends
    q1 = a + np.array([1.8, -1.2, 1.0])[:, None] * n
    q2 = b + np.array([0.6, -2.0, -1.5])[:, None] * n
    width = np.array([r[2] for r in RODS], float)
    r1, r2, moved = refine_axis(img, q1, q2, width)
    assert moved.all()
    for i in range(len(RODS)):
        assert abs(_perp(r1[i], a[i], b[i])) < 0.25, i
        assert abs(_perp(r2[i], a[i], b[i])) < 0.25, i
        # the ends move across the rod only: their positions along it (the length) are the network's
        v = (q2[i] - q1[i]) / np.linalg.norm(q2[i] - q1[i])
        assert abs((r1[i] - q1[i]) @ v) < 1e-9 and abs((r2[i] - q2[i]) @ v) < 1e-9
    # the inputs are not modified
    assert np.allclose(q1, a + np.array([1.8, -1.2, 1.0])[:, None] * n)


def test_a_crossing_rod_does_not_pull_the_line():
    red = RODS[0]
    # a black rod across the red one's middle: the profiles there are not clean and are left out of the fit
    black = (np.array([70.0, 110.0]), np.array([100.0, 30.0]), 8, (35, 35, 38))
    img = _frame([red, black])
    a, b = red[0], red[1]
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    r1, r2, moved = refine_axis(img, (a + 1.5 * n)[None], (b + 1.5 * n)[None], np.array([7.0]))
    assert moved[0]
    assert abs(_perp(r1[0], a, b)) < 0.3 and abs(_perp(r2[0], a, b)) < 0.3


def test_rods_the_image_cannot_place_stay_where_they_are():
    img = _frame(RODS)
    # a "rod" on the bare wall (no contrast), a very short one, one far off any rod, one leaving the frame
    p1 = np.array([[150.0, 210.0], [100.0, 120.0], [280.0, 200.0], [-30.0, 10.0]])
    p2 = np.array([[230.0, 230.0], [104.0, 121.0], [310.0, 230.0], [20.0, 12.0]])
    r1, r2, moved = refine_axis(img, p1, p2, np.full(4, 7.0))
    assert not moved.any()
    assert np.array_equal(r1, p1) and np.array_equal(r2, p2)
    # an end moved across by more than half a width and 2 px is not believed (another rod's line)
    a, b, w, _ = RODS[0]
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    far1, far2, moved = refine_axis(img, (a + 6.0 * n)[None], (b + 6.0 * n)[None], np.array([7.0]))
    assert not moved[0] and np.allclose(far1[0], a + 6.0 * n)


def test_empty_input_background_and_arguments():
    img = _frame(RODS)
    r1, r2, moved = refine_axis(img, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    assert r1.shape == r2.shape == (0, 2) and moved.shape == (0,)
    bg = local_background(img)
    assert bg.shape == (30, 40, 3) and bg.dtype == np.float32
    # the rods vanish from the background: it is the wall everywhere
    assert np.abs(bg - np.array(WALL, np.float32)).max() < 3
    q1 = np.array([RODS[0][0]]) + [0.0, 1.0]
    q2 = np.array([RODS[0][1]]) + [0.0, 1.0]
    same = refine_axis(img, q1, q2, np.array([7.0]), background=bg)
    again = refine_axis(img, q1, q2, np.array([7.0]))
    assert np.array_equal(same[0], again[0]) and np.array_equal(same[1], again[1])
    with pytest.raises(ValueError, match="stations"):
        refine_axis(img, q1, q2, np.array([7.0]), stations=1)
    with pytest.raises(ValueError, match="p1, p2"):
        refine_axis(img, q1, q2[:, :1], np.array([7.0]))
    with pytest.raises(ValueError, match="width"):
        refine_axis(img, q1, q2, np.array([7.0, 5.0]))
