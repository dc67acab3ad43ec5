"""Agents behind one small interface (`core.Agent`) and a registry by `--algo` name (`registry`);
importing this package registers SAC v1 and v2."""

from jaxsac.agents import sac_v1, sac_v2  # noqa: F401  (registers "v1" and "v2")
from jaxsac.agents.core import Agent, gradient_step, polyak
from jaxsac.agents.registry import make, names, register

__all__ = ["Agent", "gradient_step", "make", "names", "polyak", "register"]
