"""Shared record types. Time indices are named `obs` / `next_obs` everywhere."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax

PRNGKey = jax.Array
Params = Any


class Transition(NamedTuple):
    """One environment transition (or a batch of them, with leading axes).

    `terminated` is 1.0 where the episode reached a true terminal state: such a transition does
    not bootstrap. A time-limit truncation is *not* terminal: its `next_obs` is the real last
    observation and its target bootstraps from it.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
