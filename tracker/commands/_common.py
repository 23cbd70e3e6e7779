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


def add_max_speed(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The ``--max-speed`` option of ``rodtrack track`` and ``rodtrack process`` (read it with `max_speed`)."""
    parser.add_argument("--max-speed", type=float, default=MAX_SPEED,
                        help="cap of the link gates, m/s: a rod lies at most this x the time since its track's "
                             f"last row (plus 1 mm or so) from the track's prediction (default {MAX_SPEED:g}; "
                             "0: no cap)")


def max_speed(args: argparse.Namespace) -> float | None:
    """The parsed ``--max-speed``: None (no cap) for 0."""
    return args.max_speed or None


def frame_range(text: str | None) -> tuple[int, int | None] | None:
    """Parse ``A:B`` (B exclusive, either side may be empty) into (A, B or None)."""
    if text is None:
        return None
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a else 0
        stop = int(b) if b else None
    except ValueError:
        raise ValueError(f"--frames: expected A:B with integers, got {text!r}") from None
    if not sep:
        stop = start + 1
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"--frames: expected 0 <= A < B, got {text!r}")
    return start, stop
