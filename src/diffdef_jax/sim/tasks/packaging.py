"""Object packaging: a rectangular pillow, a box of random pose, continuous goal yaws.

Scene (``PillowConfig``, ``build``): an ``nx x ny x nz`` pillow lattice (default 6 x 4 x 2 at
2 cm: rectangular, its long side along x) centred at the origin resting on the floor (index
order ``(i, j, k)`` row-major); two grippers hold the middle of the top edge of the ``-x`` and
``+x`` faces (a patch symmetric about the face's centre line); the open box (5 geoms on one
mocap body, square, a bit smaller than the pillow's diagonal) is placed by the context.

The pillow's in-plane size is per context (``PackagingContext.pillow_scale`` = (sx, sy), drawn from
``PackagingRanges.pillow_scale``; the code's default is the reference size (1, 1) on both axes; the
default scene, ``configs/tasks/packaging.gin``, binds 0.8-1.0 per axis). The lattice is built ONCE
at the reference (``PillowConfig``: nx x ny x nz at ``spacing``) and scaled per context
(``size_scale``; ``sim.scene.ScaledLattice``): particle x by ``sx`` (the long side, the faces the
grippers hold) and y by ``sy`` about the pillow's centre, the tendon rest lengths and the grasp
anchors with them. Not scaled: z (the thickness, so the pillow still fits under the rim), the
particle spheres' radius, the mass, and the box (its inner side stays as configured).
Both backends simulate the same scaled model: MJX batches the size-dependent ``mjx.Model``
fields inside its ``vmap`` (``env.model_for``), the C backend passes one ``MjModel`` copy per
size to ``mujoco.rollout``. A scale of exactly (1, 1) is the reference model bit for bit; a
scene whose range is the reference size alone (the code's default) builds no ``ScaledLattice``
(``Scene.lattice`` None), so its model is the fixed-size scene's, shared unbatched by every
environment as before sizes. The box is not scaled, and the reference is the largest pillow the
default box holds at every yaw: larger ones are packed but turned by the walls once released
(``configs/tasks/packaging.gin`` gives the numbers), so that config's range is 0.8-1.0.

The context (``PackagingContext``, ranges in ``PackagingRanges``): the box's position on the
floor (its distance and bearing from the pillow's rest centre, so the pillow always starts
outside it) and yaw, and the ``NUM_GOALS`` pillow yaws relative to the box that the expert
demonstrates (``goal_yaw``), each uniform in (-pi, pi]: the box admits every yaw of the pillow,
compressing it where it must. All are drawn from the context key. The pillow is symmetric under
a half turn about the vertical, so a yaw ``y`` and ``y + pi`` give the same goal cloud: the
expert turns the pillow the short way and the demonstrations' ``mode_value`` is the final world
yaw modulo pi, in (-pi/2, pi/2] (``wrap_half_turn``). The eval's mode metrics compare goal
clouds by Chamfer (nearest demonstrated goal), so they see the same half-turn symmetry.

Coverage (``task_fraction``): the share of the pillow's surface samples (``SURFACE_SUBDIV**2``
per lattice surface triangle, as retraction's success share) inside the box's walls and below
its rim (box frame ``|x| < hx``, ``|y| < hy``, ``z < rim_height``): a pillow held above the box
scores 0, and the share moves in steps far finer than one particle.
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
from diffdef_jax.sim.checks import check_in_range, context_arrays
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
from diffdef_jax.sim.tasks.base import Task, size_components

BOX_SAMPLES_PER_FACE = 16  # context surface samples per box face side (16^2 per face)
SURFACE_SUBDIV = 4  # pillow surface samples per triangle = SURFACE_SUBDIV**2 (the coverage)
NUM_GOALS = 4  # demonstrated pillow yaws per context (the expert's strategies)
FOOTPRINT_YAWS = 90  # yaws over a quarter turn tried by box_footprint's rectangle fit


@gin.configurable(module="diffdef_jax.sim.tasks.packaging")
@dataclasses.dataclass(frozen=True)
class PackagingRanges:
    """Context ranges (``sample_context`` draws uniformly inside; ``validate_context`` rejects
    outside). Lengths in m, angles in rad.

    ``distance``: the box centre's horizontal distance from the pillow's rest centre;
    ``bearing``: its direction around +x; ``box_yaw``: the box's yaw; ``goal_yaw``: the
    pillow yaws the expert demonstrates, relative to the box (``NUM_GOALS`` per context, each
    uniform in the range: the default is the whole circle, every yaw is a valid goal).
    ``pillow_scale``: ``((sx_lo, sx_hi), (sy_lo, sy_hi))``, the ranges of the pillow's in-plane
    scale factors over the reference lattice (``PillowConfig``), x (its long side) and y drawn
    independently; the default is the reference size.
    """

    distance: tuple[float, float] = (0.18, 0.25)
    bearing: tuple[float, float] = (-0.6, 0.6)
    box_yaw: tuple[float, float] = (-float(np.pi), float(np.pi))
    goal_yaw: tuple[float, float] = (-float(np.pi), float(np.pi))
    #: Per-axis (x, y) ranges of ``PackagingContext.pillow_scale`` (factors of the reference
    #: lattice's particle spacing; dimensionless). Default: every pillow at the reference size.
    pillow_scale: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 1.0), (1.0, 1.0))

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            lo_hi = getattr(self, f.name)
            pairs = (tuple(lo_hi) if f.name == "pillow_scale"
                     and isinstance(lo_hi, (tuple, list)) and len(lo_hi) == 2 else (lo_hi,))
            for pair in pairs:
                ok = (isinstance(pair, (tuple, list)) and len(pair) == 2
                      and all(isinstance(v, (int, float, np.integer, np.floating))
                              and not isinstance(v, bool) and np.isfinite(v) for v in pair)
                      and pair[0] <= pair[1])
                if not ok or (f.name == "pillow_scale" and len(pairs) != 2):
                    what = ("((sx_lo, sx_hi), (sy_lo, sy_hi)), each" if f.name == "pillow_scale"
                            else "(lo, hi)")
                    raise ValueError(f"PackagingRanges.{f.name} must be {what} finite numbers "
                                     f"with lo <= hi, got {lo_hi!r}")
        for axis, (lo, hi) in zip("xy", self.pillow_scale, strict=True):
            if not (lo >= 0.5 and hi <= 2.0):
                raise ValueError(f"PackagingRanges.pillow_scale ({axis}) {(lo, hi)} must lie in "
                                 "[0.5, 2] (factors of the reference pillow)")
        for name in ("bearing", "box_yaw", "goal_yaw"):
            lo, hi = getattr(self, name)
            if lo < -np.pi - 1e-6 or hi > np.pi + 1e-6:
                raise ValueError(f"PackagingRanges.{name} must lie in [-pi, pi], got {(lo, hi)}")
        if self.distance[0] <= 0:
            raise ValueError(f"PackagingRanges.distance must be > 0, got {self.distance}")


@gin.configurable(module="diffdef_jax.sim.tasks.packaging")
@dataclasses.dataclass(frozen=True)
class PillowConfig:
    """Packaging scene: an ``nx x ny x nz`` pillow lattice (default 6x4x2 at 2 cm: 10 x 6 x 2 cm
    between particle centres, 11.4 x 7.4 x 3.4 cm over the particle spheres, rectangular, its
    long side along x) and an open box. The lattice is the REFERENCE pillow: a context's
    ``pillow_scale`` (``PackagingRanges.pillow_scale``) scales its x and y.

    The default box is square, inner side 12.6 cm: longer than the pillow's long side, a bit
    shorter than its diagonal over the spheres (13.1 cm), so at relative yaws of about 17-45 deg
    (mod 90 deg) the pillow fits only compressed: the expert squeezes it along its long axis
    (the grippers hold its -x and +x faces; ``experts.PackagingExpert.squeeze``) and the walls
    hold it compressed after the release. A box smaller still (e.g. 11 cm) takes the pillow in
    at every yaw but turns it by up to 0.7 rad once released (it re-expands against the walls),
    so that not every yaw is a resting goal; at 12.6 cm the released pillow keeps its yaw to
    within 0.13 rad (64 random contexts x 4 yaws, MuJoCo C). ``box_wall_height`` is the inner
    wall height above the box floor (``2 * box_wall_thickness`` thick): the rim is at
    ``rim_height`` above the box's base.
    """

    nx: int = 6
    ny: int = 4
    nz: int = 2
    spacing: float = 0.02
    mass: float = 0.1
    radius_frac: float = 0.35
    box_inner_half: tuple[float, float] = (0.063, 0.063)
    box_wall_height: float = 0.04  # inner wall height (m)
    box_wall_thickness: float = 0.005  # half thickness (m)
    steps_per_action: int = 50
    settle_steps: int = 50
    physics: PhysicsConfig = PhysicsConfig(max_contact_points=64)
    #: The context ranges of this scene (None: the gin-configured ``PackagingRanges()``).
    ranges: PackagingRanges | None = None

    @property
    def context_ranges(self) -> PackagingRanges:
        return PackagingRanges() if self.ranges is None else self.ranges

    @property
    def rim_height(self) -> float:
        """Height of the box's rim (its walls' top) above the box's base (m)."""
        return float(self.box_wall_height + 2 * self.box_wall_thickness)

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half sizes (x, y) of the rest pillow between particle centres (m), at the reference
        size (a context's are these times its ``pillow_scale``)."""
        return ((self.nx - 1) * self.spacing / 2, (self.ny - 1) * self.spacing / 2)

    @property
    def max_half_extent(self) -> tuple[float, float]:
        """Half sizes (x, y) between particle centres of the largest pillow of the context
        ranges (``PackagingRanges.pillow_scale``'s upper ends), m."""
        (_, sx), (_, sy) = self.context_ranges.pillow_scale
        return (self.half_extent[0] * sx, self.half_extent[1] * sy)

    @property
    def box_outer_radius(self) -> float:
        """Horizontal distance from the box centre to its outer corner (m)."""
        t2 = 2 * self.box_wall_thickness
        return float(np.hypot(self.box_inner_half[0] + t2, self.box_inner_half[1] + t2))

    def validate(self) -> None:
        check_types(self)
        if min(self.nx, self.ny) < 2 or self.nz < 2:
            raise ValueError(f"pillow needs nx, ny, nz >= 2, got {self.nx}x{self.ny}x{self.nz}")
        for name in ("spacing", "mass", "radius_frac", "box_wall_height", "box_wall_thickness"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"PillowConfig.{name} must be finite and > 0, got {v}")
        bh = self.box_inner_half
        if (not isinstance(bh, (tuple, list)) or len(bh) != 2
                or not all(np.isfinite(v) and v > 0 for v in bh)):
            raise ValueError(
                f"PillowConfig.box_inner_half must be two positive numbers, got {bh}")
        if self.radius_frac >= 0.5:
            raise ValueError("radius_frac must be < 0.5 (particles would overlap)")
        if self.ranges is not None and not isinstance(self.ranges, PackagingRanges):
            raise ValueError(f"PillowConfig.ranges must be a PackagingRanges, got "
                             f"{type(self.ranges).__name__}")
        rng = self.context_ranges
        rng.validate()
        (sx_lo, _), (sy_lo, sy_hi) = rng.pillow_scale
        if min(sx_lo, sy_lo) <= 2 * self.radius_frac:
            raise ValueError(
                f"PackagingRanges.pillow_scale {rng.pillow_scale}: a factor at or below "
                f"2 * radius_frac ({2 * self.radius_frac:g}) makes the particle spheres overlap")
        if (self.nx - 1) * sx_lo < (self.ny - 1) * sy_hi:
            raise ValueError(
                f"PackagingRanges.pillow_scale {rng.pillow_scale}: the pillow's long side must "
                f"stay along x at every scale (the grippers hold its -x and +x faces): "
                f"{self.nx - 1} * {sx_lo} < {self.ny - 1} * {sy_hi}")
        r = self.radius_frac * self.spacing
        # the largest pillow's short half side, spheres included
        short = min(self.max_half_extent) + r
        if min(bh) <= short:
            raise ValueError(
                f"PillowConfig.box_inner_half {tuple(bh)} m: the box is narrower than the "
                f"pillow's short side (the largest of the ranges: half {short:.4f} m with the "
                "particle radius): no yaw fits")
        # the top layer's particle centres (what the coverage scores) resting on the box floor
        top = 2 * self.box_wall_thickness + r + (self.nz - 1) * self.spacing
        if self.rim_height <= top:
            raise ValueError(
                f"PillowConfig.box_wall_height {self.box_wall_height} m: the rim "
                f"({self.rim_height:.4f} m) is not above the top of a pillow resting in the box "
                f"({top:.4f} m): no pillow can count as inside")
        clear = self.box_outer_radius + float(np.hypot(*self.max_half_extent)) + r
        if rng.distance[0] < clear:
            raise ValueError(
                f"PackagingRanges.distance {rng.distance}: boxes nearer than {clear:.4f} m "
                "overlap the (largest) pillow's start position")
        check_steps(self)
        self.physics.validate()


def grasp_patch(ids: np.ndarray, i: int) -> list[int]:
    """The particles a gripper holds on the face ``x = i``: the middle of its top edge and
    the particles below and beside it, symmetric about the face's centre line (with an even
    ``ny`` the two middle columns, their centre between them). The first is the grasp
    particle (the gripper's origin)."""
    ny, nz = ids.shape[1], ids.shape[2]
    jm = ny // 2
    cols = [jm] + ([jm - 1] if ny % 2 == 0 else [jm - 1, jm + 1])
    patch = [int(ids[i, jm, nz - 1]), int(ids[i, jm, nz - 2])]
    patch += [int(ids[i, j, nz - 1]) for j in cols[1:]]
    if ny % 2 == 0:
        patch.append(int(ids[i, jm - 1, nz - 2]))
    return patch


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
    patches = [grasp_patch(ids, i) for i in (0, nx - 1)]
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
    # scaled per context about the pillow's centre (x, y); no context geom scales with it. A
    # range of the reference size alone scales nothing: no lattice, the fixed-size scene as is
    sized = tuple(map(tuple, cfg.context_ranges.pillow_scale)) != ((1.0, 1.0), (1.0, 1.0))
    return finish_scene(TASK, cfg, xml, pos, anchored, patches,
                        [f"gripper{g}" for g in range(len(patches))], ["box"],
                        [f"box{k}" for k in range(5)], box_faces(ids), r, (nx, ny, nz),
                        scaled_geoms=[] if sized else None, scale_origin=(0.0, 0.0, 0.0))


@struct.dataclass
class PackagingContext:
    """Box pose (world frame) and the pillow yaws the expert demonstrates. Leading batch dims
    allowed.

    ``goal_yaw[k]`` is strategy k's final pillow yaw (its long axis, lattice x) relative to the
    box, in (-pi, pi]; the pillow's world yaw is ``box_yaw + goal_yaw[k]``. ``pillow_scale``
    (sx, sy) scales the reference pillow's x (long side) and y (``size_scale``).
    """

    box_pos: jax.Array  # (3,) centre of the inner floor footprint at floor level (z = 0)
    box_yaw: jax.Array  # () rad
    goal_yaw: jax.Array  # (NUM_GOALS,) rad, relative to the box
    #: (2,) in-plane scale factors (x, y) of the reference pillow (last: older context
    #: vectors, simulated at the reference size, read back with (1, 1))
    pillow_scale: jax.Array


def size_scale(scene: Scene, ctx: PackagingContext, xp=jnp):
    """``(axes (..., 3), iso (...))`` of a context (``sim.scene.ScaledLattice``): x and y by the
    context's ``pillow_scale``, z by 1 and the particle spheres by 1. Computed in float32 on
    both backends (float64 on numpy), so MJX and C build the same model and (1, 1) is the
    reference exactly."""
    s = xp.asarray(ctx.pillow_scale).astype(np.float32)
    s = s.astype(np.float64) if xp is np else s
    one = xp.ones_like(s[..., 0])
    return xp.stack([s[..., 0], s[..., 1], one], -1), one


def pillow_half_extent(scene: Scene, ctx: PackagingContext, xp=np):
    """``(..., 2)`` half sizes (x, y) of the context's rest pillow between particle centres
    (m): ``PillowConfig.half_extent`` times its ``pillow_scale``."""
    axes, _ = size_scale(scene, ctx, xp)
    return xp.asarray(scene.cfg.half_extent) * axes[..., :2]


def _uniform_half_open(key, shape, lo, hi):
    """Uniform in (lo, hi] (``jax.random.uniform`` is [lo, hi): reflected)."""
    return hi - jax.random.uniform(key, shape, jnp.float32) * jnp.float32(hi - lo)


@gin.configurable(module="diffdef_jax.sim.tasks.packaging")
def sample_context(key: jax.Array, cfg: PillowConfig | None = None,
                   ranges: PackagingRanges | None = None) -> PackagingContext:
    """Draw a context uniformly inside ``ranges`` (None: the scene config's, see
    ``PackagingRanges``): the box centre at ``distance`` from the pillow's rest centre and
    ``bearing`` around +x, its yaw, and ``NUM_GOALS`` demonstrated relative pillow yaws, every
    angle uniform in (lo, hi], and the pillow's scale factors (x, y) each uniform in
    ``pillow_scale``'s range. Vmappable over ``key``; the same key gives the same context."""
    cfg = PillowConfig() if cfg is None else cfg
    rng = cfg.context_ranges if ranges is None else ranges
    kr, kb, ky, kg = jax.random.split(key, 4)
    rad = jax.random.uniform(kr, (), jnp.float32, *rng.distance)
    bearing = _uniform_half_open(kb, (), *rng.bearing)
    yaw = _uniform_half_open(ky, (), *rng.box_yaw)
    goal = _uniform_half_open(kg, (NUM_GOALS,), *rng.goal_yaw)
    pos = jnp.stack([rad * jnp.cos(bearing), rad * jnp.sin(bearing), jnp.float32(0.0)])
    # the size: its own stream, so the other draws are those of the scene before sizes
    ksx, ksy = jax.random.split(jax.random.fold_in(key, 4))
    scale = jnp.stack([jax.random.uniform(k, (), jnp.float32, *lo_hi)
                       for k, lo_hi in zip((ksx, ksy), rng.pillow_scale, strict=True)])
    return PackagingContext(box_pos=pos, box_yaw=yaw, goal_yaw=goal, pillow_scale=scale)


def default_context(pos=(0.22, 0.0, 0.0), yaw=0.0, goal_yaw=None,
                    pillow_scale=(1.0, 1.0)) -> PackagingContext:
    """A fixed context (tests, renders); ``goal_yaw`` None: 0, pi/4, pi/2, -3 pi/4;
    ``pillow_scale`` (sx, sy): the reference size unless given."""
    g = (0.0, np.pi / 4, np.pi / 2, -3 * np.pi / 4) if goal_yaw is None else goal_yaw
    return PackagingContext(box_pos=jnp.asarray(pos, jnp.float32),
                            box_yaw=jnp.asarray(yaw, jnp.float32),
                            goal_yaw=jnp.asarray(g, jnp.float32),
                            pillow_scale=jnp.asarray(pillow_scale, jnp.float32))


def _check_range(name: str, value, lo_hi, what: str) -> None:
    check_in_range(name, value, lo_hi, what, "PackagingRanges")


def validate_context(scene: Scene, ctx: PackagingContext,
                     ranges: PackagingRanges | None = None) -> None:
    """Host-side checks (numeric dtype, shapes, finiteness; the box's distance, bearing and
    yaw, the goal yaws and the pillow's scale inside ``ranges`` (None: the scene config's); the
    box on the floor and clear of the resting pillow of the context's size); raises ValueError
    naming the field and its range."""
    TASK._check_type(ctx)
    rng = scene.cfg.context_ranges if ranges is None else ranges
    shapes = dict(box_pos=(3,), box_yaw=(), goal_yaw=(NUM_GOALS,), pillow_scale=(2,))
    arrs = context_arrays(ctx, shapes, " (box_pos must be (..., 3), box_yaw (...), "
                          "goal_yaw (..., NUM_GOALS) and pillow_scale (..., 2))")
    scale = np.asarray(arrs["pillow_scale"], np.float64)
    _check_range("pillow_scale", scale[..., 0], rng.pillow_scale[0],
                 "pillow scale along x (its long side, factor of the reference)")
    _check_range("pillow_scale", scale[..., 1], rng.pillow_scale[1],
                 "pillow scale along y (its short side, factor of the reference)")
    pos = arrs["box_pos"]
    centre = scene.rest_pos[:, :2].mean(0)  # the scale's origin: the centre at every size
    d = pos[..., :2] - centre
    dist = np.linalg.norm(d, axis=-1)
    _check_range("box_pos", pos[..., 2], (0.0, 0.0), "box height above the floor (m)")
    _check_range("box_pos", dist, rng.distance,
                 "box centre's distance from the pillow's rest centre (m)")
    _check_range("box_pos", np.arctan2(d[..., 1], d[..., 0]), rng.bearing,
                 "box centre's bearing around +x (rad)")
    _check_range("box_yaw", arrs["box_yaw"], rng.box_yaw, "box yaw (rad)")
    _check_range("goal_yaw", arrs["goal_yaw"], rng.goal_yaw,
                 "demonstrated pillow yaw relative to the box (rad)")
    cfg: PillowConfig = scene.cfg
    half = pillow_half_extent(scene, ctx.replace(pillow_scale=scale), np)
    clear = cfg.box_outer_radius + np.hypot(half[..., 0], half[..., 1]) + scene.particle_radius
    if np.any(dist < clear):
        i = np.unravel_index(np.argmax(clear - dist), np.shape(dist))
        raise ValueError("impossible context: the box overlaps the pillow's start position "
                         f"(centre distance {np.asarray(dist)[i]:.3f} m < "
                         f"{np.broadcast_to(clear, np.shape(dist))[i]:.3f} m)")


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


def inside_box(scene: Scene, points, ctx: PackagingContext, xp=jnp):
    """(..., N) bool: points inside the box's walls and below its rim, i.e. in the box frame
    ``|x| < hx``, ``|y| < hy`` and ``z < rim_height`` (numpy or jax)."""
    cfg: PillowConfig = scene.cfg
    c, s = xp.cos(ctx.box_yaw)[..., None], xp.sin(ctx.box_yaw)[..., None]
    bp = xp.asarray(ctx.box_pos)
    d = points[..., :2] - bp[..., None, :2]
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    hx, hy = cfg.box_inner_half
    return (xp.abs(lx) < hx) & (xp.abs(ly) < hy) & (
        points[..., 2] - bp[..., None, 2] < cfg.rim_height)


def inside_box_fraction(scene: Scene, points, ctx: PackagingContext, xp=jnp):
    """Share of ``points`` (..., N, 3) inside the box's walls and below its rim."""
    return xp.mean(inside_box(scene, points, ctx, xp).astype(xp.float32), axis=-1)


def box_footprint(context, num_yaws: int = FOOTPRINT_YAWS):
    """The box a box cloud (..., M, 3) outlines, from the cloud alone: the least-area rectangle
    holding its xy over ``num_yaws`` yaws in [0, pi/2) (1 degree apart by default), as
    (cos (...), sin (...)) of that yaw, the bounds lo, hi (..., 2) of the points in the frame
    turned by it (``u = c x + s y``, ``v = -s x + c y``) and the cloud's top z (...)."""
    context = jnp.asarray(context, jnp.float32)
    yaw = jnp.arange(num_yaws, dtype=jnp.float32) * (jnp.pi / 2 / num_yaws)
    c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]  # (K, 1)
    x, y = context[..., None, :, 0], context[..., None, :, 1]  # (..., 1, M)
    u, v = c * x + s * y, -s * x + c * y  # (..., K, M)
    lo = jnp.stack([u.min(-1), v.min(-1)], -1)  # (..., K, 2)
    hi = jnp.stack([u.max(-1), v.max(-1)], -1)
    k = jnp.argmin(jnp.prod(hi - lo, axis=-1), axis=-1)  # (...)
    pick = lambda a: jnp.take_along_axis(a, k[..., None, None], axis=-2)[..., 0, :]
    return (jnp.cos(yaw)[k], jnp.sin(yaw)[k]), pick(lo), pick(hi), context[..., 2].max(-1)


def goal_inside_box_share(goal, context, margin):
    """Share of a goal cloud's points (..., N, 3) inside the box its cloud ``context`` (..., M, 3)
    outlines (``box_footprint``, shrunk by ``margin`` (m) on every side) and below the cloud's
    top (``Task.goal_check``). The footprint is the walls' outer one, so the default margin is
    the walls' thickness (``PillowConfig.box_wall_thickness`` is its half). Uses the clouds
    only, not the context."""
    (c, s), lo, hi, top = box_footprint(context)
    goal = jnp.asarray(goal, jnp.float32)
    x, y = goal[..., 0], goal[..., 1]
    u = c[..., None] * x + s[..., None] * y
    v = -s[..., None] * x + c[..., None] * y
    inside = ((u > lo[..., None, 0] + margin) & (u < hi[..., None, 0] - margin)
              & (v > lo[..., None, 1] + margin) & (v < hi[..., None, 1] - margin)
              & (goal[..., 2] < top[..., None]))
    return jnp.mean(inside.astype(jnp.float32), axis=-1)


def surface_points(scene: Scene, particles, xp=jnp):
    """(..., P, 3) particles -> (..., F * SURFACE_SUBDIV**2, 3) samples of the pillow's surface
    triangles (``camera.surface_samples``; numpy or jax)."""
    return cam_lib.surface_samples(particles, scene.surface_faces, SURFACE_SUBDIV, xp=xp)


def tool_contact(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """Packaging has no tool: always False (shape of the batch)."""
    return xp.zeros(particles.shape[:-2], bool)


def task_fraction(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """The share the task scores (the coverage): the pillow's surface samples inside the box's
    walls and below its rim (``inside_box_fraction`` of ``surface_points``)."""
    return inside_box_fraction(scene, surface_points(scene, particles, xp), ctx, xp=xp)


def success(scene: Scene, particles, ctx: PackagingContext, xp=jnp):
    """Trial success: the coverage reaches the task's success line."""
    return task_fraction(scene, particles, ctx, xp) >= TASK.success_fraction


def wrap_half_turn(yaw, xp=np):
    """A yaw modulo pi, in (-pi/2, pi/2]: a rectangular pillow at ``y`` and ``y + pi`` gives
    the same cloud (the lattice is symmetric under a half turn about the vertical)."""
    return yaw - xp.pi * xp.ceil((yaw - xp.pi / 2) / xp.pi)


def pillow_yaw(scene: Scene, particles, xp=np):
    """(..., P, 3) -> (...) yaw of the pillow's long axis (lattice x: the mean of its +x face
    minus the mean of its -x face), in (-pi, pi]."""
    nx = scene.cfg.nx
    ids = np.arange(scene.num_particles).reshape(scene.lattice_shape)
    v = particles[..., ids[nx - 1].ravel(), :].mean(-2) - particles[..., ids[0].ravel(), :].mean(-2)
    return xp.arctan2(v[..., 1], v[..., 0])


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
    """The rest pillow (the largest of the ranges) plus the region the boxes are sampled in
    (from the scene's ranges)."""
    cfg: PillowConfig = scene.cfg
    rng = cfg.context_ranges
    big = [rng.pillow_scale[0][1], rng.pillow_scale[1][1], 1.0]
    far = rng.distance[1] + cfg.box_outer_radius
    side = rng.distance[1] * np.sin(max(abs(rng.bearing[0]), abs(rng.bearing[1]))) + \
        cfg.box_outer_radius
    rest = scene.rest_pos if scene.lattice is None else scene.lattice.positions(
        scene.rest_pos, np.asarray(big, np.float64))
    return np.concatenate([rest, [[0.0, -side, 0.0], [far, side, cfg.rim_height]]])


def size_ranges(ranges: PackagingRanges, sizes) -> PackagingRanges:
    """``Task.size_ranges``: ``ranges`` with ``pillow_scale`` the smallest per-axis ranges
    covering ``sizes``, each a scale ``S`` of the reference pillow on both axes (``(S, S)``) or a
    pair ``(sx, sy)`` (``diffdef render --sizes 0.8 0.9 1.0`` or ``--sizes 0.8,1.0``). Whether
    the pillows fit the scene (the box, the start clearance, the particle spacing) is
    ``PillowConfig.validate``'s to say when the scene is built."""
    pairs = []
    for v in sizes:
        c = size_components(v)
        if len(c) not in (1, 2):
            raise ValueError(f"a packaging size is a pillow scale S (both axes) or a pair "
                             f"(sx, sy), got {v!r}")
        if not all(np.isfinite(x) and x > 0 for x in c):
            raise ValueError(f"pillow scales must be finite and > 0 (factors of the reference "
                             f"pillow), got {v!r}")
        pairs.append((c[0], c[-1]))
    if not pairs:
        raise ValueError("no pillow scale given")
    sx, sy = zip(*pairs, strict=True)
    return dataclasses.replace(ranges, pillow_scale=((min(sx), max(sx)), (min(sy), max(sy))))


def size_label(cfg: PillowConfig, value) -> str:
    """``Task.size_label``: the scale and the pillow's size over its particle spheres (cm)."""
    c = size_components(value)
    sx, sy = c[0], c[-1]
    d = 2 * cfg.radius_frac * cfg.spacing
    lx, ly = (cfg.nx - 1) * cfg.spacing * sx + d, (cfg.ny - 1) * cfg.spacing * sy + d
    scale = f"S = {sx:g}" if len(c) == 1 else f"S = {sx:g} x {sy:g}"
    return f"{scale}: {100 * lx:.3g} x {100 * ly:.3g} cm"


def scripted_actions(scene: Scene, ctx: PackagingContext, num_actions: int) -> np.ndarray:
    """Lift the pillow, carry it over the box, lower it (three phases of the actions)."""
    a = np.zeros((num_actions, scene.num_grippers, 6), np.float32)
    box = np.asarray(ctx.box_pos, np.float64)
    start = np.asarray(scene.rest_positions(jax.tree.map(np.asarray, ctx), np)).mean(0)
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
    mode_value_label="final pillow yaw modulo pi, world frame, in (-pi/2, pi/2] (rad)",
    # lift the pillow: in extents (the pillow's long side, 10 cm), so up to 6 cm, the expert's
    # carry height (PackagingExpert.lift; tests/test_controller.py). NOTE: the carry to the box
    # (0.18-0.25 m away, 1.8-2.5 extents) is beyond this range, as it was before the rebuild
    controller_pre_range=((-0.3, 0.3), (-0.3, 0.3), (0.0, 0.6)),
    default_context=default_context,
    scripted_actions=scripted_actions,
    fraction_label="pillow surface points inside the box, below its rim",
    render_azimuth=110.0,
    context_label="box",
    skin_rgba=(0.93, 0.90, 0.80, 1.0),
    size_scale=size_scale,
    size_ranges=size_ranges,
    size_label=size_label,
    size_help=("pillow scales S of the reference pillow (6x4x2 particles, 11.4 x 7.4 cm over "
               "its spheres) on both axes, e.g. 0.8 0.9 1.0, or SX,SY per axis (x: the long "
               "side); the scene refuses impossible pillows (default scene: a scale <= 0.7 "
               "makes the particle spheres overlap, one above 1.19 overlaps the nearest box "
               "start position) and a set whose smallest SX is below 3/5 of its largest SY "
               "(the long side must stay along x over the range)"),
    scripted_label="scripted carry",
    # vectors written before per-context sizes were simulated at the reference size
    configurables=(PillowConfig, PackagingRanges, sample_context),
    late_context_fields=(("pillow_scale", lambda: np.ones(2)),),
    goal_check=goal_inside_box_share,
    # the walls' thickness, 1 cm; on the validation split (bench/results/goal_filter_packaging.md)
    goal_check_margin=2 * PillowConfig.box_wall_thickness,
)
