"""``diffdef render``: a picture of a task scene, its camera point clouds, optionally an MP4.

Writes into ``--out``:

* ``scene.png`` -- the MuJoCo scene (offscreen renderer; headless via ``MUJOCO_GL=egl``), the
  lattice drawn as a skinned surface (``sim.render.with_skin``; ``--lattice`` for the particles),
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

os.environ.setdefault("MUJOCO_GL", "egl")  # effective only if mujoco is not imported yet

import numpy as np  # noqa: E402

from diffdef_jax.atomic import write_bytes, write_npy  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.render import (  # noqa: E402
    make_renderer,
    render_frame,
    scene_camera,
    state_data,
    with_skin,
)
from diffdef_jax.video import write_mp4  # noqa: E402


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a task scene (PNG), its point clouds (PNG) and a rollout (MP4)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=tasks.names())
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
    p.add_argument("--lattice", action="store_true",
                   help="draw the particle lattice (spheres and tendons) instead of the skinned "
                        "surface")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# helpers (importable for tests)


def scripted_actions(task: str, scene, context, num_actions: int) -> np.ndarray:
    """A short demonstration-like plan ``(A, G, 6)`` (the task's ``scripted_actions``)."""
    if num_actions < 1:
        raise ValueError(f"--actions: need at least 1 action, got {num_actions}")
    return tasks.get(task).scripted_actions(scene, context, num_actions)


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


def png_bytes(image: np.ndarray) -> bytes:
    import imageio.v2 as imageio

    buf = io.BytesIO()
    imageio.imwrite(buf, image, format="png")
    return buf.getvalue()


def camera_clouds(task: str, scene, state, key, num_points: int):
    """Object / context views of ``state`` through the task camera (``sim.observe``), and the
    camera."""
    from diffdef_jax.sim.observe import ObsConfig, task_camera, task_views

    n = max(16, int(num_points))
    obs = ObsConfig(num_points=n, context_points=n)
    cam = task_camera(scene, obs)
    obj, con = task_views(key, scene, np.asarray(state.particles, np.float32), state.context, cam,
                          num_points=n, context_points=n)
    return obj, con, cam


def run(args: argparse.Namespace) -> int:
    import jax

    from diffdef_jax import validate
    from diffdef_jax.sim.backends import Simulator
    from diffdef_jax.viz import plot_clouds

    validate.check_output_dir(args.out)
    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    if args.substeps < 1 or args.fps < 1:
        raise ValueError("--substeps and --fps must be >= 1")
    out = Path(args.out)
    scene = tasks.build_scene(args.task)
    key_ctx, key_cam = jax.random.split(jax.random.key(args.seed))
    context = scene.task.sample_context(key_ctx, scene.cfg)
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
        if hasattr(context, "plane_point"):  # a target plane to draw
            plane = (np.asarray(context.plane_point), np.asarray(context.plane_normal))
        plot_clouds(out / "clouds.png", {"object": np.asarray(obj.points),
                                         "context": np.asarray(con.points)}, plane=plane,
                    title=f"{args.task} seed {args.seed}: camera clouds "
                          f"({int(obj.num_visible)} / {int(con.num_visible)} visible samples)")

        vis = scene if args.lattice else with_skin(scene)  # visual copy: same qpos layout
        try:
            renderer = make_renderer(vis.mj_model, args.width, args.height)
        except RuntimeError as e:
            print(f"diffdef render: error: {e}", file=sys.stderr)
            return 3
        with renderer:
            cam = scene_camera(scene, np.asarray(con.samples), np.asarray(state.particles))
            data = state_data(vis, state)
            write_bytes(out / "scene.png", png_bytes(render_frame(renderer, vis, state, cam,
                                                                 data)))
            print(f"wrote {out / 'scene.png'}, {out / 'clouds.png'}")
            if args.mp4:
                frames = [render_frame(renderer, vis, state, cam, data)]
                sub = np.repeat(actions / args.substeps, args.substeps, axis=0)
                for a in sub:
                    state = sim.step(state, a)
                    frames.append(render_frame(renderer, vis, state, cam, data))
                write_mp4(out / "rollout.mp4", np.stack(frames), fps=args.fps)
                print(f"wrote {out / 'rollout.mp4'} ({len(frames)} frames)")
    finally:
        sim.close()
    return 0
