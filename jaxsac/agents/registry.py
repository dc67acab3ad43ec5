"""The registry of agents by `--algo` name: SAC v1 and v2, and variants of other packages. A
variant is found the way Python finds plugins, by the entry points of the group `jaxsac.agents`
(name: the algo, value: the module that registers it when imported), loaded when first asked
for; code that is not installed is named as modules with `--plugin MODULE` or
`JAXSAC_PLUGINS=mod1,mod2`. A run records where its variant came from (`origin`), so that eval,
render and resume load it again."""

from __future__ import annotations

import dataclasses
import functools
import importlib
import os
import sys
from typing import Callable, Mapping, Optional, Sequence

from jaxsac.config import ConfigError, TrainConfig

GROUP = "jaxsac.agents"
ENV_VAR = "JAXSAC_PLUGINS"
HOW = f"install its package, or load its module with --plugin MODULE or {ENV_VAR}=MODULE"


@dataclasses.dataclass(frozen=True)
class Variant:
    """A registered agent: `make(cfg, observation_size, action_size, axis_name) -> Agent`, the
    config class of its runs (TrainConfig, or a subclass with the variant's own fields), its
    presets (name -> env -> field values), the preset it starts from on an env without --preset,
    and the module that registered it."""

    name: str
    make: Callable
    config: type
    presets: Mapping[str, Callable[[str], dict]]
    default_presets: Mapping[str, str]
    module: str


_VARIANTS: dict[str, Variant] = {}


class PluginError(ConfigError):
    """A variant that cannot be loaded; `cause`: the import's error in one line."""

    def __init__(self, message: str, cause: str = ""):
        super().__init__(message)
        self.cause = cause


def register(name: str, make: Callable, *, config: Optional[type] = None,
             presets: Optional[Mapping[str, Callable[[str], dict] | dict]] = None,
             default_presets: Optional[Mapping[str, str]] = None) -> None:
    """Make `--algo name` build agents with `make(cfg, observation_size, action_size, axis_name)`.

    `config`: a frozen subclass of TrainConfig whose own fields are the variant's settings
    (flags, config.json, sweeps where `Agent.sweepable` names them); its `algo` defaults to
    `name`. `presets`: name -> field values, or env -> field values (their algo is `name`).
    `default_presets`: env -> the preset `--algo name` starts from on it without --preset.
    A name is registered once; only its own module may register it again (a reload)."""
    from jaxsac import presets as library

    module = sys._getframe(1).f_globals.get("__name__", "?")
    config = TrainConfig if config is None else config
    old = _VARIANTS.get(name)
    if old is not None and old.module != module:
        raise ValueError(f"algo {name!r} is already registered by {old.module}; register this one under another name")
    if not (isinstance(config, type) and issubclass(config, TrainConfig) and dataclasses.is_dataclass(config)):
        raise TypeError(f"config of algo {name!r} must be a dataclass subclass of TrainConfig, got {config!r}")
    if config is not TrainConfig and {f.name: f.default for f in dataclasses.fields(config)}["algo"] != name:
        raise ValueError(f"{config.__qualname__}.algo must default to {name!r}")
    table = {p: functools.partial(_preset, values, name) for p, values in (presets or {}).items()}
    taken = set(library.PRESETS).union(*(v.presets for v in _VARIANTS.values() if v.name != name)) & set(table)
    if taken:
        raise ValueError(f"preset {sorted(taken)[0]!r} of algo {name!r} is already defined")
    unknown = set((default_presets or {}).values()) - set(table) - set(library.PRESETS)
    if unknown:
        raise ValueError(f"default preset {sorted(unknown)[0]!r} of algo {name!r} is not a preset")
    _VARIANTS[name] = Variant(name, make, config, table, dict(default_presets or {}), module)


def _preset(values, algo: str, env: str) -> dict:
    return dict(values(env) if callable(values) else values, algo=algo)


@functools.cache
def entry_points() -> dict:
    """The installed variants, name -> entry point (metadata only: nothing is imported)."""
    from importlib.metadata import entry_points as found
    out: dict = {}
    for ep in found(group=GROUP):
        out.setdefault(ep.name, ep)
    return out


def names() -> list[str]:
    """The registered variants, then the installed ones not loaded yet."""
    return [*_VARIANTS, *(n for n in entry_points() if n not in _VARIANTS)]


def loaded() -> list[Variant]:
    return list(_VARIANTS.values())


def load_installed() -> None:
    """Load every installed variant, for a listing (--help, presets); one that fails is left out."""
    for name in names():
        try:
            variant(name)
        except PluginError:
            pass


def variant(name: str, origin: Optional[dict] = None) -> Variant:
    """The variant `name`, loading its package's entry point, or else the module `origin` (a
    run's record of where it came from) names; a one-line ConfigError where neither registers it."""
    if name in _VARIANTS:
        return _VARIANTS[name]
    ep = entry_points().get(name)
    module = ep.module if ep is not None else (origin or {}).get("module")
    if module is None:
        raise ConfigError(f"algo must be one of {', '.join(names())}, got {name!r} (another package's variant: {HOW})")
    where = (f"the entry point {name} = {ep.value} of {ep.dist.name if ep.dist else 'an installed package'}"
             if ep is not None else f"module {module}")
    if module == "__main__":
        raise PluginError(f"this run's algo {name} was registered by a script, which cannot be imported again; "
                          f"move it into a module and load that with --plugin MODULE or {ENV_VAR}=MODULE")
    try:
        import_modules([module], where)
    except PluginError as error:
        if ep is not None:
            raise
        dist = (origin or {}).get("distribution")
        raise PluginError(f"this run's algo {name} comes from module {module}"
                          f"{f' (distribution {dist})' if dist else ''}, which cannot be imported ({error.cause}); "
                          f"install {dist or 'its package'}, or load the module with --plugin {module} or "
                          f"{ENV_VAR}={module}") from None
    if name not in _VARIANTS:
        raise PluginError(f"{where} does not register algo {name} (jaxsac.agents.register)")
    return _VARIANTS[name]


def import_modules(modules: Sequence[str], where: str) -> None:
    """Import each module (they register variants). The current directory is searched last, as
    `python -m` would; a module that fails: a one-line PluginError naming it and `where`."""
    if modules and os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception as error:  # a plugin's own bug: one line, not a traceback
            cause = f"{type(error).__name__}: {' '.join(str(error).split())}"
            raise PluginError(f"cannot import {module} ({where}): {cause}", cause) from None


def load_named(flags: Sequence[str] = ()) -> None:
    """Import the modules of `JAXSAC_PLUGINS` (comma-separated) and of `--plugin` flags."""
    env = [m.strip() for m in os.environ.get(ENV_VAR, "").split(",") if m.strip()]
    import_modules(env, ENV_VAR)
    import_modules(flags, "--plugin")


def config_class(name: str, origin: Optional[dict] = None) -> type:
    return variant(name, origin).config


def origin(name: str) -> dict:
    """Where variant `name` came from, for its runs' config.json."""
    module = variant(name).module
    dist = "jaxsac" if module.startswith("jaxsac.") else next(
        (ep.dist.name for ep in entry_points().values() if ep.module == module and ep.dist), None)
    version = None
    if dist is not None:
        from importlib.metadata import PackageNotFoundError, version as version_of
        try:
            version = version_of(dist)
        except PackageNotFoundError:
            pass
    return {"algo": name, "module": module, "distribution": dist, "version": version}


def make(cfg, observation_size: int, action_size: int, axis_name: Optional[str] = None):
    """The agent of `cfg.algo`; gradients and metrics are averaged over the replicas' `axis_name`."""
    if observation_size < 1 or action_size < 1:
        raise ValueError(f"observation_size and action_size must be >= 1, got {observation_size}, {action_size}")
    agent = variant(cfg.algo).make(cfg, observation_size, action_size, axis_name)
    return dataclasses.replace(agent, name=cfg.algo)
