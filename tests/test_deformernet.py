"""DeformerNet: mask helper, two-gripper actions, the loss's definition, and a short run that
learns a synthetic translation mapping far better than predicting the mean."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from diffdef_jax.geometry import geodesic_angle, manipulation_mask, rotation_6d_to_matrix
from diffdef_jax.models.deformernet import DeformerNet, deformernet_loss, predict_action
from diffdef_jax.train.loop import train

# one local SA layer + the global one keeps compile time down (test_pointconv covers stacks)
TINY = dict(hidden=(64, 32), num_points=(16,), num_neighbors=(8,), mlps=((32,),),
            global_mlp=(32,), weight_hidden=(8,), weight_channels=4)


def test_manipulation_mask_hand_case():
    mask = jax.jit(manipulation_mask, static_argnames="k")
    cloud = jnp.array([[float(i), 0.0, 0.0] for i in range(10)])
    m = mask(cloud, jnp.array([2.2, 0.0, 0.0]), k=3)
    np.testing.assert_array_equal(np.asarray(m), [0, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    two = mask(cloud, jnp.array([[0.0, 0, 0], [9.0, 0, 0]]), k=2)
    np.testing.assert_array_equal(np.asarray(two), [1, 1, 0, 0, 0, 0, 0, 0, 1, 1])
    batched = mask(jnp.stack([cloud, cloud]), jnp.array([[2.2, 0, 0], [9.0, 0, 0]]), k=3)
    assert batched.shape == (2, 10) and float(batched.sum()) == 6.0
    with pytest.raises(ValueError, match="k must be"):
        manipulation_mask(cloud, jnp.zeros(3), k=11)


def _synthetic(key, b, n=32, max_t=0.02):
    """goal = current translated by t (|t_i| <= max_t m), identity rotation."""
    k1, k3, k4 = jax.random.split(key, 3)
    cur = 0.05 * jax.random.normal(k1, (b, n, 3))
    t = jax.random.uniform(k3, (b, 1, 3), minval=-max_t, maxval=max_t)
    grip = cur[jnp.arange(b), jax.random.randint(k4, (b,), 0, n)]
    return {"current": cur, "mask": manipulation_mask(cur, grip, k=8), "goal": cur + t,
            "translation": t, "rotvec": jnp.zeros((b, 1, 3))}


@nnx.jit
def _evaluate(model, batch):
    loss, metrics = deformernet_loss(model, batch)
    cur4 = jnp.concatenate([batch["current"], batch["mask"][..., None]], -1)
    return loss, metrics, model(cur4, batch["goal"])


@pytest.fixture(scope="module")
def held():
    return _synthetic(jax.random.key(2), 64)


def test_two_gripper_actions():
    model = DeformerNet(num_grippers=2, **TINY)
    data = _synthetic(jax.random.key(0), 3)
    act = nnx.jit(lambda m, c, k, g: predict_action(m, c, g, mask=k, max_angle=np.pi / 6))(
        model, data["current"], data["mask"], data["goal"])
    assert act.shape == (3, 2, 6)
    assert np.all(np.isfinite(np.asarray(act)))
    assert float(jnp.linalg.norm(act[..., 3:], axis=-1).max()) <= np.pi / 6 + 1e-5
    assert float(jnp.abs(act[:, 0] - act[:, 1]).max()) > 0  # two distinct heads
    with pytest.raises(ValueError, match="num_grippers"):
        DeformerNet(num_grippers=3, **TINY)


def test_loss_matches_definition_and_learns_translation(held):
    data = _synthetic(jax.random.key(1), 256)
    model = DeformerNet(**TINY)
    before, _, raw = _evaluate(model, held)
    # loss = MSE(translation in mm) + 54.65 * mean geodesic angle, from the raw outputs
    mse = np.mean((np.asarray(raw[..., :3]) - 1000 * np.asarray(held["translation"])) ** 2)
    geo = np.mean(np.asarray(geodesic_angle(rotation_6d_to_matrix(raw[..., 3:]), jnp.eye(3))))
    assert float(before) == pytest.approx(mse + 54.65 * geo, rel=1e-4)
    with pytest.raises(ValueError, match="mask"):
        deformernet_loss(model, {k: v for k, v in held.items() if k != "mask"})

    train(model, deformernet_loss, data, steps=300, batch_size=32, lr_init=3e-3, lr_final=3e-4,
          progress=False)
    after, metrics, _ = _evaluate(model, held)
    t = np.asarray(held["translation"]) * 1000
    baseline = np.linalg.norm(t - np.asarray(data["translation"]).mean(0) * 1000, axis=-1).mean()
    err = float(metrics["trans_err_mm"])
    print(f"held-out translation error {err:.2f} mm vs predict-the-mean {baseline:.2f} mm; "
          f"rotation {float(metrics['rot_geodesic']):.3f} rad; loss {float(before):.1f} -> "
          f"{float(after):.1f}")
    assert float(after) < 0.3 * float(before)
    assert err < 0.5 * baseline
    assert float(metrics["rot_geodesic"]) < 0.1


def test_gin_model_files_bind_design_sizes():
    import gin

    import diffdef_jax.models.defgoalnet  # noqa: F401  (registers DefGoalNet)
    from diffdef_jax.config import CONFIG_DIR

    gin.clear_config()
    try:
        gin.parse_config_files_and_bindings(
            [str(CONFIG_DIR / "models" / "defgoalnet.gin"),
             str(CONFIG_DIR / "models" / "deformernet.gin")], [])
        assert gin.query_parameter("diffdef_jax.models.DeformerNet.hidden") == (256, 128, 64)
        assert gin.query_parameter("diffdef_jax.models.DeformerNet.num_points") == (512, 128)
        assert gin.query_parameter("diffdef_jax.models.deformernet_loss.rot_weight") == 54.65
        assert gin.query_parameter("diffdef_jax.models.DefGoalNet.hidden") == (256, 256)
        assert gin.query_parameter("diffdef_jax.models.DefGoalNet.num_neighbors") == (32, 64)
    finally:
        gin.clear_config()
