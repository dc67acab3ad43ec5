"""Tests for `jaxsac.envs`: Pendulum against gymnasium, autoreset, action scaling, Brax backends."""

from __future__ import annotations

import functools
import inspect

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control import pendulum as gym_pendulum
from scipy import stats

import jaxsac.envs as envs
from _runs import constant_action_rollout
from _walk import walk
from jaxsac.envs import brax_env
from jaxsac.envs.base import AutoResetEnv, EnvState, RawEnv

# brax announces it is unmaintained and uses MuJoCo fields MJX has deprecated: noise here.
pytestmark = [
    pytest.mark.filterwarnings("ignore:Brax System:UserWarning"),
    pytest.mark.filterwarnings("ignore:Accessing:DeprecationWarning"),
]

PENDULUM_T = 200
N_EPISODES = 4
ROLLOUT_T = 2 * PENDULUM_T + 1  # crosses two autoresets


# ----------------------------------------------------------------------------- pendulum


@pytest.fixture(scope="module")
def pendulum():
    return envs.make("Pendulum-v1")


@pytest.fixture(scope="module")
def pendulum_step(pendulum):
    return jax.jit(jax.vmap(pendulum.step))


@pytest.fixture(scope="module")
def pendulum_rollout(pendulum):
    """Open-loop rollout of N_EPISODES envs over ROLLOUT_T steps, recording every state."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (N_EPISODES, ROLLOUT_T, 1)).astype(np.float32)

    @jax.jit
    def run(keys, actions):
        s0 = jax.vmap(pendulum.reset)(keys)

        def body(s, a):
            s, r = jax.vmap(pendulum.step)(s, a)
            return s, (r, s)

        _, (results, states) = jax.lax.scan(body, s0, jnp.swapaxes(actions, 0, 1))
        return s0, results, states

    keys = jax.random.split(jax.random.PRNGKey(42), N_EPISODES)
    s0, results, states = jax.device_get(run(keys, actions))
    return actions, s0, results, states


def _gym_pendulum():
    return gym.make("Pendulum-v1")


def _gym_episode(actions, seed):
    """Gymnasium episode from its own reset; returns pre-step states, obs, rewards, flags."""
    g = _gym_pendulum()
    g.reset(seed=seed)
    states, obs, rewards, terms, truncs = [], [], [], [], []
    for a in actions:
        states.append(np.array(g.unwrapped.state, np.float64))
        o, r, term, trunc, _ = g.step(2.0 * a)
        obs.append(o)
        rewards.append(r)
        terms.append(term)
        truncs.append(trunc)
        if term or trunc:
            break
    return tuple(np.asarray(x) for x in (states, obs, rewards, terms, truncs))


def test_pendulum_metadata(pendulum):
    assert envs.make("pendulum").observation_size == 3
    assert pendulum.name == "Pendulum-v1"
    assert pendulum.backend is None
    assert (pendulum.observation_size, pendulum.action_size) == (3, 1)
    assert pendulum.episode_length == 200 == _gym_pendulum().spec.max_episode_steps
    g = _gym_pendulum()
    np.testing.assert_array_equal(pendulum.action_low, g.action_space.low)
    np.testing.assert_array_equal(pendulum.action_high, g.action_space.high)
    assert pendulum.action_low.dtype == np.float32


def test_pendulum_matches_gymnasium_stepwise(pendulum_step):
    """Every transition of full gymnasium episodes, replayed from gymnasium's own state."""
    rng = np.random.default_rng(1)
    episodes = [rng.uniform(-1, 1, (PENDULUM_T, 1)) for _ in range(3)]
    episodes.append(np.ones((PENDULUM_T, 1)))  # spins up into the speed clip
    episodes.append(rng.uniform(-3, 3, (PENDULUM_T, 1)))  # out of range: both sides clip
    episodes = [a.astype(np.float32) for a in episodes]
    saw_speed_clip = False
    for seed, acts in enumerate(episodes):
        # Unclipped on purpose: gymnasium clips the torque itself.
        g_states, g_obs, g_rew, g_term, g_trunc = _gym_episode(acts, seed)
        assert len(g_obs) == PENDULUM_T
        state = EnvState(
            inner=jnp.asarray(g_states, jnp.float32),
            obs=jnp.zeros((PENDULUM_T, 3), jnp.float32),
            step_count=jnp.arange(PENDULUM_T, dtype=jnp.int32),
            episode_return=jnp.zeros(PENDULUM_T, jnp.float32),
            key=jax.random.split(jax.random.PRNGKey(seed), PENDULUM_T),
        )
        _, r = pendulum_step(state, jnp.asarray(acts))
        np.testing.assert_allclose(r.next_obs, g_obs, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(r.reward, g_rew, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(r.terminated, g_term.astype(np.float32))
        np.testing.assert_array_equal(r.truncated, g_trunc.astype(np.float32))
        assert r.truncated[-1] == 1 and r.terminated[-1] == 0 and r.done[-1] == 1
        assert r.done[:-1].sum() == 0
        saw_speed_clip |= bool(np.any(np.abs(g_obs[:, 2]) == 8.0))
    assert saw_speed_clip


def test_pendulum_matches_gymnasium_open_loop(pendulum_rollout):
    """Whole episodes run independently in both, from the same initial state.

    float32 (here) vs float64 (gymnasium) round-off grows roughly exponentially along a
    trajectory (~1e-4 after 50 steps, up to ~3e-2 after 200 on some episodes), so only the
    start is held to 1e-5 and the whole episode to a gross-error bound; the stepwise test
    holds every transition to 1e-5.
    """
    actions, s0, results, _ = pendulum_rollout
    for e in range(N_EPISODES):
        g = _gym_pendulum()
        g.reset(seed=0)
        g.unwrapped.state = np.asarray(s0.inner[e], np.float64)
        obs, rew, trunc = [], [], []
        for t in range(PENDULUM_T):
            o, r, term, tr, _ = g.step(2.0 * actions[e, t])
            assert not term
            obs.append(o)
            rew.append(r)
            trunc.append(tr)
        np.testing.assert_allclose(results.next_obs[:20, e], obs[:20], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(results.reward[:20, e], rew[:20], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(results.next_obs[:PENDULUM_T, e], obs, atol=0.1)
        np.testing.assert_allclose(results.reward[:PENDULUM_T, e], rew, atol=0.1)
        np.testing.assert_array_equal(results.truncated[:PENDULUM_T, e], np.float32(trunc))


def test_pendulum_reset_distribution(pendulum):
    keys = jax.random.split(jax.random.PRNGKey(7), 4096)
    s = jax.jit(jax.vmap(pendulum.reset))(keys)
    assert s.obs.shape == (4096, 3) and s.obs.dtype == jnp.float32
    assert s.step_count.dtype == jnp.int32 and not np.any(s.step_count)
    assert s.episode_return.dtype == jnp.float32 and not np.any(s.episode_return)
    obs = np.asarray(s.obs, np.float64)
    np.testing.assert_allclose(np.hypot(obs[:, 0], obs[:, 1]), 1.0, atol=1e-6)
    theta = np.arctan2(obs[:, 1], obs[:, 0])
    x, y = gym_pendulum.DEFAULT_X, gym_pendulum.DEFAULT_Y
    assert np.all(np.abs(obs[:, 2]) <= y)
    assert stats.kstest(theta, stats.uniform(-x, 2 * x).cdf).pvalue > 1e-3
    assert stats.kstest(obs[:, 2], stats.uniform(-y, 2 * y).cdf).pvalue > 1e-3
    # Same key, same state; the unbatched jitted reset agrees with the vmapped one.
    one = jax.jit(pendulum.reset)(keys[3])
    np.testing.assert_array_equal(one.obs, s.obs[3])


def test_pendulum_action_scaling(pendulum, pendulum_step):
    np.testing.assert_array_equal(pendulum.scale_action(jnp.array([1.0])), [2.0])
    np.testing.assert_array_equal(pendulum.scale_action(jnp.array([-1.0])), [-2.0])
    np.testing.assert_allclose(pendulum.scale_action(jnp.array([0.3])), [0.6], rtol=1e-6)
    np.testing.assert_array_equal(pendulum.scale_action(jnp.array([5.0])), [2.0])
    np.testing.assert_array_equal(pendulum.scale_action(jnp.array([-7.0])), [-2.0])
    # a=1 applies gymnasium's max torque.
    g = _gym_pendulum()
    g.reset(seed=3)
    start = np.array([0.4, -0.3])
    g.unwrapped.state = start.copy()
    g_obs, g_rew, *_ = g.step(np.array([2.0], np.float32))
    state = jax.vmap(pendulum.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    state = state.replace(inner=jnp.tile(jnp.asarray(start, jnp.float32), (3, 1)))
    _, r = pendulum_step(state, jnp.array([[1.0], [4.0], [0.0]]))
    np.testing.assert_allclose(r.next_obs[0], g_obs, atol=1e-6)
    np.testing.assert_allclose(r.reward[0], g_rew, atol=1e-6)
    np.testing.assert_array_equal(r.next_obs[1], r.next_obs[0])
    assert not np.allclose(r.next_obs[2], r.next_obs[0])


def test_pendulum_autoreset(pendulum_rollout):
    actions, s0, results, states = pendulum_rollout
    T = PENDULUM_T
    done_at = np.flatnonzero(results.done[:, 0])
    np.testing.assert_array_equal(done_at, [T - 1, 2 * T - 1])
    np.testing.assert_array_equal(results.done, results.truncated)
    np.testing.assert_array_equal(results.episode_length[T - 1], T)
    np.testing.assert_array_equal(states.step_count[T - 1], 0)
    np.testing.assert_array_equal(states.step_count[T], 1)
    np.testing.assert_array_equal(states.episode_return[T - 1], 0.0)
    np.testing.assert_allclose(
        results.episode_return[T - 1], results.reward[:T].sum(0), rtol=1e-5
    )
    np.testing.assert_allclose(
        results.episode_return[2 * T - 1], results.reward[T : 2 * T].sum(0), rtol=1e-5
    )
    reset_inner = states.inner[[T - 1, 2 * T - 1]]  # [2 resets, episodes, 2]
    for e in range(N_EPISODES):
        # next_obs is the un-reset env's true last observation (gymnasium as reference).
        g = _gym_pendulum()
        g.reset(seed=0)
        g.unwrapped.state = np.asarray(states.inner[T - 2, e], np.float64)
        g_obs, *_ = g.step(2.0 * actions[e, T - 1])
        np.testing.assert_allclose(results.next_obs[T - 1, e], g_obs, atol=1e-5)
        # The state now holds a reset observation, consistent with its inner state, and
        # the next step continues from that reset state.
        th, thdot = reset_inner[0, e]
        np.testing.assert_allclose(states.obs[T - 1, e], [np.cos(th), np.sin(th), thdot], atol=1e-6)
        assert abs(thdot) <= 1.0
        assert not np.allclose(states.obs[T - 1, e], results.next_obs[T - 1, e], atol=1e-3)
        g.unwrapped.state = np.asarray(reset_inner[0, e], np.float64)
        g_obs, g_rew, *_ = g.step(2.0 * actions[e, T])
        np.testing.assert_allclose(results.next_obs[T, e], g_obs, atol=1e-5)
        np.testing.assert_allclose(results.reward[T, e], g_rew, atol=1e-5)
    # Fresh keys: the initial state and both resets all differ, per env and across envs.
    starts = np.concatenate([np.asarray(s0.inner)[None], reset_inner]).reshape(-1, 2)
    dists = np.abs(starts[:, None] - starts[None]).max(-1) + np.eye(len(starts))
    assert dists.min() > 1e-4


# ------------------------------------------------------------------- generic wrapper logic


class _EchoEnv(RawEnv):
    """Observes the (env-unit) action it was given; terminates on its `term_at`-th step."""

    name = "echo"
    backend = None
    observation_size = 3
    action_size = 2
    default_episode_length = 100

    def __init__(self, term_at):
        self.term_at = term_at
        self.action_low = np.array([0.0, -3.0], np.float32)
        self.action_high = np.array([10.0, -1.0], np.float32)

    def reset(self, key):
        obs = jax.random.uniform(key, (3,), minval=100.0, maxval=200.0)
        return jnp.zeros((), jnp.int32), obs

    def step(self, inner, action):
        inner = inner + 1
        obs = jnp.concatenate([action, inner[None].astype(jnp.float32)])
        return inner, obs, jnp.float32(1.0), (inner >= self.term_at).astype(jnp.float32)


def test_action_scaling_affine_and_clipped():
    env = AutoResetEnv(_EchoEnv(term_at=1000), episode_length=50)
    a = jnp.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.5], [3.0, -9.0], [-0.5, 0.0]])
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), len(a)))
    _, r = jax.jit(jax.vmap(env.step))(s, a)
    expected = [[0.0, -3.0], [10.0, -1.0], [5.0, -1.5], [10.0, -3.0], [2.5, -2.0]]
    np.testing.assert_allclose(r.next_obs[:, :2], expected, rtol=1e-6)


@pytest.mark.parametrize(
    "term_at, limit, want_term, want_trunc, done_step",
    [(3, 10, 1.0, 0.0, 3), (10, 4, 0.0, 1.0, 4), (4, 4, 1.0, 0.0, 4)],
)
def test_terminated_vs_truncated(term_at, limit, want_term, want_trunc, done_step):
    env = AutoResetEnv(_EchoEnv(term_at=term_at), episode_length=limit)
    s = env.reset(jax.random.PRNGKey(1))
    step = jax.jit(env.step)
    reset_obs = [np.asarray(s.obs)]
    for t in range(1, 3 * done_step + 1):
        s, r = step(s, jnp.zeros(2))
        is_end = t % done_step == 0
        assert float(r.done) == float(is_end)
        assert float(r.terminated) == (want_term if is_end else 0.0)
        assert float(r.truncated) == (want_trunc if is_end else 0.0)
        # next_obs is the stepped observation even when the state was reset.
        assert float(r.next_obs[2]) == (t - 1) % done_step + 1
        if is_end:
            assert float(r.episode_length) == done_step
            assert float(r.episode_return) == done_step
            assert int(s.step_count) == 0 and float(s.episode_return) == 0.0
            assert float(s.obs[0]) >= 100.0
            reset_obs.append(np.asarray(s.obs))
    reset_obs = np.stack(reset_obs)
    assert len(reset_obs) == 4
    assert np.abs(reset_obs[:, None] - reset_obs[None]).max(-1)[np.triu_indices(4, 1)].min() > 1e-3


# ---------------------------------------------------------------------------------- brax

BRAX_ENV = "inverted_pendulum"  # the cheapest brax env to compile on every backend
BRAX_LIMIT = 10
BRAX_T = 12
BRAX_N = 4


@functools.lru_cache(maxsize=None)
def _brax_rollout(backend):
    """(env, jitted rollout); the rollout resets `keys`, offsets step counts, then steps
    each env with its own constant action. Cached so each backend compiles once."""
    env = envs.make(BRAX_ENV, backend=backend, episode_length=BRAX_LIMIT)
    rollout = constant_action_rollout(env, BRAX_T)
    return env, lambda keys, step_offset, actions: rollout(keys, step_offset, actions)[1]


@pytest.fixture(scope="module")
def brax_generalized():
    """Four envs: 0 balances (truncates), 1 is pushed over (terminates), 2 is pushed over
    exactly at the time limit, 3 replays env 0 with the time limit out of reach."""
    env, run = _brax_rollout("generalized")
    k0, k1 = jax.random.split(jax.random.PRNGKey(0))
    keys = jnp.stack([k0, k1, k1, k0])
    offsets = jnp.array([0, 0, BRAX_LIMIT - 2, -1000], jnp.int32)
    actions = jnp.array([[0.0], [1.0], [1.0], [0.0]])
    return env, jax.device_get(run(keys, offsets, actions))


@pytest.mark.slow
def test_brax_metadata(brax_generalized):
    env, _ = brax_generalized
    assert (env.name, env.backend, env.episode_length) == (BRAX_ENV, "generalized", BRAX_LIMIT)
    assert (env.observation_size, env.action_size) == (4, 1)
    # inverted_pendulum maps [-1, 1] onto its ctrl range itself, so that is its true range.
    np.testing.assert_array_equal(env.raw.env.sys.actuator.ctrl_range, [[-3.0, 3.0]])
    np.testing.assert_array_equal(env.action_low, [-1.0])
    np.testing.assert_array_equal(env.action_high, [1.0])
    default = envs.make(BRAX_ENV)
    assert (default.episode_length, default.backend) == (1000, "generalized")


@pytest.mark.slow
def test_brax_truncation_keeps_true_last_obs(brax_generalized):
    _, (r, obs, step_count) = brax_generalized
    last = BRAX_LIMIT - 1
    assert r.done[:, 3].sum() == 0  # the reference never ends
    np.testing.assert_array_equal(r.terminated[:, 0], 0.0)
    np.testing.assert_array_equal(r.truncated[:, 0], np.arange(BRAX_T) == last)
    assert np.all(np.abs(r.next_obs[:, 0, 1]) < 0.2)
    # Up to and including the limit, env 0 is the reference: its next_obs is the true one.
    np.testing.assert_allclose(r.next_obs[: last + 1, 0], r.next_obs[: last + 1, 3], atol=1e-6)
    # After it, env 0 restarts from brax's reset distribution (|q|, |qd| <= 0.01).
    assert np.all(np.abs(obs[last, 0]) <= 0.01)
    assert np.abs(obs[last, 0] - r.next_obs[last, 0]).max() > 1e-4
    assert step_count[last, 0] == 0 and step_count[last + 1, 0] == 1
    assert r.episode_length[last, 0] == BRAX_LIMIT
    np.testing.assert_allclose(r.episode_return[last, 0], BRAX_LIMIT)  # +1 per step alive
    assert not np.allclose(r.next_obs[last + 1, 0], r.next_obs[last + 1, 3], atol=1e-4)


@pytest.mark.slow
def test_brax_termination(brax_generalized):
    _, (r, obs, step_count) = brax_generalized
    term = r.terminated[:, 1]
    assert term.sum() >= 3
    np.testing.assert_array_equal(r.truncated[:, 1], 0.0)
    # brax's own criterion for inverted_pendulum: the pole leaves |angle| <= 0.2.
    np.testing.assert_array_equal(term, np.abs(r.next_obs[:, 1, 1]) > 0.2)
    ends = np.flatnonzero(term)
    assert np.all(np.abs(obs[ends, 1]) <= 0.01)  # reset observations
    np.testing.assert_array_equal(step_count[ends, 1], 0)
    # Every reset draws a fresh initial state.
    starts = obs[ends, 1]
    d = np.abs(starts[:, None] - starts[None]).max(-1)[np.triu_indices(len(ends), 1)]
    assert d.min() > 1e-5
    # Env 2 terminates exactly when it also reaches the limit: termination wins.
    first = ends[0]
    assert step_count[first - 1, 2] == BRAX_LIMIT - 1
    assert r.terminated[first, 2] == 1 and r.truncated[first, 2] == 0 and r.done[first, 2] == 1


@pytest.mark.slow
@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_brax_backends_step_under_jit_vmap(backend):
    env, run = _brax_rollout(backend)
    assert env.backend == backend
    keys = jnp.stack([jax.random.PRNGKey(3)] * BRAX_N)
    actions = jnp.array([[0.0], [0.5], [-0.5], [0.2]])
    r, obs, step_count = jax.device_get(run(keys, jnp.zeros(BRAX_N, jnp.int32), actions))
    assert r.next_obs.shape == (BRAX_T, BRAX_N, env.observation_size)
    assert r.next_obs.dtype == np.float32 and r.reward.dtype == np.float32
    assert np.all(np.isfinite(r.next_obs)) and np.all(np.isfinite(obs))
    assert np.all(np.isfinite(r.reward))
    # Same initial state, so the actions alone must separate the trajectories.
    assert np.abs(r.next_obs[2, 1] - r.next_obs[2, 2]).max() > 1e-4
    np.testing.assert_array_equal(r.done, np.maximum(r.terminated, r.truncated))
    assert np.all(r.terminated * r.truncated == 0)


def test_brax_self_scaling_classes_match_source():
    """Guards the action-bound rule against brax changing which envs rescale actions."""
    scaling = brax_env._self_scaling_classes()
    for name, cls in brax_env.registry().items():
        rescales = "ctrl_range" in inspect.getsource(cls.step)
        assert rescales == issubclass(cls, scaling), name


def test_brax_action_bounds_rule():
    class Fake:
        def __init__(self, ctrl):
            self.action_size = len(ctrl)
            self.sys = type("Sys", (), {"actuator": type("A", (), {"ctrl_range": np.array(ctrl)})})

    low, high = brax_env.action_bounds(Fake([[-2.0, 2.0], [0.0, 0.5]]))
    np.testing.assert_array_equal(low, [-2.0, 0.0])
    np.testing.assert_array_equal(high, [2.0, 0.5])
    assert low.dtype == np.float32
    low, high = brax_env.action_bounds(Fake([[-2.0, 2.0], [-np.inf, np.inf]]))
    np.testing.assert_array_equal(low, [-1.0, -1.0])
    np.testing.assert_array_equal(high, [1.0, 1.0])


# ------------------------------------------------------------------------------- errors


def test_names():
    names = envs.names()
    assert names == sorted(names)
    assert {"Pendulum-v1", "pendulum"} <= set(names)
    assert set(brax_env.registry()) <= set(names)
    assert {"inverted_pendulum", "hopper", "ant", "humanoid"} <= set(names)


def test_unknown_name():
    with pytest.raises(ValueError, match="unknown env 'CartPole-v9'") as err:
        envs.make("CartPole-v9")
    for name in envs.names():
        assert name in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend 'warp'") as err:
        envs.make("hopper", backend="warp")
    for b in ("generalized", "positional", "spring", "mjx"):
        assert b in str(err.value)
    with pytest.raises(ValueError, match="no physics backend"):
        envs.make("Pendulum-v1", backend="mjx")


@pytest.mark.parametrize("bad", [0, -5, 2.5, True])
def test_bad_episode_length(bad):
    for name in ("Pendulum-v1", "hopper"):
        with pytest.raises(ValueError, match="episode_length"):
            envs.make(name, episode_length=bad)


def test_step_batch_equals_vmapped_step():
    env = envs.make("Pendulum-v1", episode_length=7)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 4))
    actions = jax.random.uniform(jax.random.key(1), (30, 4, 1), minval=-1, maxval=1)

    def rollout(step_fn):
        def body(s, a):
            s, r = step_fn(s, a)
            return s, (r, s.obs)
        return jax.lax.scan(body, states, actions)

    a = jax.jit(lambda: rollout(jax.vmap(env.step)))()
    b = jax.jit(lambda: rollout(env.step_batch))()
    plain = lambda t: jax.tree.map(  # noqa: E731
        lambda x: np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x), t)
    # Equal up to float rounding (the two programs fuse differently); flags and keys exactly.
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6), plain(a), plain(b))
    np.testing.assert_array_equal(np.asarray(a[1][0].done), np.asarray(b[1][0].done))
    np.testing.assert_array_equal(plain(a[0].key), plain(b[0].key))
    assert float(jnp.sum(a[1][0].done)) == 4 * 4  # resets happened inside the compared window


@pytest.mark.slow
def test_advance_batch_equals_step_batch_until_each_episode_ends():
    # The walks end at different steps in different envs: up to and including each env's first
    # end the two agree; advance_batch then keeps stepping instead of resetting.
    env = walk(episode_length=40)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 6))  # one program, not op by op
    actions = jax.random.uniform(jax.random.key(1), (40, 6, env.action_size), minval=-1, maxval=1)

    def rollout(step_fn):
        return jax.lax.scan(step_fn, states, actions)[1]

    a = jax.jit(lambda: rollout(env.step_batch))()
    b = jax.jit(lambda: rollout(env.advance_batch))()
    done = np.asarray(a.done)
    first = np.argmax(done > 0, axis=0)
    assert done.any(axis=0).all() and len(set(first.tolist())) > 1  # ends at several steps
    live = np.arange(40)[:, None] <= first[None, :]
    for name in ("reward", "next_obs", "terminated", "truncated", "done"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(x[live], y[live], rtol=1e-5, atol=1e-5, err_msg=name)
    # After its end an env was reset by step_batch (step count restarts), not by advance_batch.
    assert (np.asarray(b.episode_length)[-1] == 40).all()


def test_pendulum_float64_equals_gymnasium_over_whole_open_loop_episodes():
    # The same dynamics in float64 (gymnasium's own precision): whole 200-step episodes of
    # random actions from the same initial state agree to 1e-5 (measured <= 3e-7: even float64
    # round-off grows along the chaotic swing, from 1e-16 at the start).
    with jax.enable_x64(True):
        env = envs.make("Pendulum-v1", dtype=jnp.float64)
        keys = jax.random.split(jax.random.key(3), 4)
        actions = jax.random.uniform(jax.random.key(4), (4, 200, 1), jnp.float64, -1.0, 1.0)

        def episode(key, acts):
            s0 = env.reset(key)
            return s0, jax.lax.scan(lambda s, a: env.step(s, a), s0, acts)[1]

        s0, results = jax.jit(jax.vmap(episode))(keys, actions)
        assert results.next_obs.dtype == jnp.float64
        for e in range(4):
            g = _gym_pendulum()
            g.reset(seed=0)
            g.unwrapped.state = np.asarray(s0.inner[e], np.float64)
            obs, rew, trunc = [], [], []
            for t in range(200):
                o, r, _, tr, _ = g.step(2.0 * np.asarray(actions[e, t]))
                obs.append(o)
                rew.append(r)
                trunc.append(tr)
            np.testing.assert_allclose(np.asarray(results.next_obs[e]), np.asarray(obs), rtol=0, atol=1e-5)
            np.testing.assert_allclose(np.asarray(results.reward[e]), np.asarray(rew), rtol=0, atol=1e-5)
            np.testing.assert_array_equal(np.asarray(results.truncated[e]), np.asarray(trunc, np.float64))
            assert trunc[-1] and not any(trunc[:-1])
