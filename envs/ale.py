"""Atari Breakout of the Arcade Learning Environment (ale-py), behind our env API.

    import envs
    env, params = envs.make("ALE-Breakout")      # uint8[84, 84] frames
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The emulator is C++ (Stella), so this environment cannot be pure JAX. The
bridge keeps the API's functional contract instead of approximating the game:

* **The state is the emulator's snapshot.** ``EnvState.snapshot`` holds ALE's
  serialized machine state (``ALEInterface.cloneState().serialize()``, uint8,
  fixed length), beside the current frame, the RAM, the lives and the time.
  ``step`` is a :func:`jax.pure_callback` that restores the snapshot, plays
  the frame-skipped action, and returns the next snapshot. So a state can be
  stepped twice (branching), stored in a checkpoint, vmapped and scanned, and
  the same (state, action, key) always gives the same result.
* **Restores are cached, not skipped.** Each state carries ``token``, a hash
  of its snapshot. The host keeps a small pool of emulators keyed by the token
  of the state each one is in; a lane whose state an emulator already holds
  (every step of an ordinary rollout) is played on it without a restore. A
  restore (~80 us) happens only where a state is branched or comes from
  elsewhere. The result is the same either way (``tests/test_ale.py``).
* **Randomness comes from the key**: ALE's sticky actions are off
  (``repeat_action_probability=0``: the emulator is deterministic), and each
  reset starts from a key-drawn number of no-ops (0..``noop_max``, the
  standard "no-op starts") and FIRE. The noop_max + 1 start states are
  emulated once, on first use, into a table, so ``reset_env`` is pure JAX
  (a gather) and the auto-reset every ``step`` computes costs no emulation.
  Their frames are not counted in ``ale_frames``.
* Under ``vmap`` the callback receives the whole batch and plays its lanes
  one after another on the host (``vmap_method="expand_dims"``); there is no
  parallelism inside one call. ``jit`` traces the callback once.

Preprocessing (DQN's, Mnih et al. 2015, without sticky actions, which
Machado et al. 2018 add): grayscale, the last raw frame of a step (or, with
``max_pool``, the pixel-wise max of its last two), bilinear resize of
210x160 to 84x84 (``jax.image.resize``'s weights),
``frame_skip`` raw frames per agent step (4), ``max_steps_in_episode`` agent
steps before truncation (27,000 = 108k frames). ``fire_on_life_loss``
presses FIRE after each lost life and after the reset (Breakout serves the
ball only on FIRE): an option of the env, on by default, so a random policy
does not spend most of its frames waiting. Actions are the minimal set
NOOP, FIRE, RIGHT, LEFT (0..3); any other value is a NOOP.

``reward`` is the game's score change (1, 4 or 7 points a brick, by row);
``info``: ``life_lost`` (bool), ``lives`` (int32, after the step),
``blocks_hit`` (int32, bricks broken in the step), ``ale_frames`` (int32, raw
emulator frames the step played, its FIRE after a lost life included).

Ground truth (tests and evaluation only; the HyPE pipeline never reads it)
comes from the RAM, with the public AtariARI annotations: player x =
ram[72], ball x = ram[99], ball y = ram[101]. Their offsets to rendered
pixels were calibrated against the 210x160 frames (``tests/test_ale.py``
checks them); ``true_positions`` maps them to 84x84 pixel-index
coordinates. ``ball_visible`` is False while no ball is in play (ball y 0) and once
it has passed the paddle, where the playfield ends and it is not drawn.

Needs the ``ale`` extra: ``pip install -e '.[ale]'`` (ale-py ships the ROM).
"""

from __future__ import annotations

import collections
import hashlib
import threading
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Box, Environment, check_count

__all__ = ["EnvParams", "EnvState", "ALEBreakout", "calibration", "clear_emulators", "set_pool_size", "RAW_SHAPE", "SCREEN"]

SCREEN = 84
RAW_SHAPE = (210, 160)
# NOOP, FIRE, RIGHT, LEFT in ALE's action enum.
_MINIMAL = (0, 1, 3, 4)
_FIRE = 1
NUM_ACTIONS = len(_MINIMAL)
# AtariARI RAM addresses, and their offsets to the rendered 210x160 frame
# (centre of the drawn sprite minus the RAM value), calibrated by
# tests/test_ale.py::test_ram_ground_truth_matches_the_rendered_sprites.
_RAM_PADDLE_X, _RAM_BALL_X, _RAM_BALL_Y = 72, 99, 101
_PADDLE_ROW_RAW = 190.5
_PADDLE_X_OFFSET = -39.5
# The paddle is 16 raw px wide. At the right wall it slides under the wall's
# rows of its own colour (raw cols 152..159), so only its part left of col 152
# can be seen; the truth is the centre of the visible part.
_PADDLE_HALF_WIDTH = 8.0
_PLAYFIELD_COLS = (8.0, 152.0)
_BALL_X_OFFSET = -48.5
_BALL_Y_OFFSET = 10.5
# The playfield ends below the paddle: a ball past raw row 195 is in play
# (RAM y > 0) but not drawn.
_BALL_LAST_ROW_RAW = 195.0


def calibration() -> dict[str, float]:
    """The RAM -> raw-frame offsets ``true_positions`` uses (px of the
    210x160 frame): ``{"paddle_row", "paddle_x", "ball_x", "ball_y"}``, and
    ``"ball_last_row"``: the raw row below which a ball is not drawn
    (``ball_visible``)."""
    return {"paddle_row": _PADDLE_ROW_RAW, "paddle_x": _PADDLE_X_OFFSET,
            "ball_x": _BALL_X_OFFSET, "ball_y": _BALL_Y_OFFSET, "ball_last_row": _BALL_LAST_ROW_RAW}


@struct.dataclass
class EnvParams:
    """Static parameters (a new value compiles new code).

    frame_skip: raw frames per agent step.
    noop_max: a reset plays 0..noop_max no-op agent steps (key-drawn).
    max_steps_in_episode: truncation limit, in agent steps.
    fire_on_life_loss: press FIRE (one agent step's frames) after the reset
      and after each lost life, so the ball is served.
    max_pool: the frame is the pixel-wise max of a step's last two raw
      frames (DQN's fix for sprites that flicker) instead of its last one.
      Off by default: Breakout does not flicker, and a pooled frame draws a
      moving paddle at two positions (~1.3 px apart at 84x84), which the RAM
      ground truth of the last frame cannot describe.
    """

    frame_skip: int = struct.field(pytree_node=False, default=4)
    noop_max: int = struct.field(pytree_node=False, default=30)
    max_steps_in_episode: int = struct.field(pytree_node=False, default=27_000)
    fire_on_life_loss: bool = struct.field(pytree_node=False, default=True)
    max_pool: bool = struct.field(pytree_node=False, default=False)

    def __post_init__(self) -> None:
        check_count("ALE EnvParams", "frame_skip", self.frame_skip, 1)
        check_count("ALE EnvParams", "noop_max", self.noop_max, 0)
        check_count("ALE EnvParams", "max_steps_in_episode", self.max_steps_in_episode, 1)
        for f in ("fire_on_life_loss", "max_pool"):
            if not isinstance(getattr(self, f), (bool, np.bool_)):
                raise TypeError(f"ALE EnvParams.{f} must be a bool, got {getattr(self, f)!r}")


@struct.dataclass
class EnvState:
    """snapshot: uint8[S] ALE's serialized machine state (S fixed per ROM).
    token: uint32[2] a hash of ``snapshot`` (the emulator pool's key).
    frame: uint8[84, 84] the preprocessed frame of this state.
    ram: uint8[128] the console RAM (ground truth only).
    lives: int32; time: int32 agent steps in this episode; score: int32
    points in this episode."""

    snapshot: jax.Array
    token: jax.Array
    frame: jax.Array
    ram: jax.Array
    lives: jax.Array
    time: jax.Array
    score: jax.Array


# ---------------------------------------------------------------- the host
class _Host:
    """The emulators behind every ALEBreakout (one per process): a pool keyed
    by the token of the state each emulator is in, the power-on snapshot, and
    the snapshot length. Thread-safe: XLA may run callbacks from its threads."""

    def __init__(self, pool_size: int = 64):
        self.lock = threading.Lock()
        self.pool_size = pool_size
        self.pool: collections.OrderedDict[bytes, Any] = collections.OrderedDict()
        self.free: list[Any] = []
        self._boot = None

    @staticmethod
    def _new():
        try:
            import ale_py
            from ale_py import roms
        except ImportError as e:  # pragma: no cover - exercised without the extra
            raise ImportError("envs.ale needs ale-py: pip install -e '.[ale]'") from e
        ale = ale_py.ALEInterface()
        ale.setLoggerMode(ale_py.LoggerMode.Error)
        ale.setInt("random_seed", 0)
        ale.setFloat("repeat_action_probability", 0.0)
        ale.setInt("frame_skip", 1)
        ale.setInt("max_num_frames_per_episode", 0)
        ale.loadROM(roms.get_rom_path("breakout"))
        return ale

    def boot(self) -> bytes:
        """The snapshot right after ``reset_game`` (the same on every call)."""
        if self._boot is None:
            ale = self._new()
            ale.reset_game()
            self._boot = bytes(ale.cloneState().serialize())
            self.free.append(ale)
        return self._boot

    def take(self, token: bytes, snapshot: np.ndarray):
        """An emulator in the state ``snapshot`` (restored unless the pool has
        one there already); the caller gives it back with :meth:`put`."""
        ale = self.pool.pop(token, None)
        if ale is not None:
            return ale
        if self.free:
            ale = self.free.pop()
        elif len(self.pool) >= self.pool_size:
            _, ale = self.pool.popitem(last=False)
        else:
            ale = self._new()
        import ale_py
        ale.restoreState(ale_py.ALEState(snapshot.tobytes()))
        return ale

    def put(self, token: bytes, ale) -> None:
        old = self.pool.pop(token, None)
        if old is not None:
            self.free.append(old)
        self.pool[token] = ale
        while len(self.pool) > self.pool_size:
            self.free.append(self.pool.popitem(last=False)[1])


_HOST = _Host()


def set_pool_size(n: int) -> int:
    """Keep at most ``n`` emulators' states for reuse (0: restore every step
    from the snapshot, what branching costs). Returns the previous size."""
    check_count("envs.ale", "pool size", n, 0)
    with _HOST.lock:
        old, _HOST.pool_size = _HOST.pool_size, int(n)
        while len(_HOST.pool) > _HOST.pool_size:
            _HOST.free.append(_HOST.pool.popitem(last=False)[1])
    return old


def clear_emulators() -> None:
    """Forget every pooled emulator's state: the next step of any state
    restores it from its snapshot (results are the same; for tests and for
    freeing memory)."""
    with _HOST.lock:
        _HOST.free.extend(_HOST.pool.values())
        _HOST.pool.clear()


def _token(snapshot: bytes) -> np.ndarray:
    return np.frombuffer(hashlib.blake2b(snapshot, digest_size=8).digest(), np.uint32).copy()


def _play(ale, action: int, frames: int, buf: np.ndarray) -> tuple[int, int, int]:
    """``frames`` raw frames of ``action``; the last two grayscale frames go
    to ``buf`` (uint8[2, 210, 160]). Returns (points, bricks, frames played)."""
    points = bricks = 0
    n = 0
    for i in range(frames):
        r = ale.act(action)
        points += r
        bricks += r > 0
        n += 1
        if i >= frames - 2:
            ale.getScreenGrayscale(buf[i - frames + 2])
        if ale.game_over():
            # The last frames of a game: keep the final screen in both slots.
            ale.getScreenGrayscale(buf[0])
            ale.getScreenGrayscale(buf[1])
            break
    return points, bricks, n


def _lane(ale, buf: np.ndarray, max_pool: bool):
    """(snapshot bytes, token uint32[2], raw frame uint8[210, 160], RAM, lives)
    of an emulator, which goes back to the pool under its new token."""
    snap = bytes(ale.cloneState().serialize())
    tok = _token(snap)
    out = (snap, tok, buf.max(axis=0) if max_pool else buf[1].copy(), ale.getRAM().copy(), ale.lives())
    _HOST.put(tok.tobytes(), ale)
    return out


def _stack(lanes, S: int):
    """Lane tuples -> (snapshot uint8[B, S], token uint32[B, 2], raw uint8[B, 210, 160],
    ram uint8[B, 128], lives int32[B])."""
    snap = np.stack([np.frombuffer(o[0], np.uint8) for o in lanes])
    if snap.shape[1] != S:
        raise RuntimeError(f"ALE snapshot length changed ({S} -> {snap.shape[1]} bytes)")
    return (snap, np.stack([o[1] for o in lanes]), np.stack([o[2] for o in lanes]),
            np.stack([o[3] for o in lanes]), np.asarray([o[4] for o in lanes], np.int32))


_RESETS: dict = {}


def _reset_table(params: EnvParams):
    """Every state a reset can start from, computed once per params: for n =
    0..noop_max, the power-on state after n no-op agent steps and FIRE
    (``fire_on_life_loss``). As the lane arrays of :func:`_stack`, each with
    a leading axis of noop_max + 1, the frames already resized to 84x84."""
    k = (params.frame_skip, params.noop_max, params.fire_on_life_loss, params.max_pool)
    if k not in _RESETS:
        with _HOST.lock:
            boot = _HOST.boot()
            lanes = []
            for n in range(params.noop_max + 1):
                ale = _HOST.take(_token(boot).tobytes(), np.frombuffer(boot, np.uint8))
                buf = np.zeros((2,) + RAW_SHAPE, np.uint8)
                ale.getScreenGrayscale(buf[1])
                for _ in range(n):
                    _play(ale, 0, params.frame_skip, buf)
                if params.fire_on_life_loss:
                    _play(ale, _FIRE, params.frame_skip, buf)
                lanes.append(_lane(ale, buf, params.max_pool))
                # The boot emulator stays in the boot state for the next n.
                _HOST.free.append(_HOST.pool.pop(lanes[-1][1].tobytes()))
        snap, tok, raw, ram, lives = _stack(lanes, len(boot))
        # Resized here, once (evaluated now even when called while tracing):
        # the auto-reset branch every step computes then costs a gather.
        with jax.ensure_compile_time_eval():
            frames = np.asarray(jax.jit(_resize)(raw))
        _RESETS[k] = (snap, tok, frames, ram, lives)
    return _RESETS[k]


def _host_step(snapshot, token, action, params: EnvParams, S: int):
    """One agent step on each lane (leading axes flattened). Returns the lane
    arrays of :func:`_stack`, points, bricks, game over, raw frames played."""
    snapshot = np.asarray(snapshot).reshape(-1, S)
    token = np.asarray(token).reshape(-1, 2)
    action = np.asarray(action).reshape(-1)
    B = snapshot.shape[0]
    points, bricks, frames = (np.zeros(B, np.int32) for _ in range(3))
    over = np.zeros(B, bool)
    lanes = []
    with _HOST.lock:
        for b in range(B):
            ale = _HOST.take(token[b].tobytes(), snapshot[b])
            lives0 = ale.lives()
            a = int(action[b])
            a = _MINIMAL[a] if 0 <= a < NUM_ACTIONS else 0
            buf = np.zeros((2,) + RAW_SHAPE, np.uint8)
            p, k, n = _play(ale, a, params.frame_skip, buf)
            if params.fire_on_life_loss and ale.lives() < lives0 and not ale.game_over():
                p2, k2, n2 = _play(ale, _FIRE, params.frame_skip, buf)
                p, k, n = p + p2, k + k2, n + n2
            over[b] = ale.game_over()
            lanes.append(_lane(ale, buf, params.max_pool))
            points[b], bricks[b], frames[b] = p, k, n
    return _stack(lanes, S) + (points, bricks, over, frames)


def _snapshot_len() -> int:
    return len(_HOST.boot())


def _resize_weights(n_in: int, n_out: int) -> np.ndarray:
    # Resizing is linear: jax.image.resize's bilinear (antialiased) weights,
    # read off the identity, as a float32[n_out, n_in] matrix.
    return np.asarray(jax.image.resize(jnp.eye(n_in, dtype=jnp.float32), (n_out, n_in), "bilinear"), np.float32)


_W_ROWS = _resize_weights(RAW_SHAPE[0], SCREEN)
_W_COLS = _resize_weights(RAW_SHAPE[1], SCREEN)


def _resize(raw: jax.Array) -> jax.Array:
    """uint8[..., 210, 160] -> uint8[..., 84, 84]: ``jax.image.resize(..., "bilinear")``
    as two matrix products (the same values, a few times faster on CPU)."""
    img = jnp.einsum("rh,...hw,cw->...rc", _W_ROWS, raw.astype(jnp.float32), _W_COLS)
    return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)


class ALEBreakout(Environment[EnvState, EnvParams]):
    """ALE Breakout (see the module docstring): pixels only, 4 actions."""

    params_cls = EnvParams
    state_cls = EnvState
    env_name = "ALE-Breakout"

    def __init__(self, obs_kind: str = "pixels"):
        if obs_kind != "pixels":
            raise ValueError("ALE-Breakout has pixel observations only (its ground truth is for evaluation)")
        super().__init__(obs_kind)

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    def pixel_space(self, params: EnvParams) -> Box:
        return Box(0, 255, (SCREEN, SCREEN), jnp.uint8)

    def state_space(self, params: EnvParams) -> Box:
        raise NotImplementedError("ALE-Breakout has pixel observations only")

    def state_obs(self, state: EnvState, params: EnvParams) -> jax.Array:
        raise NotImplementedError("ALE-Breakout has pixel observations only")

    def render(self, state: EnvState, params: EnvParams | None = None) -> jax.Array:
        return self._check_state(state).frame

    def reset_env(self, key: jax.Array, params: EnvParams) -> EnvState:
        # Pure JAX: a key-drawn row of the reset table (no host call), so the
        # auto-reset that every step computes costs a gather.
        table = _reset_table(params)
        n = jax.random.randint(key, (), 0, params.noop_max + 1, dtype=jnp.int32)
        snap, tok, frame, ram, lives = (jnp.asarray(x)[n] for x in table)
        return EnvState(snapshot=snap, token=tok, frame=frame, ram=ram, lives=lives, time=jnp.int32(0),
                        score=jnp.int32(0))

    def step_env(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        S = _snapshot_len()
        i32 = jax.ShapeDtypeStruct((), jnp.int32)
        out = _lane_shapes(S) + (i32, i32, jax.ShapeDtypeStruct((), jnp.bool_), i32)

        def cb(snap, tok, a):
            # vmap_method="expand_dims": unbatched arguments arrive with
            # size-1 batch axes; broadcast every lane to the batch.
            lead = np.broadcast_shapes(np.shape(snap)[:-1], np.shape(tok)[:-1], np.shape(a))
            snap, tok = np.broadcast_to(snap, lead + (S,)), np.broadcast_to(tok, lead + (2,))
            out = _host_step(snap, tok, np.broadcast_to(a, lead), params, S)
            return tuple(x.reshape(lead + x.shape[1:]) for x in out)

        *lane, points, bricks, over, frames = jax.pure_callback(
            cb, out, state.snapshot, state.token, jnp.asarray(action, jnp.int32), vmap_method="expand_dims")
        time = state.time + 1
        stepped = _state(tuple(lane), time, state.score + points)
        truncated = (time >= params.max_steps_in_episode) & ~over
        info = {
            "life_lost": stepped.lives < state.lives,
            "lives": stepped.lives,
            "blocks_hit": bricks,
            "ale_frames": frames,
        }
        return stepped, points.astype(jnp.float32), over, truncated, info

    def true_positions(self, state: EnvState) -> dict[str, jax.Array]:
        """Paddle and ball centres, float32[2] (row, col) in 84x84 pixel-index
        coordinates, from the RAM. The paddle's is the centre of its visible
        part: at the right wall up to half of it hides under the wall (a
        shift of up to 2.1 px at 84x84). Tests and evaluation only."""
        ram = self._check_state(state).ram.astype(jnp.float32)
        sr, sc = SCREEN / RAW_SHAPE[0], SCREEN / RAW_SHAPE[1]
        to84 = lambda r, c: jnp.stack([(r + 0.5) * sr - 0.5, (c + 0.5) * sc - 0.5], -1)  # noqa: E731
        centre = ram[..., _RAM_PADDLE_X] + _PADDLE_X_OFFSET
        # Edges of the drawn sprite (pixel boundaries), clipped to the playfield.
        lo = jnp.maximum(centre + 0.5 - _PADDLE_HALF_WIDTH, _PLAYFIELD_COLS[0])
        hi = jnp.minimum(centre + 0.5 + _PADDLE_HALF_WIDTH, _PLAYFIELD_COLS[1])
        paddle = to84(jnp.full_like(centre, _PADDLE_ROW_RAW), (lo + hi) / 2 - 0.5)
        ball = to84(ram[..., _RAM_BALL_Y] + _BALL_Y_OFFSET, ram[..., _RAM_BALL_X] + _BALL_X_OFFSET)
        return {"paddle": paddle, "ball": ball}

    def true_visible(self, state: EnvState) -> dict[str, jax.Array]:
        """Whether each object of ``true_positions`` is drawn (bool): the
        paddle always, the ball while ``ball_visible``. Evaluation only."""
        ball = self.ball_visible(state)
        return {"paddle": jnp.ones_like(ball), "ball": ball}

    def ball_visible(self, state: EnvState) -> jax.Array:
        """bool: a ball is drawn: in play (RAM ball y > 0) and not yet past
        the bottom of the playfield, below the paddle, where it is no longer
        drawn. Evaluation only."""
        y = self._check_state(state).ram[..., _RAM_BALL_Y].astype(jnp.float32)
        return (y > 0) & (y + _BALL_Y_OFFSET < _BALL_LAST_ROW_RAW)


def _lane_shapes(S: int):
    sd = jax.ShapeDtypeStruct
    return (sd((S,), jnp.uint8), sd((2,), jnp.uint32), sd(RAW_SHAPE, jnp.uint8), sd((128,), jnp.uint8),
            sd((), jnp.int32))


def _state(lane, time, score) -> EnvState:
    snap, tok, raw, ram, lives = lane
    return EnvState(snapshot=snap, token=tok, frame=_resize(raw), ram=ram, lives=lives, time=time, score=score)
