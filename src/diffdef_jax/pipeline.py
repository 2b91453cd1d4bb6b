"""The experiment pipeline: stages with cache keys, completion markers and resumption.

Stages (``STAGES``) run in order; each reads the previous stages' output directories:

- ``demos``      -> ``runs/data/<task>-train<N>-<hash>/train``: N expert demonstrations. Key: task +
                    scene/camera/expert/data configuration + ``demos.*``.
- ``test_set``   -> ``runs/data/<task>-test-<hash>/test``: the unseen test contexts with every
                    mode's goal. The demos key without ``demos.num_train``: shared by all
                    experiments of a task.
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
import numpy as np

from diffdef_jax import atomic, locks, validate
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
    ``latent_prior``: where DiffDef's latents come from: ``"aggregate"`` (default: the
    posteriors of the experiment's training goals, ``sampling.latent_bank``; written to
    ``eval/latent_bank.npz``) or ``"normal"`` (``N(0, I)``, the paper's text).
    """

    num_contexts: int = 100
    num_samples: int = 8
    sampler: str = "ddpm"
    sampler_steps: int | None = None
    z_scale: float | None = None
    latent_prior: str = "aggregate"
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
    in the marker. ``force`` re-runs a finished stage (its directory is cleared first). The
    stage holds ``diffdef_jax.locks.dir_lock(directory)`` throughout: a concurrent run of the
    same stage raises ``locks.LockHeld`` naming the holder.
    """
    directory = Path(directory)
    with locks.dir_lock(directory, f"stage {name}"):  # a second run: LockHeld, at once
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
            {"stage": name, "key": key, "finished": _now(), "seconds": seconds,
             "summary": summary},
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
_DEMO_CONFIG = SCENE_MODULES + (
    "diffdef_jax.sim.experts",
    "diffdef_jax.data.demos",
    "diffdef_jax.data.splits",
    "diffdef_jax.data.store",
    "diffdef_jax.pipeline.demos",
)
STAGE_CONFIG = {
    "demos": _DEMO_CONFIG,
    "test_set": _DEMO_CONFIG,
    "controller": SCENE_MODULES
    + (
        "diffdef_jax.data.controller",
        "diffdef_jax.data.demos.DemoConfig",  # the controller's camera defaults to the demos'
        "diffdef_jax.train.controller",

        "diffdef_jax.models.pointconv",
        "diffdef_jax.models.deformernet",
        "diffdef_jax.train",
        "diffdef_jax.pipeline.controller",
    ),
    "goal_model": (
        "diffdef_jax.models.diffdef",
        "diffdef_jax.models.pointnet",
        "diffdef_jax.models.defgoalnet",
        "diffdef_jax.models.pointconv",
        "diffdef_jax.diffusion",
        "diffdef_jax.normalize",
        "diffdef_jax.train",
        "diffdef_jax.pipeline.goal_training",
    ),
    "evaluate": (
        "diffdef_jax.sampling",
        "diffdef_jax.diffusion.samplers",
        "diffdef_jax.eval.servo",
        "diffdef_jax.eval.metrics",
        "diffdef_jax.pipeline.evaluation",
    ),
    "report": ("diffdef_jax.eval.report",),
}
STAGES = ("demos", "test_set", "controller", "goal_model", "evaluate", "report")
UPSTREAM = {
    "demos": (),
    "test_set": (),
    "controller": (),
    "goal_model": ("demos",),
    "evaluate": ("test_set", "controller", "goal_model"),
    "report": ("evaluate",),
}
#: Bump a stage's version when its code changes what it writes.
VERSIONS = {"demos": 1, "test_set": 1, "controller": 1, "goal_model": 1, "evaluate": 2,
            "report": 2}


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
    # the test set does not depend on how many training demos an experiment uses
    texts["test_set"] = "".join(
        ln + "\n" for ln in texts["test_set"].splitlines()
        if not ln.startswith("diffdef_jax.pipeline.demos.num_train ")
    )
    texts["goal_model"] += f"model = {st['experiment'].model!r}\n"
    caps = _capabilities()
    texts["controller"] += f"capability.controller = {caps['controller']!r}\n"
    texts["evaluate"] += f"model = {st['experiment'].model!r}\n"
    texts["evaluate"] += f"capability.servo = {caps['servo']!r}\n"
    keys: dict[str, str] = {}
    for s in STAGES:
        keys[s] = stage_key(s, texts[s], {u: keys[u] for u in UPSTREAM[s]}, VERSIONS[s])
    dirs = {
        "demos": workdir / "data" / f"{task}-train{st['demos'].num_train}-{keys['demos'][:10]}",
        "test_set": workdir / "data" / f"{task}-test-{keys['test_set'][:10]}",
        "controller": workdir / "controllers" / f"{task}-{keys['controller'][:10]}",
        "goal_model": run_dir / "goal_model",
        "evaluate": run_dir / "eval",
        "report": run_dir / "report",
    }
    stages = {s: StagePlan(s, dirs[s], keys[s], texts[s]) for s in STAGES}
    return Plan(name, run_dir, workdir, resolved, st, stages)


def _stage_impls() -> dict[str, Callable]:
    return {
        "demos": _stage_demos,
        "test_set": _stage_test_set,
        "controller": _stage_controller,
        "goal_model": _stage_goal_model,
        "evaluate": _stage_evaluate,
        "report": _stage_report,
    }


def _stage_report(plan: Plan, out: Path, log) -> dict:
    from diffdef_jax.eval import report

    cfg = plan.run_dir / "config.gin"
    if cfg.is_file():
        atomic.write_text(out / "config.gin", cfg.read_text())
    return report.write_report(plan.stages["evaluate"].directory, out, meta=_report_meta(plan),
                               log=log)


def _git_commit() -> str | None:
    """The checked-out commit, read from ``.git`` (no subprocess: JAX threads and fork())."""
    git = config_lib.REPO_ROOT / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        if (git / ref).is_file():
            return (git / ref).read_text().strip()
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


def command_line(plan: Plan) -> str:
    """The command that reproduces this run."""
    import shlex

    parts = ["diffdef", "experiment", "--exp", plan.resolved.experiment or "?"]
    if plan.resolved.preset:
        parts += ["--preset", plan.resolved.preset]
    for b in plan.resolved.bindings:
        parts += ["--gin_binding", b]
    return " ".join(shlex.quote(p) for p in parts)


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
        "command": command_line(plan),
        "git_commit": _git_commit(),
    }


#: Parameters of ``diffdef_jax.train.train`` that the stages pass explicitly (so a gin binding of
#: them has no effect there) -> the pipeline setting to bind instead.
_SHADOWED = {"steps": "steps", "batch_size": "batch_size", "lr_init": "learning_rate",
             "lr_final": "final_learning_rate", "checkpoint_every": "checkpoint_every",
             "seed": "seed"}


def shadowed_bindings(bindings: Iterable[str]) -> list[str]:
    """Notes for command-line bindings of ``train.<param>`` that the stages override."""
    notes = []
    for b in bindings:
        lhs = b.split("=", 1)[0].strip()
        selector, _, param = lhs.rpartition(".")
        selector = selector.split("/")[-1]
        if (selector == "train" or selector.endswith(".train.train")) and param in _SHADOWED:
            alt = _SHADOWED[param]
            notes.append(
                f"note: {lhs!r} has no effect in an experiment: the stages pass {param} "
                f"explicitly; bind goal_training.{alt} (DiffDef/DefGoalNet) or "
                f"controller.{alt if alt != 'final_learning_rate' else 'learning_rate'} "
                "(DeformerNet) instead")
    return notes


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
    names stages to recompute even if finished (their downstream stages are recomputed too).
    ``impls`` replaces stage implementations (``fn(plan, out_dir, log) -> summary``), for tests
    and extensions.
    """
    resolved = config_lib.compose(experiment, preset, bindings)
    plan = make_plan(resolved, workdir, name)
    for f in force:
        if f not in STAGES:
            raise ValueError(f"--force: unknown stage {f!r} (stages: {', '.join(STAGES)})")
    if until is not None and until not in STAGES:
        raise ValueError(f"unknown stage {until!r} (stages: {', '.join(STAGES)})")
    validate.validate_plan(plan)  # types, ranges, output paths: before the first stage runs
    log(f"experiment {plan.name}: preset {preset}, config hash {resolved.hash}")
    for note in shadowed_bindings(resolved.bindings):
        log(note)
    log(resolved.header() + resolved.text)
    # the whole run holds its run directory (config.gin, plan.json, its own stages): a second
    # run of the same name exits at once (locks.LockHeld) before writing anything
    with locks.dir_lock(plan.run_dir, f"experiment {plan.name}"):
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
                "stages": {s: {"dir": str(p.directory), "key": p.key}
                           for s, p in plan.stages.items()},
            },
        )
        fns = dict(_stage_impls() if impls is None else _stage_impls() | dict(impls))
        results: dict[str, StageResult] = {}
        names = STAGES if until is None else STAGES[: STAGES.index(until) + 1]
        forced = set(force)
        for s in STAGES:  # forcing a stage forces everything downstream of it
            if any(u in forced for u in UPSTREAM[s]):
                forced.add(s)
        for i, s in enumerate(names):
            sp = plan.stages[s]
            log(f"== stage {i + 1}/{len(names)}: {s}")
            results[s] = run_stage(
                s,
                sp.directory,
                sp.key,
                lambda out, s=s: fns[s](plan, out, log),
                config_text=sp.config_text,
                force=s in forced,
                log=log,
            )
    return results


# ------------------------------------------------------------------ real stages
# The stages call the simulator, data, model and servo modules. Two of them are written by other
# helpers and may be absent from a checkout; the calls the pipeline expects are:
#
#   diffdef_jax.data.demos.make_demos(out, task, num, split, seed, backend, progress, log)
#       (exists: writes a dataset of kind "demos" / "demos_test")
#   diffdef_jax.data.controller.build_controller_dataset(task, out_dir, *, num_samples, seed,
#       backend, log)                           (writes one dataset of kind "controller")
#   diffdef_jax.train.controller.train_controller(task, data_dir, workdir, steps=, batch_size=,
#       learning_rate=, seed=, checkpoint_every=)   (optional; else the generic train loop)
#   diffdef_jax.eval.servo.evaluate_closed_loop(task, controller, test: dict, goals (C, N, 3), *,
#       max_plans, backend, key, save_trajectory, log, batch_size) -> dict of per-trial arrays:
#       tool_contact (C,) bool, task_fraction (C,) float, final_cloud (C, N, 3), unstable (C,)
#       bool, num_plans (C,) int, optional trajectory (T, P, 3) of trial 0 (for the MP4).
#
# Which of them exist is part of the affected stages' keys (``_capabilities``), so a stage that
# ran without a piece re-runs once it lands.

def _has(module: str, attr: str) -> bool:
    import importlib
    import importlib.util

    try:
        if importlib.util.find_spec(module) is None:
            return False
    except ModuleNotFoundError:
        return False
    return hasattr(importlib.import_module(module), attr)


def _capabilities() -> dict[str, bool]:
    return {
        "demos": _has("diffdef_jax.data.demos", "make_demos"),
        "controller": _has("diffdef_jax.data.controller", "build_controller_dataset"),
        "servo": _has("diffdef_jax.eval.servo", "evaluate_closed_loop"),
    }


def _missing(what: str) -> ValueError:
    return ValueError(f"this stage needs {what}, which is not available in this checkout")


def _make_split(plan: Plan, out: Path, split: str, num: int, log) -> int:
    if not _capabilities()["demos"]:
        raise _missing("diffdef_jax.data.demos.make_demos")
    from diffdef_jax.data import demos

    st, d = plan.settings["experiment"], plan.settings["demos"]
    what = "demos" if split == "train" else "unseen test contexts"
    log(f"[{split}] {st.task}: {num} {what} (backend {d.backend})")
    done = [0]

    def progress(k):
        done[0] += int(k)
        if done[0] == num or done[0] % max(1, num // 10) < int(k):
            log(f"[{split}] {done[0]}/{num}")

    _, manifest = demos.make_demos(out / split, st.task, num, split=split, seed=d.seed + st.seed,
                                   backend=d.backend, progress=progress, log=log)
    return int(manifest.num_records)


def _stage_demos(plan: Plan, out: Path, log) -> dict:
    """Training demos: ``demos.num_train`` (nested prefixes of one stream per seed)."""
    return {"num_train": _make_split(plan, out, "train", plan.settings["demos"].num_train, log)}


def _stage_test_set(plan: Plan, out: Path, log) -> dict:
    """Unseen test contexts with every mode's goal; shared by all experiments of a task."""
    return {"num_test": _make_split(plan, out, "test", plan.settings["demos"].num_test, log)}


def _stage_controller(plan: Plan, out: Path, log) -> dict:
    if not _capabilities()["controller"]:
        log("[controller] diffdef_jax.data.controller is not available: no DeformerNet is "
            "trained, the evaluation will measure goal quality only (open loop)")
        return {"available": False}
    from diffdef_jax.data import controller as cdata
    from diffdef_jax.data import store

    st, c = plan.settings["experiment"], plan.settings["controller"]
    log(f"[controller] {st.task}: {c.num_samples} random-action records (backend {c.backend})")
    cdata.build_controller_dataset(st.task, out / "data", num_samples=c.num_samples,
                                   seed=c.seed + st.seed, backend=c.backend, log=log)
    n = store.read_manifest(out / "data").num_records
    log(f"[controller] training DeformerNet on {n} records for {c.steps} steps")
    if _has("diffdef_jax.train.controller", "train_controller"):
        from diffdef_jax.train.controller import train_controller

        train_controller(st.task, out / "data", out / "ckpt", steps=c.steps,
                         batch_size=c.batch_size, learning_rate=c.learning_rate,
                         seed=c.seed + st.seed, checkpoint_every=c.checkpoint_every)
    else:  # the same, through the generic loop
        from diffdef_jax.models.deformernet import DeformerNet, deformernet_loss
        from diffdef_jax.train.loop import train

        arrays, _ = store.read_dataset(out / "data")
        model = DeformerNet(num_grippers=int(arrays["action"].shape[1]))
        train(model, deformernet_loss, cdata.training_arrays(arrays), steps=c.steps,
              batch_size=c.batch_size, workdir=str(out / "ckpt"), seed=c.seed + st.seed,
              lr_init=c.learning_rate, lr_final=c.learning_rate,
              checkpoint_every=c.checkpoint_every)
    return {"available": True, "num_samples": int(n), "steps": c.steps}


def _train_arrays(train_dir: Path, num_train: int) -> dict:
    from diffdef_jax.data import splits, store

    arrays, _ = store.read_dataset(train_dir, fields=["current", "context", "goal", "context_id"])
    arrays = splits.take_demos(arrays, min(num_train, len(arrays["current"])))
    return {k: arrays[k] for k in ("current", "context", "goal")}


def _check_terminal_offset(model, data: dict, log) -> float:
    """Log how far the schedule's x_T marginal sits from N(0, I) for these goals (a warning
    when the median exceeds 1 std: ``diffusion.schedule.terminal_offset``)."""
    from diffdef_jax import normalize as nz
    from diffdef_jax.diffusion.schedule import terminal_offset

    _, _, goal, _ = nz.normalize(data["current"], data["context"], data["goal"])
    off = float(np.median(terminal_offset(model.schedule, goal)))
    ab = float(np.asarray(model.schedule.alpha_bars)[-1])
    msg = (f"[goal_model] the noise schedule keeps sqrt(alpha_bar_T) = {np.sqrt(ab):.3f} of "
           f"the goal at t = T: its x_T sits {off:.1f} std from the sampler's N(0, I) start "
           "(median over the demos)")
    if off > 1.0:
        msg += ("; WARNING: samples will fall short of goals this far from the current cloud "
                "(raise DiffDef.beta_T or num_steps so alpha_bar_T is near 0)")
    log(msg)
    return off


def _stage_goal_model(plan: Plan, out: Path, log) -> dict:
    from diffdef_jax.train.loop import train

    st, g = plan.settings["experiment"], plan.settings["goal_training"]
    data = _train_arrays(plan.stages["demos"].directory / "train",
                         plan.settings["demos"].num_train)
    steps = int(per_task(g.steps, st.task))
    if st.model == "diffdef":
        from diffdef_jax.models.diffdef import DiffDef, diffdef_loss

        model, loss = DiffDef(), diffdef_loss  # diffdef_loss normalises inside
        _check_terminal_offset(model, data, log)
    else:
        from diffdef_jax import normalize as nz
        from diffdef_jax.models.defgoalnet import DefGoalNet, defgoalnet_loss

        cur, ctx, goal, _ = nz.normalize(data["current"], data["context"], data["goal"])
        data = {"current": np.asarray(cur), "context": np.asarray(ctx), "goal": np.asarray(goal)}
        model = DefGoalNet(num_out_points=int(data["goal"].shape[1]))
        loss = defgoalnet_loss
    log(f"[goal_model] training {st.model} on {len(data['current'])} demos for {steps} steps")
    train(model, loss, data, steps=steps, batch_size=g.batch_size, workdir=str(out / "ckpt"),
          seed=st.seed, lr_init=g.learning_rate, lr_final=g.final_learning_rate,
          checkpoint_every=g.checkpoint_every)
    metrics = out / "ckpt" / "metrics.jsonl"
    last = {}
    if metrics.is_file():
        lines = [ln for ln in metrics.read_text().splitlines() if ln.strip()]
        if lines:
            last = json.loads(lines[-1])
    return {"model": st.model, "steps": steps, "num_demos": int(len(data["current"])),
            "final_loss": last.get("loss")}


LATENT_PRIORS = ("aggregate", "normal")


def _latent_bank(plan: Plan, model, log) -> tuple[np.ndarray, np.ndarray] | None:
    """DiffDef's latent bank from the experiment's training goals, or None for ``normal``."""
    ev = plan.settings["evaluation"]
    if ev.latent_prior not in LATENT_PRIORS:
        raise ValueError(f"evaluation.latent_prior must be one of {LATENT_PRIORS}, got "
                         f"{ev.latent_prior!r}")
    if ev.latent_prior == "normal":
        return None
    from diffdef_jax.sampling import latent_bank

    data = _train_arrays(plan.stages["demos"].directory / "train",
                         plan.settings["demos"].num_train)
    bank = latent_bank(model, data["current"], data["context"], data["goal"])
    log(f"[evaluate] latent prior: the posteriors of {len(bank[0])} training goals")
    return bank


def _predict_goals(plan: Plan, model, test: dict, key, log, bank=None) -> np.ndarray:
    """Goals (C, S, N, 3) for each test context: DiffDef samples, or DefGoalNet's one goal.
    ``bank``: DiffDef's latent bank (``sampling.latent_bank``), None for ``N(0, I)``."""
    import jax

    st, ev = plan.settings["experiment"], plan.settings["evaluation"]
    cur, ctx = test["current"], test["context"]
    out = []
    for i in range(0, len(cur), ev.batch_size):
        sl = slice(i, i + ev.batch_size)
        if st.model == "diffdef":
            from diffdef_jax.sampling import sample_goals

            z = ev.z_scale if ev.z_scale is not None else (1.0 if st.task == "retraction" else 0.1)
            steps = ev.sampler_steps if ev.sampler == "ddim" else None
            g = sample_goals(model, jax.random.fold_in(key, i), cur[sl], ctx[sl],
                             num_samples=ev.num_samples, sampler=ev.sampler, steps=steps,
                             z_scale=z, latent_bank=bank)
            out.append(np.asarray(g, np.float32))
        else:
            from diffdef_jax.models.defgoalnet import predict_goal

            out.append(np.asarray(predict_goal(model, cur[sl], ctx[sl]))[:, None])
        log(f"[evaluate] goals for {min(i + ev.batch_size, len(cur))}/{len(cur)} contexts")
    return np.concatenate(out)


def _goal_metrics(samples: np.ndarray, gt: np.ndarray, mode_values: np.ndarray) -> dict:
    """Per-context metrics of the predicted goals against every mode's ground truth."""
    import jax
    import jax.numpy as jnp

    from diffdef_jax.eval.metrics import chamfer, mode_commitment

    d = np.asarray(jax.jit(jax.vmap(lambda s, m: chamfer(s[:, None], m[None])))(
        jnp.asarray(samples), jnp.asarray(gt)))  # (C, S, K)
    nearest = d.argmin(-1)  # (C, S)
    k = gt.shape[1]
    shares = (nearest[..., None] == np.arange(k)).mean(1)  # (C, K)
    return {
        "goal_chamfer": d[:, 0].min(-1),  # the servoed goal is sample 0
        "goal_mode": d[:, 0].argmin(-1).astype(np.int32),
        "sample_chamfer": d.min(-1),
        "mode_shares": shares,
        "sample_mode_values": np.take_along_axis(mode_values, nearest, axis=1),
        "nearest": nearest.astype(np.int32),
        "sample_commitment": mode_commitment(samples, gt).astype(np.float32),  # (C, S)
    }


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    atomic.write_bytes(path, buf.getvalue())


def _stage_evaluate(plan: Plan, out: Path, log) -> dict:
    import jax

    from diffdef_jax.data import store
    from diffdef_jax.eval.metrics import chamfer
    from diffdef_jax.sampling import load_model

    st, ev = plan.settings["experiment"], plan.settings["evaluation"]
    test, _ = store.read_dataset(plan.stages["test_set"].directory / "test")
    c = min(ev.num_contexts, len(test["current"]))
    test = {k: v[:c] for k, v in test.items()}
    key = jax.random.fold_in(jax.random.key(st.seed), 0xE7A1)
    model = load_model(plan.stages["goal_model"].directory / "ckpt")
    bank = _latent_bank(plan, model, log) if st.model == "diffdef" else None
    if bank is not None:
        _write_npz(out / "latent_bank.npz", {"mu": bank[0], "logvar": bank[1]})
    samples = _predict_goals(plan, model, test, key, log, bank)  # (C, S, N, 3)
    gm = _goal_metrics(samples, test["goals"], test["mode_values"])
    res: dict[str, np.ndarray] = {
        "context_id": test["context_id"],
        "unstable": np.zeros(c, bool),
        "goal_chamfer": gm["goal_chamfer"],
        "goal_mode": gm["goal_mode"],
        "sample_commitment": gm["sample_commitment"],
    }
    if st.model == "diffdef":
        res["mode_shares"] = gm["mode_shares"]
        res["sample_mode_values"] = gm["sample_mode_values"]
        res["sample_chamfer"] = gm["sample_chamfer"]
    cmarker = read_marker(plan.stages["controller"].directory) or {}
    closed = _capabilities()["servo"] and cmarker.get("summary", {}).get("available", False)
    if closed:
        from diffdef_jax.eval import servo
        from diffdef_jax.sampling import load_model

        controller = load_model(plan.stages["controller"].directory / "ckpt")
        max_plans = ev.max_plans or (6 if st.task == "retraction" else 10)
        sv = servo.evaluate_closed_loop(
            st.task, controller, test, samples[:, 0], max_plans=max_plans, backend=ev.backend,
            key=jax.random.fold_in(key, 1), save_trajectory=ev.save_frames, log=log,
            batch_size=ev.batch_size)
        unstable = np.asarray(sv["unstable"], bool)
        final = np.asarray(sv["final_cloud"], np.float32)
        fc = np.asarray(jax.vmap(lambda f, m: chamfer(f[None], m).min())(final, test["goals"]))
        res.update(
            unstable=unstable,
            tool_contact=np.asarray(sv["tool_contact"], bool) if st.task == "retraction"
            else np.zeros(c, bool),
            task_fraction=np.where(unstable, np.nan, np.asarray(sv["task_fraction"], float)),
            final_chamfer=np.where(unstable, np.nan, fc),
            num_plans=np.asarray(sv["num_plans"], np.int32),
        )
        if sv.get("trajectory") is not None:
            atomic.write_npy(out / "servo_particles.npy", np.asarray(sv["trajectory"], np.float32))
    else:
        log("[evaluate] closed-loop servo unavailable (needs diffdef_jax.eval.servo and a "
            "trained controller): goal quality only")
    _write_npz(out / "results.npz", res)
    e = min(ev.num_goal_examples, c)
    _write_npz(out / "goal_examples.npz", {
        "current": test["current"][:e], "context": test["context"][:e], "predicted": samples[:e],
        "predicted_mode": gm["nearest"][:e], "gt_goals": test["goals"][:e]})
    atomic.write_json(out / "meta.json", {
        "task": st.task, "model": st.model, "num_contexts": int(c), "closed_loop": bool(closed),
        "num_samples": int(samples.shape[1]), "sampler": ev.sampler,
        "latent_prior": ev.latent_prior if st.model == "diffdef" else None})
    return {"num_contexts": int(c), "closed_loop": bool(closed),
            "goal_chamfer_mean": float(np.mean(res["goal_chamfer"]))}


def stage_status(
    experiment: str,
    preset: str | None = config_lib.DEFAULT_PRESET,
    bindings: Iterable[str] | str | None = (),
    workdir: str | Path = "runs",
    *,
    name: str | None = None,
) -> dict[str, dict]:
    """Each stage's directory, key and state ("finished", "unfinished", "stale", "missing")
    for the composed experiment, without running anything."""
    plan = make_plan(config_lib.compose(experiment, preset, bindings), workdir, name)
    out = {}
    for s, sp in plan.stages.items():
        marker = read_marker(sp.directory)
        if marker and marker.get("key") == sp.key:
            state = "finished"
        elif (sp.directory / STARTED).exists() and not marker:
            try:
                same = json.loads((sp.directory / STARTED).read_text()).get("key") == sp.key
            except (json.JSONDecodeError, OSError):
                same = False
            state = "unfinished" if same else "stale"
        elif sp.directory.exists():
            state = "stale"
        else:
            state = "missing"
        out[s] = {"dir": str(sp.directory), "key": sp.key, "state": state}
    return out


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
    report.write_sweep(task, rows, out)
    return out
