"""``rodtrack reconstruct``: triangulate and stereo-match the detections into 3D rods."""

from __future__ import annotations

import argparse

from tracker.commands._common import existing_file

HELP = "triangulate and stereo-match the detections into 3D rods"
DESCRIPTION = """\
Stereo-match the 2D rods of two cameras (/detections/<cam>) frame by frame and colour by colour, triangulate
them and write /rods (particle = -1) and /calibration. Rods seen by one camera only are kept with det = -1
for the other camera and NaN endpoints; rods one view shows shortened are matched on the end both views agree
on. The previous frame's 3D rods resolve ambiguous matches (rods lying close to an epipolar plane; --no-joint:
each frame on its own). Accepts native, ParticleTracking and OpenCV calibrations;
--world maps a ParticleTracking (camera-1 frame) calibration into the experiment frame."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack reconstruct``."""
    p.add_argument("exp", help="experiment file with /detections")
    p.add_argument("--calib", required=True, help="calibration (native, ParticleTracking or OpenCV)")
    p.add_argument("--world", default=None, help="ParticleTracking world transform JSON")
    p.add_argument("--cams", default=None, help="cameras to use, e.g. cam1,cam2")
    p.add_argument("--joint", action=argparse.BooleanOptionalAction, default=True,
                   help="use the previous frame's 3D rods to resolve ambiguous matches (--no-joint: each frame "
                        "on its own)")
    p.add_argument("--force", action="store_true", help="replace hand-corrected /rods")
    p.add_argument("--gate", type=float, default=6.0, metavar="PX",
                   help="epipolar gate per endpoint (Sampson distance, ideal px)")
    p.add_argument("--no-match-cost", type=float, default=40.0, metavar="PX",
                   help="cost of leaving a pair of rods unmatched (px of summed reprojection error)")
    p.add_argument("--two-ends-only", action="store_true",
                   help="match only rods whose two views agree on both ends (no one-end pass for a view "
                        "shortened by an occluding rod)")
    p.add_argument("--image-size", default=None, metavar="WxH",
                   help="image size for calibration formats that do not store it (default 1280x960)")


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    w, sep, h = text.lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        size = None
    if not sep or size is None or min(size) <= 0:
        raise ValueError(f"--image-size: expected WxH with positive integers, got {text!r}")
    return size


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack reconstruct``."""
    from reconstruct.camera import load_calibration
    from reconstruct.match import MatchOptions, reconstruct_experiment

    exp = existing_file(args.exp, "experiment file")
    calib = existing_file(args.calib, "calibration file")
    cams = [c.strip() for c in args.cams.split(",")] if args.cams else None
    if cams is not None and len(cams) != 2:
        raise ValueError(f"--cams: expected two camera names separated by a comma, got {args.cams!r}")
    world = str(existing_file(args.world, "world transform")) if args.world else None
    rig = load_calibration(calib, world=world, size=_size(args.image_size))
    options = MatchOptions(gate_px=args.gate, no_match_cost=args.no_match_cost, one_end=not args.two_ends_only)
    attrs = {"source": str(calib), "world": world or "", "units": "m"}
    rods = reconstruct_experiment(exp, rig, cams=cams, joint=args.joint, options=options, workers=args.workers,
                                  scheduler=args.scheduler, force=args.force, quiet=args.quiet,
                                  calibration_attrs=attrs)
    if not args.quiet:
        import numpy as np

        a = rods.attrs
        err = rods["reproj_err"][np.isfinite(rods["reproj_err"])]
        med = f"{np.median(err):.2f} px" if len(err) else "n/a"
        print(f"rodtrack reconstruct: {exp}: {a['n_frames']} frames, {a['n_matched']} rods in 3D "
              f"({a['n_one_end']} matched on one end), "
              f"{a['n_single_view']} seen by one camera only; median reprojection error {med} "
              f"({', '.join(a['cameras'])}{', joint' if args.joint else ''}; {a['elapsed_s']:.1f} s)")
    return 0
