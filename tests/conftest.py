"""Shared test set-up: JAX on the CPU, a persistent compilation cache for the session,
and two XLA:CPU flags that make compiling cheaper.

Many tests build the same tiny trainer afresh (new closures, so new jit caches); the
persistent cache recognises the identical programs and skips their recompilation.

On a clean machine (CI: a fresh clone, an empty cache) most of the suite's time is XLA
compiling programs that then run for milliseconds, so the tests compile cheaply:
`--xla_backend_optimization_level=1` (the default is 2 or more) leaves every HLO pass as it
is and lowers only how hard LLVM optimises the machine code; `--xla_cpu_use_fusion_emitters
=false` has XLA:CPU fuse and emit its loops with its element-wise emitter, not the MLIR
fusion emitters: the same HLO from JAX, fused a little differently. Together they make a
tiny PPO chunk compile about 3x faster than XLA's defaults (benchmarks/RESULTS.md, "Scale").
Level 0 compiles faster still but is not used: its code runs far slower where a test does
real work (the authors' CNN teacher over 64 USAR episodes), and without the emitters it
breaks test_distributed.py's bit-equality of a 2 + 1 seed two-process run with a 3-seed
one, which holds at level 1 with the emitters on or off.
Fused sums may round differently in the last bit without the emitters; the bit-exactness
checks compare programs built alike (both sides in this process or in its children), and
test_train.py runs its determinism test once more with XLA's own defaults
(ARTJAX_TEST_XLA_DEFAULTS=1 takes both flags out of XLA_FLAGS, inherited ones included),
the code users get.
Child processes that the tests start inherit the flags (`tests.artjax.helpers.child_env`),
so parent and child compile alike. Set either flag in XLA_FLAGS to override it.
The cache lives in the temp dir between runs: a second run on one machine is warm, so time
the suite with ARTJAX_TEST_COMPILE_CACHE set to an empty dir to see what CI pays.
"""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
_FLAGS = (("xla_backend_optimization_level", "1"), ("xla_cpu_use_fusion_emitters", "false"))
if os.environ.get("ARTJAX_TEST_XLA_DEFAULTS") == "1":  # XLA's own values: drop any set
    os.environ["XLA_FLAGS"] = " ".join(
        f for f in os.environ.get("XLA_FLAGS", "").split() if not any(n in f for n, _ in _FLAGS))
else:
    for _flag, _value in _FLAGS:
        _set = os.environ.get("XLA_FLAGS", "")
        if _flag not in _set:
            os.environ["XLA_FLAGS"] = f"{_set} --{_flag}={_value}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.environ.get("ARTJAX_TEST_COMPILE_CACHE") or os.path.join(
    tempfile.gettempdir(), "artjax-test-jax-cache"
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
# The processes the tests start (the CLI, scripts) use the same cache, not the user's
# (`artjax` defaults to ~/.cache/artjax/jax), so a warm user cache cannot hide compile time.
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every program


@pytest.fixture
def sigint_raises():
    """SIGINT raises KeyboardInterrupt during the test, as at a terminal.

    Why: a shell without job control starts a background job (`pytest ... &`) with SIGINT
    ignored, and the runner rightly leaves an ignored SIGINT alone; the Ctrl-C tests would
    then wait for an interrupt that never comes."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)
