"""The task camera's view of a scene: ONE function every stage observes through.

Demonstrations (``data.demos``), controller data (``data.controller``) and the closed-loop servo
(``eval.servo``) all see the object through :func:`task_views`, so training and evaluation
observe identically. Visibility is exact (ray casting against the object's surface triangles and
the tool capsule / box geoms: ``camera.retraction_views`` / ``camera.packaging_views``); the
z-buffer views of ``camera`` are for arbitrary point sets and mis-classify thin walls and the
lower tissue layer at the task cameras' resolution.
"""

from __future__ import annotations

import jax.numpy as jnp

from diffdef_jax.sim import camera as cam_lib
from diffdef_jax.sim.scene import Scene
from diffdef_jax.sim.tasks import task_module

BOX_SAMPLES_PER_FACE = 16  # context surface samples per box face side (16^2 per face)


def task_views(key, scene: Scene, particles, context, cam: cam_lib.CameraParams,
               num_points: int, context_points: int, noise_std: float = 0.0, *,
               subdiv: int = 5) -> tuple[cam_lib.CameraView, cam_lib.CameraView]:
    """``(object_view, context_view)`` of ONE environment (vmap for a batch; jittable).

    ``particles``: (P, 3) world positions; ``context``: the task's context struct.
    """
    particles = jnp.asarray(particles, jnp.float32)
    faces = jnp.asarray(scene.surface_faces)
    if scene.task == "retraction":
        p0, p1, r = task_module("retraction").tool_capsule(scene, context, xp=jnp)
        return cam_lib.retraction_views(key, particles, faces, p0, p1, r, cam,
                                        num_points=num_points, context_points=context_points,
                                        noise_std=noise_std, subdiv=subdiv)
    if scene.task == "packaging":
        centers, half, rots = task_module("packaging").box_geoms(scene, context, xp=jnp)
        return cam_lib.packaging_views(key, particles, faces, centers,
                                       jnp.asarray(half, jnp.float32), rots, cam,
                                       num_points=num_points, context_points=context_points,
                                       noise_std=noise_std, subdiv=subdiv,
                                       n_per_face=BOX_SAMPLES_PER_FACE)
    raise ValueError(f"unknown task {scene.task!r} (expected 'retraction' or 'packaging')")
