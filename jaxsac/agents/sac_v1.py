"""SAC v1 (Haarnoja et al. 2018): soft V, twin Q, target V, fixed temperature."""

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
class V1State:
    policy_params: Params
    q_params: Params
    v_params: Params
    target_v_params: Params
    policy_opt_state: Any
    q_opt_state: Any
    v_opt_state: Any
    log_alpha: jax.Array
    hparams: dict


def update(nets, axis_name, state: V1State, batch, key, *, q_loss=losses.v1_q_loss, v_loss=losses.v1_v_loss,
           policy_loss=losses.policy_loss, reduce_target=losses.min_over_critics,
           reduce_policy=losses.min_over_critics, policy: bool = True):
    """The seed's order: Q step; V and policy steps with the updated Q and one shared a~; Polyak.
    A variant may change the losses (with the signatures of `losses`' v1 ones) and the critics'
    reductions for the V target and the policy, as in `sac_v2.update`. `policy=False`: the Q and
    V steps and Polyak alone (the policy stays as it is)."""
    hp = state.hparams
    alpha = jnp.exp(state.log_alpha)
    q_params, q_opt, _, q_aux = core.gradient_step(
        q_loss, state.q_params, state.q_opt_state, hp["q_lr"], state.target_v_params, batch,
        nets=nets, gamma=hp["gamma"], reward_scale=hp["reward_scale"], axis_name=axis_name)
    v_params, v_opt, _, v_aux = core.gradient_step(
        v_loss, state.v_params, state.v_opt_state, hp["v_lr"], state.policy_params, q_params, batch, key,
        nets=nets, alpha=alpha, reduce=functools.partial(reduce_target, hparams=hp), axis_name=axis_name)
    if not policy:
        state = state.replace(q_params=q_params, v_params=v_params, q_opt_state=q_opt, v_opt_state=v_opt,
                              target_v_params=core.polyak(state.target_v_params, v_params, hp["tau"]))
        metrics = {"q_loss": q_aux["q_loss"], "v_loss": v_aux["v_loss"], "q_mean": q_aux["q_mean"],
                   "v_mean": v_aux["v_mean"]}
        return state, core.mean_over(metrics, axis_name)
    policy_params, policy_opt, _, pi_aux = core.gradient_step(
        policy_loss, state.policy_params, state.policy_opt_state, hp["policy_lr"], q_params, batch, key,
        nets=nets, alpha=alpha, reduce=functools.partial(reduce_policy, hparams=hp), axis_name=axis_name)
    state = state.replace(
        policy_params=policy_params, q_params=q_params, v_params=v_params,
        target_v_params=core.polyak(state.target_v_params, v_params, hp["tau"]),
        policy_opt_state=policy_opt, q_opt_state=q_opt, v_opt_state=v_opt)
    metrics = {"q_loss": q_aux["q_loss"], "v_loss": v_aux["v_loss"], "policy_loss": pi_aux["policy_loss"],
               "q_mean": q_aux["q_mean"], "v_mean": v_aux["v_mean"], **sac.policy_metrics(pi_aux, alpha)}
    return state, core.mean_over(metrics, axis_name)


def make(cfg, observation_size: int, action_size: int, axis_name=None, *, traced: tuple[str, ...] = (),
         **recipe) -> core.Agent:
    """SAC v1, or a variant of it: `recipe` and `traced` as in `sac_v2.make`."""
    nets = sac.networks(cfg, action_size, with_v=True)
    names = (*sac.SHARED_HPARAMS, "v_lr", *traced)

    def init(key, hparams) -> V1State:
        key_policy, key_q, key_v = jax.random.split(key, 3)
        obs, action = sac.example_inputs(observation_size, action_size)
        policy_params = nets.policy.init(key_policy, obs)
        q_params = nets.q.init(key_q, obs, action)
        v_params = nets.v.init(key_v, obs)
        return V1State(
            policy_params=policy_params, q_params=q_params, v_params=v_params,
            # A copy: a donated state must not hold one buffer twice.
            target_v_params=jax.tree.map(jnp.copy, v_params),
            policy_opt_state=core.ADAM.init(policy_params), q_opt_state=core.ADAM.init(q_params),
            v_opt_state=core.ADAM.init(v_params), log_alpha=jnp.log(hparams["alpha"]), hparams=hparams)

    return core.Agent(sweepable=names, hparams=lambda c: sac.hparams(c, names), init=init,
                      update=functools.partial(update, nets, axis_name, **recipe),
                      critic_update=functools.partial(update, nets, axis_name, policy=False, **recipe),
                      act=functools.partial(sac.act, nets), policy_params=lambda s: s.policy_params)


registry.register("v1", make, default_presets={"Pendulum-v1": "pendulum-v1"})
