"""DiffDef's diffusion frame (fitted to the training goals, saved with the model), the goal-model
stage's x_T check, the fitted latent prior and its sampling path (tiny sizes, CPU)."""

import types

import gin
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdef_jax import sampling
from diffdef_jax.experiment.stages import check_terminal_offset
from diffdef_jax.models import diffdef_sampling as dsamp
from diffdef_jax.models.diffdef import DiffDef, build_for_data, diffdef_loss, fit_goal_frame
from diffdef_jax.normalize import normalize
from diffdef_jax.synthetic import training_arrays, two_mode_dataset
from diffdef_jax.train.loop import train

TINY = dict(zdim=4, goal_widths=(16, 32), head_widths=(16,), enc_widths=(16, 32), cond_dim=16,
            net_widths=(16, 32, 16), num_steps=20)
CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)


@pytest.fixture(autouse=True, scope="module")
def _clean_gin():
    gin.clear_config()
    yield
    gin.clear_config()


def test_terminal_offset_check_hand_case():
    """One step with β = 0.75 keeps sqrt(ᾱ_T) = 0.5 of x_0 with std sqrt(0.75); a goal whose
    centroid sits 3 current-cloud stds away (the cube's scalar std is 1) is then
    0.5·3/sqrt(0.75) = sqrt(3) std from N(0, I). The fitted frame centres it (offset 0)."""
    data = {"current": (CUBE + 5.0)[None], "context": CUBE[None],
            "goal": (CUBE + [8.0, 5.0, 5.0])[None]}
    sizes = {**TINY, "num_steps": 1, "beta_1": 0.75, "beta_T": 0.75}
    original = DiffDef(**sizes, fit_frame=False)
    logs = []
    off = check_terminal_offset(original, data, logs.append, limit=2.0)
    assert off == pytest.approx(np.sqrt(3.0), rel=1e-5) and "1.73 std" in logs[0]
    with pytest.raises(ValueError, match=r"x_T sits 1\.73 std .*max_terminal_offset = 0\.5"):
        check_terminal_offset(original, data, logs.append, limit=0.5)
    assert check_terminal_offset(original, data, logs.append, limit=None) == pytest.approx(off)
    fitted = build_for_data(data, **sizes)
    assert fitted.config["goal_shift"] == pytest.approx((3.0, 0.0, 0.0))
    assert fitted.config["goal_scale"] == pytest.approx(1.0)
    assert check_terminal_offset(fitted, data, logs.append, limit=0.5) == pytest.approx(0, abs=1e-6)


def test_context_origin_subtracts_each_context_centroid():
    """goal_origin = 'context': x_0 is the goal less its own context's centroid (in the current
    cloud's frame), then the fitted shift and scale; a goal that moves with its context gives
    the same x_0."""
    key = jax.random.key(3)
    cur = jax.random.normal(key, (4, 32, 3))
    ctx = jax.random.normal(jax.random.fold_in(key, 1), (4, 16, 3)) + jnp.arange(4.0)[:, None,
                                                                                   None]
    shape = 0.1 * jax.random.normal(jax.random.fold_in(key, 2), (1, 24, 3))
    goal = shape + jnp.mean(ctx, 1, keepdims=True)  # the same shape at each context's centre
    data = {"current": cur, "context": ctx, "goal": goal}
    model = build_for_data(data, **TINY, goal_origin="context")
    x0 = np.asarray(model.diffusion_targets(cur, ctx, goal))
    cur_n, ctx_n, goal_n, _ = normalize(cur, ctx, goal)
    want = (np.asarray(goal_n - jnp.mean(ctx_n, 1, keepdims=True))
            - np.asarray(model.config["goal_shift"])) / model.config["goal_scale"]
    np.testing.assert_allclose(x0, want, atol=1e-5)
    np.testing.assert_allclose(model.x_to_goal(model.goal_to_x(goal_n, ctx_n), ctx_n), goal_n,
                               atol=1e-5)
    plain = build_for_data(data, **TINY)  # the current cloud's origin: the context ignored
    np.testing.assert_allclose(plain.goal_to_x(goal_n, ctx_n), plain.goal_to_x(goal_n, 0 * ctx_n))
    with pytest.raises(ValueError, match="goal_origin"):
        DiffDef(**TINY, goal_origin="box")


def test_goal_frame_is_fitted_saved_and_used(tmp_path):
    ds = two_mode_dataset(jax.random.key(0), 16, 32, 16, offset=1.0)
    fitted = fit_goal_frame(ds["current"], ds["context"], ds["goal"])
    _, context_n, goal_n, _ = normalize(ds["current"], ds["context"], ds["goal"])
    g = np.asarray(goal_n).reshape(-1, 3)
    np.testing.assert_allclose(fitted["goal_shift"], g.mean(0), rtol=1e-5, atol=1e-6)
    model = build_for_data(ds, **TINY)
    x0 = np.asarray(model.diffusion_targets(ds["current"], ds["context"], ds["goal"]))
    np.testing.assert_allclose(x0.reshape(-1, 3).mean(0), 0.0, atol=1e-5)  # O(1) in its frame
    assert x0.std() == pytest.approx(1.0, rel=1e-4)
    np.testing.assert_allclose(model.x_to_goal(model.goal_to_x(goal_n, context_n), context_n),
                               goal_n, atol=1e-5)
    assert build_for_data(ds, **TINY, fit_frame=False).config["goal_scale"] == 1.0
    # the frame is part of model_config.json: a loaded model samples in the same frame
    train(model, diffdef_loss, training_arrays(ds), steps=2, batch_size=4,
          workdir=str(tmp_path / "w"), progress=False, tensorboard=False)
    loaded = sampling.load_model(tmp_path / "w")
    assert loaded.config == model.config and loaded.config["goal_scale"] != 1.0
    kw = dict(num_samples=2, sampler="ddim", steps=3)
    a = sampling.sample_goals(model, jax.random.key(1), ds["current"][0], ds["context"][0], **kw)
    b = sampling.sample_goals(loaded, jax.random.key(1), ds["current"][0], ds["context"][0], **kw)
    np.testing.assert_allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="goal_scale"):
        DiffDef(**TINY, goal_scale=0.0)
    with pytest.raises(ValueError, match="goal_shift"):
        DiffDef(**TINY, goal_shift=(0.0, np.nan, 0.0))


def test_fit_latent_prior_recovers_a_two_cluster_posterior():
    rng = np.random.default_rng(0)
    means = np.array([[3.0, 0.0], [-2.0, 1.0]])
    which = rng.random(400) < 0.3
    mu = np.where(which[:, None], means[0], means[1]) + 0.1 * rng.standard_normal((400, 2))
    logvar = np.full_like(mu, np.log(0.04))  # each posterior's own variance 0.04
    p = dsamp.fit_latent_prior(mu, logvar, 2, seed=0)
    order = np.argsort(-p["means"][:, 0])
    np.testing.assert_allclose(p["means"][order], means, atol=0.05)
    np.testing.assert_allclose(p["weights"][order], [which.mean(), 1 - which.mean()], atol=1e-3)
    # the component variance is the means' spread (0.01) plus the posteriors' own (0.04)
    np.testing.assert_allclose(np.exp(p["logvars"]), 0.05, rtol=0.2)
    one = dsamp.fit_latent_prior(mu, logvar, 1)
    np.testing.assert_allclose(one["means"][0], mu.mean(0), atol=1e-5)
    np.testing.assert_allclose(np.exp(one["logvars"][0]), mu.var(0) + 0.04, rtol=1e-4)
    assert len(dsamp.fit_latent_prior(mu[:3], logvar[:3], 8)["weights"]) == 3  # capped at n


def test_prior_sampling_path(tmp_path):
    ds = two_mode_dataset(jax.random.key(0), 8, 32, 16)
    model = DiffDef(**TINY, prior_components=2)
    prior = dsamp.fit_model_prior(model, ds["current"], ds["context"], ds["goal"])
    assert prior["means"].shape == (2, TINY["zdim"]) and prior["weights"].sum() == pytest.approx(1)
    assert dsamp.fit_model_prior(DiffDef(**TINY, prior_components=0), ds["current"],
                                 ds["context"], ds["goal"]) is None
    cur, ctx = ds["current"][0], ds["context"][0]
    key, kw = jax.random.key(3), dict(num_samples=3, sampler="ddim", steps=4)
    # a one-component prior draws exactly as a one-entry latent bank with its mean and variance
    m, lv = prior["means"][:1] + 2.0, prior["logvars"][:1]
    single = {"weights": np.ones(1, np.float32), "means": m, "logvars": lv}
    a = sampling.sample_goals(model, key, cur, ctx, latent_prior=single, **kw)
    b = sampling.sample_goals(model, key, cur, ctx, latent_bank=(m, lv), **kw)
    np.testing.assert_allclose(a, b, atol=1e-6)
    # the prior's mean reaches the noise predictor; N(0, I) gives other goals
    c = sampling.sample_goals(model, key, cur, ctx, **kw)
    assert not np.allclose(a, c, atol=1e-4)
    # a component of weight 0 is never drawn
    two = {"weights": np.array([1.0, 0.0], np.float32), "means": np.concatenate([m, m + 50]),
           "logvars": np.concatenate([lv, lv])}
    np.testing.assert_allclose(sampling.sample_goals(model, key, cur, ctx, latent_prior=two,
                                                     **kw), a, atol=1e-6)
    # saved beside the checkpoints and loaded back
    assert dsamp.load_latent_prior(tmp_path) is None
    dsamp.save_latent_prior(tmp_path, prior)
    back = dsamp.load_latent_prior(tmp_path)
    for k in prior:
        np.testing.assert_array_equal(back[k], prior[k])
    path = tmp_path / dsamp.LATENT_PRIOR_FILE
    np.testing.assert_allclose(sampling.sample_goals(model, key, cur, ctx, latent_prior=path, **kw),
                               sampling.sample_goals(model, key, cur, ctx, latent_prior=prior,
                                                     **kw), atol=1e-6)
    with pytest.raises(ValueError, match="not both"):
        sampling.sample_goals(model, key, cur, ctx, latent_prior=prior,
                              latent_bank=(m, lv), **kw)
    with pytest.raises(ValueError, match="zdim"):
        sampling.sample_goals(model, key, cur, ctx, latent_prior={
            **prior, "means": prior["means"][:, :2], "logvars": prior["logvars"][:, :2]})
    with pytest.raises(ValueError, match="summing to 1"):
        sampling.sample_goals(model, key, cur, ctx, latent_prior={**prior, "weights":
                                                                  prior["weights"] * 2})
    with pytest.raises(ValueError, match="cannot be read"):
        sampling.sample_goals(model, key, cur, ctx, latent_prior=tmp_path / "none.npz")


def test_evaluation_reads_the_models_prior(tmp_path):
    """``evaluation.latent_prior``: 'model' loads ckpt/latent_prior.npz, 'aggregate' the bank."""
    from diffdef_jax.experiment import stages

    ckpt = tmp_path / "goal_model" / "ckpt"
    ckpt.mkdir(parents=True)
    model = DiffDef(**TINY, prior_components=2)
    plan = types.SimpleNamespace(
        settings={"evaluation": types.SimpleNamespace(latent_prior="model")},
        stages={"goal_model": types.SimpleNamespace(directory=tmp_path / "goal_model")})
    with pytest.raises(ValueError, match="no latent_prior.npz"):
        stages._latent_prior(plan, model, print)
    assert stages._latent_prior(plan, DiffDef(**TINY, prior_components=0), print) is None
    prior = {"weights": np.ones(1, np.float32), "means": np.zeros((1, 4), np.float32),
             "logvars": np.zeros((1, 4), np.float32)}
    dsamp.save_latent_prior(ckpt, prior)
    np.testing.assert_array_equal(stages._latent_prior(plan, model, print)["means"],
                                  prior["means"])
    assert stages._latent_bank(plan, model, print) is None
    plan.settings["evaluation"].latent_prior = "normal"
    assert stages._latent_prior(plan, model, print) is None
