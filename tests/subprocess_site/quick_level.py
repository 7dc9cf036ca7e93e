"""The tests' quick optimisation level, applied alike in pytest's processes and in every
Python subprocess they start, so that both compile a program under the same options and
share its entry in the on-disk XLA cache.

At the quick level (JAX's `jax_disable_most_optimizations`) every compile also gets one
XLA debug option, as a jit's `compiler_options` give it: fusions compiled by XLA:CPU's
older LLVM IR emitters rather than its MLIR fusion emitters (the smoke config's chunk
compiles in 1.9 s instead of 3.4 s, Zen 3). It is not passed in `XLA_FLAGS`: a process
parses those once, at start, and a pytest worker switches level between tests; and the
cache key hashes `XLA_FLAGS` and the compile options, so a subprocess given the flag
there would never reuse a program that a test compiled in its own process (nor the
other way round)."""

from __future__ import annotations

import os

QUICK_OPTION = "xla_cpu_use_fusion_emitters"
# This directory: on a subprocess's PYTHONPATH, its `sitecustomize` applies the level.
SITE = os.path.dirname(os.path.abspath(__file__))


def install(compiler) -> None:
    """Wraps `jax._src.compiler.get_compile_options` (the module, passed in) so that a
    compile at the quick level carries QUICK_OPTION=False. Idempotent."""
    original = compiler.get_compile_options
    if getattr(original, "quick_level", False):
        return

    def get_compile_options(*args, **kwargs):
        options = original(*args, **kwargs)
        import jax

        if jax.config.values["jax_disable_most_optimizations"]:
            options.env_option_overrides = [*options.env_option_overrides, (QUICK_OPTION, False)]
        return options

    get_compile_options.quick_level = True
    compiler.get_compile_options = get_compile_options


def pythonpath(*dirs) -> str:
    """A subprocess's PYTHONPATH: `dirs`, then this directory (so that it compiles at
    the level its parent test set, through JAX_DISABLE_MOST_OPTIMIZATIONS)."""
    return os.pathsep.join([*map(str, dirs), SITE])
