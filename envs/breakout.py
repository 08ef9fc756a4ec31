"""Breakout: the HyPE paper's own 84x84 re-implementation, in pure JAX.

Geometry, pixel values, draw order, bounce table and rules follow
``/work/shared/design/domains.md`` (section Breakout), which was read from the
authors' code. Coordinates are (row, col) with row 0 at the top; object
positions are the integer top-left corners of their boxes.

Frame (84x84 uint8): background 0, walls 76, blocks 127, paddle 191, ball 255;
drawn walls, blocks, ball, paddle (the paddle covers the ball).

* walls, 4 px thick: top rows 4-7, bottom rows 80-83, left cols 8-11,
  right cols 72-75; the playfield is rows 8-79, cols 12-71.
* paddle: 2x7 at rows 71-72, left col in [12, 64] (starts at 42), 2 px a step.
* ball: 2x2; spawns with top-left (46, c), c uniform in 20..35, velocity
  (+1, +-1), sign uniform.
* blocks: 5 rows x 20 cols of 2x3 px; block (i, j) top-left (22+2i, 12+3j).

Actions: 0 and 1 no-op, 2 paddle left, 3 paddle right. **Any other value is a
no-op too** (values are traced, so they cannot be rejected; a float or
non-scalar action is rejected at trace time by :mod:`envs.core`).

One step, in this order (all branch-free):

1. *Bottom wall.* If the ball's next box ``pos + vel`` reaches row 80 (next row
   >= 79) the ball is lost: ``balls_left -= 1`` and it respawns as at the
   start, drawn at its spawn position (row 46) in the frame of this step; no
   other collision is resolved.
2. *Walls.* ``vel`` is reflected so that the next box stays in the playfield:
   the column velocity flips if the next col leaves [12, 70] (side walls), the
   row velocity flips if the next row is < 8 (top wall).
3. *Paddle.* If the ball is descending and its next box overlaps the paddle
   (at its position before this step's move), the new velocity comes from the
   bounce table on ``offset = next col - paddle left col`` (in -1..6):
   -1..0 -> (-1,-1), 1..2 -> (-2,-1), 3..4 -> (-2,+1), 5..6 -> (-1,+1).
4. *Walls again* (as 2) for the velocity the paddle chose.
5. *Blocks.* Every live block overlapping the cells the 2x2 ball sweeps from
   ``pos`` to ``pos + vel`` (the bounding box of both boxes, which for these
   velocities is exactly the continuous sweep) is a candidate; the first one
   along the ball's row direction (ties: along its col direction) is hit: it is
   removed, reward +1, the row velocity flips and **the ball stays where it is
   this step**. Otherwise the ball moves to ``pos + vel``.
6. *Regeneration.* If that removed the last block, all 100 come back at once.
7. The paddle moves by the action, clamped to [12, 64].

``terminated`` when the last ball is lost (``balls_left == 0``);
``truncated`` when ``time >= max_steps_in_episode`` and not terminated (a true
end wins over the time limit).

Differences from the spec / the authors' code, and decisions where it is silent:

* (quirk fixed) Block hits use the swept test of step 5, always flip the row
  velocity and remove exactly one block per step, so a ball at row speed 2
  neither skips nor carves through a row of blocks. The original flipped only
  at some row offsets.
* (quirk fixed) Blocks regenerate in the step the last one is removed (the
  original checked every 100 steps).
* On a block hit the ball does not move that step (the original moved it by its
  flipped velocity, which could put it inside a neighbouring block). So the ball
  never overlaps a live block, except in the steps right after a regeneration,
  where the block under it is the next one hit.
* Corners: the top and a side wall are reflected in the same step (both
  velocity components flip). A paddle bounce next to a side wall is followed
  by the wall reflection of step 4 in the same step. So the ball never enters
  a wall, unlike the original's one-collision-per-step rule.
* The paddle bounces only a descending ball. In the original a ball that met
  the paddle from the side at speed 1 could be re-bounced every step and stay
  stuck inside it.
* A lost ball respawns drawn at row 46 (the original's first version moved it
  one step further in the same frame).
* Games end after ``num_balls`` (5) balls or ``max_steps_in_episode`` (20 000)
  steps; the original had no time limit. Both params are static (a new value
  compiles new code).
* The state keeps ``blocks_left`` (= ``blocks.sum()``) next to the grid so the
  regeneration test needs no per-step reduction; build edited states with
  :func:`with_blocks`.
* ``true_positions`` / ``state_obs`` give box centres in pixel-index
  coordinates: paddle top-left (71, 42) -> (71.5, 45.0), ball (r, c) ->
  (r + 0.5, c + 0.5).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Box, Environment, check_count

# ------------------------------------------------------------------ geometry
SCREEN = 84
WALL_VALUE, BLOCK_VALUE, PADDLE_VALUE, BALL_VALUE = 76, 127, 191, 255

TOP_WALL_ROWS = (4, 7)
BOTTOM_WALL_ROWS = (80, 83)
LEFT_WALL_COLS = (8, 11)
RIGHT_WALL_COLS = (72, 75)
FIELD_ROW_MIN, FIELD_ROW_MAX = 8, 79  # playfield rows (inclusive)
FIELD_COL_MIN, FIELD_COL_MAX = 12, 71  # playfield cols (inclusive)

BALL_SIZE = 2
BALL_SPAWN_ROW = 46
BALL_SPAWN_COL_MIN, BALL_SPAWN_COL_MAX = 20, 35  # inclusive
BALL_COL_MIN, BALL_COL_MAX = FIELD_COL_MIN, FIELD_COL_MAX - BALL_SIZE + 1  # 12, 70
BALL_ROW_MIN = FIELD_ROW_MIN  # 8
BALL_LOST_ROW = BOTTOM_WALL_ROWS[0] - BALL_SIZE + 1  # 79: next box touches row 80

PADDLE_ROW, PADDLE_HEIGHT, PADDLE_WIDTH = 71, 2, 7
PADDLE_START_COL = 42
PADDLE_COL_MIN, PADDLE_COL_MAX = 12, 64
PADDLE_SPEED = 2

BLOCK_ROWS, BLOCK_COLS = 5, 20
BLOCK_HEIGHT, BLOCK_WIDTH = 2, 3
BLOCK_TOP, BLOCK_LEFT = 22, 12
NUM_BLOCKS = BLOCK_ROWS * BLOCK_COLS

ACTION_LEFT, ACTION_RIGHT = 2, 3
NUM_ACTIONS = 4

# Static per-block edges, used by the swept block test (int32 so they broadcast
# against the traced ball position without a convert).
_BLOCK_ROW_TOP = np.int32(BLOCK_TOP) + BLOCK_HEIGHT * np.arange(BLOCK_ROWS, dtype=np.int32)
_BLOCK_COL_LEFT = np.int32(BLOCK_LEFT) + BLOCK_WIDTH * np.arange(BLOCK_COLS, dtype=np.int32)
_I = np.arange(BLOCK_ROWS, dtype=np.int32)[:, None]
_J = np.arange(BLOCK_COLS, dtype=np.int32)[None, :]


def _background() -> np.ndarray:
    bg = np.zeros((SCREEN, SCREEN), np.uint8)
    bg[TOP_WALL_ROWS[0] : TOP_WALL_ROWS[1] + 1, :] = WALL_VALUE
    bg[BOTTOM_WALL_ROWS[0] : BOTTOM_WALL_ROWS[1] + 1, :] = WALL_VALUE
    bg[:, LEFT_WALL_COLS[0] : LEFT_WALL_COLS[1] + 1] = WALL_VALUE
    bg[:, RIGHT_WALL_COLS[0] : RIGHT_WALL_COLS[1] + 1] = WALL_VALUE
    return bg


_BACKGROUND = _background()


# bool[84] row bands of the five block rows, and the paddle's rows.
_ROW_BANDS = np.stack(
    [
        (np.arange(SCREEN) >= BLOCK_TOP + BLOCK_HEIGHT * i)
        & (np.arange(SCREEN) < BLOCK_TOP + BLOCK_HEIGHT * (i + 1))
        for i in range(BLOCK_ROWS)
    ]
)
_PADDLE_ROWS = (np.arange(SCREEN) >= PADDLE_ROW) & (np.arange(SCREEN) < PADDLE_ROW + PADDLE_HEIGHT)


@struct.dataclass
class EnvParams:
    """Static game parameters (not traced: a new value compiles new code).

    max_steps_in_episode: truncation limit of one game, in steps.
    num_balls: balls (lives) per game.
    """

    max_steps_in_episode: int = struct.field(pytree_node=False, default=20_000)
    num_balls: int = struct.field(pytree_node=False, default=5)

    def __post_init__(self) -> None:
        # 0 steps would truncate every step, 0 balls end every game at once.
        check_count("Breakout EnvParams", "max_steps_in_episode", self.max_steps_in_episode, 1)
        check_count("Breakout EnvParams", "num_balls", self.num_balls, 1)


@struct.dataclass
class EnvState:
    """Game state; every field an int32 scalar except ``blocks``.

    paddle_col: paddle left col (its rows are fixed, 71-72), in [12, 64].
    ball_row, ball_col: ball top-left (px), in [8, 78] x [12, 70].
    vel_row, vel_col: ball velocity (px / step), row in {-2,-1,1,2}, col in {-1,1}.
    blocks: bool[5, 20], True where block (i, j) is alive.
    blocks_left: ``blocks.sum()``, kept so regeneration needs no reduction;
        change both together (:func:`with_blocks`).
    balls_left: balls left in this game, including the one in play.
    score: blocks hit in this game.
    time: steps taken in this game.
    """

    paddle_col: jax.Array
    ball_row: jax.Array
    ball_col: jax.Array
    vel_row: jax.Array
    vel_col: jax.Array
    blocks: jax.Array
    blocks_left: jax.Array
    balls_left: jax.Array
    score: jax.Array
    time: jax.Array


def with_blocks(state: EnvState, blocks: jax.Array) -> EnvState:
    """``state`` with the block grid ``blocks`` (bool[5, 20]) and its count."""
    blocks = jnp.asarray(blocks)
    if blocks.shape != (BLOCK_ROWS, BLOCK_COLS) or blocks.dtype != jnp.bool_:
        raise ValueError(
            f"blocks must be bool[{BLOCK_ROWS}, {BLOCK_COLS}], got {blocks.dtype}{list(blocks.shape)}"
        )
    return state.replace(blocks=blocks, blocks_left=blocks.sum(dtype=jnp.int32))


def _spawn(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Spawn col (int32 in 20..35) and col velocity (int32 +-1) from one draw."""
    bits = jax.random.bits(key, (), jnp.uint32)
    col = (bits & jnp.uint32(15)).astype(jnp.int32) + BALL_SPAWN_COL_MIN
    vel_col = ((bits >> jnp.uint32(4)) & jnp.uint32(1)).astype(jnp.int32) * 2 - 1
    return col, vel_col


def _reflect_walls(
    row: jax.Array, col: jax.Array, vr: jax.Array, vc: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Flip the velocity components whose move would leave the playfield."""
    nc = col + vc
    vc = jnp.where((nc < BALL_COL_MIN) | (nc > BALL_COL_MAX), -vc, vc)
    vr = jnp.where(row + vr < BALL_ROW_MIN, -vr, vr)
    return vr, vc


def _resolve_blocks_dense(
    blocks: jax.Array, r, c, nr, nc, vr, vc, live
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Reference form of :func:`_resolve_blocks` over the whole 5x20 grid
    (slower; tests check the two agree). Returns ``(blocks, hit, regenerated)``."""
    rmin, rmax = jnp.minimum(r, nr), jnp.maximum(r, nr) + (BALL_SIZE - 1)
    cmin, cmax = jnp.minimum(c, nc), jnp.maximum(c, nc) + (BALL_SIZE - 1)
    row_ov = (_BLOCK_ROW_TOP <= rmax) & (_BLOCK_ROW_TOP + (BLOCK_HEIGHT - 1) >= rmin)
    col_ov = (_BLOCK_COL_LEFT <= cmax) & (_BLOCK_COL_LEFT + (BLOCK_WIDTH - 1) >= cmin)
    cand = blocks & row_ov[:, None] & col_ov[None, :] & live
    rank = jnp.where(vr > 0, _I, BLOCK_ROWS - 1 - _I) * BLOCK_COLS + jnp.where(
        vc > 0, _J, BLOCK_COLS - 1 - _J
    )
    rank = jnp.where(cand, rank, NUM_BLOCKS)
    first = jnp.min(rank)
    hit = first < NUM_BLOCKS
    blocks = blocks & ~(cand & (rank == first))
    regenerated = hit & ~jnp.any(blocks)
    return blocks | regenerated, hit, regenerated


def _resolve_blocks(
    blocks: jax.Array, blocks_left: jax.Array, r, c, nr, nc, vr, vc, live
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Swept block test (step 5) and regeneration (step 6).

    The ball's swept box (rows ``min(r, nr)..max(r, nr)+1``, cols likewise)
    touches at most 3 block rows and 2 block cols; those 6 cells are gathered
    in order of contact (row along ``vr``, then col along ``vc``) and the first
    live one is hit. Returns ``(blocks, blocks_left, hit, regenerated)``.
    """
    rmin, rmax = jnp.minimum(r, nr), jnp.maximum(r, nr) + (BALL_SIZE - 1)
    cmin, cmax = jnp.minimum(c, nc), jnp.maximum(c, nc) + (BALL_SIZE - 1)
    i0 = jnp.floor_divide(rmin - BLOCK_TOP, BLOCK_HEIGHT)
    j0 = jnp.floor_divide(cmin - BLOCK_LEFT, BLOCK_WIDTH)
    down, right = vr > 0, vc > 0
    cells = []
    for k in range(3):
        i = jnp.where(down, i0 + k, i0 + 2 - k)
        ok_i = (i >= 0) & (i < BLOCK_ROWS) & (BLOCK_TOP + BLOCK_HEIGHT * i <= rmax)
        for l in range(2):
            j = jnp.where(right, j0 + l, j0 + 1 - l)
            ok = ok_i & (j >= 0) & (j < BLOCK_COLS) & (BLOCK_LEFT + BLOCK_WIDTH * j <= cmax)
            cells.append((i, j, ok))
    ii = jnp.stack([jnp.clip(i, 0, BLOCK_ROWS - 1) for i, _, _ in cells])
    jj = jnp.stack([jnp.clip(j, 0, BLOCK_COLS - 1) for _, j, _ in cells])
    ok = jnp.stack([o for _, _, o in cells]) & live
    alive = blocks[ii, jj] & ok
    hit = jnp.any(alive)
    first = jnp.argmax(alive)
    hi, hj = ii[first], jj[first]
    blocks = blocks & ~((_I == hi) & (_J == hj) & hit)
    # A counter instead of any(blocks): a per-env reduction costs more than the
    # rest of the block test.
    regenerated = hit & (blocks_left <= 1)
    blocks_left = jnp.where(regenerated, NUM_BLOCKS, blocks_left - hit.astype(jnp.int32))
    return blocks | regenerated, blocks_left, hit, regenerated


class Breakout(Environment[EnvState, EnvParams]):
    """The HyPE Breakout (see the module docstring for the rules).

    ``obs_kind="pixels"``: observations are uint8[84, 84] frames;
    ``obs_kind="state"``: float32[6] = (paddle centre row, col, ball centre
    row, col, ball velocity row, col), in pixels and pixels / step.

    ``info``: ``life_lost`` (bool, the ball reached the bottom wall this step),
    ``lives`` (int32, balls left after this step), ``blocks_hit`` (int32, 0 or
    1), ``regenerated`` (bool, all blocks came back this step).
    """

    params_cls = EnvParams
    state_cls = EnvState
    env_name = "Breakout"

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    def pixel_space(self, params: EnvParams) -> Box:
        return Box(0, 255, (SCREEN, SCREEN), jnp.uint8)

    def state_space(self, params: EnvParams) -> Box:
        return Box(-2.0, float(SCREEN), (6,), jnp.float32)

    # ------------------------------------------------------------ dynamics
    def reset_env(self, key: jax.Array, params: EnvParams) -> EnvState:
        col, vel_col = _spawn(key)
        i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
        return EnvState(
            paddle_col=i32(PADDLE_START_COL),
            ball_row=i32(BALL_SPAWN_ROW),
            ball_col=col,
            vel_row=i32(1),
            vel_col=vel_col,
            blocks=jnp.ones((BLOCK_ROWS, BLOCK_COLS), jnp.bool_),
            blocks_left=i32(NUM_BLOCKS),
            balls_left=i32(params.num_balls),
            score=i32(0),
            time=i32(0),
        )

    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """One step in the order 1-7 of the module docstring, without reset."""
        r, c = state.ball_row, state.ball_col
        vr, vc = state.vel_row, state.vel_col
        pc = state.paddle_col

        # 1. bottom wall
        lost = r + vr >= BALL_LOST_ROW

        # 2-4. walls, paddle, walls
        vr, vc = _reflect_walls(r, c, vr, vc)
        nr, nc = r + vr, c + vc
        on_paddle = (
            (vr > 0)
            & (nr + BALL_SIZE > PADDLE_ROW)
            & (nr < PADDLE_ROW + PADDLE_HEIGHT)
            & (nc + BALL_SIZE > pc)
            & (nc < pc + PADDLE_WIDTH)
        )
        # Bounce table: offset -1..6 -> quarter q = (offset + 1) // 2 in 0..3.
        q = (nc - pc + 1) >> 1
        vr = jnp.where(on_paddle, jnp.where((q == 1) | (q == 2), -2, -1), vr)
        vc = jnp.where(on_paddle, jnp.where(q >= 2, 1, -1), vc)
        vr, vc = _reflect_walls(r, c, vr, vc)
        nr, nc = r + vr, c + vc

        # 5-6. blocks and regeneration
        blocks, blocks_left, hit, regenerated = _resolve_blocks(
            state.blocks, state.blocks_left, r, c, nr, nc, vr, vc, ~lost
        )

        vr = jnp.where(hit, -vr, vr)
        nr = jnp.where(hit, r, nr)
        nc = jnp.where(hit, c, nc)

        # 1 (cont.). respawn
        spawn_col, spawn_vc = _spawn(key)
        nr = jnp.where(lost, BALL_SPAWN_ROW, nr)
        nc = jnp.where(lost, spawn_col, nc)
        vr = jnp.where(lost, 1, vr)
        vc = jnp.where(lost, spawn_vc, vc)

        # 7. paddle; any action other than 2 and 3 is a no-op
        dp = jnp.where(action == ACTION_LEFT, -PADDLE_SPEED, 0) + jnp.where(
            action == ACTION_RIGHT, PADDLE_SPEED, 0
        )
        pc = jnp.clip(pc + dp, PADDLE_COL_MIN, PADDLE_COL_MAX)

        hit_i = hit.astype(jnp.int32)
        balls_left = state.balls_left - lost.astype(jnp.int32)
        time = state.time + 1
        new_state = EnvState(
            paddle_col=pc,
            ball_row=nr,
            ball_col=nc,
            vel_row=vr,
            vel_col=vc,
            blocks=blocks,
            blocks_left=blocks_left,
            balls_left=balls_left,
            score=state.score + hit_i,
            time=time,
        )
        terminated = balls_left <= 0
        truncated = (time >= params.max_steps_in_episode) & ~terminated
        info = {
            "life_lost": lost,
            "lives": balls_left,
            "blocks_hit": hit_i,
            "regenerated": regenerated,
        }
        return new_state, hit.astype(jnp.float32), terminated, truncated, info

    # -------------------------------------------------------- observations
    def render(self, state: EnvState, params: EnvParams | None = None) -> jax.Array:
        """uint8[84, 84] frame of ``state`` (values and draw order above).

        Built for XLA's vectorised loops (measured ~7x a gather from static
        pixel->block index maps): the 5x20 grid is upsampled along cols only
        to five 84-px rows, each placed by a select on a static row band;
        ball and paddle are outer ANDs of 1-D row and col masks. Every
        operand broadcasts along whole rows, so the frame is one fused pass.
        """
        state = self._check_state(state)
        ys = jnp.arange(SCREEN, dtype=jnp.int32)
        bg = jnp.asarray(_BACKGROUND)
        vals = jnp.where(state.blocks, jnp.uint8(BLOCK_VALUE), jnp.uint8(0))
        rows = jnp.broadcast_to(
            vals[:, :, None], (BLOCK_ROWS, BLOCK_COLS, BLOCK_WIDTH)
        ).reshape(BLOCK_ROWS, BLOCK_COLS * BLOCK_WIDTH)
        rows = jnp.pad(rows, ((0, 0), (BLOCK_LEFT, SCREEN - BLOCK_LEFT - BLOCK_COLS * BLOCK_WIDTH)))
        frame = bg
        for i in range(BLOCK_ROWS):
            band = jnp.asarray(_ROW_BANDS[i])[:, None]
            frame = jnp.where(band, bg | rows[i][None, :], frame)
        ball_r = (ys >= state.ball_row) & (ys < state.ball_row + BALL_SIZE)
        ball_c = (ys >= state.ball_col) & (ys < state.ball_col + BALL_SIZE)
        pad_c = (ys >= state.paddle_col) & (ys < state.paddle_col + PADDLE_WIDTH)
        frame = jnp.where(ball_r[:, None] & ball_c[None, :], jnp.uint8(BALL_VALUE), frame)
        frame = jnp.where(
            jnp.asarray(_PADDLE_ROWS)[:, None] & pad_c[None, :], jnp.uint8(PADDLE_VALUE), frame
        )
        return frame

    def state_obs(self, state: EnvState, params: EnvParams) -> jax.Array:
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return jnp.stack(
            [
                f(PADDLE_ROW + 0.5),
                f(state.paddle_col) + (PADDLE_WIDTH - 1) / 2,
                f(state.ball_row) + 0.5,
                f(state.ball_col) + 0.5,
                f(state.vel_row),
                f(state.vel_col),
            ]
        )

    def true_positions(self, state: EnvState) -> dict[str, jax.Array]:
        """Box centres (row, col), float32[2] each: ``paddle`` and ``ball``."""
        state = self._check_state(state)
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return {
            "paddle": jnp.stack(
                [f(PADDLE_ROW + 0.5), f(state.paddle_col) + (PADDLE_WIDTH - 1) / 2]
            ),
            "ball": jnp.stack([f(state.ball_row) + 0.5, f(state.ball_col) + 0.5]),
        }
