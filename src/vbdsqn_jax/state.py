"""The pytrees the compiled program carries and returns: a run's training state with
its pending evaluation snapshots (`schedule.EvalSlots`), its episode log and its
summed update metrics, and what one chunk hands to the host.

The leaves of `TrainState` are a checkpoint's entries, in this order: a change of
fields, order, shapes or dtypes makes old checkpoints unreadable (they are refused,
never misread).
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from vbdsqn_jax import buffer as replay
from vbdsqn_jax.schedule import EvalSlots


@struct.dataclass
class EpisodeLog:
    """Training episodes completed during the current chunk. Leaves [slots] per run."""

    returns: jax.Array
    lengths: jax.Array  # int32
    end_step: jax.Array  # int32: env step at which the episode ended
    count: jax.Array  # int32 []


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


# What one chunk returns to the host: a dict of dicts of arrays with leading [run]
# axes, carried by name into `results.Records`:
#   "evaluations": returns [run, eval_slots, eval_episodes]; episode, env_step,
#                  flags [run, eval_slots]; count [run] (the first `count` are valid);
#   "episodes":    return, length, end_step [run, episode_slots]; count [run];
#   "updates":     the chunk's `TrainState.metric_sums` ([run] each).
ChunkMetrics = dict[str, dict[str, jax.Array]]
