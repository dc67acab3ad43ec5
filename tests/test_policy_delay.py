"""Delayed policy updates (`policy_delay`): an agent's critics-only step against its full update,
the loop's grouping of an iteration's updates (counted by the optimizers), and runs that resume."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _runs import assert_trees_bitwise_equal
from jaxsac import agents
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.run import driver, population
from jaxsac.types import Transition

OBS, ACT = 3, 2
TINY = dict(hidden_sizes=(8, 8), total_steps=120, log_every=60, eval_every=120, eval_episodes=1,
            learning_starts=30, batch_size=8, episode_length=5, num_envs=3)


def batch(seed: int, size: int = 16) -> Transition:
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    return Transition(f(size, OBS), jnp.tanh(f(size, ACT)), f(size), f(size, OBS),
                      jnp.asarray(rng.uniform(size=size) < 0.2, jnp.float32))


@pytest.mark.parametrize("algo", ["v1", "v2"])
def test_a_critics_only_step_is_the_full_updates_critic_step_and_leaves_the_policy(algo):
    cfg = TrainConfig(algo=algo, hidden_sizes=(16, 16))
    agent = agents.make(cfg, OBS, ACT)
    state = agent.init_from(jax.random.key(0), cfg)
    state, _ = agent.update(state, batch(1), jax.random.key(1))  # past the first step: Adam's moments are not zero
    full, _ = jax.jit(agent.update)(state, batch(2), jax.random.key(2))
    critics, metrics = jax.jit(agent.critic_update)(state, batch(2), jax.random.key(2))
    stepped = ("q_params", "q_opt_state") + (("v_params", "v_opt_state", "target_v_params") if algo == "v1"
                                             else ("target_q_params",))
    kept = ("policy_params", "policy_opt_state", "log_alpha") + (("alpha_opt_state",) if algo == "v2" else ())

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    for name in stepped:  # as the full update steps them, and stepped
        assert_trees_bitwise_equal(getattr(critics, name), getattr(full, name))
        assert not same(getattr(critics, name), getattr(state, name))
    for name in kept:  # as they were, where the full update moves them
        assert_trees_bitwise_equal(getattr(critics, name), getattr(state, name))
        assert not same(getattr(full, name), getattr(state, name)) or name == "log_alpha" and algo == "v1"
    assert set(metrics) >= {"q_loss", "q_mean"} and "policy_loss" not in metrics


@pytest.mark.parametrize("algo, delay", [("v1", 2), ("v2", 4)])
def test_the_loop_steps_the_critics_every_update_and_the_policy_every_delayth(algo, delay):
    cfg = TrainConfig(algo=algo, env="Pendulum-v1", updates_per_iteration=4, policy_delay=delay, **TINY)
    program = population.make_program(cfg)
    state = program.init(*population.population_inputs(program, [program.loop.agent.hparams(cfg)], [0]))
    state, metrics = program.run_chunk(state)
    grad_steps = int(np.asarray(metrics["grad_steps"])[0, 0])
    assert grad_steps > 0 and grad_steps % 4 == 0
    # Adam counts its own steps: the critics' optimizer every update, the policy's one in `delay`.
    count = lambda opt: int(np.asarray(opt.count).reshape(-1)[0])  # noqa: E731
    assert count(state.agent.q_opt_state) == grad_steps
    assert count(state.agent.policy_opt_state) == grad_steps // delay
    if algo == "v2":
        assert count(state.agent.alpha_opt_state) == grad_steps // delay
    else:
        assert count(state.agent.v_opt_state) == grad_steps
    assert np.isfinite(np.asarray(metrics["policy_loss"])).all() and np.isfinite(np.asarray(metrics["q_loss"])).all()


def test_policy_delay_must_be_a_positive_integer_that_divides_the_updates():
    for bad in (0, -2, 1.5):
        with pytest.raises(ConfigError, match="policy_delay must be"):
            TrainConfig(policy_delay=bad)
    with pytest.raises(ConfigError, match=r"policy_delay \(3\) must divide updates_per_iteration \(4\)"):
        TrainConfig(updates_per_iteration=4, policy_delay=3)
    TrainConfig(updates_per_iteration=4, policy_delay=4)


def test_a_run_with_a_delayed_policy_resumes_bitwise_and_refuses_another_delay(tmp_path):
    cfg = TrainConfig(env="Pendulum-v1", updates_per_iteration=2, policy_delay=2, checkpoint_every=60, buffer_size=120,
                      **TINY)
    whole = driver.train(cfg, show=False)
    half = tmp_path / "half"
    driver.train(cfg.replace(total_steps=60), out=str(half), show=False)
    with pytest.raises(ConfigError, match="policy_delay 1 conflicts with the saved config"):
        driver.train(cfg.replace(policy_delay=1), out=str(half), resume=True, show=False)
    resumed = driver.train(cfg, out=str(half), resume=True, show=False)
    assert_trees_bitwise_equal(population.to_host(resumed.state), population.to_host(whole.state))
