"""Speed and accuracy of linking (tracker.link) on stand-in drops of 96 and 400 tracked rods.

Prints a table: ms per frame of `link_rods` (numba kernels) and of the numpy/scipy reference of the same
algorithm measured in the same run (their ratio is the machine-independent figure), the share of the
repair pass, and IDF1 / identity switches against truth. Target (issue 7): ≤ 1 ms per frame for 96 rods.

With ``--truth sim.h5`` (a drop written by ``rodtrack simulate``) it also links that DEM drop's tracked rods,
projected into the default rig with 3 px of pixel noise and triangulated (``observe_stereo``), with 0, 2 and
5 % of the rods missing, and prints IDF1 (all truth, and the rods reconstructed within the 2 mm gate) and
identity switches, for each observation seed (``--seeds``), linked without the other endpoint pairing of
each rod ("pairings": none), with it offered to the linker (``pairing_alternatives``; "offered": what
``rodtrack track`` does) and with the pairing pass as well ("pass": ``rodtrack track --correct-pairings``).

Run: ``NUMBA_CACHE_DIR=.venv/numba-cache .venv/bin/python benchmarks/link.py [--frames 900] [--quick]
[--truth sim.h5] [--seeds 3 4 5] [--dem-only]``
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from tests.tracker.link_standin import make_drop, make_rig, observe, observe_stereo, rod_lengths  # noqa: E402
from tracker.config import Group, mixture  # noqa: E402
from tracker.evaluate import rod_distance, tracking_metrics, truth_endpoints  # noqa: E402
from tracker.link import STAGE_POP_QUANTILE, STAGE_SPEED_WINDOW, link_rods, pairing_alternatives  # noqa: E402


def experiment(n_tracked: int):
    """The mixture box and palette with `n_tracked` coloured rods (8 colours, half thin, half thick)."""
    base = mixture()
    per = n_tracked // 8
    comp = []
    for k, c in enumerate(base.palette.tracked):
        comp.append(Group(1 if k < 4 else 2, c, per))
    return base.replace(composition=tuple(comp))


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="200 frames, one repeat")
    ap.add_argument("--truth", default=None, help="a DEM drop (rodtrack simulate) to link as well")
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5], help="observation seeds of the DEM drop")
    ap.add_argument("--dem-only", action="store_true", help="only the DEM drop (needs --truth)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[96, 400], help="rods per stand-in drop")
    ap.add_argument("--pairing-penalty", type=float, default=None, help="link_rods pairing_penalty, m")
    args = ap.parse_args()
    frames = 200 if args.quick else args.frames
    repeats = 1 if args.quick else args.repeats
    lengths = rod_lengths(mixture())

    # compile (or load from the numba cache) before timing
    warm = observe(make_drop(experiment(96), n_frames=20, seed=0), lengths, seed=0)[0]
    link_rods(warm, fps=100.0)
    link_rods(warm, fps=100.0, alternatives=(warm["p2"], warm["p1"]))
    if args.dem_only:
        if not args.truth:
            ap.error("--dem-only needs --truth")
        dem_table(args.truth, repeats, args.seeds, args.pairing_penalty)
        return

    rows = []
    for n in args.sizes:
        states = make_drop(experiment(n), n_frames=frames, seed=1)
        for missing in (0.0, 0.05):
            rods, _ = observe(states, lengths, noise=0.3e-3, drop=missing, seed=2)
            t_nb, (linked, summary) = best_of(lambda: link_rods(rods, fps=100.0), repeats)  # noqa: B023
            t_norep, _ = best_of(lambda: link_rods(rods, fps=100.0, repair=False), repeats)  # noqa: B023
            t_np, (ref, _) = best_of(lambda: link_rods(rods, fps=100.0, backend="numpy"), 1)  # noqa: B023
            # the stage's gates for slow tracks (track_experiment, where it offers the other pairings)
            t_sg, (lsg, _) = best_of(lambda: link_rods(rods, fps=100.0, speed_window=STAGE_SPEED_WINDOW,  # noqa: B023
                                                       pop_quantile=STAGE_POP_QUANTILE), repeats)
            msg = tracking_metrics(lsg, states, lengths)
            m = tracking_metrics(linked, states, lengths)
            same = bool(np.array_equal(ref["particle"], linked["particle"]))
            rows.append((n, missing, 1e3 * t_nb / frames, 1e3 * (t_nb - t_norep) / frames, 1e3 * t_np / frames,
                         t_np / t_nb, m.idf1, m.id_switches, summary.n_tracks, summary.swaps_repaired, same,
                         1e3 * t_sg / frames, msg.id_switches))

    print(f"link benchmark: {frames} frames at 100 fps, 0.3 mm endpoint noise, stand-in drops "
          f"(tests/tracker/link_standin.py); {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, best of {repeats}")
    head = ("rods", "missing", "ms/frame", "repair ms/frame", "numpy ref ms/frame", "speed-up", "IDF1",
            "switches", "tracks", "repairs", "same as ref", "stage gates ms/frame", "stage gates switches")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for n, miss, t, rep, tn, ratio, idf1, sw, nt, nrep, same, tsg, swsg in rows:
        print(f"| {n} | {miss:.0%} | {t:.3f} | {rep:.3f} | {tn:.2f} | {ratio:.0f}× | {idf1:.4f} | {sw} | {nt} | "
              f"{nrep} | {'yes' if same else 'NO'} | {tsg:.3f} | {swsg} |")
    print("IDF1 against all truth rows (missing rods count as misses: at 5 % the cap is 0.974).")
    if args.truth:
        dem_table(args.truth, repeats, args.seeds, args.pairing_penalty)


def dem_table(path: str, repeats: int, seeds: list[int], penalty: float | None = None) -> None:
    """Link the tracked rods of a DEM drop after projection, pixel noise and triangulation."""
    from tracker import store

    exp = store.read_experiment(path)
    lengths = rod_lengths(exp)
    states = store.read_table(path, "truth/states")
    states = states.select(np.isin(states["color"], list(exp.palette.tracked)))
    n_frames = len(np.unique(states["frame"]))
    key = states["frame"].astype(np.int64) * 100000 + states["particle"]
    order = np.argsort(key)
    rig = make_rig()
    rows = []
    for seed, missing, aware in ((s, m, a) for s in seeds for m in (0.0, 0.02, 0.05)
                                 for a in ("none", "offered", "pass")):
        rods, dets = observe_stereo(states, lengths, rig=rig, px_noise=3.0, drop=missing, seed=seed)
        alt = pairing_alternatives(rods, dets, rig) if aware != "none" else None
        kw = {"pairing_pass": aware == "pass"}
        if penalty is not None:
            kw["pairing_penalty"] = penalty
        t, (linked, summary) = best_of(lambda: link_rods(rods, fps=exp.fps, alternatives=alt, **kw), repeats)  # noqa: B023
        m = tracking_metrics(linked, states, lengths)
        rk = rods["frame"].astype(np.int64) * 100000 + rods["truth"]
        idx = order[np.searchsorted(key[order], rk)]
        t1, t2 = truth_endpoints(states.select(idx), lengths)
        good = rod_distance(rods["p1"], rods["p2"], t1, t2) <= 2e-3
        truth_good = states.select(np.isin(key, rk[good]))
        mg = tracking_metrics(linked.select(good), truth_good, lengths)
        t_ = rods.sort("truth", "frame")
        n_gaps = int(np.sum((t_["truth"][1:] == t_["truth"][:-1]) & (np.diff(t_["frame"]) > 1)))
        rows.append((seed, missing, aware, 1e3 * t / n_frames, m.idf1, mg.idf1, m.id_switches, summary.n_tracks,
                     summary.gaps_closed, n_gaps, summary.swaps_repaired, summary.pairings_corrected,
                     float(np.mean(~good))))
    print()
    print(f"DEM drop {path}: {len(np.unique(states['particle']))} tracked rods, {n_frames} frames, 3 px pixel noise, "
          "triangulated (observe_stereo)")
    head = ("seed", "missing", "pairings", "ms/frame", "IDF1 all", "IDF1 well-reconstructed", "switches",
            "tracks", "gaps closed", "gaps", "repairs", "pairings corrected", "rows > 2 mm off")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for seed, miss, aware, t, idf1, idf1g, sw, nt, gc, ng, rep, pc, bad in rows:
        print(f"| {seed} | {miss:.0%} | {aware} | {t:.3f} | {idf1:.4f} | {idf1g:.4f} | {sw} | "
              f"{nt} | {gc} | {ng} | {rep} | {pc} | {bad:.2%} |", flush=True)


if __name__ == "__main__":
    main()
