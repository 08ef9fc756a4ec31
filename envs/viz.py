"""Visual output: animated GIFs, PNG contact sheets, rollouts and point overlays.

Frames are numpy (or JAX) arrays ``[T, H, W]`` (greyscale) or ``[T, H, W, 3]``
(RGB), either uint8 in 0..255 or float in [0, 1] (floats are clipped, scaled
by 255 and rounded; other integer dtypes must lie in 0..255). Our envs give
``H = W = 84``; any size works. Points are (row, col) pixel coordinates, as
in ``true_positions`` and the object positions HyPE discovers.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import jax
import numpy as np
from PIL import Image

from envs import core

# Colours (RGB) for overlaid points, in order: Okabe & Ito's colour-blind-safe
# palette (black swapped for white: the frames are dark).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (230, 159, 0),
    (86, 180, 233),
    (0, 158, 115),
    (240, 228, 66),
    (0, 114, 178),
    (213, 94, 0),
    (204, 121, 167),
    (255, 255, 255),
)


def to_uint8_frames(frames: Any) -> np.ndarray:
    """Frames as uint8 ``[T, H, W, 3]`` (greyscale replicated to RGB).

    Raises ValueError for a shape other than ``[T, H, W]`` / ``[T, H, W, 3]``
    or values out of range, TypeError for a non-numeric dtype.
    """
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[..., None].repeat(3, axis=-1)
    elif not (frames.ndim == 4 and frames.shape[-1] == 3):
        raise ValueError(
            f"frames must have shape [T, H, W] or [T, H, W, 3], got {frames.shape}"
        )
    if frames.shape[0] == 0 or frames.shape[1] == 0 or frames.shape[2] == 0:
        raise ValueError(f"frames must be non-empty, got shape {frames.shape}")
    if np.issubdtype(frames.dtype, np.floating):
        if not np.isfinite(frames).all():
            raise ValueError("float frames contain NaN or inf")
        return np.rint(np.clip(frames, 0.0, 1.0) * 255.0).astype(np.uint8)
    if frames.dtype == np.uint8:
        return frames
    if np.issubdtype(frames.dtype, np.integer) or frames.dtype == np.bool_:
        if frames.min() < 0 or frames.max() > 255:
            raise ValueError(
                f"integer frames must lie in 0..255, got {frames.min()}..{frames.max()}"
            )
        return frames.astype(np.uint8)
    raise TypeError(f"frames must be numeric, got dtype {frames.dtype}")


def _upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    if not isinstance(scale, (int, np.integer)) or isinstance(scale, bool) or scale < 1:
        raise ValueError(f"scale must be a positive int, got {scale!r}")
    # Nearest neighbour: keeps single-pixel objects crisp.
    return frames.repeat(scale, axis=1).repeat(scale, axis=2)


def frames_to_gif(
    frames: Any, path: str | os.PathLike, fps: float = 30, scale: int = 4
) -> str:
    """Write ``frames`` as a looping animated GIF, each pixel ``scale`` x
    ``scale``; returns the path. GIF stores frame durations in 10 ms units, so
    ``fps`` above 50 plays at most at 50 (browsers slow faster GIFs down).
    Identical consecutive frames are merged by Pillow into one frame with the
    summed duration (the animation plays the same)."""
    rgb = _upscale(to_uint8_frames(frames), scale)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    duration = max(int(round(1000.0 / fps / 10.0)) * 10, 20)
    images = [Image.fromarray(f) for f in rgb]
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=duration,
        loop=0,
        optimize=False,
    )
    return str(path)


def frames_to_strip(
    frames: Any,
    path: str | os.PathLike,
    every: int = 1,
    cols: int = 8,
    scale: int = 2,
    pad: int = 2,
    pad_value: int = 128,
) -> str:
    """Write a PNG contact sheet of ``frames[::every]`` on a grid of ``cols``
    columns (rows as needed), each frame upscaled by ``scale`` and separated by
    ``pad`` pixels of grey ``pad_value``; returns the path.

    The image is ``(rows * (H * scale + pad) + pad)`` by
    ``(cols' * (W * scale + pad) + pad)`` pixels, ``cols' = min(cols, n)``.
    """
    if not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    if not isinstance(cols, (int, np.integer)) or cols < 1:
        raise ValueError(f"cols must be a positive int, got {cols!r}")
    if pad < 0 or not 0 <= pad_value <= 255:
        raise ValueError(f"pad must be >= 0 and pad_value in 0..255, got {pad}, {pad_value}")
    rgb = _upscale(to_uint8_frames(frames)[::every], scale)
    n, h, w, _ = rgb.shape
    ncols = min(cols, n)
    nrows = -(-n // ncols)
    sheet = np.full(
        (nrows * (h + pad) + pad, ncols * (w + pad) + pad, 3), pad_value, np.uint8
    )
    for i, f in enumerate(rgb):
        r, c = divmod(i, ncols)
        top, left = pad + r * (h + pad), pad + c * (w + pad)
        sheet[top : top + h, left : left + w] = f
    Image.fromarray(sheet).save(path, format="PNG")
    return str(path)


def rollout_frames(
    env: core.Environment,
    key: jax.Array,
    policy: Callable[[jax.Array, jax.Array], jax.Array] | None,
    num_steps: int,
    params: Any = None,
) -> np.ndarray:
    """``num_steps`` rendered frames (numpy, the env's frame dtype, [T, 84, 84])
    of a jitted :func:`envs.core.rollout` with ``render=True``; ``policy`` as
    there (``None``: uniformly random actions). Frame ``t`` is the state
    before action ``t``; after an episode ends the next frame is the reset."""
    if not isinstance(env, core.Environment):
        raise TypeError(f"env must be an envs.core.Environment, got {type(env).__name__}")
    if not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    params = env._check_params(params)
    run = jax.jit(
        lambda k, p: core.rollout(env, k, policy, int(num_steps), p, render=True)["frame"]
    )
    return np.asarray(run(key, params))


def overlay_points(
    frames: Any,
    points: Any,
    colors: Sequence[tuple[int, int, int]] | None = None,
    radius: int = 1,
    marker: str = "cross",
) -> np.ndarray:
    """Draw points on frames; returns uint8 ``[T, H, W, 3]`` (a new array).

    ``points``: ``[K, 2]`` (the same points on every frame) or ``[T, K, 2]``,
    float (row, col) pixel coordinates, rounded to the nearest pixel; NaN rows
    are skipped and points off the frame are clipped away. ``colors``: K RGB
    tuples (default :data:`PALETTE`, cycled). ``marker``: ``"cross"`` (a + of
    arm ``radius``) or ``"square"`` (a filled (2 radius + 1)^2 square).
    """
    rgb = to_uint8_frames(frames).copy()
    t, h, w, _ = rgb.shape
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 2:
        pts = np.broadcast_to(pts, (t,) + pts.shape)
    if pts.ndim != 3 or pts.shape[-1] != 2 or pts.shape[0] != t:
        raise ValueError(
            f"points must have shape [K, 2] or [T={t}, K, 2], got {np.shape(points)}"
        )
    k = pts.shape[1]
    if colors is None:
        colors = [PALETTE[i % len(PALETTE)] for i in range(k)]
    if len(colors) != k:
        raise ValueError(f"got {len(colors)} colours for {k} points")
    if marker not in ("cross", "square"):
        raise ValueError(f"marker must be 'cross' or 'square', got {marker!r}")
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    offsets = [
        (dr, dc)
        for dr in range(-radius, radius + 1)
        for dc in range(-radius, radius + 1)
        if marker == "square" or dr == 0 or dc == 0
    ]
    for i in range(t):
        for j in range(k):
            if np.isnan(pts[i, j]).any():
                continue
            r0, c0 = np.rint(pts[i, j]).astype(int)
            for dr, dc in offsets:
                r, c = r0 + dr, c0 + dc
                if 0 <= r < h and 0 <= c < w:
                    rgb[i, r, c] = colors[j]
    return rgb


def overlay_choices(frames: Any, chosen: Any, counts: Sequence[int], cell: int = 3,
                    colors: Sequence[tuple[int, int, int]] | None = None) -> np.ndarray:
    """Mark which option each level holds, on every frame: returns uint8
    ``[T, H, W, 3]`` (a new array).

    ``chosen``: int ``[T, L]``, the option held at each of L levels (row 0
    drawn on top); ``counts``: the L option counts. Row l is a strip of
    ``counts[l]`` cells of ``cell`` px in the top-left corner, the held one
    filled in ``colors[l]`` (default :data:`PALETTE`), the others dark grey.
    A value outside ``[0, counts[l])`` lights no cell.
    """
    rgb = to_uint8_frames(frames).copy()
    t, h, w, _ = rgb.shape
    ch = np.asarray(chosen)
    if ch.ndim != 2 or ch.shape[0] != t or ch.shape[1] != len(counts):
        raise ValueError(f"chosen must have shape [T={t}, L={len(counts)}], got {ch.shape}")
    if any(int(c) < 1 for c in counts):
        raise ValueError(f"counts must be >= 1, got {list(counts)}")
    if colors is None:
        colors = [PALETTE[i % len(PALETTE)] for i in range(len(counts))]
    step = cell + 1
    for lvl, n in enumerate(counts):
        r0 = 1 + lvl * step
        for j in range(int(n)):
            c0 = 1 + j * step
            if r0 + cell > h or c0 + cell > w:
                break
            on = ch[:, lvl] == j
            rgb[:, r0:r0 + cell, c0:c0 + cell] = np.where(on[:, None, None, None], np.asarray(colors[lvl], np.uint8),
                                                          np.uint8(60))
    return rgb
