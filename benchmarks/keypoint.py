"""Speed and accuracy of the keypoint detector at 1280 × 960, beside the colour detector (issue 11: >= 5 frames/s).

Renders held-out frames of the mixture preset (the "test" seed stream, never used in training), then per
detector: the best-of-N frames per second (wall clock, one process) and the accuracy of
`tracker.evaluate.detection_metrics` on the same frames (recall, precision, median and 95th-percentile
endpoint error of the matched rods, px). The keypoint detector is timed with 1 and 2 torch threads and with
batches of 1 and 4 frames, its network alone too, and (1 thread, batch 1) without the colour check (the
earlier defaults: threshold 0.3, no check of the rods' colours against the palette's colour model and no
ends moved along the rod), without the image refinement (neither across nor along the rod), and with the
earlier decoding (threshold 0.3, ends snapped within 6 px to end peaks >= 0.3, no refinement, no colour
check). The reference row (sorting 2·10⁶ floats with numpy) is measured in the same run: on a shared
machine compare ratios to it, not absolute times.

Usage:  python benchmarks/keypoint.py [--frames 4] [--repeat 3] [--model detect/keypoint/model_v1.pt]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

# run as a script: benchmarks/ must not shadow the packages
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import torch  # noqa: E402

from detect.color import detect_rods  # noqa: E402
from detect.keypoint.data import render_frames  # noqa: E402
from detect.keypoint.infer import detect_frames_keypoint, run_network  # noqa: E402
from detect.keypoint.io import load_model  # noqa: E402
from tracker.commands.train_detector import frame_metrics  # noqa: E402
from tracker.config import mixture  # noqa: E402


def best_of(fn, repeat: int) -> tuple[float, float]:
    """Best wall and CPU time of `repeat` calls, s (CPU time: this process, all its threads)."""
    wall, cpu = np.inf, np.inf
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - w)
        cpu = min(cpu, time.process_time() - c)
    return wall, cpu


def metrics(frames, dets, tracked):
    return frame_metrics(frames, dets, tracked=tracked)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4, help="held-out rendered frames")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per row (best of)")
    ap.add_argument("--seed", type=int, default=11, help="seed of the held-out ('test') frames")
    ap.add_argument("--model", default=None, help="model file (default: the shipped one)")
    args = ap.parse_args(argv)

    exp = mixture()
    tracked = exp.palette.tracked
    t0 = time.perf_counter()
    frames = render_frames(exp, frames=args.frames, seed=args.seed, split="test")
    render_s = time.perf_counter() - t0
    images = [f.image for f in frames]
    h, w = images[0].shape[:2]
    n = len(images)
    model = load_model(args.model)
    batch = np.stack(images)

    ref_data = np.random.default_rng(0).random(2_000_000)
    rows: list[tuple[str, tuple[float, float], str]] = []
    ref = best_of(lambda: np.sort(ref_data), 5)
    rows.append(("reference: numpy sort of 2e6 floats", ref, ""))

    old_threads = torch.get_num_threads()
    kp_dets = None
    for threads in sorted({1, min(2, old_threads)}):
        torch.set_num_threads(threads)
        for bs in (1, 4):
            detect_frames_keypoint(images[:bs], palette=exp.palette, model=model, device="cpu", batch_size=bs)
            holder = {}

            def run(bs=bs, holder=holder):
                holder["dets"] = detect_frames_keypoint(images, palette=exp.palette, model=model, device="cpu",
                                                        batch_size=bs)

            t = tuple(v / n for v in best_of(run, args.repeat))
            m = metrics(frames, holder["dets"], tracked)
            kp_dets = holder["dets"]
            rows.append((f"keypoint, {threads} thread(s), batch {bs}", t,
                         f"recall {m.recall:.3f}  precision {m.precision:.3f}  "
                         f"err median {m.err_median:.2f} px  p95 {m.err_p95:.2f} px"))
        t = best_of(lambda: run_network(batch[:1], model=model, device="cpu"), args.repeat)
        rows.append((f"  network alone, {threads} thread(s), 1 frame", t, ""))
        if threads == 1:
            # the decoding without the colour check (the defaults before issue 11's third round), without the
            # refinement on the image, and before the second round: ends snapped within 6 px to end peaks >= 0.3,
            # no refinement of the centre line on the image
            for name, kw in (("  without the colour check (thr 0.3)", {"threshold": 0.3, "color_check": False}),
                             ("  without the image refinement", {"refine": False}),
                             ("  earlier decoding (6 px, 0.3, unrefined)",
                              {"threshold": 0.3, "color_check": False, "refine": False, "snap_radius": 6.0,
                               "end_threshold": 0.3})):
                holder = {}

                def run(holder=holder, kw=kw):
                    holder["dets"] = detect_frames_keypoint(images, palette=exp.palette, model=model, device="cpu",
                                                            batch_size=1, **kw)

                t = tuple(v / n for v in best_of(run, args.repeat))
                m = metrics(frames, holder["dets"], tracked)
                rows.append((name, t, f"recall {m.recall:.3f}  precision {m.precision:.3f}  "
                                      f"err median {m.err_median:.2f} px  p95 {m.err_p95:.2f} px"))
    torch.set_num_threads(old_threads)

    detect_rods(images[0], palette=exp.palette)  # compile and tabulate once
    holder = {}

    def colour():
        holder["dets"] = [detect_rods(im, palette=exp.palette) for im in images]

    t = tuple(v / n for v in best_of(colour, args.repeat))
    m = metrics(frames, holder["dets"], tracked)
    rows.append(("colour detector (detect.color)", t,
                 f"recall {m.recall:.3f}  precision {m.precision:.3f}  "
                 f"err median {m.err_median:.2f} px  p95 {m.err_p95:.2f} px"))
    n_truth = metrics(frames, kp_dets, tracked).n_truth

    print(f"# keypoint detector benchmark: {n} held-out rendered frames {w} x {h} of the mixture "
          f"(seed {args.seed}, 'test' stream; {n_truth} tracked rods to find; rendered in {render_s:.0f} s)")
    print(f"# machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} torch threads by default; model {model.path} "
          f"({sum(p.numel() for p in model.net.parameters())} parameters)")
    print("# wall: elapsed time; cpu: CPU time of this process (on a busy shared machine the wall time is"
          " longer by the share of the cores it did not get)")
    print(f"{'what':<42} {'wall ms':>8} {'frames/s':>9} {'cpu ms':>8} {'frames/cpu-s':>13} {'/ ref':>6}  accuracy")
    for name, (wall, cpu), acc in rows:
        print(f"{name:<42} {1e3 * wall:8.1f} {1 / wall:9.2f} {1e3 * cpu:8.1f} {1 / cpu:13.2f} {wall / ref[0]:6.2f}  "
              f"{acc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
