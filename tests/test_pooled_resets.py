"""Pooled resets: finished envs restart from initial states drawn between chunks, so the chunk
program holds no reset. Where they restart from, what is counted, exactness before any reset,
checkpoints, and where the option is refused."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _runs import TINY, assert_trees_bitwise_equal, restore_tree
from jaxsac import envs, parallel
from jaxsac.cli import main
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.train import make_train, train

SMALL = dict(hidden_sizes=(16, 16), eval_episodes=2, learning_starts=20, batch_size=16)


def _plain(tree):
    return jax.tree.map(
        lambda x: np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x), tree)


def test_step_batch_from_restarts_finished_envs_from_the_given_states():
    env = envs.make("inverted_pendulum", episode_length=1000)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 6))
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 6))
    push = jnp.ones((6, env.action_size))
    # Push until some poles have fallen and some have not.
    for _ in range(40):
        before = states
        stepped, step = env.step_batch(states, push * jnp.linspace(-1, 1, 6)[:, None])
        if 0 < int(jnp.sum(step.done)) < 6:
            break
        states = stepped
    done = np.asarray(step.done) > 0
    assert 0 < done.sum() < 6
    got, got_step = env.step_batch_from(before, push * jnp.linspace(-1, 1, 6)[:, None], starts)
    np.testing.assert_array_equal(np.asarray(got_step.done), np.asarray(step.done))
    np.testing.assert_array_equal(np.asarray(got.obs)[done], np.asarray(starts.obs)[done])
    np.testing.assert_array_equal(np.asarray(got.step_count)[done], 0)
    np.testing.assert_array_equal(np.asarray(got.episode_return)[done], 0.0)
    for a, b in zip(jax.tree.leaves(_plain(got.inner)), jax.tree.leaves(_plain(starts.inner))):
        np.testing.assert_array_equal(a[done], b[done])
    # The envs that did not finish are stepped exactly as by step_batch.
    for a, b in zip(jax.tree.leaves(_plain(got)), jax.tree.leaves(_plain(stepped))):
        np.testing.assert_array_equal(a[~done], b[~done])


def test_chunks_before_any_episode_end_equal_a_run_without_the_pool():
    # Pendulum episodes last 200 steps; two chunks of 100 iterations end none.
    cfg = TrainConfig(algo="v2", num_envs=2, total_steps=400, log_every=200, eval_every=400, **SMALL)
    plain, pooled = train(cfg), train(cfg.replace(pooled_resets=True))
    assert pooled.history[-1]["repeated_starts"] == [0.0]
    jax.tree.map(np.testing.assert_array_equal, _plain(plain.state.agent), _plain(pooled.state.agent))
    jax.tree.map(np.testing.assert_array_equal, _plain(plain.state.buffer), _plain(pooled.state.buffer))


def test_each_env_restarts_once_per_chunk_from_a_new_state_and_repeats_are_counted():
    # 10-step episodes, 25-iteration chunks: ends at iterations 10, 20 | 30, 40, 50 | ...
    cfg = TrainConfig(algo="v2", num_envs=3, episode_length=10, total_steps=150, log_every=75, eval_every=150,
                      pooled_resets=True, **SMALL)
    trainer = make_train(cfg)
    state = trainer.init_seeds(trainer.seed_keys())
    previous = None
    for expected in (3 * 1, 3 * 2):  # per env: the first end uses the pool, the later ones repeat it
        state = trainer.refresh_seeds(state)
        pool = _plain(state.reset_pool)
        np.testing.assert_array_equal(pool.used, 0.0)
        if previous is not None:
            assert not np.allclose(pool.starts.obs, previous)  # drawn anew for this chunk
        previous = pool.starts.obs
        state, metrics = trainer.run_chunk_seeds(state)
        assert float(metrics["repeated_starts"][0]) == expected
        np.testing.assert_array_equal(np.asarray(state.reset_pool.used), 1.0)
    # Every episode started at one of the pool's states, from zero.
    assert float(metrics["episodes"][0]) == 3 * 3


def test_resuming_a_pooled_run_equals_running_it_longer(tmp_path):
    # In one process (the programs compile once); test_checkpoint resumes across processes.
    flags = [*TINY, "--pooled-resets", "--checkpoint-every", "300"]
    whole, short = tmp_path / "whole", tmp_path / "short"
    assert main(["train", *flags, "--total-steps", "600", "--out", str(whole)]) == 0
    assert main(["train", *flags, "--total-steps", "300", "--buffer-size", "600", "--out", str(short)]) == 0
    assert main(["train", "--resume", str(short), "--total-steps", "600"]) == 0
    assert json.loads((short / "config.json").read_text())["pooled_resets"] is True
    a, b = restore_tree(whole)[0], restore_tree(short)[0]
    assert "reset_pool" in a
    assert_trees_bitwise_equal(a, b)


def test_pooled_resets_are_refused_where_nothing_draws_the_pool():
    cfg = TrainConfig(pooled_resets=True, **SMALL)
    with pytest.raises(ConfigError, match="pooled_resets is supported in single and multi-seed runs, not in sweeps"):
        parallel.make_population(make_train(cfg))
    with pytest.raises(ConfigError, match="not in data-parallel runs"):
        parallel.make_data_parallel(cfg)
    with pytest.raises(ConfigError, match="pooled_resets must be true or false"):
        TrainConfig(pooled_resets="yes")
