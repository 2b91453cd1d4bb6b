"""Public sampling API: ``sample_goals`` (goal clouds from a trained DiffDef), ``latent_bank``
(the aggregate-posterior latent prior) and ``load_model``.

``sample_goals`` normalises the inputs in the current cloud's frame, draws a latent per sample
(``z ~ z_scale·N(0, I)``, or from a *latent bank*: see below), runs the reverse diffusion (one
``lax.scan``) for ``num_samples`` clouds at once, and maps the result back to the input
frame. A batch of contexts ``(B, N, 3)`` is handled with ``vmap``. The jitted function is keyed
on shapes and static options only (model weights and ``z_scale``/``eta`` are traced), so it
compiles once per shape; :func:`trace_count` exposes how often it was traced.

Latent bank (the aggregate-posterior prior). With the KL weight of the original (1e-3) the goal
encoder's posteriors ``q(z | goal)`` of the training goals sit away from ``N(0, I)`` (the lab
code replaces the Gaussian prior with a learned flow for this reason), so prior draws land where
the noise predictor was never trained and its samples drift toward the average of the modes.
:func:`latent_bank` encodes the training goals once; ``sample_goals(..., latent_bank=bank)``
then draws ``z = μ_i + z_scale·σ_i·ε`` for a uniformly chosen training goal ``i``: a draw from
the mixture of the training posteriors (the aggregate posterior, the prior that is optimal for
the trained encoder/decoder pair).
"""

from __future__ import annotations

import os

from diffdef_jax.models.diffdef_sampling import (
    check_latent_bank,
    latent_bank,
    sample_goals,
    trace_count,
)
from diffdef_jax.train.checkpoint import load_model as load_checkpoint

__all__ = ["check_latent_bank", "latent_bank", "load_model", "sample_goals", "trace_count"]


def load_model(checkpoint_dir: str | os.PathLike, step: int | None = None):
    """Rebuild the model from ``<checkpoint_dir>/model_config.json`` and restore the latest
    checkpoint (or ``step``). ValueError if the directory, config or checkpoint is missing or
    unreadable."""
    return load_checkpoint(checkpoint_dir, step)
