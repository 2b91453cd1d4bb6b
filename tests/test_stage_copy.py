"""A finished goal-model stage of another run in the workdir is copied, not retrained, when
its key and inputs match (``experiment.run.COPIED_STAGES``): runs that differ only in their
evaluation settings train once. Real stage directories and manifests; small stage functions."""

from __future__ import annotations

import json

import numpy as np

from diffdef_jax import experiment as pipeline
from test_pipeline import _small_impls

EXP, PRESET = "retraction_tiny", "tiny"
QUIET = lambda m: None  # noqa: E731


def _run(runs, name, bindings=(), counter=None, log=QUIET):
    return pipeline.run_experiment(EXP, PRESET, list(bindings), runs, name=name,
                                   impls=_small_impls(counter), log=log)


def test_goal_model_copied_across_runs_with_the_same_key(tmp_path):
    runs, counter, lines = tmp_path / "runs", {}, []
    a = _run(runs, "a", counter=counter)
    b = _run(runs, "b", ["evaluation.num_samples = 3"], counter, log=lines.append)
    assert counter["goal_model"] == 1 and counter["evaluate"] == 2
    assert b["goal_model"].reused and b["goal_model"].key == a["goal_model"].key
    assert b["goal_model"].digest == a["goal_model"].digest
    src, dst = runs / "a" / "goal_model", runs / "b" / "goal_model"
    np.testing.assert_array_equal(np.load(dst / "mean_goal.npy"), np.load(src / "mean_goal.npy"))
    marker = json.loads((dst / "COMPLETE.json").read_text())
    assert marker["copied_from"] == str(src) and marker["key"] == a["goal_model"].key
    assert any("copied the finished stage" in m for m in lines)
    # the copy is a finished stage of its own: a second run reuses it and checks its manifest
    again = _run(runs, "b", ["evaluation.num_samples = 3"], counter)
    assert again["goal_model"].reused and counter["goal_model"] == 1
    # another training setting is another key: trained, not copied
    c = _run(runs, "c", ["goal_training.steps = 3"], counter)
    assert counter["goal_model"] == 2 and not c["goal_model"].reused
    assert "copied_from" not in json.loads(
        (runs / "c" / "goal_model" / "COMPLETE.json").read_text())


def test_a_modified_donor_is_not_copied(tmp_path):
    runs, counter = tmp_path / "runs", {}
    _run(runs, "a", counter=counter)
    f = runs / "a" / "goal_model" / "mean_goal.npy"
    f.write_bytes(f.read_bytes()[:-4] + b"\0\0\0\1")  # a file changed after its stage finished
    b = _run(runs, "b", ["evaluation.num_samples = 3"], counter)
    assert counter["goal_model"] == 2 and not b["goal_model"].reused
    assert "copied_from" not in json.loads(
        (runs / "b" / "goal_model" / "COMPLETE.json").read_text())
