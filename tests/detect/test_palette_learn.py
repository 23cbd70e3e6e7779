"""Learning a palette's colour models from frames with known rods (detect.palette_learn)."""

import numpy as np
import pytest
from detect_data import render_mixture, stack

from detect._colormodel import ColorModel, Gaussians
from detect.color import ColorDetector
from detect.palette_learn import MAHALANOBIS, fit_gmm, learn_palette, pick_distance
from detect.stage import aspect_ratios
from tracker.config import Palette, load_palette, mixture
from tracker.evaluate import detection_metrics
from tracker.store import Table


@pytest.fixture(scope="module")
def learned():
    exp = mixture()
    frames = render_mixture((200, 201, 202))
    return learn_palette([im for im, _ in frames], [t for _, t in frames], palette=exp.palette)


def test_learned_palette_detects_about_as_well_as_the_hand_palette(learned, mixture_frames):
    exp = mixture()
    truth = stack([t for _, t in mixture_frames])
    res = {}
    for name, pal in (("hand", exp.palette), ("learned", learned)):
        det = ColorDetector(pal, aspect=aspect_ratios(exp))
        res[name] = detection_metrics(truth, stack([det(im) for im, _ in mixture_frames]),
                                      tracked=exp.palette.tracked)
    # measured: hand 0.84 / 0.82 / 1.34 px, learned 0.77 / 0.76 / 1.21 px (recall / precision / median): the
    # learned palette falls 6-7 points short of the hand one here (docs/detection.md)
    assert res["learned"].recall >= res["hand"].recall - 0.10
    assert res["learned"].precision >= res["hand"].precision - 0.10
    assert res["learned"].err_median <= res["hand"].err_median + 0.3
    assert res["learned"].recall >= 0.72


def test_learned_fields(learned, tmp_path):
    exp = mixture()
    assert learned.names == exp.palette.names
    for c in learned.colors:
        if c.tracked:
            assert "lab_gmm" in c.extra and c.extra["samples"] > 1000
            # thin rods 7-8 px wide in these frames, thick ones 13-15 px
            lo, hi = (6.5, 9.5) if c.rodtype == 1 else (12.0, 16.0)
            assert lo < c.extra["width_px"] < hi, c.name
    bg = learned.extra["background"]
    assert bg["max_mahalanobis"] in MAHALANOBIS
    # the wall of the rendered frames is near the measured real one, (145, 150, 152)
    assert np.all(np.abs(np.array(bg["wall_rgb"]) - [145, 150, 152]) < 20)
    # 10 mm rods at 9.4 px/mm: no rod is much longer than 100 px
    assert 85 < learned.extra["geometry"]["max_length_px"] < 120
    assert learned.extra["learned"]["frames"] == 3
    # the JSON round trip keeps the classifier
    learned.save(tmp_path / "p.json")
    back = load_palette(tmp_path / "p.json")
    lut = ColorModel.from_palette(learned).lut(bits=4)
    np.testing.assert_array_equal(ColorModel.from_palette(back).lut(bits=4), lut)


def test_pick_distance_takes_the_widest_within_one_standard_error():
    # 600 rods at F1 0.74: one standard error is 0.018 (the real frames' F1s 0.734-0.739 are all within it)
    assert pick_distance(MAHALANOBIS, [0.7336, 0.7368, 0.739, 0.7372], 600) == 11.0
    # 267 rods at F1 0.806: standard error 0.024; 0.786 is within it, 0.70 is not
    assert pick_distance(MAHALANOBIS, [0.806, 0.755, 0.736, 0.786], 267) == 11.0
    assert pick_distance(MAHALANOBIS, [0.806, 0.755, 0.736, 0.70], 267) == 4.5
    assert pick_distance(MAHALANOBIS, [0.60, 0.80, 0.70, 0.70], 10000) == 6.0


def test_fit_gmm_recovers_two_gaussians():
    rng = np.random.default_rng(0)
    a = rng.normal([50, 10, -5], [3, 2, 2], (3000, 3))
    b = rng.normal([20, -30, 40], [2, 4, 3], (1000, 3))
    g = fit_gmm(np.vstack([a, b]), 2, seed=1, reg=0.01)
    order = np.argsort(-g.weights)
    np.testing.assert_allclose(g.means[order], [[50, 10, -5], [20, -30, 40]], atol=0.4)
    np.testing.assert_allclose(g.weights[order], [0.75, 0.25], atol=0.02)
    np.testing.assert_allclose(np.sqrt(np.diag(g.covs[order[0]])), [3, 2, 2], rtol=0.08)
    with pytest.raises(ValueError, match="at least 10"):
        fit_gmm(np.zeros((5, 3)), 1)


def test_gaussians_validate():
    with pytest.raises(ValueError, match="positive definite"):
        Gaussians(np.zeros((1, 3)), np.zeros((1, 3, 3)), np.ones(1))


def test_learn_palette_bad_input():
    exp = mixture()
    img = np.full((60, 80, 3), 150, np.uint8)
    rods = Table({"color": np.array([0], np.int16), "x1": [10.0], "y1": [10.0], "x2": [50.0], "y2": [20.0]})
    with pytest.raises(ValueError, match="at least one frame"):
        learn_palette([], [], palette=exp.palette)
    with pytest.raises(ValueError, match="2 frames but 1"):
        learn_palette([img, img], [rods], palette=exp.palette)
    bad = Table({"color": np.array([42], np.int16), "x1": [10.0], "y1": [10.0], "x2": [50.0], "y2": [20.0]})
    with pytest.raises(ValueError, match="outside the palette"):
        learn_palette([img], [bad], palette=exp.palette)
    with pytest.raises(ValueError, match="clean pixels"):
        learn_palette([img], [rods], palette=exp.palette)
    with pytest.raises(ValueError, match="uint8"):
        learn_palette([img.astype(float)], [rods], palette=exp.palette)
    assert isinstance(exp.palette, Palette)
