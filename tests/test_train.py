"""The training loop: learning, seeds, compile count, time limits, donation, the Python API."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsac
from jaxsac import losses
from jaxsac.algorithms import make_sac
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.train import make_train, train
from jaxsac.types import Transition

TINY = dict(hidden_sizes=(16, 16), total_steps=400, log_every=100, eval_every=200, eval_episodes=2,
            learning_starts=100, batch_size=32, episode_length=50)

# Pendulum settings for the CPU learning tests (small networks keep them to ~30 s each).
PENDULUM = dict(hidden_sizes=(64, 64), total_steps=20_000, log_every=1_000, eval_every=5_000,
                eval_episodes=10, policy_lr=1e-3, q_lr=1e-3, v_lr=1e-3, alpha_lr=1e-3)


@pytest.mark.parametrize("algo, extra", [("v1", {"reward_scale": 10.0}), ("v2", {})])
def test_solves_pendulum_within_20k_steps(algo, extra):
    result = jaxsac.train(TrainConfig(algo=algo, **PENDULUM, **extra))
    evals = [row["eval_return_mean"][0] for row in result.history if "eval_return_mean" in row]
    print(f"SAC {algo} Pendulum eval returns (every 5k steps):", [round(r, 1) for r in evals])
    assert result.history[-1]["env_steps"][0] == 20_000
    if algo == "v1":  # a fixed temperature is reported as itself, not a rounded mean of it
        assert [row["alpha"][0] for row in result.history[-3:]] == [1.0] * 3
    assert len(result.final_eval["eval_returns"][0]) == 10
    assert result.final_eval["eval_return_mean"][0] >= -250.0
    # It really learned: the same evaluation of the untrained agent is far from solved.
    untrained = result.trainer.evaluate_seeds(result.trainer.init_seeds(result.trainer.seed_keys()))
    print("untrained:", float(untrained["eval_return_mean"][0]))
    assert float(untrained["eval_return_mean"][0]) < -500
    # The returned policy acts: deterministic actions in [-1, 1] for a batch of observations.
    actions = result.policy(np.zeros((5, 3), np.float32))
    assert actions.shape == (5, 1) and bool(jnp.all(jnp.abs(actions) <= 1.0))


def _params(state, k=None):
    tree = state.agent.policy_params, state.agent.q_params, state.agent.target_params
    return jax.tree.map(lambda x: np.asarray(x if k is None else x[k]), tree)


@pytest.mark.parametrize("algo", ["v1", "v2"])
def test_seed_k_of_a_population_equals_a_single_run_with_seed_k(algo):
    pop = train(TrainConfig(algo=algo, num_seeds=3, seed=0, **TINY))
    cfg = TrainConfig(algo=algo, num_seeds=1, **TINY)
    trainer = make_train(cfg)  # one compile serves the three single runs
    singles = [train(cfg, trainer=trainer, state=trainer.init_seeds(jax.random.key(k)[None]))
               for k in range(3)]
    for k, single in enumerate(singles):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                     _params(pop.state, k), _params(single.state, 0))
        np.testing.assert_allclose(pop.history[-1]["q_loss"][k], single.history[-1]["q_loss"][0], rtol=1e-5)
    kernels = [np.asarray(pop.state.agent.policy_params["params"]["mean"]["kernel"][k]) for k in range(3)]
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])


def test_update_unroll_changes_the_program_not_the_result():
    cfg = TrainConfig(algo="v2", updates_per_iteration=3, num_envs=2, **TINY)
    rolled = train(cfg)
    # 3 updates in steps of 2 (a remainder too), and an unroll longer than the loop.
    for unroll in (2, 5):
        unrolled = train(cfg.replace(update_unroll=unroll))
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     _params(rolled.state), _params(unrolled.state))
        assert int(unrolled.state.agent.step[0]) == int(rolled.state.agent.step[0]) > 0


def test_evaluation_counts_each_episode_up_to_its_first_end():
    # The evaluation steps without resets; the same episodes stepped with autoreset and summed
    # up to each env's first end give the same returns (the pole falls at different steps).
    cfg = TrainConfig(env="inverted_pendulum", backend="generalized", episode_length=30, eval_episodes=5,
                      hidden_sizes=(8, 8), total_steps=100, log_every=100, eval_every=100)
    trainer = make_train(cfg)
    ts = trainer.init(jax.random.key(2))
    got = trainer.evaluate(ts)
    env = trainer.env
    states = jax.vmap(env.reset)(jax.random.split(jax.random.fold_in(ts.eval_key, ts.env_steps), 5))

    def body(states, _):
        states, step = env.step_batch(states, trainer.act(ts.agent, ts.obs_stats, states.obs))
        return states, step

    _, steps = jax.lax.scan(body, states, None, length=30)
    done = np.asarray(steps.done)
    alive = np.cumprod(np.vstack([np.ones((1, 5)), 1 - done[:-1]]), axis=0)
    want = (alive * np.asarray(steps.reward)).sum(axis=0)
    assert len(set(np.argmax(done > 0, axis=0).tolist())) > 1
    np.testing.assert_allclose(np.asarray(got["eval_returns"]), want, rtol=1e-5)


def test_run_chunk_compiles_once_and_donates_its_state():
    trainer = make_train(TrainConfig(algo="v2", num_seeds=2, **TINY))
    traces = []
    counted = jax.jit(jax.vmap(lambda s: (traces.append(1), trainer.run_chunk(s))[1]), donate_argnums=0)
    state = trainer.init_seeds(trainer.seed_keys())
    for _ in range(4):
        old = state
        state, metrics = counted(state)
        assert old.buffer.data.obs.is_deleted()  # donated: the buffer was reused in place
    assert len(traces) == 1
    result = train(trainer.config, trainer=trainer)
    assert trainer.run_chunk_seeds._cache_size() == 1
    assert len(result.history) == 4 and result.history[-1]["env_steps"] == [400, 400]
    assert result.history[-1]["grad_steps"] == [301, 301]  # updates start at step 100


def test_precompile_leaves_nothing_for_the_run_to_compile_and_changes_no_result(caplog):
    cfg = TrainConfig(algo="v2", num_seeds=2, **TINY)
    trainer = make_train(cfg)
    finished = lambda: [r for r in caplog.records if "Finished XLA compilation" in r.getMessage()]  # noqa: E731
    jax.config.update("jax_log_compiles", True)  # globally: the compiles run in other threads
    try:
        with caplog.at_level(logging.WARNING):
            assert set(trainer.precompile()) == {"init", "chunk", "eval"}
            assert len(finished()) >= 3  # init, chunk and evaluation, compiled side by side
            caplog.clear()
            result = train(cfg, trainer=trainer, precompile=False)
            assert finished() == []  # the run found every program compiled
    finally:
        jax.config.update("jax_log_compiles", False)
    # Resuming: the programs for the given state only (no init).
    assert set(trainer.precompile(result.state, parallel=False)) == {"chunk", "eval"}
    plain, pre = train(cfg), train(cfg, precompile=True)
    for a, b, c in zip(*(jax.tree.leaves(r.state.agent) for r in (result, plain, pre))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(c), np.asarray(b))


def test_truncated_transitions_keep_their_last_obs_and_bootstrap():
    # A Brax env with a short time limit and random actions only (no learning).
    cfg = TrainConfig(env="inverted_pendulum", backend="generalized", episode_length=4, num_envs=3,
                      hidden_sizes=(8, 8), total_steps=60, log_every=60, learning_starts=10_000,
                      batch_size=8, eval_every=60, eval_episodes=1)
    trainer = make_train(cfg)
    state = trainer.init_seeds(trainer.seed_keys())
    state, _ = trainer.run_chunk_seeds(state)
    data = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer.data)
    steps = 20  # rows were written iteration by iteration, num_envs at a time
    obs = data.obs.reshape(steps, 3, -1)
    next_obs = data.next_obs.reshape(steps, 3, -1)
    term = data.terminated.reshape(steps, 3)
    # Rebuild the episode clock of each env from the terminations.
    truncated_rows = terminated_rows = continuing = 0
    for e in range(3):
        t_in_episode = 0
        for t in range(steps - 1):
            t_in_episode += 1
            ended_by_limit = t_in_episode == 4 and term[t, e] == 0
            if term[t, e] == 1 or ended_by_limit:
                # The next row starts a new episode: its obs is a reset obs, not our next_obs.
                assert not np.allclose(next_obs[t, e], obs[t + 1, e])
                terminated_rows += term[t, e] == 1
                truncated_rows += ended_by_limit
                t_in_episode = 0
            else:
                np.testing.assert_array_equal(next_obs[t, e], obs[t + 1, e])
                continuing += 1
    assert truncated_rows >= 3 and continuing > 10
    # Bootstrapping: the critic target of a truncated row uses V(next_obs); a terminated row's doesn't.
    algo = make_sac(cfg, trainer.env.observation_size, trainer.env.action_size)
    agent = algo.init(jax.random.key(0))
    agent = agent.replace(target_params=jax.tree.map(lambda x: x + 0.5, agent.target_params))
    row = Transition(*(jnp.asarray(x[:1]) for x in (data.obs, data.action, data.reward, data.next_obs, data.terminated)))
    v_next = float(algo.nets.v.apply(agent.target_params, row.next_obs)[0])
    assert abs(v_next) > 0.1
    for terminated, expected in ((0.0, float(row.reward[0]) + 0.9 * v_next), (1.0, float(row.reward[0]))):
        batch = row._replace(terminated=jnp.full((1,), terminated))
        _, aux = losses.v1_q_loss(agent.q_params, agent.target_params, batch, nets=algo.nets, gamma=0.9)
        assert abs(float(aux["q_target_mean"]) - expected) < 1e-5


@pytest.mark.parametrize("backend", ["generalized", "mjx"])
def test_short_brax_run_improves(backend):
    cfg = TrainConfig(algo="v2", env="inverted_pendulum", backend=backend, episode_length=100,
                      hidden_sizes=(32, 32), total_steps=3000, num_envs=4, log_every=500, eval_every=500,
                      eval_episodes=4, learning_starts=400, batch_size=64, policy_lr=1e-3, q_lr=1e-3,
                      alpha_lr=1e-3)
    result = train(cfg)
    evals = [row["eval_return_mean"][0] for row in result.history]
    train_returns = [row["episode_return"][0] for row in result.history]
    print(backend, "eval returns:", evals, "training returns:", train_returns)
    assert all(np.isfinite(row["q_loss"][0]) for row in result.history)
    assert evals[-1] > 2 * evals[0]
    assert train_returns[-1] > 1.5 * train_returns[0]


def test_observation_normalization_tracks_the_data():
    cfg = TrainConfig(algo="v1", normalize_obs=True, **TINY)
    result = train(cfg)
    stats = jax.tree.map(lambda x: np.asarray(x[0]), result.state.obs_stats)
    obs = np.asarray(result.state.buffer.data.obs[0])
    assert int(stats.count) == 400
    np.testing.assert_allclose(stats.mean, obs.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(stats.var, obs.var(0), rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"total_steps": 0}, "total_steps must be > 0"),
        ({"num_envs": -2}, "num_envs must be > 0"),
        ({"batch_size": 512, "buffer_size": 100}, r"batch_size \(512\) is larger than buffer_size \(100\)"),
        ({"learning_starts": -1}, "learning_starts must be >= 0"),
        ({"updates_per_iteration": 0}, "updates_per_iteration must be > 0"),
        ({"update_unroll": 0}, "update_unroll must be > 0"),
        ({"num_seeds": 1.5}, "num_seeds must be an integer"),
    ],
)
def test_train_config_errors(changes, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**changes)


def test_unknown_env_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown env 'CartPole-v9'; valid names: .*Pendulum-v1"):
        make_train(TrainConfig(env="CartPole-v9"))


def test_negative_seed_is_refused():
    with pytest.raises(ConfigError, match="seed must be a non-negative integer, got -1"):
        TrainConfig(seed=-1)
