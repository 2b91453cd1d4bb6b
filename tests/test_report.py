"""The report: hand-computed metrics, every file written, the sweep table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffdef_jax import atomic
from diffdef_jax.eval import report


def _retraction_results():
    # trial 0 unstable (excluded), trial 1 touched the tool, trials 2-4 collision-free.
    return {
        "unstable": np.array([True, False, False, False, False]),
        "tool_contact": np.array([False, True, False, False, False]),
        "task_fraction": np.array([np.nan, 1.0, 0.995, 0.90, 1.0]),
        "goal_chamfer": np.array([np.nan, 0.4, 0.1, 0.2, 0.3]),
        "final_chamfer": np.array([np.nan, 1.0, 2.0, 3.0, 4.0]),
        "num_plans": np.array([6, 6, 2, 6, 3]),
        "mode_shares": np.array([[0.5, 0.5], [1.0, 0.0], [0.25, 0.75], [0.5, 0.5], [0.0, 1.0]]),
    }


def test_summarize_retraction_hand_computed():
    s = report.summarize(_retraction_results(), "retraction", "diffdef")
    assert s["num_trials"] == 5 and s["num_unstable"] == 1
    assert s["collision_avoidance_pct"] == pytest.approx(75.0)  # 3 of 4 stable trials
    assert s["num_scored"] == 3
    assert s["success_pct"] == pytest.approx(200 / 3)  # 0.995 and 1.0 pass, 0.90 fails
    assert s["median_task_pct"] == pytest.approx(99.5)
    assert s["goal_chamfer_mean"] == pytest.approx(0.25)  # over the 4 stable trials
    assert s["final_chamfer_median"] == pytest.approx(2.5)
    assert s["mean_plans"] == pytest.approx(17 / 4)
    assert s["mode_shares_mean"] == pytest.approx([1.75 / 4, 2.25 / 4])
    assert s["min_mode_share_mean"] == pytest.approx(0.75 / 4)
    assert s["all_modes_covered_pct"] == pytest.approx(50.0)


def test_summarize_packaging_and_yaw_histogram():
    res = {
        "unstable": np.zeros(4, bool),
        "task_fraction": np.array([1.0, 0.98, 0.995, 0.5]),
        "goal_chamfer": np.ones(4),
        "final_chamfer": np.ones(4) * 2,
        "sample_mode_values": np.array([[0.1, -3.0], [3.0, 0.2], [1.0, 1.1], [-1.0, 2.0]]),
    }
    s = report.summarize(res, "packaging", "diffdef")
    assert "collision_avoidance_pct" not in s
    assert s["success_pct"] == pytest.approx(50.0)
    assert s["median_task_pct"] == pytest.approx(98.75)
    assert sum(s["mode_value_histogram"]["counts"]) == 8
    with pytest.raises(ValueError, match="unknown task"):
        report.summarize(res, "folding", "diffdef")


def _write_eval(d, with_frames=True):
    res = _retraction_results()
    np.savez(d / "results.npz", **res)
    atomic.write_json(d / "meta.json", {"task": "retraction", "model": "diffdef"})
    rng = np.random.default_rng(0)
    np.savez(d / "goal_examples.npz", current=rng.normal(size=(2, 32, 3)),
             context=rng.normal(size=(2, 16, 3)), predicted=rng.normal(size=(2, 3, 32, 3)),
             predicted_mode=np.array([[0, 1, 1], [0, 0, 1]]),
             gt_goals=rng.normal(size=(2, 2, 32, 3)))
    if with_frames:
        np.save(d / "servo_particles.npy", rng.normal(size=(3, 20, 3)))


def test_write_report_writes_every_file(tmp_path):
    ev = tmp_path / "eval"
    ev.mkdir()
    _write_eval(ev)
    out = tmp_path / "report"
    r = report.write_report(ev, out, meta={"experiment": "x", "num_demos": 10}, log=lambda m: None)
    assert set(r["files"]) == {"summary.json", "summary.md", "violins.png", "goals.png",
                               "modes.png", "servo.mp4"}
    for f in r["files"]:
        assert (out / f).stat().st_size > 500, f
    assert (out / "violins.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "summary.json").read_text())
    assert doc["metrics"]["collision_avoidance_pct"] == pytest.approx(75.0)
    assert "collision_avoidance_pct" in doc["definitions"]
    md = (out / "summary.md").read_text()
    assert "| collision_avoidance_pct | 75 |" in md and "Chamfer distance =" in md
    import imageio.v2 as imageio

    frames = imageio.mimread(out / "servo.mp4")
    assert len(frames) == 3


def test_load_results_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        report.load_results(tmp_path)
    np.savez(tmp_path / "results.npz", unstable=np.zeros(3, bool))
    with pytest.raises(ValueError, match="missing fields"):
        report.load_results(tmp_path)
    (tmp_path / "results.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read"):
        report.load_results(tmp_path)


def test_sweep_table_and_plot(tmp_path):
    rows = {}
    for n, model, cav in ((10, "diffdef", 70.0), (100, "diffdef", 80.0),
                          (1000, "defgoalnet", 39.0)):
        rows[f"e{n}{model}"] = {"meta": {"num_demos": n},
                                "metrics": {"model": model, "collision_avoidance_pct": cav,
                                            "median_task_pct": 99.0, "success_pct": 90.0,
                                            "goal_chamfer_median": 0.01}}
    r = report.write_sweep("retraction", rows, tmp_path)
    assert [row["num_demos"] for row in r["rows"]] == [10, 100, 1000]
    md = (tmp_path / "sweep.md").read_text()
    assert "| e1000defgoalnet | defgoalnet | 1000 | 39 |" in md
    assert (tmp_path / "sweep.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no experiment"):
        report.write_sweep("retraction", {}, tmp_path)
