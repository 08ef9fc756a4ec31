"""brax beside hypejax: the BraxEnv adapter, the jax-0.10 shim, the categorical distribution, brax PPO."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

pytest.importorskip("brax")  # the brax extra; CI installs it with the test extra

from brax.envs.wrappers import training  # noqa: E402

from envs import core  # noqa: E402
from envs.brax_env import BraxEnv, brax_name, register_brax  # noqa: E402
from hypejax import brax_compat  # noqa: E402


def _trees_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("name", ["Breakout-state", "Pusher"])
def test_jit_equals_no_jit_and_the_step_is_a_function_of_the_state(name):
    env = BraxEnv(name)
    s0 = env.reset(jax.random.PRNGKey(0))
    _trees_equal(s0, jax.jit(env.reset)(jax.random.PRNGKey(0)))
    s1 = env.step(s0, 3)
    _trees_equal(s1, jax.jit(env.step)(s0, 3))
    _trees_equal(s1, env.step(s0, 3))  # no hidden key: the same state and action, the same step
    assert not np.array_equal(s1.info["rng"], s0.info["rng"])  # the env's key moves on in the state
    # An int and a vector of scores (argmax) are the same action.
    _trees_equal(s1, env.step(s0, jax.nn.one_hot(3, env.action_size)))
    assert s1.obs.dtype == jnp.float32 and s1.obs.shape == (env.observation_size,)


def test_vmap_wrapper_equals_a_loop():
    env = BraxEnv("Breakout-state")
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    acts = jnp.asarray([0, 1, 2, 3])
    vm = training.VmapWrapper(env)
    batch = jax.jit(vm.step)(jax.jit(vm.reset)(keys), acts)
    for i in range(4):
        one = env.step(env.reset(keys[i]), acts[i])
        _trees_equal(jax.tree.map(lambda x: x[i], batch), one)


def test_pixels_are_scaled_floats():
    env = BraxEnv("Breakout")
    s = env.reset(jax.random.PRNGKey(0))
    assert env.observation_size == (84, 84) and s.obs.dtype == jnp.float32
    assert 0.0 <= float(s.obs.min()) and float(s.obs.max()) <= 1.0 and float(s.obs.max()) > 0.0


def test_under_brax_training_wrappers_time_limits_are_truncations_and_episodes_restart():
    env = training.wrap(BraxEnv("Pusher"), episode_length=5)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    first = state.obs
    step = jax.jit(env.step)
    for t in range(5):
        state = step(state, jnp.zeros(3, jnp.int32))
        assert state.obs.shape == (3, 6)
        if t < 4:
            assert not state.done.any() and not state.info["truncation"].any()
    # brax's time limit: done with truncation (what brax's PPO bootstraps on), then the first state again.
    assert state.done.all() and state.info["truncation"].all()
    np.testing.assert_array_equal(state.obs, first)


def test_breakout_termination_is_done_without_truncation():
    env = BraxEnv("Breakout-state", num_balls=1)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(2000):
        s = step(s, 0)  # the paddle never moves: the ball is lost
        if float(s.done):
            break
    assert float(s.done) == 1.0 and float(s.info["env_truncated"]) == 0.0


def test_every_env_is_registered_with_brax():
    from brax import envs as brax_envs

    names = register_brax()
    assert brax_name("Breakout-state") in names and names == register_brax()
    env = brax_envs.get_environment("hypejax_Pusher", sub_steps=2)
    assert isinstance(env, BraxEnv) and env.params.sub_steps == 2
    with pytest.raises(TypeError, match="registered env name"):
        BraxEnv(42)
    with pytest.raises(core.EnvError, match="VmapWrapper"):
        BraxEnv("Pusher").step(BraxEnv("Pusher").reset(jax.random.PRNGKey(0)), jnp.zeros((2, 5)))


# ------------------------------------------------------------------ the shim
def test_device_put_replicated_stacks_one_copy_per_device():
    devs = jax.local_devices()
    tree = {"a": jnp.arange(3.0), "b": (jnp.int32(7),)}
    out = brax_compat.device_put_replicated(tree, devs)
    assert out["a"].shape == (len(devs), 3) and out["b"][0].shape == (len(devs),)
    np.testing.assert_array_equal(out["a"][0], tree["a"])
    assert out["a"].sharding.mesh.axis_names == ("i",)
    with pytest.raises(ValueError, match="at least one device"):
        brax_compat.device_put_replicated(tree, [])


def test_patch_gives_jax_the_function_only_when_it_lacks_it(monkeypatch):
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)
    assert brax_compat.patch() is True and jax.device_put_replicated is brax_compat.device_put_replicated
    assert brax_compat.patch() is False  # already there: left alone


def test_categorical_matches_the_softmax():
    logits = jnp.asarray([[0.0, 1.0, 2.0], [3.0, -1.0, 0.5]])
    d = brax_compat.Categorical(logits)
    p = jax.nn.softmax(logits)
    np.testing.assert_allclose(d.log_prob(jnp.asarray([2, 0])), np.log(p[[0, 1], [2, 0]]), rtol=1e-6)
    np.testing.assert_allclose(d.entropy(), -(p * np.log(p)).sum(-1), rtol=1e-6)
    np.testing.assert_array_equal(d.mode(), [2, 0])
    np.testing.assert_allclose(d.kl_divergence(d), 0.0, atol=1e-7)
    draws = jax.vmap(lambda k: d.sample(k))(jax.random.split(jax.random.PRNGKey(0), 4000))
    np.testing.assert_allclose((draws[:, 0][:, None] == jnp.arange(3)).mean(0), p[0], atol=0.03)
    dist = brax_compat.CategoricalDistribution(3)
    assert dist.param_size == 3
    np.testing.assert_allclose(dist.log_prob(logits, jnp.asarray([2, 0])), d.log_prob(jnp.asarray([2, 0])))


# ------------------------------------------------------------ brax PPO on our API
@struct.dataclass
class _P:
    max_steps_in_episode: int = 1000


@struct.dataclass
class _S:
    pos: jax.Array
    time: jax.Array


class _Right(core.Environment):
    """Reward 1 for action 1, else 0: random play earns a third of the steps."""

    params_cls, state_cls, env_name = _P, _S, "Right"

    def __init__(self):
        super().__init__("state")

    def reset_env(self, key, params):
        return _S(jax.random.uniform(key, (), minval=-1, maxval=1), jnp.int32(0))

    def step_env(self, key, state, action, params):
        s = _S(state.pos + jnp.where(action == 1, 0.1, -0.1), state.time + 1)
        return s, jnp.where(action == 1, 1.0, 0.0), jnp.bool_(False), s.time >= params.max_steps_in_episode, {}

    def state_obs(self, state, params):
        return jnp.stack([state.pos, state.time / 100.0]).astype(jnp.float32)

    def state_space(self, params):
        return core.Box(-jnp.inf, jnp.inf, (2,), jnp.float32)

    @property
    def num_actions(self):
        return 3


def test_brax_ppo_trains_on_an_env_of_our_api():
    brax_compat.patch()
    from brax.training.agents.ppo import train as ppo

    log = []
    _, _, _ = ppo.train(BraxEnv(_Right()), num_timesteps=20_000, episode_length=50, num_envs=16, unroll_length=10,
                        batch_size=32, num_minibatches=4, num_updates_per_batch=2, learning_rate=3e-3,
                        entropy_cost=1e-2, discounting=0.9, num_evals=3, num_eval_envs=16,
                        normalize_observations=False, seed=0,
                        network_factory=brax_compat.make_discrete_ppo_networks,
                        progress_fn=lambda n, m: log.append(float(m["eval/episode_reward"])))
    # 50 steps: random play earns ~17, the optimum 50.
    assert log[0] < 30 and log[-1] > 45, log


# ------------------------------------------------ brax ARS as an option learner
def test_brax_ars_learner_needs_linear_policy_classes():
    from hypejax import evaluation as ev
    from hypejax.es_policy import ESConfig

    with pytest.raises(ValueError, match="brax-ars.*hidden=0"):
        ev.EvaluationConfig(learner="brax-ars")  # es.hidden defaults to an MLP
    with pytest.raises(ValueError, match="brax-ars.*hidden=0"):
        ev.EvaluationConfig(learner="brax-ars", es=ESConfig(hidden=0), es_ladder=(ev.PolicyClass(None, 4, 10),))
    with pytest.raises(TypeError, match="brax"):
        ev.EvaluationConfig(learner="brax-ars", es=ESConfig(hidden=0), brax={"step_size": 0.1})
    ev.EvaluationConfig(learner="brax-ars", es=ESConfig(hidden=0))
    ev.EvaluationConfig(learner="brax-es")  # ES and PPO learn MLP heads too


def test_brax_learner_arguments_are_checked_and_override_the_defaults():
    from hypejax import evaluation as ev

    with pytest.raises(ValueError, match="learner is 'es'"):
        ev.EvaluationConfig(learner="es", brax=(("population_size", 4),))
    with pytest.raises(ValueError, match="episode_length"):
        ev.EvaluationConfig(learner="brax-es", brax=(("episode_length", 10),))
    with pytest.raises(ValueError, match="normalize_observations"):
        ev.EvaluationConfig(learner="brax-ppo", brax=(("normalize_observations", True),))
    kw = ev.brax_arguments(ev.EvaluationConfig(learner="brax-ppo", brax=(("num_timesteps", 123),)))
    assert kw["num_timesteps"] == 123 and kw["num_envs"] == dict(ev.BRAX_DEFAULTS["brax-ppo"])["num_envs"]


@pytest.mark.parametrize("hidden", [0, 6])
def test_brax_es_and_ppo_policies_become_option_heads_with_the_same_logits(hidden):
    from hypejax import brax_compat
    from hypejax import evaluation as ev
    from hypejax.networks import ESOptionMLP

    layers = (hidden,) if hidden else ()
    obs = jax.random.normal(jax.random.key(1), (9, 7))
    for net in (brax_compat.make_discrete_es_networks(7, 5, hidden_layer_sizes=layers).policy_network,
                brax_compat.make_discrete_ppo_networks(7, 5, policy_hidden_layer_sizes=layers).policy_network):
        p = net.init(jax.random.key(0))
        want = net.apply(None, p, obs)
        head = ev._brax_head("es", p, hidden, 5)
        got, _ = ESOptionMLP(num_actions=5, hidden=hidden).apply(head, obs)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="layers"):
        ev._brax_head("ppo", p, 0 if hidden else 3, 5)


@pytest.mark.slow  # brax compiles once per option (2-3 minutes for 4 options on 2 cores)
@pytest.mark.parametrize("learner,hidden", [("brax-es", 0), ("brax-ppo", 16)])
def test_brax_es_and_ppo_learn_gripper_options_that_pass_the_causal_test(learner, hidden):
    import envs
    from hypejax import evaluation as ev
    from hypejax import hierarchy as H
    from hypejax import perception as pe
    from hypejax.es_policy import ESConfig
    from hypejax.proposal import make_hypotheses

    env, params = envs.make("Pusher")
    cfg = ev.EvaluationConfig(learner=learner, es=ESConfig(hidden=hidden, episode_length=50))
    hyps = make_hypotheses([[-3, 0], [3, 0], [0, -3], [0, 3]], 0.9)
    r = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                            pe.state_slice(0), hyps, cfg)
    assert int(np.asarray(r.causal.passed).sum()) >= 3, r.causal
    assert r.train_frames >= 4 * 20_000 and r.metrics["eval_return"].shape == (4, 2)


@pytest.mark.slow  # brax compiles its ARS once per option (about a minute each on 2 cores)
def test_brax_ars_learns_gripper_options_that_pass_the_causal_test():
    import envs
    from hypejax import evaluation as ev
    from hypejax import hierarchy as H
    from hypejax import perception as pe
    from hypejax.es_policy import ESConfig
    from hypejax.proposal import make_hypotheses

    env, params = envs.make("Pusher")
    cfg = ev.EvaluationConfig(learner="brax-ars", es=ESConfig(hidden=0, episode_length=50), eval_envs=4,
                              eval_steps=100)
    hyps = make_hypotheses([[-3, 0], [3, 0], [0, -3], [0, 3]], 0.9)
    r = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                            pe.state_slice(0), hyps, cfg)
    # Seed 0 (2026-12-16): 0.5 intrinsic reward per step on 3 of 4 options vs 0.10-0.18 random.
    assert int(np.asarray(r.causal.passed).sum()) >= 2, r.causal
    assert r.option_set is not None and r.train_frames >= 4 * 20_000
    assert r.metrics["eval_return"].shape == (4, 2)


def test_the_readme_brax_ppo_call_trains_on_breakout():
    # The README's one call, run as written except for a shorter budget.
    import pathlib
    import re

    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "ppo.train(BraxEnv(" in b]
    assert len(blocks) == 1, "README's brax PPO example not found"
    code = blocks[0].replace("num_timesteps=100_000", "num_timesteps=5_120")
    assert code != blocks[0]
    ns: dict = {}
    exec(code, ns)
    from envs.brax_env import BraxEnv

    env = BraxEnv("Breakout-state")
    state = env.reset(jax.random.key(0))
    action, _ = ns["make_policy"](ns["params"], deterministic=True)(state.obs[None], jax.random.key(1))
    assert action.shape == (1,) and 0 <= int(action[0]) < env.action_size
