"""SAC losses as pure functions `loss(params, ..., batch, key) -> (loss, aux)`, named after the
equations of Haarnoja et al. 2018 (v1) and 2018b (v2); expectations over D are batch means. The
twin critics' errors are summed, so one step on the sum is one step on each critic's own loss.
Hyperparameters may be traced arrays, so a population can differ in them under `vmap`.

Where the critics' values meet (the Q or V target, the policy's objective) a `reduce(q, key)`
maps the ensemble's [critics, batch] values to [batch]: the papers' minimum by default, another
reduction for a variant (REDQ: the minimum over a random subset, the mean for the policy); `key`
is its own, derived from the loss's key, so a reduction that draws nothing leaves every bit as it was.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from jaxsac import distributions
from jaxsac.types import Params, PRNGKey, Transition


@flax.struct.dataclass
class SACNetworks:
    """The modules whose `apply` the losses call (static). `v` is None for SAC v2."""

    policy: nn.Module = flax.struct.field(pytree_node=False)
    q: nn.Module = flax.struct.field(pytree_node=False)
    v: Any = flax.struct.field(pytree_node=False, default=None)


def sample_policy(nets: SACNetworks, policy_params: Params, obs: jax.Array, key: PRNGKey):
    """a~ = tanh(mean + std * eps) with its summed log pi(a~|s); eps drawn per element."""
    mean, log_std = nets.policy.apply(policy_params, obs)
    return distributions.sample_and_log_prob(key, mean, log_std)


def min_over_critics(q: jax.Array, key: PRNGKey = None, hparams: dict = None) -> jax.Array:
    """min_i Q_i over the ensemble's axis 0 (the SAC papers' clipped double Q)."""
    return jnp.min(q, axis=0)


def mean_over_critics(q: jax.Array, key: PRNGKey = None, hparams: dict = None) -> jax.Array:
    """1/N sum_i Q_i over the ensemble's axis 0 (REDQ's policy objective)."""
    return jnp.mean(q, axis=0)


Reduce = Callable[[jax.Array, PRNGKey], jax.Array]


def reduced_q(nets: SACNetworks, q_params: Params, obs: jax.Array, action: jax.Array, key: PRNGKey,
              reduce: Reduce = min_over_critics) -> jax.Array:
    """reduce_i Q_theta_i(s, a) over the critic ensemble, with a key of its own derived from `key`."""
    return reduce(nets.q.apply(q_params, obs, action), jax.random.fold_in(key, 1))


def critic_regression(q_params: Params, nets: SACNetworks, batch: Transition, target: jax.Array):
    """sum_i 1/2 E_D[(Q_theta_i(s, a) - target)^2] and its aux metrics (target held fixed)."""
    target = jax.lax.stop_gradient(target)
    q = nets.q.apply(q_params, batch.obs, batch.action)
    loss = 0.5 * jnp.sum(jnp.mean(jnp.square(q - target), axis=-1))
    return loss, {"q_loss": loss, "q_mean": jnp.mean(q), "q_target_mean": jnp.mean(target)}


def v1_q_loss(q_params: Params, target_v_params: Params, batch: Transition, *, nets: SACNetworks,
              gamma: jax.Array | float, reward_scale: jax.Array | float = 1.0):
    """J_Q(theta) = E_D[1/2 (Q_theta(s, a) - Q^(s, a))^2], Q^ = reward_scale r + gamma (1 - terminated)
    V_psibar(s'); a truncated transition (terminated 0) bootstraps from its real next observation."""
    v_next = nets.v.apply(target_v_params, batch.next_obs)
    target = reward_scale * batch.reward + gamma * (1.0 - batch.terminated) * v_next
    return critic_regression(q_params, nets, batch, target)


def v1_v_loss(v_params: Params, policy_params: Params, q_params: Params, batch: Transition, key: PRNGKey, *,
              nets: SACNetworks, alpha: jax.Array | float = 1.0, reduce: Reduce = min_over_critics):
    """J_V(psi) = E_D[1/2 (V_psi(s) - E_{a~pi}[min_i Q_theta_i(s, a) - alpha log pi(a|s)])^2], one a~
    per state (the same key as `policy_loss` gives the same a~, as the seed's update shares one)."""
    action, log_prob = sample_policy(nets, policy_params, batch.obs, key)
    target = jax.lax.stop_gradient(reduced_q(nets, q_params, batch.obs, action, key, reduce) - alpha * log_prob)
    v = nets.v.apply(v_params, batch.obs)
    loss = 0.5 * jnp.mean(jnp.square(v - target))
    return loss, {"v_loss": loss, "v_mean": jnp.mean(v)}


def policy_loss(policy_params: Params, q_params: Params, batch: Transition, key: PRNGKey, *, nets: SACNetworks,
                alpha: jax.Array | float = 1.0, reduce: Reduce = min_over_critics):
    """J_pi(phi) = E_{s~D, eps~N}[alpha log pi_phi(f_phi(eps; s) | s) - min_i Q_theta_i(s, f_phi(eps; s))]
    (v1 and v2); aux carries log pi, held fixed, for the temperature loss."""
    action, log_prob = sample_policy(nets, policy_params, batch.obs, key)
    q = reduced_q(nets, q_params, batch.obs, action, key, reduce)
    loss = jnp.mean(alpha * log_prob - q)
    aux = {"policy_loss": loss, "log_prob": jax.lax.stop_gradient(log_prob)}
    return loss, aux


def v2_q_loss(q_params: Params, target_q_params: Params, policy_params: Params, batch: Transition, key: PRNGKey, *,
              nets: SACNetworks, gamma: jax.Array | float, alpha: jax.Array | float,
              reward_scale: jax.Array | float = 1.0, reduce: Reduce = min_over_critics):
    """J_Q(theta) = E_D[1/2 (Q_theta(s, a) - y)^2] (v2 paper eq. 5-6), a' ~ pi(.|s'),
    y = reward_scale r + gamma (1 - terminated) (min_i Q_thetabar_i(s', a') - alpha log pi(a'|s'))."""
    next_action, next_log_prob = sample_policy(nets, policy_params, batch.next_obs, key)
    next_v = reduced_q(nets, target_q_params, batch.next_obs, next_action, key, reduce) - alpha * next_log_prob
    target = reward_scale * batch.reward + gamma * (1.0 - batch.terminated) * next_v
    return critic_regression(q_params, nets, batch, target)


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: jax.Array | float):
    """J(alpha) = E_{a~pi}[-alpha log pi(a|s) - alpha Hbar] (v2 paper eq. 18) on log alpha, log pi
    held fixed: its gradient drives the policy entropy -E[log pi] towards the target Hbar."""
    loss = -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))
    return loss, {"alpha_loss": loss}
