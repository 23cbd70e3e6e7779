"""The numba kernels of the colour detector against their numpy references (detect._color_reference)."""

import math

import cv2
import numpy as np
import pytest
from detect_data import RED, free_red_rods

from detect import _color_kernels as K
from detect import _color_reference as R
from detect.color import channel_tables


def _scene(shape=(120, 160), rods=(), seed=0):
    """A label image with rods drawn as thick lines: rods = (class, x1, y1, x2, y2, width), in order (later
    ones in front)."""
    labels = np.zeros(shape, np.uint8)
    for c, x1, y1, x2, y2, w in rods:
        cv2.line(labels, (int(x1), int(y1)), (int(x2), int(y2)), int(c), int(w))
    rng = np.random.default_rng(seed)
    noise = rng.random(shape) < 0.002  # a few stray pixels of another class
    labels[noise] = 2
    return labels


def test_classify_matches_reference_with_gains():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    lut = rng.integers(0, 9, 1 << 15, dtype=np.uint8)
    chan = channel_tables((1.2, 0.9, 1.0), 5)
    out = np.empty(image.shape[:2], np.uint8)
    K.classify(image, lut, chan, 5, out)
    np.testing.assert_array_equal(out, R.classify(image, lut, chan, 5))
    # gains 1: the plain quantisation
    chan1 = channel_tables((1.0, 1.0, 1.0), 5)
    np.testing.assert_array_equal(chan1, np.tile(np.arange(256) >> 3, (3, 1)))


def test_wall_colour_matches_reference():
    """The wall colour kernel gives the numpy reference's medians exactly (odd and even counts, gains, the
    grid's offset), and nothing below 50 background grid pixels."""
    rng = np.random.default_rng(3)
    for trial in range(12):
        h, w = int(rng.integers(60, 200)), int(rng.integers(60, 260))
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        image[rng.random((h, w)) < 0.5] = (150, 148, 140)  # a wall
        lut = (rng.random(1 << 15) < 0.3).astype(np.uint8) * 3
        chan = channel_tables(rng.uniform(0.6, 1.6, 3), 5)
        step = int(rng.choice([4, 5, 8, 16]))
        ref = R.wall_colour(image, lut, chan, 5, step)
        out = np.zeros(3)
        m = K.wall_colour(image, lut, chan, 5, step, out)
        if ref is None:
            assert m < 50
        else:
            assert m >= 50
            np.testing.assert_array_equal(out, ref)
    # too few background pixels: no wall
    lut = np.ones(1 << 15, np.uint8)
    assert K.wall_colour(image, lut, chan, 5, 4, out) == 0
    assert R.wall_colour(image, lut, chan, 5, 4) is None


def test_ridge_values_match_reference_and_dilate():
    """The ridge of a distance transform (the widths' fallback): kernel, scipy reference and the former
    cv2.dilate formulation pick the same pixels in the same order, also at the image border."""
    labels = _scene(rods=((1, 10, 20, 150, 90, 9), (1, 20, 100, 140, 10, 5), (1, 0, 60, 40, 60, 7)), seed=3)
    dt = cv2.distanceTransform((labels == 1).astype(np.uint8), cv2.DIST_L2, 5)
    got = K.ridge_values(dt, 1.5)
    assert got.dtype == np.float32 and len(got) > 50
    np.testing.assert_array_equal(got, R.ridge_values(dt, 1.5))
    old = dt[(dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8))) & (dt >= 1.5)]
    np.testing.assert_array_equal(got, old)
    # one band 9 px wide alone: its ridge is its centre row, twice its depth the width plus one pixel
    one = np.zeros((60, 160), np.uint8)
    one[20:29, 10:150] = 1
    ridge = K.ridge_values(cv2.distanceTransform(one, cv2.DIST_L2, 5), 1.5)
    assert len(ridge) >= 100
    assert abs(float(np.median(2.0 * ridge)) - 10.0) <= 0.25


def test_label_runs_matches_scipy():
    """The detector's labelling from the rows' runs gives scipy's 8-connected components (the numpy
    reference), on random speckle (diagonal contacts everywhere), with the components' boxes, and on rows that
    do not start on an 8-byte word (the background is skipped a word at a time) and a strided view."""
    rng = np.random.default_rng(2)
    labels = (rng.random((64, 80)) < 0.35).astype(np.uint8) * rng.integers(1, 4, (64, 80)).astype(np.uint8)
    active = np.zeros(256, bool)
    active[[1, 2]] = True  # class 3 is not active
    ref = R.label_components(labels, active, 3)
    runs = K.label_runs(labels, active, 3)
    for g, r in zip(runs[:4], ref, strict=True):
        np.testing.assert_array_equal(g, r)
    assert len(ref[1]) > 5  # the test has components to compare
    comp_label, start, xs, ys, boxes = runs
    for k in range(len(comp_label)):
        px, py = xs[start[k]:start[k + 1]], ys[start[k]:start[k + 1]]
        assert tuple(boxes[k]) == (px.min(), py.min(), px.max(), py.max())
    assert np.all(active[labels[ys, xs]])  # every listed pixel is active
    wide = labels.copy()
    wide[:, 70:] = 0  # whole background words
    for odd in (wide[:, :77], wide[:, :77].copy()):
        for g, r in zip(K.label_runs(odd, active, 3)[:4], R.label_components(odd, active, 3), strict=True):
            np.testing.assert_array_equal(g, r)


SCENES = {
    "single": [(1, 20, 30, 130, 80, 7)],
    "cross_same": [(1, 20, 20, 140, 100, 7), (1, 20, 100, 140, 25, 7)],
    "cross_other": [(3, 20, 60, 140, 60, 7), (1, 80, 5, 85, 115, 7)],
    "v_shape": [(1, 20, 20, 80, 100, 7), (1, 140, 30, 80, 100, 7)],
    "side_by_side": [(1, 20, 50, 140, 50, 7), (1, 20, 57, 140, 57, 7)],
    "collinear": [(1, 5, 60, 75, 60, 7), (1, 76, 60, 150, 60, 7)],
    # two rods meeting end to end at 50° (a kink), and two overlapping side by side, shifted along
    "kink": [(1, 5, 93, 80, 58, 7), (1, 80, 58, 155, 93, 7)],
    "beside_shifted": [(1, 10, 60, 110, 52, 7), (1, 40, 66, 140, 58, 7)],
    "thick_shared": [(4, 20, 60, 140, 70, 13)],
}


@pytest.mark.parametrize("name", list(SCENES))
def test_fit_component_matches_reference(name):
    labels = _scene(rods=SCENES[name])
    width = np.zeros(256)
    width[[1, 2, 4]] = 7.0  # class 3 untracked (occludes only), class 4 holds thin and thick rods
    wmax = np.zeros(256)
    wmax[4] = 2.2 * 7.0
    max_len = 90.0 if name == "collinear" else 0.0
    active = width > 0
    _, start, xs, ys, _ = K.label_runs(labels, active, 8)
    assert len(start) > 1
    buf = np.zeros((12, 9))
    for c in range(len(start) - 1):
        x = xs[start[c]:start[c + 1]].astype(np.float64)
        y = ys[start[c]:start[c + 1]].astype(np.float64)
        cls = labels[ys[start[c]:start[c + 1]], xs[start[c]:start[c + 1]]]
        n, split = K.fit_component(x, y, cls, labels, width, wmax, max_len, 8, 3.0, 12, 400.0, 40.0, buf)
        ref, ref_split = R.fit_component(x, y, cls, labels, width, wmax, max_len, 8, 3.0, 12, 400.0, 40.0)
        assert (n, split) == (len(ref), ref_split)
        np.testing.assert_allclose(buf[:n], ref, rtol=0, atol=1e-9)


def _ends(rows):
    c, u = rows[:, 0:2], rows[:, 2:4]
    return c + rows[:, 4:5] * u, c + rows[:, 5:6] * u


def _near(p1, p2, q1, q2, tol):
    same = np.linalg.norm(p1 - q1) + np.linalg.norm(p2 - q2)
    swap = np.linalg.norm(p1 - q2) + np.linalg.norm(p2 - q1)
    return min(same, swap) / 2 <= tol


@pytest.mark.parametrize("name,expected", [
    ("single", 1), ("cross_same", 2), ("v_shape", 2), ("side_by_side", 2), ("thick_shared", 1),
    ("kink", 2), ("beside_shifted", 2),
])
def test_fit_components_finds_the_drawn_rods(name, expected):
    """Crossing, V and side-by-side rods of one class come out one by one; a thick rod of a colour that holds
    thin and thick rods stays one (collinear rods touching end to end are cut in `detect.color`)."""
    rods = SCENES[name]
    labels = _scene(rods=rods, seed=3)
    width = np.zeros(256)
    width[[1, 2, 4]] = 7.0
    wmax = np.zeros(256)
    wmax[4] = 2.2 * 7.0
    _, start, xs, ys, _ = K.label_runs(labels, width > 0, 8)
    rows = K.fit_components(start, xs, ys, labels, width, wmax, 0.0, 8, 3.0, 12, 400.0, 40.0)
    # with the components' principal axes from `component_shapes_axes` (the detector's way): the same rows
    shapes, axes = K.component_shapes_axes(start, xs, ys, labels)
    ref_shapes, ref_axes = R.component_shapes_axes(start, xs, ys, labels)
    np.testing.assert_allclose(shapes, ref_shapes, atol=1e-9)
    np.testing.assert_allclose(axes, ref_axes, atol=1e-9)
    with pytest.raises(ValueError, match="one row per component"):
        K.fit_components(start, xs, ys, labels, width, wmax, 0.0, 8, 3.0, 12, 400.0, 40.0, axes[:-1])
    np.testing.assert_array_equal(K.fit_components(start, xs, ys, labels, width, wmax, 0.0, 8, 3.0, 12, 400.0, 40.0,
                                                   axes), rows)
    K.trim_junctions(rows, labels, width)
    rows = rows[rows[:, 6] >= 100]  # the rods, not stray pixels
    assert len(rows) == expected
    p1, p2 = _ends(rows)
    for cl, x1, y1, x2, y2, w in rods:
        # cv2 draws the line's end caps square-ish: the extent reaches about w/2 past each end
        truth = np.array([x1, y1]), np.array([x2, y2])
        assert any(_near(*truth, a, b, w / 2 + 2.0) for a, b in zip(p1, p2, strict=True))


@pytest.mark.parametrize("name", ["v_shape", "kink", "cross_same", "beside_shifted"])
def test_trim_junctions_matches_reference_and_meets_at_the_apex(name):
    """Two arms of a V (or a kink) end where their centre lines meet; crossing rods keep their ends."""
    labels = _scene(rods=SCENES[name], seed=3)
    width = np.zeros(256)
    width[[1, 2, 4]] = 7.0
    wmax = np.zeros(256)
    _, start, xs, ys, _ = K.label_runs(labels, width > 0, 8)
    rows = K.fit_components(start, xs, ys, labels, width, wmax, 0.0, 8, 3.0, 12, 400.0, 40.0)
    before = rows.copy()
    ref = R.trim_junctions(rows, labels, width)
    K.trim_junctions(rows, labels, width)
    np.testing.assert_allclose(rows, ref, rtol=0, atol=1e-9)
    big = rows[:, 6] >= 100
    p1, p2 = _ends(rows[big])
    if name in ("v_shape", "kink"):
        apex = np.array(SCENES[name][0][3:5], float)
        near = [min(np.linalg.norm(a - apex), np.linalg.norm(b - apex)) for a, b in zip(p1, p2, strict=True)]
        # one arm ends at the apex, neither further from it than the drawn round cap (w / 2) and 1.5 px
        assert len(near) == 2 and min(near) <= 2.0 and max(near) <= 5.0
        # without the trimming one arm ran on past the apex or stopped short of it
        q1, q2 = _ends(before[big])
        was = [min(np.linalg.norm(a - apex), np.linalg.norm(b - apex)) for a, b in zip(q1, q2, strict=True)]
        assert sum(was) > sum(near) + 3.0
    else:
        np.testing.assert_array_equal(rows[:, 4:6], before[:, 4:6])


def test_component_shapes_matches_reference():
    labels = _scene(rods=SCENES["cross_other"] + SCENES["single"], seed=4)
    active = np.zeros(256, bool)
    active[1:] = True
    _, start, xs, ys, _ = K.label_runs(labels, active, 8)
    shapes, axes = K.component_shapes_axes(start, xs, ys, labels)
    ref_shapes, ref_axes = R.component_shapes_axes(start, xs, ys, labels)
    np.testing.assert_allclose(shapes, ref_shapes, atol=1e-9)
    np.testing.assert_allclose(axes, ref_axes, atol=1e-9)


def _capsule_image(p1, p2, width, *, rod=(65, 48, 118), wall=(152, 150, 145), blur=1.0, shape=(80, 140)):
    """An anti-aliased capsule (4×4 supersampling) on a plain wall, blurred; BGR uint8."""
    s = 4
    h, w = shape
    yy, xx = np.mgrid[0:h * s, 0:w * s]
    x = (xx + 0.5) / s - 0.5
    y = (yy + 0.5) / s - 0.5
    a, b = np.asarray(p1, float), np.asarray(p2, float)
    r = width / 2
    # the capsule's tips are p1, p2: the segment runs r inside them
    u = (b - a) / np.linalg.norm(b - a)
    a2, b2 = a + r * u, b - r * u
    d = b2 - a2
    t = np.clip(((x - a2[0]) * d[0] + (y - a2[1]) * d[1]) / (d @ d), 0, 1)
    dist = np.hypot(x - a2[0] - t * d[0], y - a2[1] - t * d[1])
    cover = (dist <= r).reshape(h, s, w, s).mean(axis=(1, 3))
    img = (1 - cover)[..., None] * np.array(wall, float) + cover[..., None] * np.array(rod, float)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), cover


def test_refine_rods_matches_reference_and_finds_the_tips():
    p1, p2 = (20.3, 30.7), (115.6, 51.2)
    img, cover = _capsule_image(p1, p2, 7.0)
    labels = np.where(cover > 0.5, 1, 0).astype(np.uint8)
    # start from the pixel extent, 1.5 px off at each end, with a guessed width
    u = (np.array(p2) - np.array(p1)) / np.linalg.norm(np.array(p2) - np.array(p1))
    q1 = np.array(p1) + 1.5 * u
    q2 = np.array(p2) - 1.0 * u
    rods = np.array([[*q1, *q2, 6.0]])
    out = np.zeros((1, 8))
    wall = np.array([152.0, 150.0, 145.0])
    K.refine_rods(img, labels, rods, np.array([1], np.uint8), wall, 30.0, out)
    ref = R.refine_rods(img, labels, rods, np.array([1], np.uint8), wall, 30.0)
    np.testing.assert_allclose(out, ref, atol=1e-9)
    assert int(out[0, 7]) == 6  # both ends refined
    # a blurred round end reads about (σ² + 1/12) / w inside its tip: 0.15-0.3 px here
    assert np.linalg.norm(out[0, 0:2] - p1) < 0.4
    assert np.linalg.norm(out[0, 2:4] - p2) < 0.4
    assert abs(out[0, 4] - 7.0) < 0.15  # the width from the profile integral
    assert out[0, 5] > 0.95 and out[0, 6] == 0.0


def test_refine_rods_keeps_an_end_at_an_occluder():
    p1, p2 = (20.0, 40.0), (110.0, 40.0)
    img, cover = _capsule_image(p1, p2, 7.0)
    # a black rod across the right end
    cv2.line(img, (112, 10), (112, 70), (53, 46, 44), 8)
    occluder = np.zeros(img.shape[:2], np.uint8)
    cv2.line(occluder, (112, 10), (112, 70), 1, 8)
    labels = np.where(cover > 0.5, 1, 0).astype(np.uint8)
    labels[occluder > 0] = 9
    rods = np.array([[21.0, 40.0, 106.0, 40.0, 7.0]])
    out = np.zeros((1, 8))
    K.refine_rods(img, labels, rods, np.array([1], np.uint8), np.array([152.0, 150, 145]), 30.0, out)
    ref = R.refine_rods(img, labels, rods, np.array([1], np.uint8), np.array([152.0, 150, 145]), 30.0)
    np.testing.assert_allclose(out, ref, atol=1e-9)
    assert int(out[0, 7]) & 4 == 0  # the occluded end stays
    assert out[0, 2] == 106.0
    assert abs(out[0, 0] - 20.0) < 0.4  # the free end is refined


def test_join_pieces_matches_reference_and_joins_across_an_occluder():
    labels = np.zeros((100, 200), np.uint8)
    cv2.line(labels, (10, 50), (80, 52), 1, 7)
    cv2.line(labels, (80, 10), (80, 90), 9, 9)  # the occluder
    cv2.line(labels, (86, 52), (180, 55), 1, 7)
    cv2.line(labels, (20, 80), (60, 80), 2, 7)  # another colour, not joined
    p1 = np.array([[10.0, 50.0], [86.0, 52.2], [20.0, 80.0], [150.0, 20.0]])
    p2 = np.array([[75.0, 51.8], [180.0, 55.0], [60.0, 80.0], [190.0, 22.0]])
    lab = np.array([1, 1, 2, 1])
    npix = np.array([450.0, 650.0, 280.0, 280.0])
    wrms = np.array([7.0, 7.0, 7.0, 7.0])
    widths = np.zeros(256)
    widths[[1, 2]] = 7.0
    args = (labels, widths, 0.0, math.cos(math.radians(8.0)), 32.0, 0.6)
    got = K.join_pieces(p1, p2, lab, npix, wrms, *args)
    ref = R.join_pieces(p1, p2, lab, npix, wrms, *args)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r, atol=1e-9)
    q1, q2, ql, qn, _ = got
    assert len(q1) == 3  # the two pieces of the occluded rod are one
    k = int(np.argmax(qn))
    assert qn[k] == 1100.0
    assert _near(q1[k], q2[k], np.array([10.0, 50.0]), np.array([180.0, 55.0]), 1.0)
    # without foreground across the gap, no join when 60 % of it must be covered; joined when none need be
    empty = np.zeros_like(labels)
    got2 = K.join_pieces(p1, p2, lab, npix, wrms, empty, *args[1:])
    assert len(got2[0]) == 4
    got3 = K.join_pieces(p1, p2, lab, npix, wrms, empty, *args[1:-1], 0.0)
    ref3 = R.join_pieces(p1, p2, lab, npix, wrms, empty, *args[1:-1], 0.0)
    assert len(got3[0]) == 3
    for g, r in zip(got3, ref3, strict=True):
        np.testing.assert_allclose(g, r, atol=1e-9)


def test_join_pieces_bright_is_join_pieces_on_the_bright_background_mask():
    """`join_pieces_bright` (the cover read at the gaps' pixels) joins exactly as `join_pieces` on the frame's
    `bright_background` mask: a rod cut by a white disc (background 250 per channel) is one for a threshold
    below the disc's brightness, two pieces above it, and the noisy wall around changes nothing."""
    rng = np.random.default_rng(3)
    image = rng.integers(140, 160, (100, 200, 3)).astype(np.uint8)
    labels = np.zeros((100, 200), np.uint8)
    cv2.line(labels, (10, 50), (70, 51), 1, 7)
    cv2.line(labels, (100, 52), (180, 54), 1, 7)
    cv2.line(labels, (20, 85), (60, 85), 2, 7)
    cv2.circle(image, (85, 51), 16, (250, 250, 250), -1)
    p1 = np.array([[10.0, 50.0], [100.0, 52.0], [20.0, 85.0], [150.0, 15.0]])
    p2 = np.array([[70.0, 51.0], [180.0, 54.0], [60.0, 85.0], [190.0, 17.0]])
    lab = np.array([1, 1, 2, 1])
    npix = np.array([420.0, 560.0, 280.0, 280.0])
    wrms = np.full(4, 7.0)
    widths = np.zeros(256)
    widths[[1, 2]] = 7.0
    rest = (widths, 0.0, math.cos(math.radians(8.0)), 40.0, 0.5)
    counts = []
    for bright_min in (500.0, 700.0, 760.0):
        mask = R.bright_background(image, labels, bright_min)
        want = K.join_pieces(p1, p2, lab, npix, wrms, mask, *rest)
        got = K.join_pieces_bright(p1, p2, lab, npix, wrms, image, labels, bright_min, *rest)
        for g, r in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, r)
        counts.append(len(got[0]))
    assert counts == [3, 3, 4]


@pytest.mark.parametrize("per_piece", [False, True])
def test_cut_long_is_the_former_loop(per_piece):
    """`detect.color._cut_long` (all long pieces at once) gives exactly the parts of the former loop over
    the pieces (`_color_reference.cut_long`): 200 random pieces, one limit or one per piece."""
    from detect.color import _cut_long

    rng = np.random.default_rng(11)
    p1 = rng.uniform(0, 1000, (200, 2))
    p2 = p1 + rng.uniform(-300, 300, (200, 2))
    lab = rng.integers(1, 6, 200)
    npix = rng.uniform(50, 3000, 200)
    wrms = rng.uniform(5, 14, 200)
    limit = rng.uniform(40, 120, 200) if per_piece else 80.0
    got = _cut_long(p1, p2, lab, npix, wrms, limit)
    want = R.cut_long(p1, p2, lab, npix, wrms, limit)
    assert len(got[0]) > 300  # many pieces cut, into up to ten parts
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)


def test_join_pieces_respects_max_length():
    labels = np.ones((60, 200), np.uint8)
    p1 = np.array([[10.0, 30.0], [100.0, 30.0]])
    p2 = np.array([[90.0, 30.0], [190.0, 30.0]])
    args = (np.array([1, 1]), np.array([500.0, 600.0]), np.array([7.0, 7.0]), labels, np.full(256, 7.0))
    joined = K.join_pieces(p1, p2, *args, 0.0, math.cos(math.radians(8.0)), 32.0, 0.6)
    kept = K.join_pieces(p1, p2, *args, 120.0, math.cos(math.radians(8.0)), 32.0, 0.6)
    assert len(joined[0]) == 1 and len(kept[0]) == 2


def test_refine_rods_end_is_not_pulled_by_a_faint_shadow():
    """Past a free end a shadow 12 levels darker than the wall over 6 px: the half-rise point along the axis
    stays within 0.4 px of the tip (the integral of the rod share alone puts it 0.54 px out)."""
    p1, p2 = (20.3, 40.0), (110.0, 40.0)
    img, cover = _capsule_image(p1, p2, 7.0)
    shade = np.zeros(img.shape[:2])
    shade[36:45, 111:117] = 12.0
    img = np.clip(img.astype(float) - cv2.GaussianBlur(shade, (0, 0), 1.0)[..., None], 0, 255).astype(np.uint8)
    labels = np.where(cover > 0.5, 1, 0).astype(np.uint8)
    rods = np.array([[21.0, 40.0, 108.0, 40.0, 7.0]])
    out = np.zeros((1, 8))
    wall = np.array([152.0, 150.0, 145.0])
    K.refine_rods(img, labels, rods, np.array([1], np.uint8), wall, 30.0, out)
    np.testing.assert_allclose(out, R.refine_rods(img, labels, rods, np.array([1], np.uint8), wall, 30.0), atol=1e-9)
    assert int(out[0, 7]) == 6
    assert abs(out[0, 2] - 110.0) < 0.4


# --------------------------------------------------------------------------------------------------------
# the faster components, ridge and Hough scan (same results as the kernels they replace)
# --------------------------------------------------------------------------------------------------------
def _rod_scene(seed, shape=(90, 130), n=9):
    """A label image of random thick lines of classes 1-4 (4: untracked), some crossing, some at the border."""
    rng = np.random.default_rng(seed)
    labels = np.zeros(shape, np.uint8)
    for _ in range(n):
        p = rng.integers(-10, max(shape) + 10, 4)
        cv2.line(labels, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), int(rng.integers(1, 5)),
                 int(rng.integers(1, 12)))
    labels[rng.random(shape) < 0.003] = 2
    return labels


@pytest.mark.parametrize("seed", range(4))
def test_label_runs_is_opencvs_labelling_gathered(seed):
    """OpenCV's labelling (raster- and block-ordered numbering) gathered gives the rows' runs' exact output
    (lists, boxes, dtypes), on rod scenes whose components' boxes cover less than the frame and one where a
    rod from corner to corner makes them cover more."""
    active = np.zeros(256, bool)
    active[1:4] = True
    k, _ = _check_gather(_rod_scene(seed), active)
    assert k >= 1
    rng = np.random.default_rng(seed)
    short = _scene(rods=[(1 + j % 3, *rng.uniform(20, 140, 2), *rng.uniform(20, 100, 2), 5) for j in range(3)],
                   seed=seed)
    k, covered = _check_gather(short, active)
    assert k >= 1 and covered < short.size  # read box by box
    spanning = short.copy()
    cv2.line(spanning, (0, 0), (spanning.shape[1] - 1, spanning.shape[0] - 1), 1, 3)
    k, covered = _check_gather(spanning, active)
    assert k >= 1 and covered >= spanning.size  # read in one pass over the frame


def _check_gather(labels, active):
    mask = active[labels].astype(np.uint8)
    runs = K.label_runs(labels, active, 8)
    for algo in (cv2.CCL_SAUF, cv2.CCL_SPAGHETTI):  # raster-ordered and block-ordered numbering
        n, ids = cv2.connectedComponentsWithAlgorithm(mask, 8, cv2.CV_32S, algo)
        got = R.gather_components(ids, n, labels, 8)
        # the rows' runs give the same lists and boxes (of the same dtypes)
        for g, r in zip(runs, (*got[:4], got[5]), strict=True):
            assert g.dtype == r.dtype
            np.testing.assert_array_equal(g, r)
        boxes = got[5]
        covered = int(((boxes[:, 2] - boxes[:, 0] + 1) * (boxes[:, 3] - boxes[:, 1] + 1)).sum())
    return len(got[1]) - 1, covered


def test_chamfer_distance_is_opencvs():
    """The 5 × 5 chamfer distance: the cheapest combination of steps (reference), and OpenCV's
    distanceTransform(DIST_L2, 5) to within its fixed-point rounding (equal in float32 on IPP builds)."""
    rng = np.random.default_rng(5)
    for k in range(6):
        m = (_rod_scene(10 + k, shape=(40, 57), n=5) > 0).astype(np.uint8)
        if k == 5:
            m[:] = 1  # no zero pixel: everything stays far
            m[0, 0] = 0
        if k == 4:
            m |= (rng.random(m.shape) < 0.6).astype(np.uint8)
        got = np.empty(m.shape, np.float32)
        K.chamfer_distance(m, got)
        np.testing.assert_allclose(got, R.chamfer_distance(m), rtol=0, atol=2e-5)
        np.testing.assert_allclose(got, cv2.distanceTransform(m, cv2.DIST_L2, 5), rtol=0, atol=1e-4)
    # a band 9 px wide: its centre row lies 5 steps from the wall
    band = np.zeros((30, 40), np.uint8)
    band[10:19, 5:35] = 1
    got = np.empty(band.shape, np.float32)
    K.chamfer_distance(band, got)
    assert got[14, 20] == np.float32(5.0) and got[10, 20] == np.float32(1.0)


@pytest.mark.parametrize("seed", range(4))
def test_class_ridge_from_component_boxes_is_the_whole_masks(seed):
    """The ridge of one class from the boxes of its components equals the ridge of the distance transform
    of the whole frame's mask (crossings, other classes beside it, the image border)."""
    labels = _rod_scene(20 + seed, n=12)
    active = np.zeros(256, bool)
    active[1:4] = True
    n, ids = cv2.connectedComponents(active[labels].astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    comp_label, start, xs, ys, comp_id, boxes = R.gather_components(ids, n, labels, 8)
    seen = 0
    for lbl in (1, 2, 3):
        got, _, (count,) = K.class_ridges(labels, start, xs, ys, np.array([lbl], np.int64), 1.5)
        dt = np.empty(labels.shape, np.float32)
        K.chamfer_distance((labels == lbl).astype(np.uint8), dt)
        ref, ref_count = R.class_ridge(labels, ids, start, xs, ys, comp_id, lbl, 1.5, dt)
        np.testing.assert_array_equal(np.sort(got), ref)
        assert count == ref_count
        seen += len(got)
    assert seen > 50
    # the three classes and one that no component holds in one pass over the components: each class's
    # values are the whole mask's ridge
    values, offsets, counts = K.class_ridges(labels, start, xs, ys, np.array([3, 1, 7, 2], np.int64), 1.5)
    for q, lbl in enumerate((3, 1, 7, 2)):
        dt = np.empty(labels.shape, np.float32)
        K.chamfer_distance((labels == lbl).astype(np.uint8), dt)
        ref, ref_count = R.class_ridge(labels, ids, start, xs, ys, comp_id, lbl, 1.5, dt)
        np.testing.assert_array_equal(np.sort(values[offsets[q]:offsets[q + 1]]), ref)
        assert counts[q] == ref_count
    assert offsets[3] == offsets[2]  # class 7: none


def test_scan_matches_full_sweep_and_reference():
    """The Hough scan that sweeps only occupied bins picks what the full sweep (and the numpy reference)
    picks: the first maximum over angle, class, bin."""
    rng = np.random.default_rng(7)
    for trial in range(30):
        n = int(rng.integers(1, 400))
        x = rng.normal(0, 1, n) * rng.uniform(1, 30) + 50
        y = x * rng.uniform(-2, 2) + rng.normal(0, rng.uniform(0.5, 6), n)
        if trial % 3 == 0:
            x, y = np.rint(x), np.rint(y)  # pixel lattice: many ties
        cls = rng.integers(1, 4, n).astype(np.uint8)
        cidx = np.zeros(256, np.int64)
        cidx[1:4] = np.arange(3)
        bands = rng.uniform(2.0, 9.0, 3)
        idx = np.arange(n)
        x0, y0 = 0.5 * (x.min() + x.max()), 0.5 * (y.min() + y.max())
        rmax = math.hypot(np.ptp(x), np.ptp(y)) / 2.0 + 2.0
        nb = int(math.ceil(bands.max()))
        nbins = int(2 * rmax) + 1 + 2 * nb + 10
        angles = np.arange(36) * (math.pi / 36)
        dx, dy, slot = x - x0, y - y0, cidx[cls]
        hist = np.zeros((3, nbins), np.int32)
        got = K._scan(dx, dy, slot, bands, angles, rmax, hist, np.zeros(nbins + 1, np.int64))
        assert not hist.any()  # left zero for the next call
        full = K._scan_bins(dx, dy, slot, bands, angles, rmax, np.zeros((3, nbins), np.int32),
                            np.zeros(nbins + 1, np.int64), True)
        ref = R._scan(x, y, cls, idx, cidx, bands, angles, x0, y0, rmax, nbins)
        assert got == full
        # the coarse pass that skips the angles its anchors bound below the best (angles wrapping at 180°):
        # the same answer
        hist2 = np.zeros((3, nbins), np.int32)
        assert K._scan_coarse(dx, dy, slot, bands, angles, rmax, hist2, np.zeros(nbins + 1, np.int64)) == got
        assert not hist2.any()
        assert got[3] == ref[3] and got[1] == ref[1]
        assert got[0] == pytest.approx(ref[0]) and got[2] == pytest.approx(ref[2])
    # no points: the full sweep's answer (no class)
    e = np.zeros(0)
    got = K._scan(e, e, np.zeros(0, np.int64), bands, angles, 5.0, np.zeros((3, 40), np.int32),
                  np.zeros(41, np.int64))
    assert got == K._scan_bins(e, e, np.zeros(0, np.int64), bands, angles, 5.0, np.zeros((3, 40), np.int32),
                               np.zeros(41, np.int64), True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_join_pieces_skips_only_pairs_that_cannot_join(seed):
    """The distance pre-test of `join_pieces` (centres farther apart than max_gap + (la + lb) / 2 along and
    2 dmax across cannot join) leaves the result the reference's: collinear pairs with gaps up to 1.3
    max_gap and lateral offsets up to 4 px, so that many pairs fall on either side of both limits."""
    rng = np.random.default_rng(seed)
    labels = np.ones((400, 400), np.uint8)
    p1, p2, lab = [], [], []
    for _ in range(40):
        c = rng.uniform(60, 340, 2)
        ang = rng.uniform(0, math.pi)
        u = np.array([math.cos(ang), math.sin(ang)])
        nrm = np.array([-u[1], u[0]])
        la, lb = rng.uniform(3, 40, 2)
        gap = rng.uniform(-5.0, 1.3 * 32.0)
        off = rng.uniform(-4.0, 4.0) * nrm
        twist = rng.normal(0, 0.05)
        v = np.array([math.cos(ang + twist), math.sin(ang + twist)])
        p1 += [c - la * u, c + gap * u + off]
        p2 += [c, c + gap * u + off + lb * v]
        k = int(rng.integers(1, 3))
        lab += [k, k]
    p1, p2, lab = np.array(p1), np.array(p2), np.array(lab)
    npix = rng.uniform(50, 400, len(lab))
    wrms = rng.uniform(5, 9, len(lab))
    widths = np.zeros(256)
    widths[[1, 2]] = 7.0
    for cover in (0.0, 0.6):
        args = (labels, widths, 0.0, math.cos(math.radians(8.0)), 32.0, cover)
        got = K.join_pieces(p1, p2, lab, npix, wrms, *args)
        ref = R.join_pieces(p1, p2, lab, npix, wrms, *args)
        assert len(got[0]) == len(ref[0])
        assert len(got[0]) < len(lab) - 10  # many pairs joined (the test sees both sides of the limits)
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_allclose(g, r, atol=1e-9)


# --------------------------------------------------------------------------------------------------------
# hidden ends: the numba kernel against the former numpy code
# --------------------------------------------------------------------------------------------------------
def _hidden_scene():
    """Ten free red rods with 80 px silhouettes (the frame's lengths) and four rods at a blue rod (y = 40,
    100, 160, 220 at x 97-108): one with a dark grey stretch past it (the rod in its shade, read as wall),
    one with a 5 px red piece past it (fitted and joined), one behind a 3 px dark seam, one lying on it."""
    img = free_red_rods(560, 300, 170.0, 38)
    red = RED
    cv2.rectangle(img, (97, 5), (108, 295), (126, 97, 40), -1)  # the blue rod
    cv2.line(img, (44, 40), (96, 40), red, 7, cv2.LINE_AA)
    img[37:44, 109:121] = (90, 90, 90)  # shaded stretch past the blue rod
    cv2.line(img, (44, 100), (96, 100), red, 7, cv2.LINE_AA)
    img[97:104, 109:114] = red  # a short piece past it
    cv2.line(img, (44, 160), (90, 160), red, 7, cv2.LINE_AA)
    img[150:171, 94:97] = (90, 90, 90)  # a dark seam before it
    cv2.line(img, (44, 220), (104, 220), red, 7, cv2.LINE_AA)  # ends on top of it
    return img


def _captured_hidden_ends(monkeypatch, detector, images):
    """The inputs and outputs of every `hidden_ends` call of the detector on `images`."""
    calls = []
    kernel = K.hidden_ends

    def spy(*args):
        kernel(*args)
        calls.append(tuple(np.copy(a) if isinstance(a, np.ndarray) else a for a in args))

    with monkeypatch.context() as mp:
        mp.setattr(K, "hidden_ends", spy)
        for im in images:
            detector(im)
    return calls


def _hidden_ends_both(args):
    """`hidden_ends` of the kernel and the reference on the inputs `args` (outputs last)."""
    ins = args[:-3]
    out = tuple(np.full(len(ins[0]), -7.0) for _ in range(3))
    K.hidden_ends(*ins, *out)
    return out, R.hidden_ends(*ins)


def _hidden_ends_check(calls):
    """Kernel and reference agree exactly on the captured calls, also with the chain, dark and
    continuation steps switched off in turn; returns how many ends had a run, a far piece, a continuation."""
    found = np.zeros(3, int)
    for args in calls:
        ker, ref = _hidden_ends_both(args)
        for a, b, c in zip(ker, ref, args[-3:], strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a, c)  # the detector's own call gave the same
        found += [int(np.sum(k > 0)) for k in ker]
        for flag in (13, 14, 17):  # chain, dark, cont
            changed = list(args)
            changed[flag] = not changed[flag]
            ker, ref = _hidden_ends_both(tuple(changed))
            for a, b in zip(ker, ref, strict=True):
                np.testing.assert_array_equal(a, b)
    return found


def test_hidden_ends_kernel_matches_reference_on_drawn_ends(monkeypatch):
    """The kernel reads the same runs, far pieces and continuations as the numpy code it replaced, on a
    scene that holds each case; the detector places those ends as the numpy code did (the shaded stretch
    ends at x = 120.5, the joined piece's end at 113.5, the end behind the seam under the blue rod)."""
    from detect.color import ColorDetector
    from tracker.config import default_palette

    img = _hidden_scene()
    det = ColorDetector(default_palette())
    calls = _captured_hidden_ends(monkeypatch, det, [img])
    assert len(calls) == 2 and calls[0][13] and calls[0][14] and calls[0][17]  # chain, dark, continuation on
    found = _hidden_ends_check(calls)
    assert found[0] >= 2 and found[2] >= 1  # ends with a run; one continuation
    t = det(img)
    ends = {}
    for y in (40, 100, 160, 220):
        k = int(np.argmin(np.abs(t["y1"] - y) + np.abs(t["y2"] - y)))
        ends[y] = max(float(t["x1"][k]), float(t["x2"][k]))
    assert abs(ends[40] - 120.5) < 1.5
    assert abs(ends[100] - 113.5) < 1.5
    assert 97.0 < ends[160] < 109.0
    assert abs(ends[220] - 107.5) < 1.0  # its silhouette's end on top of the blue rod (95.5 before `_own_run`)


@pytest.mark.parametrize("piece, far", [
    ("wall, blend, 7 own, occluder, 3 own", 33.0),  # the rod's edge blended with the occluder: still its piece
    ("2 own", 0.0),  # too few samples of its class
    ("wall gap, 7 own", 0.0),  # two samples of wall: another rod beyond bare wall
])
def test_far_piece_past_an_occluder(piece, far):
    """A rod (class 1) ends at x = 50.2 under an occluder (class 9, x = 51-70): the piece of its class beyond
    is found across a sample of wall and a blend of another class, and other classes within it; not when
    it has fewer than FAR_OWN samples or lies past two samples of wall (kernel and reference alike)."""
    labels = np.zeros((40, 120), np.uint8)
    labels[17:24, 10:51] = 1
    labels[:, 51:71] = 9
    row = labels[17:24]
    if piece.startswith("wall, blend"):
        row[:, 72] = 7
        row[:, 73:80] = 1
        row[:, 80] = 9
        row[:, 81:84] = 1
    elif piece == "2 own":
        row[:, 72:74] = 1
    else:
        row[:, 73:80] = 1
    e = np.array([[50.2, 20.0]])
    u = np.array([[1.0, 0.0]])
    q1 = np.array([[10.0, 20.0]])
    args = (e, u, u, q1, e - q1, np.array([1]), np.array([22.0]), np.array([7.0]), np.array([True]), labels,
            np.zeros((40, 120, 3), np.uint8), np.arange(0.5, 48.0, 1.0), np.linspace(0.1, 0.9, 17), False,
            False, 0.0, 3, False, 0.25, 60.0)
    out = tuple(np.zeros(1) for _ in range(3))
    K.hidden_ends(*args, *out)
    ref = R.hidden_ends(*args)
    assert out[1][0] == ref[1][0] == far
    assert out[0][0] == ref[0][0] == 20.0  # the occluder's run


@pytest.mark.parametrize("limit, end", [(80.0, 64.2), (48.0, 55.2)])
def test_a_far_piece_keeps_the_rod_within_its_length_limit(limit, end):
    """Past the occluder (x = 51-60) a rod of the same colour crosses (x = 61-64): read as the rod's far
    piece, it moves the end there (x = 64.2) only while the rod stays within its length limit; beyond it the
    end goes half the occluder's run into it, as a hidden end without a far piece (`_extend_hidden`)."""
    from detect.color import _extend_hidden

    labels = np.zeros((40, 120), np.uint8)
    labels[17:24, 10:51] = 1
    labels[:, 51:61] = 9
    labels[:, 61:65] = 1
    q1, q2 = np.array([[10.0, 20.0]]), np.array([[50.2, 20.0]])
    _, e2 = _extend_hidden(q1, q2, np.array([2]), labels, np.array([1]), np.array([7.0]), np.array([limit]), 0.5)
    assert e2[0, 0] == pytest.approx(end, abs=0.01)


def test_hidden_ends_kernel_matches_reference_on_rendered_frames(monkeypatch, mixture_frames):
    """The same on two rendered mixture frames (aspect ratios known: no chain, no continuation)."""
    from detect.color import ColorDetector
    from detect.stage import aspect_ratios
    from tracker.config import mixture

    exp = mixture()
    calls = _captured_hidden_ends(monkeypatch, ColorDetector(exp.palette, aspect=aspect_ratios(exp)),
                                  [im for im, _ in mixture_frames])
    found = _hidden_ends_check(calls)
    assert found[0] >= 50 and found[1] >= 3


def _shaded_rod(width, *, rod=(150.0, 112.0, 139.0), wall=(152.0, 150.0, 145.0), neighbour=False):
    """A horizontal rod `width` px wide from x = 15 to 125 at y = 40, shaded like a cylinder (its edges
    at 0.6 of its colour: darker than the wall for a colour near the wall's, lilac), blurred (σ 1 px); with
    `neighbour`, a dark object of another class lying along its lower side from y = 40 + width / 2 on."""
    s = 4
    h, w = 80, 140
    yy, xx = np.mgrid[0:h * s, 0:w * s]
    x = (xx + 0.5) / s - 0.5
    y = (yy + 0.5) / s - 0.5
    r = width / 2
    dist = np.abs(y - 40.0)
    inside = (dist <= r) & (x >= 15 + r) & (x <= 125 - r) | (np.hypot(x - 15 - r, y - 40) <= r) \
        | (np.hypot(x - 125 + r, y - 40) <= r)
    shade = 0.6 + 0.4 * np.sqrt(np.clip(1 - (dist / r) ** 2, 0, 1))
    img = np.where(inside[..., None], shade[..., None] * np.array(rod), np.array(wall))
    other = np.zeros((h * s, w * s), bool)
    if neighbour:
        other = (y >= 40 + r) & (y <= 40 + r + 10) & (x >= 10) & (x <= 130)
        img = np.where(other[..., None], np.array([44.0, 46.0, 53.0]), img)
    img = img.reshape(h, s, w, s, 3).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    cover = inside.reshape(h, s, w, s).mean(axis=(1, 3))
    labels = np.where(cover > 0.5, 1, 0).astype(np.uint8)
    labels[other.reshape(h, s, w, s).mean(axis=(1, 3)) > 0.5] = 2
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), labels


@pytest.mark.parametrize("neighbour", [False, True])
@pytest.mark.parametrize("start", [6.6, 7.0, 7.6, 8.0, 9.0])
@pytest.mark.parametrize("reverse", [False, True])
def test_profile_widths_read_shaded_edges_and_the_free_side(neighbour, start, reverse):
    """`profile_widths` against its reference, on a shaded 12 px lilac rod starting from a pixel-fit width of
    6.6-9 px, either way round: the width within 0.05 px of 11.88 px (measured free and along the dark
    object, there from the free side, whatever the start: the middle sample lies on the axis), where
    `refine_rods`, whose profiles must be free on both sides, keeps the start's width along the object."""
    img, labels = _shaded_rod(12.0, neighbour=neighbour)
    ends = [119.0, 40.0, 21.0, 40.0] if reverse else [21.0, 40.0, 119.0, 40.0]
    rods = np.array([ends + [start]])
    out = np.zeros(1)
    K.profile_widths(img, labels, rods, np.array([1], np.uint8), out)
    np.testing.assert_allclose(out, R.profile_widths(img, labels, rods, np.array([1], np.uint8)), atol=1e-9)
    assert abs(out[0] - 11.88) < 0.05
    old = np.zeros((1, 8))
    K.refine_rods(img, labels, rods, np.array([1], np.uint8), np.array([152.0, 150, 145]), 30.0, old)
    if neighbour:
        assert old[0, 4] == start


def test_profile_widths_kernel_is_its_reference_on_every_branch():
    """Several rods in one call: oblique, either way round, along the image border (profiles leave the
    image: skipped), shorter than 2 px, with no axis pixel of their class, on a patch of the wall's colour
    (no contrast): the kernel equals the reference, and rods it cannot measure keep their start width."""
    img, labels = _shaded_rod(12.0, neighbour=True)
    img[5:20, 20:60] = (152, 150, 145)
    labels[5:20, 20:60] = 1
    rods = np.array([
        [21.0, 40.0, 119.0, 40.0, 8.0],
        [119.0, 43.0, 30.0, 37.0, 8.0],  # oblique, the other way round
        [21.0, 1.0, 119.0, 1.0, 8.0],    # along the top border
        [50.0, 40.0, 51.0, 40.0, 8.0],   # shorter than 2 px
        [21.0, 70.0, 119.0, 70.0, 8.0],  # no axis pixel of its class
        [22.0, 12.0, 58.0, 12.0, 8.0],   # the wall-coloured patch
    ])
    lab = np.ones(len(rods), np.uint8)
    out = np.zeros(len(rods))
    K.profile_widths(img, labels, rods, lab, out)
    np.testing.assert_allclose(out, R.profile_widths(img, labels, rods, lab), atol=1e-9)
    assert abs(out[0] - 11.88) < 0.05 and abs(out[1] - 11.88) < 0.6
    assert np.all(out[2:] == 8.0)


def test_order_by_is_a_stable_argsort():
    """The run order of a band's pixels (counting sort into 1 px buckets, insertion sort in each) is the
    stable mergesort's order, ties (pixels at one t) in index order, also with a single bucket."""
    rng = np.random.default_rng(8)
    for trial in range(20):
        n = int(rng.integers(1, 400))
        t = rng.uniform(-60, 60, n)
        if trial % 2:
            t = np.round(t * 2) / 2  # many ties
        if trial == 3:
            t[:] = 1.25
        sel = rng.random(n) < 0.7
        sel[0] = True
        lo = t[sel].min()
        nbin = int(t[sel].max() - lo) + 2
        idx = np.nonzero(sel)[0]
        np.testing.assert_array_equal(K._order_by(t, sel, lo, nbin), idx[np.argsort(t[idx], kind="mergesort")])


def test_own_runs_kernel_is_its_reference_on_rendered_frames(monkeypatch, mixture_frames):
    """`own_runs` (the axis samples of `detect.color._own_run`) against the numpy code it replaced, on the
    calls of two rendered mixture frames (with a bound on the length that stops some of the moves)."""
    from detect.color import ColorDetector
    from detect.stage import aspect_ratios
    from tracker.config import mixture

    calls = []
    kernel = K.own_runs

    def capture(*args):
        kernel(*args)
        calls.append(tuple(np.copy(a) if isinstance(a, np.ndarray) else a for a in args))

    monkeypatch.setattr(K, "own_runs", capture)
    exp = mixture()
    det = ColorDetector(exp.palette, aspect=aspect_ratios(exp))
    for im, _ in mixture_frames:
        det(im)
    assert len(calls) == len(mixture_frames)
    moved = unbound = 0
    for q1, q2, u, ln, refined, labels, lab, width, top, own_min, out in calls:
        for cap in (top, np.minimum(top, ln + 6.0), np.where(top > 0, 1e9, 0.0)):
            got = np.zeros_like(out)
            kernel(q1, q2, u, ln, refined, labels, lab, width, cap, own_min, got)
            np.testing.assert_array_equal(got, R.own_runs(q1, q2, u, ln, refined, labels, lab, width, cap, own_min))
        moved += int(np.count_nonzero(out))
        unbound += int(np.count_nonzero(got))
    # ends moved on these two frames (the drawn cases: test_color_detect.py), more without the length bound
    assert moved >= 1 and unbound >= 2
