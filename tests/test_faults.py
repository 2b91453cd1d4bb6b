"""Fault suite (issue 7), fuzz part: random malformed inputs get only the documented errors.

``sample_goals`` validates its clouds on the host before anything is traced, so malformed
arrays must raise ``ValueError`` (never a JAX traceback); the dataset reader must turn any
corruption of a dataset's files into ``ValueError`` and never return wrong data.
"""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diffdef_jax.clouds import MIN_POINTS, check_cloud
from diffdef_jax.data import store
from diffdef_jax.models.diffdef import DiffDef
from diffdef_jax.sampling import sample_goals

FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def malformed_clouds(draw):
    """Arrays that are NOT a valid (N >= 16, 3) float cloud, with the reason."""
    kind = draw(st.sampled_from(["rank", "last_axis", "few_points", "nan", "inf", "empty",
                                 "strings"]))
    n = draw(st.integers(MIN_POINTS, 64))
    if kind == "rank":
        shape = draw(st.sampled_from([(n,), (2, 2, n, 3), ()]))
        return np.zeros(shape, np.float32), kind
    if kind == "last_axis":
        return np.zeros((n, draw(st.sampled_from([1, 2, 4, 6]))), np.float32), kind
    if kind == "few_points":
        return np.zeros((draw(st.integers(1, MIN_POINTS - 1)), 3), np.float32), kind
    if kind == "empty":
        return np.zeros((0, 3), np.float32), kind
    if kind == "strings":
        return np.full((n, 3), "x"), kind
    x = np.random.default_rng(draw(st.integers(0, 2**31))).normal(size=(n, 3))
    idx = draw(st.integers(0, x.size - 1))
    x.flat[idx] = np.nan if kind == "nan" else draw(st.sampled_from([np.inf, -np.inf]))
    return x.astype(np.float32), kind


@pytest.fixture(scope="module")
def tiny_model():
    return DiffDef(zdim=4, goal_widths=(8, 8, 16), head_widths=(8,), enc_widths=(8, 16),
                   cond_dim=8, net_widths=(8, 8), num_steps=4)


@pytest.mark.parametrize("kwargs, message", [
    ({"num_points": 0}, "num_points must be an int >= 1"),  # not "the default"
    ({"num_points": -5}, "num_points must be an int >= 1"),
    ({"num_points": 2.5}, "num_points must be an int >= 1"),
    ({"sampler": "ddim", "eta": -0.1}, r"eta \(DDIM noise\) must be a finite number >= 0"),
    ({"sampler": "ddim", "eta": float("nan")}, "eta"),
    ({"z_scale": -1.0}, "z_scale must be a finite number >= 0"),
])
def test_sample_goals_rejects_bad_options(tiny_model, kwargs, message):
    good = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=message):
        sample_goals(tiny_model, _key(), good, good, num_samples=2, **kwargs)


@FUZZ
@given(bad=malformed_clouds(), which=st.sampled_from(["current", "context"]))
def test_sample_goals_rejects_malformed_clouds_with_value_error(tiny_model, bad, which):
    arr, kind = bad
    good = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    args = {"current": good, "context": good, which: arr}
    with pytest.raises(ValueError, match=which):
        sample_goals(tiny_model, _key(), args["current"], args["context"], num_samples=2)


@FUZZ
@given(bad=malformed_clouds())
def test_check_cloud_names_the_argument(bad):
    arr, _ = bad
    with pytest.raises(ValueError, match="goal"):
        check_cloud(arr, "goal")


def _key():
    import jax

    return jax.random.key(0)


def _dataset(tmp_path):
    rng = np.random.default_rng(0)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    n, N, M, P = 4, 16, 16, 20
    arrays = {
        "current": f(n, N, 3), "context": f(n, M, 3), "goal": f(n, N, 3),
        "start_particles": f(n, P, 3), "goal_particles": f(n, P, 3),
        "context_params": f(n, 4), "mode": np.zeros(n, np.int32), "mode_value": f(n),
        "context_id": np.arange(n, dtype=np.int32), "metric_past_plane": f(n),
    }
    meta = {"kind": "demos", "task": "retraction", "seed": 0, "config": {"n": n},
            "meta": {"context_param_names": ["a", "b", "c", "d"]}}
    d = tmp_path / "ds"
    store.write_dataset(d, arrays, meta)
    return d, arrays


@FUZZ
@given(data=st.data())
def test_dataset_reader_detects_any_corruption(tmp_path_factory, data):
    d, arrays = _dataset(tmp_path_factory.mktemp("fuzz"))
    manifest = json.loads((d / "manifest.json").read_text())
    field = data.draw(st.sampled_from(sorted(manifest["files"])))
    path = d / manifest["files"][field]["file"]
    raw = bytearray(path.read_bytes())
    how = data.draw(st.sampled_from(["flip", "truncate", "append", "delete", "manifest"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
        path.write_bytes(bytes(raw))
    elif how == "truncate":
        path.write_bytes(bytes(raw[: data.draw(st.integers(0, len(raw) - 1))]))
    elif how == "append":
        path.write_bytes(bytes(raw) + b"\0" * data.draw(st.integers(1, 64)))
    elif how == "delete":
        path.unlink()
    else:
        text = (d / "manifest.json").read_text()
        # cut inside the JSON (dropping only the trailing newline leaves a valid manifest)
        cut = data.draw(st.integers(0, len(text.rstrip()) - 1))
        (d / "manifest.json").write_text(text[:cut])
    with pytest.raises(ValueError):
        store.read_dataset(d)


_KILLED_TRAINER = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from test_train import Tiny, _data, tiny_loss
from diffdef_jax.train import loop

# SIGKILL the process right after the (synchronous) checkpoint at step `kill_at` is on disk:
# a crash in the middle of a run, with steps after the checkpoint lost.
save = loop.Checkpointer.save
def save_then_die(self, state):
    step = save(self, state)
    if step >= {kill_at}:
        os.kill(os.getpid(), signal.SIGKILL)
    return step
loop.Checkpointer.save = save_then_die
loop.train(Tiny(), tiny_loss, _data(), steps={steps}, batch_size=16, workdir={wd!r},
           checkpoint_every=5, log_every=5, lr_init=1e-2, lr_final=1e-3, progress=False)
print("NOT KILLED")
"""


def test_sigkilled_training_resumes_to_the_uninterrupted_parameters(tmp_path):
    """Issue 7: SIGKILL a training process mid-run; resuming in its workdir reaches exactly the
    parameters of an uninterrupted run with the same seed (CPU)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import jax
    from flax import nnx

    sys.path.insert(0, str(Path(__file__).parent))
    from diffdef_jax.train import loop
    from test_train import Tiny, _data, tiny_loss

    steps, wd = 30, tmp_path / "killed"
    code = _KILLED_TRAINER.format(tests=str(Path(__file__).parent), kill_at=15, steps=steps,
                                  wd=str(wd))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=300)
    assert r.returncode == -9, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    assert "NOT KILLED" not in r.stdout
    resumed = loop.train(Tiny(), tiny_loss, _data(), steps=steps, batch_size=16,
                         workdir=str(wd), checkpoint_every=5, log_every=5, lr_init=1e-2,
                         lr_final=1e-3, progress=False)
    straight = loop.train(Tiny(), tiny_loss, _data(), steps=steps, batch_size=16,
                          checkpoint_every=5, log_every=5, lr_init=1e-2, lr_final=1e-3,
                          progress=False)
    a, b = jax.tree.leaves(nnx.state(resumed)), jax.tree.leaves(nnx.state(straight))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@FUZZ
@given(data=st.data())
def test_latent_prior_reader_turns_any_corruption_into_value_error(tmp_path_factory, data):
    """A damaged ``latent_prior.npz`` (flipped, truncated, extended, replaced by random bytes)
    read without a digest to check it against: a ValueError naming the file, never a zip /
    zlib / pickle error and never a prior with other numbers."""
    from diffdef_jax.models.diffdef_sampling import check_latent_prior, save_latent_prior

    d = tmp_path_factory.mktemp("prior")
    prior = {"weights": np.array([0.5, 0.5], np.float32),
             "means": np.arange(6, dtype=np.float32).reshape(2, 3),
             "logvars": np.zeros((2, 3), np.float32)}
    save_latent_prior(d, prior)  # no checkpoints here: nothing to seal it into
    path = d / "latent_prior.npz"
    raw = bytearray(path.read_bytes())
    how = data.draw(st.sampled_from(["flip", "truncate", "append", "random"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    elif how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif how == "append":
        raw += bytes(data.draw(st.integers(1, 64)))
    else:
        raw = bytearray(np.random.default_rng(data.draw(st.integers(0, 2**31))).bytes(len(raw)))
    path.write_bytes(bytes(raw))
    try:
        back = check_latent_prior(path, 3)
    except ValueError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        return
    for k in prior:  # read anyway (e.g. bytes appended after the archive): the same numbers
        np.testing.assert_array_equal(back[k], prior[k], err_msg=f"{how}: {k}")


@FUZZ
@given(seed=st.one_of(st.integers(-2**70, 2**70), st.integers(0, 2**32 - 1)))
def test_seed_rule_accepts_exactly_the_key_space(seed):
    """``--seed`` (``bounds.seed_arg``): the seeds of [0, 2**32 - 1] pass unchanged, every
    other integer is a usage error; none is reduced onto another seed."""
    import argparse

    from diffdef_jax import bounds

    if 0 <= seed <= bounds.SEED_MAX:
        assert bounds.seed_arg(str(seed)) == seed
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="out of range"):
            bounds.seed_arg(str(seed))
