"""Test session setup: two CPU devices, one on-disk XLA cache so that the CLI
subprocesses that compile the same program as an earlier test skip most of it, and
the optimisation level each test compiles at.

The cache lives in `.pytest_cache/xla` (ignored by git, removed by `make clean`), so a
second `make test` skips most compilation; `JAX_COMPILATION_CACHE_DIR` overrides it.
XLA keys its entries by the program, the flags and the jaxlib version, so a stale
entry is never used."""

import os
import shutil
import sys
import tempfile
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
# Made now, so that no test's sweep (which sizes the CPU platform to its config's
# devices when JAX has not started) leaves a later test one device.
assert len(jax.devices()) == 2

import pytest  # noqa: E402
from jax._src import compiler as _xla_compiler  # noqa: E402

# Fixtures that cost a compile or a training run. Under pytest-xdist (`-n auto --dist
# loadgroup`, as the Makefile runs the tiers) the tests that use one go to one worker,
# so it is built once rather than once per worker: a module-scoped one groups its
# module's tests (one group per backend, if parametrized by backend), and the
# session-scoped smoke runs below group every test that uses them, whatever its module,
# one group per optimisation level (a module that defines its own fixture of the same
# name keeps it to itself).
_SHARED_FIXTURES = {"reference", "stopped", "optimized_reference", "real_run", "rollout", "random_run",
                    "heuristic_run", "grid_full"}


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> Path:
    """The smoke config with many chunks, trained without interruption (smoke_runs)."""
    from smoke_runs import train_reference

    return train_reference(tmp_path_factory.mktemp("reference") / "run")


@pytest.fixture(scope="session")
def optimized_reference(tmp_path_factory) -> Path:
    """`reference` trained at XLA's full optimisation, for the (slow) tests whose claim
    is that another program (a distributed sweep, the re-scorer) gives its bits in the
    code users run."""
    from smoke_runs import train_reference

    assert not jax.config.values["jax_disable_most_optimizations"], "only `optimized` tests may use it"
    return train_reference(tmp_path_factory.mktemp("optimized-reference") / "run")


@pytest.fixture(scope="session")
def stopped(tmp_path_factory) -> Path:
    """The same run stopped after 3 chunks: a checkpoint and its previous one."""
    from smoke_runs import train_stopped

    return train_stopped(tmp_path_factory.mktemp("stopped") / "run")


@pytest.fixture
def public_tmp():
    """A directory below /tmp that another user can reach (pytest's own is private)."""
    d = Path(tempfile.mkdtemp(prefix="vbdsqn-planted-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


# The optimisation level. Most tests check logic on tiny programs that run a few hundred
# steps, where XLA's optimisation passes cost more than they save: those compile with
# `jax_disable_most_optimizations` (~40 % less compile time), and so do the CLI
# subprocesses they start (the environment variable). A test whose claim is about the
# bits of optimised code (two different programs rounding alike: batch widths, devices,
# chunk boundaries, evaluation against training) or about what users run (fidelity,
# learning, distributed: most of the slow tier) compiles as users compile: it is marked
# `optimized`.


# The quick level also compiles fusions with XLA:CPU's older LLVM IR emitters, in this
# process and in every Python subprocess a test starts, alike (subprocess_site/
# quick_level.py says why it is not XLA_FLAGS): its `sitecustomize` goes on their
# PYTHONPATH. A test that sets a subprocess's PYTHONPATH keeps it with
# `quick_level.pythonpath(...)`.
_SITE = str(Path(__file__).resolve().parent / "subprocess_site")
if _SITE not in sys.path:
    sys.path.insert(0, _SITE)
import quick_level  # noqa: E402

quick_level.install(_xla_compiler)
os.environ["PYTHONPATH"] = quick_level.pythonpath(
    *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p != _SITE))


def _optimized(item) -> bool:
    return item.get_closest_marker("optimized") is not None


def _group(item) -> str | None:
    shared = {name: defs[-1] for name, defs in item._fixtureinfo.name2fixturedefs.items() if name in _SHARED_FIXTURES}
    if not shared:
        return None
    if any(fixture.scope == "session" for fixture in shared.values()):
        return "smoke-runs-optimized" if _optimized(item) else "smoke-runs"
    callspec = getattr(item, "callspec", None)
    backend = callspec.params.get("backend", "") if callspec else ""
    return ":".join(filter(None, (item.module.__name__, backend)))


def pytest_collection_modifyitems(items):
    levels: dict[str, bool] = {}
    for item in items:
        group = _group(item)
        if group is None:
            continue
        item.add_marker(pytest.mark.xdist_group(group))
        # A shared fixture is built under the first test that asks for it.
        if levels.setdefault(group, _optimized(item)) != _optimized(item):
            raise pytest.UsageError(f"the tests sharing {group}'s fixtures must all be `optimized`, or none")
    # The optimised tests first (several of the longest are among them, and a long test
    # handed out last keeps one worker busy while the other idles), then the quick ones: a
    # worker switches level once or twice, not at every test (a stable sort, so a
    # module's tests stay together).
    items.sort(key=lambda item: not _optimized(item))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    quick = not _optimized(item)
    if jax.config.values["jax_disable_most_optimizations"] != quick:
        jax.config.update("jax_disable_most_optimizations", quick)
        jax.clear_caches()  # the in-memory executables were compiled at the other level
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1" if quick else "0"
