"""Tissue retraction: a disc tissue, a two-capsule tool between the two pull directions, a plane.

Scene (``TissueConfig``, ``build``): a disc of diameter ``diameter`` (``layers`` layers,
``thickness`` apart) sampled on a square grid of pitch ``diameter / (2 k)`` with
``k = round(diameter / (2 spacing))`` (the grid points inside the disc; a centre row and column
always exist). The disc's centre is at ``(0, diameter/2)``: its back rim touches ``y = 0`` and
the particles with ``y <= anchor_frac * diameter`` are anchored. The gripper holds the front-most
top particle (``y = diameter``, ``x = 0``). Particle index order: layer-major, then grid rows
(y), then columns (x).

The context (``RetractionContext``): the pose of the rigid tool (two capsules on one mocap
body), the two retraction directions the expert demonstrates, and the target plane ``y = plane *
diameter`` (``RetractionRanges.plane``, 0.3: just in front of the anchored strip; normal ``-y``:
points with smaller ``y`` are past it). A fold pulls the grasp point along its direction
(``context.pull_yaw``), slightly down, onto the line ``y = land * diameter`` behind the back rim
(``RetractionRanges``). The tool's axis is the bisector of the two directions, through the grasp
start. Its *tip* capsule lies low and roughly horizontal behind the tissue, its near end
``RetractionRanges.tip`` diameters behind the back rim (the code's default 0.25-0.35; 0.1-0.2 in
``configs/tasks/retraction.gin``), so a flat fold along the bisector lands the grasp point in
it; its *shaft* capsule (``shaft_local``) runs parallel above the tissue's centre line, 0.45
diameters over the top layer from ``y = 0.6 D`` to ``y = -0.5 D``, so a flap that is lifted,
stood up or laid back along the bisector touches it. Each direction is
``RetractionRanges.angle`` from the tool's axis (the code's default 30-45 deg; 40-60 deg in
``configs/tasks/retraction.gin``), one on either side: a fold along either direction passes
beside the tool, while every straight-back retraction that gets the tissue past the plane (a
flat fold, a lifted or standing flap, a flap laid back; ``bench/mode_average_gate.py`` tries a
grid of them) and the fold along the directions' mean touch it. The tool's pose is random in
yaw, along its axis and in height, not in pitch (``tilt`` = 0): a pitch of +-0.1 rad moves the
shaft by up to 4 mm and put 6-9 % of the side folds into the tip (100 contexts). With a single
low tip and the plane bisecting the tissue, lifting the flap or bunching it at its crease passed
the plane without contact in every context, so a goal between the modes was valid. The paper's
range is 30-60 deg: folds past ~45 deg from straight back stretch this lattice's edges more
(90th percentile 2-2.5x their rest length instead of 1.3-1.8x). The experiments' 40-60 deg, with
the tip nearer and lower, is the scene on which the closed loop drives the averaged goal into
the tool while the demonstrated goals' paths stay clear (the comment in
``configs/tasks/retraction.gin`` and ``results/README.md`` give the measurements).

The tissue size is per context (``RetractionContext.diameter``, drawn from
``RetractionRanges.diameter``; the code's default ``(0.05, 0.05)``, the paper's 1-7 cm in
``configs/tasks/retraction.gin``, which every experiment parses). The lattice is built ONCE at the
reference diameter ``TissueConfig.diameter`` (a fixed particle count and topology) and scaled per
context by ``s = diameter / TissueConfig.diameter`` (``size_scale``; ``sim.scene.ScaledLattice``):
particle x and y by ``s`` about the back rim's centre, the particle and tool geoms (radius, half
length, the shaft's offset) by ``s``, the tendon rest lengths and grasp anchors with them. Every
length above that is "in diameters" is in the context's diameter, so the tool, the plane, the folds
and the expert scale with the tissue. The thickness follows ``TissueConfig.thickness_power``
(``thickness_factor``: z about the bottom layer scaled by ``s**p``, one exponent below the reference
and one above; exactly ``thickness`` at the reference for every law). The default (0, 0) keeps every
disc ``thickness`` thick (a small disc relatively thick, a large one thin); ``scale_thickness`` is
(1, 1). Over the paper's 1-7 cm the averaging gate's straight-back criterion
(``bench/mode_average_gate.py``: no straight-back plan of its grid may succeed in more than 5 % of
the contexts) fails with either: a fixed 6 mm flap above 5 cm is under 0.12 D thick, and laid back
it passes under the shaft (0.45 D over the top layer; 20 % of the contexts at 5-6 cm, 37 % at 6-7
cm), while a scaled one below 3 cm (1.2-3.6 mm) folds flatter and tighter (gravity, the constraints'
time constants and the action durations do not scale) and a flat fold stopping short of the tip
passes the plane (83 % at 1-2 cm, 38 % at 2-3 cm). The task config
(``configs/tasks/retraction.gin``) binds (0, 1), ``max(thickness, thickness * s)``: never thinner
than 6 mm nor than 0.12 D: the fixed law's discs below 5 cm and the scaled law's above, each the
half where that law passed. It passes (``bench/results/mode_average_gate_sizes.md``, 100 contexts:
each demonstration collision-free in 99 / 98 %, the mean plan colliding in 100 %, no straight-back
plan succeeding in any context; MuJoCo C; MJX simulates the same scaled model,
``tests/test_sim_env.py``). Unscaled: the height above the floor, and the mass
(``TissueConfig.mass`` at every size: the edges, grasp and contacts are soft constraints whose time
constants act on accelerations, so they behave the same at any mass, and the joint damping keeps its
ratio to the mass; a mass growing with the area would make a 1 cm disc 25x lighter and its damping
25x stronger). The tool scales with the tissue because its shaft sits 0.4-0.5 D above the top layer:
a 5 mm tool would cut a disc below ~1.4 cm at rest. Both backends simulate the same scaled model:
MJX batches the size-dependent ``mjx.Model`` fields per environment inside its ``vmap``
(``env.model_for``), the C backend passes one ``MjModel`` copy per size to ``mujoco.rollout``.

The tissue's pose on the table is per context too (``RetractionContext.tissue_pose`` = (x m,
y m, yaw rad), drawn from ``RetractionRanges.tissue_xy`` / ``tissue_yaw``; default all zero, which
is the unposed scene bit for bit; ``configs/tasks/retraction.gin``: x, y +-2 cm, yaw +-30
deg). Everything above -- the lattice, the tool pose, the plane, the pull directions, the folds --
is in the TISSUE frame (back rim on y = 0, centre at (0, D/2)); the pose maps it to the world: a
turn by yaw about the vertical through the frame's origin, then a shift by (x, y)
(``sim.scene.pose_points``). The model gets it after the scale (``ScaledLattice.fields(pose=)``:
the bodies' ``body_pos``, the grasp ``connect`` anchors turned by yaw; the world body's
``body_pos`` stays), the tool's mocap pose is the pose after the context's (``context_mocap``,
``tool_capsule``), the target plane is moved to the world (``world_plane``) and the fold and
scripted actions are world translations turned by yaw (``fold_actions``); the gripper starts at
its posed grasp particle. Gravity is vertical and the slide joints and the floor horizontal-
invariant, so a posed context simulates the moved trajectory of the unposed one (to the fold's
own sensitivity to round-off, ``tests/test_experts.py``), while the fixed camera sees another
view: ``camera_fit_points`` frames the scene at every corner of the pose range.
"""

from __future__ import annotations

import dataclasses

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from diffdef_jax.geometry import quat_mul, squared_distances
from diffdef_jax.geometry import quat_to_matrix as quat_to_mat
from diffdef_jax.sim import camera as cam_lib
from diffdef_jax.sim.checks import check_in_range, context_arrays
from diffdef_jax.sim.scene import (
    E_CONAFF,
    E_CONTYPE,
    PhysicsConfig,
    Scene,
    check_steps,
    check_types,
    edges_xml,
    finish_scene,
    fmt,
    fmt_vec,
    grasp_xml,
    header_xml,
    particle_xml,
    pose_points,
    pose_vectors,
)
from diffdef_jax.sim.tasks.base import Task, size_components

CONTACT_MARGIN = 5e-4  # m, added to radius sums for the geometric contact test
SURFACE_SUBDIV = 4  # surface samples per triangle = SURFACE_SUBDIV**2 (the success share)


@gin.configurable(module="diffdef_jax.sim.tasks.retraction")
@dataclasses.dataclass(frozen=True)
class RetractionRanges:
    """Context ranges (``sample_context`` draws uniformly inside; ``validate_context`` rejects
    outside) and the fold geometry they refer to. Angles in rad; lengths as fractions of the
    tissue diameter D, so one set of ranges serves every diameter.

    ``angle``: the horizontal angle of each pull direction from the tool's axis, drawn once per
    context for both sides (so the average of the two folds pulls along the axis);
    ``tool_yaw``: the tool axis's horizontal angle from straight back (-y); ``tip``: how far
    behind the back rim (in y) the tool's near end (its capsule tip) is; ``height``: the tool
    axis's height above the tissue's top layer; ``tilt``: the tool's pitch about its
    horizontal normal. ``land``: the y of every fold's final grasp point
    (``experts.RetractionExpert``); a straight fold along the tool axis lands inside the tool
    when ``-land > tip``. ``plane``: the target plane's y (normal -y), just in front of the
    anchored strip, so a flap that stands up or bunches at its crease is not past it.
    ``diameter``: the tissue diameter in m (the one range not in diameters).
    """

    angle: tuple[float, float] = (float(np.deg2rad(30.0)), float(np.deg2rad(45.0)))
    tool_yaw: tuple[float, float] = (float(np.deg2rad(-5.0)), float(np.deg2rad(5.0)))
    tip: tuple[float, float] = (0.25, 0.35)
    height: tuple[float, float] = (-0.1, 0.0)
    tilt: tuple[float, float] = (0.0, 0.0)
    land: float = -0.3
    plane: float = 0.3
    #: The tissue diameter (m, NOT in diameters) of a context; the lattice is built at
    #: ``TissueConfig.diameter`` and scaled to it. The paper: 0.01-0.07.
    diameter: tuple[float, float] = (0.05, 0.05)
    #: The tissue frame's pose on the table (``RetractionContext.tissue_pose``): x and y of its
    #: origin (m, NOT in diameters; ``((x_lo, x_hi), (y_lo, y_hi))``) and its yaw about the
    #: vertical through it (rad). Default: unposed, every context in the tissue frame.
    tissue_xy: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))
    tissue_yaw: tuple[float, float] = (0.0, 0.0)


@gin.configurable(module="diffdef_jax.sim.tasks.retraction")
@dataclasses.dataclass(frozen=True)
class TissueConfig:
    """Disc tissue-retraction scene (default: 5 cm diameter, 2 layers, ~8 mm grid).

    ``diameter`` is the REFERENCE diameter the lattice is built at (its particle count and
    topology); a context's diameter (``RetractionRanges.diameter``) scales the lattice, and
    ``tool_radius`` / ``tool_half_length`` with it (they are the tool's at the reference).
    """

    diameter: float = 0.05  # m, the reference
    spacing: float = 0.008  # target in-plane grid pitch (m); the pitch divides the radius
    layers: int = 2
    thickness: float = 0.006  # distance between the bottom and top layer (m)
    #: Also scale the thickness with a context's diameter (z about the bottom layer, so the
    #: thickness stays ``thickness / diameter`` of it): ``thickness_power`` (1, 1), whatever that
    #: is bound to (so a sizes-config run can still add it); False: ``thickness_power`` says.
    scale_thickness: bool = False
    #: The thickness law when ``scale_thickness`` is False: a context of size factor ``s``
    #: (``size_factor``) is ``thickness * s**p`` thick (z about the bottom layer scaled by
    #: ``s**p``), ``p = thickness_power[0]`` below the reference (``s < 1``) and
    #: ``thickness_power[1]`` above it; ``s = 1`` is ``thickness`` for every law. (0, 0): every
    #: size is ``thickness`` thick; (1, 1) is ``scale_thickness``; (0, 1): never thinner than
    #: ``thickness`` nor than ``thickness / diameter`` of the context's diameter (the sizes
    #: task config, ``configs/tasks/retraction.gin``).
    thickness_power: tuple[float, float] = (0.0, 0.0)
    height: float = 0.10  # z of the bottom layer above the floor (m)
    mass: float = 0.02  # total (kg)
    radius_frac: float = 0.3  # particle radius / in-plane pitch
    anchor_frac: float = 0.2  # particles with y <= anchor_frac * diameter are anchored
    tool_radius: float = 0.005
    tool_half_length: float = 0.02
    #: The tool's second capsule, its shaft (``shaft_local``): over the tissue's centre line,
    #: parallel to the tip, its axis ``shaft_height`` diameters above the top layer and its ends
    #: at ``y = shaft_span * diameter`` (for the middle of the context ranges, tool straight back).
    shaft_height: float = 0.45
    shaft_span: tuple[float, float] = (0.6, -0.5)
    grasp_patch: bool = True  # also tie the in-plane and below neighbours to the gripper
    steps_per_action: int = 50
    settle_steps: int = 50
    physics: PhysicsConfig = PhysicsConfig()
    #: The context ranges of this scene (None: the gin-configured ``RetractionRanges()``).
    ranges: RetractionRanges | None = None

    @property
    def context_ranges(self) -> RetractionRanges:
        return RetractionRanges() if self.ranges is None else self.ranges

    @property
    def half_count(self) -> int:
        """k: grid points from the disc centre to its rim along x or y."""
        return int(np.floor(self.diameter / (2 * self.spacing) + 0.5))

    @property
    def pitch(self) -> float:
        """The in-plane grid pitch actually used: ``diameter / (2 k)``."""
        return self.diameter / (2 * self.half_count)

    def validate(self) -> None:
        check_types(self)
        for name in ("diameter", "spacing", "thickness", "height", "mass", "radius_frac",
                     "anchor_frac", "tool_radius", "tool_half_length"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"TissueConfig.{name} must be finite and > 0, got {v}")
        if self.half_count < 1:
            raise ValueError(f"TissueConfig.diameter {self.diameter} m is below two particles "
                             f"at spacing {self.spacing} m (needs diameter >= spacing)")
        if self.layers < 2:
            raise ValueError(f"tissue needs >= 2 layers, got {self.layers}")
        if self.radius_frac >= 0.5:
            raise ValueError("radius_frac must be < 0.5 (particles would overlap)")
        if not self.anchor_frac < 0.5:
            raise ValueError(f"anchor_frac must be < 0.5 (the plane bisects the tissue), got "
                             f"{self.anchor_frac}")
        if not (len(self.shaft_span) == 2 and self.shaft_span[0] > self.shaft_span[1]
                and all(np.isfinite(self.shaft_span))):
            raise ValueError(f"TissueConfig.shaft_span must be (front, back) in diameters with "
                             f"front > back, got {self.shaft_span}")
        if not (len(self.thickness_power) == 2
                and all(np.isfinite(p) and 0 <= p <= 2 for p in self.thickness_power)):
            raise ValueError(f"TissueConfig.thickness_power must be (below, above) exponents in "
                             f"[0, 2], got {self.thickness_power}")
        if not np.isfinite(self.shaft_height):
            raise ValueError(f"TissueConfig.shaft_height must be finite, got {self.shaft_height}")
        if self.ranges is not None and not isinstance(self.ranges, RetractionRanges):
            raise ValueError(f"TissueConfig.ranges must be a RetractionRanges, got "
                             f"{type(self.ranges).__name__}")
        dr = self.context_ranges.diameter
        try:
            lo, hi = (float(x) for x in dr)
        except (TypeError, ValueError):
            raise ValueError(f"RetractionRanges.diameter must be (lo, hi) in m, got {dr!r}") \
                from None
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"RetractionRanges.diameter must be finite with 0 < lo <= hi (m), "
                             f"got {dr!r}")
        if not (lo / self.diameter >= 0.05 and hi / self.diameter <= 20):
            raise ValueError(f"RetractionRanges.diameter {dr!r} scales the reference lattice "
                             f"(TissueConfig.diameter {self.diameter} m) by more than 20x")
        check_steps(self)
        self.physics.validate()


def disc_grid(cfg: TissueConfig) -> tuple[np.ndarray, np.ndarray]:
    """(layers, 2k+1, 2k+1) particle ids (-1 outside the disc) and their (P, 3) rest positions."""
    k, h = cfg.half_count, cfg.pitch
    L = cfg.layers
    ij = np.arange(-k, k + 1)
    inside = (ij[:, None] ** 2 + ij[None, :] ** 2) <= k * k + 1e-9  # [row (y), col (x)]
    ids = -np.ones((L, 2 * k + 1, 2 * k + 1), np.int64)
    pos = []
    for l_ in range(L):
        for a, i in enumerate(ij):
            for b, j in enumerate(ij):
                if inside[a, b]:
                    ids[l_, a, b] = len(pos)
                    pos.append((j * h, cfg.diameter / 2 + i * h,
                                cfg.height + l_ * cfg.thickness / (L - 1)))
    return ids, np.asarray(pos, np.float64)


def grid_edges(ids: np.ndarray) -> list[tuple[int, int]]:
    """Structural + shear neighbour pairs of a 3-D id grid whose missing entries are -1."""
    offs = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 1), (0, 1, -1), (1, 1, 0), (1, -1, 0),
            (1, 0, 1), (1, 0, -1)]
    out = []
    for a in zip(*np.nonzero(ids >= 0), strict=True):
        for o in offs:
            b = tuple(x + d for x, d in zip(a, o, strict=True))
            if all(0 <= x < n for x, n in zip(b, ids.shape, strict=True)) and ids[b] >= 0:
                out.append((int(ids[a]), int(ids[b])))
    return out


def disc_faces(ids: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Surface triangles of the disc lattice (top, bottom and rim), normals pointing outward."""
    top, bot = ids[-1], ids[0]
    tris = []
    for a in range(top.shape[0] - 1):
        for b in range(top.shape[1] - 1):
            q = [(a, b), (a + 1, b), (a + 1, b + 1), (a, b + 1)]
            have = [top[c] >= 0 for c in q]
            if all(have):
                tris += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
            elif sum(have) == 3:
                tris.append(tuple(c for c, h in zip(q, have, strict=True) if h))
    count: dict = {}
    for t in tris:
        for u, v in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            key = (min(u, v), max(u, v))
            count[key] = count.get(key, 0) + 1
    out = [(top[t[0]], top[t[1]], top[t[2]]) for t in tris]
    out += [(bot[t[0]], bot[t[1]], bot[t[2]]) for t in tris]
    for (u, v), n in count.items():
        if n == 1:  # a rim edge: one quad down the side (through the middle layers)
            for l_ in range(ids.shape[0] - 1):
                lo, hi = ids[l_], ids[l_ + 1]
                out += [(hi[u], hi[v], lo[v]), (hi[u], lo[v], lo[u])]
    faces = np.asarray(out, np.int32)
    centre = pos.mean(0)
    tri = pos[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("fk,fk->f", n, tri.mean(1) - centre) < 0
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return faces


def build(cfg: TissueConfig | None = None) -> Scene:
    """The retraction scene of ``cfg`` (None: the gin-configured ``TissueConfig()``)."""
    cfg = TissueConfig() if cfg is None else cfg
    if not isinstance(cfg, TissueConfig):
        raise ValueError(f"retraction needs a TissueConfig, got {type(cfg).__name__}")
    cfg.validate()
    ph = cfg.physics
    ids, pos = disc_grid(cfg)
    L, k, h = cfg.layers, cfg.half_count, cfg.pitch
    r = cfg.radius_frac * h
    anchored = pos[:, 1] <= cfg.anchor_frac * cfg.diameter + 1e-9
    P = len(pos)
    mp = cfg.mass / P
    edges = [(a, b) for a, b in grid_edges(ids) if not (anchored[a] and anchored[b])]
    ten, eq = edges_xml(edges, ph)
    gp = int(ids[L - 1, 2 * k, k])  # front-most top particle (y = diameter, x = 0)
    patch = [gp]
    if cfg.grasp_patch:
        patch += [int(ids[L - 2, 2 * k, k])]
        patch += [int(x) for x in (ids[L - 1, 2 * k, k - 1], ids[L - 1, 2 * k, k + 1],
                                   ids[L - 1, 2 * k - 1, k]) if x >= 0]
    eq += grasp_xml(0, patch, pos, ph)
    bodies = "".join(particle_xml(p, pos[p], r, mp, ph, anchored[p]) for p in range(P))
    tool_z = cfg.height + cfg.thickness
    (sx, sz), sh = shaft_local(cfg)
    xml = header_xml("tissue_retraction", ph) + f"""
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 .1" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}"
          condim="1" rgba=".8 .8 .8 1"/>
    <body name="gripper0" mocap="true" pos="{fmt_vec(pos[gp])}">
      <site name="gripper0_site" size="0.003" rgba="0 1 0 1"/>
    </body>
    <body name="tool" mocap="true" pos="0 {fmt(-cfg.diameter / 2)} {fmt(tool_z)}">
      <geom name="tool" type="capsule" size="{fmt(cfg.tool_radius)} {fmt(cfg.tool_half_length)}"
            euler="0 1.5707963 0" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}" condim="1"
            rgba=".3 .3 .8 1"/>
      <geom name="tool_shaft" type="capsule" pos="{fmt(sx)} 0 {fmt(sz)}"
            size="{fmt(cfg.tool_radius)} {fmt(sh)}" euler="0 1.5707963 0" contype="{E_CONTYPE}"
            conaffinity="{E_CONAFF}" condim="1" rgba=".3 .3 .8 1"/>
    </body>
{bodies}  </worldbody>
  <tendon>
{ten}  </tendon>
  <equality>
{eq}  </equality>
</mujoco>
"""
    return finish_scene(TASK, cfg, xml, pos, anchored, [patch], ["gripper0"], ["tool"],
                        ["tool", "tool_shaft"], disc_faces(ids, pos), r,
                        (L, 2 * k + 1, 2 * k + 1), scaled_geoms=["tool", "tool_shaft"],
                        scale_origin=(0.0, 0.0, cfg.height))


@struct.dataclass
class RetractionContext:
    """Tool pose, the two demonstrated directions, the target plane (world frame), the size.

    Leading batch dims allowed. ``pull_yaw[0] < 0 < pull_yaw[1]`` are the horizontal pull
    directions of the two strategies, signed angles from straight back (-y) toward +x;
    ``tool_yaw`` is the horizontal direction of the tool's axis, measured the same way;
    ``diameter`` the tissue's diameter (m), which scales the scene's lattice and tool.
    The tool pose, plane and directions are in the TISSUE frame (back rim on y = 0, centre at
    (0, D/2)); ``tissue_pose`` (x, y, yaw) maps that frame to the world (``scene_pose``).
    """

    tool_pos: jax.Array  # (3,) capsule centre
    tool_quat: jax.Array  # (4,) w,x,y,z; the capsule axis is the body's local x axis
    plane_point: jax.Array  # (3,)
    plane_normal: jax.Array  # (3,) unit; points past the plane have dot(p - point, n) > 0
    pull_yaw: jax.Array  # (2,) rad
    tool_yaw: jax.Array  # () rad
    diameter: jax.Array  # () m (after the older fields: older context vectors keep their order)
    #: (3,) the tissue frame's pose on the table: (x m, y m, yaw rad); every other field is in
    #: the tissue frame (last: older context vectors, simulated unposed, read back with zeros)
    tissue_pose: jax.Array


def _dir(yaw, xp=jnp):
    """Horizontal unit vector at ``yaw`` from straight back (-y) toward +x."""
    return xp.stack([xp.sin(yaw), -xp.cos(yaw), xp.zeros_like(yaw)], -1)


def size_factor(cfg: TissueConfig, diameter, xp=jnp):
    """``s = diameter / cfg.diameter`` (the lattice's scale), computed in float32 on both
    backends (float64 on numpy), so MJX and C build the same model and the reference diameter
    gives exactly 1."""
    s = xp.asarray(diameter).astype(np.float32) / np.float32(cfg.diameter)
    return s.astype(np.float64) if xp is np else s


def size_scale(scene: Scene, ctx: RetractionContext, xp=jnp):
    """``(axes (..., 3), iso (...))`` of a context (``sim.scene.ScaledLattice``): x, y and the
    geoms by ``s`` (``size_factor``), z (the thickness; the height of the bottom layer is the
    origin's) unscaled unless ``TissueConfig.scale_thickness``."""
    s = size_factor(scene.cfg, ctx.diameter, xp)
    return xp.stack([s, s, thickness_factor(scene.cfg, s, xp)], -1), s


def scene_pose(scene: Scene, ctx: RetractionContext, xp=jnp):
    """``(..., 3)`` the context's tissue pose (x, y, yaw): tissue frame -> world
    (``sim.scene.pose_points``, after ``size_scale``)."""
    return xp.asarray(ctx.tissue_pose)


def _xp(a):
    return np if isinstance(a, np.ndarray) else jnp


def to_world(ctx: RetractionContext, points, xp=None):
    """Tissue-frame points ``(..., N, 3)`` -> world, by the context's (batched) pose."""
    xp = _xp(points) if xp is None else xp
    return pose_points(points, xp.asarray(ctx.tissue_pose).astype(points.dtype), xp)


def rotate_to_world(ctx: RetractionContext, vectors, xp=np):
    """Tissue-frame vectors ``(..., N, 3)`` (translations, rotation vectors) -> world: turned
    by the context's yaw (batch dims of ``ctx`` leading)."""
    yaw = xp.asarray(ctx.tissue_pose)[..., 2:3].astype(vectors.dtype)
    return pose_vectors(vectors, yaw.reshape(yaw.shape[:-1] + (1,) * (vectors.ndim
                                                                       - yaw.ndim) + (1,)), xp)


def thickness_powers(cfg: TissueConfig) -> tuple[float, float]:
    """The (below, above the reference) exponents of the thickness law (``thickness_power``;
    ``scale_thickness``: (1, 1))."""
    return (1.0, 1.0) if cfg.scale_thickness else tuple(float(p) for p in cfg.thickness_power)


def thickness_factor(cfg: TissueConfig, s, xp=jnp):
    """The thickness of size factor ``s`` over the reference's: ``s**p`` with ``p`` the
    exponent below (``s < 1``) or above the reference (``thickness_powers``). Exponent 0 gives
    exactly 1 and exponent 1 exactly ``s`` (no ``pow``), so the fixed and the scaled thickness
    are the earlier models bit for bit."""
    s = xp.asarray(s)

    def law(p):
        return xp.ones_like(s) if p == 0 else s if p == 1 else s ** p

    lo, hi = thickness_powers(cfg)
    return law(lo) if lo == hi else xp.where(s > 1, law(hi), law(lo))


def context_diameter(cfg: TissueConfig, ctx: RetractionContext, xp=jnp):
    """The context's diameter as ``cfg.diameter * s``: exactly the reference at ``s = 1``."""
    return cfg.diameter * size_factor(cfg, ctx.diameter, xp)


def _grasp_start(cfg: TissueConfig, D=None, xp=np):
    """The grasp particle's rest position (the front-most top particle) at diameter ``D``
    (None: the reference; ``(...,)`` arrays give ``(..., 3)``)."""
    if D is None:
        return np.array([0.0, cfg.diameter, cfg.height + cfg.thickness])
    D = xp.asarray(D)
    top = (xp.full_like(D, cfg.height + cfg.thickness) if thickness_powers(cfg) == (0.0, 0.0)
           else cfg.height + cfg.thickness * thickness_factor(cfg, D / cfg.diameter, xp))
    return xp.stack([xp.zeros_like(D), D, top], -1)


def _tool_centre(cfg: TissueConfig, tool_yaw, tip, height, D, xp=jnp):
    """Tool centre: on the horizontal line from the grasp start along ``tool_yaw``, its tip
    ``tip * D`` behind the back rim (y = -tip * D), its axis ``height * D`` above the top; the
    tool's radius and half length scale with ``D``."""
    k = D / cfg.diameter
    s = D * (1.0 + tip) / xp.cos(tool_yaw) + cfg.tool_radius * k + cfg.tool_half_length * k
    z = height * D
    return _grasp_start(cfg, D, xp) + s[..., None] * _dir(tool_yaw, xp) + xp.stack(
        [xp.zeros_like(z), xp.zeros_like(z), z], -1)


def _tool_params(cfg: TissueConfig, tool_pos, tool_yaw, D):
    """Inverse of ``_tool_centre`` (numpy): (tip, height, lateral offset) of a tool centre."""
    ty = np.asarray(tool_yaw, np.float64)
    D = np.asarray(D, np.float64)
    d = np.asarray(tool_pos, np.float64) - _grasp_start(cfg, D)
    u = _dir(ty, np)
    s = np.sum(d * u, -1)
    k = D / cfg.diameter
    tip = (s - (cfg.tool_radius + cfg.tool_half_length) * k) * np.cos(ty) / D - 1.0
    lateral = np.linalg.norm(d[..., :2] - s[..., None] * u[..., :2], axis=-1)
    return tip, d[..., 2] / D, lateral


def shaft_local(cfg: TissueConfig) -> tuple[tuple[float, float], float]:
    """The shaft capsule in the tool body's frame: ((x, z) of its centre, half length), m.

    The body's origin is the tip capsule's centre, its x axis the tip's axis (pointing away from
    the tissue), its z axis up before tilt. The offsets put the shaft where ``shaft_span`` and
    ``shaft_height`` say for the middle of the ``tip`` and ``height`` ranges with the tool
    straight back; other contexts move and tilt the whole tool with its body. At the
    reference diameter: a context's diameter scales all three by ``size_factor``.
    """
    rng = cfg.context_ranges
    D = cfg.diameter
    tip, height = 0.5 * (rng.tip[0] + rng.tip[1]), 0.5 * (rng.height[0] + rng.height[1])
    s_tip = D * (1.0 + tip) + cfg.tool_radius + cfg.tool_half_length  # back from the grasp start
    s_shaft = D * (1.0 - 0.5 * (cfg.shaft_span[0] + cfg.shaft_span[1]))
    half = 0.5 * D * (cfg.shaft_span[0] - cfg.shaft_span[1]) - cfg.tool_radius
    if half <= 0:
        raise ValueError(f"TissueConfig.shaft_span {cfg.shaft_span} is shorter than the tool's "
                         f"diameter {2 * cfg.tool_radius} m")
    return (s_shaft - s_tip, D * (cfg.shaft_height - height)), half


@gin.configurable(module="diffdef_jax.sim.tasks.retraction")
def sample_context(key: jax.Array, cfg: TissueConfig | None = None,
                   ranges: RetractionRanges | None = None) -> RetractionContext:
    """Draw a context uniformly inside ``ranges`` (None: the scene config's, see
    ``RetractionRanges``). Vmappable over ``key``."""
    cfg = TissueConfig() if cfg is None else cfg
    rng = cfg.context_ranges if ranges is None else ranges
    ka, ky, kn, kh, kt = jax.random.split(key, 5)
    kd = jax.random.fold_in(key, 5)  # its own stream: the other draws are as before sizes
    u = lambda k, lo_hi: jax.random.uniform(k, (), jnp.float32, *lo_hi)
    tool_yaw = u(ky, rng.tool_yaw)
    a = u(ka, rng.angle)
    pull = jnp.stack([tool_yaw - a, tool_yaw + a])
    diameter = u(kd, rng.diameter)
    D = cfg.diameter * size_factor(cfg, diameter)
    pos = _tool_centre(cfg, tool_yaw, u(kn, rng.tip), u(kh, rng.height), D)
    # the pose: its own stream too, so a zero pose range leaves every other draw as before
    kx, kyy, kw = jax.random.split(jax.random.fold_in(key, 6), 3)
    pose = jnp.stack([u(kx, rng.tissue_xy[0]), u(kyy, rng.tissue_xy[1]),
                      u(kw, rng.tissue_yaw)])
    return RetractionContext(
        tool_pos=pos.astype(jnp.float32), tool_quat=_tool_quat(tool_yaw, u(kt, rng.tilt)),
        plane_point=_plane_point(cfg, rng, diameter),
        plane_normal=jnp.array([0.0, -1.0, 0.0], jnp.float32),
        pull_yaw=pull, tool_yaw=tool_yaw, diameter=diameter, tissue_pose=pose)


def _plane_point(cfg: TissueConfig, rng: RetractionRanges, diameter):
    """(3,) float32: ``(0, plane * D, 0)``, written ``plane * cfg.diameter * s``."""
    y = jnp.float32(rng.plane * cfg.diameter) * size_factor(cfg, diameter)
    return jnp.stack([jnp.zeros_like(y), y, jnp.zeros_like(y)]).astype(jnp.float32)


def _tool_quat(tool_yaw, tilt):
    # the capsule's local x axis -> _dir(tool_yaw): a world yaw of tool_yaw - pi/2 about z
    wz = tool_yaw - np.pi / 2
    q_yaw = jnp.stack([jnp.cos(wz / 2), 0.0, 0.0, jnp.sin(wz / 2)])
    q_tilt = jnp.stack([jnp.cos(tilt / 2), 0.0, jnp.sin(tilt / 2), 0.0])  # about local y
    return quat_mul(q_yaw, q_tilt, xp=jnp).astype(jnp.float32)


def default_context(cfg: TissueConfig | None = None, tool_pos=None, tool_quat=None,
                    diameter=None, tissue_pose=None):
    """A fixed context (the middle of every range, tool straight back, unposed) for tests and
    demos; ``diameter`` (m) overrides the middle of the diameter range, ``tissue_pose`` (x, y,
    yaw) the zero pose."""
    cfg = TissueConfig() if cfg is None else cfg
    rng = cfg.context_ranges
    mid = lambda r: 0.5 * (r[0] + r[1])
    diameter = jnp.float32(mid(rng.diameter) if diameter is None else diameter)
    D = cfg.diameter * size_factor(cfg, diameter)
    pos = _tool_centre(cfg, jnp.float32(0.0), jnp.float32(mid(rng.tip)),
                       jnp.float32(mid(rng.height)), D)
    a = mid(rng.angle)
    q = _tool_quat(jnp.float32(0.0), jnp.float32(0.0))
    return RetractionContext(
        tool_pos=jnp.asarray(pos if tool_pos is None else tool_pos, jnp.float32),
        tool_quat=jnp.asarray(q if tool_quat is None else tool_quat, jnp.float32),
        plane_point=_plane_point(cfg, rng, diameter),
        plane_normal=jnp.array([0.0, -1.0, 0.0], jnp.float32),
        pull_yaw=jnp.array([-a, a], jnp.float32), tool_yaw=jnp.float32(0.0), diameter=diameter,
        tissue_pose=jnp.zeros(3, jnp.float32) if tissue_pose is None
        else jnp.asarray(tissue_pose, jnp.float32))


def _check_range(name: str, value, lo_hi, what: str) -> None:
    check_in_range(name, value, lo_hi, what, "RetractionRanges")


def validate_context(scene: Scene, ctx: RetractionContext,
                     ranges: RetractionRanges | None = None) -> None:
    """Host-side checks (numeric dtype, shapes, finiteness, unit quaternion/normal, the pull
    directions and tool pose inside ``ranges`` (None: the scene config's), the tool clear of
    the tissue at rest); raises ValueError naming the field and its range."""
    TASK._check_type(ctx)
    rng = scene.cfg.context_ranges if ranges is None else ranges
    shapes = dict(tool_pos=(3,), tool_quat=(4,), plane_point=(3,), plane_normal=(3,),
                  pull_yaw=(2,), tool_yaw=(), diameter=(), tissue_pose=(3,))
    arrays = context_arrays(ctx, shapes)
    _check_range("diameter", arrays["diameter"], rng.diameter, "tissue diameter (m)")
    pose = np.asarray(arrays["tissue_pose"], np.float64)
    _check_range("tissue_pose", pose[..., 0], rng.tissue_xy[0], "tissue x on the table (m)")
    _check_range("tissue_pose", pose[..., 1], rng.tissue_xy[1], "tissue y on the table (m)")
    _check_range("tissue_pose", pose[..., 2], rng.tissue_yaw, "tissue yaw on the table (rad)")
    for name in ("tool_quat", "plane_normal"):
        nrm = np.linalg.norm(np.asarray(getattr(ctx, name)), axis=-1)
        if np.any(np.abs(nrm - 1) > 1e-3):
            raise ValueError(f"context.{name} must be unit length, got norms {nrm.ravel()[:4]}")
    ty = np.asarray(ctx.tool_yaw, np.float64)
    pull = np.asarray(ctx.pull_yaw, np.float64)
    _check_range("tool_yaw", ty, rng.tool_yaw, "tool yaw (rad)")
    _check_range("pull_yaw", ty - pull[..., 0], rng.angle,
                 "angle of pull direction 0 from the tool axis (rad)")
    _check_range("pull_yaw", pull[..., 1] - ty, rng.angle,
                 "angle of pull direction 1 from the tool axis (rad)")
    D = context_diameter(scene.cfg, ctx, np)
    tip, height, lateral = _tool_params(scene.cfg, ctx.tool_pos, ty, D)
    _check_range("tool_pos", tip, rng.tip, "tool tip behind the back rim (diameters)")
    _check_range("tool_pos", height, rng.height, "tool height above the top layer (diameters)")
    _check_range("tool_pos", lateral / D, (0.0, 0.0),
                 "offset from the tool axis line through the grasp start (diameters)")
    p0, p1, rad = tool_capsule(scene, ctx, xp=np)
    d = np.sqrt(_tool_dist2(scene.rest_positions(ctx, np), p0, p1, np)).min(-1)
    reach = rad + scene.particle_radii(ctx, np)
    if np.any(d < reach):
        i = np.unravel_index(np.argmax(reach - d), np.shape(d))
        raise ValueError("impossible context: the tool intersects the tissue at rest "
                         f"(closest particle {np.asarray(d)[i]:.4f} m from the tool axis < "
                         f"{np.asarray(reach)[i]:.4f} m)")


def context_mocap(scene: Scene, ctx: RetractionContext):
    """Context -> world (pos (1, 3), quat (1, 4)) of the context mocap bodies (the tool): the
    tissue pose after the context's tissue-frame tool pose."""
    xp = _xp(ctx.tool_pos)
    pos = to_world(ctx, xp.asarray(ctx.tool_pos)[..., None, :], xp)[..., 0, :]
    yaw = xp.asarray(ctx.tissue_pose)[..., 2]
    q_yaw = xp.stack([xp.cos(yaw / 2), xp.zeros_like(yaw), xp.zeros_like(yaw), xp.sin(yaw / 2)],
                     -1)
    quat = quat_mul(q_yaw.astype(xp.asarray(ctx.tool_quat).dtype), xp.asarray(ctx.tool_quat),
                    xp=xp)
    return pos[None], quat[None]


def tool_capsule(scene: Scene, ctx: RetractionContext, xp=jnp):
    """World-frame tool capsules (the tip, then the shaft; the context's tissue-frame tool moved
    by its ``tissue_pose``): segment end points p0, p1
    (..., 2, 3) and their common radius (...) (the reference's times ``size_factor``)."""
    cfg: TissueConfig = scene.cfg
    R = quat_to_mat(xp.asarray(ctx.tool_quat), xp=xp)
    axis, up = R[..., :, 0], R[..., :, 2]
    c = xp.asarray(ctx.tool_pos)
    k = size_factor(cfg, ctx.diameter, xp)[..., None]
    (sx, sz), sh = shaft_local(cfg)
    cs = c + (sx * k) * axis + (sz * k) * up
    half = cfg.tool_half_length * k
    p0 = xp.stack([c - half * axis, cs - (sh * k) * axis], -2)
    p1 = xp.stack([c + half * axis, cs + (sh * k) * axis], -2)
    return to_world(ctx, p0, xp), to_world(ctx, p1, xp), cfg.tool_radius * k[..., 0]


def _tool_dist2(p, p0, p1, xp):
    """(..., P) squared distance from points (..., P, 3) to the nearest of the tool's capsule
    axes p0, p1 (..., K, 3)."""
    d2 = _seg_dist2(p[..., None, :, :], p0[..., :, None, :], p1[..., :, None, :], xp)
    return xp.min(d2, axis=-2)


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
    """True when any particle sphere touches a tool capsule (geometric, both backends).

    ``particles`` (P, 3) with an unbatched context, or (B, P, 3) with a (B,) context.
    """
    p0, p1, _ = tool_capsule(scene, ctx, xp=xp)
    ref = scene.cfg.tool_radius + scene.particle_radius
    # (rad + particle radius) * s + margin, written so that s = 1 gives the reference exactly
    reach = (ref + CONTACT_MARGIN) + ref * (size_factor(scene.cfg, ctx.diameter, xp) - 1)
    return xp.any(_tool_dist2(particles, p0, p1, xp) < (reach * reach)[..., None], axis=-1)


def goal_tool_clearance(goal, context, margin):
    """Share of a goal cloud's points (..., N, 3) at least ``margin`` (m) from every point of the
    tool's observed cloud ``context`` (..., M, 3) (``Task.goal_check``): a goal that lays the
    tissue on or through the tool scores below 1. Uses the clouds only, not the context."""
    d2 = squared_distances(jnp.asarray(goal, jnp.float32), jnp.asarray(context, jnp.float32))
    return jnp.mean((jnp.min(d2, axis=-1) >= margin * margin).astype(jnp.float32), axis=-1)


def world_plane(ctx: RetractionContext, xp=jnp):
    """The target plane in the world: (point (..., 3), unit normal (..., 3)), the context's
    tissue-frame plane moved by its ``tissue_pose``."""
    point = to_world(ctx, xp.asarray(ctx.plane_point)[..., None, :], xp)[..., 0, :]
    normal = rotate_to_world(ctx, xp.asarray(ctx.plane_normal)[..., None, :], xp)[..., 0, :]
    return point, normal


def past_plane_fraction(particles, ctx: RetractionContext, xp=jnp):
    """Share of (world) particles strictly past the target plane (``world_plane``):
    dot(p - point, normal) > 0."""
    point, normal = world_plane(ctx, xp)
    s = xp.sum((particles - point[..., None, :]) * normal[..., None, :], -1)
    return xp.mean((s > 0).astype(xp.float32), axis=-1)


def surface_points(scene: Scene, particles, xp=jnp):
    """(..., P, 3) particles -> (..., F * SURFACE_SUBDIV**2, 3) samples of the lattice's
    surface triangles (``camera.surface_samples``; numpy or jax)."""
    return cam_lib.surface_samples(particles, scene.surface_faces, SURFACE_SUBDIV, xp=xp)


def surface_past_plane_fraction(scene: Scene, particles, ctx: RetractionContext, xp=jnp):
    """Share of the tissue's SURFACE samples past the target plane: finer than one particle."""
    return past_plane_fraction(surface_points(scene, particles, xp), ctx, xp=xp)


def success(scene: Scene, particles, ctx: RetractionContext, any_contact, xp=jnp):
    """Trial success: the task share >= the success line and no tool contact so far."""
    return (task_fraction(scene, particles, ctx, xp) >= TASK.success_fraction) & ~any_contact


def task_fraction(scene: Scene, particles, ctx: RetractionContext, xp=jnp):
    """The share the task scores: the tissue's surface samples past the target plane."""
    return surface_past_plane_fraction(scene, particles, ctx, xp=xp)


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
    rng = c.context_ranges
    D = float(rng.diameter[1])  # the largest tissue of the range
    s = D / c.diameter
    rest = scene.rest_pos + (scene.rest_pos - [0.0, 0.0, c.height]) * (
        np.array([s, s, float(thickness_factor(c, s, np))]) - 1)
    pts = np.concatenate([rest, [[-1.5 * D, -0.5 * D, c.height],
                                 [1.5 * D, D, c.height + 0.06]]])
    # the scene at every corner of the pose range (9 yaws across its range): the box corners
    # too, so a turned fold region stays framed; the zero range gives the points unchanged
    (x0, x1), (y0, y1) = rng.tissue_xy
    yaws = np.unique(np.linspace(rng.tissue_yaw[0], rng.tissue_yaw[1], 9))
    poses = np.unique(np.array([[x, y, w] for x in (x0, x1) for y in (y0, y1) for w in yaws],
                               np.float64), axis=0)
    if len(poses) == 1 and not np.any(poses):
        return pts
    lo, hi = pts[-2], pts[-1]
    box = np.array([[a, b, z] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                    for z in (lo[2], hi[2])])
    pts = np.concatenate([pts[:-2], box])
    return np.concatenate([pose_points(pts, p, np) for p in poses])


def fold_actions(scene: Scene, yaw, land: float, height: float, lift: float,
                 ctx: RetractionContext) -> np.ndarray:
    """The (..., 3, 1, 6) translation actions of a fold along ``yaw`` (..., rad from straight
    back): a vertical move of ``lift``, then the grasp point to ``y = land`` along ``yaw``
    ending ``height`` above its start, then a still action; lengths in the diameters of
    ``ctx`` (batch shape that of ``yaw`` or broadcastable). The expert's folds and the
    averaging gate's straight-back plans are such folds. ``yaw``, ``land`` and the rest positions
    are in the tissue frame; the actions are world translations (turned by the context's
    ``tissue_pose`` yaw)."""
    D = np.asarray(context_diameter(scene.cfg, ctx, np))
    g0 = np.asarray(scene.rest_positions(ctx, np, local=True))[..., scene.grasp_particles[0], :]
    yaw = np.asarray(yaw, np.float64)
    D, g0y = np.broadcast_to(D, yaw.shape), np.broadcast_to(g0[..., 1], yaw.shape)
    back = g0y - land * D
    a = np.zeros(yaw.shape + (3, 1, 6), np.float32)
    a[..., 0, 0, 2] = lift * D
    a[..., 1, 0, 0] = back * np.tan(yaw)
    a[..., 1, 0, 1] = -back
    a[..., 1, 0, 2] = (height - lift) * D
    return _actions_to_world(ctx, a)


def _actions_to_world(ctx: RetractionContext, a: np.ndarray) -> np.ndarray:
    """Tissue-frame actions ``(..., A, G, 6)`` (batch dims of ``ctx`` leading) -> world: the
    translation and the rotation vector turned by the context's yaw (exact at yaw 0)."""
    yaw = np.asarray(ctx.tissue_pose, np.float64)[..., 2, None, None, None]  # (..., A, G, 1)
    a64 = a.astype(np.float64)
    out = np.concatenate([pose_vectors(a64[..., :3], yaw, np),
                          pose_vectors(a64[..., 3:], yaw, np)], -1)
    return out.astype(a.dtype)


def size_ranges(ranges: RetractionRanges, sizes) -> RetractionRanges:
    """``Task.size_ranges``: ``ranges`` with the diameter range ``(min, max)`` of ``sizes``, each
    one tissue diameter (m; ``diffdef render --sizes 0.01 0.04 0.07``)."""
    ds = []
    for v in sizes:
        c = size_components(v)
        if len(c) != 1:
            raise ValueError(f"a retraction size is one tissue diameter (m), got {v!r}")
        ds.append(c[0])
    if not ds or not all(np.isfinite(d) and d > 0 for d in ds):
        raise ValueError(f"diameters must be finite and > 0 (m), got {ds}")
    return dataclasses.replace(ranges, diameter=(min(ds), max(ds)))


def size_label(cfg: TissueConfig, value) -> str:
    """``Task.size_label``: a diameter in cm."""
    return f"D = {100 * size_components(value)[0]:g} cm"


def scripted_actions(scene: Scene, ctx: RetractionContext, num_actions: int) -> np.ndarray:
    """Fold the free edge back toward the anchor and up over ``num_actions`` equal actions."""
    a = np.zeros((num_actions, scene.num_grippers, 6), np.float32)
    L = float(context_diameter(scene.cfg, ctx, np))
    a[:, :, 1] = -0.9 * L / num_actions
    a[:, :, 2] = 0.6 * L / num_actions
    return _actions_to_world(ctx, a)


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
    # pull the front back toward the anchor (-y), sideways and up. NOTE: the disc's folds end
    # 1.3 D back and up to ~1.55 D aside of the grasp start, beyond this range (unchanged for
    # now: widening it needs the controller data and its training test re-tuned)
    controller_pre_range=((-0.6, 0.6), (-0.9, 0.1), (0.0, 0.3)),
    default_context=default_context,
    scripted_actions=scripted_actions,
    fraction_label="points past the target plane",
    render_azimuth=60.0,
    context_label="tool",
    skin_rgba=(0.86, 0.52, 0.50, 1.0),
    size_scale=size_scale,
    scene_pose=scene_pose,
    size_ranges=size_ranges,
    size_label=size_label,
    size_help="tissue diameters in m, e.g. 0.01 0.04 0.07",
    scripted_label="scripted fold",
    # vectors written before per-context sizes were simulated at the reference diameter, those
    # written before per-context poses unposed
    configurables=(TissueConfig, RetractionRanges, sample_context),
    target_plane=world_plane,
    goal_check=goal_tool_clearance,
    # chosen on the validation split (bench/results/goal_filter_retraction.md)
    goal_check_margin=0.004,
    late_context_fields=(("diameter", lambda: TissueConfig().diameter),
                         ("tissue_pose", lambda: np.zeros(3))),
)
