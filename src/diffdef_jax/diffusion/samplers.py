"""Reverse samplers: DDPM (ancestral, variance β̃_t) and DDIM (strided, η), each one lax.scan.

Both take ``eps_fn(x_t, t) -> ε̂`` where ``t`` is a scalar int32 time index in ``[0, T)``; the
caller closes over everything else (condition, latent). The scan carries ``(x, key)`` and runs
over reversed time steps; wrap the caller in ``jax.jit`` (see ``diffdef_jax.sampling``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from diffdef_jax.diffusion.schedule import Schedule

EpsFn = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


def ddpm_sample(eps_fn: EpsFn, sched: Schedule, key: jax.Array, shape) -> jnp.ndarray:
    """Ancestral DDPM from x_T ~ N(0, I): x_{t-1} = (x_t - β_t/√(1-ᾱ_t) ε̂)/√α_t + √β̃_t z."""
    k0, key = jax.random.split(key)
    x = jax.random.normal(k0, shape, jnp.float32)

    def body(carry, t):
        x, key = carry
        key, kz = jax.random.split(key)
        eps = eps_fn(x, t)
        a, ab, bt = sched.alphas[t], sched.alpha_bars[t], sched.beta_tilde[t]
        mean = (x - (1.0 - a) / jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(a)
        z = jax.random.normal(kz, shape, jnp.float32)
        x = mean + jnp.sqrt(bt) * z  # β̃ at t = 0 is exactly 0: no noise on the last step
        return (x, key), None

    ts = jnp.arange(sched.num_steps - 1, -1, -1, dtype=jnp.int32)
    (x, _), _ = jax.lax.scan(body, (x, key), ts)
    return x


def ddim_timesteps(num_train_steps: int, steps: int) -> np.ndarray:
    """``steps`` time indices, evenly spaced from T-1 down to 0 (descending, unique)."""
    if not 1 <= steps <= num_train_steps:
        raise ValueError(f"DDIM steps must be in [1, {num_train_steps}], got {steps}")
    ts = np.unique(np.round(np.linspace(0, num_train_steps - 1, steps)).astype(np.int32))
    return ts[::-1].copy()


def ddim_sample(
    eps_fn: EpsFn, sched: Schedule, key: jax.Array, shape, steps: int, eta: float = 0.0
) -> jnp.ndarray:
    """DDIM (Song et al. 2021) over ``steps`` strided indices; ``eta=0`` is deterministic given
    x_T, ``eta=1`` matches DDPM's posterior variance on the strided chain."""
    ts = ddim_timesteps(sched.num_steps, steps)
    prev = np.concatenate([ts[1:], [-1]]).astype(np.int32)
    k0, key = jax.random.split(key)
    x = jax.random.normal(k0, shape, jnp.float32)

    def body(carry, tp):
        x, key = carry
        t, t_prev = tp[0], tp[1]
        key, kz = jax.random.split(key)
        eps = eps_fn(x, t)
        ab = sched.alpha_bars[t]
        ab_prev = jnp.where(t_prev >= 0, sched.alpha_bars[jnp.maximum(t_prev, 0)], 1.0)
        x0 = (x - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)
        sigma = eta * jnp.sqrt((1.0 - ab_prev) / (1.0 - ab)) * jnp.sqrt(1.0 - ab / ab_prev)
        dir_coef = jnp.sqrt(jnp.maximum(1.0 - ab_prev - sigma**2, 0.0))
        z = jax.random.normal(kz, shape, jnp.float32)
        x = jnp.sqrt(ab_prev) * x0 + dir_coef * eps + sigma * z
        return (x, key), None

    (x, _), _ = jax.lax.scan(body, (x, key), jnp.asarray(np.stack([ts, prev], axis=1)))
    return x


SAMPLERS = ("ddpm", "ddim")


def run_sampler(
    name: str, eps_fn: EpsFn, sched: Schedule, key, shape, steps: int | None = None,
    eta: float = 0.0,
) -> jnp.ndarray:
    """Dispatch on ``name`` ("ddpm" | "ddim"); ``steps`` is DDIM's step count (default T)."""
    if name == "ddpm":
        if steps not in (None, sched.num_steps):
            raise ValueError(f"ddpm runs all {sched.num_steps} steps; got steps={steps} "
                             "(use sampler='ddim' for fewer)")
        return ddpm_sample(eps_fn, sched, key, shape)
    if name == "ddim":
        return ddim_sample(eps_fn, sched, key, shape, steps or sched.num_steps, eta)
    raise ValueError(f"unknown sampler {name!r}; choose one of {SAMPLERS}")
