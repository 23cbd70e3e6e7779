"""The colour detector on rendered frames: the mixture preset (tracker.evaluate definitions), exposure
changes, thin/thick by width, and dedicated crossing, touching, side-by-side and occlusion scenes.

The thresholds are the figures measured on these seeded frames (docs/detection.md) less a small margin;
the issue's targets (recall and precision 99 %, median 0.5 px) are not reached yet, see the docs.
"""

import numpy as np
import pytest
from detect_data import RED, WALL, free_red_rods, stack

from detect.color import ColorDetector, detect_rods
from detect.stage import aspect_ratios
from tracker.config import ConfigError, Palette, default_palette, mixture
from tracker.evaluate import detection_metrics, match_rods


@pytest.fixture(scope="module")
def exp():
    return mixture()


@pytest.fixture(scope="module")
def detector(exp):
    return ColorDetector(exp.palette, aspect=aspect_ratios(exp))


@pytest.fixture(scope="module")
def mixture_result(mixture_frames, detector, exp):
    truth = stack([t for _, t in mixture_frames])
    det = stack([detector(im) for im, _ in mixture_frames])
    return truth, det


def test_mixture_frames_recall_precision_and_endpoint_error(mixture_result, exp):
    truth, det = mixture_result
    m = detection_metrics(truth, det, tracked=exp.palette.tracked)
    assert m.n_truth >= 170  # two frames of 96 tracked rods, most of them visible
    # measured: recall 0.876, precision 0.867, median 1.36 px, p95 4.3 px (0.865 / 0.856 / 1.24 / 4.3 before the
    # hidden ends' length limit came from the profile widths; 0.848 / 0.830 / 1.30 / 4.3 before far pieces past
    # an occluder were read across blends and the length limit took the class's width;
    # 0.843 / 0.824 / 1.34 / 4.3 before ends inside their own class went on to where it stops)
    assert m.recall >= 0.75
    assert m.precision >= 0.72
    assert m.err_median <= 1.8
    assert m.err_p95 <= 5.0
    # untracked (black) rods are never reported
    assert not np.isin(det["color"], [i for i, c in enumerate(exp.palette.colors) if not c.tracked]).any()


@pytest.mark.parametrize("gain", [0.8, 1.2])
def test_exposure_change_of_20_percent_changes_little(mixture_frames, mixture_result, detector, exp, gain):
    truth, det = mixture_result
    base = detection_metrics(truth, det, tracked=exp.palette.tracked)
    scaled = stack([detector(np.clip(im * gain, 0, 255).astype(np.uint8)) for im, _ in mixture_frames])
    m = detection_metrics(truth, scaled, tracked=exp.palette.tracked)
    assert m.recall >= base.recall - 0.04
    assert m.precision >= base.precision - 0.04
    assert m.err_median <= base.err_median + 0.4


def test_thin_and_thick_rods_told_apart_by_width(mixture_result, exp):
    truth, det = mixture_result
    thin = {i for i, c in enumerate(exp.palette.colors) if c.rodtype == 1}
    w = {True: [], False: []}
    for f in np.unique(truth["frame"]):
        for c in exp.palette.tracked:
            ts = np.nonzero((truth["frame"] == f) & (truth["color"] == c) & (truth["visible"] >= 0.5))[0]
            ds = np.nonzero((det["frame"] == f) & (det["color"] == c))[0]
            _, ib, _ = match_rods(np.c_[truth["x1"][ts], truth["y1"][ts]], np.c_[truth["x2"][ts], truth["y2"][ts]],
                                  np.c_[det["x1"][ds], det["y1"][ds]], np.c_[det["x2"][ds], det["y2"][ds]], gate=5.0)
            w[c in thin].extend(det["width"][ds[ib]])
    thin_w, thick_w = np.array(w[True]), np.array(w[False])
    # d1 = 0.75 mm and d2 = 1.35 mm at about 9.4 px/mm: 7 and 12.7 px (d f / z of the matched rods: medians
    # 7.24 and 12.82 px over the 8 benchmark frames); measured 7.35 and 12.89 px (8.0 and 13.6 before the
    # chromaticity share)
    assert 6.8 < np.median(thin_w) < 7.8
    assert 12.2 < np.median(thick_w) < 13.6
    thr = np.sqrt(np.median(thin_w) * np.median(thick_w))
    correct = (np.sum(thin_w < thr) + np.sum(thick_w >= thr)) / (len(thin_w) + len(thick_w))
    # measured 0.993 (1 of 150 wrong: a thick rod half covered along its length); 0.967 before the width
    # profiles read shaded edges, edge pixels of another class and rods lying along another object
    assert correct >= 0.98


# ---- dedicated scenes ------------------------------------------------------------------------------------
def _states(spec):
    """Rods (colour, rodtype, centre x, y, z in mm, angle in the x-z plane in degrees) in cam1's view:
    image right is +x, image down is -z, y is depth."""
    n = len(spec)
    a = np.radians([s[5] for s in spec])
    return {"particle": np.arange(n), "rodtype": np.array([s[1] for s in spec]),
            "color": np.array([s[0] for s in spec]),
            "center": np.array([s[2:5] for s in spec], dtype=float) * 1e-3,
            "axis": np.c_[np.cos(a), np.zeros(n), np.sin(a)]}


SCENES = {
    # two red (thin) rods crossing at 60 degrees, 4 mm apart in depth
    "crossing": ([(0, 1, 0, -2, 0, 30), (0, 1, 0, 2, 0, -30)], 0.5),
    # two orange (thick) rods crossing at 45 degrees
    "crossing_thick": ([(4, 2, 0, -2, 0, 20), (4, 2, 0, 2, 0, -25)], 1.5),
    # two green rods touching end to end on one line
    "touching_collinear": ([(1, 1, -5.05, 0, 0, 3), (1, 1, 5.05, 0, 0, 3)], 1.0),
    # a blue rod behind a lilac one that crosses its middle: one rod with its true ends
    "occlusion": ([(2, 1, 0, 5, 0, 10), (7, 2, 0, -5, 0, 95)], 0.5),
    # a brown (thick) rod behind a black one
    "occlusion_thick": ([(6, 2, 0, 5, 0, -15), (8, 2, 0.5, -5, 0, 80)], 0.5),
    # a yellow rod behind a thick black one near its end: the short piece beyond is found along the axis
    "occlusion_near_end": ([(3, 1, 0, 5, 0, 0), (8, 2, 3.5, -5, 0, 55)], 1.0),
    # a blue rod in front whose end lies on a black rod behind it: the end is not carried into the black rod
    "end_on_top": ([(2, 1, 0, -5, 0, 0), (8, 2, 4.2, 5, 0, 90)], 0.5),
    # two red rods touching in a V (the ends meet at 20 degrees): both end at the apex
    "touching_v": ([(0, 1, -4.9, 0, 0, 10), (0, 1, 4.9, 0, 0, -10)], 1.0),
    # two red rods side by side (0.85 mm apart, touching along 7 mm): two rods, not one across both
    "side_by_side": ([(0, 1, 0, 0, 0, 5), (0, 1, 2.5, 0, 0.85, 5)], 1.0),
}


def _scene(exp, spec):
    from simulate.render import render_view
    from simulate.rig import default_rig

    return render_view(exp, _states(spec), default_rig(exp)["cam1"], seed=3, frame=0)


def _matched(truth, det, tracked):
    errs = []
    for c in tracked:
        ts = np.nonzero(truth["color"] == c)[0]
        ds = np.nonzero(det["color"] == c)[0]
        _, _, d = match_rods(np.c_[truth["x1"][ts], truth["y1"][ts]], np.c_[truth["x2"][ts], truth["y2"][ts]],
                             np.c_[det["x1"][ds], det["y1"][ds]], np.c_[det["x2"][ds], det["y2"][ds]], gate=5.0)
        errs += list(d)
    return np.array(errs)


@pytest.mark.parametrize("name", list(SCENES))
def test_dedicated_scene(name, exp, detector):
    spec, tol = SCENES[name]
    image, truth = _scene(exp, spec)
    det = detector(image)
    tracked = [c for c in np.unique(truth["color"]) if exp.palette.colors[c].tracked]
    n_truth = int(np.isin(truth["color"], tracked).sum())
    assert len(det) == n_truth  # no extra pieces
    err = _matched(truth, det, tracked)
    assert len(err) == n_truth
    assert err.max() <= tol


def test_a_rod_seen_end_on_is_reported(exp, detector):
    """A rod pointing nearly along the line of sight shows a blob of its colour shorter than 1.5 widths (and
    than `min_length`): it is reported, within the gate of its tips; a long rod beside it as before."""
    from simulate.render import render_view
    from simulate.rig import default_rig

    cam = default_rig(exp)["cam1"]
    ray = -cam.center / np.linalg.norm(cam.center)  # towards the box centre, where the blob lies
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    tilt = np.radians(6.0)
    states = {"particle": np.arange(2), "rodtype": np.array([1, 1]), "color": np.array([2, 0]),
              "center": np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0]]) * 1e-3,
              "axis": np.array([np.cos(tilt) * ray + np.sin(tilt) * side, [0.0, 0.0, 1.0]])}
    image, truth = render_view(exp, states, cam, seed=3, frame=0)
    blob = float(np.hypot(truth["x2"][0] - truth["x1"][0], truth["y2"][0] - truth["y1"][0]))
    assert blob < 12.0
    det = detector(image)
    assert len(det) == 2
    err = _matched(truth, det, [0, 2])
    assert len(err) == 2 and err.max() <= 2.5


# ---- API --------------------------------------------------------------------------------------------------
def test_detect_rods_doc_example_and_columns():
    import cv2

    img = np.full((120, 160, 3), (152, 150, 145), np.uint8)
    cv2.line(img, (30, 60), (120, 40), (65, 48, 118), 6)
    t = detect_rods(img, palette=default_palette())
    assert len(t) == 1 and default_palette().names[int(t["color"][0])] == "red"
    assert set(t.columns) == {"color", "x1", "y1", "x2", "y2", "width", "score"}
    ends = sorted([(float(t["x1"][0]), float(t["y1"][0])), (float(t["x2"][0]), float(t["y2"][0]))])
    # cv2 draws the square-capped line 3 px past each end point
    assert abs(ends[0][0] - 27.1) < 1.5 and abs(ends[1][0] - 122.9) < 1.5
    assert 5.0 < float(t["width"][0]) < 8.0


@pytest.mark.parametrize("kw,match", [
    ({"min_length": -1}, "min_length"), ({"bits": 3}, "bits"), ({"expected": 0}, "expected"),
    ({"min_score": 2}, "min_score"), ({"roi": [[0, 0], [1, 1]]}, "roi"), ({"hidden": 1.5}, "hidden"),
    ({"aspect": 0.5}, "aspect"),
])
def test_bad_options_name_the_parameter(kw, match):
    with pytest.raises(ValueError, match=match):
        ColorDetector(default_palette(), **kw)


def test_bad_image_and_palette():
    det = ColorDetector(default_palette())
    with pytest.raises(ValueError, match="image"):
        det(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="image"):
        det(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(TypeError, match="palette"):
        ColorDetector({"colors": []})
    untracked = Palette.from_dict({"colors": [{"name": "black", "rgb": [44, 46, 53], "tracked": False}]})
    with pytest.raises(ConfigError, match="tracked"):
        ColorDetector(untracked)


def test_expected_keeps_the_best_per_colour(mixture_frames, exp):
    image = mixture_frames[0][0]
    every = ColorDetector(exp.palette)(image)
    best = ColorDetector(exp.palette, expected=3)(image)
    for c in np.unique(every["color"]):
        n = int(np.sum(every["color"] == c))
        assert int(np.sum(best["color"] == c)) == min(n, 3)
        top = np.sort(every["score"][every["color"] == c])[::-1][:3]
        np.testing.assert_allclose(np.sort(best["score"][best["color"] == c])[::-1], top)


def test_mean_sin_of_isotropic_rods():
    from detect.color import _mean_sin

    # cos θ uniform on [0, 1]: E[sin θ] = π/4 over all directions
    np.testing.assert_allclose(_mean_sin(np.array([0.0]), np.array([1.0])), [np.pi / 4], rtol=1e-12)
    s = np.sqrt(1 - np.random.default_rng(0).random(400000) ** 2)
    for lo, hi in ((0.5, 0.95), (0.2, 0.6), (0.9, 1.0)):
        sel = (s >= lo) & (s <= hi)
        np.testing.assert_allclose(_mean_sin(np.array([lo]), np.array([hi])), [s[sel].mean()], atol=2e-3)


def test_fast_components_and_widths_are_the_former_ones(mixture_frames, detector):
    """On rendered mixture frames the detector's components (the rows' runs) and expected widths (the ridge
    from component boxes, for colours with few clean rods) are exactly scipy's labelling (the numpy
    reference) and the frame-wide distance transform they replaced."""
    from detect import _color_kernels as K
    from detect import _color_reference as R

    ridge_colours = 0
    for im, _ in mixture_frames:
        labels, _ = detector.classify(im)
        comps = detector._components(labels)
        old = R.label_components(labels, detector._tracked, 8)
        for g, o in zip(comps[:4], old, strict=True):
            np.testing.assert_array_equal(g, o)
        shapes = K.component_shapes_axes(*old[1:], labels)[0]
        np.testing.assert_array_equal(detector._label_widths(shapes, labels, comps),
                                      detector._label_widths(shapes, labels))
        clean = (shapes[:, 0] >= 40) & (shapes[:, 1] >= 3 * np.maximum(shapes[:, 2], 1.0)) & (shapes[:, 4] >= 0.8)
        ridge_colours += sum(int(np.sum(clean & (shapes[:, 3] == c)) < 2 and np.any(shapes[:, 3] == c))
                             for c in range(1, len(detector.palette) + 1))
    assert ridge_colours >= 2  # the ridge fallback was exercised



def _seam_scene(seam):
    """Ten free red rods with 80 px silhouettes, and one (silhouette from x = 20.5 to 93.5 at y = 250) whose end
    stops 3 px before a blue rod; `seam` is the colour of those 3 px (BGR)."""
    import cv2

    img = free_red_rods(500, 300, 60.0, 45)
    red = RED
    img[240:261, 94:97] = seam
    cv2.line(img, (24, 250), (90, 250), red, 7, cv2.LINE_AA)
    cv2.rectangle(img, (97, 200), (108, 295), (126, 97, 40), -1)  # the blue rod
    t = ColorDetector(default_palette())(img)
    k = int(np.argmin(np.abs(t["y1"] - 250) + np.abs(t["y2"] - 250)))
    return sorted([float(t["x1"][k]), float(t["x2"][k])])


def test_hidden_end_across_a_dark_seam_takes_the_frames_rod_length():
    """Without aspect ratios a hidden end takes the length of the frame's rods with two free ends. Across a
    3 px dark seam (grey 90, read as background: the dark outline or shadow where two real rods meet) the end
    dives under the blue rod, the rod to 80 px (within 2 px: the window of `_length_prior` and its ties); it
    stayed at the seam, 6 px short, while an object had to start within 1.5 px of the end."""
    xs = _seam_scene((90, 90, 90))
    assert abs(xs[0] - 20.5) < 1.0
    assert abs(xs[1] - 100.5) < 2.0
    assert xs[1] > 97.0  # under the blue rod


def test_hidden_end_stops_at_a_gap_of_bright_wall():
    """The same rod with the 3 px between it and the blue rod bright wall: it ends in the gap (its last pixel,
    94.5; the blue rod within reach keeps the end from being refined), not under the blue rod."""
    xs = _seam_scene((145, 150, 152))
    assert abs(xs[0] - 20.5) < 1.0
    assert 93.0 < xs[1] < 96.0


def _shaded_scene(stretch):
    """Ten free red rods with 80 px silhouettes, and one (silhouette from x = 20.5 at y = 250) that dives under
    a blue rod (x 61-71) at x = 60.5 and shows again past it over x 72-83 (7 px wide) in the colour `stretch`
    (BGR), which the pixel classes read as wall; wall from x = 84 on."""
    import cv2

    img = free_red_rods(500, 300, 60.0, 45)
    red = RED
    cv2.line(img, (24, 250), (70, 250), red, 7, cv2.LINE_AA)
    img[247:254, 72:84] = stretch
    cv2.rectangle(img, (61, 200), (71, 295), (126, 97, 40), -1)  # the blue rod
    det = ColorDetector(default_palette())
    labels, _ = det.classify(img)
    assert np.all(labels[248:253, 72:84] == 0)  # the stretch reads as wall
    t = det(img)
    k = int(np.argmin(np.abs(t["y1"] - 250) + np.abs(t["y2"] - 250)))
    return sorted([float(t["x1"][k]), float(t["x2"][k])])


def test_hidden_end_goes_on_across_a_shaded_stretch_of_its_rod():
    """Past the object a rod dives under, its axis shows a stretch of dark grey (90: the rod in the shade of
    the object), read as wall but on the mixing line from the wall to the rod's colour: the end goes to the
    stretch's end (84) instead of the middle of the blue rod's run (64, no frame length within reach)."""
    xs = _shaded_scene((90, 90, 90))
    assert abs(xs[0] - 20.5) < 1.0
    assert abs(xs[1] - 84.0) < 1.0


def test_hidden_end_does_not_go_on_across_a_light_shadow():
    """The same with the stretch a light shadow (grey 115, less than half-way from the wall to the rod's
    colour): the end stays under the blue rod."""
    xs = _shaded_scene((115, 115, 115))
    assert abs(xs[0] - 20.5) < 1.0
    assert 61.0 < xs[1] < 72.0


def test_widths_of_free_rods_and_of_a_rod_along_a_black_one():
    """Apparent widths against d f / z on one scene: free thick rods of each thick colour (lilac, close to
    the wall's colour, has shaded edges darker than the wall), two free thin rods, and a brown rod lying
    along a black one in front of it (its profiles are measured on the free side). Measured: every width
    within 6 % of d f / z, the brown one 0.94 (before the chromaticity share and the one-sided profiles:
    lilac 1.09-1.12, the brown one 0.84)."""
    from simulate.rig import default_rig

    spec = [(7, 2, -25, 0, 12, 30), (7, 2, 0, 6, 12, -20), (4, 2, 25, 0, 12, 60), (5, 2, -25, 0, -12, 100),
            (6, 2, 0, 0, -12, 10), (8, 2, 0, -2, -10.55, 10), (0, 1, 25, 0, -12, -40), (2, 1, 12, 0, 0, 80)]
    exp = mixture()
    image, truth = _scene(exp, spec)
    t = ColorDetector(exp.palette, aspect=aspect_ratios(exp))(image)
    cam = default_rig(exp)["cam1"]
    st = _states(spec)
    diameter = np.array([exp.rod_types[r - 1].diameter for r in st["rodtype"]])
    apparent = cam.K[0, 0] * diameter / cam.to_camera(st["center"])[:, 2]
    ratio = {}
    for i, s in enumerate(spec):
        if s[0] == 8:
            continue
        ds = np.nonzero(t["color"] == s[0])[0]
        _, ib, _ = match_rods(np.c_[truth["x1"][[i]], truth["y1"][[i]]], np.c_[truth["x2"][[i]], truth["y2"][[i]]],
                              np.c_[t["x1"][ds], t["y1"][ds]], np.c_[t["x2"][ds], t["y2"][ds]], gate=5.0)
        assert len(ib) == 1
        ratio[i] = float(t["width"][ds[ib[0]]]) / apparent[i]
    assert all(abs(r - 1.0) <= 0.08 for r in ratio.values()), ratio
    assert ratio[4] >= 0.9  # the brown rod along the black one


def _glare_scene(cover):
    """A red rod drawn from x = 24 to 176 at y = 150 (7 px, round caps: silhouette 20.5-179.5) with a disc
    of radius 24 around x = 100 drawn over it in the colour `cover` (BGR), a 44 px gap between its pieces,
    longer than the longest join (4 w + 4 px)."""
    import cv2

    img = np.full((300, 300, 3), WALL, np.uint8)
    cv2.line(img, (24, 150), (176, 150), RED, 7, cv2.LINE_AA)
    cv2.circle(img, (100, 150), 24, cover, -1)
    t = ColorDetector(default_palette())(img)
    return sorted((float(a), float(b)) for a, b in zip(t["x1"], t["x2"], strict=True))


def test_pieces_of_a_rod_behind_a_white_object_are_joined():
    """A white object (glare, a white sphere) in front of a rod hides more of it than a rod can: the pieces
    on either side join across it when half the gap is brighter than 1.3 times the wall (`GLARE`); before,
    the gap was too long and read as background, so the rod came out as two pieces (20-76.5 and 123.5-180)."""
    got = _glare_scene((255, 255, 255))
    assert len(got) == 1
    x1, x2 = sorted(got[0])
    assert abs(x1 - 20.5) < 1.0
    assert abs(x2 - 179.5) < 1.0


def test_pieces_across_the_same_gap_of_bare_wall_stay_apart():
    got = _glare_scene((152, 150, 145))
    assert len(got) == 2


def test_end_inside_its_own_class_goes_to_where_the_class_stops():
    """`_own_run`: an end that is not free, with the rod's class right past it on the axis (a rod of its
    colour there), moves to where that class stops; a free end, a stretch under 3 px or a rod that would grow
    past the frame's longest do not move."""
    from detect.color import _own_run

    labels = np.zeros((100, 200), np.uint8)
    labels[47:54, 10:91] = 1  # class 1 from x = 9.5 to 90.5 along y = 50
    labels[47:54, 120:150] = 1
    labels[47:54, 150:152] = 2  # 2 px of another class
    q1 = np.array([[10.0, 50.0], [120.0, 50.0]])
    q2 = np.array([[60.0, 50.0], [150.0, 50.0]])
    lab = np.array([1, 1])
    width = np.array([7.0, 7.0])
    r1, r2 = _own_run(q1, q2, np.array([2, 2]), labels, lab, width, 200.0)  # first ends free
    np.testing.assert_allclose(r1, q1)
    assert abs(r2[0, 0] - 91.0) < 1e-9 and r2[0, 1] == 50.0  # to the end of the stretch (its last pixel's edge)
    np.testing.assert_allclose(r2[1], q2[1])  # another class past the end: no move
    r1, r2 = _own_run(q1, q2, np.array([6, 2]), labels, lab, width, 200.0)  # both ends free
    np.testing.assert_allclose(r2[0], q2[0])
    r1, r2 = _own_run(q1, q2, np.array([2, 2]), labels, lab, width, 70.0)  # longer than the frame's longest
    np.testing.assert_allclose(r2[0], q2[0])
    short = labels.copy()
    short[47:54, 63:91] = 0  # only 3 px (x 60.5-62.5) of its class past the end: under max(3, 0.5 w) = 3.5 px
    r1, r2 = _own_run(q1, q2, np.array([2, 2]), short, lab, width, 200.0)
    np.testing.assert_allclose(r2[0], q2[0])
    gap = labels.copy()
    gap[:, 75] = 0  # one missing sample is bridged
    r1, r2 = _own_run(q1, q2, np.array([2, 2]), gap, lab, width, 200.0)
    assert abs(r2[0, 0] - 91.0) < 1e-9


@pytest.mark.parametrize("with_aspect", [False, True])
def test_rod_lying_across_another_ends_where_its_colour_stops(with_aspect):
    """A red rod drawn on top of a blue one (silhouette from x = 20.5 to 107.5 at y = 250; the blue rod over
    x 97-108): past the blue rod's near edge its own class goes on, so its end is not free, and no other
    object follows on its axis. `_own_run` takes it to where its class stops (107.5); it stopped at the near
    edge before (95.5, 12 px short), with the frame's rod lengths (no aspect) and with aspect ratios (the free
    end then at the capsule's tip, 21.5)."""
    import cv2

    pal = default_palette()
    aspect = None
    if with_aspect:
        aspect = np.zeros(len(pal))
        aspect[pal.index("red")] = 80.0 / 7.0
    img = free_red_rods(500, 300, 60.0, 45)
    cv2.rectangle(img, (97, 200), (108, 295), (126, 97, 40), -1)  # the blue rod
    cv2.line(img, (24, 250), (104, 250), RED, 7, cv2.LINE_AA)
    t = ColorDetector(pal, aspect=aspect)(img)
    k = int(np.argmin(np.abs(t["y1"] - 250) + np.abs(t["y2"] - 250)))
    xs = sorted([float(t["x1"][k]), float(t["x2"][k])])
    assert abs(xs[0] - (21.5 if with_aspect else 20.5)) < 1.0
    assert abs(xs[1] - 107.5) < 1.0


def test_percentile_and_median_are_numpys():
    """The detector's `_percentile` and `_median` (the widths of a frame) give numpy's figures to the bit,
    for float64 and float32 values (the ridge depths; with numpy 2.4, whose float32 interpolation they
    follow), ties and single values included."""
    from detect.color import _median, _percentile

    rng = np.random.default_rng(3)
    float32_too = tuple(int(v) for v in np.__version__.split(".")[:2]) >= (2, 4)
    for trial in range(3000):
        n = int(rng.integers(1, 80))
        v = rng.random(n) * 12.0
        if trial % 3 == 0:
            v = np.round(v, 1)  # ties
        v = v.astype(np.float32 if trial % 2 and float32_too else np.float64)
        for q in (25, 40, 50, 75, 99):
            assert _percentile(v, q) == float(np.percentile(v, q))
        assert _median(v) == float(np.median(v))


def test_retip_places_a_lone_free_end_from_the_carried_length():
    """A thin rod (a = 13.3, w = 7.5 px) whose tips lie 80 px apart, along x: its free end's silhouette end at
    x = 0, its tip (w/2)(1 - sin) inside it; the other end hidden. `_tips` sees only the 50 px visible
    stretch and moves the free end too far in; with the hidden end carried to the true tip, `_retip` puts the
    free end on its tip. Ends free on both sides or on neither are left alone."""
    from detect.color import _retip, _tips

    a, w, lt = 13.3, 7.5, 80.0
    tip = 0.5 * w * (1 - lt / (a * w))
    q1 = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 20.0]])
    q2 = np.array([[50.0, 0.0], [lt + 2 * tip, 10.0], [50.0, 20.0]])
    flags = np.array([2, 6, 0])
    width, aspect = np.full(3, w), np.full(3, a)
    t1, t2, shift = _tips(q1, q2, width, aspect, flags)
    assert t1[0, 0] > tip + 1.0  # too far in
    np.testing.assert_allclose(t1[1], [tip, 10.0])
    np.testing.assert_allclose(t2[1], [lt + tip, 10.0])
    t2[0] = [tip + lt, 0.0]  # the hidden end carried to its tip
    r1, r2 = _retip(t1, t2, width, aspect, flags, shift)
    np.testing.assert_allclose(r1[0], [tip, 0.0], atol=1e-9)
    np.testing.assert_allclose(r2[0], t2[0])
    np.testing.assert_array_equal(r1[1:], t1[1:])
    np.testing.assert_array_equal(r2[1:], t2[1:])
