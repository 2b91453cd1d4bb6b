"""Scripted experts on the real simulator (MuJoCo C backend, default small lattices)."""

import gin
import jax
import numpy as np
import pytest

from diffdef_jax import config
from diffdef_jax.sim import build_scene, experts, tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.tasks import retraction as retraction_task

# Share of random contexts on which BOTH retraction strategies succeed: 99 of 100 on the disc
# scene (bench/results/mode_average_gate.md, context seed 1234). The demo generator redraws the
# failed contexts.
RETRACTION_MIN_SUCCESS = 0.9
PACKAGING_MIN_SUCCESS = 0.95


def _chamfer(a, b):
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def _run(task, n, seed):
    scene = build_scene(task)
    sim = Simulator(scene, "c", nthread=2)
    ctx = jax.vmap(tasks.get(task).sample_context)(jax.random.split(jax.random.key(seed), n))
    start = sim.reset(ctx)
    ex = experts.make_expert(task)
    res = [ex(sim, start, s) for s in range(ex.num_strategies)]
    sim.close()
    return scene, ctx, start, res


@pytest.fixture(scope="module")
def retraction():
    return _run("retraction", 16, 11)


@pytest.fixture(scope="module")
def packaging():
    return _run("packaging", 8, 5)


def test_retraction_success_rate_and_checks(retraction):
    scene, ctx, start, (r0, r1) = retraction
    both = r0.success & r1.success
    assert both.mean() >= RETRACTION_MIN_SUCCESS, both.mean()
    mod = retraction_task
    for r in (r0, r1):
        past = np.asarray(mod.task_fraction(scene, r.final.particles, ctx, xp=np))
        # a success really is >= 99% past the plane (surface samples), finite, and anchored
        assert np.all(past[r.success] >= 0.99)
        np.testing.assert_allclose(r.metrics["past_plane"], past, rtol=1e-6)
        assert np.all(np.isfinite(r.final.particles))
        anchored = scene.anchored
        np.testing.assert_allclose(r.final.particles[:, anchored], start.particles[:, anchored],
                                   atol=1e-9)
        assert r.actions.shape == (16, 3, 1, 6) and r.metrics["tool_contact"][r.success].max() == 0
    # the two strategies pull on either side of the tool axis, along the context's directions
    assert np.all(r0.mode_value < 0) and np.all(r1.mode_value > 0)
    pull = np.asarray(ctx.pull_yaw)
    np.testing.assert_allclose(r0.mode_value, pull[:, 0], rtol=1e-6)
    np.testing.assert_allclose(r1.mode_value, pull[:, 1], rtol=1e-6)
    for r, k in ((r0, 0), (r1, 1)):  # the pull's horizontal direction is the context's
        t = r.actions[:, 1, 0, :2]
        np.testing.assert_allclose(np.arctan2(t[:, 0], -t[:, 1]), pull[:, k], atol=1e-5)


@pytest.fixture(scope="module")
def shipped_retraction():
    """The expert on the shipped retraction scene (``configs/tasks/retraction.gin``: 40-60°
    pulls, 1-7 cm tissues at random poses), 16 contexts."""
    config.compose("retraction_10demos", "tiny")
    try:
        return _run("retraction", 16, 11)
    finally:
        gin.clear_config()


def test_retraction_average_plan_hits_the_tool(shipped_retraction):
    """The scene's point: the mean of the two demonstrated plans drags the tissue into the
    tool (bench/mode_average_gate.py measures it over 100 contexts: 100 %)."""
    scene, ctx, start, (r0, r1) = shipped_retraction
    assert np.ptp(np.asarray(ctx.diameter)) > 0.02  # the shipped scene: a size per context
    sim = Simulator(scene, "c", nthread=2)
    _, out = sim.rollout(start, 0.5 * (r0.actions + r1.actions))
    sim.close()
    both = r0.success & r1.success
    assert np.asarray(out.tool_contact).any(1)[both].mean() >= 0.9


@pytest.mark.parametrize("land, height, lift", [
    (0.3, 0.9, 0.0),    # the flap stood up at its crease
    (0.1, 0.0, 0.0),    # bunched at the crease
    (-0.3, 0.0, 0.0),   # folded flat straight back
    (-0.3, 0.6, 0.5),   # lifted, then laid back high
])
def test_retraction_straight_back_retractions_fail(retraction, land, height, lift):
    """No goal between the two modes is valid: a straight-back retraction (along the tool's
    axis) either stays in front of the plane or touches the tool's tip or shaft."""
    scene, ctx, start, _ = retraction
    a = retraction_task.fold_actions(scene, ctx.tool_yaw, land, height, lift, ctx)
    sim = Simulator(scene, "c", nthread=2)
    fin, out = sim.rollout(start, a)
    sim.close()
    frac = np.asarray(retraction_task.task_fraction(scene, fin.particles, ctx, xp=np))
    hit = np.asarray(out.tool_contact).any(1)
    ok = (frac >= retraction_task.TASK.success_fraction) & ~hit
    assert ok.mean() <= 0.1, (frac, hit)


def test_retraction_modes_differ(retraction):
    """Chamfer between the two strategies' goals of a context >> spread within a strategy."""
    _, _, _, (r0, r1) = retraction
    idx = np.nonzero(r0.success & r1.success)[0][:8]
    between = np.mean([_chamfer(r0.final.particles[i], r1.final.particles[i]) for i in idx])
    within = np.mean([_chamfer(r.final.particles[i], r.final.particles[j])
                      for r in (r0, r1) for i in idx for j in idx if i < j])
    assert between > 3 * within, (between, within)


def test_packaging_success_and_yaw(packaging):
    scene, ctx, start, res = packaging
    from diffdef_jax.sim.tasks import packaging as pk

    assert len(res) == pk.NUM_GOALS == 4
    ok = np.stack([r.success for r in res])
    assert ok.mean() >= PACKAGING_MIN_SUCCESS, ok.mean()
    for k, r in enumerate(res):
        p = r.final.particles
        assert np.all(np.isfinite(p)) and not np.any(r.final.unstable)
        # the demonstrated yaw is the context's goal_yaw[k] relative to the box, modulo pi
        want = pk.wrap_half_turn(np.asarray(ctx.box_yaw, np.float64) +
                                 np.asarray(ctx.goal_yaw, np.float64)[:, k])
        np.testing.assert_allclose(r.mode_value, want, atol=1e-5)
        assert np.all((r.mode_value > -np.pi / 2 - 1e-6) & (r.mode_value <= np.pi / 2 + 1e-6))
        # the released pillow keeps that yaw (the walls may turn it a little where they
        # compress it: at most 0.13 rad over 400 demos, bench/results/mode_average_gate_packaging)
        got = pk.pillow_yaw(scene, p)
        err = pk.wrap_half_turn(got - r.mode_value)
        np.testing.assert_allclose(r.metrics["yaw_error"], err, atol=1e-5)
        assert np.all(np.abs(err[r.success]) < 0.15), err
        cov = np.asarray(pk.task_fraction(scene, p, ctx, xp=np))
        np.testing.assert_allclose(r.metrics["coverage"], cov, rtol=1e-6)
        assert np.all(cov[r.success] >= 0.99)
        assert np.all(p[r.success][..., 2].max(-1) < scene.cfg.rim_height)  # in the box


def test_packaging_expert_succeeds_at_every_relative_yaw():
    """The box admits every yaw of the pillow: one box pose, 24 demonstrated yaws over
    (-pi, pi] relative to it (6 contexts x 4 strategies, spaced pi/12 apart)."""
    from diffdef_jax.sim.tasks import packaging as pk

    scene = build_scene("packaging")
    sim = Simulator(scene, "c", nthread=2)
    rel = np.pi - np.arange(24) * np.pi / 12  # pi, 11 pi/12, ..., -11 pi/12
    ctx = pk.PackagingContext(box_pos=np.tile([0.21, 0.03, 0.0], (6, 1)),
                              box_yaw=np.full(6, 0.4), goal_yaw=rel.reshape(6, 4),
                              pillow_scale=np.ones((6, 2)))
    start = sim.reset(ctx)
    ex = experts.make_expert("packaging")
    res = [ex(sim, start, k) for k in range(4)]
    sim.close()
    cov = np.stack([r.metrics["coverage"] for r in res], 1).ravel()
    err = np.stack([r.metrics["yaw_error"] for r in res], 1).ravel()
    ok = np.stack([r.success for r in res], 1).ravel()
    assert ok.all(), (rel[~ok], cov[~ok])
    assert np.all(cov >= 0.99) and np.all(np.abs(err) < 0.15), (cov, err)


def test_packaging_expert_follows_the_pillow_size():
    """A pillow size per context (configs/tasks/packaging.gin's range): the expert packs
    the four corner sizes at relative yaws 0, pi/8, pi/4 and 3 pi/8 (pi/4: the box admits the
    reference pillow only compressed), gripping each at its own short faces."""
    from diffdef_jax.sim import PillowConfig
    from diffdef_jax.sim.tasks import packaging as pk

    rng = pk.PackagingRanges(pillow_scale=((0.8, 1.0), (0.8, 1.0)))
    scene = build_scene("packaging", PillowConfig(ranges=rng))
    sim = Simulator(scene, "c", nthread=2)
    scale = np.array([[0.8, 0.8], [1.0, 1.0], [0.8, 1.0], [1.0, 0.8]])
    rel = np.arange(4) * np.pi / 8
    ctx = pk.PackagingContext(box_pos=np.tile([0.21, 0.03, 0.0], (4, 1)),
                              box_yaw=np.full(4, 0.4), goal_yaw=np.tile(rel, (4, 1)),
                              pillow_scale=scale)
    start = sim.reset(ctx)
    ex = experts.make_expert("packaging")
    plan = ex.plan(sim, start.context, 0)  # relative yaw 0: the grippers squeeze along x
    rest = scene.rest_positions(start.context, np)
    np.testing.assert_allclose(np.abs(rest[:, scene.grasp_particles, 0]),
                               0.05 * scale[:, [0, 0]], rtol=1e-6)  # the short faces of each size
    np.testing.assert_allclose(np.abs(plan[:, 0, :, 0]), ex.squeeze * scale[:, [0, 0]], rtol=1e-6)
    res = [ex(sim, start, k) for k in range(4)]
    sim.close()
    ok = np.stack([r.success for r in res], 1)
    cov = np.stack([r.metrics["coverage"] for r in res], 1)
    err = np.stack([r.metrics["yaw_error"] for r in res], 1)
    assert ok.all(), (scale, ok, cov)
    assert np.all(np.abs(err) < 0.15), err


def test_expert_bad_strategy():
    scene = build_scene("retraction")
    sim = Simulator(scene, "c", nthread=1)
    with pytest.raises(ValueError, match="strategy"):
        experts.RetractionExpert().actions(sim, retraction_task.default_context(), 2, 0)
    with pytest.raises(ValueError, match="unknown task"):
        experts.make_expert("folding")
    sim.close()
    from diffdef_jax.sim.tasks import packaging as pk

    pil = Simulator(build_scene("packaging"), "c", nthread=1)
    with pytest.raises(ValueError, match="strategy"):
        experts.PackagingExpert().plan(pil, jax.tree.map(lambda x: np.asarray(x)[None],
                                                         pk.default_context()), 4)
    pil.close()


def test_retraction_posed_context_is_the_moved_unposed_one():
    """Rigid-motion equivariance on MuJoCo C: contexts run unposed and posed (x, y, yaw) through
    the settle and the expert's fold. The settle and the fold's first action agree to ~1e-6 m
    (solver round-off); later actions differ by millimetres, as much as the unposed run itself
    differs when its settled qpos is perturbed by 1e-12 m (the fold is that sensitive), while
    the scores (success, contact; task share and chosen candidate but for a borderline one)
    are equal."""
    from diffdef_jax.sim.scene import pose_points
    ranges = retraction_task.RetractionRanges(tissue_xy=((-0.02, 0.02), (-0.02, 0.02)),
                                              tissue_yaw=(-0.6, 0.6))
    scene = build_scene("retraction", retraction_task.TissueConfig(ranges=ranges))
    sim = Simulator(scene, "c", nthread=2)
    keys = jax.random.split(jax.random.key(7), 4)
    flat = jax.tree.map(lambda x: np.asarray(x, np.float64),
                        jax.vmap(retraction_task.sample_context)(keys))
    pose = np.array([[0.02, -0.015, 0.4], [-0.01, 0.02, -0.5], [0.005, 0.0, 0.6],
                     [-0.02, -0.02, -0.6]])
    posed = flat.replace(tissue_pose=pose)
    ex = experts.make_expert("retraction")
    s0, s1 = sim.reset(flat), sim.reset(posed)
    err = np.abs(pose_points(s0.particles, pose, np) - s1.particles).max()
    print("equivariance: settled particles max |diff|", err)
    assert err < 1e-5
    acts0 = ex.actions(sim, flat, 0, 0)
    _, o0 = sim.rollout(s0, acts0)
    _, o1 = sim.rollout(s1, ex.actions(sim, posed, 0, 0))
    e = np.abs(pose_points(o0.particles, pose[:, None], np) - o1.particles).max(axis=(0, 2, 3))
    _, on = sim.rollout(s0.replace(qpos=s0.qpos + 1e-12), acts0)
    noise = np.abs(on.particles - o0.particles).max(axis=(0, 2, 3))
    print("equivariance per action", e, "unposed vs 1e-12 qpos perturbation", noise)
    assert e[0] < 1e-5 and np.all(e < 0.03)
    for k in range(2):
        r0, r1 = ex(sim, s0, k), ex(sim, s1, k)
        np.testing.assert_array_equal(r0.success, r1.success)
        np.testing.assert_array_equal(r0.metrics["tool_contact"], r1.metrics["tool_contact"])
        same = r0.metrics["candidate"] == r1.metrics["candidate"]
        # a borderline candidate (share ~0.99) may pass in one run and not the other: the next
        # one then succeeds, as a 1e-12 perturbation can do too (strategy 1, 1 of 4 contexts)
        assert same.mean() >= 0.75, (r0.metrics["candidate"], r1.metrics["candidate"])
        np.testing.assert_allclose(r0.metrics["past_plane"][same], r1.metrics["past_plane"][same],
                                   atol=0.01)
        print("strategy", k, "final particles max |diff|",
              np.abs(pose_points(r0.final.particles, pose, np) - r1.final.particles).max())
    sim.close()
