"""The paper's sweep per task: DiffDef at 10 / 100 / 1000 demos and DefGoalNet at 1000."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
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
