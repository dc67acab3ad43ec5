"""SAC v1 and v2 as `Algorithm` records: networks, `init(key)`, jitted `update(state, batch, key)`.

A research variant is one more `Algorithm`: its own networks, losses and update, with the same
`init / update / act` contract; the training loop and buffer do not change.

Optimisers are Adam (PyTorch's defaults: b1 0.9, b2 0.999, eps 1e-8) written as
`optax.scale_by_adam` followed by `-lr`, so that every learning rate is a traced value held in
`state.hparams`: members of a population may use different rates in one vmapped program.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax

from jaxsac import distributions, losses
from jaxsac.config import SACConfig
from jaxsac.losses import SACNetworks
from jaxsac.networks import Policy, QEnsemble, VNetwork
from jaxsac.types import Params, PRNGKey, Transition


@flax.struct.dataclass
class HParams:
    """The traced hyperparameters (float32 scalars, or [population] arrays under vmap)."""

    policy_lr: jax.Array
    q_lr: jax.Array
    v_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    reward_scale: jax.Array
    target_entropy: jax.Array

    @classmethod
    def from_config(cls, cfg: SACConfig, action_size: int, dtype=jnp.float32) -> "HParams":
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        return cls(
            policy_lr=f(cfg.policy_lr),
            q_lr=f(cfg.q_lr),
            v_lr=f(cfg.v_lr),
            alpha_lr=f(cfg.alpha_lr),
            gamma=f(cfg.gamma),
            tau=f(cfg.tau),
            reward_scale=f(cfg.reward_scale),
            target_entropy=f(cfg.target_entropy_for(action_size)),
        )


@flax.struct.dataclass
class SACState:
    """Everything an update reads and writes. For v1 `target_params` is the target V and
    `v_params` the V network; for v2 `target_params` is the target Q ensemble and `v_params`
    is None. `log_alpha` is fixed in v1 and in v2 without a learned temperature."""

    policy_params: Params
    q_params: Params
    v_params: Params
    target_params: Params
    policy_opt_state: Any
    q_opt_state: Any
    v_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any
    hparams: HParams
    step: jax.Array


_ADAM = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8)
_FLAT_ADAM = optax.flatten(_ADAM)


def network_adam(cfg: SACConfig) -> optax.GradientTransformation:
    """The Adam direction of the networks: per parameter array, or over one flat vector."""
    return _FLAT_ADAM if cfg.flat_optimizer else _ADAM


def adam_step(params: Params, grads: Params, opt_state, lr: jax.Array, adam=_ADAM):
    """One Adam step with a traced learning rate: params - lr * adam_direction(grads)."""
    direction, opt_state = adam.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, d: p - lr * d, params, direction)
    return params, opt_state


def polyak(target: Params, online: Params, tau: jax.Array) -> Params:
    """target <- tau * online + (1 - tau) * target."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def _mean_over(tree, axis_name: str | None):
    """Average over a mapped device axis, so data-parallel replicas take the same optimizer step
    (each one's batch is a 1/D share of the global batch); no axis leaves `tree` untouched."""
    return tree if axis_name is None else jax.lax.pmean(tree, axis_name)


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """A SAC variant bound to one observation / action size.

    init(key) -> SACState
    update(state, batch, key) -> (state, metrics)       jit-compiled, pure
    act(policy_params, obs, key, deterministic) -> action in [-1, 1]
    """

    name: str
    config: SACConfig
    nets: SACNetworks
    observation_size: int
    action_size: int
    init: Callable[[PRNGKey], SACState]
    update: Callable[[SACState, Transition, PRNGKey], tuple[SACState, dict]]
    update_fn: Callable[[SACState, Transition, PRNGKey], tuple[SACState, dict]]
    act: Callable[..., jax.Array]


def make_networks(cfg: SACConfig, action_size: int) -> SACNetworks:
    hidden = tuple(int(h) for h in cfg.hidden_sizes)
    policy = Policy(
        action_size=action_size,
        hidden_sizes=hidden,
        activation=cfg.activation,
        log_std_min=cfg.log_std_min,
        log_std_max=cfg.log_std_max,
        log_std_param=cfg.log_std_param,
    )
    q = QEnsemble(hidden, cfg.activation, cfg.num_critics, layer_norm=cfg.q_layer_norm)
    v = VNetwork(hidden_sizes=hidden, activation=cfg.activation) if cfg.algo == "v1" else None
    return SACNetworks(policy=policy, q=q, v=v)


def _init_state(cfg: SACConfig, nets: SACNetworks, obs_size: int, action_size: int, key: PRNGKey) -> SACState:
    key_policy, key_q, key_v = jax.random.split(key, 3)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    action = jnp.zeros((1, action_size), jnp.float32)
    policy_params = nets.policy.init(key_policy, obs)
    q_params = nets.q.init(key_q, obs, action)
    if nets.v is not None:
        v_params = nets.v.init(key_v, obs)
        # The target starts equal to V, as in the seed; a copy, so the two never share a buffer
        # (a donated state must not hold one buffer twice).
        target_params = jax.tree.map(jnp.copy, v_params)
    else:
        v_params = None
        target_params = jax.tree.map(jnp.copy, q_params)
    log_alpha = jnp.log(jnp.asarray(cfg.alpha, jnp.float32))
    adam = network_adam(cfg)
    return SACState(
        policy_params=policy_params,
        q_params=q_params,
        v_params=v_params,
        target_params=target_params,
        policy_opt_state=adam.init(policy_params),
        q_opt_state=adam.init(q_params),
        v_opt_state=adam.init(v_params) if v_params is not None else None,
        log_alpha=log_alpha,
        alpha_opt_state=_ADAM.init(log_alpha),
        hparams=HParams.from_config(cfg, action_size),
        step=jnp.zeros((), jnp.int32),
    )


def _v1_update(nets: SACNetworks, adam, state: SACState, batch: Transition, key: PRNGKey, grad_axis: str | None = None):
    """SAC v1 in the seed's order: Q step; then V and policy, both with the updated Q and one
    shared sample a~ ~ pi(.|s); then Polyak on the target V."""
    hp = state.hparams
    alpha = jnp.exp(state.log_alpha)

    (_, q_aux), q_grads = jax.value_and_grad(losses.v1_q_loss, has_aux=True)(
        state.q_params, state.target_params, batch, nets=nets, gamma=hp.gamma, reward_scale=hp.reward_scale
    )
    q_grads = _mean_over(q_grads, grad_axis)
    q_params, q_opt_state = adam_step(state.q_params, q_grads, state.q_opt_state, hp.q_lr, adam)

    (_, v_aux), v_grads = jax.value_and_grad(losses.v1_v_loss, has_aux=True)(
        state.v_params, state.policy_params, q_params, batch, key, nets=nets, alpha=alpha
    )
    (_, pi_aux), pi_grads = jax.value_and_grad(losses.policy_loss, has_aux=True)(
        state.policy_params, q_params, batch, key, nets=nets, alpha=alpha
    )
    v_grads, pi_grads = _mean_over((v_grads, pi_grads), grad_axis)
    v_params, v_opt_state = adam_step(state.v_params, v_grads, state.v_opt_state, hp.v_lr, adam)
    policy_params, policy_opt_state = adam_step(
        state.policy_params, pi_grads, state.policy_opt_state, hp.policy_lr, adam
    )
    target_params = polyak(state.target_params, v_params, hp.tau)

    new_state = state.replace(
        policy_params=policy_params,
        q_params=q_params,
        v_params=v_params,
        target_params=target_params,
        policy_opt_state=policy_opt_state,
        q_opt_state=q_opt_state,
        v_opt_state=v_opt_state,
        step=state.step + 1,
    )
    metrics = {
        "q_loss": q_aux["q_loss"],
        "v_loss": v_aux["v_loss"],
        "policy_loss": pi_aux["policy_loss"],
        "q_mean": q_aux["q_mean"],
        "v_mean": v_aux["v_mean"],
        "log_prob": jnp.mean(pi_aux["log_prob"]),
        "entropy": -jnp.mean(pi_aux["log_prob"]),
        "alpha": alpha,
    }
    return new_state, _mean_over(metrics, grad_axis)


def _v2_update(
    nets: SACNetworks,
    adam,
    learn_alpha: bool,
    state: SACState,
    batch: Transition,
    key: PRNGKey,
    grad_axis: str | None = None,
):
    """SAC v2: Q step against the target Q; policy step with the updated Q; temperature step
    with that policy sample's log pi; then Polyak on the target Q. alpha in the Q target and
    the policy loss is the value before this update's temperature step."""
    hp = state.hparams
    key_next, key_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    (_, q_aux), q_grads = jax.value_and_grad(losses.v2_q_loss, has_aux=True)(
        state.q_params,
        state.target_params,
        state.policy_params,
        batch,
        key_next,
        nets=nets,
        gamma=hp.gamma,
        alpha=alpha,
        reward_scale=hp.reward_scale,
    )
    q_grads = _mean_over(q_grads, grad_axis)
    q_params, q_opt_state = adam_step(state.q_params, q_grads, state.q_opt_state, hp.q_lr, adam)

    (_, pi_aux), pi_grads = jax.value_and_grad(losses.policy_loss, has_aux=True)(
        state.policy_params, q_params, batch, key_pi, nets=nets, alpha=alpha
    )
    pi_grads = _mean_over(pi_grads, grad_axis)
    policy_params, policy_opt_state = adam_step(
        state.policy_params, pi_grads, state.policy_opt_state, hp.policy_lr, adam
    )

    (alpha_loss, _), alpha_grad = jax.value_and_grad(losses.temperature_loss, has_aux=True)(
        state.log_alpha, pi_aux["log_prob"], hp.target_entropy
    )
    alpha_grad = _mean_over(alpha_grad, grad_axis)
    if learn_alpha:
        log_alpha, alpha_opt_state = adam_step(state.log_alpha, alpha_grad, state.alpha_opt_state, hp.alpha_lr)
    else:
        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state

    target_params = polyak(state.target_params, q_params, hp.tau)
    new_state = state.replace(
        policy_params=policy_params,
        q_params=q_params,
        target_params=target_params,
        policy_opt_state=policy_opt_state,
        q_opt_state=q_opt_state,
        log_alpha=log_alpha,
        alpha_opt_state=alpha_opt_state,
        step=state.step + 1,
    )
    metrics = {
        "q_loss": q_aux["q_loss"],
        "policy_loss": pi_aux["policy_loss"],
        "alpha_loss": alpha_loss,
        "q_mean": q_aux["q_mean"],
        "log_prob": jnp.mean(pi_aux["log_prob"]),
        "entropy": -jnp.mean(pi_aux["log_prob"]),
        "alpha": alpha,
    }
    return new_state, _mean_over(metrics, grad_axis)


def _act(nets: SACNetworks, policy_params: Params, obs: jax.Array, key: PRNGKey, deterministic: bool = False):
    mean, log_std = nets.policy.apply(policy_params, obs)
    if deterministic:
        return distributions.mode(mean)
    action, _ = distributions.sample_and_log_prob(key, mean, log_std)
    return action


def make_sac(cfg: SACConfig, observation_size: int, action_size: int, grad_axis: str | None = None) -> Algorithm:
    """Bind a SAC variant to an env's sizes. `update` is the jitted pure update;
    `update_fn` the same function un-jitted, for composing inside a larger jitted program.

    `grad_axis` names a mapped device axis (shard_map / vmap axis_name) over which gradients and
    metrics are averaged before each optimizer step: data parallelism, where every replica holds
    the same parameters and a share of the batch. `update_fn` must then run inside that axis
    (`update` is only usable when `grad_axis` is None)."""
    if observation_size < 1 or action_size < 1:
        raise ValueError(f"observation_size and action_size must be >= 1, got {observation_size}, {action_size}")
    nets = make_networks(cfg, action_size)
    adam = network_adam(cfg)
    if cfg.algo == "v1":
        update_fn = lambda state, batch, key: _v1_update(nets, adam, state, batch, key, grad_axis)  # noqa: E731
    else:
        update_fn = lambda state, batch, key: _v2_update(  # noqa: E731
            nets, adam, cfg.learn_alpha, state, batch, key, grad_axis
        )

    def init(key: PRNGKey) -> SACState:
        return _init_state(cfg, nets, observation_size, action_size, key)

    def act(policy_params, obs, key=None, deterministic: bool = False):
        return _act(nets, policy_params, obs, key, deterministic)

    return Algorithm(
        name=f"sac_{cfg.algo}",
        config=cfg,
        nets=nets,
        observation_size=observation_size,
        action_size=action_size,
        init=init,
        update=jax.jit(update_fn),
        update_fn=update_fn,
        act=act,
    )
