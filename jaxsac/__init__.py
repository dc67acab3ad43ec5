"""jaxsac: Soft Actor-Critic (v1 and v2) in JAX/Flax.

`jaxsac.train(config)` is the training function (the module of the same name is
`jaxsac.train` in `sys.modules`; import its contents with `from jaxsac.train import ...`).
"""

from jaxsac.algorithms import Algorithm, SACState, make_sac
from jaxsac.config import ConfigError, SACConfig, TrainConfig
from jaxsac.types import Transition
from jaxsac.train import Trainer, TrainResult, TrainState, make_train, train  # noqa: E402  (rebinds jaxsac.train)

__all__ = [
    "Algorithm",
    "ConfigError",
    "SACConfig",
    "SACState",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "Trainer",
    "Transition",
    "make_sac",
    "make_train",
    "train",
]
__version__ = "0.1.0"
