"""SAC v2 (Haarnoja et al. 2018b): twin Q with target Q, learned temperature, no V."""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from jaxsac import losses
from jaxsac.agents import core, registry, sac
from jaxsac.types import Params


@flax.struct.dataclass
class V2State:
    policy_params: Params
    q_params: Params
    target_q_params: Params
    policy_opt_state: Any
    q_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any
    hparams: dict


def update(nets, learn_alpha: bool, axis_name, state: V2State, batch, key, *, q_loss=losses.v2_q_loss,
           policy_loss=losses.policy_loss, reduce_target=losses.min_over_critics,
           reduce_policy=losses.min_over_critics, policy: bool = True):
    """Q step against the target Q; policy step with the updated Q; temperature step with that
    sample's log pi; Polyak. The Q target and policy loss use alpha from before the update.
    `policy=False`: the Q step and Polyak alone (the policy and temperature stay as they are).
    A variant may change the losses (with the signatures of `losses.v2_q_loss` and
    `losses.policy_loss`) and how the critics' values are reduced for the Q target and for the
    policy: `reduce(q [critics, batch], key, hparams) -> [batch]`, hparams the traced ones."""
    hp = state.hparams
    key_next, key_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)
    q_params, q_opt, _, q_aux = core.gradient_step(
        q_loss, state.q_params, state.q_opt_state, hp["q_lr"], state.target_q_params,
        state.policy_params, batch, key_next, nets=nets, gamma=hp["gamma"], alpha=alpha,
        reward_scale=hp["reward_scale"], reduce=functools.partial(reduce_target, hparams=hp), axis_name=axis_name)
    if not policy:
        state = state.replace(q_params=q_params, q_opt_state=q_opt,
                              target_q_params=core.polyak(state.target_q_params, q_params, hp["tau"]))
        return state, core.mean_over({"q_loss": q_aux["q_loss"], "q_mean": q_aux["q_mean"]}, axis_name)
    policy_params, policy_opt, _, pi_aux = core.gradient_step(
        policy_loss, state.policy_params, state.policy_opt_state, hp["policy_lr"], q_params, batch, key_pi,
        nets=nets, alpha=alpha, reduce=functools.partial(reduce_policy, hparams=hp), axis_name=axis_name)
    log_alpha, alpha_opt, alpha_loss, _ = core.gradient_step(
        losses.temperature_loss, state.log_alpha, state.alpha_opt_state, hp["alpha_lr"], pi_aux["log_prob"],
        hp["target_entropy"], axis_name=axis_name)
    if not learn_alpha:
        log_alpha, alpha_opt = state.log_alpha, state.alpha_opt_state
    state = state.replace(
        policy_params=policy_params, q_params=q_params,
        target_q_params=core.polyak(state.target_q_params, q_params, hp["tau"]),
        policy_opt_state=policy_opt, q_opt_state=q_opt, log_alpha=log_alpha, alpha_opt_state=alpha_opt)
    metrics = {"q_loss": q_aux["q_loss"], "policy_loss": pi_aux["policy_loss"], "alpha_loss": alpha_loss,
               "q_mean": q_aux["q_mean"], **sac.policy_metrics(pi_aux, alpha)}
    return state, core.mean_over(metrics, axis_name)


def make(cfg, observation_size: int, action_size: int, axis_name=None, *, traced: tuple[str, ...] = (),
         **recipe) -> core.Agent:
    """SAC v2, or a variant of it: `recipe` are `update`'s keyword arguments, `traced` the
    variant's own config fields that its recipe reads from the hparams (a sweep may vary them)."""
    nets = sac.networks(cfg, action_size, with_v=False)
    names = sac.SHARED_HPARAMS + (("alpha_lr", "target_entropy", "target_entropy_per_action") if cfg.learn_alpha else ())
    names += tuple(traced)

    def hparams(c) -> dict:
        values = sac.hparams(c, (*sac.SHARED_HPARAMS, "alpha_lr", *traced))
        return dict(values, target_entropy=c.target_entropy_for(action_size))

    def init(key, hp) -> V2State:
        key_policy, key_q, _ = jax.random.split(key, 3)
        obs, action = sac.example_inputs(observation_size, action_size)
        policy_params = nets.policy.init(key_policy, obs)
        q_params = nets.q.init(key_q, obs, action)
        log_alpha = jnp.log(hp["alpha"])
        return V2State(
            policy_params=policy_params, q_params=q_params, target_q_params=jax.tree.map(jnp.copy, q_params),
            policy_opt_state=core.ADAM.init(policy_params), q_opt_state=core.ADAM.init(q_params),
            log_alpha=log_alpha, alpha_opt_state=core.ADAM.init(log_alpha), hparams=hp)

    return core.Agent(sweepable=names, hparams=hparams, init=init,
                      update=functools.partial(update, nets, cfg.learn_alpha, axis_name, **recipe),
                      critic_update=functools.partial(update, nets, cfg.learn_alpha, axis_name, policy=False, **recipe),
                      act=functools.partial(sac.act, nets), policy_params=lambda s: s.policy_params)


registry.register("v2", make, default_presets={"Pendulum-v1": "pendulum-v2"})
