"""gymnasium's Box2D LunarLander-v3 in JAX (see env.py; physics in world.py), and the
same env stepped by a C++ port through XLA FFI (native.py); backends.py picks one."""

from vbdsqn_jax.envs.lunar_lander.backends import make_lunar_lander, resolve_backend
from vbdsqn_jax.envs.lunar_lander.env import (
    OUTCOME_CRASHED,
    OUTCOME_LANDED,
    OUTCOME_NAMES,
    OUTCOME_OUT_OF_BOUNDS,
    OUTCOME_RUNNING,
    EnvParams,
    EnvState,
    LunarLander,
    LunarLanderBase,
    heuristic,
    outcome,
)
from vbdsqn_jax.envs.lunar_lander.native import NativeLunarLander

__all__ = [
    "EnvParams",
    "EnvState",
    "LunarLander",
    "LunarLanderBase",
    "NativeLunarLander",
    "OUTCOME_CRASHED",
    "OUTCOME_LANDED",
    "OUTCOME_NAMES",
    "OUTCOME_OUT_OF_BOUNDS",
    "OUTCOME_RUNNING",
    "heuristic",
    "make_lunar_lander",
    "outcome",
    "resolve_backend",
]
