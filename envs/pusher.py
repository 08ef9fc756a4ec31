"""The HyPE 2-D robotic pushing domain ("Pusher"), pure-functional and jitted.

A gripper, moved in the four cardinal directions, pushes a block into a target
area (paper Sec. V-A; geometry from ``/work/shared/design/domains.md``, Pusher).

Coordinates and the "centre" convention
---------------------------------------
Positions are integer pixel coordinates (row, col), row 0 at the top, int32 in
the state. Every object has an even size ``s`` and an integer *centre* ``c``;
its box covers the pixels ``c - s/2 .. c + s/2 - 1`` on each axis, i.e. the
continuous interval ``[c - s/2, c + s/2)`` whose midpoint is exactly ``c`` when
pixel ``i`` spans ``[i, i + 1)``. ``state_obs`` and ``true_positions`` report
these centres. Two boxes overlap (share at least one pixel) iff
``|c1 - c2| < (s1 + s2) / 2`` on both axes.

=========  =====  =========  ==============================================
object     size   intensity  start (centre, uniform, inclusive)
=========  =====  =========  ==============================================
gripper    8x8    1/3        rows and cols 6..78, not overlapping the block
                             or the target (see "Decisions")
block      6x6    2/3        rows 16..72, cols 16..64, not overlapping target
target     10x10  1.0        rows 3..9, cols 5..78
=========  =====  =========  ==============================================

The frame is float32 (84, 84) in [0, 1], background 0. Draw order: target,
block, gripper (gripper on top; objects never overlap except the block's one
pixel of contact with the target in the last frame of a successful episode).

The gripper's U shape (drawing only): the 8x8 box minus its open top-centre
interior, rows 0..5 x cols 2..5 of the box (a 4-px wide, 6-px deep slot open
at the top). So the U has 2-px side walls and a 2-px bottom and 40 lit pixels::

    ##....##
    ##....##
    ##....##
    ##....##
    ##....##
    ##....##
    ########
    ########

Collisions always use the full 8x8 box (the 6-px block cannot fit in the slot).

Dynamics
--------
Actions (int32 scalar): 0 no-op, 1 up (row - 1), 2 down (row + 1), 3 left
(col - 1), 4 right (col + 1). An agent step is 3 sub-steps (frame-skip 3,
``EnvParams.sub_steps``) of 1 px each. In each sub-step:

1. The gripper's proposed centre is ``clip(g + d, 6, 78)`` (both axes).
2. The target is an obstacle: if the proposed gripper box would overlap the
   target box, the gripper stays where it is this sub-step.
3. Push rule: if the (moved) gripper box would overlap the block box, the block
   moves by the same pixel ``d``. The gripper and block never overlap, so this
   is exactly the spec's rule "the boxes touch, the block is ahead on the axis
   the gripper moves along and overlaps it on the other axis"; blocks that
   only touch the gripper at a corner, or touch it on the side, are not pushed.
4. If the block box now overlaps the target box, that is the *contact*:
   reward 1, ``terminated``; the remaining sub-steps of the step do nothing,
   so the final state shows the block one pixel inside the target.
5. Otherwise, if the block box has left the 84x84 screen (any pixel outside),
   it is re-placed at random (see "Decisions").

``truncated`` is ``time >= max_steps_in_episode`` (300 agent steps) and not
``terminated``: the two flags are never both true. ``info["pushed"]`` (bool)
says the gripper pushed the block in at least one sub-step of this step;
``info["replaced"]`` (bool) says the block was pushed off screen and re-placed.

Decisions (the spec leaves these open) and differences from the spec
---------------------------------------------------------------------
* Contact: "the block touches the target" means the boxes overlap by at least
  one pixel; the push that would move the block into the target is carried out
  (one pixel of overlap) and ends the episode. A block merely adjacent to the
  target (sharing an edge, no common pixel) gives no reward. Reward has
  priority over re-placement (they cannot happen together anyway: a block
  pushed past the top or sides through the target meets it first).
* Screen edge: the block is not stopped by the screen edge; it is pushed
  across it, and as soon as one of its pixels is outside the screen it is
  re-placed. Only the gripper is clamped (centre in [6, 78], so the gripper box
  is always fully on screen).
* Re-placement: uniform over the block's start region (rows 16..72, cols
  16..64), rejecting positions overlapping the gripper or the target (first of
  16 candidates that fits; if none fits, which happens with probability below
  1e-15, a fixed fallback that fits: row 17 or 72, whichever is away from the
  gripper, col 40).
* Gripper start: uniform over the whole clamp range (rows and cols 6..78),
  rejecting positions overlapping the block or the target (first of 16
  candidates; fallback: beside the block, col ``block_col + 8``, row
  ``max(block_row, 18)``, which can overlap neither).
* Block start: as in the spec, rejecting positions that overlap the target
  (possible only at the edge of the ranges: block row 16 and target row 9).
* The target's centre rows 3..9 (from the spec) put up to 2 of its rows above
  the screen for centres 3 and 4; the off-screen part is simply not drawn and
  is still part of the obstacle / contact box.
* Out-of-range actions (``< 0`` or ``> 4``) are no-ops. A float or non-scalar
  action is refused at trace time with :class:`envs.core.EnvError`.
* The dynamics are branch-free (``jnp.where``) with the 3 sub-steps unrolled.
* Random policy (difference from the paper): the paper says a uniformly
  random policy needs about 10,000 steps to see a reward. With the spec's
  geometry ours needs about 7x more: measured over 4096 x 900 agent steps,
  one reward per ~70,000 steps (0.4% of 300-step episodes succeed); holding
  each random action for 3 steps (the original's random data) gives one per
  ~36,000 (0.8%), for 9 steps one per ~22,000 (1.3%). See
  ``tests/test_pusher.py::test_random_policy_reward_rate`` (slow).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Box, Environment, check_count

SCREEN = 84
GRIPPER_SIZE = 8
BLOCK_SIZE = 6
TARGET_SIZE = 10
GRIPPER_MIN, GRIPPER_MAX = 6, 78
BLOCK_ROWS, BLOCK_COLS = (16, 72), (16, 64)
TARGET_ROWS, TARGET_COLS = (3, 9), (5, 78)
GRIPPER_VALUE, BLOCK_VALUE, TARGET_VALUE = 1.0 / 3.0, 2.0 / 3.0, 1.0
NUM_CANDIDATES = 16

# (row, col) displacement of each action; index 0 is the no-op, which is also
# what out-of-range actions map to.
_MOVES = jnp.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=jnp.int32)

# The U: True where the gripper is drawn, in box coordinates (row, col).
_U_MASK = jnp.ones((GRIPPER_SIZE, GRIPPER_SIZE), bool).at[0:6, 2:6].set(False)


@struct.dataclass
class EnvParams:
    """Pusher parameters.

    ``max_steps_in_episode``: truncation horizon in agent steps (traced int).
    ``sub_steps``: 1-px gripper moves per agent step (static: frame-skip).
    """

    max_steps_in_episode: int = 300
    sub_steps: int = struct.field(pytree_node=False, default=3)

    def __post_init__(self) -> None:
        # 0 sub-steps never move the gripper; 0 steps truncate every step.
        check_count("Pusher EnvParams", "max_steps_in_episode", self.max_steps_in_episode, 1)
        check_count("Pusher EnvParams", "sub_steps", self.sub_steps, 1)


@struct.dataclass
class EnvState:
    """Pusher state; positions are int32[2] centres (row, col) in pixels."""

    gripper: jax.Array
    block: jax.Array
    target: jax.Array
    time: jax.Array  # int32 scalar, agent steps taken in this episode


def _overlap(c1: jax.Array, s1: int, c2: jax.Array, s2: int) -> jax.Array:
    """Whether two boxes (int centres ``[..., 2]``, even sizes) share a pixel."""
    return jnp.all(jnp.abs(c1 - c2) < (s1 + s2) // 2, axis=-1)


def _on_screen(c: jax.Array, s: int) -> jax.Array:
    """Whether the whole box of centre ``c`` and size ``s`` is on the screen."""
    return jnp.all((c - s // 2 >= 0) & (c + s // 2 <= SCREEN), axis=-1)


def _uniform_centres(keys: jax.Array, regions: tuple[tuple[tuple[int, int], tuple[int, int]], ...],
                     n: int) -> jax.Array:
    """``n`` centres drawn uniformly in each region: int32[len(keys), n, 2].

    ``keys[i]`` draws in ``regions[i] = ((row lo, row hi), (col lo, col hi))``,
    inclusive: rows with the first half of ``split(keys[i])``, cols with the
    second. One batched ``randint`` for every draw of a reset or a step: each
    ``randint`` call compiles to a random-bits loop of its own, a program's
    compile time grows faster than their number, and ``vmap`` over keys draws
    bit for bit what separate calls draw.
    """
    lo = jnp.array([[r[0], c[0]] for r, c in regions], jnp.int32)
    hi = jnp.array([[r[1] + 1, c[1] + 1] for r, c in regions], jnp.int32)
    axes = jax.vmap(jax.random.split)(keys)  # [m, 2]: rows, cols

    def draw(k, a, b):
        return jax.random.randint(k, (n,), a, b, dtype=jnp.int32)

    rc = jax.vmap(jax.vmap(draw))(axes, lo, hi)  # [m, 2, n]
    return jnp.swapaxes(rc, 1, 2)


def _first_valid(cands: jax.Array, valid: jax.Array, fallback: jax.Array) -> jax.Array:
    idx = jnp.argmax(valid)
    return jnp.where(valid.any(), cands[idx], fallback).astype(jnp.int32)


def _place_block(cands: jax.Array, gripper: jax.Array, target: jax.Array) -> jax.Array:
    """The first of ``cands`` (int32[n, 2], drawn in the block's start region)
    overlapping neither gripper nor target."""
    valid = ~_overlap(cands, BLOCK_SIZE, gripper, GRIPPER_SIZE) & ~_overlap(
        cands, BLOCK_SIZE, target, TARGET_SIZE
    )
    # Row 17 clears every target (box rows <= 13); rows 17 / 72 clear a gripper
    # whose centre is in the other half of the screen.
    fallback = jnp.array(
        [jnp.where(gripper[0] > 44, 17, 72), 40], dtype=jnp.int32
    )
    return _first_valid(cands, valid, fallback)


def _sample_start(key: jax.Array) -> EnvState:
    grip = ((GRIPPER_MIN, GRIPPER_MAX), (GRIPPER_MIN, GRIPPER_MAX))
    drawn = _uniform_centres(jax.random.split(key, 3),
                             ((TARGET_ROWS, TARGET_COLS), (BLOCK_ROWS, BLOCK_COLS), grip), NUM_CANDIDATES)
    # The target needs one centre: the first of a draw is the draw of one.
    target = drawn[0, 0]
    valid = ~_overlap(drawn[1], BLOCK_SIZE, target, TARGET_SIZE)
    block = _first_valid(drawn[1], valid, jnp.array([17, 40], jnp.int32))
    valid = ~_overlap(drawn[2], GRIPPER_SIZE, block, BLOCK_SIZE) & ~_overlap(
        drawn[2], GRIPPER_SIZE, target, TARGET_SIZE
    )
    # Beside the block with a 1-px gap (block cols <= 64 -> col <= 72), and
    # below every target box (rows >= 14).
    fallback = jnp.stack([jnp.maximum(block[0], 18), block[1] + 8])
    gripper = _first_valid(drawn[2], valid, fallback)
    return EnvState(gripper=gripper, block=block, target=target, time=jnp.int32(0))


def _box_mask(c: jax.Array, s: int) -> jax.Array:
    rows = jnp.arange(SCREEN)[:, None]
    cols = jnp.arange(SCREEN)[None, :]
    top, left = c[0] - s // 2, c[1] - s // 2
    return (rows >= top) & (rows < top + s) & (cols >= left) & (cols < left + s)


class Pusher(Environment[EnvState, EnvParams]):
    """The pushing domain. ``obs_kind="state"`` (the paper's perfect perception,
    float32[6]) or ``"pixels"`` (float32[84, 84] in [0, 1])."""

    params_cls = EnvParams
    state_cls = EnvState
    env_name = "Pusher"

    def __init__(self, obs_kind: str = "state"):
        super().__init__(obs_kind)

    # --------------------------------------------------------------- dynamics
    def reset_env(self, key: jax.Array, params: EnvParams) -> EnvState:
        return _sample_start(key)

    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        action = jnp.asarray(action, jnp.int32)
        valid = (action >= 0) & (action < _MOVES.shape[0])
        d = _MOVES[jnp.where(valid, action, 0)]
        g, b, t = state.gripper, state.block, state.target
        contact = jnp.bool_(False)
        pushed = jnp.bool_(False)
        replaced = jnp.bool_(False)
        # Every sub-step's re-placement candidates, drawn at once (they
        # depend on nothing but the key; which one is used depends on the
        # sub-step's gripper).
        cands = _uniform_centres(jax.random.split(key, params.sub_steps),
                                 ((BLOCK_ROWS, BLOCK_COLS),) * params.sub_steps, NUM_CANDIDATES)
        # Python-unrolled: sub_steps is static and small (3); a fori_loop
        # compiles barely faster and runs as a while loop.
        for i in range(params.sub_steps):
            active = ~contact
            g_prop = jnp.clip(g + d, GRIPPER_MIN, GRIPPER_MAX)
            moves = active & ~_overlap(g_prop, GRIPPER_SIZE, t, TARGET_SIZE)  # target blocks
            g = jnp.where(moves, g_prop, g)
            push = moves & _overlap(g, GRIPPER_SIZE, b, BLOCK_SIZE)  # the push rule
            b = jnp.where(push, b + d, b)
            hit = push & _overlap(b, BLOCK_SIZE, t, TARGET_SIZE)
            off = push & ~hit & ~_on_screen(b, BLOCK_SIZE)
            b = jnp.where(off, _place_block(cands[i], g, t), b)
            contact = contact | hit
            pushed = pushed | push
            replaced = replaced | off
        time = state.time + 1
        terminated = contact
        truncated = (time >= params.max_steps_in_episode) & ~terminated
        new_state = EnvState(gripper=g, block=b, target=t, time=time)
        reward = contact.astype(jnp.float32)
        return new_state, reward, terminated, truncated, {"pushed": pushed, "replaced": replaced}

    # ----------------------------------------------------------- observation
    def render(self, state: EnvState, params: EnvParams | None = None) -> jax.Array:
        """float32[84, 84] frame in [0, 1] (see the module docstring)."""
        state = self._check_state(state)
        frame = jnp.zeros((SCREEN, SCREEN), jnp.float32)
        frame = jnp.where(_box_mask(state.target, TARGET_SIZE), TARGET_VALUE, frame)
        frame = jnp.where(_box_mask(state.block, BLOCK_SIZE), BLOCK_VALUE, frame)
        rows = jnp.arange(SCREEN)[:, None] - (state.gripper[0] - GRIPPER_SIZE // 2)
        cols = jnp.arange(SCREEN)[None, :] - (state.gripper[1] - GRIPPER_SIZE // 2)
        inside = _box_mask(state.gripper, GRIPPER_SIZE)
        u = _U_MASK[jnp.clip(rows, 0, GRIPPER_SIZE - 1), jnp.clip(cols, 0, GRIPPER_SIZE - 1)]
        return jnp.where(inside & u, GRIPPER_VALUE, frame)

    def state_obs(self, state: EnvState, params: EnvParams) -> jax.Array:
        """float32[6]: gripper (row, col), block (row, col), target (row, col) centres, px."""
        return jnp.concatenate([state.gripper, state.block, state.target]).astype(jnp.float32)

    def true_positions(self, state: EnvState) -> dict[str, jax.Array]:
        """Ground-truth centres, float32[2] (row, col) px each. Tests/evaluation only."""
        state = self._check_state(state)
        return {
            "gripper": state.gripper.astype(jnp.float32),
            "block": state.block.astype(jnp.float32),
            "target": state.target.astype(jnp.float32),
        }

    # ---------------------------------------------------------------- spaces
    @property
    def num_actions(self) -> int:
        return 5

    def pixel_space(self, params: EnvParams) -> Box:
        return Box(0.0, 1.0, (SCREEN, SCREEN), jnp.float32)

    def state_space(self, params: EnvParams) -> Box:
        # Block centres stay in [3, 81] (re-placed once off screen), targets in
        # [3, 78], grippers in [6, 78].
        return Box(0.0, float(SCREEN), (6,), jnp.float32)
