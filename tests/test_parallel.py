"""Data parallelism (diffdef_jax.parallel + the mesh path of the train step / loop).

The multi-device checks run ONCE in a subprocess with 4 virtual CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``: the device count is fixed when JAX
starts, so this pytest process cannot change it); it writes its numbers to an npz / json that
the tests below assert on. ``--xla_backend_optimization_level=0`` halves the two MJX compiles
(the sharded and the reference program are compiled alike, so the comparison is unaffected).

Tolerances: sharded vs single-device training rtol 1e-5 / atol 1e-6 on every parameter and
BatchNorm statistic after 5 Adam steps (the gradient is reduced in a different order). The
model has no bias in front of its BatchNorm: such a bias has a mathematically zero gradient that
Adam would blow up from rounding noise to a full step, so no two compilations (not even jit vs
eager on one device) agree on it. Sharded vs unsharded MJX rollouts: atol 1e-6 (measured exactly
equal: each device runs the same vmapped program on its share of the environments).
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from diffdef_jax import parallel
from diffdef_jax.train.loop import train

TRAIN_TOL = dict(rtol=1e-5, atol=1e-6)
SIM_ATOL = 1e-6

WORKER = r'''
import json, sys
import jax, jax.numpy as jnp, numpy as np
from flax import nnx
from diffdef_jax import parallel
from diffdef_jax.sim import env
from diffdef_jax.sim import TissueConfig, build_scene
from diffdef_jax.sim.tasks import retraction
from diffdef_jax.train.loop import train
from diffdef_jax.train.state import create_state, make_optimizer, make_train_step

out_dir = sys.argv[1]
res, arrs = {"n_devices": jax.device_count()}, {}
SEEN = []

class Tiny(nnx.Module):
    def __init__(self, hidden=16, seed=0):
        self.config = {"hidden": hidden, "seed": seed}
        rngs = nnx.Rngs(seed)
        self.l1 = nnx.Linear(3, hidden, use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(hidden, rngs=rngs)
        self.l2 = nnx.Linear(hidden, 1, rngs=rngs)
    def __call__(self, x):
        return self.l2(jax.nn.relu(self.bn(self.l1(x))))

def loss(model, batch, key):
    jax.debug.inspect_array_sharding(batch["x"], callback=SEEN.append)
    x = batch["x"] + 0.01 * jax.random.normal(key, batch["x"].shape)
    mse = jnp.mean((model(x)[:, 0] - batch["y"]) ** 2)
    return mse, {"mse": mse}

def leaves(tree):
    return [np.asarray(a) for a in jax.tree.leaves(tree)]

x = np.asarray(jax.random.normal(jax.random.key(0), (64, 3)))
data = {"x": x, "y": (x @ np.array([1.0, -2.0, 0.5]) + 0.3).astype(np.float32)}
mesh = parallel.make_mesh()

# (a1) the jitted step itself, 5 steps, global batch 16
tx = make_optimizer(5, lr_init=1e-2)
g, s1 = create_state(Tiny(), tx)
_, s4 = create_state(Tiny(), tx)
f1 = make_train_step(g, loss, tx, 16)
f4 = make_train_step(g, loss, tx, 16, mesh=mesh)
d1 = {k: jnp.asarray(v) for k, v in data.items()}
key = jax.random.key(0)
s4, d4, k4 = parallel.replicate((s4, d1, key), mesh)
init = leaves(s1.params)
SEEN.clear()
for _ in range(5):
    s1, m1 = f1(s1, d1, key)
    s4, m4 = f4(s4, d4, k4)
res["batch_sharding"] = [bool(s.is_equivalent_to(parallel.data_sharding(mesh), 2))
                         for s in SEEN]
res["batch_devices"] = [len(s.device_set) for s in SEEN]
res["state_devices"] = sorted({len(a.sharding.device_set) for a in jax.tree.leaves(s4)})
res["state_specs"] = sorted({repr(tuple(a.sharding.spec)) for a in jax.tree.leaves(s4)})
hlo = f4.lower(s4, d4, k4).compile().as_text()
res["all_reduce"] = hlo.count("all-reduce")
res["losses"] = [float(m1["loss"]), float(m4["loss"])]
res["param_change"] = max(float(np.abs(a - b).max()) for a, b in zip(init, leaves(s1.params)))
for i, (a, b) in enumerate(zip(leaves((s1.params, s1.rest)), leaves((s4.params, s4.rest)))):
    arrs[f"step1_{i}"], arrs[f"step4_{i}"] = a, b

# (a2) the loop: single device vs mesh (3 steps, checkpoint, resume to 5 on the mesh)
kw = dict(batch_size=16, lr_init=1e-2, lr_decay_steps=5, progress=False)
m_1 = train(Tiny(), loss, data, steps=5, **kw)
wd = out_dir + "/run"
train(Tiny(), loss, data, steps=3, workdir=wd, mesh=mesh, tensorboard=False, **kw)
m_4 = train(Tiny(), loss, data, steps=5, workdir=wd, mesh=mesh, tensorboard=False, **kw)
res["loop_devices"] = sorted({len(a.sharding.device_set) for a in jax.tree.leaves(nnx.state(m_4))})
res["train_config"] = json.load(open(wd + "/train_config.json"))
for i, (a, b) in enumerate(zip(leaves(nnx.state(m_1)), leaves(nnx.state(m_4)))):
    arrs[f"loop1_{i}"], arrs[f"loop4_{i}"] = a, b

errs = {}
for name, fn in [
    ("batch_size", lambda: make_train_step(g, loss, tx, 6, mesh=mesh)),
    ("loop_batch_size", lambda: train(Tiny(), loss, data, steps=1, batch_size=6, mesh=mesh,
                                      progress=False)),
    ("shard_batch", lambda: parallel.shard_batch(np.zeros((6, 2)), mesh)),
]:
    try:
        fn()
        errs[name] = None
    except ValueError as e:
        errs[name] = str(e)

# (b) sharded vs unsharded MJX rollout, B=6 (padded to 8) and B=8: one sharded program
sc = build_scene("retraction", TissueConfig(spacing=0.025, steps_per_action=4, settle_steps=0))
B = 8
ctx = jax.vmap(retraction.sample_context)(jax.random.split(jax.random.key(1), B))
st = env.reset(sc, ctx)
acts = np.asarray(jax.random.uniform(jax.random.key(2), (B, 1, sc.num_grippers, 6),
                                     minval=-0.02, maxval=0.02))
ref = env.rollout(sc, st, acts)
sh8 = parallel.sharded_rollout(sc, st, acts, mesh)
st6 = jax.tree.map(lambda a: a[:6], st)
sh6 = parallel.sharded_rollout(sc, st6, acts[:6], mesh)
res["rollout_devices"] = sorted({len(a.sharding.device_set) for a in jax.tree.leaves(sh8)})
res["rollout_specs"] = sorted({repr(tuple(a.sharding.spec)) for a in jax.tree.leaves(sh8)})
res["rollout_cache"] = parallel._sharded_rollout_fn.cache_info().currsize
res["n_leaves"] = len(jax.tree.leaves(ref))
for i, (r, a, b) in enumerate(zip(leaves(ref), leaves(sh8), leaves(sh6))):
    arrs[f"ref_{i}"], arrs[f"sh8_{i}"], arrs[f"sh6_{i}"] = r, a, b
res["particles_moved"] = float(np.abs(np.asarray(ref[0].particles - st.particles)).max())
for name, fn in [
    ("unbatched", lambda: parallel.sharded_rollout(sc, jax.tree.map(lambda a: a[0], st),
                                                   acts[0], mesh)),
    ("actions", lambda: parallel.sharded_rollout(sc, st, acts[:5], mesh)),
]:
    try:
        fn()
        errs[name] = None
    except ValueError as e:
        errs[name] = str(e)
res["errors"] = errs
np.savez(out_dir + "/arrays.npz", **arrs)
json.dump(res, open(out_dir + "/result.json", "w"))
'''


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel4")
    envv = dict(os.environ, JAX_PLATFORMS="cpu",
                XLA_FLAGS="--xla_force_host_platform_device_count=4 "
                          "--xla_backend_optimization_level=0")
    proc = subprocess.run([sys.executable, "-c", WORKER, str(out)], env=envv,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads((out / "result.json").read_text())
    arrs = dict(np.load(out / "arrays.npz"))
    return res, arrs


def _pairs(arrs, a, b):
    n = len([k for k in arrs if k.startswith(a + "_")])
    assert n > 0
    return [(arrs[f"{a}_{i}"], arrs[f"{b}_{i}"]) for i in range(n)]


def test_sharded_train_step_matches_single_device(four_devices):
    res, arrs = four_devices
    assert res["n_devices"] == 4
    # the drawn batch is split over the 4 devices, state replicated, gradients all-reduced
    # one trace each, in call order: the single-device step's batch, then the mesh step's
    assert res["batch_devices"] == [1, 4]
    assert res["batch_sharding"][1]  # == NamedSharding(mesh, P("data"))
    assert res["state_devices"] == [4] and res["state_specs"] == ["()"]
    assert res["all_reduce"] >= 1
    np.testing.assert_allclose(*res["losses"], **TRAIN_TOL)
    pairs = _pairs(arrs, "step1", "step4")
    assert len(pairs) == 7  # l1 kernel, bn scale/bias, l2 kernel/bias, bn mean/var
    for a, b in pairs:
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(b, a, **TRAIN_TOL)
    assert res["param_change"] > 1e-3  # training moved the parameters


def test_sharded_train_loop_with_resume_matches_single_device(four_devices):
    res, arrs = four_devices
    assert res["loop_devices"] == [4]
    assert res["train_config"]["data_parallel_devices"] == 4
    pairs = _pairs(arrs, "loop1", "loop4")
    assert len(pairs) == 7
    for a, b in pairs:
        np.testing.assert_allclose(b, a, **TRAIN_TOL)


def test_mesh_errors(four_devices):
    errs = four_devices[0]["errors"]
    assert "not a multiple" in errs["batch_size"]
    assert "not a multiple" in errs["loop_batch_size"]
    assert "not a multiple" in errs["shard_batch"]
    assert "batched state" in errs["unbatched"]
    assert "action must have shape" in errs["actions"]


def test_sharded_rollout_matches_unsharded(four_devices):
    res, arrs = four_devices
    assert res["rollout_devices"] == [4] and res["rollout_specs"] == ["('data',)"]
    assert res["rollout_cache"] == 1  # B=6 (padded) and B=8 share one compiled program
    assert res["particles_moved"] > 1e-4  # the action did something
    n = res["n_leaves"]
    for i in range(n):
        ref, sh8, sh6 = arrs[f"ref_{i}"], arrs[f"sh8_{i}"], arrs[f"sh6_{i}"]
        assert sh8.shape == ref.shape and sh6.shape == (6,) + ref.shape[1:]
        if ref.dtype.kind == "f":
            assert np.all(np.isfinite(ref))
        np.testing.assert_allclose(sh8, ref, atol=SIM_ATOL, rtol=0)
        np.testing.assert_allclose(sh6, ref[:6], atol=SIM_ATOL, rtol=0)


# --- in this process (one CPU device) ----------------------------------------------------------


class _Reg(nnx.Module):
    def __init__(self, seed: int = 0):
        self.config = {"seed": seed}
        rngs = nnx.Rngs(seed)
        self.l1 = nnx.Linear(3, 8, rngs=rngs)
        self.l2 = nnx.Linear(8, 1, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.tanh(self.l1(x)))


def _reg_loss(model, batch, key):
    mse = jnp.mean((model(batch["x"])[:, 0] - batch["y"]) ** 2)
    return mse, {}


def test_one_device_mesh_is_the_single_device_step():
    x = np.asarray(jax.random.normal(jax.random.key(3), (32, 3)))
    data = {"x": x, "y": x[:, 0] - x[:, 1]}
    kw = dict(steps=4, batch_size=8, progress=False)
    a = train(_Reg(), _reg_loss, data, **kw)
    b = train(_Reg(), _reg_loss, data, mesh=parallel.make_mesh(1), **kw)
    la, lb = jax.tree.leaves(nnx.state(a)), jax.tree.leaves(nnx.state(b))
    assert len(la) == 4
    for u, v in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=1e-6, atol=1e-7)
    assert not np.allclose(np.asarray(la[0]), np.asarray(jax.tree.leaves(nnx.state(_Reg()))[0]))


def test_make_mesh_pad_batch_and_placement():
    mesh = parallel.make_mesh()
    assert mesh.axis_names == ("data",) and mesh.size == jax.device_count()
    with pytest.raises(ValueError, match="available"):
        parallel.make_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="empty"):
        parallel.make_mesh([])
    with pytest.raises(ValueError, match="axis"):
        parallel.make_mesh(axis="")
    tree = {"a": np.arange(5.0), "b": np.arange(10).reshape(5, 2)}
    padded, n = parallel.pad_batch(tree, 4)
    assert n == 5
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(padded["b"][-3:], [[8, 9]] * 3)
    same, n = parallel.pad_batch(tree, 5)
    assert n == 5 and same is tree
    with pytest.raises(ValueError, match="common"):
        parallel.pad_batch({"a": np.zeros(3), "b": np.zeros(4)}, 2)
    s = parallel.shard_batch(padded, mesh)
    assert tuple(s["a"].sharding.spec) == ("data",)
    r = parallel.replicate(tree, mesh)
    assert tuple(r["b"].sharding.spec) == ()
    np.testing.assert_array_equal(np.asarray(r["b"]), tree["b"])
