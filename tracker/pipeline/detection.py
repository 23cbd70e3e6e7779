"""Resumable detection of one camera's frames for the pipeline.

Frames are detected in chunks of `CHUNK` frames, in this process (a background thread decodes ahead),
in local worker processes or on a Dask cluster, and the chunks come back in frame order. Every
`commit_interval` seconds the rows so far are committed to ``/pipeline/partial/<cam>`` of the experiment
file (`tracker.store.write_tables`, atomic) together with the detection key and the next frame to do. A
run that is stopped (killed, Ctrl-C, power cut) and started again with the same key continues after the
last committed frame; the caller swaps the finished table into ``/detections/<cam>`` and deletes the
partial group in one atomic step.

The per-frame detector is `detect.color.ColorDetector` (one per worker process, built once) or the
keypoint model of `detect.keypoint`; the table is the one ``rodtrack detect`` writes for the same frames
and options, row for row.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from detect.stage import detections_table, submit_batches, with_frame
from tracker import store
from tracker.config import Palette
from tracker.pipeline.state import PARTIAL
from tracker.progress import progress
from tracker.store import Table

__all__ = ["CHUNK", "DetectJob", "detect_camera", "frame_files", "partial_name"]

#: Frames per task handed to a worker.
CHUNK = 16


@dataclass
class DetectJob:
    """One camera to detect.

    Attributes
    ----------
    cam : str
        Camera name (the group is ``/detections/<cam>``).
    source : detect.frames.FrameSource
        Its frames (a folder of numbered images or a video, with the frame range applied).
    palette : Palette
        Colours to detect; ``color`` indexes it.
    method : {"color", "keypoint"}
    options : dict
        Keyword options of `detect.color.ColorDetector` (colour) or of
        `detect.keypoint.detect_frames_keypoint` (keypoint: ``model``, ``expected``).
    key : str
        Digest of the frames, palette, method and options: partial results of another key are discarded.
    """

    cam: str
    source: Any
    palette: Palette
    method: str
    options: dict[str, Any]
    key: str
    attrs: dict[str, Any] = field(default_factory=dict)


def partial_name(cam: str) -> str:
    """Group path of the partial detections of camera `cam`."""
    return f"{PARTIAL}/{cam}"


def frame_files(source) -> list[tuple[int, Path]] | None:
    """(frame, file) of a folder source in frame order; None for a video."""
    if source.kind != "images":
        return None
    return [(n, source.file(n)) for n in source.numbers]


# ---- per-frame work, in whatever process runs it --------------------------------------------------------
_DETECTORS: dict[tuple, Any] = {}
_LOCK = threading.Lock()


def _color_detector(palette_json: str, options_json: str):
    """The colour detector of these options, built once per process and thread."""
    from detect.color import ColorDetector

    key = (threading.get_ident(), palette_json, options_json)
    with _LOCK:
        det = _DETECTORS.get(key)
    if det is None:
        det = ColorDetector(Palette.from_dict(json.loads(palette_json)), **json.loads(options_json))
        with _LOCK:
            _DETECTORS[key] = det
    return det


def detect_files(files: Sequence[tuple[int, str]], palette_json: str, options_json: str) -> Table:
    """Detect a chunk of image files with the colour detector; one table, rows in frame order."""
    from detect.frames import read_image

    det = _color_detector(palette_json, options_json)
    return detections_table([with_frame(det(read_image(p)), n) for n, p in files])


def detect_images(images: Sequence[tuple[int, np.ndarray]], palette_json: str, options_json: str) -> Table:
    """Detect a chunk of decoded frames with the colour detector."""
    det = _color_detector(palette_json, options_json)
    return detections_table([with_frame(det(img), n) for n, img in images])


# ---- chunk schedules -----------------------------------------------------------------------------------
def _chunks(items: Sequence, n: int) -> list[list]:
    return [list(items[i:i + n]) for i in range(0, len(items), n)]


def _serial_chunks(job: DetectJob, todo, pal: str, opt: str) -> Iterator[tuple[list[int], Table]]:
    """Chunks detected here while a thread decodes ahead."""
    from detect.frames import prefetch, read_image

    if job.method == "keypoint":
        yield from _keypoint_chunks(job, todo)
        return
    det = _color_detector(pal, opt)
    frames = ((n, read_image(p)) for n, p in todo) if isinstance(todo, list) else todo
    batch: list[int] = []
    parts: list[Table] = []
    for n, img in prefetch(frames):
        parts.append(with_frame(det(img), n))
        batch.append(n)
        if len(batch) == CHUNK:
            yield batch, detections_table(parts)
            batch, parts = [], []
    if batch:
        yield batch, detections_table(parts)


def _keypoint_chunks(job: DetectJob, todo) -> Iterator[tuple[list[int], Table]]:
    from detect.frames import prefetch, read_image
    from detect.keypoint import detect_frames_keypoint, load_model

    kw = dict(job.options)
    kw["model"] = load_model(kw.get("model"))
    frames = ((n, read_image(p)) for n, p in todo) if isinstance(todo, list) else todo
    batch: list[tuple[int, np.ndarray]] = []

    def flush():
        tables = detect_frames_keypoint([img for _, img in batch], palette=job.palette, **kw)
        parts = [with_frame(t, n) for (n, _), t in zip(batch, tables, strict=True)]
        return [n for n, _ in batch], detections_table(parts)

    for item in prefetch(frames):
        batch.append(item)
        if len(batch) == CHUNK:
            yield flush()
            batch = []
    if batch:
        yield flush()


def _pool_chunks(job: DetectJob, todo, pal: str, opt: str, pool) -> Iterator[tuple[list[int], Table]]:
    """Chunks detected by a concurrent.futures pool (files: workers read them; video: decoded here)."""
    if isinstance(todo, list):
        tasks = _chunks([(n, str(p)) for n, p in todo], CHUNK)
        futures = [pool.submit(detect_files, t, pal, opt) for t in tasks]
        for t, fut in zip(tasks, futures, strict=True):
            yield [n for n, _ in t], fut.result()
        return
    from detect.frames import prefetch

    workers = getattr(pool, "_max_workers", 2)
    yield from submit_batches(prefetch(todo), CHUNK, lambda b: pool.submit(detect_images, b, pal, opt), workers)


def _dask_chunks(todo: list, pal: str, opt: str, client) -> Iterator[tuple[list[int], Table]]:
    """Chunks of image files detected on a Dask cluster (its workers read the files)."""
    tasks = _chunks([(n, str(p)) for n, p in todo], CHUNK)
    futures = [client.submit(detect_files, t, pal, opt, pure=False) for t in tasks]
    try:
        for t, fut in zip(tasks, futures, strict=True):
            yield [n for n, _ in t], fut.result()
    finally:
        client.cancel(futures)


# ---- the stage step ----------------------------------------------------------------------------------
def _read_partial(out: Path, cam: str, key: str) -> tuple[list[Table], dict[str, Any]]:
    name = partial_name(cam)
    if not store.has_group(out, name):
        return [], {}
    t = store.read_table(out, name)
    if t.attrs.get("key") != key:
        return [], {}
    cols = Table({k: t[k] for k in store.SCHEMAS["detections"]})
    return [cols], dict(t.attrs)


def detect_camera(out: str | os.PathLike, job: DetectJob, *, workers: int = 1, pool=None, client=None,
                  commit_interval: float = 10.0, quiet: bool = True,
                  on_commit: Callable[[str, int], None] | None = None) -> tuple[Table, dict[str, Any]]:
    """Detect every frame of one camera, resuming from and committing to ``/pipeline/partial/<cam>``.

    Parameters
    ----------
    out : path-like
        Experiment file (exists).
    job : DetectJob
    workers : int
        Recorded in the table's attrs.
    pool : concurrent.futures.Executor, optional
        Worker processes for the chunks.
    client : dask.distributed.Client, optional
        A Dask client for the chunks (folders of images; a video is decoded and detected here or in `pool`).
    commit_interval : float
        Seconds between commits of the partial table (0: after every chunk).
    quiet : bool
        No progress bar.
    on_commit : callable, optional
        Called with (camera, frames done) after each commit (tests stop a run there).

    Returns
    -------
    table : Table
        The ``detections`` table of every frame, with the detector's parameters in its attrs.
    info : dict
        ``resumed_frames`` (frames taken from the partial group), ``n_frames``.
    """
    out = Path(out)
    done_parts, state = _read_partial(out, job.cam, job.key)
    frames_done: list[int] = list(state.get("frames", []))
    elapsed_before = float(state.get("elapsed_s", 0.0))
    next_frame = int(state.get("next_frame", -1))
    src = job.source
    src.check_frames()
    files = frame_files(src)
    if files is not None:
        todo: Any = [(n, p) for n, p in files if n >= next_frame]
        total = len(files)
    else:
        from detect.frames import FrameSource

        start = 0 if src.frame_range is None else src.frame_range[0]
        stop = None if src.frame_range is None else src.frame_range[1]
        todo = FrameSource(src.path, frame_range=(max(start, next_frame), stop)) if next_frame > start else src
        total = len(src) or None
    pal = json.dumps(job.palette.to_dict(), sort_keys=True)
    opt = json.dumps(job.options, sort_keys=True)
    if job.method == "keypoint" or (pool is None and client is None):
        chunks = _serial_chunks(job, todo, pal, opt)
    elif client is not None and files is not None:
        chunks = _dask_chunks(todo, pal, opt, client)
    elif pool is not None:
        chunks = _pool_chunks(job, todo, pal, opt, pool)
    else:  # a video with only a Dask cluster: decoded and detected here
        chunks = _serial_chunks(job, todo, pal, opt)
    t0 = time.perf_counter()
    last_commit = t0
    parts = done_parts
    resumed = len(frames_done)
    bar = progress(chunks, total=None if total is None else -(-max(total - resumed, 0) // CHUNK),
                   desc=f"detect {job.cam}", unit="chunk", quiet=quiet)
    for nums, table in bar:
        parts.append(table)
        frames_done.extend(nums)
        now = time.perf_counter()
        if now - last_commit >= commit_interval:
            _commit(out, job, parts, frames_done, elapsed_before + now - t0)
            last_commit = now
            if on_commit is not None:
                on_commit(job.cam, len(frames_done))
    # the caller swaps the final table in and drops the partial group in one atomic step
    table = detections_table(parts)
    params = dict(job.attrs)
    params.update({
        "source": str(src.path), "n_frames": len(frames_done),
        "first_frame": min(frames_done) if frames_done else -1,
        "last_frame": max(frames_done) if frames_done else -1,
        "elapsed_s": round(elapsed_before + time.perf_counter() - t0, 3), "workers": workers,
        "camera": job.cam,
    })
    return Table(table.columns, params), {"resumed_frames": resumed, "n_frames": len(frames_done)}


def _commit(out: Path, job: DetectJob, parts: list[Table], frames: list[int], elapsed: float) -> None:
    t = detections_table(parts)
    attrs = {"key": job.key, "camera": job.cam, "next_frame": int(max(frames)) + 1, "frames": [int(f) for f in frames],
             "elapsed_s": round(elapsed, 3)}
    store.write_tables(out, {partial_name(job.cam): Table(t.columns, attrs)})
