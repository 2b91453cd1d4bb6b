"""``eval.goals``: the evaluation's sampling key and batches, the goal metrics, the open-loop
fields; and the open-loop evaluation mode (``evaluation.closed_loop = False``) in the plan: no
controller and no ceiling stage, an evaluation key that reads no servo setting.

That the module reproduces the evaluation stage's own numbers on a real run (closed loop
included) is checked in ``tests/test_pipeline_tiny.py``.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffdef_jax import atomic, config
from diffdef_jax import experiment as pipeline
from diffdef_jax.eval import goals
from diffdef_jax.eval.metrics import chamfer, mode_commitment
from diffdef_jax.models.diffdef import DiffDef
from diffdef_jax.sampling import sample_goals

TINY_DIFFDEF = dict(zdim=4, goal_widths=(8,), head_widths=(), enc_widths=(8,), cond_dim=8,
                    net_widths=(8,), num_steps=4)


def _test_set(rng, c=3, k=2, n=16, m=16):
    gt = rng.normal(size=(c, k, n, 3)).astype(np.float32)
    gt[:, 1] += np.float32(0.5)  # two modes with distinct centroids
    return {"context_id": np.arange(10, 10 + c, dtype=np.int32),
            "current": rng.normal(size=(c, n, 3)).astype(np.float32),
            "context": rng.normal(size=(c, m, 3)).astype(np.float32),
            "goals": gt, "mode_values": np.tile(np.array([-1.0, 1.0], np.float32), (c, 1))}


def test_the_sampling_key_is_the_evaluations():
    """Committed results were drawn from this key: the salt must not change."""
    assert goals.SALT == 0xE7A1
    want = jax.random.fold_in(jax.random.key(7), 0xE7A1)
    np.testing.assert_array_equal(jax.random.key_data(goals.sampling_key(7)),
                                  jax.random.key_data(want))


def test_draw_goals_batches_from_the_folded_key():
    """Batch i (its first context's index) is drawn from fold_in(key, i), as the evaluation
    has always drawn: 3 contexts in batches of 2 are the draws of [0:2] and [2:3]."""
    rng = np.random.default_rng(0)
    test = _test_set(rng)
    model = DiffDef(**TINY_DIFFDEF)
    key = goals.sampling_key(3)
    logs: list = []
    got = goals.draw_goals("diffdef", model, test["current"], test["context"], key,
                           num_samples=2, batch_size=2, sampler="ddim", steps=2,
                           log=logs.append)
    assert got.shape == (3, 2, 16, 3) and got.dtype == np.float32
    want = np.concatenate([
        np.asarray(sample_goals(model, jax.random.fold_in(key, i), test["current"][sl],
                                test["context"][sl], num_samples=2, sampler="ddim", steps=2,
                                z_scale=1.0))
        for i, sl in ((0, slice(0, 2)), (2, slice(2, 3)))])
    np.testing.assert_array_equal(got, want)
    assert logs == ["[evaluate] goals for 2/3 contexts", "[evaluate] goals for 3/3 contexts"]
    with pytest.raises(ValueError, match="batch_size"):
        goals.draw_goals("diffdef", model, test["current"], test["context"], key,
                         num_samples=1, batch_size=0)


def test_goal_metrics_against_the_demonstrated_modes():
    rng = np.random.default_rng(1)
    test = _test_set(rng)
    gt = test["goals"]
    # context c: draw 0 is mode (c % 2) itself, draw 1 mode 1 plus noise
    samples = np.stack([np.stack([gt[c, c % 2], gt[c, 1] + 0.01]) for c in range(3)])
    gm = goals.goal_metrics(samples, gt, test["mode_values"])
    np.testing.assert_allclose(gm["goal_chamfer"], 0.0, atol=1e-6)  # draw 0 is a mode (rounding)
    np.testing.assert_array_equal(gm["goal_mode"], [0, 1, 0])
    np.testing.assert_array_equal(gm["nearest"], [[0, 1], [1, 1], [0, 1]])
    np.testing.assert_allclose(gm["mode_shares"], [[0.5, 0.5], [0.0, 1.0], [0.5, 0.5]])
    np.testing.assert_array_equal(gm["sample_mode_values"], [[-1, 1], [1, 1], [-1, 1]])
    d = np.array([[[float(chamfer(s, g)) for g in gt[c]] for s in samples[c]]
                  for c in range(3)])
    np.testing.assert_allclose(gm["sample_chamfer"], d.min(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gm["sample_commitment"], mode_commitment(samples, gt), rtol=1e-6)


def test_score_goals_open_loop_writes_goal_fields_only():
    rng = np.random.default_rng(2)
    test = _test_set(rng)
    samples = test["goals"][:, [0, 1, 0]] + np.float32(0.001)  # (C, 3, N, 3)
    res, nearest, traj = goals.score_goals("retraction", test, samples, generative=True)
    assert traj is None and nearest.shape == (3, 3)
    assert set(res) == {"context_id", "goal_chamfer", "goal_mode", "sample_commitment",
                        "mode_shares", "sample_mode_values", "sample_chamfer", "predicted_goal",
                        "unstable"}
    assert not res["unstable"].any()
    np.testing.assert_array_equal(res["predicted_goal"], samples[:, 0])
    one, _, _ = goals.score_goals("retraction", test, samples[:, :1], generative=False)
    assert "mode_shares" not in one and "sample_chamfer" not in one  # one goal per context
    # the goal filter's record joins the fields; without the filter the draws stay as they are
    same, none = goals.servoed_first("retraction", samples, test["context"])
    assert same is samples and none is None
    rec = {"scores": np.ones((3, 3), np.float32), "pick": np.zeros(3, np.int32),
           "passed": np.ones(3, bool), "draws": np.ones(3, np.int32)}
    res, _, _ = goals.score_goals("retraction", test, samples, generative=True, filtered=rec)
    assert {"goal_check", "goal_pick", "goal_passed", "goal_draws"} <= set(res)
    with pytest.raises(ValueError, match="sampling key"):
        goals.score_goals("retraction", test, samples, generative=True, controller=object())


def _keys(plan):
    return {s: sp.key for s, sp in plan.stages.items()}


def test_open_loop_plan_skips_the_controller_and_the_ceiling(tmp_path):
    exp = "retraction_tiny"
    base = pipeline.make_plan(config.compose(exp, "tiny"), tmp_path)
    assert base.skipped == () and base.upstream == pipeline.UPSTREAM
    same = pipeline.make_plan(config.compose(exp, "tiny", ["evaluation.closed_loop = True"]),
                              tmp_path)
    assert _keys(same) == _keys(base)  # the default: every key as it was
    ol = ["evaluation.closed_loop = False"]
    op = pipeline.make_plan(config.compose(exp, "tiny", ol), tmp_path)
    assert op.skipped == ("controller", "ceiling")
    changed = {s for s in pipeline.STAGES if op.stages[s].key != base.stages[s].key}
    assert changed == {"evaluate", "report"}
    assert "closed_loop = False" in op.stages["evaluate"].config_text
    assert "ServoConfig" not in op.stages["evaluate"].config_text
    # open loop: neither the controller nor a servo setting re-keys the evaluation ...
    for b in ("controller.steps = 7", "evaluation.max_plans = 3", "evaluation.backend = 'mjx'",
              "diffdef_jax.eval.servo.ServoConfig.stop_translation = 0.01"):
        p = pipeline.make_plan(config.compose(exp, "tiny", ol + [b]), tmp_path)
        assert p.stages["evaluate"].key == op.stages["evaluate"].key, b
        assert p.stages["report"].key == op.stages["report"].key, b
        c = pipeline.make_plan(config.compose(exp, "tiny", [b]), tmp_path)  # ... closed loop does
        assert c.stages["evaluate"].key != base.stages["evaluate"].key, b
    # ... while a goal-sampling setting does
    p = pipeline.make_plan(config.compose(exp, "tiny", ol + ["evaluation.num_samples = 2"]),
                           tmp_path)
    assert p.stages["evaluate"].key != op.stages["evaluate"].key
    st = pipeline.stage_status(exp, "tiny", ol, tmp_path)
    assert st["controller"]["state"] == st["ceiling"]["state"] == "skipped"
    assert st["evaluate"]["state"] == "missing"


def _stub_stages(counter: dict):
    """Stage bodies without the simulator: the evaluation writes goal fields only, as an
    open-loop one does."""

    def bump(name):
        counter[name] = counter.get(name, 0) + 1

    def evaluate(plan, out, log):
        bump("evaluate")
        c = plan.settings["evaluation"].num_contexts
        np.savez(out / "results.npz", unstable=np.zeros(c, bool),
                 goal_chamfer=np.linspace(1e-4, 3e-4, c),
                 sample_commitment=np.full((c, 2), 0.9, np.float32))
        atomic.write_json(out / "meta.json", {"task": "retraction", "model": "diffdef",
                                              "closed_loop": False})
        return {}

    def stage(name):
        def fn(plan, out, log):
            bump(name)
            return {}
        return fn

    return {"demos": stage("demos"), "test_set": stage("test_set"),
            "controller": stage("controller"), "goal_model": stage("goal_model"),
            "evaluate": evaluate, "ceiling": stage("ceiling")}


def test_open_loop_experiment_runs_no_controller_and_reports_goal_quality(tmp_path):
    counter: dict = {}
    logs: list = []
    runs = tmp_path / "runs"
    res = pipeline.run_experiment("retraction_tiny", "tiny", ["evaluation.closed_loop = False"],
                                  runs, impls=_stub_stages(counter), log=logs.append)
    assert counter == {"demos": 1, "test_set": 1, "goal_model": 1, "evaluate": 1}
    assert set(res) == {"demos", "test_set", "goal_model", "evaluate", "report"}
    assert any("controller skipped (evaluation.closed_loop = False" in m for m in logs)
    assert not (runs / "controllers").exists() and not (runs / "ceilings").exists()
    doc = json.loads((runs / "retraction_tiny-tiny" / "report" / "summary.json").read_text())
    m = doc["metrics"]
    assert m["closed_loop"] is False and "ceiling" not in doc
    assert doc["meta"]["ceiling_dir"] is None and doc["meta"]["ceiling_key"] is None
    assert m["goal_chamfer_median"] == pytest.approx(2e-4)
    assert not {"collision_avoidance_pct", "success_pct", "median_task_pct",
                "final_chamfer_median", "final_goal_chamfer_median", "mean_plans"} & set(m)
    # forcing the skipped controller re-runs nothing downstream: the evaluation does not read it
    again = pipeline.run_experiment("retraction_tiny", "tiny", ["evaluation.closed_loop = False"],
                                    runs, impls=_stub_stages(counter), force=["controller"],
                                    log=logs.append)
    assert all(r.reused for r in again.values()) and counter["evaluate"] == 1
