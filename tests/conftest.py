"""Session-wide test settings.

JAX's persistent compilation cache is on for in-process tests too: many tests build the same
small programs (the same static config with different traced hyperparameters or seeds), and
the second build of an identical program then loads it instead of compiling it again.
"""

import os
import tempfile

import jax


def pytest_configure(config):
    cache = os.environ.get("JAXSAC_TEST_JAX_CACHE") or os.path.join(
        tempfile.gettempdir(), f"jaxsac-test-jax-cache-{os.getuid()}")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
