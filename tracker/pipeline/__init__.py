"""The whole pipeline of one drop: two cameras' frames → detections → 3D rods → tracks → fits → report.

`process` runs the stages of ``rodtrack process`` in order,

=============  ==================================  ===================================================
stage          writes                              runs (`tracker` / `detect` / `reconstruct`)
=============  ==================================  ===================================================
detect         ``/detections/<cam>`` (both)        `detect.color.ColorDetector` or `detect.keypoint`
reconstruct    ``/rods``, ``/calibration``         `reconstruct.match.reconstruct_experiment`
track          ``/rods`` (particle)                `tracker.link.track_experiment`
fit            ``/fit``, ``/collisions``           `tracker.fit.fit_file`
analyze        ``report/`` (report.html …)         `tracker.analysis.analyze_file`, `tracker.report`
=============  ==================================  ===================================================

and skips a stage whose output is up to date: the digest of its inputs (the fingerprints of the upstream
groups it reads, the names, sizes and modification times of the frame files, the bytes of the calibration)
and of its parameters equals the one recorded when it last ran, and its output still holds what it wrote
(`tracker.pipeline.state`). Hand-corrected groups (attrs ``corrected=true``, from the GUI) count as up to
date and are never replaced without ``force``; the stages after them run again because their inputs
changed. Detection, the long stage, commits its progress to the experiment file as it goes and continues
where it stopped when the same command is run again after a kill (`tracker.pipeline.detection`).

``workers`` spreads frame chunks, frame ranges and trajectory fits over local processes; ``scheduler``
(``"local"`` for a local Dask cluster, or a ``tcp://`` address) sends them to dask.distributed instead.
The results do not depend on either.

Bad input (missing folders, cameras with different frame counts, a calibration that does not fit the
frames, unknown stages) raises `PipelineError` (a ValueError) before anything is written; a run that fails
on a file it created removes it again.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tracker import __version__, store
from tracker.config import Experiment, Palette
from tracker.link import STAGE_MAX_SPEED
from tracker.pipeline.state import (
    PARTIAL,
    STATE,
    digest,
    file_fingerprint,
    frames_fingerprint,
    group_fingerprints,
    is_corrected,
    read_records,
    records_table,
)

__all__ = [
    "STAGES",
    "AnalyzeOptions",
    "DetectOptions",
    "DropRun",
    "PipelineError",
    "ProcessResult",
    "ReconstructOptions",
    "StageRun",
    "TrackOptions",
    "default_report_dir",
    "process",
    "process_many",
    "select_stages",
]

#: The stages in order.
STAGES: tuple[str, ...] = ("detect", "reconstruct", "track", "fit", "analyze")


class PipelineError(ValueError):
    """Bad input to the pipeline; the message names the file or option and the problem."""


# --------------------------------------------------------------------------------------------------------
# options of the stages (the same meaning as the options of the single-stage commands)
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DetectOptions:
    """Options of the detection stage (``rodtrack detect``).

    Attributes
    ----------
    method : {"color", "keypoint"}
    model : str, optional
        Keypoint model file; default the shipped one.
    expected : int, optional
        Keep the N best rods per colour and frame.
    min_length : float
        Shortest rod reported, px.
    max_length : float, optional
        Longest rod, px (default: the palette's learned value, else none).
    tips : bool
        Report the projected tips of the capsules instead of the silhouette's ends.
    frame_range : (int, int or None), optional
        Frames ``start <= frame < stop`` of both cameras.
    """

    method: str = "color"
    model: str | None = None
    expected: int | None = None
    min_length: float = 12.0
    max_length: float | None = None
    tips: bool = False
    frame_range: tuple[int, int | None] | None = None

    def __post_init__(self) -> None:
        if self.method not in ("color", "keypoint"):
            raise PipelineError(f"--method: must be 'color' or 'keypoint', got {self.method!r}")
        if self.expected is not None and (not isinstance(self.expected, int) or self.expected < 1):
            raise PipelineError(f"--expected: must be an integer >= 1, got {self.expected!r}")
        if self.model is not None and self.method != "keypoint":
            raise PipelineError("--model: applies to --method keypoint only")


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of the reconstruction stage (``rodtrack reconstruct``).

    Attributes
    ----------
    world : str, optional
        ParticleTracking world transform JSON.
    cams : (str, str), optional
        The two camera names, camera 1 first (default: the experiment's first two). CAM1's frames become
        ``/detections/<cams[0]>``.
    joint : bool
        Use the previous frame to resolve ambiguous matches (default; `reconstruct.match`'s joint mode).
    gate : float
        Epipolar gate per endpoint, ideal px.
    no_match_cost : float
        Cost of leaving a pair of rods unmatched, px.
    one_end : bool
        Also match rods whose two views agree on one end only (`reconstruct.match.MatchOptions.one_end`).
    image_size : (int, int), optional
        Image size for calibration formats that do not store it.
    """

    world: str | None = None
    cams: tuple[str, str] | None = None
    joint: bool = True
    gate: float = 6.0
    no_match_cost: float = 40.0
    one_end: bool = True
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.cams is not None:
            cams = tuple(self.cams)
            if len(cams) != 2 or not all(isinstance(c, str) and c and "/" not in c for c in cams) \
                    or cams[0] == cams[1]:
                raise PipelineError(f"--cams: expected two different camera names, got {self.cams!r}")
            object.__setattr__(self, "cams", cams)


@dataclass(frozen=True)
class TrackOptions:
    """Options of the tracking stage (``rodtrack track``): memory (frames a track may be missing),
    max_speed (cap of the link gates, m/s, default `tracker.link.STAGE_MAX_SPEED`; None: no cap),
    min_length (shortest track kept, frames; None: the default 3),
    correct_pairings (replace rows whose endpoint pairing the tracks contradict, ``--correct-pairings``),
    single_view (also link single-view rods along their rays, ``--single-view``). The defaults (memory 30, no
    single-view linking) are those of ``rodtrack track``: on the full mixture drop's detected rods they give
    IDF1 0.62 where memory 5 with single-view linking gave 0.24 (docs/tracking.md).
    """

    memory: int = 30
    max_speed: float | None = STAGE_MAX_SPEED
    min_length: int | None = None
    correct_pairings: bool = False
    single_view: bool = False


@dataclass(frozen=True)
class AnalyzeOptions:
    """Options of the analysis stage (``rodtrack analyze``): the Haff fit window t_min … t_max (s after the
    start of cooling), bootstrap resamplings, their seed, the collision-frequency bin width (s), and the
    shortest measured track kept (`tracker.analysis.analyze_file`'s min_track_time, s).
    """

    t_min: float = 0.2
    t_max: float | None = None
    bootstrap: int = 200
    seed: int = 0
    bin_width: float = 0.5
    min_track_time: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.bootstrap, int) or self.bootstrap < 0:
            raise PipelineError(f"--bootstrap: must be an integer >= 0, got {self.bootstrap!r}")
        if not (isinstance(self.min_track_time, int | float) and math.isfinite(self.min_track_time)
                and self.min_track_time >= 0):
            raise PipelineError(f"--min-track-time: must be a finite number >= 0, got {self.min_track_time!r}")


# --------------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------------
@dataclass
class StageRun:
    """What happened to one stage step: status "ran", "up to date", "kept" (hand-corrected output kept)
    or "not run" (outside --from / --only); its wall time (s) and a one-line summary.
    """

    name: str
    status: str
    seconds: float = 0.0
    summary: str = ""

    def line(self) -> str:
        """``detect cam1: ran in 12.3 s: …``."""
        text = f"{self.name}: {self.status}"
        if self.status == "ran":
            text += f" in {self.seconds:.1f} s"
        return f"{text}: {self.summary}" if self.summary else text


@dataclass
class ProcessResult:
    """The outcome of `process`: the experiment file, the report page and every stage step."""

    out: Path
    report: Path | None
    cams: tuple[str, str]
    steps: list[StageRun] = field(default_factory=list)
    seconds: float = 0.0

    def step(self, name: str) -> StageRun:
        """The step called `name` (``detect cam1``, ``reconstruct`` …)."""
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(f"no stage step '{name}'")

    def stage_seconds(self) -> dict[str, float]:
        """Wall time per stage (both cameras' detection summed), s."""
        out = dict.fromkeys(STAGES, 0.0)
        for s in self.steps:
            out[s.name.split()[0]] += s.seconds
        return out

    def where(self) -> str:
        """One line: where everything is."""
        groups = []
        with contextlib.suppress(ValueError, OSError):
            tables = set(store.list_tables(self.out))
            dets = [c for c in self.cams if f"detections/{c}" in tables]
            if dets:
                groups.append("/detections/{" + ",".join(dets) + "}" if len(dets) > 1 else f"/detections/{dets[0]}")
            groups += [f"/{g}" for g in ("rods", "fit", "collisions") if g in tables]
        text = f"{self.out}: {' '.join(groups) if groups else 'no tables'}"
        if self.report is not None and self.report.is_file():
            text += f"; report: {self.report}"
        return text


# --------------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------------
def select_stages(start: str | None = None, only: str | Sequence[str] | None = None) -> list[str]:
    """The stages to consider: all, from `start` on, or only the named ones.

    Raises
    ------
    PipelineError
        An unknown stage name, or both `start` and `only`.
    """
    def check(name: Any, opt: str) -> str:
        if name not in STAGES:
            raise PipelineError(f"{opt}: unknown stage {name!r} (stages: {', '.join(STAGES)})")
        return name

    if start is not None and only is not None:
        raise PipelineError("--from and --only: give one of them")
    if only is not None:
        names = [only] if isinstance(only, str) else list(only)
        names = [n.strip() for part in names for n in str(part).split(",") if n.strip()]
        if not names:
            raise PipelineError("--only: name at least one stage")
        wanted = {check(n, "--only") for n in names}
        return [s for s in STAGES if s in wanted]
    if start is not None:
        return list(STAGES[STAGES.index(check(start, "--from")):])
    return list(STAGES)


def default_report_dir(out: str | os.PathLike) -> Path:
    """The report folder when none is given: ``<exp stem>-report`` beside the experiment file."""
    p = Path(out)
    return p.with_name(f"{p.stem}-report")


def _log(quiet: bool, log: Callable[[str], None] | None) -> Callable[[str], None]:
    if log is not None:
        return log
    if quiet:
        return lambda _text: None
    return lambda text: print(f"rodtrack process: {text}", flush=True)


@dataclass
class _Inputs:
    """Everything checked before anything is written."""

    out: Path
    new_file: bool
    experiment: Experiment
    palette: Palette
    cams: tuple[str, str]
    sources: tuple[Any, Any] | None
    rig: Any
    calib: Path | None


def _frame_sources(cam1: Any, cam2: Any, frame_range, cams: tuple[str, str]) -> tuple[Any, Any]:
    from detect.frames import FrameSource

    srcs = []
    for path, cam in zip((cam1, cam2), cams, strict=True):
        if path is None:
            raise PipelineError(f"{cam}: no frames given (an image folder or a video)")
        srcs.append(FrameSource(path, frame_range=frame_range))
    a, b = srcs
    if len(a) != len(b):
        raise PipelineError(f"{a.path} has {len(a)} frames but {b.path} has {len(b)}: the two cameras must be "
                            "synchronised, frame for frame")
    if a.numbers is not None and b.numbers is not None and a.numbers != b.numbers:
        diff = sorted(set(a.numbers) ^ set(b.numbers))
        raise PipelineError(f"{a.path} and {b.path} hold different frame numbers (first difference: frame {diff[0]})")
    if len(a) == 0:
        raise PipelineError(f"{a.path}: no frames in the range {frame_range}")
    return a, b


def _first_image_size(src) -> tuple[int, int]:
    for _, img in src:
        return int(img.shape[1]), int(img.shape[0])
    raise PipelineError(f"{src.path}: no frames")


def _check_inputs(cam1, cam2, *, calib, out, experiment, palette, detect: DetectOptions,
                  reconstruct: ReconstructOptions, stages: list[str]) -> _Inputs:
    from reconstruct.camera import load_calibration
    from tracker.config import mixture

    outp = Path(out)
    if outp.is_dir():
        raise PipelineError(f"--out: {outp} is a folder; give the experiment file (.h5)")
    if not outp.parent.is_dir():
        raise PipelineError(f"--out: folder {outp.parent} does not exist")
    new_file = not outp.exists()
    if new_file:
        exp = experiment if experiment is not None else mixture()
        if palette is not None:
            exp = exp.replace(palette=palette)
    else:
        if experiment is not None:
            raise PipelineError(f"--experiment: {outp} exists already and has its experiment (/config)")
        exp = store.read_experiment(outp)
        if palette is not None and palette.names != exp.palette.names:
            raise PipelineError(f"--palette: its colours ({', '.join(palette.names)}) differ from those of {outp} "
                                f"({', '.join(exp.palette.names)})")
    pal = palette if palette is not None else exp.palette
    cams = reconstruct.cams or tuple(exp.cameras[:2])
    if len(cams) != 2:
        raise PipelineError(f"experiment: names {len(cams)} camera(s); the pipeline needs two (or give --cams)")
    sources = None
    if "detect" in stages:
        sources = _frame_sources(cam1, cam2, detect.frame_range, cams)
    rig = None
    calib_p = None
    if "reconstruct" in stages:
        if calib is None:
            raise PipelineError("--calib: the reconstruction needs a calibration file")
        calib_p = Path(calib)
        if reconstruct.world is not None and not Path(reconstruct.world).is_file():
            raise PipelineError(f"--world: {reconstruct.world}: world transform not found")
        rig = load_calibration(calib_p, world=reconstruct.world, size=reconstruct.image_size)
        if len(rig) < 2:
            raise PipelineError(f"{calib_p}: holds {len(rig)} camera(s); the reconstruction needs two")
        if sources is not None:
            names = list(rig.names)
            for k, (cam, src) in enumerate(zip(cams, sources, strict=True)):
                c = rig[cam] if cam in rig else rig[names[k]]
                w, h = _first_image_size(src)
                if (w, h) != (c.width, c.height):
                    raise PipelineError(f"{calib_p}: camera {c.name} is calibrated for {c.width}×{c.height} px but "
                                        f"the frames of {src.path} are {w}×{h} px")
    if detect.method == "keypoint" and detect.model is not None and not Path(detect.model).is_file():
        raise PipelineError(f"--model: {detect.model}: keypoint model not found")
    return _Inputs(outp, new_file, exp, pal, tuple(cams), sources, rig, calib_p)


@contextlib.contextmanager
def _cluster(scheduler: str | None, workers: int) -> Iterator[tuple[Any, str | None]]:
    """A Dask client and the scheduler address to hand to the stages (None, None without a scheduler)."""
    if scheduler is None:
        yield None, None
        return
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is part of the dev install
        raise ImportError("--scheduler needs dask.distributed: pip install 'rodtrack[dask]'") from exc
    if scheduler == "local":
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
                Client(cl) as client:
            yield client, cl.scheduler_address
        return
    if not isinstance(scheduler, str) or "://" not in scheduler:
        raise PipelineError(f"--scheduler: expected 'local' or an address like tcp://host:8786, got {scheduler!r}")
    try:
        client = Client(scheduler, timeout=20)
    except OSError as exc:
        raise PipelineError(f"--scheduler: cannot reach the Dask scheduler at {scheduler} ({exc})") from None
    with client:
        yield client, scheduler


def _n_workers(client, workers: int) -> int:
    if client is None:
        return workers
    with contextlib.suppress(Exception):
        return max(1, len(client.scheduler_info().get("workers", {})))
    return workers


# --------------------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------------------
class _Run:
    """State of one `process` call: the file, the records, and the up-to-date rule."""

    def __init__(self, inputs: _Inputs, *, force: bool, forced: set[str], workers: int, client, address,
                 quiet: bool, log: Callable[[str], None]):
        self.inp = inputs
        self.out = inputs.out
        self.force = force
        self.forced = forced
        self.workers = workers
        self.client = client
        self.address = address
        self.quiet = quiet
        self.log = log
        self.records = read_records(self.out)
        self.config = digest(store.read_experiment(self.out).to_dict())

    # ---- records ----
    def fps(self, *names: str) -> dict[str, str | None]:
        return group_fingerprints(self.out, names)

    def save(self, name: str, key: str, outputs: Mapping[str, str | None], inputs: Mapping[str, Any],
             seconds: float) -> None:
        self.records[name] = {"key": key, "out": dict(outputs), "in": dict(inputs), "seconds": round(seconds, 3),
                              "version": __version__}
        store.write_tables(self.out, {STATE: records_table(self.records)})

    def kept(self, groups: Sequence[str]) -> str | None:
        """The first hand-corrected output group that must be kept, or None."""
        if self.force:
            return None
        for g in groups:
            if is_corrected(self.out, g):
                return g
        return None

    def fresh(self, name: str, stage: str, key: str, current: Mapping[str, str | None]) -> bool:
        if stage in self.forced:
            return False
        rec = self.records.get(name)
        return bool(rec) and rec.get("key") == key and all(
            current.get(g) is not None and rec.get("out", {}).get(g) == current.get(g) for g in current)


def _detect_options(detect: DetectOptions, experiment: Experiment) -> dict[str, Any]:
    if detect.method == "keypoint":
        return {"model": detect.model, "expected": detect.expected}
    opts: dict[str, Any] = {"min_length": float(detect.min_length), "max_length": detect.max_length,
                            "expected": detect.expected}
    if detect.tips:
        from detect.stage import aspect_ratios  # the one definition of a colour's aspect ratio for `--tips`

        opts["aspect"] = [float(a) for a in aspect_ratios(experiment)]
    return opts


def _detect_attrs(detect: DetectOptions, palette: Palette, options: Mapping[str, Any]) -> dict[str, Any]:
    """The detector parameters of the table's attrs, as ``rodtrack detect`` records them."""
    if detect.method == "keypoint":
        attrs = {"method": "keypoint", "palette": palette.to_dict()}
        attrs.update({k: v for k, v in options.items() if isinstance(v, int | float | str | bool) or v is None})
        return attrs
    from detect.color import ColorDetector

    return ColorDetector(palette, **options).params()


def _stage_detect(run: _Run, detect: DetectOptions, *, commit_interval: float, on_commit) -> list[StageRun]:
    from tracker.pipeline.detection import DetectJob, detect_camera, frame_files, partial_name

    inp = run.inp
    options = _detect_options(detect, inp.experiment)
    attrs = _detect_attrs(detect, inp.palette, options)
    steps = []
    pool = None
    try:
        for cam, src in zip(inp.cams, inp.sources, strict=True):
            name = f"detect {cam}"
            group = f"detections/{cam}"
            files = frame_files(src)
            frames_fp = frames_fingerprint(files if files is not None else [(0, src.path)])
            key = digest({"stage": "detect", "version": __version__, "camera": cam, "frames": frames_fp,
                          "frame_range": detect.frame_range, "palette": inp.palette.to_dict(),
                          "method": detect.method, "options": options,
                          "model": file_fingerprint(detect.model) if detect.model else None})
            kept = run.kept([group])
            if kept:
                steps.append(StageRun(name, "kept", summary=f"/{kept} holds hand corrections (use --force to "
                                                           "replace it)"))
                run.log(steps[-1].line())
                continue
            if run.fresh(name, "detect", key, run.fps(group)):
                steps.append(StageRun(name, "up to date", summary=f"/{group}"))
                run.log(steps[-1].line())
                continue
            if pool is None and run.client is None and run.workers > 1 and detect.method == "color":
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
                pool = ProcessPoolExecutor(max_workers=run.workers, mp_context=ctx)
            t0 = time.perf_counter()
            job = DetectJob(cam=cam, source=src, palette=inp.palette, method=detect.method, options=options,
                            key=key, attrs=attrs)
            table, info = detect_camera(run.out, job, workers=run.workers, pool=pool, client=run.client,
                                        commit_interval=commit_interval, quiet=run.quiet, on_commit=on_commit)
            store.write_tables(run.out, {group: table}, delete=[partial_name(cam)], force=run.force)
            seconds = time.perf_counter() - t0
            run.save(name, key, run.fps(group), {"frames": frames_fp}, seconds)
            n = max(info["n_frames"], 1)
            resumed = (f", {info['resumed_frames']} of them resumed from an earlier run" if info["resumed_frames"]
                       else "")
            steps.append(StageRun(name, "ran", seconds, f"{info['n_frames']} frames{resumed}, {len(table)} rods "
                                                        f"({len(table) / n:.1f} per frame) -> /{group}"))
            run.log(steps[-1].line())
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return steps


def _rods_lineage(run: _Run) -> str | None:
    """The fingerprint of /rods as the reconstruction left it (what tracking reads)."""
    current = run.fps("rods")["rods"]
    rec = run.records.get("reconstruct")
    if rec and rec.get("out", {}).get("rods") is not None:
        return rec["out"]["rods"]
    trk = run.records.get("track")
    if trk and trk.get("out", {}).get("rods") == current:
        return trk.get("in", {}).get("rods")
    return current


def _stage_reconstruct(run: _Run, opts: ReconstructOptions) -> StageRun:
    import numpy as np

    from reconstruct.match import MatchOptions, reconstruct_experiment

    inp = run.inp
    dets = run.fps(*(f"detections/{c}" for c in inp.cams))
    missing = [g for g, v in dets.items() if v is None]
    if missing:
        raise PipelineError(f"{run.out}: has no /{missing[0]}; run the detect stage first")
    params = {"cams": list(inp.cams), "joint": opts.joint, "gate": opts.gate, "no_match_cost": opts.no_match_cost,
              "one_end": opts.one_end, "image_size": opts.image_size}
    inputs = {**dets, "calib": file_fingerprint(inp.calib), "world": file_fingerprint(opts.world),
              "config": run.config}
    key = digest({"stage": "reconstruct", "version": __version__, "params": params, "inputs": inputs})
    kept = run.kept(["rods", "calibration"])
    if kept:
        return StageRun("reconstruct", "kept", summary=f"/{kept} holds hand corrections (use --force to replace it)")
    cur = run.fps("rods", "calibration")
    rec = run.records.get("reconstruct") or {}
    if "reconstruct" not in run.forced and rec.get("key") == key and cur["calibration"] is not None \
            and rec.get("out", {}).get("calibration") == cur["calibration"]:
        trk = run.records.get("track") or {}
        relinked = trk.get("in", {}).get("rods") == rec["out"].get("rods") \
            and trk.get("out", {}).get("rods") == cur["rods"]
        if cur["rods"] is not None and (rec["out"].get("rods") == cur["rods"] or relinked):
            return StageRun("reconstruct", "up to date", summary="/rods, /calibration")
    t0 = time.perf_counter()
    attrs = {"source": str(inp.calib), "world": opts.world or "", "units": "m"}
    rods = reconstruct_experiment(run.out, inp.rig, cams=list(inp.cams), joint=opts.joint,
                                  options=MatchOptions(gate_px=opts.gate, no_match_cost=opts.no_match_cost,
                                                       one_end=opts.one_end),
                                  workers=run.workers, scheduler=run.address, force=run.force, quiet=run.quiet,
                                  calibration_attrs=attrs)
    seconds = time.perf_counter() - t0
    run.save("reconstruct", key, run.fps("rods", "calibration"), inputs, seconds)
    a = rods.attrs
    err = np.asarray(rods["reproj_err"])
    err = err[np.isfinite(err)]
    med = f"{np.median(err):.2f} px" if len(err) else "n/a"
    return StageRun("reconstruct", "ran", seconds,
                    f"{a['n_frames']} frames, {a['n_matched']} rods in 3D ({a.get('n_one_end', 0)} on one end), "
                    f"{a['n_single_view']} seen by one camera "
                    f"only, median reprojection error {med} -> /rods")


def _stage_track(run: _Run, opts: TrackOptions) -> StageRun:
    from tracker.link import track_experiment

    if run.fps("rods")["rods"] is None:
        raise PipelineError(f"{run.out}: has no /rods; run the reconstruct stage first")
    rods_in = _rods_lineage(run)
    params = asdict(opts)
    inputs = {"rods": rods_in, "config": run.config}
    key = digest({"stage": "track", "version": __version__, "params": params, "inputs": inputs})
    if run.kept(["rods"]):
        return StageRun("track", "kept", summary="/rods holds hand corrections (use --force to re-link it)")
    if run.fresh("track", "track", key, run.fps("rods")):
        return StageRun("track", "up to date", summary="/rods")
    t0 = time.perf_counter()
    summary = track_experiment(run.out, memory=opts.memory, max_speed=opts.max_speed, min_length=opts.min_length,
                               force=run.force, correct_pairings=opts.correct_pairings,
                               single_view=opts.single_view)
    seconds = time.perf_counter() - t0
    run.save("track", key, run.fps("rods"), inputs, seconds)
    return StageRun("track", "ran", seconds, f"{summary} -> /rods")


def _fit_on_cluster(run: _Run, params, cprm) -> dict:
    """`tracker.fit.fit_file` with the tracks fitted on the Dask cluster (same tables, row for row)."""
    from tracker import fit as fitmod

    exp, rods = fitmod.read_tracked(run.out)
    # the per-track steps of tracker.fit.fit_rods, with the batches sent to the cluster
    tracks = fitmod.tracks_of(rods)
    fps = float(exp.fps)

    def fit_all(some, prm):
        results = []
        if some:
            batches = fitmod.track_batches(some, _n_workers(run.client, run.workers))
            futures = run.client.map(fitmod.fit_batch, batches, fps=fps, prm=prm, pure=False)
            for part in run.client.gather(futures):
                results += part
            results.sort(key=lambda r: r[0])
        return results

    used, info = fitmod.calibrated_params(tracks, params, fps, fit_all)
    results = fit_all(tracks, used)
    fit, coll = fitmod.assemble(results, exp, params=used, collision_params=cprm)
    fit.attrs.update(info)
    return fitmod.write_fit(run.out, fit, coll, params, cprm, force=run.force)


def _stage_fit(run: _Run, params, cprm) -> StageRun:
    from tracker.collisions import CollisionParams
    from tracker.fit import FitParams, fit_file

    params = params if params is not None else FitParams()
    cprm = cprm if cprm is not None else CollisionParams()
    rods = run.fps("rods")["rods"]
    if rods is None:
        raise PipelineError(f"{run.out}: has no /rods; run the reconstruct and track stages first")
    inputs = {"rods": rods, "config": run.config}
    key = digest({"stage": "fit", "version": __version__, "params": asdict(params), "collision_params": asdict(cprm),
                  "inputs": inputs})
    kept = run.kept(["fit", "collisions"])
    if kept:
        return StageRun("fit", "kept", summary=f"/{kept} holds hand corrections (use --force to replace it)")
    if run.fresh("fit", "fit", key, run.fps("fit", "collisions")):
        return StageRun("fit", "up to date", summary="/fit, /collisions")
    t0 = time.perf_counter()
    if run.client is not None:
        s = _fit_on_cluster(run, params, cprm)
    else:
        s = fit_file(run.out, params=params, collision_params=cprm, workers=run.workers, quiet=run.quiet,
                     force=run.force)
    seconds = time.perf_counter() - t0
    run.save("fit", key, run.fps("fit", "collisions"), inputs, seconds)
    k = s["length_noise_scale"]
    factor = "" if k != k else f", noise factor {k:.2f} from the rod lengths" + (
        "" if s["noise_factor_applied"] else " (not applied)")
    return StageRun("fit", "ran", seconds, f"{s['tracks']} tracks, {s['rows']} rows, {s['collisions']} collisions "
                                           f"({s['particle']} particle, {s['wall']} wall){factor} -> /fit, /collisions")


def _stage_analyze(run: _Run, opts: AnalyzeOptions, report: Path) -> StageRun:
    from tracker.analysis import analyze_file
    from tracker.report import write_report

    cur = run.fps("fit", "collisions", "rods")
    if cur["fit"] is None:
        raise PipelineError(f"{run.out}: has no /fit; run the fit stage first")
    # the folder is not part of the key: a report is up to date where its analysis.json is the one written
    params = asdict(opts)
    inputs = {**cur, "config": run.config}
    key = digest({"stage": "analyze", "version": __version__, "params": params, "inputs": inputs})
    rec = run.records.get("analyze") or {}
    summary_file = report / "analysis.json"
    if "analyze" not in run.forced and rec.get("key") == key and (report / "report.html").is_file() \
            and summary_file.is_file() and rec.get("out", {}).get("analysis.json") == file_fingerprint(summary_file):
        return StageRun("analyze", "up to date", summary=str(report / "report.html"))
    t0 = time.perf_counter()
    ana = analyze_file(run.out, t_min=opts.t_min, t_max=opts.t_max, n_boot=opts.bootstrap, seed=opts.seed,
                       bin_width=opts.bin_width, min_track_time=opts.min_track_time)
    page = write_report(ana.to_dict(), report)
    seconds = time.perf_counter() - t0
    run.save("analyze", key, {"analysis.json": file_fingerprint(summary_file)}, inputs, seconds)
    taus = []
    for c in ana.components:
        fit = ana.haff.get((c.rodtype, "total"))
        if fit is not None and fit.ok:
            taus.append(f"tau_{c.name} = {fit.tau:.3g} s")
    return StageRun("analyze", "ran", seconds, f"{', '.join(taus) or 'no Haff fit'} -> {page}")


def process(cam1: str | os.PathLike | None, cam2: str | os.PathLike | None, *,
            calib: str | os.PathLike | None, out: str | os.PathLike,
            report: str | os.PathLike | None = None, experiment: Experiment | None = None,
            palette: Palette | None = None, detect: DetectOptions | None = None,
            reconstruct: ReconstructOptions | None = None, track: TrackOptions | None = None,
            fit: Any = None, collisions: Any = None, analyze: AnalyzeOptions | None = None,
            start: str | None = None,
            only: str | Sequence[str] | None = None, force: bool = False, workers: int = 1,
            scheduler: str | None = None, quiet: bool = True, commit_interval: float = 10.0,
            log: Callable[[str], None] | None = None,
            on_commit: Callable[[str, int], None] | None = None) -> ProcessResult:
    """Run the pipeline on one drop (``rodtrack process``).

    Parameters
    ----------
    cam1, cam2 : path-like
        Each camera's frames: a folder of numbered images or a video file, synchronised frame for frame.
    calib : path-like
        Calibration (native, ParticleTracking or OpenCV), needed when the reconstruction runs.
    out : path-like
        Experiment file; created from `experiment` (default the mixture preset) and `palette` when missing.
    report : path-like, optional
        Report folder; default `default_report_dir`.
    experiment : Experiment, optional
        For a new file only.
    palette : Palette, optional
        Colours to detect (default: the experiment's); its colour names must be the experiment's.
    detect, reconstruct, track, analyze : options of the stages, optional
    fit : tracker.fit.FitParams, optional
    collisions : tracker.collisions.CollisionParams, optional
        Options of the fit stage (``rodtrack fit``'s options: `tracker.commands._common.add_fit_options`).
    start : str, optional
        Run from this stage on (the stages before it are left as they are); it and every later stage run
        even when up to date.
    only : str or list of str, optional
        Run only these stages, even when up to date.
    force : bool
        Replace hand-corrected groups.
    workers : int
        Processes for frame chunks, frame ranges and trajectory fits (and a local cluster's size).
    scheduler : str, optional
        ``"local"`` or a Dask scheduler address: the same work goes to dask.distributed.
    quiet : bool
        No progress bars and no stage lines.
    commit_interval : float
        Seconds between commits of the detection's progress.
    log : callable, optional
        Receives one line per stage step (default: printed unless `quiet`).
    on_commit : callable, optional
        Called with (camera, frames done) after each commit of the detection's progress.

    Returns
    -------
    ProcessResult

    Raises
    ------
    PipelineError, tracker.store.StoreError, detect.frames.FrameError, reconstruct.camera.CalibrationError
        Bad input, before anything is written.
    """
    t_start = time.perf_counter()
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise PipelineError(f"--workers: must be an integer >= 1, got {workers!r}")
    if not (isinstance(commit_interval, int | float) and commit_interval >= 0):
        raise PipelineError(f"commit_interval: must be a number >= 0, got {commit_interval!r}")
    stages = select_stages(start, only)
    forced = set(stages) if (start is not None or only is not None) else set()
    detect = detect or DetectOptions()
    reconstruct = reconstruct or ReconstructOptions()
    track = track or TrackOptions()
    analyze = analyze or AnalyzeOptions()
    inp = _check_inputs(cam1, cam2, calib=calib, out=out, experiment=experiment, palette=palette, detect=detect,
                        reconstruct=reconstruct, stages=stages)
    report_dir = Path(report) if report is not None else default_report_dir(inp.out)
    if "analyze" in stages:
        if report_dir.exists() and not report_dir.is_dir():
            raise PipelineError(f"--report: {report_dir} exists and is not a folder")
        if not report_dir.parent.is_dir():
            raise PipelineError(f"--report: folder {report_dir.parent} does not exist")
    say = _log(quiet, log)
    result = ProcessResult(inp.out, report_dir / "report.html", inp.cams)
    report_created = not report_dir.exists()
    created = False
    try:
        with _cluster(scheduler, workers) as (client, address):
            if inp.new_file:
                store.create(inp.out, inp.experiment)
                created = True
            run = _Run(inp, force=force, forced=forced, workers=workers, client=client, address=address,
                       quiet=quiet, log=say)
            for stage in STAGES:
                if stage not in stages:
                    continue
                if stage == "detect":
                    result.steps += _stage_detect(run, detect, commit_interval=commit_interval, on_commit=on_commit)
                    continue
                if stage == "reconstruct":
                    step = _stage_reconstruct(run, reconstruct)
                elif stage == "track":
                    step = _stage_track(run, track)
                elif stage == "fit":
                    step = _stage_fit(run, fit, collisions)
                else:
                    step = _stage_analyze(run, analyze, report_dir)
                result.steps.append(step)
                say(step.line())
    except (ValueError, OSError):
        # bad input found while running: leave nothing behind that this call made
        if created:
            for p in (inp.out, inp.out.with_name(inp.out.name + ".lock")):
                with contextlib.suppress(OSError):
                    p.unlink()
        else:
            with contextlib.suppress(ValueError, OSError):
                partials = [t for t in store.list_tables(inp.out) if t.startswith(PARTIAL + "/")]
                if partials:
                    store.delete_groups(inp.out, partials)
        if report_created and report_dir.is_dir():
            shutil.rmtree(report_dir, ignore_errors=True)
        raise
    result.seconds = time.perf_counter() - t_start
    return result


# --------------------------------------------------------------------------------------------------------
# many drops
# --------------------------------------------------------------------------------------------------------
@dataclass
class DropRun:
    """The outcome of one drop of `process_many`: its name, the experiment file, the report page, the stage
    lines, the wall time (s) and the error message (None when it went through).
    """

    name: str
    out: Path
    report: Path | None
    lines: list[str] = field(default_factory=list)
    seconds: float = 0.0
    error: str | None = None
    where: str = ""


def _one_drop(name: str, kwargs: dict[str, Any]) -> DropRun:
    """`process` of one drop, its errors caught (it runs in a worker process or on a Dask worker)."""
    kw = dict(kwargs)
    cam1, cam2 = kw.pop("cam1"), kw.pop("cam2")
    kw.update(workers=1, scheduler=None, quiet=True, log=None)
    lines: list[str] = []
    kw["log"] = lines.append
    t0 = time.perf_counter()
    try:
        res = process(cam1, cam2, **kw)
    except (ValueError, OSError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        return DropRun(name, Path(kw["out"]), None, lines, time.perf_counter() - t0, " ".join(str(msg).split()))
    return DropRun(name, res.out, res.report, lines, res.seconds, None, res.where())


def process_many(drops: Sequence[tuple[str, Mapping[str, Any]]], *, workers: int = 1, scheduler: str | None = None,
                 log: Callable[[DropRun], None] | None = None) -> list[DropRun]:
    """Run `process` on many drops, whole drops in parallel (``rodtrack process-many``).

    Parameters
    ----------
    drops : sequence of (name, kwargs)
        Per drop a name and the keyword arguments of `process` with ``cam1`` and ``cam2`` added (``workers``,
        ``scheduler``, ``quiet`` and ``log`` are set here: each drop runs its stages in one process).
    workers : int
        Drops at a time in local processes (1: one after the other, here), or the size of a local cluster.
    scheduler : str, optional
        ``"local"`` or a Dask scheduler address: each drop is one task on the cluster.
    log : callable, optional
        Called with each `DropRun` as it finishes.

    Returns
    -------
    list of DropRun
        In the order of `drops`; a drop that failed carries its error and the others still run.
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise PipelineError(f"--workers: must be an integer >= 1, got {workers!r}")
    names = [n for n, _ in drops]
    outs = [str(Path(kw["out"]).resolve()) for _, kw in drops]
    for i, o in enumerate(outs):
        if o in outs[:i]:
            raise PipelineError(f"drops '{names[outs.index(o)]}' and '{names[i]}' write the same file {o}")
    say = log or (lambda _r: None)
    results: list[DropRun | None] = [None] * len(drops)
    if scheduler is not None:
        with _cluster(scheduler, workers) as (client, _address):
            futures = [client.submit(_one_drop, n, dict(kw), pure=False) for n, kw in drops]
            for i, fut in enumerate(futures):
                results[i] = fut.result()
                say(results[i])
    elif workers == 1 or len(drops) <= 1:
        for i, (n, kw) in enumerate(drops):
            results[i] = _one_drop(n, dict(kw))
            say(results[i])
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")  # each drop in a fresh interpreter: no inherited threads or locks
        with ProcessPoolExecutor(max_workers=min(workers, len(drops)), mp_context=ctx) as ex:
            futs = [ex.submit(_one_drop, n, dict(kw)) for n, kw in drops]
            for i, fut in enumerate(futs):
                results[i] = fut.result()
                say(results[i])
    return [r for r in results if r is not None]
