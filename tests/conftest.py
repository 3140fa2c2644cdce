"""Shared test set-up: JAX on the CPU and a persistent compilation cache for the session.

Many tests build the same tiny trainer afresh (new closures, so new jit caches); the
persistent cache recognises the identical programs and skips their recompilation.
"""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

_CACHE = os.environ.get("ARTJAX_TEST_COMPILE_CACHE") or os.path.join(
    tempfile.gettempdir(), "artjax-test-jax-cache"
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
