"""n-step returns (`n_step`): the stored transitions against a plain reading of the definition,
the masked buffer write they need, and a run that stores and resumes them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _runs import assert_trees_bitwise_equal
from jaxsac import losses
from jaxsac.agents import sac
from jaxsac.buffer import ReplayBuffer
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.loop import NStepWindow
from jaxsac.run import driver, population
from jaxsac.types import Transition

TINY = dict(hidden_sizes=(8, 8), total_steps=120, log_every=60, eval_every=120, eval_episodes=1,
            learning_starts=30, batch_size=8, episode_length=5, num_envs=3)


def trajectory(seed: int, steps: int, envs: int, obs_size: int = 2):
    """Random one-step transitions [steps, envs, ...] with terminations and truncations."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, envs, obs_size)).astype(np.float32)
    next_obs = rng.normal(size=(steps, envs, obs_size)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(steps, envs, 1)).astype(np.float32)
    reward = rng.normal(size=(steps, envs)).astype(np.float32)
    terminated = (rng.uniform(size=(steps, envs)) < 0.15).astype(np.float32)
    truncated = (rng.uniform(size=(steps, envs)) < 0.15).astype(np.float32) * (1 - terminated)
    return obs, action, reward, next_obs, terminated, np.maximum(terminated, truncated)


def expected(t: int, e: int, n: int, gamma: float, traj):
    """The n-step transition of step t of env e, read off the definition in float64: rewards summed
    with gamma^i up to and including the first step that ends the episode (or n steps), and the
    bootstrap's discount gamma^m at the last of those m steps (0 where it terminated)."""
    obs, action, reward, next_obs, terminated, done = traj
    total, m = 0.0, 0
    for i in range(n):
        total += gamma**i * float(reward[t + i, e])
        m = i + 1
        if done[t + i, e]:
            break
    last = t + m - 1
    return obs[t, e], action[t, e], total, next_obs[last, e], gamma**m * (1.0 - float(terminated[last, e]))


@pytest.mark.parametrize("n", [2, 3, 5])
def test_window_stores_the_n_step_transition_of_each_step(n):
    steps, envs, gamma = 24, 4, 0.9
    traj = trajectory(n, steps, envs)
    obs, action, reward, next_obs, terminated, done = traj
    example = Transition(*(jax.ShapeDtypeStruct(x.shape[2:], jnp.float32) for x in (obs, action, reward, next_obs,
                                                                                       terminated)))
    push = jax.jit(lambda w, x, d: w.push(x, d))
    window = NStepWindow.create(n, envs, example, jnp.float32(gamma))  # a population's gamma is an array
    for t in range(steps):
        step = Transition(*(jnp.asarray(x[t]) for x in (obs, action, reward, next_obs, terminated)))
        out, window, full = push(window, step, jnp.asarray(done[t]))
        assert bool(full) == (t >= n - 1), t
        if t < n - 1:
            continue
        s = t - (n - 1)  # the step whose transition this is
        for e in range(envs):
            o, a, r, nxt, discount = expected(s, e, n, gamma, traj)
            np.testing.assert_array_equal(np.asarray(out.obs[e]), o)
            np.testing.assert_array_equal(np.asarray(out.action[e]), a)
            np.testing.assert_array_equal(np.asarray(out.next_obs[e]), nxt)
            assert abs(float(out.reward[e]) - r) < 1e-5, (s, e)
            # The losses bootstrap with gamma (1 - terminated): the stored terminated carries gamma^(m-1).
            assert abs(gamma * (1.0 - float(out.terminated[e])) - discount) < 1e-6, (s, e)
    # At least one window must have stopped at an episode's end, or the test proves little.
    assert done[: steps - n].any()


def test_one_step_of_the_window_leaves_the_transition_as_it_was():
    traj = trajectory(0, 2, 3)
    example = Transition(*(jax.ShapeDtypeStruct(x.shape[2:], jnp.float32) for x in traj[:5]))
    window = NStepWindow.create(2, 3, example, 0.99)
    first = Transition(*(jnp.asarray(x[0]) for x in traj[:5]))
    _, window, _ = window.push(first, jnp.asarray(traj[5][0]))
    # A step that ends its episode stores exactly its own reward, next_obs and terminated.
    ended = traj[5][0] > 0
    out, _, _ = window.push(Transition(*(jnp.asarray(x[1]) for x in traj[:5])), jnp.asarray(traj[5][1]))
    for e in np.flatnonzero(ended):
        assert float(out.reward[e]) == traj[2][0, e] and float(out.terminated[e]) == traj[4][0, e]
        np.testing.assert_array_equal(np.asarray(out.next_obs[e]), traj[3][0, e])


def test_the_v2_target_of_a_stored_transition_is_the_n_step_target():
    cfg = TrainConfig(algo="v2", env="Pendulum-v1", hidden_sizes=(8, 8))
    nets = sac.networks(cfg, 1, with_v=False)
    key = jax.random.key(0)
    q_params = nets.q.init(key, jnp.zeros((3,)), jnp.zeros((1,)))
    policy_params = nets.policy.init(key, jnp.zeros((3,)))
    gamma, k = 0.9, 2  # the window stopped at its third step (k = 2), not terminal
    batch = Transition(jnp.ones((1, 3)), jnp.zeros((1, 1)), jnp.full((1,), 1.5), jnp.full((1, 3), 0.3),
                       jnp.full((1,), 1.0 - gamma**k))
    _, aux = losses.v2_q_loss(q_params, q_params, policy_params, batch, jax.random.key(1), nets=nets, gamma=gamma,
                              alpha=0.2)
    action, log_prob = losses.sample_policy(nets, policy_params, batch.next_obs, jax.random.key(1))
    next_v = jnp.min(nets.q.apply(q_params, batch.next_obs, action), axis=0) - 0.2 * log_prob
    assert abs(float(aux["q_target_mean"]) - (1.5 + gamma ** (k + 1) * float(next_v[0]))) < 1e-5


def test_a_masked_add_changes_nothing_and_an_unmasked_one_is_a_plain_add():
    example = Transition(jnp.zeros(2), jnp.zeros(1), jnp.zeros(()), jnp.zeros(2), jnp.zeros(()))
    buf = ReplayBuffer.create(5, example)
    rows = Transition(jnp.ones((3, 2)), jnp.ones((3, 1)), jnp.arange(3.0), jnp.ones((3, 2)), jnp.zeros(3))
    buf = buf.add(rows)
    again = jax.tree.map(lambda x: x + 7, rows)
    host = jax.device_get
    assert_trees_bitwise_equal(host(jax.jit(lambda b: b.add(again, jnp.bool_(False)))(buf)), host(buf))
    assert_trees_bitwise_equal(host(jax.jit(lambda b: b.add(again, jnp.bool_(True)))(buf)), host(buf.add(again)))


def test_n_step_must_be_a_positive_integer():
    for bad in (0, -2, 1.5):
        with pytest.raises(ConfigError, match="n_step must be"):
            TrainConfig(n_step=bad)


@pytest.mark.parametrize("algo", ["v1", "v2"])
def test_a_run_stores_n_step_transitions_from_its_nth_iteration_on_and_learns(algo):
    cfg = TrainConfig(algo=algo, env="Pendulum-v1", n_step=3, **TINY)
    program = population.make_program(cfg)
    hparams = program.loop.agent.hparams(cfg)
    state = program.init(*population.population_inputs(program, [hparams], [0]))
    state, metrics = program.run_chunk(state)  # 20 iterations of 3 envs
    assert int(np.asarray(state.buffer.size)[0, 0]) == (20 - 2) * 3
    assert int(np.asarray(state.nstep.filled)[0, 0]) == 2
    assert int(np.asarray(metrics["grad_steps"])[0, 0]) > 0
    # Pendulum never terminates and its episodes last 5 steps: the stored terminated of a step t
    # is 1 - gamma^(k) with k the steps to its episode's end or n - 1.
    data = jax.tree.map(lambda x: np.asarray(x[0, 0, :54]), state.buffer.data)
    gamma = cfg.gamma
    for row, t in enumerate(range(18)):
        k = min(2, 4 - t % 5)
        np.testing.assert_allclose(data.terminated[row * 3:(row + 1) * 3], 1 - gamma**k, rtol=0, atol=1e-6)


def test_n_step_one_keeps_no_window():
    cfg = TrainConfig(env="Pendulum-v1", **TINY)
    program = population.make_program(cfg)
    assert program.abstract_state(program.loop.agent.hparams(cfg)).nstep is None


def test_a_run_with_n_step_resumes_bitwise(tmp_path):
    # One buffer capacity for both runs (a run extended on resume keeps its program).
    cfg = TrainConfig(env="Pendulum-v1", n_step=3, checkpoint_every=60, buffer_size=120, **TINY)
    whole = driver.train(cfg, show=False)
    half = tmp_path / "half"
    driver.train(cfg.replace(total_steps=60), out=str(half), show=False)
    resumed = driver.train(cfg, out=str(half), resume=True, show=False)
    assert_trees_bitwise_equal(population.to_host(resumed.state), population.to_host(whole.state))


def test_each_agent_of_a_population_discounts_with_its_own_gamma():
    cfg = TrainConfig(algo="v2", env="Pendulum-v1", n_step=3, num_seeds=2, **TINY)
    program = population.make_program(cfg, size=2)
    base = program.loop.agent.hparams(cfg)
    gammas = (0.9, 0.5)
    state = program.init(*population.population_inputs(program, [dict(base, gamma=g) for g in gammas], [0, 1]))
    state, _ = program.run_chunk(state)
    for a, gamma in enumerate(gammas):
        terminated = np.asarray(state.buffer.data.terminated[a, 0, :54]).reshape(18, 3)
        for t in range(18):
            np.testing.assert_allclose(terminated[t], 1 - gamma ** min(2, 4 - t % 5), rtol=0, atol=1e-6)
