"""``rodtrack track``: link 3D rods into tracks (fills /rods/particle)."""

from __future__ import annotations

import argparse

from tracker.commands._common import add_max_speed, existing_file, max_speed

HELP = "link 3D rods into tracks (fills /rods/particle)"
DESCRIPTION = """\
Link the 3D rods of /rods into tracks, colour by colour: constant-velocity and constant-spin prediction,
symmetric endpoint distance within speed-scaled gates, Hungarian assignment, gap closing over --memory
frames, single-view rods carried along their camera rays, and a repair pass that re-solves the stretches
where two tracks came close. Two-view rods are also offered their other endpoint pairing (with
/calibration and /detections), so that a rod reconstructed in the wrong pairing for frames in a row keeps its
track; --correct-pairings also replaces such rows by the right pairing. Fills /rods/particle (-1 for rods
left unlinked, including tracks shorter than --min-length) and orders each track's endpoints continuously;
prints a summary."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack track``."""
    p.add_argument("exp", help="experiment file with /rods")
    p.add_argument("--memory", type=int, default=30, help="frames a track may be missing")
    add_max_speed(p)
    p.add_argument("--min-length", type=int, default=None, help="shortest track kept, frames (default 3)")
    p.add_argument("--force", action="store_true", help="replace hand-corrected /rods")
    p.add_argument("--correct-pairings", action="store_true",
                   help="replace wrongly paired rows by their other endpoint pairing (pairing pass)")
    p.add_argument("--single-view", action="store_true",
                   help="also link single-view rods along their camera rays (off: false one-view rods steal tracks)")


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack track``."""
    from tracker.link import track_experiment

    exp = existing_file(args.exp, "experiment file")
    summary = track_experiment(exp, memory=args.memory, max_speed=max_speed(args), min_length=args.min_length,
                               force=args.force, correct_pairings=args.correct_pairings,
                               single_view=args.single_view)
    if not args.quiet:
        print(f"rodtrack track: {exp}: {summary}")
    return 0
