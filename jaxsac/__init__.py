"""jaxsac: Soft Actor-Critic (v1 and v2) in JAX/Flax. `jaxsac.train(config, members=None, out=None,
...)` trains a population (one agent by default); `jaxsac.agents.register` adds a variant."""

from jaxsac import agents
from jaxsac.agents import Agent
from jaxsac.config import ConfigError, SACConfig, TrainConfig
from jaxsac.loop import LoopState, make_loop
from jaxsac.run.driver import Result, train
from jaxsac.types import Transition

__all__ = ["Agent", "ConfigError", "LoopState", "Result", "SACConfig", "TrainConfig", "Transition", "agents",
           "make_loop", "train"]
__version__ = "0.2.0"
