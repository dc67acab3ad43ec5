"""Helpers shared by the command-line and checkpoint tests: tiny runs, subprocesses, restores."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import subprocess
import sys

import jax
import numpy as np

# Tiny networks and short chunks: a run compiles in a few seconds on a laptop CPU.
TINY = ["--hidden-sizes", "16", "16", "--log-every", "100", "--eval-every", "300", "--eval-episodes", "2",
        "--learning-starts", "100", "--batch-size", "32", "--episode-length", "50"]


def cli_env(cache_dir) -> dict:
    """Environment of a `jaxsac` subprocess: a persistent compilation cache shared by the
    subprocesses of a test session, so that runs of one config compile once."""
    env = dict(os.environ)
    env.update(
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
