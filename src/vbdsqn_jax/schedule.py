"""When a run evaluates, snapshots and copies its target: the trainer's schedule.

Pure functions of one run's counters, with no knowledge of the network or the env:

- `eval_flags`: which evaluation schedules an env step completes (every
  `eval_every_episodes` training episodes, every `eval_every_steps` env steps, and the
  final step), as `EVAL_*` bits;
- `snapshot`: copies the parameters into the run's next free `EvalSlots` slot; the
  snapshots are evaluated together at the end of the chunk;
- `target_due`: whether the hard target copy (Table 1, step 16) happens at a step.

Runs cross evaluation boundaries at different steps (each counts its own episodes),
which is why evaluation goes through snapshots: nothing in the vmapped step waits
for one run's evaluation.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from vbdsqn_jax.runs import Budget, HParams

# Bits of `EvalSlots.flags`: why a snapshot was taken.
EVAL_BY_EPISODE = 1
EVAL_BY_STEP = 2
EVAL_FINAL = 4
SCHEDULES = {EVAL_BY_EPISODE: "episode", EVAL_BY_STEP: "step", EVAL_FINAL: "final"}


@struct.dataclass
class EvalSlots:
    """Parameter snapshots waiting for evaluation. Leaves [slots, ...] per run."""

    params: Any
    episode: jax.Array  # int32 [slots]: training episodes completed at the snapshot
    env_step: jax.Array  # int32 [slots]: env steps done at the snapshot
    flags: jax.Array  # int32 [slots]: EVAL_* bits
    count: jax.Array  # int32 []: slots in use


def write_slot(store: Any, index: jax.Array, value: Any, pred: jax.Array) -> Any:
    """store[index] = value where pred, for every leaf of a pytree of [slots, ...]."""
    return jax.tree.map(lambda s, v: s.at[index].set(jnp.where(pred, v, s[index])), store, value)


def empty_slots(params: Any, slots: int) -> EvalSlots:
    """`slots` unused snapshot slots shaped like `params`."""
    return EvalSlots(
        params=jax.tree.map(lambda p: jnp.zeros((slots, *p.shape), p.dtype), params),
        episode=jnp.zeros((slots,), jnp.int32),
        env_step=jnp.zeros((slots,), jnp.int32),
        flags=jnp.zeros((slots,), jnp.int32),
        count=jnp.int32(0),
    )


def first_flags(hp: HParams) -> jax.Array:
    """The untrained policy is evaluation point 0 of both periodic schedules."""
    return jnp.where(hp.eval_every_episodes > 0, EVAL_BY_EPISODE, 0) | jnp.where(
        hp.eval_every_steps > 0, EVAL_BY_STEP, 0
    )


def eval_flags(
    hp: HParams, budget: Budget, done: jax.Array, episodes: jax.Array, step: jax.Array, episode_budget: bool = False
) -> jax.Array:
    """The EVAL_* bits of the schedules completed by the env step that brought the run
    to `step` env steps and `episodes` training episodes (`done`: an episode ended at
    it). A period of 0 turns its schedule off. With `episode_budget` (static) the
    final evaluation also comes when the run completes its last episode. int32 []."""
    every_episodes = jnp.maximum(hp.eval_every_episodes, 1)
    every_steps = jnp.maximum(hp.eval_every_steps, 1)
    last = step == budget.total_steps
    if episode_budget:
        last = last | (done & (episodes == budget.total_episodes))
    return (
        jnp.where((hp.eval_every_episodes > 0) & done & (episodes % every_episodes == 0), EVAL_BY_EPISODE, 0)
        | jnp.where((hp.eval_every_steps > 0) & (step % every_steps == 0), EVAL_BY_STEP, 0)
        | jnp.where(hp.eval_final & last, EVAL_FINAL, 0)
    )


def training(budget: Budget, step: jax.Array, episodes: jax.Array, episode_budget: bool) -> jax.Array:
    """Whether a run still trains: below the step cap and, with an episode budget
    (static), short of its episodes. bool [] (per run)."""
    going = step < budget.total_steps
    return going & (episodes < budget.total_episodes) if episode_budget else going


def snapshot(slots: EvalSlots, params: Any, episode: jax.Array, env_step: jax.Array, flags: jax.Array) -> EvalSlots:
    """Takes a snapshot of `params` into the next free slot where `flags` is non-zero.

    The trainer ends a chunk before the slots can overflow (`has_room`); were they
    full, the last slot would be overwritten.
    """
    take = flags != 0
    i = jnp.minimum(slots.count, slots.episode.shape[0] - 1)
    return EvalSlots(
        params=write_slot(slots.params, i, params, take),
        episode=write_slot(slots.episode, i, episode, take),
        env_step=write_slot(slots.env_step, i, env_step, take),
        flags=write_slot(slots.flags, i, flags, take),
        count=slots.count + take.astype(jnp.int32),
    )


def has_room(slots: EvalSlots) -> jax.Array:
    """Whether one more env step can take a snapshot: bool [] (per run)."""
    return slots.count < slots.episode.shape[0]


def target_due(hp: HParams, step: jax.Array) -> jax.Array:
    """Whether the hard target copy happens after env step `step` (every
    `target_period` steps; the period may differ per run). bool []."""
    return step % hp.target_period == 0


def learning_started(budget: Budget, step: jax.Array) -> jax.Array:
    """Whether the env step `step` (shared by all runs) is followed by an update."""
    return step >= jnp.maximum(budget.learning_starts, 1)
