"""Tissue retraction: tool-pose contexts, target plane, success and tool-collision checks.

The context is the pose of the rigid cylindrical tool (a capsule on a mocap body) plus the
target plane. The tissue size is a scene parameter (``TissueConfig``), not a per-context one:
all environments of a batch share ONE ``MjModel``, so different tissue sizes are different
scenes. The tool is sampled above the tissue, inside the region the flap sweeps when it is
folded back toward the anchor, so that some retraction directions hit it and others do not.
"""

from __future__ import annotations

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from diffdef_jax.sim.checks import as_numeric
from diffdef_jax.sim.scene import Scene, TissueConfig, quat_mul, quat_to_mat

SUCCESS_FRACTION = 0.99  # DESIGN §2: >= 99% of tissue points past the plane...
MAX_ACTIONS = 6  # ... with no tool contact within 6 actions
CONTACT_MARGIN = 5e-4  # m, added to radius sums for the geometric contact test


@struct.dataclass
class RetractionContext:
    """Tool pose and target plane (all world frame). Leading batch dims allowed."""

    tool_pos: jax.Array  # (3,) capsule centre
    tool_quat: jax.Array  # (4,) w,x,y,z; the capsule axis is the body's local x axis
    plane_point: jax.Array  # (3,)
    plane_normal: jax.Array  # (3,) unit; points past the plane have dot(p - point, n) > 0


@gin.configurable(module="diffdef_jax.sim.tasks.retraction")
def sample_context(key: jax.Array, cfg: TissueConfig | None = None,
                   x_range: tuple[float, float] = (-0.5, 0.5),
                   y_range: tuple[float, float] = (0.1, 0.6),
                   z_range: tuple[float, float] = (0.35, 0.8),
                   max_tilt: float = 0.35) -> RetractionContext:
    """Sample a tool pose; ranges are fractions of the tissue length above its top layer.

    x: offset from the tissue centre line (times ``width``), y: distance from the anchored edge
    (times ``length``), z: height above the top layer (times ``length``); yaw uniform in
    [0, pi), tilt (rotation about the tool's own horizontal normal) uniform in +-max_tilt rad.
    Vmappable over ``key``.
    """
    cfg = TissueConfig() if cfg is None else cfg
    kx, ky, kz, kyaw, ktilt = jax.random.split(key, 5)
    u = lambda k, lo, hi: jax.random.uniform(k, (), jnp.float32, lo, hi)
    top = cfg.height + cfg.thickness
    pos = jnp.stack([u(kx, *x_range) * cfg.width, u(ky, *y_range) * cfg.length,
                     top + u(kz, *z_range) * cfg.length])
    yaw, tilt = u(kyaw, 0.0, np.pi), u(ktilt, -max_tilt, max_tilt)
    q_yaw = jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
    q_tilt = jnp.stack([jnp.cos(tilt / 2), 0.0, jnp.sin(tilt / 2), 0.0])  # about local y
    return RetractionContext(
        tool_pos=pos, tool_quat=quat_mul(q_yaw, q_tilt, xp=jnp),
        plane_point=jnp.array([0.0, cfg.length / 2, 0.0], jnp.float32),
        plane_normal=jnp.array([0.0, -1.0, 0.0], jnp.float32))


def default_context(cfg: TissueConfig | None = None, tool_pos=None, tool_quat=None):
    """A fixed context (tool above the tissue middle, along x) for tests and demos."""
    cfg = TissueConfig() if cfg is None else cfg
    pos = (0.0, cfg.length / 2, cfg.height + cfg.thickness + 0.5 * cfg.length)
    return RetractionContext(
        tool_pos=jnp.asarray(pos if tool_pos is None else tool_pos, jnp.float32),
        tool_quat=jnp.asarray((1.0, 0, 0, 0) if tool_quat is None else tool_quat, jnp.float32),
        plane_point=jnp.array([0.0, cfg.length / 2, 0.0], jnp.float32),
        plane_normal=jnp.array([0.0, -1.0, 0.0], jnp.float32))


def validate_context(scene: Scene, ctx: RetractionContext) -> None:
    """Host-side checks (numeric dtype, shapes, finiteness, unit quaternion/normal, the tool
    clear of the tissue at rest); raises ValueError."""
    if not isinstance(ctx, RetractionContext):
        raise ValueError(f"retraction needs a RetractionContext, got {type(ctx).__name__}")
    shapes = dict(tool_pos=3, tool_quat=4, plane_point=3, plane_normal=3)
    batch = None
    for name, n in shapes.items():
        a = np.asarray(as_numeric(getattr(ctx, name), f"context.{name}"))
        if a.ndim < 1 or a.shape[-1] != n:
            raise ValueError(f"context.{name} must have shape (..., {n}), got {a.shape}")
        if batch is None:
            batch = a.shape[:-1]
        elif a.shape[:-1] != batch:
            raise ValueError(f"context.{name} batch shape {a.shape[:-1]} != {batch}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"context.{name} contains NaN/inf")
    for name in ("tool_quat", "plane_normal"):
        nrm = np.linalg.norm(np.asarray(getattr(ctx, name)), axis=-1)
        if np.any(np.abs(nrm - 1) > 1e-3):
            raise ValueError(f"context.{name} must be unit length, got norms {nrm.ravel()[:4]}")
    p0, p1, rad = tool_capsule(scene, ctx, xp=np)
    d = np.sqrt(_seg_dist2(scene.rest_pos, np.asarray(p0)[..., None, :],
                           np.asarray(p1)[..., None, :], np))
    if np.any(d.min(-1) < rad + scene.particle_radius):
        raise ValueError("impossible context: the tool intersects the tissue at rest "
                         f"(closest particle {d.min():.4f} m from the tool axis < "
                         f"{rad + scene.particle_radius:.4f} m)")


def context_mocap(scene: Scene, ctx: RetractionContext):
    """Context -> (pos (1, 3), quat (1, 4)) of the context mocap bodies (the tool)."""
    return ctx.tool_pos[None], ctx.tool_quat[None]


def tool_capsule(scene: Scene, ctx: RetractionContext, xp=jnp):
    """World-frame tool capsule: segment end points p0, p1 (..., 3) and radius (float)."""
    cfg: TissueConfig = scene.cfg
    axis = quat_to_mat(xp.asarray(ctx.tool_quat), xp=xp)[..., :, 0]
    c = xp.asarray(ctx.tool_pos)
    half = cfg.tool_half_length
    return c - half * axis, c + half * axis, float(cfg.tool_radius)


def _seg_dist2(p, a, b, xp):
    """Squared distance from points to a segment, without a ``p``-sized temporary per term:
    |d|^2 - 2 t (d . ab) + t^2 |ab|^2 with d = p - a (the C backend checks every physics step of
    a batch, ~350k points per action)."""
    ab = b - a
    d = p - a
    dab = xp.einsum("...k,...k->...", d, ab)
    ab2 = xp.einsum("...k,...k->...", ab, ab)
    t = xp.clip(dab / xp.maximum(ab2, 1e-12), 0.0, 1.0)
    return xp.maximum(xp.einsum("...k,...k->...", d, d) - 2 * t * dab + t * t * ab2, 0.0)


def tool_contact(scene: Scene, particles, ctx: RetractionContext, xp=jnp):
    """True when any particle sphere touches the tool capsule (geometric, both backends).

    ``particles`` (P, 3) with an unbatched context, or (B, P, 3) with a (B,) context.
    """
    p0, p1, rad = tool_capsule(scene, ctx, xp=xp)
    reach = rad + scene.particle_radius + CONTACT_MARGIN
    return xp.any(_seg_dist2(particles, p0[..., None, :], p1[..., None, :], xp) < reach * reach,
                  axis=-1)


def past_plane_fraction(particles, ctx: RetractionContext, xp=jnp):
    """Share of particles strictly past the target plane: dot(p - point, normal) > 0."""
    s = xp.sum((particles - ctx.plane_point[..., None, :]) * ctx.plane_normal[..., None, :], -1)
    return xp.mean((s > 0).astype(xp.float32), axis=-1)


def success(particles, ctx: RetractionContext, any_contact, xp=jnp):
    """Trial success: past-plane share >= 99% and no tool contact so far."""
    return (past_plane_fraction(particles, ctx, xp) >= SUCCESS_FRACTION) & ~any_contact
