"""Rotations and rigid transforms in JAX (batched over any leading axes, jittable).

Conventions:
- Rotation matrices act on column vectors: ``p' = R @ p``.
- The 6-D rotation representation (Zhou et al., CVPR 2019) is the first two *columns* of ``R``
  concatenated: ``d6 = [R[:, 0], R[:, 1]]``; ``rotation_6d_to_matrix`` orthonormalises them by
  Gram-Schmidt and completes the frame with a cross product.
- Rotation vectors (axis-angle) ``r = angle * axis``, angle in radians.
- Quaternions are ``(w, x, y, z)``, scalar first (MuJoCo's convention), unit norm. The
  quaternion helpers take ``xp`` (``jax.numpy`` or ``numpy``): the simulator uses them on both.
- An SE(3) transform is a pair ``(R (..., 3, 3), t (..., 3))`` meaning ``p -> R p + t``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-8


def _check_last(x, shape: tuple[int, ...], name: str):
    x = jnp.asarray(x)
    if x.ndim < len(shape) or tuple(x.shape[-len(shape):]) != shape:
        want = ", ".join(map(str, shape))
        raise ValueError(f"{name}: expected shape (..., {want}), got {x.shape}")
    return x


def _normalize(v, axis=-1):
    n = jnp.linalg.norm(v, axis=axis, keepdims=True)
    return v / jnp.maximum(n, _EPS)


def rotation_6d_to_matrix(d6):
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two 3-vectors; they become columns 0 and 1."""
    d6 = _check_last(d6, (6,), "d6")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rotation_6d(R):
    """(..., 3, 3) -> (..., 6): the first two columns, concatenated."""
    R = _check_last(R, (3, 3), "R")
    return jnp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def geodesic_angle(R1, R2):
    """Angle (rad, in [0, pi]) of the relative rotation ``R1^T R2``; (..., 3, 3) x2 -> (...).

    ``acos((tr - 1) / 2)`` with the cosine clipped to ``[-1 + 1e-6, 1 - 1e-6]`` so the value and
    its gradient stay finite at 0 and pi (the clip costs < 2e-3 rad at those ends).
    """
    R1 = _check_last(R1, (3, 3), "R1")
    R2 = _check_last(R2, (3, 3), "R2")
    tr = jnp.einsum("...ji,...ji->...", R1, R2)  # trace(R1^T R2)
    cos = jnp.clip((tr - 1.0) / 2.0, -1.0 + 1e-6, 1.0 - 1e-6)
    return jnp.arccos(cos)


def _skew(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rotvec_to_matrix(r):
    """Rodrigues: (..., 3) rotation vector -> (..., 3, 3). Taylor-expanded near 0 (finite grads)."""
    r = _check_last(r, (3,), "rotvec")
    th2 = jnp.sum(r * r, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    K = _skew(r)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_rotvec(R):
    """(..., 3, 3) -> (..., 3) rotation vector with angle in [0, pi]; via the quaternion (robust
    at 0 and near pi)."""
    return quat_to_rotvec(matrix_to_quat(R))


def quat_to_rotvec(q):
    """(..., 4) unit quaternion (w, x, y, z) -> (..., 3) rotation vector, angle in [0, pi]."""
    q = _check_last(q, (4,), "quat")
    q = _normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)  # w >= 0 -> angle <= pi
    w, v = q[..., 0], q[..., 1:]
    s = jnp.linalg.norm(v, axis=-1)
    ang = 2.0 * jnp.arctan2(s, w)
    small = s < 1e-7
    scale = jnp.where(small, 2.0 / jnp.maximum(w, _EPS), ang / jnp.where(small, 1.0, s))
    return v * scale[..., None]


def rotvec_to_quat(v, xp=jnp):
    """(..., 3) rotation vector -> (..., 4) unit quaternion (w, x, y, z); smooth at 0.

    ``xp`` is ``jax.numpy`` or ``numpy`` (the MuJoCo C backend's float64 path)."""
    th2 = xp.sum(v * v, axis=-1, keepdims=True)
    th = xp.sqrt(th2 + 1e-30)
    half = 0.5 * th
    small = th2 < 1e-12
    s = xp.where(small, 0.5 - th2 / 48.0, xp.sin(half) / xp.where(small, 1.0, th))
    return xp.concatenate([xp.cos(half), v * s], axis=-1)


def quat_to_matrix(q, xp=jnp):
    """(..., 4) unit quaternion (w, x, y, z) -> (..., 3, 3) rotation matrix."""
    w, x, y, z = (q[..., i] for i in range(4))
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_mul(a, b, xp=jnp):
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return xp.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def yaw_to_quat(yaw, xp=jnp):
    """(...) rotation angle about +z -> (..., 4) quaternion."""
    z = xp.zeros_like(yaw)
    return xp.stack([xp.cos(yaw / 2), z, z, xp.sin(yaw / 2)], axis=-1)


def matrix_to_quat(R):
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: computes all four candidate quaternions and keeps, per item, the one
    built on the largest diagonal term (numerically safe for every rotation).
    """
    R = _check_last(R, (3, 3), "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    m01, m02, m10 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0]
    m12, m20, m21 = R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    diag = jnp.stack([tr, m00, m11, m22], -1)
    idx = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def se3_compose(T1, T2):
    """(R1, t1) ∘ (R2, t2): apply T2 first, then T1. Returns (R1 R2, R1 t2 + t1)."""
    R1, t1 = T1
    R2, t2 = T2
    return R1 @ R2, jnp.einsum("...ij,...j->...i", R1, t2) + t1


def se3_inverse(T):
    """(R, t)^-1 = (R^T, -R^T t)."""
    R, t = T
    Rt = jnp.swapaxes(R, -1, -2)
    return Rt, -jnp.einsum("...ij,...j->...i", Rt, t)


def se3_apply(T, points):
    """Apply (R, t) to points (..., N, 3) -> (..., N, 3)."""
    R, t = T
    return jnp.einsum("...ij,...nj->...ni", R, points) + t[..., None, :]


def clip_rotvec(r, max_angle: float = jnp.pi / 6):
    """Scale each rotation vector (..., 3) so its angle is at most ``max_angle`` (rad; default
    30°, the servo's limit); the axis is kept."""
    r = _check_last(r, (3,), "rotvec")
    th = jnp.linalg.norm(r, axis=-1, keepdims=True)
    return r * jnp.minimum(1.0, max_angle / jnp.maximum(th, _EPS))


def clip_rotation(R, max_angle: float = jnp.pi / 6):
    """Clip rotation matrices (..., 3, 3) to at most ``max_angle`` about the same axis."""
    return rotvec_to_matrix(clip_rotvec(matrix_to_rotvec(R), max_angle))


# --------------------------------------------------------------------------------------------
# point clouds: squared distances, Chamfer, nearest points


def check_points(x, name: str, min_rank: int = 2):
    """``x`` as a JAX array of clouds ``(..., N, 3)`` (``min_rank`` 3: a set ``(K, N, 3)``);
    ValueError naming ``name`` for a wrong shape or an empty cloud / set."""
    x = jnp.asarray(x)
    if x.ndim < min_rank or x.shape[-1] != 3:
        want = "(..., N, 3)" if min_rank == 2 else "(K, N, 3)"
        raise ValueError(f"{name}: expected shape {want}, got {x.shape}")
    if x.shape[-2] == 0:
        raise ValueError(f"{name}: the cloud is empty (shape {x.shape})")
    if min_rank == 3 and x.shape[0] == 0:
        raise ValueError(f"{name}: the set of clouds is empty (shape {x.shape})")
    return x


def squared_distances(a, b):
    """(..., N, 3), (..., M, 3) -> (..., N, M) squared Euclidean distances (clipped at 0)."""
    aa = jnp.sum(a * a, axis=-1)[..., :, None]
    bb = jnp.sum(b * b, axis=-1)[..., None, :]
    ab = jnp.einsum("...nd,...md->...nm", a, b)
    return jnp.maximum(aa + bb - 2.0 * ab, 0.0)


def chamfer(a, b):
    """Symmetric Chamfer distance, batched over matching (broadcastable) leading axes.

    a: (..., N, 3), b: (..., M, 3) -> (...). Sum of the two directional means of squared
    nearest-neighbour distances (units: the clouds' units squared, m² for world-frame clouds),
    the convention of the authors' evaluation code. Jittable and differentiable.
    """
    a = check_points(a, "a")
    b = check_points(b, "b")
    d = squared_distances(a, b)
    return jnp.mean(jnp.min(d, axis=-1), axis=-1) + jnp.mean(jnp.min(d, axis=-2), axis=-1)


def manipulation_mask(cloud, point, k: int = 50):
    """0/1 float mask (..., N) of the ``k`` points of ``cloud`` (..., N, 3) nearest ``point``.

    ``point`` is (..., 3) for one gripper or (..., G, 3) for several; with several the mask is
    the union (a point is 1 if it is among the k nearest of any gripper). Jittable.
    """
    cloud = jnp.asarray(cloud)
    point = jnp.asarray(point)
    if cloud.ndim < 2 or cloud.shape[-1] != 3:
        raise ValueError(f"cloud: expected (..., N, 3), got {cloud.shape}")
    if point.shape[-1] != 3:
        raise ValueError(f"point: expected (..., 3) or (..., G, 3), got {point.shape}")
    n = cloud.shape[-2]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    pts = point if point.ndim == cloud.ndim else point[..., None, :]  # (..., G, 3)
    d = squared_distances(pts, cloud)  # (..., G, N)
    kth = -jax.lax.top_k(-d, k)[0][..., -1:]  # k-th smallest distance per gripper
    return jnp.any(d <= kth, axis=-2).astype(cloud.dtype)
