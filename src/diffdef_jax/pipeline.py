"""The experiment pipeline: stages with cache keys, completion markers and resumption.

Stages (``STAGES``) run in order; each reads the previous stages' output directories:

- ``demos``      -> ``runs/data/<task>-<hash>/{train,test}``: expert demonstrations and the test set
                    of unseen contexts (every mode's goal). Key: task + scene/camera/expert/data
                    configuration + ``demos.*``.
- ``controller`` -> ``runs/controllers/<task>-<hash>/``: random-action controller data and the
                    trained DeformerNet. Key: task + scene/camera configuration + DeformerNet model
                    and training configuration only, so every experiment of a task reuses it.
- ``goal_model`` -> ``runs/EXP/goal_model/``: DiffDef or DefGoalNet trained on the demos.
- ``evaluate``   -> ``runs/EXP/eval/``: closed-loop evaluation on the test contexts.
- ``report``     -> ``runs/EXP/report/``: summary.json/md and figures (``diffdef_jax.eval.report``).

The cache key of a stage is the hash of the resolved configuration subset it depends on
(``diffdef_jax.config.config_subset``) together with its upstream stages' keys. A stage writes its
outputs into its directory, then ``COMPLETE.json`` (atomically, last) holding the key; a stage
whose marker holds the current key is skipped ("reusing ..."). An unfinished stage (a
``STARTED.json`` with the same key but no marker) is re-run in place, so training resumes from
its latest checkpoint; a directory left by another key is cleared before the stage runs again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gin

from diffdef_jax import atomic
from diffdef_jax import config as config_lib

MARKER = "COMPLETE.json"
STARTED = "STARTED.json"
TASKS = ("retraction", "packaging")
MODELS = ("diffdef", "defgoalnet")


# ------------------------------------------------------------------ settings (gin)

@gin.configurable("experiment", module="diffdef_jax.pipeline")
@dataclasses.dataclass(frozen=True)
class ExperimentSettings:
    """What an experiment is: the task, the goal model and the seed of everything it draws."""

    task: str = "retraction"
    model: str = "diffdef"
    seed: int = 0

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"experiment.task: unknown task {self.task!r} (use one of {TASKS})")
        if self.model not in MODELS:
            raise ValueError(
                f"experiment.model: unknown model {self.model!r} (use one of {MODELS})"
            )


@gin.configurable("demos", module="diffdef_jax.pipeline")
@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """Demonstrations: ``num_train`` training demos (nested 10 ⊂ 100 ⊂ 1000 by the data module's
    splits) and ``num_test`` unseen test contexts, simulated with ``backend`` ("c" or "mjx")."""

    num_train: int = 10
    num_test: int = 100
    backend: str = "c"
    seed: int = 0


@gin.configurable("controller", module="diffdef_jax.pipeline")
@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """DeformerNet: ``num_samples`` random-action (current, goal, action) pairs, then training."""

    num_samples: int = 2000
    steps: int = 2000
    batch_size: int = 64
    learning_rate: float = 1e-3
    checkpoint_every: int = 500
    backend: str = "c"
    seed: int = 0


@gin.configurable("goal_training", module="diffdef_jax.pipeline")
@dataclasses.dataclass(frozen=True)
class GoalTrainingSettings:
    """Training of the goal model (DiffDef or DefGoalNet) on the demos.

    ``steps`` is an int or a dict task -> int (the paper: 20k retraction, 30k packaging).
    """

    steps: int | dict = 2000
    batch_size: int = 64
    learning_rate: float = 2e-3
    final_learning_rate: float = 1e-4
    checkpoint_every: int = 500


@gin.configurable("evaluation", module="diffdef_jax.pipeline")
@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Closed-loop evaluation on the first ``num_contexts`` test contexts.

    ``num_samples`` DiffDef goals per context are drawn for the mode-coverage statistics; the
    first one is the goal that is servoed to. ``max_plans`` None means the paper's 6
    (retraction) / 10 (packaging); ``z_scale`` None means 1.0 (retraction) / 0.1 (packaging).
    """

    num_contexts: int = 100
    num_samples: int = 8
    sampler: str = "ddpm"
    sampler_steps: int | None = None
    z_scale: float | None = None
    max_plans: int | None = None
    backend: str = "mjx"
    batch_size: int = 25
    num_goal_examples: int = 4
    save_frames: bool = True


def per_task(value, task: str):
    """``value[task]`` when ``value`` is a dict (a per-task setting), else ``value``."""
    if isinstance(value, Mapping):
        if task not in value:
            raise ValueError(f"per-task setting {dict(value)} has no entry for task {task!r}")
        return value[task]
    return value


def settings() -> dict[str, Any]:
    """Instantiate every pipeline settings object from the current gin configuration."""
    return {
        "experiment": ExperimentSettings(),
        "demos": DemoSettings(),
        "controller": ControllerSettings(),
        "goal_training": GoalTrainingSettings(),
        "evaluation": EvalSettings(),
    }


# ------------------------------------------------------------------ generic stage runner

@dataclasses.dataclass(frozen=True)
class StageResult:
    """What :func:`run_stage` did: ``reused`` True when a finished stage was skipped."""

    name: str
    directory: Path
    key: str
    reused: bool
    summary: dict
    seconds: float


def stage_key(
    name: str, config_text: str, upstream: Mapping[str, str] = (), version: int = 1
) -> str:
    """Hash of the stage name, its version, its config subset and its upstream stages' keys."""
    h = hashlib.sha256()
    h.update(f"stage={name}\nversion={version}\n".encode())
    for k in sorted(dict(upstream)):
        h.update(f"upstream {k}={dict(upstream)[k]}\n".encode())
    h.update(config_text.encode())
    return h.hexdigest()[:16]


def read_marker(directory: str | Path) -> dict | None:
    """The completion marker of a stage directory, or None when absent or unreadable."""
    path = Path(directory) / MARKER
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def is_complete(directory: str | Path, key: str) -> bool:
    """True iff ``directory`` holds a completion marker for ``key``."""
    m = read_marker(directory)
    return bool(m) and m.get("key") == key


def _prepare(directory: Path, key: str, log: Callable[[str], None], name: str) -> None:
    """Make ``directory`` ready to (re)run stage ``key``: clear what another key left there."""
    if not directory.exists():
        directory.mkdir(parents=True)
        return
    started = directory / STARTED
    try:
        prev = json.loads(started.read_text()).get("key")
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        prev = None
    marker = read_marker(directory)
    if prev == key and not marker:
        log(f"[{name}] resuming unfinished stage in {directory}")
        return
    if prev is None and marker is None:
        if any(directory.iterdir()):
            raise ValueError(
                f"stage {name}: {directory} exists and is not a pipeline stage directory "
                f"(no {STARTED}); move it away or choose another --workdir"
            )
        return
    log(f"[{name}] configuration changed (key {prev} -> {key}): clearing {directory}")
    shutil.rmtree(directory)
    directory.mkdir(parents=True)


def run_stage(
    name: str,
    directory: str | Path,
    key: str,
    fn: Callable[[Path], Mapping | None],
    *,
    config_text: str = "",
    force: bool = False,
    log: Callable[[str], None] = print,
) -> StageResult:
    """Run ``fn(directory)`` unless a marker for ``key`` exists; write the marker last.

    ``fn`` writes its outputs under ``directory`` and returns a JSON-able summary, which is kept
    in the marker. ``force`` re-runs a finished stage (its directory is cleared first).
    """
    directory = Path(directory)
    marker = read_marker(directory)
    if not force and marker and marker.get("key") == key:
        log(f"[{name}] reusing {directory} (key {key})")
        return StageResult(name, directory, key, True, marker.get("summary") or {}, 0.0)
    if force and directory.exists() and (marker or (directory / STARTED).exists()):
        shutil.rmtree(directory)
    _prepare(directory, key, log, name)
    atomic.write_json(directory / STARTED, {"stage": name, "key": key, "started": _now()})
    if config_text:
        atomic.write_text(directory / "stage_config.txt", config_text)
    log(f"[{name}] running -> {directory}")
    t0 = time.perf_counter()
    summary = dict(fn(directory) or {})
    seconds = time.perf_counter() - t0
    atomic.write_json(
        directory / MARKER,
        {"stage": name, "key": key, "finished": _now(), "seconds": seconds, "summary": summary},
    )
    log(f"[{name}] done in {seconds:.1f} s")
    return StageResult(name, directory, key, False, summary, seconds)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# ------------------------------------------------------------------ the experiment plan

#: Config modules/selectors each stage depends on (prefix match on gin selectors).
SCENE_MODULES = (
    "diffdef_jax.sim.scene",
    "diffdef_jax.sim.env",
    "diffdef_jax.sim.backends",
    "diffdef_jax.sim.camera",
    "diffdef_jax.sim.tasks",
)
STAGE_CONFIG = {
    "demos": SCENE_MODULES
    + ("diffdef_jax.sim.experts", "diffdef_jax.data", "diffdef_jax.pipeline.demos"),
    "controller": SCENE_MODULES
    + (
        "diffdef_jax.data.controller",
        "diffdef_jax.models.pointconv",
        "diffdef_jax.models.deformernet",
        "diffdef_jax.train",
        "diffdef_jax.pipeline.controller",
    ),
    "goal_model": (
        "diffdef_jax.models",
        "diffdef_jax.diffusion",
        "diffdef_jax.normalize",
        "diffdef_jax.train",
        "diffdef_jax.pipeline.goal_training",
    ),
    "evaluate": (
        "diffdef_jax.sampling",
        "diffdef_jax.diffusion.samplers",
        "diffdef_jax.eval",
        "diffdef_jax.pipeline.evaluation",
    ),
    "report": ("diffdef_jax.eval.report",),
}
STAGES = ("demos", "controller", "goal_model", "evaluate", "report")
UPSTREAM = {
    "demos": (),
    "controller": (),
    "goal_model": ("demos",),
    "evaluate": ("demos", "controller", "goal_model"),
    "report": ("evaluate",),
}
#: Bump a stage's version when its code changes what it writes.
VERSIONS = {"demos": 1, "controller": 1, "goal_model": 1, "evaluate": 1, "report": 1}


@dataclasses.dataclass(frozen=True)
class StagePlan:
    name: str
    directory: Path
    key: str
    config_text: str


@dataclasses.dataclass(frozen=True)
class Plan:
    """A composed experiment: names, directories and keys of its stages, and its settings."""

    name: str
    run_dir: Path
    workdir: Path
    resolved: config_lib.ResolvedConfig
    settings: dict
    stages: dict[str, StagePlan]


def default_run_name(experiment: str, preset: str | None) -> str:
    """``EXP`` for the default preset, ``EXP-PRESET`` otherwise (so presets never collide)."""
    stem = Path(experiment).stem
    if preset in (None, config_lib.DEFAULT_PRESET):
        return stem
    return f"{stem}-{preset}"


def make_plan(
    resolved: config_lib.ResolvedConfig, workdir: str | Path = "runs", name: str | None = None
) -> Plan:
    """Compute every stage's directory and key from the gin configuration now in effect."""
    workdir = Path(workdir)
    st = settings()
    task = st["experiment"].task
    name = name or default_run_name(resolved.experiment or "experiment", resolved.preset)
    run_dir = workdir / name
    common = f"task = {task!r}\nseed = {st['experiment'].seed!r}\n"
    texts = {s: common + config_lib.config_subset(STAGE_CONFIG[s]) for s in STAGES}
    texts["goal_model"] += f"model = {st['experiment'].model!r}\n"
    keys: dict[str, str] = {}
    for s in STAGES:
        keys[s] = stage_key(s, texts[s], {u: keys[u] for u in UPSTREAM[s]}, VERSIONS[s])
    dirs = {
        "demos": workdir / "data" / f"{task}-{keys['demos'][:10]}",
        "controller": workdir / "controllers" / f"{task}-{keys['controller'][:10]}",
        "goal_model": run_dir / "goal_model",
        "evaluate": run_dir / "eval",
        "report": run_dir / "report",
    }
    stages = {s: StagePlan(s, dirs[s], keys[s], texts[s]) for s in STAGES}
    return Plan(name, run_dir, workdir, resolved, st, stages)


def _stage_impls() -> dict[str, Callable]:
    from diffdef_jax.eval import report

    return {
        "demos": _stage_demos,
        "controller": _stage_controller,
        "goal_model": _stage_goal_model,
        "evaluate": _stage_evaluate,
        "report": lambda plan, out, log: report.write_report(
            plan.stages["evaluate"].directory, out, meta=_report_meta(plan), log=log
        ),
    }


def _report_meta(plan: Plan) -> dict:
    st = plan.settings
    return {
        "experiment": plan.name,
        "task": st["experiment"].task,
        "model": st["experiment"].model,
        "num_demos": st["demos"].num_train,
        "preset": plan.resolved.preset,
        "config_hash": plan.resolved.hash,
        "bindings": list(plan.resolved.bindings),
    }


def run_experiment(
    experiment: str,
    preset: str | None = config_lib.DEFAULT_PRESET,
    bindings: Iterable[str] | str | None = (),
    workdir: str | Path = "runs",
    *,
    name: str | None = None,
    until: str | None = None,
    force: Sequence[str] = (),
    impls: Mapping[str, Callable] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, StageResult]:
    """Compose the experiment's config, print it, save it, and run its stages in order.

    ``until`` stops after that stage (upstream stages are reused or run as needed); ``force``
    names stages to recompute even if finished. ``impls`` replaces stage implementations
    (``fn(plan, out_dir, log) -> summary``), for tests and extensions.
    """
    resolved = config_lib.compose(experiment, preset, bindings)
    plan = make_plan(resolved, workdir, name)
    for f in force:
        if f not in STAGES:
            raise ValueError(f"--force: unknown stage {f!r} (stages: {', '.join(STAGES)})")
    if until is not None and until not in STAGES:
        raise ValueError(f"unknown stage {until!r} (stages: {', '.join(STAGES)})")
    log(f"experiment {plan.name}: preset {preset}, config hash {resolved.hash}")
    log(resolved.header() + resolved.text)
    plan.run_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_text(plan.run_dir / "config.gin", resolved.header() + resolved.text)
    atomic.write_json(
        plan.run_dir / "plan.json",
        {
            "experiment": plan.name,
            "preset": preset,
            "config_hash": resolved.hash,
            "bindings": list(resolved.bindings),
            "files": list(resolved.files),
            "stages": {s: {"dir": str(p.directory), "key": p.key} for s, p in plan.stages.items()},
        },
    )
    fns = dict(_stage_impls() if impls is None else _stage_impls() | dict(impls))
    results: dict[str, StageResult] = {}
    names = STAGES if until is None else STAGES[: STAGES.index(until) + 1]
    for i, s in enumerate(names):
        sp = plan.stages[s]
        log(f"== stage {i + 1}/{len(names)}: {s}")
        results[s] = run_stage(
            s,
            sp.directory,
            sp.key,
            lambda out, s=s: fns[s](plan, out, log),
            config_text=sp.config_text,
            force=s in force,
            log=log,
        )
    return results


# ------------------------------------------------------------------ real stages
# Filled in against the simulator, data, model and servo modules as they exist.

def _missing(what: str) -> ValueError:
    return ValueError(f"this stage needs {what}, which is not available in this checkout")


def _stage_demos(plan: Plan, out: Path, log) -> dict:
    raise _missing("diffdef_jax.data.demos")


def _stage_controller(plan: Plan, out: Path, log) -> dict:
    raise _missing("diffdef_jax.data.controller and diffdef_jax.models.deformernet")


def _stage_goal_model(plan: Plan, out: Path, log) -> dict:
    raise _missing("diffdef_jax.train")


def _stage_evaluate(plan: Plan, out: Path, log) -> dict:
    raise _missing("diffdef_jax.eval.servo")


# ------------------------------------------------------------------ sweeps

def sweep_experiments(task: str) -> list[str]:
    """The paper's sweep for ``task``: 10/100/1000 demos with DiffDef, DefGoalNet at 1000."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (use one of {TASKS})")
    return [f"{task}_{n}demos" for n in (10, 100, 1000)] + [f"{task}_defgoalnet_1000demos"]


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
    from diffdef_jax.eval import report

    names = list(experiments) if experiments else sweep_experiments(task)
    for n in names:
        config_lib.experiment_path(n)  # fail early on a typo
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
    report.write_sweep(task, rows, out)
    return out
