"""DiffDef's latent scale and sampler on the validation split: one trained goal model, its
latents drawn at several multiples of its fitted prior's spread (``evaluation.z_scale``), with
one or more reverse samplers, goal quality of each.

Usage: python bench/latent_scale.py --ckpt W/EXP/goal_model/ckpt --validation
       W/data/TASK-test-KEY/validation [--z_scales 1.0 0.5 ...] [--samplers ddpm ddim:100 ...]
       [--seed 0] [--contexts 100] [--out bench/results] [--name STEM]

Loads the checkpoint and its ``latent_prior.npz`` (a pipeline goal-model stage's), draws 6 goals
(``--samplers``: 'ddpm', the pipeline's 100-step ancestral sampler, or 'ddim:S', S deterministic
DDIM steps with η = 0; default ddpm) per validation context from the evaluation's key for
training seed ``--seed`` (``eval.goals.sampling_key``, through ``diffdef_budget.score``), and
reports the median sample commitment, the share of committed samples, and the median
min-over-modes Chamfer of the servoed sample 0 and of all samples, per z_scale (z_scale 0: every
latent at a component mean). No retraining and no servo; the test split is never read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from diffdef_budget import quality_cells, score  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402
from diffdef_jax.models.diffdef_sampling import load_latent_prior  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="W/EXP/goal_model/ckpt (a DiffDef)")
    ap.add_argument("--validation", required=True, help="W/data/TASK-test-KEY/validation")
    ap.add_argument("--z_scales", nargs="+", type=float, default=[1.0, 0.5, 0.25, 0.1])
    ap.add_argument("--samplers", nargs="+", default=["ddpm"],
                    help="'ddpm' or 'ddim:STEPS' (η = 0), each with every z_scale")
    ap.add_argument("--seed", type=int, default=0, help="the experiment's training seed")
    ap.add_argument("--contexts", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="latent_scale")
    args = ap.parse_args(argv)
    if Path(args.validation).name != "validation":
        raise SystemExit("--validation must be a validation split (never the test split)")
    if any(z < 0 for z in args.z_scales):
        raise SystemExit(f"--z_scales must be >= 0, got {args.z_scales}")
    samplers = []
    for spec in args.samplers:
        name, _, n = spec.partition(":")
        if name not in ("ddpm", "ddim") or (name == "ddim") != n.isdigit():
            raise SystemExit(f"--samplers: expected 'ddpm' or 'ddim:STEPS', got {spec!r}")
        samplers.append((name, int(n) if n else None))
    model = load_model(Path(args.ckpt))
    prior = load_latent_prior(Path(args.ckpt))
    val, _ = store.read_dataset(Path(args.validation))
    val = {k: v[:args.contexts] for k, v in val.items()}
    cmd = "python bench/latent_scale.py " + " ".join(argv if argv is not None else sys.argv[1:])
    rows = []
    for sampler, steps in samplers:
        for z in args.z_scales:
            rows.append(score(model, prior, val, args.seed, z, sampler, steps))
            print(rows[-1], flush=True)
    res = {"command": cmd, "ckpt": args.ckpt, "validation": args.validation,
           "prior_components": None if prior is None else int(len(prior["weights"])),
           "rows": rows}
    write_json(Path(args.out) / f"{args.name}.json", res)

    md = ["# DiffDef's latent scale and sampler on the validation split", "",
          f"Command: `{cmd}`. One trained model (`{args.ckpt}`), latents drawn from its fitted "
          f"prior ({res['prior_components']} components) at z_scale times each component's "
          "spread; 6 goals per validation context (ddpm: 100-step ancestral; ddim S: S "
          "deterministic steps, η = 0); no retraining, no servo.", "",
          "| sampler | z_scale | commitment median | committed % | goal Chamfer median (mm²) | "
          "all-sample Chamfer median (mm²) | sampling s |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        label = r["sampler"] + ("" if r["sampler_steps"] is None else f" {r['sampler_steps']}")
        md.append(f"| {label} | {r['z_scale']:g} | {quality_cells(r)} | "
                  f"{r['sample_wall_s']:.0f} |")
    write_text(Path(args.out) / f"{args.name}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
