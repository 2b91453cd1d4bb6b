"""Object packaging: box-pose contexts and the inside-the-box coverage check.

The context is the open box's position on the floor and its yaw (one mocap body carrying the
5 box geoms). The pillow size is a scene parameter (``PillowConfig``): one shared ``MjModel``
per batch, so different pillow sizes are different scenes. The box is sampled away from the
pillow so that the pillow always starts outside it.
"""

from __future__ import annotations

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from diffdef_jax.sim.checks import as_numeric
from diffdef_jax.sim.scene import PillowConfig, Scene, quat_to_mat, yaw_to_quat

SUCCESS_FRACTION = 0.99  # DESIGN §2: stop at >= 99% of points inside the box footprint
MAX_ACTIONS = 10


@struct.dataclass
class PackagingContext:
    """Box pose (world frame). Leading batch dims allowed."""

    box_pos: jax.Array  # (3,) centre of the inner floor footprint at floor level (z = 0)
    box_yaw: jax.Array  # () rad


@gin.configurable(module="diffdef_jax.sim.tasks.packaging")
def sample_context(key: jax.Array, cfg: PillowConfig | None = None,
                   radius_range: tuple[float, float] = (0.17, 0.25),
                   bearing_range: tuple[float, float] = (-0.6, 0.6)) -> PackagingContext:
    """Box centre at distance ``radius_range`` (m) from the pillow centre, bearing (rad) around
    +x in ``bearing_range``, yaw uniform in [-pi, pi). Vmappable over ``key``."""
    del cfg  # the ranges are absolute; cfg kept for a uniform signature
    kr, kb, ky = jax.random.split(key, 3)
    rad = jax.random.uniform(kr, (), jnp.float32, *radius_range)
    bearing = jax.random.uniform(kb, (), jnp.float32, *bearing_range)
    yaw = jax.random.uniform(ky, (), jnp.float32, -np.pi, np.pi)
    pos = jnp.stack([rad * jnp.cos(bearing), rad * jnp.sin(bearing), jnp.float32(0.0)])
    return PackagingContext(box_pos=pos, box_yaw=yaw)


def default_context(pos=(0.22, 0.0, 0.0), yaw=0.0) -> PackagingContext:
    return PackagingContext(box_pos=jnp.asarray(pos, jnp.float32),
                            box_yaw=jnp.asarray(yaw, jnp.float32))


def validate_context(scene: Scene, ctx: PackagingContext) -> None:
    """Host-side checks; raises ValueError on bad shapes, NaN, or a box overlapping the pillow."""
    if not isinstance(ctx, PackagingContext):
        raise ValueError(f"packaging needs a PackagingContext, got {type(ctx).__name__}")
    pos = np.asarray(as_numeric(ctx.box_pos, "context.box_pos"))
    yaw = np.asarray(as_numeric(ctx.box_yaw, "context.box_yaw"))
    if pos.ndim < 1 or pos.shape[-1] != 3 or pos.shape[:-1] != yaw.shape:
        raise ValueError(
            f"box_pos must be (..., 3) and box_yaw (...), got {pos.shape}, {yaw.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(yaw))):
        raise ValueError("packaging context contains NaN/inf")
    cfg: PillowConfig = scene.cfg
    box_r = np.hypot(cfg.box_inner_half[0] + 2 * cfg.box_wall_thickness,
                     cfg.box_inner_half[1] + 2 * cfg.box_wall_thickness)
    pil_r = np.hypot(*(scene.rest_pos[:, :2].max(0) - scene.rest_pos[:, :2].min(0))) / 2
    dist = np.linalg.norm(pos[..., :2] - scene.rest_pos[:, :2].mean(0), axis=-1)
    if np.any(dist < box_r + pil_r + scene.particle_radius):
        raise ValueError("impossible context: the box overlaps the pillow's start position "
                         f"(centre distance {dist.min():.3f} m < {box_r + pil_r:.3f} m)")


def context_mocap(scene: Scene, ctx: PackagingContext):
    """Context -> (pos (1, 3), quat (1, 4)) of the box mocap body."""
    return ctx.box_pos[None], yaw_to_quat(ctx.box_yaw, xp=jnp)[None]


def box_geoms(scene: Scene, ctx: PackagingContext, xp=jnp):
    """World-frame box geoms: centers (..., 5, 3), half sizes (5, 3), rotations (..., 5, 3, 3)."""
    m = scene.mj_model
    gid = scene.context_geom_ids
    local_pos, half = np.asarray(m.geom_pos[gid]), np.asarray(m.geom_size[gid])
    R = quat_to_mat(yaw_to_quat(xp.asarray(ctx.box_yaw), xp=xp), xp=xp)  # (..., 3, 3)
    centers = xp.asarray(ctx.box_pos)[..., None, :] + xp.einsum("...ij,kj->...ki", R, local_pos)
    rots = xp.broadcast_to(R[..., None, :, :], R.shape[:-2] + (len(gid), 3, 3))
    return centers, half, rots


def inside_box_fraction(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """Share of particles inside the box's inner footprint (x-y, box frame)."""
    cfg: PillowConfig = scene.cfg
    c, s = xp.cos(ctx.box_yaw)[..., None], xp.sin(ctx.box_yaw)[..., None]
    d = particles[..., :2] - xp.asarray(ctx.box_pos)[..., None, :2]
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    hx, hy = cfg.box_inner_half
    inside = (xp.abs(lx) < hx) & (xp.abs(ly) < hy)
    return xp.mean(inside.astype(xp.float32), axis=-1)


def tool_contact(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """Packaging has no tool: always False (shape of the batch)."""
    return xp.zeros(particles.shape[:-2], bool)


def success(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    return inside_box_fraction(scene, particles, ctx, xp) >= SUCCESS_FRACTION
