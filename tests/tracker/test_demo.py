"""``rodtrack demo`` end to end on the tiny seeded drop, the golden regression of its metrics, and the
accuracy table.

The demo's drop is swapped for `tracker.pipeline.synthetic.tiny_spec` (12 rods, 61 frames at 320 × 240 px)
so that it runs in seconds; everything else is what ``make demo`` runs. The metrics must match
tests/data/golden_pipeline.json within the tolerances stored there (regenerate it with
``python tests/data/make_golden.py`` when a change is meant to move them).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tracker import store
from tracker.cli import main
from tracker.pipeline import synthetic
from tracker.pipeline.synthetic import accuracy_rows, format_accuracy, small_experiment, tiny_spec

GOLDEN = Path(__file__).parents[1] / "data" / "golden_pipeline.json"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    mp = pytest.MonkeyPatch()
    mp.setattr(synthetic, "demo_spec", lambda *, full=False, seed=0: tiny_spec())
    try:
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = main(["demo", "--out", str(out), "-q"])
    finally:
        mp.undo()
    return out, code, buf.getvalue()


def test_demo_prints_the_accuracy_table_and_where_the_report_is(demo):
    out, code, text = demo
    assert code == 0
    lines = text.strip().splitlines()
    assert lines[0].split() == ["metric", "measured", "target", "met"]
    assert any(line.startswith("median 3D endpoint error (mm)") for line in lines)
    assert lines[-2] == f"report: {out / 'report' / 'report.html'}"
    assert lines[-1].startswith(f"experiment: {out / 'exp.h5'}")
    page = (out / "report" / "report.html").read_text(encoding="utf-8")
    metrics = json.loads((out / "evaluation.json").read_text())
    assert json.loads((out / "report" / "evaluation.json").read_text()) == metrics
    assert "recall" in page
    # the printed table is the table of the metrics written
    assert "\n".join(lines[:-2]) == format_accuracy(metrics)
    assert {"rods", "fit", "collisions", "detections/cam1"} <= set(store.list_tables(out / "exp.h5"))


def test_end_to_end_metrics_match_the_golden_file(demo):
    out, _, _ = demo
    metrics = json.loads((out / "evaluation.json").read_text())
    golden = json.loads(GOLDEN.read_text())["metrics"]
    assert len(golden) >= 15
    off = []
    for key, g in golden.items():
        d = metrics
        for part in key.split("."):
            d = d.get(part) if isinstance(d, dict) else None
        want = g["value"]
        if want is None or d is None:
            if want is not d:
                off.append(f"{key}: {d} (golden {want})")
            continue
        if not math.isclose(d, want, abs_tol=g["abs"], rel_tol=g["rel"]):
            off.append(f"{key}: {d:.6g} (golden {want:.6g} ± {g['abs']:g} / {100 * g['rel']:g} %)")
    assert not off, "end-to-end metrics moved (python tests/data/make_golden.py if intended):\n" + "\n".join(off)


def test_demo_again_keeps_the_drop_and_the_processed_file(demo, monkeypatch, capsys):
    out, _, text = demo
    before = {p: p.stat().st_mtime_ns for p in (out / "sim.h5", out / "exp.h5", out / "synth" / "cam1")}
    monkeypatch.setattr(synthetic, "demo_spec", lambda *, full=False, seed=0: tiny_spec())
    assert main(["demo", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "simulate:" not in cap.err and "render:" not in cap.err
    assert "track: up to date" in cap.err and "analyze: up to date" in cap.err
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert cap.out == text


def test_accuracy_rows_convert_and_judge_the_metrics():
    metrics = {
        "detection": {"cam1": {"recall": 0.995}, "cam2": {"recall": 0.9912}},
        "reconstruction": {"err_median_mm": 0.0812},
        "tracking": {"id_switches": 2, "idf1": 0.97},
        "velocity": {"velocity_rmse": 0.0451, "omega_rmse": 0.2, "velocity_rmse_away": 0.0251},
        "collisions": {"particle_f1": 0.91, "wall_f1": 0.85},
        "physics": {"haff_tau": {"thin": {"total": {"rel_error": -0.021}}, "thick": {"total": {"rel_error": 0.04}}}},
    }
    rows = {name: (value, target) for name, value, target in accuracy_rows(metrics)}
    assert rows["detection recall (worse camera)"] == (0.9912, ">= 0.99")
    assert rows["velocity RMSE (% of mean speed)"] == (pytest.approx(4.51), "")
    assert rows["velocity RMSE off collisions (%)"] == (pytest.approx(2.51), "<= 3")
    assert rows["Haff time, thin (% error)"][0] == pytest.approx(-2.1)
    table = {line[:36].strip(): line.split()[-1] for line in format_accuracy(metrics).splitlines()[2:]}
    assert table["detection recall (worse camera)"] == "yes"
    assert table["median 3D endpoint error (mm)"] == "yes"
    assert table["identity switches"] == "no"
    assert table["velocity RMSE off collisions (%)"] == "yes"
    assert table["collision F1, particle"] == "yes" and table["collision F1, wall"] == "no"
    assert table["Haff time, thin (% error)"] == "yes" and table["Haff time, thick (% error)"] == "no"
    # a missing section: no value, and a target not met
    empty = format_accuracy({"detection": {}})
    assert "–" in empty.splitlines()[2] and empty.splitlines()[2].endswith("no")


def test_small_experiment_scales_the_mixture():
    exp = small_experiment(24, box=(0.05, 0.04, 0.04), heating=0.3)
    assert exp.n_rods == 24
    assert exp.cooling_start_frame == 30 and exp.excitation.duration == 0.3
    assert exp.box.size == (0.05, 0.04, 0.04)
    with pytest.raises(ValueError, match="rods: must be an integer >= 2"):
        small_experiment(1)
