"""DiffDef: a conditional point-cloud diffusion model for goal shapes (Flax NNX).

Goal encoder (PointNet → μ, log σ²) gives the latent ``z``; current and context encoders give
the condition; a ConcatSquash point-wise network predicts ε(x_t, β_t, z, condition). Default
sizes follow those of the PyTorch original (``docs/design.md``); every size is a constructor
argument so gin configs and tests can shrink them. All clouds are normalised in the current
cloud's frame (:mod:`diffdef_jax.normalize`) inside :func:`diffdef_loss` and
:func:`diffdef_jax.sampling.sample_goals`.

The diffusion frame. The diffused variable is the goal in the current cloud's frame, mapped by
one dataset-wide affine ``x = (goal_n - goal_shift) / goal_scale`` (:meth:`DiffDef.goal_to_x`).
``goal_shift`` (3,) and ``goal_scale`` are the mean and scalar std of the *training* goals'
points in their current clouds' frames (:func:`fit_goal_frame`, done by
:func:`build_for_data` before training when ``fit_frame`` is on); they are constructor
arguments, so ``model_config.json`` keeps them and a loaded model samples in the same frame. In
that frame the goals' points have mean 0 and scalar std 1 over the training set, so the goal
centroids' RMS distance from 0 is at most sqrt(3) and their median at most sqrt(6) (Markov);
a schedule with ᾱ_T ≤ 1e-2 then puts the median x_T within 0.1·sqrt(6)/sqrt(1 - ᾱ_T) < 0.25
std of the sampler's N(0, I) start whatever the task (0.11 with the default ᾱ_T = 0.0019). The
original frame (the current cloud's only: packaging goals 8-11 of its stds away) is
``fit_frame=False`` (identity shift and scale); ``configs/models/diffdef_original.gin``.
``fit_frame`` only tells :func:`build_for_data` to fit; ``DiffDef(...)`` itself uses the
``goal_shift`` / ``goal_scale`` it is given (identity by default). ``goal_origin = "context"``
subtracts each example's normalised context centroid first, ``x = (goal_n - mean(context_n) -
goal_shift) / goal_scale`` (shift and scale fitted after it): a goal that sits at a place fixed
to its context (packaging: inside the box) is then at one place in the diffusion frame whatever
the context's pose, instead of a place the condition must learn from the demonstrations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from diffdef_jax.diffusion.schedule import Schedule, make_schedule, q_sample, sample_timesteps
from diffdef_jax.models.pointnet import MLP, PointNetEncoder, linear_2d
from diffdef_jax.normalize import normalize


class ConcatSquashLinear(nnx.Module):
    """CSL(x, c) = Linear(x) ⊙ sigmoid(Linear(c)) + Linear_nobias(c)."""

    def __init__(self, in_features: int, out_features: int, ctx_features: int, *, rngs: nnx.Rngs):
        self.layer = nnx.Linear(in_features, out_features, rngs=rngs)
        self.hyper_gate = nnx.Linear(ctx_features, out_features, rngs=rngs)
        self.hyper_bias = nnx.Linear(ctx_features, out_features, use_bias=False, rngs=rngs)

    def __call__(self, x: jnp.ndarray, ctx: jnp.ndarray) -> jnp.ndarray:
        # every Linear on flattened leading axes (linear_2d): same values, no transposes in
        # the backward; ``ctx`` broadcasts against ``x`` as before (``(B, 1, C)`` per example)
        return (linear_2d(self.layer, x) * jax.nn.sigmoid(linear_2d(self.hyper_gate, ctx))
                + linear_2d(self.hyper_bias, ctx))


class PointwiseNet(nnx.Module):
    """ε-predictor: CSL stack 3 → widths → 3, LeakyReLU between layers, residual ``x + out``."""

    def __init__(self, ctx_features: int, widths: Sequence[int] = (128, 256, 512, 256, 128), *,
                 rngs: nnx.Rngs):
        dims = [3, *widths, 3]
        self.layers = nnx.List([ConcatSquashLinear(a, b, ctx_features, rngs=rngs)
                                for a, b in zip(dims[:-1], dims[1:], strict=True)])

    def __call__(self, x: jnp.ndarray, ctx: jnp.ndarray) -> jnp.ndarray:
        """``x (B, N, 3)``, ``ctx (B, C)`` → ε̂ ``(B, N, 3)``."""
        c = ctx[..., None, :]
        out = x
        for i, layer in enumerate(self.layers):
            out = layer(out, c)
            if i < len(self.layers) - 1:
                out = jax.nn.leaky_relu(out)  # negative slope 0.01, as torch's default
        return x + out


TIME_FEATURES = ("beta", "index")
#: Where the diffusion frame's origin sits per example (``DiffDef.goal_origin``).
GOAL_ORIGINS = ("current", "context")


def goal_origin(origin: str, context_n: jnp.ndarray) -> jnp.ndarray | float:
    """The per-example origin subtracted from a normalised goal before the dataset-wide shift:
    0 (``"current"``: the current cloud's centroid, the normalisation's own origin) or the
    normalised context cloud's centroid (``"context"``), ``(..., 1, 3)``."""
    if origin == "current":
        return 0.0
    return jnp.mean(jnp.asarray(context_n, jnp.float32), axis=-2, keepdims=True)


@gin.configurable(module="diffdef_jax.models")
class DiffDef(nnx.Module):
    """The DiffDef model. ``config`` holds the constructor arguments (saved with checkpoints)."""

    def __init__(
        self,
        *,
        zdim: int = 256,
        goal_widths: Sequence[int] = (128, 128, 256, 512),
        head_widths: Sequence[int] = (256, 128),
        enc_widths: Sequence[int] = (128, 128, 256),
        cond_dim: int = 256,
        net_widths: Sequence[int] = (128, 256, 512, 256, 128),
        norm: str = "layer",
        num_steps: int = 100,
        beta_1: float = 1e-4,
        beta_T: float = 0.12,
        schedule_kind: str = "linear",
        kl_weight: float = 1e-3,
        time_features: str = "beta",
        fit_frame: bool = True,
        goal_origin: str = "current",
        goal_shift: Sequence[float] = (0.0, 0.0, 0.0),
        goal_scale: float = 1.0,
        prior_components: int = 4,
        seed: int = 0,
    ):
        if time_features not in TIME_FEATURES:
            raise ValueError(f"unknown time_features {time_features!r}; expected one of "
                             f"{TIME_FEATURES}")
        goal_shift = tuple(float(v) for v in goal_shift)
        if len(goal_shift) != 3 or not all(map(math.isfinite, goal_shift)):
            raise ValueError(f"goal_shift must be 3 finite numbers, got {goal_shift}")
        if not (math.isfinite(goal_scale) and goal_scale > 0):
            raise ValueError(f"goal_scale must be a finite number > 0, got {goal_scale}")
        if goal_origin not in GOAL_ORIGINS:
            raise ValueError(f"unknown goal_origin {goal_origin!r}; expected one of "
                             f"{GOAL_ORIGINS}")
        if isinstance(prior_components, bool) or int(prior_components) < 0:
            raise ValueError(f"prior_components must be an int >= 0, got {prior_components!r}")
        cfg = dict(
            zdim=int(zdim), goal_widths=tuple(int(w) for w in goal_widths),
            head_widths=tuple(int(w) for w in head_widths),
            enc_widths=tuple(int(w) for w in enc_widths), cond_dim=int(cond_dim),
            net_widths=tuple(int(w) for w in net_widths), norm=str(norm),
            num_steps=int(num_steps), beta_1=float(beta_1), beta_T=float(beta_T),
            schedule_kind=str(schedule_kind),
            kl_weight=float(kl_weight), time_features=str(time_features),
            fit_frame=bool(fit_frame), goal_origin=str(goal_origin), goal_shift=goal_shift,
            goal_scale=float(goal_scale),
            prior_components=int(prior_components), seed=int(seed))
        self._config_items = tuple(sorted(cfg.items()))  # hashable: part of the static graphdef
        make_schedule(schedule_kind, num_steps, beta_1, beta_T)  # validate early
        rngs = nnx.Rngs(seed)
        self.goal_encoder = PointNetEncoder(3, goal_widths, norm=norm, rngs=rngs)
        gw = goal_widths[-1]
        self.mu_head = MLP(gw, [*head_widths, zdim], norm=norm, final_norm=False, rngs=rngs)
        self.logvar_head = MLP(gw, [*head_widths, zdim], norm=norm, final_norm=False, rngs=rngs)
        self.current_encoder = PointNetEncoder(3, enc_widths, norm=norm, rngs=rngs)
        self.context_encoder = PointNetEncoder(3, enc_widths, norm=norm, rngs=rngs)
        self.cond_mlp = MLP(2 * enc_widths[-1], [cond_dim], norm=norm, final_norm=True,
                            final_act=True, rngs=rngs)
        self.net = PointwiseNet(3 + zdim + cond_dim, net_widths, rngs=rngs)

    @property
    def config(self) -> dict:
        """The constructor arguments (what checkpoints save to rebuild the model)."""
        return dict(self._config_items)

    @property
    def schedule(self) -> Schedule:
        c = self.config
        return make_schedule(c.get("schedule_kind", "linear"), c["num_steps"], c["beta_1"],
                             c["beta_T"])

    @property
    def zdim(self) -> int:
        return self.config["zdim"]

    def goal_to_x(self, goal_n: jnp.ndarray, context_n: jnp.ndarray) -> jnp.ndarray:
        """A goal in the current cloud's frame → the diffusion frame (see the module doc);
        ``context_n``: the context cloud in the same frame (its centroid is the origin with
        ``goal_origin = "context"``)."""
        c = self.config
        shift = jnp.asarray(c.get("goal_shift", (0.0, 0.0, 0.0)), jnp.float32)
        origin = goal_origin(c.get("goal_origin", "current"), context_n)
        return (goal_n - origin - shift) / c.get("goal_scale", 1.0)

    def x_to_goal(self, x: jnp.ndarray, context_n: jnp.ndarray) -> jnp.ndarray:
        """Inverse of :meth:`goal_to_x`."""
        c = self.config
        shift = jnp.asarray(c.get("goal_shift", (0.0, 0.0, 0.0)), jnp.float32)
        origin = goal_origin(c.get("goal_origin", "current"), context_n)
        return x * c.get("goal_scale", 1.0) + shift + origin

    def diffusion_targets(self, current, context, goal) -> jnp.ndarray:
        """Raw (world-frame) clouds ``(B, N, 3)`` → the goals as the diffusion sees them (x_0)."""
        _, context_n, goal_n, _ = normalize(current, context, goal)
        return self.goal_to_x(goal_n, context_n)

    def encode_goal(self, goal: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``goal (B, N, 3)`` (normalised) → ``(μ, log σ²)``, each ``(B, zdim)``."""
        g = self.goal_encoder(goal)
        return self.mu_head(g), self.logvar_head(g)

    def condition(self, current: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
        """Normalised ``current (B, N, 3)`` and ``context (B, M, 3)`` → ``(B, cond_dim)``."""
        f = jnp.concatenate([self.current_encoder(current), self.context_encoder(context)], -1)
        return self.cond_mlp(f)

    def eps(self, x_t: jnp.ndarray, t: jnp.ndarray, z: jnp.ndarray, cond: jnp.ndarray):
        """ε̂ for ``x_t (B, N, 3)`` at time indices ``t`` (scalar or ``(B,)``)."""
        if self.config.get("time_features", "beta") == "beta":  # the original: β_t itself
            u = self.schedule.betas[t]
        else:  # "index": t / (T - 1), spanning [0, 1] instead of β's [1e-4, 0.02]
            u = jnp.asarray(t, jnp.float32) / max(self.config["num_steps"] - 1, 1)
        u = jnp.broadcast_to(u, x_t.shape[:1])[:, None]
        ctx = jnp.concatenate([u, jnp.sin(u), jnp.cos(u), z, cond], axis=-1)
        return self.net(x_t, ctx)

    def __call__(self, x_t, t, z, cond):
        return self.eps(x_t, t, z, cond)


def fit_goal_frame(current, context, goal, origin: str = "current") -> dict:
    """``goal_shift`` (mean of the goals' points) and ``goal_scale`` (their scalar std about it)
    of training goals ``(B, N, 3)`` in their current clouds' frames, each less its ``origin``
    (``goal_origin``): DiffDef kwargs."""
    _, context_n, goal_n, _ = normalize(jnp.asarray(current, jnp.float32),
                                        jnp.asarray(context, jnp.float32),
                                        jnp.asarray(goal, jnp.float32))
    g = np.asarray(goal_n - goal_origin(origin, context_n), np.float64).reshape(-1, 3)
    shift = g.mean(0)
    scale = float(np.sqrt(((g - shift) ** 2).mean()))
    if not (np.all(np.isfinite(shift)) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"cannot fit the goal frame: shift {shift}, scale {scale}")
    return {"goal_shift": tuple(float(v) for v in shift), "goal_scale": scale}


def build_for_data(arrays: dict, **kwargs) -> DiffDef:
    """A DiffDef (sizes from gin and ``kwargs``) whose diffusion frame is fitted to the training
    arrays' ``current`` / ``context`` / ``goal`` when its ``fit_frame`` is on."""
    model = DiffDef(**kwargs)
    if not model.config["fit_frame"]:
        return model
    fitted = fit_goal_frame(arrays["current"], arrays["context"], arrays["goal"],
                            model.config["goal_origin"])
    return DiffDef(**{**model.config, **fitted})


def gaussian_kl(mu: jnp.ndarray, logvar: jnp.ndarray) -> jnp.ndarray:
    """KL(N(μ, σ²) ‖ N(0, I)) summed over the latent axis: ``(B, D) → (B,)``."""
    return 0.5 * jnp.sum(mu**2 + jnp.exp(logvar) - 1.0 - logvar, axis=-1)


def diffdef_loss(model: DiffDef, batch: dict, key: jax.Array):
    """ε-MSE + λ·KL. ``batch``: raw (unnormalised) ``current``, ``context``, ``goal`` clouds,
    each ``(B, N_i, 3)``. Returns ``(loss, metrics)`` with ``mse``, ``kl`` and ``loss``."""
    current, context, goal, _ = normalize(batch["current"], batch["context"], batch["goal"])
    goal = model.goal_to_x(goal, context)
    k_z, k_t, k_e = jax.random.split(key, 3)
    mu, logvar = model.encode_goal(goal)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(k_z, mu.shape)
    cond = model.condition(current, context)
    sched = model.schedule
    t = sample_timesteps(k_t, sched, goal.shape[:1])
    noise = jax.random.normal(k_e, goal.shape)
    eps_hat = model.eps(q_sample(sched, goal, t, noise), t, z, cond)
    mse = jnp.mean((eps_hat - noise) ** 2)
    kl = jnp.mean(gaussian_kl(mu, logvar))
    loss = mse + model.config["kl_weight"] * kl
    return loss, {"loss": loss, "mse": mse, "kl": kl}
