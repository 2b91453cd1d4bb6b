"""Building blocks of the particle-lattice scenes: physics settings, MJCF pieces, ``Scene``.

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

Each task module (``sim/tasks/retraction.py``, ``sim/tasks/packaging.py``) assembles its scene
from these pieces and :func:`finish_scene`; ``diffdef_jax.sim.tasks.build_scene(name)`` builds
one. ``Scene.particles_from_qpos`` maps ``qpos`` to ``(P, 3)`` world positions without forward
kinematics (slide joints are world-aligned: position = rest position + joint displacement).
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

def fmt(x: float) -> str:
    return f"{float(x):.6g}"


def fmt_vec(xs) -> str:
    return " ".join(fmt(x) for x in xs)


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
        check_types(self)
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


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: one shared ``MjModel`` plus the index arrays the env, camera and tasks use.

    Hashable by identity (``eq=False``) so it can be a static argument of ``jax.jit``.
    """

    task: Any  # the task's ``sim.tasks.base.Task`` (its hooks and constants)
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


def check_types(cfg) -> None:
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


def check_steps(cfg) -> None:
    if cfg.steps_per_action < 1 or cfg.settle_steps < 0:
        raise ValueError("steps_per_action must be >= 1 and settle_steps >= 0")
    if cfg.settle_steps % cfg.steps_per_action:
        raise ValueError(f"settle_steps ({cfg.settle_steps}) must be a multiple of "
                         f"steps_per_action ({cfg.steps_per_action})")


def header_xml(name: str, ph: PhysicsConfig) -> str:
    mcp = ph.max_contact_points
    custom = (f'<custom><numeric name="max_contact_points" data="{int(mcp)}"/></custom>'
              if mcp and mcp > 0 else "")
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{fmt(ph.timestep)}" integrator="{ph.integrator}" solver="{ph.solver}"
          iterations="{ph.iterations}" ls_iterations="{ph.ls_iterations}" cone="pyramidal"
          gravity="0 0 -9.81"/>
  <size memory="64M"/>
  {custom}
"""


def particle_xml(idx: int, pos, r: float, mass: float, ph: PhysicsConfig, anchored: bool) -> str:
    geom = (f'<geom name="g{idx}" type="sphere" size="{fmt(r)}" mass="{fmt(mass)}" '
            f'contype="{P_CONTYPE}" conaffinity="{P_CONAFF}" condim="1" '
            f'solref="{fmt_vec(ph.contact_solref)}" rgba=".9 .5 .5 1"/>')
    site = f'<site name="s{idx}" size="{fmt(r * 0.5)}"/>'
    joints = "" if anchored else "".join(
        f'<joint name="j{idx}{a}" type="slide" axis="{ax}" damping="{fmt(ph.joint_damping)}"/>'
        for a, ax in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True))
    return f'<body name="p{idx}" pos="{fmt_vec(pos)}">{joints}{geom}{site}</body>\n'


def edges_xml(edges, ph: PhysicsConfig) -> tuple[str, str]:
    ten, eq = [], []
    for k, (a, b) in enumerate(edges):
        ten.append(f'<spatial name="t{k}" width="0.0005"><site site="s{a}"/><site site="s{b}"/>'
                   "</spatial>\n")
        eq.append(f'<tendon tendon1="t{k}" polycoef="0 1 0 0 0" solref="{fmt_vec(ph.edge_solref)}" '
                  f'solimp="{fmt_vec(ph.edge_solimp)}"/>\n')
    return "".join(ten), "".join(eq)


def grasp_xml(g: int, patch, pos, ph: PhysicsConfig) -> str:
    center = pos[patch[0]]
    out = []
    for k, p in enumerate(patch):
        anchor = pos[p] - center  # in the gripper frame (identity orientation at qpos0)
        out.append(f'<connect name="grasp{g}_{k}" body1="gripper{g}" body2="p{p}" '
                   f'anchor="{fmt_vec(anchor)}" solref="{fmt_vec(ph.grasp_solref)}" '
                   f'solimp="{fmt_vec(ph.grasp_solimp)}"/>\n')
    return "".join(out)


def grid_tris(ids: np.ndarray, flip: bool = False) -> list[tuple[int, int, int]]:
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


def box_faces(ids: np.ndarray) -> np.ndarray:
    """Surface triangles of a 3-D lattice ``ids[i, j, k]`` (axes x, y, z), outward normals."""
    tris = []
    tris += grid_tris(ids[:, :, -1])  # top (+z): x cross y = +z
    tris += grid_tris(ids[:, :, 0], flip=True)  # bottom
    tris += grid_tris(ids[-1, :, :])  # +x: y cross z = +x
    tris += grid_tris(ids[0, :, :], flip=True)
    tris += grid_tris(ids[:, 0, :])  # -y: x cross z = -y
    tris += grid_tris(ids[:, -1, :], flip=True)
    return np.asarray(tris, dtype=np.int32)


def lattice_edges(ids: np.ndarray) -> list[tuple[int, int]]:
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


def finish_scene(task, cfg, xml, pos, anchored, patches, grippers, ctx_bodies, ctx_geoms, faces,
                 r, shape) -> Scene:
    """Compile ``xml`` and collect the index tables of a lattice scene of ``task`` (a Task)."""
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
