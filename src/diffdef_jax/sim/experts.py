"""Scripted multimodal demonstrators, vectorised over contexts (privileged state allowed).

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
press down), a pull along the direction and slightly down to the final point, a hold.

Packaging (``PackagingExpert``): strategy k places the pillow at the context's demonstrated
yaw ``goal_yaw[k]`` relative to the box (``NUM_GOALS`` = 4 yaws per context, each uniform in
(-pi, pi], drawn from the context key by ``sample_context``), so the final world yaw covers
(-pi, pi] continuously. The two grippers squeeze the pillow along its long axis, lift it, carry
its centre above the box centre while rotating it about the vertical axis to the target yaw,
lower it into the box, and release it. The grip points, the squeeze and the pillow's centre
are those of each context's pillow size (``PackagingContext.pillow_scale``). Success: >= 99% of
the pillow's surface samples inside the box's walls and below its rim after the release
(``packaging.task_fraction``), stable.
``mode_value`` is the final world yaw modulo pi, in (-pi/2, pi/2]: the pillow is symmetric under
a half turn, so yaws ``y`` and ``y + pi`` give the same goal cloud.

All functions take a batch of contexts (leading dim B) and a ``Simulator``; randomness is not
used by the experts (the context, drawn from its key, and the strategy index fix the demo).
"""

from __future__ import annotations

import dataclasses

import gin
import numpy as np

from diffdef_jax.rows import put_rows, take_rows
from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.tasks import packaging as packaging_task
from diffdef_jax.sim.tasks import retraction as retraction_task


@dataclasses.dataclass(frozen=True)
class ExpertResult:
    """What an expert returns for a batch of B contexts and one strategy.

    ``success`` (B,) bool; ``actions`` (B, A, G, 6) of the chosen plan; ``final`` the final
    ``env.State`` (batched, numpy); ``mode`` (B,) int32 strategy label; ``mode_value`` (B,)
    float32 (retraction: signed horizontal pull angle from straight back, rad; packaging: final
    world yaw modulo pi, in (-pi/2, pi/2]); ``metrics`` dict of (B,) float32 arrays.
    """

    success: np.ndarray
    actions: np.ndarray
    final: object
    mode: np.ndarray
    mode_value: np.ndarray
    metrics: dict


# ------------------------------------------------------------------------------------------------
# Retraction


@gin.configurable(module="diffdef_jax.sim.experts")
@dataclasses.dataclass(frozen=True)
class RetractionExpert:
    """Fold-back demonstrator along the context's two pull directions (one per strategy).

    ``candidates``: fold paths in preference order, each ``(dz, lift)`` in tissue diameters:
    final height of the grasp point relative to its start and the first action's vertical move
    (negative presses the flap down before the pull). The final grasp point is where the pull
    direction ``context.pull_yaw[strategy]`` from the grasp start meets ``y = land * diameter``
    (the scene's ``RetractionRanges``).
    """

    candidates: tuple = ((-0.06, 0.0), (-0.12, 0.0), (0.0, 0.0), (-0.16, -0.06), (0.08, 0.0))
    num_strategies: int = 2

    def actions(self, sim: Simulator, context, strategy: int, candidate: int) -> np.ndarray:
        """(B, A=3, G=1, 6) actions of one candidate plan for a batch of contexts."""
        if strategy not in (0, 1):
            raise ValueError(f"retraction strategy must be 0 or 1, got {strategy}")
        sc = sim.scene
        dz, lift = self.candidates[candidate]
        yaw = np.asarray(context.pull_yaw, np.float64)[..., strategy]  # (B,)
        return retraction_task.fold_actions(sc, yaw, sc.cfg.context_ranges.land, dz, lift,
                                            context)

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
            past = np.asarray(retraction_task.task_fraction(sim.scene, fin.particles, ctx, xp=np))
            hit = np.asarray(out.tool_contact).any(1)
            line = retraction_task.TASK.success_fraction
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
            "past_plane": np.asarray(retraction_task.task_fraction(
                sim.scene, final.particles, start.context, xp=np), np.float32),
            "tool_contact": contact,
            "candidate": chosen.astype(np.float32),
        }
        return ExpertResult(
            success=ok, actions=actions.astype(np.float32), final=final,
            mode=np.full(B, strategy, np.int32),
            mode_value=self.angle(start.context, strategy).astype(np.float32),
            metrics=metrics)


# ------------------------------------------------------------------------------------------------
# Packaging


@gin.configurable(module="diffdef_jax.sim.experts")
@dataclasses.dataclass(frozen=True)
class PackagingExpert:
    """Squeeze, lift, carry + rotate, lower, release. Strategy k: the pillow's yaw relative to
    the box is the context's ``goal_yaw[k]``.

    ``squeeze``: how far each gripper moves toward the pillow centre (m) along the pillow's
    long axis, at the reference size (a context's pillow of x scale ``sx`` is squeezed ``sx``
    times as far: ``squeeze_of``); ``lift``: carry height gain (m); ``lower``: how far the
    pillow is lowered into the box before release (m). ``lift`` and ``lower`` are the same at
    every size: a context's size scales the pillow in x and y only, not its thickness, and the
    box's rim does not change.
    """

    squeeze: float = 0.012
    lift: float = 0.06
    lower: float = 0.05
    num_strategies: int = packaging_task.NUM_GOALS

    def target_yaw(self, context, strategy: int) -> np.ndarray:
        """World yaw of strategy ``strategy``'s final pillow, in (-pi, pi]."""
        goal = np.asarray(context.goal_yaw, np.float64)
        if not 0 <= strategy < goal.shape[-1]:
            raise ValueError(f"packaging strategy must be in [0, {goal.shape[-1]}), "
                             f"got {strategy}")
        yaw = np.asarray(context.box_yaw, np.float64) + goal[..., strategy]
        return np.angle(np.exp(1j * yaw))  # wrap to (-pi, pi]

    def squeeze_of(self, sim: Simulator, context) -> np.ndarray:
        """(B,) how far each gripper moves toward the centre (m) for each context's pillow:
        ``squeeze`` at the reference size, times the context's x scale (the same strain of
        the long side at every size)."""
        axes, _ = packaging_task.size_scale(sim.scene, context, np)
        return self.squeeze * np.asarray(axes, np.float64)[..., 0]

    def plan(self, sim: Simulator, context, strategy: int) -> np.ndarray:
        """(B, A=4, G=2, 6) actions for a batch of contexts: the grip points, the squeeze and
        the pillow's centre are those of each context's pillow size (``rest_positions``)."""
        if not 0 <= strategy < self.num_strategies:
            raise ValueError(f"packaging strategy must be in [0, {self.num_strategies}), "
                             f"got {strategy}")
        sc = sim.scene
        # the pillow is symmetric under a half turn: turn it the short way (|turn| <= pi/2)
        yaw = packaging_task.wrap_half_turn(self.target_yaw(context, strategy))  # (B,)
        B = yaw.shape[0]
        rest = np.asarray(sc.rest_positions(context, np), np.float64)
        rest = np.broadcast_to(rest, (B,) + rest.shape[-2:])  # (B, P, 3)
        g0 = rest[:, sc.grasp_particles]  # (B, 2, 3)
        centre = rest.mean(-2)  # (B, 3)
        box = np.asarray(context.box_pos, np.float64)  # (B, 3)
        a = np.zeros((B, 4, 2, 6), np.float64)
        # 1: squeeze toward the centre and lift a little
        sq = np.zeros((B, 2, 3))
        sq[..., 0] = -np.sign(g0[..., 0] - centre[:, None, 0]) * np.broadcast_to(
            self.squeeze_of(sim, context), (B,))[:, None]
        a[:, 0, :, :3] = sq + np.array([0, 0, 0.02])
        # 2: lift to carry height
        a[:, 1, :, 2] = self.lift - 0.02
        # 3: carry the pillow's centre above the box centre, rotating it by yaw about the
        # vertical through its centre (each gripper also turns by yaw about its own point)
        p1 = g0 + sq + np.array([0, 0, self.lift])  # (B, 2, 3) grip positions before the carry
        cos, sin = np.cos(yaw), np.sin(yaw)
        for g in range(2):
            r = p1[:, g] - centre  # (B, 3)
            rx = cos * r[:, 0] - sin * r[:, 1]
            ry = sin * r[:, 0] + cos * r[:, 1]
            tgt = np.stack([box[:, 0] + rx, box[:, 1] + ry, p1[:, g, 2]], -1)
            a[:, 2, g, :3] = tgt - p1[:, g]
            a[:, 2, g, 5] = yaw
        # 4: lower into the box
        a[:, 3, :, 2] = -self.lower
        return a.astype(np.float32)

    def __call__(self, sim: Simulator, start, strategy: int) -> ExpertResult:
        sc = sim.scene
        ctx = start.context
        acts = self.plan(sim, ctx, strategy)
        fin, out = sim.rollout(start, acts)
        fin = sim.release(fin)
        cover = np.asarray(packaging_task.task_fraction(sc, fin.particles, ctx, xp=np))
        ok = (cover >= packaging_task.TASK.success_fraction) & ~np.asarray(fin.unstable)
        yaw = self.target_yaw(ctx, strategy)
        got = packaging_task.pillow_yaw(sc, np.asarray(fin.particles), xp=np)
        err = packaging_task.wrap_half_turn(got - yaw)
        B = acts.shape[0]
        return ExpertResult(
            success=ok, actions=acts, final=fin, mode=np.full(B, strategy, np.int32),
            mode_value=packaging_task.wrap_half_turn(yaw).astype(np.float32),
            metrics={"coverage": cover.astype(np.float32),
                     "yaw_error": err.astype(np.float32)})


EXPERTS = {"retraction": RetractionExpert, "packaging": PackagingExpert}


def expert_type(task):
    """The expert class of ``task`` (a name or a Task); unknown task -> ValueError."""
    name = tasks.get(task).name
    if name not in EXPERTS:
        raise ValueError(f"no expert for task {name!r}; experts exist for {tuple(EXPERTS)}")
    return EXPERTS[name]


def make_expert(task):
    """The (gin-configured) expert of ``task`` (a name or a Task); unknown task -> ValueError."""
    return expert_type(task)()
