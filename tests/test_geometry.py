"""Rotation / SE(3) identities and hand-computed cases for diffdef_jax.geometry."""

import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax import geometry as _geometry


@functools.cache
def _jit(name):
    return jax.jit(getattr(_geometry, name))


# every function under jit: one compile per function and shape instead of one per primitive
g = types.SimpleNamespace(**{n: _jit(n) for n in dir(_geometry)
                             if not n.startswith("_") and callable(getattr(_geometry, n))
                             and n not in ("annotations",)})


def _rand_rotvecs(n, seed=0, max_angle=3.0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = rng.uniform(0, max_angle, size=(n, 1))
    return jnp.asarray(axis * ang, jnp.float32)


def test_6d_to_matrix_is_rotation():
    d6 = jax.random.normal(jax.random.key(0), (64, 6))
    R = g.rotation_6d_to_matrix(d6)
    eye = np.broadcast_to(np.eye(3), (64, 3, 3))
    np.testing.assert_allclose(np.asarray(jnp.swapaxes(R, -1, -2) @ R), eye, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jnp.linalg.det(R)), 1.0, atol=1e-5)
    # first column is the normalised first 3-vector (Gram-Schmidt)
    a1 = np.asarray(d6[:, :3])
    np.testing.assert_allclose(np.asarray(R[:, :, 0]), a1 / np.linalg.norm(a1, axis=1,
                                                                          keepdims=True), atol=1e-5)


def test_6d_round_trip():
    R = g.rotvec_to_matrix(_rand_rotvecs(32))
    np.testing.assert_allclose(np.asarray(g.rotation_6d_to_matrix(g.matrix_to_rotation_6d(R))),
                               np.asarray(R), atol=1e-5)


def test_rotvec_known_matrix_and_round_trip():
    R = g.rotvec_to_matrix(jnp.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(np.asarray(R), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    r = jnp.concatenate([_rand_rotvecs(64, max_angle=3.1),
                         jnp.array([[0.0, 0.0, 0.0], [1e-6, -2e-6, 0.0]])])
    back = g.matrix_to_rotvec(g.rotvec_to_matrix(r))
    np.testing.assert_allclose(np.asarray(back), np.asarray(r), atol=2e-4)
    # safe at zero: value and gradient finite
    grad = jax.jit(jax.grad(lambda v: jnp.sum(g.rotvec_to_matrix(v))))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_quaternion_conversions():
    q = g.rotvec_to_quat(jnp.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(np.asarray(q), [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)],
                               atol=1e-6)
    r = _rand_rotvecs(64, seed=1, max_angle=3.14)
    R = g.rotvec_to_matrix(r)
    np.testing.assert_allclose(np.asarray(g.quat_to_matrix(g.matrix_to_quat(R))), np.asarray(R),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(g.quat_to_matrix(g.rotvec_to_quat(r))), np.asarray(R),
                               atol=1e-5)


def test_geodesic_known_angles():
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    R1 = g.rotvec_to_matrix(jnp.asarray(axis * 0.7, jnp.float32))
    eye = jnp.eye(3)
    assert float(g.geodesic_angle(eye, R1)) == pytest.approx(0.7, abs=1e-5)
    R2 = g.rotvec_to_matrix(jnp.asarray(axis * -0.4, jnp.float32))
    assert float(g.geodesic_angle(R1, R2)) == pytest.approx(1.1, abs=1e-5)
    # batched, and finite gradient at identity (clipped acos)
    assert g.geodesic_angle(jnp.stack([eye, R1]), jnp.stack([R1, R1])).shape == (2,)
    gr = jax.jit(jax.grad(lambda d6: g.geodesic_angle(g.rotation_6d_to_matrix(d6), eye)))(
        jnp.array([1.0, 0, 0, 0, 1.0, 0]))
    assert np.all(np.isfinite(np.asarray(gr)))


def test_se3_compose_inverse_apply():
    R = g.rotvec_to_matrix(_rand_rotvecs(4, seed=2))
    t = jnp.arange(12.0).reshape(4, 3)
    T = (R, t)
    Ri, ti = g.se3_compose(T, g.se3_inverse(T))
    np.testing.assert_allclose(np.asarray(Ri), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ti), 0.0, atol=1e-4)
    pts = jax.random.normal(jax.random.key(3), (4, 5, 3))
    # composing then applying == applying one after the other
    T2 = (jnp.flip(R, 0), -t)
    a = g.se3_apply(g.se3_compose(T, T2), pts)
    b = g.se3_apply(T, g.se3_apply(T2, pts))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
    # hand case: 90 deg about z then shift x by 1: (1, 0, 0) -> (1, 1, 0)
    Tz = (g.rotvec_to_matrix(jnp.array([0, 0, np.pi / 2])), jnp.array([1.0, 0, 0]))
    np.testing.assert_allclose(np.asarray(g.se3_apply(Tz, jnp.array([[1.0, 0, 0]]))),
                               [[1.0, 1.0, 0.0]], atol=1e-6)


def test_clip_rotation():
    r = jnp.array([[0.0, 0.0, 1.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    c = g.clip_rotvec(r, np.pi / 6)
    np.testing.assert_allclose(np.asarray(c[0]), [0, 0, np.pi / 6], atol=1e-6)
    np.testing.assert_allclose(np.asarray(c[1:]), np.asarray(r[1:]), atol=1e-7)
    Rc = g.clip_rotation(g.rotvec_to_matrix(r[0]), np.pi / 6)
    assert float(g.geodesic_angle(Rc, jnp.eye(3))) == pytest.approx(np.pi / 6, abs=1e-4)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="d6"):
        _geometry.rotation_6d_to_matrix(jnp.zeros((4, 5)))
    with pytest.raises(ValueError, match="R"):
        _geometry.matrix_to_quat(jnp.zeros((3, 4)))
