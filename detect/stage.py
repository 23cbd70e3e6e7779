"""The detection stage: every frame of one camera into ``/detections/<cam>`` (``rodtrack detect``).

Frames come from a folder of numbered images or a video (`detect.frames`); with one worker a background
thread decodes ahead while the detector runs, with several workers each process decodes and detects its
own chunk of frames (a video is decoded here and its frames are sent to the workers). The table is written
in one atomic step with the detector's parameters in its attrs; hand-corrected detections (attrs
``corrected=True``) are kept unless `force`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from detect.frames import FrameSource, prefetch
from tracker import store
from tracker.config import ConfigError, Experiment, Palette, mixture
from tracker.progress import progress
from tracker.store import Table

__all__ = ["aspect_ratios", "detect_experiment", "detect_frames", "detections_table", "with_frame"]

#: Frames per task handed to a worker process.
CHUNK = 8


def with_frame(t: Table, frame: int) -> Table:
    """One frame's detections (`detect_rods` columns) with a leading ``frame`` column."""
    cols = {"frame": np.full(len(t), frame, np.int32)}
    cols.update(t.columns)
    return Table(cols)


def detections_table(parts: Sequence[Table]) -> Table:
    """Per-frame tables (`with_frame`) as one table in the ``/detections`` schema (dtypes, column order)."""
    if not parts:
        return Table.empty("detections")
    t = Table.concat(parts)
    return Table({name: np.asarray(t[name]).astype(dtype, copy=False)
                  for name, (dtype, _) in store.SCHEMAS["detections"].items()})


# one detector per worker process, built once
_WORKER: dict[str, Any] = {}


def _init_worker(palette_dict: dict, options: dict) -> None:
    from detect.color import ColorDetector

    # (no cv2.setNumThreads(1) here: in a forked worker it can wait forever on the parent's thread pool)
    key = (repr(palette_dict), repr(options))
    inherited = _WORKER.get("inherit")
    if inherited is not None and inherited[0] == key:
        _WORKER["det"] = inherited[1]  # forked: the parent's detector (its look-up table and models) is here
    else:
        _WORKER["det"] = ColorDetector(Palette.from_dict(palette_dict), **options)


def _detect_files(task: list[tuple[int, str]]) -> list[tuple[int, Table]]:
    from detect.frames import read_image

    det = _WORKER["det"]
    return [(n, det(read_image(p))) for n, p in task]


def _detect_images(task: list[tuple[int, np.ndarray]]) -> list[tuple[int, Table]]:
    det = _WORKER["det"]
    return [(n, det(img)) for n, img in task]


def _dask_chunk(palette_dict: dict, options: dict, task: list[tuple[int, str]]) -> list[tuple[int, Table]]:
    if "det" not in _WORKER or _WORKER.get("key") != (repr(palette_dict), repr(options)):
        _init_worker(palette_dict, options)
        _WORKER["key"] = (repr(palette_dict), repr(options))
    return _detect_files(task)


def _chunks(items: Sequence, n: int) -> list[list]:
    return [list(items[i:i + n]) for i in range(0, len(items), n)]


def _chunk_size(n_frames: int, workers: int) -> int:
    """Frames per task: about four tasks per worker (a short run keeps every worker busy), at most CHUNK
    (also when the number of frames is unknown, 0).
    """
    if n_frames <= 0:
        return CHUNK
    return max(1, min(CHUNK, -(-n_frames // (4 * workers))))


def _parallel(source: FrameSource, palette: Palette, options: dict, workers: int,
              scheduler: str | None, detector: Any = None) -> Iterator[tuple[int, Table]]:
    """(frame, table) in frame order, computed in worker processes or on a Dask cluster (`detector`: this
    process's detector of `palette` and `options`, which forked workers take over instead of building one).
    """
    pal = palette.to_dict()
    chunk = _chunk_size(len(source), workers)
    if scheduler is not None:
        if source.kind != "images":
            raise ValueError("--scheduler: a Dask cluster reads frames itself: give a folder of images, not a video")
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - dask is a dependency of the dev install
            raise ImportError("--scheduler needs dask.distributed: pip install 'rodtrack[dask]'") from exc
        tasks = _chunks([(n, str(source.file(n))) for n in source.numbers or []], chunk)
        if scheduler == "local":
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            cluster = None
            client = Client(scheduler)
        try:
            futures = client.map(_dask_chunk, [pal] * len(tasks), [options] * len(tasks), tasks, pure=False)
            for fut in futures:
                yield from fut.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # fork before any reader thread starts; the detector is built once per worker
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
    if detector is not None and ctx.get_start_method() == "fork":
        _WORKER["inherit"] = ((repr(pal), repr(options)), detector)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(pal, options)) as ex:
            yield from _pool_results(ex, source, chunk, workers)
    finally:
        _WORKER.pop("inherit", None)


def _pool_results(ex: Any, source: FrameSource, chunk: int, workers: int) -> Iterator[tuple[int, Table]]:
    if source.kind == "images":
        tasks = _chunks([(n, str(source.file(n))) for n in source.numbers or []], chunk)
        for res in ex.map(_detect_files, tasks):
            yield from res
        return
    for _, res in submit_batches(prefetch(source), max(1, chunk // 2), lambda b: ex.submit(_detect_images, b), workers):
        yield from res


def submit_batches(frames: Iterator[tuple[int, np.ndarray]], size: int, submit: Callable[[list], Any],
                   workers: int) -> Iterator[tuple[list[int], Any]]:
    """Decoded frames sent to a pool in batches: (frame numbers, result) of each batch, in order.

    `frames` yields (number, image); `submit(batch)` returns a future. At most 2 · `workers` batches wait
    at a time, so a long video is not decoded into memory ahead of the workers.
    """
    pending: list[tuple[list[int], Any]] = []
    batch: list[tuple[int, np.ndarray]] = []
    for item in frames:
        batch.append(item)
        if len(batch) == size:
            pending.append(([n for n, _ in batch], submit(batch)))
            batch = []
        while len(pending) > 2 * workers:
            nums, fut = pending.pop(0)
            yield nums, fut.result()
    if batch:
        pending.append(([n for n, _ in batch], submit(batch)))
    for nums, fut in pending:
        yield nums, fut.result()


def detect_frames(source: FrameSource | str | os.PathLike, *, palette: Palette, workers: int = 1,
                  scheduler: str | None = None, quiet: bool = True, **options: Any) -> Table:
    """Detect the rods of every frame of one camera with the colour detector.

    Parameters
    ----------
    source : FrameSource or path-like
        A folder of numbered images or a video.
    palette : tracker.config.Palette
    workers : int
        Processes (1: this one, with a background decoding thread).
    scheduler : str, optional
        A Dask scheduler address (``"local"`` for a local cluster of `workers` processes); folders only.
    quiet : bool
        No progress bar.
    **options
        Keyword options of `detect.color.ColorDetector` (min_length, max_length, width, expected, roi,
        min_score, refine, bits, max_mahalanobis, aspect, hidden, width_profiles).

    Returns
    -------
    tracker.store.Table
        The ``detections`` schema: frame, color, x1, y1, x2, y2, width, score, sorted by frame; attrs hold
        the detector's parameters and the number of frames.
    """
    from detect.color import ColorDetector

    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
    src = source if isinstance(source, FrameSource) else FrameSource(source)
    det = ColorDetector(palette, **options)  # validates the options here, before any worker starts
    t0 = time.perf_counter()
    parts: list[Table] = []
    frames: list[int] = []
    bar = {"total": len(src) or None, "desc": "detect", "unit": "frame", "quiet": quiet}
    if workers == 1 and scheduler is None:
        for n, img in progress(prefetch(src), **bar):
            parts.append(with_frame(det(img), n))
            frames.append(n)
    else:
        for n, t in progress(_parallel(src, palette, options, workers, scheduler, det), **bar):
            parts.append(with_frame(t, n))
            frames.append(n)
    params = det.params()
    params.update({
        "source": str(src.path), "n_frames": len(frames),
        "first_frame": min(frames) if frames else -1, "last_frame": max(frames) if frames else -1,
        "elapsed_s": round(time.perf_counter() - t0, 3), "workers": workers,
    })
    return Table(detections_table(parts).columns, params)


def _experiment_for(out: Path, *, palette: Palette | None, experiment: Experiment | None) -> tuple[Experiment, bool]:
    """The experiment of `out` (and whether the file must be created), with the palette to detect."""
    if out.exists():
        exp = store.read_experiment(out)
        if palette is not None:
            if palette.names != exp.palette.names:
                raise ConfigError(
                    f"{out}: the palette's colours ({', '.join(palette.names)}) differ from the experiment's "
                    f"({', '.join(exp.palette.names)}); a detection's colour is an index into the experiment's palette"
                )
            exp = exp.replace(palette=palette)
        return exp, False
    exp = experiment if experiment is not None else mixture()
    if palette is not None:
        try:
            exp = exp.replace(palette=palette)
        except ConfigError as exc:
            raise ConfigError(f"palette: does not fit the experiment ({exc}); give --experiment with this palette") \
                from None
    return exp, True


def aspect_ratios(exp: Experiment) -> list[float]:
    """Per palette colour the aspect ratio ℓ/d of its rods (the mean over its types when it holds several;
    0 for colours without rods): the ``aspect`` option of `detect.color.ColorDetector`.
    """
    out = []
    for i, c in enumerate(exp.palette.colors):
        types = [c.rodtype] if c.rodtype is not None else exp.types_of_color(i)
        if not types:
            out.append(0.0)
            continue
        out.append(float(np.mean([exp.rod_types[t - 1].aspect_ratio for t in types])))
    return out


def detect_experiment(frames: str | os.PathLike, *, cam: str, out: str | os.PathLike, palette: Palette | None = None,
                      experiment: Experiment | None = None, frame_range: tuple[int, int | None] | None = None,
                      force: bool = False, workers: int = 1, scheduler: str | None = None, quiet: bool = True,
                      tips: bool = False, method: str = "color", keypoint_options: Mapping[str, Any] | None = None,
                      **options: Any) -> Table:
    """Detect one camera's frames and write ``/detections/<cam>`` of an experiment file.

    Parameters
    ----------
    frames : path-like
        A folder of numbered images or a video.
    cam : str
        Camera name (``cam1`` …).
    out : path-like
        Experiment file; created (with `experiment`, default the mixture preset, and `palette`) when missing.
    palette : Palette, optional
        Default: the experiment's. Its colour names must be the experiment's (the ``color`` column indexes it).
    experiment : Experiment, optional
        For a new file only.
    frame_range : (int, int or None), optional
        Frames ``start <= frame < stop``.
    force : bool
        Replace hand-corrected detections.
    workers, scheduler, quiet
        See `detect_frames`.
    tips : bool
        Report the projected tips of the capsules (the renderer's truth convention) instead of the
        silhouette's ends: the rods' aspect ratios come from the experiment.
    method : {"color", "keypoint"}
        The colour detector, or the keypoint model of `detect.keypoint` (``keypoint_options`` go to it).
    **options
        Options of `detect.color.ColorDetector`.

    Returns
    -------
    tracker.store.Table
        What was written.

    Raises
    ------
    tracker.store.CorrectedDataError
        ``/detections/<cam>`` holds hand corrections and `force` is False (checked before detecting).
    ImportError
        `method` is "keypoint" and `detect.keypoint` is not available.
    """
    if not (isinstance(cam, str) and cam and "/" not in cam):
        raise ValueError(f"cam: must be a camera name without '/', got {cam!r}")
    if method not in ("color", "keypoint"):
        raise ValueError(f"method: must be 'color' or 'keypoint', got {method!r}")
    outp = Path(out)
    if outp.is_dir():
        raise store.StoreError(f"{outp}: is a folder, not an experiment file")
    if not outp.parent.is_dir():
        raise store.StoreError(f"{outp}: folder {outp.parent} does not exist")
    exp, create = _experiment_for(outp, palette=palette, experiment=experiment)
    group = f"detections/{cam}"
    if not create and not force and store.has_group(outp, group):
        if store.group_attrs(outp, group).get("corrected") is True:
            raise store.CorrectedDataError(
                f"{outp}: /{group} holds hand corrections (corrected=true); use --force to replace it")
    src = FrameSource(frames, frame_range=frame_range)
    if len(src) == 0 and src.kind == "images":
        raise ValueError(f"{src.path}: no frames in the range {frame_range}")
    src.check_frames()
    if method == "keypoint":
        table = _detect_keypoint(src, exp.palette, quiet=quiet, **dict(keypoint_options or {}))
    else:
        if tips:
            options["aspect"] = aspect_ratios(exp)
        table = detect_frames(src, palette=exp.palette, workers=workers, scheduler=scheduler, quiet=quiet, **options)
    table.attrs["camera"] = cam
    if create:
        store.create(outp, exp, tables={group: table})
    else:
        store.write_tables(outp, {group: table}, force=force)
    return table


#: The older name (`tracker.pipeline` imports it).
_aspects = aspect_ratios


def _detect_keypoint(src: FrameSource, palette: Palette, *, quiet: bool, **kw: Any) -> Table:
    try:
        from detect.keypoint.infer import detect_frames_keypoint
    except ImportError as exc:
        raise ImportError(f"the keypoint detector (detect.keypoint) is not available: {exc}") from None
    t0 = time.perf_counter()
    numbers: list[int] = []

    def images():
        for n, img in progress(prefetch(src), total=len(src) or None, desc="detect", unit="frame", quiet=quiet):
            numbers.append(n)
            yield img

    tables = detect_frames_keypoint(images(), palette=palette, **kw)
    parts = [with_frame(t, n) for n, t in zip(numbers, tables, strict=True)]
    table = detections_table(parts)
    params = {"method": "keypoint", "palette": palette.to_dict(), "source": str(src.path),
              "n_frames": len(numbers), "elapsed_s": round(time.perf_counter() - t0, 3)}
    params.update({k: v for k, v in kw.items() if isinstance(v, int | float | str | bool) or v is None})
    return Table(table.columns, params)
