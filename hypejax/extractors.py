"""Object extractors phi(s): a tiny CNN -> heatmap -> (row, col) (Sec. III.A).

The paper represents an object identification function phi_tar(s) as a CNN that
outputs a heatmap over the image and returns the pixel of highest response. The
original network: 84x84 input, conv 1->3 3x3, ReLU, conv 3->1 5x5 (106
parameters with biases), hard argmax. That is the default here
(``ExtractorConfig()``). Optional structural choices, which
:mod:`hypejax.discovery` uses to make the black-box search cheaper and the
output centred on the object:

* ``pool``: the frame is max-pooled by ``pool`` x ``pool`` before the CNN (a 2x2
  max-pool keeps every 2x2 object at full intensity and quarters the cost);
  positions are returned in full-resolution pixels.
* ``symmetric``: every kernel is mirror-symmetric in both axes (parametrised by
  its top-left quadrant). The response of a symmetric object in a symmetric
  surround is then symmetric about the object's centre.
* ``head``: ``"positive"`` (|w2|) or ``"separable"`` (a signed mix of the hidden
  channels pooled by one non-negative spatial kernel): the heatmap is a
  non-negative pooling of evidence, so it peaks at the centre of an evidence
  blob rather than at an edge or beside the object.
* ``k1=1``: the first conv is pointwise -- three learned ReLU functions of the
  pixel intensity -- so the evidence map is a function of intensity only.
* ``readout="centroid"``: the argmax, refined by the centroid of the heatmap's
  top band in a small window around it. A plateau (a symmetric filter on a
  wide object) then reads out at its middle instead of its first pixel, and
  positions get sub-pixel (sub-cell when pooled) precision.
* ``readout="soft"``: a differentiable soft-argmax (``temperature``).

Coordinates are (row, col) in full-resolution pixels, row 0 at the top, the
same convention as the environments; a pixel's centre is its integer index.

The convolutions are written as sums of shifted images (static loops over the
kernel taps, channel-first). On this project's CPUs XLA runs this about 3x
faster than ``lax.conv_general_dilated`` for such tiny kernels, and it fuses
ReLU and bias. Padding is SAME with zeros (the heatmap has the input's size).

Parameters are a flax pytree ``{"params": {"w1", "b1", "w2", "b2"}}``;
``flatten_params`` / ``unflatten_fn`` convert to and from the flat float32
vector CMA-ES searches over.
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree

from hypejax import checkpoint

__all__ = [
    "ExtractorConfig",
    "ExtractorCNN",
    "init_extractor",
    "num_params",
    "flatten_params",
    "unflatten_fn",
    "preprocess",
    "heatmaps",
    "readout",
    "refine_on_foreground",
    "object_template",
    "template_stencil",
    "template_centre",
    "match_template",
    "apply_extractor",
    "apply_preprocessed",
    "mask_objects",
    "stack_stencils",
    "background_frame",
    "preprocess_masked",
    "paint",
    "unsteady_pixels",
    "pixel_scale",
    "frames_view",
    "READOUTS",
]

READOUTS = ("argmax", "centroid", "soft")
HEADS = ("free", "positive", "separable")


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class ExtractorConfig:
    """Static configuration of an extractor (hashable: a jit static argument).

    Attributes:
        channels: hidden channels of the first conv (original 3).
        k1: first kernel size (odd; original 3).
        k2: second kernel size (odd; original 5).
        pool: max-pool factor applied to the frame first (1 = none); must
            divide the frame size.
        symmetric: mirror-symmetric kernels (see module doc).
        head: the second conv: ``"free"`` (any weights, the original),
            ``"positive"`` (weights |w|) or ``"separable"`` (a signed mix of
            the hidden channels, then one spatial kernel with weights |s|);
            see :class:`ExtractorCNN`.
        readout: ``"argmax"`` (the paper's hard argmax), ``"centroid"``
            (argmax refined by the local centroid of the top band) or
            ``"soft"`` (differentiable soft-argmax with ``temperature``).
        centroid_radius: half-size of the refinement window, in heatmap cells.
        centroid_band: cells whose response is within ``band * (max - mean)``
            of the max count in the centroid, weighted by how far above the
            band's floor they are (dimensionless, in (0, 1]).
        temperature: soft-argmax temperature, in heatmap units (> 0); the
            soft-argmax tends to the argmax as it goes to 0.
        input_scale: frames are multiplied by it before the CNN; ``None``
            means 1/255 for integer frames and 1 for float frames.
    """

    channels: int = 3
    k1: int = 3
    k2: int = 5
    pool: int = 1
    symmetric: bool = False
    head: str = "free"
    readout: str = "argmax"
    centroid_radius: int = 3
    centroid_band: float = 0.25
    temperature: float = 0.05
    input_scale: float | None = None

    def __post_init__(self) -> None:
        for name in ("channels", "k1", "k2", "pool", "centroid_radius"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < (0 if name == "centroid_radius" else 1):
                raise ValueError(f"ExtractorConfig.{name} must be a positive int, got {v!r}")
        for name in ("k1", "k2"):
            if getattr(self, name) % 2 != 1:
                raise ValueError(f"ExtractorConfig.{name} must be odd (SAME padding), got {getattr(self, name)}")
        if self.head not in HEADS:
            raise ValueError(f"ExtractorConfig.head must be one of {HEADS}, got {self.head!r}")
        if self.readout not in READOUTS:
            raise ValueError(f"ExtractorConfig.readout must be one of {READOUTS}, got {self.readout!r}")
        if not (0 < self.centroid_band <= 1):
            raise ValueError(f"ExtractorConfig.centroid_band must be in (0, 1], got {self.centroid_band}")
        if not (self.temperature > 0):
            raise ValueError(f"ExtractorConfig.temperature must be > 0, got {self.temperature}")


# ------------------------------------------------------------------ kernels
def _expand_symmetric(q: jax.Array, k: int) -> jax.Array:
    """Full k x k kernel from its top-left quadrant q[(k+1)//2, (k+1)//2, ...]."""
    idx = np.array([min(i, k - 1 - i) for i in range(k)])
    return q[idx][:, idx]


def _kernel_shape(k: int, symmetric: bool) -> int:
    return (k + 1) // 2 if symmetric else k


def _shift_conv(x: jax.Array, w: jax.Array, b: jax.Array) -> jax.Array:
    """SAME zero-padded 2-D cross-correlation as a sum of shifted images.

    x: f32[Cin, N, H, W]; w: f32[k, k, Cin, Cout]; b: f32[Cout].
    Returns f32[Cout, N, H, W].
    """
    k = w.shape[0]
    cin, _, H, W = x.shape
    p = k // 2
    xp = jnp.pad(x, ((0, 0), (0, 0), (p, p), (p, p)))
    outs = []
    for d in range(w.shape[3]):
        acc = jnp.broadcast_to(b[d], x.shape[1:])
        for c in range(cin):
            for i in range(k):
                for j in range(k):
                    acc = acc + w[i, j, c, d] * xp[c, :, i : i + H, j : j + W]
        outs.append(acc)
    return jnp.stack(outs)


def _param_shapes(config: ExtractorConfig) -> dict[str, tuple[int, ...]]:
    s1 = _kernel_shape(config.k1, config.symmetric)
    s2 = _kernel_shape(config.k2, config.symmetric)
    C = config.channels
    shapes = {"w1": (s1, s1, 1, C), "b1": (C,), "b2": (1,)}
    if config.head == "separable":
        shapes["w2"] = (s2, s2, 1, 1)
        shapes["v2"] = (C,)
    else:
        shapes["w2"] = (s2, s2, C, 1)
    return shapes


@checkpoint.register
class ExtractorCNN(nn.Module):
    """conv k1 (1 -> channels), ReLU, conv k2 (channels -> 1): a heatmap.

    ``__call__(x: f32[N, H, W]) -> f32[N, H, W]`` (already normalised, pooled
    frames; see :func:`preprocess`). Heads (``ExtractorConfig.head``):

    * ``"free"``: the original's conv, any weights.
    * ``"positive"``: weights |w2|: the heatmap is a non-negative pooling of
      ReLU features, so a uniform feature blob peaks at its centre.
    * ``"separable"``: ``h = sum_c v_c relu_c`` (a signed "evidence" map, which
      can prefer one intensity over a brighter one), then a non-negative
      spatial kernel |w2| pools the evidence: centred peaks *and* selectivity,
      with C + k2^2 instead of C k2^2 weights.
    """

    config: ExtractorConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        shapes = _param_shapes(cfg)
        w1 = self.param("w1", nn.initializers.normal(_scale_w1(cfg)), shapes["w1"])
        b1 = self.param("b1", nn.initializers.zeros, shapes["b1"])
        w2 = self.param("w2", nn.initializers.normal(_scale_w2(cfg)), shapes["w2"])
        b2 = self.param("b2", nn.initializers.zeros, shapes["b2"])
        if cfg.symmetric:
            w1 = _expand_symmetric(w1, cfg.k1)
            w2 = _expand_symmetric(w2, cfg.k2)
        h = jax.nn.relu(_shift_conv(x[None], w1, b1))
        if cfg.head == "separable":
            v2 = self.param("v2", nn.initializers.normal(1.0), shapes["v2"])
            mix = jnp.tensordot(v2, h, axes=(0, 0))[None]
            return _shift_conv(mix, jnp.abs(w2), b2)[0]
        if cfg.head == "positive":
            w2 = jnp.abs(w2)
        return _shift_conv(h, w2, b2)[0]


# Fan-in scaled normal init: a random extractor already produces a
# non-degenerate heatmap, a sensible CMA-ES starting mean.
def _scale_w1(cfg: ExtractorConfig) -> float:
    return 1.0 / cfg.k1


def _scale_w2(cfg: ExtractorConfig) -> float:
    fan = cfg.k2 if cfg.head == "separable" else cfg.k2 * np.sqrt(cfg.channels)
    return 1.0 / fan


def init_extractor(key: jax.Array, config: ExtractorConfig = ExtractorConfig()) -> dict:
    """Random extractor parameters: ``{"params": {"w1", "b1", "w2", "b2"}}``.

    The same pytree (and initial scales) as ``ExtractorCNN(config).init``, but
    drawn by a NumPy generator seeded from ``key``'s bits: deterministic per key
    and free of any XLA compilation, which matters because discovery restarts
    draw fresh random means.
    """
    _check_config(config)
    shapes = _param_shapes(config)
    rng = np.random.default_rng(key_bits(key))
    p = {
        "b1": jnp.zeros(shapes["b1"], jnp.float32),
        "b2": jnp.zeros(shapes["b2"], jnp.float32),
        "w1": jnp.asarray(rng.normal(0.0, _scale_w1(config), shapes["w1"]), jnp.float32),
        "w2": jnp.asarray(rng.normal(0.0, _scale_w2(config), shapes["w2"]), jnp.float32),
    }
    if config.head == "separable":
        p["v2"] = jnp.asarray(rng.normal(0.0, 1.0, shapes["v2"]), jnp.float32)
    return {"params": p}


def key_bits(key: jax.Array) -> np.ndarray:
    """uint32 bits of a PRNG key (raw uint32[2] or a typed key)."""
    if jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    bits = np.asarray(key)
    if bits.dtype != np.uint32:
        raise TypeError(f"key must be a PRNG key, got dtype {bits.dtype}")
    return bits.ravel()


def num_params(config: ExtractorConfig = ExtractorConfig()) -> int:
    """Number of free parameters of an extractor with ``config``."""
    return int(sum(np.prod(s) for s in _param_shapes(config).values()))


def flatten_params(params: Any) -> jax.Array:
    """Parameters pytree -> f32[num_params] (``jax.flatten_util.ravel_pytree``)."""
    return ravel_pytree(params)[0]


def unflatten_fn(config: ExtractorConfig = ExtractorConfig()) -> Callable[[jax.Array], dict]:
    """The inverse of :func:`flatten_params` for extractors of ``config``."""
    example = init_extractor(jax.random.PRNGKey(0), config)
    return ravel_pytree(example)[1]


def _check_config(config: Any) -> None:
    if not isinstance(config, ExtractorConfig):
        raise TypeError(f"config must be an ExtractorConfig, got {type(config).__name__}")


# ------------------------------------------------------------ preprocessing
def check_frames(frames: Any, name: str = "frames") -> jax.Array:
    """``frames`` [T, H, W] checked (:func:`frames_view`) as a JAX array."""
    return jnp.asarray(frames_view(frames, name))


def pixel_scale(dtype: Any) -> float:
    """The factor that brings frames of ``dtype`` to [0, 1] intensity units:
    1/255 for integer pixels, 1 for float frames (taken as already scaled)."""
    return 1.0 / 255.0 if jnp.issubdtype(dtype, jnp.integer) else 1.0


def _input_scale(dtype: Any, config: ExtractorConfig) -> float:
    if config.input_scale is not None:
        return float(config.input_scale)
    return pixel_scale(dtype)


def preprocess(
    frames: jax.Array, config: ExtractorConfig = ExtractorConfig(), subtract: Any = None
) -> jax.Array:
    """Normalise (uint8 -> [0, 1]) and max-pool frames.

    Args:
        frames: [T, H, W] uint8 or float frames; H and W divisible by ``pool``.
        subtract: optional [H, W] background, in the frames' units. The CNN
            then sees the frame minus it (signed foreground, in [-1, 1] for
            uint8 frames): static structure gives no evidence, so a dim
            object need not outshine a bright wall.

    Returns:
        f32[T, H // pool, W // pool].
    """
    _check_config(config)
    frames = check_frames(frames)
    T, H, W = frames.shape
    p = config.pool
    if H % p or W % p:
        raise ValueError(f"frame size {(H, W)} is not divisible by pool={p}")
    x = frames.astype(jnp.float32)
    if subtract is not None:
        bg = jnp.asarray(subtract, jnp.float32)
        if bg.shape != (H, W):
            raise ValueError(f"subtract must be an [H, W] = {(H, W)} background, got shape {bg.shape}")
        x = x - bg[None]
    x = x * _input_scale(frames.dtype, config)
    if p > 1:
        x = x.reshape(T, H // p, p, W // p, p).max(axis=(2, 4))
    return x


def heatmaps(params: Any, x: jax.Array, config: ExtractorConfig = ExtractorConfig()) -> jax.Array:
    """Heatmaps f32[N, h, w] of preprocessed frames x f32[N, h, w]."""
    return ExtractorCNN(config).apply(params, x)


def readout(h: jax.Array, config: ExtractorConfig = ExtractorConfig()) -> jax.Array:
    """Heatmaps f32[N, h, w] -> positions f32[N, 2] (row, col) in full-res pixels.

    A heatmap cell (i, j) of a ``pool``-pooled frame covers full-res pixels
    ``pool*i .. pool*i + pool - 1``; its position is their centre.
    """
    N, hh, ww = h.shape
    flat = h.reshape(N, -1)
    if config.readout == "soft":
        # Soft-argmax: softmax(h / T) expectation of the cell coordinates.
        p = jax.nn.softmax(flat / config.temperature, axis=-1).reshape(N, hh, ww)
        r = jnp.sum(p.sum(axis=2) * jnp.arange(hh, dtype=jnp.float32), axis=1)
        c = jnp.sum(p.sum(axis=1) * jnp.arange(ww, dtype=jnp.float32), axis=1)
        pos = jnp.stack([r, c], axis=-1)
    else:
        idx = jnp.argmax(flat, axis=-1)
        pos_i = jnp.stack([idx // ww, idx % ww], axis=-1)
        pos = pos_i.astype(jnp.float32)
        if config.readout == "centroid":
            pos = jax.vmap(lambda hm, pi: _centroid(hm, pi, config))(h, pos_i)
    # NaN heatmaps (a diverging candidate) must not read out as a valid pixel.
    bad = ~jnp.all(jnp.isfinite(flat), axis=-1)
    pos = jnp.where(bad[:, None], jnp.nan, pos)
    p = config.pool
    return pos * p + (p - 1) / 2.0


def _centroid(hm: jax.Array, pi: jax.Array, config: ExtractorConfig) -> jax.Array:
    """Centroid of the top band of ``hm`` in a window around the argmax ``pi``."""
    R = config.centroid_radius
    m = hm[pi[0], pi[1]]
    floor = m - config.centroid_band * (m - jnp.mean(hm))
    hp = jnp.pad(hm, R, constant_values=-jnp.inf)
    win = lax.dynamic_slice(hp, (pi[0], pi[1]), (2 * R + 1, 2 * R + 1))
    w = jnp.maximum(win - floor, 0.0)
    off = jnp.arange(-R, R + 1, dtype=jnp.float32)
    tot = w.sum()
    ok = tot > 0
    safe = jnp.where(ok, tot, 1.0)
    dr = jnp.sum(w.sum(axis=1) * off) / safe
    dc = jnp.sum(w.sum(axis=0) * off) / safe
    # A flat heatmap (max == mean) has no band: keep the argmax.
    return pi.astype(jnp.float32) + jnp.where(ok, jnp.stack([dr, dc]), 0.0)


def refine_on_foreground(
    frames: jax.Array, background: jax.Array, positions: jax.Array, radius: int, tol: float = 2.0 / 255.0
) -> jax.Array:
    """Readouts moved to the centroid of the foreground around them.

    The heatmap of an intensity-selective CNN peaks where its preferred
    intensity is, which for a small, blurred object (ALE's 3 px tall paddle
    after resizing) is a dim edge row, not the middle; on pooled frames the
    peak is also a 2 px cell. The foreground (``|frame - background| -
    tol``, clipped at 0) in the square of half-size ``radius`` + 0.5 px
    centred on the readout weighs the pixel centres, each pixel by the part of
    it inside the square: an object wider than the square keeps its sub-pixel
    readout, a smaller one moves to its centroid. No foreground there keeps
    the readout.

    Args:
        frames: [N, H, W] frames (integer frames are divided by 255).
        background: [H, W] the static scene, same units as ``frames``.
        positions: f32[N, 2] (row, col) px readouts (NaN stays NaN).
        radius: the square's half-size in px, less half a pixel (>= 1).
        tol: foreground threshold in [0, 1] intensity units.

    Returns:
        f32[N, 2] refined (row, col) px.
    """
    frames = check_frames(frames)
    fg = jnp.maximum(jnp.abs(frames.astype(jnp.float32) - jnp.asarray(background, jnp.float32))
                     * pixel_scale(frames.dtype) - tol, 0.0)
    R = int(radius)
    _, H, W = fg.shape
    P = R + 1
    fgp = jnp.pad(fg, ((0, 0), (P, P), (P, P)))
    pos = jnp.asarray(positions, jnp.float32)
    ok = jnp.all(jnp.isfinite(pos), axis=-1)
    p = jnp.clip(jnp.where(ok[:, None], pos, 0.0), 0.0, jnp.array([H - 1.0, W - 1.0]))
    base = jnp.floor(p).astype(jnp.int32)  # the box's pixels: base - R .. base + R + 1
    off = jnp.arange(-R, R + 2, dtype=jnp.float32)

    def one(f, b, q, p0):
        box = lax.dynamic_slice(f, (b[0] + P - R, b[1] + P - R), (2 * R + 2, 2 * R + 2))
        cr, cc = b[0] + off, b[1] + off  # pixel centres
        # The part of each pixel [c - 1/2, c + 1/2] inside [q - R - 1/2, q + R + 1/2].
        wr = jnp.clip(jnp.minimum(cr + 0.5, q[0] + R + 0.5) - jnp.maximum(cr - 0.5, q[0] - R - 0.5), 0.0, 1.0)
        wc = jnp.clip(jnp.minimum(cc + 0.5, q[1] + R + 0.5) - jnp.maximum(cc - 0.5, q[1] - R - 0.5), 0.0, 1.0)
        w = box * wr[:, None] * wc[None, :]
        tot = w.sum()
        safe = jnp.where(tot > 0, tot, 1.0)
        c = jnp.stack([jnp.sum(w.sum(axis=1) * cr), jnp.sum(w.sum(axis=0) * cc)]) / safe
        return jnp.where(tot > 0, c, p0)

    return jax.vmap(one)(fgp, base, p, pos)


# ------------------------------------------------------------------ appearance
def _odd_size(size: Any, name: str = "size") -> tuple[int, int]:
    h, w = _box_size(size)
    if h % 2 == 0 or w % 2 == 0:
        raise ValueError(f"{name} must be odd on both axes (a centre pixel), got {(h, w)}")
    return h, w


def _foreground(frames: jax.Array, background: jax.Array) -> jax.Array:
    """f32 frame - background in [0, 1] intensity units."""
    s = pixel_scale(frames.dtype)
    return (frames.astype(jnp.float32) - jnp.asarray(background, jnp.float32)) * s


@partial(jax.jit, static_argnames=("size",))
def _patches(frames, background, base, size):
    h, w = size
    fg = jnp.pad(_foreground(frames, background), ((0, 0), (h, h), (w, w)))
    return jax.vmap(lambda f, b: lax.dynamic_slice(f, (b[0] + h - h // 2, b[1] + w - w // 2), (h, w)))(fg, base)


def object_template(
    frames: Any,
    positions: Any,
    background: Any,
    size: tuple[int, int] | int,
    valid: Any = None,
    max_frames: int = 20_000,
    chunk: int = 4096,
) -> np.ndarray:
    """An object's appearance from its track: f32[h, w], the per-pixel median
    of ``frame - background`` (in [0, 1] intensity units) over the (h, w)
    patches centred on ``round(positions)``.

    The median over many frames keeps what moves with the readout (the
    object) and drops what is beside it only sometimes (another object it
    touches). ``frames`` [T, H, W]; ``positions`` f32[T, 2] px (NaN: not
    used); ``background`` [H, W] the scene behind the object; ``size`` odd
    (h, w) px; ``valid`` optional bool[T] frames to use; at most
    ``max_frames`` of them, evenly spaced. Pixels off the screen count as
    background.
    """
    frames = frames_view(frames)
    T, H, W = frames.shape
    size = _odd_size(size)
    pos = np.asarray(positions, np.float32)
    if pos.shape != (T, 2):
        raise ValueError(f"positions must have shape [T={T}, 2], got {pos.shape}")
    bg = jnp.asarray(background)
    if bg.shape != (H, W):
        raise ValueError(f"background must be an [H, W] = {(H, W)} image, got shape {bg.shape}")
    ok = np.all(np.isfinite(pos), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        raise ValueError("object_template needs a frame with a finite position")
    idx = np.unique(idx[np.linspace(0, idx.size - 1, min(idx.size, int(max_frames))).astype(np.int64)])
    base = np.round(pos[idx]).astype(np.int32)
    base = np.clip(base, 0, np.array([H - 1, W - 1]))
    parts = [np.asarray(_patches(jnp.asarray(frames[idx[t:t + chunk]]), bg, jnp.asarray(base[t:t + chunk]), size))
             for t in range(0, idx.size, chunk)]
    return np.median(np.concatenate(parts, axis=0), axis=0).astype(np.float32)


def template_stencil(template: Any, tol: float = 4.0 / 255.0) -> jax.Array:
    """bool[h, w]: the template's object pixels, where its foreground's
    magnitude is at least a quarter of its largest one (and above ``tol``)."""
    a = jnp.abs(jnp.asarray(template, jnp.float32))
    return a >= jnp.maximum(tol, 0.25 * jnp.max(a))


def _bounding_box(mask: jax.Array) -> jax.Array:
    """bool[h, w]: the smallest box holding every True pixel of ``mask``."""
    def span(a):
        return (jnp.cumsum(a) > 0) & (jnp.cumsum(a[::-1])[::-1] > 0)
    return span(mask.any(axis=1))[:, None] & span(mask.any(axis=0))[None, :]


def template_centre(template: Any) -> jax.Array:
    """f32[2]: the centroid (row, col) of the template's object pixels
    (:func:`template_stencil`) relative to its centre pixel, px."""
    t = jnp.asarray(template, jnp.float32)
    h, w = t.shape
    m = template_stencil(t).astype(jnp.float32)
    tot = jnp.maximum(m.sum(), 1.0)
    r = jnp.sum(m.sum(axis=1) * (jnp.arange(h) - h // 2)) / tot
    c = jnp.sum(m.sum(axis=0) * (jnp.arange(w) - w // 2)) / tot
    return jnp.stack([r, c])


def match_template(
    frames: jax.Array, background: jax.Array, positions: jax.Array, template: Any, radius: int
) -> jax.Array:
    """Readouts moved to where the object's appearance fits best.

    A CNN's readout is pulled off an object by what touches it (the pusher's
    block beside the gripper). The template (:func:`object_template`) is
    compared with ``frame - background`` at every whole-pixel shift of up to
    ``radius`` px about ``round(positions)`` (the sum of absolute
    differences over the bounding box of the template's object pixels, so a
    neighbour outside that box adds nothing where the object fits; the
    smaller shift wins a tie), and the readout becomes
    the centroid of the object's pixels placed there
    (:func:`template_centre`).

    Args:
        frames: [N, H, W] frames (integer frames are divided by 255).
        background: [H, W] the scene behind the object, same units.
        positions: f32[N, 2] (row, col) px readouts; NaN stays NaN.
        template: f32[h, w], h and w odd.
        radius: the largest shift in px on each axis (>= 1).

    Returns:
        f32[N, 2] (row, col) px.
    """
    frames = check_frames(frames)
    t = jnp.asarray(template, jnp.float32)
    if t.ndim != 2:
        raise ValueError(f"template must be f32[h, w], got shape {t.shape}")
    _odd_size(t.shape, "the template's shape")
    R = int(radius)
    if R < 1:
        raise ValueError(f"radius must be an int >= 1 (px), got {radius!r}")
    h, w = t.shape
    _, H, W = frames.shape
    P = max(h, w) + R
    fg = jnp.pad(_foreground(frames, background), ((0, 0), (P, P), (P, P)))
    pos = jnp.asarray(positions, jnp.float32)
    ok = jnp.all(jnp.isfinite(pos), axis=-1)
    q = jnp.clip(jnp.round(jnp.where(ok[:, None], pos, 0.0)), 0, jnp.array([H - 1, W - 1])).astype(jnp.int32)
    d = jnp.arange(-R, R + 1)
    tie = 1e-6 * (d[:, None] ** 2 + d[None, :] ** 2)
    box = _bounding_box(template_stencil(t)).astype(jnp.float32)

    def one(f, b):
        win = lax.dynamic_slice(f, (b[0] + P - h // 2 - R, b[1] + P - w // 2 - R), (h + 2 * R, w + 2 * R))
        cost = jnp.stack([jnp.stack([jnp.sum(box * jnp.abs(lax.dynamic_slice(win, (i, j), (h, w)) - t))
                                     for j in range(2 * R + 1)]) for i in range(2 * R + 1)]) + tie
        k = jnp.argmin(cost)
        return jnp.stack([d[k // (2 * R + 1)], d[k % (2 * R + 1)]]).astype(jnp.float32)

    shift = jax.vmap(one)(fg, q)
    out = q.astype(jnp.float32) + shift + template_centre(t)[None]
    return jnp.where(ok[:, None], out, jnp.nan)


def _map_chunks(fn: Callable[[jax.Array], jax.Array], x: jax.Array, chunk: int) -> jax.Array:
    """fn over the leading axis of x in chunks of ``chunk`` (lax.map): bounded memory."""
    T = x.shape[0]
    if T <= chunk:
        return fn(x)
    n = -(-T // chunk)
    pad = n * chunk - T
    xp = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
    out = lax.map(fn, xp.reshape((n, chunk) + x.shape[1:]))
    return out.reshape((n * chunk,) + out.shape[2:])[:T]


def apply_preprocessed(
    params: Any, x: jax.Array, config: ExtractorConfig = ExtractorConfig(), chunk: int = 256
) -> jax.Array:
    """Positions f32[T, 2] (full-res pixels) of preprocessed frames f32[T, h, w]."""
    return _map_chunks(lambda xc: readout(heatmaps(params, xc, config), config), x, chunk)


def apply_extractor(
    params: Any, frames: jax.Array, config: ExtractorConfig = ExtractorConfig(), chunk: int = 256
) -> jax.Array:
    """phi(s) for every frame: f32[T, 2] (row, col) in full-resolution pixels.

    Args:
        params: extractor parameters (from :func:`init_extractor` or discovery).
        frames: [T, H, W] uint8 or float frames.
        config: the extractor's static configuration.
        chunk: frames per chunk (lax.map over chunks keeps memory at
            O(chunk * H * W) however long the data is).

    Raises:
        ValueError: empty data, wrong rank, bad chunk.
    """
    _check_config(config)
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    x = preprocess(frames, config)
    return apply_preprocessed(params, x, config, chunk)


# ------------------------------------------------------------------ masking
def background_frame(
    frames: jax.Array,
    rows_per_chunk: int = 8,
    leave_out: Any = None,
    size: tuple[int, int] | int = (6, 11),
) -> jax.Array:
    """Per-pixel temporal median of ``frames`` [T, H, W] -> [H, W] (same dtype).

    The static part of the scene (walls, most blocks) estimated from pixels
    only; :func:`mask_objects` paints learned objects over with it. Computed
    ``rows_per_chunk`` image rows at a time (fewer for a long recording: a
    chunk's float copy stays under ~256 MB), so that a long recording (e.g.
    200k frames, 5.6 GB as float32) is not copied whole for the sort.

    ``leave_out``: optional f32[T, M, 2] (or [T, 2]) positions of learned
    objects. Each pixel's median is then taken over the frames in which no
    object's ``size`` (h, w) box (as :func:`mask_objects` draws it) covers
    it, so an object that rests in one place in most frames (a paddle pinned
    against a wall by random play) is not part of the scene behind it; a
    pixel covered in every frame keeps the plain median. NaN positions
    cover nothing.
    """
    frames = frames_view(frames)
    dtype = jnp.dtype(frames.dtype)
    T, H, W = frames.shape
    # A chunk's float copy stays under ~256 MB however long the recording.
    rows_per_chunk = max(1, min(int(rows_per_chunk), (1 << 28) // (4 * T * W)))
    pos = None
    if leave_out is not None:
        pos, size = jnp.asarray(_object_positions(leave_out, T, "leave_out")), _box_size(size)
    cols = jnp.arange(W, dtype=jnp.float32)
    parts = []
    # numpy's median selects (introselect, O(T) a pixel); XLA's CPU median
    # sorts every pixel's T values (BENCHMARKS.md, the background median).
    for r in range(0, H, rows_per_chunk):
        x = np.asarray(frames[:, r:r + rows_per_chunk]).astype(np.float32)
        if pos is None:
            parts.append(np.median(x, axis=0))
            continue
        rows = jnp.float32(r) + jnp.arange(x.shape[1], dtype=jnp.float32)
        covered = np.asarray(_covered_rows(pos, rows, cols, size))  # [T, R, W]
        always = covered.all(axis=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the always-covered pixels: all-NaN
            med = np.nanmedian(np.where(covered, np.float32(np.nan), x), axis=0)
        if always.any():
            med[always] = np.median(x[:, always], axis=0)
        parts.append(med)
    med = jnp.asarray(np.concatenate(parts, axis=0), jnp.float32)
    return med.astype(dtype) if jnp.issubdtype(dtype, jnp.integer) else med


def frames_view(frames: Any, name: str = "frames") -> Any:
    """``frames`` checked: shape [T, H, W] with T > 0, integer or float. A
    numpy or JAX array is returned as it is, not copied (a long recording is
    then copied a chunk at a time by its consumer); anything else becomes
    numpy. :func:`check_frames` is the same as a JAX array."""
    if not (hasattr(frames, "shape") and hasattr(frames, "dtype")):
        frames = np.asarray(frames)
    if len(frames.shape) != 3:
        raise ValueError(f"{name} must have shape [T, H, W] (one channel), got {tuple(frames.shape)}")
    if frames.shape[0] == 0:
        raise ValueError(f"{name} is empty (T = 0)")
    if not (jnp.issubdtype(frames.dtype, jnp.integer) or jnp.issubdtype(frames.dtype, jnp.floating)):
        raise TypeError(f"{name} must be integer or float, got dtype {frames.dtype}")
    return frames


def preprocess_masked(
    frames: Any,
    positions: Any,
    size: tuple[int, int] | int,
    background: Any,
    config: ExtractorConfig = ExtractorConfig(),
    chunk: int = 4096,
    *,
    subtract: bool = False,
    region: Any = None,
    stencils: Any = None,
) -> jax.Array:
    """``preprocess(mask_objects(frames, positions, size, background, stencils), config)``
    in jitted chunks of ``chunk`` frames: f32[T, H // pool, W // pool]. The
    masked frames never exist at full size, so a long recording (numpy or
    JAX, [T, H, W]) costs its pooled size only; ``positions`` f32[T, M, 2].
    ``region``: optional bool[H, W] pixels painted with ``background`` in
    every frame too (:func:`unsteady_pixels`); ``subtract``: the CNN sees
    the masked frame minus ``background`` (:func:`preprocess`)."""
    frames = frames_view(frames)
    T = frames.shape[0]
    pos = _object_positions(positions, T)
    bg = jnp.asarray(background)
    if (subtract or region is not None) and bg.shape != tuple(frames.shape[1:]):
        raise ValueError(f"subtract and region need an [H, W] background image, got shape {bg.shape}")
    reg = None if region is None else _check_region(region, frames.shape[1:])
    size, st = _box_size(size), _check_stencils(stencils, pos.shape[1])
    return jnp.concatenate([_preprocess_masked_jit(jnp.asarray(frames[t:t + chunk]), jnp.asarray(pos[t:t + chunk]),
                                                   size, bg, config, bool(subtract), reg, st)
                            for t in range(0, T, chunk)], axis=0)


@partial(jax.jit, static_argnames=("size", "config", "subtract"))
def _preprocess_masked_jit(frames, positions, size, background, config, subtract=False, region=None, stencils=None):
    return preprocess(paint(mask_objects(frames, positions, size, background, stencils), region, background), config,
                      background if subtract else None)


def _box_size(size: Any) -> tuple[int, int]:
    """(height, width) px of an object box: a positive int (a square) or a pair."""
    if isinstance(size, (int, np.integer)):
        size = (int(size), int(size))
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"size must be a positive int or (height, width), got {size!r}")
    return tuple(int(v) for v in size)


def _object_positions(positions: Any, T: int, name: str = "positions") -> np.ndarray:
    """f32[T, M, 2] positions of M objects per frame (f32[T, 2] is one object)."""
    pos = np.asarray(positions, np.float32)
    pos = pos[:, None, :] if pos.ndim == 2 else pos
    if pos.ndim != 3 or pos.shape[0] != T or pos.shape[2] != 2:
        raise ValueError(f"{name} must have shape [T={T}, M, 2], got {pos.shape}")
    return pos


def _covered(positions: jax.Array, rows: jax.Array, cols: jax.Array, size: tuple[int, int]) -> jax.Array:
    """bool[T, R, C]: pixel (rows[r], cols[c]) lies in some object's box.

    The box of sh x sw pixels is centred on the position: pixel k is inside
    when |k - centre| <= (s - 1) / 2 (+ 0.25 slack so a half-pixel centre
    gets s px). ``positions`` f32[T, M, 2]; NaN compares False: covers nothing.
    """
    sh, sw = size
    dr = jnp.abs(rows[None, None, :] - positions[..., 0:1]) <= (sh - 1) / 2.0 + 0.25
    dc = jnp.abs(cols[None, None, :] - positions[..., 1:2]) <= (sw - 1) / 2.0 + 0.25
    return jnp.any(dr[:, :, :, None] & dc[:, :, None, :], axis=1)


_covered_rows = jax.jit(_covered, static_argnames=("size",))


def _covered_stencil(positions: jax.Array, rows: jax.Array, cols: jax.Array, stencils: jax.Array) -> jax.Array:
    """bool[T, R, C]: pixel (rows[r], cols[c]) is one of some object's
    stencil pixels; stencil m (bool[h, w], h and w odd) has its centre pixel
    on round(positions[:, m]). NaN positions cover nothing."""
    M, h, w = stencils.shape
    c = jnp.round(positions)
    ok = jnp.all(jnp.isfinite(c), axis=-1)[..., None]  # [T, M, 1]
    dr = rows[None, None, :] - jnp.where(ok, c[..., 0:1], -1e4) + h // 2  # [T, M, R]: stencil row of pixel row r
    dc = cols[None, None, :] - jnp.where(ok, c[..., 1:2], -1e4) + w // 2
    inr, inc = (dr >= 0) & (dr < h), (dc >= 0) & (dc < w)
    ir, ic = jnp.clip(dr, 0, h - 1).astype(jnp.int32), jnp.clip(dc, 0, w - 1).astype(jnp.int32)
    hit = stencils[jnp.arange(M)[None, :, None, None], ir[:, :, :, None], ic[:, :, None, :]]
    return jnp.any(hit & inr[:, :, :, None] & inc[:, :, None, :], axis=1)


def _check_stencils(stencils: Any, M: int) -> jax.Array | None:
    """``stencils`` as bool[M, h, w] (h, w odd), or None."""
    if stencils is None:
        return None
    st = jnp.asarray(stencils).astype(bool)
    if st.ndim != 3 or st.shape[0] != M or st.shape[1] % 2 == 0 or st.shape[2] % 2 == 0:
        raise ValueError(f"stencils must be bool[M={M}, h, w] with h and w odd, got shape {st.shape}")
    return st


def stack_stencils(stencils: Any) -> jax.Array:
    """bool[M, h, w]: M stencils (each bool[h_m, w_m], odd sizes) padded
    about their centre pixels to the largest height and width."""
    st = [jnp.asarray(x).astype(bool) for x in stencils]
    if not st:
        raise ValueError("stack_stencils needs at least one stencil")
    for x in st:
        if x.ndim != 2:
            raise ValueError(f"a stencil must be bool[h, w], got shape {x.shape}")
        _odd_size(x.shape, "a stencil's shape")
    h, w = max(x.shape[0] for x in st), max(x.shape[1] for x in st)
    return jnp.stack([jnp.pad(x, (((h - x.shape[0]) // 2,) * 2, ((w - x.shape[1]) // 2,) * 2)) for x in st])


def _fill(frames: jax.Array, where: jax.Array, background: Any) -> jax.Array:
    """``frames`` [T, H, W] with ``background`` ([H, W] or a scalar) where
    ``where`` (bool, broadcast to [T, H, W]) holds; same dtype."""
    bg = jnp.broadcast_to(jnp.asarray(background, jnp.float32), frames.shape[1:])
    out = jnp.where(where, bg[None], frames.astype(jnp.float32))
    if jnp.issubdtype(frames.dtype, jnp.integer):
        out = jnp.round(out)
    return out.astype(frames.dtype)


def _check_region(region: Any, shape: tuple) -> jax.Array:
    reg = jnp.asarray(region)
    if reg.shape != tuple(shape):
        raise ValueError(f"region must be a bool[H, W] = {tuple(shape)} mask, got shape {reg.shape}")
    return reg.astype(bool)


def paint(frames: jax.Array, region: Any, background: Any) -> jax.Array:
    """``frames`` [T, H, W] with the pixels of ``region`` (bool[H, W], or
    None: nothing) replaced by ``background`` ([H, W] or a scalar); same dtype."""
    if region is None:
        return frames
    return _fill(frames, jnp.asarray(region).astype(bool)[None], background)


def unsteady_pixels(
    frames: Any,
    positions: Any,
    size: tuple[int, int] | int,
    background: Any,
    fraction: float,
    tol: float = 2.0 / 255.0,
    chunk: int = 4096,
    stencils: Any = None,
) -> np.ndarray:
    """bool[H, W]: pixels that differ from ``background`` in at least
    ``fraction`` of ``frames`` once the learned objects (``positions``
    f32[T, M, 2], ``size`` (h, w) boxes or their ``stencils`` as in
    :func:`mask_objects`) are painted over.

    A moving object covers any one pixel in few frames; what differs from
    the scene in many is no such object: a score display, a hole left in a
    wall of bricks, the rim of a learned object. ``tol``: in [0, 1] units of
    intensity (integer frames are read as 0..255).
    """
    frames = frames_view(frames)
    T, H, W = frames.shape
    if not (0 < fraction <= 1):
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    pos = _object_positions(positions, T)
    bg = jnp.asarray(background)
    if bg.shape != (H, W):
        raise ValueError(f"background must be an [H, W] = {(H, W)} image, got shape {bg.shape}")
    size, st = _box_size(size), _check_stencils(stencils, pos.shape[1])
    count = np.zeros((H, W), np.int64)
    for t in range(0, T, chunk):
        count += np.asarray(_count_off(jnp.asarray(frames[t:t + chunk]), jnp.asarray(pos[t:t + chunk]), size, bg,
                                       jnp.float32(tol / pixel_scale(frames.dtype)), st))
    return count >= fraction * T


@partial(jax.jit, static_argnames=("size",))
def _count_off(frames, positions, size, background, tol, stencils=None):
    m = mask_objects(frames, positions, size, background, stencils).astype(jnp.float32)
    return jnp.sum(jnp.abs(m - background.astype(jnp.float32)[None]) > tol, axis=0, dtype=jnp.int32)


def mask_objects(
    frames: jax.Array,
    positions: jax.Array,
    size: tuple[int, int] | int,
    background: jax.Array | float = 0.0,
    stencils: Any = None,
) -> jax.Array:
    """Remove already-learned objects from frames (Sec. III.A, last paragraph).

    The paper "subtracts the mean of a fixed region around an already learned
    object". Taken literally that lowers but does not remove a bright object
    (a 191 paddle in a dark 6x12 region keeps about 155), so here the fixed
    region is *painted with the background* instead: with a static background
    image (e.g. :func:`background_frame`) the object vanishes and the region
    looks like the scene behind it; with a scalar it is filled with that value.

    Args:
        frames: [T, H, W] frames (any dtype; the result has the same dtype).
        positions: f32[T, M, 2] (row, col) centres of M learned objects per
            frame, in pixels, as returned by :func:`apply_extractor` (f32[T, 2]
            is accepted for M = 1). NaN positions mask nothing.
        size: (height, width) of the masked box, in pixels, centred on the
            position (rounded to the nearest pixel grid); an int for a square.
        background: a scalar or an [H, W] image.
        stencils: optional bool[M, h, w] (h, w odd): object m's own pixels
            (e.g. :func:`template_stencil`), its centre pixel on
            ``round(positions[:, m])``, painted instead of the box (``size``
            is then not used): a box wider than the object also paints over
            the part of another object that touches it.

    Returns:
        frames with the boxes (or stencils) replaced by ``background``.
    """
    frames = check_frames(frames)
    positions = jnp.asarray(positions, jnp.float32)
    if positions.ndim == 2:
        positions = positions[:, None, :]
    T, H, W = frames.shape
    if positions.ndim != 3 or positions.shape[0] != T or positions.shape[2] != 2:
        raise ValueError(f"positions must have shape [T={T}, M, 2], got {positions.shape}")
    rows, cols = jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32)
    st = _check_stencils(stencils, positions.shape[1])
    box = _covered(positions, rows, cols, _box_size(size)) if st is None else _covered_stencil(positions, rows, cols, st)
    return _fill(frames, box, background)
