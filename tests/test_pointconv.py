"""PointConv set abstraction: FPS / kNN hand cases, encoder shapes, invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from diffdef_jax.models.pointconv import PointConvEncoder, farthest_point_sample, knn_indices

TINY = dict(num_points=(32, 8), num_neighbors=(8, 8), mlps=((16,), (32,)), global_mlp=(32,),
            weight_hidden=(8,), weight_channels=4, norm="layer")


def test_fps_hand_case_and_batched():
    line = jnp.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]])
    # centroid x = 3.2: start at 10 (idx 4), then 0 (idx 0), then 3 (idx 3, 3 from 0 and 7 from 10)
    np.testing.assert_array_equal(np.asarray(farthest_point_sample(line, 3)), [4, 0, 3])
    x = jax.random.normal(jax.random.key(0), (3, 50, 3))
    idx = jax.jit(farthest_point_sample, static_argnums=1)(x, 20)
    assert idx.shape == (3, 20)
    for b in range(3):
        assert len(set(np.asarray(idx[b]).tolist())) == 20
        np.testing.assert_array_equal(np.asarray(idx[b]),
                                      np.asarray(farthest_point_sample(x[b], 20)))
    with pytest.raises(ValueError, match="num_samples"):
        farthest_point_sample(line, 6)


def test_knn_hand_case():
    pts = jnp.array([[[0.0, 0, 0], [1, 0, 0], [5, 0, 0], [2, 0, 0]]])
    q = jnp.array([[[1.8, 0, 0]]])
    np.testing.assert_array_equal(np.asarray(knn_indices(q, pts, 2))[0, 0], [3, 1])


@pytest.fixture(scope="module")
def encoder():
    enc = PointConvEncoder(4, **TINY, rngs=nnx.Rngs(0))  # LayerNorm path (models default: none)
    graphdef, state = nnx.split(enc)
    fwd = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))
    return enc, state, fwd


def test_encoder_shape_finite_permutation_invariant(encoder):
    enc, state, fwd = encoder
    x = jax.random.normal(jax.random.key(1), (3, 64, 4))
    y = fwd(state, x)
    assert y.shape == (3, enc.out_features) == (3, 32)
    assert np.all(np.isfinite(np.asarray(y)))
    perm = jax.random.permutation(jax.random.key(2), 64)
    np.testing.assert_allclose(np.asarray(fwd(state, x[:, perm])), np.asarray(y), atol=1e-4)
    # items are independent of their batch neighbours
    np.testing.assert_allclose(np.asarray(fwd(state, x[1:2].repeat(3, 0)))[0], np.asarray(y[1]),
                               atol=1e-4)
    # and the feature depends on the input (not a constant)
    assert float(jnp.abs(fwd(state, x[::-1]) - y).max()) > 1e-3


def test_encoder_rejects_wrong_channels(encoder):
    enc, _, _ = encoder
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        enc(jnp.zeros((2, 64, 3)))
    with pytest.raises(ValueError, match="num_points"):
        PointConvEncoder(3, num_points=(8,), num_neighbors=(4, 4), mlps=((8,),),
                         rngs=nnx.Rngs(0))
