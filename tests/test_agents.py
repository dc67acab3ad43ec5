"""An agent is one module behind `jaxsac.agents.Agent`: a variant defined here, in the test file
alone, trains through the same loop, driver, checkpoints and resume as SAC."""

import functools

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsac import agents, distributions
from jaxsac.agents import core, registry
from jaxsac.config import TrainConfig
from jaxsac.run import driver


class Actor(nn.Module):
    action_size: int

    @nn.compact
    def __call__(self, obs):
        h = nn.tanh(nn.Dense(8)(obs))
        return nn.Dense(self.action_size)(h), nn.Dense(self.action_size)(h) * 0.0 - 1.0


class Critic(nn.Module):
    @nn.compact
    def __call__(self, obs, action):
        return nn.Dense(1)(nn.tanh(nn.Dense(8)(jnp.concatenate([obs, action], -1))))[..., 0]


@flax.struct.dataclass
class ToyState:
    actor: dict
    critic: dict
    actor_opt: object
    critic_opt: object
    hparams: dict


def toy_update(actor, critic, state, batch, key):
    """A deterministic actor-critic with a one-step TD critic: not SAC, just another agent."""
    hp = state.hparams

    def critic_loss(params):
        next_action = jnp.tanh(actor.apply(state.actor, batch.next_obs)[0])
        target = batch.reward + hp["gamma"] * (1 - batch.terminated) * critic.apply(params, batch.next_obs, next_action)
        q = critic.apply(params, batch.obs, batch.action)
        return jnp.mean((q - jax.lax.stop_gradient(target)) ** 2), {"q_mean": jnp.mean(q)}

    def actor_loss(params):
        return -jnp.mean(critic.apply(state.critic, batch.obs, jnp.tanh(actor.apply(params, batch.obs)[0]))), {}

    critic_params, critic_opt, q_loss, aux = core.gradient_step(critic_loss, state.critic, state.critic_opt, hp["lr"])
    actor_params, actor_opt, pi_loss, _ = core.gradient_step(actor_loss, state.actor, state.actor_opt, hp["lr"])
    state = state.replace(actor=actor_params, critic=critic_params, actor_opt=actor_opt, critic_opt=critic_opt)
    return state, {"q_loss": q_loss, "policy_loss": pi_loss, "q_mean": aux["q_mean"]}


def make_toy(cfg, observation_size, action_size, axis_name=None):
    actor, critic = Actor(action_size), Critic()

    def init(key, hparams):
        k1, k2 = jax.random.split(key)
        obs, act = jnp.zeros((1, observation_size)), jnp.zeros((1, action_size))
        a, c = actor.init(k1, obs), critic.init(k2, obs, act)
        return ToyState(a, c, core.ADAM.init(a), core.ADAM.init(c), hparams)

    def act(params, obs, key=None, deterministic=False):
        mean, log_std = actor.apply(params, obs)
        return distributions.mode(mean) if deterministic else distributions.sample_and_log_prob(key, mean, log_std)[0]

    return core.Agent(name="toy", sweepable=("q_lr", "gamma"),
                      hparams=lambda c: {"lr": float(c.q_lr), "gamma": float(c.gamma)}, init=init,
                      update=functools.partial(toy_update, actor, critic), act=act, policy_params=lambda s: s.actor)


@pytest.fixture(scope="module", autouse=True)
def registered():
    agents.register("toy", make_toy)
    yield
    # Other test modules in this process see only the library's own variants.
    registry._VARIANTS.pop("toy", None)


@pytest.mark.slow
def test_a_variant_registered_in_a_test_trains_checkpoints_and_resumes_exactly(tmp_path):
    # A 200-slot buffer: the 200-step run and its resume to 400 are the 400-step run's programs.
    cfg = TrainConfig(algo="toy", total_steps=400, log_every=100, eval_every=200, eval_episodes=2, learning_starts=100,
                      batch_size=32, episode_length=50, checkpoint_every=200, buffer_size=200)
    whole = driver.train(cfg, out=str(tmp_path / "whole"), show=False)
    assert [r["env_steps"] for r in whole.history] == [100, 200, 300, 400]
    assert whole.history[-1]["grad_steps"] == 301 and np.isfinite(whole.history[-1]["q_loss"]).all()
    half = driver.train(cfg.replace(total_steps=200), out=str(tmp_path / "half"), show=False)
    resumed = driver.train(cfg, out=str(tmp_path / "half"), resume=True, show=False)
    assert not half.stopped and [r["env_steps"] for r in resumed.history] == [100, 200, 300, 400]
    # Bitwise: the resumed run is the uninterrupted one.
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
                 whole.agent(0, 0), resumed.agent(0, 0))
    np.testing.assert_array_equal(whole.history[-1]["eval_return_mean"], resumed.history[-1]["eval_return_mean"])
    # A sweep of the toy's own traced hyperparameter, through the same driver.
    swept = driver.train(cfg.replace(total_steps=200), members=[{"q_lr": 1e-3}, {"gamma": 0.5}], show=False)
    assert swept.final_eval.shape == (2, 1)


def test_a_sweep_may_only_vary_what_the_agent_traces():
    from jaxsac.config import ConfigError

    cfg = TrainConfig(algo="toy", total_steps=100, log_every=100, batch_size=8, learning_starts=10)
    with pytest.raises(ConfigError, match=r"cannot sweep tau: it is static .*algo toy can sweep q_lr, gamma, lr"):
        driver.build(cfg, members=[{"tau": 0.1}])


def test_a_delayed_policy_needs_an_agent_with_a_critics_only_step():
    from jaxsac.config import ConfigError

    cfg = TrainConfig(algo="toy", total_steps=100, log_every=100, batch_size=8, learning_starts=10,
                      updates_per_iteration=2, policy_delay=2)
    with pytest.raises(ConfigError, match=r"policy_delay 2 needs an agent with a critics-only update .*algo toy has none"):
        driver.build(cfg)
