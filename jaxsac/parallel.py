"""Scale-out with JAX's own sharding and multi-controller runtime.

Three pieces, all built on `jax.sharding.Mesh` and `jax.jit` shardings (no pmap):

* Populations: members x seeds flattened into one leading axis, split over a ("pop",) mesh axis.
  `make_population(trainer, mesh)` returns the vmapped init / chunk / evaluation compiled with
  `NamedSharding(mesh, P("pop"))` on the leading axis of every leaf; each device steps its own
  agents and nothing is communicated.
* Data parallelism for one large agent: `make_data_parallel(config, mesh)` runs one replica a
  device under `jax.shard_map` over a ("data",) axis. Each replica owns num_envs / D envs and a
  1/D share of the replay buffer, samples batch_size / D transitions locally, and gradients are
  averaged with `pmean` before every optimizer step, so the parameters stay identical.
* Multi-host: `initialize()` joins a `jax.distributed` run from arguments or environment
  variables; arrays are then global, each process holds its devices' shards, `to_host` gathers
  small results everywhere and `is_primary()` picks the one process that writes files.

`save_state` / `restore_state` checkpoint any sharded (or unsharded) TrainState with orbax.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxsac.config import ConfigError, TrainConfig
from jaxsac.train import Trainer, TrainState, chunking, make_train, run_chunks

POP_AXIS = "pop"
DATA_AXIS = "data"

# Environment variables read by `initialize` when the arguments are not given. JAX itself reads
# JAX_COORDINATOR_ADDRESS; the other two are the usual companions for launchers without a
# cluster integration of their own (SLURM, Open MPI and Kubernetes are detected by JAX).
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


# --------------------------------------------------------------------------------------------
# Multi-host
# --------------------------------------------------------------------------------------------


def initialize(
    coordinator: Optional[str] = None,
    num_processes: Optional[int] = None,
    process_id: Optional[int] = None,
    *,
    local_device_ids: Optional[Sequence[int]] = None,
    auto: bool = False,
) -> bool:
    """Join a multi-process run with `jax.distributed.initialize`; must precede any JAX computation.

    Missing arguments come from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID.
    With no coordinator from either and `auto` False this is a no-op returning False (a plain
    single-process run); `auto` hands detection to JAX (SLURM, Open MPI, Kubernetes, Cloud TPU).
    Returns True when this process is part of a distributed run.
    """
    coordinator = coordinator or os.environ.get(ENV_COORDINATOR) or None
    if num_processes is None and os.environ.get(ENV_NUM_PROCESSES):
        num_processes = _env_int(ENV_NUM_PROCESSES)
    if process_id is None and os.environ.get(ENV_PROCESS_ID):
        process_id = _env_int(ENV_PROCESS_ID)
    if coordinator is None and not auto:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise ConfigError(
                f"num_processes={num_processes} / process_id={process_id} need a coordinator "
                f"address (--coordinator HOST:PORT or {ENV_COORDINATOR})"
            )
        return False
    if coordinator is not None and (num_processes is None or process_id is None):
        raise ConfigError(
            f"a coordinator ({coordinator}) needs num_processes and process_id "
            f"(flags, or {ENV_NUM_PROCESSES} / {ENV_PROCESS_ID})"
        )
    if num_processes is not None and not 0 <= (process_id or 0) < num_processes:
        raise ConfigError(f"process_id must be in [0, {num_processes}), got {process_id}")
    # CPU devices of different processes talk through a collectives library; without one a
    # cross-process computation fails at run time. GPU and TPU backends ignore the setting.
    if "jax_cpu_collectives_implementation" in jax.config.values:
        if jax.config.values["jax_cpu_collectives_implementation"] in (None, "", "none"):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
    )
    return True


def _env_int(name: str) -> int:
    try:
        return int(os.environ[name])
    except ValueError:
        raise ConfigError(f"{name} must be an integer, got {os.environ[name]!r}") from None


def is_primary() -> bool:
    """True on the one process that writes run files (process 0)."""
    return jax.process_index() == 0


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def to_host(tree):
    """The full value of every leaf as numpy on every process (typed keys become key data).

    Leaves spread over other processes' devices are all-gathered, in one compiled program for
    the whole tree, so keep this for small results (metrics, a few parameters), not replay
    buffers.
    """
    tree = jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)
    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and not x.is_fully_addressable]
    if spread:
        shardings = [leaves[i].sharding for i in spread]
        if not all(isinstance(s, NamedSharding) for s in shardings):
            raise ValueError("to_host gathers arrays with NamedSharding only")
        gathered = jax.jit(lambda xs: xs, out_shardings=[s.update(spec=PartitionSpec()) for s in shardings])(
            [leaves[i] for i in spread])
        for i, x in zip(spread, gathered):
            leaves[i] = x.addressable_data(0)
    return jax.tree.unflatten(treedef, [np.asarray(x) for x in jax.device_get(leaves)])


def row_to_host(tree, index: int):
    """Row `index` of every leaf's leading axis, as numpy on every process.

    Slices on the devices first, in one compiled program, so only that row is gathered: eager
    indexing leaf by leaf would put many small collective programs in flight at once, which
    CPU collectives can pair up wrongly and deadlock on.
    """
    return to_host(_take_row(tree, index))


@jax.jit
def _take_row(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


def barrier(name: str) -> None:
    """Wait for every process (a no-op in a single-process run)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# --------------------------------------------------------------------------------------------
# Meshes and population sharding
# --------------------------------------------------------------------------------------------


def make_mesh(num_devices: Optional[int] = None, axis: str = POP_AXIS, devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: every device of every process), or its first
    `num_devices`. A 1-device mesh is valid and runs the same sharded program on one device."""
    devices = list(jax.devices() if devices is None else devices)
    if num_devices is not None:
        if not 1 <= num_devices <= len(devices):
            raise ConfigError(f"num_devices must be in [1, {len(devices)}], got {num_devices}")
        devices = devices[:num_devices]
    return Mesh(np.asarray(devices, dtype=object), (axis,))


def leading_axis_sharding(mesh: Mesh, axis: str = POP_AXIS) -> NamedSharding:
    """Split the leading axis over `axis`; trailing axes stay whole on each device."""
    return NamedSharding(mesh, PartitionSpec(axis))


def padded_size(size: int, mesh: Mesh, axis: str = POP_AXIS) -> int:
    """The population size rounded up to a multiple of the axis' device count."""
    n = mesh.shape[axis]
    return math.ceil(size / n) * n


def global_array(host: np.ndarray, sharding: jax.sharding.Sharding) -> jax.Array:
    """A global array from a host array that every process holds in full; each process
    contributes only the shards of its own devices."""
    host = np.asarray(host)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


class Population(NamedTuple):
    """A trainer's per-agent functions vmapped over the population axis and compiled with its
    sharding. `init(seeds, hparams, log_alpha)` takes [P] uint32 seeds (key = jax.random.key(seed)),
    an `HParams` of [P] float32 arrays and [P] float32 initial log-temperatures."""

    trainer: Trainer
    mesh: Mesh
    axis: str
    sharding: NamedSharding
    init: Callable[[jax.Array, Any, jax.Array], TrainState]
    run_chunk: Callable[[TrainState], tuple[TrainState, dict]]
    evaluate: Callable[[TrainState], dict]

    @property
    def num_devices(self) -> int:
        return self.mesh.shape[self.axis]


def _check_no_pooled_resets(cfg: TrainConfig, what: str) -> None:
    if cfg.pooled_resets:
        raise ConfigError(f"pooled_resets is supported in single and multi-seed runs, not in {what}")


def make_population(trainer: Trainer, mesh: Optional[Mesh] = None, axis: str = POP_AXIS) -> Population:
    """Compile `trainer`'s init / run_chunk / evaluate for a population sharded over `axis`.

    The population size is whatever leading size the inputs have; it must be a multiple of the
    axis' device count (`padded_size`). The chunk donates its state like `run_chunk_seeds`.
    """
    _check_no_pooled_resets(trainer.config, "sweeps (populations)")
    mesh = mesh if mesh is not None else make_mesh(axis=axis)
    sharding = leading_axis_sharding(mesh, axis)

    def init_member(seed, hparams, log_alpha):
        ts = trainer.init(jax.random.key(seed))
        return ts.replace(agent=ts.agent.replace(hparams=hparams, log_alpha=log_alpha))

    init_all = jax.jit(jax.vmap(init_member), in_shardings=(sharding,) * 3, out_shardings=sharding)

    def init(seeds, hparams, log_alpha):
        check_population_size(int(np.shape(seeds)[0]), mesh, axis)
        return init_all(seeds, hparams, log_alpha)

    return Population(
        trainer=trainer,
        mesh=mesh,
        axis=axis,
        sharding=sharding,
        init=init,
        run_chunk=jax.jit(
            jax.vmap(trainer.run_chunk), in_shardings=(sharding,), out_shardings=sharding, donate_argnums=0
        ),
        evaluate=jax.jit(jax.vmap(trainer.evaluate), in_shardings=(sharding,), out_shardings=sharding),
    )


def check_population_size(size: int, mesh: Mesh, axis: str = POP_AXIS) -> None:
    n = mesh.shape[axis]
    if size % n:
        raise ConfigError(
            f"population size {size} is not a multiple of the {n} devices of mesh axis {axis!r}; "
            f"pad it to {padded_size(size, mesh, axis)}"
        )


# --------------------------------------------------------------------------------------------
# Data parallelism for one agent
# --------------------------------------------------------------------------------------------


class DataParallelTrainer(NamedTuple):
    """One agent (per seed) trained by D replicas. State leaves have a leading [D] replica axis
    sharded over `axis`, then the seed axis: replica r holds its envs, its buffer share and a
    copy of the agent (identical on every replica)."""

    config: TrainConfig  # the global run: num_envs, batch_size, buffer_size over all replicas
    local_config: TrainConfig  # one replica's share
    trainer: Trainer  # the replica's functions (gradients averaged over `axis`)
    mesh: Mesh
    axis: str
    sharding: NamedSharding
    init: Callable[[jax.Array], TrainState]
    run_chunk: Callable[[TrainState], tuple[TrainState, dict]]
    evaluate: Callable[[TrainState], dict]

    @property
    def num_replicas(self) -> int:
        return self.mesh.shape[self.axis]

    @property
    def iterations_per_chunk(self) -> int:
        return self.trainer.iterations_per_chunk

    @property
    def num_chunks(self) -> int:
        return self.trainer.num_chunks

    @property
    def steps_per_chunk(self) -> int:
        return self.trainer.steps_per_chunk * self.num_replicas

    @property
    def total_steps(self) -> int:
        return self.trainer.total_steps * self.num_replicas

    def seed_keys(self) -> jax.Array:
        return self.trainer.seed_keys()


def replica_config(cfg: TrainConfig, num_replicas: int) -> TrainConfig:
    """One replica's share of `cfg`, chosen so that D replicas together run `cfg`'s loop: the
    same iterations per chunk and chunks, learning from the same global step."""
    d = num_replicas
    for name in ("num_envs", "batch_size"):
        if getattr(cfg, name) % d:
            raise ConfigError(f"{name} ({getattr(cfg, name)}) must be a multiple of the {d} data-parallel devices")
    if cfg.normalize_obs:
        # Each replica would normalize with statistics of its own envs only, so the replicas'
        # policies would act and learn on different inputs.
        raise ConfigError("normalize_obs is not supported with data parallelism")
    # The global run's chunking, so every replica runs the same number of iterations.
    iterations_per_chunk, num_chunks = chunking(cfg)
    local_envs = cfg.num_envs // d
    return cfg.replace(
        num_envs=local_envs,
        batch_size=cfg.batch_size // d,
        buffer_size=max(math.ceil(cfg.buffer_size / d), cfg.batch_size // d, local_envs),
        # A replica counts only its own env steps: global step s is local step s / D.
        learning_starts=math.ceil(cfg.learning_starts / d),
        log_every=iterations_per_chunk * local_envs,
        total_steps=num_chunks * iterations_per_chunk * local_envs,
    )


def make_data_parallel(
    cfg: TrainConfig, mesh: Optional[Mesh] = None, axis: str = DATA_AXIS, env=None
) -> DataParallelTrainer:
    """Compile `cfg` as one data-parallel program over `mesh`'s `axis` (default: all devices).

    On a 1-device mesh it computes the same run as `jaxsac.train.train(cfg)`.
    """
    _check_no_pooled_resets(cfg, "data-parallel runs")
    mesh = mesh if mesh is not None else make_mesh(axis=axis)
    d = mesh.shape[axis]
    local = replica_config(cfg, d)
    trainer = make_train(local, env=env, grad_axis=axis)
    sharding = leading_axis_sharding(mesh, axis)
    spec = PartitionSpec(axis)

    def init_replica(keys, replica):
        def one(key):
            # Replica 0 keeps the seed's own key (so one replica is exactly the plain run); the
            # others fold their index in for their own envs and sampling. The agent always comes
            # from the seed's key: every replica starts from the same parameters.
            impl = str(jax.random.key_impl(key))
            own = jnp.where(
                replica == 0, jax.random.key_data(key), jax.random.key_data(jax.random.fold_in(key, replica))
            )
            ts = trainer.init(jax.random.wrap_key_data(own, impl=impl))
            return ts.replace(agent=trainer.init(key).agent)

        return jax.vmap(one)(keys)

    init = jax.jit(
        lambda keys: jax.vmap(init_replica, in_axes=(None, 0))(keys, jnp.arange(d, dtype=jnp.int32)),
        out_shardings=sharding,
    )

    def chunk_body(block):
        ts = jax.tree.map(lambda x: x[0], block)
        ts, m = jax.vmap(trainer.run_chunk)(ts)
        # Update metrics were already averaged over replicas; episode statistics and step
        # counts are per replica and are combined here into the global run's.
        episodes = jax.lax.psum(m["episodes"], axis)
        denom = jnp.maximum(episodes, 1.0)
        for name in ("episode_return", "episode_length"):
            total = jax.lax.psum(jnp.where(m["episodes"] > 0, m[name] * m["episodes"], 0.0), axis)
            m[name] = jnp.where(episodes > 0, total / denom, jnp.nan)
        m["episodes"] = episodes
        m["env_steps"] = jax.lax.psum(m["env_steps"], axis)
        return jax.tree.map(lambda x: x[None], (ts, m))

    run_chunk = jax.jit(
        jax.shard_map(chunk_body, mesh=mesh, in_specs=(spec,), out_specs=(spec, spec)),
        donate_argnums=0,
    )

    def evaluate(state: TrainState):
        # The agent is the same on every replica: evaluating replica 0's copy is evaluating it.
        view = state.replace(buffer=None, env_state=None)
        return jax.vmap(trainer.evaluate)(jax.tree.map(lambda x: x[0], view))

    return DataParallelTrainer(
        config=cfg,
        local_config=local,
        trainer=trainer,
        mesh=mesh,
        axis=axis,
        sharding=sharding,
        init=init,
        run_chunk=run_chunk,
        evaluate=jax.jit(evaluate),
    )


@dataclasses.dataclass
class DataParallelResult:
    """What `train_data_parallel` returns; `history` rows are like `train`'s (lists over seeds,
    global env steps)."""

    config: TrainConfig
    trainer: DataParallelTrainer
    state: TrainState  # leading [replica, seed] axes
    history: list[dict]

    @property
    def agent(self):
        """The trained agents (seed axis first), from replica 0."""
        return jax.tree.map(lambda x: x[0], self.state.agent)

    def policy(self, obs, seed: int = 0, deterministic: bool = True, key=None) -> jax.Array:
        agent = jax.tree.map(lambda x: x[0, seed], self.state.agent)
        stats = jax.tree.map(lambda x: x[0, seed], self.state.obs_stats)
        return self.trainer.trainer.act(agent, stats, jnp.asarray(obs, jnp.float32), key, deterministic)

    @property
    def final_eval(self) -> Optional[dict]:
        evals = [row for row in self.history if "eval_return_mean" in row]
        return evals[-1] if evals else None


def _rows(tree) -> dict:
    return {k: np.asarray(v).tolist() for k, v in tree.items()}


def train_data_parallel(
    cfg: TrainConfig,
    mesh: Optional[Mesh] = None,
    *,
    callback: Optional[Callable[[dict], Any]] = None,
    trainer: Optional[DataParallelTrainer] = None,
    state: Optional[TrainState] = None,
) -> DataParallelResult:
    """`jaxsac.train.train` with the agent split over the devices of `mesh` (see module doc)."""
    dp = trainer or make_data_parallel(cfg, mesh)
    if state is None:
        state = dp.init(dp.seed_keys())
    history: list[dict] = []
    done = int(to_host(state.env_steps).reshape(-1)[0]) * dp.num_replicas
    # Training metrics come once per replica, already reduced over replicas: keep the first.
    first_replica = lambda tree: _rows(jax.tree.map(lambda x: x[0], to_host(tree)))  # noqa: E731
    for state, row in run_chunks(state, dp.run_chunk, dp.evaluate, done=done, total_steps=dp.total_steps,
                                 eval_every=cfg.eval_every, to_row=first_replica,
                                 eval_to_row=lambda tree: _rows(to_host(tree))):
        history.append(row)
        if callback is not None:
            callback(row)
    return DataParallelResult(config=cfg, trainer=dp, state=state, history=history)


# --------------------------------------------------------------------------------------------
# Checkpoints of sharded states
# --------------------------------------------------------------------------------------------

_STEP_DIR = re.compile(r"^step_(\d+)$")


def _flatten(tree) -> tuple[dict[str, Any], list[str], dict[str, str], Any]:
    """Leaves under index names (orbax keys must be plain names), their key paths for checking,
    and the PRNG implementation of each typed-key leaf, stored as raw key data."""
    path_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    flat, paths, key_impls = {}, [], {}
    for i, (path, leaf) in enumerate(path_leaves):
        name = f"{i:05d}"
        paths.append(jax.tree_util.keystr(path))
        if _is_key(leaf) and isinstance(leaf, jax.Array):
            key_impls[name] = str(jax.random.key_impl(leaf))
            leaf = jax.random.key_data(leaf)
        elif _is_key(leaf):
            data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(leaf.shape, leaf.dtype))
            leaf = jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=getattr(leaf, "sharding", None))
        flat[name] = leaf
    return flat, paths, key_impls, treedef


def save_state(path: str, state, *, metadata: Optional[dict] = None) -> None:
    """Write `state` (any pytree of arrays, sharded or not, typed PRNG keys included) to the new
    directory `path`. Every process of a multi-process run must call it with the same `path` on
    a file system they share; each writes its own shards. Synchronous: when it returns the
    checkpoint is complete (and the state may be donated)."""
    import orbax.checkpoint as ocp

    flat, paths, key_impls, _ = _flatten(state)
    layout = {"paths": paths, "key_impls": key_impls, "metadata": metadata or {}}
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(
            os.path.abspath(path),
            args=ocp.args.Composite(state=ocp.args.StandardSave(flat), layout=ocp.args.JsonSave(layout)),
        )


def abstract_state(like, sharding: Optional[jax.sharding.Sharding] = None):
    """Shapes, dtypes and shardings of `like` (arrays or ShapeDtypeStructs), for `restore_state`.
    `sharding`, if given, is used for every leaf (e.g. the population's leading-axis sharding)."""

    def one(x):
        s = sharding if sharding is not None else getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)

    return jax.tree.map(one, like)


def restore_state(path: str, like, sharding: Optional[jax.sharding.Sharding] = None):
    """Read a `save_state` checkpoint onto the shardings of `like` (a state of the same structure,
    real or abstract: `jax.eval_shape` output with shardings, or `abstract_state(...)`).
    `like` may also be a function of the checkpoint's metadata that returns that state (for
    checkpoints whose shapes differ, such as the buffer of a run written before it was
    extended); a ValueError from it marks the checkpoint damaged. Returns (state, metadata)."""
    import orbax.checkpoint as ocp

    from jaxsac.checkpoint import DamagedCheckpoint, orbax_restore

    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        if not os.path.isdir(path):
            raise DamagedCheckpoint(f"checkpoint {path} is not a directory")
        layout = orbax_restore(f"checkpoint {path} cannot be read", ckptr.restore, os.path.abspath(path),
                               args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
        if not (isinstance(layout, dict) and isinstance(layout.get("paths"), list)
                and isinstance(layout.get("key_impls"), dict) and isinstance(layout.get("metadata"), dict)):
            raise DamagedCheckpoint(f"checkpoint {path} has no valid layout")
        if callable(like):
            try:
                like = like(layout["metadata"])
            except ValueError as bad:  # metadata that does not describe a state of this run
                raise DamagedCheckpoint(f"checkpoint {path} {bad}") from None
        flat, paths, _, treedef = _flatten(abstract_state(like, sharding))
        for name, leaf in flat.items():
            if getattr(leaf, "sharding", None) is None:
                raise ValueError(f"restore_state needs a sharding for every leaf; {paths[int(name)]} has none")
        if layout["paths"] != paths:
            raise ValueError(
                f"checkpoint {path} holds a different state structure ({len(layout['paths'])} leaves, "
                f"expected {len(paths)}); was it written by another config?"
            )
        restored = orbax_restore(f"checkpoint {path} cannot be restored", ckptr.restore, os.path.abspath(path),
                                 args=ocp.args.Composite(state=ocp.args.StandardRestore(flat)))["state"]
    leaves = []
    for name in sorted(flat):
        leaf = restored[name]
        if name in layout["key_impls"]:
            leaf = jax.random.wrap_key_data(leaf, impl=layout["key_impls"][name])
        leaves.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, leaves), layout["metadata"]


def checkpoint_path(directory: str, step: int) -> str:
    return os.path.join(directory, f"step_{int(step)}")


def list_checkpoints(directory: str) -> list[tuple[int, str]]:
    """(step, path) of the checkpoints under `directory`, oldest first. Orbax writes into a
    temporary name and renames when done, so unfinished ones never match. A `step_<n>` that is
    not a directory is listed too (`restore_state` reads it as damaged): skipping it would make
    an older step the latest without a word."""
    if not os.path.isdir(directory):
        return []
    found = []
    for name in os.listdir(directory):
        m = _STEP_DIR.match(name)
        if m:
            found.append((int(m.group(1)), os.path.join(directory, name)))
    return sorted(found)


def latest_checkpoint(directory: str) -> Optional[str]:
    found = list_checkpoints(directory)
    return found[-1][1] if found else None


def all_processes(flag: bool) -> bool:
    """True when `flag` is true in every process (each passes its own; a collective in a
    multi-process run, so every process must call it)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.all(multihost_utils.process_allgather(np.asarray(int(bool(flag)), np.int32))))


_MESSAGE_BYTES = 2048


def agree(check: Callable[[], Any]) -> Any:
    """`check()` in every process, refused by all of them alike: when it raises `ConfigError`
    in any process, every process raises one, with its own message where its check refused and
    otherwise the first refusing process's, named. A check that can refuse in one process and
    not another (each measures its own devices' memory) would otherwise leave the others
    waiting in the next collective for good. Returns `check()`'s value. A collective in a
    multi-process run, so every process must call it."""
    try:
        value, error = check(), None
    except ConfigError as refused:
        value, error = None, refused
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        mine = np.zeros(_MESSAGE_BYTES, np.uint8)
        if error is not None:
            text = (str(error) or "refused").encode()[:_MESSAGE_BYTES]
            mine[:len(text)] = np.frombuffer(text, np.uint8)
        every = np.asarray(multihost_utils.process_allgather(mine)).reshape(jax.process_count(), -1)
        if error is None:
            for process, row in enumerate(every):
                if row.any():
                    text = bytes(row).rstrip(b"\0").decode("utf-8", errors="ignore")
                    raise ConfigError(f"process {process} refused: {text}")
    if error is not None:
        raise error
    return value


def restore_latest_good(directory: str, like, sharding: Optional[jax.sharding.Sharding] = None):
    """`restore_state` of the newest checkpoint under `directory` that every process can read:
    a damaged one (files that cannot be read back) gives way to the next older one, by the
    agreement of all processes (`like` as for `restore_state`). Returns (state, metadata,
    skipped) with `skipped` the newer damaged (path, error). Raises
    `jaxsac.checkpoint.DamagedCheckpoint` when every checkpoint is damaged."""
    from jaxsac.checkpoint import DamagedCheckpoint, restore_newest

    def agreed(path):
        try:
            restored, error = restore_state(path, like, sharding), None
        except DamagedCheckpoint as damaged:
            restored, error = None, damaged
        if not all_processes(error is None):
            raise error or DamagedCheckpoint(f"checkpoint {path} cannot be restored by another process")
        return restored

    (state, meta), skipped = restore_newest([path for _, path in reversed(list_checkpoints(directory))], agreed)
    return state, meta, skipped
