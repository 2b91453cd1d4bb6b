"""The generic training loop: any NNX model, any ``loss_fn(model, batch, key) -> (loss, metrics)``.

``train`` puts the dataset arrays on the device once, compiles ONE jitted step
(:func:`diffdef_jax.train.state.make_train_step`), resumes from the newest checkpoint in
``workdir`` that verifies against its digest (newer corrupt ones are named and set aside), and
runs until ``steps`` steps are complete in total. Step ``s`` draws its batch and loss randomness
from ``fold_in(key(seed), s)`` only, so an interrupted and resumed run reproduces the
uninterrupted run exactly (same seed, same device). A resume must keep the settings the data
order and the optimiser depend on (:data:`RESUME_KEYS`: batch size, seed, learning rates, clip
norm, dataset size and shapes; another value is refused) and may only add steps (a workdir
already past ``steps`` is refused with :class:`TrainedPast`, its files untouched).

Time budget: inside ``with time_budget(seconds):`` (``diffdef experiment --time_limit``) every
``train`` checks the deadline after each step; once it has passed it saves a checkpoint of the
step reached and raises :class:`TimeLimitReached`, so the caller's stage stays unfinished and
the next run resumes from that checkpoint. ``check_deadline`` is the same test for callers
between stages.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import gin
import jax
import jax.numpy as jnp
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from diffdef_jax import locks
from diffdef_jax.atomic import write_json, write_text
from diffdef_jax.train.checkpoint import Checkpointer, write_model_spec
from diffdef_jax.train.logs import EventWriter, JsonlLogger
from diffdef_jax.train.state import (
    LossFn,
    create_state,
    dataset_size,
    lr_at,
    make_optimizer,
    make_train_step,
)


class TimeLimitReached(RuntimeError):
    """The time budget ran out; training (if any) saved a checkpoint. Run again to resume."""

    def __init__(self, where: str, step: int | None = None, steps: int | None = None):
        at = "" if step is None else f" at step {step}/{steps}"
        super().__init__(f"time limit reached in {where}{at}; run again to resume")
        self.where, self.step, self.steps = where, step, steps


_DEADLINE: list[float | None] = [None]  # the innermost time_budget's deadline (clock() time)


def clock() -> float:
    """The clock of the time budget (monotonic seconds; tests replace it)."""
    return time.monotonic()


@contextlib.contextmanager
def time_budget(seconds: float | None) -> Iterator[None]:
    """Within the block, ``train`` and ``check_deadline`` stop ``seconds`` from now (None: no
    limit). Nested budgets keep the earlier deadline."""
    prev = _DEADLINE[0]
    if seconds is not None:
        if seconds < 0:
            raise ValueError(f"time budget must be >= 0 seconds, got {seconds}")
        new = clock() + float(seconds)
        _DEADLINE[0] = new if prev is None else min(prev, new)
    try:
        yield
    finally:
        _DEADLINE[0] = prev


def deadline_passed() -> bool:
    return _DEADLINE[0] is not None and clock() >= _DEADLINE[0]


def check_deadline(where: str) -> None:
    """Raise :class:`TimeLimitReached` if the current time budget has run out."""
    if deadline_passed():
        raise TimeLimitReached(where)


TRAIN_CONFIG = "train_config.json"
#: ``train_config.json`` entries a resumed run must share with the run it continues (another
#: value would train the rest of the steps differently while the file records only the new
#: one). ``steps`` may grow: the earlier plan is then kept under ``"resumed"``.
RESUME_KEYS = ("batch_size", "seed", "lr_init", "lr_final", "clip_norm", "dataset_size",
               "data_shapes")


class TrainedPast(ValueError):
    """The work directory's checkpoints are already past the requested number of steps."""


def read_train_config(workdir) -> dict | None:
    """``<workdir>/train_config.json`` as a dict, or None when it is absent or unreadable."""
    try:
        cfg = json.loads((Path(workdir) / TRAIN_CONFIG).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) else None


def _same(a, b) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def check_resume(workdir, old: dict | None, new: dict, start: int) -> None:
    """Refuse to resume a work directory at step ``start`` with settings ``new`` (the keys of
    ``train_config.json``; any subset) unlike those it was trained with (``old``, its
    ``train_config.json``; None: nothing recorded, nothing to compare), or with ``steps`` below
    ``start`` (:class:`TrainedPast`). One-line ValueError; nothing is written."""
    steps = new.get("steps")
    if steps is not None and start > steps:
        raise TrainedPast(
            f"training workdir {workdir} is already at step {start}, past the {steps} steps "
            f"asked for: nothing was changed (continue it with steps >= {start}, or train "
            f"{steps} steps in a new workdir)")
    if not old:
        return
    for key in RESUME_KEYS:
        if key in old and key in new and not _same(old[key], new[key]):
            raise ValueError(
                f"training workdir {workdir}: resuming at step {start} with {key} = "
                f"{new[key]!r}, but it was trained with {key} = {old[key]!r} ({TRAIN_CONFIG}): "
                "resume with the same settings, or train in a new workdir")


def _with_segments(old: dict | None, new: dict, start: int) -> dict:
    """``new`` with the earlier plans of a resumed run: ``"resumed"`` lists, for each resume
    that changed the number of steps, the step it resumed at and the steps / lr decay planned
    before (a fresh run has no such entry)."""
    if not old or start == 0:
        return new
    segments = list(old.get("resumed", []))
    if old.get("steps") != new["steps"] or old.get("lr_decay_steps") != new["lr_decay_steps"]:
        segments.append({"at_step": start, "steps": old.get("steps"),
                         "lr_decay_steps": old.get("lr_decay_steps")})
    return {**new, "resumed": segments} if segments else new


@gin.configurable(module="diffdef_jax.train", denylist=["model", "loss_fn", "data"])
def train(
    model: nnx.Module,
    loss_fn: LossFn,
    data: dict,
    steps: int = 20_000,
    batch_size: int = 256,
    workdir: str | None = None,
    seed: int = 0,
    *,
    lr_init: float = 2e-3,
    lr_final: float = 1e-4,
    lr_decay_steps: int | None = None,
    clip_norm: float = 10.0,
    checkpoint_every: int = 1000,
    max_to_keep: int = 3,
    log_every: int = 50,
    progress: bool = True,
    tensorboard: bool = True,
    mesh: Mesh | None = None,
):
    """Train ``model`` in place and return it.

    ``data``: dict of arrays sharing the leading (example) axis; ``loss_fn`` gets a dict of the
    same keys with ``batch_size`` rows. The lr decays linearly ``lr_init → lr_final`` over
    ``lr_decay_steps`` (default ``steps``). With ``workdir``: orbax checkpoints every
    ``checkpoint_every`` steps and at the end, ``metrics.jsonl`` and TensorBoard scalars every
    ``log_every`` steps, ``model_config.json`` / ``train_config.json`` / ``config.gin``; the
    workdir is locked for the run (``diffdef_jax.locks``: a concurrent second run raises
    ``LockHeld`` naming the first). Resuming checks the checkpoint against the request first
    (:func:`check_resume`): a workdir already past ``steps`` raises :class:`TrainedPast`, and
    another batch size, seed, learning rate, clip norm or dataset a ValueError, both before
    anything is written; a resume to more steps keeps the earlier plan in
    ``train_config.json`` (``"resumed"``).
    With a 1-D device ``mesh`` (``diffdef_jax.parallel.make_mesh``; in gin:
    ``import diffdef_jax.parallel`` then ``train.mesh = @diffdef_jax.parallel.make_mesh()``)
    each batch is split over its devices and
    the dataset, parameters and optimiser state are replicated (data parallelism, same results
    up to float reduction order); ``batch_size`` must then be a multiple of the device count.
    Inside a :func:`time_budget` that runs out before ``steps``, the state reached is saved (with
    ``workdir``) and :class:`TimeLimitReached` is raised; the model is then not updated.
    """
    n = dataset_size(data)
    if steps < 0 or batch_size < 1:
        raise ValueError(f"need steps >= 0 and batch_size >= 1, got {steps}, {batch_size}")
    if checkpoint_every < 1 or log_every < 1:
        raise ValueError("checkpoint_every and log_every must be >= 1")
    decay = int(lr_decay_steps or max(steps, 1))
    data = {k: jnp.asarray(v) for k, v in data.items()}
    tx = make_optimizer(decay, lr_init=lr_init, lr_final=lr_final, clip_norm=clip_norm)
    graphdef, state = create_state(model, tx)
    step_fn = make_train_step(graphdef, loss_fn, tx, batch_size, mesh=mesh)
    base_key = jax.random.key(seed)

    with contextlib.ExitStack() as held:
        if workdir is not None:  # one run per workdir: a second one gets locks.LockHeld
            held.enter_context(locks.dir_lock(workdir, "training workdir"))
        ck = jsonl = tb = None
        start = 0
        if workdir is not None:
            wd = Path(workdir)
            wd.mkdir(parents=True, exist_ok=True)
            write_model_spec(wd, model)
            config = dict(
                steps=steps, batch_size=batch_size, seed=seed, lr_init=lr_init, lr_final=lr_final,
                lr_decay_steps=decay, clip_norm=clip_norm, dataset_size=n,
                data_shapes={k: list(v.shape) for k, v in data.items()},
                **({} if mesh is None else {"data_parallel_devices": int(mesh.size)}))
            old = read_train_config(wd)
            ck = Checkpointer(wd, max_to_keep=max_to_keep)
            try:
                restored, _ = ck.restore_latest_valid(state)  # skips (names) corrupt newer steps
                if restored is not None:
                    start = int(restored.step)
                    check_resume(wd, old, config, start)  # nothing written yet if it refuses
                    state = restored
            except BaseException:
                ck.close()
                raise
            config = _with_segments(old, config, start)
            if old is None or not _same(config, old):
                write_json(wd / TRAIN_CONFIG, config)
            write_text(wd / "config.gin", gin.config_str())
            jsonl = JsonlLogger(wd / "metrics.jsonl")
            jsonl.truncate_after(start)
            if tensorboard and start < steps:
                tb = EventWriter(wd / "tb")
        if mesh is not None:
            to_mesh = NamedSharding(mesh, P())
            state, data, base_key = jax.device_put((state, data, base_key), to_mesh)

        bar = tqdm(total=steps, initial=start, disable=not progress, dynamic_ncols=True,
                   desc="train")
        t_last, s_last = time.perf_counter(), start
        stopped = None
        try:
            for s in range(start, steps):
                state, metrics = step_fn(state, data, base_key)
                done = s + 1
                if done % log_every == 0 or done == steps:
                    m = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    now = time.perf_counter()
                    rate = (done - s_last) / max(now - t_last, 1e-9)
                    t_last, s_last = now, done
                    m.update(lr=lr_at(s, decay, lr_init, lr_final), steps_per_s=rate)
                    if not math.isfinite(m["loss"]):
                        raise FloatingPointError(f"loss is {m['loss']} at step {done}")
                    bar.set_postfix(loss=f"{m['loss']:.4f}", steps_s=f"{rate:.1f}")
                    if jsonl is not None:
                        jsonl.log({"step": done, "time": time.time(), **m})
                    if tb is not None:
                        tb.scalars(done, m)
                bar.update(1)
                saved = ck is not None and (done % checkpoint_every == 0 or done == steps)
                if saved:
                    ck.save(state)
                if done < steps and deadline_passed():
                    if ck is not None and not saved:
                        ck.save(state)
                    stopped = done
                    break
        finally:
            bar.close()
            if tb is not None:
                tb.close()
            if ck is not None:
                ck.close()
        if stopped is not None:
            raise TimeLimitReached(f"training ({workdir or 'no workdir'})", stopped, steps)
        if workdir is not None:
            write_text(Path(workdir) / "operative_config.gin", gin.operative_config_str())
        nnx.update(model, state.params, state.rest)
        return model
