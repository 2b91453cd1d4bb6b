"""The controller's ceiling: the closed loop servoed to the demonstrated goals themselves.

What the closed loop reaches when the goal model is perfect: the experiment's controller handed
the demonstrated goals of the same contexts. Two rows (``ROWS``):

- ``demonstrated``: one trial per context, servoed to the demonstrated goal cloud of one mode,
  the mode drawn from the context's own key (``context_key``: the seed and the context id
  folded into a jax key, so a context's mode does not depend on which other contexts are
  evaluated: ``demonstrated_modes``);
- ``demonstrated_average``: servoed to the task camera's cloud of the particle-wise average of
  the context's demonstrated goal states over all its modes (``average_goal_clouds``): the best
  a goal model that averages the modes can predict, and what the averaging claim is about (does
  the controller drive the averaged shape into the tool?).

Each row's per-trial arrays (``servo_ceiling``) carry the fields of the evaluation's closed loop
(``eval.goals.servo_goals``, one implementation for both: ``unstable``, ``tool_contact``,
``task_fraction``, ``final_chamfer`` to the nearest demonstrated goal, ``final_goal_chamfer`` to
the goal servoed to, ``num_plans``, ``final_cloud``) plus ``context_id``, ``goal`` (the cloud
servoed to), ``mode`` (the goal slot servoed to; -1 for the average), ``goal_chamfer`` and
``goal_mode`` (the goal against the nearest demonstrated goal: 0 and ``mode`` for
``demonstrated``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np

from diffdef_jax.eval import servo
from diffdef_jax.eval.goals import nearest_chamfer, servo_goals
from diffdef_jax.sim import tasks
from diffdef_jax.sim.observe import ObsConfig, observe_batch

#: The ceiling's rows, in the order the reports show them.
ROWS = ("demonstrated", "demonstrated_average")
#: What each row servoes to (the reports' definitions).
ROW_DEFINITIONS = {
    "demonstrated": "the experiment's controller servoed to the demonstrated goal cloud of one "
    "mode per context (the mode drawn from the context's key): the closed loop with a perfect "
    "goal model",
    "demonstrated_average": "the experiment's controller servoed to the task camera's cloud of "
    "the particle-wise average of the context's demonstrated goal states (all modes): the best "
    "goal a model that averages the modes can predict",
}
#: Folded into the experiment seed for every key the ceiling draws.
SALT = 0xCE11
_MODE, _OBSERVE, _SERVO = 0, 1, 2


def context_key(seed: int, context_id, what: int = _MODE):
    """The key of context ``context_id`` for ``what`` (0: its demonstrated mode, 1: the
    observation of its averaged goal), folded from the experiment ``seed`` (``context_id`` may
    be traced, inside ``jax.vmap``)."""
    base = jax.random.fold_in(jax.random.key(int(seed)), SALT)
    return jax.random.fold_in(jax.random.fold_in(base, what), context_id)


def _context_keys(seed: int, context_ids, what: int):
    ids = np.asarray(context_ids).reshape(-1).astype(np.uint32)
    return jax.vmap(lambda c: context_key(seed, c, what))(ids)


def demonstrated_modes(seed: int, context_ids, num_modes: int) -> np.ndarray:
    """(C,) int32: each context's demonstrated mode (goal slot in ``[0, num_modes)``), drawn
    uniformly from ``context_key(seed, context_id)``."""
    if num_modes < 1:
        raise ValueError(f"num_modes must be >= 1, got {num_modes}")
    keys = _context_keys(seed, context_ids, _MODE)
    return np.asarray(jax.vmap(lambda k: jax.random.randint(k, (), 0, num_modes))(keys),
                      np.int32)


def average_goal_clouds(task, test: dict, keys, batch_size: int | None = None,
                        obs: ObsConfig | None = None) -> np.ndarray:
    """(C, N, 3): the task camera's cloud (``obs``, default ``ObsConfig()``: the camera the
    controller was trained and servoes with) of the particle-wise average over modes of each
    context's demonstrated goal states (``test["goal_particles"]`` (C, K, P, 3)), observed with
    ``keys`` (C keys), ``batch_size`` contexts at a time (None: all). A ValueError names the
    contexts whose averaged state the camera cannot see."""
    t = tasks.get(task)
    scene = servo.task_scene(t)
    obs = (obs or ObsConfig()).validate()
    mean = np.asarray(test["goal_particles"], np.float32).mean(1)
    ctx_all = t.context_from_vector(test["context_params"])
    c = len(mean)
    bs = c if batch_size is None else max(1, int(batch_size))
    clouds, counts = [], []
    for i in range(0, c, bs):
        sl = slice(i, min(i + bs, c))
        ctx = jax.tree.map(lambda x, sl=sl: x[sl], ctx_all)
        cloud, n = observe_batch(scene, obs, keys[sl], mean[sl], ctx)
        clouds.append(cloud)
        counts.append(n)
    n = np.concatenate(counts)
    if np.any(n == 0):
        raise ValueError("the averaged goal state is invisible to the camera in contexts "
                         f"{np.asarray(test['context_id'])[n == 0].tolist()}")
    return np.concatenate(clouds)


def average_keys(seed: int, context_ids):
    """The observation keys (C,) of the contexts' averaged goals (``context_key(seed, id, 1)``)."""
    return _context_keys(seed, context_ids, _OBSERVE)


def goal_clouds(task, kind: str, test: dict, *, seed: int = 0, key=None,
                batch_size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(goals (C, N, 3), mode (C,))`` of goal kind ``kind``: ``"demonstrated"`` (each context's
    mode from ``demonstrated_modes(seed, ...)``), ``"modeK"`` (goal slot K for every context),
    ``"average"`` / ``"demonstrated_average"`` (``average_goal_clouds``, observed with the
    contexts' ``average_keys(seed, ...)`` or, given ``key``, with ``jax.random.split(key, C)``;
    mode -1)."""
    gt = np.asarray(test["goals"])
    c, k = gt.shape[:2]
    if kind == "demonstrated":
        mode = demonstrated_modes(seed, test["context_id"], k)
        return gt[np.arange(c), mode], mode
    if kind.startswith("mode") and kind[4:].isdigit():
        m = int(kind[4:])
        if not 0 <= m < k:
            raise ValueError(f"goal kind {kind!r}: the contexts have {k} modes")
        return gt[:, m], np.full(c, m, np.int32)
    if kind in ("average", "demonstrated_average"):
        keys = (average_keys(seed, test["context_id"]) if key is None
                else jax.random.split(key, c))
        return average_goal_clouds(task, test, keys, batch_size), np.full(c, -1, np.int32)
    raise ValueError(f"unknown goal kind {kind!r}: use demonstrated, modeK (K = 0 .. {k - 1}) "
                     "or average")


def servo_ceiling(task, controller, test: dict, *, seed: int, max_plans: int | None = None,
                  backend: str = "mjx", batch_size: int = 25,
                  log: Callable[[str], None] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Each row of ``ROWS`` -> its per-trial arrays (see the module docstring) on the contexts
    of ``test`` (a test / validation dataset dict). ``controller`` None (no trained
    controller): goal quality only, no closed-loop fields (as the evaluation without one)."""
    say = log or (lambda s: None)
    t = tasks.get(task)
    gt = np.asarray(test["goals"])
    servo_key = jax.random.fold_in(jax.random.fold_in(jax.random.key(int(seed)), SALT), _SERVO)
    out = {}
    for r, row in enumerate(ROWS):
        goals, mode = goal_clouds(t, row, test, seed=seed, batch_size=batch_size)
        gc, gm = nearest_chamfer(goals, gt)
        res = {"context_id": np.asarray(test["context_id"]), "mode": mode,
               "goal": np.asarray(goals, np.float32), "goal_chamfer": gc, "goal_mode": gm}
        if controller is None:
            res["unstable"] = np.zeros(len(goals), bool)
        else:
            say(f"[ceiling] {row}: servoing {len(goals)} contexts")
            trials, _ = servo_goals(t, controller, test, goals,
                                    key=jax.random.fold_in(servo_key, r), max_plans=max_plans,
                                    backend=backend, batch_size=batch_size, log=log)
            res.update(trials)
        out[row] = res
    return out
