"""Training the keypoint detector: loss, seeded training loop with checkpoints and resume, fine-tuning.

Loss (per batch, `keypoint_loss`):

- centre and endpoint heatmaps: the penalty-reduced focal loss of CenterNet (Zhou et al. 2019, "Objects as
  Points"), normalised by the number of positive cells; cells of unlabelled classes, of half-hidden rods and
  of rods cut by the crop border are masked out;
- regressions at the cells a rod owns (weighted by its Gaussian): smooth L1 of the centre offset (cells),
  the doubled-angle axis ℓ (cos 2θ, sin 2θ) / 32 px — order-free, since both endpoint orders give the same
  target —, the width / 8 px, and the end offsets (cells).

Training (`train_model`): AdamW, a linear warm-up and a cosine decay of the learning rate over all steps,
batches from `detect.keypoint.data.CropSampler` (the same for a seed and epoch), a checkpoint after every
epoch (``<out>.ckpt``: weights, optimiser, completed epochs, losses) from which ``resume=True`` continues
exactly, and a progress bar with the running loss. `train_detector` renders the frames first and may mix in
hand-corrected real frames (fine-tuning, starting from a trained model).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from detect.keypoint.data import Augment, CropSampler, LabelledFrame, TrainingDataError, render_frames
from detect.keypoint.io import SHIPPED_MODEL, KeypointModel, load_model, save_model
from detect.keypoint.model import RodNet, split_outputs
from tracker.config import Experiment

__all__ = ["DEFAULT_WEIGHTS", "checkpoint_path", "keypoint_loss", "train_detector", "train_model"]

#: Weights of the loss terms.
DEFAULT_WEIGHTS = {"centre": 1.0, "end": 1.0, "offset": 1.0, "axis": 4.0, "width": 0.5, "end_offset": 1.0}


def _focal(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    pos = (target >= 0.999).to(logits.dtype) * mask
    neg = (1.0 - pos) * mask
    logp = F.logsigmoid(logits)
    log1mp = F.logsigmoid(-logits)
    p = torch.exp(logp)
    lp = -(1 - p) ** 2 * logp * pos
    ln = -(p ** 2) * (1 - target) ** 4 * log1mp * neg
    return (lp.sum() + ln.sum()) / pos.sum().clamp_min(1.0)


def _weighted_l1(pred: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Smooth L1 of (B, G, k, h, w) maps summed over k, weighted by w (B, G, h, w)."""
    err = F.smooth_l1_loss(pred, target, reduction="none", beta=0.05).sum(2)
    return (err * w).sum() / w.sum().clamp_min(1e-6)


def keypoint_loss(out: torch.Tensor, targets: Mapping[str, torch.Tensor], n_classes: int, n_groups: int = 1, *,
                  weights: Mapping[str, float] | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of one batch.

    Parameters
    ----------
    out : (B, 2C + 7G, h, w) tensor
        Network outputs.
    targets : mapping of str to tensor
        Batched `detect.keypoint.data.make_targets` maps.
    n_classes, n_groups : int
        C and G of the network.
    weights : mapping, optional
        Weights of the terms (`DEFAULT_WEIGHTS`).

    Returns
    -------
    total : scalar tensor
    parts : dict of str to float
        Each term (unweighted).
    """
    wts = dict(DEFAULT_WEIGHTS, **(weights or {}))
    m = split_outputs(out, n_classes, n_groups)
    reg = targets["reg"]
    parts = {
        "centre": _focal(m["centre"], targets["centre"], targets["centre_mask"]),
        "end": _focal(m["endpoint"], targets["end"], targets["end_mask"]),
        "offset": _weighted_l1(m["offset"], reg[:, :, 0:2], targets["reg_w"]),
        "axis": _weighted_l1(m["axis"], reg[:, :, 2:4], targets["reg_w"]),
        "width": _weighted_l1(m["width"], reg[:, :, 4:5], targets["width_w"]),
        "end_offset": _weighted_l1(m["end_offset"], targets["end_off"], targets["end_w"]),
    }
    total = sum(wts[k] * v for k, v in parts.items())
    return total, {k: float(v.detach()) for k, v in parts.items()}


def checkpoint_path(out: str | os.PathLike) -> Path:
    """The checkpoint file of a training that writes `out`: ``<out>.ckpt``."""
    p = Path(out)
    return p.with_name(p.name + ".ckpt")


def _lr_at(step: int, total: int, lr: float, warmup: int) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def _to_tensors(images: np.ndarray, targets: Mapping[str, np.ndarray],
                device: torch.device) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    def tensor(a: Any) -> torch.Tensor:
        return (torch.from_numpy(a) if isinstance(a, np.ndarray) else a).to(device)

    # NHWC images are channels-last NCHW tensors after the permute: the fast layout of oneDNN
    x = tensor(images).permute(0, 3, 1, 2).float().contiguous(memory_format=torch.channels_last)
    return x, {k: tensor(v) for k, v in targets.items()}


class _EpochBatches(torch.utils.data.Dataset):
    """The batches of one epoch as a dataset (batch k is seeded by seed, epoch and k alone, so a
    DataLoader's worker processes give exactly the batches of the main process).
    """

    def __init__(self, sampler: CropSampler, epoch: int):
        self.sampler = sampler
        self.epoch = epoch
        self.order = sampler._order(epoch)

    def __len__(self) -> int:
        return self.sampler.steps_per_epoch()

    def __getitem__(self, k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return self.sampler.make_batch(self.epoch, k, self.order)


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)


def _batches(sampler: CropSampler, epoch: int, workers: int):
    ds = _EpochBatches(sampler, epoch)
    if workers == 0:
        return (ds[k] for k in range(len(ds)))
    return torch.utils.data.DataLoader(ds, batch_size=None, shuffle=False, num_workers=workers, prefetch_factor=4,
                                       worker_init_fn=_worker_init)


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train_model(frames: Sequence[LabelledFrame], out: str | os.PathLike, *, classes: Sequence[str],
                rgb: Sequence[Sequence[int]] = (), epochs: int = 10, seed: int = 0, init: KeypointModel | None = None,
                resume: bool = False, lr: float = 3e-3, batch: int = 16, crop: int = 160,
                crops_per_frame: int | Sequence[int] = 8, widths: Sequence[int] = (24, 48, 64, 96),
                groups: Sequence[int] | None = None,
                aug: Augment | None = None, weights: Mapping[str, float] | None = None,
                device: str | torch.device | None = None, info: Mapping[str, Any] | None = None,
                max_steps: int | None = None, threads: int | None = None, loader_workers: int = 1,
                quiet: bool = False) -> tuple[KeypointModel, list[float]]:
    """Train a `RodNet` on labelled frames and write the model file `out`.

    Parameters
    ----------
    frames : sequence of LabelledFrame
        Training frames (their ``cls`` index `classes`).
    out : path-like
        Model file written at the end (atomically); the checkpoint is ``<out>.ckpt``.
    classes : sequence of str
        Colour names of the classes.
    rgb : sequence of (3,) int
        Their sRGB (recorded in the model file).
    epochs : int
        Total epochs (with `resume`, the epochs already done count).
    seed : int
        Seeds the weights' initialisation and the batches.
    init : KeypointModel, optional
        Start from these weights (fine-tuning); its classes must equal `classes`.
    resume : bool
        Continue from ``<out>.ckpt`` (which must be of the same run: seed, frames, batch, crop).
    lr : float
        Peak learning rate.
    batch, crop, crops_per_frame
        Batch size, crop side (px, multiple of 32), crops per frame and epoch (an int, or one per frame).
    widths : sequence of 4 int
        Network channels (ignored with `init` or `resume`).
    groups : sequence of int, optional
        Regression group of every class (`RodNet`; ignored with `init` or `resume`); default: all 0.
    aug : Augment, optional
        Augmentation ranges.
    weights : mapping, optional
        Loss weights (`DEFAULT_WEIGHTS`).
    device : str or torch.device, optional
        Default: cuda when available, else the CPU.
    info : mapping, optional
        Recorded in the model file's ``training`` dict.
    max_steps : int, optional
        Stop after this many steps in total (tests).
    threads : int, optional
        torch threads while training (default: torch's setting). On a CPU shared with other work one thread
        is often several times faster than two (no spinning on busy cores).
    loader_workers : int
        Processes that prepare the batches while the network trains (0: in the main process). The batches
        do not depend on it.
    quiet : bool
        No progress bar.

    Returns
    -------
    model : KeypointModel
    losses : list of float
        Mean loss of every batch, in order (all epochs, also those before a resume).
    """
    from detect.keypoint.infer import resolve_device

    if not (isinstance(epochs, int) and epochs >= 1):
        raise ValueError(f"epochs: must be an integer >= 1, got {epochs!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr: must be a positive number, got {lr!r}")
    dev = resolve_device(device)
    classes = list(classes)
    out = Path(out)
    ckpt = checkpoint_path(out)
    per_frame = [int(crops_per_frame)] * len(frames) if isinstance(crops_per_frame, int) else list(crops_per_frame)
    run = {"seed": int(seed), "frames": len(frames), "batch": int(batch), "crop": int(crop),
           "crops_per_frame": int(sum(per_frame)), "classes": classes, "lr": float(lr)}
    torch.manual_seed(seed)
    if init is not None:
        if list(init.classes) != classes:
            raise ValueError(f"init: the model's classes {init.classes} differ from the training classes {classes}")
        net = RodNet(len(classes), groups=init.net.groups, widths=init.net.widths, head=init.net.head_width)
        net.load_state_dict(init.net.state_dict())
    else:
        net = RodNet(len(classes), groups=groups, widths=widths)
    net.to(dev).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    start_epoch = 0
    losses: list[float] = []
    spent = 0.0
    if resume:
        if not ckpt.is_file():
            raise FileNotFoundError(f"{ckpt}: no checkpoint to resume from")
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        if state.get("run") != run:
            diff = [k for k in run if state.get("run", {}).get(k) != run[k]]
            raise ValueError(f"{ckpt}: the checkpoint is of another run ({', '.join(diff)} differ); "
                             f"start afresh without --resume")
        cfg = state["config"]
        net = RodNet(cfg["n_classes"], groups=cfg["groups"], widths=cfg["widths"], head=cfg["head"])
        net.load_state_dict(state["state_dict"])
        net.to(dev).to(memory_format=torch.channels_last)
        opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
        opt.load_state_dict(state["optimizer"])
        start_epoch = int(state["epoch"])
        losses = [float(v) for v in state["losses"]]
        spent = float(state.get("seconds", 0.0))
    sampler = CropSampler(frames, size=crop, batch=batch, crops_per_frame=per_frame, seed=seed, aug=aug,
                          groups=net.groups)
    steps = sampler.steps_per_epoch()
    total = epochs * steps
    warmup = min(200, max(1, total // 20))
    step = start_epoch * steps
    import cv2

    old_threads, old_cv = torch.get_num_threads(), cv2.getNumThreads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    # OpenCV's thread pool does not survive the fork of a loader process (the worker hangs in its first
    # parallel call) unless it is down to one thread before the fork
    cv2.setNumThreads(1)
    try:
        losses, step, spent = _loop(net, opt, sampler, classes, losses, step, spent, start_epoch=start_epoch,
                                    epochs=epochs, total=total, warmup=warmup, lr=lr, weights=weights, dev=dev,
                                    run=run, ckpt=ckpt, max_steps=max_steps, loader_workers=loader_workers,
                                    quiet=quiet)
    finally:
        torch.set_num_threads(old_threads)
        cv2.setNumThreads(old_cv)
    net.eval().cpu()
    net = net.to(memory_format=torch.contiguous_format)
    training = dict(info or {})
    training.update(run=run, epochs=epochs, steps=step, seconds=round(spent, 1),
                    final_loss=float(np.mean(losses[-max(1, steps):])) if losses else None,
                    torch=str(torch.__version__))
    model = KeypointModel(net, classes, [list(map(int, c)) for c in rgb], training)
    model.path = save_model(model, out)
    return model, losses


def _loop(net, opt, sampler, classes, losses, step, spent, *, start_epoch, epochs, total, warmup, lr, weights, dev,
          run, ckpt, max_steps, loader_workers, quiet):
    """The epochs of `train_model` (returns losses, steps done, seconds spent)."""
    steps = sampler.steps_per_epoch()
    for epoch in range(start_epoch, epochs):
        t0 = time.perf_counter()
        net.train()
        bar = _bar(steps, f"epoch {epoch + 1}/{epochs}", quiet)
        run_loss = None
        for images, targets in _batches(sampler, epoch, loader_workers):
            if max_steps is not None and step >= max_steps:
                break
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, total, lr, warmup)
            x, t = _to_tensors(images, targets, dev)
            loss, parts = keypoint_loss(net(x), t, len(classes), net.n_groups, weights=weights)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training diverged at step {step} (loss {float(loss)}); lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            v = float(loss.detach())
            losses.append(v)
            run_loss = v if run_loss is None else 0.95 * run_loss + 0.05 * v
            step += 1
            if bar is not None:
                bar.set_postfix(loss=f"{run_loss:.3f}", centre=f"{parts['centre']:.3f}", axis=f"{parts['axis']:.3f}")
                bar.update(1)
        if bar is not None:
            bar.close()
        spent += time.perf_counter() - t0
        state = {"run": run, "config": net.config(), "state_dict": {k: v.cpu() for k, v in net.state_dict().items()},
                 "optimizer": opt.state_dict(), "epoch": epoch + 1, "losses": losses, "seconds": spent}
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        _atomic_save(state, ckpt)
        if not quiet:
            tail = losses[-steps:] if losses else [float("nan")]
            print(f"epoch {epoch + 1}/{epochs}: loss {np.mean(tail):.4f} ({spent:.0f} s so far)", file=sys.stderr)
        if max_steps is not None and step >= max_steps:
            break
    return losses, step, spent


def _bar(total: int, desc: str, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="batch", file=sys.stderr, dynamic_ncols=True, mininterval=0.5,
                leave=False)


def train_detector(out: str | os.PathLike, *, experiment: Experiment | None = None, frames: int = 200,
                   epochs: int = 10, seed: int = 0, real: Sequence[LabelledFrame] = (), real_share: float = 0.5,
                   init: str | os.PathLike | KeypointModel | None = None, resume: bool = False,
                   cache: str | os.PathLike | None = None, workers: int = 1, lr: float | None = None,
                   batch: int = 16, crop: int = 160, crops_per_frame: int = 8,
                   threads: int | None = None, loader_workers: int = 1, device: str | None = None,
                   evaluate: Callable[[KeypointModel], Mapping[str, Any]] | None = None,
                   command: str | None = None, labels: str | None = None, quiet: bool = False) -> KeypointModel:
    """Render training frames, train (or fine-tune) the keypoint detector and write the model file.

    Parameters
    ----------
    out : path-like
        Model file (.pt).
    experiment : Experiment, optional
        What to render (default: the mixture preset); its palette's colours are the classes.
    frames : int
        Rendered training frames (0 with `real` frames only).
    epochs : int
        Epochs (one epoch = `crops_per_frame` crops of every frame).
    seed : int
        Seed of the rendering, the initialisation and the batches.
    real : sequence of LabelledFrame
        Hand-corrected real frames (`detect.keypoint.data.labels_from_experiment` …) for fine-tuning.
    real_share : float
        Share of the crops taken from `real` frames when there are both kinds.
    init : path-like or KeypointModel, optional
        Start from this model; default with `real` frames: the shipped model, else a fresh network.
    resume : bool
        Continue from ``<out>.ckpt``.
    cache : path-like, optional
        Folder that keeps the rendered frames between runs.
    workers : int
        Rendering processes.
    lr : float, optional
        Peak learning rate (default 3e-3, 1e-3 when fine-tuning).
    batch, crop, crops_per_frame, threads, loader_workers, device
        See `train_model`.
    evaluate : callable, optional
        Called with the trained model; the dict it returns is stored as ``training["heldout"]`` in the file
        (the command line measures `tracker.evaluate.detection_metrics` on held-out rendered frames).
    command : str, optional
        The command line, recorded in the model file.
    labels : {"image", "reference"}, optional
        The frame the labels' ends are in, recorded as ``training["labels"]``: the image's (rendered truth,
        or hand-corrected rods mapped back from a learned palette's reference frame) or the reference rods'
        (hand-corrected rods as marked). Default: "reference" with `real` frames, else "image".
        `detect.keypoint.infer` maps a model's ends into a learned palette's reference frame only for "image".
    quiet : bool

    Returns
    -------
    KeypointModel
    """
    from tracker.config import mixture

    experiment = mixture() if experiment is None else experiment
    if not (isinstance(frames, int) and frames >= 0):
        raise ValueError(f"frames: must be an integer >= 0, got {frames!r}")
    if frames == 0 and not real:
        raise TrainingDataError("training data: no rendered frames (--frames 0) and no real frames")
    if not 0 < real_share < 1:
        raise ValueError(f"real_share: must lie in (0, 1), got {real_share!r}")
    start = None
    if init is not None or real:
        start = load_model(SHIPPED_MODEL if init is None else init)
    classes = list(start.classes) if start is not None else experiment.palette.names
    if start is None or list(start.classes) == experiment.palette.names:
        rgb = [list(c.rgb) for c in experiment.palette]
    else:
        rgb = start.rgb
    if frames and list(experiment.palette.names) != classes:
        raise ValueError(f"experiment: palette colours {experiment.palette.names} differ from the model's "
                         f"classes {classes}")
    t0 = time.perf_counter()
    rendered = render_frames(experiment, frames=frames, seed=seed, workers=workers, cache=cache,
                             quiet=quiet) if frames else []
    render_s = time.perf_counter() - t0
    all_frames = list(rendered) + list(real)
    if rendered and real:
        # the real frames get `real_share` of the crops
        n_real = max(1, round(crops_per_frame * len(rendered) * real_share / (1 - real_share) / len(real)))
        per_frame = [crops_per_frame] * len(rendered) + [n_real] * len(real)
    else:
        per_frame = [crops_per_frame] * len(all_frames)
    if labels is None:
        labels = "reference" if real else "image"
    if labels not in ("image", "reference"):
        raise ValueError(f"labels: must be 'image' or 'reference', got {labels!r}")
    info = {"command": command, "experiment": experiment.name, "rendered_frames": frames, "real_frames": len(real),
            "labels": labels,
            "render_seeds": [int(s) for s in _seeds(seed, frames)], "render_seconds": round(render_s, 1),
            "init": str(getattr(start, "path", None)) if start is not None else None}
    # regression groups: the tracked colours and the untracked (black) rods
    groups = [0 if c.tracked else 1 for c in experiment.palette] if start is None else None
    if groups is not None and len(set(groups)) == 1:
        groups = None
    model, _ = train_model(all_frames, out, classes=classes, rgb=rgb, epochs=epochs, seed=seed, init=start,
                           groups=groups,
                           resume=resume, lr=(1e-3 if real else 3e-3) if lr is None else lr, batch=batch, crop=crop,
                           crops_per_frame=per_frame, info=info, threads=threads, loader_workers=loader_workers,
                           device=device, quiet=quiet)
    if evaluate is not None:
        model.training["heldout"] = dict(evaluate(model))
        save_model(model, out)
    return model


def _seeds(seed: int, frames: int) -> list[int]:
    from detect.keypoint.data import render_seed

    return [render_seed(seed, k, "train") for k in range(frames)]
