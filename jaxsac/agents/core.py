"""The interface every agent implements and the update helpers they share. The rest of jaxsac
sees an agent only through `Agent`; a variant registers its `make` by name (`registry`)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import optax

from jaxsac.types import Params, PRNGKey, Transition

# Adam with PyTorch's defaults, followed by `-lr` applied by hand: every learning rate is then
# a traced value, so members of a population may differ in it inside one vmapped program.
ADAM = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8)


@dataclasses.dataclass(frozen=True)
class Agent:
    """An agent bound to one observation and action size.

    hparams(cfg) -> {name: float}   the traced hyperparameters, read from a config
    init(key, hparams) -> state     hparams as float32 scalars (arrays under vmap)
    update(state, batch, key) -> (state, metrics)   pure; metrics are float32 scalars
    act(policy_params, obs, key, deterministic) -> action in [-1, 1]
    policy_params(state) -> the parameters `act` needs
    critic_update(state, batch, key) -> (state, metrics)   `update` with the policy and the
        temperature left as they are (`policy_delay`); None where the agent has no such step
    sweepable: the config fields that enter only through `hparams` (a sweep may vary them)
    name: the algo it is registered under (set by `jaxsac.agents.make`)
    """

    sweepable: tuple[str, ...]
    hparams: Callable[[Any], dict]
    init: Callable[[PRNGKey, dict], Any]
    update: Callable[[Any, Transition, PRNGKey], tuple[Any, dict]]
    act: Callable[..., jax.Array]
    policy_params: Callable[[Any], Params]
    critic_update: Optional[Callable[[Any, Transition, PRNGKey], tuple[Any, dict]]] = None
    name: str = ""

    def init_from(self, key: PRNGKey, cfg, dtype=jnp.float32):
        """`init` with the hyperparameters of `cfg`."""
        return self.init(key, {k: jnp.asarray(v, dtype) for k, v in self.hparams(cfg).items()})


def mean_over(tree, axis_name: Optional[str]):
    return tree if axis_name is None else jax.lax.pmean(tree, axis_name)


def adam_step(params: Params, grads: Params, opt_state, lr: jax.Array):
    """params - lr * adam_direction(grads)."""
    direction, opt_state = ADAM.update(grads, opt_state, params)
    return jax.tree.map(lambda p, d: p - lr * d, params, direction), opt_state


def gradient_step(loss_fn: Callable, params: Params, opt_state, lr: jax.Array, *args,
                  axis_name: Optional[str] = None, **kwargs):
    """loss_fn(params, *args, **kwargs) = (loss, aux) -> gradient -> mean over the replicas -> Adam
    step. Returns (params, opt_state, loss, aux)."""
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args, **kwargs)
    params, opt_state = adam_step(params, mean_over(grads, axis_name), opt_state, lr)
    return params, opt_state, loss, aux


def polyak(target: Params, online: Params, tau: jax.Array) -> Params:
    """target <- tau * online + (1 - tau) * target."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)
