"""The agents' jitted update: compile once, pure, metrics present, config validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsac import agents
from jaxsac.config import ConfigError, SACConfig
from jaxsac.types import Transition

OBS, ACT = 3, 2


def make_agent(cfg):
    agent = agents.make(cfg, OBS, ACT)
    return agent, jax.jit(agent.update)


def batch(seed, n=64):
    k = jax.random.split(jax.random.key(seed), 5)
    return Transition(
        obs=jax.random.normal(k[0], (n, OBS)),
        action=jnp.tanh(jax.random.normal(k[1], (n, ACT))),
        reward=jax.random.normal(k[2], (n,)),
        next_obs=jax.random.normal(k[3], (n, OBS)),
        terminated=(jax.random.uniform(k[4], (n,)) < 0.1).astype(jnp.float32),
    )


@pytest.mark.parametrize("algo_name", ["v1", "v2"])
@pytest.mark.slow
def test_update_does_not_retrace_on_new_data(algo_name):
    traces = []
    cfg = SACConfig(algo=algo_name, hidden_sizes=(16, 16))
    agent, update = make_agent(cfg)
    counted = jax.jit(lambda s, b, k: (traces.append(1), agent.update(s, b, k))[1])
    state = agent.init_from(jax.random.key(0), cfg)
    for i in range(3):
        state, metrics = counted(state, batch(i), jax.random.key(10 + i))
        state2, _ = update(state, batch(i + 5), jax.random.key(20 + i))
    assert len(traces) == 1
    assert update._cache_size() == 1
    expected = {"q_loss", "policy_loss", "q_mean", "log_prob", "entropy", "alpha"}
    expected |= {"v_loss", "v_mean"} if algo_name == "v1" else {"alpha_loss"}
    assert expected <= set(metrics)
    assert all(np.isfinite(float(v)) for v in metrics.values())


@pytest.mark.parametrize("algo_name", ["v1", "v2"])
def test_update_is_pure(algo_name):
    cfg = SACConfig(algo=algo_name, hidden_sizes=(16, 16))
    agent, update = make_agent(cfg)
    state = agent.init_from(jax.random.key(0), cfg)
    before = jax.tree.map(np.asarray, state)
    a, _ = update(state, batch(1), jax.random.key(3))
    b, _ = update(state, batch(1), jax.random.key(3))
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, state), before)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    c, _ = update(state, batch(1), jax.random.key(4))
    assert not np.allclose(np.asarray(a.policy_params["params"]["mean"]["kernel"]),
                           np.asarray(c.policy_params["params"]["mean"]["kernel"]))


def test_v1_target_moves_by_polyak_and_v2_target_tracks_q():
    cfg = SACConfig(algo="v1", hidden_sizes=(16, 16), tau=0.1)
    agent, update = make_agent(cfg)
    s0 = agent.init_from(jax.random.key(0), cfg)
    jax.tree.map(np.testing.assert_array_equal, s0.target_v_params, s0.v_params)
    s1, _ = update(s0, batch(0), jax.random.key(1))
    expected = jax.tree.map(lambda t, v: 0.9 * t + 0.1 * v, s0.target_v_params, s1.v_params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8), s1.target_v_params, expected)
    cfg2 = cfg.replace(algo="v2")
    agent2, update2 = make_agent(cfg2)
    t0 = agent2.init_from(jax.random.key(0), cfg2)
    assert not hasattr(t0, "v_params")  # each variant's state holds only its own fields
    t1, _ = update2(t0, batch(0), jax.random.key(1))
    expected = jax.tree.map(lambda t, q: 0.9 * t + 0.1 * q, t0.target_q_params, t1.q_params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8), t1.target_q_params, expected)


def test_v2_temperature_follows_the_entropy_target():
    # Entropy far below the target: alpha must grow; far above: alpha must shrink.
    for target, direction in ((50.0, 1.0), (-50.0, -1.0)):
        cfg = SACConfig(algo="v2", hidden_sizes=(16, 16), target_entropy=target, alpha_lr=1e-2)
        agent, update = make_agent(cfg)
        state = agent.init_from(jax.random.key(0), cfg)
        for i in range(5):
            state, m = update(state, batch(i), jax.random.key(i))
        assert direction * float(state.log_alpha) > 0.02


def test_the_target_entropy_is_given_or_scales_with_the_action_dimensions():
    def target(cfg):
        return agents.make(cfg, OBS, 6).hparams(cfg)["target_entropy"]

    assert target(SACConfig(algo="v2")) == -6.0  # the v2 paper's -|A|
    assert target(SACConfig(algo="v2", target_entropy_per_action=-0.5)) == -3.0
    # An explicit target wins over the per-dimension rule.
    assert target(SACConfig(algo="v2", target_entropy=1.5, target_entropy_per_action=-0.5)) == 1.5


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"algo": "v3"}, "algo must be one of v1, v2, got 'v3'"),
        ({"policy_lr": 0.0}, "policy_lr must be > 0, got 0.0"),
        ({"q_lr": -1e-3}, "q_lr must be > 0"),
        ({"gamma": 1.5}, r"gamma must be in \[0, 1\], got 1.5"),
        ({"tau": 0.0}, r"tau must be in \(0, 1\]"),
        ({"hidden_sizes": (64, 0)}, "hidden_sizes must be non-empty positive widths"),
        ({"hidden_sizes": ()}, "hidden_sizes must be non-empty"),
        ({"alpha": -0.1}, "alpha must be > 0"),
        ({"num_critics": 0}, "num_critics must be >= 1"),
        ({"log_std_min": 3.0}, "log_std_min must be < log_std_max"),
        ({"target_entropy": float("nan")}, r"target_entropy must be finite and within float32 range \(\|x\| <= 3.4e38\), got nan"),
        ({"target_entropy_per_action": float("-inf")}, r"target_entropy_per_action must be finite .*, got -inf"),
        ({"policy_lr": float("inf")}, "policy_lr must be finite"),
        ({"reward_scale": 1e39}, r"reward_scale must be finite and within float32 range .*, got 1e\+39"),
        ({"log_std_max": float("nan")}, "log_std_max must be finite"),
    ],
)
def test_config_errors_are_one_line(changes, message):
    with pytest.raises(ConfigError, match=message) as info:
        SACConfig(**changes)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"policy_lr": "fast"}, "policy_lr must be a number, got 'fast'"),
        ({"gamma": True}, "gamma must be a number"),
        ({"hidden_sizes": ("a",)}, "hidden_sizes must be a sequence of integers"),
        ({"target_entropy": "low"}, "target_entropy must be a number or None"),
        ({"target_entropy_per_action": None}, "target_entropy_per_action must be a number, got None"),
        ({"algo": ["v1"]}, "algo must be a string"),
        ({"learn_alpha": 1}, "learn_alpha must be true or false, got 1"),
    ],
)
def test_config_type_errors_name_the_field(changes, message):
    with pytest.raises(ConfigError, match=message):
        SACConfig(**changes)
