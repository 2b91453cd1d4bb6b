"""Test-wide settings: CPU-only JAX, float32, deterministic host behaviour."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import gin  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _fresh_gin_config():
    """gin bindings are process-global: no test sees another test's presets or CLI bindings."""
    gin.clear_config()
    yield
    gin.clear_config()
