"""gin composition: order of overrides, command-line bindings, hashes, clear errors."""

from __future__ import annotations

import re

import pytest

from diffdef_jax import config, experiment


def _exp(tmp_path, text: str, name: str = "myexp"):
    p = tmp_path / f"{name}.gin"
    p.write_text(text)
    return str(p)


def test_override_order_base_preset_experiment_cli(tmp_path):
    # base sets demos.num_test = 100, tiny preset sets 3, experiment sets 7, CLI sets 9.
    exp = _exp(tmp_path, "demos.num_test = 7\ndemos.num_train = 5\n")
    config.compose(exp, "tiny", [])
    s = experiment.load_settings()
    assert s["demos"].num_test == 7 and s["demos"].num_train == 5
    assert s["goal_training"].steps == 6  # from the tiny preset
    config.compose(exp, "tiny", ["demos.num_test = 9; goal_training.steps = 3"])
    s = experiment.load_settings()
    assert s["demos"].num_test == 9 and s["goal_training"].steps == 3
    config.compose(None, None, [])  # base only
    assert experiment.load_settings()["demos"].num_test == 100


def test_hash_stable_and_sensitive(tmp_path):
    exp = _exp(tmp_path, "demos.num_train = 5\n")
    a = config.compose(exp, "tiny", ["goal_training.steps = 3"])
    b = config.compose(exp, "tiny", ["goal_training.steps = 3"])
    c = config.compose(exp, "tiny", ["goal_training.steps = 4"])
    assert a.hash == b.hash and a.text == b.text
    assert a.hash != c.hash
    assert re.fullmatch(r"[0-9a-f]{12}", a.hash)
    assert "goal_training.steps = 3" in a.text
    assert a.bindings == ("goal_training.steps = 3",)


def test_configurables_text_only_tracks_its_configurables(tmp_path):
    from diffdef_jax.experiment import plan, settings

    exp = _exp(tmp_path, "demos.num_train = 5\n")
    config.compose(exp, "tiny", ["goal_training.steps = 3"])
    demos1 = plan.configurables_text([settings.DemoSettings])
    train1 = plan.configurables_text([settings.GoalTrainingSettings])
    config.compose(exp, "tiny", ["goal_training.steps = 4"])
    assert plan.configurables_text([settings.DemoSettings]) == demos1
    assert plan.configurables_text([settings.GoalTrainingSettings]) != train1
    # defaults are part of the text even when nothing binds them
    assert "diffdef_jax.experiment.settings.DemoSettings.backend = 'c'" in demos1
    assert "diffdef_jax.experiment.settings.DemoSettings.num_train = 5" in demos1


def test_a_per_task_setting_keys_only_its_task(tmp_path):
    """A dict task -> value keys a stage as that task's value alone: the same key as binding
    the value itself, and another task's entry changes nothing."""
    from diffdef_jax.experiment import plan as plan_lib

    def keys(*binds):
        return {s: p.key for s, p in experiment.make_plan(
            config.compose("retraction_tiny", "tiny", list(binds)), tmp_path).stages.items()}

    a = keys("controller.steps = {'retraction': 7, 'packaging': 9}")
    assert a == keys("controller.steps = 7")
    assert a == keys("controller.steps = {'retraction': 7, 'packaging': 11}")
    assert a["controller"] != keys("controller.steps = 8")["controller"]
    assert keys("goal_training.steps = {'retraction': 5, 'packaging': 6}") == keys(
        "goal_training.steps = 5")
    assert {"ControllerSettings.steps", "ControllerSettings.num_samples",
            "GoalTrainingSettings.steps"} == plan_lib.PER_TASK_PARAMS


def test_macros_are_expanded_in_stage_texts(tmp_path):
    from diffdef_jax.experiment import plan, settings

    exp = _exp(tmp_path, "N = 6\ndemos.num_train = %N\n")
    config.compose(exp, "tiny")
    assert "DemoSettings.num_train = 6" in plan.configurables_text([settings.DemoSettings])
    assert experiment.load_settings()["demos"].num_train == 6


def _bound_selectors(text: str) -> set[str]:
    """The configurable selectors that a resolved gin text binds (``[scope/]selector.param``)."""
    out = set()
    for line in text.splitlines():
        m = re.match(r"^([A-Za-z_][\w./]*)\.\w+ = ", line)
        if m:
            out.add(m.group(1).split("/")[-1])
    return out


def test_every_bound_configurable_belongs_to_a_stage_key():
    """A configurable bound by any config file but read by no stage would silently drop out of
    every cache key (a stale stage reused): each one must be declared for the experiment's task
    (``plan.stage_configurables``)."""
    import gin

    from diffdef_jax.experiment import plan

    seen = set()
    for name in config.available_experiments():
        task = "packaging" if name.startswith("packaging") else "retraction"
        declared = {id(o) for objs in plan.stage_configurables(task).values() for o in objs}
        declared |= {id(o) for o in plan.PLAN_CONFIGURABLES}
        for preset in config.available_presets():
            for selector in _bound_selectors(config.compose(name, preset).text):
                seen.add(selector)
                obj = gin.get_configurable(selector)
                assert id(obj) in declared, f"{selector} (bound in {name}/{preset}) is in no stage"
    assert {"demos", "goal_training", "experiment"} <= {s.rsplit(".", 1)[-1] for s in seen}


def test_a_binding_changes_exactly_the_stages_that_read_it(tmp_path):
    exp = _exp(tmp_path, "demos.num_train = 5\n")
    base = experiment.make_plan(config.compose(exp, "tiny"), tmp_path)
    obs = experiment.make_plan(config.compose(
        exp, "tiny", ["diffdef_jax.sim.observe.ObsConfig.noise_std = 0.001"]), tmp_path)
    changed = {s for s in experiment.STAGES if obs.stages[s].key != base.stages[s].key}
    assert changed == set(experiment.STAGES)  # every stage sees the object (or reads one that does)
    sched = experiment.make_plan(config.compose(
        exp, "tiny", ["diffdef_jax.diffusion.linear_schedule.beta_T = 0.05"]), tmp_path)
    changed = {s for s in experiment.STAGES if sched.stages[s].key != base.stages[s].key}
    assert changed == {"goal_model", "evaluate", "report"}


def test_an_expert_setting_rekeys_the_demonstrations_not_the_controller(tmp_path):
    """The controller's data are random motions (``data.controller``): an expert binding re-keys
    the demonstrations, the test sets and what reads them, and leaves the controller's key."""
    exp = _exp(tmp_path, "demos.num_train = 5\n")
    base = experiment.make_plan(config.compose(exp, "tiny"), tmp_path)
    folds = experiment.make_plan(config.compose(exp, "tiny", [
        "diffdef_jax.sim.experts.RetractionExpert.candidates = ((-0.06, 0.0), (-0.3, 0.0))"]),
        tmp_path)
    changed = {s for s in experiment.STAGES if folds.stages[s].key != base.stages[s].key}
    assert changed == set(experiment.STAGES) - {"controller"}
    assert "RetractionExpert.candidates" in folds.stages["demos"].config_text
    assert "RetractionExpert" not in folds.stages["controller"].config_text


def test_another_models_setting_enters_no_key(tmp_path):
    """A goal model's stage key reads its own model's settings only: a DiffDef setting leaves a
    DefGoalNet experiment's keys as they are and re-keys a DiffDef experiment's goal model and
    what follows, and the other way round."""
    ddf = ["diffdef_jax.models.DiffDef.kl_weight = 0.01"]
    dgn = ["diffdef_jax.models.DefGoalNet.num_neighbors = (16, 16)"]
    for model, own, other in (("diffdef", ddf, dgn), ("defgoalnet", dgn, ddf)):
        exp = _exp(tmp_path, f"demos.num_train = 5\nexperiment.model = '{model}'\n", model)
        base = experiment.make_plan(config.compose(exp, "tiny"), tmp_path)
        for bindings, expected in ((other, set()), (own, {"goal_model", "evaluate", "report"})):
            plan = experiment.make_plan(config.compose(exp, "tiny", bindings), tmp_path)
            changed = {s for s in experiment.STAGES if plan.stages[s].key != base.stages[s].key}
            assert changed == expected, (model, bindings)
        text = base.stages["goal_model"].config_text
        assert ("DiffDef." in text) == (model == "diffdef")
        assert ("DefGoalNet." in text) == (model == "defgoalnet")


def test_another_tasks_setting_enters_no_key(tmp_path):
    """A retraction experiment's keys ignore packaging's scene settings, and the other way round;
    each task's own scene setting re-keys its simulating stages and everything downstream."""
    keys = {}
    for task, other, own in (
            ("retraction", "diffdef_jax.sim.tasks.packaging.PillowConfig.mass = 0.2",
             "diffdef_jax.sim.tasks.retraction.TissueConfig.mass = 0.03"),
            ("packaging", "diffdef_jax.sim.tasks.retraction.TissueConfig.mass = 0.03",
             "diffdef_jax.sim.tasks.packaging.PillowConfig.mass = 0.2")):
        exp = _exp(tmp_path, f"demos.num_train = 5\nexperiment.task = '{task}'\n", name=task)
        base = experiment.make_plan(config.compose(exp, "tiny"), tmp_path)
        alien = experiment.make_plan(config.compose(exp, "tiny", [other]), tmp_path)
        mine = experiment.make_plan(config.compose(exp, "tiny", [own]), tmp_path)
        assert all(alien.stages[s].key == base.stages[s].key for s in experiment.STAGES), task
        changed = {s for s in experiment.STAGES if mine.stages[s].key != base.stages[s].key}
        assert changed == set(experiment.STAGES), task  # directly or through an upstream key
        keys[task] = base.stages["demos"].key
    assert keys["retraction"] != keys["packaging"]


def test_unknown_experiment_lists_available():
    with pytest.raises(ValueError, match="unknown experiment 'nope'.*retraction_10demos"):
        config.compose("nope", "cpu")


def test_unknown_preset_lists_available():
    with pytest.raises(ValueError, match="unknown preset 'huge'.*tiny"):
        config.compose(None, "huge")


@pytest.mark.parametrize(
    "binding, match",
    [
        ("nosuch.param = 1", "No configurable matching 'nosuch'"),
        ("demos.nosuch = 1", "doesn't have a parameter named 'nosuch'"),
        ("demos.num_train = ", "--gin_binding"),
    ],
)
def test_bad_bindings_are_value_errors(binding, match):
    with pytest.raises(ValueError, match=match):
        config.compose(None, "tiny", [binding])


def test_missing_include_is_named(tmp_path):
    exp = _exp(tmp_path, "include 'tasks/does_not_exist.gin'\n")
    with pytest.raises(ValueError, match="does_not_exist.gin"):
        config.compose(exp, "tiny")


def test_split_bindings():
    assert config.split_bindings("a.b = 1; c.d = 'x;y'\ne.f = (1, 2)") == [
        "a.b = 1", "c.d = 'x;y'", "e.f = (1, 2)"]
    assert config.split_bindings(None) == []
    with pytest.raises(ValueError):
        config.split_bindings([3])


def test_every_experiment_states_its_command():
    names = config.available_experiments()
    for n in ("retraction_10demos", "retraction_100demos", "retraction_1000demos",
              "packaging_10demos", "packaging_100demos", "packaging_1000demos",
              "retraction_defgoalnet_1000demos", "packaging_defgoalnet_1000demos"):
        assert n in names
    for n in names:
        head = config.experiment_path(n).read_text().splitlines()[:4]
        assert head[0].startswith("#")
        assert any(f"diffdef experiment --exp {n}" in line for line in head), n
    assert {"tiny", "cpu", "paper"} <= set(config.available_presets())


def test_per_task_setting():
    assert experiment.per_task({"retraction": 1, "packaging": 2}, "packaging") == 2
    assert experiment.per_task(5, "retraction") == 5
    with pytest.raises(ValueError, match="packaging"):
        experiment.per_task({"retraction": 1}, "packaging")


def test_stage_keys_stable_across_processes(tmp_path):
    """The cache keys must not depend on the process (hash seed, import order)."""
    import os
    import subprocess
    import sys

    exp = _exp(tmp_path, "demos.num_train = 5\n")
    code = ("from diffdef_jax import config, experiment; "
            f"r = config.compose({exp!r}, 'tiny', ['goal_training.steps = 3']); "
            "p = experiment.make_plan(r, 'runs'); "
            "print(r.hash, *[p.stages[s].key for s in experiment.STAGES])")
    env = {**os.environ, "PYTHONHASHSEED": "12345", "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    there = p.stdout.strip().splitlines()[-1]
    r = config.compose(exp, "tiny", ["goal_training.steps = 3"])
    plan = experiment.make_plan(r, "runs")
    here = " ".join([r.hash, *[plan.stages[s].key for s in experiment.STAGES]])
    assert there == here


@pytest.mark.parametrize("preset", ["tiny", "cpu", "paper"])
def test_every_experiment_composes_under_every_preset(preset, tmp_path):
    for name in config.available_experiments():
        r = config.compose(name, preset)
        plan = experiment.make_plan(r, tmp_path)
        st = plan.settings["experiment"]
        assert name.startswith(st.task)
        assert st.model == ("defgoalnet" if "defgoalnet" in name else "diffdef")
        if "demos" in name and "tiny" not in name:
            assert f"_{plan.settings['demos'].num_train}demos" in name
        # the shared stages live outside the experiment's run directory
        assert plan.stages["controller"].directory.parent == tmp_path / "controllers"
        assert plan.stages["test_set"].directory.parent == tmp_path / "data"
