"""PointNet building blocks in Flax NNX: per-point MLPs (≡ Conv1d, kernel 1) and max-pooling.

A per-point layer is an ``nnx.Linear`` applied to the last axis of ``(..., N, C)``, which is what
a kernel-1 Conv1d over the point axis computes. Normalisation is selectable: ``"layer"``
(LayerNorm over channels, per point: the default, independent of the batch, so sampling with
one context or a small batch behaves exactly like training), ``"batch"`` (``nnx.BatchNorm``
over batch and points, as the PyTorch original; needs ``model.eval()`` before sampling and
enough training steps for its running statistics) or ``"none"``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

NORMS = ("layer", "batch", "none")


def linear_2d(layer: nnx.Linear, x: jnp.ndarray) -> jnp.ndarray:
    """``layer(x)`` for ``x (..., C)``, computed on ``x`` flattened to ``(prod(...), C)``.

    The same numbers as ``layer(x)``; the 2-D form makes the backward's weight gradient one
    plain ``(C, M) @ (M, F)`` matmul. Applied to ``(B, N, C)`` directly, the weight gradient is a
    dot contracting two axes (B and N), for which XLA:CPU physically transposes the
    ``(B, N, F)`` output gradient to ``(F, B, N)`` first: one full memory pass per layer
    (``bench/train_step_profile.py``).
    """
    if x.ndim <= 2:
        return layer(x)
    lead = x.shape[:-1]
    return layer(x.reshape(-1, x.shape[-1])).reshape(*lead, -1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _layer_norm(x, scale, bias, epsilon):
    return _layer_norm_fwd(x, scale, bias, epsilon)[0]


def _stats(x, epsilon):
    mean = jnp.mean(x, -1, keepdims=True)
    var = jnp.maximum(0.0, jnp.mean(x * x, -1, keepdims=True) - mean * mean)  # flax's fast var
    return mean, jax.lax.rsqrt(var + epsilon)


def _layer_norm_fwd(x, scale, bias, epsilon):
    mean, rstd = _stats(x, epsilon)
    return (x - mean) * (rstd * scale) + bias, (x, mean, rstd, scale)


def _layer_norm_bwd(epsilon, res, dy):
    x, mean, rstd, scale = res
    xhat = (x - mean) * rstd
    lead = tuple(range(x.ndim - 1))
    g = dy * scale
    dx = rstd * (g - jnp.mean(g, -1, keepdims=True)
                 - xhat * jnp.mean(g * xhat, -1, keepdims=True))
    return dx, jnp.sum(dy * xhat, lead), jnp.sum(dy, lead)


_layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


def layer_norm(ln: nnx.LayerNorm, x: jnp.ndarray) -> jnp.ndarray:
    """``ln(x)`` for a float32 ``nnx.LayerNorm`` over the last axis with scale and bias (its
    defaults), with a hand-written backward: the same values as flax's (fast variance,
    ``E[x²] - E[x]²`` clipped at 0) and the exact gradient ``rstd·(g - mean(g) - x̂·mean(g·x̂))``
    with ``g = dy·scale``, but fewer memory passes than XLA's autodiff of flax's form
    (bench/train_step_profile.py). Other LayerNorm settings fall back to ``ln(x)``. Reverse
    mode only (``jax.custom_vjp``): no ``jax.jvp`` through it."""
    if (ln.scale is None or ln.bias is None or ln.reduction_axes not in (-1, (-1,))
            or ln.feature_axes not in (-1, (-1,)) or ln.dtype not in (None, jnp.float32)
            or x.dtype != jnp.float32 or not ln.use_fast_variance or ln.axis_name is not None):
        return ln(x)
    return _layer_norm(x, ln.scale[...], ln.bias[...], float(ln.epsilon))


class Norm(nnx.Module):
    """LayerNorm / BatchNorm (statistics over every axis but the last) / identity."""

    def __init__(self, features: int, kind: str, *, rngs: nnx.Rngs):
        if kind not in NORMS:
            raise ValueError(f"unknown norm {kind!r}; choose one of {NORMS}")
        self.kind = kind
        if kind == "layer":
            self.norm = nnx.LayerNorm(features, rngs=rngs)
        elif kind == "batch":
            self.norm = nnx.BatchNorm(features, momentum=0.9, rngs=rngs)
        else:
            self.norm = None

    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        if self.norm is None:
            return x
        if self.kind == "layer":
            return layer_norm(self.norm, x)
        if self.kind == "batch" and x.ndim > 2:  # BatchNorm1d over (B, N) as the original
            shape = x.shape
            return self.norm(x.reshape(-1, shape[-1])).reshape(shape)
        return self.norm(x)


class MLP(nnx.Module):
    """Linear → norm → ReLU per layer; the last layer gets ``final_norm`` and no ReLU unless
    ``final_act``. Works on any leading axes (per point when applied to ``(..., N, C)``)."""

    def __init__(self, in_features: int, widths: Sequence[int], *, norm: str = "layer",
                 final_norm: bool = True, final_act: bool = False, rngs: nnx.Rngs):
        if not widths:
            raise ValueError("MLP needs at least one layer width")
        dims = [in_features, *widths]
        self.linears = nnx.List([nnx.Linear(a, b, rngs=rngs)
                                 for a, b in zip(dims[:-1], dims[1:], strict=True)])
        n = len(widths)
        self.norms = nnx.List([
            Norm(b, norm if (i < n - 1 or final_norm) else "none", rngs=rngs)
            for i, b in enumerate(widths)
        ])
        self.final_act = final_act

    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        n = len(self.linears)
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])  # per point: (B, N, C) as (B*N, C), see linear_2d
        for i, (lin, nrm) in enumerate(zip(self.linears, self.norms, strict=True)):
            x = nrm(lin(x))
            if i < n - 1 or self.final_act:
                x = jax.nn.relu(x)
        return x.reshape(*lead, x.shape[-1])


class PointNetEncoder(nnx.Module):
    """Per-point MLP ``3 → widths`` (norm on every layer, ReLU on all but the last, as the
    original's Conv1d/BN stack), then max-pool over points: ``(..., N, 3) → (..., widths[-1])``."""

    def __init__(self, in_features: int = 3, widths: Sequence[int] = (128, 128, 256), *,
                 norm: str = "layer", rngs: nnx.Rngs):
        self.mlp = MLP(in_features, widths, norm=norm, final_norm=True, rngs=rngs)
        self.out_features = int(widths[-1])

    def __call__(self, points: jnp.ndarray) -> jnp.ndarray:
        return jnp.max(self.mlp(points), axis=-2)
