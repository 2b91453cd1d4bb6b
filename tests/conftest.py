"""Test-wide settings: CPU-only JAX, float32, deterministic host behaviour."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
