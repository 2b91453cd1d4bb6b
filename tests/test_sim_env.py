"""MJX env on the real simulator: stability over 100 random contexts per task (one jitted vmap),
grasp following, tool contact, pillow squeeze, release, and agreement with the MuJoCo C backend.

Each task compiles ONE program (batch 100, one action): reset settles with it, the step reuses it.
The scenes use the default physics (timestep, solver, stiffness) with 25-step actions and a
25-step settle (default 50/50) to halve the runtime; faster gripper motion is the harder case.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax.sim import PillowConfig, TissueConfig, build_scene, env
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.tasks import packaging, retraction

B = 100
MJX_C_TOL = 0.003  # m: max particle distance, MJX float32 CG/10 vs C float64, settle + 1 action
# (measured: max 1.3 mm tissue / 0.7 mm pillow, median ~2e-5 m)


def _stack(ctxs):
    return jax.tree.map(lambda *x: jnp.stack(x), *ctxs)


def _random_actions(key, n, G, trans=0.02, rot=0.4, zmin=-0.02):
    kt, kr = jax.random.split(key)
    lo = jnp.array([-trans, -trans, zmin])
    t = jax.random.uniform(kt, (n, G, 3), minval=lo, maxval=trans)
    r = jax.random.uniform(kr, (n, G, 3), minval=-rot, maxval=rot)
    return np.array(jnp.concatenate([t, r], -1))


@pytest.fixture(scope="module")
def tissue_run():
    # wider tool ranges than the task's, so that a tool right above the grasp point is valid
    wide = retraction.RetractionRanges(tip=(-2.0, 0.35), height=(-0.1, 0.5))
    sc = build_scene("retraction", TissueConfig(steps_per_action=25, settle_steps=25,
                                                ranges=wide))
    ctx = jax.vmap(retraction.sample_context)(jax.random.split(jax.random.key(1), B - 2))
    gp = sc.rest_pos[sc.grasp_particles[0]]
    fixed = retraction.default_context(sc.cfg, tool_pos=(gp[0], gp[1], gp[2] + 0.02))
    ctx = _stack([*[jax.tree.map(lambda x, i=i: x[i], ctx) for i in range(B - 2)], fixed, fixed])
    acts = _random_actions(jax.random.key(2), B, sc.num_grippers)
    acts[-2] = [[0, 0, 0.03, 0, 0, 0]]  # toward the tool (straight up into it)
    acts[-1] = [[0, 0, -0.015, 0, 0, 0]]  # away from it
    s0 = env.reset(sc, ctx)
    s1 = env.step(sc, s0, acts)
    return sc, ctx, acts, jax.device_get(s0), jax.device_get(s1)


@pytest.fixture(scope="module")
def pillow_run():
    sc = build_scene("packaging", PillowConfig(steps_per_action=25, settle_steps=25))
    ctx = jax.vmap(packaging.sample_context)(jax.random.split(jax.random.key(3), B))
    acts = _random_actions(jax.random.key(4), B, sc.num_grippers, zmin=0.0)  # not into the floor
    acts[-2] = [[0.02, 0, 0, 0, 0, 0], [-0.02, 0, 0, 0, 0, 0]]  # squeeze along x
    acts[-1] = 0.0
    s0 = env.reset(sc, ctx)
    s1 = env.step(sc, s0, acts)
    return sc, ctx, acts, jax.device_get(s0), jax.device_get(s1)


def _assert_stable(sc, s):
    assert np.all(np.isfinite(s.qpos)) and np.all(np.isfinite(s.qvel))
    assert not np.any(s.unstable)
    assert np.max(s.peak_speed) < 3.0  # m/s: bounded (grippers move at most ~1 m/s)
    assert s.particles.shape == (B, sc.num_particles, 3)


def test_tissue_stable_sags_and_stays_anchored(tissue_run):
    sc, _, _, s0, s1 = tissue_run
    for s in (s0, s1):
        _assert_stable(sc, s)
        np.testing.assert_allclose(s.particles[:, sc.anchored], np.broadcast_to(
            sc.rest_pos[sc.anchored], (B, int(sc.anchored.sum()), 3)), atol=1e-6)
    free = ~sc.anchored
    sag = sc.rest_pos[free, 2].mean() - s0.particles[:, free, 2].mean(1)
    assert np.all(sag > 1e-3), sag.min()  # sags under gravity (mean > 1 mm)
    assert np.all(s0.particles[..., 2] > 0.05)  # nowhere near the floor


def test_tissue_grasp_follows_gripper(tissue_run):
    sc, _, acts, s0, s1 = tissue_run
    ok = ~s1.tool_contact
    assert ok.sum() > 50
    gp0 = sc.rest_pos[sc.grasp_particles]
    np.testing.assert_allclose(s1.gripper_pos[ok], gp0 + acts[ok, :, :3], atol=1e-5)
    err = np.linalg.norm(s1.particles[:, sc.grasp_particles] - s1.gripper_pos, axis=-1)
    # soft connect + 25-step (50 ms) action: the grasp lags / is stretched by a few mm
    assert np.median(err[ok]) < 0.008 and np.max(err[ok]) < 0.015, (np.median(err), err.max())
    gi = sc.grasp_particles
    moved = np.linalg.norm(s1.particles[:, gi] - s0.particles[:, gi], axis=-1)
    assert np.median(moved[ok]) > 0.01  # it really moved with the gripper


def test_tissue_tool_contact_toward_not_away(tissue_run):
    sc, ctx, _, s0, s1 = tissue_run
    assert not s0.tool_contact[-2] and not s0.tool_contact[-1]
    assert bool(s1.tool_contact[-2])  # pulled into the tool
    assert not bool(s1.tool_contact[-1])  # pulled away
    frac = np.asarray(retraction.past_plane_fraction(s1.particles, ctx))
    assert frac.shape == (B,) and np.all((frac >= 0) & (frac <= 1))


def test_pillow_stable_and_squeeze_deforms(pillow_run):
    sc, ctx, _, s0, s1 = pillow_run
    for s in (s0, s1):
        _assert_stable(sc, s)
        assert np.min(s.particles[..., 2]) > 0.5 * sc.particle_radius  # on, not through, the floor
    gi = sc.grasp_particles
    width = lambda s, b: np.linalg.norm(s.particles[b, gi[0]] - s.particles[b, gi[1]])
    assert width(s1, -2) < width(s0, -2) - 0.02  # squeezed (grippers moved 4 cm closer)
    assert abs(width(s1, -1) - width(s0, -1)) < 0.002  # untouched twin
    # a shape change, not a rigid motion: pairwise distances changed by > 2 cm
    D = lambda s, b: np.linalg.norm(s.particles[b, :, None] - s.particles[b, None], axis=-1)
    assert np.abs(D(s1, -2) - D(s0, -2)).max() > 0.02
    assert np.abs(D(s1, -1) - D(s0, -1)).max() < 0.002
    inside = np.asarray(packaging.inside_box_fraction(sc, s0.particles, ctx))
    assert np.all(inside == 0.0)  # the pillow starts outside every box


def test_mjx_matches_c_backend(tissue_run, pillow_run):
    for sc, ctx, acts, s0, s1 in (tissue_run, pillow_run):
        sim = Simulator(sc, "c", nthread=2)
        c0 = sim.reset(ctx)
        c1 = sim.step(c0, acts)
        sim.close()
        for a, b in ((s0, c0), (s1, c1)):
            err = np.linalg.norm(a.particles - b.particles, axis=-1)
            print(sc.task, "MJX-vs-C particle error max", err.max(), "median", np.median(err))
            assert err.max() < MJX_C_TOL and np.median(err) < 2e-4
        assert np.mean(c1.tool_contact == s1.tool_contact) >= 0.95


#: The paper's tissue sizes as configs/tasks/retraction.gin sets them: a diameter per
#: context and the thickness law max(6 mm, 0.12 D), so the discs above 5 cm scale in z too.
SIZES = retraction.RetractionRanges(diameter=(0.01, 0.07))
SIZES_THICKNESS = (0.0, 1.0)
NS = 16  # contexts of the mixed-size batch (one compiled program)


@pytest.fixture(scope="module")
def sizes_run():
    """ONE batch mixing tissue diameters 1-7 cm (the ends included), random actions in
    diameters (translations up to 0.3 D, rotations up to 0.4 rad), settle + one action, on MJX
    (float32) and C; plus two of its contexts each run ALONE on both backends."""
    sc = build_scene("retraction", TissueConfig(steps_per_action=25, settle_steps=25,
                                                ranges=SIZES, thickness_power=SIZES_THICKNESS))
    ctx = jax.vmap(lambda k: retraction.sample_context(k, sc.cfg))(
        jax.random.split(jax.random.key(11), NS))
    ends = [retraction.default_context(sc.cfg, diameter=d) for d in (0.01, 0.07)]
    ctx = _stack([*ends, *[jax.tree.map(lambda x, i=i: x[i], ctx) for i in range(NS - 2)]])
    D = np.asarray(ctx.diameter, np.float64)[:, None, None]
    u = np.asarray(jax.random.uniform(jax.random.key(12), (NS, 1, 6), minval=-1, maxval=1))
    scale = np.concatenate([np.broadcast_to(0.3 * D, (NS, 1, 3)), np.full((NS, 1, 3), 0.4)], -1)
    acts = (u * scale).astype(np.float32)
    m0 = env.reset(sc, ctx)
    m1 = env.step(sc, m0, acts)
    sim = Simulator(sc, "c", nthread=2)
    c0 = sim.reset(ctx)
    c1 = sim.step(c0, acts)
    alone = {}
    for i in (0, 1):  # 1 cm and 7 cm, each as a batch of its own size only
        one = jax.tree.map(lambda x, i=i: jnp.broadcast_to(x[i], (NS,) + x.shape[1:]), ctx)
        a = np.broadcast_to(acts[i], acts.shape)
        mj = env.step(sc, env.reset(sc, one), a)  # the same compiled program (batch NS)
        cs = jax.tree.map(lambda x, i=i: x[i:i + 1], ctx)
        cc = sim.step(sim.reset(cs), acts[i:i + 1])
        alone[i] = (jax.device_get(mj), cc)
    sim.close()
    return sc, ctx, acts, jax.device_get((m0, m1)), (c0, c1), alone


def test_sizes_mjx_matches_c_backend(sizes_run):
    """MJX float32 CG/10 vs C float64 on one batch of diameters 1-7 cm: the same scaled model."""
    sc, ctx, acts, (m0, m1), (c0, c1), _ = sizes_run
    D = np.asarray(ctx.diameter)
    assert D.min() == pytest.approx(0.01) and D.max() == pytest.approx(0.07) and D.std() > 0.01
    for a, b in ((m0, c0), (m1, c1)):
        err = np.linalg.norm(a.particles - b.particles, axis=-1)
        print("sizes MJX-vs-C particle error max", err.max(), "median", np.median(err))
        assert err.max() < MJX_C_TOL and np.median(err) < 2e-4
    np.testing.assert_array_equal(m1.unstable, c1.unstable)
    assert np.mean(c1.tool_contact == m1.tool_contact) >= 0.9


def test_sizes_stable_anchored_and_scaled(sizes_run):
    sc, ctx, acts, (m0, m1), (c0, c1), _ = sizes_run
    cn = jax.tree.map(np.asarray, ctx)
    rest = sc.rest_positions(cn, np)  # (NS, P, 3): x, y scaled by D / 5 cm, z not
    s = np.asarray(cn.diameter, np.float64) / sc.cfg.diameter
    np.testing.assert_allclose(rest[..., :2], sc.rest_pos[None, :, :2] * s[:, None, None],
                               rtol=1e-6)
    extent = np.ptp(rest[..., 0], axis=-1) + 2 * sc.particle_radii(cn, np)
    np.testing.assert_allclose(extent, cn.diameter * (1 + 2 * 0.3 / (2 * sc.cfg.half_count)),
                               rtol=1e-5)  # the disc's width: its diameter plus two radii
    for st in (m0, m1, c0, c1):
        assert np.all(np.isfinite(st.qpos)) and not np.any(st.unstable)
        assert np.max(st.peak_speed) < 3.0
        np.testing.assert_allclose(st.particles[:, sc.anchored], rest[:, sc.anchored], atol=1e-6)
    free = ~sc.anchored
    sag = rest[:, free, 2].mean(1) - m0.particles[:, free, 2].mean(1)
    assert np.all(sag > 5e-4), sag  # every size sags under gravity
    # the gripper starts at the grasp particle of its size and moves by the action
    g0 = rest[:, sc.grasp_particles]
    np.testing.assert_allclose(m0.gripper_pos, g0, atol=1e-6)
    np.testing.assert_allclose(m1.gripper_pos, g0 + acts[:, :, :3], atol=1e-5)
    err = np.linalg.norm(m1.particles[:, sc.grasp_particles] - m1.gripper_pos, axis=-1)
    assert np.max(err) < 0.015


def test_sizes_mixed_batch_equals_each_size_alone(sizes_run):
    """An environment's trajectory does not depend on the other sizes in its batch: C exactly,
    MJX (row-sparse step: fixed-order sums) to float32 round-off."""
    sc, ctx, acts, (m0, m1), (c0, c1), alone = sizes_run
    for i, (mj, cc) in alone.items():
        np.testing.assert_array_equal(cc.particles[0], c1.particles[i])
        np.testing.assert_array_equal(cc.qpos[0], c1.qpos[i])
        err = np.abs(mj.particles - m1.particles[i]).max()
        print("MJX size alone vs mixed batch, max |diff|", err)
        assert err < 1e-6


def test_release_and_validation(pillow_run):
    sc, ctx, acts, s0, s1 = pillow_run
    dropped = env.release(sc, s1)
    assert not np.any(np.asarray(dropped.eq_active)[:, sc.grasp_eq_ids.ravel()])
    dropped = jax.device_get(env.release(sc, dropped))  # 2 x 25 steps: 0.1 s after letting go
    lifted = acts[:, :, 2].min(1) > 0.012  # both grippers raised the pillow by > 12 mm
    assert lifted.sum() >= 10
    z1 = s1.particles[lifted, :, 2].mean(1)
    zd = dropped.particles[lifted, :, 2].mean(1)
    # it falls once let go; the pillow lags the fast 50 ms lift, so some first coast upward
    # (measured: 83% lower after 0.1 s, mean drop ~3 mm; the C test checks a clean 3 cm lift)
    assert np.mean(zd < z1) >= 0.7 and np.mean(z1 - zd) > 0.001, (z1 - zd)
    assert np.all(np.isfinite(dropped.qpos)) and not np.any(dropped.unstable)
    with pytest.raises(ValueError, match="shape"):
        env.step(sc, s1, np.zeros((B, 3, 6), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(sc, s1, np.full((B, 2, 6), np.nan, np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.rollout(sc, s1, np.zeros((B, 2, 6), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.reset(sc, ctx.replace(box_yaw=ctx.box_yaw.at[0].set(jnp.nan)))
    with pytest.raises(ValueError, match=r"context\.box_pos.*distance.*\[0\.18, 0\.25\]"):
        env.reset(sc, packaging.default_context(pos=(0.05, 0.0, 0.0)))  # on the pillow
    with pytest.raises(ValueError, match=r"context\.goal_yaw.*\[-3\.142, 3\.142\]"):
        env.reset(sc, ctx.replace(goal_yaw=ctx.goal_yaw.at[0, 1].set(7.0)))


def test_posed_mjx_matches_c_backend():
    """MJX float32 vs C float64 on one batch of posed tissues (x, y +-2 cm, yaw +-0.6 rad; the
    sizes config's diameters and thickness law), settle + one random action: the same posed
    model; the grippers start at their posed grasp particles."""
    from diffdef_jax.sim.scene import pose_points
    ranges = dataclasses.replace(SIZES, tissue_xy=((-0.02, 0.02), (-0.02, 0.02)),
                                 tissue_yaw=(-0.6, 0.6))
    sc = build_scene("retraction", TissueConfig(steps_per_action=25, settle_steps=25,
                                                ranges=ranges, thickness_power=SIZES_THICKNESS))
    n = 6
    ctx = jax.vmap(lambda k: retraction.sample_context(k, sc.cfg))(
        jax.random.split(jax.random.key(13), n))
    pose = np.asarray(ctx.tissue_pose, np.float64)
    assert np.all(np.ptp(pose, 0) > [0.01, 0.01, 0.3])
    D = np.asarray(ctx.diameter, np.float64)[:, None, None]
    u = np.asarray(jax.random.uniform(jax.random.key(14), (n, 1, 6), minval=-1, maxval=1))
    acts = (u * np.concatenate([np.broadcast_to(0.3 * D, (n, 1, 3)), np.full((n, 1, 3), 0.4)],
                               -1)).astype(np.float32)
    m0 = env.reset(sc, ctx)
    m1 = jax.device_get(env.step(sc, m0, acts))
    m0 = jax.device_get(m0)
    sim = Simulator(sc, "c", nthread=2)
    c0 = sim.reset(ctx)
    c1 = sim.step(c0, acts)
    sim.close()
    for a, b in ((m0, c0), (m1, c1)):
        err = np.linalg.norm(a.particles - b.particles, axis=-1)
        print("posed MJX-vs-C particle error max", err.max(), "median", np.median(err))
        assert err.max() < MJX_C_TOL and np.median(err) < 2e-4
    np.testing.assert_array_equal(m1.unstable, c1.unstable)
    assert not np.any(c1.unstable)
    cn = jax.tree.map(lambda x: np.asarray(x, np.float64), ctx)
    rest = sc.rest_positions(cn, np)
    np.testing.assert_allclose(rest, pose_points(sc.rest_positions(cn, np, local=True), pose, np),
                               atol=1e-12)
    for st in (m0, c0):
        np.testing.assert_allclose(st.particles[:, sc.anchored], rest[:, sc.anchored], atol=1e-6)
        np.testing.assert_allclose(st.gripper_pos, rest[:, sc.grasp_particles], atol=1e-6)


#: A pillow size per context as the default configs/tasks/packaging.gin binds it.
PILLOW_SIZES = packaging.PackagingRanges(pillow_scale=((0.8, 1.0), (0.8, 1.0)))
NP = 8  # contexts of the mixed-size pillow batch


@pytest.fixture(scope="module")
def pillow_sizes_run():
    """ONE batch mixing pillow sizes (the four corners of the range and four random ones), random
    actions (as ``pillow_run``'s), settle + one action on MJX (float32) and C."""
    sc = build_scene("packaging", PillowConfig(steps_per_action=25, settle_steps=25,
                                               ranges=PILLOW_SIZES))
    ctx = jax.vmap(lambda k: packaging.sample_context(k, sc.cfg))(
        jax.random.split(jax.random.key(13), NP))
    corners = jnp.asarray([[0.8, 0.8], [1.0, 1.0], [0.8, 1.0], [1.0, 0.8]], jnp.float32)
    ctx = ctx.replace(pillow_scale=ctx.pillow_scale.at[:4].set(corners))
    acts = _random_actions(jax.random.key(14), NP, sc.num_grippers, zmin=0.0)
    acts[0] = [[0.02, 0, 0, 0, 0, 0], [-0.02, 0, 0, 0, 0, 0]]  # squeeze the small one along x
    m0 = env.reset(sc, ctx)
    m1 = env.step(sc, m0, acts)
    sim = Simulator(sc, "c", nthread=2)
    c0 = sim.reset(ctx)
    c1 = sim.step(c0, acts)
    sim.close()
    return sc, ctx, acts, jax.device_get((m0, m1)), (c0, c1)


def test_pillow_sizes_mjx_matches_c_backend(pillow_sizes_run):
    """MJX float32 CG/10 vs C float64 on one batch of pillow sizes: the same scaled model."""
    sc, ctx, acts, (m0, m1), (c0, c1) = pillow_sizes_run
    s = np.asarray(ctx.pillow_scale)
    assert s.min() == pytest.approx(0.8) and s.max() == 1.0 and s[4:].std() > 0.03
    for a, b in ((m0, c0), (m1, c1)):
        err = np.linalg.norm(a.particles - b.particles, axis=-1)
        print("pillow sizes MJX-vs-C particle error max", err.max(), "median", np.median(err))
        assert err.max() < MJX_C_TOL and np.median(err) < 2e-4
    np.testing.assert_array_equal(m1.unstable, c1.unstable)


def test_pillow_sizes_stable_and_scaled(pillow_sizes_run):
    """Every size settles stably on the floor at its own footprint; the grippers start at its
    grasp particles and follow the action."""
    sc, ctx, acts, (m0, m1), (c0, c1) = pillow_sizes_run
    cn = jax.tree.map(np.asarray, ctx)
    rest = sc.rest_positions(cn, np)  # (NP, P, 3)
    s = np.asarray(cn.pillow_scale, np.float64)
    np.testing.assert_allclose(np.ptp(rest[..., 0], -1), 0.1 * s[:, 0], rtol=1e-6)
    np.testing.assert_allclose(np.ptp(rest[..., 1], -1), 0.06 * s[:, 1], rtol=1e-6)
    for st in (m0, m1, c0, c1):
        assert np.all(np.isfinite(st.qpos)) and not np.any(st.unstable)
        assert np.max(st.peak_speed) < 3.0
        assert np.min(st.particles[..., 2]) > 0.5 * sc.particle_radius
    # settled where it was put: the footprint of each size, not the reference's
    np.testing.assert_allclose(np.ptp(m0.particles[..., 0], -1), 0.1 * s[:, 0], atol=2e-3)
    np.testing.assert_allclose(np.ptp(m0.particles[..., 1], -1), 0.06 * s[:, 1], atol=2e-3)
    g0 = rest[:, sc.grasp_particles]
    np.testing.assert_allclose(m0.gripper_pos, g0, atol=1e-6)
    np.testing.assert_allclose(m1.gripper_pos, g0 + acts[:, :, :3], atol=1e-5)
    err = np.linalg.norm(m1.particles[:, sc.grasp_particles] - m1.gripper_pos, axis=-1)
    assert np.max(err) < 0.015
