"""DefGoalNet (deterministic goal-shape baseline): PointConv encoders on the object (current)
and context clouds, concatenated → FC 256 → 256 (GroupNorm) → ``num_out_points`` × 3.

Trained with the symmetric Chamfer loss of ``diffdef_jax.eval.metrics.chamfer`` on clouds that
are already normalised by ``diffdef_jax.normalize`` (shifted by the current cloud's mean, scaled
by its scalar std; the same shift/scale applied to goal and context). ``predict_goal`` takes raw
clouds and does the normalisation itself.

Batch format for ``defgoalnet_loss``: ``{"current": (B, N, 3), "context": (B, Nc, 3),
"goal": (B, M, 3)}``, all normalised.
"""

from __future__ import annotations

from collections.abc import Sequence

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from diffdef_jax import normalize as nz
from diffdef_jax.clouds import check_cloud
from diffdef_jax.geometry import chamfer
from diffdef_jax.models.pointconv import FCHead, PointConvEncoder

ENCODER_KEYS = ("num_points", "num_neighbors", "mlps", "global_mlp", "weight_hidden",
                "weight_channels", "norm")


def encoder_kwargs(config: dict) -> dict:
    """The ``PointConvEncoder`` keyword arguments held in a model ``config`` (as tuples)."""
    out = {}
    for k in ENCODER_KEYS:
        v = config[k]
        if k == "mlps":
            v = tuple(tuple(int(c) for c in m) for m in v)
        elif k not in ("weight_channels", "norm"):
            v = tuple(int(c) for c in v)
        out[k] = v
    return out


@gin.configurable(module="diffdef_jax.models")
class DefGoalNet(nnx.Module):
    """(current (B, N, 3), context (B, Nc, 3)) -> predicted goal (B, num_out_points, 3).

    Defaults are the original's sizes (``docs/design.md``). ``config`` holds the constructor
    arguments (saved with checkpoints; ``DefGoalNet(**config)`` rebuilds the same architecture
    and initial weights).
    """

    def __init__(
        self,
        num_out_points: int = 512,
        hidden: Sequence[int] = (256, 256),
        num_points: Sequence[int] = (512, 128),
        num_neighbors: Sequence[int] = (32, 64),
        mlps: Sequence[Sequence[int]] = ((64,), (128,)),
        global_mlp: Sequence[int] = (256,),
        weight_hidden: Sequence[int] = (8, 8),
        weight_channels: int = 16,
        norm: str = "none",
        seed: int = 0,
    ):
        self.config = dict(
            num_out_points=int(num_out_points), hidden=[int(h) for h in hidden],
            num_points=[int(x) for x in num_points], num_neighbors=[int(x) for x in num_neighbors],
            mlps=[[int(c) for c in m] for m in mlps], global_mlp=[int(c) for c in global_mlp],
            weight_hidden=[int(c) for c in weight_hidden], weight_channels=int(weight_channels),
            norm=str(norm), seed=int(seed))
        rngs = nnx.Rngs(seed)
        enc = encoder_kwargs(self.config)
        self.object_encoder = PointConvEncoder(3, **enc, rngs=rngs)
        self.context_encoder = PointConvEncoder(3, **enc, rngs=rngs)
        feat = self.object_encoder.out_features + self.context_encoder.out_features
        self.head = FCHead(feat, self.config["hidden"], num_out_points * 3, rngs=rngs)
        self.num_out_points = int(num_out_points)

    def __call__(self, current, context):
        z = jnp.concatenate([self.object_encoder(current), self.context_encoder(context)], -1)
        return self.head(z).reshape((current.shape[0], self.num_out_points, 3))


def _check_batch(batch, keys):
    for k in keys:
        if k not in batch:
            raise ValueError(f"batch is missing {k!r} (has {sorted(batch)})")
        x = batch[k]
        if x.ndim != 3 or x.shape[-1] != 3:
            raise ValueError(f"batch[{k!r}]: expected (B, N, 3), got {tuple(x.shape)}")


def defgoalnet_loss(model: DefGoalNet, batch, key=None) -> tuple[jax.Array, dict]:
    """Mean symmetric Chamfer between the prediction and ``batch["goal"]`` (normalised frame).

    Returns ``(loss, {"chamfer": loss})``; the signature is the train loop's
    ``loss_fn(model, batch, key)`` (``key`` is unused: the model is deterministic).
    """
    _check_batch(batch, ("current", "context", "goal"))
    pred = model(batch["current"], batch["context"])
    loss = jnp.mean(chamfer(pred, batch["goal"]))
    return loss, {"chamfer": loss}


@nnx.jit
def _forward(model, current, context):
    return model(current, context)


def predict_goal(model: DefGoalNet, current, context):
    """Raw clouds in, raw goal out: current (N, 3) or (B, N, 3), context likewise.

    Normalises with ``diffdef_jax.normalize`` (shift by the current cloud's mean, divide by its
    scalar std), predicts, and maps the goal back to the input frame. Returns NumPy float32.
    """

    cur = check_cloud(current, "current")
    ctx = check_cloud(context, "context", batched=cur.ndim == 3)
    single = cur.ndim == 2
    if single:
        cur, ctx = cur[None], ctx[None]
    if cur.shape[0] != ctx.shape[0]:
        raise ValueError(
            f"current and context batch sizes differ: {cur.shape[0]} vs {ctx.shape[0]}")
    cur_n, ctx_n, frame = nz.normalize(cur, ctx)
    out = np.asarray(nz.denormalize(_forward(model, cur_n, ctx_n), frame), dtype=np.float32)
    return out[0] if single else out
