"""Helpers shared by the command-line and checkpoint tests: tiny runs, subprocesses, restores."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys

import jax

# Tiny networks and short chunks: a run compiles in a few seconds on a laptop CPU.
TINY = ["--hidden-sizes", "16", "16", "--log-every", "100", "--eval-every", "300", "--eval-episodes", "2",
        "--learning-starts", "100", "--batch-size", "32", "--episode-length", "50"]
# A tiny run whose buffer (100 slots) is full after one chunk: extending it on resume, or
# changing its traced hyperparameters (learning rates, reward scale), compiles nothing new.
SMALL = [*TINY, "--buffer-size", "100", "--checkpoint-every", "200"]
# The checkout under test: `python -m jaxsac.cli` in a subprocess must import it, not an
# installed jaxsac.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli_env(cache_dir=None) -> dict:
    """Environment of a `jaxsac` subprocess: this checkout's jaxsac, and a persistent
    compilation cache (default: the one of the in-process tests) so that runs of one config
    compile once."""
    if cache_dir is None:
        cache_dir = jax.config.jax_compilation_cache_dir
    env = dict(os.environ)
    env.update(
        PYTHONPATH=os.pathsep.join([ROOT, *filter(None, [os.environ.get("PYTHONPATH")])]),
        JAX_COMPILATION_CACHE_DIR=str(cache_dir),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        PYTHONUNBUFFERED="1",
    )
    return env


@contextlib.contextmanager
def shared_dir(tmp_path_factory, name):
    """A directory shared by all pytest-xdist workers of a session, held under an exclusive
    lock: the first worker creates what is inside, the others wait and reuse it."""
    base = tmp_path_factory.getbasetemp()
    # Under xdist each worker's base is a child of the session's directory.
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / name
    root.mkdir(exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield root
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def jaxsac_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "jaxsac.cli", *map(str, args)]


def run_cli(args, env, cwd, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(jaxsac_cmd(*args), env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def fails(capsys, argv, message, progress: bool = False) -> str:
    """`jaxsac ARGV` in this process refuses with exit status 2 and one line `jaxsac: error: ...`
    on stderr matching `message`; nothing on stdout. With `progress`, the lines of a compile
    that had to run to find the refusal may come first. Returns the error line."""
    from jaxsac.cli import main

    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert "Traceback" not in captured.err and not captured.out, captured
    if progress:
        assert all(re.match(r"jaxsac: (training |resuming |compiling .* \.\.\.$|compiled in [\d.]+ s$)", line)
                   for line in lines[:-1]), captured.err
        lines = lines[-1:]
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("jaxsac: error: "), lines[0]
    assert re.search(message, lines[0]), lines[0]
    return lines[0]


def small_run(run_dir, *flags, steps: int = 300):
    """A finished SMALL run made in this process (checkpoints at env steps 200 and 300)."""
    from jaxsac.cli import main

    assert main(["train", *SMALL, "--total-steps", str(steps), *map(str, flags), "--out", str(run_dir)]) == 0
    return run_dir


def trained_copy(tmp_path_factory, name: str = "trained"):
    """A copy of the session's one finished SMALL run (made once for all pytest-xdist workers),
    its lock last held by this process, as if it had trained it."""
    from jaxsac.run import rundir

    with shared_dir(tmp_path_factory, "jaxsac-small-run") as root:
        source = root / "run"
        if not os.path.isfile(os.path.join(step_dir(source, 300), "checksums.json")):
            shutil.rmtree(source, ignore_errors=True)
            small_run(source)
    run = shutil.copytree(source, tmp_path_factory.mktemp(name) / "run")
    with rundir.locked(str(run)):
        pass
    return run


def step_dir(run_dir, step) -> str:
    return os.path.join(str(run_dir), "checkpoints", f"step_{step}")


def data_file(step_path, item: str = "state") -> str:
    """The largest file of a checkpoint's `item` (state or buffer): array data."""
    files = [os.path.join(d, n) for d, _, names in os.walk(os.path.join(str(step_path), item)) for n in names]
    return max(files, key=os.path.getsize)


def flip_byte(path, offset=None) -> None:
    """Invert one byte of a file (default: its middle one)."""
    with open(path, "r+b") as f:
        data = bytearray(f.read())
        i = len(data) // 2 if offset is None else offset
        data[i] ^= 0xFF
        f.seek(0)
        f.write(data)


def resign(step_path) -> None:
    """Rewrite a checkpoint's checksums.json to match its files as they are now: damage the
    checksums cannot see, to try what reads past them."""
    step_path = str(step_path)
    digests = {}
    for d, _, names in os.walk(step_path):
        for name in names:
            rel = os.path.relpath(os.path.join(d, name), step_path)
            if rel != "checksums.json":
                with open(os.path.join(d, name), "rb") as f:
                    digests[rel] = hashlib.sha256(f.read()).hexdigest()
    with open(os.path.join(step_path, "checksums.json"), "w") as f:
        json.dump(digests, f)


def snapshot(root) -> dict:
    """Every file and directory under `root` with the hash of its contents."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        rel = os.path.relpath(dirpath, root)
        out[rel + "/"] = None
        for name in filenames:
            with open(os.path.join(dirpath, name), "rb") as f:
                out[os.path.join(rel, name)] = hashlib.sha256(f.read()).hexdigest()
    return out


def restore_tree(run_dir, step=None, with_buffer=True) -> tuple[dict, dict]:
    """A run's checkpoint as a pytree of numpy arrays (key data for keys), and its metadata."""
    from jaxsac.run import driver, population

    _, state, meta, _, _ = driver.restore_run(str(run_dir), step, with_buffer=with_buffer)
    return population.to_host(state), meta


def assert_trees_bitwise_equal(a: dict, b: dict) -> int:
    """Same structure, dtypes, shapes and bits; returns the number of leaves compared."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    for path, x, y in zip(paths, jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.dtype == y.dtype and x.shape == y.shape, path
        # Bitwise, so that NaN payloads and -0.0 count too.
        assert x.tobytes() == y.tobytes(), f"{path} differs"
    return len(paths)


def constant_action_rollout(env, steps: int):
    """A jitted `run(keys, step_offsets, actions) -> (s0, (results, obs, step_counts))`: the envs
    reset from `keys`, their step counts shifted by `step_offsets`, then `steps` steps of `env`
    (an AutoResetEnv), each env with its own constant action."""

    @jax.jit
    def run(keys, step_offsets, actions):
        s0 = jax.vmap(env.reset)(keys)
        s0 = s0.replace(step_count=s0.step_count + step_offsets)

        def body(s, _):
            s, r = jax.vmap(env.step)(s, actions)
            return s, (r, s.obs, s.step_count)

        return s0, jax.lax.scan(body, s0, None, length=steps)[1]

    return run


class _Full:
    """A file under test whose flush (its own or its close's) may fail as on a full disk: the writes
    before it sit in its buffer."""

    def __init__(self, file, check):
        self._file, self._check = file, check

    def flush(self):
        self._check("flush")
        return self._file.flush()

    def close(self):
        try:
            self._check("flush")
        finally:
            self._file.close()

    def __getattr__(self, name):
        return getattr(self._file, name)

    def __iter__(self):
        return iter(self._file)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@contextlib.contextmanager
def disk_full(root, fails, code=errno.ENOSPC):
    """The writes under `root` for which `fails(op, path)` is true fail as on a full disk (or with
    `code`): op "open" (a file created for writing, left empty), "mkdir", "rename", "flush" (of a
    file opened for writing, by itself or its close), and "tensorstore" (orbax's array data and
    sharding files, written in its threads, failing with the ValueError tensorstore raises).
    Yields every (op, path) seen."""
    import builtins

    import pytest
    import tensorstore

    root, seen = str(root), []
    real_open, real_mkdir, real_rename, real_replace, real_ts_open = (
        builtins.open, os.mkdir, os.rename, os.replace, tensorstore.open)

    def check(op, path):
        seen.append((op, path))
        if fails(op, path):
            raise OSError(code, os.strerror(code), path)

    def open_(file, mode="r", *args, **kwargs):
        if not (isinstance(file, (str, os.PathLike)) and os.fspath(file).startswith(root) and set(mode) & set("wax+")):
            return real_open(file, mode, *args, **kwargs)
        path = os.fspath(file)
        try:
            check("open", path)
        except OSError:
            real_open(path, mode, *args, **kwargs).close()
            raise
        return _Full(real_open(file, mode, *args, **kwargs), lambda op: check(op, path))

    def mkdir(path, *args, **kwargs):
        if os.fspath(path).startswith(root):
            check("mkdir", os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    def renaming(real):
        def rename(src, dst, *args, **kwargs):
            if os.fspath(dst).startswith(root):
                check("rename", os.fspath(dst))
            return real(src, dst, *args, **kwargs)
        return rename

    async def refused(path):
        raise ValueError(f'RESOURCE_EXHAUSTED: Error writing local file "{path}": Failed to write: {os.strerror(code)}')

    def ts_open(spec, *args, **kwargs):
        found = re.search(rf"{re.escape(root)}[^'\"]*", str(spec))
        if found:
            try:
                check("tensorstore", found.group(0))
            except OSError:
                return refused(found.group(0))
        return real_ts_open(spec, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        for module, name, fake in ((builtins, "open", open_), (os, "mkdir", mkdir), (os, "rename", renaming(real_rename)),
                                   (os, "replace", renaming(real_replace)), (tensorstore, "open", ts_open)):
            patch.setattr(module, name, fake)
        yield seen


def fills_at(stage, root):
    """A disk that fills at `stage` (op, path under `root`): that write and every later one fail."""
    full = {"now": False}

    def fails(op, path):
        full["now"] = full["now"] or (op, os.path.relpath(path, root)) == stage
        return full["now"]

    return fails
