"""Stage caching: finished stages are reused, unfinished ones re-run, keys follow the config."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from diffdef_jax import atomic, config
from diffdef_jax import experiment as pipeline


def _sum_stage(calls: list, data: np.ndarray, fail_after_partial: bool = False):
    """A small real stage: writes a partial file, then the result of a computation."""

    def fn(out):
        calls.append(out)
        partial = out / "partial.npy"
        resumed = partial.exists()
        atomic.write_npy(partial, data[: len(data) // 2])
        if fail_after_partial:
            raise RuntimeError("killed mid-stage")
        total = float(np.load(partial).sum() + data[len(data) // 2:].sum())
        atomic.write_npy(out / "total.npy", np.array(total))
        return {"total": total, "resumed": resumed}

    return fn


def test_finished_stage_is_reused(tmp_path):
    calls: list = []
    data = np.arange(10.0)
    r1 = pipeline.run_stage("s", tmp_path / "s", "k1", _sum_stage(calls, data), log=lambda m: None)
    r2 = pipeline.run_stage("s", tmp_path / "s", "k1", _sum_stage(calls, data), log=lambda m: None)
    assert len(calls) == 1
    assert not r1.reused and r2.reused
    assert r2.summary["total"] == 45.0
    assert json.loads((tmp_path / "s" / pipeline.MARKER).read_text())["key"] == "k1"


def test_interrupted_stage_reruns_in_place(tmp_path):
    calls: list = []
    data = np.arange(6.0)
    with pytest.raises(RuntimeError):
        pipeline.run_stage("s", tmp_path / "s", "k", _sum_stage(calls, data, True),
                           log=lambda m: None)
    assert not pipeline.is_complete(tmp_path / "s", "k")
    logs: list = []
    r = pipeline.run_stage("s", tmp_path / "s", "k", _sum_stage(calls, data), log=logs.append)
    assert len(calls) == 2 and not r.reused
    assert r.summary == {"total": 15.0, "resumed": True}  # found its partial output
    assert any("resuming" in m for m in logs)


def test_changed_key_clears_the_directory(tmp_path):
    calls: list = []
    d = tmp_path / "s"
    pipeline.run_stage("s", d, "k1", _sum_stage(calls, np.ones(4)), log=lambda m: None)
    (d / "stale.txt").write_text("from k1")
    r = pipeline.run_stage("s", d, "k2", _sum_stage(calls, np.ones(4)), log=lambda m: None)
    assert len(calls) == 2 and not r.reused and r.summary["resumed"] is False
    assert not (d / "stale.txt").exists()
    assert pipeline.is_complete(d, "k2") and not pipeline.is_complete(d, "k1")


def test_force_recomputes(tmp_path):
    calls: list = []
    pipeline.run_stage("s", tmp_path / "s", "k", _sum_stage(calls, np.ones(4)), log=lambda m: None)
    pipeline.run_stage("s", tmp_path / "s", "k", _sum_stage(calls, np.ones(4)), force=True,
                       log=lambda m: None)
    assert len(calls) == 2


def test_refuses_to_clear_a_foreign_directory(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "precious.txt").write_text("keep")
    with pytest.raises(ValueError, match="not a pipeline stage directory"):
        pipeline.run_stage("s", d, "k", lambda out: {}, log=lambda m: None)
    assert (d / "precious.txt").read_text() == "keep"


def test_sigkill_mid_stage_then_resume(tmp_path):
    """A process killed (SIGKILL) inside a stage leaves no marker; the re-run completes."""
    d = tmp_path / "s"
    code = textwrap.dedent(f"""
        import os, signal, numpy as np
        from diffdef_jax import atomic
        from diffdef_jax import experiment as pipeline
        def fn(out):
            atomic.write_npy(out / "partial.npy", np.arange(3.0))
            os.kill(os.getpid(), signal.SIGKILL)
        pipeline.run_stage("s", {str(d)!r}, "k", fn, log=lambda m: None)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert p.returncode == -9
    assert (d / "partial.npy").exists() and not (d / pipeline.MARKER).exists()
    calls: list = []
    r = pipeline.run_stage("s", d, "k", _sum_stage(calls, np.arange(6.0)), log=lambda m: None)
    assert r.summary["resumed"] is True and pipeline.is_complete(d, "k")


def test_stage_key_depends_on_config_and_upstream():
    a = pipeline.stage_key("x", "a = 1\n", {"u": "k"})
    assert a == pipeline.stage_key("x", "a = 1\n", {"u": "k"})
    assert a != pipeline.stage_key("x", "a = 2\n", {"u": "k"})
    assert a != pipeline.stage_key("x", "a = 1\n", {"u": "k2"})
    assert a != pipeline.stage_key("y", "a = 1\n", {"u": "k"})


# ---------------------------------------------------------------- whole plan, small real stages

def _small_impls(counter: dict):
    """Stage functions doing small real work with the planned directories (no simulator)."""

    def demos(plan, out, log):
        counter["demos"] = counter.get("demos", 0) + 1
        n = plan.settings["demos"].num_train
        rng = np.random.default_rng(plan.settings["experiment"].seed)
        atomic.write_npy(out / "goals.npy", rng.normal(size=(n, 16, 3)).astype(np.float32))
        return {"num": n}

    def test_set(plan, out, log):
        counter["test_set"] = counter.get("test_set", 0) + 1
        return {"num": plan.settings["demos"].num_test}

    def controller(plan, out, log):
        counter["controller"] = counter.get("controller", 0) + 1
        return {"steps": plan.settings["controller"].steps}

    def goal_model(plan, out, log):
        counter["goal_model"] = counter.get("goal_model", 0) + 1
        goals = np.load(plan.stages["demos"].directory / "goals.npy")
        atomic.write_npy(out / "mean_goal.npy", goals.mean(0))
        return {"steps": plan.settings["goal_training"].steps}

    def evaluate(plan, out, log):
        counter["evaluate"] = counter.get("evaluate", 0) + 1
        c = plan.settings["evaluation"].num_contexts
        mean_goal = np.load(plan.stages["goal_model"].directory / "mean_goal.npy")
        frac = np.linspace(0.9, 1.0, c)
        np.savez(out / "results.npz", unstable=np.zeros(c, bool), tool_contact=np.arange(c) == 0,
                 task_fraction=frac, goal_chamfer=np.full(c, float(np.abs(mean_goal).mean())),
                 final_chamfer=np.full(c, 0.01), num_plans=np.full(c, 2))
        atomic.write_json(out / "meta.json", {"task": "retraction", "model": "diffdef"})
        return {"contexts": c}

    def ceiling(plan, out, log):
        counter["ceiling"] = counter.get("ceiling", 0) + 1
        c = plan.settings["evaluation"].num_contexts
        for i, row in enumerate(("demonstrated", "demonstrated_average")):
            (out / row).mkdir()
            np.savez(out / row / "results.npz", unstable=np.zeros(c, bool),
                     tool_contact=np.arange(c) < i, task_fraction=np.linspace(0.95 - i / 2, 1, c),
                     goal_chamfer=np.full(c, 0.002 * i), final_chamfer=np.full(c, 0.004),
                     final_goal_chamfer=np.linspace(0.001, 0.003, c), num_plans=np.full(c, 3))
            atomic.write_json(out / row / "meta.json", {"task": "retraction", "model": row})
        return {"contexts": c}

    return {"demos": demos, "test_set": test_set, "controller": controller,
            "goal_model": goal_model, "evaluate": evaluate, "ceiling": ceiling}


def test_experiment_reuses_and_invalidates_by_stage(tmp_path):
    exp = tmp_path / "toy.gin"
    exp.write_text("# Run: diffdef experiment --exp toy\nexperiment.task = 'retraction'\n"
                   "demos.num_train = 4\n")
    runs = tmp_path / "runs"
    counter: dict = {}
    quiet = lambda m: None  # noqa: E731
    r1 = pipeline.run_experiment(str(exp), "tiny", [], runs, impls=_small_impls(counter), log=quiet)
    one = {"demos": 1, "test_set": 1, "controller": 1, "goal_model": 1, "evaluate": 1,
           "ceiling": 1}
    assert counter == one
    assert not any(r.reused for r in r1.values())
    rep = runs / "toy-tiny" / "report"
    assert (rep / "summary.json").is_file() and (rep / "violins.png").is_file()
    # the ceiling lives beside the shared stages, and the report sets it beside the model
    assert r1["ceiling"].directory.parent == runs / "ceilings"
    doc = json.loads((rep / "summary.json").read_text())
    assert set(doc["ceiling"]["rows"]) == {"demonstrated", "demonstrated_average"}
    assert doc["ceiling"]["key"] == r1["ceiling"].key
    assert doc["ceiling"]["rows"]["demonstrated_average"]["collision_avoidance_pct"] == \
        pytest.approx(100 * 2 / 3)  # the tiny preset's 3 contexts, one of them touching
    assert "## The controller's ceiling" in (rep / "summary.md").read_text()
    assert (runs / "toy-tiny" / "config.gin").read_text().count("demos.num_train = 4") == 1
    assert r1["demos"].directory.parent == runs / "data"
    assert r1["controller"].directory.parent == runs / "controllers"

    r2 = pipeline.run_experiment(str(exp), "tiny", [], runs, impls=_small_impls(counter), log=quiet)
    assert counter == one
    assert all(r.reused for r in r2.values())

    # A goal-model change re-runs goal_model, evaluate, report only: the ceiling reads no goal
    # model, nor how its goals are sampled.
    r3 = pipeline.run_experiment(str(exp), "tiny", ["goal_training.steps = 11",
                                                    "evaluation.num_samples = 2"], runs,
                                 impls=_small_impls(counter), log=quiet)
    assert counter == {**one, "goal_model": 2, "evaluate": 2}
    assert r3["demos"].reused and r3["controller"].reused and not r3["report"].reused
    assert r3["ceiling"].reused

    # More demos: new demos dir and a new goal model; the controller is shared.
    r4 = pipeline.run_experiment(str(exp), "tiny", ["demos.num_train = 6"], runs,
                                 impls=_small_impls(counter), log=quiet)
    assert counter["demos"] == 2 and counter["controller"] == 1 and counter["test_set"] == 1
    assert r4["demos"].directory != r1["demos"].directory
    assert r4["test_set"].directory == r1["test_set"].directory
    assert r4["controller"].directory == r1["controller"].directory
    assert r4["goal_model"].directory == r1["goal_model"].directory and not r4["goal_model"].reused
    assert r4["ceiling"].reused and r4["ceiling"].directory == r1["ceiling"].directory
    # another model on the same task shares the ceiling; other contexts do not
    other = tmp_path / "other.gin"
    other.write_text("experiment.task = 'retraction'\nexperiment.model = 'defgoalnet'\n"
                     "demos.num_train = 4\n")
    r6 = pipeline.run_experiment(str(other), "tiny", [], runs, impls=_small_impls(counter),
                                 log=quiet)
    assert r6["ceiling"].reused and r6["ceiling"].directory == r1["ceiling"].directory
    plan = pipeline.make_plan(config.compose(str(exp), "tiny", ["evaluation.num_contexts = 2"]),
                              runs)
    assert plan.stages["ceiling"].key != r1["ceiling"].key

    st = pipeline.stage_status(str(exp), "tiny", ["demos.num_train = 6"], runs)
    assert {v["state"] for v in st.values()} == {"finished"}
    st = pipeline.stage_status(str(exp), "tiny", ["demos.num_train = 7"], runs)
    assert st["demos"]["state"] == "missing" and st["goal_model"]["state"] == "stale"
    assert st["controller"]["state"] == "finished"

    # --until stops early; --force recomputes a stage.
    pipeline.run_experiment(str(exp), "tiny", [], runs, until="controller", force=["controller"],
                            impls=_small_impls(counter), log=quiet)
    assert counter["controller"] == 2 and counter["demos"] == 2
    before = dict(counter)
    r5 = pipeline.run_experiment(str(exp), "tiny", [], runs, force=["goal_model"],
                                 impls=_small_impls(counter), log=quiet)
    assert counter["goal_model"] == before["goal_model"] + 1
    assert counter["evaluate"] == before["evaluate"] + 1  # downstream of a forced stage
    assert r5["demos"].reused and r5["controller"].reused and not r5["report"].reused
    with pytest.raises(ValueError, match="unknown stage"):
        pipeline.run_experiment(str(exp), "tiny", [], runs, until="nope", log=quiet)


def test_cli_lists_and_rejects_unknown(capsys):
    from diffdef_jax import cli

    assert cli.main(["experiment", "--list"]) == 0
    out = capsys.readouterr().out
    assert "retraction_10demos" in out and "tiny" in out
    assert cli.main(["experiment", "--exp", "no_such_exp"]) == 2
    assert "unknown experiment 'no_such_exp'" in capsys.readouterr().err
    assert cli.main(["sweep", "--task", "folding", "--no-run"]) == 2
    assert "unknown task 'folding'" in capsys.readouterr().err


def test_sweep_combines_existing_summaries(tmp_path):
    runs = tmp_path / "runs"
    for name, model, n, cav in (("retraction_10demos", "diffdef", 10, 71.0),
                                ("retraction_defgoalnet_1000demos", "defgoalnet", 1000, 40.0)):
        atomic.write_json(runs / name / "report" / "summary.json", {
            "meta": {"num_demos": n},
            "metrics": {"model": model, "collision_avoidance_pct": cav, "success_pct": 90.0,
                        "median_task_pct": 99.0, "goal_chamfer_median": 0.01}})
    logs: list = []
    out = pipeline.run_sweep("retraction", "cpu", [], runs, run_missing=False, log=logs.append)
    assert out == runs / "sweep_retraction"
    doc = json.loads((out / "sweep.json").read_text())
    assert [r["experiment"] for r in doc["rows"]] == ["retraction_defgoalnet_1000demos",
                                                      "retraction_10demos"]  # paper's order
    assert any("no summary for retraction_100demos" in m for m in logs)
    assert (out / "sweep.md").is_file() and (out / "sweep.png").is_file()


def test_experiment_killed_mid_stage_resumes_only_that_stage(tmp_path):
    """SIGKILL inside goal_model (after demos/controller finished); the re-run reuses the
    finished stages, re-runs goal_model in place (its partial output is still there), then the
    rest."""
    import os

    exp = tmp_path / "toy.gin"
    exp.write_text("experiment.task = 'retraction'\ndemos.num_train = 4\n")
    runs = tmp_path / "runs"
    code = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_pipeline import _small_impls
        from diffdef_jax import atomic
        from diffdef_jax import experiment as pipeline
        impls = _small_impls({{}})
        def dying_goal_model(plan, out, log):
            atomic.write_npy(out / "partial_checkpoint.npy", np.arange(3))
            os.kill(os.getpid(), signal.SIGKILL)
        impls["goal_model"] = dying_goal_model
        pipeline.run_experiment({str(exp)!r}, "tiny", [], {str(runs)!r}, impls=impls,
                                log=lambda m: None)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == -9, p.stderr
    gm = runs / "toy-tiny" / "goal_model"
    assert (gm / "partial_checkpoint.npy").exists() and not (gm / pipeline.MARKER).exists()

    counter: dict = {}
    seen = {}
    impls = _small_impls(counter)
    inner = impls["goal_model"]

    def goal_model(plan, out, log):
        seen["partial"] = (out / "partial_checkpoint.npy").exists()
        return inner(plan, out, log)

    impls["goal_model"] = goal_model
    logs: list = []
    res = pipeline.run_experiment(str(exp), "tiny", [], runs, impls=impls, log=logs.append)
    assert res["demos"].reused and res["test_set"].reused and res["controller"].reused
    assert not res["goal_model"].reused and seen["partial"] is True
    assert counter == {"goal_model": 1, "evaluate": 1, "ceiling": 1}
    assert any("resuming unfinished stage" in m for m in logs)


def test_shadowed_train_bindings_are_pointed_out():
    notes = pipeline.shadowed_bindings(["train.steps = 2000", "train.clip_norm = 5",
                                        "diffdef_jax.train.train.batch_size=8", "demos.seed=1"])
    assert len(notes) == 2
    assert "goal_training.steps" in notes[0] and "controller.steps" in notes[0]
    assert "goal_training.batch_size" in notes[1]
