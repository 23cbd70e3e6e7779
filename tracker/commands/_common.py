"""Helpers shared by the subcommand modules."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: `tracker.link.STAGE_MAX_SPEED`, the tracking stage's gate cap (m/s), as the command line's default (not
#: imported from there: building the parser must not load numpy; tests/tracker/test_link_stage.py holds the
#: two equal).
MAX_SPEED = 1.5


def not_built(name: str, issue: str) -> int:
    """Say in one line that a stage is not built yet and return exit code 2."""
    print(f"rodtrack {name}: the {name} stage is not built yet ({issue})", file=sys.stderr)
    return 2


def existing_file(path: str, what: str) -> Path:
    """`path` as a Path, or a FileNotFoundError naming it and what it should have been."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: {what} not found")
    return p


def check_palette(palette, path: str) -> None:
    """Every field of a palette as the colour detector reads it (colour models, background, widths, region,
    the learned frame), checked before any frame is read; a ConfigError names the palette's file `path`.
    """
    from detect.color import ColorDetector
    from tracker.config import ConfigError

    try:
        ColorDetector(palette)
    except (ConfigError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: {exc}") from None


def palette_frame(palette, path: str):
    """A palette's learned frame of the reference rods (`detect.color.reference_frame`: linear, shift, end,
    tips, end_stopped), its fields checked before any frame is read; a ConfigError names the palette's file `path`.
    """
    from detect.color import reference_frame
    from tracker.config import ConfigError

    try:
        return reference_frame(palette)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def add_max_speed(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The ``--max-speed`` option of ``rodtrack track`` and ``rodtrack process`` (read it with `max_speed`)."""
    parser.add_argument("--max-speed", type=float, default=MAX_SPEED,
                        help="cap of the link gates, m/s: a rod lies at most this x the time since its track's "
                             f"last row (plus 1 mm or so) from the track's prediction (default {MAX_SPEED:g}; "
                             "0: no cap)")


def max_speed(args: argparse.Namespace) -> float | None:
    """The parsed ``--max-speed``: None (no cap) for 0."""
    return args.max_speed or None


def add_match_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The stereo-matching options of ``rodtrack reconstruct`` and ``rodtrack process`` (read --cams with
    `camera_pair` and --image-size with `image_size`).
    """
    parser.add_argument("--world", default=None, help="ParticleTracking world transform JSON")
    parser.add_argument("--cams", default=None, help="the two cameras, camera 1 first, e.g. cam1,cam2")
    parser.add_argument("--joint", action=argparse.BooleanOptionalAction, default=True,
                        help="use the previous frame's 3D rods to resolve ambiguous matches (--no-joint: each "
                             "frame on its own)")
    parser.add_argument("--gate", type=float, default=6.0, metavar="PX",
                        help="epipolar gate per endpoint (Sampson distance, ideal px)")
    parser.add_argument("--no-match-cost", type=float, default=40.0, metavar="PX",
                        help="cost of leaving a pair of rods unmatched (px of summed reprojection error)")
    parser.add_argument("--two-ends-only", action="store_true",
                        help="match only rods whose two views agree on both ends (no one-end pass for a view "
                             "shortened by an occluding rod)")
    parser.add_argument("--image-size", default=None, metavar="WxH",
                        help="image size for calibration formats that do not store it (default 1280x960)")


def camera_pair(text: str | None) -> tuple[str, str] | None:
    """Parse ``--cams`` (two camera names separated by a comma)."""
    if not text:
        return None
    cams = tuple(c.strip() for c in text.split(","))
    if len(cams) != 2:
        raise ValueError(f"--cams: expected two camera names separated by a comma, got {text!r}")
    return cams


def image_size(text: str | None) -> tuple[int, int] | None:
    """Parse ``--image-size`` (``WxH``, positive integers)."""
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


def add_fit_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The fit options of ``rodtrack fit`` and ``rodtrack process`` (read them with `fit_params` and
    `collision_params`).
    """
    parser.add_argument("--solver", choices=("fast", "cvxpy"), default="fast",
                        help="trend-filter solver: numba kernels or the cvxpy + Clarabel reference")
    parser.add_argument("--kink-cost", type=float, default=None,
                        help="cost of a centre kink in noise units (½ χ² it must explain); default 6")
    parser.add_argument("--omega-kink-cost", type=float, default=None,
                        help="cost of an angular-velocity jump in noise units; default 12")
    parser.add_argument("--noise-scale", type=_noise_scale, default=None, metavar="F or FX,FY,FZ",
                        help="factor on each track's noise level from second differences (default 1; times the "
                             "factor measured on the rods' lengths unless --white-noise; /fit's attrs give the "
                             "residual scale, residual_noise_scale)")
    parser.add_argument("--white-noise", action="store_true",
                        help="take the measurement errors as white: no factor on the noise level from the "
                             "persistence of the errors over frames, which is otherwise measured on the rods' "
                             "lengths and applied from 1.3 on")
    parser.add_argument("--max-gap", type=int, default=None,
                        help="longest run of missing frames a track's fit bridges; a longer gap splits it "
                             "(default 10; 0: bridge every gap)")
    parser.add_argument("--jump-ratio", type=float, default=None,
                        help="a frame-to-frame step of a track's centre this many times its steps around it is a "
                             "jump (wrong link, reconstruction error): the track is split there, or the frames "
                             "of a spike are left out (default 8; 0: off)")
    parser.add_argument("--excursion-ratio", type=float, default=None,
                        help="kinks a few frames apart whose velocity changes cancel, this many times faster than "
                             "the rod around them, are a measurement error: left out or split (default 2.5; 0: off)")
    parser.add_argument("--length-tolerance", type=float, default=None,
                        help="rows whose rod length is off the track's median by more than this fraction (and 5 "
                             "robust standard deviations) are left out of the fit (an end found wrong; tracks of "
                             "10 rows or more; default 0.15; 0: off)")
    parser.add_argument("--wall-tol", type=float, default=None,
                        help="largest end-cap gap to a wall for a wall collision, m; default 0.0025")


def _noise_scale(text: str) -> float | tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) not in (1, 3):
        raise argparse.ArgumentTypeError(f"expected a number or three separated by commas, got {text!r}")
    try:
        vals = tuple(float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers, got {text!r}") from None
    return vals[0] if len(vals) == 1 else vals


def fit_params(args: argparse.Namespace):
    """The FitParams of the parsed fit options (the defaults where not given)."""
    from tracker.fit import FitParams

    changes = {k: getattr(args, k) for k in ("kink_cost", "omega_kink_cost", "noise_scale", "max_gap",
                                             "jump_ratio", "excursion_ratio", "length_tolerance")
               if getattr(args, k) is not None}
    return FitParams(solver=args.solver, correlated_noise=not args.white_noise, **changes)


def collision_params(args: argparse.Namespace):
    """The CollisionParams of the parsed fit options."""
    from tracker.collisions import CollisionParams

    return CollisionParams() if args.wall_tol is None else CollisionParams(wall_tol=args.wall_tol)


def frame_range(text: str | None, option: str = "--frames-range") -> tuple[int, int | None] | None:
    """Parse ``A:B`` (B exclusive, either side may be empty) into (A, B or None); errors name `option`."""
    if text is None:
        return None
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a else 0
        stop = int(b) if b else None
    except ValueError:
        raise ValueError(f"{option}: expected A:B with integers, got {text!r}") from None
    if not sep:
        stop = start + 1
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"{option}: expected 0 <= A < B, got {text!r}")
    return start, stop
