"""diffdef-jax: multimodal goal shapes for deformable-object manipulation in JAX/Flax.

Subpackages: ``sim`` (MuJoCo/MJX scenes, env, camera, tasks, experts), ``data`` (datasets on
disk), ``models`` (PointNet/PointConv, DiffDef, DefGoalNet, DeformerNet), ``diffusion``
(schedules and reverse samplers), ``train`` (train loops, checkpoints), ``eval`` (metrics,
closed-loop servo, reports).
"""

from diffdef_jax import compat as _compat

_compat.apply()  # first: JAX 0.11 needs aliases before flax imports (diffdef_jax.compat)

__version__ = "0.1.0"
