"""tracker.pipeline.process and ``rodtrack process``: every stage on a rendered DEM drop, up-to-date
stages skipped, --from/--only, resume after a kill, bad input, ``rodtrack process-many``.

One small seeded drop (`tracker.pipeline.synthetic.tiny_spec`: 12 rods, 61 frames at 320 × 240 px) is
simulated, rendered and processed once per module; the tests copy the processed file where they change it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tracker import store
from tracker.cli import main
from tracker.pipeline import (
    STAGES,
    AnalyzeOptions,
    DetectOptions,
    PipelineError,
    TrackOptions,
    process,
    select_stages,
)
from tracker.pipeline.detection import partial_name
from tracker.pipeline.state import group_fingerprints
from tracker.pipeline.synthetic import make_drop, tiny_spec

GROUPS = ["detections/cam1", "detections/cam2", "rods", "calibration", "fit", "collisions"]
FAST = {"detect": DetectOptions(tips=True), "analyze": AnalyzeOptions(bootstrap=0)}


@pytest.fixture(scope="module")
def drop(tmp_path_factory):
    return make_drop(tmp_path_factory.mktemp("drop"), tiny_spec())


@pytest.fixture(scope="module")
def experiment(drop):
    return store.read_experiment(drop.sim)


@pytest.fixture(scope="module")
def processed(drop, experiment, tmp_path_factory):
    d = tmp_path_factory.mktemp("processed")
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=d / "exp.h5", report=d / "report",
                  experiment=experiment, **FAST)
    return res


def _copy(processed, tmp_path):
    shutil.copy(processed.out, tmp_path / "exp.h5")
    shutil.copytree(processed.report.parent, tmp_path / "report")
    return tmp_path / "exp.h5", tmp_path / "report"


def _status(res) -> dict[str, str]:
    return {s.name: s.status for s in res.steps}


def test_every_stage_runs_and_writes_its_groups(processed, drop):
    assert _status(processed) == {"detect cam1": "ran", "detect cam2": "ran", "reconstruct": "ran", "track": "ran",
                                  "fit": "ran", "analyze": "ran"}
    tables = set(store.list_tables(processed.out))
    assert set(GROUPS) - {"calibration"} | {"calibration/cam1", "calibration/cam2"} <= tables
    assert not any(t.startswith("pipeline/partial") for t in tables)
    rods = store.read_table(processed.out, "rods")
    assert np.any(rods["particle"] >= 0)
    # one row of /detections per detected rod, every frame of both cameras seen
    n_frames = len(list(drop.cam1.iterdir()))
    for cam in ("cam1", "cam2"):
        det = store.read_table(processed.out, f"detections/{cam}")
        assert det.attrs["n_frames"] == n_frames
        assert det.attrs["camera"] == cam
    assert (processed.report.parent / "analysis.json").is_file() and processed.report.is_file()
    line = processed.where()
    assert line.startswith(str(processed.out)) and "/detections/{cam1,cam2} /rods /fit /collisions" in line
    assert line.endswith(f"report: {processed.report}")
    assert sum(processed.stage_seconds().values()) <= processed.seconds


def test_pipeline_detections_equal_rodtrack_detect(processed, drop, tmp_path):
    """The pipeline's chunked, resumable detection writes the table `rodtrack detect` writes, row for row."""
    out = tmp_path / "d.h5"
    shutil.copy(processed.out, out)
    store.delete_groups(out, ["detections/cam2"])
    assert main(["detect", str(drop.cam2), "--cam", "cam2", "--out", str(out), "--tips", "--min-length", "12",
                 "-q"]) == 0
    a = store.read_table(processed.out, "detections/cam2")
    b = store.read_table(out, "detections/cam2")
    for col in store.SCHEMAS["detections"]:
        assert np.array_equal(a[col], b[col]), col


def test_second_run_is_up_to_date_and_changes_nothing(processed, drop, tmp_path):
    out, report = _copy(processed, tmp_path)
    before = group_fingerprints(out, GROUPS)
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=out, report=report, **FAST)
    assert set(_status(res).values()) == {"up to date"}
    assert group_fingerprints(out, GROUPS) == before


def test_changed_option_reruns_that_stage_and_what_follows(processed, drop, tmp_path):
    out, report = _copy(processed, tmp_path)
    before = group_fingerprints(out, GROUPS)
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=out, report=report, track=TrackOptions(memory=2),
                  **FAST)
    assert _status(res) == {"detect cam1": "up to date", "detect cam2": "up to date", "reconstruct": "up to date",
                            "track": "ran", "fit": "ran", "analyze": "ran"}
    after = group_fingerprints(out, GROUPS)
    assert {g: after[g] == before[g] for g in ("detections/cam1", "detections/cam2", "calibration")} == \
        dict.fromkeys(("detections/cam1", "detections/cam2", "calibration"), True)
    # running it again with the new option: all up to date
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=out, report=report, track=TrackOptions(memory=2),
                  only=None, **FAST)
    assert set(_status(res).values()) == {"up to date"}


def test_touched_frame_redetects_that_camera_only(processed, drop, tmp_path):
    out, report = _copy(processed, tmp_path)
    cam1 = tmp_path / "cam1"
    shutil.copytree(drop.cam1, cam1)  # copy2 keeps the modification times: still up to date
    res = process(cam1, drop.cam2, calib=drop.calib, out=out, report=report, only=None, **FAST)
    assert set(_status(res).values()) == {"up to date"}
    first = sorted(cam1.iterdir())[0]
    st = first.stat()
    os.utime(first, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    res = process(cam1, drop.cam2, calib=drop.calib, out=out, report=report, **FAST)
    # the same pixels give the same detections, so nothing after the detection of cam1 runs again
    assert _status(res) == {"detect cam1": "ran", "detect cam2": "up to date", "reconstruct": "up to date",
                            "track": "up to date", "fit": "up to date", "analyze": "up to date"}


def test_only_and_from_run_those_stages(processed, drop, tmp_path):
    out, report = _copy(processed, tmp_path)
    before = group_fingerprints(out, GROUPS)
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=out, report=report, only="track", **FAST)
    assert _status(res) == {"track": "ran"}
    res = process(None, None, calib=None, out=out, report=report, start="fit", **FAST)
    assert _status(res) == {"fit": "ran", "analyze": "ran"}
    # the stages not run are left as they were; /rods, /fit and /collisions are written again (the linking
    # rewrites the endpoints of /rods, so linking a linked /rods again need not repeat the first linking)
    after = group_fingerprints(out, GROUPS)
    for g in ("detections/cam1", "detections/cam2", "calibration"):
        assert after[g] == before[g], g
    assert store.read_table(out, "fit").attrs["stage"] == "fit"


def test_select_stages():
    assert select_stages() == list(STAGES)
    assert select_stages("track") == ["track", "fit", "analyze"]
    assert select_stages(only="fit,detect") == ["detect", "fit"]
    with pytest.raises(PipelineError, match="--only: unknown stage 'tracking'"):
        select_stages(only="tracking")
    with pytest.raises(PipelineError, match="--from: unknown stage"):
        select_stages("nope")
    with pytest.raises(PipelineError, match="give one of them"):
        select_stages("fit", "track")


KILLED = """
import os, sys
from tracker import store
from tracker.pipeline import DetectOptions, process
exp = store.read_experiment(sys.argv[4])

def stop(cam, n):
    if cam == "cam2" and n >= 32:
        os._exit(9)  # a hard stop right after a commit: no cleanup runs

process(sys.argv[1], sys.argv[2], calib=sys.argv[3], out=sys.argv[5], experiment=exp, only="detect",
        detect=DetectOptions(tips=True), commit_interval=0, on_commit=stop)
"""


def test_detection_resumes_after_a_kill(processed, drop, tmp_path):
    out = tmp_path / "exp.h5"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(KILLED), str(drop.cam1), str(drop.cam2),
                        str(drop.calib), str(drop.sim), str(out)], env=env, capture_output=True, text=True)
    assert r.returncode == 9, r.stderr
    tables = store.list_tables(out)
    assert "detections/cam1" in tables and "detections/cam2" not in tables
    part = store.read_table(out, partial_name("cam2"))
    assert part.attrs["next_frame"] == 32 and len(part) > 0
    res = process(drop.cam1, drop.cam2, calib=drop.calib, out=out, only="detect", detect=DetectOptions(tips=True))
    assert res.step("detect cam2").status == "ran"
    assert "32 of them resumed" in res.step("detect cam2").summary
    assert res.step("detect cam1").status == "ran"  # --only runs it even though it is up to date
    assert partial_name("cam2") not in store.list_tables(out)
    for cam in ("cam1", "cam2"):
        a = store.read_table(processed.out, f"detections/{cam}")
        b = store.read_table(out, f"detections/{cam}")
        for col in store.SCHEMAS["detections"]:
            assert np.array_equal(a[col], b[col]), (cam, col)


def test_bad_input_names_the_problem_and_leaves_nothing(drop, experiment, tmp_path, capsys):
    short = tmp_path / "short"
    shutil.copytree(drop.cam2, short)
    sorted(short.iterdir())[-1].unlink()
    out = tmp_path / "exp.h5"
    with pytest.raises(PipelineError, match="frame for frame"):
        process(drop.cam1, short, calib=drop.calib, out=out, experiment=experiment)
    assert not out.exists()
    # the CLI: one line, exit code 2, an existing file left as it was
    shutil.copy(drop.sim, out)
    before = out.read_bytes()
    argv = ["process", str(drop.cam1), str(short), "--calib", str(drop.calib), "--out", str(out), "-q"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rodtrack process: error:") and "frame for frame" in err and "\n" not in err
    assert out.read_bytes() == before
    calib = json.loads(drop.calib.read_text())
    calib["cameras"]["cam1"]["width"] = 640
    bad = tmp_path / "calib.json"
    bad.write_text(json.dumps(calib))
    with pytest.raises(PipelineError, match="calibrated for 640×240 px but the frames"):
        process(drop.cam1, drop.cam2, calib=bad, out=tmp_path / "b.h5", experiment=experiment)
    assert not (tmp_path / "b.h5").exists()
    assert main(["process", str(drop.cam1), str(drop.cam2), "--calib", str(drop.calib), "--out",
                 str(tmp_path / "c.h5"), "--only", "tracking", "-q"]) == 2
    assert "unknown stage 'tracking'" in capsys.readouterr().err


def test_process_many_runs_each_drop_and_reports_the_failed_one(drop, tmp_path, capsys):
    (tmp_path / "drops.toml").write_text(textwrap.dedent(f"""
        [defaults]
        calib = "{drop.calib}"
        experiment = "{drop.sim}"
        tips = true
        only = "detect"
        frames-range = "0:16"

        [[drop]]
        name = "a"
        cam1 = "{drop.cam1}"
        cam2 = "{drop.cam2}"
        out = "a.h5"

        [[drop]]
        cam1 = "{drop.cam1}"
        cam2 = "missing"
        out = "b.h5"
    """))
    assert main(["process-many", str(tmp_path / "drops.toml"), "--workers", "2"]) == 2
    text = capsys.readouterr().out
    assert "a: done in" in text and "b: error:" in text and "missing" in text
    assert "1 of 2 drops processed; failed: b" in text
    det = store.read_table(tmp_path / "a.h5", "detections/cam1")
    assert det.attrs["n_frames"] == 16 and set(np.unique(det["frame"])) <= set(range(16))
    assert not (tmp_path / "b.h5").exists()
    (tmp_path / "bad.toml").write_text('[[drop]]\ncam1 = "x"\ncam2 = "y"\nout = "z.h5"\nmemroy = 3\n')
    assert main(["process-many", str(tmp_path / "bad.toml")]) == 2
    err = capsys.readouterr().err
    assert "drop 1 (z)" in err and "unknown option 'memroy'" in err


def _options(module) -> set[str]:
    import argparse

    p = argparse.ArgumentParser(add_help=False)
    module.add_arguments(p)
    return {s for a in p._actions for s in a.option_strings}


def test_process_accepts_every_option_of_the_stages_it_runs():
    from tracker.commands import analyze, detect, fit, process, reconstruct, track

    mine = _options(process)
    renamed = {"--min-length": "--min-rod-length"}  # detect's (px); process's --min-length is tracking's (frames)
    not_here = {"--cam", "--out", "--truth", "--tracked-only"}  # set by process itself / analysis of the truth
    for mod in (detect, reconstruct, track, fit, analyze):
        for opt in _options(mod) - not_here:
            want = renamed.get(opt, opt) if mod is detect else opt
            assert want in mine, f"rodtrack {mod.__name__.rsplit('.', 1)[1]} {opt} is missing from rodtrack process"


def test_process_options_reach_the_stages():
    from tracker.cli import build_parser
    from tracker.commands.process import options_from_args

    args = build_parser().parse_args(["process", "a", "b", "--calib", "c.json", "--out", "e.h5", "--memory", "7",
                                      "--kink-cost", "9", "--wall-tol", "0.003", "--min-rod-length", "20",
                                      "--no-joint", "--two-ends-only", "--frames-range", "5:50", "--bootstrap", "0",
                                      "--from", "track", "--correct-pairings", "--white-noise",
                                      "--length-tolerance", "0.2"])
    kw = options_from_args(args)
    assert kw["track"].memory == 7 and kw["track"].correct_pairings is True
    assert kw["fit"].kink_cost == 9 and kw["fit"].omega_kink_cost == 12
    assert kw["fit"].correlated_noise is False and kw["fit"].length_tolerance == 0.2
    assert kw["collisions"].wall_tol == 0.003
    assert kw["detect"].min_length == 20 and kw["detect"].frame_range == (5, 50)
    assert kw["reconstruct"].joint is False and kw["reconstruct"].one_end is False
    assert kw["analyze"].bootstrap == 0 and kw["start"] == "track"
    plain = options_from_args(build_parser().parse_args(["process", "a", "b", "--calib", "c.json", "--out", "e.h5"]))
    assert plain["reconstruct"].joint is True and plain["reconstruct"].one_end is True  # the defaults
