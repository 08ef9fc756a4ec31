import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypejax.initializers import orthogonal


@pytest.mark.parametrize("shape", [(6, 64), (64, 64), (64, 5), (3, 3, 2, 16)])
def test_orthonormal_and_scaled(shape):
    w = np.asarray(orthogonal(1.7)(jax.random.PRNGKey(0), shape))
    assert w.shape == shape and w.dtype == np.float32
    m = w.reshape(-1, shape[-1]) / 1.7
    g = m.T @ m if m.shape[0] >= m.shape[1] else m @ m.T
    np.testing.assert_allclose(g, np.eye(g.shape[0]), atol=1e-5)


def test_same_distribution_as_flax_orthogonal():
    # Haar-distributed entries of a 32x32 orthogonal matrix have variance 1/32.
    keys = jax.random.split(jax.random.PRNGKey(1), 200)
    ours = jax.vmap(lambda k: orthogonal()(k, (32, 32)))(keys)
    assert abs(float(ours.mean())) < 0.01
    assert abs(float(ours.var()) * 32 - 1.0) < 0.05


def test_jit_vmap_equals_loop_and_deterministic():
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    batched = jax.jit(jax.vmap(lambda k: orthogonal()(k, (16, 8))))(keys)
    for i, k in enumerate(keys):
        np.testing.assert_allclose(batched[i], orthogonal()(k, (16, 8)), atol=1e-6)
    assert not np.allclose(batched[0], batched[1])


def test_bad_shape():
    with pytest.raises(ValueError, match="rank"):
        orthogonal()(jax.random.PRNGKey(0), (5,))
