"""``rodtrack process``: all stages: two cameras' frames to trajectories, collisions and report."""

from __future__ import annotations

import argparse
from typing import Any

from tracker.commands._common import (
    add_fit_options,
    add_match_options,
    add_max_speed,
    camera_pair,
    collision_params,
    existing_file,
    fit_params,
    frame_range,
    image_size,
    max_speed,
)

HELP = "all stages: two cameras' frames to trajectories, collisions and report"
DESCRIPTION = """\
Run every stage on one drop: detect (both cameras) -> reconstruct -> track -> fit -> analyze. A stage whose
output is up to date (same inputs, same options) is skipped, so running the command again after changing
one option redoes only what depends on it. Detection commits its progress to the experiment file as it
goes: after a kill, the same command continues where it stopped. Hand-corrected groups (saved by
`rodtrack gui`) are kept unless --force, and the stages after them run again.

Every option of the single-stage commands is accepted with the same meaning; the one name two stages
share is renamed: `rodtrack detect --min-length PX` is --min-rod-length here (--min-length is the
tracking option, frames).

  rodtrack process synth/cam1 synth/cam2 --calib synth/calibration.json --out exp.h5 --report report/
  rodtrack process cam1.mp4 cam2.mp4 --calib gp34.json --world world.json --out drop7.h5 --joint
  rodtrack process synth/cam1 synth/cam2 --calib synth/calibration.json --out exp.h5 --from track --memory 8
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack process``."""
    p.add_argument("cam1", help="camera 1: image folder or video")
    p.add_argument("cam2", help="camera 2: image folder or video")
    p.add_argument("--calib", required=True, help="calibration (native, ParticleTracking or OpenCV)")
    p.add_argument("--out", required=True, help="experiment file (.h5), created when missing")
    p.add_argument("--report", default=None, help="report folder (default: <out stem>-report beside --out)")
    p.add_argument("--experiment", default=None,
                   help="experiment for a new file: JSON, or an experiment file (.h5) whose /config to use "
                        "(e.g. the simulated sim.h5); default: the mixture preset")
    g = p.add_argument_group("pipeline")
    g.add_argument("--from", dest="start", default=None, metavar="STAGE",
                   help="run from this stage on, even when up to date (detect, reconstruct, track, fit, analyze)")
    g.add_argument("--only", default=None, metavar="STAGE[,STAGE]", help="run only these stages, even when up to date")
    g.add_argument("--force", action="store_true", help="replace hand-corrected groups")
    g.add_argument("--commit-every", dest="commit_every", type=float, default=10.0, metavar="S",
                   help="seconds between commits of the detection's progress")
    g = p.add_argument_group("detect (rodtrack detect)")
    g.add_argument("--method", choices=("color", "keypoint"), default="color")
    g.add_argument("--palette", default=None, help="palette JSON (default: the experiment's)")
    g.add_argument("--model", default=None, help="keypoint model (.pt); default: the shipped one")
    g.add_argument("--expected", type=int, default=None, metavar="N", help="keep the N best rods per colour")
    g.add_argument("--frames-range", dest="frame_range", default=None, metavar="A:B", help="frame range")
    g.add_argument("--min-rod-length", dest="min_rod_length", type=float, default=12.0, metavar="PX",
                   help="shortest rod reported (rodtrack detect --min-length)")
    g.add_argument("--max-length", type=float, default=None, metavar="PX",
                   help="longest rod (longer pieces are cut); default: the palette's learned value, else none")
    g.add_argument("--tips", action="store_true",
                   help="report the projected tips of the capsules instead of the silhouette's ends")
    g = p.add_argument_group("reconstruct (rodtrack reconstruct)")
    add_match_options(g)
    g = p.add_argument_group("track (rodtrack track)")
    g.add_argument("--memory", type=int, default=30, help="frames a track may be missing")
    add_max_speed(g)
    g.add_argument("--min-length", type=int, default=None, help="shortest track kept, frames (default 3)")
    g.add_argument("--correct-pairings", action="store_true",
                   help="replace rods whose endpoint pairing the tracks contradict by the other pairing")
    g.add_argument("--single-view", action="store_true",
                   help="also link single-view rods along their camera rays (off: false one-view rods steal tracks)")
    g = p.add_argument_group("fit (rodtrack fit)")
    add_fit_options(g)
    g = p.add_argument_group("analyze (rodtrack analyze)")
    g.add_argument("--t-min", type=float, default=0.2, metavar="S",
                   help="fit Haff's law and the collision counts for t > S (s after the start of cooling)")
    g.add_argument("--t-max", type=float, default=None, metavar="S", help="and for t <= S")
    g.add_argument("--bootstrap", type=int, default=200, metavar="B",
                   help="bootstrap resamplings of the particles for the errors (0: fit covariance only)")
    g.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    g.add_argument("--bin-width", type=float, default=0.5, metavar="S", help="time bins of the collision frequency, s")
    g.add_argument("--min-track-time", type=float, default=0.1, metavar="S",
                   help="leave out measured tracks seen (3D rods) for S seconds or less (mostly ghosts); 0: keep all")


def _experiment(path: str | None):
    """The experiment of --experiment: a JSON description or the /config of an experiment file."""
    if path is None:
        return None
    from tracker import store
    from tracker.config import load_experiment

    p = existing_file(path, "experiment")
    if p.suffix.lower() in (".h5", ".hdf5"):
        return store.read_experiment(p)
    return load_experiment(p)


def options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of `tracker.pipeline.process` from parsed ``rodtrack process`` options."""
    from tracker.config import load_palette
    from tracker.pipeline import AnalyzeOptions, DetectOptions, ReconstructOptions, TrackOptions

    return {
        "calib": args.calib,
        "out": args.out,
        "report": args.report,
        "experiment": _experiment(args.experiment),
        "palette": load_palette(existing_file(args.palette, "palette")) if args.palette else None,
        "detect": DetectOptions(method=args.method, model=args.model, expected=args.expected,
                                min_length=args.min_rod_length, max_length=args.max_length, tips=args.tips,
                                frame_range=frame_range(args.frame_range)),
        "reconstruct": ReconstructOptions(world=args.world, cams=camera_pair(args.cams), joint=args.joint,
                                          gate=args.gate, no_match_cost=args.no_match_cost,
                                          one_end=not args.two_ends_only,
                                          image_size=image_size(args.image_size)),
        "track": TrackOptions(memory=args.memory, max_speed=max_speed(args), min_length=args.min_length,
                              correct_pairings=args.correct_pairings, single_view=args.single_view),
        "fit": fit_params(args),
        "collisions": collision_params(args),
        "analyze": AnalyzeOptions(t_min=args.t_min, t_max=args.t_max, bootstrap=args.bootstrap, seed=args.seed,
                                  bin_width=args.bin_width, min_track_time=args.min_track_time),
        "start": args.start,
        "only": args.only,
        "force": args.force,
        "commit_interval": args.commit_every,
    }


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack process``."""
    from tracker.pipeline import process

    kw = options_from_args(args)
    result = process(args.cam1, args.cam2, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet, **kw)
    if not args.quiet:
        print(f"rodtrack process: done in {result.seconds:.1f} s: {result.where()}")
    return 0
