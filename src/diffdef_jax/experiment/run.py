"""``run_experiment``: compose an experiment's config, save it, and run its stages in order."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from diffdef_jax import atomic, locks, validate
from diffdef_jax import config as config_lib
from diffdef_jax.experiment import manifest
from diffdef_jax.experiment.plan import STAGES, Plan, make_plan
from diffdef_jax.experiment.runner import StageResult, read_marker, run_stage
from diffdef_jax.experiment.settings import shadowed_bindings
from diffdef_jax.experiment.stages import STAGE_FUNCTIONS

__all__ = ["run_experiment", "shadowed_bindings", "verify_finished"]


#: Stages kept per run (``runs/EXP/...``) whose finished copy in another run of the workdir is
#: reused when its key and inputs match: a sweep over evaluation settings trains its goal model
#: once.
COPIED_STAGES = ("goal_model",)


def _donors(plan: Plan, stage: str) -> list[Path]:
    """The same stage's directories in the workdir's other runs (``COPIED_STAGES`` only;
    ``runner.run_stage`` keeps those finished with the same key and inputs)."""
    if stage not in COPIED_STAGES:
        return []
    rel = plan.stages[stage].directory.relative_to(plan.run_dir)
    return [d / rel for d in sorted(Path(plan.workdir).iterdir()) if d != plan.run_dir]


def verify_finished(plan: Plan, names: Iterable[str], forced: Iterable[str] = ()
                    ) -> dict[str, str | None]:
    """Check every finished stage of ``names`` that a run would reuse (its marker holds the
    plan's key; not skipped, not forced) against its manifest; ``{directory: digest}``.
    ``manifest.StageModified`` (one line naming the file) before anything is cleared or run."""
    out: dict[str, str | None] = {}
    for s in names:
        sp = plan.stages[s]
        if s in plan.skipped or s in set(forced):
            continue
        marker = read_marker(sp.directory)
        if marker and marker.get("key") == sp.key:
            out[str(sp.directory)] = manifest.verify(s, sp.directory, marker)
    return out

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
    files: Sequence[str | Path] = (),
    show_config: bool = False,
) -> dict[str, StageResult]:
    """Compose the experiment's config, print it, save it, and run its stages in order.

    ``until`` stops after that stage (upstream stages are reused or run as needed); ``force``
    names stages to recompute even if finished (their downstream stages are recomputed too).
    The plan's skipped stages (``Plan.skipped``: open loop) are not run and not returned.
    ``impls`` replaces stage implementations (``fn(plan, out_dir, log) -> summary``), for tests
    and extensions. The whole plan is validated (``validate.validate_plan``) and every finished
    stage it would reuse is checked against its manifest (:func:`verify_finished`) before any
    stage is cleared or started; a stage whose upstream stage ran again since it finished runs
    again.
    ``files``: extra gin files, parsed after the experiment's and before ``bindings``. The
    resolved config goes to ``RUN_DIR/config.gin`` (and, with ``show_config``, to ``log`` too);
    ``log`` gets its path and the bindings.
    """
    resolved = config_lib.compose(experiment, preset, bindings, files=files)
    plan = make_plan(resolved, workdir, name)
    for f in force:
        if f not in STAGES:
            raise ValueError(f"--force: unknown stage {f!r} (stages: {', '.join(STAGES)})")
    if until is not None and until not in STAGES:
        raise ValueError(f"unknown stage {until!r} (stages: {', '.join(STAGES)})")
    validate.validate_plan(plan)  # types, ranges, models, paths: before any stage is touched
    log(f"experiment {plan.name}: preset {preset}, config hash {resolved.hash}")
    if resolved.bindings:
        log("bindings: " + "; ".join(resolved.bindings))
    if show_config:
        log(resolved.header() + resolved.text)
    names = STAGES if until is None else STAGES[: STAGES.index(until) + 1]
    forced = set(force)
    for s in STAGES:  # forcing a stage forces everything downstream of it
        if any(u in forced for u in plan.upstream[s]):
            forced.add(s)
    # the whole run holds its run directory (config.gin, plan.json, its own stages): a second
    # run of the same name exits at once (locks.LockHeld) before writing anything
    with locks.dir_lock(plan.run_dir, f"experiment {plan.name}"):
        verified = verify_finished(plan, names, forced)
        plan.run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_text(plan.run_dir / "config.gin", resolved.header() + resolved.text)
        log(f"config: {plan.run_dir / 'config.gin'}")
        atomic.write_json(
            plan.run_dir / "plan.json",
            {
                "experiment": plan.name,
                "exp": resolved.experiment,
                "preset": preset,
                "config_hash": resolved.hash,
                "bindings": list(resolved.bindings),
                "files": list(resolved.files),
                "stages": {s: {"dir": str(p.directory), "key": p.key}
                           for s, p in plan.stages.items()},
            },
        )
        fns = dict(STAGE_FUNCTIONS) | dict(impls or {})
        results: dict[str, StageResult] = {}
        ran: set[str] = set()
        for i, s in enumerate(names):
            sp = plan.stages[s]
            if s in plan.skipped:
                log(f"== stage {i + 1}/{len(names)}: {s} skipped (evaluation.closed_loop = "
                    "False: goal quality only)")
                continue
            log(f"== stage {i + 1}/{len(names)}: {s}")
            ups = plan.upstream[s]
            results[s] = r = run_stage(
                s,
                sp.directory,
                sp.key,
                lambda out, s=s: fns[s](plan, out, log),
                config_text=sp.config_text,
                force=s in forced,
                inputs={u: results[u].digest for u in ups},
                upstream_ran=ran & set(ups),
                verified=verified,
                donors=_donors(plan, s),
                log=log,
            )
            if not r.reused:
                ran.add(s)
    return results
