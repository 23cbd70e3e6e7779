"""Keypoint detector: network, targets, decoding, training loop (loss goes down, checkpoints, resume)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detect.keypoint.data import (  # noqa: E402
    Augment,
    CropSampler,
    LabelledFrame,
    TrainingDataError,
    end_visibility,
    make_targets,
    random_crop,
)
from detect.keypoint.decode import decode_maps, remove_duplicates  # noqa: E402
from detect.keypoint.io import ModelFileError, load_model  # noqa: E402
from detect.keypoint.model import AXIS_SCALE, STRIDE, WIDTH_SCALE, RodNet, fuse_batchnorm  # noqa: E402
from detect.keypoint.train import checkpoint_path, keypoint_loss, train_model  # noqa: E402
from tests.detect.keypoint_helpers import drawn_frame  # noqa: E402

pytestmark = pytest.mark.keypoint

NAMES = ["red", "green", "blue", "yellow", "orange", "purple", "brown", "lilac", "black"]


def _ideal_outputs(t, n_classes):
    """Network outputs that reproduce the target maps exactly (logits of the heatmaps)."""
    eps = 1e-6
    c = np.clip(t["centre"], eps, 1 - eps)
    e = np.clip(t["end"], eps, 1 - eps)
    parts = [np.log(c / (1 - c)), np.log(e / (1 - e))]
    for g in range(t["reg"].shape[0]):
        parts += [t["reg"][g], t["end_off"][g]]  # offset, axis, width; end offset
    return torch.from_numpy(np.concatenate(parts)[None].astype(np.float32))


def _sym_err(a1, a2, b1, b2):
    return np.minimum(np.linalg.norm(a1 - b1, axis=1) + np.linalg.norm(a2 - b2, axis=1),
                      np.linalg.norm(a1 - b2, axis=1) + np.linalg.norm(a2 - b1, axis=1)) / 2


def test_network_shapes_and_fused_copy_match():
    torch.manual_seed(0)
    net = RodNet(9, widths=(8, 16, 16, 24), head=16)
    # non-trivial batch-norm statistics
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.rand(2, 3, 64, 96) * 255)
    net.eval()
    x = torch.rand(2, 3, 64, 96) * 255
    with torch.no_grad():
        y = net(x)
        yf = fuse_batchnorm(net)(x)
    assert y.shape == (2, 2 * 9 + 7, 16, 24)
    assert torch.allclose(y, yf, atol=1e-4, rtol=1e-4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fuse_batchnorm(net).modules())
    with pytest.raises(ValueError, match="n_classes"):
        RodNet(0)


GROUPS = [0] * 8 + [1]


def _grid_rods(seed, n=12):
    """Rods with centres on a jittered grid (no two share cells), random angles and lengths."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(3)), -1).reshape(-1, 2)[:n]
    c = 40 + grid * np.array([60.0, 80.0]) + rng.uniform(-8, 8, (n, 2))
    ang = rng.uniform(-np.pi, np.pi, n)
    half = rng.uniform(10, 26, n)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    return c, half


def test_targets_are_order_free_and_decode_back_to_the_rods():
    n = 12
    c, half = _grid_rods(3, n)
    p1, p2 = c - half, c + half
    cls = np.arange(n) % 9
    width = np.random.default_rng(1).uniform(5, 14, n)
    known = np.ones(9, bool)
    args = dict(visible=np.ones(n), width=width, end_visible=np.ones((n, 2)), known=known, size=(256, 256),
                groups=GROUPS)
    t = make_targets(p1, p2, cls, **args)
    t_swapped = make_targets(p2, p1, cls, **args)
    for k in t:  # swapping the ends changes no target: the loss is order-free
        assert np.array_equal(t[k], t_swapped[k]), k
    assert t["centre"].shape == (9, 64, 64) and t["reg"].shape == (2, 5, 64, 64)
    rods = decode_maps(_ideal_outputs(t, 9), 9, groups=GROUPS, threshold=0.5)[0]
    assert len(rods["cls"]) == n
    # match each truth rod to the decoded rod of its class nearest in centre
    for i in range(n):
        j = np.argmin(np.linalg.norm((rods["p1"] + rods["p2"]) / 2 - c[i], axis=1) + 1e3 * (rods["cls"] != cls[i]))
        err = _sym_err(p1[i:i + 1], p2[i:i + 1], rods["p1"][j:j + 1], rods["p2"][j:j + 1])[0]
        assert err < 1e-3, (i, err)
        assert rods["width"][j] == pytest.approx(width[i], abs=1e-3)
    # the axis regression is the doubled angle: theta and theta + pi give the same numbers
    cell = np.floor((c[0] + 0.5) / STRIDE).astype(int)
    ax = t["reg"][0, 2:4, cell[1], cell[0]] * AXIS_SCALE
    th = np.arctan2(half[0, 1], half[0, 0])
    assert np.allclose(ax, np.linalg.norm(half[0]) * np.array([np.cos(2 * th), np.sin(2 * th)]), atol=1e-3)
    assert t["reg"][0, 4, cell[1], cell[0]] * WIDTH_SCALE == pytest.approx(width[0], abs=1e-4)


def test_a_black_rod_through_a_coloured_rods_centre_leaves_it_intact():
    """Tracked colours and black rods regress in separate groups: sharing the centre cell costs nothing."""
    p1 = np.array([[100.0, 100.0], [130.0, 80.0]])
    p2 = np.array([[160.0, 140.0], [128.0, 160.0]])  # both centres at about (129, 120)
    cls = np.array([2, 8])
    t = make_targets(p1, p2, cls, np.ones(2), np.array([7.0, 12.0]), np.ones((2, 2)), np.ones(9, bool),
                     size=(256, 256), groups=GROUPS)
    rods = decode_maps(_ideal_outputs(t, 9), 9, groups=GROUPS, threshold=0.5)[0]
    for i in range(2):
        j = int(np.nonzero(rods["cls"] == cls[i])[0][0])
        assert _sym_err(p1[i:i + 1], p2[i:i + 1], rods["p1"][j:j + 1], rods["p2"][j:j + 1])[0] < 1e-3
    # decoding only the tracked classes drops the black rod
    only = decode_maps(_ideal_outputs(t, 9), 9, groups=GROUPS, threshold=0.5, classes=list(range(8)))[0]
    assert only["cls"].tolist() == [2]


def test_half_hidden_and_unlabelled_rods_are_masked():
    p1 = np.array([[40.0, 40.0], [100.0, 100.0]])
    p2 = np.array([[80.0, 60.0], [140.0, 90.0]])
    t = make_targets(p1, p2, np.array([0, 1]), np.array([1.0, 0.3]), np.array([8.0, 8.0]), np.ones((2, 2)),
                     np.array([True, True, False]), size=(160, 160))
    assert t["centre"][0].max() == 1.0
    assert t["centre"][1].max() == 0.0  # 30 % visible: no positive ...
    cy, cx = (np.array([95.0, 120.0]) + 0.5) // STRIDE
    assert t["centre_mask"][1, int(cy), int(cx)] == 0.0  # ... and no negative at its centre
    assert np.all(t["centre_mask"][2] == 0) and np.all(t["end_mask"][2] == 0)  # unlabelled class


def test_end_visibility_uses_depth():
    # rod 1 crosses over the first end of rod 0
    p1 = np.array([[0.0, 0.0], [-10.0, 0.0]])
    p2 = np.array([[50.0, 0.0], [10.0, 0.0]])
    p1[1], p2[1] = [0.0, -10.0], [0.0, 10.0]
    w = np.array([6.0, 6.0])
    near = end_visibility(p1, p2, w, np.array([1.0, 0.5]), np.array([1.0, 0.5]))
    far = end_visibility(p1, p2, w, np.array([0.5, 1.0]), np.array([0.5, 1.0]))
    assert near[0, 0] == 0 and near[0, 1] == 1  # rod 1 is nearer: covers rod 0's first end
    assert far[0, 0] == 1


def test_training_scene_is_the_scene_render_frames_renders():
    """`training_scene` gives the experiment, states, camera and looks of a training frame: rendered with its
    seed, they are the frame `render_frames` gives (benchmarks/detect_ceiling.py takes the scenes from it)."""
    from detect.keypoint.data import render_frames, render_seed, training_scene
    from simulate.render import render_view
    from tracker.config import mixture

    exp = mixture().with_counts(48)
    seed = render_seed(7, 0, "test")
    exp_n, states, camera, options = training_scene(exp, seed)
    image, truth = render_view(exp_n, states, camera, seed=seed, frame=0, options=options)
    frame = render_frames(exp, frames=1, seed=7, split="test")[0]
    assert np.array_equal(frame.image, image)
    assert len(truth) == exp_n.n_rods <= exp.n_rods


def test_remove_duplicates_keeps_the_better_of_two_near_copies():
    p1 = np.array([[0.0, 0.0], [50.5, 0.0], [0.0, 30.0]])
    p2 = np.array([[50.0, 0.0], [0.5, 0.0], [50.0, 30.0]])
    keep = remove_duplicates(p1, p2, np.array([0.6, 0.9, 0.5]), 3.0)
    assert sorted(keep.tolist()) == [1, 2]


def test_crop_geometry_follows_the_image():
    """A drawn rod's pixels sit on the transformed endpoints after scale, flips and transpose."""
    f = drawn_frame(5, n=1, size=(256, 256))
    aug = Augment(scale=(0.8, 1.25), flips=True, gain=0.0, brightness=(1, 1), contrast=(1, 1), blur_p=0, noise_p=0,
                  jpeg_p=0)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(12):
        img, t = random_crop(f, rng, size=128, aug=aug)
        if t["centre"].max() < 1:
            continue  # the rod fell outside this crop
        dark = np.abs(img.astype(float) - img[0, 0].astype(float)).sum(2) > 60
        ys, xs = np.nonzero(dark)
        k = np.unravel_index(np.argmax(t["centre"].max(0)), t["centre"].shape[1:])
        centre = (np.array([k[1], k[0]]) + 0.5 + t["reg"][0, 0:2, k[0], k[1]]) * STRIDE - 0.5
        assert np.hypot(xs.mean() - centre[0], ys.mean() - centre[1]) < 1.0
        checked += 1
    assert checked >= 3


def test_sampler_is_seeded_and_validates():
    frames = [drawn_frame(s) for s in range(2)]
    a = CropSampler(frames, size=64, batch=4, crops_per_frame=4, seed=1)
    b = CropSampler(frames, size=64, batch=4, crops_per_frame=4, seed=1)
    ia, ta = next(a.epoch(0))
    ib, tb = next(b.epoch(0))
    assert np.array_equal(ia, ib) and np.array_equal(ta["centre"], tb["centre"])
    assert not np.array_equal(ia, next(a.epoch(1))[0])
    with pytest.raises(TrainingDataError, match="crop"):
        CropSampler(frames, size=50)
    with pytest.raises(TrainingDataError, match="smaller than the crop"):
        CropSampler(frames, size=320)
    with pytest.raises(TrainingDataError, match="class indices"):
        LabelledFrame(frames[0].image, [[0, 0]], [[5, 5]], [12], [1], [5], [[1, 1]], np.ones(9, bool))


def test_tiny_model_trained_a_few_iterations_lowers_the_loss(tmp_path):
    frames = [drawn_frame(s) for s in range(4)]
    model, losses = train_model(frames, tmp_path / "tiny.pt", classes=NAMES, epochs=10, seed=0, batch=4, crop=96,
                                crops_per_frame=4, widths=(8, 16, 16, 24), lr=1e-2, loader_workers=0, threads=1,
                                quiet=True)
    assert len(losses) == 10 * 4
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-8:]) < 0.75 * np.mean(losses[:4])
    # the model file reads back to the same network
    again = load_model(tmp_path / "tiny.pt")
    assert again.classes == NAMES
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.no_grad():
        assert torch.equal(again.net(x), model.net(x))
    assert again.training["run"]["seed"] == 0


def test_resume_continues_exactly_and_refuses_another_run(tmp_path):
    frames = [drawn_frame(s) for s in range(2)]
    kw = dict(classes=NAMES, seed=3, batch=4, crop=64, crops_per_frame=4, widths=(8, 8, 8, 8), threads=1, quiet=True)
    full, lf = train_model(frames, tmp_path / "a.pt", epochs=2, loader_workers=1, **kw)
    train_model(frames, tmp_path / "b.pt", epochs=2, max_steps=2, loader_workers=0, **kw)  # stops after epoch 1
    assert checkpoint_path(tmp_path / "b.pt").is_file()
    resumed, lr = train_model(frames, tmp_path / "b.pt", epochs=2, resume=True, loader_workers=0, **kw)
    # batches do not depend on the loader processes, and a resume gives the uninterrupted run
    assert np.allclose(lf, lr, rtol=1e-5, atol=1e-6)
    for k, v in full.net.state_dict().items():
        assert torch.allclose(v.float(), resumed.net.state_dict()[k].float(), atol=1e-5), k
    with pytest.raises(ValueError, match="another run"):
        train_model(frames, tmp_path / "b.pt", epochs=3, resume=True, **dict(kw, seed=4))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_model(frames, tmp_path / "c.pt", epochs=1, resume=True, **kw)


def test_loss_is_finite_on_empty_crops():
    n = 9
    net = RodNet(n, widths=(8, 8, 8, 8), head=8)
    t = make_targets(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), np.zeros(0), np.zeros(0),
                     np.zeros((0, 2)), np.ones(n, bool), size=(64, 64))
    tt = {k: torch.from_numpy(v[None]) for k, v in t.items()}
    loss, parts = keypoint_loss(net(torch.rand(1, 3, 64, 64) * 255), tt, n, 1)
    assert torch.isfinite(loss) and parts["axis"] == 0.0


def test_model_file_errors(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelFileError, match="not a readable model file"):
        load_model(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": "something"}, other)
    with pytest.raises(ModelFileError, match="not a rodtrack keypoint model"):
        load_model(other)
