"""diffdef_jax.sim: particle-lattice MuJoCo/MJX scenes, the functional env and two backends.

    scene = build_scene("retraction")            # or "packaging"; scene.task is its Task
    ctx = scene.task.sample_context(key)         # vmappable over keys
    state = env.reset(scene, ctx)                # batched when ctx has a leading dim
    state = env.step(scene, state, action)       # action (G, 6) / (B, G, 6)
    sim = Simulator(scene, "c")                  # same API on MuJoCo C (mujoco.rollout)
"""

import contextlib
import io

# MJX prints "Failed to import warp" on import when the optional Warp backend is absent; we use
# its JAX implementation only, so import it once here with that notice silenced.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from diffdef_jax.sim import env, tasks  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402
from diffdef_jax.sim.scene import PhysicsConfig, Scene  # noqa: E402
from diffdef_jax.sim.tasks import build_scene  # noqa: E402
from diffdef_jax.sim.tasks.packaging import PillowConfig  # noqa: E402
from diffdef_jax.sim.tasks.retraction import TissueConfig  # noqa: E402

__all__ = ["PhysicsConfig", "PillowConfig", "Scene", "Simulator", "TissueConfig", "build_scene",
           "env", "tasks"]
