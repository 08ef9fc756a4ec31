"""The stages of the HyPE loop (paper Alg. 1, Secs. III.A-D, IV.A) and the state they pass on.

Every stage is a pure function ``stage(ctx, state, key) -> (state, events)``
of a typed, frozen :class:`LoopState`: it reads the env and config from
:class:`Context`, returns the next state and the decisions it took
(:class:`Events`: log records and progress lines). Which stage runs when is
Algorithm 1, :func:`hypejax.loop.next_stage`; budgets, checkpoints and the log
are :func:`hypejax.loop.run`'s.

* :func:`random_data`: D from random primitive actions (Alg. 1).
* :func:`discover`: a new object whose motion changes near the source (Eq. 4):
  the CMA-ES search of a CNN from pixels, or the state slices' own test.
* :func:`propose`: hypotheses of what the source does to it (Eq. 5).
* :func:`evaluate`: an option per hypothesis (Eq. 6) and the causal test (Eq. 8);
  a confirmed set joins H; the extrinsic stop rule decides whether to go on.
* :func:`propose_reward`: the reward object (Sec. IV.A).
* :func:`record_data`: more of D, played with the new options.

Ground truth is never read: data come from :func:`hypejax.rollouts.record`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Environment
from hypejax import checkpoint
from hypejax import discovery as disc
from hypejax import evaluation as ev
from hypejax import hierarchy as hi
from hypejax import interactions as ia
from hypejax import perception as pe
from hypejax import proposal as prop
from hypejax import rollouts
from hypejax.networks import OptionSetPolicy

__all__ = ["LoopState", "LearnedObject", "Candidate", "Level", "Context", "Events", "Stage", "random_data",
           "record_data", "discover", "propose", "propose_reward", "evaluate", "finish", "reward_lower_bound",
           "reward_upper_bound", "success_upper_bound", "remnant_fraction"]


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class LearnedObject:
    """An object of H: its name, the source it was discovered from, the level
    whose options control it, the discovery F1 and its perception."""

    name: str
    source: str
    level: int
    f1: float
    perception: pe.Perception


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class Candidate:
    """The target being decided on: ``kind`` "object" (discovered from
    ``source``) or "reward" (the reward object: bring ``source`` to
    ``partner``); ``hypotheses`` None until proposed."""

    kind: str
    source: str
    name: str
    f1: float
    perception: pe.Perception
    partner: str = ""
    hypotheses: prop.Hypotheses | None = None


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class Level:
    """What a level of H is about: its option set moves ``target`` (a reward
    level: brings ``source`` to ``target``)."""

    name: str
    source: str
    target: str
    kind: str = "object"


@checkpoint.register
@dataclasses.dataclass(frozen=True)
class LoopState:
    """Everything the loop knows between stages (checkpointed after each).

    ``data`` holds D's chunks (each stored once, in the stage that recorded
    it; ``data_stages`` names those stages); ``source`` indexes the BFS order
    of sources; ``needs_data``: record with the current H before the next
    discovery; ``stage``: the index of the next stage; ``ledger``: frames per
    stage name; ``curve``: ``(frames, best extrinsic score)`` pairs;
    ``reward_data``: len(data) when the reward object was last tried;
    ``relearns``: times the reward level was learned again (``max_relearns``);
    ``warm``: the policy parameters of the last reward level learned (where
    a re-learn starts with ``relearn_from`` "last", or "near" for a near
    miss), or None;
    ``kept``: ``(score, hierarchy, levels, objects)`` of the best-scoring
    reward level while a new one is learned, or (); ``below``: the candidate
    H's latest object level was learned from, and ``below_relearns`` the
    times it was learned again under a reward level (``relearn_below``);
    ``pending``: the reward candidate waiting while that level is learned
    again; ``partners``: the objects reward levels
    bring their source to (:class:`LearnedObject`: ``level`` the reward
    level's, ``f1`` the reward proposal's Eq. 3; from pixels found by the
    partner search), which no level controls; ``hold_mean``: random play's
    mean hold in steps (0: the config's), and ``holds_tried`` the ``(hold,
    F1)`` of each random play searched for it (``retry_holds``);
    ``random_score``: the extrinsic score of the latest random play, in the
    stop rule's units (an option must reach it too to stop the loop);
    ``recorded``: frames recorded into D since H last grew or a retry began
    (``record_chunk``)."""

    hierarchy: hi.Hierarchy
    objects: tuple = ()
    levels: tuple = ()
    data: tuple = ()
    data_stages: tuple = ()
    candidate: Candidate | None = None
    source: int = 0
    needs_data: bool = False
    stage: int = 0
    ledger: tuple = ()
    stages: tuple = ()
    curve: tuple = ()
    iterations: int = 0
    retries: int = 0
    reward_data: int = -1
    relearns: int = 0
    warm: Any = None
    kept: tuple = ()
    below: Candidate | None = None
    below_relearns: int = 0
    pending: Candidate | None = None
    partners: tuple = ()
    hold_mean: float = 0.0
    holds_tried: tuple = ()
    random_score: float = 0.0
    recorded: int = 0
    finished: bool = False
    success: bool = False
    reason: str = ""

    @property
    def frames(self) -> int:
        return int(sum(f for _, f in self.ledger))

    def hold(self, config: Any) -> float:
        """Random play's mean hold length (steps): as chosen, else the config's."""
        return self.hold_mean or config.hold_mean

    def charge(self, name: str, frames: int) -> "LoopState":
        d = dict(self.ledger)
        d[name] = int(d.get(name, 0)) + int(frames)
        return dataclasses.replace(self, ledger=tuple(d.items()))

    def sources(self) -> list[tuple[str, pe.Perception]]:
        """BFS order: the primitive actions, then objects in learning order."""
        return [("actions", pe.primitive_actions())] + [(o.name, o.perception) for o in self.objects]


@dataclasses.dataclass(frozen=True)
class Context:
    """What every stage reads and none changes: the env, its params, the config."""

    env: Environment
    env_params: Any
    config: Any  # hypejax.loop.HyPEConfig


class Events(list):
    """A stage's decisions, in order: ``(event, fields)`` logged to
    ``metrics.jsonl``, ``(None, text)`` progress lines; and ``curves``, the
    inner learning curves (``"name/metric"`` -> array, per generation or
    update) written to ``run_dir/curves/NN_stage.npz``."""

    def __init__(self, *args: Any):
        super().__init__(*args)
        self.curves: dict[str, np.ndarray] = {}

    def curve(self, name: str, **arrays: Any) -> None:
        self.curves.update({f"{name}/{k}": np.asarray(v) for k, v in arrays.items()})

    def log(self, event: str, **fields: Any) -> None:
        self.append((event, fields))

    def say(self, text: str) -> None:
        self.append((None, text))


Stage = Callable[[Context, LoopState, jax.Array], "tuple[LoopState, Events]"]


def random_data(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """D from random primitive actions, and the random policy's score."""
    cfg, out = ctx.config, Events()
    k_data, k_score = jax.random.split(key)
    data = rollouts.record(ctx.env, ctx.env_params, k_data, cfg.random_frames, s.hierarchy, cfg.hold_mean)
    s = dataclasses.replace(s, data=s.data + (data,)).charge("random_data", cfg.random_frames)
    if cfg.stop_rule == "evaluation":
        sc, frames = np.asarray([float(data.reward.sum()) / cfg.random_frames * cfg.score_steps]), 0
    else:
        sc = rollouts.score_options(ctx.env, ctx.env_params, k_score, s.hierarchy, cfg.score_envs,
                                    cfg.score_steps, random_policy=True)
        frames = cfg.score_envs * cfg.score_steps
        s = s.charge("score", frames)
    s = dataclasses.replace(s, curve=s.curve + ((s.frames, float(sc.mean())),), source=0,
                            random_score=float(sc.mean()))
    out.log("random_data", frames=cfg.random_frames, hold_mean=cfg.hold_mean, reward_sum=float(data.reward.sum()),
            episodes=int(data.done.sum()), random_score=float(sc.mean()), score_frames=frames)
    unit = "per episode" if cfg.stop_rule == "score" else f"per {cfg.score_steps} steps"
    out.say(f"random data: {cfg.random_frames} frames, random score {sc.mean():.3f} {unit}")
    return s, out


def record_data(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """More of D, played with random top options of H; discovery restarts
    from the primitive actions (Alg. 1, Sec. III.D)."""
    cfg, out = ctx.config, Events()
    n = cfg.record_frames if not cfg.record_chunk else min(cfg.record_chunk, cfg.record_frames - s.recorded)
    data = rollouts.record(ctx.env, ctx.env_params, key, n, s.hierarchy, s.hold(cfg))
    s = dataclasses.replace(s, data=s.data + (data,), source=0, needs_data=False,
                            recorded=s.recorded + n).charge("record", n)
    out.log("record", frames=n, level=s.hierarchy.depth, reward_sum=float(data.reward.sum()),
            total_data=int(sum(len(c) for c in s.data)), recorded=s.recorded)
    out.say(f"recorded {n} frames with the level-{s.hierarchy.depth} options"
            + (f" ({s.recorded} of at most {cfg.record_frames} since H grew)" if cfg.record_chunk else ""))
    return s, out


def _record_left(cfg: Any, s: LoopState) -> int:
    """Frames a record in chunks (``record_chunk``) begun since H last grew
    may still take; 0 when none is under way (random play is no record)."""
    return max(cfg.record_frames - s.recorded, 0) if cfg.record_chunk and s.recorded else 0


def _record_more(ctx: Context, s: LoopState, out: Events, why: str) -> tuple[LoopState, Events]:
    """Another chunk of D before the search starts again from the actions."""
    cfg = ctx.config
    out.log("record_more", why=why, recorded=s.recorded, record_frames=cfg.record_frames)
    out.say(f"recording another {min(cfg.record_chunk, _record_left(cfg, s))} frames: {why}")
    return dataclasses.replace(s, candidate=None, source=0, needs_data=True), out


def discover(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """Sec. III.A: a new object whose motion changes near the current source (Eq. 4)."""
    cfg, out, t0 = ctx.config, Events(), time.perf_counter()
    src_name, src_p = s.sources()[s.source]
    sub = _controller(ctx, s, src_name)
    if sub is not None and (why := _off_chain(s, sub, src_name)):
        # An object found from this source would get options that cannot join
        # H (evaluate abandons them), so the search -- minutes of CMA-ES on all
        # of D from pixels -- is skipped.
        why += "; not searched"
        out.log("abandon", source=src_name, why=why)
        out.say(f"discovery from {src_name}: skipped ({why})")
        return _next_source(ctx, s, out, "not addable to the chain")
    data = rollouts.concatenate(s.data)
    search = _discover_state if cfg.perception == "state" else _discover_pixels
    res = search(cfg, s, src_p, data, key)
    if not res["found"] and src_p.abstract and cfg.retry_holds and not s.holds_tried and s.hierarchy.depth == 0:
        s, res = _retry_holds(ctx, s, key, src_p, res, search, out)
    found, f1, eps, name = res["found"], res["f1"], res["eps_f1"], res["name"]
    out.curve("discovery", **res.get("curves", {}))
    out.log("discovery", source=src_name, masked=[o.name for o in s.objects], f1=f1, eps_f1=eps, found=found,
            target=name, wall_s=round(time.perf_counter() - t0, 2), **res["extra"])
    remnant, off = res["extra"].get("remnant_of"), res["extra"].get("off_object")
    on = res["extra"].get("on_foreground") or 0.0
    still = res["extra"].get("still")
    moves = f"its readout moves on {res['extra'].get('moves')} steps of D, fewer than min_moves"
    out.say(f"discovery from {src_name}: F1 {f1:.3f} vs eps_F1 {eps:.3f} -> "
            + (f"new object {name}" if found else
               f"it tracks {remnant} (inside its mask), no new object" if remnant else
               f"it reads out on the background in {1 - on:.0%} of frames, no new object" if off else
               f"{moves}, no new object" if still else
               "no new object (Eq. 4)"))
    if found:
        return dataclasses.replace(s, candidate=Candidate("object", src_name, name, f1, res["perception"])), out
    out.log("abandon", source=src_name,
            why=f"the extractor tracks {remnant}, inside its mask" if remnant else
            f"the extractor reads out on the background in {1 - on:.0%} of frames" if off else
            f"{moves} (the F1 rests on too few events)" if still else
            f"F1 {f1:.3f} <= eps_F1 {eps:.3f} (Eq. 4)")
    return _next_source(ctx, s, out, "discovery failed")


def _retry_holds(ctx: Context, s: LoopState, key: jax.Array, src_p: pe.Perception, first: dict, search: Callable,
                 out: Events) -> tuple[LoopState, dict]:
    """Nothing found from the actions on the first random play: record random
    play at each of ``retry_holds`` and search each; D becomes the recording
    (the first included) whose search found an object with the highest F1
    (none found: the highest F1; ties: the earlier). Long holds can pin the
    controlled object against a wall, where action changes change nothing;
    Eq. (1)'s F1 is the evidence of control the recordings are compared by."""
    cfg = ctx.config
    tried, best = [(s.hold(cfg), first["f1"])], (first, None, s.hold(cfg))
    out.say(f"discovery from actions: F1 {first['f1']:.3f} on random play held {s.hold(cfg):g} steps; "
            f"trying holds {', '.join(f'{h:g}' for h in cfg.retry_holds)}")
    for i, h in enumerate(cfg.retry_holds):
        k_data, k_search = jax.random.split(jax.random.fold_in(key, i + 1))
        data = rollouts.record(ctx.env, ctx.env_params, k_data, cfg.random_frames, s.hierarchy, float(h))
        s = s.charge("random_data", cfg.random_frames)
        res = search(cfg, s, src_p, data, k_search)
        tried.append((float(h), res["f1"]))
        out.say(f"  random play held {h:g} steps: F1 {res['f1']:.3f}" + ("" if res["found"] else ", not taken"))
        if (res["found"], res["f1"]) > (best[0]["found"], best[0]["f1"]):
            best = (res, data, float(h))
    res, data, h = best
    out.log("random_holds", tried=[[t, round(f, 4)] for t, f in tried], chosen=h,
            frames=len(cfg.retry_holds) * cfg.random_frames)
    out.say(f"random play: holds of {h:g} steps kept (F1 {res['f1']:.3f})")
    s = dataclasses.replace(s, holds_tried=tuple(tried), hold_mean=h, data=s.data if data is None else (data,))
    return s, res


def _discover_state(cfg, s, src_p, data, key) -> dict:
    """Perfect perception: the Eq. (4) test over the state slices not yet learned."""
    valid = rollouts.valid_steps(data.done)
    taken = {o.perception.start for o in s.objects} | ({src_p.start} if src_p.kind == "state" else set())
    eps = cfg.eps_f1_state[0 if src_p.abstract else 1]
    best = {"found": False, "f1": 0.0, "eps_f1": eps, "name": "", "extra": {"candidates": {}}}
    for start in _state_slices(s):
        if start not in taken:
            c, e = _masks(cfg, src_p, data, pe.positions(pe.state_slice(start), data.obs), valid)
            f1 = float(ia.f1_score(jnp.asarray(c), jnp.asarray(e), 0, jnp.asarray(valid)))
            best["extra"]["candidates"][f"s{start}"] = round(f1, 4)
            if f1 > best["f1"]:
                best.update(f1=f1, name=f"s{start}", perception=pe.state_slice(start))
    best["found"] = best["f1"] > eps
    return best


def _discover_pixels(cfg, s, src_p, data, key) -> dict:
    """The CMA-ES search of a CNN (Eqs. 1, 4), the learned objects masked. A
    remnant found (``remnant_retries``) is masked as well and the search runs
    again on a fresh key."""
    dconf = cfg.discovery_primitive if src_p.abstract else cfg.discovery_object
    # Every learned object is masked, the source among them: locate each once.
    masked = [o.perception for o in s.objects]
    owners = [o.name for o in s.objects]
    labels = list(owners)
    pos = [pe.positions(p, data.obs) for p in masked]
    source = jnp.asarray(data.actions) if src_p.abstract else jnp.asarray(pos[s.source - 1])
    valid, rims = rollouts.valid_steps(data.done), []
    for attempt in range(cfg.remnant_retries + 1):
        k = key if attempt == 0 else jax.random.fold_in(key, attempt)
        res, p = disc.discover_masked(data.obs, source, dconf, k, tuple(masked), done=jnp.asarray(data.done),
                                      mask_size=cfg.mask_size, masked_positions=pos)
        found, extra = bool(res.found), {"generations": int(res.best_loss.shape[0]), "loss": float(res.loss)}
        if found and dconf.min_foreground > 0:
            # The box that would be painted over as the object must hold some of
            # it: a hollow sprite (the pusher's gripper) has no foreground at its centre.
            half = tuple(max((int(m) - 1) // 2, 1) for m in cfg.mask_size)
            on = disc.foreground_fraction(res.trajectory, data.obs, p.params["background"], valid, radius=half)
            extra["on_foreground"] = round(on, 4) if np.isfinite(on) else None
            if on < dconf.min_foreground:  # NaN (a readout that never moves) is not judged
                found = False
                extra["off_object"] = True
        tar = None
        if found and dconf.min_moves > 0:
            # A readout that rests and moves a handful of times can score a
            # high F1 on those few events: no object found by its motion. It
            # is judged as the loop would see it (its readout matched to its
            # appearance), not as the CNN's raw output.
            tar = pe.positions(p, data.obs)
            extra["moves"] = disc.moving_steps(tar, valid)
            if extra["moves"] < dconf.min_moves:
                found, extra["still"] = False, True
        if not (found and masked):
            break
        # A mask smaller than its object leaves rims of it in the frame, and
        # those move as the object does: an extractor that stays inside a
        # learned object's mask box is that object again, not a new one.
        tar = pe.positions(p, data.obs) if tar is None else tar
        inside = remnant_fraction(tar, pos, cfg.mask_size, valid)
        extra["inside_mask"] = {n: round(float(f), 4) for n, f in zip(labels, inside)}
        if inside.max() <= 0.5:
            break
        found, extra["remnant_of"] = False, owners[int(np.argmax(inside))]
        if attempt == cfg.remnant_retries:
            break
        rims.append({"of": extra["remnant_of"], "f1": round(float(res.f1), 4)})
        masked, owners, pos = masked + [p], owners + [extra["remnant_of"]], pos + [tar]
        labels.append(f"{extra['remnant_of']} remnant {len(rims)}")
    if rims:
        extra["remnants_masked"] = rims
    return {"found": found, "f1": float(res.f1), "eps_f1": dconf.eps_f1, "name": f"obj{len(s.objects) + 1}",
            "perception": p, "extra": extra,
            "curves": {"best_loss": res.best_loss, "best_f1": res.best_f1, "mean_loss": res.mean_loss}}


def remnant_fraction(tar: np.ndarray, masked: list[np.ndarray], mask_size: tuple, valid: np.ndarray) -> np.ndarray:
    """float[M]: the fraction of valid frames in which ``tar`` [T, 2] lies
    inside the mask box (``mask_size`` (h, w) px, 1 px of tracking slack each
    side) of each of the M learned objects' positions ``masked`` [T, 2]."""
    tar, valid = np.asarray(tar, np.float64), np.asarray(valid, bool)
    half = np.asarray(mask_size, np.float64) / 2.0 + 1.0
    n = max(int(valid.sum()), 1)
    return np.asarray([float((np.all(np.abs(tar - np.asarray(m, np.float64)) <= half, axis=1) & valid).sum()) / n
                       for m in masked])


def _state_slices(s: LoopState) -> list[int]:
    return list(range(0, int(np.shape(s.data[0].obs)[1]) - 1, 2))


def _masks(cfg, src_p, data, tar, valid):
    """Changepoints of the target and the source's eligible times, bool[T]."""
    c = ia.track_changes(tar, valid, cfg.direction_threshold)
    if src_p.abstract:
        return c, ia.eligible_times(valid, actions=data.actions)
    return c, ia.eligible_times(valid, tar, source=pe.positions(src_p, data.obs), eps_prox=cfg.eps_prox)


def propose(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """Sec. III.B: hypotheses (Eq. 5) of what the source does to the candidate."""
    cfg, out, cand = ctx.config, Events(), s.candidate
    src_name, src_p = s.sources()[s.source]
    data = rollouts.concatenate(s.data)
    valid = rollouts.valid_steps(data.done)
    tar = pe.positions(cand.perception, data.obs)
    c, e = _masks(cfg, src_p, data, tar, valid)
    jump_max = (cfg.discovery_primitive if src_p.abstract else cfg.discovery_object).jump_max
    motion, step = ia.motion_mask(tar, valid, jump_max, cfg.jump_speed_factor)
    e = e & motion
    if cfg.null_tol > 0 and not src_p.abstract:
        e = e & (step >= cfg.null_tol)
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    pconf = cfg.proposal_for(s.hierarchy.depth + 1)
    hyps = prop.propose(None, tar, c, e, pconf, seed, valid=motion,
                        actions=data.actions if src_p.abstract else None)
    if cfg.null_tol > 0 and not src_p.abstract and hyps.num:
        hyps = prop.drop_null(hyps, cfg.null_tol)
    left, group = _record_left(cfg, s), prop.unconfirmed(hyps)
    # A group of interactions too small to be a hypothesis yet, growing at
    # the rate seen so far, becomes one within the record budget: its option
    # would otherwise be missing from this level for good.
    pending = (left > 0 and group > 0
               and prop.projected_count(group, len(data), left) >= pconf.min_count)
    out.log("proposal", source=src_name, target=cand.name, num=hyps.num, means=_rounded(hyps.means, 3),
            eps=_rounded(hyps.eps, 3), counts=np.asarray(hyps.counts).tolist(), reason=hyps.reason,
            diagnostics=dict(hyps.diagnostics))
    out.say(f"proposal {src_name} -> {cand.name}: {hyps.num} hypotheses "
            + (str(_rounded(hyps.means, 2)) if hyps.num else f"({hyps.reason})"))
    if pending:
        return _record_more(ctx, s, out, f"{group} interactions of {src_name} with {cand.name} in a group under "
                            f"min_count={pconf.min_count} would reach it within the {left} frames left")
    if hyps.num:
        return dataclasses.replace(s, candidate=dataclasses.replace(cand, hypotheses=hyps)), out
    out.log("abandon", source=src_name, target=cand.name, why=f"no hypotheses: {hyps.reason}")
    return _next_source(ctx, s, out, "no hypotheses")


def propose_reward(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """Sec. IV.A: is the proximity of the newest object to another object
    correlated with changepoints of the extrinsic reward? Of the pairs with a
    hypothesis the one with the highest F1 (Eq. 3) is the reward candidate:
    an object near the newest one all the time (the gripper pushing the
    block) is proximate at reward changes too, but not what they are about."""
    cfg, out = ctx.config, Events()
    data = rollouts.concatenate(s.data)
    s = dataclasses.replace(s, reward_data=len(s.data))
    newest = s.objects[-1]
    # Each object located once (from pixels a CNN pass over all of D): the
    # partner search masks the learned objects, and their positions are
    # those the proposal reads.
    tracks: dict[str, np.ndarray] = {}

    def track(name: str, p: pe.Perception) -> np.ndarray:
        if name not in tracks:
            tracks[name] = pe.positions(p, data.obs)
        return tracks[name]

    a = track(newest.name, newest.perception)
    partners = _reward_partners(ctx, s)
    if cfg.perception == "pixels" and cfg.discovery_reward is not None:
        partners += _search_reward_partner(ctx, s, data, key, out, track)
    best = None
    for name, p in partners:
        h = prop.propose_reward(a, track(name, p), data.reward, cfg.reward_proposal, data.done)
        diag = dict(h.diagnostics)
        out.log("reward_proposal", source=newest.name, target=name, num=h.num,
                means=_rounded(h.means, 3), reason=h.reason, diagnostics=diag)
        out.say(f"reward proposal {newest.name} near {name}: {h.num} hypotheses "
                + (str(_rounded(h.means, 2)) if h.num else f"({h.reason})"))
        if h.num and (best is None or diag["f1"] > best[2]):
            best = (name, p, diag["f1"], h)
    if best is None:
        out.log("abandon", source=newest.name, target="reward",
                why="no object's proximity is correlated with reward changepoints")
        return _sources_exhausted(ctx, s, out, "no reward hypothesis")
    name, p, f1, h = best
    return dataclasses.replace(s, candidate=Candidate("reward", newest.name, "reward", float(f1), p, name, h)), out


def _search_reward_partner(ctx: Context, s: LoopState, data: Any, key: jax.Array, out: Events,
                           track: Callable[[str, pe.Perception], np.ndarray]) -> list[tuple[str, pe.Perception]]:
    """Pixels: the CMA-ES search for an object whose proximity to the newest
    object coincides with the extrinsic reward's changepoints (the learned
    objects masked, located by ``track(name, perception)``); ``[(name,
    perception)]`` when Eq. (4)'s test passes, else []. The object is a
    partner of the reward object only: no level controls it."""
    cfg, t0 = ctx.config, time.perf_counter()
    changes = prop.reward_changepoints(np.asarray(data.reward, np.float64), np.asarray(data.done))
    name = f"obj{len(s.objects) + 1}"
    if not changes.any():
        out.log("reward_partner_discovery", source=s.objects[-1].name, found=False,
                why="the extrinsic reward never changes in D")
        return []
    dconf = dataclasses.replace(cfg.discovery_reward, eps_prox=cfg.reward_proposal.eps_prox)
    masked = tuple(o.perception for o in s.objects)
    pos = [track(o.name, o.perception) for o in s.objects]
    res, p = disc.discover_masked(data.obs, jnp.asarray(pos[-1]), dconf, key, masked, done=jnp.asarray(data.done),
                                  mask_size=cfg.mask_size, masked_positions=pos, changes=changes)
    found, f1 = bool(res.found), float(res.f1)
    out.curve("reward_partner_discovery", best_loss=res.best_loss, best_f1=res.best_f1, mean_loss=res.mean_loss)
    out.log("reward_partner_discovery", source=s.objects[-1].name, target=name, masked=[o.name for o in s.objects],
            changes=int(changes.sum()), f1=f1, eps_f1=dconf.eps_f1, found=found,
            generations=int(res.best_loss.shape[0]), wall_s=round(time.perf_counter() - t0, 2))
    out.say(f"reward partner discovery near {s.objects[-1].name}: F1 {f1:.3f} vs eps_F1 {dconf.eps_f1:.3f} -> "
            + (f"object {name}" if found else "none (Eq. 4)"))
    return [(name, p)] if found else []


def _reward_partners(ctx: Context, s: LoopState) -> list[tuple[str, pe.Perception]]:
    """Objects the newest may be brought to. Perfect perception: every other
    slice of the state (a resting object, e.g. the pusher's target, is never
    discovered by motion); pixels: the other learned objects."""
    if ctx.config.perception == "state":
        return [(f"s{i}", pe.state_slice(i)) for i in _state_slices(s) if i != s.objects[-1].perception.start]
    return [(o.name, o.perception) for o in s.objects[:-1]]


def _wants_reward_stage(ctx: Context, s: LoopState) -> bool:
    """The reward object is tried once per D, when discovery found no new
    physical object and the newest object has a partner; never on top of a
    reward level."""
    return (ctx.config.reward_evaluation is not None and bool(s.objects)
            and not (s.levels and s.levels[-1].kind == "reward")
            and s.reward_data != len(s.data) and len(_reward_partners(ctx, s)) > 0)


def evaluate(ctx: Context, s: LoopState, key: jax.Array) -> tuple[LoopState, Events]:
    """Sec. III.C: learn an option set over the source's controller, one option
    per hypothesis (Eq. 6), and test it against random options (Eq. 8)."""
    cfg, out, t0, cand = ctx.config, Events(), time.perf_counter(), s.candidate
    reward = cand.kind == "reward"
    name = "evaluate_reward" if reward else f"evaluate_{cand.name}"
    if reward:
        sub, src_p, econf = s.hierarchy, s.objects[-1].perception, cfg.reward_evaluation
    else:
        # By name: a level learned again under a reward level (relearn_below)
        # is not at the BFS position the loop has moved on to.
        src_p = dict(s.sources()).get(cand.source)
        sub = _controller(ctx, s, cand.source) if src_p is not None else None
        # discover skips sources off the chain; a candidate built by hand, or
        # one in a checkpoint written before that, still meets this guard.
        if sub is None:
            why = f"no option set controls {cand.source}, so its options cannot be actions"
        elif why := _off_chain(s, sub, cand.source):
            why += "; not evaluated"
        if why:
            out.log("abandon", source=cand.source, target=cand.name, why=why)
            return _next_source(ctx, s, out, "source not controlled" if sub is None else "not addable to the chain")
        econf = cfg.evaluation_for(sub.depth + 1)
    level = sub.depth + 1
    s = dataclasses.replace(s, iterations=s.iterations + 1)
    warm = s.warm if reward and s.relearns and cfg.relearn_from != "scratch" else None
    if reward and s.relearns:
        econf = econf.scaled(_relearn_factor(cfg, s.relearns, warm is not None))
    res = ev.learn_option_set(key, ctx.env, ctx.env_params, sub, src_p, cand.perception, cand.hypotheses, econf,
                              init_params=warm)
    if reward:
        s = dataclasses.replace(s, warm=None if res.trained is None else res.trained.params)
    frames, causal = int(res.frames), res.causal
    out.curve("evaluation", **res.metrics)
    confirmed = bool(np.asarray(causal.confirmed))
    s = s.charge(name, frames)
    target = {"target": "reward", "partner": cand.partner, "warm_start": warm is not None} if reward else {
        "target": cand.name}
    # PPO reached its stop_return before its budget: the frames it did use.
    stopped_at = int(res.train_frames) if np.asarray(res.metrics.get("stopped", False)).any() else None
    if stopped_at is not None:
        target["train_stopped_at"] = stopped_at
    out.log("evaluation", source=cand.source, **target, level=level, frames=frames,
            learned=np.asarray(causal.learned).tolist(), random=np.asarray(causal.random).tolist(),
            diff=np.asarray(causal.diff).tolist(), passed=np.asarray(causal.passed).tolist(), confirmed=confirmed,
            **({} if reward else {"policy_classes": [dict(r) for r in res.ladder],
                                  "purity": res.summary()["purity"]}),
            **({"seed_scores": _rounded(res.seed_scores, 5), "seed_kept": res.seed_kept, "seed_won": res.seed_won}
               if res.seed_scores else {}),
            wall_s=round(time.perf_counter() - t0, 2))
    near = f" (near {cand.partner})" if reward else ""
    if res.seed_won:
        out.say(f"evaluation {cand.source} -> {target['target']}: {len(res.seed_scores)} PPO runs raced to the stop "
                f"return; run {res.seed_kept} passed first (at update {int(res.seed_scores[res.seed_kept])}) and is kept")
    elif res.seed_scores:
        out.say(f"evaluation {cand.source} -> {target['target']}: {len(res.seed_scores)} PPO runs score "
                f"{_rounded(res.seed_scores, 4)} on the selection episodes; run {res.seed_kept} kept")
    if stopped_at is not None:
        windows = "" if econf.ppo.stop_windows == 1 else f", {econf.ppo.stop_windows} windows in a row"
        out.say(f"evaluation {cand.source} -> {target['target']}: PPO reached its stop return "
                f"({econf.ppo.stop_return} over {econf.ppo.stop_episodes} episodes{windows}) after {stopped_at} frames")
    out.say(f"evaluation {cand.source} -> {target['target']}{near}: diff "
            f"{_rounded(causal.diff, 4 if reward else 3)} -> "
            f"{'confirmed' if confirmed else 'rejected'} (Eq. 8), {frames} frames")
    if not confirmed:
        out.log("abandon", source=cand.source, target=target["target"], why="causal test failed (Eq. 8)")
        if reward:
            s = _improve_reward(ctx, s, out, cand, None, "failed the causal test (Eq. 8)")
            if s.candidate is None and not s.finished:
                s, out = _sources_exhausted(ctx, s, out, "reward option set failed the causal test")
        elif s.pending is not None:
            # The level below a reward level, learned again, failed: back to H as it was.
            why = f"{cand.name}'s options learned again failed the causal test"
            s = _end_on_kept(cfg, s, out, why)
            if not s.finished:
                s, out = _sources_exhausted(ctx, s, out, why)
        else:
            s, out = _next_source(ctx, s, out, "causal test failed")
    else:
        if not reward:
            s = dataclasses.replace(s, below=cand, objects=s.objects + (
                LearnedObject(cand.name, cand.source, level, cand.f1, cand.perception),))
        lvl = Level(cand.name, cand.source, cand.partner if reward else cand.name, cand.kind)
        s = _add_level(ctx, s, out, res, lvl, key, cand)
    if not s.finished and s.iterations >= cfg.max_iterations:
        s = finish(_restore_kept(s, out), out, f"iteration limit ({cfg.max_iterations} evaluations) reached")
    return s, out


def _controller(ctx: Context, s: LoopState, src_name: str) -> hi.Hierarchy | None:
    """The levels an option set over ``src_name`` acts through: every level up
    to the one that controls the source (None: no level controls it)."""
    if src_name == "actions":
        return hi.hierarchy(ctx.env.num_actions)
    for i, lvl in enumerate(s.levels):
        if lvl.target == src_name:
            return hi.hierarchy(ctx.env.num_actions, tuple(s.hierarchy.levels[: i + 1]))
    return None


def _off_chain(s: LoopState, sub: hi.Hierarchy, src_name: str) -> str:
    """Why an option set over ``src_name`` (acting through ``sub``) cannot
    join H, a chain: its level is not the next one; "" when it can."""
    if sub.depth == s.hierarchy.depth:
        return ""
    return (f"the hierarchy is a chain of depth {s.hierarchy.depth}: an option set over {src_name} "
            f"(level {sub.depth + 1}) cannot join it")


def _add_level(ctx: Context, s: LoopState, out: Events, res: Any, lvl: Level, key: jax.Array,
               cand: Candidate) -> LoopState:
    """Put the confirmed option set on top of H and decide (``stop_rule``):
    stop on high extrinsic reward, else record data with the new options."""
    cfg = ctx.config
    oset = dataclasses.replace(res.option_set, name=lvl.name)
    s = dataclasses.replace(s, hierarchy=s.hierarchy.add(oset), levels=s.levels + (lvl,), candidate=None)
    if lvl.kind == "reward" and lvl.target not in {o.name for o in s.partners}:
        s = dataclasses.replace(s, partners=s.partners + (
            LearnedObject(lvl.target, cand.source, s.hierarchy.depth, cand.f1, cand.perception),))
    if cfg.stop_rule == "evaluation":
        keep = np.asarray(res.causal.passed)
        ext, steps = np.asarray(res.extrinsic_learned)[keep], np.asarray(res.steps_learned)[keep]
        sc = ext / np.maximum(steps, 1.0) * cfg.score_steps
        bound = reward_lower_bound(ext, steps, cfg.stop_z) * cfg.score_steps
        score_frames = 0
    else:
        sc, per_option, score_frames = _score(ctx, s.hierarchy, jax.random.fold_in(key, 1))
        bound, episodes = sc, int(per_option[np.argmax(sc)])
        s = s.charge("score", score_frames)
    best, best_bound = float(sc.max()), float(np.max(bound))
    s = dataclasses.replace(s, curve=s.curve + ((s.frames, best),))
    level = s.hierarchy.depth
    out.log("added", object=lvl.name, kind=lvl.kind, level=level, num_options=oset.num_options,
            extrinsic_per_option=_rounded(sc, 4), best=best, threshold=cfg.reward_threshold,
            score_frames=score_frames,
            **({"score_episodes": episodes, "score_episodes_per_option": per_option.tolist()}
               if cfg.stop_rule == "score" else {}),
            stop_rule=cfg.stop_rule, lower_bound_per_option=_rounded(bound, 4), random_score=s.random_score)
    out.say(f"added level {level} ({lvl.name}, {oset.num_options} options); extrinsic score per option "
            f"{_rounded(sc, 2)} (lower bound {_rounded(bound, 2)}) vs threshold {cfg.reward_threshold}")
    stop = _clears(cfg, s, best_bound)
    if best_bound >= cfg.reward_threshold and not stop:
        out.say(f"not stopping: {best_bound:.3f} is below random play's {s.random_score:.3f}")
    what = ("earns extrinsic" if cfg.stop_rule == "score" else "earns extrinsic (lower bound)") + f" {best_bound:.3f}"
    if stop and cfg.stop_rule == "evaluation" and cfg.stop_confirm:
        s, stop, held = _confirm_stop(ctx, s, out, lvl, int(np.argmax(bound)), jax.random.fold_in(key, 2))
        what = f"earns extrinsic {held:.3f} held alone (lower bound {best_bound:.3f})"
    if stop:
        return finish(s, out, f"option of {lvl.name} {what} >= {cfg.reward_threshold}", True)
    if lvl.kind == "reward":
        # Nothing joins the chain above a reward level, so data recorded
        # with it could change no later decision: learn it again or stop.
        return _improve_reward(ctx, s, out, cand, best_bound, f"scores {best_bound:.3f} < {cfg.reward_threshold}",
                               episodes if cfg.stop_rule == "score" else 0)
    if s.pending is not None:
        # Learned again for the reward level waiting above it: its hypothesis
        # does not depend on which options below recorded the data.
        return dataclasses.replace(s, candidate=s.pending, pending=None)
    return dataclasses.replace(s, needs_data=True, recorded=0)


def _clears(cfg: Any, s: LoopState, score: float) -> bool:
    """Whether an option's score stops the loop: "high task reward" is the
    threshold and also more than random play earns (a threshold set in one
    game's units, the clone's blocks, can sit below random play's score in
    another's, ALE's points)."""
    return score >= cfg.reward_threshold and score >= s.random_score


def _confirm_stop(ctx: Context, s: LoopState, out: Events, lvl: Level, option: int,
                  key: jax.Array) -> tuple[LoopState, bool, float]:
    """``stop_confirm``: hold top ``option`` alone for ``score_envs`` episodes
    of ``score_steps`` steps (frames charged as ``"score"``) and stop only if
    its mean return reaches the threshold and random play's score. Returns the
    state, whether to stop and that mean return (per ``score_steps`` steps).

    The causal test switches the active option every few steps, and a point
    (a brick broken) is credited to whichever option is active when it comes,
    many steps after the paddle touched the ball, so a paddle option that
    never hits the ball alone can clear the bound (RESULTS.md, ALE)."""
    cfg = ctx.config
    h = s.hierarchy
    if h.levels[-1].num_options > 1:
        h = _top_options(h, [option])
    ret, per_option, frames = _score(ctx, h, key)
    episodes = int(per_option[0])
    s = s.charge("score", frames)
    held = float(ret[0])
    ok = _clears(cfg, s, held)
    out.log("stop_confirm", object=lvl.name, option=option, held_score=held, episodes=episodes, frames=frames,
            threshold=cfg.reward_threshold, random_score=s.random_score, stop=ok)
    if not ok:
        out.say(f"not stopping: option {option} of {lvl.name} held alone for {episodes} episodes earns "
                f"{held:.3f} (threshold {cfg.reward_threshold}, random play {s.random_score:.3f})")
    return s, ok, held


def _improve_reward(ctx: Context, s: LoopState, out: Events, cand: Candidate, score: float | None,
                    why: str, episodes: int = 0) -> LoopState:
    """A reward level that is not good enough (``score`` None: it failed
    Eq. 8 and is not on H; else it is H's top level and scored ``score``).
    Alg. 1 may improve a level while the loop runs: learn it again (from
    scratch, or on from the last try, scored on ``episodes``:
    ``relearn_from``) with ``relearn_scale`` times the budget of the last
    try, up to ``max_relearns`` times, keeping the best-scoring level; then
    learn the object level it chooses among again (``relearn_below`` times) and the
    reward level over that; then stop on the best (candidate None and not
    finished: no reward level was ever confirmed, the caller goes on)."""
    cfg, kept = ctx.config, s.kept
    if score is not None:
        if not kept or kept[0] is None or score > kept[0]:
            kept = (float(score), s.hierarchy, s.levels, s.objects)
        s = _without_top(s)
    s = dataclasses.replace(s, candidate=None, kept=kept)
    if s.relearns < cfg.max_relearns:
        on = s.warm is not None and (cfg.relearn_from == "last" or (
            cfg.relearn_from == "near" and score is not None and episodes > 0
            and float(success_upper_bound(score * episodes, episodes, cfg.stop_z)) >= cfg.reward_threshold))
        if not on:
            s = dataclasses.replace(s, warm=None)
        factor = _relearn_factor(cfg, s.relearns + 1, on)
        out.log("relearn", target="reward", attempt=s.relearns + 1, max_relearns=cfg.max_relearns,
                budget_factor=factor, start="last" if on else "scratch", why=why,
                kept_score=kept[0] if kept else None)
        out.say(f"the reward level {why}: {'training its last try further' if on else 'learning it again'} with "
                f"{factor:g}x the budget ({s.relearns + 1} of {cfg.max_relearns})")
        return dataclasses.replace(s, candidate=cand, relearns=s.relearns + 1)
    below = s.below
    if (s.below_relearns < cfg.relearn_below and below is not None and s.levels
            and s.levels[-1].name == below.name == cand.source):
        # The reward level's ceiling is set by the options it chooses among:
        # learn that level again (a fresh key: the stage index) and the
        # reward level over it.
        out.log("relearn_below", target=below.name, attempt=s.below_relearns + 1, relearn_below=cfg.relearn_below,
                why=why, kept_score=kept[0] if kept else None)
        out.say(f"the reward level {why} after {s.relearns + 1} tries: learning {below.name}'s options again "
                f"({s.below_relearns + 1} of {cfg.relearn_below}), then the reward level over them")
        # No reward level confirmed yet: H as it is now is kept (score None),
        # to go back to should nothing over the new level be confirmed either.
        kept = kept or (None, s.hierarchy, s.levels, s.objects)
        return dataclasses.replace(
            _without_top(s), objects=tuple(o for o in s.objects if o.name != below.name),
            candidate=below, pending=cand, relearns=0, below_relearns=s.below_relearns + 1, kept=kept)
    if not kept:
        return s
    return _end_on_kept(cfg, s, out, "no level can be added above it")


def _relearn_factor(cfg: Any, attempt: int, warm: bool) -> float:
    """The training budget of re-learn ``attempt`` (1, 2, ...) of the reward
    level, in units of the first try's: a near miss trained further
    (``relearn_from="near"``) keeps its own, any other ``relearn_scale``
    to the power ``attempt``."""
    return 1.0 if warm and cfg.relearn_from == "near" else float(cfg.relearn_scale ** attempt)


def _without_top(s: LoopState) -> LoopState:
    """H and its level records without the top level."""
    return dataclasses.replace(s, hierarchy=hi.hierarchy(s.hierarchy.num_primitives, tuple(s.hierarchy.levels[:-1])),
                               levels=s.levels[:-1])


def _end_on_kept(cfg: Any, s: LoopState, out: Events, why: str) -> LoopState:
    """Put the kept level back on H and finish on its score; if no reward
    level was ever confirmed (score None), put H back and leave the loop
    unfinished: the caller goes on."""
    best = s.kept[0]
    s = _restore_kept(s, out)
    if best is None:
        return s
    return finish(s, out, f"the best reward level scores {best:.3f} < {cfg.reward_threshold} and {why}")


def _restore_kept(s: LoopState, out: Events) -> LoopState:
    """Put the kept best reward level back on top of H (no-op without one)."""
    if not s.kept:
        return s
    score, h, levels, *objects = s.kept  # checkpoints written before relearn_below hold no objects
    out.log("kept", object=levels[-1].name, score=score, relearns=s.relearns)
    curve = s.curve if score is None else s.curve + ((s.frames, score),)
    return dataclasses.replace(s, hierarchy=h, levels=levels, objects=objects[0] if objects else s.objects, kept=(),
                               candidate=None, pending=None, curve=curve)


def _score(ctx: Context, h: hi.Hierarchy, key: jax.Array) -> tuple[np.ndarray, np.ndarray, int]:
    """Each top option's mean extrinsic return (float64[num_top]), the
    episodes it was scored on (int64[num_top]) and the frames used: in
    rounds of ``score_batch`` episodes, an option leaves the rounds once its
    upper bound is below the threshold (a decision its remaining episodes
    could only reverse with probability < ``norm.sf(stop_z)``) and the rest
    go on to ``score_envs``; then, if the best mean reaches the threshold,
    the options still in get ``score_confirm`` episodes more. An option
    that has left costs no more frames where the top level's heads can be
    scored apart (an ``OptionSetPolicy``; else every option keeps running,
    its episodes unread)."""
    cfg = ctx.config
    batch = cfg.score_batch or cfg.score_envs
    k = h.num_top
    sliceable = bool(h.levels) and isinstance(h.levels[-1].policy, OptionSetPolicy)
    total, n, alive = np.zeros(k), np.zeros(k, np.int64), np.ones(k, bool)
    r, want, frames = 0, cfg.score_envs, 0
    while alive.any() and (done := int(n[alive].max())) < want:
        m = min(batch, want - done)
        run = alive if sliceable else np.ones(k, bool)  # the options that play this round
        # Round 0 uses the key itself: with score_batch 0 the episodes are those of one call, as before.
        ret = np.asarray(rollouts.score_options(ctx.env, ctx.env_params, key if r == 0 else jax.random.fold_in(key, r),
                                                h if run.all() else _top_options(h, run), m, cfg.score_steps,
                                                greedy=cfg.score_greedy), np.float64)
        frames += int(run.sum()) * m * cfg.score_steps
        total[alive] += ret[alive[run]] * m
        n[alive] += m
        r += 1
        alive &= ~((n < want) & (reward_upper_bound(total, n, cfg.stop_z) < cfg.reward_threshold))
        if done + m == cfg.score_envs and cfg.score_confirm and np.max(total / n) >= cfg.reward_threshold:
            want = cfg.score_envs + cfg.score_confirm
    return total / n, n, frames


def _top_options(h: hi.Hierarchy, keep: Any) -> hi.Hierarchy:
    """``h`` with only the top options ``keep`` (bool[num_top] or indices;
    its top level's policy an ``OptionSetPolicy``, :func:`hierarchy.subset`)."""
    return hi.hierarchy(h.num_primitives, tuple(h.levels[:-1]) + (hi.subset(h.levels[-1], keep),))


def _next_source(ctx: Context, s: LoopState, out: Events, why: str) -> tuple[LoopState, Events]:
    """Decided on the candidate: move on to the next source in BFS order; after
    the last, the reward object (physical objects first: Sec. III.D) or a retry."""
    s = dataclasses.replace(s, source=s.source + 1, candidate=None)
    if s.source < len(s.sources()) or _wants_reward_stage(ctx, s):
        return s, out
    return _sources_exhausted(ctx, s, out, why)


def _sources_exhausted(ctx: Context, s: LoopState, out: Events, why: str) -> tuple[LoopState, Events]:
    """Every source tried since the last addition without a new object: more
    data can turn a failed discovery or hypothesis around, so record with the
    current options and go round again (``max_retries`` times), or stop."""
    cfg = ctx.config
    if _record_left(cfg, s) > 0:
        return _record_more(ctx, s, out, f"every source tried without a new object ({why})")
    out.log("sources_exhausted", why=why, objects=[o.name for o in s.objects], retries=s.retries,
            max_retries=cfg.max_retries)
    if s.retries < cfg.max_retries:
        out.say(f"every source tried without a new object: recording more data (retry {s.retries + 1} of "
                f"{cfg.max_retries})")
        return dataclasses.replace(s, retries=s.retries + 1, needs_data=True, recorded=0), out
    return finish(s, out, "no source yields a new confirmed object (all sources tried after the last addition)"), out


def finish(s: LoopState, out: Events, reason: str, success: bool = False) -> LoopState:
    out.log("finished", reason=reason, success=success, frames=s.frames)
    out.say(f"finished: {reason} ({s.frames} frames)")
    return dataclasses.replace(s, finished=True, reason=reason, success=success)


def _rounded(x: Any, digits: int) -> Any:
    """``x`` as nested lists of floats rounded to ``digits`` (in float64, so a
    float32 0.352 prints as 0.352, not 0.35199999809265137)."""
    return np.round(np.asarray(x, np.float64), digits).tolist()


def reward_upper_bound(total: Any, n: Any, z: float) -> np.ndarray:
    """One-sided upper confidence bound on a mean return per episode, treating
    the summed return as a Poisson count (Garwood's exact bound:
    ``chi2.ppf(1 - a, 2 (c + 1)) / 2 / n`` with ``a = norm.sf(z)`` and ``c``
    the positive part of ``total``; float64 like ``total``). Zero successes in
    8 episodes bound the success rate at 0.37 (z = 1.645)."""
    from scipy import stats

    c = np.maximum(np.asarray(total, np.float64), 0.0)
    return stats.chi2.ppf(stats.norm.cdf(z), 2.0 * (c + 1.0)) / 2.0 / np.maximum(np.asarray(n, np.float64), 1.0)


def success_upper_bound(successes: Any, n: Any, z: float) -> np.ndarray:
    """One-sided upper confidence bound on a success rate from ``successes``
    of ``n`` episodes (returns in [0, 1]): Clopper and Pearson's exact
    ``beta.ppf(1 - a, c + 1, n - c)`` with ``a = norm.sf(z)`` (1 where
    ``c >= n``; float64). 26 successes of 32 bound the rate at 0.915, 25 of
    32 at 0.893 (z = 1.645)."""
    from scipy import stats

    n = np.maximum(np.asarray(n, np.float64), 1.0)
    c = np.clip(np.rint(np.asarray(successes, np.float64)), 0.0, n)
    return np.where(c >= n, 1.0, stats.beta.ppf(stats.norm.cdf(z), c + 1.0, np.maximum(n - c, 1.0)))


def reward_lower_bound(total: Any, steps: Any, z: float) -> np.ndarray:
    """One-sided lower confidence bound on a reward rate per step, treating
    the summed reward as a Poisson count: ``max(n - z sqrt(n), 0) / steps``
    (float64[K] for ``total`` and ``steps`` float[K]; 0 where no step was
    seen). With z = 1.645 a true rate at the bound is overestimated in ~5% of
    draws (normal approximation; conservative for counts above ~10)."""
    n = np.maximum(np.asarray(total, np.float64), 0.0)
    steps = np.asarray(steps, np.float64)
    return np.where(steps > 0, np.maximum(n - z * np.sqrt(n), 0.0) / np.maximum(steps, 1.0), 0.0)
