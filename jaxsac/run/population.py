"""One compiled program for a population: state leaves [agents, replicas, ...] sharded over a mesh
of any devices and processes. Replicas hold their own envs and a share of the buffer and batch;
gradients are averaged over them (a named vmap axis), so they stay equal."""

from __future__ import annotations

import concurrent.futures
import math
import os
import threading
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxsac import agents, envs
from jaxsac.config import ConfigError
from jaxsac.loop import Loop, chunking, make_loop

AGENTS, DATA = "agents", "data"


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None) -> bool:
    """Join a multi-process run (`jax.distributed`) before any JAX computation; missing values come
    from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID. No coordinator: False."""
    env = {name: os.environ.get(f"JAX_{name}") or None for name in ("COORDINATOR_ADDRESS", "NUM_PROCESSES", "PROCESS_ID")}
    coordinator = coordinator or env["COORDINATOR_ADDRESS"]
    try:
        num_processes = int(env["NUM_PROCESSES"]) if num_processes is None and env["NUM_PROCESSES"] else num_processes
        process_id = int(env["PROCESS_ID"]) if process_id is None and env["PROCESS_ID"] else process_id
    except ValueError:
        raise ConfigError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers") from None
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise ConfigError("num_processes / process_id need a coordinator address (--coordinator HOST:PORT)")
        return False
    if num_processes is None or process_id is None:
        raise ConfigError(f"a coordinator ({coordinator}) needs num_processes and process_id")
    if not 0 <= process_id < num_processes:
        raise ConfigError(f"process_id must be in [0, {num_processes}), got {process_id}")
    # CPU devices of different processes need a collectives library (GPUs ignore this).
    if jax.config.values.get("jax_cpu_collectives_implementation") in (None, "", "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    return True


_backend = {}  # "thread": the thread starting JAX's backend, "error": what it raised


def start_backend() -> None:
    """Start JAX's backend in a thread (on a GPU, 1-2 s of CUDA and driver setup) so that it runs
    while the main thread imports an env's suite; any JAX call that needs it waits for it. Call it
    where the backend would start next anyway (after `initialize` and the CPU device count)."""
    if "thread" not in _backend:
        def start():
            try:
                jax.devices()
            except Exception as error:  # noqa: BLE001 - `wait_backend` reports it in the main thread
                _backend["error"] = error

        _backend["thread"] = threading.Thread(target=start, name="jaxsac-backend", daemon=True)
        _backend["thread"].start()


def wait_backend() -> None:
    """Wait for `start_backend` (starting the backend here if it was not called): a ConfigError of
    one line where JAX has no backend to start (e.g. JAX_PLATFORMS names a platform not here)."""
    start_backend()
    _backend["thread"].join()
    error = _backend.get("error")
    if error is None:
        return
    first = " ".join(str(error).split()) or f"{type(error).__name__} from JAX"
    platforms = os.environ.get("JAX_PLATFORMS") or jax.config.values.get("jax_platforms")
    raise ConfigError(f"JAX could not start a backend{f' for JAX_PLATFORMS={platforms}' if platforms else ''}: {first}")


def is_primary() -> bool:
    """The one process that writes run files."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices(name)


def agree(check: Callable[[], Any]) -> Any:
    """`check()` in every process; a ConfigError in any of them is raised in all (each process
    checks its own devices, and one left waiting in a collective would hang)."""
    try:
        value, error = check(), None
    except ConfigError as refused:
        value, error = None, refused
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        text = np.zeros(2048, np.uint8)
        if error is not None:
            raw = (str(error) or "refused").encode()[:2048]
            text[:len(raw)] = np.frombuffer(raw, np.uint8)
        rows = np.asarray(multihost_utils.process_allgather(text)).reshape(jax.process_count(), -1)
        refused = [(p, bytes(r).rstrip(b"\0").decode(errors="ignore")) for p, r in enumerate(rows) if r.any()]
        if error is None and refused:
            raise ConfigError(f"process {refused[0][0]} refused: {refused[0][1]}")
    if error is not None:
        raise error
    return value


def all_processes(flag: bool) -> bool:
    """Whether `flag` holds in every process (a collective: every process must call it)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils
    return bool(np.all(multihost_utils.process_allgather(np.asarray(int(bool(flag)), np.int32))))


def is_key(x) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def to_host(tree):
    """Every leaf as numpy on every process (keys as key data); leaves spread over processes are
    gathered in one program, so keep this for small trees."""
    leaves, treedef = jax.tree.flatten(jax.tree.map(lambda x: jax.random.key_data(x) if is_key(x) else x, tree))
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and not x.is_fully_addressable]
    if spread:
        whole = [leaves[i].sharding.update(spec=PartitionSpec()) for i in spread]
        for i, x in zip(spread, jax.jit(lambda xs: xs, out_shardings=whole)([leaves[i] for i in spread])):
            leaves[i] = x.addressable_data(0)
    return jax.tree.unflatten(treedef, [np.asarray(x) for x in jax.device_get(leaves)])


def make_mesh(num_devices: Optional[int] = None, replicas: int = 1) -> Mesh:
    """The devices (default all) as an (agents, data) mesh, data = gcd(devices, replicas)."""
    devices = jax.devices()
    if num_devices is not None:
        if not 1 <= num_devices <= len(devices):
            raise ConfigError(f"--devices must be in 1 .. {len(devices)}, got {num_devices}")
        devices = devices[:num_devices]
    data = math.gcd(len(devices), replicas)
    return Mesh(np.asarray(devices, dtype=object).reshape(len(devices) // data, data), (AGENTS, DATA))


def abstract_key(mesh: Mesh, raw: bool = False) -> jax.ShapeDtypeStruct:
    """A PRNG key's shape (`raw`: its uint32 data's) placed on `mesh` as the programs place one.
    A jitted function's trace is cached per input sharding too: an env function traced for its
    shapes with this key is not traced again under those programs."""
    key = jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0)) if raw else jax.random.key(0))
    return jax.ShapeDtypeStruct(key.shape, key.dtype, sharding=NamedSharding(mesh, PartitionSpec()))


def replica_config(cfg, replicas: int):
    """One replica's share of `cfg`: D replicas together run `cfg`'s loop (same chunks, same learning start)."""
    if replicas == 1:
        return cfg
    for name in ("num_envs", "batch_size"):
        if getattr(cfg, name) % replicas:
            raise ConfigError(f"{name} ({getattr(cfg, name)}) must be a multiple of the {replicas} replicas")
    if cfg.normalize_obs:  # each replica would normalize by the statistics of its own envs
        raise ConfigError("normalize_obs is not supported with data-parallel replicas")
    iterations, chunks = chunking(cfg)
    envs_each = cfg.num_envs // replicas
    return cfg.replace(num_envs=envs_each, batch_size=cfg.batch_size // replicas,
                       buffer_size=max(math.ceil(cfg.buffer_size / replicas), cfg.batch_size // replicas, envs_each),
                       learning_starts=math.ceil(cfg.learning_starts / replicas),
                       log_every=iterations * envs_each, total_steps=chunks * iterations * envs_each)


def _over(fn: Callable, n: int, axis_name: Optional[str] = None) -> Callable:
    """`fn` mapped over the leading axis (size n) of every argument; one runs unmapped (under vmap a
    `lax.cond` whose predicate differs per agent becomes a select that runs both branches)."""
    if n != 1:
        return jax.vmap(fn, axis_name=axis_name)

    def one(*args):
        return jax.tree.map(lambda x: x[None], fn(*jax.tree.map(lambda x: x[0], args)))

    one.__name__ = getattr(fn, "__name__", "one")  # compile logs and profiles name the program
    return one


class Program(NamedTuple):
    loop: Loop
    mesh: Mesh
    size: int  # agents, padded to a multiple of the mesh's agents axis
    replicas: int
    sharding: NamedSharding  # of state leaves [agents, replicas, ...]
    init: Callable  # (seeds [size] uint32, hparams {name: [size] float32}) -> state
    run_chunk: Callable  # state -> (state, metrics [size, replicas]); donates the state
    evaluate: Callable  # state -> {eval_return_mean [size], eval_return_std [size], eval_returns [size, E]}

    @property
    def total_steps(self) -> int:
        return self.loop.total_steps * self.replicas

    def abstract_inputs(self, hparams: dict):
        seeds = jax.ShapeDtypeStruct((self.size,), jnp.uint32, sharding=self.sharding_1d)
        return seeds, {k: jax.ShapeDtypeStruct((self.size,), jnp.float32, sharding=self.sharding_1d) for k in hparams}

    def abstract_state(self, hparams: dict):
        """The state's shapes and shardings, without allocating it."""
        shapes = jax.eval_shape(self.init, *self.abstract_inputs(hparams))
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.sharding), shapes)

    @property
    def sharding_1d(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec(AGENTS))

    def compiled_functions(self, like, hparams: Optional[dict] = None) -> dict[str, tuple[Callable, tuple]]:
        """What `compile` compiles: name -> (jitted function, its abstract arguments)."""
        out = {"chunk": (self.run_chunk, (like,)), "eval": (self.evaluate, (like,))}
        if hparams is not None:
            out["init"] = (self.init, self.abstract_inputs(hparams))
        return out

    def compile(self, like, hparams: Optional[dict] = None) -> dict[str, tuple[Any, float]]:
        """The chunk and evaluation compiled for the abstract state `like` (and given `hparams`, init):
        name -> (program, seconds: its trace and lowering plus XLA's compile). Each is traced and
        lowered in the calling thread, in turn and always in the same order: tracing holds the GIL
        anyway, and MuJoCo Warp names the FFI targets it registers while a program traces by a
        per-process count, which programs traced side by side could take in a varying order,
        changing their text and so their keys in JAX's compilation cache. XLA's compiles (outside
        the GIL) run side by side in threads, each starting once its program is lowered, anywhere
        but on a small CPU."""
        functions = self.compiled_functions(like, hparams)

        def lowered(name):
            fn, args = functions[name]
            t = time.perf_counter()
            return fn.lower(*args), time.perf_counter() - t

        def compiled(lowering):
            program, seconds = lowering
            t = time.perf_counter()
            return program.compile(), seconds + time.perf_counter() - t

        if jax.default_backend() == "cpu" and (os.cpu_count() or 1) <= 2:
            return {name: compiled(lowered(name)) for name in functions}
        with concurrent.futures.ThreadPoolExecutor(len(functions)) as pool:
            futures = {name: pool.submit(compiled, lowered(name)) for name in functions}
            return {name: future.result() for name, future in futures.items()}


def make_program(cfg, size: int = 1, mesh: Optional[Mesh] = None, replicas: int = 1, env=None) -> Program:
    """Compile-ready functions for `size` agents of `cfg` (differing only in the hyperparameters
    `init` is given), each with `replicas` data-parallel replicas."""
    mesh = mesh if mesh is not None else make_mesh(replicas=replicas)
    if size % mesh.shape[AGENTS]:
        raise ConfigError(f"{size} agents do not divide over {mesh.shape[AGENTS]} devices")
    if env is None:
        env = envs.make(cfg.env, backend=cfg.backend, impl=cfg.impl, episode_length=cfg.episode_length)
    local = replica_config(cfg, replicas)
    axis = DATA if replicas > 1 else None
    mapped = tuple(name for name, n in ((AGENTS, size), (DATA, replicas)) if n > 1)
    loop = make_loop(local, env, agents.make(cfg, env.observation_size, env.action_size, axis), axis, mapped)
    sharding, sharding_1d = NamedSharding(mesh, PartitionSpec(AGENTS, DATA)), NamedSharding(mesh, PartitionSpec(AGENTS))

    def init_agent(seed, hparams):
        key = jax.random.key(seed)
        if replicas == 1:
            return jax.tree.map(lambda x: x[None], loop.init(key, hparams))
        return jax.vmap(lambda r: loop.init(key, hparams, r))(jnp.arange(replicas, dtype=jnp.int32))

    chunk_agent = _over(loop.run_chunk, replicas, axis)

    def eval_agent(state):  # replicas hold the same agent: evaluate replica 0's copy
        return loop.evaluate(jax.tree.map(lambda x: x[0], state))

    return Program(
        loop=loop, mesh=mesh, size=size, replicas=replicas, sharding=sharding,
        init=jax.jit(_over(init_agent, size, AGENTS), in_shardings=(sharding_1d, sharding_1d), out_shardings=sharding),
        run_chunk=jax.jit(_over(chunk_agent, size, AGENTS), in_shardings=(sharding,), out_shardings=sharding,
                          donate_argnums=0),
        evaluate=jax.jit(_over(eval_agent, size, AGENTS), in_shardings=(sharding,), out_shardings=sharding_1d))


def population_inputs(program: Program, hparams: Sequence[dict], seeds: Sequence[int]):
    """Global arrays for `Program.init` from one hparams dict and seed per agent (padded with
    copies of agent 0 up to the program's size); every process holds them whole."""
    pad = program.size - len(seeds)
    seeds = list(seeds) + [seeds[0]] * pad
    hparams = list(hparams) + [hparams[0]] * pad

    def place(host):
        return jax.make_array_from_callback(host.shape, program.sharding_1d, lambda index: host[index])

    return place(np.asarray(seeds, np.uint32)), {k: place(np.asarray([h[k] for h in hparams], np.float32))
                                                 for k in hparams[0]}
