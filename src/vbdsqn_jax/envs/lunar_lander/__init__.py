"""gymnasium's Box2D LunarLander-v3 in JAX (see env.py; physics in world.py)."""

from vbdsqn_jax.envs.lunar_lander.env import (
    OUTCOME_CRASHED,
    OUTCOME_LANDED,
    OUTCOME_NAMES,
    OUTCOME_OUT_OF_BOUNDS,
    OUTCOME_RUNNING,
    EnvParams,
    EnvState,
    LunarLander,
    heuristic,
    outcome,
)

__all__ = [
    "EnvParams",
    "EnvState",
    "LunarLander",
    "OUTCOME_CRASHED",
    "OUTCOME_LANDED",
    "OUTCOME_NAMES",
    "OUTCOME_OUT_OF_BOUNDS",
    "OUTCOME_RUNNING",
    "heuristic",
    "outcome",
]
