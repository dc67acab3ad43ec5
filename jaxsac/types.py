"""Shared record types. Time indices are named `obs` / `next_obs` everywhere."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax

PRNGKey = jax.Array
Params = Any


class Transition(NamedTuple):
    """One environment transition (or a batch). `terminated` is 1.0 at a true terminal state (no
    bootstrap); a time-limit truncation is not terminal: it bootstraps from its real `next_obs`."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
