"""Sweeps: several cached runs combined into one table (``eval.report.write_sweep``).

- ``run_sweep``: the paper's sweep per task, DiffDef at 10 / 100 / 1000 demos and DefGoalNet at
  1000 (``sweep_experiments``), into ``WORKDIR/sweep_TASK[-PRESET]/``;
- ``run_vary_sweep``: one experiment run once per combination of gin binding values
  (``diffdef sweep --task T --vary 'BINDING=v1,v2'``, repeatable: the Cartesian product of the
  values, the last ``--vary`` varying fastest), each variant its own cached run
  ``WORKDIR/EXP[-PRESET]@BINDING=VALUE,...`` with its own ``config.gin``, into
  ``WORKDIR/sweep_EXP[-PRESET]@BINDING+.../``.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from diffdef_jax import config as config_lib
from diffdef_jax import validate
from diffdef_jax.eval import report
from diffdef_jax.experiment.plan import default_run_name, make_plan
from diffdef_jax.experiment.run import run_experiment
from diffdef_jax.sim import tasks


def sweep_experiments(task: str) -> list[str]:
    """The paper's sweep for ``task``: 10/100/1000 demos with DiffDef, DefGoalNet at 1000."""
    name = tasks.get(task).name
    return [f"{name}_{n}demos" for n in (10, 100, 1000)] + [f"{name}_defgoalnet_1000demos"]


def run_sweep(
    task: str,
    preset: str | None = config_lib.DEFAULT_PRESET,
    bindings: Iterable[str] | str | None = (),
    workdir: str | Path = "runs",
    *,
    experiments: Sequence[str] | None = None,
    run_missing: bool = True,
    log: Callable[[str], None] = print,
) -> Path:
    """Run (or reuse) each experiment of the sweep; write ``WORKDIR/sweep_TASK[-PRESET]/``."""
    names = list(experiments) if experiments else sweep_experiments(task)
    for n in names:
        config_lib.experiment_path(n)  # fail early on a typo
    if run_missing:  # every experiment of the sweep is validated before the first one runs
        for n in names:
            validate.validate_plan(make_plan(config_lib.compose(n, preset, bindings), workdir))
    rows = {}
    for n in names:
        run_name = default_run_name(n, preset)
        summary = Path(workdir) / run_name / "report" / "summary.json"
        if run_missing:
            log(f"=== sweep {task}: experiment {n}")
            run_experiment(n, preset, bindings, workdir, log=log)
        if summary.is_file():
            rows[run_name] = json.loads(summary.read_text())
        else:
            log(f"sweep: no summary for {n} at {summary} (skipped)")
    suffix = "" if preset in (None, config_lib.DEFAULT_PRESET) else f"-{preset}"
    out = Path(workdir) / f"sweep_{task}{suffix}"
    report.write_sweep(task, rows, out,
                       report_dirs={n: Path(workdir) / n / "report" for n in rows})
    return out


# ------------------------------------------------------------------ sweeps over bindings

#: Separates the base run's name from the variant's bindings in a variant's run name.
VARIANT_SEP = "@"


def default_experiment(task: str) -> str:
    """The experiment a ``--vary`` sweep varies by default: the task's 10-demo DiffDef."""
    return f"{tasks.get(task).name}_10demos"


def parse_vary(spec: str) -> tuple[str, list[str]]:
    """``'BINDING=v1,v2'`` -> ``(BINDING, [v1, v2])``: a gin selector (``section.param`` or
    ``module.Class.param``, optionally scoped) and its values, gin literals separated by
    top-level commas (``'(16, 16), (32, 32)'`` is two tuples). One-line ValueError otherwise."""
    if not isinstance(spec, str) or "=" not in spec:
        raise ValueError(f"--vary {spec!r}: expected BINDING=v1,v2 (e.g. "
                         "'goal_training.steps=1500,3000')")
    selector, _, values = spec.partition("=")
    selector = selector.strip()
    if not re.fullmatch(r"[A-Za-z_][\w./]*\.\w+", selector):
        raise ValueError(f"--vary {spec!r}: {selector!r} is not a gin binding name "
                         "(section.param or module.Class.param)")
    vals = config_lib.split_top_level(values, ",")
    if any(v == "" for v in vals):
        raise ValueError(f"--vary {spec!r}: an empty value (values are separated by commas)")
    if len(set(vals)) != len(vals):
        raise ValueError(f"--vary {spec!r}: a value appears twice")
    return selector, vals


def sweep_variants(axes: Sequence[tuple[str, Sequence[str]]]) -> list[tuple[tuple[str, str],
                                                                             ...]]:
    """The variants of a sweep over ``axes`` (``parse_vary`` results): the Cartesian product of
    their values, in order, the last axis varying fastest; each variant a tuple of
    ``(selector, value)``."""
    selectors = [s for s, _ in axes]
    if len(set(selectors)) != len(selectors):
        raise ValueError("--vary: a binding is varied twice (give all its values in one --vary)")
    return [tuple(zip(selectors, combo, strict=True))
            for combo in itertools.product(*(vals for _, vals in axes))]


def _slug(value: str) -> str:
    """A value as a file-name part: itself where it is one, else its safe characters and a
    short hash of the exact text (so two values never share a name)."""
    bare = value[1:-1] if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"" \
        else value
    if re.fullmatch(r"[A-Za-z0-9._+-]+", bare):
        return bare
    safe = re.sub(r"[^A-Za-z0-9._+-]+", "_", bare).strip("_")
    return f"{safe}~{config_lib.stable_hash(value, 6)}"


def variant_label(variant: Sequence[tuple[str, str]]) -> str:
    """``selector=value,...`` of a variant (the part of its run name after ``VARIANT_SEP``)."""
    return ",".join(f"{s.replace('/', '.')}={_slug(v)}" for s, v in variant)


def variant_run_name(base: str, variant: Sequence[tuple[str, str]]) -> str:
    """The run name of ``variant`` of the sweep of run ``base``: ``BASE@SELECTOR=VALUE,...``."""
    return f"{base}{VARIANT_SEP}{variant_label(variant)}"


def run_vary_sweep(
    task: str,
    vary: Sequence[str],
    preset: str | None = config_lib.DEFAULT_PRESET,
    bindings: Iterable[str] | str | None = (),
    workdir: str | Path = "runs",
    *,
    experiment: str | None = None,
    name: str | None = None,
    run_missing: bool = True,
    impls: Mapping[str, Callable] | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """A sweep over gin bindings: one cached run of ``experiment`` (default
    ``default_experiment(task)``) per variant, the product of the ``vary`` specs
    (``'BINDING=v1,v2'``, ``parse_vary`` / ``sweep_variants``), each run named
    ``variant_run_name`` under ``workdir`` with its own ``config.gin`` (``bindings``, then the
    variant's ``BINDING = VALUE``), then one table over them: ``WORKDIR/NAME/sweep.{json,md}``
    and its figures (``eval.report.write_sweep``; ``name`` default
    ``sweep_BASE@SELECTOR+...``, BASE the experiment's run name). Stages the variants share
    (demos, controller, ceiling) run once. Every variant is validated before the first runs;
    ``run_missing`` False only combines the summaries that exist; ``impls`` replaces stage
    implementations (``run_experiment``'s, for tests)."""
    exp = experiment or default_experiment(task)
    config_lib.experiment_path(exp)  # fail early on a typo
    if not vary:
        raise ValueError("sweep: --vary BINDING=v1,v2 is needed at least once")
    axes = [parse_vary(v) for v in vary]
    variants = sweep_variants(axes)
    base = default_run_name(exp, preset)
    common = config_lib.split_bindings(bindings)
    runs = []
    for v in variants:
        run_name = variant_run_name(base, v)
        b = [*common, *(f"{s} = {val}" for s, val in v)]
        plan = make_plan(config_lib.compose(exp, preset, b), workdir, run_name)
        got = plan.settings["experiment"].task
        if got != tasks.get(task).name:
            raise ValueError(f"sweep --task {task}: experiment {exp!r} is a {got} experiment")
        if run_missing:
            validate.validate_plan(plan)
        runs.append((run_name, b, dict(v)))
    if len({r for r, _, _ in runs}) != len(runs):
        raise ValueError("sweep: two variants get the same run name: "
                         + ", ".join(r for r, _, _ in runs))
    rows, varied = {}, {}
    for i, (run_name, b, v) in enumerate(runs):
        summary = Path(workdir) / run_name / "report" / "summary.json"
        if run_missing:
            log(f"=== sweep {task} ({i + 1}/{len(runs)}): {exp} with "
                + ", ".join(f"{s} = {val}" for s, val in v.items()))
            run_experiment(exp, preset, b, workdir, name=run_name, impls=impls, log=log)
        if summary.is_file():
            rows[run_name] = json.loads(summary.read_text())
            varied[run_name] = v
        else:
            log(f"sweep: no summary for {run_name} at {summary} (skipped)")
    out = Path(workdir) / (name or f"sweep_{base}{VARIANT_SEP}"
                           + "+".join(s.replace("/", ".") for s, _ in axes))
    report.write_sweep(task, rows, out,
                       report_dirs={n: Path(workdir) / n / "report" for n in rows},
                       variants=varied)
    return out
