"""``rodtrack reconstruct``: triangulate and stereo-match the detections into 3D rods."""

from __future__ import annotations

import argparse

from tracker.commands._common import add_match_options, camera_pair, existing_file, image_size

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
    add_match_options(p)
    p.add_argument("--force", action="store_true", help="replace hand-corrected /rods")


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack reconstruct``."""
    from reconstruct.camera import load_calibration
    from reconstruct.match import MatchOptions, reconstruct_experiment

    exp = existing_file(args.exp, "experiment file")
    calib = existing_file(args.calib, "calibration file")
    pair = camera_pair(args.cams)
    cams = list(pair) if pair else None
    world = str(existing_file(args.world, "world transform")) if args.world else None
    rig = load_calibration(calib, world=world, size=image_size(args.image_size))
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
