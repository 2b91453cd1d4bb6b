"""``diffdef experiment``: run experiments/NAME.gin end to end (demos -> report)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="run an experiment end to end: demos, DeformerNet, goal model, evaluation, report",
        description="Compose configs/base.gin + the experiment's task/model includes + "
        "configs/presets/PRESET.gin + experiments/NAME.gin + --gin_binding overrides, then run "
        "the stages in order. A finished stage is reused; an unfinished one resumes.",
    )
    p.add_argument("--exp", default=None,
                   help="experiment name (experiments/NAME.gin) or a .gin path")
    p.add_argument("--preset", default="cpu",
                   help="scale preset: configs/presets/NAME.gin (default cpu)")
    p.add_argument("--gin_binding", action="append", default=[], metavar="B",
                   help="gin binding overriding the files, e.g. 'goal_training.steps = 2000' "
                   "(repeatable; ';' separates several in one argument)")
    p.add_argument("--workdir", default="runs", help="root of all outputs (default runs/)")
    p.add_argument("--name", default=None,
                   help="run directory name under --workdir (default EXP, or EXP-PRESET for a "
                   "non-default preset)")
    p.add_argument("--until", default=None, metavar="STAGE",
                   help="stop after this stage (demos, controller, goal_model, evaluate, report)")
    p.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="recompute this stage (and the stages after it that use it) even if it "
                   "finished (repeatable)")
    p.add_argument("--status", action="store_true",
                   help="print each stage's directory, key and state (finished / unfinished / "
                   "stale / missing), run nothing")
    p.add_argument("--list", action="store_true",
                   help="list the experiments and presets, then exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from diffdef_jax import config, experiment

    if args.list:
        print("experiments:", ", ".join(config.available_experiments()))
        print("presets:", ", ".join(config.available_presets()))
        return 0
    if not args.exp:
        raise ValueError("--exp NAME is required (see --list for the experiments)")
    if args.status:
        for stage, st in experiment.stage_status(args.exp, args.preset, args.gin_binding,
                                               args.workdir, name=args.name).items():
            print(f"{stage:>11}: {st['state']:<10} {st['key']}  {st['dir']}")
        return 0
    results = experiment.run_experiment(
        args.exp, args.preset, args.gin_binding, args.workdir,
        name=args.name, until=args.until, force=args.force,
    )
    for name, r in results.items():
        state = "reused" if r.reused else f"ran in {r.seconds:.1f} s"
        print(f"{name:>11}: {state}  {r.directory}")
    if "report" in results:
        from diffdef_jax.eval.report import print_headline

        print_headline(results["report"].directory)
    return 0
