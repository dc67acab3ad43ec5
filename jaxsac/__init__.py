"""jaxsac: Soft Actor-Critic (v1 and v2) in JAX/Flax.

`jaxsac.train(config)` is the training function (the module of the same name is
`jaxsac.train` in `sys.modules`; import its contents with `from jaxsac.train import ...`).
"""

from jaxsac.algorithms import Algorithm, SACState, make_sac
from jaxsac.config import ConfigError, SACConfig, TrainConfig
from jaxsac.types import Transition
from jaxsac.train import Trainer, TrainResult, TrainState, make_train, train  # noqa: E402  (rebinds jaxsac.train)

# Loaded on first use: `python -m jaxsac.sweep` must find jaxsac.sweep not yet imported, and
# plain training need not import the scale-out code. The sweep itself is
# `jaxsac.sweep.sweep(base, grid=...)` (`jaxsac.sweep` is the module).
_LAZY = {
    "parallel": ("jaxsac.parallel", None),
    "sweep": ("jaxsac.sweep", None),
    "DataParallelResult": ("jaxsac.parallel", "DataParallelResult"),
    "train_data_parallel": ("jaxsac.parallel", "train_data_parallel"),
    "SweepResult": ("jaxsac.sweep", "SweepResult"),
}


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'jaxsac' has no attribute {name!r}")
    import importlib

    module, attr = _LAZY[name]
    value = importlib.import_module(module)
    return value if attr is None else getattr(value, attr)


__all__ = [
    "Algorithm",
    "ConfigError",
    "DataParallelResult",
    "SACConfig",
    "SACState",
    "SweepResult",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "Trainer",
    "Transition",
    "make_sac",
    "make_train",
    "parallel",
    "sweep",
    "train",
    "train_data_parallel",
]
__version__ = "0.1.0"
