"""``rodtrack render``: render a simulated drop as two camera videos with truth detections."""

from __future__ import annotations

import argparse

HELP = "render a simulated drop as two camera videos with truth detections"

DESCRIPTION = """\
Render the rods of a simulated drop (/truth/states of the experiment file) as the two cameras of the
drop-tower rig would film them: numbered images per camera (or one mp4 per camera), the calibration as
native JSON and the truth detections (projected rod tips and visible fractions) into /truth/detections/<cam>
of the experiment file. The result does not depend on --workers.

  rodtrack render sim.h5 --out synth/                  # synth/cam1/000000.jpg …, synth/calibration.json
  rodtrack render sim.h5 --out synth/ --frames 200:300 --format png --workers 2
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack render``."""
    p.add_argument("sim", help="experiment file with /truth (from rodtrack simulate)")
    p.add_argument("--out", required=True, help="output folder: <cam>/000000.png …, calibration.json")
    p.add_argument("--frames", default=None, metavar="A:B", help="frame range (B exclusive)")
    p.add_argument("--format", choices=("png", "jpg", "mp4"), default="jpg")
    p.add_argument("--calib", default=None, help="camera rig (native calibration JSON); default: the mixture rig")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack render``."""
    from pathlib import Path

    from reconstruct.camera import load_calibration
    from simulate.render import render_drop
    from tracker.commands._common import existing_file, frame_range

    if args.scheduler:
        raise ValueError("--scheduler: rodtrack render spreads frames over local processes only (use --workers)")
    sim = existing_file(args.sim, "experiment file")
    frames = frame_range(args.frames, "--frames")
    rig = load_calibration(args.calib) if args.calib else None
    tables = render_drop(sim, args.out, rig=rig, frames=frames, fmt=args.format, workers=args.workers,
                         seed=args.seed, quiet=args.quiet)
    if not args.quiet:
        for cam, t in tables.items():
            first, last, count = t.attrs["rendered_frames"]
            now = t.select((t["frame"] >= first) & (t["frame"] <= last))
            shown = int((now["visible"] >= 0.5).sum())
            print(f"{cam}: {count} frames ({first}…{last}), {shown} rod images with visible >= 0.5 -> {Path(args.out)}")
        print(f"truth: {sim}:/truth/detections/{{{','.join(tables)}}}; "
              f"calibration: {Path(args.out) / 'calibration.json'}")
    return 0
