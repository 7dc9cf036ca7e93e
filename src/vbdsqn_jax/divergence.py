"""Runs whose value estimates blew up: found from the per-chunk diagnostics the
sweep already gathers (mean loss and mean Q(s, a) over each chunk's updates), at no
device cost.

A run diverged at the first chunk whose mean loss or mean Q is not finite, or whose
|Q| exceeds `q_bound`: ten times the largest return the env's rewards allow,
`reward_scale * horizon` (the env's `EnvSpec.reward_scale`), with horizon min(1 / (1 − γ), episode cap). A learning
run stays far inside it (CartPole's Q is at most 100 for γ = 0.99, its bound 1,000);
`lr=1000` on CartPole reaches Q ~ 1e14.
"""

from __future__ import annotations

import math

import pandas as pd

from vbdsqn_jax import envs
from vbdsqn_jax.config import Config

MARGIN = 10.0


def reward_scale(env: str) -> float | None:
    """The largest |reward| of one step of `env` (`EnvSpec.reward_scale`), None where
    the env declares none or is not registered."""
    registered = envs.find(env)
    return None if registered is None else registered.reward_scale


def q_bound(config: Config) -> float:
    """The |Q| above which a run counts as diverged (inf for an env without a scale)."""
    scale = reward_scale(config.env)
    if scale is None:
        return math.inf
    horizon = 1.0 / (1.0 - config.gamma) if config.gamma < 1 else math.inf
    if config.episode_cap:
        horizon = min(horizon, float(config.episode_cap))
    return MARGIN * scale * horizon


def diverged(diagnostics: pd.DataFrame, config: Config) -> pd.DataFrame:
    """One row per diverged run: run, algorithm, tau, seed, the env step of the first
    diverged chunk and its loss and q. `diagnostics`: `Results.diagnostics()`."""
    cols = ["run", "algorithm", "tau", "seed", "env_step", "loss", "q"]
    if diagnostics.empty:
        return pd.DataFrame(columns=cols)
    d = diagnostics[diagnostics["updates"] > 0]
    bound = q_bound(config)
    bad = ~(d["loss"].map(math.isfinite) & d["q"].map(math.isfinite)) | (d["q"].abs() > bound)
    first = d[bad].sort_values(["run", "env_step"], kind="stable").groupby("run").head(1)
    return first[cols].reset_index(drop=True)


def describe(row, config: Config) -> str:
    """One sentence naming a diverged run (a row of `diverged`)."""
    from vbdsqn_jax.config import ALGORITHMS

    algo = ALGORITHMS[row.algorithm]
    tau = f" τ={row.tau:g}" if algo.uses_tau else ""
    scale = reward_scale(config.env)
    return (f"run {algo.label}{tau} seed {int(row.seed)} diverged by env step {int(row.env_step):,}: "
            f"mean Q {row.q:.3g}, mean loss {row.loss:.3g} (bound |Q| <= {q_bound(config):.3g}, from rewards up to "
            f"{math.nan if scale is None else scale:g} and γ {config.gamma:g})")
