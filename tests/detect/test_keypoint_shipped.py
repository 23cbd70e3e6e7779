"""The shipped keypoint model on held-out rendered frames, and the inference API around it."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detect.keypoint import SHIPPED_MODEL  # noqa: E402
from detect.keypoint.data import render_frames, render_seed  # noqa: E402
from detect.keypoint.infer import COLUMNS, detect_frames_keypoint, detect_rods_keypoint, resolve_device  # noqa: E402
from detect.keypoint.io import load_model  # noqa: E402
from tests.detect.keypoint_helpers import detections_table, truth_table  # noqa: E402
from tracker.config import Color, Palette, mixture  # noqa: E402
from tracker.evaluate import detection_metrics  # noqa: E402

pytestmark = pytest.mark.keypoint

#: Held-out frames: the "test" seed stream of seed 2024 (the shipped model trained on the "train" stream).
TEST_SEED = 2024
N_FRAMES = 3


@pytest.fixture(scope="module")
def heldout():
    exp = mixture()
    frames = render_frames(exp, frames=N_FRAMES, seed=TEST_SEED, split="test")
    return exp, frames, detect_frames_keypoint([f.image for f in frames], palette=exp.palette, device="cpu")


def test_shipped_model_is_small_and_knows_black_rods():
    assert SHIPPED_MODEL.is_file()
    assert SHIPPED_MODEL.stat().st_size < 5e6
    m = load_model()
    assert m.classes == mixture().palette.names and m.classes[-1] == "black"
    assert m.net.groups[-1] == 1 and set(m.net.groups[:-1]) == {0}
    assert m.training["command"].startswith("rodtrack train-detector")


#: What the shipped model measured on these frames (docs/keypoint.md), less a margin: a worse model fails.
FLOOR_RECALL = 0.74
FLOOR_PRECISION = 0.76
CEIL_ERR_MEDIAN = 1.32  # px
FLOOR_BLACK_RECALL = 0.8
#: What the wider snapping and the centre-line refinement gained on these frames (docs/keypoint.md; measured
#: with the earlier threshold 0.3 and without the colour check), less a margin.
GAIN_RECALL = 0.015
GAIN_ERR_MEDIAN = 0.1  # px
#: What the colour check (class check, dropping rods the pixels call background or black, ends moved along
#: the rod to where its colour ends) gained on these frames (docs/keypoint.md), less a margin; and what the
#: threshold 0.25 trades (recall for precision).
COLOUR_GAIN_RECALL = 0.03
COLOUR_GAIN_PRECISION = 0.06
COLOUR_GAIN_P95 = 0.1  # px
LOW_THRESHOLD_GAIN_RECALL = 0.015
LOW_THRESHOLD_LOSS_PRECISION = 0.04


def _metrics(heldout):
    exp, frames, dets = heldout
    return detection_metrics(truth_table(frames), detections_table(dets), tracked=exp.palette.tracked)


def test_shipped_model_on_held_out_frames(heldout):
    m = load_model()
    used = set(m.training["render_seeds"])
    assert not used & {render_seed(TEST_SEED, k, "test") for k in range(N_FRAMES)}  # never seen in training
    metrics = _metrics(heldout)
    assert metrics.n_truth > 200
    assert metrics.recall >= FLOOR_RECALL, metrics
    assert metrics.precision >= FLOOR_PRECISION, metrics
    assert metrics.err_median <= CEIL_ERR_MEDIAN, metrics


@pytest.mark.xfail(strict=True, reason="the shipped model, trained 3.6 hours on a shared CPU, falls short of "
                                       "the issue's targets (docs/keypoint.md, Shortfalls)")
def test_issue_targets_on_held_out_frames(heldout):
    metrics = _metrics(heldout)
    assert metrics.recall >= 0.97, metrics
    assert metrics.err_median <= 1.0, metrics


def _detect(frames, exp, **kw):
    return detect_frames_keypoint([f.image for f in frames], palette=exp.palette, device="cpu", **kw)


def test_wider_snapping_and_the_image_refinement_pay(heldout):
    # the decoding (ends snapped within 12 px to end-heatmap peaks >= 0.2, the centre line refined on the
    # image) against the earlier one (6 px, 0.3, no refinement) and against no refinement alone, all at the
    # threshold 0.3 and without the colour check (where it was measured)
    exp, frames, _ = heldout
    base = {"threshold": 0.3, "color_check": False}
    dets = _detect(frames, exp, **base)
    old = _detect(frames, exp, snap_radius=6.0, end_threshold=0.3, refine=False, **base)
    unrefined = _detect(frames, exp, refine=False, **base)
    new, m_old, m_unref = (detection_metrics(truth_table(frames), detections_table(d), tracked=exp.palette.tracked)
                           for d in (dets, old, unrefined))
    assert new.recall >= m_old.recall + GAIN_RECALL, (new, m_old)
    assert new.err_median <= m_unref.err_median - GAIN_ERR_MEDIAN, (new, m_unref)
    # the refinement moves ends across the rods only: the rods' lengths are the network's
    for a, b in zip(dets, unrefined, strict=True):
        assert len(a) == len(b)
        la = np.hypot(a["x2"] - a["x1"], a["y2"] - a["y1"])
        lb = np.hypot(b["x2"] - b["x1"], b["y2"] - b["y1"])
        assert np.all(la >= lb - 1e-3) and np.median(la - lb) < 0.05


def test_the_colour_check_pays(heldout):
    # the defaults (colour check) against no colour check (the earlier defaults), and the threshold 0.25
    # with the check: more recall for less precision
    exp, frames, dets = heldout
    new = _metrics(heldout)
    unchecked, low = (detection_metrics(truth_table(frames), detections_table(_detect(frames, exp, **kw)),
                                        tracked=exp.palette.tracked)
                      for kw in ({"color_check": False}, {"threshold": 0.25}))
    assert new.recall >= unchecked.recall + COLOUR_GAIN_RECALL, (new, unchecked)
    assert new.precision >= unchecked.precision + COLOUR_GAIN_PRECISION, (new, unchecked)
    assert new.err_p95 <= unchecked.err_p95 - COLOUR_GAIN_P95, (new, unchecked)
    assert new.err_median <= unchecked.err_median + 0.02, (new, unchecked)
    assert low.recall >= new.recall + LOW_THRESHOLD_GAIN_RECALL, (low, new)
    assert low.precision >= new.precision - 2 * LOW_THRESHOLD_LOSS_PRECISION, (low, new)
    assert low.precision <= new.precision - LOW_THRESHOLD_LOSS_PRECISION, (low, new)
    # the check drops rods and changes classes but adds none: every rod it reports is one the network
    # decoded at the threshold (here: no more rods than without it)
    assert new.n_detections <= unchecked.n_detections


def test_black_rods_are_their_own_class(heldout):
    exp, frames, _ = heldout
    black = exp.palette.index("black")
    with_black = detect_frames_keypoint([frames[0].image], palette=exp.palette, include_untracked=True)[0]
    tracked_only = detect_rods_keypoint(frames[0].image, palette=exp.palette)
    assert black not in set(tracked_only["color"].tolist())
    n_black = int((with_black["color"] == black).sum())
    assert n_black > 100
    m = detection_metrics(truth_table(frames[:1]), detections_table([with_black]), tracked=[black])
    assert m.recall >= FLOOR_BLACK_RECALL, m
    # a black rod is not reported as a colour: the coloured detections match coloured truth as well as with
    # the black rods decoded too
    colour = detection_metrics(truth_table(frames[:1]), detections_table([tracked_only]), tracked=exp.palette.tracked)
    both = detection_metrics(truth_table(frames[:1]), detections_table([with_black]), tracked=exp.palette.tracked)
    assert colour.precision >= FLOOR_PRECISION, colour
    # decoding the black rods too adds no coloured detection (it may drop a few as duplicates of black ones)
    assert both.n_detections <= colour.n_detections


def test_output_table_is_that_of_the_colour_detector(heldout):
    exp, frames, dets = heldout
    t = dets[0]
    assert tuple(t.columns) == COLUMNS == ("color", "x1", "y1", "x2", "y2", "width", "score")
    assert t["color"].dtype == np.int16 and all(t[k].dtype == np.float32 for k in COLUMNS[1:])
    assert np.all((t["score"] >= 0.3) & (t["score"] <= 1))
    # widths of thin (red … yellow) and thick (orange … lilac) rods differ as in the experiment (0.75 vs 1.35 mm)
    thin = np.median(t["width"][t["color"] < 4])
    thick = np.median(t["width"][(t["color"] >= 4) & (t["color"] < 8)])
    assert 1.4 < thick / thin < 2.2


def test_batches_sizes_and_palette_order(heldout):
    exp, frames, dets = heldout
    img = frames[1].image
    single = detect_rods_keypoint(img, palette=exp.palette)
    for k in single.columns:
        assert np.allclose(single[k], dets[1][k], atol=1e-3), k
    # crops whose size and offset are no multiples of 32 (nor of the stride 4): the rods inside them are found
    # as well and as precisely as in the whole frames (a slip in the padding or the coordinates would show)
    x0, y0, w, h = 150, 101, 1079, 799
    parts, truths = [], []
    for f in frames:
        part = detect_rods_keypoint(np.ascontiguousarray(f.image[y0:y0 + h, x0:x0 + w]), palette=exp.palette)
        for k, d in (("x1", x0), ("x2", x0), ("y1", y0), ("y2", y0)):
            part[k] = part[k] + np.float32(d)
        parts.append(part)
        inside = np.all((np.minimum(f.p1, f.p2) > [x0 + 20, y0 + 20])
                        & (np.maximum(f.p1, f.p2) < [x0 + w - 20, y0 + h - 20]), axis=1)
        truths.append(inside)
    truth = truth_table(frames).select(np.concatenate(truths))
    m = detection_metrics(truth, detections_table(parts), tracked=exp.palette.tracked)
    full = detection_metrics(truth, detections_table(dets), tracked=exp.palette.tracked)
    assert m.n_truth > 100
    assert m.recall >= full.recall - 0.1, (m, full)
    assert m.err_median <= full.err_median + 0.5, (m, full)
    # colours are matched by name: a reversed palette gives reversed indices
    rev = Palette(tuple(reversed(exp.palette.colors)))
    t = detect_rods_keypoint(img, palette=rev)
    names = [rev.names[c] for c in t["color"]]
    assert names == [exp.palette.names[c] for c in single["color"]]


def test_bad_arguments(heldout):
    exp, frames, _ = heldout
    teal = Palette(exp.palette.colors + (Color("teal", (0, 128, 128)),))
    with pytest.raises(ValueError, match="'teal' is not a class of the keypoint model"):
        detect_rods_keypoint(frames[0].image, palette=teal)
    with pytest.raises(ValueError, match="must be uint8"):
        detect_rods_keypoint(frames[0].image.astype(np.float32), palette=exp.palette)
    with pytest.raises(ValueError, match="threshold"):
        detect_rods_keypoint(frames[0].image, palette=exp.palette, threshold=1.5)
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda")


def test_a_learned_palettes_reference_frame_maps_the_ends(heldout):
    """With a palette whose `geometry.bias_px` holds the reference rods' frame (linear, shift), a model trained
    on image-frame labels reports its ends in that frame (not the colour detector's end offset); a model tuned
    on hand rods as marked (`training["labels"] == "reference"`) is left alone."""
    import copy

    exp, frames, dets = heldout
    lin = [[1.002, -0.0003], [0.0003, 1.002]]
    extra = {"geometry": {"bias_px": {"linear": lin, "shift": [0.9, -0.4], "end": 5.0, "tips": False}}}
    pal = Palette(exp.palette.colors, extra=extra)
    image = frames[0].image
    mapped = detect_frames_keypoint([image], palette=pal, device="cpu")[0]
    for a, b in (("x1", "y1"), ("x2", "y2")):
        q = np.column_stack([dets[0][a], dets[0][b]]).astype(np.float64)
        np.testing.assert_allclose(np.column_stack([mapped[a], mapped[b]]), q @ np.array(lin).T + [0.9, -0.4],
                                   atol=1e-3)
    tuned = copy.copy(load_model())
    tuned.training = {**tuned.training, "real_frames": 10, "labels": "reference"}
    same = detect_frames_keypoint([image], palette=pal, model=tuned, device="cpu")[0]
    np.testing.assert_array_equal(same["x1"], dets[0]["x1"])
