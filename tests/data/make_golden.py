"""Regenerate tests/data/golden_pipeline.json: end-to-end metrics of the pipeline on the tiny seeded drop.

    python tests/data/make_golden.py            # about a minute: simulate, render, process, evaluate

The drop is `tracker.pipeline.synthetic.tiny_spec()` (12 rods, 61 frames at 320 × 240 px, seed 3) and the
run is `tracker.pipeline.synthetic.run_demo` with its defaults, exactly what tests/tracker/test_demo.py runs
through ``rodtrack demo``. Run this after a change that is meant to move the metrics (a better detector,
tracker or fit) and commit the new file with that change, saying in the message how the numbers moved.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

GOLDEN = Path(__file__).with_name("golden_pipeline.json")

#: metric (dotted path into tracker.evaluate.evaluate_experiment's result) -> (absolute, relative) tolerance
TOLERANCES: dict[str, tuple[float, float]] = {
    "detection.cam1.recall": (0.02, 0),
    "detection.cam2.recall": (0.02, 0),
    "detection.cam1.precision": (0.02, 0),
    "detection.cam2.precision": (0.02, 0),
    "detection.cam1.err_median": (0.05, 0),
    "detection.cam2.err_median": (0.05, 0),
    "detection.cam1.n_detections": (0, 0.02),
    "detection.cam2.n_detections": (0, 0.02),
    "reconstruction.err_median_mm": (0.01, 0),
    "reconstruction.n_rods": (0, 0.02),
    "tracking.idf1": (0.02, 0),
    "tracking.mota": (0.02, 0),
    "tracking.id_switches": (1, 0),
    "velocity.velocity_rmse": (0, 0.05),
    "velocity.omega_rmse": (0, 0.05),
    "velocity.velocity_rmse_away": (0, 0.05),
    "collisions.particle_f1": (0.05, 0),
    "collisions.wall_f1": (0.05, 0),
    "physics.haff_tau.thin.total.measured": (0, 0.05),
    "physics.haff_tau.thick.total.measured": (0, 0.05),
}


def lookup(metrics: dict, key: str):
    """The value at a dotted path of the metrics (None where it is missing)."""
    d = metrics
    for part in key.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def main() -> int:
    from tracker.pipeline.synthetic import run_demo, tiny_spec

    with tempfile.TemporaryDirectory(prefix="rodtrack-golden-") as tmp:
        res = run_demo(Path(tmp) / "demo", spec=tiny_spec())
    golden = {
        "about": "end-to-end metrics of run_demo(spec=tiny_spec()); regenerate with python tests/data/make_golden.py",
        "metrics": {k: {"value": lookup(res.metrics, k), "abs": a, "rel": r} for k, (a, r) in TOLERANCES.items()},
    }
    GOLDEN.write_text(json.dumps(golden, indent=1) + "\n")
    print(res.table())
    print(f"wrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
