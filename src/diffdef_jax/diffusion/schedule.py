"""Variance schedule and the forward process q(x_t | x_0).

Time steps are 0-indexed: index ``t`` in ``[0, T)`` is step ``t + 1`` of the papers, so
``alpha_bars[0] = 1 - betas[0]`` and the posterior variance of the first step is 0.
"""

from __future__ import annotations

from typing import NamedTuple

import gin
import jax
import jax.numpy as jnp
import numpy as np


class Schedule(NamedTuple):
    """Arrays of length T (a pytree): betas, alphas, alpha_bars, and the posterior variance
    ``beta_tilde[t] = (1 - alpha_bar[t-1]) / (1 - alpha_bar[t]) * beta[t]`` (0 at t = 0)."""

    betas: jnp.ndarray
    alphas: jnp.ndarray
    alpha_bars: jnp.ndarray
    beta_tilde: jnp.ndarray

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


@gin.configurable(module="diffdef_jax.diffusion")
def linear_schedule(num_steps: int = 100, beta_1: float = 1e-4, beta_T: float = 0.02) -> Schedule:
    """Linear β from ``beta_1`` to ``beta_T`` over ``num_steps`` steps (DiffDef: 100, 1e-4,
    0.02)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0.0 < beta_1 <= beta_T < 1.0:
        raise ValueError(f"need 0 < beta_1 <= beta_T < 1, got {beta_1}, {beta_T}")
    return _from_betas(np.linspace(beta_1, beta_T, num_steps, dtype=np.float64))


def cosine_schedule(num_steps: int = 100, s: float = 0.008, max_beta: float = 0.999) -> Schedule:
    """The cosine schedule of Nichol & Dhariwal (2021): ``ᾱ(t) = f(t) / f(0)`` with
    ``f(t) = cos²((t / T + s) / (1 + s) · π / 2)``, ``β_t = min(1 - ᾱ_t / ᾱ_(t-1), max_beta)``.

    Against a linear β it spends more of its steps at low noise (T = 100: 12 steps with
    ``sqrt(1 - ᾱ) < 0.2``, the linear 1e-4 → 0.12 schedule 8) and ends at ᾱ_T ≈ 0, so x_T is
    N(0, I) whatever the frame. Not a gin configurable: a DiffDef's checkpoint records only
    ``schedule_kind``, so ``s`` and ``max_beta`` stay at these defaults wherever it is loaded."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0.0 <= s < 1.0 or not 0.0 < max_beta < 1.0:
        raise ValueError(f"need 0 <= s < 1 and 0 < max_beta < 1, got {s}, {max_beta}")
    t = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    f = np.cos((t + s) / (1.0 + s) * np.pi / 2.0) ** 2
    ab = f / f[0]
    return _from_betas(np.minimum(1.0 - ab[1:] / ab[:-1], max_beta))


#: The schedules a model may name (``DiffDef.schedule_kind``).
SCHEDULES = ("linear", "cosine")


def make_schedule(kind: str, num_steps: int, beta_1: float, beta_T: float) -> Schedule:
    """``kind`` 'linear' (β from ``beta_1`` to ``beta_T``) or 'cosine' (``cosine_schedule``,
    which ignores ``beta_1`` and ``beta_T``) over ``num_steps`` steps."""
    if kind == "linear":
        return linear_schedule(num_steps, beta_1, beta_T)
    if kind == "cosine":
        return cosine_schedule(num_steps)
    raise ValueError(f"unknown schedule {kind!r}; expected one of {SCHEDULES}")


def _from_betas(betas: np.ndarray) -> Schedule:
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)
    prev = np.concatenate([[1.0], alpha_bars[:-1]])
    beta_tilde = (1.0 - prev) / (1.0 - alpha_bars) * betas
    f = lambda a: jnp.asarray(a, jnp.float32)
    return Schedule(f(betas), f(alphas), f(alpha_bars), f(beta_tilde))


def q_sample(sched: Schedule, x0: jnp.ndarray, t: jnp.ndarray, noise: jnp.ndarray) -> jnp.ndarray:
    """x_t = sqrt(ᾱ_t) x0 + sqrt(1 - ᾱ_t) ε, with ``t`` of shape ``x0.shape[:1]`` (per example)."""
    ab = sched.alpha_bars[t].reshape(t.shape + (1,) * (x0.ndim - t.ndim))
    return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * noise


def sample_timesteps(key: jax.Array, sched: Schedule, shape) -> jnp.ndarray:
    """Uniform time indices in ``[0, T)``."""
    return jax.random.randint(key, shape, 0, sched.num_steps)


def terminal_offset(sched: Schedule, x0) -> np.ndarray:
    """How far the forward process's last marginal is from the sampler's start ``N(0, I)``.

    ``q(x_T | x_0) = N(sqrt(ᾱ_T)·x_0, (1 - ᾱ_T)·I)``: the points keep ``sqrt(ᾱ_T)`` of their
    position. Returns, per cloud ``x0`` ``(..., N, 3)`` (normalised, as the model sees it), the
    distance of that marginal's centroid from 0 in units of its std:
    ``sqrt(ᾱ_T)·|mean(x0)| / sqrt(1 - ᾱ_T)``. Values well above 1 mean reverse sampling starts
    where training never put x_T, and samples fall short of goals that far from the current
    cloud (the original's T = 100, β 1e-4 → 0.02 keeps ᾱ_T = 0.36: fine for goals near the
    current cloud, not for packaging's, about 9 current-cloud stds away).
    """
    ab = float(np.asarray(sched.alpha_bars)[-1])
    c = np.linalg.norm(np.asarray(x0, np.float64).mean(-2), axis=-1)
    return np.sqrt(ab) * c / np.sqrt(max(1.0 - ab, 1e-12))
