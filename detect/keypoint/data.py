"""Training data for the keypoint detector: labelled frames, augmented crops and their target maps.

A labelled frame (`LabelledFrame`) is an image with the rods in it: endpoints, colour class, visible fraction,
apparent width and which ends are visible. They come from

- the renderer (`render_frames`): random rods of the experiment in the default rig's views with varied look
  (rod density, optics blur, noise, JPEG quality, motion), truth from the projection, end visibility from
  a depth test against the nearer rods;
- hand-corrected real frames (`labels_from_experiment`, `labels_from_rods_csv`, `labels_from_columns`)
  plus the frame images (`read_frame_folder`), for fine-tuning.

`CropSampler` turns labelled frames into batches: a random crop with a random scale, flip and transpose
(one affine warp), colour jitter, blur, noise and JPEG re-compression, and the target maps of
`detect.keypoint.model` (`make_targets`). Everything is seeded.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from detect.frames import FrameError, numbered_images, read_image
from detect.rods_csv import read_rods_csv
from tracker.config import Experiment, Palette

__all__ = [
    "CropSampler",
    "LabelledFrame",
    "TrainingDataError",
    "end_visibility",
    "labels_from_columns",
    "labels_from_experiment",
    "labels_from_rods_csv",
    "make_targets",
    "read_frame_folder",
    "render_frames",
    "render_seed",
    "training_scene",
]

STRIDE = 4  # = model.STRIDE (kept here so that data preparation needs no torch)
AXIS_SCALE = 32.0  # = model.AXIS_SCALE
WIDTH_SCALE = 8.0  # = model.WIDTH_SCALE
#: Rods at least this visible are positives; less visible ones down to `IGNORE_VISIBLE` are neither.
MIN_VISIBLE = 0.5
IGNORE_VISIBLE = 0.2
#: σ of the heatmap Gaussians, cells.
SIGMA_CENTRE = 1.0
SIGMA_END = 0.8


class TrainingDataError(ValueError):
    """Bad training data (missing frames, labels that are not hand corrected, unknown colours …)."""


@dataclass
class LabelledFrame:
    """One image with its rods.

    Parameters
    ----------
    image : (H, W, 3) uint8 ndarray
        BGR.
    p1, p2 : (N, 2) float ndarray
        Endpoints, px (order arbitrary).
    cls : (N,) int ndarray
        Class (index into the model's classes).
    visible : (N,) float ndarray
        Unoccluded fraction of each rod (1 for hand labels).
    width : (N,) float ndarray
        Apparent width, px; NaN where unknown (no width loss there).
    end_visible : (N, 2) float ndarray
        1 where the end is visible, 0 where a nearer rod covers it, NaN where unknown.
    known : (C,) bool ndarray
        Classes labelled in this frame; the heatmaps of the others get no loss (the colour detector, for
        example, leaves the untracked black rods out of a hand-corrected file).
    source : str
        Where it came from (for messages).
    """

    image: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    cls: np.ndarray
    visible: np.ndarray
    width: np.ndarray
    end_visible: np.ndarray
    known: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        img = self.image
        if not (isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8):
            raise TrainingDataError(f"{self.source}: image must be (H, W, 3) uint8, got "
                                    f"{getattr(img, 'shape', None)} {getattr(img, 'dtype', None)}")
        n = len(self.cls)
        self.p1 = np.asarray(self.p1, dtype=np.float64).reshape(n, 2)
        self.p2 = np.asarray(self.p2, dtype=np.float64).reshape(n, 2)
        self.cls = np.asarray(self.cls, dtype=np.int64)
        self.visible = np.asarray(self.visible, dtype=np.float64).reshape(n)
        self.width = np.asarray(self.width, dtype=np.float64).reshape(n)
        self.end_visible = np.asarray(self.end_visible, dtype=np.float64).reshape(n, 2)
        self.known = np.asarray(self.known, dtype=bool)
        if not (np.all(np.isfinite(self.p1)) and np.all(np.isfinite(self.p2))):
            raise TrainingDataError(f"{self.source}: rod endpoints must be finite")
        if n and (self.cls.min() < 0 or self.cls.max() >= len(self.known)):
            raise TrainingDataError(f"{self.source}: class indices must lie in 0..{len(self.known) - 1}")


# --------------------------------------------------------------------------------------------------------
# rendered frames
# --------------------------------------------------------------------------------------------------------
def render_seed(seed: int, index: int, split: str = "train") -> int:
    """The renderer seed of training frame `index` (``split="train"``) or held-out frame (``"test"``).

    The two splits draw from disjoint streams (`numpy.random.SeedSequence` with a split key), so held-out
    frames never repeat a training frame.
    """
    key = {"train": 0, "test": 1}[split]
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, key, int(index)]).generate_state(1)[0] >> 1)


def _segment_point_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points p (P, 2) to segments a→b (S, 2) and the segment parameter, both (P, S)."""
    d = b - a
    dd = np.maximum(np.sum(d * d, axis=1), 1e-12)
    t = np.clip(np.einsum("psk,sk->ps", p[:, None, :] - a[None], d) / dd, 0.0, 1.0)
    q = a[None] + t[..., None] * d[None]
    return np.linalg.norm(p[:, None, :] - q, axis=2), t


def end_visibility(p1: np.ndarray, p2: np.ndarray, width: np.ndarray, z1: np.ndarray | None = None,
                   z2: np.ndarray | None = None) -> np.ndarray:
    """Whether each rod end is visible: not inside the image of a nearer rod.

    Parameters
    ----------
    p1, p2 : (N, 2) float ndarray
        Endpoints, px.
    width : (N,) float ndarray
        Apparent widths, px.
    z1, z2 : (N,) float ndarray, optional
        Depths of the ends (camera z, m). Without depths every covering rod counts as nearer.

    Returns
    -------
    (N, 2) float ndarray
        1 visible, 0 covered.
    """
    n = len(p1)
    out = np.ones((n, 2))
    if n < 2:
        return out
    ends = np.concatenate([p1, p2])
    dist, t = _segment_point_distance(ends, p1, p2)
    covered = dist < width[None, :] / 2 + 0.5
    idx = np.arange(2 * n) % n
    covered[np.arange(2 * n), idx] = False
    if z1 is not None and z2 is not None:
        z_end = np.concatenate([z1, z2])
        z_other = z1[None, :] + t * (z2 - z1)[None, :]
        covered &= z_other < z_end[:, None]
    vis = ~np.any(covered, axis=1)
    out[:, 0] = vis[:n]
    out[:, 1] = vis[n:]
    return out


def _varied_options(rng: np.random.Generator):
    """Render options around the realistic defaults (only fields the renderer has)."""
    from simulate.render import RenderOptions

    base = RenderOptions()
    have = {f.name for f in dataclasses.fields(RenderOptions)}
    change: dict[str, Any] = {}
    if "blur" in have:
        change["blur"] = float(base.blur * rng.uniform(0.8, 1.8))
    if "noise" in have:
        change["noise"] = float(base.noise * rng.uniform(0.5, 2.0))
    if "jpeg_quality" in have and base.jpeg_quality is not None:
        change["jpeg_quality"] = int(rng.integers(80, 96))
    if "aperture" in have:
        change["aperture"] = float(base.aperture * rng.uniform(0.5, 1.5))
    if "lighting" in have:
        change["lighting"] = float(base.lighting * rng.uniform(0.5, 3.0))
    return dataclasses.replace(base, **change)


def training_scene(experiment: Experiment, seed: int) -> tuple[Experiment, Any, Any, Any]:
    """The scene of the training frame with renderer seed `seed` (`render_seed`): the experiment with its
    share of the rods (all in 40 % of the frames, else 25–100 %), the rod states, the camera (either of the
    default rig) and the render options; `render_frames` renders it with ``render_view(..., seed=seed,
    frame=0)``.

    Returns
    -------
    (Experiment, tracker.store.Table of the rod states, reconstruct.camera.Camera, simulate.render.RenderOptions)
    """
    from simulate.render import random_states
    from simulate.rig import default_rig

    rng = np.random.default_rng(seed)
    frac = 1.0 if rng.random() < 0.4 else rng.uniform(0.25, 1.0)
    exp_n = experiment.with_counts(max(1, int(round(frac * experiment.n_rods))))
    rig = default_rig(exp_n)
    camera = rig[rig.names[int(rng.integers(0, len(rig.names)))]]
    speed = float(rng.uniform(0.0, 0.15))
    spin = float(rng.uniform(0.0, 60.0))
    states = random_states(exp_n, frames=1, seed=int(rng.integers(0, 2**31)), speed=speed, spin=spin)
    return exp_n, states, camera, _varied_options(rng)


def _render_one(task: tuple[str, int, int]) -> dict[str, Any]:
    """Render training frame `index` (worker entry point; arguments JSON + ints so that it pickles cheaply)."""
    from simulate.render import render_view

    exp_json, seed, index = task
    exp_n, states, camera, options = training_scene(Experiment.from_json(exp_json), seed)
    image, truth = render_view(exp_n, states, camera, seed=seed, frame=0, options=options)
    order = np.argsort(states["particle"])
    torder = np.argsort(truth["particle"])
    center = states["center"][order]
    axis = states["axis"][order]
    types = states["rodtype"][order]
    length = np.array([exp_n.rod_types[t - 1].length for t in types])
    diam = np.array([exp_n.rod_types[t - 1].diameter for t in types])
    z = camera.to_camera(center)[:, 2]
    width = diam * camera.K[0, 0] / z
    tip1 = camera.to_camera(center - axis * (length / 2)[:, None])[:, 2]
    tip2 = camera.to_camera(center + axis * (length / 2)[:, None])[:, 2]
    p1 = np.column_stack([truth["x1"], truth["y1"]])[torder]
    p2 = np.column_stack([truth["x2"], truth["y2"]])[torder]
    return {
        "image": image, "p1": p1, "p2": p2, "cls": truth["color"][torder].astype(np.int64),
        "visible": truth["visible"][torder].astype(np.float64), "width": width,
        "end_visible": end_visibility(p1, p2, width, tip1, tip2), "seed": seed, "camera": camera.name,
        "rods": len(order),
    }


def render_frames(experiment: Experiment, *, frames: int, seed: int = 0, split: str = "train", first: int = 0,
                  workers: int = 1, cache: str | os.PathLike | None = None,
                  quiet: bool = True) -> list[LabelledFrame]:
    """Render labelled frames of random rods of `experiment` (default rig, both cameras, varied looks).

    Parameters
    ----------
    experiment : Experiment
        Rod types, palette (its colours are the classes, in order), composition and box.
    frames : int
        Number of frames.
    seed : int
        Seed; frame k uses the renderer seed ``render_seed(seed, first + k, split)``.
    split : {"train", "test"}
        Training and held-out frames come from disjoint seed streams.
    first : int
        Index of the first frame.
    workers : int
        Processes that render in parallel.
    cache : path-like, optional
        Folder that keeps rendered frames (``<split>_<seed>_<k>.png`` + ``.npz``) to reuse on the next run
        (resume, a second training with other epochs); written atomically.
    quiet : bool
        No progress bar.

    Returns
    -------
    list of LabelledFrame
    """
    from tracker.progress import progress

    if not (isinstance(frames, int) and frames >= 0):
        raise TrainingDataError(f"frames: must be an integer >= 0, got {frames!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise TrainingDataError(f"workers: must be an integer >= 1, got {workers!r}")
    if split not in ("train", "test"):
        raise TrainingDataError(f"split: must be 'train' or 'test', got {split!r}")
    exp_json = experiment.to_json()
    from simulate.render import RENDERER_VERSION

    tag = _digest(f"{exp_json} renderer {RENDERER_VERSION}")
    folder = Path(cache) if cache is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    tasks = [(exp_json, render_seed(seed, first + k, split), first + k) for k in range(frames)]
    results: dict[int, dict[str, Any]] = {}
    todo = []
    for exp_s, rseed, index in tasks:
        got = _cache_read(folder, tag, split, seed, index) if folder is not None else None
        if got is not None:
            results[index] = got
        else:
            todo.append((exp_s, rseed, index))
    if todo:
        def store(index: int, res: dict[str, Any]) -> None:
            results[index] = res
            if folder is not None:
                _cache_write(folder, tag, split, seed, index, res)

        if workers > 1 and len(todo) > 1:
            with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
                futs = {pool.submit(_render_one, (e, s, i)): i for e, s, i in todo}
                for fut in progress(concurrent.futures.as_completed(futs), total=len(futs), desc="render",
                                    unit="frame", quiet=quiet):
                    store(futs[fut], fut.result())
        else:
            for e, s, i in progress(todo, desc="render", unit="frame", quiet=quiet):
                store(i, _render_one((e, s, i)))
    known = np.ones(len(experiment.palette), dtype=bool)
    out = []
    for _, rseed, index in tasks:
        r = results[index]
        out.append(LabelledFrame(r["image"], r["p1"], r["p2"], r["cls"], r["visible"], r["width"],
                                 r["end_visible"], known, source=f"rendered {split} frame {index} (seed {rseed})"))
    return out


def _digest(text: str) -> str:
    import hashlib

    return hashlib.sha1(text.encode()).hexdigest()[:10]


_CACHE_KEYS = ("p1", "p2", "cls", "visible", "width", "end_visible")


def _cache_paths(folder: Path, tag: str, split: str, seed: int, index: int) -> tuple[Path, Path]:
    stem = f"{split}_{tag}_{int(seed)}_{int(index):06d}"
    return folder / f"{stem}.png", folder / f"{stem}.npz"


def _cache_read(folder: Path, tag: str, split: str, seed: int, index: int) -> dict[str, Any] | None:
    png, npz = _cache_paths(folder, tag, split, seed, index)
    if not (png.is_file() and npz.is_file()):
        return None
    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    try:
        with np.load(npz) as z:
            res = {k: z[k] for k in _CACHE_KEYS}
    except (OSError, ValueError, KeyError):
        return None
    if image is None:
        return None
    res["image"] = image
    return res


def _cache_write(folder: Path, tag: str, split: str, seed: int, index: int, res: Mapping[str, Any]) -> None:
    png, npz = _cache_paths(folder, tag, split, seed, index)
    ok, data = cv2.imencode(".png", res["image"])
    if not ok:  # pragma: no cover - OpenCV failure
        raise OSError(f"{png}: PNG encoding failed")
    for path, write in ((png, lambda f: f.write(data.tobytes())),
                        (npz, lambda f: np.savez(f, **{k: res[k] for k in _CACHE_KEYS}))):
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)


# --------------------------------------------------------------------------------------------------------
# hand-corrected real frames
# --------------------------------------------------------------------------------------------------------
def read_frame_folder(folder: str | os.PathLike) -> dict[int, Path]:
    """Numbered images of a folder: frame number (the last integer in the file name) → path."""
    p = Path(folder)
    if not p.is_dir():
        raise TrainingDataError(f"{p}: frames folder not found")
    try:
        return numbered_images(p, skip_unnumbered=True)
    except FrameError as e:
        raise TrainingDataError(str(e)) from None


def _class_index(names: Sequence[str], classes: Sequence[str], where: str) -> np.ndarray:
    lookup = {n: i for i, n in enumerate(classes)}
    bad = sorted({n for n in names if n not in lookup})
    if bad:
        raise TrainingDataError(f"{where}: colour '{bad[0]}' is not a class of the model "
                                f"(classes: {', '.join(classes)})")
    return np.array([lookup[n] for n in names], dtype=np.int64)


def labels_from_columns(frame: np.ndarray, color: Sequence[str], p1: np.ndarray, p2: np.ndarray,
                        frames: Mapping[int, Path], *, classes: Sequence[str],
                        known: Sequence[str] | None = None, width: np.ndarray | None = None,
                        frame_range: tuple[int, int | None] | None = None,
                        source: str = "labels") -> list[LabelledFrame]:
    """Labelled frames from label columns and a folder of frames.

    Parameters
    ----------
    frame : (N,) int ndarray
    color : (N,) sequence of str
        Colour names (classes of the model).
    p1, p2 : (N, 2) float ndarray
        Endpoints, px.
    frames : mapping of int to Path
        Frame number → image (`read_frame_folder`); labelled frames without an image are left out.
    classes : sequence of str
        The model's classes.
    known : sequence of str, optional
        Colours that were labelled (default: those that occur); the others get no heatmap loss.
    width : (N,) float ndarray, optional
        Apparent widths, px (default unknown).
    frame_range : (A, B or None), optional
        Only frames A <= frame < B.
    source : str
        Name of the label file for messages.

    Raises
    ------
    TrainingDataError
        Unknown colours, or no labelled frame (in the range) with an image.
    """
    frame = np.asarray(frame, dtype=np.int64)
    n = len(frame)
    cls = _class_index(list(color), classes, source)
    p1 = np.asarray(p1, dtype=np.float64).reshape(n, 2)
    p2 = np.asarray(p2, dtype=np.float64).reshape(n, 2)
    w = np.full(n, np.nan) if width is None else np.asarray(width, dtype=np.float64).reshape(n)
    names = sorted(set(color)) if known is None else list(known)
    kn = np.zeros(len(classes), dtype=bool)
    kn[_class_index(names, classes, source)] = True
    ok = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    if frame_range is not None:
        a, b = frame_range
        ok &= (frame >= a) & ((frame < b) if b is not None else True)
    use = [int(f) for f in np.unique(frame[ok]) if int(f) in frames]
    if not use:
        raise TrainingDataError(f"{source}: none of the labelled frames{' in the range' if frame_range else ''} "
                                f"has an image in the frames folder")
    out = []
    for f in use:
        rows = np.nonzero((frame == f) & ok)[0]
        path = frames[int(f)]
        try:
            # the decoding of `rodtrack detect` (a truncated file is refused, not trained on in part)
            image = read_image(path)
        except FrameError as exc:
            raise TrainingDataError(str(exc)) from None
        q1, q2 = p1[rows], p2[rows]
        wr = w[rows]
        # hand labels know no depth: an end inside any other labelled rod is of unknown visibility
        guess = np.where(np.isfinite(wr), wr, 8.0)
        ev = end_visibility(q1, q2, guess)
        ev[ev == 0] = np.nan
        out.append(LabelledFrame(image, q1, q2, cls[rows], np.ones(len(rows)), wr, ev, kn,
                                 source=f"{source} frame {int(f)}"))
    return out


def labels_from_rods_csv(path: str | os.PathLike, frames: Mapping[int, Path], *, classes: Sequence[str],
                         frame_range: tuple[int, int | None] | None = None) -> list[LabelledFrame]:
    """Labelled frames from a rods CSV with the columns ``frame, color, x1, y1, x2, y2`` (colour names;
    more columns allowed), as in ../shared/realdata/rods_gp3.csv (`detect.rods_csv`); see `labels_from_columns`.
    """
    p = Path(path)
    if not p.is_file():
        raise TrainingDataError(f"{p}: rods CSV not found")
    try:
        frame, color, xy = read_rods_csv(p)
    except ValueError as exc:
        raise TrainingDataError(str(exc)) from None
    return labels_from_columns(frame, color, xy[:, :2].reshape(-1, 2), xy[:, 2:].reshape(-1, 2), frames,
                               classes=classes, frame_range=frame_range, source=str(p))


def labels_from_experiment(path: str | os.PathLike, frames: Mapping[int, Path], *, cam: str,
                           classes: Sequence[str], frame_range: tuple[int, int | None] | None = None,
                           force: bool = False) -> list[LabelledFrame]:
    """Labelled frames from an experiment file's hand-corrected detections of camera `cam`.

    The GUI saves corrected tables with ``corrected=true``; the labels are /detections/<cam> when it or
    /rods carries the mark (``force`` skips the check). Colours of the palette that are not tracked are not
    labelled (no heatmap loss for them).

    Raises
    ------
    TrainingDataError
        No /detections/<cam>, or neither it nor /rods is marked corrected.
    """
    from tracker import store

    p = Path(path)
    if not p.is_file():
        raise TrainingDataError(f"{p}: experiment file not found")
    name = f"detections/{cam}"
    if not store.has_group(p, name):
        raise TrainingDataError(f"{p}: no /{name} (detect and correct the frames of camera '{cam}' first)")
    marked = store.group_attrs(p, name).get("corrected") is True
    if not marked and store.has_group(p, "rods"):
        marked = store.group_attrs(p, "rods").get("corrected") is True
    if not (marked or force):
        raise TrainingDataError(f"{p}: neither /rods nor /{name} is marked corrected (correct it in "
                                f"rodtrack gui and save, or pass force)")
    det = store.read_table(p, name)
    palette: Palette = store.read_experiment(p).palette
    if len(det) and (det["color"].min() < 0 or det["color"].max() >= len(palette)):
        raise TrainingDataError(f"{p}: /{name} has colour indices outside the palette")
    names = [palette.names[int(c)] for c in det["color"]]
    known = [palette.names[i] for i in palette.tracked]
    w = det["width"].astype(np.float64) if "width" in det else None
    if w is not None:
        w = np.where(w > 0, w, np.nan)
    return labels_from_columns(det["frame"], names, np.column_stack([det["x1"], det["y1"]]),
                               np.column_stack([det["x2"], det["y2"]]), frames, classes=classes, known=known,
                               width=w, frame_range=frame_range, source=f"{p}:/{name}")


# --------------------------------------------------------------------------------------------------------
# targets
# --------------------------------------------------------------------------------------------------------
def _splat(heat: np.ndarray, owner: np.ndarray | None, cls: int, cx: float, cy: float, sigma: float,
           rid: int, radius: int) -> None:
    """Max-combine a Gaussian at (cx, cy) (cells) into heat[cls]; 1 at the cell holding the point."""
    g = heat.shape[1:]
    ix, iy = int(math.floor(cx)), int(math.floor(cy))
    x0, x1 = max(ix - radius, 0), min(ix + radius + 1, g[1])
    y0, y1 = max(iy - radius, 0), min(iy + radius + 1, g[0])
    if x0 >= x1 or y0 >= y1:
        return
    xs = np.arange(x0, x1) + 0.5
    ys = np.arange(y0, y1) + 0.5
    val = np.exp(-((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) / (2 * sigma * sigma))
    if y0 <= iy < y1 and x0 <= ix < x1:
        val[iy - y0, ix - x0] = 1.0
    cur = heat[cls, y0:y1, x0:x1]
    if owner is not None:
        take = val > cur
        owner[y0:y1, x0:x1][take] = rid
    np.maximum(cur, val, out=cur)


def make_targets(p1: np.ndarray, p2: np.ndarray, cls: np.ndarray, visible: np.ndarray, width: np.ndarray,
                 end_visible: np.ndarray, known: np.ndarray, *, size: tuple[int, int],
                 groups: Sequence[int] | None = None, cut: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The target maps of one image (crop) for the network's outputs (`detect.keypoint.model`).

    Parameters
    ----------
    p1, p2 : (N, 2) float ndarray
        Endpoints in the image's px.
    cls, visible, width, end_visible, known
        As in `LabelledFrame`.
    size : (H, W)
        Image size, multiples of 4.
    groups : sequence of int, optional
        Regression group of every class (`detect.keypoint.model.RodNet`); default all 0.
    cut : (N,) bool ndarray, optional
        Rods cut by the crop border (not by the frame's): neither positive nor negative.

    Returns
    -------
    dict of float32 ndarrays, grid (h, w) = (H/4, W/4), G groups
        centre, centre_mask, end, end_mask (C, h, w); reg (G, 5, h, w) = centre offset (cells), axis
        (doubled angle / AXIS_SCALE), width / WIDTH_SCALE; reg_w, width_w (G, h, w) weights; end_off
        (G, 2, h, w), end_w (G, h, w).
    """
    H, W = size
    h, w = H // STRIDE, W // STRIDE
    C = len(known)
    grp = np.zeros(C, np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    G = int(grp.max()) + 1
    centre = np.zeros((C, h, w), np.float32)
    end = np.zeros((C, h, w), np.float32)
    cmask = np.repeat(known.astype(np.float32)[:, None, None], h, 1).repeat(w, 2)
    emask = cmask.copy()
    reg = np.zeros((G, 5, h, w), np.float32)
    reg_w = np.zeros((G, h, w), np.float32)
    width_w = np.zeros((G, h, w), np.float32)
    end_off = np.zeros((G, 2, h, w), np.float32)
    end_w = np.zeros((G, h, w), np.float32)
    owner = np.full((G, h, w), -1, np.int64)
    end_owner = np.full((G, h, w), -1, np.int64)
    best = np.zeros((G, h, w), np.float32)
    end_best = np.zeros((G, h, w), np.float32)
    n = len(cls)
    cut = np.zeros(n, dtype=bool) if cut is None else cut
    # cell coordinates: pixel x -> (x + 0.5) / STRIDE, so cell j spans [j, j + 1) and its centre is j + 0.5
    c1 = (p1 + 0.5) / STRIDE
    c2 = (p2 + 0.5) / STRIDE
    cen = (c1 + c2) / 2
    pos = (visible >= MIN_VISIBLE) & ~cut
    ign = (visible >= IGNORE_VISIBLE) & ~pos
    for i in np.nonzero(ign)[0]:
        ix, iy = int(math.floor(cen[i, 0])), int(math.floor(cen[i, 1]))
        cmask[cls[i], max(iy - 1, 0):max(iy + 2, 0), max(ix - 1, 0):max(ix + 2, 0)] = 0.0
    for i in np.nonzero(pos)[0]:
        g = int(grp[cls[i]])
        _splat(centre, None, int(cls[i]), cen[i, 0], cen[i, 1], SIGMA_CENTRE, int(i), 3)
        _splat(best, owner[g], g, cen[i, 0], cen[i, 1], SIGMA_CENTRE, int(i), 1)
    for i in range(n):
        g = int(grp[cls[i]])
        for k, e in ((0, c1[i]), (1, c2[i])):
            if end_visible[i, k] == 1 and visible[i] >= IGNORE_VISIBLE:
                _splat(end, None, int(cls[i]), e[0], e[1], SIGMA_END, int(i), 3)
                _splat(end_best, end_owner[g], g, e[0], e[1], SIGMA_END, 2 * int(i) + k, 1)
            else:
                ix, iy = int(math.floor(e[0])), int(math.floor(e[1]))
                emask[cls[i], max(iy - 1, 0):max(iy + 2, 0), max(ix - 1, 0):max(ix + 2, 0)] = 0.0
    # regression targets where a rod owns a cell of its group (its Gaussian is the largest there)
    gs, ys, xs = np.nonzero(owner >= 0)
    if len(ys):
        r = owner[gs, ys, xs]
        half = (c2[r] - c1[r]) * (STRIDE / 2)  # px
        ln = np.linalg.norm(half, axis=1)
        th2 = 2 * np.arctan2(half[:, 1], half[:, 0])
        reg[gs, 0, ys, xs] = cen[r, 0] - (xs + 0.5)
        reg[gs, 1, ys, xs] = cen[r, 1] - (ys + 0.5)
        reg[gs, 2, ys, xs] = ln * np.cos(th2) / AXIS_SCALE
        reg[gs, 3, ys, xs] = ln * np.sin(th2) / AXIS_SCALE
        wd = width[r]
        has_w = np.isfinite(wd)
        reg[gs, 4, ys, xs] = np.where(has_w, wd, 0.0) / WIDTH_SCALE
        reg_w[gs, ys, xs] = best[gs, ys, xs]
        width_w[gs, ys, xs] = np.where(has_w, best[gs, ys, xs], 0.0)
    gs, ys, xs = np.nonzero(end_owner >= 0)
    if len(ys):
        r = end_owner[gs, ys, xs]
        e = np.where((r % 2 == 0)[:, None], c1[r // 2], c2[r // 2])
        end_off[gs, 0, ys, xs] = e[:, 0] - (xs + 0.5)
        end_off[gs, 1, ys, xs] = e[:, 1] - (ys + 0.5)
        end_w[gs, ys, xs] = end_best[gs, ys, xs]
    return {"centre": centre, "centre_mask": cmask, "end": end, "end_mask": emask, "reg": reg, "reg_w": reg_w,
            "width_w": width_w, "end_off": end_off, "end_w": end_w}


# --------------------------------------------------------------------------------------------------------
# augmentation
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Augment:
    """Ranges of the random augmentations (the defaults are the training defaults)."""

    scale: tuple[float, float] = (0.85, 1.2)
    flips: bool = True
    gain: float = 0.04  # σ of per-channel gains
    brightness: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.9, 1.1)
    blur_p: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.0)
    noise_p: float = 0.5
    noise_sigma: tuple[float, float] = (0.5, 3.0)
    jpeg_p: float = 0.4
    jpeg_quality: tuple[int, int] = (60, 95)

    @classmethod
    def none(cls) -> Augment:
        """No augmentation but the crop."""
        return cls(scale=(1.0, 1.0), flips=False, gain=0.0, brightness=(1.0, 1.0), contrast=(1.0, 1.0),
                   blur_p=0.0, noise_p=0.0, jpeg_p=0.0)


def _photometric(img: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    x = img.astype(np.float32)
    if aug.gain or aug.brightness != (1.0, 1.0) or aug.contrast != (1.0, 1.0):
        g = rng.normal(1.0, aug.gain, 3).astype(np.float32) * np.float32(rng.uniform(*aug.brightness))
        c = np.float32(rng.uniform(*aug.contrast))
        m = np.float32(x.mean())
        x = (x - m) * c + m
        x *= g[None, None, :]
    if rng.random() < aug.blur_p:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*aug.blur_sigma)))
    if rng.random() < aug.noise_p:
        x += rng.normal(0.0, rng.uniform(*aug.noise_sigma), x.shape).astype(np.float32)
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < aug.jpeg_p:
        q = int(rng.integers(aug.jpeg_quality[0], aug.jpeg_quality[1] + 1))
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


def random_crop(frame: LabelledFrame, rng: np.random.Generator, *, size: int, aug: Augment,
                groups: Sequence[int] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One augmented square crop of `frame` and its target maps (`make_targets`)."""
    H, W = frame.image.shape[:2]
    s = float(np.exp(rng.uniform(math.log(aug.scale[0]), math.log(aug.scale[1]))))
    src = size / s
    if src > min(H, W):
        s = size / min(H, W)
        src = size / s
    x0 = rng.uniform(0, W - src)
    y0 = rng.uniform(0, H - src)
    # affine map source px -> crop px (pixel centres at integers in both): scale about the window corner,
    # then an optional flip / transpose of the crop
    # the window's pixel edges [x0 - 0.5, x0 - 0.5 + src] map onto the crop's [-0.5, size - 0.5]
    A = np.array([[s, 0.0], [0.0, s]])
    b = np.array([(0.5 - x0) * s - 0.5, (0.5 - y0) * s - 0.5])
    if aug.flips:
        if rng.random() < 0.5:
            A = np.array([[-1.0, 0.0], [0.0, 1.0]]) @ A
            b = np.array([size - 1.0 - b[0], b[1]])
        if rng.random() < 0.5:
            A = np.array([[1.0, 0.0], [0.0, -1.0]]) @ A
            b = np.array([b[0], size - 1.0 - b[1]])
        if rng.random() < 0.5:
            A = A[::-1].copy()
            b = b[::-1].copy()
    M = np.column_stack([A, b])
    img = cv2.warpAffine(frame.image, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    img = _photometric(img, rng, aug)
    p1 = frame.p1 @ A.T + b
    p2 = frame.p2 @ A.T + b
    # rods cut by the crop (but not by the frame) are left out of the loss
    lo, hi = -0.5, size - 0.5

    def inside(p: np.ndarray) -> np.ndarray:
        return np.all((p >= lo) & (p <= hi), axis=1)

    def in_frame(p: np.ndarray) -> np.ndarray:
        return (p[:, 0] >= -0.5) & (p[:, 0] <= W - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= H - 0.5)

    # only rods with a centre or an end near the crop leave a mark in its maps
    near = np.zeros(len(p1), dtype=bool)
    for q in (p1, p2, (p1 + p2) / 2):
        near |= np.all((q >= -2 * STRIDE) & (q <= size + 2 * STRIDE), axis=1)
    r = np.nonzero(near)[0]
    cut = (~inside(p1[r]) & in_frame(frame.p1[r])) | (~inside(p2[r]) & in_frame(frame.p2[r]))
    t = make_targets(p1[r], p2[r], frame.cls[r], frame.visible[r], frame.width[r] * s, frame.end_visible[r],
                     frame.known, size=(size, size), groups=groups, cut=cut)
    return img, t


class CropSampler:
    """Seeded batches of augmented crops of labelled frames.

    Parameters
    ----------
    frames : sequence of LabelledFrame
    size : int
        Crop side, px (multiple of 32).
    batch : int
        Crops per batch.
    crops_per_frame : int or sequence of int
        Crops taken from each frame per epoch (one count for all, or one per frame).
    seed : int
    aug : Augment, optional
    groups : sequence of int, optional
        Regression group of every class (`make_targets`).
    """

    def __init__(self, frames: Sequence[LabelledFrame], *, size: int = 160, batch: int = 16,
                 crops_per_frame: int | Sequence[int] = 8, seed: int = 0, aug: Augment | None = None,
                 groups: Sequence[int] | None = None):
        if not frames:
            raise TrainingDataError("training data: no labelled frames")
        if not (isinstance(size, int) and size >= 32 and size % 32 == 0):
            raise TrainingDataError(f"crop: must be a multiple of 32 >= 32, got {size!r}")
        small = [f.source for f in frames if min(f.image.shape[:2]) < size]
        if small:
            raise TrainingDataError(f"{small[0]}: image smaller than the crop size {size}")
        self.frames = list(frames)
        self.size = size
        self.batch = int(batch)
        per = [crops_per_frame] * len(frames) if isinstance(crops_per_frame, int | np.integer) else crops_per_frame
        self.crops_per_frame = np.asarray(per, dtype=np.int64)
        if self.crops_per_frame.shape != (len(self.frames),) or np.any(self.crops_per_frame < 0):
            raise TrainingDataError("crops_per_frame: must be one count >= 0, or one per frame")
        if not (isinstance(batch, int) and batch >= 1):
            raise TrainingDataError(f"batch: must be an integer >= 1, got {batch!r}")
        self.seed = int(seed)
        self.aug = Augment() if aug is None else aug
        self.groups = None if groups is None else [int(g) for g in groups]

    def steps_per_epoch(self) -> int:
        """Batches in one epoch."""
        return max(1, int(self.crops_per_frame.sum()) // self.batch)

    def _order(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xC0, int(epoch)]))
        order = np.repeat(np.arange(len(self.frames)), self.crops_per_frame)
        rng.shuffle(order)
        return order

    def make_batch(self, epoch: int, k: int, order: np.ndarray | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Batch `k` of epoch `epoch`: the same for the same seed, epoch and k, whoever computes it.

        Returns
        -------
        images : (B, size, size, 3) uint8 ndarray
        targets : dict of (B, …) float32 ndarrays (`make_targets`)
        """
        order = self._order(epoch) if order is None else order
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0xC1, int(epoch), int(k)]))
        idx = order[k * self.batch:(k + 1) * self.batch]
        imgs, targets = [], []
        for i in idx:
            img, t = random_crop(self.frames[int(i)], rng, size=self.size, aug=self.aug, groups=self.groups)
            imgs.append(img)
            targets.append(t)
        return np.stack(imgs), {key: np.stack([t[key] for t in targets]) for key in targets[0]}

    def epoch(self, epoch: int) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
        """The batches of epoch `epoch` in order (`make_batch`)."""
        order = self._order(epoch)
        for k in range(self.steps_per_epoch()):
            yield self.make_batch(epoch, k, order)
