"""Public sampling API: ``sample_goals`` (goal clouds from a trained DiffDef) and ``load_model``.

``sample_goals`` normalises the inputs in the current cloud's frame, draws ``z ~ z_scale·N(0, I)``
per sample, runs the reverse diffusion (one ``lax.scan``) for ``num_samples`` clouds at once,
and maps the result back to the input frame. A batch of contexts ``(B, N, 3)`` is handled with
``vmap``. The jitted function is keyed on shapes and static options only (model weights and
``z_scale``/``eta`` are traced), so it compiles once per shape; :func:`trace_count` exposes
how often it was traced.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from flax import nnx

from diffdef_jax.clouds import load_cloud
from diffdef_jax.diffusion.samplers import SAMPLERS, run_sampler
from diffdef_jax.normalize import denormalize, normalize
from diffdef_jax.train.checkpoint import load_model as _load_model

_TRACES = [0]


def trace_count() -> int:
    """Number of times the jitted sampler has been traced in this process."""
    return _TRACES[0]


@functools.partial(
    jax.jit, static_argnames=("graphdef", "num_samples", "num_points", "sampler", "steps"))
def _sample(graphdef, state, key, current, context, z_scale, eta, *, num_samples, num_points,
            sampler, steps):
    _TRACES[0] += 1
    model = nnx.merge(graphdef, state)
    model.eval()  # BatchNorm (if any) uses its running statistics
    sched = model.schedule

    def one(key, cur, ctx):
        cur_n, ctx_n, frame = normalize(cur, ctx)
        cond = model.condition(cur_n[None], ctx_n[None])
        cond = jnp.broadcast_to(cond, (num_samples, cond.shape[-1]))
        kz, ks = jax.random.split(key)
        z = z_scale * jax.random.normal(kz, (num_samples, model.zdim))
        eps_fn = lambda x, t: model.eps(x, t, z, cond)
        x = run_sampler(sampler, eps_fn, sched, ks, (num_samples, num_points, 3), steps, eta)
        return denormalize(x, frame)

    return jax.vmap(one)(jax.random.split(key, current.shape[0]), current, context)


def sample_goals(
    model,
    key: jax.Array,
    current,
    context,
    num_samples: int = 16,
    sampler: str = "ddpm",
    steps: int | None = None,
    z_scale: float = 1.0,
    *,
    eta: float = 0.0,
    num_points: int | None = None,
) -> jax.Array:
    """Sample goal clouds from a DiffDef ``model``.

    ``current`` / ``context``: arrays or ``.npy`` / ``.ply`` paths, ``(N, 3)`` and ``(M, 3)``
    (→ result ``(num_samples, num_points, 3)``) or ``(B, N, 3)`` and ``(B, M, 3)`` (→
    ``(B, num_samples, num_points, 3)``), in any frame; the result is in the same frame.
    ``sampler``: "ddpm" (all T steps, variance β̃_t) or "ddim" (``steps`` strided steps, default
    T, noise ``eta``). ``num_points`` defaults to the current cloud's N. ``z_scale`` scales the
    latent prior (DiffDef used 1.0 for retraction, 0.1 for packaging).
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {SAMPLERS}")
    if isinstance(num_samples, bool) or int(num_samples) < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    T = model.schedule.num_steps
    if sampler == "ddpm" and steps not in (None, T):
        raise ValueError(f"ddpm runs all {T} steps; got steps={steps} (use sampler='ddim')")
    if sampler == "ddim" and steps is not None and not 1 <= int(steps) <= T:
        raise ValueError(f"ddim steps must be in [1, {T}], got {steps}")
    cur = load_cloud(current, "current")
    ctx = load_cloud(context, "context")
    if cur.ndim != ctx.ndim or (cur.ndim == 3 and cur.shape[0] != ctx.shape[0]):
        raise ValueError(f"current {cur.shape} and context {ctx.shape} must both be single "
                         "clouds or batches of the same size")
    batched = cur.ndim == 3
    if not batched:
        cur, ctx = cur[None], ctx[None]
    npts = int(num_points or cur.shape[1])
    if npts < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    graphdef, state = nnx.split(model)
    out = _sample(graphdef, state, key, jnp.asarray(cur), jnp.asarray(ctx),
                  jnp.float32(z_scale), jnp.float32(eta), num_samples=int(num_samples),
                  num_points=npts, sampler=sampler,
                  steps=None if sampler == "ddpm" else int(steps or T))
    return out if batched else out[0]


def load_model(checkpoint_dir: str | os.PathLike, step: int | None = None):
    """Rebuild the model from ``<checkpoint_dir>/model_config.json`` and restore the latest
    checkpoint (or ``step``). ValueError if the directory, config or checkpoint is missing or
    unreadable."""
    return _load_model(checkpoint_dir, step)
