"""``diffdef sweep``: the 10/100/1000-demo sweep and the DefGoalNet@1000 baseline of one task."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="run TASK_{10,100,1000}demos and TASK_defgoalnet_1000demos, then combine them",
        description="Runs (or reuses) each experiment of the sweep and writes "
        "WORKDIR/sweep_TASK[-PRESET]/sweep.{json,md,png}: one row per experiment, then the "
        "controller's ceiling (rows demonstrated and demonstrated_average: the experiments' "
        "controller servoed to the demonstrated goals of the same contexts, computed once for "
        "all the experiments that share it).",
    )
    p.add_argument("--task", required=True, help="retraction or packaging")
    p.add_argument("--preset", default="cpu", help="scale preset (default cpu)")
    p.add_argument("--gin_binding", action="append", default=[], metavar="B",
                   help="gin binding applied to every experiment of the sweep (repeatable)")
    p.add_argument("--workdir", default="runs", help="root of all outputs (default runs/)")
    p.add_argument("--experiments", default=None,
                   help="comma-separated experiment names instead of the default four")
    p.add_argument("--no-run", action="store_true",
                   help="only combine the summaries that exist; run nothing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diffdef_jax import experiment

    names = args.experiments.split(",") if args.experiments else None
    out = experiment.run_sweep(args.task, args.preset, args.gin_binding, args.workdir,
                             experiments=names, run_missing=not args.no_run)
    print(f"sweep written to {out}")
    return 0
