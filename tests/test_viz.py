"""Tests of envs.viz: GIFs, contact sheets, rollouts and point overlays."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from PIL import Image, ImageSequence

import envs
from envs.viz import (
    PALETTE,
    frames_to_gif,
    frames_to_strip,
    overlay_points,
    rollout_frames,
    to_uint8_frames,
)


def moving_square(t=6, h=84, w=84, dtype=np.float32):
    """Distinct frames: a 4x4 square moving 5 px right per frame."""
    f = np.zeros((t, h, w), dtype)
    hi = 1.0 if np.issubdtype(dtype, np.floating) else 255
    for i in range(t):
        f[i, 10:14, 5 * i : 5 * i + 4] = hi
    return f


def gif_frames(path):
    with Image.open(path) as im:
        assert im.format == "GIF"
        return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)], im.info


@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
def test_gif_greyscale(tmp_path, dtype):
    frames = moving_square(dtype=dtype)
    path = frames_to_gif(frames, tmp_path / "a.gif", fps=20, scale=3)
    decoded, info = gif_frames(path)
    assert len(decoded) == 6 and decoded[0].shape == (252, 252, 3)
    assert info["duration"] == 50 and info["loop"] == 0
    for f, d in zip(frames, decoded):
        want = to_uint8_frames(f[None])[0].repeat(3, 0).repeat(3, 1)
        np.testing.assert_array_equal(d, want)  # lossless for greyscale


def test_gif_rgb_and_merged_duplicates(tmp_path):
    frames = np.zeros((4, 84, 84, 3), np.uint8)
    frames[:, 40:44, 40:44] = (255, 0, 0)
    frames[3, 0:4, 0:4] = (0, 0, 255)
    decoded, _ = gif_frames(frames_to_gif(frames, tmp_path / "b.gif", scale=1))
    # Pillow merges the 3 identical frames into one (their durations add up).
    assert len(decoded) == 2 and decoded[0].shape == (84, 84, 3)
    np.testing.assert_array_equal(decoded[0][41, 41], (255, 0, 0))
    np.testing.assert_array_equal(decoded[1][1, 1], (0, 0, 255))


def test_strip(tmp_path):
    frames = moving_square(t=10)
    path = frames_to_strip(frames, tmp_path / "s.png", every=2, cols=3, scale=2, pad=1)
    with Image.open(path) as im:
        assert im.format == "PNG" and im.mode == "RGB"
        # 5 frames on 3 columns -> 2 rows of 168 + 1 px.
        assert im.size == (3 * 169 + 1, 2 * 169 + 1)
        a = np.asarray(im)
    # Frame 2 (the 2nd shown) sits at column 1; its square at rows 10..13, cols 10..13.
    top, left = 1, 1 + 169
    np.testing.assert_array_equal(a[top + 20 : top + 28, left + 20 : left + 28], 255)
    assert (a[top : top + 20, left : left + 168] == 0).all()
    assert (a[0] == 128).all()  # padding
    # A single frame with cols larger than the count: one cell.
    path = frames_to_strip(frames[:1], tmp_path / "one.png", cols=8, scale=1, pad=0)
    with Image.open(path) as im:
        assert im.size == (84, 84)


def test_bad_input(tmp_path):
    for bad in (np.zeros((84, 84)), np.zeros((2, 84, 84, 4)), np.zeros((1, 2, 84, 84, 3))):
        with pytest.raises(ValueError, match="shape"):
            frames_to_gif(bad, tmp_path / "x.gif")
        with pytest.raises(ValueError, match="shape"):
            frames_to_strip(bad, tmp_path / "x.png")
    with pytest.raises(ValueError, match="non-empty"):
        frames_to_gif(np.zeros((0, 84, 84)), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="0..255"):
        frames_to_gif(np.full((2, 4, 4), 300, np.int32), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="NaN"):
        frames_to_gif(np.full((2, 4, 4), np.nan), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="scale"):
        frames_to_gif(np.zeros((2, 4, 4)), tmp_path / "x.gif", scale=0)
    with pytest.raises(ValueError, match="fps"):
        frames_to_gif(np.zeros((2, 4, 4)), tmp_path / "x.gif", fps=0)
    with pytest.raises(ValueError, match="every"):
        frames_to_strip(np.zeros((2, 4, 4)), tmp_path / "x.png", every=0)
    with pytest.raises(ValueError, match="points"):
        overlay_points(np.zeros((2, 4, 4)), np.zeros((3, 1, 2)))
    with pytest.raises(ValueError, match="colours"):
        overlay_points(np.zeros((2, 4, 4)), np.zeros((2, 2)), colors=[(1, 2, 3)])
    with pytest.raises(TypeError, match="numeric"):
        to_uint8_frames(np.array([[["a"]]]))


def test_overlay_points():
    frames = np.zeros((3, 20, 20), np.float32)
    pts = np.array([[[5.2, 5.0], [np.nan, 1.0]], [[6, 6], [0, 19]], [[25, 5], [10, 10]]])
    out = overlay_points(frames, pts, radius=1)
    assert out.shape == (3, 20, 20, 3) and out.dtype == np.uint8
    red, green = PALETTE[0], PALETTE[1]
    # A + of arm 1 at (5, 5) in frame 0; the NaN point is skipped.
    lit = np.argwhere((out[0] != 0).any(-1))
    assert sorted(map(tuple, lit)) == [(4, 5), (5, 4), (5, 5), (5, 6), (6, 5)]
    np.testing.assert_array_equal(out[0, 5, 5], red)
    # Clipped at the frame's edge; a point off the frame draws nothing.
    np.testing.assert_array_equal(out[1, 0, 19], green)
    assert (out[1] != 0).any(-1).sum() == 5 + 3
    assert (out[2] != 0).any(-1).sum() == 5
    # [K, 2] points apply to every frame; squares of side 2 r + 1; input untouched.
    sq = overlay_points(frames, np.array([[10.0, 10.0]]), colors=[(1, 2, 3)], marker="square")
    assert ((sq == (1, 2, 3)).all(-1).sum(axis=(1, 2)) == 9).all()
    assert (frames == 0).all()


def test_rollout_frames_and_images(tmp_path):
    env, params = envs.make("Pusher")
    frames = rollout_frames(env, jax.random.PRNGKey(0), None, 24, params)
    assert frames.shape == (24, 84, 84) and frames.dtype == np.float32
    # Frame t is the state before action t: the first is the reset's render.
    _, s0 = env.reset(jax.random.split(jax.random.PRNGKey(0))[1], params)
    np.testing.assert_array_equal(frames[0], np.asarray(env.render(s0)))
    pts = np.array([np.asarray(v) for v in env.true_positions(s0).values()])
    over = overlay_points(frames[:1], pts)
    np.testing.assert_array_equal(over[0][tuple(pts[1].astype(int))], PALETTE[1])
    gif = frames_to_gif(frames, tmp_path / "pusher.gif")
    with Image.open(gif) as im:
        assert im.size == (336, 336) and 2 <= im.n_frames <= 24
    png = frames_to_strip(overlay_points(frames, pts), tmp_path / "pusher.png", every=3, cols=4)
    with Image.open(png) as im:
        assert im.size == (4 * 170 + 2, 2 * 170 + 2)
    with pytest.raises(ValueError, match="num_steps"):
        rollout_frames(env, jax.random.PRNGKey(0), None, 0)
    with pytest.raises(TypeError, match="Environment"):
        rollout_frames("Pusher", jax.random.PRNGKey(0), None, 3)


def test_overlay_choices_lights_the_held_option_of_each_level():
    from envs import viz

    frames = np.zeros((2, 84, 84), np.uint8)
    out = viz.overlay_choices(frames, [[1, 0, 3], [0, 2, 9]], [2, 3, 4])
    cell = lambda t, lvl, j: out[t, 1 + 4 * lvl: 4 + 4 * lvl, 1 + 4 * j: 4 + 4 * j]
    assert (cell(0, 0, 1) == viz.PALETTE[0]).all() and (cell(0, 0, 0) == 60).all()
    assert (cell(1, 1, 2) == viz.PALETTE[1]).all() and (cell(1, 1, 0) == 60).all()
    assert all((cell(1, 2, j) == 60).all() for j in range(4))  # 9 is not an option of that level
    assert (out[:, 20:] == 0).all() and frames.sum() == 0  # the picture below is untouched, the input too
    with pytest.raises(ValueError, match="shape"):
        viz.overlay_choices(frames, [[1, 0]], [2, 3])
