"""When a run trains, learns and copies its target: the trainer's schedule.

Pure functions of one run's counters, with no knowledge of the network or the env:

- `training`: whether a run still trains (its step cap, its episode budget);
- `learning_started`: whether an env step is followed by an update;
- `target_due`: whether the hard target copy (Table 1, step 16) happens at a step.

When a run *evaluates* is the evaluation's own (`evaluation.SCHEDULES`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vbdsqn_jax.runs import Budget, HParams


def training(budget: Budget, step: jax.Array, episodes: jax.Array, episode_budget: bool) -> jax.Array:
    """Whether a run still trains: below the step cap and, with an episode budget
    (static), short of its episodes. bool [] per run, or [run] for [run] counters
    (the host reads the same rule from its copy of them)."""
    going = step < budget.total_steps
    return going & (episodes < budget.total_episodes) if episode_budget else going


def target_due(hp: HParams, step: jax.Array) -> jax.Array:
    """Whether the hard target copy happens after env step `step` (every
    `target_period` steps; the period may differ per run). bool []."""
    return step % hp.target_period == 0


def learning_started(budget: Budget, step: jax.Array) -> jax.Array:
    """Whether the env step `step` (shared by all runs) is followed by an update."""
    return step >= jnp.maximum(budget.learning_starts, 1)
