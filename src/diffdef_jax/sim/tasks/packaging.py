"""Object packaging: the pillow-and-box scene, box-pose contexts and the coverage check.

Scene (``PillowConfig``, ``build``): an ``nx x ny x nz`` pillow lattice centred at the origin
resting on the floor (index order ``(i, j, k)`` row-major); two grippers hold the middle of the
top edge of the ``-x`` and ``+x`` faces; the open box (5 geoms on one mocap body) is placed by
the context. The context is the box's position on the floor and its yaw. The pillow size is a
scene parameter: one shared ``MjModel`` per batch, so different pillow sizes are different
scenes. The box is sampled away from the pillow so that the pillow always starts outside it.
"""

from __future__ import annotations

import dataclasses
import itertools

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from diffdef_jax.geometry import quat_to_matrix as quat_to_mat
from diffdef_jax.geometry import yaw_to_quat
from diffdef_jax.sim import camera as cam_lib
from diffdef_jax.sim.checks import as_numeric
from diffdef_jax.sim.scene import (
    E_CONAFF,
    E_CONTYPE,
    PhysicsConfig,
    Scene,
    box_faces,
    check_steps,
    check_types,
    edges_xml,
    finish_scene,
    fmt_vec,
    grasp_xml,
    header_xml,
    lattice_edges,
    particle_xml,
)
from diffdef_jax.sim.tasks.base import Task

BOX_SAMPLES_PER_FACE = 16  # context surface samples per box face side (16^2 per face)


@gin.configurable(module="diffdef_jax.sim.tasks.packaging")
@dataclasses.dataclass(frozen=True)
class PillowConfig:
    """Packaging scene: ``nx x ny x nz`` pillow lattice (default 5x5x2, 2 cm spacing) + open box.

    The box inner footprint (``box_inner_half``) is smaller than the pillow along x by default,
    so the pillow must be squeezed (the grippers hold its -x and +x faces) to fit.
    """

    nx: int = 5
    ny: int = 5
    nz: int = 2
    spacing: float = 0.02
    mass: float = 0.1
    radius_frac: float = 0.35
    box_inner_half: tuple[float, float] = (0.045, 0.06)
    box_wall_height: float = 0.03  # inner wall height (m)
    box_wall_thickness: float = 0.005  # half thickness (m)
    steps_per_action: int = 50
    settle_steps: int = 50
    physics: PhysicsConfig = PhysicsConfig(max_contact_points=64)

    def validate(self) -> None:
        check_types(self)
        if min(self.nx, self.ny) < 2 or self.nz < 2:
            raise ValueError(f"pillow needs nx, ny, nz >= 2, got {self.nx}x{self.ny}x{self.nz}")
        for name in ("spacing", "mass", "radius_frac", "box_wall_height", "box_wall_thickness"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"pillow {name} must be finite and > 0, got {v}")
        if len(self.box_inner_half) != 2 or min(self.box_inner_half) <= 0:
            raise ValueError(
                f"box_inner_half must be two positive numbers, got {self.box_inner_half}")
        if self.radius_frac >= 0.5:
            raise ValueError("radius_frac must be < 0.5 (particles would overlap)")
        check_steps(self)
        self.physics.validate()


def build(cfg: PillowConfig | None = None) -> Scene:
    """The packaging scene of ``cfg`` (None: the gin-configured ``PillowConfig()``)."""
    cfg = PillowConfig() if cfg is None else cfg
    if not isinstance(cfg, PillowConfig):
        raise ValueError(f"packaging needs a PillowConfig, got {type(cfg).__name__}")
    cfg.validate()
    ph = cfg.physics
    nx, ny, nz, h = cfg.nx, cfg.ny, cfg.nz, cfg.spacing
    r = cfg.radius_frac * h
    ids = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    pos = np.zeros((nx * ny * nz, 3))
    z0 = r + 0.001
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        pos[ids[i, j, k]] = (-(nx - 1) * h / 2 + i * h, -(ny - 1) * h / 2 + j * h, z0 + k * h)
    anchored = np.zeros(len(pos), bool)
    mp = cfg.mass / len(pos)
    ten, eq = edges_xml(lattice_edges(ids), ph)
    jm = ny // 2
    patches = []
    for i in (0, nx - 1):
        patch = [int(ids[i, jm, nz - 1]), int(ids[i, jm, nz - 2]), int(ids[i, jm - 1, nz - 1])]
        if jm + 1 < ny:
            patch.append(int(ids[i, jm + 1, nz - 1]))
        patches.append(patch)
    for g, patch in enumerate(patches):
        eq += grasp_xml(g, patch, pos, ph)
    hx, hy = cfg.box_inner_half
    H, t = cfg.box_wall_height, cfg.box_wall_thickness
    # box frame: origin at the centre of the inner floor footprint at floor level
    boxes = [(0, 0, t, hx + 2 * t, hy + 2 * t, t),
             (-hx - t, 0, H / 2 + t, t, hy + 2 * t, H / 2 + t),
             (hx + t, 0, H / 2 + t, t, hy + 2 * t, H / 2 + t),
             (0, -hy - t, H / 2 + t, hx, t, H / 2 + t),
             (0, hy + t, H / 2 + t, hx, t, H / 2 + t)]
    box_xml = "".join(
        f'<geom name="box{k}" type="box" pos="{fmt_vec(b[:3])}" size="{fmt_vec(b[3:])}" '
        f'contype="{E_CONTYPE}" conaffinity="{E_CONAFF}" condim="1" rgba=".6 .6 .3 1"/>\n'
        for k, b in enumerate(boxes))
    grips = "".join(
        f'<body name="gripper{g}" mocap="true" pos="{fmt_vec(pos[p[0]])}">'
        f'<site name="gripper{g}_site" size="0.004" rgba="0 1 0 1"/></body>\n'
        for g, p in enumerate(patches))
    bodies = "".join(particle_xml(p, pos[p], r, mp, ph, False) for p in range(len(pos)))
    xml = header_xml("pillow_packaging", ph) + f"""
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 .1" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}"
          condim="1" rgba=".8 .8 .8 1"/>
{grips}    <body name="box" mocap="true" pos="0.25 0 0">
{box_xml}    </body>
{bodies}  </worldbody>
  <tendon>
{ten}  </tendon>
  <equality>
{eq}  </equality>
</mujoco>
"""
    return finish_scene(TASK, cfg, xml, pos, anchored, patches,
                   [f"gripper{g}" for g in range(len(patches))], ["box"],
                   [f"box{k}" for k in range(5)], box_faces(ids), r, (nx, ny, nz))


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
    TASK._check_type(ctx)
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
    return inside_box_fraction(scene, particles, ctx, xp) >= TASK.success_fraction


def task_fraction(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """The share the task scores: particles inside the box's footprint."""
    return inside_box_fraction(scene, particles, ctx, xp=xp)


def views(key, scene: Scene, particles, ctx: PackagingContext, cam, num_points: int,
          context_points: int, noise_std: float = 0.0, subdiv: int = 5):
    """Pillow and box views of ONE environment (``camera.packaging_views``)."""
    centers, half, rots = box_geoms(scene, ctx, xp=jnp)
    return cam_lib.packaging_views(key, particles, jnp.asarray(scene.surface_faces), centers,
                                   jnp.asarray(half, jnp.float32), rots, cam,
                                   num_points=num_points, context_points=context_points,
                                   noise_std=noise_std, subdiv=subdiv,
                                   n_per_face=BOX_SAMPLES_PER_FACE)


def camera_fit_points(scene: Scene) -> np.ndarray:
    """The rest pillow plus the region the boxes are sampled in."""
    return np.concatenate([scene.rest_pos, [[0.0, -0.3, 0.0], [0.35, 0.3, 0.05]]])


def scripted_actions(scene: Scene, ctx: PackagingContext, num_actions: int) -> np.ndarray:
    """Lift the pillow, carry it over the box, lower it (three phases of the actions)."""
    a = np.zeros((num_actions, scene.num_grippers, 6), np.float32)
    box = np.asarray(ctx.box_pos, np.float64)
    start = scene.rest_pos.mean(0)
    d = np.array([box[0] - start[0], box[1] - start[1], 0.0])
    lift = 0.05
    phases = np.array_split(np.arange(num_actions), 3) if num_actions >= 3 else [
        np.arange(num_actions)] * 3
    for k, idx in enumerate(phases):
        step = [np.array([0, 0, lift]), d, np.array([0, 0, -0.6 * lift])][k]
        if len(idx):
            a[idx, :, :3] += (step / len(idx)).astype(np.float32)
    return a


TASK = Task(
    name="packaging",
    config_type=PillowConfig,
    context_type=PackagingContext,
    build=build,
    sample_context=sample_context,
    validate_context=validate_context,
    context_mocap=context_mocap,
    tool_contact=tool_contact,
    task_fraction=task_fraction,
    views=views,
    camera_fit_points=camera_fit_points,
    camera_direction=(-0.3, -0.4, 1.0),
    max_plans=10,
    z_scale=0.1,
    release_at_end=True,
    has_tool=False,
    demo_every_strategy=False,
    mode_value_label="final pillow yaw (rad)",
    # lift the pillow
    controller_pre_range=((-0.3, 0.3), (-0.3, 0.3), (0.0, 0.6)),
    default_context=default_context,
    scripted_actions=scripted_actions,
    fraction_label="pillow points inside the box",
    render_azimuth=110.0,
    context_label="box",
    skin_rgba=(0.93, 0.90, 0.80, 1.0),
)
