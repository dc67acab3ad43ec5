"""jaxsac: Soft Actor-Critic (v1 and v2) in JAX/Flax."""

from jaxsac.types import Transition

__all__ = ["Transition"]
__version__ = "0.1.0"
