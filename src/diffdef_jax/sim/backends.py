"""One simulator API, two backends on the same ``MjModel``.

* ``"mjx"``: MJX's JAX backend (float32 unless ``jax_enable_x64``), ``jax.jit(jax.vmap(...))``
  over environments and ``lax.scan`` over steps (CPU or GPU) -- see ``env.py``.
* ``"c"``: MuJoCo C (float64) through ``mujoco.rollout`` with a persistent thread pool; the fast
  data-generation path on CPU. The same smoothstep mocap trajectories are passed as per-step
  controls (``control_spec = EQ_ACTIVE | MOCAP_POS | MOCAP_QUAT``), one ``rollout`` call per
  action for the whole batch.

A scene whose context carries the object's size (``Scene.lattice``) runs one scaled model per
environment on both: MJX batches the size-dependent ``mjx.Model`` fields inside its ``vmap``
(``env.model_for``), C passes ``mujoco.rollout`` one ``MjModel`` copy per environment, cached
by size and pose (``sim.scene.sized_model``).

Both return the same ``env.State`` / ``env.RolloutOutputs`` pytrees (jax arrays from MJX, numpy
float64 arrays from C); a state from either backend can be continued on the other. Tool contact
is geometric (particle sphere vs tool capsule, checked at every physics step) so the flag
means the same in both.
"""

from __future__ import annotations

import os

import gin
import jax
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from diffdef_jax.sim import env
from diffdef_jax.sim.env import RolloutOutputs, State
from diffdef_jax.sim.scene import Scene, sized_model

BACKENDS = ("mjx", "c")
_S = mujoco.mjtState
_FULL_BITS = [_S.mjSTATE_TIME, _S.mjSTATE_QPOS, _S.mjSTATE_QVEL, _S.mjSTATE_ACT,
              _S.mjSTATE_HISTORY, _S.mjSTATE_PLUGIN]
_CTRL_SPEC = int(_S.mjSTATE_EQ_ACTIVE | _S.mjSTATE_MOCAP_POS | _S.mjSTATE_MOCAP_QUAT)


def _offsets(m: mujoco.MjModel, bits) -> dict[int, slice]:
    """Slices of each component inside a state vector of the OR of ``bits`` (bit order)."""
    out, o = {}, 0
    for b in sorted(int(x) for x in bits):
        n = mujoco.mj_stateSize(m, b)
        out[b] = slice(o, o + n)
        o += n
    return out


@gin.configurable(module="diffdef_jax.sim.backends")
class Simulator:
    """Batched reset / step / rollout / release on the ``"mjx"`` or ``"c"`` backend.

    Inputs may be one environment or a batch (leading dim B) exactly as in ``env``.
    ``nthread`` (C backend): worker threads, default ``os.cpu_count()``.
    """

    def __init__(self, scene: Scene, backend: str = "mjx", nthread: int | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
        self.scene, self.backend = scene, backend
        if backend == "c":
            m = scene.mj_model
            self.nthread = int(nthread or os.cpu_count() or 1)
            if self.nthread < 1:
                raise ValueError(f"nthread must be >= 1, got {nthread}")
            self._datas = [mujoco.MjData(m) for _ in range(self.nthread)]
            self._pool = mj_rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
            self._full = _offsets(m, _FULL_BITS)
            self._nfull = mujoco.mj_stateSize(m, _S.mjSTATE_FULLPHYSICS)
            self._ctrl = _offsets(m, [_S.mjSTATE_EQ_ACTIVE, _S.mjSTATE_MOCAP_POS,
                                      _S.mjSTATE_MOCAP_QUAT])
            self._nctrl = mujoco.mj_stateSize(m, _CTRL_SPEC)
            self._models: dict[tuple, mujoco.MjModel] = {}  # per object size (scale), see _model

    def close(self) -> None:
        if self.backend == "c":
            self._pool.close()

    # -- public API -------------------------------------------------------------------------

    def reset(self, context) -> State:
        if self.backend == "mjx":
            return env.reset(self.scene, context)
        bs = env.validate_context(self.scene, context)
        ctx = jax.tree.map(lambda x: np.asarray(x, np.float64), context)
        if bs:
            states = [env.initial_state(self.scene, jax.tree.map(lambda x, b=b: x[b], ctx), xp=np)
                      for b in range(bs[0])]
            s = jax.tree.map(lambda *x: np.stack(x), *states)
        else:
            s = env.initial_state(self.scene, ctx, xp=np)
        return self._settle(_np_state(s), bs)

    def step(self, state: State, action) -> State:
        if self.backend == "mjx":
            return env.step(self.scene, state, action)
        bs = env._check_state(self.scene, state)
        a = env.validate_actions(self.scene, action, bs, seq=False)
        return self._run(state, a[..., None, :, :], bs)[0]

    def rollout(self, state: State, actions) -> tuple[State, RolloutOutputs]:
        if self.backend == "mjx":
            return env.rollout(self.scene, state, actions)
        bs = env._check_state(self.scene, state)
        return self._run(state, env.validate_actions(self.scene, actions, bs, seq=True), bs)

    def release(self, state: State) -> State:
        if self.backend == "mjx":
            return env.release(self.scene, state)
        bs = env._check_state(self.scene, state)
        return self._settle(env.release_state(self.scene, _np_state(state), xp=np), bs)

    # -- C backend ----------------------------------------------------------------------------

    def _model_list(self, ctx, B: int):
        """The ``MjModel`` of each of the B environments of batched context ``ctx``: the scene's
        own, or with a per-context size (``scene.lattice``) a copy scaled to that size
        (``sim.scene.sized_model``), cached by the scale's value (``mujoco.rollout`` takes one
        model per environment)."""
        sc = self.scene
        if sc.lattice is None:
            return sc.mj_model
        axes, iso = sc.scale(ctx, np)
        axes = np.broadcast_to(np.asarray(axes, np.float64), (B, 3))
        iso = np.broadcast_to(np.asarray(iso, np.float64), (B,))
        pose = sc.pose(ctx, np)
        poses = np.zeros((B, 3)) if pose is None else np.broadcast_to(
            np.asarray(pose, np.float64), (B, 3))
        out = []
        for a, i, p in zip(axes, iso, poses, strict=True):
            key = (*(float(x) for x in a), float(i), *(float(x) for x in p))
            if key not in self._models:
                if len(self._models) >= 4096:  # continuous sizes: bound the cache
                    self._models.clear()
                self._models[key] = (sc.mj_model if key == (1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0)
                                     else sized_model(sc.mj_model, sc.lattice, a, i, p))
            out.append(self._models[key])
        return out

    def _settle(self, s: State, bs) -> State:
        if self.scene.settle_steps == 0:
            return s
        a = np.broadcast_to(env.settle_actions(self.scene, np),
                            tuple(bs) + env.settle_actions(self.scene, np).shape)
        return self._run(s, a, bs)[0].replace(step=np.asarray(s.step))

    def _run(self, state: State, actions: np.ndarray, bs) -> tuple[State, RolloutOutputs]:
        """C rollout of ``actions (*bs, A, G, 6)``; returns final state + per-action outputs."""
        sc, m = self.scene, self.scene.mj_model
        s = _np_state(state)
        if not bs:  # add a batch dim of 1
            s = jax.tree.map(lambda x: x[None], s)
            actions = actions[None]
        B, A = actions.shape[:2]
        models = self._model_list(s.context, B)
        K = sc.steps_per_action
        gid = sc.gripper_mocap_ids
        init = np.zeros((B, self._nfull))
        f = self._full
        init[:, f[int(_S.mjSTATE_TIME)]] = s.time.reshape(B, 1)
        init[:, f[int(_S.mjSTATE_QPOS)]] = s.qpos
        init[:, f[int(_S.mjSTATE_QVEL)]] = s.qvel
        ctrl = np.zeros((B, K, self._nctrl))
        ctrl[:, :, self._ctrl[int(_S.mjSTATE_EQ_ACTIVE)]] = s.eq_active[:, None].astype(float)
        mpos, mquat = s.mocap_pos.copy(), s.mocap_quat.copy()
        outs, warm = [], s.qacc_warmstart
        contact_all = np.zeros(B, bool)
        unstable = s.unstable.astype(bool) | ~(np.isfinite(s.qpos).all(-1)
                                                 & np.isfinite(s.qvel).all(-1))
        for k in range(A):
            gp, gq = env.gripper_trajectory(mpos[:, gid], mquat[:, gid],
                                            actions[:, k].astype(np.float64), K, xp=np)
            gp, gq = np.moveaxis(gp, 0, 1), np.moveaxis(gq, 0, 1)  # (B, K, G, .)
            mp = np.broadcast_to(mpos[:, None], (B, K) + mpos.shape[1:]).copy()
            mq = np.broadcast_to(mquat[:, None], (B, K) + mquat.shape[1:]).copy()
            mp[:, :, gid], mq[:, :, gid] = gp, gq
            ctrl[:, :, self._ctrl[int(_S.mjSTATE_MOCAP_POS)]] = mp.reshape(B, K, -1)
            ctrl[:, :, self._ctrl[int(_S.mjSTATE_MOCAP_QUAT)]] = mq.reshape(B, K, -1)
            traj, _ = self._pool.rollout(models, self._datas, init, ctrl, control_spec=_CTRL_SPEC,
                                         nstep=K, initial_warmstart=warm)
            qpos = traj[:, :, f[int(_S.mjSTATE_QPOS)]]
            qvel = traj[:, :, f[int(_S.mjSTATE_QVEL)]]
            # MuJoCo C resets a diverged env to qpos0 / time 0 and carries on: catch it by time
            t = traj[:, :, f[int(_S.mjSTATE_TIME)]][..., 0]
            want = init[:, f[int(_S.mjSTATE_TIME)]] + m.opt.timestep * np.arange(1, K + 1)
            was_reset = ~np.isclose(t, want, rtol=0, atol=m.opt.timestep / 2).all(1)
            ctx_k = jax.tree.map(lambda x: np.asarray(x)[:, None], s.context)
            parts = sc.particles_from_qpos(qpos, ctx_k)  # (B, K, P, 3)
            contact = np.asarray(env.contact_fn(sc, parts, ctx_k, xp=np)).any(1)
            with np.errstate(invalid="ignore"):
                speed = np.abs(qvel).max(axis=(1, 2))
            finite = np.isfinite(qpos[:, -1]).all(-1) & np.isfinite(qvel[:, -1]).all(-1)
            peak = np.where(np.isfinite(speed), speed, np.inf)
            unstable = unstable | ~finite | ~(peak <= sc.max_speed) | was_reset
            mpos, mquat = mp[:, -1], mq[:, -1]
            init = traj[:, -1].copy()
            warm = None
            contact_all = contact
            outs.append(dict(particles=parts[:, -1], tool_contact=contact,
                             gripper_pos=mpos[:, gid], gripper_quat=mquat[:, gid],
                             unstable=unstable.copy(), peak_speed=peak))
        last = outs[-1]
        final = s.replace(
            qpos=init[:, f[int(_S.mjSTATE_QPOS)]], qvel=init[:, f[int(_S.mjSTATE_QVEL)]],
            qacc_warmstart=np.zeros_like(s.qvel), mocap_pos=mpos, mocap_quat=mquat,
            time=init[:, f[int(_S.mjSTATE_TIME)]][:, 0], particles=last["particles"],
            gripper_pos=last["gripper_pos"], gripper_quat=last["gripper_quat"],
            tool_contact=contact_all, unstable=unstable, peak_speed=last["peak_speed"],
            step=s.step + A)
        out = RolloutOutputs(**{k: np.stack([o[k] for o in outs], 1) for k in outs[0]})
        if not bs:
            final = jax.tree.map(lambda x: x[0], final)
            out = jax.tree.map(lambda x: x[0], out)
        return final, out


def _np_state(state: State) -> State:
    def conv(x):
        a = np.asarray(x)
        return a.astype(np.float64) if a.dtype.kind == "f" else a.copy()

    return jax.tree.map(conv, state)
