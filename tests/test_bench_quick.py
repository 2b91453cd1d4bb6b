"""bench/: every script answers --help, run_all knows every script's arguments, and (slow) the
whole `make bench PRESET=quick` run passes and writes each benchmark's results."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
MAX_SCRIPTS = 10


def _run_all():
    spec = importlib.util.spec_from_file_location("bench_run_all", BENCH / "run_all.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), *filter(None, [
        env.get("PYTHONPATH")])])
    return env


SCRIPTS = sorted(p.stem for p in BENCH.glob("*.py"))


def test_bench_holds_at_most_ten_scripts():
    assert 0 < len(SCRIPTS) <= MAX_SCRIPTS, SCRIPTS


def test_run_all_has_every_script_and_lists_it():
    ra = _run_all()
    assert set(ra.BENCHMARKS) == set(SCRIPTS) - {"run_all"}
    r = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--quick", "--list"],
                       capture_output=True, text=True, env=_env(), timeout=60)
    assert r.returncode == 0, r.stderr
    listed = {line.split(":", 1)[0] for line in r.stdout.splitlines() if line.strip()}
    assert listed == set(ra.BENCHMARKS)
    for line in r.stdout.splitlines():
        if "skipped" not in line:
            assert line.rstrip().endswith("--quick"), line


def test_run_all_refuses_an_unknown_name():
    r = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--list", "--only", "nope"],
                       capture_output=True, text=True, env=_env(), timeout=60)
    assert r.returncode != 0 and "unknown benchmark nope" in r.stderr


@pytest.mark.parametrize("name", SCRIPTS)
def test_script_answers_help(name, capsys):
    """In this process (the libraries are imported once): ``main(['--help'])`` exits 0 with a
    usage that offers ``--quick``."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    if name == "anchor_luo_hu" and importlib.util.find_spec("torch") is None:
        # without PyTorch the anchor exits at import with one line naming what it needs
        with pytest.raises(SystemExit, match=r"^anchor_luo_hu: needs PyTorch .*pip install torch"):
            spec.loader.exec_module(mod)
        return
    sys.path.insert(0, str(BENCH))  # train_step_profile imports sampling_training
    try:
        spec.loader.exec_module(mod)
        with pytest.raises(SystemExit) as exit_:
            mod.main(["--help"])
    finally:
        sys.path.remove(str(BENCH))
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "usage:" in out and "--quick" in out


@pytest.mark.slow
def test_make_bench_quick_passes(tmp_path):
    """`bench/run_all.py --quick` (what `make bench PRESET=quick` runs): every benchmark exits
    0 and writes results with measured numbers (a few minutes on a 2-core CPU)."""
    r = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--quick", "--out",
                        str(tmp_path)], capture_output=True, text=True, env=_env(),
                       timeout=1800)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    sim = json.loads((tmp_path / "sim_throughput.json").read_text())
    assert sim["rows"] and all(x["env_steps_per_s"] > 0 and not x["nan"] for x in sim["rows"])
    demos = json.loads((tmp_path / "demo_generation.json").read_text())
    assert [x["num_demos"] for x in demos["rows"]] == [4, 4]
    st = json.loads((tmp_path / "sampling_training.json").read_text())
    assert st["quick"] and all(x["seconds"] > 0 for x in st["rows"])
    tsp = json.loads((tmp_path / "train_step_profile.json").read_text())
    assert {"step/current", "DeformerNet step/current"} <= {x["variant"] for x in tsp["rows"]}
    cb = json.loads((tmp_path / "controller_budget_retraction_quick.json").read_text())
    assert cb["preset"] == "tiny" and [x["goal"] for x in cb["rows"]] == ["demonstrated"]
    assert cb["rows"][0]["contexts"] == 2 and cb["rows"][0]["first_plan_reach_median"] >= 0
    gate = json.loads((tmp_path / "mode_average_gate_quick.json").read_text())
    assert [t["task"] for t in gate["tasks"]] == ["retraction", "packaging"]
    for t in gate["tasks"]:  # the demonstrated moves executed as one plan each
        moves = t["one_move"]["rows"]
        assert len(moves) == len([k for k in t["rows"] if k.startswith("strategy_")])
        assert all(r["demonstrations"] <= t["contexts"] for r in moves.values())
    for f in ("sim_throughput", "demo_generation", "sampling_training", "train_step_profile",
              "controller_budget_retraction_quick", "mode_average_gate_quick"):
        assert (tmp_path / f"{f}.md").read_text().startswith("# ")


def test_controller_budget_first_plan_moves():
    """The study's first-plan columns: the grasped particle's move in plan 0 against its move in
    the demonstration of the goal servoed to (a mode's, or the modes' mean for the average),
    the reach share and the height difference, and that difference over the contact trials."""
    spec = importlib.util.spec_from_file_location("bench_cb", BENCH / "controller_budget.py")
    cb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cb)

    class Scene:
        grasp_particles = [2]

    start = np.zeros((3, 4, 3), np.float32)
    goal_p = np.zeros((3, 2, 4, 3), np.float32)
    goal_p[:, 0, 2] = [0.0, -0.04, 0.0]  # mode 0: the grasp 4 cm back
    goal_p[:, 1, 2] = [0.04, 0.0, 0.0]   # mode 1: 4 cm to the side
    parts = np.zeros((3, 6, 4, 3), np.float32)
    parts[:, 1:, 2] = [0.0, -0.02, 0.003]  # plan 0 moved it 2 cm back, 3 mm up
    r = {"particles": parts, "final_particles": parts[:, -1]}
    test = {"start_particles": start, "goal_particles": goal_p}
    out = cb.first_plan_moves(Scene, test, np.array([0, 0, -1]), r)
    np.testing.assert_allclose(out["first_plan_grasp_move"][:, 0], [[0, -0.02, 0.003]] * 3,
                               atol=1e-7)
    np.testing.assert_allclose(out["demonstrated_grasp_move"][:, 0],
                               [[0, -0.04, 0], [0, -0.04, 0], [0.02, -0.02, 0]], atol=1e-7)
    s = cb.first_plan_summary(out, np.array([[True], [False], [False]]).ravel())
    np.testing.assert_allclose(s["first_plan_reach_median"], np.hypot(0.02, 0.003) / 0.04,
                               rtol=1e-5)
    assert np.isclose(s["first_plan_dz_mm_median"], 3.0) and np.isclose(
        s["first_plan_dz_mm_contact_median"], 3.0) and np.isclose(
        s["first_plan_contact_pct"], 100 / 3)
