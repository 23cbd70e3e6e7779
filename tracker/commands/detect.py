"""``rodtrack detect``: detect rods in one camera's frames (a folder of images or a video)."""

from __future__ import annotations

import argparse
import importlib.util
import sys

from tracker.commands._common import check_palette, existing_file, frame_range

HELP = "detect rods in one camera's frames (a folder of images or a video)"
DESCRIPTION = """\
Detect the rods of one camera's frames and write /detections/<cam> of an experiment file (created when
missing, from --experiment or the mixture preset, with --palette). The colour detector labels pixels with
the palette's colour models (learned ones from `rodtrack palette learn`, or defaults around each colour's
rgb), splits crossing and touching rods, joins rods cut by an occluder and refines the ends to sub-pixel
accuracy; see docs/detection.md. Hand-corrected detections are kept unless --force."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack detect``."""
    p.add_argument("frames", help="folder of numbered images (png/jpg) or a video file (mp4/avi)")
    p.add_argument("--cam", required=True, help="camera name (cam1, cam2, …)")
    p.add_argument("--out", required=True, help="experiment file (.h5), created when missing")
    p.add_argument("--method", choices=("color", "keypoint"), default="color")
    p.add_argument("--palette", default=None, help="palette JSON (default: the experiment's)")
    p.add_argument("--experiment", default=None, help="experiment JSON for a new file (default: mixture)")
    p.add_argument("--model", default=None, help="keypoint model (.pt); default: the shipped one")
    p.add_argument("--expected", type=int, default=None, metavar="N", help="keep the N best rods per colour")
    p.add_argument("--frames-range", dest="frame_range", default=None, metavar="A:B", help="frame range")
    p.add_argument("--force", action="store_true", help="replace hand-corrected detections")
    p.add_argument("--min-length", type=float, default=12.0, metavar="PX", help="shortest rod reported")
    p.add_argument("--max-length", type=float, default=None, metavar="PX",
                   help="longest rod (longer pieces are cut); default: the palette's learned value, else none")
    p.add_argument("--tips", action="store_true",
                   help="report the projected tips of the capsules (the renderer's truth) instead of the "
                        "silhouette's ends")


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack detect``."""
    from pathlib import Path

    from detect.stage import detect_experiment
    from tracker.config import load_experiment, load_palette

    if args.expected is not None and args.expected < 1:
        raise ValueError(f"--expected: must be >= 1, got {args.expected}")
    if args.method == "keypoint" and importlib.util.find_spec("detect.keypoint.infer") is None:
        print("rodtrack detect: the keypoint detector (detect.keypoint) is not built yet; use --method color",
              file=sys.stderr)
        return 2
    palette = load_palette(existing_file(args.palette, "palette")) if args.palette else None
    if palette is not None:
        check_palette(palette, args.palette)
    experiment = load_experiment(existing_file(args.experiment, "experiment")) if args.experiment else None
    if experiment is not None and Path(args.out).exists():
        raise ValueError(f"--experiment: {args.out} exists already and has its experiment (/config)")
    kw = {}
    if args.method == "keypoint":
        kw["keypoint_options"] = {"model": args.model, "expected": args.expected}
    else:
        kw.update(expected=args.expected, min_length=args.min_length, max_length=args.max_length, tips=args.tips)
    table = detect_experiment(args.frames, cam=args.cam, out=args.out, palette=palette, experiment=experiment,
                              frame_range=frame_range(args.frame_range), force=args.force, workers=args.workers,
                              scheduler=args.scheduler, quiet=args.quiet, method=args.method, **kw)
    if not args.quiet:
        a = table.attrs
        n = max(int(a.get("n_frames", 0)), 1)
        rate = a["n_frames"] / a["elapsed_s"] if a.get("elapsed_s") else float("nan")
        print(f"rodtrack detect: {args.out}: /detections/{args.cam}: {a['n_frames']} frames, {len(table)} rods "
              f"({len(table) / n:.1f} per frame), {rate:.1f} frames/s ({args.method})")
    return 0
