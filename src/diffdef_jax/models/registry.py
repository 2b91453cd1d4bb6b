"""The goal-model registry: ``get(name)`` -> how to build, train and query that model.

``diffdef experiment`` and ``diffdef train`` choose the goal model by name through this table,
so adding a goal model is one entry here (plus its module and gin file).

- ``build(arrays)``: the model, sized from the training arrays (other sizes from gin; DiffDef
  also fits its diffusion frame to the training goals here: ``models.diffdef.build_for_data``);
- ``loss``: its training loss ``loss(model, batch, key) -> (loss, aux)``;
- ``training_arrays(arrays)``: the raw (current, context, goal) world-frame clouds -> the batch
  dict the loss reads (DiffDef normalises inside its loss; DefGoalNet takes normalised clouds);
- ``predict(model, key, current (B, N, 3), context (B, M, 3), **sampling)`` -> goals
  ``(B, S, N, 3)`` in the input frame: DiffDef's ``S = num_samples`` draws, DefGoalNet's one goal
  (``S = 1``, the sampling options ignored);
- ``configurables``: the gin configurables that ``build`` and ``loss`` read, which key the
  experiment's goal-model stage (``experiment.plan.stage_configurables``): a DiffDef setting
  never re-keys a DefGoalNet experiment's stage, and the other way round.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np

from diffdef_jax import normalize as nz
from diffdef_jax.diffusion.schedule import linear_schedule
from diffdef_jax.models.defgoalnet import DefGoalNet, defgoalnet_loss, predict_goal
from diffdef_jax.models.diffdef import DiffDef, build_for_data, diffdef_loss
from diffdef_jax.models.diffdef_sampling import sample_goals


@dataclasses.dataclass(frozen=True)
class GoalModel:
    """One goal model's entry points (see the module docstring)."""

    name: str
    #: How reports name it.
    label: str
    build: Callable[[dict], object]
    loss: Callable
    training_arrays: Callable[[dict], dict]
    predict: Callable[..., np.ndarray]
    #: Whether the model draws many goals per context (a distribution) or predicts one.
    generative: bool
    #: The gin configurables its ``build`` and ``loss`` read (its goal-model stage's key).
    configurables: tuple = ()


def _raw(arrays: dict) -> dict:
    return {k: np.asarray(arrays[k], np.float32) for k in ("current", "context", "goal")}


def _normalised(arrays: dict) -> dict:
    cur, ctx, goal, _ = nz.normalize(arrays["current"], arrays["context"], arrays["goal"])
    return {"current": np.asarray(cur), "context": np.asarray(ctx), "goal": np.asarray(goal)}


def _diffdef_predict(model, key, current, context, *, num_samples: int = 1,
                     sampler: str = "ddpm", steps: int | None = None, z_scale: float = 1.0,
                     latent_bank=None, latent_prior=None) -> np.ndarray:
    return np.asarray(sample_goals(model, key, current, context, num_samples=num_samples,
                                   sampler=sampler, steps=steps, z_scale=z_scale,
                                   latent_bank=latent_bank, latent_prior=latent_prior),
                      np.float32)


def _defgoalnet_predict(model, key, current, context, **_sampling) -> np.ndarray:
    del key  # deterministic
    return np.asarray(predict_goal(model, current, context))[:, None]


_MODELS = {
    "diffdef": GoalModel(
        name="diffdef", label="DiffDef", build=build_for_data, loss=diffdef_loss,
        training_arrays=_raw, predict=_diffdef_predict, generative=True,
        configurables=(DiffDef, linear_schedule)),
    "defgoalnet": GoalModel(
        name="defgoalnet", label="DefGoalNet",
        build=lambda arrays: DefGoalNet(num_out_points=int(np.shape(arrays["goal"])[1])),
        loss=defgoalnet_loss, training_arrays=_normalised, predict=_defgoalnet_predict,
        generative=False, configurables=(DefGoalNet,)),
}


def names() -> tuple[str, ...]:
    """The registered goal-model names."""
    return tuple(_MODELS)


def get(name: str) -> GoalModel:
    """The goal model called ``name``; unknown name -> ValueError listing the known ones."""
    try:
        return _MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown model {name!r}; choose one of {names()}") from None


def model_key(model) -> tuple:
    """A hashable key of a model's architecture: two models with equal keys have equal
    ``nnx.split`` graphdefs (DeformerNet's graphdef itself is unhashable: it holds ``config``)."""
    cfg = getattr(model, "config", None)
    if isinstance(cfg, dict):
        return (type(model).__module__, type(model).__qualname__,
                json.dumps(cfg, sort_keys=True, default=list))
    return ("id", id(model))
