"""One checkpoint format for every run: `checkpoints/step_<env_steps>/`, an orbax directory of the
whole population state (the buffer optional), its layout and metadata, and `checksums.json`, the
SHA-256 of every file. Orbax renames a finished save into place, so a killed save leaves only its
`step_<n>.orbax-checkpoint-tmp` (which a resume removes); the checksums come last, so a checkpoint
without them, or whose files no longer match them, is damaged: it is set aside and the next older
one restores. A save that fails (no space, a read-only or vanished directory) removes what it wrote.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import threading
import time
import traceback
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.run.population import all_processes, barrier, is_key, is_primary

FORMAT = 3  # 3: the loop state carries the latest training return
CHECKSUMS = "checksums.json"
_STEP = re.compile(r"^step_(\d+)$")
# How tensorstore (in orbax's exceptions) says which of these stopped a write.
_WRITE_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOENT, errno.ENOTDIR,
                 errno.EFBIG, errno.EIO)


class CheckpointError(Exception):
    """A checkpoint is missing or does not fit the run; the message is one line."""


class DamagedCheckpoint(CheckpointError):
    """A checkpoint's files cannot be read back as they were written."""


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text[:160]}" if text else type(error).__name__


def _flatten(tree):
    """Leaves under index names (orbax keys must be plain), their paths, and each typed key's PRNG impl."""
    path_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    flat, paths, key_impls = {}, [], {}
    for i, (path, leaf) in enumerate(path_leaves):
        name = f"{i:05d}"
        paths.append(jax.tree_util.keystr(path))
        if is_key(leaf):
            if isinstance(leaf, jax.Array):
                key_impls[name] = str(jax.random.key_impl(leaf))
                leaf = jax.random.key_data(leaf)
            else:
                data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(leaf.shape, leaf.dtype))
                leaf = jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=leaf.sharding)
        flat[name] = leaf
    return flat, paths, key_impls, treedef


def _stored(flat: dict) -> dict:
    """What orbax saves of `_flatten`'s leaves: zero-size ones (an env state's empty contact arrays,
    say) hold no data and orbax refuses them; `_unflatten` makes them again from their shapes."""
    return {name: leaf for name, leaf in flat.items() if 0 not in np.shape(leaf)}


def _unflatten(treedef, flat: dict, got: dict, key_impls: dict):
    """The tree of `_flatten`'s abstract leaves `flat` from orbax's restored `got`, typed keys
    wrapped again with their saved PRNG impl."""
    def leaf(name, like):
        x = got[name] if name in got else jax.device_put(np.zeros(like.shape, like.dtype), like.sharding)
        return jax.random.wrap_key_data(x, impl=key_impls[name]) if name in key_impls else x

    return jax.tree_util.tree_unflatten(treedef, [leaf(n, like) for n, like in flat.items()])


def _digests(path: str) -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(path):
        for name in sorted(files):
            full = os.path.join(root, name)
            rel = os.path.relpath(full, path)
            if not rel.startswith(CHECKSUMS):
                with open(full, "rb") as f:
                    out[rel] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


def list_steps(directory: str) -> list[tuple[int, str]]:
    """(step, path) of the checkpoints under `directory`, oldest first (a non-directory too: damaged)."""
    if not os.path.isdir(directory):
        return []
    found = [(int(m.group(1)), os.path.join(directory, n)) for n in os.listdir(directory) if (m := _STEP.match(n))]
    return sorted(found)


def step_path(directory: str, env_steps: int) -> str:
    return os.path.join(directory, f"step_{int(env_steps)}")


def save(directory: str, state, metadata: dict, *, keep: int, with_buffer: bool = True) -> str:
    """Write `state` (every process calls this) as the checkpoint of `metadata["env_steps"]`, then
    its checksums, then drop all but the newest `keep`. Returns when complete: `state` may be donated.
    Where a write fails it raises an OSError once every write of orbax's threads has ended and
    nothing of this checkpoint is left; the older checkpoints stay as they were."""
    path = step_path(directory, metadata["env_steps"])
    try:
        _save(directory, path, state, metadata, keep, with_buffer)
        return path
    except BaseException as error:
        failed = _write_error(error)
        if failed is None:
            _discard(directory, path)
            raise
        failure = OSError(failed.errno, failed.strerror, path)
    _discard(directory, path)  # now that the failure's traceback no longer holds orbax's abandoned writes
    raise failure


def _discard(directory: str, path: str, calm_s: float = 0.2, limit_s: float = 60.0) -> None:
    """What a failed save left: the coroutines of orbax's abandoned writes end now (at interpreter exit
    they would fail on its teardown, each with a traceback), then its files go. Tensorstore's writes
    that orbax abandoned run on in C++ threads and make the directories they need, so its temporary
    directory is removed until nothing has come back for `calm_s`."""
    with _quiet():
        gc.collect()
    if not is_primary():
        return
    if not os.path.isfile(os.path.join(path, CHECKSUMS)):
        _remove(path)
    start = calm = time.monotonic()
    while time.monotonic() - calm < calm_s and time.monotonic() - start < limit_s:
        for partial in _partials(directory, os.path.basename(path)):
            _remove(partial)
            calm = time.monotonic()
        time.sleep(0.01)


def _save(directory: str, path: str, state, metadata: dict, keep: int, with_buffer: bool) -> None:
    import orbax.checkpoint as ocp
    if is_primary():
        if not os.path.isdir(directory):
            os.mkdir(directory)  # not makedirs: a run directory deleted under the run is not made anew
        if os.path.lexists(path):  # a step saved again after a resume from an older checkpoint
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    barrier("jaxsac-checkpoint-dir")
    meta = dict(metadata, format=FORMAT, has_buffer=with_buffer, buffer_capacity=int(state.buffer.capacity))
    flat, paths, key_impls, _ = _flatten(state.replace(buffer=None))
    items = {"state": ocp.args.StandardSave(_stored(flat)),
             "layout": ocp.args.JsonSave({"paths": paths, "key_impls": key_impls, "metadata": meta})}
    if with_buffer:
        items["buffer"] = ocp.args.StandardSave(_stored(_flatten(state.buffer)[0]))
    threads = set(threading.enumerate())
    with _quiet():  # orbax logs each failed write of its threads with a traceback; ours is one line
        try:
            with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
                ckptr.save(os.path.abspath(path), args=ocp.args.Composite(**items))
        except BaseException:
            # The first failed write raises here while orbax's other writes go on in its threads:
            # they end now, not while the partial checkpoint is removed, nor at interpreter exit.
            deadline = time.monotonic() + 120
            while (running := set(threading.enumerate()) - threads) and time.monotonic() < deadline:
                for thread in running:  # which may start others; Thread.join: orbax's own raises their errors
                    with contextlib.suppress(RuntimeError):  # one still starting
                        threading.Thread.join(thread, max(0.0, deadline - time.monotonic()))
            raise
    barrier("jaxsac-checkpoint-saved")
    if is_primary():
        digests, tmp = _digests(path), os.path.join(path, CHECKSUMS + ".tmp")
        with open(tmp, "w") as f:
            json.dump(digests, f)
        os.replace(tmp, os.path.join(path, CHECKSUMS))
        for _, old in list_steps(directory)[:-keep]:
            _remove(old)
    barrier("jaxsac-checkpoint-done")


def _remove(path: str) -> None:
    with contextlib.suppress(OSError):
        shutil.rmtree(path) if os.path.isdir(path) and not os.path.islink(path) else os.remove(path)


def _write_error(error: BaseException):
    """The OSError behind a failed save, as raised or as tensorstore words it; None for another failure."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, OSError):
            return error
        code = next((c for c in _WRITE_ERRORS if os.strerror(c) in str(error)), None)
        if code is not None:
            return OSError(code, os.strerror(code))
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _partials(directory: str, step: str = r"step_\d+") -> list[str]:
    """Orbax's temporary directories of saves (of `step`) that were not renamed into place."""
    with contextlib.suppress(OSError):
        return [os.path.join(directory, n) for n in sorted(os.listdir(directory))
                if re.match(rf"{step}\.orbax-checkpoint-tmp", n)]
    return []


def remove_partial(directory: str) -> list[str]:
    """Remove what the saves that never finished left in `directory`; returns their paths. Only
    while no process can be saving there (the run's lock held)."""
    removed = _partials(directory)
    for path in removed:
        _remove(path)
    return removed


def verify(path: str) -> None:
    """DamagedCheckpoint unless every file of `path` matches the checksums written with it."""
    if not os.path.isdir(path):
        raise DamagedCheckpoint(f"checkpoint {path} is not a directory")
    try:
        with open(os.path.join(path, CHECKSUMS)) as f:
            expected = json.load(f)
    except (OSError, ValueError):
        raise DamagedCheckpoint(f"checkpoint {path} has no readable {CHECKSUMS} (it was not completely written)") from None
    found = _digests(path)
    for name in sorted(set(expected) | set(found)):
        if expected.get(name) != found.get(name):
            what = "is missing" if name not in found else "is not in the checksums" if name not in expected else \
                "does not match its checksum"
            raise DamagedCheckpoint(f"checkpoint {path}: file {name} {what}")


def _not_a_stray_read(record: logging.LogRecord) -> bool:
    """A log filter: False for asyncio's report of an orbax read that failed after the restore gave up."""
    text = record.getMessage()
    if not text.startswith(("Task exception was never retrieved", "Future exception was never retrieved")):
        return True
    frames = traceback.extract_tb(record.exc_info[2]) if record.exc_info and record.exc_info[2] else []
    # A read that fails inside tensorstore has no Python frames; its message names tensorstore.
    return not any(mark in text for mark in ("orbax", "tensorstore")) and not any("orbax" in f.filename for f in frames)


def _drop_stray_reads() -> None:
    """A restore that fails on one array leaves orbax's reads of the others in flight; ending after
    the restore returned, each reports a traceback (task never retrieved, or event loop closed), or
    a coroutine it never ran warns when freed. Not the user's concern: dropped by a log filter, an
    unraisable hook (installed once) and a warnings filter (which a caller's catch_warnings may undo)."""
    warnings.filterwarnings("ignore", r"coroutine '[^']*' was never awaited", RuntimeWarning)
    previous = sys.unraisablehook
    if getattr(previous, "jaxsac", False):
        return

    def hook(unraisable):
        error = unraisable.exc_value
        if not (isinstance(error, RuntimeError) and str(error) == "Event loop is closed"):
            previous(unraisable)

    hook.jaxsac = True
    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_not_a_stray_read)


@contextlib.contextmanager
def _quiet():
    """Orbax logs its own read errors (absl, asyncio); ours is one line."""
    _drop_stray_reads()
    loggers = [logging.getLogger(n) for n in ("absl", "asyncio")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _read(path: str, failure: str, **items) -> dict:
    """Orbax's restore of `items` from `path`; a one-line DamagedCheckpoint where it fails."""
    import orbax.checkpoint as ocp
    try:
        with _quiet(), ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            return ckptr.restore(os.path.abspath(path), args=ocp.args.Composite(**items))
    except Exception as error:  # orbax raises many types for a directory it cannot read
        raise DamagedCheckpoint(f"checkpoint {path} {failure} ({_one_line(error)})") from None


def restore(path: str, like: Callable[[dict], Any], with_buffer: bool = True) -> tuple[Any, dict]:
    """(state, metadata) at `path`, verified, onto the abstract state `like(metadata)` (its buffer at
    the saved capacity). Without a saved buffer, or with `with_buffer=False`, the buffer is None."""
    import orbax.checkpoint as ocp
    verify(path)
    layout = _read(path, "cannot be read", layout=ocp.args.JsonRestore())["layout"]
    meta = layout.get("metadata") if isinstance(layout, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not in jaxsac's checkpoint format {FORMAT} "
                              f"(format {meta.get('format', 1) if isinstance(meta, dict) else 'unknown'})")
    try:
        template = like(meta)
    except ValueError as error:
        raise DamagedCheckpoint(f"checkpoint {path} {error}") from None
    flat, paths, _, treedef = _flatten(template.replace(buffer=None))
    if layout.get("paths") != paths:
        raise CheckpointError(f"checkpoint {path} holds another state than this run's config builds")
    items = {"state": ocp.args.StandardRestore(_stored(flat))}
    read_buffer = bool(meta.get("has_buffer")) and with_buffer
    if read_buffer:
        flat_buffer, _, _, buffer_def = _flatten(template.buffer)
        items["buffer"] = ocp.args.StandardRestore(_stored(flat_buffer))
    restored = _read(path, "cannot be restored", **items)
    state = _unflatten(treedef, flat, restored["state"], layout["key_impls"])
    if read_buffer:
        state = state.replace(buffer=_unflatten(buffer_def, flat_buffer, restored["buffer"], {}))
    return state, meta


def restore_newest(directory: str, like: Callable[[dict], Any], with_buffer: bool = True):
    """`restore` of the newest checkpoint every process reads intact: (state, metadata, [(path, error)
    of each newer damaged one])."""
    skipped = []
    for _, path in reversed(list_steps(directory)):
        try:
            result, error = restore(path, like, with_buffer), None
        except DamagedCheckpoint as damaged:
            result, error = None, damaged
        if not all_processes(error is None):
            error = error or DamagedCheckpoint(f"checkpoint {path} cannot be restored by another process")
        if error is None:
            return (*result, skipped)
        skipped.append((path, str(error)))
    if not skipped:
        raise CheckpointError(f"no checkpoints in {directory}")
    more = f" (and {len(skipped) - 1} older)" if len(skipped) > 1 else ""
    raise DamagedCheckpoint(f"{skipped[0][1]}{more}")


def set_aside(path: str) -> str:
    """Rename a damaged checkpoint to `damaged-<name>[-n]` beside it (out of `list_steps`' way)."""
    head, name = os.path.split(os.path.abspath(path))
    target, n = os.path.join(head, f"damaged-{name}"), 1
    while os.path.lexists(target):
        target, n = os.path.join(head, f"damaged-{name}-{n}"), n + 1
    os.rename(path, target)
    return target


def with_capacity(buffer, capacity: int):
    """The abstract population buffer with `capacity` slots per replica (a checkpoint's)."""
    def resized(x):
        return jax.ShapeDtypeStruct((*x.shape[:2], capacity, *x.shape[3:]), x.dtype, sharding=x.sharding)

    return buffer.replace(capacity=capacity, data=jax.tree.map(resized, buffer.data))


def grow_buffer(buffer, capacity: int, sharding=None):
    """The same transitions ([agents, replicas] first) in a larger ring, oldest first from slot 0, as a
    buffer of that capacity would hold them (a run extended on resume)."""
    if capacity == buffer.capacity:
        return buffer

    def one(buf):
        shift = jnp.where(buf.size >= buf.capacity, buf.position, 0)

        def move(x):
            x = jnp.roll(x, -shift, axis=0)
            return jnp.concatenate([x, jnp.zeros((capacity - buf.capacity, *x.shape[1:]), x.dtype)])

        return buf.replace(data=jax.tree.map(move, buf.data), position=buf.size, capacity=capacity)

    return jax.jit(jax.vmap(jax.vmap(one)), out_shardings=sharding)(buffer)


def empty_buffer(abstract, sharding):
    return jax.jit(lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract), out_shardings=sharding)()


def nbytes(abstract) -> int:
    """Bytes of an abstract pytree (keys as their key data)."""
    flat = _flatten(abstract)[0]
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in flat.values()))
