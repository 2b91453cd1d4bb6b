"""Cloud normalisation as in the original DiffDef: centre on the current cloud, unit scalar std.

The shift is the mean of the *current* cloud and the scale is the scalar standard deviation of
its points about that mean (one number over all coordinates); the same shift and scale are
applied to the context and the goal so the three stay in one frame. Works on a single cloud
``(N, 3)`` or a batch ``(B, N, 3)``; every returned array keeps its input's leading axes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

EPS = 1e-8


class Frame(NamedTuple):
    """shift ``(..., 1, 3)`` and scale ``(..., 1, 1)``: ``x_normed = (x - shift) / scale``."""

    shift: jnp.ndarray
    scale: jnp.ndarray


def frame_of(current: jnp.ndarray) -> Frame:
    """The normalisation frame of ``current`` (``(N, 3)`` or ``(B, N, 3)``)."""
    current = jnp.asarray(current)
    if current.ndim not in (2, 3) or current.shape[-1] != 3:
        raise ValueError(f"current: expected shape (N, 3) or (B, N, 3), got {current.shape}")
    shift = jnp.mean(current, axis=-2, keepdims=True)
    scale = jnp.std(current - shift, axis=(-2, -1), keepdims=True)
    return Frame(shift, jnp.maximum(scale, EPS))


def apply(x: jnp.ndarray, frame: Frame) -> jnp.ndarray:
    """Map ``x`` into ``frame`` (leading axes of ``x`` must match the frame's)."""
    return (jnp.asarray(x) - frame.shift) / frame.scale


def denormalize(x: jnp.ndarray, frame: Frame) -> jnp.ndarray:
    """Undo :func:`normalize` on ``x``: ``x * scale + shift``."""
    return jnp.asarray(x) * frame.scale + frame.shift


def normalize(current, context, goal=None):
    """Return ``(current_n, context_n, frame)`` or ``(current_n, context_n, goal_n, frame)``.

    All clouds share the frame of ``current``; ``context`` and ``goal`` may have different
    point counts than ``current`` but the same leading (batch) axes.
    """
    frame = frame_of(current)
    out = [apply(current, frame), apply(context, frame)]
    if goal is not None:
        out.append(apply(goal, frame))
    return (*out, frame)
