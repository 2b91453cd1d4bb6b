"""sim.mjx_step.make_step: the specialised MJX step gives mjx.step's trajectory."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from diffdef_jax.sim import build_scene
from diffdef_jax.sim.mjx_step import (
    ConstraintJacobian,
    RowSparse,
    make_step,
    two_site_slide_tendons,
    unsupported_reason,
)


def _trajectories(task, n=40, **physics):
    sc = build_scene(task)
    if physics:
        cfg = sc.cfg
        sc = build_scene(task, dataclasses.replace(
            cfg, physics=dataclasses.replace(cfg.physics, **physics)))
    m = sc.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx, dx = mjx.put_model(m), mjx.put_data(m, d)
    gid = jnp.asarray(sc.gripper_mocap_ids)
    fast = make_step(m)
    assert fast is not mjx.step  # the specialised path is the one under test

    def roll(step, eps=0.0):
        def body(d, _):
            d = d.replace(mocap_pos=d.mocap_pos.at[gid, 2].add(2e-4))  # lift the grippers
            d = step(mx, d)
            return d, (d.qpos, d.ten_length)
        return jax.lax.scan(body, dx.replace(qpos=dx.qpos + eps), None, length=n)[1]

    # the float32 noise floor: mjx.step itself from starts perturbed by +-1e-7 m (one sign alone
    # under-reads it: 3.5e-5 vs 6.2e-5 m on the disc tissue)
    return jax.jit(lambda: (roll(mjx.step), roll(fast), roll(mjx.step, 1e-7),
                            roll(mjx.step, -1e-7)))(), sc


@pytest.mark.parametrize("task,physics", [
    ("packaging", {}),
    pytest.param("retraction", {}, marks=pytest.mark.slow),
    pytest.param("packaging", {"solver": "Newton"}, marks=pytest.mark.slow),  # dense rows
])
def test_fast_step_matches_mjx_step(task, physics):
    ((q_ref, len_ref), (q, length), (q_eps, _), (q_neg, _)), sc = _trajectories(task, **physics)
    assert two_site_slide_tendons(sc.mj_model)
    assert np.all(np.isfinite(q))
    moved = float(jnp.abs(q_ref[-1] - q_ref[0]).max())
    assert moved > 1e-3  # the grippers really pulled the object
    # equal up to float32 round-off: no farther from mjx.step than mjx.step is from itself
    # after a 1e-7 m nudge (that floor is ~1e-4 m here; a wrong term gives millimetres)
    floor = max(float(jnp.abs(q_eps - q_ref).max()), float(jnp.abs(q_neg - q_ref).max()), 1e-6)
    assert floor < 5e-4
    np.testing.assert_allclose(q, q_ref, atol=2 * floor)
    np.testing.assert_allclose(length, len_ref, atol=2 * floor)


def test_unsupported_models_fall_back_to_mjx_step():
    sc = build_scene("packaging")
    m = sc.mj_model
    rk4 = mujoco.MjModel.from_xml_string(
        "<mujoco><option integrator='RK4'/><worldbody><body><joint type='slide'/>"
        "<geom size='.1'/></body></worldbody></mujoco>")
    assert make_step(rk4) is mjx.step
    assert unsupported_reason(rk4) == "integrator is not Euler"
    assert unsupported_reason(m) is None
    hinge = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='hinge'/><geom size='.1'/>"
        "<site name='a'/></body><site name='b' pos='1 0 0'/></worldbody>"
        "<tendon><spatial><site site='a'/><site site='b'/></spatial></tendon></mujoco>")
    assert two_site_slide_tendons(m) and not two_site_slide_tendons(hinge)
    assert unsupported_reason(hinge) == "not every joint is a slide"
    friction = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='slide'/><geom size='.1' condim='3'/></body>"
        "</worldbody></mujoco>")
    assert unsupported_reason(friction) == "contacts with friction (condim > 1)"
    assert make_step(friction) is mjx.step


def test_constraint_jacobian_products_match_its_dense_matrix():
    # sparse rows: [2, 0, -1] (cols 0 and 2) and [0, 3, 0] (col 1 twice: 1 + 2 add up); the
    # last entry of row 0 is marked not real (its value must be 0 and it is left out of J.T)
    vals = jnp.array([[2.0, -1.0, 0.0], [1.0, 2.0, 0.0]])
    cols = np.array([[0, 2, 1], [1, 1, 0]])
    real = np.array([[True, True, False], [True, True, False]])
    sp = RowSparse.build(vals, cols, 3, real)
    contact = jnp.array([[0.0, 1.0, 1.0]])
    J = ConstraintJacobian(sparse=sp, contact=contact)
    dense = np.array([[2.0, 0.0, -1.0], [0.0, 3.0, 0.0], [0.0, 1.0, 1.0]])
    np.testing.assert_array_equal(J.dense(), dense)
    assert J.shape == (3, 3) and J.size == 9
    v, f = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, -1.0, 2.0])
    np.testing.assert_allclose(J @ v, [-1.0, 6.0, 5.0])  # dense @ v by hand
    np.testing.assert_allclose(J.T @ f, [1.0, -1.0, 1.5])  # dense.T @ f by hand
    # vmapped over a batch (as inside the jitted step)
    Jb = jax.tree.map(lambda x: jnp.stack([x, 2 * x]) if x.dtype.kind == "f"
                      else jnp.stack([x, x]), J)
    np.testing.assert_allclose(jax.vmap(lambda J, f: J.T @ f)(Jb, jnp.stack([f, f])),
                               [[1.0, -1.0, 1.5], [2.0, -2.0, 3.0]])


def test_env_warns_when_a_scene_falls_back_to_mjx_step():
    from diffdef_jax.sim import env

    sc = build_scene("packaging")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default scene takes the fast step: no warning
        assert env.physics_step(sc) is not mjx.step
    slow = build_scene("packaging")
    slow.mj_model.geom_condim[:] = 3  # contacts with friction: outside the supported set
    with pytest.warns(UserWarning, match=r"condim > 1.*mjx\.step"):
        assert env.physics_step(slow) is mjx.step
