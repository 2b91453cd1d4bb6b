"""Pure functional MJX environment (mujoco_playground style): reset / step / rollout.

An action is ``(G, 6)`` per environment: for each gripper a world-frame translation (m) and a
rotation vector (rad) about the gripper's own position. It is executed as a smoothstep mocap
trajectory over ``scene.steps_per_action`` physics steps inside ``lax.scan``. ``reset`` places
the context (tool / box mocap bodies) and lets the object settle for ``scene.settle_steps``.

Public functions (``reset``, ``step``, ``rollout``, ``release``) validate their inputs on the host
(ValueError on bad shapes / NaN / impossible contexts), accept one environment or a batch
(leading dim B, batched by ``jax.vmap``) and run one cached ``jax.jit`` program per scene and
function. The ``*_pure`` functions are the jittable cores (no checks) for callers that embed
the simulator in their own jitted program (e.g. closed-loop evaluation).
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from diffdef_jax.geometry import quat_mul, rotvec_to_quat
from diffdef_jax.sim.checks import as_numeric
from diffdef_jax.sim.mjx_step import make_step, unsupported_reason
from diffdef_jax.sim.scene import Scene


@struct.dataclass
class State:
    """Environment state (a pytree; numpy arrays from the C backend, jax arrays from MJX)."""

    qpos: Any  # (nq,)
    qvel: Any  # (nv,)
    qacc_warmstart: Any  # (nv,)
    mocap_pos: Any  # (nmocap, 3) grippers and context bodies
    mocap_quat: Any  # (nmocap, 4)
    eq_active: Any  # (neq,) bool; grasp constraints are switched off by ``release``
    time: Any  # ()
    context: Any  # RetractionContext | PackagingContext
    particles: Any  # (P, 3) world positions of ALL particles
    gripper_pos: Any  # (G, 3)
    gripper_quat: Any  # (G, 4)
    tool_contact: Any  # () bool: any particle-tool contact during the last action / settle
    unstable: Any  # () bool, sticky: NaN/inf or |qvel| > max_speed ever seen
    peak_speed: Any  # () max |qvel| (m/s) during the last action / settle
    step: Any  # () int32 number of actions executed since reset


@struct.dataclass
class RolloutOutputs:
    """Per-action outputs of ``rollout`` (leading dim A, after the optional batch dim)."""

    particles: Any  # (A, P, 3) after each action
    tool_contact: Any  # (A,) contact during each action
    gripper_pos: Any  # (A, G, 3)
    gripper_quat: Any  # (A, G, 4)
    unstable: Any  # (A,)
    peak_speed: Any  # (A,)


# ---------------------------------------------------------------------------------------------
# shared helpers (numpy / jax)


def smoothstep(s, xp=jnp):
    s = xp.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def gripper_trajectory(pos0, quat0, action, num_steps: int, xp=jnp):
    """Mocap targets ``(K, ..., G, 3)``, ``(K, ..., G, 4)`` for one action ``(..., G, 6)`` from
    ``pos0 (..., G, 3)`` / ``quat0 (..., G, 4)`` (any leading batch dims); step k uses
    s((k+1)/K)."""
    s = smoothstep(xp.arange(1, num_steps + 1, dtype=pos0.dtype) / num_steps, xp)
    s = s.reshape((num_steps,) + (1,) * action.ndim)
    pos = pos0[None] + s * action[None, ..., :3]
    quat = quat_mul(rotvec_to_quat(s * action[None, ..., 3:], xp=xp), quat0[None], xp=xp)
    return pos, quat


def contact_fn(scene: Scene, particles, ctx, xp=jnp):
    return scene.task.tool_contact(scene, particles, ctx, xp=xp)


def validate_context(scene: Scene, ctx) -> tuple[int, ...]:
    """Host-side context check; returns its batch shape (() or (B,))."""
    scene.task.validate_context(scene, ctx)
    bs = scene.task.context_batch_shape(ctx)
    if len(bs) > 1:
        raise ValueError(f"context may have at most one batch dim, got batch shape {bs}")
    return bs


def state_batch_shape(state: State) -> tuple[int, ...]:
    return tuple(np.shape(state.qpos)[:-1])


def validate_actions(scene: Scene, actions, batch: tuple[int, ...], seq: bool) -> np.ndarray:
    """Check ``(*batch, [A,] G, 6)`` finite actions; returns them as a float32 ndarray."""
    a = np.asarray(as_numeric(actions, "action"))
    with np.errstate(over="ignore"):  # beyond float32 range -> inf, rejected below
        a = a.astype(np.float32)
    want = tuple(batch) + (("A",) if seq else ()) + (scene.num_grippers, 6)
    ok = a.ndim == len(want) and all(w == "A" or w == s for w, s in zip(want, a.shape,
                                                                        strict=True))
    if not ok:
        raise ValueError(f"action must have shape {want}, got {a.shape}")
    if seq and a.shape[len(batch)] < 1:
        raise ValueError("rollout needs at least one action")
    if not np.all(np.isfinite(a)):
        raise ValueError("action contains NaN/inf")
    return a


# ---------------------------------------------------------------------------------------------
# pure jittable cores


@functools.cache
def mjx_model(scene: Scene) -> mjx.Model:
    """The scene's model on the MJX JAX backend (cached per scene; concrete even under jit)."""
    with jax.ensure_compile_time_eval():
        return mjx.put_model(scene.mj_model)


@functools.cache
def physics_step(scene: Scene):
    """The scene's MJX step function: ``sim.mjx_step.make_step`` (row-sparse constraint
    Jacobians for particle lattices; same trajectory as ``mjx.step``). Warns once per scene when
    the model falls outside that set and the stock ``mjx.step`` (about 3x slower) runs."""
    step = make_step(scene.mj_model)
    if step is mjx.step:
        warnings.warn("MJX: the specialised lattice step does not apply to this scene "
                      f"({unsupported_reason(scene.mj_model)}); using mjx.step, about 3x slower",
                      stacklevel=2)
    return step


def model_for(scene: Scene, context) -> mjx.Model:
    """The MJX model of ONE environment's context: ``mjx_model(scene)`` with the size-dependent
    fields (``Scene.sized_fields``: body_pos, geom_size, geom_pos, geom_rbound, geom_aabb,
    tendon_length0, eq_data) of the context's object size. Under ``jax.vmap`` over contexts
    those fields are batched per environment and every other field stays shared; a scene
    without a per-context size returns the shared model itself."""
    mx = mjx_model(scene)
    if scene.lattice is None:
        return mx
    f = scene.sized_fields(context, xp=jnp, dtype=mx.body_pos.dtype)
    return mx.replace(**{k: v.astype(getattr(mx, k).dtype) for k, v in f.items()})


def _data(scene: Scene, s: State):
    d = mjx.make_data(mjx_model(scene))
    return d.replace(qpos=s.qpos, qvel=s.qvel, qacc_warmstart=s.qacc_warmstart,
                     mocap_pos=s.mocap_pos, mocap_quat=s.mocap_quat, eq_active=s.eq_active,
                     time=s.time)


def _simulate(scene: Scene, state: State, gpos, gquat) -> State:
    """Run ``len(gpos)`` physics steps with gripper mocap targets ``gpos/gquat (K, G, ...)``."""
    mx = model_for(scene, state.context)
    physics = physics_step(scene)
    gid = jnp.asarray(scene.gripper_mocap_ids)
    vmax = scene.max_speed

    def body(carry, x):
        d, contact, peak = carry
        p, q = x
        d = d.replace(mocap_pos=d.mocap_pos.at[gid].set(p), mocap_quat=d.mocap_quat.at[gid].set(q))
        d = physics(mx, d)
        parts = scene.particles_from_qpos(d.qpos, state.context)
        contact = contact | contact_fn(scene, parts, state.context)
        speed = jnp.max(jnp.abs(d.qvel))
        peak = jnp.where(jnp.isfinite(speed), jnp.maximum(peak, speed), jnp.inf)
        return (d, contact, peak), None

    init = (_data(scene, state), jnp.array(False), jnp.array(0.0, jnp.float32))
    (d, contact, peak), _ = jax.lax.scan(body, init, (gpos, gquat))
    parts = scene.particles_from_qpos(d.qpos, state.context)
    finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    unstable = state.unstable | ~finite | ~(peak <= vmax)
    return state.replace(
        qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart, mocap_pos=d.mocap_pos,
        mocap_quat=d.mocap_quat, eq_active=d.eq_active, time=d.time, particles=parts,
        gripper_pos=d.mocap_pos[gid], gripper_quat=d.mocap_quat[gid], tool_contact=contact,
        unstable=unstable, peak_speed=peak)


def initial_state(scene: Scene, context, xp=jnp) -> State:
    """The un-settled state at ``qpos0`` with the context's mocap bodies placed (the grippers
    at their grasp particles of the context's object size)."""
    m = scene.mj_model
    mocap_bodies = np.nonzero(m.body_mocapid >= 0)[0]
    order = np.argsort(m.body_mocapid[mocap_bodies])
    body_pos = scene.sized_fields(context, xp=xp).get("body_pos", m.body_pos)
    mpos = xp.asarray(body_pos[..., mocap_bodies[order], :], dtype=xp.float32)
    mquat = xp.asarray(m.body_quat[mocap_bodies[order]], dtype=xp.float32)
    cpos, cquat = scene.task.context_mocap(scene, context)
    cid = scene.context_mocap_ids
    if xp is jnp:
        mpos, mquat = mpos.at[cid].set(cpos), mquat.at[cid].set(cquat)
    else:
        mpos, mquat = mpos.copy(), mquat.copy()
        mpos[cid], mquat[cid] = np.asarray(cpos), np.asarray(cquat)
    qpos = xp.asarray(m.qpos0, dtype=xp.float32)
    gid = scene.gripper_mocap_ids
    return State(
        qpos=qpos, qvel=xp.zeros(m.nv, xp.float32), qacc_warmstart=xp.zeros(m.nv, xp.float32),
        mocap_pos=mpos, mocap_quat=mquat, eq_active=xp.asarray(m.eq_active0.astype(bool)),
        time=xp.asarray(0.0, xp.float32), context=context,
        particles=scene.particles_from_qpos(qpos, context), gripper_pos=mpos[gid],
        gripper_quat=mquat[gid],
        tool_contact=xp.asarray(False), unstable=xp.asarray(False),
        peak_speed=xp.asarray(0.0, xp.float32), step=xp.asarray(0, xp.int32))


def settle_actions(scene: Scene, xp=jnp):
    """Zero actions ``(settle_steps // steps_per_action, G, 6)``: grippers held still."""
    return xp.zeros((scene.settle_steps // scene.steps_per_action, scene.num_grippers, 6),
                    xp.float32)


def _after_settle(state: State, settled: State) -> State:
    return settled.replace(step=state.step)


def reset_pure(scene: Scene, context) -> State:
    """Jittable reset of ONE environment: place the context, settle under gravity.

    Settling is a rollout of zero actions, so the public ``reset`` reuses the compiled rollout.
    """
    s = initial_state(scene, context)
    if scene.settle_steps == 0:
        return s
    return _after_settle(s, rollout_pure(scene, s, settle_actions(scene))[0])


def step_pure(scene: Scene, state: State, action) -> State:
    """Jittable step of ONE environment: one (G, 6) action over ``steps_per_action`` steps."""
    gpos, gquat = gripper_trajectory(state.gripper_pos, state.gripper_quat,
                                     action.astype(jnp.float32), scene.steps_per_action)
    return _simulate(scene, state, gpos, gquat).replace(step=state.step + 1)


def rollout_pure(scene: Scene, state: State, actions) -> tuple[State, RolloutOutputs]:
    """Jittable rollout of ONE environment over ``actions (A, G, 6)`` (lax.scan)."""

    def body(s, a):
        s = step_pure(scene, s, a)
        return s, RolloutOutputs(particles=s.particles, tool_contact=s.tool_contact,
                                 gripper_pos=s.gripper_pos, gripper_quat=s.gripper_quat,
                                 unstable=s.unstable, peak_speed=s.peak_speed)

    return jax.lax.scan(body, state, actions)


def release_state(scene: Scene, state: State, xp=jnp) -> State:
    """Switch every grasp constraint off (no physics); follow with zero actions to settle."""
    ids = scene.grasp_eq_ids.ravel()
    if xp is jnp:
        eq = jnp.asarray(state.eq_active).at[..., jnp.asarray(ids)].set(False)
    else:
        eq = np.array(state.eq_active, copy=True)
        eq[..., ids] = False
    return state.replace(eq_active=eq)


def release_pure(scene: Scene, state: State) -> State:
    """Jittable: let go of the object and settle for ``settle_steps``."""
    s = release_state(scene, state)
    return _after_settle(s, rollout_pure(scene, s, settle_actions(scene))[0])


# ---------------------------------------------------------------------------------------------
# validated, batched, cached public API


@functools.cache
def compiled(scene: Scene, name: str, batched: bool):
    """``jax.jit`` of a pure core bound to ``scene`` (``jax.vmap``-ed when ``batched``)."""
    core = {"initial": initial_state, "rollout": rollout_pure}[name]
    f = functools.partial(core, scene)
    return jax.jit(jax.vmap(f) if batched else f)


def reset(scene: Scene, context) -> State:
    """Reset one environment (unbatched context) or a batch (context with leading dim B).

    Runs the compiled rollout on zero actions, so reset / step / rollout / release with the
    same number of actions share one compiled program.
    """
    bs = validate_context(scene, context)
    context = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), context)
    s = compiled(scene, "initial", bool(bs))(context)
    if scene.settle_steps == 0:
        return s
    return _after_settle(s, _run(scene, s, settle_actions(scene, np), bs)[0])


def _run(scene: Scene, state: State, actions, bs):
    a = np.broadcast_to(actions, tuple(bs) + actions.shape[-3:])
    return compiled(scene, "rollout", bool(bs))(state, jnp.asarray(a))


def _check_state(scene: Scene, state: State) -> tuple[int, ...]:
    """Host-side state check (type, numeric dtypes, shapes for this scene); returns the batch
    shape. NaN/inf values are allowed: physics from such a state is flagged ``unstable``."""
    if not isinstance(state, State):
        raise ValueError(f"expected an env State, got {type(state).__name__}")
    qpos = as_numeric(state.qpos, "state.qpos")
    if qpos.ndim not in (1, 2) or qpos.shape[-1] != scene.mj_model.nq:
        raise ValueError(f"state.qpos shape {qpos.shape} does not fit this scene "
                         f"(nq={scene.mj_model.nq}, at most one batch dim)")
    bs = tuple(qpos.shape[:-1])
    m, G = scene.mj_model, scene.num_grippers
    want = dict(qvel=(m.nv,), qacc_warmstart=(m.nv,), mocap_pos=(m.nmocap, 3),
                mocap_quat=(m.nmocap, 4), eq_active=(m.neq,), time=(), gripper_pos=(G, 3),
                gripper_quat=(G, 4), unstable=(), step=())
    for name, shape in want.items():
        a = as_numeric(getattr(state, name), f"state.{name}", kinds="biuf")
        if tuple(a.shape) != bs + shape:
            raise ValueError(f"state.{name} must have shape {bs + shape}, got {a.shape}")
    return bs


def step(scene: Scene, state: State, action) -> State:
    """One action ``(G, 6)`` (or ``(B, G, 6)`` for a batched state)."""
    bs = _check_state(scene, state)
    a = validate_actions(scene, action, bs, seq=False)
    return _run(scene, state, a[..., None, :, :], bs)[0]


def rollout(scene: Scene, state: State, actions) -> tuple[State, RolloutOutputs]:
    """A sequence of actions ``(A, G, 6)`` (or ``(B, A, G, 6)``) under one jitted program."""
    bs = _check_state(scene, state)
    return _run(scene, state, validate_actions(scene, actions, bs, seq=True), bs)


def release(scene: Scene, state: State) -> State:
    """Let go of the object (grasp constraints off) and settle for ``scene.settle_steps``."""
    bs = _check_state(scene, state)
    s = release_state(scene, state)
    return _after_settle(s, _run(scene, s, settle_actions(scene, np), bs)[0])
