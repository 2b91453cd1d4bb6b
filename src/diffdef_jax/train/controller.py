"""DeformerNet training entry: a controller dataset -> the generic train loop -> checkpoints.

``train_controller(task, data_dir, workdir, steps)`` reads a dataset of kind ``"controller"``
(``data.controller``), builds the batch dict of ``models.deformernet.deformernet_loss``
(manipulation mask from the grasp points), and trains ``DeformerNet`` with
``train.loop.train`` (jitted step, on-device batches, orbax checkpoints with exact resume,
JSONL logs in ``workdir``). ``load_controller(workdir)`` restores it.
``controller_errors`` measures held-out translation / rotation errors against the
predict-the-mean baseline.
"""

from __future__ import annotations

from pathlib import Path

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from diffdef_jax.data import controller as cdata
from diffdef_jax.data import store
from diffdef_jax.geometry import geodesic_angle, rotvec_to_matrix
from diffdef_jax.models.deformernet import DeformerNet, deformernet_loss, predict_action
from diffdef_jax.models.registry import model_key
from diffdef_jax.train.checkpoint import load_model
from diffdef_jax.train.loop import train


@gin.configurable(module="diffdef_jax.train.controller")
def train_controller(task: str, data_dir: str | Path, workdir: str | Path | None,
                     steps: int = 2000, batch_size: int = 64, learning_rate: float = 1e-3,
                     final_learning_rate: float | None = None, seed: int = 0,
                     checkpoint_every: int = 500, model_kwargs: dict | None = None,
                     progress: bool = True, indices=None):
    """Train a DeformerNet on the controller dataset in ``data_dir``; returns the model.

    ``model_kwargs`` go to ``DeformerNet`` (``num_grippers`` comes from the data; other sizes
    from gin / the defaults); ``indices`` optionally selects the training records (e.g. a
    train split). Adam at ``learning_rate`` (the original's 1e-3), decayed linearly to
    ``final_learning_rate`` (default: constant).
    """

    arrays, manifest = store.read_dataset(data_dir)
    if manifest.kind != "controller":
        raise ValueError(f"{data_dir}: expected a dataset of kind 'controller', got "
                         f"{manifest.kind!r}")
    if manifest.task != task:
        raise ValueError(f"{data_dir}: dataset task {manifest.task!r} != {task!r}")
    if indices is not None:
        arrays = {k: v[np.asarray(indices)] for k, v in arrays.items()}
    kw = dict(model_kwargs or {})
    kw["num_grippers"] = int(arrays["action"].shape[1])
    model = DeformerNet(**kw)
    data = cdata.training_arrays(arrays, frame_size=model.config["frame_size"])
    lr_final = learning_rate if final_learning_rate is None else final_learning_rate
    return train(model, deformernet_loss, data, steps=steps, batch_size=batch_size,
                 workdir=None if workdir is None else str(workdir), seed=seed,
                 lr_init=learning_rate, lr_final=lr_final, checkpoint_every=checkpoint_every,
                 progress=progress)


def load_controller(workdir: str | Path, step: int | None = None):
    """The trained DeformerNet of a ``train_controller`` workdir (latest or ``step``)."""
    return load_model(workdir, step)


_PREDICTORS: dict = {}


def _predictor(model):
    """(jitted ``f(state, current, mask, goal) -> actions``, state) for ``model``."""
    graphdef, state = nnx.split(model)
    key = model_key(model)
    if key not in _PREDICTORS:

        def f(st, current, mask, goal):
            m = nnx.merge(graphdef, st)
            m.eval()
            return predict_action(m, current, goal, mask=mask)

        _PREDICTORS[key] = jax.jit(f)
    return _PREDICTORS[key], state


def predict_actions(model, data: dict, batch_size: int = 256) -> np.ndarray:
    """(B, G, 6) predicted actions for a ``training_arrays`` dict (no rotation clipping)."""
    fn, state = _predictor(model)
    out = []
    n = len(data["current"])
    for i in range(0, n, batch_size):
        sl = slice(i, i + batch_size)
        out.append(np.asarray(fn(state, jnp.asarray(data["current"][sl]),
                                 jnp.asarray(data["mask"][sl]), jnp.asarray(data["goal"][sl]))))
    return np.concatenate(out)


def controller_errors(model, data: dict, train_data: dict | None = None) -> dict:
    """Held-out errors of ``model`` on ``data`` (a ``training_arrays`` dict) in mm / degrees
    (translations in the data's frame: millimetres in the fixed frame, the frame's own units
    times 1000 in the size frame, ``data.controller.frame_scale``).

    ``trans_err_mm``: mean Euclidean translation error per gripper; ``baseline_trans_err_mm``:
    the same for predicting the mean translation of ``train_data`` (default: of ``data``);
    ``rot_err_deg``: mean rotation-vector angle error (small-angle measure of the geodesic).
    """

    pred = predict_actions(model, data)
    t_true = np.asarray(data["translation"])
    ref = t_true if train_data is None else np.asarray(train_data["translation"])
    mean_t = ref.reshape(-1, *t_true.shape[1:]).mean(0)
    err = np.linalg.norm(pred[..., :3] - t_true, axis=-1).mean() * 1000.0
    base = np.linalg.norm(mean_t[None] - t_true, axis=-1).mean() * 1000.0
    rot = np.asarray(geodesic_angle(rotvec_to_matrix(jnp.asarray(pred[..., 3:])),
                                    rotvec_to_matrix(jnp.asarray(data["rotvec"]))))
    return {"trans_err_mm": float(err), "baseline_trans_err_mm": float(base),
            "rot_err_deg": float(np.degrees(rot.mean())), "num": int(len(t_true))}
