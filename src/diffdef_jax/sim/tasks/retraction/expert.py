"""The retraction expert, a scripted multimodal demonstrator vectorised over contexts
(privileged state allowed; registered in gin as ``diffdef_jax.sim.experts.RetractionExpert``).

Retraction (``RetractionExpert``): the disc's front half is folded back over its anchored back
half along one of the context's two pull directions (``context.pull_yaw``: strategy 0 to the
left of the tool's axis, strategy 1 to the right), the grasp point ending on the line
``y = RetractionRanges.land * diameter`` behind the tissue. Each strategy is a short list of
candidate fold paths (final height, first vertical move) in preference order; the expert plans
with privileged simulation: it rolls every still-unsolved context forward with the next
candidate and keeps the first one that succeeds (>= 99% of the tissue's surface samples past
the target plane, no tool contact during any action, stable). A context whose two strategies
cannot both succeed is reported as failed (the demo generator then draws the context again).
Each demo is 3 actions through ``Simulator.rollout``: a vertical move (a hold, or a slight
press down), a pull along the direction and down to the final point, a hold.
"""

from __future__ import annotations

import dataclasses

import gin
import numpy as np

from diffdef_jax.rows import put_rows, take_rows
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import ExpertResult
from diffdef_jax.sim.tasks.base import public_module
from diffdef_jax.sim.tasks.retraction.actions import fold_actions
from diffdef_jax.sim.tasks.retraction.scoring import SUCCESS_FRACTION, task_fraction


@gin.configurable(module="diffdef_jax.sim.experts")
@public_module("diffdef_jax.sim.experts")
@dataclasses.dataclass(frozen=True)
class RetractionExpert:
    """Fold-back demonstrator along the context's two pull directions (one per strategy).

    ``candidates``: fold paths in preference order, each ``(dz, lift)`` in tissue diameters:
    final height of the grasp point relative to its start and the first action's vertical move
    (negative presses the flap down before the pull). The final grasp point is where the pull
    direction ``context.pull_yaw[strategy]`` from the grasp start meets ``y = land * diameter``
    (the scene's ``RetractionRanges``).

    The straight pull 0.24 diameters down comes before the pressed path (-0.16, -0.06): the
    controller executes a plan as one straight move, and a demonstrated goal that only a pressed
    path reaches cannot be reached by it without touching the tool. On the 100 validation
    contexts, the demonstrations that took the pressed path (15 / 16 of them per mode, tissues
    of 5.0-6.7 cm) touch the shaft in 81-87 % of them when their displacement is executed as
    one move, the straight pull 0.24 diameters down in none, as a demonstration or as one move
    (results/README.md, round 8 of the controller study).
    """

    candidates: tuple = ((-0.06, 0.0), (-0.12, 0.0), (0.0, 0.0), (-0.24, 0.0), (-0.16, -0.06),
                         (0.08, 0.0))
    num_strategies: int = 2

    def actions(self, sim: Simulator, context, strategy: int, candidate: int) -> np.ndarray:
        """(B, A=3, G=1, 6) actions of one candidate plan for a batch of contexts."""
        if strategy not in (0, 1):
            raise ValueError(f"retraction strategy must be 0 or 1, got {strategy}")
        sc = sim.scene
        dz, lift = self.candidates[candidate]
        yaw = np.asarray(context.pull_yaw, np.float64)[..., strategy]  # (B,)
        return fold_actions(sc, yaw, sc.cfg.context_ranges.land, dz, lift, context)

    def angle(self, context, strategy: int) -> np.ndarray:
        """Signed horizontal pull direction of ``strategy``, from straight back (rad)."""
        return np.asarray(context.pull_yaw, np.float64)[..., strategy]

    def __call__(self, sim: Simulator, start, strategy: int) -> ExpertResult:
        """Plan ``strategy`` for the batch of settled states ``start``."""
        B = int(np.shape(start.qpos)[0])
        ok = np.zeros(B, bool)
        chosen = np.full(B, -1)
        contact = np.zeros(B, np.float32)
        final = start
        todo = np.arange(B)
        for c in range(len(self.candidates)):
            if len(todo) == 0:
                break
            ctx = take_rows(start.context, todo)
            acts = self.actions(sim, ctx, strategy, c)
            fin, out = sim.rollout(take_rows(start, todo), acts)
            past = np.asarray(task_fraction(sim.scene, fin.particles, ctx, xp=np))
            hit = np.asarray(out.tool_contact).any(1)
            line = SUCCESS_FRACTION
            good = (past >= line) & ~hit & ~np.asarray(fin.unstable)
            last = c == len(self.candidates) - 1
            keep = np.ones_like(good) if last else good  # the last attempt's state if all failed
            if keep.any():
                final = put_rows(final, todo[keep], take_rows(fin, keep))
                contact[todo[keep]] = hit[keep]
            ok[todo[good]] = True
            chosen[todo[good]] = c
            todo = todo[~good]
        cand = np.where(chosen >= 0, chosen, len(self.candidates) - 1)
        per = np.stack([self.actions(sim, start.context, strategy, c)
                        for c in range(len(self.candidates))], 0)  # (K, B, 3, 1, 6)
        actions = per[cand, np.arange(B)]
        metrics = {
            "past_plane": np.asarray(task_fraction(
                sim.scene, final.particles, start.context, xp=np), np.float32),
            "tool_contact": contact,
            "candidate": chosen.astype(np.float32),
        }
        return ExpertResult(
            success=ok, actions=actions.astype(np.float32), final=final,
            mode=np.full(B, strategy, np.int32),
            mode_value=self.angle(start.context, strategy).astype(np.float32),
            metrics=metrics)
