"""Rendering a scene with MuJoCo's offscreen renderer (headless through EGL): the renderer, a
camera framing a scene, frames of states, servo frames with the goal overlaid, and a visual
``<skin>`` over the lattice so a render looks like tissue / a pillow. Visual only: nothing here
changes the physics.
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import numpy as np

from diffdef_jax.sim import env, tasks
from diffdef_jax.sim.scene import Scene, fmt, fmt_vec, sized_model

_GL_BEFORE = os.environ.get("MUJOCO_GL")  # the user's choice, if any, when this was imported


def make_renderer(model, width: int, height: int):
    """A ``mujoco.Renderer`` (offscreen buffer enlarged if needed); clear error if no GL."""
    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16x16, got {width}x{height}")
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    from mujoco.rendering.classic import gl_context  # lazy: GL is set up at first render

    used = getattr(gl_context, "_MUJOCO_GL", "") or "glfw"
    if _GL_BEFORE is None and used != "egl" and not os.environ.get("DISPLAY"):
        # mujoco picked its GL backend when first imported, before MUJOCO_GL=egl was set here
        # (another module imported it): headless and no user choice, so use EGL.
        try:
            from mujoco.egl import GLContext as EGLContext

            gl_context.GLContext = EGLContext
            used = "egl"
        except Exception:  # noqa: BLE001 - EGL libraries missing: report below
            pass
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # missing EGL/OSMesa libraries, no display for GLFW, ...
        raise RuntimeError(
            f"MuJoCo offscreen rendering is unavailable (GL backend {used!r}): {e}. "
            "Run with MUJOCO_GL=egl (needs libegl1, libegl-mesa0, libgl1-mesa-dri) or "
            "MUJOCO_GL=osmesa (needs libosmesa6)."
        ) from e


def scene_camera(scene, context_points: np.ndarray, particles: np.ndarray):
    """A free ``MjvCamera`` framing the object and its context from a 3/4 view."""
    pts = np.concatenate([particles, context_points], 0)
    lo, hi = pts.min(0), pts.max(0)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (lo + hi) / 2
    cam.distance = float(max(np.linalg.norm(hi - lo), 0.05) * 1.6)
    cam.azimuth = float(scene.task.render_azimuth)
    cam.elevation = -35.0
    return cam


def state_data(scene, state, data=None):
    """An ``MjData`` at ``state`` (qpos, mocap poses) after ``mj_forward`` (for rendering)."""
    m = scene.mj_model
    d = mujoco.MjData(m) if data is None else data
    d.qpos[:] = np.asarray(state.qpos, np.float64)
    d.mocap_pos[:] = np.asarray(state.mocap_pos, np.float64)
    d.mocap_quat[:] = np.asarray(state.mocap_quat, np.float64)
    mujoco.mj_forward(m, d)
    return d


def render_frame(renderer, scene, state, cam, data=None) -> np.ndarray:
    renderer.update_scene(state_data(scene, state, data), camera=cam)
    return renderer.render().copy()


def servo_frames(task: str, particles, context=None, goal=None, *, width: int = 480,
                 height: int = 360, hold: int = 2, scene=None) -> np.ndarray:
    """MuJoCo frames ``(T * hold, H, W, 3)`` of a recorded servo trajectory ``particles``
    ``(T, P, 3)`` (one state per plan), the lattice skinned (``sim.scene.with_skin``), the
    context (tool / box) placed from ``context``, the gripper at its grasp particle and the
    ``goal`` cloud ``(N, 3)`` overlaid as small green spheres. The particle positions are the
    simulator's; the frames between plans are not interpolated (each state is held ``hold``
    frames). Raises RuntimeError when no offscreen GL is available."""
    particles = np.asarray(particles, np.float64)
    scene = tasks.build_scene(task) if scene is None else scene
    if particles.ndim != 3 or particles.shape[1:] != (scene.num_particles, 3):
        raise ValueError(f"servo particles: expected (T, {scene.num_particles}, 3), got "
                         f"{particles.shape}")
    if context is None:
        context = scene.task.default_context()
    vis = sized_visual(with_skin(scene), scene, context)
    st = env.initial_state(scene, context, xp=np)
    rest = np.asarray(scene.rest_positions(jax_tree_np(context), np))
    free = scene.particle_qpos_adr >= 0
    qpos0 = np.asarray(scene.mj_model.qpos0, np.float64)
    goal = None if goal is None else np.asarray(goal, np.float64)
    ctx_pts = np.asarray(st.mocap_pos)[scene.context_mocap_ids]
    extent = [particles.reshape(-1, 3), ctx_pts] + ([goal] if goal is not None else [])
    cam = scene_camera(scene, np.concatenate(extent[1:]), extent[0])
    r = 0.35 * float(scene.particle_radii(jax_tree_np(context), np))
    frames = []
    with make_renderer(vis.mj_model, width, height) as renderer:
        d = mujoco.MjData(vis.mj_model)
        for p in particles:
            qpos = qpos0.copy()
            qpos[scene.particle_qpos_adr[free]] = (p - rest)[free]
            mpos = np.asarray(st.mocap_pos, np.float64).copy()
            mpos[scene.gripper_mocap_ids] = p[scene.grasp_particles]
            d.qpos[:], d.mocap_pos[:] = qpos, mpos
            d.mocap_quat[:] = np.asarray(st.mocap_quat, np.float64)
            mujoco.mj_forward(vis.mj_model, d)
            renderer.update_scene(d, camera=cam)
            scn = renderer.scene
            for g in (goal if goal is not None else ()):
                if scn.ngeom >= scn.maxgeom:
                    break
                mujoco.mjv_initGeom(scn.geoms[scn.ngeom], int(mujoco.mjtGeom.mjGEOM_SPHERE),
                                    np.array([r, 0.0, 0.0]), g, np.eye(3).ravel(),
                                    np.array([0.1, 0.85, 0.2, 0.9], np.float32))
                scn.ngeom += 1
            img = renderer.render().copy()
            frames += [img] * max(1, int(hold))
    return np.stack(frames)


# ---------------------------------------------------------------------------------------------
# visual surface (rendering only)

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
    rgba = scene.task.skin_rgba if rgba is None else rgba
    bones = "".join(
        f'      <bone body="p{int(p)}" bindpos="{fmt_vec(scene.rest_pos[p])}" bindquat="1 0 0 0" '
        f'vertid="{k}" vertweight="1"/>\n' for k, p in enumerate(used))
    skin = (f'  <deformable>\n    <skin name="surface" rgba="{fmt_vec(rgba)}" '
            f'inflate="{fmt(scene.particle_radius)}" vertex="{" ".join(fmt_vec(v) for v in rest)}" '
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


def sized_visual(vis: Scene, scene: Scene, context) -> Scene:
    """``vis`` (``scene`` or its ``with_skin`` copy) with the model of ONE context's object size
    and pose (``sim.scene.sized_model``; the skin's inflation scaled with the particles): what
    the simulator ran for that context. ``vis`` itself when the size is per scene."""
    if scene.lattice is None:
        return vis
    ctx = jax_tree_np(context)
    axes, iso = scene.scale(ctx, np)
    m = sized_model(vis.mj_model, scene.lattice, axes, iso, scene.pose(ctx, np))
    if m.nskin:
        m.skin_inflate[:] = vis.mj_model.skin_inflate * float(iso)
    return dataclasses.replace(vis, mj_model=m)


def jax_tree_np(tree):
    import jax

    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def _particle_geoms(m, scene: Scene) -> np.ndarray:
    return np.array([m.geom(f"g{p}").id for p in range(scene.num_particles)], np.int64)
