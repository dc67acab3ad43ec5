"""Networks: shapes, init ranges and draws, log-std clamp, twin-Q ensemble as one vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsac import networks
from jaxsac.config import ConfigError, SACConfig
from jaxsac.networks import Policy, QEnsemble, VNetwork, get_activation


def test_policy_heads_init_and_clamp():
    policy = Policy(action_size=6, hidden_sizes=(32, 16))
    params = policy.init(jax.random.key(0), jnp.zeros((1, 5)))
    p = params["params"]
    for head in ("mean", "log_std"):
        for leaf in (p[head]["kernel"], p[head]["bias"]):
            assert float(jnp.max(jnp.abs(leaf))) <= 3e-3
            assert float(jnp.max(jnp.abs(leaf))) > 1e-3  # uniform over the whole range, not zeros
    # Hidden layers: PyTorch's default U(+-1/sqrt(fan_in)).
    k0 = p["torso"]["hidden_0"]["kernel"]
    assert k0.shape == (5, 32) and float(jnp.max(jnp.abs(k0))) <= 1 / np.sqrt(5)
    assert float(jnp.max(jnp.abs(k0))) > 0.8 / np.sqrt(5)
    assert p["torso"]["hidden_1"]["kernel"].shape == (32, 16)
    # Clamp: push log-std far outside [-20, 2] by scaling the head.
    big = jax.tree.map(lambda x: x, params)
    big["params"]["log_std"]["bias"] = jnp.array([1e3, -1e3, 0.0, 5.0, -25.0, 1.0])
    big["params"]["log_std"]["kernel"] = jnp.zeros_like(p["log_std"]["kernel"])
    mean, log_std = policy.apply(big, jnp.ones((3, 5)))
    assert mean.shape == (3, 6)
    np.testing.assert_allclose(np.asarray(log_std[0]), [2.0, -20.0, 0.0, 2.0, -20.0, 1.0])


def test_softplus_log_std_has_a_floor_and_a_gradient_everywhere():
    policy = Policy(action_size=4, hidden_sizes=(8,), log_std_min=np.log(1e-3), log_std_param="softplus")
    params = policy.init(jax.random.key(0), jnp.zeros((1, 3)))

    def log_std_of(bias, module=policy):
        p = jax.tree.map(lambda x: x, params)
        p["params"]["log_std"]["bias"] = bias
        p["params"]["log_std"]["kernel"] = jnp.zeros_like(params["params"]["log_std"]["kernel"])
        return module.apply(p, jnp.ones((1, 3)))[1][0]

    bias = jnp.array([-30.0, 0.0, 1.0, 50.0])
    expected = np.log(np.logaddexp(0.0, np.asarray(bias, np.float64)) + 1e-3)
    np.testing.assert_allclose(np.asarray(log_std_of(bias)), np.minimum(expected, 2.0), rtol=1e-5)
    assert float(log_std_of(bias)[0]) >= np.log(1e-3) - 1e-6  # std never under the floor
    # Far below the floor's knee the clamp passes no gradient; the softplus form still does.
    grad = jax.grad(lambda b: jnp.sum(log_std_of(b)[:2]))(bias)
    assert float(grad[0]) > 0 and float(grad[1]) > 0
    clip = Policy(action_size=4, hidden_sizes=(8,), log_std_min=np.log(1e-3))
    clip_grad = jax.grad(lambda b: jnp.sum(log_std_of(b, clip)[:2]))(bias)
    assert float(clip_grad[0]) == 0 and float(clip_grad[1]) > 0
    with pytest.raises(ConfigError, match="log_std_param must be one of clip, softplus, got 'exp'"):
        SACConfig(log_std_param="exp")
    assert clip.log_std_param == "clip" and SACConfig().log_std_param == "clip"
    with pytest.raises(ValueError, match="unknown log_std_param 'exp'"):  # the module alone, too
        Policy(action_size=4, hidden_sizes=(8,), log_std_param="exp").init(jax.random.key(0), jnp.zeros((1, 3)))


def _bits(tree) -> list[bytes]:
    return [np.asarray(x).tobytes() for x in jax.tree.leaves(tree)]


def test_uniform_draws_the_values_of_jax_random_uniform():
    def same(key, shape, dtype=jnp.float32) -> bool:
        ours, theirs = (_bits(draw(key, shape, dtype, -0.5, 0.5)) for draw in (networks.uniform, jax.random.uniform))
        return ours == theirs

    key = jax.random.key(3)
    for shape in [(), (5,), (8,), (3, 16), (2, 17, 5), (0, 4)]:
        assert same(key, shape), shape
    keys = jax.random.split(key, 3)
    ours = jax.jit(jax.vmap(lambda k: networks.uniform(k, (7, 3))))(keys)
    assert _bits(ours) == _bits(jax.vmap(lambda k: jax.random.uniform(k, (7, 3)))(keys))
    assert same(jax.random.key_data(key), (6,))  # a raw uint32 key
    assert same(jax.random.key(3, impl="rbg"), (6,))
    with jax.enable_x64(True):
        assert same(key, (3, 5), jnp.float64)
    # Without partitionable threefry a shorter draw is no prefix of a longer one: drawn as asked.
    with jax.threefry_partitionable(False):
        assert _bits(jax.random.uniform(key, (5,))) != _bits(jax.random.uniform(key, (8,))[:5])
        assert same(key, (5,))


def test_networks_init_as_with_jax_random_uniform(monkeypatch):
    obs, act = jnp.zeros((1, 3)), jnp.zeros((1, 2))
    policy, q = Policy(action_size=2, hidden_sizes=(5, 6)), QEnsemble(hidden_sizes=(5,), num_critics=3, layer_norm=True)

    def init():  # traced anew on each call
        return _bits(jax.jit(lambda k: (policy.init(k, obs), q.init(k, obs, act)))(jax.random.key(1)))

    ours = init()
    monkeypatch.setattr(networks, "uniform", jax.random.uniform)
    assert ours == init()


def test_twin_q_is_one_vmapped_ensemble_with_different_members():
    q = QEnsemble(hidden_sizes=(32, 32), num_critics=2)
    obs, act = jnp.ones((7, 4)), jnp.ones((7, 3))
    params = q.init(jax.random.key(0), obs, act)
    leaves = jax.tree.leaves(params)
    assert all(leaf.shape[0] == 2 for leaf in leaves)
    # The two critics are initialised differently, layer by layer.
    for leaf in leaves:
        assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[1]))
    out = q.apply(params, obs, act)
    assert out.shape == (2, 7)
    assert abs(float(out[0, 0] - out[1, 0])) > 0
    # One batched matmul per layer (3 layers), not one per critic and layer.
    jaxpr = jax.make_jaxpr(q.apply)(params, obs, act)
    def count(j):
        n = 0
        for e in j.eqns:
            n += e.primitive.name == "dot_general"
            for sub in jax.core.subjaxprs(e) if hasattr(jax.core, "subjaxprs") else []:
                n += count(sub)
            if "jaxpr" in e.params:
                inner = e.params["jaxpr"]
                n += count(getattr(inner, "jaxpr", inner))
        return n
    assert count(jaxpr.jaxpr) == 3, jaxpr
    # Each member equals a standalone evaluation of its slice of the parameters.
    for i in range(2):
        member = jax.tree.map(lambda x: x[i:i + 1], params)
        solo = QEnsemble(hidden_sizes=(32, 32), num_critics=1).apply(member, obs, act)
        np.testing.assert_allclose(np.asarray(solo[0]), np.asarray(out[i]), rtol=1e-6)


def test_value_network_and_configurable_activation():
    v = VNetwork(hidden_sizes=(8, 8, 8), activation="tanh")
    params = v.init(jax.random.key(1), jnp.zeros((1, 3)))
    assert len(params["params"]["torso"]) == 3
    x = jax.random.normal(jax.random.key(2), (5, 3))
    out = v.apply(params, x)
    assert out.shape == (5,)
    # Manual forward with tanh equals the module's.
    p = params["params"]
    h = x
    for i in range(3):
        h = jnp.tanh(h @ p["torso"][f"hidden_{i}"]["kernel"] + p["torso"][f"hidden_{i}"]["bias"])
    ref = (h @ p["out"]["kernel"] + p["out"]["bias"])[:, 0]
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-5)


def test_unknown_activation_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown activation 'swishy'; choose one of"):
        get_activation("swishy")
    with pytest.raises(ConfigError, match="activation must be one of"):
        SACConfig(activation="swishy")


def test_bfloat16_matmuls_round_the_inputs_and_accumulate_in_float32():
    from jaxsac.networks import TorchDense
    x = jax.random.normal(jax.random.key(0), (64, 17))
    dense = TorchDense(256, "bfloat16")
    params = dense.init(jax.random.key(1), x)
    out = dense.apply(params, x)
    kernel, bias = params["params"]["kernel"], params["params"]["bias"]
    rounded = lambda a: a.astype(jnp.bfloat16).astype(jnp.float32)  # noqa: E731
    assert out.dtype == jnp.float32 and kernel.dtype == jnp.float32
    exact = jnp.matmul(rounded(x), rounded(kernel), precision="highest") + bias
    np.testing.assert_allclose(out, exact, rtol=1e-5, atol=1e-6)
    full = TorchDense(256, "float32").apply(params, x)
    assert not np.allclose(out, full, rtol=1e-6, atol=0) and np.allclose(out, full, rtol=0.05, atol=0.02)
    # The default is the float32 layer itself, bit for bit.
    np.testing.assert_array_equal(full, TorchDense(256).apply(params, x))


@pytest.mark.slow
def test_a_bfloat16_update_stays_close_to_the_float32_one():
    from jaxsac import agents
    from jaxsac.types import Transition
    k = jax.random.split(jax.random.key(2), 5)
    batch = Transition(obs=jax.random.normal(k[0], (256, 17)), action=jax.random.uniform(k[1], (256, 6), minval=-1),
                       reward=jax.random.normal(k[2], (256,)), next_obs=jax.random.normal(k[3], (256, 17)),
                       terminated=jnp.zeros((256,)))
    metrics = {}
    for dtype in ("float32", "bfloat16"):
        cfg = SACConfig(algo="v2", hidden_sizes=(64, 64), matmul_dtype=dtype, q_layer_norm=True)
        agent = agents.make(cfg, 17, 6)
        state = agent.init_from(jax.random.key(3), cfg)
        state, metrics[dtype] = jax.jit(agent.update)(state, batch, k[4])
        assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(state))
    for name in ("q_loss", "policy_loss"):
        assert metrics["bfloat16"][name] == pytest.approx(float(metrics["float32"][name]), rel=0.05, abs=1e-3)
