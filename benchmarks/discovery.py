"""Benchmarks of HyPE's object-discovery pieces.

    python -m benchmarks.discovery --part a      # CHAMP vs ruptures Pelt
    python -m benchmarks.discovery --part all

Part (a): changepoint detection. CHAMP (``hypejax.changepoints``, jitted, after
compile) on 1000-frame synthetic piecewise-constant-velocity trajectories at
batch 1 and batch 1024, against ruptures' Pelt (l2 cost on the velocities,
penalty 3, min_size 1, jump 1: exact Pelt) on the same data in the same run.
Both detectors' precision and recall are measured within +-1 frame of the true
changepoints on the same trajectories. Prints a Markdown table.

Part (b): throughput of the vision fitness, population 32 on 1000 Breakout
random-play frames: candidate-frames per second and seconds per CMA-ES
generation (ask + fitness + tell) of

* ours: discover()'s compiled generation (``hypejax.discovery.search_program``)
  scoring every candidate on all frames (one window of all frames), and with
  discover's default windows (its own rows: the algorithmic lever), for the
  original CNN (``ExtractorConfig()``: conv 1->3 3x3, ReLU, conv 3->1 5x5,
  argmax, 106 parameters) and the discovery default (14 parameters);
* peer 1, a naive evosax loop: jitted ask / tell and ``lax.map`` over
  candidates of a plain flax ``nn.Conv`` CNN (the original one), argmax, the
  same ``vision_loss``;
* peer 2, the original's way: pycma + PyTorch CPU (2 threads), one candidate
  at a time under ``no_grad``, the loss in NumPy.

All three read the same flat parameter vector; the parity of their losses on
the same candidates is printed. Each cell is the best of the timed generations,
timed round-robin.

Part (c): discovery from scratch, each run in a fresh subprocess so that
compilation is counted: the paddle (2000 random frames, primitive actions,
``PADDLE_SEARCH``) and then the ball (4000 new frames, the learned paddle as
source and masked, ``BALL_SEARCH``), with wall time, generations, frames and
accuracy against ground truth (within 2 px; evaluation only), and the
original's settings (pycma + PyTorch, population 30 x 20 generations on 1000
frames) for reference: run in full, or extrapolated from 2 generations with
``--quick``.

    python -m benchmarks.discovery --part b --quick   # ~7 min on a loaded 2-core CPU
    python -m benchmarks.discovery --part c --quick   # ~3 min (one seed)

Part (d): the scene behind the learned objects
(``extractors.background_frame`` with ``leave_out``: the per-pixel median
over the frames no object's box covers) on T synthetic 84x84 frames with a
few grey levels and one moving 11x11 box, against the same median in XLA
(``jnp.nanmedian`` over the covered-as-NaN frames, jitted, per chunk of rows
as ours: the implementation before 2026-12-18) and numpy's ``nanmedian`` on
the whole array at once; the three answers are checked equal.

    python -m benchmarks.discovery --part d           # T = 20k and 100k

Peers need the ``bench`` extra (torch, cma).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from hypejax.changepoints import BALL, ChampConfig, champ, champ_batch
from hypejax.interactions import f1_precision_recall


def synthetic_trajectories(
    seed: int, batch: int, T: int, noise: float, lo: int = 10, hi: int = 40, min_change: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant-velocity 2-D trajectories with known changepoints.

    Segment lengths uniform in [lo, hi] frames, velocities uniform in
    [-4, 4]^2 px/frame with successive velocities >= min_change apart, plus
    i.i.d. Gaussian position noise of std ``noise`` px; ``noise = 0`` gives
    integer velocities and integer positions instead.

    Returns:
        ``(traj f32[batch, T, 2] in pixels, c bool[batch, T])`` with the
        changepoint convention of ``hypejax.changepoints``.
    """
    rng = np.random.default_rng(seed)
    trajs = np.empty((batch, T, 2), np.float32)
    cps = np.zeros((batch, T), bool)

    def draw():
        return rng.integers(-3, 4, 2).astype(float) if noise == 0 else rng.uniform(-4, 4, 2)

    for i in range(batch):
        vel, t, v = [], 0, draw()
        while t < T - 1:
            n = int(rng.integers(lo, hi + 1))
            vel += [v] * n
            t += n
            if t < T - 1:
                cps[i, t] = True
            v2 = draw()
            while np.linalg.norm(v2 - v) < min_change:
                v2 = draw()
            v = v2
        x = np.concatenate([np.zeros((1, 2)), np.cumsum(np.array(vel[: T - 1]), 0)]) + 100.0
        if noise > 0:
            x = x + rng.normal(0.0, noise, x.shape)
        trajs[i] = x
    return trajs, cps


def _pooled_pr(pred: np.ndarray, true: np.ndarray, tol: int = 1) -> tuple[float, float]:
    """Precision/recall pooled over a batch (counts summed, then divided)."""
    r = f1_precision_recall(jnp.asarray(pred), jnp.asarray(true), tol)  # per row
    n_p, n_r = pred.sum(-1), true.sum(-1)
    p = float(np.sum(np.asarray(r.precision) * n_p) / max(n_p.sum(), 1))
    rec = float(np.sum(np.asarray(r.recall) * n_r) / max(n_r.sum(), 1))
    return p, rec


def _pelt(trajs: np.ndarray, pen: float) -> tuple[np.ndarray, float]:
    import ruptures as rpt

    out = np.zeros(trajs.shape[:2], bool)
    t0 = time.perf_counter()
    for i, x in enumerate(trajs):
        v = np.diff(x.astype(np.float64), axis=0)
        # A ruptures breakpoint b < N ends segment [prev, b) of the velocity
        # signal: a new segment starts at transition b, i.e. c[b] = True.
        bkps = rpt.Pelt(model="l2", min_size=1, jump=1).fit(v).predict(pen=pen)
        out[i, [b for b in bkps if b < x.shape[0] - 1]] = True
    return out, time.perf_counter() - t0


def part_a(quick: bool = False) -> None:
    T, big = 1000, 1024
    n_pelt = 4 if quick else 12
    reps = 2 if quick else 4
    settings = [
        # (name, position noise px, min velocity change px/frame, CHAMP config).
        # CHAMP's sigma is per coordinate of the velocity residual: differenced
        # position noise has std sqrt(2) * noise, and we round up.
        ("noise 0.05 px, changes >= 2", 0.05, 2.0, ChampConfig(len_mean=25, len_sigma=10, sigma=0.1)),
        ("noise 0.3 px, changes >= 1", 0.3, 1.0, ChampConfig(len_mean=25, len_sigma=10, sigma=0.5)),
        ("integer, changes >= 2, BALL preset", 0.0, 2.0, BALL),
    ]
    print(f"## Part (a): changepoints, T = {T} frames ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__}, devices {jax.devices()})\n")
    rows = []
    for name, noise, min_change, cfg in settings:
        trajs, truth = synthetic_trajectories(0, big, T, noise, min_change=min_change)
        one = jax.jit(lambda x, cfg=cfg: champ(x, cfg))
        many = jax.jit(lambda x, cfg=cfg: champ_batch(x, cfg))
        xb = jnp.asarray(trajs)
        t0 = time.perf_counter()
        c_all = np.asarray(many(xb))
        compile_s = time.perf_counter() - t0
        one(xb[0]).block_until_ready()
        # Interleave CHAMP and Pelt timings so that both see the same load of
        # the (shared) machine; throughput = work / time summed over rounds.
        t_big = t_one = t_pelt = 0.0
        n1 = 10 if quick else 30
        per_round = max(1, n_pelt // reps)
        c_pelt = np.zeros((per_round * reps, T), bool)
        for k in range(reps):
            t0 = time.perf_counter()
            many(xb).block_until_ready()
            t_big += time.perf_counter() - t0
            t0 = time.perf_counter()
            for i in range(n1):
                one(xb[i]).block_until_ready()
            t_one += time.perf_counter() - t0
            sl = slice(k * per_round, (k + 1) * per_round)
            c_pelt[sl], dt = _pelt(trajs[sl], pen=3.0)
            t_pelt += dt
        n_pelt = per_round * reps
        tps_big = big * reps / t_big
        tps_one = n1 * reps / t_one
        tps_pelt = n_pelt / t_pelt
        p_c, r_c = _pooled_pr(c_all[:n_pelt], truth[:n_pelt])
        p_all, r_all = _pooled_pr(c_all, truth)
        p_p, r_p = _pooled_pr(c_pelt, truth[:n_pelt])
        rows.append((name, cfg, compile_s, tps_one, tps_big, tps_pelt, p_c, r_c, p_all, r_all, p_p, r_p))

    print("| data | detector | traj/s batch 1 | traj/s batch 1024 | x Pelt (1024) | precision ±1 | recall ±1 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name, cfg, comp, t1, tb, tp, pc, rc, pa, ra, pp, rp in rows:
        champ_name = f"CHAMP {cfg.model}, L={cfg.max_seg_len}, sigma={cfg.sigma}"
        print(f"| {name} | {champ_name} | {t1:.0f} | {tb:.0f} | {tb / tp:.0f}x | "
              f"{pc:.3f} ({pa:.3f} on all {big}) | {rc:.3f} ({ra:.3f} on all {big}) |")
        print(f"| {name} | ruptures Pelt l2 on velocities, pen 3 | {tp:.2f} | - | 1x | {pp:.3f} | {rp:.3f} |")
    print(f"\nPrecision/recall of both detectors on the same first {n_pelt} trajectories "
          f"(CHAMP also on all {big}); CHAMP compile times: "
          + ", ".join(f"{r[2]:.1f} s" for r in rows)
          + ". CPU shared with other jobs: numbers are provisional.")


# ---------------------------------------------------------------- part (b)
# Peers live here only (never in hypejax/): a plain flax CNN scored by a naive
# evosax loop, and the original's way, pycma + PyTorch one candidate at a time.
# All three CNNs read the same flat parameter vector (the layout of
# ``ExtractorConfig()``: b1[3], b2[1], w1[3,3,1,3], w2[5,5,3,1]), so one
# candidate gives one trajectory and one loss in every implementation (checked).

B_POP = 32
B_FRAMES = 1000


def _breakout_data(num_frames: int, seed: int):
    import envs
    from hypejax import data

    env, params = envs.make("Breakout")
    return data.collect_random(env, params, jax.random.PRNGKey(seed), num_frames)


def _all_frames_config(base, extractor, T: int):
    """``base`` with the population P = 32 and one window of all T frames: the
    program discover() compiles, scoring every candidate on every frame."""
    import dataclasses

    return dataclasses.replace(base, extractor=extractor, population=B_POP, window=T, num_windows=1, chunk=max(T, 1024))


def _strong(tree):
    # evosax's init returns weak-typed scalars; the step returns strong ones
    # (as in discover(): avoids a second compilation).
    return jax.tree.map(lambda a: jnp.asarray(a).astype(jnp.asarray(a).dtype), tree)


class _Ours:
    """discover()'s compiled generation (ask, population fitness, tell)."""

    def __init__(self, cfg, frames, actions, starts_fn):
        from hypejax import discovery as dc
        from hypejax import extractors as ex

        self.cfg = cfg
        self.es, self.es_params, self.step = dc.search_program(dc.program_key(cfg), True)
        self.x, self.e_all, self.src = dc.prepare_search(frames, actions, cfg.extractor, True)
        flat0 = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(0), cfg.extractor))
        self.state = _strong(self.es.init(jax.random.PRNGKey(1), flat0, self.es_params))
        self.no_pop = jnp.zeros((cfg.population, flat0.size), jnp.float32)
        self.key = jax.random.PRNGKey(2)
        self.starts_fn = starts_fn
        self.frames_per_candidate = cfg.window * cfg.num_windows

    def generation(self):
        self.key, k = jax.random.split(self.key)
        self.state, fit, f1, _ = self.step(self.state, k, self.starts_fn(), self.no_pop, False, self.x, self.e_all, self.src)
        return np.asarray(fit)

    def score(self, pop: np.ndarray) -> np.ndarray:
        """Losses of given candidates f32[P, D] (the evaluate-only path)."""
        _, fit, _, _ = self.step(self.state, self.key, self.starts_fn(), jnp.asarray(pop, jnp.float32), True,
                                 self.x, self.e_all, self.src)
        return np.asarray(fit)


def _plain_flax_cnn():
    import flax.linen as nn

    class PlainCNN(nn.Module):
        """conv 1->3 3x3, ReLU, conv 3->1 5x5 (flax nn.Conv, NHWC): f32[N, H, W]."""

        @nn.compact
        def __call__(self, x):
            h = nn.relu(nn.Conv(3, (3, 3), padding="SAME")(x[..., None]))
            return nn.Conv(1, (5, 5), padding="SAME")(h)[..., 0]

    return PlainCNN()


class _NaiveEvosax:
    """Peer 1: evosax CMA-ES ask / tell jitted on their own and the population
    scored by ``lax.map`` over candidates of a plain flax CNN on all frames,
    argmax read-out, then the same loss (``vision_loss``: direction_changes,
    interactions.f1_score, the step terms)."""

    def __init__(self, cfg, frames, actions):
        from evosax.algorithms import CMA_ES

        from hypejax import discovery as dc
        from hypejax import extractors as ex
        from hypejax import interactions as ia

        model = _plain_flax_cnn()
        unflat = ex.unflatten_fn(ex.ExtractorConfig())
        x = jnp.asarray(frames, jnp.float32) / 255.0
        e = ia.action_eligible(jnp.asarray(actions))
        W = x.shape[2]

        def fitness_one(flat):
            p = unflat(flat)["params"]
            variables = {"params": {"Conv_0": {"kernel": p["w1"], "bias": p["b1"]},
                                    "Conv_1": {"kernel": p["w2"], "bias": p["b2"]}}}
            h = model.apply(variables, x)
            idx = jnp.argmax(h.reshape(h.shape[0], -1), axis=-1)
            traj = jnp.stack([idx // W, idx % W], axis=-1).astype(jnp.float32)
            return dc.vision_loss(traj, e, cfg)[0]

        flat0 = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(0), ex.ExtractorConfig()))
        self.es = CMA_ES(population_size=cfg.population, solution=flat0)
        self.es_params = self.es.default_params.replace(std_init=cfg.std_init)
        self.state = self.es.init(jax.random.PRNGKey(1), flat0, self.es_params)
        self.ask = jax.jit(self.es.ask)
        self.tell = jax.jit(self.es.tell)
        self.fitness = jax.jit(lambda pop: jax.lax.map(fitness_one, pop))
        self.key = jax.random.PRNGKey(2)
        self.frames_per_candidate = x.shape[0]

    def generation(self):
        self.key, ka, kt = jax.random.split(self.key, 3)
        pop, self.state = self.ask(ka, self.state, self.es_params)
        fit = self.fitness(pop)
        self.state, _ = self.tell(kt, pop, fit, self.state, self.es_params)
        return np.asarray(fit)

    def score(self, pop: np.ndarray) -> np.ndarray:
        return np.asarray(self.fitness(jnp.asarray(pop, jnp.float32)))


def _np_vision_loss(traj: np.ndarray, e: np.ndarray, cfg) -> float:
    """NumPy twin of ``vision_loss`` for one trajectory, no invalid frames
    (direction changes, F1 over detectable times, mean step, jump hinge,
    stationary penalty), as the original computed its loss outside torch."""
    T = traj.shape[0]
    v = traj[1:] - traj[:-1]
    acc = v[1:] - v[:-1]
    det = np.zeros(T, bool)
    det[1:-1] = True
    c = np.zeros(T, bool)
    c[1:-1] = np.sqrt((acc * acc).sum(-1)) > cfg.direction_threshold
    c, e = c & det, e & det

    def dilate(a, k):
        if k == 0:
            return a
        return np.convolve(a.astype(np.int64), np.ones(2 * k + 1, np.int64), "same") > 0

    nc, ne = c.sum(), e.sum()
    prec = (c & dilate(e, cfg.f1_tolerance)).sum() / nc if nc else 0.0
    rec = (e & dilate(c, cfg.f1_tolerance)).sum() / ne if ne else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    step = np.sqrt((v * v).sum(-1) + 1e-12)
    loss = -f1 + cfg.lam * step.mean()
    if cfg.jump_weight > 0:
        loss += cfg.jump_weight * (np.maximum(step - cfg.jump_max, 0.0) / 84.0).mean()
    if cfg.static_weight > 0:
        loss += cfg.static_weight * max(1.0 - (step > 0.5).mean() / cfg.min_moving, 0.0)
    return float(loss)


class _TorchPycma:
    """Peer 2, the original's way: pycma CMA-ES, each candidate's weights loaded
    into a PyTorch CPU CNN (conv 1->3 3x3, ReLU, conv 3->1 5x5) run under
    ``no_grad`` on all frames, argmax, then changepoints and F1 in NumPy."""

    def __init__(self, cfg, frames, actions, population: int = B_POP, seed: int = 1):
        import cma
        import torch

        from hypejax import extractors as ex

        torch.set_num_threads(2)
        self.torch = torch
        self.cfg = cfg
        self.net = torch.nn.Sequential(
            torch.nn.Conv2d(1, 3, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(3, 1, 5, padding=2)
        ).eval()
        self.x = torch.from_numpy(np.asarray(frames, np.float32)[:, None] / 255.0)
        a = np.asarray(actions)
        self.e = np.concatenate([[False], a[1:] != a[:-1]])
        self.W = self.x.shape[-1]
        flat0 = np.asarray(ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(0), ex.ExtractorConfig())), np.float64)
        self.es = cma.CMAEvolutionStrategy(flat0, cfg.std_init, {"popsize": population, "seed": seed, "verbose": -9})
        self.frames_per_candidate = self.x.shape[0]

    def _load(self, flat: np.ndarray) -> None:
        f = np.array(flat, np.float32)  # a writable copy (torch.from_numpy warns otherwise)
        # Layout of ExtractorConfig(): b1[3], b2[1], w1[3,3,1,3] (HWIO), w2[5,5,3,1].
        b1, b2, w1, w2 = f[0:3], f[3:4], f[4:31].reshape(3, 3, 1, 3), f[31:106].reshape(5, 5, 3, 1)
        t = self.torch
        c1, c2 = self.net[0], self.net[2]
        c1.weight.copy_(t.from_numpy(np.ascontiguousarray(w1.transpose(3, 2, 0, 1))))
        c1.bias.copy_(t.from_numpy(b1))
        c2.weight.copy_(t.from_numpy(np.ascontiguousarray(w2.transpose(3, 2, 0, 1))))
        c2.bias.copy_(t.from_numpy(b2))

    def trajectory(self, flat: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            self._load(flat)
            h = self.net(self.x)[:, 0]
            idx = self.torch.argmax(h.reshape(h.shape[0], -1), dim=-1).numpy()
        return np.stack([idx // self.W, idx % self.W], axis=-1).astype(np.float32)

    def loss(self, flat: np.ndarray) -> float:
        return _np_vision_loss(self.trajectory(flat), self.e, self.cfg)

    def generation(self):
        pop = self.es.ask()
        fit = [self.loss(p) for p in pop]
        self.es.tell(pop, fit)
        return np.asarray(fit)

    def score(self, pop: np.ndarray) -> np.ndarray:
        return np.asarray([self.loss(p) for p in pop])


def _time_generations(methods: dict, reps: int) -> dict:
    """Best-of-``reps`` seconds per generation of each method, timed round-robin
    so that all of them see the same load of the shared machine."""
    best = {k: np.inf for k in methods}
    for _ in range(reps):
        for name, m in methods.items():
            t0 = time.perf_counter()
            m.generation()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def part_b(quick: bool = False) -> None:
    from hypejax import discovery as dc
    from hypejax import extractors as ex

    reps = 1 if quick else 3
    T, P = B_FRAMES, B_POP
    d = _breakout_data(T, 0)
    frames, actions = d.frames, d.actions
    base = dc.PADDLE_SEARCH
    orig = ex.ExtractorConfig()  # the original: conv 1->3 3x3, ReLU, conv 3->1 5x5, argmax
    default = base.extractor
    all_starts = lambda: np.zeros((1,), np.int32)  # noqa: E731
    pool = dc.window_starts_pool(np.asarray(d.done), T, base.window)
    rng = np.random.default_rng(0)

    def windows():
        return rng.choice(pool, base.num_windows, replace=False).astype(np.int32)

    import dataclasses

    cfg_all_orig = _all_frames_config(base, orig, T)
    rows = [
        ("ours, all frames", "original", orig, cfg_all_orig, all_starts),
        ("ours, all frames", "discovery default", default, _all_frames_config(base, default, T), all_starts),
        (f"ours, {base.num_windows} windows x {base.window} (discover's default)", "original", orig,
         dataclasses.replace(base, extractor=orig, population=P), windows),
        (f"ours, {base.num_windows} windows x {base.window} (discover's default)", "discovery default", default,
         dataclasses.replace(base, population=P), windows),
    ]
    methods, compile_s, meta = {}, {}, {}
    for label, cnn, ecfg, cfg, sf in rows:
        name = f"{label} | {cnn}"
        t0 = time.perf_counter()
        m = _Ours(cfg, frames, actions, sf)
        m.generation()
        compile_s[f"{cnn} CNN, {'all frames' if sf is all_starts else 'windows'}"] = time.perf_counter() - t0
        methods[name] = m
        meta[name] = (label, f"{cnn} ({ex.num_params(ecfg)})")
    t0 = time.perf_counter()
    naive = _NaiveEvosax(cfg_all_orig, frames, actions)
    naive.generation()
    compile_s["naive evosax"] = time.perf_counter() - t0
    methods["naive"] = naive
    meta["naive"] = ("peer 1: evosax + lax.map over a flax nn.Conv CNN, all frames", f"original ({ex.num_params(orig)})")
    torch_peer = _TorchPycma(cfg_all_orig, frames, actions)
    torch_peer.generation()  # warm-up (thread pools, allocator)
    methods["torch"] = torch_peer
    meta["torch"] = ("peer 2: pycma + PyTorch CPU (2 threads), one candidate at a time, all frames",
                     f"original ({ex.num_params(orig)})")

    # Parity: the same candidates give the same losses in all three
    # implementations of the original CNN (argmax ties may break differently
    # where float sums differ, so a tiny share of frames may disagree).
    ours_orig = methods["ours, all frames | original"]
    pop = np.asarray(jax.random.normal(jax.random.PRNGKey(9), (P, ex.num_params(orig))) * 0.5)
    n_t = 8  # torch checks a subset: each of its candidates costs about a second here
    l_ours, l_naive, l_torch = ours_orig.score(pop), naive.score(pop), torch_peer.score(pop[:n_t])
    tr_o = np.asarray(ex.apply_extractor(ex.unflatten_fn(orig)(jnp.asarray(pop[0], jnp.float32)), frames, orig))
    agree = float(np.mean(np.all(tr_o == torch_peer.trajectory(pop[0]), axis=1)))

    secs = _time_generations(methods, reps)
    t_torch = secs["torch"]
    cfps_torch = P * T / t_torch
    print(f"## Part (b): vision fitness throughput, population {P}, {T} Breakout frames (random play) "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
          f"torch {torch_peer.torch.__version__})\n")
    print("| method | CNN (params) | frames / candidate | s / generation | candidate-frames/s | "
          "x torch (cand-frames/s) | x torch (s / gen) | x naive evosax (cand-frames/s) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    cfps_naive = P * naive.frames_per_candidate / secs["naive"]
    for name, m in methods.items():
        label, cnn = meta[name]
        cfps = P * m.frames_per_candidate / secs[name]
        print(f"| {label} | {cnn} | {m.frames_per_candidate} | {secs[name]:.3f} | {cfps:,.0f} | "
              f"{cfps / cfps_torch:.1f}x | {t_torch / secs[name]:.1f}x | {cfps / cfps_naive:.1f}x |")
    print(f"\nBest of {reps} generations each, timed round-robin on a CPU shared with other jobs "
          f"(load {os.getloadavg()[0]:.1f}): provisional. A generation is ask + fitness of all {P} candidates + tell; "
          "'ours' is discover()'s compiled step (all frames: one window of all "
          f"{T} frames; windowed: the default {base.num_windows} x {base.window}-frame windows, resampled each generation). "
          "First-call times (compile included): "
          + ", ".join(f"{k} {v:.1f} s" for k, v in compile_s.items())
          + ".")
    print(f"Parity on {P} random candidates of the original CNN: max |loss ours - naive| "
          f"{np.max(np.abs(l_ours - l_naive)):.2g}, max |loss ours - torch| {np.max(np.abs(l_ours[:n_t] - l_torch)):.2g} (first {n_t}); "
          f"ours and torch argmax agree on {agree:.1%} of frames for candidate 0.")


# ---------------------------------------------------------------- part (c)
# Each discovery runs in a fresh Python process (``--child``) so that XLA
# compilation is paid and counted as a user would pay it; the child prints one
# ``RESULT {json}`` line. Ground truth is read only to score the result.

PADDLE_FRAMES, BALL_FRAMES = 2000, 4000
BALL_MASK = (2, 9)  # as tests/test_discovery.py


def _within2(traj, truth) -> np.ndarray:
    return np.linalg.norm(np.asarray(traj) - np.asarray(truth), axis=1) <= 2.0


def _child_paddle(seed: int, out: str) -> dict:
    from hypejax import discovery as dc

    t0 = time.perf_counter()
    d = _breakout_data(PADDLE_FRAMES, 0)
    d.frames.block_until_ready()
    t_data = time.perf_counter() - t0
    cfg = dc.PADDLE_SEARCH
    r = dc.discover(d.frames, d.actions, cfg, jax.random.PRNGKey(seed), done=d.done, verbose=False)
    np.save(out, np.asarray(r.flat))
    gens = len(r.best_loss)
    return dict(data_s=t_data, discover_s=r.wall_time, f1=float(r.f1), found=bool(r.found), generations=gens,
                frames_per_generation=r.frames_per_generation, data_frames=PADDLE_FRAMES,
                candidate_frames=gens * cfg.population * r.frames_per_generation,
                within2=float(_within2(r.trajectory, d.true_pos["paddle"]).mean()))


def _child_ball(seed: int, paddle_path: str) -> dict:
    from hypejax import discovery as dc
    from hypejax import extractors as ex

    t0 = time.perf_counter()
    d = _breakout_data(BALL_FRAMES, 5)
    d.frames.block_until_ready()
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    pad_cfg = dc.PADDLE_SEARCH.extractor
    pad_params = ex.unflatten_fn(pad_cfg)(jnp.asarray(np.load(paddle_path), jnp.float32))
    pad = jax.jit(lambda p, f: ex.apply_extractor(p, f, pad_cfg))(pad_params, d.frames).block_until_ready()
    t_pad = time.perf_counter() - t0
    cfg = dc.BALL_SEARCH
    r = dc.discover(d.frames, pad, cfg, jax.random.PRNGKey(seed), done=d.done,
                    mask_positions=pad[:, None], mask_size=BALL_MASK, verbose=False)
    ball, tp = np.asarray(d.true_pos["ball"]), np.asarray(d.true_pos["paddle"])
    # Visible: not under the paddle (drawn on top) or its mask (as the test).
    visible = ~((np.abs(ball[:, 0] - 71.5) <= 1.5) & (np.abs(ball[:, 1] - tp[:, 1]) <= 5.5))
    gens = len(r.best_loss)
    return dict(data_s=t_data, paddle_apply_s=t_pad, discover_s=r.wall_time, f1=float(r.f1), found=bool(r.found),
                generations=gens, frames_per_generation=r.frames_per_generation, data_frames=BALL_FRAMES,
                candidate_frames=gens * cfg.population * r.frames_per_generation,
                within2=float(_within2(r.trajectory, ball)[visible].mean()), visible=int(visible.sum()))


def _child_torch_original(generations: int) -> dict:
    """The original's settings with the PyTorch peer: pycma population 30 on
    1000 random frames, ``generations`` generations (20 = the original's)."""
    from hypejax import discovery as dc

    t0 = time.perf_counter()
    d = _breakout_data(B_FRAMES, 0)
    d.frames.block_until_ready()
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    peer = _TorchPycma(dc.PADDLE_SEARCH, d.frames, d.actions, population=30, seed=1)
    per_gen = []
    for _ in range(generations):
        t1 = time.perf_counter()
        peer.generation()
        per_gen.append(time.perf_counter() - t1)
    wall = time.perf_counter() - t0
    best = peer.es.result.xbest
    within = float(_within2(peer.trajectory(best), d.true_pos["paddle"]).mean())
    return dict(data_s=t_data, search_s=wall, generations=generations, s_per_generation=float(np.median(per_gen)),
                best_loss=float(peer.es.result.fbest), within2=within)


def _run_child(args: list[str]) -> tuple[dict, float]:
    import json
    import subprocess
    import sys

    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "benchmarks.discovery", "--child", *args],
                       capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"child {args} failed (rc {p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):]), wall


def part_c(quick: bool = False) -> None:
    import tempfile

    from hypejax import discovery as dc

    seeds = [0] if quick else [0, 1, 2]
    torch_gens = 2 if quick else 20
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            path = os.path.join(tmp, f"paddle{s}.npy")
            r, wall = _run_child(["paddle", "--seed", str(s), "--out", path])
            rows.append(("paddle", s, r, wall))
            r, wall = _run_child(["ball", "--seed", str(s), "--paddle", path])
            rows.append(("ball", s, r, wall))
    tr, t_wall = _run_child(["torch", "--generations", str(torch_gens)])

    print(f"## Part (c): discovery from scratch, each in a fresh process "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__})\n")
    print("| object | seed | discover() s (compile incl.) | process s (imports, data, discover) | generations | "
          "frames / generation | candidate-frames | data frames | F1 | within 2 px | target |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for obj, s, r, wall in rows:
        target = 30.0 if obj == "paddle" else 90.0
        ok = "met" if r["discover_s"] <= target else "MISSED"
        acc = f"{r['within2']:.3f}" + (f" of {r['visible']} visible" if obj == "ball" else "")
        print(f"| {obj} | {s} | {r['discover_s']:.1f} | {wall:.1f} | {r['generations']} | {r['frames_per_generation']} | "
              f"{r['candidate_frames']:,} | {r['data_frames']} | {r['f1']:.3f} | {acc} | <= {target:.0f} s: {ok} |")
    extrap = tr["s_per_generation"] * 20
    how = ("measured" if torch_gens == 20 else
           f"extrapolated: 20 x the median {tr['s_per_generation']:.2f} s of {torch_gens} measured generations")
    print(f"\nPaddle: {PADDLE_FRAMES} random frames, primitive actions as source, PADDLE_SEARCH "
          f"(population {dc.PADDLE_SEARCH.population}). Ball: {BALL_FRAMES} new random frames, the learned paddle "
          f"(the same seed's paddle run) as source and masked ({BALL_MASK[0]}x{BALL_MASK[1]} px), BALL_SEARCH "
          f"(population {dc.BALL_SEARCH.population}); within 2 px is over frames where the ball is visible. "
          "Ground truth is used only for this scoring.")
    print(f"Reference, the original's settings with the PyTorch peer (pycma population 30 x 20 generations on "
          f"{B_FRAMES} frames, original CNN, torch 2 threads): {extrap:.1f} s of search ({how}); "
          f"after {torch_gens} generations its best candidate tracks the paddle within 2 px on "
          f"{tr['within2']:.1%} of frames (loss {tr['best_loss']:+.3f}); process {t_wall:.1f} s. "
          f"CPU shared with other jobs (load {os.getloadavg()[0]:.1f}): numbers are provisional.")


def _child_main(args) -> None:
    import json

    if args.child == "paddle":
        r = _child_paddle(args.seed, args.out)
    elif args.child == "ball":
        r = _child_ball(args.seed, args.paddle)
    else:
        r = _child_torch_original(args.generations)
    print("RESULT " + json.dumps(r), flush=True)




def part_d(quick: bool = False) -> None:
    from hypejax import extractors as ex

    print("## Part (d): the background median behind a learned object (84x84 frames)\n")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}, "
          f"numpy {np.__version__}\n")
    print("| T frames | ours (numpy selection, chunks of rows) s | XLA jnp.nanmedian (chunks) s | numpy nanmedian "
          "(whole) s | XLA / ours | equal |")
    print("|---|---|---|---|---|---|")
    size = (11, 11)

    @jax.jit
    def xla_rows(frames, positions, row0):
        rows = row0.astype(jnp.float32) + jnp.arange(frames.shape[1], dtype=jnp.float32)
        cov = ex._covered(positions, rows, jnp.arange(frames.shape[2], dtype=jnp.float32), size)
        return jnp.nanmedian(jnp.where(cov, jnp.nan, frames.astype(jnp.float32)), axis=0)

    for T in ((5_000,) if quick else (20_000, 100_000)):
        rng = np.random.default_rng(0)
        frames = (rng.integers(0, 4, (T, 84, 84)) / 3.0).astype(np.float32)
        pos = np.stack([rng.uniform(0, 84, T), rng.uniform(0, 84, T)], 1).astype(np.float32)[:, None]
        t = time.perf_counter()
        ours = np.asarray(ex.background_frame(frames, leave_out=pos, size=size))
        t_ours = time.perf_counter() - t
        R = max(1, min(8, (1 << 28) // (4 * T * 84)))
        xla_rows(jnp.asarray(frames[:8, :R]), jnp.asarray(pos[:8]), jnp.int32(0)).block_until_ready()  # compile
        t = time.perf_counter()
        xla = np.concatenate([np.asarray(xla_rows(jnp.asarray(frames[:, r:r + R]), jnp.asarray(pos), jnp.int32(r)))
                              for r in range(0, 84, R)])
        t_xla = time.perf_counter() - t
        t = time.perf_counter()
        rows, cols = np.arange(84, dtype=np.float32), np.arange(84, dtype=np.float32)
        cov = np.asarray(ex._covered(jnp.asarray(pos), jnp.asarray(rows), jnp.asarray(cols), size))
        whole = np.nanmedian(np.where(cov, np.float32(np.nan), frames), axis=0)
        t_np = time.perf_counter() - t
        same = np.array_equal(ours, xla) and np.array_equal(ours, whole)
        print(f"| {T:,} | {t_ours:.1f} | {t_xla:.1f} | {t_np:.1f} | {t_xla / t_ours:.0f}x | {same} |", flush=True)


PARTS = {"a": part_a, "b": part_b, "c": part_c, "d": part_d}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=["a", "b", "c", "d", "all"], default="all")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    # Internal: one part (c) discovery in this (fresh) process.
    ap.add_argument("--child", choices=["paddle", "ball", "torch"], help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--paddle", help=argparse.SUPPRESS)
    ap.add_argument("--generations", type=int, default=20, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child_main(args)
        return
    names = ["a", "b", "c", "d"] if args.part == "all" else [args.part]
    for name in names:
        try:
            PARTS[name](quick=args.quick)
        except NotImplementedError as err:
            print(f"## Part ({name}): skipped ({err})")
        print()


if __name__ == "__main__":
    main()
