"""Closed-loop servo: API contract, context rebuilding, config checks, unstable exclusion,
and (slow) the one-jitted-program MJX servo against the C-backend loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax.eval import servo as S
from diffdef_jax.models.deformernet import DeformerNet
from diffdef_jax.sim import build_scene, tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.observe import ObsConfig, observe_batch

OBS = ObsConfig(num_points=64, subdiv=2)
TINY = dict(hidden=(32, 16), num_points=(32, 8), num_neighbors=(8, 8), mlps=((16,), (16,)),
            global_mlp=(32,), translation_gain=10.0)


@pytest.mark.parametrize("task", ["retraction", "packaging"])
def test_context_from_params_roundtrip(task):
    ctx = jax.vmap(tasks.get(task).sample_context)(jax.random.split(jax.random.key(0), 3))
    vec, _ = tasks.get(task).context_vector(ctx)
    back = tasks.get(task).context_from_vector(vec)
    assert type(back) is type(ctx)
    for a, b in zip(jax.tree.leaves(ctx), jax.tree.leaves(back), strict=True):
        np.testing.assert_allclose(np.asarray(a), b, atol=1e-7)
    late = sum(int(np.prod(np.shape(getattr(ctx, name))[1:]))  # columns an older vector
               for name, _ in tasks.get(task).late_context_fields)  # may lack
    with pytest.raises(ValueError, match="context_params"):
        tasks.get(task).context_from_vector(vec[:, : -1 - late])


def test_config_resolution_and_validation():
    r = S.ServoConfig().resolved("retraction")
    assert r.max_plans == 6 and r.release_at_end is False and r.obs.num_points == 512
    p = S.ServoConfig().resolved("packaging")
    assert p.max_plans == 10 and p.release_at_end is True
    assert np.isclose(r.max_rotation_deg, 30.0) and np.isclose(r.stop_translation, 0.003)
    with pytest.raises(ValueError, match="max_plans"):
        S.ServoConfig(max_plans=0).resolved("retraction")
    with pytest.raises(ValueError, match="stop_translation"):
        S.ServoConfig(stop_translation=-1.0).resolved("retraction")
    with pytest.raises(ValueError, match="max_translation"):
        S.ServoConfig(max_translation=float("nan")).resolved("retraction")


def test_cap_action_shortens_long_plans_only():
    """A plan moving its farther gripper 5 cm is scaled to 2 cm, rotations by the same factor
    (its direction kept); a 1 cm plan and a disabled cap leave the action as it was."""
    act = np.array([[[0.03, 0.0, 0.04, 0.1, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0, 0.2, 0.0]],
                    [[0.006, 0.008, 0.0, 0.05, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]],
                   np.float32)  # (B=2, G=2, 6): env 0 moves 5 cm, env 1 1 cm
    out = np.asarray(S.cap_action(act, 0.02))
    np.testing.assert_allclose(out[0], act[0] * 0.4, rtol=1e-6)
    assert np.isclose(np.linalg.norm(out[0, :, :3], axis=-1).max(), 0.02)
    np.testing.assert_array_equal(out[1], act[1])
    np.testing.assert_array_equal(np.asarray(S.cap_action(act, 0.0)), act)
    np.testing.assert_allclose(S.cap_action(act, 0.02, xp=np), out, rtol=1e-6)


def test_summarize_excludes_unstable():
    res = {
        "unstable": np.array([False, True, False]),
        "initial_chamfer": np.array([4.0, 1.0, 2.0]),
        "final_chamfer": np.array([1.0, np.nan, 1.0]),
        "final_task_fraction": np.array([1.0, 0.0, 0.5]),
        "any_contact": np.array([True, True, False]),
        "num_plans": np.array([2, 6, 4]),
    }
    s = S.summarize(res)
    assert s["num_envs"] == 3 and s["num_stable"] == 2 and s["num_unstable"] == 1
    assert s["initial_chamfer"] == 3.0 and s["final_chamfer"] == 1.0
    assert s["chamfer_ratio"] == pytest.approx((0.25 + 0.5) / 2)
    assert s["task_fraction"] == 0.75 and s["collision_rate"] == 0.5 and s["num_plans"] == 3.0


@pytest.fixture(scope="module")
def retraction_setup():
    scene = build_scene("retraction")
    sim = Simulator(scene, "c")
    ctx = jax.vmap(tasks.get("retraction").sample_context)(
        jax.random.split(jax.random.key(4), 2))
    start = sim.reset(ctx)
    yield scene, sim, ctx, start, DeformerNet(**TINY)
    sim.close()


def test_servo_rejects_bad_input(retraction_setup):
    scene, sim, ctx, start, model = retraction_setup
    with pytest.raises(ValueError, match="goals"):
        S.servo(scene, model, start, np.zeros((3, 64, 3), np.float32), jax.random.key(0),
                S.ServoConfig(obs=OBS), backend="c", sim=sim)
    with pytest.raises(ValueError, match="finite"):
        S.servo(scene, model, start, np.full((2, 64, 3), np.nan, np.float32),
                jax.random.key(0), S.ServoConfig(obs=OBS), backend="c", sim=sim)
    with pytest.raises(ValueError, match="backend"):
        S.servo(scene, model, start, np.zeros((2, 64, 3), np.float32), jax.random.key(0),
                backend="warp")


def test_evaluate_closed_loop_contract(retraction_setup):
    """The call the pipeline's evaluate stage makes (C backend, untrained tiny controller):
    every documented output with its shape, per-trial values consistent with the plans."""
    scene, _, ctx, start, model = retraction_setup
    vec, _ = scene.task.context_vector(ctx)
    test = {"context_params": np.concatenate([vec, vec[:1]])}  # 3 contexts
    goals, _ = observe_batch(scene, OBS, jax.random.split(jax.random.key(2), 2),
                               start.particles, ctx)
    goals = np.concatenate([goals, goals[:1]]) + np.array([0.0, -0.005, 0.003], np.float32)
    logs = []
    out = S.evaluate_closed_loop("retraction", model, test, goals, max_plans=2, backend="c",
                                 key=jax.random.key(0), save_trajectory=True, log=logs.append,
                                 batch_size=2, cfg=S.ServoConfig(obs=OBS, stop_chamfer=0.0))
    P = scene.num_particles
    assert out["final_cloud"].shape == (3, 64, 3)
    assert out["tool_contact"].shape == out["unstable"].shape == (3,)
    assert out["tool_contact"].dtype == bool and out["unstable"].dtype == bool
    assert out["num_plans"].shape == (3,) and np.all((out["num_plans"] >= 0)
                                                     & (out["num_plans"] <= 2))
    assert np.all((out["task_fraction"] >= 0) & (out["task_fraction"] <= 1))
    assert out["chamfer"].shape == (3, 2) and np.all(np.isfinite(out["final_chamfer"]))
    traj = out["trajectory"]  # every trial: the state before each plan and the final one
    assert traj.shape == (3, 3, P, 3) and np.all(np.isfinite(traj))
    for i in range(3):  # the first state is the settled start, the last the final cloud's
        np.testing.assert_allclose(traj[i, 0], np.asarray(start.particles)[i % 2], atol=1e-6)
    # contexts 0 and 2 are the same context with the same goal: same first observation
    # distance up to the camera key (different per batch)
    assert abs(out["initial_chamfer"][0] - out["initial_chamfer"][2]) < 0.5 * max(
        out["initial_chamfer"][0], 1e-9)
    assert any("[servo]" in s for s in logs)


def test_plan_executed_as_substeps_and_settle(retraction_setup):
    """``ServoConfig.substeps`` / ``settle_actions``: a plan's action runs as equal parts then
    zero actions (they sum to the action), the gripper ends where the one-step plan puts it, and
    the MJX program and the C loop agree on the executed plans."""
    scene, sim, ctx, start, model = retraction_setup
    cfg = S.ServoConfig(obs=OBS, max_plans=1, stop_chamfer=0.0, stop_translation=0.0,
                        substeps=3, settle_actions=1)
    a = np.arange(12, dtype=np.float32).reshape(2, 1, 6) * 1e-3
    seq = S.action_sequence(a, cfg)
    assert seq.shape == (2, 4, 1, 6)
    np.testing.assert_allclose(seq.sum(1), a, atol=1e-7)
    assert np.all(seq[:, 3] == 0) and np.allclose(seq[:, 0], seq[:, 2])
    with pytest.raises(ValueError, match="substeps"):
        S.ServoConfig(substeps=0).resolved("retraction")
    goals, _ = observe_batch(scene, OBS, jax.random.split(jax.random.key(2), 2),
                             start.particles, ctx)
    goals = goals + np.array([0.0, -0.01, 0.004], np.float32)
    one = S.ServoConfig(obs=OBS, max_plans=1, stop_chamfer=0.0, stop_translation=0.0)
    r1 = S.servo(scene, model, start, goals, jax.random.key(1), one, backend="c", sim=sim)
    r3 = S.servo(scene, model, start, goals, jax.random.key(1), cfg, backend="c", sim=sim)
    np.testing.assert_allclose(r3["action"], r1["action"], atol=1e-6)  # same first plan
    # executed differently: the final states differ, yet both settle near the same grasp point
    assert np.abs(r3["final_particles"] - r1["final_particles"]).max() > 1e-5
    g = scene.grasp_particles[0]
    assert np.abs(r3["final_particles"][:, g] - r1["final_particles"][:, g]).max() < 5e-3
    rm = S.servo(scene, model, Simulator(scene, "mjx").reset(ctx), goals, jax.random.key(1),
                 cfg, backend="mjx")
    assert np.abs(rm["final_particles"] - r3["final_particles"]).max() < 5e-3


def test_carry_height_rises_and_descends_around_the_plan():
    """``ServoConfig.carry_height``: the plan's parts sit between a rise and an equal descent of
    every gripper by min(carry_height, the plan's largest horizontal translation); the sequence
    sums to the action in numpy and in jax, and a refused value names the field."""
    cfg = S.ServoConfig(carry_height=0.05, settle_actions=1)
    a = np.zeros((3, 2, 6), np.float32)
    a[0, :, :3] = [[0.12, -0.05, 0.01], [0.10, 0.0, 0.0]]  # a long carry: the full 5 cm
    a[1, 1, :3] = [0.003, 0.004, -0.02]  # a 5 mm correction: a 5 mm rise (its largest gripper)
    a[0, :, 5] = 0.3
    for xp in (np, jnp):
        seq = np.asarray(S.action_sequence(xp.asarray(a), cfg, xp=xp))
        assert seq.shape == (3, 4, 2, 6)
        np.testing.assert_allclose(seq.sum(1), a, atol=1e-7)
        np.testing.assert_allclose(seq[:, 0, :, 2], [[0.05, 0.05], [0.005, 0.005], [0, 0]],
                                   atol=1e-7)
        np.testing.assert_allclose(seq[:, 2], -seq[:, 0], atol=0)
        assert np.all(seq[:, 0, :, [0, 1, 3, 4, 5]] == 0)
        np.testing.assert_allclose(seq[:, 1], a, atol=0)
        assert np.all(seq[:, 3] == 0)
    with pytest.raises(ValueError, match="carry_height"):
        S.ServoConfig(carry_height=-0.01).resolved("packaging")


@pytest.mark.slow
def test_mjx_program_matches_c_loop(retraction_setup):
    """The MJX servo (one jitted program: vmap over envs, lax.scan over plans) follows the
    C-backend loop on the same start and goals, and a second call reuses the compiled program."""
    scene, sim, ctx, start, model = retraction_setup
    goals, _ = observe_batch(scene, OBS, jax.random.split(jax.random.key(2), 2),
                               start.particles, ctx)
    goals = goals + np.array([0.0, -0.01, 0.004], np.float32)
    cfg = S.ServoConfig(obs=OBS, max_plans=2, stop_chamfer=0.0, stop_translation=0.0)
    rc = S.servo(scene, model, start, goals, jax.random.key(1), cfg, backend="c", sim=sim)
    start_m = Simulator(scene, "mjx").reset(ctx)
    rm = S.servo(scene, model, start_m, goals, jax.random.key(1), cfg, backend="mjx")
    n_prog = len(S._PROGRAMS)
    rm2 = S.servo(scene, model, start_m, goals, jax.random.key(1), cfg, backend="mjx")
    assert len(S._PROGRAMS) == n_prog
    np.testing.assert_array_equal(rm["final_chamfer"], rm2["final_chamfer"])
    for k in ("chamfer", "action", "cloud", "particles", "active", "final_cloud"):
        assert rm[k].shape == rc[k].shape, k
    np.testing.assert_array_equal(rm["num_plans"], rc["num_plans"])
    assert not rm["unstable"].any() and not rc["unstable"].any()
    # same first observation and plan (same start up to float32, same camera key), except that
    # a farthest-point tie on the mirror-symmetric disc may pick another point of the cloud: at
    # most one point may differ, and the plans are compared where the clouds are the same
    d = np.abs(np.asarray(rm["cloud"][:, 0]) - np.asarray(rc["cloud"][:, 0])).max(-1)
    assert np.all((d > 1e-4).sum(1) <= 1)
    same = (d <= 1e-4).all(1)
    assert same.any()
    np.testing.assert_allclose(rm["action"][same, 0], rc["action"][same, 0], atol=2e-4)
    assert np.abs(rm["final_particles"] - rc["final_particles"]).max() < 5e-3


@pytest.mark.slow
def test_packaging_bimanual_servo_runs():
    """Bimanual (G=2) servo on the packaging scene with release at the end (C backend)."""
    scene = build_scene("packaging")
    sim = Simulator(scene, "c")
    try:
        ctx = jax.vmap(tasks.get("packaging").sample_context)(
            jax.random.split(jax.random.key(1), 2))
        start = sim.reset(ctx)
        goals, _ = observe_batch(scene, OBS, jax.random.split(jax.random.key(2), 2),
                                   start.particles, ctx)
        model = DeformerNet(num_grippers=2, **TINY)
        r = S.servo(scene, model, start, goals + np.array([0.0, 0.0, 0.02], np.float32),
                    jax.random.key(0), S.ServoConfig(obs=OBS, max_plans=2, stop_chamfer=0.0),
                    backend="c", sim=sim)
    finally:
        sim.close()
    assert r["action"].shape == (2, 2, 2, 6)
    assert np.all(np.isfinite(r["final_chamfer"]))
    assert np.all((r["final_task_fraction"] >= 0) & (r["final_task_fraction"] <= 1))


def test_size_frame_policy_is_scale_equivariant():
    """With ``DeformerNet.frame_size`` the servo sees every object at one size: scaling the
    clouds and gripper positions by 3 about the origin gives the same network input, so the
    predicted translation grows 3x and the rotation stays; the fixed frame (0) has no such
    property and keeps the network's translation in metres unchanged."""
    rng = np.random.default_rng(0)
    cloud = rng.normal(0.0, 0.01, (2, 64, 3)).astype(np.float32) + 0.05
    goal = cloud + np.array([0.01, -0.02, 0.005], np.float32)
    grip = cloud[:, :1].copy()
    cfg = S.ServoConfig(max_rotation_deg=180.0).resolved("retraction")
    size = DeformerNet(frame_size=1.0, **TINY)
    a1, _, _ = S._policy(size, cloud, goal, grip, cfg)
    a3, _, _ = S._policy(size, 3 * cloud, 3 * goal, 3 * grip, cfg)
    a1, a3 = np.asarray(a1), np.asarray(a3)
    assert np.abs(a1[..., :3]).max() > 1e-4  # a real prediction, not zeros
    np.testing.assert_allclose(a3[..., :3], 3 * a1[..., :3], rtol=2e-3, atol=1e-7)
    np.testing.assert_allclose(a3[..., 3:], a1[..., 3:], rtol=2e-3, atol=1e-5)
    fixed = DeformerNet(**TINY)
    f1 = np.asarray(S._policy(fixed, cloud, goal, grip, cfg)[0])
    f3 = np.asarray(S._policy(fixed, 3 * cloud, 3 * goal, 3 * grip, cfg)[0])
    assert not np.allclose(f3[..., :3], 3 * f1[..., :3], rtol=1e-2)
    with pytest.raises(ValueError, match="frame_size"):
        DeformerNet(frame_size=-1.0, **TINY)
