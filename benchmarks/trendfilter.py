"""Speed of the trend filter: cvxpy + Clarabel against the fast numba solvers, and the whole fit stage.

Rows (CPU time of this process, median of repeats, the cvxpy and fast calls of a row interleaved so that both
see the same load, the garbage collector run before each call and off during it; the machine is shared, so
compare rows of one run; the fit-stage rows give wall time and, for one worker, the CPU time of this process,
i.e. the wall time on an idle core):

1. one solve of the weighted vector l1 trend filter on a 900-frame 3D trajectory (noise units, λ = 8):
   cvxpy + Clarabel (problem compiled once, then re-solved), the fast active-set solver, and the full-size
   interior-point kernel; with the relative objective gap to cvxpy and whether the kink sets agree;
2. a whole reweighted fit (`fit_trend`: noise estimate, reweighting until the kinks are stable, polishing)
   of the same trajectory, cvxpy against fast, in ``--rounds`` rounds of ``--repeats`` interleaved calls: the
   table gives the medians of all calls, the line below it the speed-up of each round and their range;
   ``--seeds N`` adds the fit of the stand-in trajectories of seeds 2 … N (the speed-up depends on the
   trajectory: the active set's restricted problems fall back to the interior point more often on some);
3. the fit stage (`tracker.fit.fit_rods`: centre + angular velocity + collisions) of 96 tracked rods over
   920 frames (a 9.2 s drop at 100 fps), wall-clock, with 1 and 2 worker processes.

The trajectories are piecewise-linear stand-ins with rotation (constant ω between kinks), 0.2 mm endpoint
noise and a kink every ~12 frames (every ~4 frames during the first 2 s, the excitation); ``--dem FILE``
times row 3 on the tracked rods of a simulated experiment file (truth states turned into noisy /rods).

Run: ``python benchmarks/trendfilter.py [--repeats N] [--rounds R] [--seeds N] [--dem sim.h5 | --no-stage]``.
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from tracker import trendfilter as tf  # noqa: E402
from tracker.config import mixture  # noqa: E402
from tracker.fit import fit_rods  # noqa: E402
from tracker.store import Table  # noqa: E402


def _rotate(u: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    ang = np.linalg.norm(w) * dt
    if ang == 0:
        return u
    k = w / np.linalg.norm(w)
    return u * np.cos(ang) + np.cross(k, u) * np.sin(ang) + k * np.dot(k, u) * (1 - np.cos(ang))


def standin_track(n_frames: int, seed: int, *, fps: float = 100.0, heat_frames: int = 200,
                  noise: float = 2e-4, ell: float = 0.01):
    """One rod: piecewise-constant v and ω (ω ⊥ axis) with kinks at random sub-frame times.

    Returns frames, p1, p2 (m) with endpoint noise, and the true centre velocity per frame.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / fps
    t_k = []
    t = 0.0
    while t < n_frames:
        rate = 0.25 if t < heat_frames else 0.08
        t += rng.exponential(1 / rate) + 1.5
        t_k.append(t)
    c = rng.uniform(-0.03, 0.03, 3)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    speed = 0.15

    def new_state(u):
        v = rng.normal(size=3) * speed / np.sqrt(3)
        w = np.cross(u, rng.normal(size=3)) * 15.0
        return v, w

    v, w = new_state(u)
    centres = np.empty((n_frames, 3))
    axes = np.empty((n_frames, 3))
    vel = np.empty((n_frames, 3))
    ki = 0
    tcur = 0.0
    for f in range(n_frames):
        # advance from tcur to f, switching state at kinks
        while ki < len(t_k) and t_k[ki] <= f:
            step = (t_k[ki] - tcur) * dt
            c = c + v * step
            u = _rotate(u, w, step)
            tcur = t_k[ki]
            ki += 1
            v, w = new_state(u)
        step = (f - tcur) * dt
        c = c + v * step
        u = _rotate(u, w, step)
        tcur = f
        centres[f] = c
        axes[f] = u
        vel[f] = v
    p1 = centres - ell / 2 * axes + rng.normal(size=(n_frames, 3)) * noise
    p2 = centres + ell / 2 * axes + rng.normal(size=(n_frames, 3)) * noise
    return np.arange(n_frames), p1, p2, vel


def standin_rods(n_rods: int, n_frames: int, seed: int = 0) -> Table:
    rows = [standin_track(n_frames, seed * 1000 + i) for i in range(n_rods)]
    return Table({
        "frame": np.concatenate([r[0] for r in rows]),
        "particle": np.concatenate([np.full(n_frames, i) for i in range(n_rods)]),
        "rodtype": np.concatenate([np.full(n_frames, 1 + i % 2) for i in range(n_rods)]),
        "p1": np.concatenate([r[1] for r in rows]),
        "p2": np.concatenate([r[2] for r in rows]),
    })


def dem_rods(path: str) -> tuple[Table, object]:
    from tracker import store

    exp = store.read_experiment(path)
    st = store.read_table(path, "truth/states")
    tracked = np.isin(st["color"], exp.palette.tracked)
    st = st.select(tracked)
    ell = np.array([r.length for r in exp.rod_types])[st["rodtype"] - 1]
    rng = np.random.default_rng(0)
    half = (ell / 2)[:, None] * st["axis"]
    return Table({"frame": st["frame"], "particle": st["particle"], "rodtype": st["rodtype"],
                  "p1": st["center"] - half + rng.normal(size=half.shape) * 2e-4,
                  "p2": st["center"] + half + rng.normal(size=half.shape) * 2e-4}), exp


def cpu(fn, repeats: int) -> tuple[float, object]:
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return statistics.median(times), out


def cpu_samples(fns, repeats: int) -> tuple[list[list[float]], list[object]]:
    """CPU times of several functions called in turn each repeat (a, b, a, b, ...), so that all see the same
    load; the garbage collector runs before each call and is off during it (cvxpy leaves many objects, whose
    collection would otherwise land in whichever call comes next). Returns the times and the last results.
    """
    times: list[list[float]] = [[] for _ in fns]
    outs: list[object] = [None] * len(fns)
    enabled = gc.isenabled()
    try:
        for _ in range(repeats):
            for i, fn in enumerate(fns):
                gc.collect()
                gc.disable()
                t0 = time.process_time()
                outs[i] = fn()
                times[i].append(time.process_time() - t0)
                gc.enable()
    finally:
        if enabled:
            gc.enable()
        else:
            gc.disable()
    return times, outs


def cpu_interleaved(fns, repeats: int) -> list[tuple[float, object]]:
    """`cpu` of several functions, interleaved (`cpu_samples`): median CPU time and last result of each."""
    times, outs = cpu_samples(fns, repeats)
    return [(statistics.median(t), o) for t, o in zip(times, outs, strict=True)]


def ratio_rounds(slow, fast, rounds: int, repeats: int) -> tuple[list[float], list[float], list[float], tuple]:
    """Speed-up of `fast` over `slow` in `rounds` rounds of `repeats` interleaved calls each: per round the
    ratio of the median CPU times, all the samples of both (for the pooled medians) and their last results.
    """
    ratios: list[float] = []
    ts: list[float] = []
    tf_: list[float] = []
    out: tuple = (None, None)
    for _ in range(rounds):
        (a, b), outs = cpu_samples([slow, fast], repeats)
        out = (outs[0], outs[1])
        ratios.append(statistics.median(a) / statistics.median(b))
        ts += a
        tf_ += b
    return ratios, ts, tf_, out


def wall(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def wall_cpu(fn) -> tuple[float, float, object]:
    """Wall time and CPU time of this process (what the run costs on an idle core)."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds of --repeats interleaved calls for the reweighted-fit ratio (its spread)")
    ap.add_argument("--dem", default=None, help="simulated experiment file for the fit-stage row")
    ap.add_argument("--no-stage", action="store_true", help="skip the fit-stage rows")
    ap.add_argument("--seeds", type=int, default=1,
                    help="also time the reweighted fit on stand-in trajectories of seeds 2 … N (one round each)")
    args = ap.parse_args(argv)

    # ---- one 900-frame trajectory, in noise units
    _, p1, p2, _ = standin_track(900, 1)
    y = (p1 + p2) / 2
    sig = tf.noise_level(y)
    yd = (y - y.mean(axis=0)) / sig
    lam = 8.0
    from tracker import _tf_kernels as kern

    tf.trend_filter(yd, lam=lam, solver="fast")              # compile / load the kernels (solvers and the
    tf.fit_trend(y, kink_cost=lam, solver="fast")            # polishing, which the cvxpy fit uses as well)
    t_first_cvx, _ = wall(lambda: tf.trend_filter(yd, lam=lam, solver="cvxpy"))

    def pdip():
        x = yd.copy()
        kern.pdip_solve(np.ascontiguousarray(yd), np.ones(900), np.full(898, lam), 2, x, 1e-11, 200)
        return x

    (t_cvx, xc), (t_fast, xf), (t_ip, xi) = cpu_interleaved(
        [lambda: tf.trend_filter(yd, lam=lam, solver="cvxpy"), lambda: tf.trend_filter(yd, lam=lam, solver="fast"),
         pdip], args.repeats)
    oc = tf.objective(yd, xc, lam=lam)
    gap_f = (tf.objective(yd, xf, lam=lam) - oc) / oc
    gap_i = (tf.objective(yd, xi, lam=lam) - oc) / oc
    kc = tf.kink_indices(xc, tol=1e-4)
    same_f = np.array_equal(kc, tf.kink_indices(xf, tol=1e-4))
    same_i = np.array_equal(kc, tf.kink_indices(xi, tol=1e-4))

    # ---- the whole reweighted fit
    # interleaved (cvxpy, fast, cvxpy, fast, ...) so that both see the same load on a shared machine
    ratios, s_cvx, s_fast, (fc, ff) = ratio_rounds(lambda: tf.fit_trend(y, kink_cost=lam, solver="cvxpy"),
                                             lambda: tf.fit_trend(y, kink_cost=lam, solver="fast"),
                                             max(args.rounds, 1), args.repeats)
    t_fit_cvx, t_fit_fast = statistics.median(s_cvx), statistics.median(s_fast)
    same_fit = np.array_equal(fc.raw_kinks, ff.raw_kinks) and np.allclose(fc.knots, ff.knots, atol=1e-6)

    # ---- the same on other stand-in trajectories (the ratio depends on the trajectory)
    per_seed = []
    for seed in range(2, args.seeds + 1):
        _, q1, q2, _ = standin_track(900, seed)
        ys = (q1 + q2) / 2
        (a, b), (gc_, gf) = cpu_samples([lambda ys=ys: tf.fit_trend(ys, kink_cost=lam, solver="cvxpy"),
                                         lambda ys=ys: tf.fit_trend(ys, kink_cost=lam, solver="fast")], args.repeats)
        same = np.array_equal(gc_.raw_kinks, gf.raw_kinks) and np.allclose(gc_.knots, gf.knots, atol=1e-6)
        per_seed.append((seed, statistics.median(a), statistics.median(b), same))

    # ---- the fit stage on a drop
    stage = None
    if args.no_stage:
        pass
    elif args.dem:
        rods, exp = dem_rods(args.dem)
        label = f"DEM file {os.path.basename(args.dem)}"
    else:
        exp = mixture()
        rods = standin_rods(96, 920)
        label = "stand-ins"
    if not args.no_stage:
        n_tracks = len(np.unique(rods["particle"]))
        n_frames = int(rods["frame"].max() - rods["frame"].min() + 1)
        fit_rods(rods.select(rods["particle"] == rods["particle"][0]), exp)   # warm the kernels
        t_stage1, c_stage1, (fit1, coll1) = wall_cpu(lambda: fit_rods(rods, exp, workers=1))
        t_stage2, (fit2, coll2) = wall(lambda: fit_rods(rods, exp, workers=2))
        same_workers = (np.array_equal(fit1["velocity"], fit2["velocity"])
                        and np.array_equal(coll1["frame"], coll2["frame"]))
        stage = (label, n_tracks, n_frames, t_stage1, c_stage1, len(coll1), t_stage2, len(coll2), same_workers)

    print(f"trend filter benchmark (CPU time per call, median of {args.repeats}; cvxpy {t_first_cvx * 1e3:.0f} ms "
          f"for its first call, which compiles the DPP problem)")
    print()
    print("| task | cvxpy + Clarabel | fast | speed-up | objective gap | same kinks |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| one solve, 900 × 3, active set | {t_cvx * 1e3:.1f} ms | {t_fast * 1e3:.2f} ms | "
          f"{t_cvx / t_fast:.0f}× | {gap_f:+.1e} | {same_f} |")
    print(f"| one solve, 900 × 3, interior point (full size) | {t_cvx * 1e3:.1f} ms | {t_ip * 1e3:.2f} ms | "
          f"{t_cvx / t_ip:.0f}× | {gap_i:+.1e} | {same_i} |")
    print(f"| reweighted fit, 900 × 3 ({ff.iterations} iterations, {len(ff.knots)} kinks) | "
          f"{t_fit_cvx * 1e3:.0f} ms | {t_fit_fast * 1e3:.1f} ms | {t_fit_cvx / t_fit_fast:.1f}× | — | {same_fit} |")
    print()
    rr = sorted(ratios)
    print(f"reweighted-fit speed-up per round ({len(ratios)} rounds of {args.repeats} interleaved calls, ratio of "
          f"the medians): {' '.join(f'{r:.1f}' for r in ratios)}; median {statistics.median(rr):.1f}×, "
          f"range {rr[0]:.1f}–{rr[-1]:.1f}×; fast {min(s_fast) * 1e3:.1f}–{max(s_fast) * 1e3:.1f} ms, "
          f"cvxpy {min(s_cvx) * 1e3:.0f}–{max(s_cvx) * 1e3:.0f} ms")
    print()
    if per_seed:
        print("| reweighted fit, other stand-in trajectory | cvxpy + Clarabel | fast | speed-up | same kinks |")
        print("| --- | --- | --- | --- | --- |")
        for seed, a, b, same in per_seed:
            print(f"| seed {seed} | {a * 1e3:.0f} ms | {b * 1e3:.1f} ms | {a / b:.1f}× | {same} |")
        rs = [t_fit_cvx / t_fit_fast] + [a / b for _, a, b, _ in per_seed]
        print(f"(speed-up over seeds 1 … {args.seeds}: median {statistics.median(rs):.1f}×, "
              f"range {min(rs):.1f}–{max(rs):.1f}×)")
        print()
    if stage is not None:
        label, n_tracks, n_frames, t_stage1, c_stage1, n1, t_stage2, n2, same_workers = stage
        print(f"| fit stage ({label}: {n_tracks} rods × {n_frames} frames) | wall time | CPU time | collisions |")
        print("| --- | --- | --- | --- |")
        print(f"| --workers 1 | {t_stage1:.2f} s | {c_stage1:.2f} s | {n1} |")
        print(f"| --workers 2 | {t_stage2:.2f} s | — | {n2} (identical output: {same_workers}) |")
        print()
    print(f"(load average while running: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
