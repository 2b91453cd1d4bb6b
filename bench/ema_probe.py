"""Does an exponential moving average (EMA) of DiffDef's weights give goals nearer the
demonstrations? One training run, scored with its last weights and with EMAs of them, on the
VALIDATION split.

Usage: python bench/ema_probe.py --train DIR --validation DIR [--steps 3000]
       [--decays 0.995 0.999] [--contexts 100] [--out bench/results] [--name STEM]

``--train`` / ``--validation``: a pipeline workdir's data folders (as ``diffdef_budget.py``).
Trains DiffDef on the 10-demo set with the cpu preset's settings (``diffdef_budget.BASE`` with
``--steps``; gin composed as ``TASK_10demos``) through the pipeline's jitted train step
(``train.state.make_train_step``, the keys of ``train.loop.train`` for seed 0, so the last
weights are exactly those a ``goal_training.steps = STEPS`` run ends with), and after every step
updates one EMA per decay d: ``ema = d_t·ema + (1 - d_t)·params`` with the usual warm-up
``d_t = min(d, (1 + t) / (10 + t))``, so the initial weights are forgotten. Each set of weights
gets its own fitted latent prior (``fit_model_prior``) and is scored by
``diffdef_budget.score`` (6 DDPM goals per context, the evaluation's keys and z_scale). The test
split is never read.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from diffdef_budget import BASE, load_sets, quality_cells, score, task_of  # noqa: E402
from diffdef_jax import config  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.models import registry  # noqa: E402
from diffdef_jax.models.diffdef_sampling import fit_model_prior  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.train.state import create_state, make_optimizer, make_train_step  # noqa: E402


def ema_update(decays):
    """The jitted ``(emas, params, t) -> emas``: one warmed-up EMA per decay."""

    @jax.jit
    def update(emas, params, t):
        out = []
        for d, ema in zip(decays, emas, strict=True):
            dt = jnp.minimum(d, (1.0 + t) / (10.0 + t))
            out.append(jax.tree.map(lambda e, x, dt=dt: dt * e + (1.0 - dt) * x, ema, params))
        return tuple(out)

    return update


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", required=True, help="a workdir's data/TASK-train10-*/train")
    ap.add_argument("--validation", required=True, help="a workdir's data/TASK-test-*/validation")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--decays", nargs="+", type=float, default=[0.995, 0.999])
    ap.add_argument("--contexts", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="ema_probe")
    args = ap.parse_args(argv)
    if Path(args.validation).name != "validation":
        raise SystemExit("--validation must be a validation split (never the test split)")
    if args.steps < 1 or not all(0.0 < d < 1.0 for d in args.decays):
        raise SystemExit("need --steps >= 1 and every decay in (0, 1)")
    task = task_of(args.train)
    config.compose(f"{task}_10demos")
    data, val = load_sets(Path(args.train), Path(args.validation), args.contexts)
    entry = registry.get("diffdef")
    arrays = {k: jnp.asarray(v) for k, v in entry.training_arrays(data).items()}
    model = entry.build(data)
    tx = make_optimizer(args.steps, lr_init=BASE["lr_init"], lr_final=BASE["lr_final"])
    graphdef, state = create_state(model, tx)
    step = make_train_step(graphdef, entry.loss, tx, BASE["batch_size"])
    update = ema_update(tuple(args.decays))
    emas = tuple(jax.tree.map(jnp.copy, state.params) for _ in args.decays)
    key = jax.random.key(0)  # train.loop.train's base key for seed 0
    t0 = time.perf_counter()
    for i in range(args.steps):
        state, _ = step(state, arrays, key)
        emas = update(emas, state.params, jnp.float32(i))
    jax.block_until_ready(emas)
    train_s = time.perf_counter() - t0
    z_scale = tasks.get(task).z_scale
    rows = []
    for name, params in [("last weights", state.params)] + [
            (f"EMA {d:g}", e) for d, e in zip(args.decays, emas, strict=True)]:
        trained = nnx.merge(graphdef, params, state.rest, copy=True)
        prior = fit_model_prior(trained, data["current"], data["context"], data["goal"], seed=0)
        rows.append({"weights": name, **score(trained, prior, val, 0, z_scale)})
        print(rows[-1], flush=True)
    cmd = "python bench/ema_probe.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {"command": cmd, "task": task, "steps": args.steps, "decays": args.decays,
           "train_wall_s": train_s, "jax": jax.__version__, "cpu_count": os.cpu_count(),
           "rows": rows}
    write_json(Path(args.out) / f"{args.name}.json", res)

    md = [f"# EMA of DiffDef's weights ({task}, 10 demos, validation split)", "",
          f"Command: `{cmd}`. One run of {args.steps} steps (batch {BASE['batch_size']}, the cpu "
          f"preset's settings; {train_s:.0f} s), scored with its last weights and with EMAs of "
          "them (warmed up); each with its own fitted latent prior; 6 DDPM goals per "
          "validation context; no servo.", "",
          "| weights | commitment median | committed % | goal Chamfer median (mm²) | "
          "all-sample Chamfer median (mm²) |", "|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['weights']} | {quality_cells(r)} |")
    write_text(Path(args.out) / f"{args.name}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
