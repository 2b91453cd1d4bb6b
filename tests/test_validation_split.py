"""The validation split: its own context stream, never overlapping the test (or training)
contexts, and the evaluation's choice between them (``evaluation.split``)."""

import types

import jax
import numpy as np
import pytest

from diffdef_jax.data import demos, splits
from diffdef_jax.experiment import stages
from diffdef_jax.sim import tasks

N = 300


def _keys(split, seed=0, n=N):
    return np.asarray(jax.random.key_data(splits.context_keys(seed, split, range(n))))


def test_validation_keys_never_overlap_test_or_train_keys():
    val = {tuple(k) for k in _keys("validation")}
    # resample attempts too: the expert may redraw a context
    val |= {tuple(np.asarray(jax.random.key_data(splits.context_key(0, "validation", i, 1))))
            for i in range(20)}
    for other in ("test", "train"):
        keys = {tuple(k) for k in _keys(other)}
        keys |= {tuple(np.asarray(jax.random.key_data(splits.context_key(0, other, i, a))))
                 for i in range(20) for a in (1, 2)}
        assert not val & keys, other
    assert len({tuple(k) for k in _keys("validation")}) == N
    np.testing.assert_array_equal(_keys("validation"), _keys("validation"))  # deterministic
    assert "validation" in demos.SPLITS


@pytest.mark.parametrize("task", tasks.names())
def test_validation_contexts_differ_from_every_test_context(task):
    sample = jax.jit(jax.vmap(tasks.get(task).sample_context))
    flat = lambda split: np.concatenate(  # noqa: E731
        [np.asarray(x, np.float64).reshape(N, -1)
         for x in jax.tree.leaves(sample(splits.context_keys(0, split, range(N))))], axis=1)
    val, test = flat("validation"), flat("test")
    d = np.abs(val[:, None, :] - test[None, :, :]).max(-1)  # (N, N) max-abs difference
    assert d.min() > 1e-6  # no validation context equals any test context


def test_evaluation_split_directory(tmp_path):
    plan = types.SimpleNamespace(
        settings={"evaluation": types.SimpleNamespace(split="validation"),
                  "demos": types.SimpleNamespace(num_validation=5)},
        stages={"test_set": types.SimpleNamespace(directory=tmp_path)})
    assert stages.eval_split_dir(plan) == tmp_path / "validation"
    plan.settings["evaluation"].split = "test"
    assert stages.eval_split_dir(plan) == tmp_path / "test"
    plan.settings["evaluation"].split = "validation"
    plan.settings["demos"].num_validation = 0
    with pytest.raises(ValueError, match="num_validation"):
        stages.eval_split_dir(plan)
    plan.settings["evaluation"].split = "train"
    with pytest.raises(ValueError, match="evaluation.split"):
        stages.eval_split_dir(plan)


def test_new_settings_are_range_checked():
    from diffdef_jax import validate
    from diffdef_jax.experiment.settings import DemoSettings, EvalSettings, GoalTrainingSettings

    ok = {"evaluation": EvalSettings(), "demos": DemoSettings(),
          "goal_training": GoalTrainingSettings()}
    assert ok["evaluation"].split == "test" and ok["evaluation"].latent_prior == "model"
    validate.check_settings(ok, "retraction")
    validate.check_settings({"evaluation": EvalSettings(split="validation",
                                                        latent_prior="aggregate"),
                             "goal_training": GoalTrainingSettings(max_terminal_offset=None)},
                            "retraction")
    for bad, match in ((EvalSettings(split="train"), "evaluation.split"),
                       (EvalSettings(latent_prior="flow"), "evaluation.latent_prior"),
                       (DemoSettings(num_validation=-1), "demos.num_validation"),
                       (GoalTrainingSettings(max_terminal_offset=0.0),
                        "goal_training.max_terminal_offset")):
        section = {EvalSettings: "evaluation", DemoSettings: "demos",
                   GoalTrainingSettings: "goal_training"}[type(bad)]
        with pytest.raises(ValueError, match=match):
            validate.check_settings({section: bad}, "retraction")
