"""Generated MJCF scenes for the two tasks: particle-lattice tissue and pillow.

MJX's JAX backend rejects MuJoCo ``flexcomp``, so deformables are lattices of particle bodies
(a sphere geom on three world-aligned slide joints) coupled by spatial tendons held at their
rest length by soft tendon-equality constraints (structural + shear edges). Anchored particles
are bodies without joints. Grippers are mocap bodies tied by soft ``connect`` equalities to a
small patch of particles around the grasp particle, so translating *and* rotating the mocap
body moves the patch. Context-varying rigid objects (retraction tool, packaging box) are mocap
bodies too: a context is set per environment in ``mocap_pos``/``mocap_quat`` while all
environments share ONE ``MjModel`` -- that is what lets ``jax.vmap`` batch contexts.

Contacts: particles (contype 2, conaffinity 1) never collide with each other; environment geoms
(floor, tool, box; contype 1, conaffinity 2) collide with particles only.

Coordinates (metres, z up):

* tissue: columns along x in ``[-width/2, width/2]``, rows along y in ``[0, length]``, the row
  at ``y = 0`` is anchored; layers stacked in z from ``height``. The grasp particle is on the top
  layer in the middle of the free edge (``y = length``). The target plane is ``y = length/2``
  (normal ``-y``: particles with ``y < length/2`` are past it).
* pillow: an ``nx x ny x nz`` block centred at the origin resting on the floor; grippers hold the
  middle of the top edge of the ``-x`` and ``+x`` faces; the open box is placed by the context.

Particle index order: tissue ``(layer, row, col)`` row-major; pillow ``(i, j, k)`` row-major.
``particles_from_qpos`` maps ``qpos`` to ``(P, 3)`` world positions without forward kinematics
(slide joints are world-aligned: position = rest position + joint displacement).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import gin
import mujoco
import numpy as np

P_CONTYPE, P_CONAFF = 2, 1  # particles: never collide with each other
E_CONTYPE, E_CONAFF = 1, 2  # environment geoms: collide with particles only

TASKS = ("retraction", "packaging")


def _f(x: float) -> str:
    return f"{float(x):.6g}"


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


@gin.configurable(module="diffdef_jax.sim.scene")
@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver and material settings shared by both scenes (defaults measured stable in MJX f32).

    Tendon-equality edges hold each edge at its rest length with compliance from ``edge_solref``
    (time constant >= 2 dt); ``edge_solimp`` 0.9 0.95 0.001 (0.95 0.99 went NaN in float32).
    """

    timestep: float = 0.002
    integrator: str = "Euler"
    solver: str = "CG"
    iterations: int = 10  # 5 went unstable (C and MJX) on random gripper actions
    # MuJoCo C's line search converges within 4 steps here (trajectories equal to 10 to the
    # 0.001 mm; bench/results/solver_settings.md), while MJX under vmap always runs all of them.
    ls_iterations: int = 4
    edge_solref: tuple[float, float] = (0.01, 1.0)
    edge_solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    grasp_solref: tuple[float, float] = (0.01, 1.0)
    grasp_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    contact_solref: tuple[float, float] = (0.005, 1.0)
    joint_damping: float = 5e-4
    max_contact_points: int = 32  # MJX contact slots kept (deepest first); <=0: no limit
    max_speed: float = 20.0  # |qvel| above this (m/s) flags the state unstable

    def validate(self) -> None:
        _check_types(self)
        if not self.timestep > 0:
            raise ValueError(f"timestep must be > 0, got {self.timestep}")
        if self.integrator not in ("Euler", "implicitfast", "implicit", "RK4"):
            raise ValueError(f"unknown integrator {self.integrator!r}")
        if self.solver not in ("CG", "Newton"):
            raise ValueError(f"unknown solver {self.solver!r} (MJX supports CG, Newton)")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("iterations and ls_iterations must be >= 1")
        if self.edge_solref[0] < 2 * self.timestep:
            raise ValueError(
                f"edge_solref time constant {self.edge_solref[0]} < 2*timestep: unstable"
            )
        if self.joint_damping < 0 or not self.max_speed > 0:
            raise ValueError("joint_damping must be >= 0 and max_speed > 0")


@gin.configurable(module="diffdef_jax.sim.scene")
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
        _check_types(self)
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
        _check_steps(self)
        self.physics.validate()


@gin.configurable(module="diffdef_jax.sim.scene")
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
        _check_types(self)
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
        _check_steps(self)
        self.physics.validate()


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: one shared ``MjModel`` plus the index arrays the env, camera and tasks use.

    Hashable by identity (``eq=False``) so it can be a static argument of ``jax.jit``.
    """

    task: str
    cfg: Any
    mj_model: mujoco.MjModel
    xml: str
    rest_pos: np.ndarray  # (P, 3) particle body positions at qpos0
    particle_body_ids: np.ndarray  # (P,)
    particle_qpos_adr: np.ndarray  # (P, 3) qpos address of the x/y/z slide; -1 when anchored
    anchored: np.ndarray  # (P,) bool
    grasp_particles: np.ndarray  # (G,) particle index held by each gripper
    grasp_eq_ids: np.ndarray  # (G, k) equality ids tying gripper g to its patch (for release)
    gripper_mocap_ids: np.ndarray  # (G,)
    context_mocap_ids: np.ndarray  # (C,) tool / box mocap ids
    context_geom_ids: np.ndarray  # tool geom (1,) or the 5 box geoms (5,)
    surface_faces: np.ndarray  # (F, 3) int triangles over particle indices (outward normals)
    particle_radius: float
    lattice_shape: tuple[int, ...]  # (layers, rows, cols) or (nx, ny, nz)

    @property
    def num_particles(self) -> int:
        return int(self.rest_pos.shape[0])

    @property
    def num_grippers(self) -> int:
        return int(self.gripper_mocap_ids.shape[0])

    @property
    def steps_per_action(self) -> int:
        return int(self.cfg.steps_per_action)

    @property
    def settle_steps(self) -> int:
        return int(self.cfg.settle_steps)

    @property
    def max_speed(self) -> float:
        return float(self.cfg.physics.max_speed)

    def particles_from_qpos(self, qpos):
        """(..., nq) qpos -> (..., P, 3) particle world positions (numpy or jax arrays)."""
        free = self.particle_qpos_adr >= 0
        adr = np.where(free, self.particle_qpos_adr, 0)
        disp = qpos[..., adr]  # (..., P, 3)
        return self.rest_pos + disp * free


def _check_types(cfg) -> None:
    """Scalar fields must have their default's kind: int fields an int, float fields a real
    number (not a bool or string); ValueError naming the field otherwise."""
    for f in dataclasses.fields(cfg):
        d, v = f.default, getattr(cfg, f.name)
        if isinstance(d, bool):
            ok = isinstance(v, (bool, np.bool_))
        elif isinstance(d, int):
            ok = isinstance(v, (int, np.integer)) and not isinstance(v, bool)
        elif isinstance(d, float):
            ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
        else:
            continue
        if not ok:
            raise ValueError(f"{type(cfg).__name__}.{f.name} must be {type(d).__name__}, "
                             f"got {v!r}")


def _check_steps(cfg) -> None:
    if cfg.steps_per_action < 1 or cfg.settle_steps < 0:
        raise ValueError("steps_per_action must be >= 1 and settle_steps >= 0")
    if cfg.settle_steps % cfg.steps_per_action:
        raise ValueError(f"settle_steps ({cfg.settle_steps}) must be a multiple of "
                         f"steps_per_action ({cfg.steps_per_action})")


def _header(name: str, ph: PhysicsConfig) -> str:
    mcp = ph.max_contact_points
    custom = (f'<custom><numeric name="max_contact_points" data="{int(mcp)}"/></custom>'
              if mcp and mcp > 0 else "")
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(ph.timestep)}" integrator="{ph.integrator}" solver="{ph.solver}"
          iterations="{ph.iterations}" ls_iterations="{ph.ls_iterations}" cone="pyramidal"
          gravity="0 0 -9.81"/>
  <size memory="64M"/>
  {custom}
"""


def _particle_xml(idx: int, pos, r: float, mass: float, ph: PhysicsConfig, anchored: bool) -> str:
    geom = (f'<geom name="g{idx}" type="sphere" size="{_f(r)}" mass="{_f(mass)}" '
            f'contype="{P_CONTYPE}" conaffinity="{P_CONAFF}" condim="1" '
            f'solref="{_v(ph.contact_solref)}" rgba=".9 .5 .5 1"/>')
    site = f'<site name="s{idx}" size="{_f(r * 0.5)}"/>'
    joints = "" if anchored else "".join(
        f'<joint name="j{idx}{a}" type="slide" axis="{ax}" damping="{_f(ph.joint_damping)}"/>'
        for a, ax in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True))
    return f'<body name="p{idx}" pos="{_v(pos)}">{joints}{geom}{site}</body>\n'


def _edges_xml(edges, ph: PhysicsConfig) -> tuple[str, str]:
    ten, eq = [], []
    for k, (a, b) in enumerate(edges):
        ten.append(f'<spatial name="t{k}" width="0.0005"><site site="s{a}"/><site site="s{b}"/>'
                   "</spatial>\n")
        eq.append(f'<tendon tendon1="t{k}" polycoef="0 1 0 0 0" solref="{_v(ph.edge_solref)}" '
                  f'solimp="{_v(ph.edge_solimp)}"/>\n')
    return "".join(ten), "".join(eq)


def _grasp_xml(g: int, patch, pos, ph: PhysicsConfig) -> str:
    center = pos[patch[0]]
    out = []
    for k, p in enumerate(patch):
        anchor = pos[p] - center  # in the gripper frame (identity orientation at qpos0)
        out.append(f'<connect name="grasp{g}_{k}" body1="gripper{g}" body2="p{p}" '
                   f'anchor="{_v(anchor)}" solref="{_v(ph.grasp_solref)}" '
                   f'solimp="{_v(ph.grasp_solimp)}"/>\n')
    return "".join(out)


def _grid_tris(ids: np.ndarray, flip: bool = False) -> list[tuple[int, int, int]]:
    """Triangulate a 2-D grid of particle ids; normal = (d/du x d/dv) unless ``flip``."""
    tris = []
    a, b = ids.shape
    for u, v in itertools.product(range(a - 1), range(b - 1)):
        p00, p10, p01, p11 = ids[u, v], ids[u + 1, v], ids[u, v + 1], ids[u + 1, v + 1]
        t1, t2 = (p00, p10, p11), (p00, p11, p01)
        if flip:
            t1, t2 = (p00, p11, p10), (p00, p01, p11)
        tris += [tuple(int(x) for x in t1), tuple(int(x) for x in t2)]
    return tris


def _box_faces(ids: np.ndarray) -> np.ndarray:
    """Surface triangles of a 3-D lattice ``ids[i, j, k]`` (axes x, y, z), outward normals."""
    tris = []
    tris += _grid_tris(ids[:, :, -1])  # top (+z): x cross y = +z
    tris += _grid_tris(ids[:, :, 0], flip=True)  # bottom
    tris += _grid_tris(ids[-1, :, :])  # +x: y cross z = +x
    tris += _grid_tris(ids[0, :, :], flip=True)
    tris += _grid_tris(ids[:, 0, :])  # -y: x cross z = -y
    tris += _grid_tris(ids[:, -1, :], flip=True)
    return np.asarray(tris, dtype=np.int32)


def _lattice_edges(ids: np.ndarray) -> list[tuple[int, int]]:
    """Structural (axis) + shear (face-diagonal) neighbour pairs of a 3-D id lattice."""
    offs = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1),
            (0, 1, 1), (0, 1, -1)]
    shape = ids.shape
    edges = []
    for a in itertools.product(*(range(n) for n in shape)):
        for o in offs:
            b = tuple(x + d for x, d in zip(a, o, strict=True))
            if all(0 <= x < n for x, n in zip(b, shape, strict=True)):
                edges.append((int(ids[a]), int(ids[b])))
    return edges


def _build_tissue(cfg: TissueConfig) -> Scene:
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
    edges = [(a, b) for a, b in _lattice_edges(ids) if not (anchored[a] and anchored[b])]
    ten, eq = _edges_xml(edges, ph)
    gc = C // 2
    gp = int(ids[L - 1, R - 1, gc])
    patch = [gp]
    if cfg.grasp_patch:
        patch += [int(ids[L - 1, R - 1, gc - 1]), int(ids[L - 2, R - 1, gc])]
        if gc + 1 < C:
            patch.append(int(ids[L - 1, R - 1, gc + 1]))
    eq += _grasp_xml(0, patch, pos, ph)
    bodies = "".join(_particle_xml(p, pos[p], r, mp, ph, anchored[p]) for p in range(len(pos)))
    tool_z = cfg.height + cfg.thickness + 0.03
    xml = _header("tissue_retraction", ph) + f"""
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 .1" contype="{E_CONTYPE}" conaffinity="{E_CONAFF}"
          condim="1" rgba=".8 .8 .8 1"/>
    <body name="gripper0" mocap="true" pos="{_v(pos[gp])}">
      <site name="gripper0_site" size="0.003" rgba="0 1 0 1"/>
    </body>
    <body name="tool" mocap="true" pos="0 {_f(cfg.length / 2)} {_f(tool_z)}">
      <geom name="tool" type="capsule" size="{_f(cfg.tool_radius)} {_f(cfg.tool_half_length)}"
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
    return _finish("retraction", cfg, xml, pos, anchored, [patch], ["gripper0"], ["tool"],
                   ["tool"], _tissue_faces(ids), r, (L, R, C))


def _tissue_faces(ids: np.ndarray) -> np.ndarray:
    # ids[layer, row, col] -> transpose to (col=x, row=y, layer=z) for _box_faces orientation
    return _box_faces(np.transpose(ids, (2, 1, 0)))


def _build_pillow(cfg: PillowConfig) -> Scene:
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
    ten, eq = _edges_xml(_lattice_edges(ids), ph)
    jm = ny // 2
    patches = []
    for i in (0, nx - 1):
        patch = [int(ids[i, jm, nz - 1]), int(ids[i, jm, nz - 2]), int(ids[i, jm - 1, nz - 1])]
        if jm + 1 < ny:
            patch.append(int(ids[i, jm + 1, nz - 1]))
        patches.append(patch)
    for g, patch in enumerate(patches):
        eq += _grasp_xml(g, patch, pos, ph)
    hx, hy = cfg.box_inner_half
    H, t = cfg.box_wall_height, cfg.box_wall_thickness
    # box frame: origin at the centre of the inner floor footprint at floor level
    boxes = [(0, 0, t, hx + 2 * t, hy + 2 * t, t),
             (-hx - t, 0, H / 2 + t, t, hy + 2 * t, H / 2 + t),
             (hx + t, 0, H / 2 + t, t, hy + 2 * t, H / 2 + t),
             (0, -hy - t, H / 2 + t, hx, t, H / 2 + t),
             (0, hy + t, H / 2 + t, hx, t, H / 2 + t)]
    box_xml = "".join(
        f'<geom name="box{k}" type="box" pos="{_v(b[:3])}" size="{_v(b[3:])}" '
        f'contype="{E_CONTYPE}" conaffinity="{E_CONAFF}" condim="1" rgba=".6 .6 .3 1"/>\n'
        for k, b in enumerate(boxes))
    grips = "".join(
        f'<body name="gripper{g}" mocap="true" pos="{_v(pos[p[0]])}">'
        f'<site name="gripper{g}_site" size="0.004" rgba="0 1 0 1"/></body>\n'
        for g, p in enumerate(patches))
    bodies = "".join(_particle_xml(p, pos[p], r, mp, ph, False) for p in range(len(pos)))
    xml = _header("pillow_packaging", ph) + f"""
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
    return _finish("packaging", cfg, xml, pos, anchored, patches,
                   [f"gripper{g}" for g in range(len(patches))], ["box"],
                   [f"box{k}" for k in range(5)], _box_faces(ids), r, (nx, ny, nz))


def _finish(task, cfg, xml, pos, anchored, patches, grippers, ctx_bodies, ctx_geoms, faces, r,
            shape) -> Scene:
    m = mujoco.MjModel.from_xml_string(xml)
    P = len(pos)
    body_ids = np.array([m.body(f"p{p}").id for p in range(P)], dtype=np.int32)
    adr = -np.ones((P, 3), dtype=np.int32)
    for p in range(P):
        if not anchored[p]:
            for a, ax in enumerate("xyz"):
                adr[p, a] = m.jnt_qposadr[m.joint(f"j{p}{ax}").id]
    np.testing.assert_allclose(m.body_pos[body_ids], pos, atol=1e-5)
    grasp_eq = np.array([[m.equality(f"grasp{g}_{k}").id for k in range(len(pt))]
                         for g, pt in enumerate(patches)], dtype=np.int32)
    return Scene(
        task=task, cfg=cfg, mj_model=m, xml=xml,
        rest_pos=m.body_pos[body_ids].astype(np.float64),
        particle_body_ids=body_ids, particle_qpos_adr=adr, anchored=anchored,
        grasp_particles=np.array([pt[0] for pt in patches], dtype=np.int32),
        grasp_eq_ids=grasp_eq,
        gripper_mocap_ids=np.array([m.body_mocapid[m.body(g).id] for g in grippers], np.int32),
        context_mocap_ids=np.array([m.body_mocapid[m.body(b).id] for b in ctx_bodies], np.int32),
        context_geom_ids=np.array([m.geom(g).id for g in ctx_geoms], np.int32),
        surface_faces=faces, particle_radius=float(r), lattice_shape=tuple(shape))


@gin.configurable(module="diffdef_jax.sim.scene")
def build_scene(task: str, cfg: TissueConfig | PillowConfig | None = None) -> Scene:
    """Build the scene of ``task`` ("retraction" or "packaging") from ``cfg`` (default config)."""
    if task == "retraction":
        cfg = TissueConfig() if cfg is None else cfg
        if not isinstance(cfg, TissueConfig):
            raise ValueError(f"retraction needs a TissueConfig, got {type(cfg).__name__}")
        return _build_tissue(cfg)
    if task == "packaging":
        cfg = PillowConfig() if cfg is None else cfg
        if not isinstance(cfg, PillowConfig):
            raise ValueError(f"packaging needs a PillowConfig, got {type(cfg).__name__}")
        return _build_pillow(cfg)
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")


# ---------------------------------------------------------------------------------------------
# small quaternion helpers (MuJoCo convention w, x, y, z), numpy/jax agnostic via ``xp``


def quat_mul(a, b, xp=np):
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return xp.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def rotvec_to_quat(v, xp=np):
    """Rotation vector (..., 3) -> unit quaternion (..., 4); smooth at 0."""
    th2 = xp.sum(v * v, axis=-1, keepdims=True)
    th = xp.sqrt(th2 + 1e-30)
    half = 0.5 * th
    small = th2 < 1e-12
    s = xp.where(small, 0.5 - th2 / 48.0, xp.sin(half) / xp.where(small, 1.0, th))
    return xp.concatenate([xp.cos(half), v * s], axis=-1)


def quat_to_mat(q, xp=np):
    """Unit quaternion (..., 4) -> rotation matrix (..., 3, 3)."""
    w, x, y, z = (q[..., i] for i in range(4))
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw_to_quat(yaw, xp=np):
    z = xp.zeros_like(yaw)
    return xp.stack([xp.cos(yaw / 2), z, z, xp.sin(yaw / 2)], axis=-1)


# ---------------------------------------------------------------------------------------------
# visual surface (rendering only)

SKIN_RGBA = {"retraction": (0.86, 0.52, 0.50, 1.0), "packaging": (0.93, 0.90, 0.80, 1.0)}


def with_skin(scene: Scene, rgba=None, hide_lattice: bool = True) -> Scene:
    """A copy of ``scene`` for rendering whose lattice carries a MuJoCo ``<skin>``: a triangle
    surface over ``scene.surface_faces``, each vertex bound (weight 1) to its particle body and
    inflated by the particle radius, so a render looks like tissue / a pillow instead of balls
    and sticks. Visual only: the skin has no mass, dofs or collisions (``nq``, ``nv``, bodies,
    geoms and constraints are those of ``scene``, so its states render unchanged); with
    ``hide_lattice`` the particle spheres and the tendons are drawn transparent. Never give the
    result to the simulator: physics stays on ``scene``."""
    used = np.unique(np.asarray(scene.surface_faces).ravel())
    remap = -np.ones(scene.num_particles, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[np.asarray(scene.surface_faces)]
    rest = scene.rest_pos[used]
    rgba = SKIN_RGBA.get(scene.task, (0.8, 0.6, 0.6, 1.0)) if rgba is None else rgba
    bones = "".join(
        f'      <bone body="p{int(p)}" bindpos="{_v(scene.rest_pos[p])}" bindquat="1 0 0 0" '
        f'vertid="{k}" vertweight="1"/>\n' for k, p in enumerate(used))
    skin = (f'  <deformable>\n    <skin name="surface" rgba="{_v(rgba)}" '
            f'inflate="{_f(scene.particle_radius)}" vertex="{" ".join(_v(v) for v in rest)}" '
            f'face="{" ".join(str(int(i)) for i in faces.ravel())}">\n{bones}    </skin>\n'
            '  </deformable>\n')
    end = scene.xml.rindex("</mujoco>")
    xml = scene.xml[:end] + skin + scene.xml[end:]
    m = mujoco.MjModel.from_xml_string(xml)
    base = scene.mj_model
    if (m.nq, m.nv, m.nbody, m.ngeom, m.neq, m.ntendon) != (
            base.nq, base.nv, base.nbody, base.ngeom, base.neq, base.ntendon):
        raise AssertionError("the skin changed the model's structure")
    if hide_lattice:
        m.geom_rgba[_particle_geoms(m, scene), 3] = 0.0
        m.site_rgba[[m.site(f"s{p}").id for p in range(scene.num_particles)], 3] = 0.0
        m.tendon_rgba[:, 3] = 0.0
    return dataclasses.replace(scene, mj_model=m, xml=xml)


def _particle_geoms(m, scene: Scene) -> np.ndarray:
    return np.array([m.geom(f"g{p}").id for p in range(scene.num_particles)], np.int64)
