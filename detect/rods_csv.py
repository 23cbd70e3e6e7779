"""The flat rods CSV: one known rod of one camera per row, the columns ``frame, color, x1, y1, x2, y2`` (frame
number, colour name, ends in px; more columns allowed), as ../shared/realdata/rods_gp3.csv has them. Read by
`rodtrack palette learn --csv` and `rodtrack train-detector --csv` (hand-corrected rods).
"""

from __future__ import annotations

import csv
import math
import os

import numpy as np

__all__ = ["COLUMNS", "read_rods_csv"]

#: The columns a flat rods CSV must have.
COLUMNS = ("frame", "color", "x1", "y1", "x2", "y2")


def read_rods_csv(path: str | os.PathLike) -> tuple[np.ndarray, list[str], np.ndarray]:
    """The rods of a flat rods CSV: frame (N,) int64, colour names (N,), ends (N, 4) x1, y1, x2, y2 px.

    Raises
    ------
    ValueError
        Naming the file (and the line): not text or not a CSV, a column missing, a cell missing or not a
        number, ends that are not finite (a known rod at an unknown place: its pixels would be learned as the
        background), a row without a colour.
    """
    frames, colors, ends = [], [], []
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (need {', '.join(COLUMNS)})")
            for line, row in enumerate(reader, start=2):
                try:
                    frame = int(row["frame"])
                    vals = [float(row[c]) for c in ("x1", "y1", "x2", "y2")]
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: line {line}: a cell is missing or not a number (frame must be an "
                                     "integer and x1..y2 numbers)") from None
                if not all(math.isfinite(v) for v in vals):
                    raise ValueError(f"{path}: line {line}: x1..y2 must be finite numbers (a rod whose ends are "
                                     "not known belongs in no labelled frame)")
                color = row["color"]
                if not isinstance(color, str) or not color.strip():
                    raise ValueError(f"{path}: line {line}: no colour")
                frames.append(frame)
                colors.append(color.strip())
                ends.append(vals)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a CSV file ({exc})") from None
    return np.array(frames, np.int64), colors, np.array(ends, np.float64).reshape(-1, 4)
