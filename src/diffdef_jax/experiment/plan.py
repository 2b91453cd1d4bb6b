"""The experiment plan: its stages, their directories and their cache keys.

Stages (``STAGES``) run in order; each reads the previous stages' output directories:

- ``demos``      -> ``runs/data/<task>-train<N>-<hash>/train``: N expert demonstrations.
- ``test_set``   -> ``runs/data/<task>-test-<hash>/test``: the unseen test contexts with every
                    mode's goal; its key leaves out ``demos.num_train``, so every experiment of
                    a task shares it.
- ``controller`` -> ``runs/controllers/<task>-<hash>/``: random-action controller data and the
                    trained DeformerNet; keyed by the scene and the controller only, so every
                    experiment of a task reuses it.
- ``goal_model`` -> ``runs/EXP/goal_model/``: DiffDef or DefGoalNet trained on the demos; a
                    finished one of another run in the workdir with the same key and inputs
                    is copied instead of trained (``run.COPIED_STAGES``), so runs that differ
                    in evaluation settings only train once.
- ``evaluate``   -> ``runs/EXP/eval/``: the goal model's goals for the ``evaluation.split``
                    contexts and the closed loop servoed to them.
- ``ceiling``    -> ``runs/ceilings/<task>-<split>-<hash>/``: the controller's ceiling
                    (``eval.ceiling``): the same contexts servoed to their demonstrated goals
                    (``demonstrated/``) and to the average of their modes
                    (``demonstrated_average/``); it reads no goal model (its key leaves out
                    ``experiment.model`` and the goal-sampling settings), so every experiment
                    of a task with the same controller, contexts and servo shares it.
- ``report``     -> ``runs/EXP/report/``: summary.json/md (the model beside the ceiling's
                    rows) and figures.

With ``evaluation.closed_loop = False`` (goal quality only) the plan skips ``controller`` and
``ceiling`` (``Plan.skipped``): the evaluation draws and scores the goals without a controller,
its key reads no servo setting and no controller key, and the report has no ceiling rows.

A stage's key hashes the resolved parameters (gin bindings over the code's defaults) of the
configurables its code reads, declared here in ``STAGE_CONFIGURABLES`` as the objects
themselves (the simulating stages add the experiment's task's own and the goal-model stage the
experiment's model's own: ``stage_configurables``, so a packaging setting never re-keys a
retraction stage, nor a DiffDef setting a DefGoalNet stage), plus its upstream stages' keys and
its ``VERSIONS`` entry.
``tests/test_config.py`` fails when any configurable bound by a config file belongs to no stage,
so a new or renamed configurable cannot silently drop out of a key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import inspect
import os
import platform
import shlex
from pathlib import Path

import gin

from diffdef_jax import config as config_lib
from diffdef_jax.data.controller import ControllerDataConfig, generate_controller_data
from diffdef_jax.data.demos import DemoConfig, generate_demos
from diffdef_jax.eval.report import write_report
from diffdef_jax.eval.servo import ServoConfig, evaluate_closed_loop
from diffdef_jax.experiment import settings as settings_lib
from diffdef_jax.experiment.runner import check_stage
from diffdef_jax.models import registry
from diffdef_jax.models.deformernet import DeformerNet, deformernet_loss
from diffdef_jax.parallel import make_mesh
from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.camera import CameraParams
from diffdef_jax.sim.experts import expert_type
from diffdef_jax.sim.observe import ObsConfig
from diffdef_jax.sim.scene import PhysicsConfig
from diffdef_jax.train.controller import train_controller
from diffdef_jax.train.loop import train
from diffdef_jax.train.state import make_optimizer

STAGES = ("demos", "test_set", "controller", "goal_model", "evaluate", "ceiling", "report")
UPSTREAM = {
    "demos": (),
    "test_set": (),
    "controller": (),
    "goal_model": ("demos",),
    "evaluate": ("test_set", "controller", "goal_model"),
    "ceiling": ("test_set", "controller"),
    "report": ("evaluate", "ceiling"),
}
#: Open loop (``evaluation.closed_loop = False``: goal quality only): no controller and no
#: ceiling stage run (``OPEN_LOOP_SKIPPED``), and the evaluation and the report read neither.
OPEN_LOOP_SKIPPED = ("controller", "ceiling")
OPEN_LOOP_UPSTREAM = {**UPSTREAM, "evaluate": ("test_set", "goal_model"),
                      "report": ("evaluate",)}
#: Bump a stage's version when its code changes what it writes.
VERSIONS = {"demos": 1, "test_set": 1, "controller": 1, "goal_model": 1, "evaluate": 5,
            "ceiling": 1, "report": 5}

#: What every task's scene and observation read (every simulating stage); the task's own
#: configurables (``Task.configurables`` and its expert) join them per task
#: (``stage_configurables``).
SCENE = (PhysicsConfig, CameraParams, ObsConfig, Simulator)
_TRAINING = (train, make_optimizer, make_mesh)
_DEMOS = SCENE + (DemoConfig, generate_demos, settings_lib.DemoSettings)
#: The task- and model-independent configurables each stage's code reads.
STAGE_CONFIGURABLES = {
    "demos": _DEMOS,
    "test_set": _DEMOS,
    "controller": SCENE + _TRAINING + (ControllerDataConfig, generate_controller_data,
                                       train_controller, DeformerNet, deformernet_loss,
                                       settings_lib.ControllerSettings),
    "goal_model": _TRAINING + (settings_lib.GoalTrainingSettings,),
    "evaluate": (ServoConfig, evaluate_closed_loop, settings_lib.EvalSettings),
    "ceiling": (ServoConfig, evaluate_closed_loop, settings_lib.EvalSettings, ObsConfig),
    "report": (write_report,),
}
#: The stages that simulate the task's scene, which read its own configurables too.
SIMULATING = ("demos", "test_set", "controller")
#: The simulating stages that run the task's expert (the controller's data are random motions:
#: an expert setting does not re-key the controller).
DEMONSTRATING = ("demos", "test_set")
#: The stage that trains the goal model, which reads the model's own configurables too
#: (``registry.GoalModel.configurables``).
MODEL_STAGE = "goal_model"


def task_configurables(task) -> tuple:
    """The configurables of ``task`` (a name or a Task) that its simulating stages read: its
    scene config, ranges and context sampler (``Task.configurables``) and its expert (read by
    the ``DEMONSTRATING`` stages only)."""
    t = tasks.get(task)
    return tuple(t.configurables) + (expert_type(t),)


def stage_configurables(task, model: str | None = None) -> dict[str, tuple]:
    """Each stage's configurables for an experiment of ``model`` on ``task``:
    ``STAGE_CONFIGURABLES`` plus, for the simulating stages, ``task_configurables(task)`` (the
    expert for the ``DEMONSTRATING`` stages only) and, for the goal-model stage, the model's own
    (``registry.GoalModel.configurables``; every registered model's where ``model`` is None).
    Another task's or model's settings enter no key."""
    *own, expert = task_configurables(task)
    models = registry.names() if model is None else (model,)
    model_objs = tuple(o for m in models for o in registry.get(m).configurables)
    out = {}
    for s, objs in STAGE_CONFIGURABLES.items():
        out[s] = (objs + (tuple(own) if s in SIMULATING else ())
                  + ((expert,) if s in DEMONSTRATING else ()) + (model_objs if s == MODEL_STAGE
                                                                 else ()))
    return out


#: Read by the plan itself: the task and the seed enter every key, the model the goal model's
#: and the evaluation's.
PLAN_CONFIGURABLES = (settings_lib.ExperimentSettings,)
#: The ceiling servoes the demonstrated goals: the settings of the goal model's goals (how
#: many are sampled, how, which one is servoed, what is saved of them) key the evaluation only.
_GOAL_SAMPLING = frozenset(f"EvalSettings.{f}" for f in (
    "num_samples", "sampler", "sampler_steps", "z_scale", "latent_prior", "num_goal_examples",
    "save_frames", "goal_filter", "goal_filter_margin", "goal_filter_threshold"))
#: Parameters a stage does not depend on although its configurables have them
#: (``EvalSettings.closed_loop`` enters the evaluation's key as its own line, open loop only).
_EXCLUDED = {"demos": {"DemoSettings.num_test", "DemoSettings.num_validation"},
             "test_set": {"DemoSettings.num_train"},
             "evaluate": {"EvalSettings.closed_loop"},
             "ceiling": _GOAL_SAMPLING | {"EvalSettings.closed_loop"}}
#: The open-loop evaluation reads its settings but not the servo's.
_OPEN_LOOP_EVALUATE = (settings_lib.EvalSettings,)
_OPEN_LOOP_EXCLUDED = frozenset(f"EvalSettings.{f}" for f in (
    "closed_loop", "max_plans", "backend", "save_frames"))


def configurable_name(obj) -> str:
    """``module.qualname`` of a configurable (the rows of a stage's key text)."""
    fn = inspect.unwrap(obj)
    return f"{fn.__module__}.{fn.__qualname__}"


def _plain(value) -> bool:
    if isinstance(value, (int, float, str, bool, type(None))):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def _defaults(obj) -> dict:
    target = obj.__init__ if inspect.isclass(obj) else obj
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return {}
    out = {}
    for name, p in sig.parameters.items():
        if name == "self" or p.default is inspect.Parameter.empty:
            continue
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        out[name] = p.default if _plain(p.default) else f"<{type(p.default).__name__}>"
    return out


#: Settings that may be a dict task -> value (``settings.per_task``): a key holds the value of
#: the experiment's task, so one task's entry never re-keys the other's stages.
PER_TASK_PARAMS = frozenset(f"{cls.__name__}.{field}"
                            for _, cls, field in settings_lib.PER_TASK_FIELDS)


def configurables_text(objs, exclude=(), task: str | None = None) -> str:
    """Canonical text of the resolved parameters of ``objs``: one sorted line
    ``module.qualname.param = repr(value)`` per parameter, gin bindings (macros expanded) over
    the code's defaults (non-literal defaults appear as their type name). With ``task``, a
    per-task dict in ``PER_TASK_PARAMS`` appears as that task's entry."""
    rows: dict[str, str] = {}
    for obj in objs:
        name = configurable_name(obj)
        short = name.rsplit(".", 1)[-1]
        values = _defaults(obj) | gin.get_bindings(obj)
        for param, val in values.items():
            if f"{short}.{param}" in exclude:
                continue
            if (task is not None and f"{short}.{param}" in PER_TASK_PARAMS
                    and isinstance(val, dict) and task in val):
                val = val[task]
            rows[f"{name}.{param}"] = repr(val)
    return "".join(f"{k} = {rows[k]}\n" for k in sorted(rows))


def stage_key(name: str, config_text: str, upstream=(), version: int = 1) -> str:
    """Hash of the stage name, its version, its config text and its upstream stages' keys."""
    h = hashlib.sha256()
    h.update(f"stage={name}\nversion={version}\n".encode())
    up = dict(upstream)
    for k in sorted(up):
        h.update(f"upstream {k}={up[k]}\n".encode())
    h.update(config_text.encode())
    return h.hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class StagePlan:
    name: str
    directory: Path
    key: str
    config_text: str


@dataclasses.dataclass(frozen=True)
class Plan:
    """A composed experiment: names, directories and keys of its stages, and its settings.
    ``skipped``: the stages this experiment does not run (open loop: ``OPEN_LOOP_SKIPPED``);
    ``upstream``: each stage's upstream stages (``UPSTREAM``, or ``OPEN_LOOP_UPSTREAM``)."""

    name: str
    run_dir: Path
    workdir: Path
    resolved: config_lib.ResolvedConfig
    settings: dict
    stages: dict[str, StagePlan]
    skipped: tuple[str, ...] = ()
    upstream: dict = dataclasses.field(default_factory=lambda: dict(UPSTREAM))


def default_run_name(experiment: str, preset: str | None) -> str:
    """``EXP`` for the default preset, ``EXP-PRESET`` otherwise (so presets never collide)."""
    stem = Path(experiment).stem
    if preset in (None, config_lib.DEFAULT_PRESET):
        return stem
    return f"{stem}-{preset}"


def make_plan(resolved: config_lib.ResolvedConfig, workdir: str | Path = "runs",
              name: str | None = None) -> Plan:
    """Compute every stage's directory and key from the gin configuration now in effect."""
    workdir = Path(workdir)
    st = settings_lib.load_settings()
    task, model = st["experiment"].task, st["experiment"].model
    name = name or default_run_name(resolved.experiment or "experiment", resolved.preset)
    run_dir = workdir / name
    common = f"task = {task!r}\nseed = {st['experiment'].seed!r}\n"
    declared = stage_configurables(task, model)
    texts = {s: common + configurables_text(declared[s], _EXCLUDED.get(s, ()), task)
             for s in STAGES}
    closed = bool(st["evaluation"].closed_loop)
    if not closed:  # goal quality only: the evaluation reads no servo setting
        texts["evaluate"] = (common + configurables_text(_OPEN_LOOP_EVALUATE,
                                                         _OPEN_LOOP_EXCLUDED, task)
                             + "closed_loop = False\n")
    for s in ("goal_model", "evaluate"):
        texts[s] += f"model = {model!r}\n"
    upstream = dict(UPSTREAM if closed else OPEN_LOOP_UPSTREAM)
    keys: dict[str, str] = {}
    for s in STAGES:
        keys[s] = stage_key(s, texts[s], {u: keys[u] for u in upstream[s]}, VERSIONS[s])
    dirs = {
        "demos": workdir / "data" / f"{task}-train{st['demos'].num_train}-{keys['demos'][:10]}",
        "test_set": workdir / "data" / f"{task}-test-{keys['test_set'][:10]}",
        "controller": workdir / "controllers" / f"{task}-{keys['controller'][:10]}",
        "goal_model": run_dir / "goal_model",
        "evaluate": run_dir / "eval",
        "ceiling": (workdir / "ceilings"
                    / f"{task}-{st['evaluation'].split}-{keys['ceiling'][:10]}"),
        "report": run_dir / "report",
    }
    stages = {s: StagePlan(s, dirs[s], keys[s], texts[s]) for s in STAGES}
    return Plan(name, run_dir, workdir, resolved, st, stages,
                skipped=() if closed else OPEN_LOOP_SKIPPED, upstream=upstream)


def stage_status(experiment: str, preset: str | None = config_lib.DEFAULT_PRESET,
                 bindings=(), workdir: str | Path = "runs", *,
                 name: str | None = None, files=()) -> dict[str, dict]:
    """Each stage's directory, key, state and detail for the composed experiment, without
    running anything. States: "finished", "unfinished", "stale", "missing", "skipped" (a stage
    this experiment does not run), "modified" (a file differs from the stage's manifest:
    ``detail`` names it) and "outdated" (an upstream stage ran again since it finished, or is
    not finished now: it runs again). Every finished stage's files are hashed once."""
    plan = make_plan(config_lib.compose(experiment, preset, bindings, files=files), workdir,
                     name)
    for message in settings_lib.shadowed_bindings(plan.resolved.bindings):
        raise ValueError(message)  # what the run would refuse: not a plan of stale stages
    out: dict[str, dict] = {}
    digests: dict[str, str | None] = {}
    for s, sp in plan.stages.items():
        row = {"dir": str(sp.directory), "key": sp.key, "state": "skipped", "detail": None}
        if s not in plan.skipped:
            check = check_stage(s, sp.directory, sp.key,
                                {u: digests.get(u) for u in plan.upstream[s]})
            digests[s] = check.digest if check.state == "finished" else None
            row.update(state=check.state, detail=check.detail)
        out[s] = row
    return out


def git_commit() -> str | None:
    """The checked-out commit, read from ``.git`` (no subprocess: JAX threads and fork()); a
    ``.git`` file (a worktree or submodule) points to the real git directory."""
    git = config_lib.REPO_ROOT / ".git"
    try:
        if git.is_file():
            line = git.read_text().strip()
            if not line.startswith("gitdir: "):
                return None
            git = (config_lib.REPO_ROOT / line[len("gitdir: "):]).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        common = git / "commondir"  # a worktree shares refs with the main repository
        roots = [git] + ([(git / common.read_text().strip()).resolve()] if common.is_file()
                         else [])
        for root in roots:
            if (root / ref).is_file():
                return (root / ref).read_text().strip()
            packed = root / "packed-refs"
            if packed.is_file():
                for line in packed.read_text().splitlines():
                    if line.endswith(" " + ref):
                        return line.split()[0]
    except OSError:
        return None
    return None


#: The ISA extensions ``platform_info`` records (those XLA's CPU code generation selects on).
ISA_FLAGS = ("sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "bmi2", "avx512f", "avx512bw",
             "avx512vl", "avx512_vnni", "avx512_bf16", "amx_tile", "asimd", "sve", "sve2")


def cpu_identity(cpuinfo: str) -> dict:
    """CPU name, vendor, family, model, stepping and ISA flags (those of ``ISA_FLAGS`` present)
    from the text of ``/proc/cpuinfo`` (first processor; None where absent)."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor's block
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    return {"cpu": fields.get("model name"),
            "cpu_vendor": fields.get("vendor_id") or fields.get("CPU implementer"),
            "cpu_family": fields.get("cpu family") or fields.get("CPU architecture"),
            "cpu_model": fields.get("model") or fields.get("CPU part"),
            "cpu_stepping": fields.get("stepping") or fields.get("CPU revision"),
            "isa": [f for f in ISA_FLAGS if f in flags]}


def platform_info() -> dict:
    """What a run's numbers depend on beyond the code and the config: XLA's CPU code (and so
    the last bits of training and sampling) follows the processor's instruction set, and the
    closed loop amplifies those bits, so reports record the CPU (name, vendor, family, model,
    stepping, ISA flags) and the package versions."""
    try:
        ident = cpu_identity(Path("/proc/cpuinfo").read_text())
    except OSError:
        ident = cpu_identity("")
    versions = {}
    for dist in ("jax", "jaxlib", "flax", "numpy", "scipy", "mujoco", "mujoco-mjx", "optax"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    return {**ident, "cpu": ident["cpu"] or platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "versions": versions}


def command_line(plan: Plan) -> str:
    """The command that reproduces this run."""
    exp = plan.resolved.experiment or "?"
    parts = ["diffdef", "experiment", "--exp", exp]
    if plan.resolved.preset:
        parts += ["--preset", plan.resolved.preset]
    if plan.name != default_run_name(plan.resolved.experiment or "experiment",
                                     plan.resolved.preset):
        parts += ["--name", plan.name]
    for b in plan.resolved.bindings:
        parts += ["--gin_binding", b]
    return " ".join(shlex.quote(p) for p in parts)


def report_meta(plan: Plan) -> dict:
    """What the report states about the run: names, preset, hashes, command and commit."""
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
        "ceiling_dir": (None if "ceiling" in plan.skipped
                        else str(plan.stages["ceiling"].directory)),
        "ceiling_key": None if "ceiling" in plan.skipped else plan.stages["ceiling"].key,
        "git_commit": git_commit(),
        "platform": platform_info(),
    }
