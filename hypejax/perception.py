"""Perception: where an object's (row, col) position comes from (paper Sec. III.A).

An object is located by a :class:`Perception`: a slice of the env's
perfect-perception state vector, a learned extractor (any
``fn(params, obs) -> float[2]``, e.g. the CNNs of :mod:`hypejax.extractors`,
or a :class:`MaskedExtractor`), or the abstract primitive-action object, whose
"position" is ``(last primitive action, 0)``.

:func:`locate` finds one object on one observation (jittable, used inside
rollouts); :func:`positions` runs it over a recorded dataset (host side, in
chunks). Ground truth (``env.true_positions``) is never read here.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hypejax import checkpoint
from hypejax import extractors as ex

__all__ = [
    "PERCEPTION_KINDS",
    "Perception",
    "state_slice",
    "learned",
    "ExtractorFn",
    "from_extractor",
    "primitive_actions",
    "locate",
    "MaskedExtractor",
    "mask_stencils",
    "positions",
    "heatmap",
]

PERCEPTION_KINDS = ("state", "extractor", "action")


# ------------------------------------------------------------------ perception
@checkpoint.register
@struct.dataclass
class Perception:
    """Where an object's (row, col) position comes from.

    kind: static, one of ``"state"`` (``obs[start:start + 2]`` of a flat
      state vector), ``"extractor"`` (``extractor(params, obs) -> float[2]``)
      or ``"action"`` (the abstract primitive-action object).
    params: pytree of the extractor (e.g. CNN weights); None otherwise.
    """

    kind: str = struct.field(pytree_node=False, default="state")
    start: int = struct.field(pytree_node=False, default=0)
    extractor: Callable | None = struct.field(pytree_node=False, default=None)
    params: Any = None

    @property
    def abstract(self) -> bool:
        return self.kind == "action"


def state_slice(start: int) -> Perception:
    """Perfect perception: the object is ``obs[start:start+2]`` (row, col)."""
    if not isinstance(start, int) or start < 0:
        raise ValueError(f"start must be a non-negative int, got {start!r}")
    return Perception(kind="state", start=start)


def learned(extractor: Callable, params: Any) -> Perception:
    """A learned object extractor ``extractor(params, obs) -> float[2]`` (row,
    col pixels). ``extractor`` must be a pure, hashable callable (a module-level
    function or a ``functools.partial`` of one); ``params`` is its pytree."""
    if not callable(extractor):
        raise TypeError(f"extractor must be callable, got {type(extractor).__name__}")
    return Perception(kind="extractor", extractor=extractor, params=params)


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class ExtractorFn:
    """``fn(params, obs) -> float32[2]`` running a CNN of
    :mod:`hypejax.extractors` on one frame ``obs`` [H, W]. A frozen dataclass,
    so equal configs hash equal and share compiled code."""

    config: Any = None

    def __call__(self, params: Any, obs: jax.Array) -> jax.Array:
        config = self.config if self.config is not None else ex.ExtractorConfig()
        return ex.apply_extractor(params, jnp.asarray(obs)[None], config)[0]


def from_extractor(params: Any, config: Any = None) -> Perception:
    """Perception by a learned CNN of :mod:`hypejax.extractors` (``params`` from
    object discovery, ``config`` its ``ExtractorConfig``; None = default)."""
    return learned(ExtractorFn(config), params)


def primitive_actions() -> Perception:
    """The abstract primitive-action object; its position is (last action, 0)."""
    return Perception(kind="action")


def locate(perception: Perception, obs: jax.Array, last_action: jax.Array) -> jax.Array:
    """Position of the object seen by ``perception``: float32[2].

    ``obs`` is one (unbatched) base-env observation; ``last_action`` int32[]
    is the previous primitive action (used by the abstract action object).
    """
    if perception.kind == "state":
        obs = jnp.asarray(obs)
        if obs.ndim != 1 or obs.shape[0] < perception.start + 2:
            raise ValueError(
                f"state perception obs[{perception.start}:{perception.start + 2}] needs a "
                f"flat state vector, got obs of shape {obs.shape}"
            )
        return obs[perception.start : perception.start + 2].astype(jnp.float32)
    if perception.kind == "extractor":
        pos = jnp.asarray(perception.extractor(perception.params, obs), jnp.float32)
        if pos.shape != (2,):
            raise ValueError(f"extractor must return a (row, col) of shape (2,), got {pos.shape}")
        return pos
    if perception.kind == "action":
        return jnp.stack([jnp.asarray(last_action, jnp.float32), jnp.float32(0.0)])
    raise ValueError(f"unknown perception kind {perception.kind!r}; expected {PERCEPTION_KINDS}")


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class MaskedExtractor:
    """``fn(params, obs) -> float32[2]``: a discovered CNN that first paints over
    the objects that were masked when it was discovered (Sec. III.A), so it
    sees frames at run time as it saw them in discovery.

    ``masks``: the extractor callables of those objects (each ``fn(params,
    obs) -> float[2]``); params ``{"net": cnn, "masks": {"0": ..., "1": ...},
    "background": [H, W] frame}``, and ``"region"`` (bool[H, W], optional):
    pixels painted with the background in every frame
    (:func:`hypejax.extractors.unsteady_pixels`). ``subtract``: the CNN sees
    the frame minus the background (``DiscoveryConfig.foreground_input``).
    ``refine``: > 0 moves the CNN's readout to the centroid of the (masked)
    frame's foreground within ``refine`` px
    (:func:`hypejax.extractors.refine_on_foreground`); 0 keeps it.
    ``match_radius``: > 0 and a ``"template"`` (f32[h, w], the object's
    appearance, :func:`hypejax.extractors.object_template`) in params: the
    readout then moves to where the template fits best within that many px
    (:func:`hypejax.extractors.match_template`). A masked object with a
    template is painted over as its sprite, not as the ``mask_size`` box
    (:func:`mask_stencils`). Frozen and hashable, so equal extractors share
    compiled code.
    """

    config: ex.ExtractorConfig = ex.ExtractorConfig()
    masks: tuple = ()
    mask_size: tuple = (6, 11)
    refine: int = 0
    subtract: bool = False
    match_radius: int = 0

    def view(self, params: Any, frames: jax.Array, pts: jax.Array | None) -> jax.Array:
        """Frames [N, H, W] as the CNN's input sees them before scaling: the
        masked objects at ``pts`` f32[N, M, 2] and the region painted over."""
        if self.masks:
            sprites = mask_stencils([params["masks"][str(i)] for i in range(len(self.masks))], self.mask_size)
            if sprites is None:
                frames = ex.mask_objects(frames, pts, tuple(self.mask_size), params["background"])
            else:
                stencils, anchors = sprites
                frames = ex.mask_objects(frames, pts - anchors[None], tuple(self.mask_size), params["background"],
                                         stencils)
        return ex.paint(frames, params.get("region"), params["background"])

    def inputs(self, params: Any, frames: jax.Array) -> jax.Array:
        """The CNN's input f32[N, h, w] of painted ``frames`` (:meth:`view`)."""
        return ex.preprocess(frames, self.config, params["background"] if self.subtract else None)

    def __call__(self, params: Any, obs: jax.Array) -> jax.Array:
        pts = None
        if self.masks:
            pts = jnp.stack(
                [jnp.asarray(fn(params["masks"][str(i)], obs), jnp.float32) for i, fn in enumerate(self.masks)]
            )[None]
        frame = self.view(params, jnp.asarray(obs)[None], pts)
        pos = ex.apply_preprocessed(params["net"], self.inputs(params, frame), self.config)
        if self.refine:
            pos = ex.refine_on_foreground(frame, params["background"], pos, self.refine)
        if self.match_radius and "template" in params:
            pos = ex.match_template(frame, params["background"], pos, params["template"], self.match_radius)
        return pos[0]


def mask_stencils(mask_params: list, mask_size: tuple) -> tuple[jax.Array, jax.Array] | None:
    """How learned objects are painted over, from their perceptions' params:
    ``(stencils bool[M, h, w], anchors f32[M, 2])`` when any of them has a
    ``"template"`` (its sprite, :func:`hypejax.extractors.template_stencil`,
    whose centre pixel sits at ``round(position - anchor)``; the anchor is the
    sprite's centroid, :func:`hypejax.extractors.template_centre`), else
    None: every object is its ``mask_size`` box. Beside sprites an object
    without a template is the box of ``mask_size`` (rounded up to odd sizes)
    on the nearest pixel."""
    if not any(isinstance(p, dict) and "template" in p for p in mask_params):
        return None
    h, w = ((int(m) // 2) * 2 + 1 for m in mask_size)
    stencils, anchors = [], []
    for p in mask_params:
        if isinstance(p, dict) and "template" in p:
            stencils.append(ex.template_stencil(p["template"]))
            anchors.append(ex.template_centre(p["template"]))
        else:
            stencils.append(jnp.ones((h, w), bool))
            anchors.append(jnp.zeros((2,), jnp.float32))
    return ex.stack_stencils(stencils), jnp.stack(anchors)


def positions(perception: Perception, obs: Any, chunk: int = 256) -> np.ndarray:
    """float32[T, 2] positions of one object over observations ``obs`` [T, ...]:
    a slice of the state vectors, or the extractor run on the frames (in
    jitted chunks of ``chunk`` frames, so memory stays bounded)."""
    if perception.kind == "state":
        return np.asarray(np.asarray(obs)[:, perception.start:perception.start + 2], np.float32)
    if perception.kind != "extractor":
        raise ValueError(f"positions() needs a state or extractor perception, got kind {perception.kind!r}")
    if not (hasattr(obs, "shape") and hasattr(obs, "dtype")):
        obs = np.asarray(obs)
    T = obs.shape[0]
    # A long recording is copied to the device a block at a time.
    block = chunk * 64
    out = []
    for t in range(0, T, block):
        xb = jnp.asarray(obs[t:t + block])
        n = xb.shape[0]
        pad = (-n) % chunk
        if pad:
            xb = jnp.concatenate([xb, jnp.repeat(xb[-1:], pad, axis=0)])
        out.append(np.asarray(_positions_jit(perception, xb.reshape((-1, chunk) + xb.shape[1:])).reshape(-1, 2)[:n],
                              np.float32))
    return np.concatenate(out) if out else np.zeros((0, 2), np.float32)


@jax.jit
def _positions_jit(p: Perception, xs: jax.Array) -> jax.Array:
    return jax.lax.map(lambda xc: jax.vmap(lambda o: locate(p, o, jnp.int32(0)))(xc), xs)


def heatmap(perception: Perception, frames: Any) -> np.ndarray:
    """What a learned extractor sees: float32[T, h, w] heatmaps (the CNN's
    output before the readout) of ``frames``
    [T, H, W], after the masking a :class:`MaskedExtractor` applies. For a
    picture of what lights the extractor up (e.g. the ball CNN on the paddle
    before the paddle is masked)."""
    fn = perception.extractor
    if perception.kind != "extractor" or not isinstance(fn, (MaskedExtractor, ExtractorFn)):
        raise ValueError("heatmap() needs a perception learned by discovery (a MaskedExtractor or ExtractorFn), "
                         f"got kind {perception.kind!r} with extractor {type(fn).__name__}")
    frames = jnp.asarray(frames)
    config = fn.config if fn.config is not None else ex.ExtractorConfig()
    params = perception.params
    if isinstance(fn, MaskedExtractor):
        pts = None
        if fn.masks:
            pts = jnp.stack([jnp.asarray(positions(learned(m, params["masks"][str(i)]), frames))
                             for i, m in enumerate(fn.masks)], axis=1)
        x = fn.inputs(params, fn.view(params, frames, pts))
        return np.asarray(ex.heatmaps(params["net"], x, config), np.float32)
    return np.asarray(ex.heatmaps(params, ex.preprocess(frames, config), config), np.float32)

