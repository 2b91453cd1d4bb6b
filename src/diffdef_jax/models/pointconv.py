"""PointConv-style set abstraction (Wu et al., CVPR 2019) in JAX / Flax NNX, batched.

One set-abstraction (SA) layer, for a batch of clouds ``xyz (B, N, 3)`` with features
``feats (B, N, D)``:

1. farthest-point sampling picks ``S`` centres (all points, unchanged order, when ``S >= N``);
2. kNN grouping takes the ``K`` nearest points of each centre;
3. per neighbour, ``f_k = MLP([xyz_k - centre, feats_k])`` (C channels) and
   ``W_k = WeightNet(xyz_k - centre)`` (``weight_channels`` channels);
4. PointConv: ``out = Linear(flatten_{c,w} Σ_k f_k[c] · W_k[w])`` → norm → ReLU, (B, S, C).

The global layer ("group_all") treats the whole cloud as one group with centre at the origin
(as the reference implementation does) and returns one vector per cloud.

Deviations from the reference PointConv/DeformerNet code, on purpose:
- no inverse-density scale (the ``PointConvDensity`` KDE re-weighting is skipped);
- no BatchNorm, so the model is a pure function of its parameters with no batch statistics:
  by default (``norm="none"``) the point MLPs have no normalisation; ``norm="layer"`` puts a
  LayerNorm on each point's channels. Not the default because at initialisation (zero biases)
  ``LayerNorm(W x)`` is blind to the scale of ``x``, e.g. to how far a point is from its centre;
  on a synthetic DeformerNet task it learned translations visibly worse;
- FPS starts from the point farthest from the cloud's centroid, not a random point, so the
  encoder is deterministic and invariant to the order of the input points (barring ties).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from diffdef_jax.geometry import squared_distances
from diffdef_jax.models.pointnet import linear_2d


def farthest_point_sample(xyz, num_samples: int):
    """Indices (..., S) of ``num_samples`` farthest points of ``xyz`` (..., N, 3); jittable.

    Starts at the point farthest from the centroid; each next point maximises the distance to
    the points already chosen. ``num_samples`` must be ≤ N.
    """
    xyz = jnp.asarray(xyz)
    if xyz.ndim < 2 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz: expected shape (..., N, 3), got {xyz.shape}")
    n = xyz.shape[-2]
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_samples must be in [1, {n}], got {num_samples}")
    if xyz.ndim > 2:
        lead = xyz.shape[:-2]
        flat = xyz.reshape((-1, n, 3))
        idx = jax.vmap(lambda c: _fps_single(c, num_samples))(flat)
        return idx.reshape(lead + (num_samples,))
    return _fps_single(xyz, num_samples)


def _fps_single(xyz, s: int):
    centroid = jnp.mean(xyz, axis=0)
    first = jnp.argmax(jnp.sum((xyz - centroid) ** 2, axis=-1))
    idx0 = jnp.zeros((s,), jnp.int32).at[0].set(first)
    mind0 = jnp.sum((xyz - xyz[first]) ** 2, axis=-1)

    def body(i, carry):
        idx, mind = carry
        nxt = jnp.argmax(mind).astype(jnp.int32)
        mind = jnp.minimum(mind, jnp.sum((xyz - xyz[nxt]) ** 2, axis=-1))
        return idx.at[i].set(nxt), mind

    idx, _ = jax.lax.fori_loop(1, s, body, (idx0, mind0))
    return idx


def knn_indices(query, points, k: int):
    """(B, S, 3) queries, (B, N, 3) points -> (B, S, k) indices of the k nearest points."""
    if k > points.shape[-2]:
        raise ValueError(f"k={k} exceeds the number of points {points.shape[-2]}")
    d = squared_distances(query, points)
    _, idx = jax.lax.top_k(-d, k)
    return idx


def _gather(x, idx):
    """x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)


class PointMLP(nnx.Module):
    """Shared per-point MLP: Linear → (LayerNorm) → ReLU for every layer."""

    def __init__(self, in_features: int, sizes: Sequence[int], *, norm: str, rngs: nnx.Rngs):
        if norm not in ("layer", "none"):
            raise ValueError(f"norm must be 'layer' or 'none', got {norm!r}")
        dims = [in_features, *sizes]
        self.linears = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.norms = nnx.List(
            [nnx.LayerNorm(b, rngs=rngs) for b in sizes] if norm == "layer" else []
        )

    def __call__(self, x):
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])  # (B, S, K, C) as (B*S*K, C): see pointnet.linear_2d
        for i, lin in enumerate(self.linears):
            x = lin(x)
            if len(self.norms):
                x = self.norms[i](x)
            x = jax.nn.relu(x)
        return x.reshape(*lead, x.shape[-1])


class PointConvSA(nnx.Module):
    """One PointConv set-abstraction layer (see the module docstring).

    ``num_points=None`` makes it the global ("group_all") layer. Input features have
    ``in_features`` channels (the relative xyz is added inside); output has ``mlp[-1]``.
    """

    def __init__(
        self,
        in_features: int,
        mlp: Sequence[int],
        *,
        num_points: int | None,
        num_neighbors: int | None,
        weight_hidden: Sequence[int] = (8, 8),
        weight_channels: int = 16,
        norm: str = "none",
        rngs: nnx.Rngs,
    ):
        if not mlp:
            raise ValueError("mlp must list at least one layer size")
        if num_points is not None and (num_neighbors is None or num_neighbors < 1):
            raise ValueError("a local SA layer needs num_neighbors >= 1")
        self.num_points = num_points
        self.num_neighbors = num_neighbors
        self.mlp = PointMLP(in_features + 3, mlp, norm=norm, rngs=rngs)
        self.weightnet = PointMLP(3, [*weight_hidden, weight_channels], norm=norm, rngs=rngs)
        c = mlp[-1]
        self.linear = nnx.Linear(c * weight_channels, c, rngs=rngs)
        self.out_norm = nnx.LayerNorm(c, rngs=rngs) if norm == "layer" else None

    def __call__(self, xyz, feats):
        """xyz (B, N, 3), feats (B, N, D) -> (new_xyz (B, S, 3), new_feats (B, S, C)).

        For the global layer S = 1 and new_xyz is the origin.
        """
        b, n, _ = xyz.shape
        if self.num_points is None:
            new_xyz = jnp.zeros((b, 1, 3), xyz.dtype)
            rel = xyz[:, None]  # (B, 1, N, 3): centre at the origin
            grouped = feats[:, None]
        else:
            if self.num_points >= n:
                new_xyz = xyz
            else:
                new_xyz = _gather(xyz, farthest_point_sample(xyz, self.num_points))
            k = min(self.num_neighbors, n)
            idx = knn_indices(new_xyz, xyz, k)  # (B, S, K)
            rel = _gather(xyz, idx) - new_xyz[:, :, None, :]
            grouped = _gather(feats, idx)
        f = self.mlp(jnp.concatenate([rel, grouped], axis=-1))  # (B, S, K, C)
        w = self.weightnet(rel)  # (B, S, K, W)
        out = jnp.einsum("bskc,bskw->bscw", f, w).reshape(f.shape[:2] + (-1,))
        out = linear_2d(self.linear, out)
        if self.out_norm is not None:
            out = self.out_norm(out)
        return new_xyz, jax.nn.relu(out)


class PointConvEncoder(nnx.Module):
    """Stack of local SA layers + one global SA layer: (B, N, in_channels) -> (B, global_mlp[-1]).

    ``in_channels`` counts xyz: 3 for plain clouds, 4 for DeformerNet's current cloud (xyz +
    mask). The first three input channels are the coordinates; all input channels (xyz
    included, as in the reference code) are the first layer's point features.
    Defaults are the original's (``docs/design.md``): 512 pts / k=32 / [64] → 128 / k=64 /
    [128] → global [256].
    """

    def __init__(
        self,
        in_channels: int = 3,
        *,
        num_points: Sequence[int] = (512, 128),
        num_neighbors: Sequence[int] = (32, 64),
        mlps: Sequence[Sequence[int]] = ((64,), (128,)),
        global_mlp: Sequence[int] = (256,),
        weight_hidden: Sequence[int] = (8, 8),
        weight_channels: int = 16,
        norm: str = "none",
        rngs: nnx.Rngs,
    ):
        if in_channels < 3:
            raise ValueError(f"in_channels must be >= 3 (xyz first), got {in_channels}")
        if not (len(num_points) == len(num_neighbors) == len(mlps)):
            raise ValueError(
                "num_points, num_neighbors and mlps need one entry per local layer, got "
                f"{len(num_points)}, {len(num_neighbors)}, {len(mlps)}"
            )
        self.in_channels = in_channels
        layers = []
        d = in_channels
        for s, k, m in zip(num_points, num_neighbors, mlps, strict=True):
            layers.append(PointConvSA(d, m, num_points=s, num_neighbors=k,
                                      weight_hidden=weight_hidden,
                                      weight_channels=weight_channels, norm=norm, rngs=rngs))
            d = m[-1]
        layers.append(PointConvSA(d, global_mlp, num_points=None, num_neighbors=None,
                                  weight_hidden=weight_hidden, weight_channels=weight_channels,
                                  norm=norm, rngs=rngs))
        self.layers = nnx.List(layers)
        self.out_features = global_mlp[-1]

    def __call__(self, x):
        """x (B, N, in_channels) -> (B, out_features)."""
        if x.ndim != 3 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"expected input (B, N, {self.in_channels}), got shape {tuple(x.shape)}"
            )
        xyz, feats = x[..., :3], x
        for layer in self.layers:
            xyz, feats = layer(xyz, feats)
        return feats[:, 0]


class FCHead(nnx.Module):
    """Fully connected head shared by DefGoalNet and DeformerNet: for each hidden size
    Linear → GroupNorm → ReLU, then a final Linear to ``out_features``.

    ``num_groups=1`` (the reference code's ``nn.GroupNorm(1, C)``) normalises each sample's
    feature vector on its own; it never mixes samples of a batch.
    """

    def __init__(self, in_features: int, hidden: Sequence[int], out_features: int, *,
                 num_groups: int = 1, rngs: nnx.Rngs):
        dims = [in_features, *hidden]
        self.linears = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.norms = nnx.List([nnx.GroupNorm(b, num_groups=num_groups, rngs=rngs) for b in hidden])
        self.out = nnx.Linear(dims[-1], out_features, rngs=rngs)

    def __call__(self, x):
        for lin, norm in zip(self.linears, self.norms, strict=True):
            x = jax.nn.relu(norm(lin(x)))
        return self.out(x)
