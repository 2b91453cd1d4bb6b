"""A synthetic two-mode goal problem for tests and benchmarks (deterministic per key).

Each example has a *current* cloud (a flat rectangular patch of random size and position, and
random yaw if ``random_yaw``),
a *context* cloud (a small sphere beside the patch, at a random bearing θ) and two equally
valid goals: the current patch slid a distance ``offset × size`` to the left or to the right of
the direction towards the context (perpendicular to it, in the horizontal plane). The label
``mode`` (0 = left, 1 = right) picks ``goal``; both modes are returned in ``goal_modes``. The
average of the two modes is the current patch itself, which is what a deterministic L2 /
Chamfer regressor converges to and which lies far from either valid goal.
"""

from __future__ import annotations

import gin
import jax
import jax.numpy as jnp
import numpy as np


def _patch(key, n, size, yaw, centre):
    u = jax.random.uniform(key, (n, 2), minval=-0.5, maxval=0.5) * jnp.array([1.0, 0.6]) * size
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    xy = u @ jnp.array([[c, s], [-s, c]])
    return jnp.concatenate([xy, jnp.zeros((n, 1))], axis=-1) + centre


def _sphere(key, n, radius, centre):
    v = jax.random.normal(key, (n, 3))
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True) * radius + centre


def two_mode_example(key, num_points: int = 64, num_context_points: int = 32,
                     offset: float = 0.3, random_yaw: bool = False,
                     bearing_jitter: float | None = None) -> dict:
    """One example: ``current (N,3)``, ``context (M,3)``, ``goal (N,3)``, ``goal_modes (2,N,3)``,
    ``mode`` (int32)."""
    ks = jax.random.split(key, 8)
    size = jax.random.uniform(ks[0], (), minval=0.8, maxval=1.2)
    yaw = jax.random.uniform(ks[1], (), minval=-np.pi, maxval=np.pi) if random_yaw else 0.0
    if bearing_jitter is None:  # the context anywhere around the patch
        theta = jax.random.uniform(ks[2], (), minval=-np.pi, maxval=np.pi)
    else:  # the context on the -x or +x side (± jitter): the modes are always near ±y
        k_side, k_jit = jax.random.split(ks[2])
        theta = np.pi * jax.random.bernoulli(k_side) + bearing_jitter * jax.random.uniform(
            k_jit, (), minval=-1.0, maxval=1.0)
    centre = jnp.concatenate([0.2 * jax.random.normal(ks[3], (2,)), jnp.zeros(1)])
    current = _patch(ks[4], num_points, size, yaw, centre)
    toward = jnp.array([jnp.cos(theta), jnp.sin(theta), 0.0])
    context = _sphere(ks[5], num_context_points, 0.2 * size, centre + 1.0 * size * toward)
    left = jnp.array([-jnp.sin(theta), jnp.cos(theta), 0.0]) * offset * size
    # goal points are resampled on the displaced patch (not the same points moved)
    base = _patch(ks[6], num_points, size, yaw, centre)
    modes = jnp.stack([base + left, base - left])
    mode = jax.random.bernoulli(ks[7]).astype(jnp.int32)
    return dict(current=current, context=context, goal=modes[mode], goal_modes=modes, mode=mode)


@gin.configurable(module="diffdef_jax.synthetic")
def two_mode_dataset(key, num_examples: int = 512, num_points: int = 64,
                     num_context_points: int = 32, offset: float = 0.3,
                     random_yaw: bool = False, bearing_jitter: float | None = None) -> dict:
    """``num_examples`` examples of :func:`two_mode_example`, stacked on a leading axis.

    ``offset`` is the slide in units of the patch length; the patch's std is about 0.19 of its
    length, so the default 0.3 moves each goal about 1.5 current-cloud stds (the normalised
    frame the models work in) and the two modes are about 3 stds apart. ``bearing_jitter``
    (radians) puts the context on the ±x side only, so the modes are near ±y for every
    context: an easier problem for a Gaussian latent prior (see tests/test_diffdef_vs_*)."""
    if num_examples < 1:
        raise ValueError(f"num_examples must be >= 1, got {num_examples}")
    keys = jax.random.split(key, num_examples)
    f = jax.vmap(lambda k: two_mode_example(k, num_points, num_context_points, offset,
                                            random_yaw, bearing_jitter))
    return {k: np.asarray(v) for k, v in jax.jit(f)(keys).items()}


def training_arrays(ds: dict) -> dict:
    """The arrays a goal model trains on (drops the labels): current, context, goal."""
    return {k: ds[k] for k in ("current", "context", "goal")}
