"""Whole-TrainState checkpoints with orbax: parameters, targets, optimizer states, temperature,
normalizer, replay buffer, env states, PRNG keys and counters.

A checkpoint is a directory `<checkpoints>/<env_steps>/` holding three orbax items:
`state` (everything but the replay buffer), `buffer` (left out when `save_buffer=False`) and
`meta` (JSON). Orbax writes each step into a temporary directory and renames it when complete,
so a process killed mid-save leaves the previous checkpoints untouched and the partial one
invisible.

The state is stored as a nested dict keyed by the pytree path (`agent/policy_params/...`), with
typed PRNG keys stored as their raw `uint32` key data; restoring maps them back through the
template of a freshly built `Trainer`, which is what gives the leaves their types.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxsac.buffer import ReplayBuffer
from jaxsac.train import TrainState, Trainer

FORMAT = 1
_ITEMS = ("state", "buffer", "meta")


class CheckpointError(Exception):
    """A checkpoint is missing, incomplete or does not match the run; the message is one line."""


class DamagedCheckpoint(CheckpointError):
    """A checkpoint's files cannot be read back (as opposed to one that does not fit the run)."""


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    text = text if len(text) <= 160 else text[:157] + "..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


# How a failed tensorstore read describes itself: older orbax quotes the read's spec, newer
# names the array index it was reading and prints the TensorStore.
_STRAY_READ_MARKS = ("tensorstore_spec", "Encountered error while reading array index", "TensorStore(")


def _is_stray(error: Optional[BaseException]) -> bool:
    """A failed tensorstore read, or the closed event loop that the reads still in flight hit."""
    if error is None:
        return False
    text = str(error)
    return (isinstance(error, RuntimeError) and text == "Event loop is closed") or any(
        mark in text for mark in _STRAY_READ_MARKS)


class _DropStrayReadRecords(logging.Filter):
    """Drops asyncio's report of a task's or future's exception that nothing retrieved, where
    the exception is a stray read's (`_is_stray`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        unretrieved = record.getMessage().startswith(("Task exception was never retrieved",
                                                      "Future exception was never retrieved"))
        return not (unretrieved and _is_stray(error))


def _drop_stray_read_reports() -> None:
    """Keeps the reads a failed restore leaves in flight from printing over the run's output.

    When one array cannot be read, orbax gives up on the restore and closes its event loop while
    tensorstore's reads of the other arrays are still in flight, and each of those reports its
    own end with a traceback: one that ends after the loop closed through `sys.unraisablehook`
    ("Event loop is closed", possibly before the restore's error reaches us) or as the coroutine
    that was reading (its own read error), one that failed before through asyncio's logger when
    its task or future is garbage-collected ("Task (Future)
    exception was never retrieved"). Which a read takes depends on timing. The restore's failure
    is reported as one line, so from the first restore on exactly those reports are dropped; any
    other unraisable exception or asyncio record still gets through. Installed once."""
    if not getattr(sys.unraisablehook, "drops_stray_reads", False):
        previous = sys.unraisablehook

        def hook(unraisable):
            if not _is_stray(unraisable.exc_value):
                previous(unraisable)

        hook.drops_stray_reads = True
        sys.unraisablehook = hook
    asyncio_logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _DropStrayReadRecords) for f in asyncio_logger.filters):
        asyncio_logger.addFilter(_DropStrayReadRecords())


def orbax_restore(where: str, restore, *args, **kwargs):
    """`restore(*args, **kwargs)`, an orbax restore, with any failure as one line: the
    `DamagedCheckpoint` "<where> (<error>)"."""
    _drop_stray_read_reports()
    try:
        return restore(*args, **kwargs)
    except Exception as error:  # orbax raises many types for a damaged or mismatched directory
        raise DamagedCheckpoint(f"{where} ({_one_line(error)})") from None


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def _path_names(path) -> tuple[str, ...]:
    names = []
    for entry in path:
        for attr in ("name", "key", "idx"):
            if hasattr(entry, attr):
                names.append(str(getattr(entry, attr)))
                break
        else:
            names.append(str(entry))
    return tuple(names)


def _nest(pairs) -> dict:
    tree: dict = {}
    for names, leaf in pairs:
        node = tree
        for name in names[:-1]:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise CheckpointError(f"pytree path {'/'.join(names)} collides with a leaf")
        if names[-1] in node:
            raise CheckpointError(f"two pytree leaves are both named {'/'.join(names)}")
        node[names[-1]] = leaf
    return tree


def _lookup(tree: dict, names: tuple[str, ...]):
    for name in names:
        tree = tree[name]
    return tree


def to_tree(state: Any) -> dict:
    """`state` (concrete or abstract) as a nested dict of plain arrays: keys become key data."""

    def plain(x):
        if _is_key(x):
            return jax.random.key_data(x) if isinstance(x, jax.Array) else jax.eval_shape(jax.random.key_data, x)
        return x

    leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    return _nest((_path_names(path), plain(leaf)) for path, leaf in leaves)


def from_tree(tree: dict, template: Any) -> Any:
    """Inverse of `to_tree`: the pytree of `template` with its leaves looked up in `tree`."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, like in leaves:
        value = _lookup(tree, _path_names(path))
        out.append(jax.random.wrap_key_data(value) if _is_key(like) else value)
    return jax.tree_util.tree_unflatten(treedef, out)


def _restore_target(abstract: dict) -> dict:
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), abstract)


def abstract_state(trainer: Trainer) -> TrainState:
    """Shapes and dtypes of `trainer.init_seeds(trainer.seed_keys())`, without allocating."""
    return jax.eval_shape(trainer.init_seeds, trainer.seed_keys())


def nbytes(abstract: Any) -> int:
    """Bytes of an abstract pytree (key leaves counted as their key data)."""
    return int(sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(to_tree(abstract))))


def empty_buffer(template: ReplayBuffer) -> ReplayBuffer:
    """A zero-filled buffer (size 0) shaped like the abstract `template`."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)


def with_capacity(buffer: ReplayBuffer, capacity: int) -> ReplayBuffer:
    """The abstract `buffer` (seed axis first) with `capacity` slots per agent: the shapes a
    checkpoint written at that capacity holds (see `grow_buffer`)."""

    def resized(x):
        shape = (x.shape[0], capacity, *x.shape[2:])
        return jax.ShapeDtypeStruct(shape, x.dtype, sharding=getattr(x, "sharding", None))

    return buffer.replace(capacity=capacity, data=jax.tree.map(resized, buffer.data))


def grow_buffer(buffer: ReplayBuffer, capacity: int, sharding=None) -> ReplayBuffer:
    """The same transitions (seed axis first) in a larger ring, laid out so that slots
    `[0, size)` hold them oldest first, as a buffer of that capacity would have written them.
    `sharding`, if given, places every leaf of the result (e.g. a population's sharding)."""
    if capacity == buffer.capacity:
        return buffer
    if capacity < buffer.capacity:
        raise CheckpointError(f"cannot shrink the replay buffer from {buffer.capacity} to {capacity} slots")

    def one(buf: ReplayBuffer) -> ReplayBuffer:
        # A full ring's oldest transition sits at `position`; an unfilled one starts at 0.
        shift = jnp.where(buf.size >= buf.capacity, buf.position, 0)
        pad = capacity - buf.capacity

        def move(x):
            x = jnp.roll(x, -shift, axis=0)
            return jnp.concatenate([x, jnp.zeros((pad, *x.shape[1:]), x.dtype)], axis=0)

        data = jax.tree.map(move, buf.data)
        return ReplayBuffer(data=data, position=buf.size, size=buf.size, capacity=capacity)

    return jax.jit(jax.vmap(one), out_shardings=sharding)(buffer)


class Checkpointer:
    """Saves and restores whole `TrainState`s under `directory`, keeping the newest `keep`."""

    def __init__(self, directory: str, *, keep: int = 3, save_buffer: bool = True, read_only: bool = False):
        self.directory = directory
        self.save_buffer = save_buffer
        if read_only and not os.path.isdir(self.directory):
            raise CheckpointError(f"no checkpoints in {directory} (the directory is missing)")
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else keep,
            save_interval_steps=0 if read_only else 1,
            create=not read_only,
            read_only=read_only,
            # A process killed mid-save leaves a temporary directory; the next writer removes it.
            cleanup_tmp_directories=not read_only,
            enable_async_checkpointing=False,
        )
        # Orbax warns on every read-only open, which is all that eval and render do.
        absl_logger = logging.getLogger("absl")
        level = absl_logger.level
        absl_logger.setLevel(logging.ERROR if read_only else level)
        try:
            self._manager = ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=_ITEMS)
        finally:
            absl_logger.setLevel(level)

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._manager.close()

    def _not_directories(self) -> set[int]:
        """Steps whose name under the directory is taken by something other than a directory
        (orbax's manager does not list them, which would make an older step the latest)."""
        if not os.path.isdir(self.directory):
            return set()
        return {int(name) for name in os.listdir(self.directory)
                if name.isdigit() and not os.path.isdir(os.path.join(self.directory, name))}

    def steps(self) -> list[int]:
        """The saved steps, oldest first, counting a step name that is not a directory (it is
        read as a damaged checkpoint)."""
        return sorted({*self._manager.all_steps(), *self._not_directories()})

    def latest_step(self) -> Optional[int]:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, state: TrainState, meta: Optional[dict] = None) -> int:
        """Write `state` at step `state.env_steps` and return that step. Blocks until the
        checkpoint is complete on disk, so the caller may then donate `state`."""
        tree = to_tree(state)
        buffer = tree.pop("buffer")
        step = int(np.asarray(jax.device_get(state.env_steps)).reshape(-1)[0])
        meta = dict(meta or {})
        meta.update(
            format=FORMAT,
            env_steps=step,
            has_buffer=self.save_buffer,
            buffer_capacity=int(state.buffer.capacity),
        )
        items = {"state": ocp.args.StandardSave(tree), "meta": ocp.args.JsonSave(meta)}
        if self.save_buffer:
            items["buffer"] = ocp.args.StandardSave(buffer)
        # The caller decides when to save: orbax's own interval policy must not skip a step.
        self._manager.save(step, args=ocp.args.Composite(**items), force=True)
        self._manager.wait_until_finished()
        return step

    def read_meta(self, step: Optional[int] = None) -> tuple[int, dict]:
        step = self._resolve(step)
        if step in self._not_directories():
            raise DamagedCheckpoint(f"checkpoint {self.directory}/{step} is not a directory")
        meta = orbax_restore(f"checkpoint {self.directory}/{step} cannot be read",
                             self._manager.restore, step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise DamagedCheckpoint(f"checkpoint {self.directory}/{step} has no valid metadata")
        return step, meta

    def _resolve(self, step: Optional[int]) -> int:
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoints in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise CheckpointError(
                f"no checkpoint at env step {step} in {self.directory}; saved steps: {', '.join(map(str, steps))}"
            )
        return step

    def restore(
        self, template: TrainState, step: Optional[int] = None, *, with_buffer: bool = True
    ) -> tuple[TrainState, dict]:
        """The state saved at `step` (default: the latest) in the structure of the abstract
        `template` (see `abstract_state`), and its metadata.

        The buffer comes back grown to the template's capacity when the run was extended. When
        it was not saved, or `with_buffer` is False, the state's buffer is empty (with
        `with_buffer=False`: None, for evaluation only).
        """
        step, meta = self.read_meta(step)
        where = f"checkpoint {self.directory}/{step}"
        tree = to_tree(template)
        buffer_tree = tree.pop("buffer")
        want_buffer = with_buffer and meta["has_buffer"]
        items = {"state": ocp.args.StandardRestore(_restore_target(tree))}
        saved_buffer = with_capacity(template.buffer, int(meta["buffer_capacity"]))
        if want_buffer:
            items["buffer"] = ocp.args.StandardRestore(_restore_target(to_tree(saved_buffer)))
        restored = orbax_restore(f"{where} cannot be restored", self._manager.restore, step,
                                 args=ocp.args.Composite(**items))
        tree = dict(restored.state)
        tree["buffer"] = restored.buffer if want_buffer else buffer_tree
        try:
            state = from_tree(tree, template.replace(buffer=saved_buffer) if want_buffer else template)
        except (KeyError, TypeError, ValueError) as error:
            raise CheckpointError(f"{where} does not match this run's config ({_one_line(error)})") from None
        if want_buffer:
            state = state.replace(buffer=grow_buffer(state.buffer, template.buffer.capacity))
        elif with_buffer:
            state = state.replace(buffer=empty_buffer(template.buffer))
        else:
            state = state.replace(buffer=None)
        return state, meta

    def restore_latest_good(self, template: TrainState) -> tuple[TrainState, dict, list[tuple[int, str]]]:
        """Like `restore` of the latest step, but a damaged checkpoint (files that cannot be read
        back) gives way to the next older one. Returns (state, meta, skipped), `skipped` being
        the newer damaged steps with their errors. A checkpoint that does not fit the run stops
        the search: the older ones were written by the same run."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoints in {self.directory}")
        (state, meta), skipped = restore_newest(reversed(steps), lambda step: self.restore(template, step))
        return state, meta, skipped


def restore_newest(candidates, restore):
    """`restore(c)` of the first of `candidates` (newest first) that is not damaged: returns
    (its result, [(c, error) of each newer damaged one]). Raises `DamagedCheckpoint` naming the
    newest one's error when every candidate is damaged; other errors pass through."""
    skipped: list[tuple[Any, str]] = []
    for candidate in candidates:
        try:
            return restore(candidate), skipped
        except DamagedCheckpoint as error:
            skipped.append((candidate, str(error)))
    if not skipped:
        raise CheckpointError("no checkpoints to restore")
    more = f" (and the {len(skipped) - 1} older one{'s' if len(skipped) > 2 else ''})" if len(skipped) > 1 else ""
    raise DamagedCheckpoint(f"{skipped[0][1]}{more}")


def set_aside(path: str) -> str:
    """Rename the damaged checkpoint `path` (a directory, or a file in its place) to
    `damaged-<name>[-n]` beside it: out of the way of whatever lists checkpoints (neither
    orbax's manager nor `jaxsac.parallel.list_checkpoints` matches that name) but kept for
    inspection. Returns the new path."""
    head, name = os.path.split(os.path.abspath(path))
    target, n = os.path.join(head, f"damaged-{name}"), 1
    while os.path.exists(target):
        target, n = os.path.join(head, f"damaged-{name}-{n}"), n + 1
    os.rename(path, target)
    return target
