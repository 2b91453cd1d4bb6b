"""Orbax checkpoints of a :class:`~diffdef_jax.train.state.TrainState`, and model rebuild.

Layout of a work directory::

    W/model_config.json   {"class": "pkg.module.Class", "config": {...constructor kwargs}}
    W/train_config.json   steps, batch size, optimiser settings, seed
    W/config.gin          the gin config in force when training started (gin.config_str())
    W/checkpoints/<step>/ orbax checkpoints (StandardSave of a flat {name: array} dict)
    W/metrics.jsonl, W/tb/ logs (see diffdef_jax.train.logs)

The state is saved as a flat dict keyed by the pytree path of every leaf, which keeps orbax
independent of NNX/optax container types; restoring maps the arrays back onto a template
state built from the same model and optimiser, and fails with ValueError on any mismatch.
"""

from __future__ import annotations

import importlib
import json
import os
import re
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from diffdef_jax.atomic import write_json
from diffdef_jax.train.state import TrainState, create_state, make_optimizer

MODEL_CONFIG = "model_config.json"
CKPT_DIR = "checkpoints"


def _key_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def flatten_state(tree) -> dict[str, jax.Array]:
    """``{path name: leaf}``; names use ``[A-Za-z0-9_]`` and ``__`` between path entries."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "__".join(re.sub(r"[^A-Za-z0-9_]", "_", _key_name(e)) for e in path)
        if name in flat:
            raise ValueError(f"checkpoint: two leaves share the name {name!r}")
        flat[name] = leaf
    return flat


def unflatten_like(template, flat: dict):
    names = list(flatten_state(template))
    missing = [n for n in names if n not in flat]
    extra = [n for n in flat if n not in set(names)]
    if missing or extra:
        raise ValueError(f"checkpoint does not match the model: missing {missing[:5]}, "
                         f"unexpected {extra[:5]}")
    treedef = jax.tree.structure(template)
    return jax.tree.unflatten(treedef, [flat[n] for n in names])


class Checkpointer:
    """Periodic orbax saves (synchronous) under ``<workdir>/checkpoints`` with ``max_to_keep``."""

    def __init__(self, workdir: str | os.PathLike, max_to_keep: int = 3, create: bool = True):
        self.directory = Path(workdir).absolute() / CKPT_DIR
        if not create and not self.directory.is_dir():
            raise ValueError(f"no checkpoints in {Path(workdir)} (missing {self.directory})")
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=create, enable_async_checkpointing=False),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, state: TrainState) -> int:
        step = int(jax.device_get(state.step))
        if step in self.manager.all_steps():
            return step
        self.manager.save(step, args=ocp.args.StandardSave(flatten_state(state)), force=True)
        self.manager.wait_until_finished()
        return step

    def restore(self, template: TrainState, step: int | None = None) -> TrainState:
        """Restore ``step`` (default the latest) onto the structure of ``template``."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise ValueError(f"no checkpoint found in {self.directory}")
        steps = sorted(self.manager.all_steps())
        if step not in steps:
            raise ValueError(f"no checkpoint of step {step!r} in {self.directory} "
                             f"(saved steps: {steps})")
        abstract = {k: jax.ShapeDtypeStruct(np.shape(v), v.dtype)
                    for k, v in flatten_state(template).items()}
        try:
            flat = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises many types for unreadable data
            detail = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            raise ValueError(f"cannot restore checkpoint {step} from {self.directory} (corrupt "
                             f"or of another model): {type(e).__name__}: {detail}") from None
        return unflatten_like(template, dict(flat))

    def close(self) -> None:
        self.manager.close()


def model_spec(model) -> dict | None:
    """``{"class": import path, "config": kwargs}`` if the model has a ``config`` dict."""
    cfg = getattr(model, "config", None)
    if not isinstance(cfg, dict):
        return None
    cls = type(model)
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "config": cfg}


def _jsonable(spec):
    return json.loads(json.dumps(spec, default=list))


def write_model_spec(workdir: str | os.PathLike, model) -> None:
    """Write ``model_config.json``; ValueError if one exists and describes another model."""
    spec = model_spec(model)
    if spec is None:
        return
    path = Path(workdir) / MODEL_CONFIG
    if path.exists():
        old = json.loads(path.read_text())
        if old != _jsonable(spec):
            raise ValueError(f"{path} describes a different model than the one being trained "
                             f"(saved {old}, now {_jsonable(spec)}); use a new workdir")
        return
    write_json(path, spec)


def build_model(workdir: str | os.PathLike):
    """Construct (untrained) the model described by ``<workdir>/model_config.json``."""
    path = Path(workdir) / MODEL_CONFIG
    if not path.exists():
        raise ValueError(f"{workdir}: not a training work directory (missing {MODEL_CONFIG})")
    from flax import nnx

    try:
        spec = json.loads(path.read_text())
        modname, _, clsname = spec["class"].rpartition(".")
        cls = getattr(importlib.import_module(modname), clsname)
        if not (isinstance(cls, type) and issubclass(cls, nnx.Module)):
            raise TypeError(f"{spec['class']} is not a flax.nnx.Module class")
        return cls(**spec["config"])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, ImportError,
            AttributeError, TypeError) as e:
        raise ValueError(f"{path}: cannot rebuild the model ({type(e).__name__}: {e})") from None


def load_model(workdir: str | os.PathLike, step: int | None = None):
    """Rebuild the model from its saved config and restore the latest (or ``step``) checkpoint."""
    from flax import nnx

    model = build_model(workdir)
    _, template = create_state(model, make_optimizer(1))
    ck = Checkpointer(workdir, create=False)
    try:
        state = ck.restore(template, step)
    finally:
        ck.close()
    nnx.update(model, state.params, state.rest)
    return model
