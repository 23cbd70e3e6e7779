"""Synthetic drops with known truth: simulate (DEM) → render → process → evaluate.

`make_drop` simulates and renders one drop (`DropSpec`: the experiment, duration, seed, image size);
`run_demo` processes it with `tracker.pipeline.process`, evaluates the result against the truth
(`tracker.evaluate.evaluate_experiment`), adds the metrics to the report and returns the accuracy table
(`accuracy_rows`, `format_accuracy`) with the targets of the pipeline. ``rodtrack demo``, the pipeline
benchmark and the golden regression test all go through here, so they measure the same thing.

Each step keeps its output when it exists and was made from the same specification (a ``drop.json``
stamp beside it), so a demo that was stopped continues where it was.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tracker.config import Box, Excitation, Experiment, mixture

__all__ = [
    "TARGETS",
    "DemoResult",
    "DropFiles",
    "DropSpec",
    "accuracy_rows",
    "demo_spec",
    "format_accuracy",
    "make_drop",
    "run_demo",
    "small_experiment",
    "tiny_spec",
]


def small_experiment(rods: int = 24, *, box: tuple[float, float, float] = (0.05, 0.04, 0.04),
                     heating: float = 0.3, fps: float = 100.0) -> Experiment:
    """The mixture preset scaled down: `rods` rods (both types in the preset's proportion) in a smaller box,
    the x walls vibrating for `heating` s (same amplitude and frequency as the preset), then free cooling.

    Parameters
    ----------
    rods : int
        Total rods, >= 2.
    box : (3,) float
        Box size in m.
    heating : float
        Vibration time, s; cooling starts at frame round(heating · fps).
    fps : float
        Frame rate, Hz.
    """
    if not isinstance(rods, int) or rods < 2:
        raise ValueError(f"rods: must be an integer >= 2, got {rods!r}")
    if not heating > 0:
        raise ValueError(f"heating: must be > 0 s, got {heating!r}")
    base = mixture()
    return base.with_counts(rods).replace(
        box=Box(*box), fps=float(fps), cooling_start_frame=int(round(heating * fps)),
        excitation=Excitation(axis=base.excitation.axis, amplitude=base.excitation.amplitude,
                              frequency=base.excitation.frequency, duration=float(heating)),
        name=f"mixture, {rods} rods")


@dataclass(frozen=True)
class DropSpec:
    """What `make_drop` simulates and renders.

    Attributes
    ----------
    experiment : Experiment
    duration : float
        Simulated time, s (frames 0 … round(duration · fps)).
    seed : int
        Seed of the simulation and of the renderer's noise.
    width, height : int
        Image size, px (the default rig of the box, scaled).
    fmt : {"jpg", "png"}
    init_speed : float
        RMS speed of the random initial velocities, m/s.
    young : float, optional
        Young modulus of the DEM, Pa (default: the simulator's fast default).
    """

    experiment: Experiment
    duration: float
    seed: int = 0
    width: int = 1280
    height: int = 960
    fmt: str = "jpg"
    init_speed: float = 0.1
    young: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able, for the stamp of a made drop."""
        return {"experiment": self.experiment.to_dict(), "duration": self.duration, "seed": self.seed,
                "width": self.width, "height": self.height, "fmt": self.fmt, "init_speed": self.init_speed,
                "young": self.young}


def demo_spec(*, full: bool = False, seed: int = 0) -> DropSpec:
    """The drop of ``rodtrack demo``: by default 24 rods in a 5 × 4 × 4 cm box, 0.3 s vibrated and 0.9 s of
    free cooling at 640 × 480 px (a few minutes on a laptop); with `full` the whole mixture preset (96 rods,
    9.2 s, 2 × 920 frames at 1280 × 960 px).
    """
    if full:
        return DropSpec(mixture(), duration=9.2, seed=seed)
    return DropSpec(small_experiment(24), duration=1.2, seed=seed, width=640, height=480, init_speed=0.3)


def tiny_spec(*, seed: int = 3) -> DropSpec:
    """The drop of the pipeline tests and the golden regression file: 12 rods in a 4 × 3 × 3 cm box, 0.2 s
    vibrated and 0.4 s of free cooling (61 frames), a soft DEM (Young modulus 2e8 Pa), 320 × 240 px PNG.
    """
    return DropSpec(small_experiment(12, box=(0.04, 0.03, 0.03), heating=0.2), duration=0.6, seed=seed,
                    width=320, height=240, fmt="png", init_speed=0.3, young=2e8)


@dataclass(frozen=True)
class DropFiles:
    """Where a made drop lies: the simulated file (truth), both cameras' frame folders, the calibration."""

    sim: Path
    cam1: Path
    cam2: Path
    calib: Path
    seconds: dict[str, float] = field(default_factory=dict, compare=False)


def _stamp_ok(path: Path, spec: Mapping[str, Any]) -> bool:
    try:
        return json.loads(path.read_text()) == json.loads(json.dumps(spec))
    except (OSError, ValueError):
        return False


def make_drop(out_dir: str | os.PathLike, spec: DropSpec, *, workers: int = 1, quiet: bool = True,
              log: Callable[[str], None] | None = None) -> DropFiles:
    """Simulate and render a drop into `out_dir` (``sim.h5``, ``synth/<cam>/…``, ``synth/calibration.json``).

    A step whose output exists with a stamp of the same `spec` is kept (``sim.json``, ``synth.json``).

    Parameters
    ----------
    out_dir : path-like
        Folder, created when missing.
    spec : DropSpec
    workers : int
        Processes of the renderer (the images do not depend on it).
    quiet : bool
        No progress bars.
    log : callable, optional
        Receives a line per step.
    """
    from simulate.dem import simulate_drop
    from simulate.render import render_drop
    from simulate.rig import default_rig

    say = log or (lambda _t: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = out / "sim.h5"
    synth = out / "synth"
    stamp = spec.to_dict()
    seconds: dict[str, float] = {}
    if not (sim.is_file() and _stamp_ok(out / "sim.json", stamp)):
        for p in (out / "sim.json", out / "synth.json"):
            p.unlink(missing_ok=True)
        t0 = time.perf_counter()
        n_frames = int(round(spec.duration * spec.experiment.fps))
        say(f"simulate: {spec.experiment.n_rods} rods, {spec.duration:g} s ({n_frames} frames), seed {spec.seed}")
        res = simulate_drop(spec.experiment, duration=spec.duration, seed=spec.seed, init_speed=spec.init_speed,
                            young=spec.young, quiet=quiet)
        res.write(sim, overwrite=True)
        (out / "sim.json").write_text(json.dumps(stamp))
        seconds["simulate"] = time.perf_counter() - t0
        say(f"simulate: {sim} in {seconds['simulate']:.1f} s")
    cams = spec.experiment.cameras[:2]
    if not (all((synth / c).is_dir() for c in cams) and _stamp_ok(out / "synth.json", stamp)):
        (out / "synth.json").unlink(missing_ok=True)
        if synth.exists():
            shutil.rmtree(synth)
        t0 = time.perf_counter()
        say(f"render: {', '.join(cams)} at {spec.width}×{spec.height} px")
        render_drop(sim, synth, rig=default_rig(spec.experiment, width=spec.width, height=spec.height),
                    fmt=spec.fmt, workers=workers, seed=spec.seed, quiet=quiet)
        (out / "synth.json").write_text(json.dumps(stamp))
        seconds["render"] = time.perf_counter() - t0
        say(f"render: {synth} in {seconds['render']:.1f} s")
    return DropFiles(sim, synth / cams[0], synth / cams[1], synth / "calibration.json", seconds)


#: Targets of the pipeline on the full mixture drop: (metric, comparison, value).
TARGETS: dict[str, tuple[str, float]] = {
    "detection recall (worse camera)": (">=", 0.99),
    "median 3D endpoint error (mm)": ("<=", 0.1),
    "identity switches": ("<=", 0),
    "velocity RMSE off collisions (%)": ("<=", 3.0),
    "collision F1, particle": (">=", 0.9),
    "collision F1, wall": (">=", 0.9),
}


def _get(d: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


def accuracy_rows(metrics: Mapping[str, Any]) -> list[tuple[str, float | None, str]]:
    """The accuracy table of an evaluated drop: (metric, measured value or None, target text).

    Parameters
    ----------
    metrics : dict
        `tracker.evaluate.evaluate_experiment` output.

    Returns
    -------
    list of (str, float or None, str)
        Detection recall of the worse camera, median 3D endpoint error (mm), identity switches, velocity RMSE
        (% of the mean truth speed) over every fitted row and away from true collisions (±2 frames left out;
        the target applies to this one), angular-velocity RMSE (% of the mean truth value), particle and
        wall collision F1, and per rod type the relative error of the Haff time of the total energy (%,
        measured vs the truth of the rods seen).
    """
    rows: list[tuple[str, float | None, str]] = []

    def target(name: str) -> str:
        if name in TARGETS:
            op, v = TARGETS[name]
            return f"{op} {v:g}"
        return ""

    det = metrics.get("detection") or {}
    recalls = [v.get("recall") for v in det.values() if v.get("recall") is not None]
    name = "detection recall (worse camera)"
    rows.append((name, min(recalls) if recalls else None, target(name)))
    name = "median 3D endpoint error (mm)"
    rows.append((name, _get(metrics, "reconstruction", "err_median_mm"), target(name)))
    name = "identity switches"
    rows.append((name, _get(metrics, "tracking", "id_switches"), target(name)))
    rows.append(("IDF1", _get(metrics, "tracking", "idf1"), ""))
    v = _get(metrics, "velocity", "velocity_rmse")
    rows.append(("velocity RMSE (% of mean speed)", None if v is None else 100 * v, ""))
    # the target holds away from collisions (issue 8: ±2 frames of each true collision left out)
    v = _get(metrics, "velocity", "velocity_rmse_away")
    name = "velocity RMSE off collisions (%)"
    rows.append((name, None if v is None else 100 * v, target(name)))
    w = _get(metrics, "velocity", "omega_rmse")
    rows.append(("angular velocity RMSE (% of mean)", None if w is None else 100 * w, ""))
    for kind in ("particle", "wall"):
        name = f"collision F1, {kind}"
        rows.append((name, _get(metrics, "collisions", f"{kind}_f1"), target(name)))
    taus = _get(metrics, "physics", "haff_tau") or {}
    for comp, kinds in taus.items():
        rel = _get(kinds, "total", "rel_error")
        rows.append((f"Haff time, {comp} (% error)", None if rel is None else 100 * rel, "within ±3"))
    return rows


def _passes(value: float | None, target: str) -> str:
    if not target or value is None:
        return "" if value is not None or not target else "no"
    if target.startswith("within ±"):
        return "yes" if abs(value) <= float(target.removeprefix("within ±")) else "no"
    op, v = target.split()
    ok = value >= float(v) if op == ">=" else value <= float(v)
    return "yes" if ok else "no"


def format_accuracy(metrics: Mapping[str, Any]) -> str:
    """The accuracy table as text: metric, measured, target, met."""
    lines = [f"{'metric':<36} {'measured':>10} {'target':>10} {'met':>4}", "-" * 63]
    for name, value, target in accuracy_rows(metrics):
        if value is None:
            text = "–"
        elif name == "identity switches":
            text = f"{int(value)}"
        else:
            text = f"{value:.4g}"
        lines.append(f"{name:<36} {text:>10} {target:>10} {_passes(value, target):>4}")
    return "\n".join(lines)


@dataclass
class DemoResult:
    """What `run_demo` made: the drop, the processed experiment file, the report page, the metrics, the
    wall time per step (simulate, render, then the pipeline's stages) in s.
    """

    drop: DropFiles
    exp: Path
    report: Path
    metrics: dict[str, Any]
    process: Any
    seconds: dict[str, float]

    def table(self) -> str:
        """`format_accuracy` of the metrics."""
        return format_accuracy(self.metrics)


def run_demo(out_dir: str | os.PathLike, *, spec: DropSpec | None = None, full: bool = False, workers: int = 1,
             scheduler: str | None = None, quiet: bool = True, log: Callable[[str], None] | None = None,
             process_options: Mapping[str, Any] | None = None) -> DemoResult:
    """Simulate, render, process and evaluate a drop (``rodtrack demo``).

    Writes ``<out>/sim.h5`` (truth), ``<out>/synth/`` (frames, calibration), ``<out>/exp.h5`` (processed),
    ``<out>/report/report.html`` (with the metrics) and ``<out>/evaluation.json``.

    Parameters
    ----------
    out_dir : path-like
    spec : DropSpec, optional
        Default `demo_spec` (`full`).
    full : bool
        The whole mixture preset instead of the small drop.
    workers, scheduler
        As `tracker.pipeline.process` (the renderer uses `workers` processes too).
    quiet : bool
        No progress bars.
    log : callable, optional
        Receives a line per step.
    process_options : dict, optional
        More keyword arguments of `tracker.pipeline.process` (default: the colour detector with ``tips``).
    """
    from tracker import store
    from tracker.evaluate import evaluate_experiment
    from tracker.pipeline import DetectOptions, process
    from tracker.report import add_evaluation

    spec = spec if spec is not None else demo_spec(full=full)
    out = Path(out_dir)
    drop = make_drop(out, spec, workers=workers, quiet=quiet, log=log)
    exp_path = out / "exp.h5"
    report = out / "report"
    if exp_path.exists() and store.read_experiment(exp_path).to_dict() != store.read_experiment(drop.sim).to_dict():
        # processed from another drop (an earlier demo with other options in the same folder): start over
        exp_path.unlink()
        shutil.rmtree(report, ignore_errors=True)
    kw: dict[str, Any] = {"detect": DetectOptions(tips=True)}
    kw.update(process_options or {})
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=exp_path, report=report,
                  experiment=None if exp_path.exists() else store.read_experiment(drop.sim), workers=workers,
                  scheduler=scheduler, quiet=quiet, log=log, **kw)
    t0 = time.perf_counter()
    metrics = evaluate_experiment(exp_path, drop.sim)
    (out / "evaluation.json").write_text(json.dumps(metrics, indent=1) + "\n")
    page = add_evaluation(report, metrics)
    seconds = dict(drop.seconds)
    seconds.update(res.stage_seconds())
    seconds["evaluate"] = time.perf_counter() - t0
    return DemoResult(drop, exp_path, page, metrics, res, seconds)
