"""``rodtrack palette``: learn a palette's colour models from frames with known rods."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tracker.commands._common import existing_file, frame_range

HELP = "learn a palette's colour models from frames with known rods"
DESCRIPTION = """\
`rodtrack palette learn FRAMES --csv RODS --out palette.json` fits the colour models of the colour detector
(Gaussian mixtures in CIELAB per colour and for the background), the rods' apparent widths, the longest rod,
the region where rods appear and the offset between detected and reference rods, from a few frames whose
rods are known: hand-corrected rods in a CSV (frame, color, x1, y1, x2, y2 per row, or a ParticleTracking
rods_df_<colour>.csv folder with --cam) or the truth of a simulated drop (--truth sim.h5 --cam cam1). Give
3 or so frames (--frames-range); the result goes to `rodtrack detect --palette`."""

#: A learning frame whose rods' median end offset differs from the frames' median by more than this (px) is
#: named in a warning (the hand rods of real frame 500 are marked 1.7 px shorter at each end than the others).
ODD_FRAME_PX = 1.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack palette``."""
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    learn = sub.add_parser("learn", help="fit colour models from a few frames with known rods")
    learn.add_argument("frames", help="folder of frames")
    src = learn.add_mutually_exclusive_group(required=True)
    src.add_argument("--csv", default=None, help="hand-corrected rods (ParticleTracking CSV folder or file)")
    src.add_argument("--truth", default=None, help="simulated experiment file with /truth/detections")
    learn.add_argument("--cam", default=None, help="camera (for --truth and multi-camera CSV)")
    learn.add_argument("--out", required=True, help="palette JSON to write")
    learn.add_argument("--palette", default=None,
                       help="palette to start from (names, rgb, tracked); default: the simulation's, or the "
                            "CSV's colours with the measured rgb, all tracked")
    learn.add_argument("--frames-range", dest="frame_range", default=None, metavar="A:B",
                       help="frames to learn from (default: every frame with known rods)")
    learn.add_argument("--seed", type=int, default=0, help="seed of the sample subsets and the EM start")
    learn.add_argument("--tips", action="store_true",
                       help="learn for `rodtrack detect --tips` (the capsules' projected tips, as the simulation's "
                            "truth gives them); the rods' aspect ratios come from the simulation, or from "
                            "--experiment")
    learn.add_argument("--experiment", default=None,
                       help="experiment JSON whose rod types give --tips its aspect ratios (with --csv; default: "
                            "the mixture preset)")
    # also after the action (`rodtrack palette learn … --quiet`); SUPPRESS keeps `rodtrack palette --quiet learn`
    learn.add_argument("--quiet", "-q", action="store_true", default=argparse.SUPPRESS,
                       help="no summary line")


def _flat_csv(path: Path) -> dict[int, list[tuple[str, float, float, float, float]]]:
    """Rows of a flat rods CSV by frame: (colour name, x1, y1, x2, y2) (`detect.rods_csv`)."""
    from detect.rods_csv import read_rods_csv

    frame, color, ends = read_rods_csv(path)
    out: dict[int, list] = {}
    for f, c, e in zip(frame.tolist(), color, ends.tolist(), strict=True):
        out.setdefault(f, []).append((c, *e))
    return out


def _particletracking(path: Path, cam: str | None) -> dict[int, list[tuple[str, float, float, float, float]]]:
    """Rows of ParticleTracking rods_df_<colour>.csv files by frame (2D ends of camera `cam`)."""
    import numpy as np

    from tracker.interop import read_rods_csv

    files = sorted(path.glob("rods_df_*.csv")) if path.is_dir() else [path]
    if not files:
        raise ValueError(f"{path}: no rods_df_<colour>.csv files")
    out: dict[int, list] = {}
    for f in files:
        name = f.stem[len("rods_df_"):] if f.stem.startswith("rods_df_") else f.stem
        cams, cols = read_rods_csv(f)
        c = cam or cams[0]
        if c not in cams:
            raise ValueError(f"{f}: no camera '{c}' (has {', '.join(cams)})")
        xy = np.column_stack([cols[f"{k}_{c}"] for k in ("x1", "y1", "x2", "y2")])
        seen = cols.get(f"seen_{c}", np.ones(len(xy), int))
        for fr, row, s in zip(cols["frame"], xy, seen, strict=True):
            if s and np.all(np.isfinite(row)) and np.all(row >= 0):
                out.setdefault(int(fr), []).append((name, *map(float, row)))
    return out


def _read_csv_rods(path: Path, cam: str | None):
    if path.is_dir():
        return _particletracking(path, cam)
    with open(path, encoding="utf-8", errors="replace") as fh:
        header = fh.readline()
    if "x1_" in header:
        return _particletracking(path, cam)
    return _flat_csv(path)


#: How far outside the image (a share of its width and height) a known rod's end may lie: ends hidden past
#: the border are marked a little outside it.
OUTSIDE = 0.1


def _check_inside(rods, shape: tuple[int, ...], where: str, frame: int) -> None:
    """Refuse known rods of one frame whose ends lie far outside its image (another camera's rods, or
    coordinates in another unit): the region and the widths would be learned from them.
    """
    import numpy as np

    h, w = shape[:2]
    x = np.concatenate([np.asarray(rods["x1"], np.float64), np.asarray(rods["x2"], np.float64)])
    y = np.concatenate([np.asarray(rods["y1"], np.float64), np.asarray(rods["y2"], np.float64)])
    # (the readers give finite ends only)
    bad = (x < -OUTSIDE * w) | (x > (1 + OUTSIDE) * w) | (y < -OUTSIDE * h) | (y > (1 + OUTSIDE) * h)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{where}: frame {frame}: a rod's end at ({x[i]:.6g}, {y[i]:.6g}) px lies outside its "
                         f"{w} x {h} px image")


def _aspects(palette, exp) -> list[float]:
    """Per colour of `palette` the aspect ratio of its rods in experiment `exp` (matched by name)."""
    from detect.stage import aspect_ratios
    from tracker.config import ConfigError

    ratios = dict(zip(exp.palette.names, aspect_ratios(exp), strict=True))
    missing = [n for n in palette.names if n not in ratios]
    if missing:
        raise ConfigError(f"--tips: colour(s) {', '.join(missing)} not in the experiment (its colours: "
                          f"{', '.join(exp.palette.names)})")
    return [ratios[n] for n in palette.names]


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack palette``."""
    import numpy as np

    from detect.frames import FrameSource
    from detect.palette_learn import learn_palette
    from tracker import store
    from tracker.config import MEASURED_RGB, Color, ConfigError, Palette, default_palette, load_palette
    from tracker.store import Table

    if args.experiment and not (args.tips and args.csv):
        raise ValueError("--experiment: only with --tips and --csv (with --truth the simulation's experiment is used)")
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"{out}: is a folder (--out names the palette JSON to write)")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: folder not found (for --out {out})")
    src = FrameSource(args.frames, frame_range=frame_range(args.frame_range))
    if src.kind != "images":
        raise ValueError(f"{args.frames}: palette learn needs a folder of numbered images")
    base = load_palette(existing_file(args.palette, "palette")) if args.palette else None
    if base is not None and not base.tracked:
        raise ConfigError(f"{args.palette}: no colour is tracked (nothing to learn)")
    rods: dict[int, Table] = {}
    if args.truth:
        truth = existing_file(args.truth, "simulated experiment file")
        exp = store.read_experiment(truth)
        cam = args.cam or exp.cameras[0]
        t = store.read_table(truth, f"truth/detections/{cam}")
        if "color" not in t:
            _, color = exp.particle_table()
            t["color"] = np.asarray(color)[t["particle"]]
        palette = base or exp.palette
        if base is not None and base.names != exp.palette.names:
            raise ConfigError(f"--palette: its colours differ from the simulation's ({', '.join(exp.palette.names)})")
        for n in np.unique(t["frame"]):
            rods[int(n)] = t.select(t["frame"] == n)
    else:
        path = Path(args.csv)
        if not path.exists():
            raise FileNotFoundError(f"{path}: rods CSV not found")
        by_frame = _read_csv_rods(path, args.cam)
        if not by_frame:
            raise ValueError(f"{path}: no rods")
        names = sorted({r[0] for rows in by_frame.values() for r in rows})
        if base is None:
            order = [c.name for c in default_palette().colors]
            unknown = [n for n in names if n not in MEASURED_RGB]
            if unknown:
                raise ConfigError(f"{path}: unknown colour(s) {', '.join(unknown)}: give --palette with them")
            names = sorted(names, key=lambda n: order.index(n) if n in order else len(order))
            palette = Palette(tuple(Color(n, MEASURED_RGB[n], True) for n in names))
        else:
            palette = base
            unknown = [n for n in names if n not in palette.names]
            if unknown:
                raise ConfigError(f"{path}: colour(s) {', '.join(unknown)} not in the palette {args.palette} (its "
                                  f"colours: {', '.join(palette.names)})")
        for n, rows in by_frame.items():
            idx = [palette.index(r[0]) for r in rows]
            xy = np.array([r[1:] for r in rows], dtype=np.float64).reshape(-1, 4)
            rods[n] = Table({"color": np.asarray(idx, np.int16), "x1": xy[:, 0], "y1": xy[:, 1],
                             "x2": xy[:, 2], "y2": xy[:, 3]})
    aspect = None
    if args.tips:
        from tracker.config import load_experiment, mixture

        if not args.truth:
            exp = load_experiment(existing_file(args.experiment, "experiment")) if args.experiment else mixture()
        aspect = _aspects(palette, exp)
    numbers = [n for n in (src.numbers or []) if n in rods]
    if not numbers:
        raise ValueError(f"{args.frames}: none of its frames has known rods (frames with rods: "
                         f"{min(rods) if rods else '-'}…{max(rods) if rods else '-'})")
    images = [src.read(n) for n in numbers]
    for n, img in zip(numbers, images, strict=True):
        if img.shape != images[0].shape:
            raise ValueError(f"{src.file(n)}: {img.shape[1]} x {img.shape[0]} px, the first learning frame "
                             f"{images[0].shape[1]} x {images[0].shape[0]} px: the frames of one camera")
        if args.csv:
            _check_inside(rods[n], img.shape, args.csv, n)
    learned = learn_palette(images, [rods[n] for n in numbers], palette=palette, seed=args.seed, aspect=aspect)
    learned.extra["learned"]["frame_numbers"] = numbers
    learned.save(args.out)
    offsets = learned.extra["learned"].get("end_offset_by_frame") or []
    if sum(v is not None for v in offsets) >= 2:
        mid = learned.extra["geometry"]["bias_px"]["end"]  # the median of the frames' offsets
        for n, v in zip(numbers, offsets, strict=True):
            if v is not None and abs(v - mid) > ODD_FRAME_PX:
                print(f"rodtrack palette learn: frame {n}: its rods are marked {abs(v):.2f} px "
                      f"{'longer' if v > 0 else 'shorter'} at each end than the detector finds them, the frames' "
                      f"median {abs(mid):.2f} px {'longer' if mid > 0 else 'shorter'}: marked to another "
                      "convention? (the palette's end offset is the frames' median)", file=sys.stderr)
    if not args.quiet:
        info = learned.extra["learned"]
        widths = ", ".join(f"{c.name} {c.extra['width_px']:.1f}" for c in learned.colors if "width_px" in c.extra)
        bias = learned.extra["geometry"].get("bias_px")
        ends = "" if bias is None else (
            f"; the reference rods' ends beyond the detector's (px): {bias['end']:+.2f}"
            + (f", {bias['end_stopped']:+.2f} where a rod stops at an object (from "
               f"{learned.extra['learned']['stopped_ends']} such ends)" if "end_stopped" in bias else ""))
        print(f"rodtrack palette learn: {args.out}: {len(numbers)} frames, {info['rods']} rods; recall on those "
              f"frames {info['recall_on_learning_frames']}; widths (px): {widths}{ends}")
    return 0
