"""Session-wide test settings.

JAX's persistent compilation cache is on for in-process tests too: many tests build the same
small programs (the same static config with different traced hyperparameters or seeds), and
the second build of an identical program then loads it instead of compiling it again.
"""

import importlib.util
import os
import tempfile

import jax


def pytest_configure(config):
    cache = os.environ.get("JAXSAC_TEST_JAX_CACHE") or os.path.join(
        tempfile.gettempdir(), f"jaxsac-test-jax-cache-{os.getuid()}")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    if importlib.util.find_spec("warp") is not None:
        # MuJoCo Warp's CPU kernels, built once per model in a cold suite, built without LLVM's
        # optimizations: the Warp tests step a few envs a few steps, and 32.2 s of the two on a
        # cold kernel cache become 26.4 s. Warp keys its kernel cache by this level too.
        import warp

        warp.config.optimization_level = 0
