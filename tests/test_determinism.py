"""Determinism (issue 7): the same seed and configuration give IDENTICAL datasets, trained
parameters and evaluation metrics on the CPU; another seed gives other data.

Default run (stage level, tiny sizes): 4 retraction demos + 2 test contexts simulated with the
MuJoCo C backend twice into two directories (and once with another seed), a tiny DiffDef trained
for a few steps twice into two work directories, then the evaluation's goal metrics and report
summary (``eval.goals.goal_metrics`` + ``report.summarize``, open loop) computed from
each run's restored checkpoint; another sampling seed gives other numbers. The whole tiny experiment
pipeline (closed loop included) run twice into two output directories is the ``slow`` test at
the end (~2 x 2.5 min on a 2-core CPU).
"""

from __future__ import annotations

import json

import gin
import jax
import numpy as np
import pytest
from flax import nnx

from diffdef_jax.data import demos, splits, store
from diffdef_jax.eval import goals, report
from diffdef_jax.models.diffdef import DiffDef, diffdef_loss
from diffdef_jax.sampling import load_model, sample_goals
from diffdef_jax.sim.observe import ObsConfig
from diffdef_jax.train.loop import train

# configs/presets/tiny.gin cloud sizes; a DiffDef with one layer per block (compiles in half
# the time of the tiny preset's; determinism does not depend on the width)
SMALL = demos.DemoConfig(batch_size=8,
                         obs=ObsConfig(num_points=64, context_points=32, camera_size=48))
TINY_DIFFDEF = dict(zdim=4, goal_widths=(8,), head_widths=(), enc_widths=(8,), cond_dim=8,
                    net_widths=(8,), num_steps=4)
NUM_TRAIN, NUM_TEST, STEPS = 4, 2, 4


def _files(d):
    return sorted(p.name for p in d.iterdir() if not p.name.startswith("."))


def _assert_same_dataset(a_dir, b_dir):
    assert _files(a_dir) == _files(b_dir)
    for n in _files(a_dir):
        assert (a_dir / n).read_bytes() == (b_dir / n).read_bytes(), n


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Train and test splits, seed 0 twice (two directories) and seed 1 once."""
    root = tmp_path_factory.mktemp("det_data")
    out = {}
    for name, seed in (("a", 0), ("b", 0), ("other", 1)):
        demos.make_demos(root / name / "train", "retraction", NUM_TRAIN, seed=seed, cfg=SMALL)
        if name != "other":
            demos.make_demos(root / name / "test", "retraction", NUM_TEST, split="test",
                             seed=seed, cfg=SMALL)
        out[name] = root / name
    return out


def test_same_seed_gives_identical_demo_datasets(datasets):
    for split in ("train", "test"):
        _assert_same_dataset(datasets["a"] / split, datasets["b"] / split)
    a, ma = store.read_dataset(datasets["a"] / "train")
    b, mb = store.read_dataset(datasets["b"] / "train")
    assert ma.num_records == NUM_TRAIN and a["current"].shape == (NUM_TRAIN, 64, 3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_another_seed_gives_another_dataset(datasets):
    a, _ = store.read_dataset(datasets["a"] / "train")
    o, _ = store.read_dataset(datasets["other"] / "train")
    assert set(a) == set(o) and a["current"].shape == o["current"].shape
    # other tool poses (contexts) and camera keys, so other clouds; same strategy layout. (The
    # expert's fold paths do not depend on the tool pose unless the first candidate collides,
    # so goal_particles may coincide.)
    assert np.abs(a["context_params"] - o["context_params"]).max() > 1e-3
    for k in ("current", "context", "goal"):
        assert np.abs(a[k] - o[k]).max() > 1e-4, k
    np.testing.assert_array_equal(a["mode"], o["mode"])
    ma = json.loads((datasets["a"] / "train" / "manifest.json").read_text())
    mo = json.loads((datasets["other"] / "train" / "manifest.json").read_text())
    assert ma["files"]["goal"]["sha256"] != mo["files"]["goal"]["sha256"]


def _train(data_dir, workdir):
    arrays, _ = store.read_dataset(data_dir / "train", fields=["current", "context", "goal",
                                                                "context_id"])
    arrays = splits.take_demos(arrays, NUM_TRAIN)
    data = {k: arrays[k] for k in ("current", "context", "goal")}
    return train(DiffDef(**TINY_DIFFDEF), diffdef_loss, data, steps=STEPS, batch_size=4,
                 workdir=str(workdir), seed=0, checkpoint_every=2, log_every=1,
                 progress=False, tensorboard=False)


def _leaves(model):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model))]


@pytest.fixture(scope="module")
def trained(datasets, tmp_path_factory):
    root = tmp_path_factory.mktemp("det_train")
    gin.clear_config()
    models = {"a": _train(datasets["a"], root / "a"), "b": _train(datasets["b"], root / "b")}
    return root, models


def test_same_seed_gives_identical_parameters_and_logs(trained):
    root, models = trained
    a, b = _leaves(models["a"]), _leaves(models["b"])
    assert len(a) == len(b) > 10
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # the restored checkpoints, too, and every logged loss
    for x, y in zip(_leaves(load_model(root / "a")), _leaves(load_model(root / "b")),
                    strict=True):
        np.testing.assert_array_equal(x, y)
    la = (root / "a" / "metrics.jsonl").read_text().splitlines()
    lb = (root / "b" / "metrics.jsonl").read_text().splitlines()
    assert len(la) == STEPS
    strip = lambda ln: {k: v for k, v in json.loads(ln).items() if k not in ("time",
                                                                             "steps_per_s")}
    assert [strip(x) for x in la] == [strip(x) for x in lb]
    # training really changed the parameters (same init: DiffDef's own seed)
    init = _leaves(DiffDef(**TINY_DIFFDEF))
    assert any(not np.array_equal(x, y) for x, y in zip(a, init, strict=True))


def _open_loop_summary(data_dir, ckpt_dir, seed=0):
    """What the evaluate + report stages compute without a controller (pipeline code)."""
    test, _ = store.read_dataset(data_dir / "test")
    model = load_model(ckpt_dir)
    key = goals.sampling_key(seed)  # the evaluation's key
    samples = np.asarray(sample_goals(model, jax.random.fold_in(key, 0), test["current"],
                                      test["context"], num_samples=3, sampler="ddim", steps=3,
                                      z_scale=1.0))
    gm = goals.goal_metrics(samples, test["goals"], test["mode_values"])
    res = {"unstable": np.zeros(len(samples), bool), "goal_chamfer": gm["goal_chamfer"],
           "goal_mode": gm["goal_mode"], "mode_shares": gm["mode_shares"],
           "sample_mode_values": gm["sample_mode_values"],
           "sample_chamfer": gm["sample_chamfer"]}
    return samples, res, report.summarize(res, "retraction", "diffdef")


def test_same_seed_gives_identical_evaluation_metrics(datasets, trained):
    root, _ = trained
    sa, ra, a = _open_loop_summary(datasets["a"], root / "a")
    sb, rb, b = _open_loop_summary(datasets["b"], root / "b")
    assert sa.shape == (NUM_TEST, 3, 64, 3) and np.all(np.isfinite(sa))
    np.testing.assert_array_equal(sa, sb)
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    assert a == b
    assert a["num_trials"] == NUM_TEST and np.isfinite(a["goal_chamfer_mean"])
    # another experiment seed (sampling key) gives other goals and other numbers
    s1, _, c = _open_loop_summary(datasets["a"], root / "a", seed=1)
    assert np.abs(s1 - sa).max() > 1e-4
    assert c["goal_chamfer_mean"] != a["goal_chamfer_mean"]


@pytest.mark.slow
def test_tiny_experiment_twice_gives_identical_metrics(tmp_path, capsys):
    """The whole tiny pipeline (demos, controller, DiffDef, closed-loop servo, report) into two
    output directories with the same seed: summary.json "metrics" and every per-trial result are
    exactly equal."""
    from diffdef_jax import cli

    docs, results = [], []
    for name in ("a", "b"):
        gin.clear_config()
        runs = tmp_path / name
        rc = cli.main(["experiment", "--exp", "retraction_tiny", "--preset", "tiny",
                       "--workdir", str(runs), "--gin_binding", "goal_training.steps = 4"])
        assert rc == 0, capsys.readouterr().out[-3000:]
        run = runs / "retraction_tiny-tiny"
        docs.append(json.loads((run / "report" / "summary.json").read_text()))
        with np.load(run / "eval" / "results.npz") as z:
            results.append({k: z[k] for k in z.files})
    a, b = docs
    assert a["metrics"]["num_trials"] == 3
    assert a["metrics"] == b["metrics"]
    assert set(results[0]) == set(results[1])
    for k in results[0]:
        np.testing.assert_array_equal(results[0][k], results[1][k], err_msg=k)
