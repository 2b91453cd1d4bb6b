"""diffdef_jax.sim: particle-lattice MuJoCo/MJX scenes, the functional env and two backends.

    scene = build_scene("retraction")            # or "packaging"
    ctx = tasks.retraction.sample_context(key)   # vmappable over keys
    state = env.reset(scene, ctx)                # batched when ctx has a leading dim
    state = env.step(scene, state, action)       # action (G, 6) / (B, G, 6)
    sim = Simulator(scene, "c")                  # same API on MuJoCo C (mujoco.rollout)
"""

from diffdef_jax.sim import env, tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.scene import PhysicsConfig, PillowConfig, Scene, TissueConfig, build_scene

__all__ = ["PhysicsConfig", "PillowConfig", "Scene", "Simulator", "TissueConfig", "build_scene",
           "env", "tasks"]
