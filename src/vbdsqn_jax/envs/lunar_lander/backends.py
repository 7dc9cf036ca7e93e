"""Which LunarLander steps the worlds: the JAX port or the native C++ one.

    env = make_lunar_lander("auto")     # native on a CPU where the library builds
    env.backend                         # "native" or "jax"
"""

from __future__ import annotations

import sys

import jax

from vbdsqn_jax.envs import BACKENDS
from vbdsqn_jax.envs.lunar_lander import native
from vbdsqn_jax.envs.lunar_lander.env import LunarLander, LunarLanderBase

_warned = False


def resolve_backend(backend: str) -> str:
    """"native" or "jax" for a requested backend (one of BACKENDS).

    Raises ValueError for an unknown name, and for "native" where the library cannot
    be built or loaded (the message says why).
    """
    global _warned
    if backend not in BACKENDS:
        raise ValueError(f"`backend` is {backend!r}, but it must be one of {', '.join(BACKENDS)}")
    if backend == "jax":
        return "jax"
    on_cpu = jax.default_backend() == "cpu"
    if backend == "native":
        if not on_cpu:
            raise ValueError(f"`backend` is native, which runs on CPU only, but JAX's default device is a {jax.default_backend()}")
        reason = native.unavailable_reason()
        if reason:
            raise ValueError(f"`backend` is native, but the native LunarLander step is not available here: {reason}")
        return "native"
    if not on_cpu:
        return "jax"
    reason = native.unavailable_reason()
    if reason:
        if not _warned:
            print(f"vbdsqn-jax: native LunarLander step unavailable ({reason}); using the JAX port", file=sys.stderr)
            _warned = True
        return "jax"
    return "native"


def make_lunar_lander(backend: str = "auto", velocity_iterations: int = 180,
                      position_iterations: int = 60) -> LunarLanderBase:
    """The LunarLander of `backend` ("auto", "native" or "jax"; `resolve_backend`):
    `native.NativeLunarLander` or the JAX port's `LunarLander`, with the given Box2D
    solver iteration counts."""
    cls = native.NativeLunarLander if resolve_backend(backend) == "native" else LunarLander
    return cls(velocity_iterations, position_iterations)
