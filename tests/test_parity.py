"""jaxsac's losses and updates equal the PyTorch reference's, from identical weights, batch and noise."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from benchmarks.torch_reference import SACv1, SACv2
from benchmarks.torch_reference import convert
from jaxsac import losses
from jaxsac import agents
from jaxsac.agents import sac
from jaxsac.config import SACConfig
from jaxsac.types import Transition

OBS, ACT, BATCH = 11, 6, 128
HIDDEN = (64, 64)


def make_batch(seed: int, dtype=np.float32) -> Transition:
    rng = np.random.default_rng(seed)
    return Transition(
        obs=rng.standard_normal((BATCH, OBS)).astype(dtype),
        action=rng.uniform(-1, 1, (BATCH, ACT)).astype(dtype),
        reward=rng.standard_normal(BATCH).astype(dtype),
        next_obs=rng.standard_normal((BATCH, OBS)).astype(dtype),
        terminated=(rng.uniform(size=BATCH) < 0.2).astype(dtype),
    )


def noise_v1(key, dtype=jnp.float32):
    """The noise jaxsac's v1 update draws from `key`: one eps for the shared a~ (writable copies,
    as PyTorch wants them)."""
    return np.array(jax.random.normal(key, (BATCH, ACT), dtype))


def noise_v2(key, dtype=jnp.float32):
    key_next, key_pi = jax.random.split(key)
    return (np.array(jax.random.normal(key_next, (BATCH, ACT), dtype)),
            np.array(jax.random.normal(key_pi, (BATCH, ACT), dtype)))


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def assert_params_close(jax_state, torch_agent, rtol, small_leaf_rtol=None, elementwise=True):
    """Every parameter array within `rtol` of the reference, relative to its norm, and (if
    `elementwise`) every element within rtol of itself or of the array's largest entry."""
    ref = convert.sac_from_torch(torch_agent)
    for field, tree in ref.items():
        ours = getattr(jax_state, field)
        flat_ref, _ = jax.tree_util.tree_flatten_with_path(tree)
        flat_ours = dict(jax.tree_util.tree_flatten_with_path(ours)[0])
        assert len(flat_ref) == len(flat_ours), field
        for path, value in flat_ref:
            got = np.asarray(flat_ours[path])
            assert got.shape == np.shape(value), (field, path)
            tol = small_leaf_rtol if (small_leaf_rtol and np.size(value) <= ACT) else rtol
            err = rel_err(got, value)
            assert err < tol, f"{field}{jax.tree_util.keystr(path)}: relative error {err:.2e}"
            if elementwise:
                np.testing.assert_allclose(got, value, rtol=tol, atol=tol * np.max(np.abs(value)),
                                           err_msg=f"{field}{jax.tree_util.keystr(path)}")


def assert_metrics_close(ours: dict, ref: dict, rtol):
    for name, value in ref.items():
        assert abs(float(ours[name]) - value) <= rtol * abs(value) + 1e-7, (name, float(ours[name]), value)


V1 = SACConfig(algo="v1", hidden_sizes=HIDDEN, gamma=0.97, tau=0.05, alpha=0.3, reward_scale=5.0,
               policy_lr=1e-3, q_lr=2e-3, v_lr=5e-4)
V2 = SACConfig(algo="v2", hidden_sizes=HIDDEN, gamma=0.97, tau=0.05, alpha=0.4, reward_scale=2.0,
               policy_lr=1e-3, q_lr=2e-3, alpha_lr=3e-3, target_entropy=-4.0)


def to_float64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


class Algo(NamedTuple):
    agent: agents.Agent
    nets: sac.SACNetworks

    def update(self, state, batch, key):
        return jax.jit(self.agent.update)(state, batch, key)


def make_pair(cfg: SACConfig, seed=0, dtype=torch.float32):
    algo = Algo(agents.make(cfg, OBS, ACT), sac.networks(cfg, ACT, with_v=cfg.algo == "v1"))
    state = algo.agent.init_from(jax.random.key(seed), cfg)
    if dtype == torch.float64:
        # Hyperparameters too: float32(0.97) differs from 0.97 by 3e-8.
        state = to_float64(state).replace(
            hparams={k: jnp.asarray(v, jnp.float64) for k, v in algo.agent.hparams(cfg).items()},
            log_alpha=jnp.log(jnp.asarray(cfg.alpha, jnp.float64)),
        )
    common = dict(hidden_sizes=cfg.hidden_sizes, activation=cfg.activation, policy_lr=cfg.policy_lr,
                  q_lr=cfg.q_lr, gamma=cfg.gamma, tau=cfg.tau, alpha=cfg.alpha, reward_scale=cfg.reward_scale)
    if cfg.algo == "v1":
        agent = SACv1(OBS, ACT, v_lr=cfg.v_lr, dtype=dtype, **common)
    else:
        agent = SACv2(OBS, ACT, alpha_lr=cfg.alpha_lr, learn_alpha=cfg.learn_alpha,
                      target_entropy=cfg.target_entropy, dtype=dtype, **common)
    convert.sac_to_torch(state, agent)
    return algo, state, agent


def torch_update(agent, cfg, key, batch):
    dtype = jnp.float64 if agent.dtype == torch.float64 else jnp.float32
    if cfg.algo == "v1":
        return agent.update(batch, noise_v1(key, dtype))
    eps_next, eps = noise_v2(key, dtype)
    return agent.update(batch, eps_next, eps)


@pytest.mark.parametrize("cfg", [V1, V2], ids=["v1", "v2"])
def test_weights_convert_both_ways(cfg):
    algo, state, agent = make_pair(cfg)
    assert_params_close(state, agent, rtol=0.0 + 1e-12)
    # torch -> flax: fresh torch weights give the same outputs through the Flax modules.
    torch.manual_seed(3)
    fresh = type(agent)(OBS, ACT, hidden_sizes=HIDDEN)
    params = convert.sac_from_torch(fresh)
    obs = make_batch(5).obs
    mean, log_std = algo.nets.policy.apply(params["policy_params"], obs)
    t_mean, t_log_std = fresh.policy(torch.from_numpy(obs))
    np.testing.assert_allclose(np.asarray(mean), t_mean.detach().numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(log_std), t_log_std.detach().numpy(), rtol=1e-5, atol=1e-7)
    act = make_batch(6).action
    q = algo.nets.q.apply(params["q_params"], obs, act)
    t_q = torch.stack([fresh.q1(torch.from_numpy(obs), torch.from_numpy(act)),
                       fresh.q2(torch.from_numpy(obs), torch.from_numpy(act))])
    np.testing.assert_allclose(np.asarray(q), t_q.detach().numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("cfg", [V1, V2], ids=["v1", "v2"])
def test_losses_equal_reference_at_identical_weights(cfg):
    algo, state, agent = make_pair(cfg)
    batch = make_batch(1)
    key = jax.random.key(7)
    nets = algo.nets
    obs_t, act_t, rew_t, nobs_t, term_t = [torch.from_numpy(x) for x in batch]
    alpha = cfg.alpha
    with torch.no_grad():
        if cfg.algo == "v1":
            eps = torch.from_numpy(noise_v1(key))
            q_loss, _ = losses.v1_q_loss(state.q_params, state.target_v_params, batch, nets=nets,
                                         gamma=cfg.gamma, reward_scale=cfg.reward_scale)
            target = cfg.reward_scale * rew_t + cfg.gamma * (1 - term_t) * agent.v_target(nobs_t)
            ref_q = sum(0.5 * (q(obs_t, act_t) - target).pow(2).mean() for q in (agent.q1, agent.q2))
            v_loss, _ = losses.v1_v_loss(state.v_params, state.policy_params, state.q_params, batch, key,
                                         nets=nets, alpha=alpha)
            a, logp = agent.policy.sample(obs_t, eps)
            qmin = torch.min(agent.q1(obs_t, a), agent.q2(obs_t, a))
            ref_v = 0.5 * (agent.v(obs_t) - (qmin - alpha * logp)).pow(2).mean()
            assert abs(float(v_loss) - float(ref_v)) <= 1e-5 * abs(float(ref_v))
            pi_key = key
        else:
            eps_next, eps = (torch.from_numpy(e) for e in noise_v2(key))
            key_next, pi_key = jax.random.split(key)
            q_loss, _ = losses.v2_q_loss(state.q_params, state.target_q_params, state.policy_params, batch, key_next,
                                         nets=nets, gamma=cfg.gamma, alpha=alpha, reward_scale=cfg.reward_scale)
            na, nlogp = agent.policy.sample(nobs_t, eps_next)
            qn = torch.min(agent.q1_target(nobs_t, na), agent.q2_target(nobs_t, na))
            target = cfg.reward_scale * rew_t + cfg.gamma * (1 - term_t) * (qn - alpha * nlogp)
            ref_q = sum(0.5 * (q(obs_t, act_t) - target).pow(2).mean() for q in (agent.q1, agent.q2))
            a, logp = agent.policy.sample(obs_t, eps)
            qmin = torch.min(agent.q1(obs_t, a), agent.q2(obs_t, a))
            alpha_loss, _ = losses.temperature_loss(state.log_alpha, jnp.asarray(logp.numpy()), cfg.target_entropy)
            ref_alpha = -(agent.log_alpha * (logp + cfg.target_entropy)).mean()
            assert abs(float(alpha_loss) - float(ref_alpha)) <= 1e-5 * abs(float(ref_alpha))
        pi_loss, _ = losses.policy_loss(state.policy_params, state.q_params, batch, pi_key, nets=nets, alpha=alpha)
        ref_pi = (alpha * logp - qmin).mean()
    assert abs(float(q_loss) - float(ref_q)) <= 1e-5 * abs(float(ref_q))
    assert abs(float(pi_loss) - float(ref_pi)) <= 1e-5 * abs(float(ref_pi))


@pytest.mark.parametrize("cfg", [V1, V2], ids=["v1", "v2"])
def test_one_update_equals_reference_float64(cfg):
    # In float64 rounding is negligible, so every parameter must match element-wise.
    with jax.enable_x64(True):
        algo, state, agent = make_pair(cfg, dtype=torch.float64)
        batch, key = make_batch(2, np.float64), jax.random.key(11)
        state, metrics = algo.update(state, batch, key)
        assert state.policy_params["params"]["mean"]["kernel"].dtype == jnp.float64
        ref = torch_update(agent, cfg, key, batch)
        assert_metrics_close(metrics, ref, rtol=1e-10)
        assert_params_close(state, agent, rtol=1e-9)


@pytest.mark.parametrize("cfg", [V1, V2], ids=["v1", "v2"])
def test_one_update_equals_reference_float32(cfg):
    algo, state, agent = make_pair(cfg)
    batch, key = make_batch(2), jax.random.key(11)
    state, metrics = algo.update(state, batch, key)
    ref = torch_update(agent, cfg, key, batch)
    assert_metrics_close(metrics, ref, rtol=1e-5)
    # Per parameter array, relative to its norm; the output biases (3e-3 at init, moved by
    # ~lr) lose one more digit to cancellation, hence 2e-5 for them (measured 1.0e-5).
    assert_params_close(state, agent, rtol=1e-5, small_leaf_rtol=2e-5)


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("cfg", [V1, V2, V2.replace(learn_alpha=False)], ids=["v1", "v2", "v2-fixed-alpha"])
def test_ten_updates_stay_equal_to_reference(cfg, precision):
    f64 = precision == "float64"
    with jax.enable_x64(f64):
        algo, state, agent = make_pair(cfg, seed=4, dtype=torch.float64 if f64 else torch.float32)
        for i in range(10):
            batch, key = make_batch(100 + i, np.float64 if f64 else np.float32), jax.random.key(200 + i)
            state, metrics = algo.update(state, batch, key)
            ref = torch_update(agent, cfg, key, batch)
            assert_metrics_close(metrics, ref, rtol=1e-4)
        # float64: the same function to rounding (measured <= 1e-15 per array). float32: Adam
        # divides by sqrt(v) + 1e-8, so where gradients are ~1e-8 (near-dead ReLU units) float32
        # rounding of the gradient is amplified; after 10 steps the worst array was 1.5e-4 off in
        # norm (v2, fixed alpha), the others <= 2e-5.
        if f64:
            assert_params_close(state, agent, rtol=1e-10)
        else:
            assert_params_close(state, agent, rtol=3e-4, elementwise=False)
        if cfg.algo == "v2":
            moved = abs(float(state.log_alpha) - np.log(cfg.alpha))
            assert (moved > 1e-3) == cfg.learn_alpha
