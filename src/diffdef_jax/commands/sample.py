"""``diffdef sample``: goal clouds from a trained DiffDef checkpoint.

    diffdef sample --checkpoint runs/toy --current c.npy --context k.ply --num 8 --out goals/

Writes ``goals.npy`` (num, N, 3) and one ``goal_000.ply``, ``goal_001.ply``, ... per sample,
in the input's frame. The latents come from the model's own prior: the Gaussian mixture that
training fitted to its posteriors (``latent_prior.npz`` in the checkpoint directory, what
``diffdef experiment`` evaluates with), or N(0, I) for a model trained without one
(``DiffDef.prior_components = 0``) or with ``--latent_prior normal``. ``--latent_bank
runs/EXP/eval/latent_bank.npz`` draws them from the training goals' posteriors instead (the
aggregate-posterior ablation).

Before anything is loaded, ``--num`` x ``--num_points`` is checked against the memory it needs
(the accelerator's, or the host's on the CPU), ``--seed`` against the key space, and ``--out``
by writing a probe file there; the checkpoint's digest covers ``model_config.json`` and
``latent_prior.npz`` (a changed or damaged file is named, exit 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from diffdef_jax import bounds


def register(subparsers) -> None:
    p = subparsers.add_parser("sample", help="sample goal clouds from a DiffDef checkpoint",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="training work directory")
    p.add_argument("--current", required=True, help="current cloud (.npy or .ply)")
    p.add_argument("--context", required=True, help="context cloud (.npy or .ply)")
    p.add_argument("--num", type=int, default=8, help="number of goals")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--sampler", default="ddpm", choices=("ddpm", "ddim"))
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default T)")
    p.add_argument("--eta", type=float, default=0.0, help="DDIM noise")
    p.add_argument("--z_scale", type=float, default=1.0, help="latent prior scale")
    p.add_argument("--latent_prior", default="model", choices=("model", "normal"),
                   help="model: the prior fitted at training (CHECKPOINT/latent_prior.npz; "
                   "N(0, I) if there is none); normal: N(0, I)")
    p.add_argument("--latent_bank", default=None,
                   help="npz with 'mu' and 'logvar' (an experiment's eval/latent_bank.npz): "
                   "sample z from these posteriors instead of N(0, I)")
    p.add_argument("--num_points", type=int, default=None, help="default: the current's N")
    p.add_argument("--seed", type=bounds.seed_arg, default=0, help=bounds.SEED_HELP)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    from diffdef_jax import validate
    from diffdef_jax.atomic import write_npy
    from diffdef_jax.clouds import load_cloud, write_ply
    from diffdef_jax.models.diffdef_sampling import load_latent_prior
    from diffdef_jax.sampling import load_model, sample_goals

    validate.probe_output_dir(args.out)  # all of these before loading or sampling anything
    if args.num < 1:
        raise ValueError(f"--num must be >= 1, got {args.num}")
    if not (np.isfinite(args.eta) and args.eta >= 0):
        raise ValueError(f"--eta (DDIM noise) must be >= 0, got {args.eta}")
    if args.eta and args.sampler != "ddim":
        raise ValueError("--eta only applies to --sampler ddim")
    if args.num_points is not None and args.num_points < 1:
        raise ValueError(f"--num_points must be >= 1, got {args.num_points} (leave it out for "
                         "the current cloud's point count)")
    if not (np.isfinite(args.z_scale) and args.z_scale >= 0):
        raise ValueError(f"--z_scale must be >= 0, got {args.z_scale}")
    if args.latent_bank is not None:
        validate.check_input_file(args.latent_bank, "--latent_bank", (".npz",))
        if args.latent_prior != "model":
            raise ValueError("--latent_bank and --latent_prior normal are alternatives: give one")
    current = load_cloud(args.current, "current", batched=False)
    context = load_cloud(args.context, "context", batched=False)
    npts = args.num_points if args.num_points is not None else len(current)
    saved = _saved_config(args.checkpoint)
    if saved is not None:  # before loading the checkpoint: with the widths its config names
        _check_memory(saved, args.num, npts)
    model = load_model(args.checkpoint)
    if not hasattr(model, "schedule"):
        raise ValueError(f"{args.checkpoint} holds a {type(model).__name__}, not a DiffDef")
    _check_memory(model.config, args.num, npts)  # the verified config's
    prior = None
    if args.latent_prior == "model" and args.latent_bank is None:
        prior = load_latent_prior(args.checkpoint, model.zdim)
        print("latent prior: " + (f"the model's {len(prior['weights'])}-component mixture"
                                  if prior is not None else "N(0, I) (no latent_prior.npz in "
                                  f"{args.checkpoint})"))
    goals = np.asarray(sample_goals(
        model, jax.random.key(args.seed), current, context, num_samples=args.num,
        sampler=args.sampler, steps=args.steps, z_scale=args.z_scale, eta=args.eta,
        num_points=args.num_points, latent_bank=args.latent_bank, latent_prior=prior))
    out = Path(args.out)
    write_npy(out / "goals.npy", goals)
    for i, g in enumerate(goals):
        write_ply(out / f"goal_{i:03d}.ply", g)
    print(f"wrote {len(goals)} goals {goals.shape[1:]} to {out}")
    return 0


def _check_memory(config: dict, num: int, npts: int) -> None:
    from diffdef_jax.models.diffdef_sampling import sample_bytes

    bounds.check_memory(sample_bytes(config, num, npts), f"--num {num} x {npts} points",
                        per_unit=sample_bytes(config, 1, npts), unit="samples", device=True)


def _saved_config(checkpoint) -> dict | None:
    """The constructor kwargs in ``CHECKPOINT/model_config.json`` for a first memory estimate
    (None when unreadable: ``load_model`` then names the problem)."""
    import json

    try:
        cfg = json.loads((Path(checkpoint) / "model_config.json").read_text())["config"]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        return None
    return cfg if isinstance(cfg, dict) else None
