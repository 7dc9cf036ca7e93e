"""The tests' quick optimisation level (subprocess_site/quick_level.py) is the same in a
test's process and in the Python subprocesses it starts: the CLI subprocesses compile
under the same options, so they reuse the programs the tests compiled in-process from
the on-disk XLA cache, and the other way round."""

import os
import subprocess
import sys
import uuid
from pathlib import Path

import jax

from quick_level import QUICK_OPTION

# A program no earlier run compiled (its constant is new), named so that its cache
# entries can be counted; the same source runs here and in the subprocess.
PROBE = """
import jax, jax.numpy as jnp
def quick_level_probe(x):
    return jnp.sin(x) * {constant!r}
jax.jit(quick_level_probe)(jnp.arange(8.0)).block_until_ready()
from jax._src import compiler
print(dict(compiler.get_compile_options(num_replicas=1, num_partitions=1).env_option_overrides).get({option!r}))
"""


def _entries(cache: Path) -> list[str]:
    return [p.name for p in cache.iterdir() if p.name.startswith("jit_quick_level_probe-")]


def test_a_subprocess_reuses_the_program_this_process_compiled_at_the_quick_level():
    assert jax.config.values["jax_disable_most_optimizations"]  # a quick test
    cache = Path(jax.config.values["jax_compilation_cache_dir"])
    code = PROBE.format(constant=1.0 + uuid.uuid4().int % 10**6 / 10**7, option=QUICK_OPTION)
    before = len(_entries(cache))
    namespace = {}
    exec(code.replace("print(", "result = ("), namespace)
    assert namespace["result"] is False  # the option, in this process
    assert len(_entries(cache)) == before + 1  # compiled and written here

    # Two CPU devices, as this process has: the device topology is part of the key.
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_NUM_CPU_DEVICES": "2"})
    assert child.returncode == 0, child.stderr
    assert child.stdout.strip() == "False" and child.stderr == ""  # the option, silently, there too
    assert len(_entries(cache)) == before + 1, "the subprocess compiled the program again, under another cache key"
