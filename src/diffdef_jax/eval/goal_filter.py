"""Sample-and-filter (beyond the paper): servo the first sampled goal a cheap check passes.

DiffDef draws ``S`` goals per context. Without the filter the first draw is servoed to. With it
(``evaluation.goal_filter = True``) each draw is scored by the task's geometric check of the
observed clouds (``Task.goal_check``: the share of the goal's points that pass; retraction:
clear of the tool's cloud by a margin, packaging: inside the box its cloud outlines), and the
servoed goal is the first draw whose score reaches ``threshold``, or, when none does within the
``S`` draws (the budget), the best-scoring one (the first of equal scores). A robot running this
draws goals one at a time until one passes: ``draws`` is that cost per context (the picked
draw's position plus one, ``S`` when none passed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def goal_scores(task, samples, context, margin: float) -> np.ndarray:
    """``task.goal_check`` of every sample: samples (C, S, N, 3), context (C, M, 3) -> (C, S)."""
    if task.goal_check is None:
        raise ValueError(f"task {task.name!r} has no goal check (Task.goal_check): the goal "
                         "filter cannot run on it")
    samples, context = np.asarray(samples), np.asarray(context)
    if samples.ndim != 4 or context.ndim != 3 or samples.shape[0] != context.shape[0]:
        raise ValueError(f"goal scores need samples (C, S, N, 3) and context (C, M, 3) with the "
                         f"same C, got {samples.shape} and {context.shape}")
    fn = jax.jit(lambda s, c: task.goal_check(s, c[:, None], margin))
    return np.asarray(fn(jnp.asarray(samples), jnp.asarray(context)))


def pick(scores, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(C, S) scores -> (index (C,) of the servoed draw, passed (C,) bool): the first draw with
    a score >= ``threshold``, else the first of the highest-scoring draws."""
    scores = np.asarray(scores, np.float64)
    if scores.ndim != 2 or scores.shape[1] == 0:
        raise ValueError(f"scores must be (C, S) with S >= 1, got {scores.shape}")
    ok = scores >= threshold
    passed = ok.any(1)
    return np.where(passed, ok.argmax(1), scores.argmax(1)).astype(np.int32), passed


def filter_goals(task, samples, context, margin: float | None = None,
                 threshold: float = 1.0) -> dict[str, np.ndarray]:
    """The samples (C, S, N, 3) reordered so that each context's servoed draw comes first (the
    others keep their order), with ``scores`` (C, S) in the original order, ``pick`` (C,),
    ``passed`` (C,) and ``draws`` (C,) (see the module docstring). ``margin`` None: the task's
    ``goal_check_margin``."""
    margin = task.goal_check_margin if margin is None else float(margin)
    samples = np.asarray(samples)
    scores = goal_scores(task, samples, context, margin)
    idx, passed = pick(scores, threshold)
    s = samples.shape[1]
    # the picked draw first, the others in their order (a stable sort of "is not the pick")
    order = np.argsort(np.arange(s)[None, :] != idx[:, None], axis=1, kind="stable")
    reordered = np.take_along_axis(samples, order[:, :, None, None], axis=1)
    draws = np.where(passed, idx + 1, s).astype(np.int32)
    return {"samples": reordered, "scores": scores.astype(np.float32), "pick": idx,
            "passed": passed, "draws": draws, "margin": margin}
