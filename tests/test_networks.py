"""Option policy networks (Eq. 7) and the K-head option-set policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypejax.networks import (
    NUM_FEATURES,
    MeanEmbeddingPolicy,
    MLPPolicy,
    OptionSetPolicy,
    object_features,
    option_observation,
    option_params,
)

K, A, F = 3, 5, 2 * NUM_FEATURES


def _init(net, x, seed=1):
    # Jitted: eager flax init dispatches (and compiles) every op separately.
    return jax.jit(net.init)(jax.random.key(seed), x)


def _obs(key, batch=(7,)):
    k = jax.random.randint(key, batch, 0, K)
    feats = jax.random.normal(jax.random.fold_in(key, 1), batch + (F,))
    return jnp.concatenate([jax.nn.one_hot(k, K), feats], axis=-1), k, feats


@pytest.mark.parametrize("net", [MeanEmbeddingPolicy(A, embed_dim=32), MLPPolicy(A, (16, 16))])
def test_shapes_and_jit(net):
    x = jax.random.normal(jax.random.key(0), (4, 6, F))
    params = _init(net, x, 1)
    logits, value = net.apply(params, x)
    assert logits.shape == (4, 6, A) and value.shape == (4, 6)
    jl, jv = jax.jit(net.apply)(params, x)
    np.testing.assert_allclose(jl, logits, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jv, value, rtol=1e-5, atol=1e-6)
    l1, v1 = net.apply(params, x[0, 0])
    assert l1.shape == (A,) and v1.shape == ()


def test_mean_embedding_matches_eq7_by_hand():
    net = MeanEmbeddingPolicy(A, embed_dim=8)
    x = jax.random.normal(jax.random.key(0), (F,))
    p = _init(net, x, 1)["params"]
    psi = x.reshape(NUM_FEATURES, 2)
    h = jax.nn.relu(psi @ p["W_emb"]["kernel"] + p["W_emb"]["bias"]).mean(0)
    want = h @ p["W_ff"]["kernel"] + p["W_ff"]["bias"]  # Eq. (7) logits
    got, _ = net.apply({"params": p}, x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_mean_embedding_permutation_invariant():
    net = MeanEmbeddingPolicy(A, embed_dim=32)
    x = jax.random.normal(jax.random.key(0), (9, F))
    params = _init(net, x, 1)
    # Non-trivial outputs (the default logit init is small): scale W_ff.
    params = jax.tree_util.tree_map_with_path(
        lambda path, v: v * 100 if "W_ff" in jax.tree_util.keystr(path) else v, params
    )
    logits, value = net.apply(params, x)
    perm = np.array([3, 0, 4, 1, 2])
    xp = x.reshape(9, NUM_FEATURES, 2)[:, perm].reshape(9, F)
    lp, vp = net.apply(params, xp)
    np.testing.assert_allclose(lp, logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(vp, value, rtol=1e-5, atol=1e-5)
    # ... but not invariant to swapping the two coordinates of one feature.
    xs = x.reshape(9, NUM_FEATURES, 2)[:, :, ::-1].reshape(9, F)
    assert not np.allclose(net.apply(params, xs)[0], logits, atol=1e-3)


def test_option_set_selects_head_k():
    base = MeanEmbeddingPolicy(A, embed_dim=16)
    net = OptionSetPolicy(K, base)
    x, k, feats = _obs(jax.random.key(0))
    params = _init(net, x, 1)
    leaves = jax.tree.leaves(params)
    assert all(leaf.shape[0] == K for leaf in leaves)
    logits, value = jax.jit(net.apply)(params, x)
    assert logits.shape == (7, A) and value.shape == (7,)
    base_apply = jax.jit(base.apply)
    for j in range(K):
        pj = {"params": option_params(params["params"]["options"], j)}
        want_l, want_v = base_apply(pj, feats)
        rows = np.asarray(k == j)
        np.testing.assert_allclose(logits[rows], want_l[rows], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(value[rows], want_v[rows], rtol=1e-5, atol=1e-6)
    # Heads are initialised independently (different keys per head).
    w = leaves[-1]
    assert not np.allclose(w[0], w[1])


def test_option_set_heads_independent():
    net = OptionSetPolicy(K, MeanEmbeddingPolicy(A, embed_dim=16))
    x, k, _ = _obs(jax.random.key(2), (32,))
    params = _init(net, x, 3)

    def loss(p, mask):
        logits, value = net.apply(p, x)
        return jnp.sum(mask[:, None] * logits) + jnp.sum(mask * value)

    # The loss on samples of option 0 only has zero gradient in heads 1, 2.
    g = jax.jit(jax.grad(loss))(params, (k == 0).astype(jnp.float32))
    for leaf in jax.tree.leaves(g):
        assert np.any(np.asarray(leaf[0]) != 0) or leaf[0].size == 0
        np.testing.assert_array_equal(np.asarray(leaf[1:]), 0.0)
    # Perturbing head 2 leaves the outputs of other options unchanged.
    p2 = jax.tree.map(lambda v: v.at[2].add(1.0), params)
    apply = jax.jit(net.apply)
    l0, v0 = apply(params, x)
    l2, v2 = apply(p2, x)
    other = np.asarray(k != 2)
    np.testing.assert_array_equal(np.asarray(l0)[other], np.asarray(l2)[other])
    np.testing.assert_array_equal(np.asarray(v0)[other], np.asarray(v2)[other])
    assert not np.allclose(np.asarray(l0)[~other], np.asarray(l2)[~other])


def test_vmap_equals_batch():
    net = OptionSetPolicy(K, MLPPolicy(A, (8,)))
    x, _, _ = _obs(jax.random.key(4), (5,))
    params = _init(net, x, 5)
    lb, vb = net.apply(params, x)
    lv, vv = jax.jit(jax.vmap(lambda xi: net.apply(params, xi)))(x)
    np.testing.assert_allclose(lb, lv, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vb, vv, rtol=1e-5, atol=1e-6)


def test_features_and_observation():
    src, tar = jnp.array([70.0, 40.0]), jnp.array([60.0, 44.0])
    f = object_features(src, tar, src - jnp.array([0.0, 2.0]), tar - jnp.array([1.0, 1.0]))
    assert f.shape == (NUM_FEATURES, 2)
    np.testing.assert_allclose(f[2], (tar - src) / 84.0)
    np.testing.assert_allclose(f[3], jnp.array([0.0, 2.0]) / 4.0)
    obs = option_observation(1, K, f)
    assert obs.shape == (K + F,) and obs.dtype == jnp.float32
    np.testing.assert_array_equal(obs[:K], [0, 1, 0])


def test_bad_input():
    with pytest.raises(ValueError, match="num_options"):
        OptionSetPolicy(0, MLPPolicy(A)).init(jax.random.key(0), jnp.zeros(F))
    with pytest.raises(ValueError, match="L\\*2"):
        MeanEmbeddingPolicy(A).init(jax.random.key(0), jnp.zeros(F + 1))
    with pytest.raises(TypeError, match="float"):
        MLPPolicy(A).init(jax.random.key(0), jnp.zeros(F, jnp.int32))
    with pytest.raises(ValueError, match="one_hot"):
        OptionSetPolicy(K, MLPPolicy(A)).init(jax.random.key(0), jnp.zeros(K))
    with pytest.raises(ValueError, match="shape"):
        object_features(jnp.zeros(3), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
