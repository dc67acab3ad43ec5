"""MuJoCo Playground 0.2.0's DM Control Suite envs as `RawEnv`s (its Menagerie-based ones are refused);
the README's "MuJoCo Playground environments" section gives the contract."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import math
import os
import sys
import warnings
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxsac.envs.base import RawEnv, check_positive_int

PLAYGROUND_VERSION = "0.2.0"
IMPLS = ("jax", "warp")

# `mujoco_playground.registry.dm_control_suite.ALL_ENVS` of playground 0.2.0, kept here so that
# listing names does not import Playground (tests check it against the installed registry).
DMC_ENVS = (
    "AcrobotSwingup", "AcrobotSwingupSparse", "BallInCup", "CartpoleBalance", "CartpoleBalanceSparse",
    "CartpoleSwingup", "CartpoleSwingupSparse", "CheetahRun", "FingerSpin", "FingerTurnEasy",
    "FingerTurnHard", "FishSwim", "HopperHop", "HopperStand", "HumanoidStand", "HumanoidWalk",
    "HumanoidRun", "PendulumSwingup", "PointMass", "ReacherEasy", "ReacherHard", "SwimmerSwimmer6",
    "WalkerRun", "WalkerStand", "WalkerWalk",
)

# Playground 0.2.0's locomotion and manipulation envs: all built from MuJoCo Menagerie's robots.
MENAGERIE_ENVS = (
    "ApolloJoystickFlatTerrain", "BarkourJoystick", "BerkeleyHumanoidJoystickFlatTerrain",
    "BerkeleyHumanoidJoystickRoughTerrain", "G1JoystickFlatTerrain", "G1JoystickRoughTerrain",
    "Go1JoystickFlatTerrain", "Go1JoystickRoughTerrain", "Go1Getup", "Go1Handstand", "Go1Footstand",
    "H1InplaceGaitTracking", "H1JoystickGaitTracking", "Op3Joystick", "SpotFlatTerrainJoystick",
    "SpotGetup", "SpotJoystickGaitTracking", "T1JoystickFlatTerrain", "T1JoystickRoughTerrain",
    "AlohaHandOver", "AlohaSinglePegInsertion", "PandaPickCube", "PandaPickCubeOrientation",
    "PandaPickCubeCartesian", "PandaOpenCabinet", "PandaRobotiqPushCube", "LeapCubeReorient",
    "LeapCubeRotateZAxis", "AeroCubeRotateZAxis",
)

_MENAGERIE_REASON = (
    "needs MuJoCo Menagerie's robot assets, which the playground 0.2.0 wheel does not ship "
    "(Playground clones them with git on first load); jaxsac runs Playground's DM Control Suite envs"
)

INSTALL_HINT = f"pip install 'jaxsac[playground]' (playground=={PLAYGROUND_VERSION})"
# Set (to anything but 0) to keep MuJoCo Warp's own message at each step it warns about.
WARP_MESSAGES = "JAXSAC_WARP_MESSAGES"
# What jaxsac says of the steps MuJoCo Warp warns about (`RawEnv.step_warnings`).
_SEE = f"{WARP_MESSAGES}=1 prints Warp's own message at each"
WARP_WARNINGS = {
    "solver_limit": ("MuJoCo Warp's solver stopped at its iteration limit", "", _SEE),
    "pool_overflow": ("MuJoCo Warp dropped contacts or constraints that did not fit its pools",
                      " (the env config's njmax, naconmax)", _SEE),
}


def is_playground(name: str) -> bool:
    return name in DMC_ENVS or name in MENAGERIE_ENVS


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def installed() -> bool:
    return _found("mujoco_playground")


def names() -> tuple[str, ...]:
    return DMC_ENVS if installed() else ()


def refused() -> dict[str, str]:
    return {name: _MENAGERIE_REASON for name in MENAGERIE_ENVS}


def refusal(name: str) -> Optional[str]:
    if name in MENAGERIE_ENVS:
        return f"MuJoCo Playground env {name!r} {_MENAGERIE_REASON}"
    if not installed():
        return f"env {name!r} is a MuJoCo Playground env; install Playground with {INSTALL_HINT}"
    return None


def warp_installed() -> bool:
    return _found("warp")


def cuda_gpu() -> bool:
    try:
        return len(jax.devices("cuda")) > 0
    except RuntimeError:
        return False


def default_impl() -> str:
    return "warp" if cuda_gpu() and warp_installed() else "jax"


def resolve_impl(impl: Optional[str]) -> str:
    """`impl` checked, or the machine's default when None; a one-line ValueError otherwise."""
    if impl is None:
        return default_impl()
    if impl not in IMPLS:
        raise ValueError(f"unknown impl {impl!r}; valid impls: {', '.join(IMPLS)}")
    if impl == "warp" and not (warp_installed() and _warp_importable()):
        raise ValueError("impl 'warp' needs warp-lang, which is not installed or does not import here; install it "
                         "with pip install 'jaxsac[warp]', or choose impl 'jax'")
    return impl


def _warp_importable() -> bool:
    try:
        with quiet():
            import warp  # noqa: F401
    except (ImportError, RuntimeError, OSError):
        return False
    return True


@contextlib.contextmanager
def quiet():
    """Swallow what Playground, MJX, Warp and MuJoCo print or warn (MuJoCo: also into MUJOCO_LOG.TXT)."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import mujoco
            previous = mujoco.get_mju_user_warning()
            mujoco.set_mju_user_warning(lambda message: None)
            try:
                yield
            finally:
                mujoco.set_mju_user_warning(previous)


class _DeferredTorch:
    """Stands for `torch` in Playground's torch wrapper until that wrapper first uses it.

    Playground imports `torch` at its own import whenever it is installed, for a wrapper jaxsac
    never calls; a CUDA build of torch takes seconds to import. The wrapper still works: its first
    use of `torch` imports it and puts the real module in the proxy's place.
    """

    def __init__(self, module):
        self._module = module

    def __getattr__(self, name):
        import torch

        self._module.torch = torch
        return getattr(torch, name)


def _import_playground():
    """Import `mujoco_playground` without importing `torch` (unless something imported it before)."""
    if "mujoco_playground" in sys.modules or "torch" in sys.modules:
        import mujoco_playground

        return mujoco_playground
    sys.modules["torch"] = None  # `import torch` raises ImportError meanwhile; Playground catches it
    try:
        import mujoco_playground
    finally:
        if sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]
    wrapper_torch = sys.modules.get("mujoco_playground._src.wrapper_torch")
    if wrapper_torch is not None and getattr(wrapper_torch, "torch", 0) is None and importlib.util.find_spec("torch"):
        wrapper_torch.torch = _DeferredTorch(wrapper_torch)
    return mujoco_playground


def registry():
    """`mujoco_playground.registry`, imported quietly on first use (Warp told to stay quiet too)."""
    with quiet():
        playground_registry = _import_playground().registry
        warp = sys.modules.get("warp")
        if warp is not None and hasattr(warp, "config"):
            warp.config.quiet = True  # no "Warp initialized" banner
            warp.config.log_level = getattr(warp, "LOG_WARNING", 30)  # no line per kernel module loaded
    return playground_registry


def _init_warp() -> None:
    """Initialise Warp with its native output swallowed too (without a CUDA driver it warns from C)."""
    import warp
    sys.stdout.flush(), sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as devnull, quiet():
            os.dup2(devnull.fileno(), 1), os.dup2(devnull.fileno(), 2)
            warp.init()
    finally:
        os.dup2(saved[0], 1), os.dup2(saved[1], 2)
        os.close(saved[0]), os.close(saved[1])


def _is_none(x) -> bool:
    return x is None


def _typed_as_inputs(tree):
    """A fresh reset's state typed as the state a program is given: strongly typed and, on one
    device, placed on the programs' mesh.

    Inside a program a value carries the placement of the inputs it is computed from, and a
    reset's leaves that are the model's constants carry none (some are weakly typed too). The
    chunk steps states that came in as its input, the evaluation steps fresh resets: without this
    their steps' types differ, and the evaluation traced Playground's step a second time. With one
    device the placement constraint is free; with more it would gather the agents' states, so
    none is set there."""
    def strong(x):
        return jax.lax.convert_element_type(x, x.dtype) if jax.typeof(x).weak_type else x

    tree = jax.tree.map(strong, tree)
    if jax.device_count() != 1:
        return tree
    from jaxsac.run.population import make_mesh

    placed = NamedSharding(make_mesh(1), PartitionSpec())
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, placed), tree)


def _overflow_bits(env) -> dict[str, int]:
    """The bits of MuJoCo Warp's overflow mask that jaxsac counts instead of letting Warp print
    them, per kind of `WARP_WARNINGS`. Solver: "solver or linesearch iterations limit reached"
    (Playground's DMC models allow 4 solver iterations for speed). Pool: contacts or constraints
    that did not fit the pools preallocated for them (njmax, naconmax, ...) and were dropped for
    that step (Playground's ReacherHard sets njmax=0, so the rare joint-limit row of its finger
    overflows). Warp prints from inside its kernels, a line and a hint per env and physics step,
    millions of lines in a GPU run; the model of `env` (a Playground env) stops printing them
    unless WARP_MESSAGES is set, and the loop counts those steps (`solver_limit_steps`,
    `pool_overflow_steps`)."""
    from mujoco.mjx.third_party.mujoco_warp import OverflowType
    solver = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    pool = int(OverflowType.ALL) & ~solver
    if os.environ.get(WARP_MESSAGES, "0") == "0":
        quiet_warp_messages(env)
    return {"solver_limit": solver, "pool_overflow": pool}


def quiet_warp_messages(env) -> bool:
    """Stop MuJoCo Warp's overflow messages (solver limits, pool overflows) printing from inside
    the kernels of a Playground env `env` on Warp; the physics is unchanged. True where its model
    had them to stop (an env on Warp), False otherwise. Before any trace: kernels print or not as
    they are traced."""
    env = getattr(env, "unwrapped", env)
    model = getattr(env, "_mjx_model", None)
    opt = getattr(getattr(model, "opt", None), "_impl", None)
    if not hasattr(opt, "warn_overflow"):
        return False
    env._mjx_model = model.replace(opt=model.opt.replace(_impl=opt.replace(warn_overflow=0)))
    return True


class PlaygroundEnv(RawEnv):
    """A MuJoCo Playground env; inner state is Playground's own `State`.

    `action_repeat`: control steps per jaxsac step (None: the env config's). `obs_keys`: which
    keys of a dict observation to flatten, in order (None: all, sorted). `env`: an already built
    Playground env to wrap instead of loading `name`. `done_is_invalid`: whether `done` flags
    broken physics (`StepResult.invalid`) rather than a termination (default: DMC envs only)."""

    backend = None

    def __init__(self, name: str, impl: Optional[str] = None, *, action_repeat: Optional[int] = None,
                 obs_keys: Optional[Sequence[str]] = None, config_overrides: Optional[dict] = None, env: Any = None,
                 done_is_invalid: Optional[bool] = None):
        if env is None:
            reason = refusal(name) if is_playground(name) else f"unknown MuJoCo Playground env {name!r}"
            if reason is not None:
                raise ValueError(reason)
        self.name = name
        self.impl = resolve_impl(impl)
        if self.impl == "warp":
            registry()  # Warp's logging turned down before it starts
            _init_warp()
        if env is None:
            overrides = {"impl": self.impl, **(config_overrides or {})}
            given = overrides["impl"]
            if given != self.impl:
                raise ValueError(f"config_overrides sets impl {given!r}; pass impl={given!r} instead")
            with quiet():
                env = registry().load(name, config_overrides=overrides)
        self.env = env
        # Before any trace: Warp's kernels print or not as they are traced.
        warning_bits = _overflow_bits(env) if self.impl == "warp" else {}
        # Playground's reset and step jitted once here: every program that vmaps them (init, the
        # chunk's autoreset, the evaluation) then batches one cached trace instead of tracing
        # MJX's physics in Python again, which made most of a run's setup and compile.
        # `traces` counts the Python traces of each (a diagnostic: a program that traces one again
        # pays seconds of setup or compile for it).
        self.traces = {"reset": 0, "step": 0}
        self._reset, self._step = jax.jit(self._counted("reset", env.reset)), jax.jit(self._counted("step", env.step))
        config = getattr(getattr(env, "unwrapped", env), "_config", None)
        if config is None:
            config = registry().get_default_config(name)
        if action_repeat is None:
            action_repeat = int(config.get("action_repeat", 1))
        check_positive_int(action_repeat, "action_repeat")
        self.action_repeat = int(action_repeat)
        self.default_episode_length = max(1, math.ceil(int(config.get("episode_length", 1000)) / self.action_repeat))
        self.done_is_invalid = bool(name in DMC_ENVS if done_is_invalid is None else done_is_invalid)
        # Traced at a one-device run's placement, whose programs then reuse this trace.
        from jaxsac.run.population import abstract_key, make_mesh
        with quiet():
            abstract = jax.eval_shape(self._reset, abstract_key(make_mesh(1), raw=True))
        obs = abstract.obs
        # MuJoCo Warp's data (a DataWarp) has fields shared by all the envs of a vmap: it is rebuilt
        # from a template around each step (see `_from_warp`).
        impl_data = getattr(getattr(abstract, "data", None), "_impl", None)
        self._warp_template = impl_data if type(impl_data).__name__ == "DataWarp" else None
        if self._warp_template is not None:
            abstract = self._from_warp(abstract)
        self._warning_bits = warning_bits if self._warp_template is not None else {}
        self.step_warnings = {kind: WARP_WARNINGS[kind] for kind in self._warning_bits}
        # MJX's state holds zero-size arrays (e.g. the contacts of a model without any), which
        # checkpoints cannot store: the inner state keeps None in their place (see `_pack`).
        leaves, self._full_treedef = jax.tree.flatten(abstract, is_leaf=_is_none)
        self._empty = {i: (leaf.shape, leaf.dtype) for i, leaf in enumerate(leaves)
                       if leaf is not None and math.prod(leaf.shape) == 0}
        if isinstance(obs, Mapping):
            self.obs_keys = tuple(sorted(obs) if obs_keys is None else obs_keys)
            missing = [k for k in self.obs_keys if k not in obs]
            if missing:
                raise ValueError(f"obs_keys {missing} are not among {name}'s observation keys {sorted(obs)}")
            self.observation_size = sum(math.prod(obs[k].shape) for k in self.obs_keys)
        else:  # an array observation, raveled (obs_keys ignored)
            self.obs_keys = None if obs_keys is None else tuple(obs_keys)
            self.observation_size = math.prod(obs.shape)
        self.action_size = int(env.action_size)
        self.action_low = np.full((self.action_size,), -1.0, np.float32)
        self.action_high = np.full((self.action_size,), 1.0, np.float32)
        self.control_dt = float(env.dt) * self.action_repeat

    def _counted(self, name: str, fn):
        def traced(*args):
            self.traces[name] += 1
            return fn(*args)

        return traced

    def _obs(self, state) -> jax.Array:
        """One float32 vector: the observation raveled, or a dict's values at `obs_keys` raveled and joined."""
        if isinstance(state.obs, Mapping):
            return jnp.concatenate([jnp.ravel(jnp.asarray(state.obs[k], jnp.float32)) for k in self.obs_keys])
        return jnp.ravel(jnp.asarray(state.obs, jnp.float32))

    def _from_warp(self, state):
        """`state` with its DataWarp replaced by a dict of the fields that belong to one env. The
        others (the contact pool of the whole batch and its counts) are scratch space that every
        step rewrites before reading, which a per-env state cannot hold: `_to_warp` zeros them."""
        from mujoco.mjx.warp.types import DATA_NON_VMAP
        warp = state.data._impl
        fields = {f.name: getattr(warp, f.name) for f in dataclasses.fields(warp) if f.name not in DATA_NON_VMAP}
        arrays = {k: v for k, v in fields.items() if isinstance(v, (jax.Array, jax.ShapeDtypeStruct))}
        return state.replace(data=state.data.replace(_impl=arrays))

    def _to_warp(self, state):
        """Inverse of `_from_warp`: the template's DataWarp with this env's fields put back."""
        template = self._warp_template
        fresh = dict(state.data._impl)
        # Warp only ever sets bits of its overflow mask: cleared, they tell of the next step alone.
        fresh["overflow"] = jnp.zeros_like(fresh["overflow"])
        for f in dataclasses.fields(template):
            like = getattr(template, f.name)
            if f.name not in fresh and isinstance(like, jax.ShapeDtypeStruct):
                fresh[f.name] = jnp.zeros(like.shape, like.dtype)
        return state.replace(data=state.data.replace(_impl=dataclasses.replace(template, **fresh)))

    def _pack(self, state):
        """Playground's state as jaxsac keeps it: zero-size arrays as None, Warp's data per env."""
        if self._warp_template is not None:
            state = self._from_warp(state)
        if not self._empty:
            return state
        leaves = jax.tree.leaves(state, is_leaf=_is_none)
        leaves = [None if i in self._empty else leaf for i, leaf in enumerate(leaves)]
        return jax.tree.unflatten(self._full_treedef, leaves)

    def _unpack(self, inner):
        """Inverse of `_pack`."""
        if self._empty:
            leaves = jax.tree.leaves(inner, is_leaf=_is_none)
            for i, (shape, dtype) in self._empty.items():
                leaves[i] = jnp.zeros(shape, dtype)
            inner = jax.tree.unflatten(self._full_treedef, leaves)
        return inner if self._warp_template is None else self._to_warp(inner)

    def reset(self, key):
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # Playground splits and draws from raw uint32 keys
            key = jax.random.key_data(key)
        state = self._reset(key)
        return _typed_as_inputs((self._pack(state), self._obs(state)))

    def step(self, inner, action):
        inner, obs, reward, terminated, _ = self.step_checked(inner, action)
        return inner, obs, reward, terminated

    def warned(self, inner) -> dict:
        if not self._warning_bits:
            return {}
        overflow = inner.data._impl["overflow"]
        return {kind: ((overflow & bits) != 0).astype(jnp.float32) for kind, bits in self._warning_bits.items()}

    def step_checked(self, inner, action):
        inner = self._unpack(inner)
        zero = jnp.zeros((), jnp.float32)
        if self.action_repeat == 1:
            state = self._step(inner, action)
            reward, done = state.reward, state.done
        else:
            def repeat(carry, _):
                state, reward, done = carry
                state = self._step(state, action)
                return (state, reward + state.reward, jnp.maximum(done, state.done)), None

            (state, reward, done), _ = jax.lax.scan(repeat, (inner, zero, zero), None, length=self.action_repeat)
        done = (jnp.asarray(done) > 0).astype(jnp.float32)
        terminated, invalid = (zero, done) if self.done_is_invalid else (done, zero)
        return self._pack(state), self._obs(state), jnp.asarray(reward, jnp.float32), terminated, invalid
