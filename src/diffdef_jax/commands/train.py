"""``diffdef train``: train a goal model (DiffDef or DefGoalNet) on a dataset or synthetic data.

    diffdef train --model diffdef --synthetic --workdir runs/toy --steps 2000 \
        --gin_file configs/models/diffdef.gin --gin_binding 'diffdef_jax.models.DiffDef.zdim = 16'
    diffdef train --model diffdef --data DATASET_DIR --workdir W --steps N

Running it again with the same ``--workdir`` resumes from the latest checkpoint, with the same
``--batch_size``, ``--seed``, learning rates and data (another value is refused: exit 2, nothing
changed); ``--steps`` may only grow. A workdir already at ``--steps`` is reported as trained
("already trained to step N", exit 0); one already past it is refused (exit 2), its
checkpoints and configs left as they are. A second ``train`` on a workdir in use exits at once
(exit 2, naming the holder).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from diffdef_jax import bounds


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a goal model (DiffDef / DefGoalNet)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="diffdef",
                   help="goal model: diffdef or defgoalnet (models.registry)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="dataset directory (diffdef_jax.data.store) or .npz file "
                     "with current / context / goal arrays")
    src.add_argument("--synthetic", action="store_true",
                     help="the synthetic two-mode problem (diffdef_jax.synthetic)")
    p.add_argument("--num_examples", type=int, default=512, help="synthetic examples")
    p.add_argument("--num_points", type=int, default=64, help="synthetic points per cloud")
    p.add_argument("--workdir", required=True, help="checkpoints, logs and configs go here")
    p.add_argument("--steps", type=int, default=None, help="total steps (default: gin / 20000)")
    p.add_argument("--batch_size", type=int, default=None, help="default: gin / 256")
    p.add_argument("--seed", type=bounds.seed_arg, default=0, help=bounds.SEED_HELP)
    p.add_argument("--gin_file", action="append", default=[], metavar="F")
    p.add_argument("--gin_binding", action="append", default=[], metavar="B")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """current / context / goal from a dataset directory or an .npz file."""
    path = Path(path)
    keys = ["current", "context", "goal"]
    if path.suffix == ".npz" and path.is_file():
        import zipfile
        import zlib

        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in keys if k not in z]
                if missing:
                    raise ValueError(f"--data {path}: missing arrays {missing}")
                arrays = {k: np.asarray(z[k], np.float32) for k in keys}
        except (OSError, EOFError, TypeError, zipfile.BadZipFile, zlib.error) as e:
            raise ValueError(f"--data {path}: cannot be read as an .npz with current, context, "
                             f"goal ({type(e).__name__}: {e})") from None
        check_record_counts(arrays, f"--data {path}")
        return arrays
    if not path.is_dir():
        raise ValueError(f"--data {path}: not a dataset directory or .npz file")
    from diffdef_jax.data import store

    arrays, _ = store.read_dataset(path, fields=keys)
    return {k: np.asarray(arrays[k], np.float32) for k in keys}


def check_record_counts(arrays: dict, where: str) -> int:
    """The number of records of ``arrays`` (field -> array): every array needs a leading
    record axis of the same length; ValueError naming the counts otherwise."""
    counts = {k: (int(np.shape(v)[0]) if np.ndim(v) >= 1 else None) for k, v in arrays.items()}
    if any(c is None for c in counts.values()) or len(set(counts.values())) != 1:
        got = ", ".join(f"{k} {'a scalar' if c is None else c}" for k, c in counts.items())
        raise ValueError(f"{where}: the arrays disagree in record count ({got}); every array "
                         "needs the same number of records along its first axis")
    return next(iter(counts.values()))


def train_goal_model(model_name: str, arrays: dict, workdir, steps: int | None = None,
                     batch_size: int | None = None, seed: int = 0, progress: bool = True):
    """Build the named goal model (sizes from gin) and train it on ``arrays`` (current, context,
    goal, unnormalised); a generative model's latent prior is then fitted to the training
    examples and saved in ``workdir`` (``latent_prior.npz``, what ``diffdef sample`` draws z
    from). Returns the trained model."""
    from diffdef_jax.clouds import check_cloud
    from diffdef_jax.models import registry
    from diffdef_jax.models.diffdef_sampling import LATENT_PRIOR_FILE, fit_and_save_model_prior
    from diffdef_jax.train import checkpoint
    from diffdef_jax.train.loop import train

    arrays = {k: check_cloud(arrays[k], k, batched=True) for k in ("current", "context", "goal")}
    check_record_counts(arrays, "training data")
    kw = {"workdir": str(workdir), "seed": seed, "progress": progress}
    if steps is not None:
        kw["steps"] = steps
    if batch_size is not None:
        kw["batch_size"] = batch_size
    entry = registry.get(model_name)
    before = checkpoint.saved_steps(workdir)
    model = train(entry.build(arrays), entry.loss, entry.training_arrays(arrays), **kw)
    already = bool(before) and checkpoint.saved_steps(workdir)[-1:] == before[-1:]
    if entry.generative and not (already and checkpoint.is_sealed(workdir, LATENT_PRIOR_FILE)):
        fit_and_save_model_prior(model, workdir, arrays["current"], arrays["context"],
                                 arrays["goal"], seed=seed)
    return model


def check_resume_arguments(args: argparse.Namespace) -> int | None:
    """Before anything is loaded: a workdir with checkpoints must be resumable with these
    ``--steps`` / ``--seed`` / ``--batch_size`` (``train.loop.check_resume`` against its
    ``train_config.json``; the training loop checks again, with every setting, once the model
    is built). Returns the newest saved step (None: a fresh workdir)."""
    from diffdef_jax.train import checkpoint, loop

    steps = checkpoint.saved_steps(args.workdir)
    if not steps:
        return None
    asked = {"steps": args.steps, "seed": args.seed, "batch_size": args.batch_size}
    loop.check_resume(args.workdir, loop.read_train_config(args.workdir),
                      {k: v for k, v in asked.items() if v is not None}, steps[-1])
    return steps[-1]


def run(args: argparse.Namespace) -> int:
    import jax

    from diffdef_jax import config, locks, validate
    from diffdef_jax.train import checkpoint

    validate.probe_output_dir(args.workdir, "--workdir")
    for flag, value, low in (("--steps", args.steps, 1), ("--batch_size", args.batch_size, 1),
                             ("--num_examples", args.num_examples, 1),
                             ("--num_points", args.num_points, 16)):
        if value is not None and value < low:
            raise ValueError(f"{flag} must be >= {low}, got {value}")
    if args.synthetic:  # current + context + goal of every example, float32, and a copy
        per = (args.num_points + max(16, args.num_points // 2) + args.num_points) * 3 * 4 * 2
        bounds.check_memory(per * args.num_examples,
                            f"--num_examples {args.num_examples} x --num_points "
                            f"{args.num_points}", per_unit=per, unit="examples")
    if args.data is not None and not Path(args.data).exists():
        raise ValueError(f"--data {args.data}: no such file or directory")
    # the workdir's lock first: a second run on a busy workdir exits at once (train() takes the
    # same lock again, re-entrantly)
    with locks.dir_lock(args.workdir, "training workdir"):
        before = check_resume_arguments(args)
        config.compose(None, preset=None, bindings=args.gin_binding, base=False,
                       files=args.gin_file)
        validate.check_binding_types()
        validate.warn_experiment_only(args.command)
        if args.synthetic:
            from diffdef_jax.synthetic import training_arrays, two_mode_dataset

            arrays = training_arrays(two_mode_dataset(
                jax.random.key(args.seed), args.num_examples, args.num_points,
                max(16, args.num_points // 2)))
        else:
            arrays = load_arrays(args.data)
        train_goal_model(args.model, arrays, args.workdir, args.steps, args.batch_size,
                         args.seed, progress=not args.no_progress)
    after = checkpoint.saved_steps(args.workdir)
    where = Path(args.workdir) / "checkpoints"
    if before is not None and after[-1:] == [before]:
        print(f"already trained: {args.model} in {args.workdir} is at step {before}, the steps "
              f"asked for; nothing to train (checkpoints in {where})")
    else:
        print(f"trained {args.model}" + (f" to step {after[-1]}" if after else "")
              + f"; checkpoints in {where}")
    return 0
