"""``rodtrack analyze``: energies, Haff fits, collision statistics, figures and the HTML report."""

from __future__ import annotations

import argparse

from tracker.commands._common import existing_file

HELP = "energies, Haff fits, collision statistics, figures and the HTML report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack analyze``."""
    p.add_argument("exp", help="experiment file with /fit (or /truth with --truth)")
    p.add_argument("--report", required=True, help="report folder (report.html, analysis.json, figures/)")
    p.add_argument("--truth", action="store_true", help="analyse the simulator's truth tables")
    p.add_argument("--tracked-only", action="store_true",
                   help="with --truth: only the rods of tracked colours (what the cameras see)")
    p.add_argument("--t-min", type=float, default=0.2, metavar="S",
                   help="fit Haff's law and the collision counts for t > S (s after the start of cooling)")
    p.add_argument("--t-max", type=float, default=None, metavar="S", help="and for t <= S")
    p.add_argument("--bootstrap", type=int, default=200, metavar="B",
                   help="bootstrap resamplings of the particles for the errors (0: fit covariance only)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--bin-width", type=float, default=0.5, metavar="S", help="time bins of the collision frequency, s")
    p.add_argument("--min-track-time", type=float, default=0.1, metavar="S",
                   help="leave out measured tracks seen (3D rods) for S seconds or less (mostly ghosts: wrong stereo "
                        "pairs followed for a few frames); 0: keep all")


def _summary_lines(summary: dict) -> list[str]:
    def f(v, d=4):
        return "–" if v is None else f"{v:.{d}g}"

    lines = [f"{'component':<10} {'energy':<6} {'tau (s)':>18} {'E0 (nJ)':>20}"]
    for c in summary["components"]:
        for kind, fit in c["haff"].items():
            if not fit["ok"]:
                lines.append(f"{c['name']:<10} {kind:<6} {'no fit: ' + fit['message']}")
                continue
            tau_e = fit["tau_boot"] if fit["tau_boot"] is not None else fit["tau_err"]
            e0_e = fit["e0_boot"] if fit["e0_boot"] is not None else fit["e0_err"]
            tau = f"{f(fit['tau'])} ± {f(tau_e, 2)}"
            e0 = f"{f(fit['e0'] * 1e9)} ± {f(None if e0_e is None else e0_e * 1e9, 2)}"
            lines.append(f"{c['name']:<10} {kind:<6} {tau:>18} {e0:>20}")
    for kind, lab in (("total", "E1/E2"), ("trans", "E_T1/E_T2"), ("rot", "E_R1/E_R2")):
        r = summary["ratios"].get(kind)
        if r:
            lines.append(f"{lab:<10} {f(r['mean'])} ± {f(r['mean_err'], 2)} (mean over the cooling window)")
    return lines


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack analyze``."""
    from tracker.analysis import analyze_file
    from tracker.report import write_report

    path = existing_file(args.exp, "experiment file")
    if args.bootstrap < 0:
        raise ValueError(f"--bootstrap must be >= 0, got {args.bootstrap}")
    if args.tracked_only and not args.truth:
        raise ValueError("--tracked-only applies to --truth only")
    ana = analyze_file(path, truth=args.truth, t_min=args.t_min, t_max=args.t_max, n_boot=args.bootstrap,
                       seed=args.seed, tracked_only=args.tracked_only, bin_width=args.bin_width,
                       min_track_time=args.min_track_time)
    summary = ana.to_dict()
    page = write_report(summary, args.report)
    if not args.quiet:
        print("\n".join(_summary_lines(summary)))
        for note in summary["notes"]:
            print(f"note: {note}")
        print(f"report: {page}")
    return 0
