"""Fault suite (issue 7), simulator and checkpoint part.

* Fuzz (hypothesis, derandomized) of the simulator's public entry points -- ``Simulator.reset``
  / ``step`` / ``rollout`` on both backends ("c" and "mjx") and ``build_scene`` -- with malformed
  actions, states, contexts and scene configurations: the only error allowed is a ``ValueError``
  whose message names the bad input, raised on the host before JAX or MuJoCo see it.
* Unstable physics (an absurd but finite action, a state with a huge or NaN velocity) is flagged
  ``unstable`` for that environment only: the other environments of the batch get exactly the
  results of a batch without it.
* Checkpoint loading (``diffdef_jax.sampling.load_model``, ``diffdef_jax.train.checkpoint``): a
  directory with random bytes in place of the checkpoint files, truncated / deleted / flipped
  files, a missing or corrupt ``model_config.json``, a step that was never saved, a checkpoint of
  another model: ``ValueError`` (or ``FileNotFoundError``) with a clear message -- never wrong
  parameters. One flipped bit in each file of a checkpoint in turn is caught by its SHA-256
  digest; resuming training skips a corrupt, truncated or digest-less newest checkpoint and
  continues bit-exactly from the previous one.

One tiny scene (3x3x2 tissue, 5-step actions and settle) is compiled once per module: every MJX
call uses the same batch size (3) and one action, so reset and step share one program.
"""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diffdef_jax import sampling
from diffdef_jax.sim import PillowConfig, TissueConfig, build_scene
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.tasks import packaging, retraction
from diffdef_jax.train import checkpoint
from diffdef_jax.train.loop import train

B = 3
FUZZ = settings(max_examples=6, deadline=None, derandomize=True,  # per kind
                suppress_health_check=[HealthCheck.function_scoped_fixture])
TINY_TISSUE = TissueConfig(spacing=0.025, steps_per_action=5, settle_steps=5)  # 10 particles


# ------------------------------------------------------------------------ the simulator

@pytest.fixture(scope="module")
def scene():
    return build_scene("retraction", TINY_TISSUE)


@pytest.fixture(scope="module")
def pillow():  # validation only: never simulated, so never compiled
    return build_scene("packaging", PillowConfig(nx=3, ny=3, nz=2, steps_per_action=5,
                                                 settle_steps=5))


@pytest.fixture(scope="module")
def contexts(scene):
    return jax.vmap(lambda k: retraction.sample_context(k, scene.cfg))(
        jax.random.split(jax.random.key(0), B))


@pytest.fixture(scope="module")
def sims(scene, contexts):
    """Both backends on the same scene, each with a settled batch of B states (numpy)."""
    out = {}
    for be in ("c", "mjx"):
        sim = Simulator(scene, "c", nthread=2) if be == "c" else Simulator(scene, "mjx")
        out[be] = (sim, jax.device_get(sim.reset(contexts)))
    yield out
    out["c"][0].close()


def _good_actions(scene, seq: bool):
    a = np.zeros((B, 1, scene.num_grippers, 6), np.float32)
    a[..., 2] = 0.01  # lift 1 cm
    return a if seq else a[:, 0]


ACTION_KINDS = ["rank", "shape", "nan", "inf", "too_big", "strings", "objects", "complex", "bool",
                "none", "ragged", "dict", "no_actions"]


@st.composite
def malformed_actions(draw, kind: str, G: int, seq: bool):
    """Actions of ``kind`` that are NOT a finite real ``(B, [A,] G, 6)`` array."""
    good = (B, 1, G, 6) if seq else (B, G, 6)
    if kind == "rank":
        return np.zeros(draw(st.sampled_from([good[1:], good + (1,), (6,), ()])), np.float32)
    if kind == "shape":
        i = draw(st.sampled_from([0, len(good) - 2, len(good) - 1]))
        bad = list(good)
        bad[i] = draw(st.sampled_from([n for n in (1, 2, 4, 5, 7) if n != good[i]]))
        return np.zeros(bad, np.float32)
    if kind == "no_actions":
        return np.zeros((B, 0, G, 6), np.float32)
    a = np.zeros(good, np.float32)
    idx = draw(st.integers(0, a.size - 1))
    if kind in ("nan", "inf", "too_big"):
        a = a.astype(np.float64)
        a.flat[idx] = {"nan": np.nan, "inf": draw(st.sampled_from([np.inf, -np.inf])),
                       "too_big": 1e300}[kind]  # 1e300 overflows float32 -> inf
        return a
    if kind == "strings":
        return np.full(good, draw(st.sampled_from(["x", "0.1", ""])))
    if kind == "objects":
        o = np.empty(good, object)
        o[...] = 0.0
        o.flat[idx] = draw(st.sampled_from([None, object(), "a"]))
        return o
    if kind == "complex":
        return np.zeros(good, draw(st.sampled_from([np.complex64, np.complex128]))) + 1j
    if kind == "bool":
        return np.zeros(good, bool)
    if kind == "ragged":
        return [[[0.0] * 6] * G, [[0.0] * draw(st.integers(1, 5))] * G, [[0.0] * 6]]
    if kind == "dict":
        return {"action": np.zeros(good)}
    assert kind == "none"
    return None


@pytest.mark.parametrize("kind", ACTION_KINDS)
@FUZZ
@given(data=st.data(), backend=st.sampled_from(["c", "mjx"]), seq=st.booleans())
def test_step_and_rollout_reject_malformed_actions(sims, scene, kind, data, backend, seq):
    sim, s0 = sims[backend]
    seq = seq or kind == "no_actions"
    bad = data.draw(malformed_actions(kind, scene.num_grippers, seq), label="action")
    with pytest.raises(ValueError, match="action"):
        (sim.rollout if seq else sim.step)(s0, bad)


FIELD_KINDS = ["shape", "nan", "inf", "strings", "objects", "complex", "none", "batch_mismatch"]


def _ctx_field_case(draw, ctx, fields: dict[str, int], kind: str):
    name = draw(st.sampled_from(sorted(fields)))  # a composite's draw takes no label
    a = np.array(getattr(ctx, name), np.float64)
    if kind == "shape":
        bad = np.zeros(a.shape[:-1] + (fields[name] + draw(st.sampled_from([-1, 1, 3])),)) \
            if fields[name] else np.zeros(a.shape + (2,))
    elif kind in ("nan", "inf"):
        bad = a.copy()
        bad.flat[draw(st.integers(0, a.size - 1))] = np.nan if kind == "nan" else np.inf
    elif kind == "strings":
        bad = np.full(a.shape, "x")
    elif kind == "objects":
        bad = np.empty(a.shape, object)
        bad[...] = None
    elif kind == "complex":
        bad = a.astype(np.complex128)
    elif kind == "none":
        bad = None
    else:  # one field with a different batch size than the others
        assert kind == "batch_mismatch"
        bad = np.concatenate([a, a[:1]])
    return ctx.replace(**{name: bad})


@st.composite
def malformed_retraction_contexts(draw, kind: str, ctx, scene):
    if kind in FIELD_KINDS:
        return _ctx_field_case(draw, ctx, dict(tool_pos=3, tool_quat=4, plane_point=3,
                                               plane_normal=3, diameter=0), kind)
    if kind == "quat_zero":
        return ctx.replace(tool_quat=jnp.zeros((B, 4)))
    if kind == "normal_not_unit":
        return ctx.replace(plane_normal=ctx.plane_normal * draw(st.sampled_from([0.0, 2.0])))
    if kind == "two_batch_dims":
        return jax.tree.map(lambda x: jnp.stack([x, x]), ctx)
    if kind == "wrong_type":
        return draw(st.sampled_from([None, {"tool_pos": ctx.tool_pos},
                                     packaging.default_context()]))
    assert kind == "tool_in_tissue"  # the tool capsule through a particle of the resting tissue
    p = scene.rest_pos[draw(st.integers(0, scene.num_particles - 1))]
    return ctx.replace(tool_pos=jnp.asarray(ctx.tool_pos).at[0].set(p))


@pytest.mark.parametrize("kind", FIELD_KINDS + ["quat_zero", "normal_not_unit", "two_batch_dims",
                                                "wrong_type", "tool_in_tissue"])
@FUZZ
@given(data=st.data(), backend=st.sampled_from(["c", "mjx"]))
def test_reset_rejects_malformed_retraction_contexts(sims, scene, contexts, kind, data, backend):
    sim, _ = sims[backend]
    bad = data.draw(malformed_retraction_contexts(kind, contexts, scene), label="context")
    with pytest.raises(ValueError, match="(?i)context"):
        sim.reset(bad)


@pytest.fixture(scope="module")
def pillow_contexts(pillow):
    return jax.vmap(lambda k: packaging.sample_context(k, pillow.cfg))(
        jax.random.split(jax.random.key(1), B))


@pytest.mark.parametrize("kind", FIELD_KINDS + ["box_on_pillow"])
@FUZZ
@given(data=st.data())
def test_packaging_contexts_validated_before_simulation(pillow, pillow_contexts, kind, data):
    from diffdef_jax.sim import env

    ctx = pillow_contexts
    if kind in FIELD_KINDS:
        bad = _ctx_field_case(data.draw, ctx, dict(box_pos=3, box_yaw=0, goal_yaw=4,
                                                   pillow_scale=2), kind)
    else:  # the box placed on the pillow's start position
        x = data.draw(st.floats(-0.05, 0.05), label="x")
        bad = ctx.replace(box_pos=jnp.asarray(ctx.box_pos).at[0].set(jnp.asarray([x, 0.0, 0.0])))
    with pytest.raises(ValueError, match="(?i)context|box_"):
        env.validate_context(pillow, bad)  # what reset runs first on either backend


STATE_KINDS = ["not_a_state", "qpos_shape", "qvel_shape", "mocap_shape", "strings", "objects",
               "other_scene", "batch_mismatch"]


@st.composite
def malformed_states(draw, kind: str, s0, scene, pillow_state):
    if kind == "not_a_state":
        return draw(st.sampled_from([None, {"qpos": s0.qpos}, s0.qpos]))
    if kind == "qpos_shape":
        return s0.replace(qpos=np.zeros((B, scene.mj_model.nq + draw(st.sampled_from([-1, 1])))))
    if kind == "qvel_shape":
        nv = draw(st.sampled_from([1, scene.mj_model.nv - 1]))
        return s0.replace(qvel=np.zeros((B, nv)))
    if kind == "mocap_shape":
        return s0.replace(mocap_pos=np.zeros((B, scene.mj_model.nmocap + 1, 3)))
    if kind == "strings":
        name = draw(st.sampled_from(["qpos", "qvel", "mocap_quat", "time"]))
        return s0.replace(**{name: np.full(np.shape(getattr(s0, name)), "x")})
    if kind == "objects":
        name = draw(st.sampled_from(["qvel", "gripper_pos", "eq_active"]))
        o = np.empty(np.shape(getattr(s0, name)), object)
        o[...] = None
        return s0.replace(**{name: o})
    if kind == "other_scene":
        return pillow_state
    assert kind == "batch_mismatch"
    name = draw(st.sampled_from(["qvel", "time", "unstable", "gripper_quat"]))
    return s0.replace(**{name: np.asarray(getattr(s0, name))[:2]})


@pytest.fixture(scope="module")
def pillow_state(pillow):
    from diffdef_jax.sim import env

    return env.initial_state(pillow, packaging.default_context(), xp=np)


@pytest.mark.parametrize("kind", STATE_KINDS)
@FUZZ
@given(data=st.data(), backend=st.sampled_from(["c", "mjx"]), seq=st.booleans())
def test_step_and_rollout_reject_malformed_states(sims, scene, pillow_state, kind, data, backend,
                                                  seq):
    sim, s0 = sims[backend]
    bad = data.draw(malformed_states(kind, s0, scene, pillow_state), label="state")
    with pytest.raises(ValueError, match="(?i)state"):
        (sim.rollout if seq else sim.step)(bad, _good_actions(scene, seq))


_TISSUE_FIELDS = ["diameter", "spacing", "layers", "thickness", "height", "mass", "radius_frac",
                  "anchor_frac", "tool_radius", "tool_half_length", "steps_per_action",
                  "settle_steps"]


@pytest.mark.parametrize("name", _TISSUE_FIELDS)
@FUZZ
@given(value=st.sampled_from([0, -1, -0.5, float("nan"), float("inf"), "x", None, True]))
def test_impossible_scene_configs_name_the_field(name, value):
    """Tissue size 0 (or negative, NaN, a string...) is rejected before a model is built."""
    import dataclasses

    if name == "settle_steps" and value == 0:
        value = 7  # 0 is allowed (no settling); 7 is not a multiple of steps_per_action
    cfg = dataclasses.replace(TissueConfig(), **{name: value})
    with pytest.raises(ValueError, match=name):
        build_scene("retraction", cfg)


# ------------------------------------------------------------------------ unstable physics

def _run(sim, state, actions, seq):
    if seq:
        s, out = sim.rollout(state, actions)
        return jax.device_get(s), jax.device_get(out)
    return jax.device_get(sim.step(state, actions)), None


def _assert_others_untouched(res, base, bad_env: int):
    ok = [i for i in range(B) if i != bad_env]
    for f in ("qpos", "qvel", "particles", "peak_speed", "tool_contact", "unstable", "time"):
        np.testing.assert_array_equal(np.asarray(getattr(res, f))[ok],
                                      np.asarray(getattr(base, f))[ok], err_msg=f)


def _inject(kind, scene, s0, a):
    s, a = jax.tree.map(np.array, s0), a.copy()
    if kind == "absurd_action":
        a[0, ..., :3] = 1e6  # 1000 km in one 10 ms action: finite, so accepted, and explosive
    elif kind == "absurd_action_huge":
        a[0, ..., :3] = 1e30
    elif kind == "huge_qvel":
        s = s.replace(qvel=s.qvel.copy())
        s.qvel[0] = 1e3
    elif kind == "nan_qvel":
        s = s.replace(qvel=s.qvel.copy())
        s.qvel[0, 0] = np.nan
    return s, a


@pytest.mark.parametrize("backend,kind", [
    ("c", "absurd_action"), ("mjx", "absurd_action"),
    ("c", "huge_qvel"), ("mjx", "huge_qvel"),
    # MuJoCo C resets a diverged MjData to qpos0 / time 0 (mj_checkAcc / mj_checkVel); the
    # C backend detects the reset from the time column and flags the env
    ("c", "absurd_action_huge"), ("mjx", "absurd_action_huge"),
    ("c", "nan_qvel"), ("mjx", "nan_qvel"),
])
def test_unstable_env_is_flagged_and_does_not_poison_the_batch(sims, scene, backend, kind,
                                                              tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo C writes its instability warnings to ./MUJOCO_LOG.TXT
    sim, s0 = sims[backend]
    for seq in (False, True):
        a = _good_actions(scene, seq)
        base, base_out = _run(sim, s0, a, seq)
        assert not np.any(base.unstable) and np.all(np.isfinite(base.qpos))
        bad_s, bad_a = _inject(kind, scene, s0, a)
        res, out = _run(sim, bad_s, bad_a, seq)
        np.testing.assert_array_equal(res.unstable, [True, False, False])
        _assert_others_untouched(res, base, bad_env=0)
        if seq:  # per-action outputs flag it too, and the others' outputs are unchanged
            np.testing.assert_array_equal(out.unstable[:, -1], [True, False, False])
            for f in ("particles", "peak_speed", "unstable", "tool_contact"):
                np.testing.assert_array_equal(np.asarray(getattr(out, f))[1:],
                                              np.asarray(getattr(base_out, f))[1:], err_msg=f)
    # sticky: a following benign step keeps env 0 flagged
    again = jax.device_get(sim.step(res, _good_actions(scene, False)))
    assert bool(again.unstable[0])


# ------------------------------------------------------------------------ checkpoints

class TinyNet(nnx.Module):
    """A small NNX model with a ``config`` dict, so ``load_model`` can rebuild it."""

    def __init__(self, hidden: int = 8, seed: int = 0):
        self.config = {"hidden": hidden, "seed": seed}
        rngs = nnx.Rngs(seed)
        self.l1 = nnx.Linear(3, hidden, rngs=rngs)
        self.l2 = nnx.Linear(hidden, 1, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.relu(self.l1(x)))


class OtherNet(nnx.Module):
    """Another model (other layer names and shapes): a checkpoint of TinyNet is foreign to it."""

    def __init__(self):
        self.config = {}
        self.dense = nnx.Linear(3, 4, rngs=nnx.Rngs(0))

    def __call__(self, x):
        return self.dense(x)


def _loss(model, batch, key):
    mse = jnp.mean((model(batch["x"])[:, 0] - batch["y"]) ** 2)
    return mse, {"mse": mse}


def _params(model):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model))]


def _data():
    x = np.asarray(jax.random.normal(jax.random.key(0), (16, 3)))
    return {"x": x, "y": x.sum(1)}


def _train(workdir, steps):
    return train(TinyNet(), _loss, _data(), steps=steps, batch_size=4, workdir=str(workdir),
                 checkpoint_every=2, progress=False, tensorboard=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A work directory with checkpoints at steps 2 and 4, and the trained parameters."""
    wd = tmp_path_factory.mktemp("ckpt") / "good"
    return wd, _params(_train(wd, 4))


def _copy(trained, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(trained[0], d)
    return d


def test_intact_checkpoint_loads_the_trained_parameters(trained):
    wd, params = trained
    for load in (sampling.load_model, checkpoint.load_model):
        for a, b in zip(params, _params(load(wd)), strict=True):
            np.testing.assert_array_equal(a, b)


def _corrupt(path, how: str, rng: np.random.Generator):
    raw = bytearray(path.read_bytes())
    if how == "random":
        path.write_bytes(rng.bytes(max(len(raw), 16)))
    elif how == "truncate":
        path.write_bytes(bytes(raw[: int(rng.integers(0, max(len(raw), 1)))]))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "delete":
        path.unlink()
    elif how == "flip":
        if raw:
            i = int(rng.integers(0, len(raw)))
            raw[i] ^= int(rng.integers(1, 256))
        path.write_bytes(bytes(raw))


@settings(max_examples=16, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_corrupted_checkpoint_files_never_load_wrong_parameters(trained, tmp_path_factory, data):
    """Any one file of the latest checkpoint (or model_config.json) randomised, truncated,
    emptied, deleted or bit-flipped: a clear ValueError. Never other numbers, never another
    error type (model_config.json is covered by the step's digest too)."""
    d = _copy(trained, tmp_path_factory.mktemp("fuzz"))
    files = sorted(p for p in (d / "checkpoints" / "4").rglob("*") if p.is_file())
    files.append(d / "model_config.json")
    path = data.draw(st.sampled_from(files), label="file")
    how = data.draw(st.sampled_from(["random", "truncate", "empty", "delete", "flip"]),
                    label="how")
    _corrupt(path, how, np.random.default_rng(data.draw(st.integers(0, 2**32 - 1))))
    try:
        model = sampling.load_model(d)
    except (ValueError, FileNotFoundError) as e:
        msg = str(e)
        assert str(d) in msg or "model_config" in msg, msg  # names what could not be read
        assert len(msg) < 1200 and "\n" not in msg, msg  # one line, no TensorStore spec dumps
        return
    # every checkpoint file and model_config.json are covered by the digest
    raise AssertionError(f"{how} of {path} went unnoticed ({type(model).__name__} loaded)")


def test_one_flipped_bit_in_each_checkpoint_file_is_caught(trained, tmp_path):
    """Flip one bit of each file of the latest checkpoint in turn (its digest file included):
    every load is a one-line CheckpointCorrupt naming the checkpoint and the file."""
    d = _copy(trained, tmp_path)
    step_dir = d / "checkpoints" / "4"
    files = sorted(p for p in step_dir.rglob("*") if p.is_file())
    assert (step_dir / checkpoint.DIGEST) in files and len(files) > 5
    rng = np.random.default_rng(7)
    for path in files:
        raw = path.read_bytes()
        flipped = bytearray(raw)
        i = int(rng.integers(0, len(raw)))
        flipped[i] ^= 1 << int(rng.integers(0, 8))
        path.write_bytes(bytes(flipped))
        with pytest.raises(checkpoint.CheckpointCorrupt) as info:
            sampling.load_model(d)
        msg = str(info.value)
        rel = path.relative_to(step_dir).as_posix()
        assert f"checkpoint {step_dir}" in msg and "\n" not in msg, msg
        # a flip inside the digest may hit a recorded hash: then the data file is named
        assert rel in msg or (path.name == checkpoint.DIGEST and "file " in msg), (rel, msg)
        path.write_bytes(raw)
    for a, b in zip(trained[1], _params(sampling.load_model(d)), strict=True):
        np.testing.assert_array_equal(a, b)  # restored files: verifies and loads again


def test_random_bytes_in_place_of_every_checkpoint_file(trained, tmp_path):
    d = _copy(trained, tmp_path)
    rng = np.random.default_rng(0)
    for p in (d / "checkpoints").rglob("*"):
        if p.is_file():
            _corrupt(p, "random", rng)
    with pytest.raises(ValueError, match=r"checkpoint .*/4: sha256sums.json is unreadable"):
        sampling.load_model(d)


def test_every_checkpoint_file_truncated(trained, tmp_path):
    d = _copy(trained, tmp_path)
    for p in (d / "checkpoints").rglob("*"):
        if p.is_file():
            p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"checkpoint .*/4: (sha256sums.json is unreadable|"
                       r"file .* is truncated)"):
        checkpoint.load_model(d)


def test_missing_pieces_and_unknown_steps(trained, tmp_path):
    d = _copy(trained, tmp_path)
    with pytest.raises(ValueError, match=r"no checkpoint of step 3 .*saved steps: \[2, 4\]"):
        sampling.load_model(d, step=3)
    for a, b in zip(trained[1], _params(sampling.load_model(d, step=4)), strict=True):
        np.testing.assert_array_equal(a, b)
    shutil.rmtree(d / "checkpoints" / "4" / "default")  # a step directory without its data
    with pytest.raises(ValueError, match=r"checkpoint .*/4: file default/.* is missing"):
        sampling.load_model(d)
    shutil.rmtree(d / "checkpoints")
    with pytest.raises(ValueError, match="no checkpoints in"):
        sampling.load_model(d)
    (d / "checkpoints").mkdir()
    with pytest.raises(ValueError, match="no checkpoint found"):
        sampling.load_model(d)
    (d / "model_config.json").unlink()
    with pytest.raises(ValueError, match="missing model_config.json"):
        sampling.load_model(d)
    with pytest.raises(ValueError, match="missing model_config.json"):
        sampling.load_model(tmp_path / "does-not-exist")


@pytest.mark.parametrize("config", [
    b"\x89\xfe\x00garbage",  # not UTF-8
    b'{"class": "test_faults_sim_ckpt.TinyNet"',  # truncated JSON
    b"[1, 2, 3]",  # JSON of the wrong kind
    b'{"class": "test_faults_sim_ckpt.TinyNet", "config": {"width": 8}}',  # unknown kwarg
    b'{"class": "os.system", "config": {"command": "echo pwned > /dev/null"}}',  # not a model
    b'{"class": "no.such.module.Model", "config": {}}',
])
def test_corrupt_or_foreign_model_config(trained, tmp_path, config):
    """Caught by the digest before anything is imported or built; in a workdir whose digests
    do not record it (written before they did), by the rebuild."""
    d = _copy(trained, tmp_path)
    (d / "model_config.json").write_bytes(config)
    with pytest.raises(checkpoint.CheckpointCorrupt,
                       match=r"model_config.json does not match the digest of checkpoint 4"):
        sampling.load_model(d)
    _forget_workdir_files(d)
    with pytest.raises(ValueError, match="model_config.json: cannot rebuild the model"):
        sampling.load_model(d)


def _forget_workdir_files(d):
    """Drop the work-directory records from every digest: a workdir written before they were
    recorded (legacy)."""
    for p in (d / "checkpoints").glob(f"*/{checkpoint.DIGEST}"):
        digest = json.loads(p.read_text())
        digest.pop(checkpoint.WORKDIR_FILES, None)
        p.write_text(json.dumps(digest))


def test_checkpoint_of_another_model_or_schema(trained, tmp_path):
    d = _copy(trained, tmp_path)
    # same class, other widths: every array has another shape (the digest names the file
    # first; without its record the restore fails on the shapes)
    (d / "model_config.json").write_text(json.dumps(
        {"class": "test_faults_sim_ckpt.TinyNet", "config": {"hidden": 16, "seed": 0}}))
    with pytest.raises(checkpoint.CheckpointCorrupt, match="model_config.json does not match"):
        sampling.load_model(d)
    _forget_workdir_files(d)
    with pytest.raises(ValueError, match="cannot restore checkpoint 4.*another model"):
        sampling.load_model(d)
    # another model class altogether (its arrays have other names: another state schema)
    (d / "model_config.json").write_text(json.dumps(
        {"class": "test_faults_sim_ckpt.OtherNet", "config": {}}))
    with pytest.raises(ValueError, match="cannot restore checkpoint 4"):
        checkpoint.load_model(d)
    # restoring onto a template of another model through the Checkpointer API
    from diffdef_jax.train.state import create_state, make_optimizer

    _, template = create_state(OtherNet(), make_optimizer(1))
    ck = checkpoint.Checkpointer(d, create=False)
    try:
        with pytest.raises(ValueError, match="cannot restore checkpoint 4"):
            ck.restore(template)
    finally:
        ck.close()


@pytest.fixture(scope="module")
def trained_6(tmp_path_factory):
    """An uninterrupted run to step 6 (checkpoints 2, 4, 6) and its parameters: what every
    resume to step 6 must reproduce (the lr schedule depends on the total step count)."""
    wd = tmp_path_factory.mktemp("ckpt6") / "run"
    return wd, _params(_train(wd, 6))


def _largest_file(step_dir):
    return max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("damage", ["flip", "truncate", "no_digest"])
def test_resume_skips_a_corrupt_newest_checkpoint(trained_6, tmp_path, capsys, damage):
    """Newest checkpoint with a flipped bit, truncated, or without its digest (a crash between
    orbax's commit and the digest): training names it, resumes from step 2, saves step 4 again
    and ends with exactly the parameters of an uninterrupted run."""
    d = _copy(trained_6, tmp_path)
    shutil.rmtree(d / "checkpoints" / "6")  # interrupted after step 4 was saved
    step4 = d / "checkpoints" / "4"
    if damage == "no_digest":
        (step4 / checkpoint.DIGEST).unlink()
    else:
        p = _largest_file(step4)
        raw = bytearray(p.read_bytes())
        if damage == "flip":
            raw[len(raw) // 2] ^= 0x10
        else:
            raw = raw[: len(raw) // 3]
        p.write_bytes(bytes(raw))
    capsys.readouterr()
    model = _train(d, 6)
    err = capsys.readouterr().err
    assert "skipping checkpoint 4:" in err and "resuming from checkpoint 2" in err, err
    for a, b in zip(trained_6[1], _params(model), strict=True):
        np.testing.assert_array_equal(a, b)
    assert (d / checkpoint.CORRUPT_DIR / "4").is_dir()  # kept for inspection, never read
    for step in ("4", "6"):
        assert checkpoint.verify_step(d / "checkpoints" / step)


def test_resuming_when_no_checkpoint_verifies_fails_clearly(trained, tmp_path):
    """Every checkpoint corrupt: ``train`` stops (it never silently restarts from step 0)."""
    d = _copy(trained, tmp_path)
    for step in ("2", "4"):
        p = _largest_file(d / "checkpoints" / step)
        p.write_bytes(p.read_bytes()[:-1])
    with pytest.raises(ValueError, match="no checkpoint in .* can be restored"):
        _train(d, 6)


def test_legacy_checkpoint_without_digest(trained, tmp_path, monkeypatch):
    """A step without a digest is refused, unless DIFFDEF_UNVERIFIED_CHECKPOINTS=1."""
    d = _copy(trained, tmp_path)
    for step in ("2", "4"):
        (d / "checkpoints" / step / checkpoint.DIGEST).unlink()
    with pytest.raises(checkpoint.CheckpointCorrupt, match="has no sha256sums.json"):
        sampling.load_model(d)
    monkeypatch.setenv(checkpoint.UNVERIFIED_ENV, "1")
    with pytest.warns(UserWarning, match="loaded unverified"):
        model = sampling.load_model(d)
    for a, b in zip(trained[1], _params(model), strict=True):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------ work-directory files

def test_every_step_digest_records_the_model_config(trained):
    wd = trained[0]
    for step in ("2", "4"):
        digest = json.loads((wd / "checkpoints" / step / checkpoint.DIGEST).read_text())
        rec = digest[checkpoint.WORKDIR_FILES]["model_config.json"]
        assert rec["sha256"] == checkpoint._sha256(wd / "model_config.json"), step
    assert checkpoint.verify_workdir_files(wd, 4) == ["model_config.json"]


@pytest.mark.parametrize("edit", ["same_shapes", "whitespace", "delete"])
def test_changed_model_config_is_named(trained, tmp_path, edit):
    """A config that still builds a model of the same shapes (a normalisation constant, here
    the init seed) loaded the checkpoint silently; now any change, even white space, is a
    one-line CheckpointCorrupt naming the file, from both load_model entry points."""
    d = _copy(trained, tmp_path)
    path = d / "model_config.json"
    spec = json.loads(path.read_text())
    if edit == "same_shapes":
        spec["config"]["seed"] = 1
        path.write_text(json.dumps(spec, indent=2, sort_keys=True) + "\n")
    elif edit == "whitespace":
        path.write_text(path.read_text() + "\n")
    else:
        path.unlink()
    for load in (sampling.load_model, checkpoint.load_model):
        with pytest.raises(ValueError) as info:
            load(d)
        msg = str(info.value)
        assert "model_config.json" in msg and "\n" not in msg, msg
        if edit != "delete":
            assert "does not match the digest of checkpoint 4" in msg, msg


def _prior():
    return {"weights": np.array([0.25, 0.75], np.float32),
            "means": np.zeros((2, 3), np.float32), "logvars": np.zeros((2, 3), np.float32)}


def test_latent_prior_is_sealed_into_the_newest_step(trained, tmp_path):
    from diffdef_jax.models import diffdef_sampling as ds

    d = _copy(trained, tmp_path)
    ds.save_latent_prior(d, _prior())
    assert checkpoint.is_sealed(d, ds.LATENT_PRIOR_FILE)
    digest = json.loads((d / "checkpoints" / "4" / checkpoint.DIGEST).read_text())
    assert set(digest[checkpoint.WORKDIR_FILES]) == {"model_config.json", "latent_prior.npz"}
    checkpoint.verify_step(d / "checkpoints" / "4")  # the step's own files still verify
    np.testing.assert_array_equal(ds.load_latent_prior(d)["weights"], [0.25, 0.75])
    sampling.load_model(d)  # verifies the recorded prior too
    # one flipped bit of the prior: named by load_latent_prior and by load_model
    p = d / ds.LATENT_PRIOR_FILE
    raw = bytearray(p.read_bytes())
    raw[-40] ^= 0x04
    p.write_bytes(bytes(raw))
    assert not checkpoint.is_sealed(d, ds.LATENT_PRIOR_FILE)
    for load in (ds.load_latent_prior, sampling.load_model):
        with pytest.raises(checkpoint.CheckpointCorrupt,
                           match=r"latent_prior.npz does not match the digest of checkpoint 4"):
            load(d)


def test_latent_prior_of_an_older_step_is_refused(trained, tmp_path):
    """Training went on past the step the prior was fitted to and did not fit it again (an
    interrupted run): the prior no longer belongs to the newest model."""
    from diffdef_jax.models import diffdef_sampling as ds

    d = _copy(trained, tmp_path)
    ds.save_latent_prior(d, _prior())  # sealed into step 4
    _train(d, 6)  # saves step 6, whose digest records only model_config.json
    with pytest.raises(checkpoint.CheckpointCorrupt,
                       match=r"latent_prior.npz belongs to checkpoint 4, not to the newest "
                       r"checkpoint 6"):
        ds.load_latent_prior(d)
    shutil.rmtree(d / "checkpoints" / "4")  # e.g. dropped by max_to_keep: still refused
    with pytest.raises(checkpoint.CheckpointCorrupt,
                       match=r"latent_prior.npz belongs to an older checkpoint, not to the "
                       r"newest checkpoint 6"):
        ds.load_latent_prior(d)
    ds.save_latent_prior(d, _prior())  # fitted again: sealed into step 6
    assert ds.load_latent_prior(d) is not None


def test_legacy_workdir_without_records_still_loads(trained, tmp_path):
    from diffdef_jax.models import diffdef_sampling as ds

    d = _copy(trained, tmp_path)
    ds.save_latent_prior(d, _prior())
    _forget_workdir_files(d)
    assert checkpoint.verify_workdir_files(d, 4) == []
    for a, b in zip(trained[1], _params(sampling.load_model(d)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert ds.load_latent_prior(d) is not None


# ------------------------------------------------------------------------ resume records the truth

def _snapshot(d):
    return {p.relative_to(d).as_posix(): p.read_bytes()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("change, key", [
    ({"batch_size": 8}, "batch_size"), ({"seed": 3}, "seed"), ({"lr_init": 1e-3}, "lr_init"),
    ({"data": "fewer"}, "dataset_size"),
])
def test_resume_with_other_settings_is_refused(trained, tmp_path, change, key):
    """Resuming with another batch size, seed, learning rate or dataset continued silently and
    recorded only the new value: now a one-line ValueError before anything is written."""
    d = _copy(trained, tmp_path)
    before = _snapshot(d)
    data = _data()
    kw = dict(steps=6, batch_size=4, workdir=str(d), checkpoint_every=2, progress=False,
              tensorboard=False)
    if "data" in change:
        data = {k: v[:12] for k, v in data.items()}
    else:
        kw.update(change)
    with pytest.raises(ValueError, match=rf"resuming at step 4 with {key} = .*, but it was "
                       rf"trained with {key} = .*train_config.json") as info:
        train(TinyNet(), _loss, data, **kw)
    assert "\n" not in str(info.value).split("\n  In call to configurable")[0]  # gin's note
    assert _snapshot(d) == before


def test_workdir_past_the_steps_is_refused_and_kept(trained, tmp_path):
    from diffdef_jax.train.loop import TrainedPast

    d = _copy(trained, tmp_path)
    before = _snapshot(d)
    with pytest.raises(TrainedPast, match=r"already at step 4, past the 3 steps asked for: "
                       r"nothing was changed"):
        _train(d, 3)
    assert _snapshot(d) == before


def test_resume_to_more_steps_records_the_earlier_plan(trained_6, tmp_path):
    """4 steps, then resumed to 6: train_config.json says 6 steps and keeps the 4-step plan it
    resumed from (its lr decay ran over 4 steps until then); a fresh run has no such entry."""
    d = tmp_path / "run"
    _train(d, 4)
    fresh = json.loads((d / "train_config.json").read_text())
    assert "resumed" not in fresh and fresh["steps"] == 4
    _train(d, 6)
    cfg = json.loads((d / "train_config.json").read_text())
    assert cfg["steps"] == 6 and cfg["lr_decay_steps"] == 6
    assert cfg["resumed"] == [{"at_step": 4, "steps": 4, "lr_decay_steps": 4}]
    assert json.loads((trained_6[0] / "train_config.json").read_text()).get("resumed") is None
