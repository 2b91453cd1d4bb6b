"""``diffdef render``: a picture of a task scene, its camera point clouds, optionally an MP4.

Writes into ``--out``:

* ``scene.png`` -- the MuJoCo scene (offscreen renderer; headless via ``MUJOCO_GL=egl``),
* ``clouds.png`` -- the depth camera's object and context clouds (and the retraction target
  plane) as a 3-D scatter, plus ``object_cloud.npy`` / ``context_cloud.npy``,
* ``rollout.mp4`` (with ``--mp4``) -- a short scripted rollout, one frame per sub-action.

The context is sampled from ``--seed``; the physics runs on the MuJoCo C backend by default.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from pathlib import Path

_GL_BEFORE = os.environ.get("MUJOCO_GL")  # the user's choice, if any
os.environ.setdefault("MUJOCO_GL", "egl")  # effective only if mujoco is not imported yet

import numpy as np  # noqa: E402

from diffdef_jax.atomic import write_bytes, write_npy  # noqa: E402

TASKS = ("retraction", "packaging")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a task scene (PNG), its point clouds (PNG) and a rollout (MP4)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="context sampling seed (default 0)")
    p.add_argument("--width", type=int, default=480, help="scene image width (px)")
    p.add_argument("--height", type=int, default=360, help="scene image height (px)")
    p.add_argument("--points", type=int, default=512, help="points per camera cloud")
    p.add_argument("--backend", choices=("c", "mjx"), default="c", help="physics backend")
    p.add_argument("--mp4", action="store_true", help="also write rollout.mp4")
    p.add_argument("--actions", default="6",
                   help="scripted rollout: a number of actions (default 6) or an .npy file "
                        "of actions (A, G, 6)")
    p.add_argument("--substeps", type=int, default=3,
                   help="frames per action: each action is split into this many equal parts")
    p.add_argument("--fps", type=int, default=8, help="MP4 frame rate")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# helpers (importable for tests)


def scripted_actions(task: str, scene, context, num_actions: int) -> np.ndarray:
    """A short demonstration-like plan ``(A, G, 6)`` (translations only).

    retraction: fold the free edge back toward the anchor and up; packaging: lift the pillow,
    carry it over the box, lower it.
    """
    if num_actions < 1:
        raise ValueError(f"--actions: need at least 1 action, got {num_actions}")
    G = scene.num_grippers
    a = np.zeros((num_actions, G, 6), np.float32)
    if task == "retraction":
        L = float(scene.cfg.length)
        a[:, :, 1] = -0.9 * L / num_actions
        a[:, :, 2] = 0.6 * L / num_actions
        return a
    box = np.asarray(context.box_pos, np.float64)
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


def load_actions(spec: str, task: str, scene, context) -> np.ndarray:
    """``--actions``: an int (scripted plan of that length) or an ``.npy`` path ``(A, G, 6)``."""
    if spec.endswith(".npy"):
        path = Path(spec)
        if not path.exists():
            raise ValueError(f"--actions: file not found: {path}")
        a = np.load(path, allow_pickle=False)
        G = scene.num_grippers
        if a.ndim != 3 or a.shape[1:] != (G, 6) or a.shape[0] == 0:
            raise ValueError(f"--actions: expected shape (A, {G}, 6), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("--actions: contains NaN/Inf")
        return a.astype(np.float32)
    try:
        n = int(spec)
    except ValueError:
        raise ValueError(f"--actions: expected a number or an .npy file, got {spec!r}") from None
    return scripted_actions(task, scene, context, n)


def make_renderer(model, width: int, height: int):
    """A ``mujoco.Renderer`` (offscreen buffer enlarged if needed); clear error if no GL."""
    import mujoco

    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16x16, got {width}x{height}")
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    from mujoco.rendering.classic import gl_context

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
    import mujoco

    pts = np.concatenate([particles, context_points], 0)
    lo, hi = pts.min(0), pts.max(0)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (lo + hi) / 2
    cam.distance = float(max(np.linalg.norm(hi - lo), 0.05) * 1.6)
    cam.azimuth = 60.0 if scene.task == "retraction" else 110.0
    cam.elevation = -35.0
    return cam


def state_data(scene, state, data=None):
    """An ``MjData`` at ``state`` (qpos, mocap poses) after ``mj_forward`` (for rendering)."""
    import mujoco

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


def png_bytes(image: np.ndarray) -> bytes:
    import imageio.v2 as imageio

    buf = io.BytesIO()
    imageio.imwrite(buf, image, format="png")
    return buf.getvalue()


def camera_clouds(task: str, scene, state, key, num_points: int):
    """Object / context camera views of ``state`` (exact ray-cast visibility), and the camera."""
    from diffdef_jax.sim import camera as C
    from diffdef_jax.sim.tasks import packaging, retraction

    particles = np.asarray(state.particles, np.float32)
    if task == "retraction":
        p0, p1, r = retraction.tool_capsule(scene, state.context, xp=np)
        p0, p1 = np.asarray(p0, np.float32), np.asarray(p1, np.float32)
        extent = np.asarray(C.capsule_samples(p0, p1, r, 8, 4, 2))
        direction = (0.3, -1.0, 1.2)
    else:
        centers, half, rots = (np.asarray(x, np.float32)
                               for x in packaging.box_geoms(scene, state.context, xp=np))
        extent = np.asarray(C.boxes_samples(centers, half, rots, 2))
        direction = (-0.6, -0.8, 1.4)
    cam = C.look_at_fit(np.concatenate([particles, extent], 0), direction=direction,
                        width=96, height=96)
    if task == "retraction":
        obj, con = C.retraction_views(key, particles, scene.surface_faces, p0, p1, r, cam,
                                      num_points, num_points)
    else:
        obj, con = C.packaging_views(key, particles, scene.surface_faces, centers, half, rots,
                                     cam, num_points, num_points)
    return obj, con, cam


# ---------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    import jax

    from diffdef_jax import validate
    from diffdef_jax.sim.backends import Simulator
    from diffdef_jax.sim.scene import build_scene
    from diffdef_jax.sim.tasks import task_module
    from diffdef_jax.viz import plot_clouds

    validate.check_output_dir(args.out)
    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    if args.substeps < 1 or args.fps < 1:
        raise ValueError("--substeps and --fps must be >= 1")
    out = Path(args.out)
    scene = build_scene(args.task)
    mod = task_module(args.task)
    key_ctx, key_cam = jax.random.split(jax.random.key(args.seed))
    context = mod.sample_context(key_ctx, scene.cfg)
    actions = load_actions(args.actions, args.task, scene, context) if args.mp4 else None

    sim = Simulator(scene, backend=args.backend, **({"nthread": 1} if args.backend == "c" else {}))
    try:
        state = sim.reset(context)
        if not np.all(np.isfinite(np.asarray(state.particles))):
            raise RuntimeError("the simulation went unstable during reset (NaN particles)")
        obj, con, _ = camera_clouds(args.task, scene, state, key_cam, args.points)
        write_npy(out / "object_cloud.npy", np.asarray(obj.points))
        write_npy(out / "context_cloud.npy", np.asarray(con.points))
        plane = None
        if args.task == "retraction":
            plane = (np.asarray(context.plane_point), np.asarray(context.plane_normal))
        plot_clouds(out / "clouds.png", {"object": np.asarray(obj.points),
                                         "context": np.asarray(con.points)}, plane=plane,
                    title=f"{args.task} seed {args.seed}: camera clouds "
                          f"({int(obj.num_visible)} / {int(con.num_visible)} visible samples)")

        try:
            renderer = make_renderer(scene.mj_model, args.width, args.height)
        except RuntimeError as e:
            print(f"diffdef render: error: {e}", file=sys.stderr)
            return 3
        with renderer:
            cam = scene_camera(scene, np.asarray(con.samples), np.asarray(state.particles))
            data = state_data(scene, state)
            write_bytes(out / "scene.png", png_bytes(render_frame(renderer, scene, state, cam,
                                                                 data)))
            print(f"wrote {out / 'scene.png'}, {out / 'clouds.png'}")
            if args.mp4:
                frames = [render_frame(renderer, scene, state, cam, data)]
                sub = np.repeat(actions / args.substeps, args.substeps, axis=0)
                for a in sub:
                    state = sim.step(state, a)
                    frames.append(render_frame(renderer, scene, state, cam, data))
                _write_mp4(out / "rollout.mp4", np.stack(frames), args.fps)
                print(f"wrote {out / 'rollout.mp4'} ({len(frames)} frames)")
    finally:
        sim.close()
    return 0


def _write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    """H.264 MP4 via imageio-ffmpeg, written to a temp sibling then moved into place."""
    import warnings

    import imageio.v2 as imageio

    tmp = path.with_name(f".{path.name}.partial.mp4")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with warnings.catch_warnings():  # ffmpeg runs in a subprocess: JAX's fork warning is moot
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            with imageio.get_writer(str(tmp), fps=fps, codec="libx264", macro_block_size=1,
                                    quality=7) as w:
                for f in frames:
                    w.append_data(f)
        with open(tmp, "rb") as f:
            data = f.read()
    finally:
        if tmp.exists():
            tmp.unlink()
    write_bytes(path, data)
