"""Test session setup: two CPU devices, and one on-disk XLA cache so that the CLI
subprocesses that compile the same program as an earlier test skip most of it.

The cache lives in `.pytest_cache/xla` (ignored by git, removed by `make clean`), so a
second `make test` skips most compilation; `JAX_COMPILATION_CACHE_DIR` overrides it.
XLA keys its entries by the program, the flags and the jaxlib version, so a stale
entry is never used."""

import os
from pathlib import Path

_DEFAULT = Path(__file__).resolve().parent.parent / ".pytest_cache" / "xla"
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_DEFAULT))
Path(_CACHE).mkdir(parents=True, exist_ok=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
# Two CPU devices, as the CLI sets up on a 2-core machine: experiments whose run
# count is even are split over both, so the sharded program is what gets tested.
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
