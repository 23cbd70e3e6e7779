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


# ---- refine_ends, check_classes, label_shares: on pixel-label images (0 background, 1 + palette index) ----

def _band(labels, a, b, w, value):
    """Paint a flat-capped rod of width w from a to b (px) with `value` into a label image."""
    h, wd = labels.shape
    yy, xx = np.mgrid[0:h, 0:wd]
    p = np.stack([xx, yy], -1).astype(float) - a
    L = np.linalg.norm(b - a)
    u = (b - a) / L
    along = p @ u
    across = p @ np.array([-u[1], u[0]])
    labels[(along >= 0) & (along <= L) & (np.abs(across) <= w / 2)] = value


A, B = np.array([60.0, 80.0]), np.array([180.0, 130.0])
U = (B - A) / np.linalg.norm(B - A)


def test_free_ends_move_along_the_rod_to_where_its_colour_ends():
    from detect.keypoint.refine import refine_ends

    lab = np.zeros((240, 320), np.uint8)
    _band(lab, A, B, 6, 3)
    # one end carried 10 px past the rod's end, the other stopped 8 px short, a third rod only 1.5 px off
    q1 = np.array([A - 10 * U, A + 1.5 * U])
    q2 = np.array([B - 8 * U, B])
    r1, r2, kind = refine_ends(lab, q1, q2, np.array([3, 3]))
    assert np.linalg.norm(r1[0] - A) < 1.0 and np.linalg.norm(r2[0] - B) < 1.0
    assert kind[0].tolist() == [1, 1]
    # below min_move (2.5 px) nothing moves: the network is better than the labels at the pixel level
    assert kind[1].tolist() == [0, 0] and np.allclose(r1[1], q1[1]) and np.allclose(r2[1], q2[1])
    # the ends move along the rod only
    for r, q in ((r1[0], q1[0]), (r2[0], q2[0])):
        d = r - q
        assert abs(d @ np.array([-U[1], U[0]])) < 1e-9
    # a rod of another label, or one whose middle does not carry its label, is left alone
    for label in (5, 0, -1):
        s1, s2, k = refine_ends(lab, q1[:1], q2[:1], np.array([label]))
        assert np.allclose(s1, q1[:1]) and np.allclose(s2, q2[:1]) and not k.any()


def test_an_end_under_another_rod_is_only_clipped_into_that_rod():
    from detect.keypoint.refine import refine_ends

    lab = np.zeros((240, 320), np.uint8)
    _band(lab, A, B, 6, 3)
    # a black rod (label 9), 8 px wide, across the end B: B is hidden under it
    n = np.array([-U[1], U[0]])
    c = B - 2.0 * U
    _band(lab, c - 30 * n, c + 30 * n, 8, 9)
    near, far = np.linalg.norm(B - A) - 6.0, np.linalg.norm(B - A) + 2.0  # the black rod's edges on A's axis
    cases = {"past the black rod": (10.0, far), "inside it": (0.0, None), "short of it": (-12.0, near)}
    for name, (off, want) in cases.items():
        q2 = B + off * U
        r1, r2, kind = refine_ends(lab, A[None], q2[None], np.array([3]))
        t = (r2[0] - A) @ U
        if want is None:
            assert kind[0, 1] == 0 and np.allclose(r2[0], q2), name
        else:
            assert kind[0, 1] == 2 and abs(t - want) <= 1.0, (name, t, want)
        assert np.allclose(r1[0], A), name


def test_check_classes_takes_the_colour_the_pixels_say():
    from detect.keypoint.refine import check_classes, label_shares

    lab = np.zeros((240, 320), np.uint8)
    _band(lab, A, B, 6, 5)  # the pixels say colour 5 (label 5)
    half = np.array([100.0, 200.0]), np.array([200.0, 200.0])
    _band(lab, half[0], half[0] + [50, 0], 6, 3)  # half label 3, half label 4
    _band(lab, half[0] + [50, 0], half[1], 6, 4)
    p1 = np.array([A, A, half[0], [20.0, 220.0]])
    p2 = np.array([B, B, half[1], [60.0, 225.0]])
    sh = label_shares(lab, p1, p2)
    assert sh.shape == (4, 256) and np.allclose(sh.sum(1), 1)
    assert np.isclose(sh[0, 5], 1) and np.isclose(sh[3, 0], 1) and 0.4 < sh[2, 3] < 0.6
    allowed = np.array([0, 3, 4, 5])
    new = check_classes(lab, p1, p2, np.array([3, 5, 3, 3]), allowed)
    # wrong colour -> the pixels' colour; right colour stays; half and half is not clear: stays; on the
    # background: background (the caller drops it)
    assert new.tolist() == [5, 5, 3, 0]
    # only to allowed labels; a rod with no label is not checked
    assert check_classes(lab, p1, p2, np.array([3, 5, 3, 3]), np.array([3, 4])).tolist() == [3, 5, 3, 3]
    assert check_classes(lab, p1[:1], p2[:1], np.array([-1]), allowed).tolist() == [-1]


def test_a_rod_outside_the_frame_is_left_alone_without_a_warning():
    # a candidate whose middle lies outside the frame has no colour: refine_axis leaves it (pytest turns the
    # All-NaN RuntimeWarning of nanmedian into an error, so this fails if that warning escapes)
    img = _frame(RODS)
    p1 = np.array([[-60.0, -40.0], RODS[0][0]])
    p2 = np.array([[-20.0, -45.0], RODS[0][1]])
    r1, r2, moved = refine_axis(img, p1[:1], p2[:1], np.array([6.0]))
    assert not moved.any() and np.allclose(r1, p1[:1]) and np.allclose(r2, p2[:1])
    r1, r2, moved = refine_axis(img, p1, p2, np.array([6.0, 7.0]))
    assert moved.tolist() == [False, True]


def test_the_run_ends_are_calibrated_on_the_frames_free_ends():
    from detect.keypoint.refine import refine_ends

    # 12 rods whose colour stops 3 px short of each end (a blurred image), with the network right at the
    # ends; a 13th whose second end the network put 9 px short
    lab = np.zeros((400, 400), np.uint8)
    p1, p2, runs = [], [], []
    for k in range(13):
        a = np.array([30.0, 20.0 + 28 * k])
        b = a + [200.0, 8.0]
        u = (b - a) / np.linalg.norm(b - a)
        _band(lab, a + 3 * u, b - 3 * u, 6, 3)
        p1.append(a)
        p2.append(b - 9 * u if k == 12 else b)
        runs.append((a, b))
    p1, p2 = np.array(p1), np.array(p2)
    r1, r2, kind = refine_ends(lab, p1, p2, np.full(13, 3))
    # the offset (3 px) is learnt from the free ends: the 12 right rods do not move, the short end moves to
    # the run's end + 3 px, i.e. the true end
    assert not kind[:12].any() and np.allclose(r1[:12], p1[:12]) and np.allclose(r2[:12], p2[:12])
    assert kind[12].tolist() == [0, 1]
    assert np.linalg.norm(r2[12] - runs[12][1]) < 1.0
    # without the calibration the 12 rods' ends move in by 3 px only where that reaches min_move_in
    s1, s2, k2 = refine_ends(lab, p1, p2, np.full(13, 3), calibrate=False, min_move_in=2.5)
    assert k2[:12].all()
    assert np.allclose(np.linalg.norm(s1[:12] - p1[:12], axis=1), 3.0, atol=1.1)  # pixel-sampled labels
    assert np.linalg.norm(s2[12] - runs[12][1]) > 2.0
