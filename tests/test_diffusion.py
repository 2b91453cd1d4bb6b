"""Schedule, q_sample and the DDPM / DDIM samplers checked against closed-form cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax.diffusion.samplers import ddim_timesteps, run_sampler
from diffdef_jax.diffusion.schedule import linear_schedule, q_sample

SCHED = linear_schedule(100, 1e-4, 0.02)


def test_linear_schedule_values():
    b = np.asarray(SCHED.betas)
    assert b.shape == (100,)
    np.testing.assert_allclose([b[0], b[-1]], [1e-4, 0.02], rtol=1e-6)
    np.testing.assert_allclose(np.diff(b), (0.02 - 1e-4) / 99, rtol=1e-4)
    ab = np.asarray(SCHED.alpha_bars)
    np.testing.assert_allclose(ab[1], (1 - 1e-4) * (1 - b[1]), rtol=1e-6)
    assert np.all(np.diff(ab) < 0)
    bt = np.asarray(SCHED.beta_tilde)
    assert bt[0] == 0.0
    np.testing.assert_allclose(bt[1], (1 - ab[0]) / (1 - ab[1]) * b[1], rtol=1e-3)
    with pytest.raises(ValueError):
        linear_schedule(0)
    with pytest.raises(ValueError):
        linear_schedule(10, 0.1, 0.01)


def test_q_sample_matches_formula_and_variance():
    x0 = jnp.ones((4, 5, 3))
    noise = jax.random.normal(jax.random.key(0), x0.shape)
    t = jnp.array([0, 10, 50, 99])
    xt = q_sample(SCHED, x0, t, noise)
    ab = np.asarray(SCHED.alpha_bars)[np.asarray(t)][:, None, None]
    np.testing.assert_allclose(xt, np.sqrt(ab) + np.sqrt(1 - ab) * np.asarray(noise), rtol=1e-5)
    big = q_sample(SCHED, jnp.zeros((4000, 1, 1)), jnp.full((4000,), 99),
                   jax.random.normal(jax.random.key(1), (4000, 1, 1)))
    assert abs(float(jnp.var(big)) - (1 - float(SCHED.alpha_bars[99]))) < 0.06


def _gaussian_eps(m, s):
    """Exact E[ε | x_t] for data x0 ~ N(m, s²) (per coordinate)."""
    def eps_fn(x, t):
        ab = SCHED.alpha_bars[t]
        return jnp.sqrt(1 - ab) * (x - jnp.sqrt(ab) * m) / (ab * s**2 + 1 - ab)
    return eps_fn


@pytest.mark.parametrize("sampler,steps,eta", [("ddpm", None, 0.0), ("ddim", 25, 0.0),
                                               ("ddim", 50, 1.0)])
def test_samplers_with_exact_eps(sampler, steps, eta):
    """With the exact ε of the data: a point mass is recovered exactly, and N(0, 1) data (the
    schedule's stationary case: q(x_T) = N(0, 1) too) keeps mean 0 and std 1."""
    c = jnp.array([0.5, -1.0, 2.0])

    @jax.jit
    def both(key):
        k1, k2 = jax.random.split(key)
        point = run_sampler(sampler, _gaussian_eps(c, 0.0), SCHED, k1, (64, 8, 3), steps, eta)
        gauss = run_sampler(sampler, _gaussian_eps(0.0, 1.0), SCHED, k2, (4096, 1, 3), steps,
                            eta)
        return point, gauss

    point, gauss = map(np.asarray, both(jax.random.key(0)))
    np.testing.assert_allclose(point, np.broadcast_to(c, point.shape), atol=1e-3)
    assert abs(gauss.mean()) < 0.03
    # strided chains with the β̃-type variance slightly under-disperse (discretisation, the
    # effect Analytic-DPM corrects): allow 5%
    assert abs(gauss.std() - 1.0) < (0.03 if steps in (None, 100) else 0.05)


def test_samplers_deterministic_per_key():
    f = jax.jit(lambda k: run_sampler("ddpm", _gaussian_eps(0.0, 1.0), SCHED, k, (2, 4, 3)))
    a, b, c = f(jax.random.key(0)), f(jax.random.key(0)), f(jax.random.key(1))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_ddim_timesteps_and_errors():
    ts = ddim_timesteps(100, 10)
    assert ts[0] == 99 and ts[-1] == 0 and len(ts) == 10 and np.all(np.diff(ts) < 0)
    assert list(ddim_timesteps(100, 1)) == [0]
    with pytest.raises(ValueError, match="DDIM steps"):
        ddim_timesteps(100, 0)
    with pytest.raises(ValueError, match="unknown sampler"):
        run_sampler("euler", _gaussian_eps(0.0, 1.0), SCHED, jax.random.key(0), (1, 1, 3))
    with pytest.raises(ValueError, match="ddpm runs all"):
        run_sampler("ddpm", _gaussian_eps(0.0, 1.0), SCHED, jax.random.key(0), (1, 1, 3), 10)


def test_terminal_offset_hand_case():
    from diffdef_jax.diffusion.schedule import linear_schedule, terminal_offset

    sched = linear_schedule(100, 1e-4, 0.02)
    ab = float(np.asarray(sched.alpha_bars)[-1])
    assert ab == pytest.approx(np.prod(1 - np.linspace(1e-4, 0.02, 100)), rel=1e-5)
    assert ab == pytest.approx(0.3636, abs=1e-3)  # the original's schedule keeps 60% of x_0
    cloud = np.array([[2.0, 0, 0], [4.0, 0, 0], [3.0, 1, 0], [3.0, -1, 0]])  # centroid (3, 0, 0)
    off = terminal_offset(sched, np.stack([cloud, cloud - [3.0, 0, 0]]))
    np.testing.assert_allclose(off, [np.sqrt(ab) * 3 / np.sqrt(1 - ab), 0.0], rtol=1e-5)
    # a schedule that destroys the signal leaves (almost) no offset
    assert terminal_offset(linear_schedule(100, 1e-4, 0.15), cloud) < 0.06


def test_cosine_schedule_values():
    """Nichol & Dhariwal's closed form: ᾱ_t = f(t) / f(0), β clipped at max_beta, ᾱ_T ≈ 0;
    a DiffDef naming it samples from that schedule and an unknown name is refused."""
    from diffdef_jax.diffusion.schedule import cosine_schedule, make_schedule
    from diffdef_jax.models.diffdef import DiffDef

    sched = cosine_schedule(100)
    f = lambda t: np.cos((t / 100 + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    ab = np.asarray(sched.alpha_bars, np.float64)
    np.testing.assert_allclose(ab[:99], f(np.arange(1, 100)) / f(0), rtol=1e-5)
    b = np.asarray(sched.betas)
    assert b[-1] == pytest.approx(0.999) and np.all(np.diff(b) > 0)
    assert ab[-1] < 1e-4 and np.sum(np.sqrt(1 - ab) < 0.2) == 12
    assert np.sum(np.sqrt(1 - np.asarray(linear_schedule(100, 1e-4, 0.12).alpha_bars)) < 0.2) == 8
    np.testing.assert_array_equal(make_schedule("cosine", 100, 1e-4, 0.12).betas, sched.betas)
    np.testing.assert_array_equal(make_schedule("linear", 100, 1e-4, 0.12).betas,
                                  linear_schedule(100, 1e-4, 0.12).betas)
    m = DiffDef(zdim=4, goal_widths=(8,), head_widths=(8,), enc_widths=(8,), cond_dim=8,
                net_widths=(8,), schedule_kind="cosine")
    np.testing.assert_array_equal(m.schedule.alpha_bars, sched.alpha_bars)
    with pytest.raises(ValueError, match="unknown schedule 'sigmoid'"):
        DiffDef(zdim=4, goal_widths=(8,), head_widths=(8,), enc_widths=(8,), cond_dim=8,
                net_widths=(8,), schedule_kind="sigmoid")
    with pytest.raises(ValueError, match="max_beta"):
        cosine_schedule(100, max_beta=1.0)
