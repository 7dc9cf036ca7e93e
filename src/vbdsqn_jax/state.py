"""The pytrees the compiled program carries and returns: a run's training state with
its pending evaluation snapshots (`evaluation.EvalSlots`), its episode log and its
summed update metrics, and what one chunk hands to the host (`ChunkMetrics`).

The leaves of `TrainState` are a checkpoint's entries, in this order: a change of
fields, order, shapes or dtypes makes old checkpoints unreadable (they are refused,
never misread).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from vbdsqn_jax import buffer as replay
from vbdsqn_jax.evaluation import EvalRecord, EvalSlots


def is_key(x) -> bool:
    """Whether a pytree leaf (an array, or a shape-and-dtype) holds PRNG keys, which
    numpy cannot hold: a checkpoint and the host keep their key data instead."""
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


@struct.dataclass
class EpisodeLog:
    """Training episodes completed during the current chunk. Leaves [slots] per run.
    Every field but `count` is a column of the host records under its `column`."""

    returns: jax.Array = struct.field(metadata={"column": "return"})
    lengths: jax.Array = struct.field(metadata={"column": "length"})  # int32
    end_step: jax.Array = struct.field(metadata={"column": "end_step"})  # int32: env step at which the episode ended
    count: jax.Array = struct.field(metadata={"column": "count"})  # int32 []


@struct.dataclass
class TrainState:
    """Everything that changes during training, for one run ([run, ...] stacked)."""

    params: Any
    target_params: Any
    opt_state: Any
    buffer: replay.Transition  # leaves [buffer_size, ...]; row i = i-th step mod capacity
    env_state: Any
    obs: jax.Array
    key: jax.Array  # the training stream: split once per env step
    eval_key: jax.Array  # constant; snapshot at step t is evaluated with rollout.snapshot_keys(eval_key, t)
    step: jax.Array  # int32: env steps done (every run steps together: equal across runs)
    episodes: jax.Array  # int32: training episodes completed
    episode_return: jax.Array
    episode_length: jax.Array  # int32
    eval_slots: EvalSlots
    episode_log: EpisodeLog
    # Sums over the current chunk's updates: "updates" (their count) and every name
    # of `update.METRICS`, each f32 [] per run.
    metric_sums: dict[str, jax.Array]


@struct.dataclass
class ChunkMetrics:
    """What one chunk returns to the host, leaves with a leading [run] axis; each field
    is a table of `results.Records` under its name."""

    evaluations: EvalRecord  # the chunk's evaluation points
    episodes: EpisodeLog  # the chunk's training episodes ([run, episode_slots])
    updates: dict[str, jax.Array]  # the chunk's `TrainState.metric_sums` ([run] each)
