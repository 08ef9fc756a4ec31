"""Object extractors: CNN heatmap -> (row, col), masking, parameter flattening."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import lax

from hypejax import extractors as ex

CONFIGS = [
    ex.ExtractorConfig(),  # the original: 84x84, 3x3 then 5x5, argmax
    ex.ExtractorConfig(symmetric=True, head="positive", readout="centroid"),
    ex.ExtractorConfig(k1=1, k2=3, pool=2, symmetric=True, head="separable", readout="centroid"),
    ex.ExtractorConfig(pool=3, readout="soft"),
]


# Jitted once per config: eager op-by-op dispatch of the unrolled convolution
# would dominate the test time.
_apply = jax.jit(ex.apply_extractor, static_argnames=("config", "chunk"))


def _frame_with_square(r, c, size=2, value=255, shape=(84, 84)):
    f = np.zeros(shape, np.uint8)
    f[r : r + size, c : c + size] = value
    return f


def _detector(config):
    """Hand-set weights: hidden = ReLU(x), heatmap = sum of hidden over the kernel."""
    p = ex.init_extractor(jax.random.PRNGKey(0), config)["params"]
    p = jax.tree.map(jnp.zeros_like, p)
    p["w1"] = jnp.ones_like(p["w1"]) * (1.0 if config.k1 == 1 else 0.0)
    if config.k1 > 1:
        c = config.k1 // 2 if not config.symmetric else (config.k1 + 1) // 2 - 1
        p["w1"] = p["w1"].at[c, c].set(1.0)
    if config.readout == "argmax":
        # A unique maximum: the heatmap is the hidden map itself (centre tap).
        c2 = config.k2 // 2 if not config.symmetric else (config.k2 + 1) // 2 - 1
        p["w2"] = p["w2"].at[c2, c2].set(1.0)
    else:
        p["w2"] = jnp.ones_like(p["w2"])
    if "v2" in p:
        p["v2"] = jnp.ones_like(p["v2"])
    return {"params": p}


@pytest.mark.parametrize("config", CONFIGS)
def test_shapes_and_param_count(config):
    params = ex.init_extractor(jax.random.PRNGKey(1), config)
    flat = ex.flatten_params(params)
    assert flat.shape == (ex.num_params(config),)
    pos = _apply(params, jnp.zeros((5, 84, 84), jnp.uint8), config)
    assert pos.shape == (5, 2) and pos.dtype == jnp.float32
    # Same pytree as flax's own init of the module.
    flax_params = jax.eval_shape(ex.ExtractorCNN(config).init, jax.random.PRNGKey(0), jnp.zeros((1, 84, 84)))
    assert jax.tree.structure(flax_params) == jax.tree.structure(params)
    assert jax.tree.map(jnp.shape, flax_params) == jax.tree.map(jnp.shape, params)


def test_original_size():
    # conv 1->3 3x3 + conv 3->1 5x5 with biases: 30 + 76 = 106 parameters.
    assert ex.num_params(ex.ExtractorConfig()) == 106


@pytest.mark.parametrize("config", CONFIGS[:3])
def test_flatten_roundtrip(config):
    params = ex.init_extractor(jax.random.PRNGKey(2), config)
    back = ex.unflatten_fn(config)(ex.flatten_params(params))
    jax.tree.map(np.testing.assert_array_equal, params, back)


def test_init_deterministic_per_key():
    c = ex.ExtractorConfig()
    a = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(3), c))
    b = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(3), c))
    d = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(4), c))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, d)


def test_shift_conv_matches_lax_conv():
    key = jax.random.PRNGKey(0)
    k1, k2, k3 = jax.random.split(key, 3)
    x = jax.random.normal(k1, (2, 3, 17, 19))  # [Cin, N, H, W]
    w = jax.random.normal(k2, (5, 5, 2, 4))
    b = jax.random.normal(k3, (4,))
    ours = ex._shift_conv(x, w, b)  # [Cout, N, H, W]
    ref = lax.conv_general_dilated(
        jnp.moveaxis(x, 0, -1), w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    ) + b
    np.testing.assert_allclose(ours, jnp.moveaxis(ref, -1, 0), rtol=1e-5, atol=1e-5)


def test_symmetric_kernels_are_mirror_symmetric():
    q = jnp.arange(9.0).reshape(3, 3, 1, 1)
    k = ex._expand_symmetric(q, 5)[..., 0, 0]
    np.testing.assert_array_equal(k, k[::-1, :])
    np.testing.assert_array_equal(k, k[:, ::-1])


@settings(max_examples=15, deadline=None)
@given(r=st.integers(10, 72), c=st.integers(10, 72), which=st.integers(0, 2))
def test_hand_set_detector_finds_square(r, c, which):
    config = CONFIGS[which]
    frame = _frame_with_square(r, c)
    pos = np.asarray(_apply(_detector(config), frame[None], config))[0]
    centre = np.array([r + 0.5, c + 0.5])
    # argmax on full res: one of the square's pixels (0.71 px); pooled or
    # centroid readouts recover the centre to within a pooled cell.
    tol = 0.75 if config.pool == 1 else 1.0
    assert np.all(np.abs(pos - centre) <= tol), (pos, centre)


@settings(max_examples=15, deadline=None)
@given(r=st.integers(10, 70), c=st.integers(10, 70))
def test_soft_argmax_matches_argmax_at_low_temperature(r, c):
    hard = ex.ExtractorConfig(k2=3, symmetric=True, readout="centroid")
    soft = ex.ExtractorConfig(k2=3, symmetric=True, readout="soft", temperature=1e-3)
    argmax = ex.ExtractorConfig(k2=3, symmetric=True)
    frame = _frame_with_square(r, c, size=3)  # a 3x3 box filter on it: one maximum
    params = _detector(hard)
    ph = _apply(params, frame[None], argmax)
    ps = _apply(params, frame[None], soft)
    np.testing.assert_allclose(ph[0], [r + 1, c + 1])
    np.testing.assert_allclose(ps, ph, atol=1e-2)


def test_soft_argmax_is_differentiable():
    config = ex.ExtractorConfig(readout="soft", temperature=0.5)
    params = ex.init_extractor(jax.random.PRNGKey(0), config)
    frame = jnp.asarray(_frame_with_square(30, 40))[None]
    g = jax.jit(jax.grad(lambda p: ex.apply_extractor(p, frame, config).sum()))(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))
    assert any(np.any(x != 0) for x in jax.tree.leaves(g))


@pytest.mark.parametrize("config", CONFIGS[1:3])
def test_jit_equals_nojit_and_chunking(config):
    params = ex.init_extractor(jax.random.PRNGKey(5), config)
    frames = jax.random.randint(jax.random.PRNGKey(6), (13, 84, 84), 0, 256).astype(jnp.uint8)
    with jax.disable_jit():
        eager = ex.apply_extractor(params, frames[:3], config, chunk=64)
    jitted = _apply(params, frames, config=config, chunk=64)
    chunked = _apply(params, frames, config=config, chunk=4)
    np.testing.assert_allclose(eager, jitted[:3], atol=1e-4)
    np.testing.assert_allclose(jitted, chunked, atol=1e-4)


def test_uint8_and_float_inputs_agree():
    config = ex.ExtractorConfig(symmetric=True)
    params = ex.init_extractor(jax.random.PRNGKey(7), config)
    frames = jax.random.randint(jax.random.PRNGKey(8), (4, 84, 84), 0, 256).astype(jnp.uint8)
    a = _apply(params, frames, config)
    b = _apply(params, frames.astype(jnp.float32) / 255.0, config)
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_nan_params_give_nan_positions():
    config = ex.ExtractorConfig()
    params = jax.tree.map(lambda a: a * jnp.nan, ex.init_extractor(jax.random.PRNGKey(0), config))
    pos = _apply(params, jnp.zeros((2, 84, 84), jnp.uint8), config)
    assert np.all(np.isnan(pos))


def test_masking_removes_object():
    frame = _frame_with_square(70, 30, size=2, value=191)
    frame[4:8, :] = 76  # a wall elsewhere stays
    frames = np.stack([frame, frame])
    pos = jnp.asarray([[[70.5, 30.5]], [[10.0, 10.0]]])
    out = np.asarray(ex.mask_objects(frames, pos, (2, 2)))
    assert out.dtype == np.uint8
    assert out[0, 70:72, 30:32].max() == 0
    np.testing.assert_array_equal(out[0, 4:8], frame[4:8])
    np.testing.assert_array_equal(out[1], frame)  # masked elsewhere: object kept
    # A masked object is no longer what a detector finds.
    config = ex.ExtractorConfig(symmetric=True)
    found = _apply(_detector(config), jnp.asarray(out[:1]), config)[0]
    assert np.linalg.norm(np.asarray(found) - np.array([70.5, 30.5])) > 5


def test_masking_with_background_image_and_float_frames():
    bg = np.full((84, 84), 0.25, np.float32)
    frame = bg.copy()
    frame[40:48, 20:28] = 1.0 / 3.0
    out = ex.mask_objects(frame[None], jnp.asarray([[43.5, 23.5]]), 8, jnp.asarray(bg))
    np.testing.assert_allclose(out[0], bg)
    # NaN positions mask nothing.
    out = ex.mask_objects(frame[None], jnp.full((1, 1, 2), jnp.nan), 8, jnp.asarray(bg))
    np.testing.assert_array_equal(out[0], frame)


def test_background_frame_is_temporal_median():
    frames = np.zeros((5, 84, 84), np.uint8)
    frames[:, 4:8] = 76
    frames[2, 50, 50] = 255  # a transient object
    bg = np.asarray(ex.background_frame(frames))
    assert bg[50, 50] == 0 and bg[5, 0] == 76


def test_background_frame_leaves_out_an_object_that_rests_in_most_frames():
    # A paddle pinned against a wall for 7 of 10 frames is in the plain
    # median; left out (its box per frame), the scene behind it is empty.
    T = 10
    frames = np.zeros((T, 84, 84), np.uint8)
    frames[:, 0:3, :] = 90  # a wall seen in every frame
    pos = np.zeros((T, 2), np.float32)
    for t in range(T):
        c = 78 if t < 7 else 10 + 5 * t
        frames[t, 75:78, c - 4:c + 5] = 200
        pos[t] = (76.0, c)
    plain = np.asarray(ex.background_frame(frames))
    assert plain[76, 78] == 200
    left = np.asarray(ex.background_frame(frames, leave_out=pos, size=(3, 11)))
    assert left.dtype == np.uint8 and left[76, 78] == 0 and np.all(left[75:78] == 0)
    assert np.all(left[0:3] == 90)
    # [T, M, 2] positions, chunks, NaN positions (cover nothing) and float frames agree.
    both = np.stack([pos, np.full_like(pos, np.nan)], axis=1)
    np.testing.assert_array_equal(np.asarray(ex.background_frame(frames, 5, leave_out=both, size=(3, 11))), left)
    f = frames.astype(np.float32) / 255.0
    np.testing.assert_allclose(np.asarray(ex.background_frame(f, leave_out=pos, size=(3, 11))), left / 255.0, atol=1e-6)
    # A pixel covered in every frame keeps the plain median.
    always = np.tile(np.asarray([[76.0, 78.0]], np.float32), (T, 1))
    assert np.asarray(ex.background_frame(frames, leave_out=always, size=(3, 11)))[76, 78] == plain[76, 78]
    with pytest.raises(ValueError, match="leave_out"):
        ex.background_frame(frames, leave_out=pos[:3])
    with pytest.raises(ValueError, match="size"):
        ex.background_frame(frames, leave_out=pos, size=(0, 3))


def test_unsteady_pixels_are_a_display_not_a_moving_object():
    # A counter that shows one of two glyphs for long stretches differs from
    # the scene in many frames; a moving ball covers each pixel in few; a
    # learned object's box (painted over) never counts.
    rng = np.random.default_rng(0)
    T = 400
    frames = np.zeros((T, 84, 84), np.uint8)
    frames[:, 60:62] = 120  # a wall, always there
    glyph = (np.arange(T) // 25) % 2 == 1
    frames[glyph, 2:6, 40:43] = 200
    frames[~glyph, 2:6, 44:47] = 200
    r, c = rng.integers(10, 55, T), rng.integers(0, 82, T)
    for t in range(T):
        frames[t, r[t]:r[t] + 2, c[t]:c[t] + 2] = 180  # the ball
    paddle = np.stack([np.full(T, 75.0), np.where(np.arange(T) < 300, 78.0, 20.0)], 1).astype(np.float32)
    for t in range(T):
        frames[t, 75:77, int(paddle[t, 1]) - 4:int(paddle[t, 1]) + 5] = 150
    bg = ex.background_frame(frames, leave_out=paddle, size=(3, 11))
    reg = ex.unsteady_pixels(frames, paddle, (3, 11), bg, 0.2)
    assert reg.dtype == bool and reg.shape == (84, 84)
    assert reg[2:6, 40:43].all() and reg[2:6, 44:47].all()
    assert reg.sum() == 24  # nothing else: not the ball's pixels, the wall or the paddle's box
    # The same with float frames and in chunks.
    np.testing.assert_array_equal(ex.unsteady_pixels(frames.astype(np.float32) / 255, paddle, (3, 11),
                                                     np.asarray(bg, np.float32) / 255, 0.2, chunk=64), reg)
    # Painted over, the display is the scene; the CNN's foreground input is 0 there.
    x = ex.preprocess_masked(frames, paddle, (3, 11), bg, ex.ExtractorConfig(), subtract=True, region=reg)
    assert float(jnp.abs(x[:, 2:6, 40:47]).max()) == 0.0
    ball = np.asarray(x[np.arange(T), r, c])
    assert np.all(ball > 0.6)  # (180 - 0) / 255
    with pytest.raises(ValueError, match="fraction"):
        ex.unsteady_pixels(frames, paddle, (3, 11), bg, 0.0)
    with pytest.raises(ValueError, match="background"):
        ex.unsteady_pixels(frames, paddle, (3, 11), 0.0, 0.2)
    with pytest.raises(ValueError, match="region"):
        ex.preprocess_masked(frames, paddle, (3, 11), bg, region=np.zeros((8, 8), bool))


def test_preprocess_subtracts_a_background():
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (4, 84, 84)).astype(np.uint8)
    bg = frames[0]
    for cfg in (ex.ExtractorConfig(), ex.ExtractorConfig(pool=2)):
        x = np.asarray(ex.preprocess(frames, cfg, subtract=bg))
        assert np.all(x[0] == 0.0)
        want = (frames.astype(np.float32) - bg.astype(np.float32)) / 255.0
        if cfg.pool > 1:
            want = want.reshape(4, 42, 2, 42, 2).max(axis=(2, 4))
        np.testing.assert_allclose(x, want, atol=1e-6)
        np.testing.assert_allclose(np.asarray(ex.preprocess(frames.astype(np.float32) / 255, cfg, subtract=bg / 255.0)),
                                   x, atol=1e-6)
    with pytest.raises(ValueError, match="subtract"):
        ex.preprocess(frames, subtract=np.zeros((4, 4)))


def test_chunked_masking_and_median_equal_the_whole_array_ones():
    # Long recordings are masked, pooled and medianed in chunks so that they
    # are never copied whole; the chunks change nothing, for numpy and JAX,
    # uint8 and float frames.
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (37, 84, 84)).astype(np.uint8)
    pos = rng.uniform(0, 84, (37, 2, 2)).astype(np.float32)
    for f in (frames, frames.astype(np.float32) / 255.0, jnp.asarray(frames)):
        bg = ex.background_frame(f, rows_per_chunk=5)
        np.testing.assert_array_equal(np.asarray(bg), np.asarray(jnp.median(jnp.asarray(f, jnp.float32), axis=0)
                                                                .astype(jnp.asarray(f).dtype)))
        whole = ex.preprocess(ex.mask_objects(jnp.asarray(f), jnp.asarray(pos), (6, 11), bg))
        np.testing.assert_array_equal(np.asarray(ex.preprocess_masked(f, pos, (6, 11), bg, chunk=8)), np.asarray(whole))
    with pytest.raises(ValueError, match="positions"):
        ex.preprocess_masked(frames, pos[:5], (6, 11), 0.0)


def test_positions_of_a_long_recording_equal_one_frame_at_a_time():
    from hypejax import perception as pe

    config = ex.ExtractorConfig()
    p = pe.from_extractor(ex.init_extractor(jax.random.PRNGKey(1), config), config)
    frames = np.random.default_rng(1).integers(0, 256, (300, 84, 84)).astype(np.uint8)
    one = np.stack([np.asarray(pe.locate(p, jnp.asarray(f), jnp.int32(0))) for f in frames[:20]])
    # chunk 4: blocks of 256 frames, the last one padded.
    many = pe.positions(p, frames, chunk=4)
    assert many.shape == (300, 2)
    np.testing.assert_allclose(many[:20], one, atol=1e-5)
    np.testing.assert_allclose(many, pe.positions(p, jnp.asarray(frames)), atol=1e-5)


def test_bad_input():
    config = ex.ExtractorConfig()
    params = ex.init_extractor(jax.random.PRNGKey(0), config)
    with pytest.raises(ValueError, match="empty"):
        ex.apply_extractor(params, jnp.zeros((0, 84, 84)), config)
    with pytest.raises(ValueError, match="shape"):
        ex.apply_extractor(params, jnp.zeros((84, 84)), config)
    with pytest.raises(ValueError, match="divisible"):
        ex.apply_extractor(params, jnp.zeros((2, 84, 84)), ex.ExtractorConfig(pool=5))
    with pytest.raises(ValueError, match="chunk"):
        ex.apply_extractor(params, jnp.zeros((2, 84, 84)), config, chunk=0)
    with pytest.raises(ValueError, match="odd"):
        ex.ExtractorConfig(k1=2)
    with pytest.raises(ValueError, match="readout"):
        ex.ExtractorConfig(readout="max")
    with pytest.raises(ValueError, match="head"):
        ex.ExtractorConfig(head="nope")
    with pytest.raises(TypeError, match="ExtractorConfig"):
        ex.apply_extractor(params, jnp.zeros((2, 84, 84)), {"pool": 1})
    with pytest.raises(ValueError, match="positions"):
        ex.mask_objects(jnp.zeros((3, 84, 84)), jnp.zeros((2, 1, 2)), 4)


def test_refine_on_foreground_moves_a_readout_to_the_blob_it_lies_on():
    # A 3-row paddle blurred as ALE's resize draws it (rows 44, 106, 26 over a
    # black background); a readout on its dim top row moves to its
    # intensity centroid, a readout with no foreground within the box stays,
    # NaN stays NaN; jit equals eager.
    bg = np.zeros((84, 84), np.uint8)
    bg[:, :4] = 142  # a static wall is background, not foreground
    f = bg.copy()
    f[75, 30:38], f[76, 30:38], f[77, 30:38] = 44, 106, 26
    # The square of half-size 2.5 about (74.4, 33.6) holds rows 75-76 and 0.4
    # of row 77, and cols 31.1-36.1 of the paddle: symmetric about 33.6, so
    # the column keeps its sub-pixel value. Weights are the intensities above
    # the 2/255 tolerance.
    row = (75 * 42 + 76 * 104 + 77 * 24 * 0.4) / (42 + 104 + 24 * 0.4)
    frames = np.stack([f, f, f, f])
    pos = np.array([[74.4, 33.6], [60.0, 33.5], [np.nan, np.nan], [75.2, 2.0]], np.float32)
    out = np.asarray(ex.refine_on_foreground(frames, bg, pos, 2))
    np.testing.assert_allclose(out[0], [row, 33.6], atol=1e-4)
    np.testing.assert_array_equal(out[1], pos[1])
    assert np.isnan(out[2]).all()
    np.testing.assert_array_equal(out[3], pos[3])  # on the wall: nothing but background in the box
    jitted = jax.jit(ex.refine_on_foreground, static_argnums=(3,))(frames, bg, pos, 2)
    np.testing.assert_allclose(np.asarray(jitted), out, atol=1e-6)
    # Inside an object wider and taller than the square the readout keeps its
    # sub-pixel value.
    wide = bg.copy()
    wide[20:40, 20:60] = 90
    inside = np.array([[30.3, 41.7]], np.float32)
    np.testing.assert_allclose(np.asarray(ex.refine_on_foreground(wide[None], bg, inside, 2)), inside, atol=1e-4)
    # Float frames in [0, 1] give the same positions.
    out_f = np.asarray(ex.refine_on_foreground(frames / 255.0, bg / 255.0, pos, 2))
    np.testing.assert_allclose(out_f[[0, 1, 3]], out[[0, 1, 3]], atol=1e-4)


def test_a_refined_masked_extractor_reads_the_blob_centre():
    from hypejax import perception as pe

    config = ex.ExtractorConfig(symmetric=True)
    bg = np.zeros((84, 84), np.uint8)
    f = bg.copy()
    f[40:43, 20:28] = 120
    params = {"net": _detector(config), "masks": {}, "background": jnp.asarray(bg)}
    plain = pe.learned(pe.MaskedExtractor(config=config), params)
    refined = pe.learned(pe.MaskedExtractor(config=config, refine=2), params)
    assert plain.extractor != refined.extractor
    p0 = pe.positions(plain, f[None])[0]
    p1 = pe.positions(refined, f[None])[0]
    assert np.abs(p1 - np.array([41.0, 23.5])).max() <= np.abs(p0 - np.array([41.0, 23.5])).max() + 1e-6
    assert abs(p1[0] - 41.0) < 1e-4


# ------------------------------------------------------------------ appearance
# The pusher's gripper: an 8x8 U (open at the top), intensity 85 on black.
_U = np.ones((8, 8), bool)
_U[0:6, 2:6] = False


def _scene(rng, n, neighbour_every=5):
    """Frames with the U at random places (its box's top-left ``tl``) and a
    6x6 block of 170 touching its right side in every ``neighbour_every``-th
    frame; returns (frames uint8[n, 84, 84], tl int[n, 2])."""
    frames = np.zeros((n, 84, 84), np.uint8)
    tl = np.stack([rng.integers(8, 60, n), rng.integers(8, 60, n)], axis=1)
    for i, (r, c) in enumerate(tl):
        if i % neighbour_every == 0:
            frames[i, r + 1:r + 7, c + 8:c + 14] = 170
        frames[i, r:r + 8, c:c + 8][_U] = 85
    return frames, tl


def _centroid(tl):
    rr, cc = np.nonzero(_U)
    return tl + np.array([rr.mean(), cc.mean()])


def _u_setup(seed, n, neighbour_every):
    """(rng, background, the U's template from 200 frames with a block beside
    it in a fifth, then ``n`` frames of :func:`_scene`, their top-lefts and
    the U's true centroids)."""
    rng = np.random.default_rng(seed)
    bg = np.zeros((84, 84), np.uint8)
    f0, tl0 = _scene(rng, 200)
    t = ex.object_template(f0, _centroid(tl0) + np.array([0.0, 0.3]), bg, (15, 15))
    frames, tl = _scene(rng, n, neighbour_every=neighbour_every)
    return rng, bg, t, frames, tl, _centroid(tl)


def test_object_template_is_the_sprite_about_an_offset_readout():
    # The readout sits 2 rows below the U's centroid in every frame (as a CNN's
    # readout can; 0.3 px to the side, so every frame rounds it the same way);
    # a block touches the U in a fifth of the frames. The median patch is the
    # U alone, placed where it lies about the readout.
    rng = np.random.default_rng(0)
    frames, tl = _scene(rng, 400)
    read = _centroid(tl) + np.array([2.0, 0.3])
    t = ex.object_template(frames, read, np.zeros((84, 84), np.uint8), (15, 15))
    assert t.shape == (15, 15) and t.dtype == np.float32
    st = np.asarray(ex.template_stencil(t))
    base = np.round(read).astype(int)
    want = np.zeros((15, 15), bool)
    r0, c0 = tl[0] - base[0] + 7
    want[r0:r0 + 8, c0:c0 + 8] = _U
    np.testing.assert_array_equal(st, want)
    np.testing.assert_allclose(t[st], 85 / 255, atol=1e-6)
    # The centroid of the sprite relative to the patch's centre pixel.
    np.testing.assert_allclose(np.asarray(ex.template_centre(t)), _centroid(tl[0]) - base[0], atol=1e-5)
    # NaN readouts and frames left out are not used; no usable frame is an error.
    read_nan = read.copy()
    read_nan[::2] = np.nan
    t2 = ex.object_template(frames, read_nan, np.zeros((84, 84)), (15, 15))
    np.testing.assert_array_equal(np.asarray(ex.template_stencil(t2)), want)
    with pytest.raises(ValueError, match="finite position"):
        ex.object_template(frames, read, np.zeros((84, 84)), (15, 15), valid=np.zeros(400, bool))
    with pytest.raises(ValueError, match="odd"):
        ex.object_template(frames, read, np.zeros((84, 84)), (14, 15))
    with pytest.raises(ValueError, match="positions"):
        ex.object_template(frames, read[:10], np.zeros((84, 84)), (15, 15))


def test_match_template_finds_the_object_beside_a_neighbour():
    # Readouts off by up to 3 px (and pulled towards the touching block) are
    # moved onto the U's centroid exactly; NaN stays NaN; jit equals eager;
    # float frames give the same.
    rng, bg, t, frames, tl, truth = _u_setup(1, 300, neighbour_every=2)
    noisy = truth + rng.integers(-3, 4, (300, 2))
    noisy[::2, 1] += 0.4  # a neighbour's pull, sub-pixel
    noisy[7] = np.nan
    out = np.asarray(ex.match_template(frames, bg, noisy.astype(np.float32), t, 4))
    ok = np.arange(300) != 7
    np.testing.assert_allclose(out[ok], truth[ok], atol=1e-5)
    assert np.isnan(out[7]).all()
    jitted = jax.jit(ex.match_template, static_argnums=(4,))(frames, bg, noisy.astype(np.float32), t, 4)
    np.testing.assert_allclose(np.asarray(jitted), out, atol=1e-6, equal_nan=True)
    out_f = np.asarray(ex.match_template(frames / 255.0, bg / 255.0, noisy.astype(np.float32), t, 4))
    np.testing.assert_allclose(out_f[ok], truth[ok], atol=1e-5)
    # Beyond the radius the object is not reached.
    far = (truth + np.array([0.0, 6.0])).astype(np.float32)
    assert np.abs(np.asarray(ex.match_template(frames, bg, far, t, 2)) - truth).max() >= 3
    with pytest.raises(ValueError, match="radius"):
        ex.match_template(frames, bg, noisy.astype(np.float32), t, 0)
    with pytest.raises(ValueError, match="odd"):
        ex.match_template(frames, bg, noisy.astype(np.float32), t[:14], 2)


def test_stencil_masks_paint_the_sprite_and_leave_its_neighbour():
    # The box about the U paints over the block's first column; the U's
    # stencil paints the U only. NaN positions paint nothing; a stencil equal
    # to a box gives the box's pixels for a whole-pixel centre.
    _, bg, t, frames, tl, truth = _u_setup(2, 20, neighbour_every=1)
    st, anchor = ex.stack_stencils([ex.template_stencil(t)]), ex.template_centre(t)
    at = (truth - np.asarray(anchor))[:, None].astype(np.float32)
    painted = np.asarray(ex.mask_objects(frames, at, (11, 11), bg, st))
    block_only = np.zeros_like(frames)
    for i, (r, c) in enumerate(tl):
        block_only[i, r + 1:r + 7, c + 8:c + 14] = 170
    np.testing.assert_array_equal(painted, block_only)
    boxed = np.asarray(ex.mask_objects(frames, truth[:, None].astype(np.float32), (11, 11), bg))
    assert (boxed < block_only).any()  # the box eats into the block
    nan = np.full_like(at, np.nan)
    np.testing.assert_array_equal(np.asarray(ex.mask_objects(frames, nan, (11, 11), bg, st)), frames)
    whole = np.round(truth)[:, None].astype(np.float32)
    np.testing.assert_array_equal(np.asarray(ex.mask_objects(frames, whole, (11, 11), bg, np.ones((1, 11, 11), bool))),
                                  np.asarray(ex.mask_objects(frames, whole, (11, 11), bg)))
    # The chunked, pooled path and the unsteady pixels take stencils too.
    cfg = ex.ExtractorConfig(pool=2)
    np.testing.assert_allclose(np.asarray(ex.preprocess_masked(frames, at, (11, 11), bg, cfg, chunk=7, stencils=st)),
                               np.asarray(ex.preprocess(jnp.asarray(block_only), cfg)), atol=1e-6)
    assert not ex.unsteady_pixels(frames, at, (11, 11), bg, 0.5, stencils=st).any()
    with pytest.raises(ValueError, match="stencils"):
        ex.mask_objects(frames, at, (11, 11), bg, np.ones((2, 11, 11), bool))
    with pytest.raises(ValueError, match="stencils"):
        ex.mask_objects(frames, at, (11, 11), bg, np.ones((1, 10, 11), bool))


def test_stack_stencils_pads_about_the_centre():
    a, b = np.ones((3, 3), bool), np.zeros((5, 7), bool)
    b[2, 3] = True
    s = np.asarray(ex.stack_stencils([a, b]))
    assert s.shape == (2, 5, 7)
    np.testing.assert_array_equal(s[0, 1:4, 2:5], a)
    assert s[0].sum() == 9 and s[1].sum() == 1 and s[1, 2, 3]
    with pytest.raises(ValueError, match="odd"):
        ex.stack_stencils([np.ones((4, 3), bool)])
    with pytest.raises(ValueError, match="at least one"):
        ex.stack_stencils([])


def test_a_matched_masked_extractor_masks_the_sprite_of_a_matched_object():
    # Two MaskedExtractors as discovery builds them: the first (the U) with a
    # template and match_radius, the second masks the first. The second sees
    # the block whole; the first reads the U's centroid although its CNN (a
    # detector of all bright pixels) is pulled towards the block.
    from hypejax import perception as pe

    config = ex.ExtractorConfig(symmetric=True, readout="centroid")
    _, bg, t, frames, tl, truth = _u_setup(3, 200, neighbour_every=1)
    bg = jnp.asarray(bg)
    net = _detector(config)
    # The bright block pulls the detector's centroid ~4.5 px off the U.
    u = pe.learned(pe.MaskedExtractor(config=config, mask_size=(11, 11), match_radius=6),
                   {"net": net, "masks": {}, "background": bg, "template": t})
    u_plain = pe.learned(pe.MaskedExtractor(config=config, mask_size=(11, 11)), {"net": net, "masks": {}, "background": bg})
    got = pe.positions(u, frames)
    assert np.abs(pe.positions(u_plain, frames) - truth).max() > 1.0  # the CNN alone is pulled off
    np.testing.assert_allclose(got, truth, atol=1e-4)
    block = pe.learned(pe.MaskedExtractor(config=config, masks=(u.extractor,), mask_size=(11, 11)),
                       {"net": net, "masks": {"0": u.params}, "background": bg})
    seen = np.asarray(block.extractor.view(block.params, jnp.asarray(frames), jnp.asarray(got)[:, None]))
    want = np.zeros_like(frames)
    for i, (r, c) in enumerate(tl):
        want[i, r + 1:r + 7, c + 8:c + 14] = 170
    np.testing.assert_array_equal(seen, want)
    np.testing.assert_allclose(pe.positions(block, frames), tl + np.array([3.5, 10.5]), atol=0.6)
