"""A faster MJX physics step for the particle-lattice scenes: the same result as ``mjx.step``.

``mjx.step`` computes every term of a general model. Timing each of its stages (jitted and
vmapped at B = 32, retraction scene, CPU) showed that most of a step goes to terms that are zero
or constant for our scenes (``bench/sim_throughput.py``'s "stock mjx.step" row is the A/B):

* tendon armature: ``tendon_bias`` builds the time derivative of every tendon Jacobian and
  ``tendon_armature`` adds ``J^T diag(armature) J`` to the mass matrix, although every tendon's
  armature is 0 (the lattice edges are tendons held by equality constraints);
* the tendon Jacobian: each edge is a two-site spatial tendon between particles that move by
  world-axis slide joints only, so a site's Jacobian is constant and the tendon Jacobian is the
  unit edge direction times a constant site-Jacobian difference; ``mjx`` instead computes two
  point Jacobians per tendon per step;
* ``xfrc_applied``: summed over all bodies every step although the env never applies Cartesian
  forces (this step ignores ``xfrc_applied``; ``qfrc_applied`` still counts).

:func:`make_step` checks these conditions on the ``MjModel`` once and returns a step function
that skips or specialises only what provably does not change the result; anything else runs
MJX's own stage. The stages come from ``mujoco.mjx._src`` (the pinned mujoco-mjx version); a
test compares the trajectory with ``mjx.step`` on both scenes.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, forward, passive, smooth, solver

_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_WRAP_SITE = int(mujoco.mjtWrap.mjWRAP_SITE)


def two_site_slide_tendons(m: mujoco.MjModel) -> bool:
    """True when every tendon is one straight two-site segment and every joint is a slide."""
    return bool(m.ntendon > 0 and np.all(m.jnt_type == _SLIDE) and np.all(m.tendon_num == 2)
                and np.all(m.wrap_type == _WRAP_SITE))


def _site_jacobian_difference(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sites of each tendon ``(T,)``, ``(T,)`` and ``J(site1) - J(site0)``: ``(T, 3, nv)``.

    With slide joints only, a point's Jacobian does not depend on the configuration, so it is
    read once from MuJoCo C at ``qpos0``.
    """
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    jac = np.zeros((m.nsite, 3, m.nv))
    for s in range(m.nsite):
        mujoco.mj_jacSite(m, d, jac[s], None, s)
    s0 = m.wrap_objid[m.tendon_adr]
    s1 = m.wrap_objid[m.tendon_adr + 1]
    same = m.site_bodyid[s0] == m.site_bodyid[s1]
    jdif = jac[s1] - jac[s0]
    jdif[same] = 0.0  # as mjx: a tendon within one body has no moment
    return s0, s1, jdif


def _tendon_fn(m: mujoco.MjModel) -> Callable:
    s0, s1, jdif = _site_jacobian_difference(m)

    def tendon(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        dif = d.site_xpos[s1] - d.site_xpos[s0]
        length = jnp.linalg.norm(dif, axis=-1)
        unit = jnp.where((length < mujoco.mjMINVAL)[:, None], jnp.array([1.0, 0.0, 0.0]),
                         dif / jnp.maximum(length, mujoco.mjMINVAL)[:, None])
        moment = jnp.einsum("tk,tkv->tv", unit, jnp.asarray(jdif, dif.dtype))
        # wrap_xpos / wrap_obj (visualisation only) are left as they were
        return d.tree_replace({"ten_length": length, "_impl.ten_J": moment})

    return tendon


def make_step(m: mujoco.MjModel) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """``step(mx, d) -> d`` equal to ``mjx.step`` for ``m`` (Euler integrator), skipping the
    terms listed in the module docstring where ``m`` makes them zero or constant; falls back to
    ``mjx.step`` for models outside the supported set (other integrators, sensors)."""
    if m.opt.integrator != int(mujoco.mjtIntegrator.mjINT_EULER) or m.nsensor:
        return mjx.step
    no_armature = not np.any(m.tendon_armature)
    tendon = _tendon_fn(m) if two_site_slide_tendons(m) else smooth.tendon

    def fwd_position(mx, d):
        d = smooth.kinematics(mx, d)
        d = smooth.com_pos(mx, d)
        d = smooth.camlight(mx, d)
        d = tendon(mx, d)
        d = smooth.crb(mx, d)
        if not no_armature:
            d = smooth.tendon_armature(mx, d)
        d = smooth.factor_m(mx, d)
        d = collision_driver.collision(mx, d)
        d = constraint.make_constraint(mx, d)
        return smooth.transmission(mx, d)

    def fwd_velocity(mx, d):
        d = d.tree_replace({"_impl.actuator_velocity": d._impl.actuator_moment @ d.qvel,
                            "_impl.ten_velocity": d._impl.ten_J @ d.qvel})
        d = smooth.com_vel(mx, d)
        d = passive.passive(mx, d)
        d = smooth.rne(mx, d)
        if not no_armature:
            d = smooth.tendon_bias(mx, d)
        return d

    def fwd_acceleration(mx, d):
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        return d.replace(qfrc_smooth=qfrc_smooth,
                         qacc_smooth=smooth.solve_m(mx, d, qfrc_smooth))

    def step(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        d = fwd_position(mx, d)
        d = fwd_velocity(mx, d)
        d = forward.fwd_actuation(mx, d)
        d = fwd_acceleration(mx, d)
        if d._impl.efc_J.size == 0:
            d = d.replace(qacc=d.qacc_smooth)
        else:
            d = solver.solve(mx, d)
        return forward.euler(mx, d)

    return jax.named_call(step, name="diffdef_mjx_step")
