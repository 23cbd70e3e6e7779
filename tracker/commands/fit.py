"""``rodtrack fit``: fit trajectories (trend filtering) and find collisions."""

from __future__ import annotations

import argparse

from tracker.commands._common import add_fit_options, collision_params, existing_file, fit_params

HELP = "fit trajectories (trend filtering) and find collisions"
DESCRIPTION = (
    "Fit every track of the tracked /rods: the centre by weighted vector l1 trend filtering (piecewise linear, "
    "kinks shared by x, y, z, iterative reweighting, sub-frame kink times), the angular velocity from the axis "
    "(piecewise constant), and turn the kinks into wall and particle collisions with partners. Writes /fit and "
    "/collisions atomically."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the options of ``rodtrack fit``."""
    p.add_argument("exp", help="experiment file with tracked /rods")
    add_fit_options(p)
    p.add_argument("--force", action="store_true", help="replace hand-corrected /fit or /collisions")


def run(args: argparse.Namespace) -> int:
    """Run ``rodtrack fit``."""
    from tracker.fit import fit_file

    path = existing_file(args.exp, "experiment file")
    if args.scheduler:
        raise ValueError("--scheduler: rodtrack fit runs on local processes (--workers); Dask is not used here")
    prm, cprm = fit_params(args), collision_params(args)
    summary = fit_file(path, params=prm, collision_params=cprm, workers=args.workers, quiet=args.quiet,
                       force=args.force)
    if not args.quiet:
        print(f"fit: {summary['tracks']} tracks, {summary['rows']} rows, {summary['collisions']} collisions "
              f"({summary['wall']} wall, {summary['particle']} particle) -> {path}")
        k, used, g = summary["length_noise_scale"], summary["noise_scale_used"], summary["residual_noise_scale"]
        if k == k:
            print(f"fit: noise factor from the rod lengths {k:.2f} (white noise 1, applied from 1.3"
                  + ("" if summary["noise_factor_applied"] else ": not applied") + "): centres fitted with noise "
                  "scale " + " / ".join(f"{x:.2f}" for x in used) + " (x / y / z)")
        if all(x == x for x in g):
            print("fit: residual noise scale " + " / ".join(f"{x:.2f}" for x in g) + " (x / y / z, in units of the "
                  "white-noise level; white noise about 0.9)")
    return 0
