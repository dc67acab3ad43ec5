"""REDQ (Chen et al. 2021): SAC v2 with an ensemble of N critics, the Q target the minimum over a
random subset of M of them, the policy objective their mean. A jaxsac variant in its own package."""

import dataclasses

import jax
import jax.numpy as jnp

import jaxsac
from jaxsac import losses, presets
from jaxsac.agents import sac_v2


@dataclasses.dataclass(frozen=True)
class REDQConfig(jaxsac.TrainConfig):
    """A REDQ run: every shared setting, and REDQ's own."""

    algo: str = "redq"
    num_critics: int = 10
    """Critics in the ensemble (REDQ's N; the paper's 10)."""
    subset_size: int = 2
    """REDQ: critics in the random subset whose minimum is the Q target (its M, 1 .. N; traced, so a
    sweep may vary it)."""

    def __post_init__(self):
        super().__post_init__()
        if not (type(self.subset_size) is int and 1 <= self.subset_size <= self.num_critics):
            raise jaxsac.ConfigError(f"subset_size must be an integer in 1 .. num_critics ({self.num_critics}), "
                                     f"got {self.subset_size!r}")


def subset_min(q, key, hparams):
    """min over a random subset of M of the N critics, one subset per batch: the critics whose
    rank in a random order is below M (a mask, so that M may be traced)."""
    inside = jax.random.permutation(key, q.shape[0]) < hparams["subset_size"]
    return jnp.min(jnp.where(inside[:, None], q, jnp.inf), axis=0)


def make(cfg, observation_size, action_size, axis_name=None):
    return sac_v2.make(cfg, observation_size, action_size, axis_name, traced=("subset_size",),
                       reduce_target=subset_min, reduce_policy=losses.mean_over_critics)


# SAC v2's Pendulum settings with the paper's ensemble (10 critics, subsets of 2); its update-to-data
# ratio of 20 is --updates-per-iteration 20.
PENDULUM = dict(presets.resolve("pendulum-v2"), num_critics=10, subset_size=2)

jaxsac.agents.register("redq", make, config=REDQConfig, presets={"pendulum-redq": PENDULUM},
                       default_presets={"Pendulum-v1": "pendulum-redq"})
