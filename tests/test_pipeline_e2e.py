"""The real goal-model, evaluation and report stages on a small synthetic two-mode task.

The demos stage is replaced by one that writes the synthetic two-mode problem
(``diffdef_jax.synthetic``) in the on-disk demo schemas, so this test covers real training
(DiffDef and DefGoalNet), sampling, metrics and the report without the simulator. The full
simulator-backed tiny experiment (DiffDef) is in test_pipeline_tiny.py (default suite); these
are marked slow (~1-2 min each on the shared CPU, mostly compiles).
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from diffdef_jax import experiment, synthetic
from diffdef_jax.data import store

N, M, P = 32, 16, 32


def _synthetic_demos(plan, out, log):
    n_train = plan.settings["demos"].num_train
    seed = plan.settings["demos"].seed
    tr = synthetic.two_mode_dataset(jax.random.key(seed), n_train, N, M)
    meta = {"kind": "demos", "task": "retraction", "seed": seed, "config": {},
            "meta": {"context_param_names": ["x"]}}
    f32 = np.float32
    store.write_dataset(out / "train", {
        "current": tr["current"].astype(f32), "context": tr["context"].astype(f32),
        "goal": tr["goal"].astype(f32), "start_particles": tr["current"][:, :P].astype(f32),
        "goal_particles": tr["goal"][:, :P].astype(f32),
        "context_params": np.zeros((n_train, 1), f32),
        "mode": tr["mode"].astype(np.int32), "mode_value": tr["mode"].astype(f32),
        "context_id": np.arange(n_train, dtype=np.int32)}, meta)
    return {"num_train": n_train}


def _synthetic_test_set(plan, out, log):
    n_test = plan.settings["demos"].num_test
    seed = plan.settings["demos"].seed
    te = synthetic.two_mode_dataset(jax.random.key(seed + 1), n_test, N, M)
    meta = {"kind": "demos_test", "task": "retraction", "seed": seed, "config": {},
            "meta": {"context_param_names": ["x"]}}
    f32 = np.float32
    store.write_dataset(out / "test", {
        "current": te["current"].astype(f32), "context": te["context"].astype(f32),
        "goals": te["goal_modes"].astype(f32), "start_particles": te["current"][:, :P].astype(f32),
        "goal_particles": te["goal_modes"][:, :, :P].astype(f32),
        "context_params": np.zeros((n_test, 1), f32),
        "modes": np.tile(np.arange(2, dtype=np.int32), (n_test, 1)),
        "mode_values": np.tile(np.array([-1.0, 1.0], f32), (n_test, 1)),
        "context_id": np.arange(n_test, dtype=np.int32)}, meta)
    return {"num_test": n_test}


def _no_controller(plan, out, log):
    return {"available": False}


@pytest.mark.slow
@pytest.mark.parametrize("model", ["diffdef", "defgoalnet"])
def test_goal_model_evaluate_report_on_synthetic_demos(tmp_path, model):
    exp = tmp_path / f"synth_{model}.gin"
    exp.write_text(f"# Run: diffdef experiment --exp synth\nexperiment.model = '{model}'\n"
                   "demos.num_train = 16\n")
    impls = {"demos": _synthetic_demos, "test_set": _synthetic_test_set,
             "controller": _no_controller}
    logs: list = []
    res = experiment.run_experiment(str(exp), "tiny", ["goal_training.steps = 6"],
                                  tmp_path / "runs", impls=impls, log=logs.append)
    rep = res["report"].directory
    doc = json.loads((rep / "summary.json").read_text())
    m = doc["metrics"]
    assert m["closed_loop"] is False and m["num_trials"] == 3 and m["num_unstable"] == 0
    assert math.isfinite(m["goal_chamfer_mean"]) and m["goal_chamfer_mean"] > 0
    for f in ("summary.json", "summary.md", "violins.png", "goals.png"):
        assert (rep / f).stat().st_size > 200, f
    if model == "diffdef":
        assert sum(m["mode_shares_mean"]) == pytest.approx(1.0)
        assert 0.0 <= m["min_mode_share_mean"] <= 0.5
        assert 0.0 <= m["all_modes_covered_pct"] <= 100.0
        assert (rep / "modes.png").is_file()
    ckpt = res["goal_model"].directory / "ckpt"
    assert (ckpt / "model_config.json").is_file()
    # re-running recomputes nothing
    res2 = experiment.run_experiment(str(exp), "tiny", ["goal_training.steps = 6"],
                                   tmp_path / "runs", impls=impls, log=logs.append)
    assert all(r.reused for r in res2.values())
