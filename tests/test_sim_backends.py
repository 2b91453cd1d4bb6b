"""MuJoCo C backend (mujoco.rollout, float64): batched stability, rollout outputs, validation.
MJX-vs-C agreement lives in test_sim_env.py (it reuses the compiled MJX runs)."""

import jax
import numpy as np
import pytest

from diffdef_jax.sim import build_scene, env
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import RetractionExpert
from diffdef_jax.sim.tasks import packaging, retraction

#: The paper's tissue sizes (configs/tasks/retraction.gin): a diameter per context.
SIZES = retraction.RetractionRanges(diameter=(0.01, 0.07))
#: Its thickness law, max(6 mm, 0.12 D).
SIZES_THICKNESS = (0.0, 1.0)


@pytest.fixture(scope="module")
def sims():
    out = {}
    for name, task, mod, cfg in (
            ("retraction", "retraction", retraction, None),
            ("retraction_sizes", "retraction", retraction, retraction.TissueConfig(ranges=SIZES)),
            ("retraction_sizes_thickness", "retraction", retraction,
             retraction.TissueConfig(ranges=SIZES, thickness_power=SIZES_THICKNESS)),
            ("packaging", "packaging", packaging, None)):
        sc = build_scene(task, cfg)
        out[name] = (sc, mod, Simulator(sc, "c", nthread=2))
    yield out
    for _, _, sim in out.values():
        sim.close()


@pytest.mark.parametrize("task", ["retraction", "retraction_sizes", "retraction_sizes_thickness",
                                  "packaging"])
@pytest.mark.parametrize("B", [100, pytest.param(1000, marks=pytest.mark.slow)])
def test_c_stable_over_many_contexts(sims, task, B):
    sc, mod, sim = sims[task]
    _check_stable_over_contexts(sc, mod, sim, B)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["retraction", "retraction_sizes", "packaging"])
def test_mjx_stable_over_1000_contexts(sims, task):
    """MJX (float32) over 1000 random contexts: minutes on a CPU, seconds on a GPU
    (retraction_sizes: diameters 1-7 cm in one batch; measured stable: results/README.md,
    "Speed benchmarks")."""
    sc, mod, _ = sims[task]
    _check_stable_over_contexts(sc, mod, Simulator(sc, "mjx"), 1000, f32=True)


def _check_stable_over_contexts(sc, mod, sim, B, f32=False):
    ctx = jax.vmap(lambda k: mod.sample_context(k, sc.cfg))(jax.random.split(jax.random.key(7), B))
    s = sim.reset(ctx)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.02, 0.02, (B, 3, sc.num_grippers, 6)).astype(np.float32)
    acts[..., 3:] *= 20  # rotations up to 0.4 rad
    if sc.task.name == "packaging":
        acts[..., 2] = np.abs(acts[..., 2])  # do not push the pillow into the floor
    if sc.task.name == "retraction":  # a quarter folds straight along the tool axis, into it
        ex, q = RetractionExpert(), slice(0, B // 4)
        c4 = jax.tree.map(lambda x: np.asarray(x)[q], ctx)
        acts[q] = 0.5 * (ex.actions(sim, c4, 0, 0) + ex.actions(sim, c4, 1, 0))
    s2, out = sim.rollout(s, acts)
    s, s2, out = jax.tree.map(np.asarray, (s, s2, out))
    assert out.particles.shape == (B, 3, sc.num_particles, 3)
    assert out.gripper_pos.shape == (B, 3, sc.num_grippers, 3)
    assert out.gripper_quat.shape == (B, 3, sc.num_grippers, 4)
    assert out.tool_contact.shape == (B, 3) and out.tool_contact.dtype == bool
    print(f"{sc.task.name} B={B}: unstable {int(s2.unstable.sum())}, peak |qvel| max "
          f"{out.peak_speed.max():.3f} m/s, tool contact in {out.tool_contact.any(1).mean():.2f}"
          + (f", diameters {np.min(s.context.diameter):.4f}-{np.max(s.context.diameter):.4f} m"
             if hasattr(s.context, "diameter") else ""))
    for st in (s, s2):
        assert np.all(np.isfinite(st.qpos)) and not st.unstable.any()
    assert out.peak_speed.max() < 3.0
    tol = 1e-5 if f32 else 1e-9
    np.testing.assert_allclose(np.linalg.norm(s2.gripper_quat, axis=-1), 1.0, atol=tol)
    np.testing.assert_array_equal(s2.step, 3)
    # gripper targets compose: final position = start + sum of translations
    np.testing.assert_allclose(s2.gripper_pos, s.gripper_pos + acts[:, :, :, :3].sum(1),
                               atol=100 * tol)
    if sc.task.name == "retraction":
        rest = np.broadcast_to(sc.rest_positions(s.context, np), s2.particles.shape)
        np.testing.assert_allclose(s2.particles[:, sc.anchored], rest[:, sc.anchored], atol=tol)
        assert out.tool_contact.any() and not out.tool_contact.all()  # some do, some don't


def test_c_unbatched_and_step_equals_rollout(sims):
    sc, mod, sim = sims["retraction"]
    s = sim.reset(retraction.default_context(sc.cfg))
    assert s.particles.shape == (sc.num_particles, 3) and s.qpos.ndim == 1
    a = np.array([[[0.0, -0.01, 0.01, 0.2, 0, 0]], [[0.01, 0, 0, 0, 0, -0.3]]], np.float32)
    s_seq = sim.step(sim.step(s, a[0]), a[1])
    s_roll, out = sim.rollout(s, a)
    np.testing.assert_allclose(s_seq.particles, s_roll.particles, atol=1e-12)
    np.testing.assert_allclose(out.particles[-1], s_roll.particles, atol=0)
    # rotation is about the gripper position: position unaffected by the rotation part
    np.testing.assert_allclose(s_roll.gripper_pos[0], s.gripper_pos[0] + [0.01, -0.01, 0.01],
                               atol=1e-9)


def test_c_release_drops_pillow(sims):
    sc, mod, sim = sims["packaging"]
    s = sim.reset(packaging.default_context())
    up = sim.step(s, np.array([[0, 0, 0.03, 0, 0, 0]] * 2, np.float32))
    assert up.particles[:, 2].min() > s.particles[:, 2].min() + 0.01  # lifted off the floor
    down = sim.release(up)
    assert not down.eq_active[sc.grasp_eq_ids.ravel()].any()
    down = sim.release(down)
    assert down.particles[:, 2].mean() < up.particles[:, 2].mean() - 0.01


def test_backend_validation(sims):
    sc, mod, sim = sims["retraction"]
    with pytest.raises(ValueError, match="unknown backend"):
        Simulator(sc, "warp")
    s = sim.reset(retraction.default_context(sc.cfg))
    with pytest.raises(ValueError, match="shape"):
        sim.step(s, np.zeros((2, 6), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        sim.step(s, np.array([[np.nan] * 6], np.float32))
    with pytest.raises(ValueError, match="PackagingContext|RetractionContext"):
        sim.reset(packaging.default_context())
    with pytest.raises(ValueError, match="State"):
        env.step(sc, {"qpos": 0}, np.zeros((1, 6), np.float32))
