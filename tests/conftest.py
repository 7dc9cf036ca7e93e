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

import pytest  # noqa: E402

# Module-scoped fixtures that cost a compile or a training run. Under pytest-xdist
# (`-n auto --dist loadgroup`, as the Makefile runs the tiers) the tests that use one
# go to one worker, so it is built once rather than once per worker; a fixture
# parametrized by backend is one group per backend.
_SHARED_FIXTURES = {"reference", "stopped", "real_run", "rollout", "random_run", "heuristic_run"}


def pytest_collection_modifyitems(items):
    for item in items:
        if _SHARED_FIXTURES.intersection(item.fixturenames):
            callspec = getattr(item, "callspec", None)
            backend = callspec.params.get("backend", "") if callspec else ""
            item.add_marker(pytest.mark.xdist_group(":".join(filter(None, (item.module.__name__, backend)))))
