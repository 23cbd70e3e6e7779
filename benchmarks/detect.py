"""Speed and accuracy of the colour detector (issue 5: >= 100 frames/s on the 2-core machine).

Prints one table: frames per second of `detect.stage.detect_frames` (decoding in a background thread with
1 process, or 2 worker processes that decode and detect their own frames) and of the detector alone on
frames in memory, with the accuracy beside it (tracker.evaluate definitions: recall, precision, median and
95th percentile endpoint error), on

- rendered 1280 × 960 frames of the mixture preset (96 tracked and 288 black rods, random states, cam1;
  the renderer's JPEG files, quality 95 as `rodtrack render` writes them: the frames read back are the
  images `render_view` returns), detected with the hand palette and ``aspect`` (the truth's ends are the
  capsules' tips);
- the real frames of ../shared/realdata (when present): a palette learned from frames 500-502 and their
  hand-corrected rods, detection on frames 503-519.

Each set's files are run as many times over as it takes to make a drop's length, `--run-frames` (900: the
8 rendered files 113 times, the 17 real ones 53 times; or `--passes` times), written that many times under
new frame numbers, so that the worker processes' start (forking, the first tasks) is spread over a run as
long as a drop's, as `rodtrack detect` meets it; the accuracy columns count every pass (the same detections
each time). A whole run takes about 5 minutes (28 times the frames of the former default, `--passes 4`).

The reference row is a plain nearest-colour threshold detector (OpenCV connected components and
minimum-area rectangles, `reference_detect`), measured in the same run on the same frames: on a shared
machine compare ratios to it, not absolute rates.

Usage:  python benchmarks/detect.py [--frames 8] [--run-frames 900 | --passes N] [--repeat 2] [--no-real]
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# run as a script: benchmarks/ must not shadow the packages (benchmarks/reconstruct.py vs reconstruct/)
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import cv2  # noqa: E402

from detect.color import ColorDetector  # noqa: E402
from detect.frames import FrameSource  # noqa: E402
from detect.stage import aspect_ratios, detect_frames  # noqa: E402
from tracker.config import Palette  # noqa: E402
from tracker.evaluate import detection_metrics  # noqa: E402
from tracker.store import Table  # noqa: E402

REAL = _HERE.parents[1] / "shared" / "realdata"


def reference_detect(image: np.ndarray, palette: Palette, *, threshold: float = 40.0) -> Table:
    """A plain nearest-colour detector: each pixel takes the nearest palette colour (or the wall) in RGB
    when nearer than `threshold`, connected components of one colour are rods, their ends the ends of
    the minimum-area rectangle's long axis."""
    from tracker.config import BACKGROUND_RGB

    refs = np.array([c.rgb[::-1] for c in palette.colors] + [BACKGROUND_RGB[::-1]], np.float32)
    px = image.reshape(-1, 3).astype(np.float32)
    d2 = ((px[:, None, :] - refs[None]) ** 2).sum(-1)
    lab = np.argmin(d2, axis=1)
    lab[np.min(d2, axis=1) > threshold ** 2] = len(refs) - 1
    lab = lab.reshape(image.shape[:2])
    rows = []
    for k in palette.tracked:
        n, cc, stats, _ = cv2.connectedComponentsWithStats((lab == k).astype(np.uint8), connectivity=8)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] < 40:
                continue
            ys, xs = np.nonzero(cc == i)
            (cx, cy), (w, h), ang = cv2.minAreaRect(np.column_stack([xs, ys]).astype(np.float32))
            if w < h:
                w, h, ang = h, w, ang + 90
            u = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
            rows.append((k, cx - u[0] * w / 2, cy - u[1] * w / 2, cx + u[0] * w / 2, cy + u[1] * w / 2, h))
    a = np.array(rows, dtype=np.float64).reshape(-1, 6)
    return Table({"color": a[:, 0].astype(np.int16), "x1": a[:, 1], "y1": a[:, 2], "x2": a[:, 3], "y2": a[:, 4],
                  "width": a[:, 5], "score": np.ones(len(a))})


def _stack(tables, numbers):
    return Table.concat([Table({"frame": np.full(len(t), n, np.int32), **t.columns})
                         for t, n in zip(tables, numbers, strict=True)])


def _rate(fn, n: int, repeat: int) -> tuple[float, object]:
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return n / best, out


def _passes(files: list[Path], truth: Table, passes: int, folder: Path) -> tuple[list[int], Table]:
    """`files` written `passes` times into `folder` as frames p · len(files) + k, with the truth of each copy
    (`truth` numbered 0 .. len(files) - 1 by position); returns the frame numbers and that truth."""
    folder.mkdir()
    numbers, parts = [], []
    for p in range(passes):
        for k, f in enumerate(files):
            n = p * len(files) + k
            (folder / f"{n:06d}{f.suffix}").write_bytes(f.read_bytes())
            numbers.append(n)
        parts.append(Table({**truth.columns, "frame": (truth["frame"] + p * len(files)).astype(np.int32)}))
    return numbers, Table.concat(parts)


def _rows(name, source, images, numbers, truth, palette, options, repeat, tracked=None):
    """The rows of one set: `images` (decoded, in memory) are frames `numbers` of `source`."""
    det = ColorDetector(palette, **options)
    det(images[0])  # compiled and warm
    out = []
    fps, tables = _rate(lambda: [det(im) for im in images], len(images), repeat)
    out.append((name, "detector, frames in memory", fps, detection_metrics(truth, _stack(tables, numbers),
                                                                            tracked=tracked)))
    for workers in (1, 2):
        fps, t = _rate(lambda w=workers: detect_frames(source, palette=palette, workers=w, **options),
                       len(images), repeat)
        out.append((name, f"detect_frames, {workers} process{'es' if workers > 1 else ''}", fps,
                    detection_metrics(truth, t, tracked=tracked)))
    ref_n = min(len(images), 3)
    fps, tables = _rate(lambda: [reference_detect(im, palette) for im in images[:ref_n]], ref_n, 1)
    out.append((name, "reference: nearest colour", fps,
                detection_metrics(truth.select(np.isin(truth["frame"], numbers[:ref_n])),
                                  _stack(tables, numbers[:ref_n]), tracked=tracked)))
    return out


def _n_passes(files: int, passes: int | None, run_frames: int) -> int:
    """Passes over a set of `files` frames: `passes`, else enough for `run_frames` frames."""
    return passes if passes is not None else max(1, -(-run_frames // files))


def rendered(n_frames: int, passes: int | None, run_frames: int, repeat: int, tmp: Path):
    from dataclasses import replace

    from simulate.render import RenderOptions, _encode_jpeg, random_states, render_view
    from simulate.rig import default_rig
    from tracker.config import mixture

    exp = mixture()
    cam = default_rig(exp)["cam1"]
    folder = tmp / "render"
    folder.mkdir()
    images, truths = [], []
    options = RenderOptions()
    for k in range(n_frames):
        # the renderer's own JPEG file (what `rodtrack render` writes): the frame read back is the image
        # render_view returns, and the decoding the one the pipeline pays
        raw, tr = render_view(exp, random_states(exp, seed=100 + k), cam, seed=100 + k, frame=k,
                              options=replace(options, jpeg_quality=None))
        data = _encode_jpeg(raw, options.jpeg_quality)
        (folder / f"{k:06d}.jpg").write_bytes(data)
        images.append(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
        truths.append(tr)
    passes = _n_passes(n_frames, passes, run_frames)
    numbers, truth = _passes(sorted(folder.iterdir()), Table.concat(truths), passes, tmp / "cam1")
    return _rows("rendered mixture", FrameSource(tmp / "cam1"), images * passes, numbers, truth, exp.palette,
                 {"aspect": aspect_ratios(exp)}, repeat, tracked=exp.palette.tracked)


def real(passes: int | None, run_frames: int, repeat: int, tmp: Path):
    from detect.palette_learn import learn_palette
    from tracker.config import MEASURED_RGB, Color, default_palette

    with open(REAL / "rods_gp3.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    order = [c.name for c in default_palette().colors]
    names = sorted({r["color"] for r in rows}, key=order.index)
    base = Palette(tuple(Color(n, MEASURED_RGB[n], True) for n in names))

    def rods(frames):
        rr = [r for r in rows if int(r["frame"]) in frames]
        return Table({"frame": np.array([int(r["frame"]) for r in rr], np.int32),
                      "color": np.array([base.index(r["color"]) for r in rr], np.int16),
                      **{k: np.array([float(r[k]) for r in rr]) for k in ("x1", "y1", "x2", "y2")},
                      "visible": np.ones(len(rr))})

    src = FrameSource(REAL / "gp3")
    learn = [500, 501, 502]
    t0 = time.perf_counter()
    palette = learn_palette([src.read(n) for n in learn], [rods({n}) for n in learn], palette=base)
    t_learn = time.perf_counter() - t0
    test = FrameSource(REAL / "gp3", frame_range=(503, 520))
    first = list(test.numbers)
    truth = rods(set(first))
    truth = Table({**truth.columns, "frame": np.searchsorted(first, truth["frame"]).astype(np.int32)})
    passes = _n_passes(len(first), passes, run_frames)
    numbers, truth = _passes([test.file(n) for n in first], truth, passes, tmp / "gp3")
    images = [test.read(n) for n in first] * passes
    return _rows("real frames (gp3)", FrameSource(tmp / "gp3"), images, numbers, truth, palette, {}, repeat), \
        t_learn


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8, help="rendered frames")
    runs = ap.add_mutually_exclusive_group()
    runs.add_argument("--run-frames", type=int, default=900,
                      help="frames of one timed run (each set's files that many times over): a drop's length")
    runs.add_argument("--passes", type=int, default=None, help="runs over each set's frames in one timed run")
    ap.add_argument("--repeat", type=int, default=2, help="runs per row (the best is kept)")
    ap.add_argument("--no-real", action="store_true", help="skip the real frames")
    args = ap.parse_args(argv)
    runs = f"{args.passes} passes over each set" if args.passes is not None else f"runs of {args.run_frames} frames"
    print(f"# machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; {args.frames} rendered frames, "
          f"{runs}")
    with tempfile.TemporaryDirectory() as tmp:
        rows = rendered(args.frames, args.passes, args.run_frames, args.repeat, Path(tmp))
        t_learn = None
        if not args.no_real and (REAL / "rods_gp3.csv").is_file():
            more, t_learn = real(args.passes, args.run_frames, args.repeat, Path(tmp))
            rows += more
    print("| frames | run | frames/s | × reference | recall | precision | median px | p95 px |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    ref = {name: fps for name, run, fps, _ in rows if run.startswith("reference")}
    for name, run, fps, m in rows:
        print(f"| {name} | {run} | {fps:.1f} | {fps / ref[name]:.1f} | {m.recall:.3f} | {m.precision:.3f} | "
              f"{m.err_median:.2f} | {m.err_p95:.2f} |")
    if t_learn is not None:
        print(f"\npalette learned from real frames 500-502 in {t_learn:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
