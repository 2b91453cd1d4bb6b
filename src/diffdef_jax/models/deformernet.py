"""DeformerNet: goal-conditioned SE(3) controller.

Two PointConv stacks — current cloud with ``3 + mask_channels`` channels (xyz + 0/1 mask of the
points nearest each manipulation point) and goal cloud with xyz — concatenated (512) →
FC 256 → 128 → 64 (GroupNorm) → 9 outputs per gripper: translation (3, in loss units:
millimetres by default) + 6-D rotation (Gram–Schmidt to a matrix). ``num_grippers=2`` is the
bimanual variant (18 outputs).

The clouds and translations it is trained on and servoed with are in the controller frame
(``data.controller.controller_frame``): the fixed frame (centred on the current cloud, 1 unit
= 2 cm) or, with ``frame_size`` > 0, the size frame (every current cloud scaled to RMS radius
``frame_size`` and its translations with it; ``data.controller.frame_scale``).

Batch format for ``deformernet_loss``::

    {"current": (B, N, 3) or (B, N, 3 + mask_channels),   # with the mask already appended
     "mask": (B, N) or (B, N, mask_channels),             # only when "current" has 3 channels
     "goal": (B, M, 3),
     "translation": (B, G, 3) metres,
     "rotation": (B, G, 3, 3)  or  "rotvec": (B, G, 3) radians}

Actions (``predict_action``) are ``(B, G, 6)``: translation (m) + rotation vector (rad), the
simulator env's action format.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gin
import jax
import jax.numpy as jnp
from flax import nnx

from diffdef_jax.geometry import (
    clip_rotvec,
    geodesic_angle,
    matrix_to_rotvec,
    rotation_6d_to_matrix,
    rotvec_to_matrix,
)
from diffdef_jax.models.defgoalnet import encoder_kwargs
from diffdef_jax.models.pointconv import FCHead, PointConvEncoder

ROT_WEIGHT = 54.65  # the original's weight of the geodesic term (translation in mm)
MM_PER_M = 1000.0


@gin.configurable(module="diffdef_jax.models")
class DeformerNet(nnx.Module):
    """(current (B, N, 3 + mask_channels), goal (B, M, 3)) -> raw outputs (B, G, 9).

    Defaults are the original's sizes (``docs/design.md``). ``translation_gain`` multiplies the
    head's three translation outputs (a fixed scale, not learned): the original (gain 1) must
    grow its last layer to reach millimetre-sized outputs; the default gain of 10 lets a short
    run do so (on a synthetic task, 300 steps: held-out error 5.5 mm with gain 10 vs 17.8 mm
    with gain 1; predict-the-mean 19.8).
    ``frame_size`` (0: the fixed frame) selects the size frame for training and servoing; it is
    stored in ``config`` so a loaded controller is servoed in the frame it was trained in.
    ``config`` holds the constructor arguments (saved with checkpoints; ``DeformerNet(**config)``
    rebuilds the same architecture and initial weights).
    """

    def __init__(
        self,
        num_grippers: int = 1,
        mask_channels: int = 1,
        hidden: Sequence[int] = (256, 128, 64),
        num_points: Sequence[int] = (512, 128),
        num_neighbors: Sequence[int] = (32, 64),
        mlps: Sequence[Sequence[int]] = ((64,), (128,)),
        global_mlp: Sequence[int] = (256,),
        weight_hidden: Sequence[int] = (8, 8),
        weight_channels: int = 16,
        norm: str = "none",
        translation_gain: float = 10.0,
        frame_size: float = 0.0,
        seed: int = 0,
    ):
        if num_grippers not in (1, 2):
            raise ValueError(f"num_grippers must be 1 or 2, got {num_grippers}")
        if mask_channels < 1:
            raise ValueError(f"mask_channels must be >= 1, got {mask_channels}")
        if not (math.isfinite(frame_size) and frame_size >= 0):
            raise ValueError(f"frame_size must be finite and >= 0, got {frame_size}")
        self.config = dict(
            num_grippers=int(num_grippers), mask_channels=int(mask_channels),
            hidden=[int(h) for h in hidden],
            num_points=[int(x) for x in num_points], num_neighbors=[int(x) for x in num_neighbors],
            mlps=[[int(c) for c in m] for m in mlps], global_mlp=[int(c) for c in global_mlp],
            weight_hidden=[int(c) for c in weight_hidden], weight_channels=int(weight_channels),
            norm=str(norm), translation_gain=float(translation_gain),
            frame_size=float(frame_size), seed=int(seed))
        rngs = nnx.Rngs(seed)
        enc = encoder_kwargs(self.config)
        self.current_encoder = PointConvEncoder(3 + mask_channels, **enc, rngs=rngs)
        self.goal_encoder = PointConvEncoder(3, **enc, rngs=rngs)
        feat = self.current_encoder.out_features + self.goal_encoder.out_features
        self.head = FCHead(feat, self.config["hidden"], 9 * num_grippers, rngs=rngs)
        self.num_grippers = int(num_grippers)
        self.mask_channels = int(mask_channels)

    def __call__(self, current, goal):
        z = jnp.concatenate([self.current_encoder(current), self.goal_encoder(goal)], -1)
        raw = self.head(z).reshape((current.shape[0], self.num_grippers, 9))
        gain = self.config["translation_gain"]
        return raw if gain == 1.0 else raw.at[..., :3].multiply(gain)


def decode(raw):
    """Raw outputs (..., 9) -> (translation (..., 3) in loss units, rotation (..., 3, 3))."""
    return raw[..., :3], rotation_6d_to_matrix(raw[..., 3:])


def _current_input(batch, mask_channels: int):
    cur = batch["current"]
    if cur.ndim != 3:
        raise ValueError(f"batch['current']: expected (B, N, C), got {tuple(cur.shape)}")
    if cur.shape[-1] == 3 + mask_channels:
        return cur
    if cur.shape[-1] != 3:
        raise ValueError(
            f"batch['current']: expected 3 or {3 + mask_channels} channels, got {cur.shape[-1]}"
        )
    if "mask" not in batch:
        raise ValueError("batch has a 3-channel 'current' but no 'mask'")
    m = batch["mask"]
    if m.ndim == 2:
        m = m[..., None]
    if m.shape != cur.shape[:2] + (mask_channels,):
        want = cur.shape[:2] + (mask_channels,)
        raise ValueError(f"batch['mask']: expected {want}, got {m.shape}")
    return jnp.concatenate([cur, m.astype(cur.dtype)], axis=-1)


def _target_rotation(batch):
    if "rotation" in batch:
        return batch["rotation"]
    if "rotvec" in batch:
        return rotvec_to_matrix(batch["rotvec"])
    raise ValueError("batch needs 'rotation' (B, G, 3, 3) or 'rotvec' (B, G, 3)")


@gin.configurable(module="diffdef_jax.models", denylist=["model", "batch", "key"])
def deformernet_loss(model: DeformerNet, batch, key=None, rot_weight: float = ROT_WEIGHT,
                     translation_scale: float = MM_PER_M) -> tuple[jax.Array, dict]:
    """MSE(translation × translation_scale) + rot_weight × mean geodesic angle (rad).

    The network's translation output is in loss units (mm by default). Returns
    ``(loss, {"trans_mse", "rot_geodesic", "trans_err_mm"})``; ``trans_err_mm`` is the mean
    Euclidean translation error per gripper, in millimetres. ``key`` is unused (the
    train loop's ``loss_fn(model, batch, key)`` signature).
    """
    for k in ("current", "goal", "translation"):
        if k not in batch:
            raise ValueError(f"batch is missing {k!r} (has {sorted(batch)})")
    raw = model(_current_input(batch, model.mask_channels), batch["goal"])
    t_pred, r_pred = decode(raw)
    t_true = batch["translation"] * translation_scale
    if t_true.shape != t_pred.shape:
        raise ValueError(f"batch['translation']: expected (B, G, 3) = {t_pred.shape[:2] + (3,)}, "
                         f"got {batch['translation'].shape}")
    r_true = _target_rotation(batch)
    trans_mse = jnp.mean((t_pred - t_true) ** 2)
    rot = jnp.mean(geodesic_angle(r_pred, r_true))
    err_mm = jnp.mean(jnp.linalg.norm(t_pred - t_true, axis=-1)) * (MM_PER_M / translation_scale)
    loss = trans_mse + rot_weight * rot
    return loss, {"trans_mse": trans_mse, "rot_geodesic": rot, "trans_err_mm": err_mm}


def predict_action(model: DeformerNet, current, goal, *, mask=None,
                   translation_scale: float = MM_PER_M, max_angle: float | None = None):
    """Actions (B, G, 6) = translation (m) + rotation vector (rad), jittable.

    ``current`` is (B, N, 3) with ``mask`` (B, N)/(B, N, mask_channels), or already
    (B, N, 3 + mask_channels). ``max_angle`` (rad), when given, clips each rotation (the
    servo uses 30° = pi/6).
    """
    batch = {"current": current} if mask is None else {"current": current, "mask": mask}
    raw = model(_current_input(batch, model.mask_channels), goal)
    t, R = decode(raw)
    rv = matrix_to_rotvec(R)
    if max_angle is not None:
        rv = clip_rotvec(rv, max_angle)
    return jnp.concatenate([t / translation_scale, rv], axis=-1)
