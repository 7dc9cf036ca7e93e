"""Test session setup: two CPU devices, and one on-disk XLA cache so that the CLI
subprocesses that compile the same program as an earlier test skip most of it."""

import os
import tempfile

_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="vbdsqn-jax-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
# Two CPU devices, as the CLI sets up on a 2-core machine: experiments whose run
# count is even are split over both, so the sharded program is what gets tested.
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
