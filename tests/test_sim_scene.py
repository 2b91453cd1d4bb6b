"""Scene builders, task checks and context samplers (no physics compile: fast)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax.geometry import quat_to_matrix as quat_to_mat
from diffdef_jax.geometry import rotvec_to_quat
from diffdef_jax.sim import PillowConfig, TissueConfig, build_scene, tasks
from diffdef_jax.sim.scene import P_CONAFF, P_CONTYPE
from diffdef_jax.sim.tasks import packaging, retraction


@pytest.fixture(scope="module")
def scenes():
    return build_scene("retraction"), build_scene("packaging")


def test_counts_and_indices(scenes):
    tis, pil = scenes
    L, R, C = tis.lattice_shape
    assert (L, R, C) == (2, 6, 6) and tis.num_particles == 72
    assert tis.anchored.sum() == L * C  # the y = 0 row of every layer
    assert np.all(tis.rest_pos[tis.anchored, 1] == 0.0)
    assert np.all(tis.particle_qpos_adr[tis.anchored] == -1)
    assert tis.mj_model.nv == 3 * (72 - 12)
    assert tis.num_grippers == 1 and pil.num_grippers == 2
    assert pil.num_particles == 50 and not pil.anchored.any()
    # grasp particle: top layer, free edge
    g = tis.rest_pos[tis.grasp_particles[0]]
    assert g[1] == pytest.approx(tis.cfg.length) and g[2] == tis.rest_pos[:, 2].max()
    # gripper mocap starts on the grasp particle
    m = tis.mj_model
    body = np.nonzero(m.body_mocapid == tis.gripper_mocap_ids[0])[0][0]
    np.testing.assert_allclose(m.body_pos[body], g, atol=1e-9)
    # particles_from_qpos: qpos0 -> rest, displacement maps to the right particle
    q = m.qpos0.copy()
    p = 10
    q[tis.particle_qpos_adr[p]] += [0.01, -0.02, 0.03]
    P = tis.particles_from_qpos(q)
    np.testing.assert_allclose(P[p] - tis.rest_pos[p], [0.01, -0.02, 0.03])
    assert np.abs(np.delete(P, p, 0) - np.delete(tis.rest_pos, p, 0)).max() == 0


def test_contacts_only_particles_vs_environment(scenes):
    for sc in scenes:
        m = sc.mj_model
        pg = m.body_geomadr[sc.particle_body_ids]
        assert np.all(m.geom_contype[pg] == P_CONTYPE)
        assert np.all(m.geom_conaffinity[pg] == P_CONAFF)
        assert not (P_CONTYPE & P_CONAFF)  # particle-particle pairs are filtered out
        others = np.setdiff1d(np.arange(m.ngeom), pg)
        ct, ca = m.geom_contype[others], m.geom_conaffinity[others]
        assert np.all((ct & P_CONAFF) | (P_CONTYPE & ca))  # every env geom touches particles
        assert not np.any(ct[:, None] & ca[None, :])  # env geoms never collide with each other
        assert np.all(m.geom_condim[pg] == 1)


def test_surface_faces_cover_outer_surface(scenes):
    for sc in scenes:
        F = sc.surface_faces
        assert F.ndim == 2 and F.shape[1] == 3 and F.dtype.kind == "i"
        assert F.min() >= 0 and F.max() < sc.num_particles
        assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2]))
        # outward normals: each triangle normal points away from the lattice centre
        v = sc.rest_pos[F]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        c = v.mean(1) - sc.rest_pos.mean(0)
        assert np.all(np.sum(n * c, -1) > 0)
        # closed surface: total signed volume equals the lattice box volume
        vol = np.sum(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2]))) / 6
        ext = sc.rest_pos.max(0) - sc.rest_pos.min(0)
        assert vol == pytest.approx(np.prod(ext), rel=1e-6)
    tis, pil = scenes
    assert pil.surface_faces.shape[0] == 2 * (2 * 16 + 2 * 4 + 2 * 4)  # 6 faces of 5x5x2
    L, R, C = tis.lattice_shape
    assert tis.surface_faces.shape[0] == 2 * (2 * 25 + 4 * 5)


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="unknown task"):
        build_scene("folding")
    with pytest.raises(ValueError, match="length"):
        build_scene("retraction", TissueConfig(length=0.0))  # tissue size 0: impossible
    with pytest.raises(ValueError, match="layers"):
        build_scene("retraction", TissueConfig(layers=1))
    with pytest.raises(ValueError, match="PillowConfig"):
        build_scene("packaging", TissueConfig())
    with pytest.raises(ValueError, match="multiple"):
        build_scene("packaging", PillowConfig(settle_steps=30, steps_per_action=20))
    with pytest.raises(ValueError, match="timestep"):
        build_scene("packaging", PillowConfig(physics=PillowConfig().physics.__class__(
            edge_solref=(0.002, 1.0))))
    with pytest.raises(ValueError, match="unknown task"):
        tasks.get("nope")


def test_quaternion_helpers():
    v = np.array([0.3, -0.2, 0.5])
    R = quat_to_mat(rotvec_to_quat(v))
    th = np.linalg.norm(v)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    np.testing.assert_allclose(R, np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K,
                               atol=1e-12)
    np.testing.assert_allclose(rotvec_to_quat(np.zeros(3)), [1, 0, 0, 0])


def test_retraction_context_and_checks(scenes):
    tis, _ = scenes
    ctx = jax.jit(jax.vmap(retraction.sample_context))(jax.random.split(jax.random.key(0), 256))
    retraction.validate_context(tis, ctx)
    top = tis.cfg.height + tis.cfg.thickness
    pos = np.asarray(ctx.tool_pos)
    assert np.all(pos[:, 2] > top + 0.3 * tis.cfg.length)  # tool above the tissue at reset
    assert np.all((pos[:, 1] > 0) & (pos[:, 1] < tis.cfg.length))
    assert pos[:, 0].std() > 0.005  # really random
    # tool capsule geometry
    p0, p1, r = retraction.tool_capsule(tis, ctx)
    assert r == tis.cfg.tool_radius
    np.testing.assert_allclose(np.linalg.norm(p1 - p0, axis=-1), 2 * tis.cfg.tool_half_length,
                               rtol=1e-5)
    # geometric contact: particle exactly at the capsule end touches, 1 cm away does not
    c = retraction.default_context(tis.cfg)
    q0, q1, _ = retraction.tool_capsule(tis, c)
    touch = np.asarray(q1)[None] + [tis.cfg.tool_radius + tis.particle_radius - 1e-4, 0, 0]
    assert bool(retraction.tool_contact(tis, jnp.asarray(touch), c))
    assert not bool(retraction.tool_contact(tis, jnp.asarray(touch + [0.01, 0, 0]), c))
    # past-plane fraction: rest tissue is bisected-ish (rows with y < L/2 are past)
    f = float(retraction.past_plane_fraction(jnp.asarray(tis.rest_pos), c))
    assert f == pytest.approx(3 / 6)
    folded = tis.rest_pos * [1, 0.1, 1]
    assert float(retraction.past_plane_fraction(jnp.asarray(folded), c)) == 1.0
    assert bool(retraction.success(jnp.asarray(folded), c, jnp.array(False)))
    assert not bool(retraction.success(jnp.asarray(folded), c, jnp.array(True)))
    with pytest.raises(ValueError, match="unit"):
        retraction.validate_context(tis, c.replace(tool_quat=jnp.array([2.0, 0, 0, 0])))
    with pytest.raises(ValueError, match="NaN"):
        retraction.validate_context(tis, c.replace(tool_pos=jnp.array([jnp.nan, 0, 0])))


def test_packaging_context_and_checks(scenes):
    _, pil = scenes
    ctx = jax.jit(jax.vmap(packaging.sample_context))(jax.random.split(jax.random.key(0), 256))
    packaging.validate_context(pil, ctx)  # no box overlaps the pillow
    assert np.asarray(ctx.box_yaw).std() > 1.0
    # inside fraction: pillow moved into a yawed box footprint
    c = packaging.default_context(pos=(0.3, 0.1, 0.0), yaw=0.7)
    assert float(packaging.inside_box_fraction(pil, jnp.asarray(pil.rest_pos), c)) == 0.0
    yaw = 0.7
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    small = (pil.rest_pos * [0.8, 0.8, 1]) @ Rz.T + [0.3, 0.1, 0]  # squeezed into the box
    assert float(packaging.inside_box_fraction(pil, jnp.asarray(small), c)) == 1.0
    # box geoms in world frame: the bottom slab is centred under the box position
    centers, half, rots = packaging.box_geoms(pil, c)
    assert centers.shape == (5, 3) and half.shape == (5, 3) and rots.shape == (5, 3, 3)
    np.testing.assert_allclose(np.asarray(centers[0, :2]), [0.3, 0.1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(rots[0]), Rz, atol=1e-6)
    # side wall sits at +hx + t along the rotated x axis
    t, hx = pil.cfg.box_wall_thickness, pil.cfg.box_inner_half[0]
    np.testing.assert_allclose(np.asarray(centers[2, :2]) - [0.3, 0.1],
                               (hx + t) * Rz[:2, 0], atol=1e-6)
