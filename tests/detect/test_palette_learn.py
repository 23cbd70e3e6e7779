"""Learning a palette's colour models from frames with known rods (detect.palette_learn)."""

import numpy as np
import pytest
from detect_data import render_mixture, stack

from detect._colormodel import ColorModel, Gaussians
from detect.color import ColorDetector
from detect.palette_learn import (
    MAHALANOBIS,
    SIMILARITY_RODS,
    STOPPED_ENDS,
    fit_gmm,
    fit_offset,
    learn_palette,
    pick_distance,
)
from detect.stage import aspect_ratios
from tracker.config import ConfigError, Palette, load_palette, mixture
from tracker.evaluate import detection_metrics
from tracker.store import Table


@pytest.fixture(scope="module")
def learned():
    exp = mixture()
    frames = render_mixture((200, 201, 202))
    # the rendered rods' ends are the capsules' tips: learned for detection with `aspect`, as it is used below
    return learn_palette([im for im, _ in frames], [t for _, t in frames], palette=exp.palette,
                         aspect=aspect_ratios(exp))


@pytest.fixture(scope="module")
def six_frames():
    """Six held-out frames (seeds 100-105): a colour has 10-12 rods a frame, so two frames read each
    palette's recall to about ±0.04 (the learned palette was 0.06 below the hand one on 100-101, level
    with or above it on 102-105)."""
    return render_mixture(tuple(range(100, 106)))


def test_learned_palette_detects_as_well_as_the_hand_palette(learned, six_frames):
    exp = mixture()
    truth = stack([t for _, t in six_frames])
    res = {}
    for name, pal in (("hand", exp.palette), ("learned", learned)):
        det = ColorDetector(pal, aspect=aspect_ratios(exp))
        res[name] = detection_metrics(truth, stack([det(im) for im, _ in six_frames]),
                                      tracked=exp.palette.tracked)
    # measured: hand 0.870 / 0.840 / 0.99 px, learned 0.842 / 0.825 / 0.88 px (recall / precision / median;
    # 0.851 / 0.822 / 1.03 and 0.836 / 0.820 / 0.89 px before the far pieces, end-on rods and the length
    # limit from the profile widths of 2026-12-18, which the hand palette gains more from;
    # 0.840 / 0.823 / 0.90 px before the ends stopped at an object had their own offset, end_stopped);
    # learned without `aspect` its end offset, -0.81 px, was the tips' correction, applied a second time:
    # 0.827 / 0.817 / 1.22 px (docs/detection.md)
    assert res["learned"].recall >= res["hand"].recall - 0.03
    assert res["learned"].precision >= res["hand"].precision - 0.03
    assert res["learned"].err_median <= res["hand"].err_median
    assert res["learned"].recall >= 0.81


def test_the_end_offset_applies_to_the_ends_it_was_learned_on(learned, mixture_frames):
    """`bias_px.end` moves both ends along the rod only when the detector reports ends of the kind it was
    learned on (tips with `aspect`, silhouette ends without); `end_stopped`, where learned, moves the ends
    stopped at an object instead, with either kind."""
    exp = mixture()
    bias = learned.extra["geometry"]["bias_px"]
    # learned with `aspect`: the tips found are where the rendered tips are, to a fraction of a pixel; the
    # ends stopped at an object run 0.87 px long (0.76 on the six held-out frames)
    assert bias["tips"] is True and abs(bias["end"]) < 0.4 and -1.4 < bias["end_stopped"] < -0.3

    def with_bias(end, tips, stopped=None):
        b = {k: v for k, v in bias.items() if k != "end_stopped"}   # a palette learned before end_stopped
        b.update(end=end, tips=tips, **({} if stopped is None else {"end_stopped": stopped}))
        extra = dict(learned.extra)
        extra["geometry"] = {**extra["geometry"], "bias_px": b}
        return Palette(learned.colors, extra=extra)

    image = mixture_frames[0][0]
    aspect = aspect_ratios(exp)
    base = ColorDetector(with_bias(0.0, True), aspect=aspect)(image)
    # an offset learned on silhouette ends (about -0.8 px there) is not applied to tips, nor the reverse
    same = ColorDetector(with_bias(-0.8, False), aspect=aspect)(image)
    for col in base.columns:
        np.testing.assert_array_equal(same[col], base[col])
    plain = ColorDetector(with_bias(0.0, False))(image)
    np.testing.assert_array_equal(ColorDetector(with_bias(0.5, True))(image)["x1"], plain["x1"])
    # of the right kind it lengthens each rod by twice the offset
    longer = ColorDetector(with_bias(0.5, True), aspect=aspect)(image)
    ln = lambda t: np.hypot(t["x2"] - t["x1"], t["y2"] - t["y1"])  # noqa: E731
    np.testing.assert_allclose(ln(longer), ln(base) + 1.0, atol=1e-3)
    # the ends stopped at an object by their own offset, whatever the kind of the others: each end moves out
    # along the rod by its kind's offset (0.3 px free or carried, 0.5 px stopped; none for the other kind)
    for tips in (True, False):
        moved, stopped = ColorDetector(with_bias(0.3, tips, stopped=0.5), aspect=aspect)._detect(image)
        assert len(moved) == len(base)
        b1, b2, m1, m2 = (np.column_stack([t[a], t[b]]).astype(np.float64)
                          for t in (base, moved) for a, b in (("x1", "y1"), ("x2", "y2")))
        du = (b2 - b1) / np.linalg.norm(b2 - b1, axis=1, keepdims=True)
        free = 0.3 if tips else 0.0
        want1 = np.where(stopped[:, 0], 0.5, free)
        want2 = np.where(stopped[:, 1], 0.5, free)
        np.testing.assert_allclose(np.sum((b1 - m1) * du, axis=1), want1, atol=2e-3)
        np.testing.assert_allclose(np.sum((m2 - b2) * du, axis=1), want2, atol=2e-3)
    assert 10 < stopped.any(axis=1).sum() < len(base) - 10
    assert np.any(stopped[:, 0] != stopped[:, 1])
    with pytest.raises(ConfigError, match="tips"):
        ColorDetector(with_bias(0.0, "yes"))
    with pytest.raises(ConfigError, match="end_stopped"):
        ColorDetector(with_bias(0.0, True, stopped="far"))
    # the reference rods' frame: a similarity, then the end offset
    extra = dict(learned.extra)
    lin = [[1.01, -0.002], [0.002, 1.01]]
    extra["geometry"] = {**extra["geometry"], "bias_px": {"shift": [0.5, -0.25], "linear": lin, "end": 0.7}}
    mapped = ColorDetector(Palette(learned.colors, extra=extra))(image)
    extra["geometry"] = {k: v for k, v in extra["geometry"].items() if k != "bias_px"}
    bare = ColorDetector(Palette(learned.colors, extra=extra))(image)
    q1, q2 = (np.column_stack([bare[a], bare[b]]).astype(np.float64) @ np.array(lin).T + [0.5, -0.25]
              for a, b in (("x1", "y1"), ("x2", "y2")))
    du = (q2 - q1) / np.linalg.norm(q2 - q1, axis=1, keepdims=True)
    want = np.hstack([q1 - 0.7 * du, q2 + 0.7 * du])
    got = np.column_stack([mapped[c] for c in ("x1", "y1", "x2", "y2")]).astype(np.float64)
    # every rod of the bare detector, mapped and lengthened (the longer rods may pass the length limit: more)
    assert len(got) >= len(want) > 50
    assert np.max(np.min(np.abs(got[None] - want[:, None]).max(axis=2), axis=1)) < 1e-3
    for bad in ([[3.0, 0.0], [0.0, 1.0]], [[0.0, -1.0], [1.0, 0.0]], "yes"):
        extra["geometry"]["bias_px"] = {"linear": bad}
        with pytest.raises(ConfigError, match="linear"):
            ColorDetector(Palette(learned.colors, extra=extra))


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
    # of the tracked rods (it counted the black ones too: 0.21)
    assert 0.75 < learned.extra["learned"]["recall_on_learning_frames"] < 0.95
    # the JSON round trip keeps the classifier
    learned.save(tmp_path / "p.json")
    back = load_palette(tmp_path / "p.json")
    lut = ColorModel.from_palette(learned).lut(bits=4)
    np.testing.assert_array_equal(ColorModel.from_palette(back).lut(bits=4), lut)


def _offset_pairs(n, *, scale, angle, shift, end, rng, noise=0.3, parallel=False):
    """n reference rods (ends t1, t2) and their detections: the reference frame is the detections' mapped by
    the similarity, the reference ends `end` px beyond the mapped detected ones, plus noise."""
    centre = np.array([639.5, 479.5])
    c = rng.uniform([50, 50], [1230, 910], (n, 2))
    th = np.zeros(n) if parallel else rng.uniform(0, np.pi, n)
    u = np.column_stack([np.cos(th), np.sin(th)])
    half = rng.uniform(20, 50, n)[:, None]
    b1, b2 = c - half * u, c + half * u
    lin = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    m1 = (b1 - centre) @ lin.T + centre + shift
    m2 = (b2 - centre) @ lin.T + centre + shift
    du = (m2 - m1) / np.linalg.norm(m2 - m1, axis=1, keepdims=True)
    t1 = m1 - end * du + rng.normal(0, noise, (n, 2))
    t2 = m2 + end * du + rng.normal(0, noise, (n, 2))
    return np.stack([t1, t2, b1, b2], axis=1), np.arange(n) % 3, centre


def test_fit_offset_recovers_a_similarity_and_the_end_offset():
    rng = np.random.default_rng(3)
    pairs, frames, centre = _offset_pairs(600, scale=1.002, angle=3e-4, shift=[0.9, 0.6], end=0.3, rng=rng)
    got = fit_offset(pairs, frames, centre=centre)
    lin = np.array(got["linear"])
    assert abs(np.hypot(*lin[:, 0]) - 1.002) < 2e-4 and abs(np.arctan2(lin[1, 0], lin[0, 0]) - 3e-4) < 2e-4
    np.testing.assert_allclose(lin @ centre + got["shift"], centre + [0.9, 0.6], atol=0.05)
    assert abs(got["end"] - 0.3) < 0.05 and "end_stopped" not in got
    # a quarter of the ends (about 300) stopped at an object, marked 1 px beyond the others: their own
    # offset, and the others' offset as before
    stopped = rng.random((len(pairs), 2)) < 0.25
    moved = pairs.copy()
    du = (moved[:, 1] - moved[:, 0]) / np.linalg.norm(moved[:, 1] - moved[:, 0], axis=1, keepdims=True)
    moved[:, 0] -= np.where(stopped[:, :1], 1.0, 0.0) * du
    moved[:, 1] += np.where(stopped[:, 1:], 1.0, 0.0) * du
    got = fit_offset(moved, frames, centre=centre, stopped=stopped)
    assert abs(got["end"] - 0.3) < 0.05 and abs(got["end_stopped"] - 1.3) < 0.08
    # too few stopped ends to measure: none
    few_stopped = np.zeros_like(stopped)
    few_stopped[:STOPPED_ENDS - 1, 0] = True
    assert "end_stopped" not in fit_offset(pairs, frames, centre=centre, stopped=few_stopped)
    # too few stopped ends, or every end stopped: one offset of every end, as without the kinds
    assert fit_offset(moved, frames, centre=centre, stopped=few_stopped)["end"] == fit_offset(moved, frames,
                                                                                              centre=centre)["end"]
    got = fit_offset(pairs, frames, centre=centre, stopped=np.ones_like(stopped))
    assert "end_stopped" not in got and got["end"] == fit_offset(pairs, frames, centre=centre)["end"]
    # one frame marked to another convention (its ends 1.5 px longer) moves the median of the frames' medians
    # little (the pooled median by 0.3 px)
    f0 = frames == 0
    du = (pairs[f0, 1] - pairs[f0, 0]) / np.linalg.norm(pairs[f0, 1] - pairs[f0, 0], axis=1, keepdims=True)
    pairs[f0, 0] -= 1.5 * du
    pairs[f0, 1] += 1.5 * du
    assert abs(fit_offset(pairs, frames, centre=centre)["end"] - 0.3) < 0.06
    # rods in a small patch near a corner: a shift alone
    patch = pairs.copy()
    patch[:, :, :] = (patch - [50, 50]) * 0.08 + [1100, 800]
    got = fit_offset(patch, frames, centre=centre)
    assert got is None or got["linear"] == [[1.0, 0.0], [0.0, 1.0]]
    # few rods: a shift only; parallel rods: undetermined
    few, fr, _ = _offset_pairs(SIMILARITY_RODS - 1, scale=1.0, angle=0.0, shift=[0.5, -0.2], end=0.0, rng=rng)
    got = fit_offset(few, fr, centre=centre)
    assert got["linear"] == [[1.0, 0.0], [0.0, 1.0]] and np.allclose(got["shift"], [0.5, -0.2], atol=0.1)
    par, fr, _ = _offset_pairs(300, scale=1.0, angle=0.0, shift=[0.5, -0.2], end=0.0, rng=rng, parallel=True)
    assert fit_offset(par, fr, centre=centre) is None
    assert fit_offset(few[:19], fr[:19], centre=centre) is None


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
