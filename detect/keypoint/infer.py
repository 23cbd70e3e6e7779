"""Batched inference of the keypoint detector: images → rods, the same table as `detect.color.detect_rods`.

The network runs with batch norm and the input normalisation folded into its convolutions, in channels-last
memory layout on the CPU (oneDNN's fastest path) and in half precision on a GPU; frames of a batch that
differ in size are run in groups of equal size. H and W are padded (edge pixels repeated) to multiples of
32 and the maps cropped back. The device is chosen automatically: cuda when available, else the CPU.
After decoding (`detect.keypoint.decode`), the pixels of the frame are classified with the palette's colour
model (`detect.color.ColorDetector.classify`, ``color_check=True``): a rod whose middle is clearly another
colour takes that colour (or is dropped when that colour, or the background, is not reported); then each
rod's ends move across the rod onto the centre line the image shows and, with the colour check, along the
rod to where its colour ends (`detect.keypoint.refine`, ``refine=True``).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterable

import numpy as np

from detect.keypoint import require_torch

require_torch()  # the one-line install hint, also for callers that import this module directly (detect.stage)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from detect.frames import check_image  # noqa: E402
from detect.keypoint.decode import decode_maps  # noqa: E402
from detect.keypoint.io import KeypointModel, load_model  # noqa: E402
from detect.keypoint.model import MULTIPLE, STRIDE, RodNet, fuse_batchnorm  # noqa: E402
from detect.keypoint.refine import check_classes, refine_axis, refine_ends  # noqa: E402
from tracker.config import Palette  # noqa: E402
from tracker.store import Table  # noqa: E402

__all__ = ["COLUMNS", "detect_frames_keypoint", "detect_rods_keypoint", "resolve_device", "run_network"]

#: Columns of the returned tables (those of `detect.color.detect_rods`).
COLUMNS = ("color", "x1", "y1", "x2", "y2", "width", "score")


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """``None`` or ``"auto"``: cuda when available, else the CPU; otherwise the named device.

    Raises
    ------
    ValueError
        An unknown device name, or cuda asked for where there is none.
    """
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device: unknown device {device!r} (use auto, cpu or cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for, but torch sees no CUDA GPU")
    return dev


class _Engine:
    """A model prepared for inference on one device."""

    def __init__(self, model: KeypointModel, device: torch.device):
        self.model = model
        self.device = device
        net: RodNet = fuse_batchnorm(model.net)
        if device.type == "cuda":
            net = net.half()
        self.net = net.to(device).to(memory_format=torch.channels_last)
        self.dtype = torch.float16 if device.type == "cuda" else torch.float32

    @torch.inference_mode()
    def maps(self, images: np.ndarray) -> torch.Tensor:
        """Network outputs for (B, H, W, 3) uint8 BGR images (float32, on the engine's device)."""
        b, h, w, _ = images.shape
        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device)
        x = x.permute(0, 3, 1, 2).to(self.dtype)  # NHWC memory = channels-last NCHW
        ph, pw = (-h) % MULTIPLE, (-w) % MULTIPLE
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        x = x.contiguous(memory_format=torch.channels_last)
        out = self.net(x).float()
        return out[..., : -(-h // STRIDE), : -(-w // STRIDE)]


@functools.lru_cache(maxsize=4)
def _engine(key: tuple[str, float, str]) -> _Engine:
    path, _, dev = key
    return _Engine(load_model(path), torch.device(dev))


def _get_engine(model: str | os.PathLike | KeypointModel | None, device: torch.device) -> _Engine:
    if isinstance(model, KeypointModel):
        cached = getattr(model, "_engines", None)
        if cached is None:
            cached = {}
            model._engines = cached  # type: ignore[attr-defined]
        if str(device) not in cached:
            cached[str(device)] = _Engine(model, device)
        return cached[str(device)]
    m = load_model(model)  # validates the file and finds the shipped model
    path = str(m.path)
    return _engine((path, os.path.getmtime(path), str(device)))


def _check_colours(rods: dict[str, np.ndarray], labels: np.ndarray, to_pal: np.ndarray, palette: Palette,
                   wanted: list[int]) -> dict[str, np.ndarray]:
    """`detect.keypoint.refine.check_classes` on decoded rods: a rod takes the class its pixels say; it is
    dropped when they say background or a colour that is not decoded.
    """
    n_colours = len(palette)
    tracked = np.asarray(palette.tracked, dtype=np.int64)
    from_pal = np.full(n_colours + 1, -1, np.int64)  # pixel label -> model class
    for cls, pal in enumerate(to_pal):
        if pal >= 0:
            from_pal[pal + 1] = cls
    own = np.where(to_pal[rods["cls"]] >= 0, to_pal[rods["cls"]] + 1, -1)
    new = check_classes(labels, rods["p1"], rods["p2"], own, np.arange(n_colours + 1))
    # a rod of an untracked class (black) never becomes a tracked colour: it may only be dropped
    untracked_rod = (own > 0) & ~np.isin(own - 1, tracked)
    new = np.where(untracked_rod & np.isin(new - 1, tracked), own, new)
    cls = np.where(new == own, rods["cls"], from_pal[np.clip(new, 0, n_colours)])
    keep = np.isin(cls, wanted)
    out = {k: v[keep] for k, v in rods.items()}
    out["cls"] = cls[keep].astype(np.int64)
    return out


def _class_map(model: KeypointModel, palette: Palette, include_untracked: bool) -> tuple[list[int], np.ndarray]:
    """Model classes to decode and the palette index of every model class (-1: not in the palette)."""
    if not isinstance(palette, Palette):
        raise TypeError(f"palette: must be a tracker.config.Palette, got {type(palette).__name__}")
    lookup = {n: i for i, n in enumerate(model.classes)}
    to_pal = np.full(len(model.classes), -1, np.int64)
    wanted = []
    for i, col in enumerate(palette):
        if not (col.tracked or include_untracked):
            continue
        if col.name not in lookup:
            raise ValueError(f"palette: colour '{col.name}' is not a class of the keypoint model "
                             f"(classes: {', '.join(model.classes)}); fine-tune a model with it "
                             f"(rodtrack train-detector --finetune)")
        to_pal[lookup[col.name]] = i
        wanted.append(lookup[col.name])
    return wanted, to_pal


def _table(rods: dict[str, np.ndarray], to_pal: np.ndarray, expected: int | None) -> Table:
    t = Table({
        "color": to_pal[rods["cls"]].astype(np.int16),
        "x1": rods["p1"][:, 0].astype(np.float32), "y1": rods["p1"][:, 1].astype(np.float32),
        "x2": rods["p2"][:, 0].astype(np.float32), "y2": rods["p2"][:, 1].astype(np.float32),
        "width": rods["width"].astype(np.float32), "score": rods["score"].astype(np.float32),
    })
    if expected is not None and len(t):
        keep = []
        for c in np.unique(t["color"]):
            rows = np.nonzero(t["color"] == c)[0]
            keep.append(rows[np.argsort(-t["score"][rows], kind="stable")][:expected])
        t = t.select(np.sort(np.concatenate(keep)))
    return t


def run_network(images: np.ndarray, *, model: str | os.PathLike | KeypointModel | None = None,
                device: str | torch.device | None = None) -> torch.Tensor:
    """Raw network maps (B, 2C + 7G, ⌈H/4⌉, ⌈W/4⌉) (float32) of (B, H, W, 3) uint8 BGR images."""
    imgs = np.asarray(images)
    if imgs.ndim != 4:
        raise ValueError(f"images: must be (B, H, W, 3), got {imgs.shape}")
    check_image(imgs[0], "images[0]")
    return _get_engine(model, resolve_device(device)).maps(imgs)


def detect_frames_keypoint(images: Iterable[np.ndarray], *, palette: Palette,
                           model: str | os.PathLike | KeypointModel | None = None,
                           device: str | torch.device | None = None, batch_size: int = 4, threshold: float = 0.3,
                           end_threshold: float = 0.2, snap_radius: float = 12.0, refine: bool = True,
                           color_check: bool = True, expected: int | None = None,
                           include_untracked: bool = False) -> list[Table]:
    """Detect the rods of many frames with the keypoint model, in batches.

    Parameters
    ----------
    images : iterable of (H, W, 3) uint8 ndarray
        BGR frames (any sizes; frames of one size are batched together).
    palette : tracker.config.Palette
        Output colours: a rod's ``color`` is the index of its colour (by name) in this palette; every
        tracked colour must be a class of the model. A learned palette's frame of the reference rods
        (``geometry.bias_px``: linear, shift) maps the ends of a model trained on labels in the image's frame
        (``training["labels"]``: rendered frames, or ``train-detector --palette``), as the colour detector's
        (not its end offset, which is the colour detector's own).
    model : path-like or KeypointModel, optional
        Model file (default: the shipped model, `detect.keypoint.io.SHIPPED_MODEL`).
    device : str or torch.device, optional
        ``None``/``"auto"``: cuda when available, else the CPU.
    batch_size : int
        Frames per network run.
    threshold, end_threshold, snap_radius
        Decoding (`detect.keypoint.decode.decode_maps`).
    refine : bool
        Move each rod's ends across the rod onto the centre line the image shows
        (`detect.keypoint.refine.refine_axis`) and, with `color_check`, along the rod to where its colour
        ends (`detect.keypoint.refine.refine_ends`).
    color_check : bool
        Classify the frame's pixels with the palette's colour model (`detect.color.ColorDetector`): a rod
        whose middle is clearly another colour takes it (`detect.keypoint.refine.check_classes`), or is
        dropped when that is the background or a colour not reported (black, without `include_untracked`).
    expected : int, optional
        Keep the N best rods per colour.
    include_untracked : bool
        Also report rods of untracked colours (black), when the model knows them.

    Returns
    -------
    list of tracker.store.Table
        One per frame, columns `COLUMNS`: color (i2), x1, y1, x2, y2 (f4, px, origin at the centre of the
        top-left pixel; endpoint order arbitrary), width (f4, apparent width, px), score (f4, 0–1).
    """
    if not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"batch_size: must be an integer >= 1, got {batch_size!r}")
    for name, v in (("threshold", threshold), ("end_threshold", end_threshold)):
        if not (0 < v < 1):
            raise ValueError(f"{name}: must lie in (0, 1), got {v!r}")
    if not (snap_radius >= 0):
        raise ValueError(f"snap_radius: must be >= 0, got {snap_radius!r}")
    if expected is not None and not (isinstance(expected, int) and expected >= 1):
        raise ValueError(f"expected: must be None or an integer >= 1, got {expected!r}")
    engine = _get_engine(model, resolve_device(device))
    km = engine.model
    wanted, to_pal = _class_map(km, palette, include_untracked)
    main_group = np.asarray(km.net.groups) == 0
    colours = None
    if color_check and palette.tracked:
        from detect.color import _cached_detector  # the colour detector's pixel classifier, built once

        colours = _cached_detector(json.dumps(palette.to_dict(), sort_keys=True), "{}")
    # a learned palette's frame of the reference rods (`detect.color.reference_frame`), for a model trained
    # on labels in the image's frame (rendered truth, or hand-corrected rods mapped back, `training["labels"]`;
    # a model fine-tuned on rods as marked gives their frame already); the end offset is the colour
    # detector's own and not applied
    frame_map = None
    if km.training.get("labels", "reference" if km.training.get("real_frames") else "image") == "image":
        from detect.color import reference_frame

        ref = reference_frame(palette)
        linear, shift = ref.linear, ref.shift
        if np.any(linear != np.eye(2)) or np.any(shift != 0.0):
            frame_map = (linear, shift)
    pending: list[tuple[int, np.ndarray]] = []
    results: dict[int, Table] = {}

    def flush() -> None:
        by_shape: dict[tuple[int, ...], list[tuple[int, np.ndarray]]] = {}
        for k, im in pending:
            by_shape.setdefault(im.shape, []).append((k, im))
        for group in by_shape.values():
            maps = engine.maps(np.stack([im for _, im in group]))
            rods = decode_maps(maps, len(km.classes), groups=km.net.groups, threshold=threshold,
                               end_threshold=end_threshold, snap_radius=snap_radius, classes=wanted)
            for (k, im), r in zip(group, rods, strict=True):
                labels = colours.classify(im)[0] if colours is not None and len(r["cls"]) else None
                if labels is not None:
                    r = _check_colours(r, labels, to_pal, palette, wanted)
                if refine and len(r["cls"]):
                    r["p1"], r["p2"], _ = refine_axis(im, r["p1"], r["p2"], r["width"])
                    if labels is not None:
                        # not for the classes of the model's second regression group (black): black rods
                        # are many and touch one another, so a run of black pixels does not end where one
                        # black rod does
                        pal = to_pal[r["cls"]]
                        own = np.where(main_group[r["cls"]] & (pal >= 0), pal + 1, -1)
                        r["p1"], r["p2"], _ = refine_ends(labels, r["p1"], r["p2"], own)
                if frame_map is not None and len(r["cls"]):
                    r["p1"] = r["p1"] @ frame_map[0].T + frame_map[1]
                    r["p2"] = r["p2"] @ frame_map[0].T + frame_map[1]
                results[k] = _table(r, to_pal, expected)
        pending.clear()

    n = 0
    for k, image in enumerate(images):
        pending.append((k, check_image(image, f"images[{k}]")))
        n = k + 1
        if len(pending) == batch_size:
            flush()
    if pending:
        flush()
    return [results[k] for k in range(n)]


def detect_rods_keypoint(image: np.ndarray, *, palette: Palette, model: str | os.PathLike | KeypointModel | None = None,
                         device: str | torch.device | None = None, threshold: float = 0.3,
                         end_threshold: float = 0.2, snap_radius: float = 12.0, refine: bool = True,
                         color_check: bool = True, expected: int | None = None,
                         include_untracked: bool = False) -> Table:
    """Detect the rods of one frame with the keypoint model (`detect_frames_keypoint` for one image).

    Returns
    -------
    tracker.store.Table
        color, x1, y1, x2, y2, width, score, as `detect.color.detect_rods`.
    """
    return detect_frames_keypoint([check_image(image, "image")], palette=palette, model=model, device=device,
                                  batch_size=1, threshold=threshold, end_threshold=end_threshold,
                                  snap_radius=snap_radius, refine=refine, color_check=color_check,
                                  expected=expected, include_untracked=include_untracked)[0]
