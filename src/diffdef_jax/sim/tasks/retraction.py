"""Tissue retraction: the tissue scene, tool-pose contexts, target plane, success and contact.

Scene (``TissueConfig``, ``build``): a ``rows x cols x layers`` lattice; columns along x in
``[-width/2, width/2]``, rows along y in ``[0, length]``, the row at ``y = 0`` anchored; layers
stacked in z from ``height``. The grasp particle is on the top layer in the middle of the free
edge (``y = length``). Particle index order ``(layer, row, col)`` row-major.

The context is the pose of the rigid cylindrical tool (a capsule on a mocap body) plus the
target plane ``y = length/2`` (normal ``-y``: particles with ``y < length/2`` are past it). The
tissue size is a scene parameter, not a per-context one: all environments of a batch share ONE
``MjModel``, so different tissue sizes are different scenes. The tool is sampled above the
tissue, inside the region the flap sweeps when it is folded back toward the anchor, so that
some retraction directions hit it and others do not.
"""

from __future__ import annotations

import dataclasses
import itertools

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from diffdef_jax.geometry import quat_mul
from diffdef_jax.geometry import quat_to_matrix as quat_to_mat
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
    fmt,
    fmt_vec,
    grasp_xml,
    header_xml,
    lattice_edges,
    particle_xml,
)
from diffdef_jax.sim.tasks.base import Task

CONTACT_MARGIN = 5e-4  # m, added to radius sums for the geometric contact test


@gin.configurable(module="diffdef_jax.sim.tasks.retraction")
@dataclasses.dataclass(frozen=True)
class TissueConfig:
    """Tissue-retraction scene: ``rows x cols x layers`` lattice (default 6x6x2, 6 cm square)."""

    rows: int = 6  # along y (row 0 anchored)
    cols: int = 6  # along x
    layers: int = 2
    length: float = 0.06  # y extent, anchor to free edge (m)
    width: float = 0.06  # x extent (m)
    thickness: float = 0.006  # distance between the bottom and top layer (m)
    height: float = 0.10  # z of the bottom layer above the floor (m)
    mass: float = 0.02  # total (kg)
    radius_frac: float = 0.3  # particle radius / in-plane spacing
    tool_radius: float = 0.005
    tool_half_length: float = 0.03
    grasp_patch: bool = True  # also tie the in-plane and below neighbours to the gripper
    steps_per_action: int = 50
    settle_steps: int = 50
    physics: PhysicsConfig = PhysicsConfig()

    def validate(self) -> None:
        check_types(self)
        if self.rows < 2 or self.cols < 2:
            raise ValueError(f"tissue needs rows, cols >= 2, got {self.rows}x{self.cols}")
        if self.layers < 2:
            raise ValueError(f"tissue needs >= 2 layers, got {self.layers}")
        for name in ("length", "width", "thickness", "mass", "radius_frac", "tool_radius",
                     "tool_half_length"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"tissue {name} must be finite and > 0, got {v}")
        if not (np.isfinite(self.height) and self.height > 0):
            raise ValueError(f"tissue height must be > 0, got {self.height}")
        if self.radius_frac >= 0.5:
            raise ValueError("radius_frac must be < 0.5 (particles would overlap)")
        check_steps(self)
        self.physics.validate()


def build(cfg: TissueConfig | None = None) -> Scene:
    """The retraction scene of ``cfg`` (None: the gin-configured ``TissueConfig()``)."""
    cfg = TissueConfig() if cfg is None else cfg
    if not isinstance(cfg, TissueConfig):
        raise ValueError(f"retraction needs a TissueConfig, got {type(cfg).__name__}")
    cfg.validate()
    ph = cfg.physics
    L, R, C = cfg.layers, cfg.rows, cfg.cols
    dx, dy = cfg.width / (C - 1), cfg.length / (R - 1)
    r = cfg.radius_frac * min(dx, dy)
    ids = np.arange(L * R * C).reshape(L, R, C)
    pos = np.zeros((L * R * C, 3))
    for l_, i, j in itertools.product(range(L), range(R), range(C)):
        pos[ids[l_, i, j]] = (-cfg.width / 2 + j * dx, i * dy,
                              cfg.height + l_ * cfg.thickness / (L - 1))
    anchored = np.zeros(L * R * C, bool)
    anchored[ids[:, 0, :].ravel()] = True
    mp = cfg.mass / (L * R * C)
    edges = [(a, b) for a, b in lattice_edges(ids) if not (anchored[a] and anchored[b])]
    ten, eq = edges_xml(edges, ph)
    gc = C // 2
    gp = int(ids[L - 1, R - 1, gc])
    patch = [gp]
    if cfg.grasp_patch:
        patch += [int(ids[L - 1, R - 1, gc - 1]), int(ids[L - 2, R - 1, gc])]
        if gc + 1 < C:
            patch.append(int(ids[L - 1, R - 1, gc + 1]))
    eq += grasp_xml(0, patch, pos, ph)
    bodies = "".join(particle_xml(p, pos[p], r, mp, ph, anchored[p]) for p in range(len(pos)))
    tool_z = cfg.height + cfg.thickness + 0.03
    xml = header_xml("tissue_retraction", ph) + f"""
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 .1" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}"
          condim="1" rgba=".8 .8 .8 1"/>
    <body name="gripper0" mocap="true" pos="{fmt_vec(pos[gp])}">
      <site name="gripper0_site" size="0.003" rgba="0 1 0 1"/>
    </body>
    <body name="tool" mocap="true" pos="0 {fmt(cfg.length / 2)} {fmt(tool_z)}">
      <geom name="tool" type="capsule" size="{fmt(cfg.tool_radius)} {fmt(cfg.tool_half_length)}"
            euler="0 1.5707963 0" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}" condim="1"
            rgba=".3 .3 .8 1"/>
    </body>
{bodies}  </worldbody>
  <tendon>
{ten}  </tendon>
  <equality>
{eq}  </equality>
</mujoco>
"""
    return finish_scene(TASK, cfg, xml, pos, anchored, [patch], ["gripper0"], ["tool"],
                   ["tool"], _tissue_faces(ids), r, (L, R, C))


def _tissue_faces(ids: np.ndarray) -> np.ndarray:
    # ids[layer, row, col] -> transpose to (col=x, row=y, layer=z) for _box_faces orientation
    return box_faces(np.transpose(ids, (2, 1, 0)))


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
    TASK._check_type(ctx)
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
    """Trial success: past-plane share >= the success line and no tool contact so far."""
    return (past_plane_fraction(particles, ctx, xp) >= TASK.success_fraction) & ~any_contact


def task_fraction(scene: Scene, particles, ctx: RetractionContext, xp=jnp):
    """The share the task scores: particles past the target plane."""
    return past_plane_fraction(particles, ctx, xp=xp)


def views(key, scene: Scene, particles, ctx: RetractionContext, cam, num_points: int,
          context_points: int, noise_std: float = 0.0, subdiv: int = 5):
    """Tissue and tool views of ONE environment (``camera.retraction_views``)."""
    p0, p1, r = tool_capsule(scene, ctx, xp=jnp)
    return cam_lib.retraction_views(key, particles, jnp.asarray(scene.surface_faces), p0, p1, r,
                                    cam, num_points=num_points, context_points=context_points,
                                    noise_std=noise_std, subdiv=subdiv)


def camera_fit_points(scene: Scene) -> np.ndarray:
    """The rest tissue plus the region its folds reach: what the task camera must frame."""
    c = scene.cfg
    return np.concatenate([scene.rest_pos, [[-c.width, 0.0, c.height],
                                            [c.width, c.length, c.height + 0.06]]])


def scripted_actions(scene: Scene, ctx: RetractionContext, num_actions: int) -> np.ndarray:
    """Fold the free edge back toward the anchor and up over ``num_actions`` equal actions."""
    a = np.zeros((num_actions, scene.num_grippers, 6), np.float32)
    L = float(scene.cfg.length)
    a[:, :, 1] = -0.9 * L / num_actions
    a[:, :, 2] = 0.6 * L / num_actions
    return a


TASK = Task(
    name="retraction",
    config_type=TissueConfig,
    context_type=RetractionContext,
    build=build,
    sample_context=sample_context,
    validate_context=validate_context,
    context_mocap=context_mocap,
    tool_contact=tool_contact,
    task_fraction=task_fraction,
    views=views,
    camera_fit_points=camera_fit_points,
    camera_direction=(0.0, -0.7, 1.0),
    max_plans=6,
    z_scale=1.0,
    release_at_end=False,
    has_tool=True,
    demo_every_strategy=True,
    mode_value_label="signed pull angle from straight back (rad)",
    # pull the free edge back toward the anchor (-y), sideways and up, where the goals are
    controller_pre_range=((-0.6, 0.6), (-0.9, 0.1), (0.0, 0.3)),
    default_context=default_context,
    scripted_actions=scripted_actions,
    fraction_label="points past the target plane",
    render_azimuth=60.0,
    context_label="tool",
    skin_rgba=(0.86, 0.52, 0.50, 1.0),
)
