"""``rodtrack train-detector``: train the keypoint rod detector on rendered frames."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

HELP = "train the keypoint rod detector on rendered frames"

DESCRIPTION = """\
Render frames of random rods with their truth, train the keypoint detector on augmented crops of them and
write the model file; or fine-tune a trained model on real frames corrected by hand (detect, correct in
rodtrack gui, retrain). A checkpoint <out>.ckpt is written after every epoch; --resume continues from it.
The held-out metrics (tracker.evaluate.detection_metrics on rendered frames with seeds not used in
training) are printed and stored in the model file.

  rodtrack train-detector --frames 160 --epochs 30 --out model.pt
  rodtrack train-detector --finetune exp.h5 --cam cam1 --frames-dir frames/cam1 --out tuned.pt
  rodtrack train-detector --csv rods.csv --frames-dir frames/ --epochs 5 --out tuned.pt
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack train-detector``."""
    p.add_argument("--frames", type=int, default=None,
                   help="rendered training frames (default 200; 0 when fine-tuning)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--out", required=True, help="model file (.pt)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rendering, the weights and the batches")
    p.add_argument("--resume", action="store_true", help="continue from <out>.ckpt")
    p.add_argument("--experiment", default=None,
                   help="experiment JSON or preset name to render (default: mixture)")
    real = p.add_argument_group("fine-tuning on hand-corrected real frames")
    real.add_argument("--finetune", default=None, metavar="EXP.h5",
                      help="experiment file whose /rods (or /detections/<cam>) are marked corrected")
    real.add_argument("--csv", default=None, metavar="CSV",
                      help="hand-corrected rods: a CSV with frame,color,x1,y1,x2,y2 or a ParticleTracking "
                           "rods_df_<colour>.csv file or folder")
    real.add_argument("--frames-dir", dest="frames_dir", default=None,
                      help="folder of the real frames (numbered images) the labels refer to")
    real.add_argument("--cam", default=None, help="camera of the labels (--finetune: required; CSV: the first)")
    real.add_argument("--frames-range", dest="frame_range", default=None, metavar="A:B",
                      help="labelled frames to use (B exclusive)")
    real.add_argument("--palette", default=None, metavar="P.json",
                      help="the learned palette whose frame of the reference rods the labels are in (rodtrack palette "
                           "learn): they are mapped back to the image's frame for training, and the model's ends "
                           "are mapped into it again when it detects with that palette")
    real.add_argument("--init", default=None, help="model to start from (default with real frames: the shipped one)")
    t = p.add_argument_group("training")
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--crop", type=int, default=160, help="crop side, px (multiple of 32)")
    t.add_argument("--crops-per-frame", dest="crops_per_frame", type=int, default=8)
    t.add_argument("--lr", type=float, default=None, help="peak learning rate (default 3e-3; 1e-3 fine-tuning)")
    t.add_argument("--threads", type=int, default=None,
                   help="torch threads (on a busy shared CPU 1 is often fastest)")
    t.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda")
    t.add_argument("--cache", default=None, help="folder that keeps the rendered frames between runs")
    t.add_argument("--eval-frames", dest="eval_frames", type=int, default=4,
                   help="held-out rendered frames to measure the model on (0: none)")


def frame_metrics(frames: Any, dets: Any, *, tracked: Any) -> Any:
    """`tracker.evaluate.detection_metrics` of per-frame detection tables against rendered frames with truth.

    Parameters
    ----------
    frames : sequence of `detect.keypoint.data` frames
        Each with cls (N,), p1, p2 (N, 2) px and visible (N,) of its rods; frame k is numbered k.
    dets : sequence of Table
        The detections of each frame (columns of /detections without `frame`).
    tracked : sequence of bool
        Which palette colours are scored.
    """
    import numpy as np

    from tracker.evaluate import detection_metrics
    from tracker.store import Table

    truth, det = [], []
    for k, (f, d) in enumerate(zip(frames, dets, strict=True)):
        truth.append(Table({"frame": np.full(len(f.cls), k, np.int32), "color": f.cls.astype(np.int16),
                            "x1": f.p1[:, 0], "y1": f.p1[:, 1], "x2": f.p2[:, 0], "y2": f.p2[:, 1],
                            "visible": f.visible.astype(np.float32)}))
        d = d.copy()
        d["frame"] = np.full(len(d), k, np.int32)
        det.append(d)
    return detection_metrics(Table.concat(truth), Table.concat(det), tracked=tracked)


def heldout_metrics(model: Any, experiment: Any, *, frames: int = 4, seed: int = 0, cache: str | None = None,
                    workers: int = 1, device: str | None = None, quiet: bool = True) -> dict[str, Any]:
    """`tracker.evaluate.detection_metrics` of `model` on rendered frames of the held-out seed stream.

    Returns
    -------
    dict
        recall, precision, err_median, err_p95 (px), n_truth, n_detections, n_matched, frames, seed.
    """
    import dataclasses

    from detect.keypoint.data import render_frames
    from detect.keypoint.infer import detect_frames_keypoint

    test = render_frames(experiment, frames=frames, seed=seed, split="test", workers=workers, cache=cache,
                         quiet=quiet)
    dets = detect_frames_keypoint([f.image for f in test], palette=experiment.palette, model=model, device=device)
    m = frame_metrics(test, dets, tracked=experiment.palette.tracked)
    out = {k: (float(v) if isinstance(v, float) else v) for k, v in dataclasses.asdict(m).items()}
    out.update(frames=frames, seed=seed, split="test")
    return out


def _experiment(arg: str | None):
    from tracker.config import PRESETS, load_experiment, preset

    if arg is None:
        return preset("mixture")
    if arg in PRESETS:
        return preset(arg)
    return load_experiment(arg)


def _particletracking_labels(path: Path, frames: dict, classes: list[str], cam: str | None, rng):
    import numpy as np

    from detect.keypoint.data import TrainingDataError, labels_from_columns
    from tracker.interop import read_rods_csv

    files = [path] if path.is_file() else sorted(path.glob("rods_df_*.csv"))
    if not files:
        raise TrainingDataError(f"{path}: no rods_df_<colour>.csv files")
    frame, color, p1, p2 = [], [], [], []
    for f in files:
        colour = f.stem[len("rods_df_"):] if f.stem.startswith("rods_df_") else ""
        if not colour:
            raise TrainingDataError(f"{f}: cannot tell the colour from the file name (rods_df_<colour>.csv)")
        cams, c = read_rods_csv(f)
        use = cam or cams[0]
        if use not in cams:
            raise TrainingDataError(f"{f}: no columns for camera '{use}' (cameras: {', '.join(cams)})")
        xy = np.column_stack([c[f"{k}_{use}"] for k in ("x1", "y1", "x2", "y2")])
        ok = np.all(np.isfinite(xy), axis=1) & ~np.all(xy == -1, axis=1)  # -1: not seen in this camera
        if f"seen_{use}" in c:
            ok &= c[f"seen_{use}"] != 0
        frame.append(c["frame"][ok])
        color += [colour] * int(ok.sum())
        p1.append(xy[ok, :2])
        p2.append(xy[ok, 2:])
    return labels_from_columns(np.concatenate(frame), color, np.concatenate(p1), np.concatenate(p2), frames,
                               classes=classes, frame_range=rng, source=str(path))


def _check_sources(args: argparse.Namespace) -> bool:
    """Check the fine-tuning options before anything is loaded; whether there are real frames."""
    if args.finetune and args.csv:
        raise ValueError("--finetune and --csv: give one source of hand-corrected rods")
    if not (args.finetune or args.csv):
        return False
    source = Path(args.finetune or args.csv)
    if not source.exists():
        raise FileNotFoundError(f"{source}: {'experiment file' if args.finetune else 'CSV file or folder'} not found")
    if not args.frames_dir:
        raise ValueError("--frames-dir: the folder of the real frames is needed with --finetune or --csv")
    return True


def _real_frames(args: argparse.Namespace, classes: list[str]) -> list:
    import csv

    from detect.keypoint.data import labels_from_experiment, labels_from_rods_csv, read_frame_folder
    from tracker.commands._common import frame_range

    if not _check_sources(args):
        return []
    frames = read_frame_folder(args.frames_dir)
    rng = frame_range(args.frame_range)
    if args.finetune:
        if not args.cam:
            raise ValueError("--cam: name the camera whose detections are the labels")
        return labels_from_experiment(args.finetune, frames, cam=args.cam, classes=classes, frame_range=rng)
    path = Path(args.csv)
    if path.is_file():
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                header = next(csv.reader(fh), [])
        except (UnicodeDecodeError, csv.Error) as exc:
            raise ValueError(f"{path}: not a CSV file ({exc})") from None
        if not header:
            raise ValueError(f"{path}: empty file")
        if "color" in header:
            return labels_from_rods_csv(path, frames, classes=classes, frame_range=rng)
    return _particletracking_labels(path, frames, classes, args.cam, rng)


def _to_image_frame(real: list, palette_path: str) -> list:
    """The labels of hand-corrected frames mapped from the reference rods' frame of a learned palette
    (`tracker.commands._common.palette_frame`: p_ref = L p + shift) back to the image's.
    """
    import dataclasses

    import numpy as np

    from tracker.commands._common import existing_file, palette_frame
    from tracker.config import load_palette

    ref = palette_frame(load_palette(existing_file(palette_path, "palette")), palette_path)
    linear, shift = ref.linear, ref.shift
    inv = np.linalg.inv(linear)
    return [dataclasses.replace(f, p1=(f.p1 - shift) @ inv.T, p2=(f.p2 - shift) @ inv.T) for f in real]


def _command_line(args: argparse.Namespace) -> str:
    """The command with the options as parsed (recorded in the model file)."""
    skip = {"_module", "_name", "quiet", "scheduler"}
    parts = ["rodtrack", "train-detector"]
    for k, v in sorted(vars(args).items()):
        if k in skip or v is None or v is False:
            continue
        flag = "--" + {"frames_dir": "frames-dir", "frame_range": "frames-range", "eval_frames": "eval-frames",
                       "crops_per_frame": "crops-per-frame"}.get(k, k)
        parts += [flag] if v is True else [flag, shlex.quote(str(v))]
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack train-detector``."""
    from detect.keypoint import require_torch

    require_torch()
    if args.scheduler:
        raise ValueError("--scheduler: rodtrack train-detector runs on this machine only (use --workers to "
                         "render in parallel)")
    from detect.keypoint.io import SHIPPED_MODEL, load_model
    from detect.keypoint.train import checkpoint_path, train_detector

    for name in ("epochs", "batch", "crop", "crops_per_frame"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.eval_frames < 0:
        raise ValueError(f"--eval-frames: must be >= 0, got {args.eval_frames}")
    if args.resume and not checkpoint_path(args.out).is_file():
        raise FileNotFoundError(f"{checkpoint_path(args.out)}: no checkpoint to resume from")
    tuning = _check_sources(args)
    experiment = _experiment(args.experiment)
    init = args.init if args.init else (SHIPPED_MODEL if tuning else None)
    classes = load_model(init).classes if init is not None else experiment.palette.names
    real = _real_frames(args, classes)
    labels = "reference" if real else "image"
    if args.palette:
        if not tuning:
            raise ValueError("--palette: only with hand-corrected rods (--csv or --finetune)")
        real = _to_image_frame(real, args.palette)
        labels = "image"
    frames = args.frames if args.frames is not None else (0 if tuning else 200)
    if frames < 0:
        raise ValueError(f"--frames: must be >= 0, got {frames}")
    command = _command_line(args)

    def evaluate(model):
        return heldout_metrics(model, experiment, frames=args.eval_frames, seed=args.seed, cache=args.cache,
                               workers=args.workers, device=args.device, quiet=args.quiet)

    model = train_detector(args.out, experiment=experiment, frames=frames, epochs=args.epochs, seed=args.seed,
                           real=real, init=init, resume=args.resume, cache=args.cache, workers=args.workers,
                           lr=args.lr, batch=args.batch, crop=args.crop, crops_per_frame=args.crops_per_frame,
                           threads=args.threads, device=args.device,
                           evaluate=evaluate if args.eval_frames and frames else None,
                           command=command, labels=labels, quiet=args.quiet)
    if not args.quiet:
        tr = model.training
        print(f"{args.out}: {len(model.classes)} classes, {tr.get('rendered_frames')} rendered + "
              f"{tr.get('real_frames')} real frames, {tr.get('steps')} steps in {tr.get('seconds')} s "
              f"(rendering {tr.get('render_seconds')} s), final loss {tr.get('final_loss'):.4f}")
        h = tr.get("heldout")
        if h:
            print(f"held-out ({h['frames']} rendered frames): recall {h['recall']:.3f}, precision "
                  f"{h['precision']:.3f}, endpoint error median {h['err_median']:.2f} px, "
                  f"95th percentile {h['err_p95']:.2f} px")
    return 0
