"""The pytrees the compiled program carries and returns: a run's training state,
its pending evaluation snapshots, its episode log and diagnostics, and what one
chunk hands to the host."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from flax import struct

from vbdsqn_jax import buffer as replay

# Bits of `EvalSlots.flags`: why a snapshot was taken.
EVAL_BY_EPISODE = 1
EVAL_BY_STEP = 2
EVAL_FINAL = 4


@struct.dataclass
class EvalSlots:
    """Parameter snapshots waiting for evaluation. Leaves [slots, ...] per run."""

    params: Any
    episode: jax.Array  # int32 [slots]: training episodes completed at the snapshot
    env_step: jax.Array  # int32 [slots]: env steps done at the snapshot
    flags: jax.Array  # int32 [slots]: EVAL_* bits
    count: jax.Array  # int32 []: slots in use


@struct.dataclass
class EpisodeLog:
    """Training episodes completed during the current chunk. Leaves [slots] per run."""

    returns: jax.Array
    lengths: jax.Array  # int32
    end_step: jax.Array  # int32: env step at which the episode ended
    count: jax.Array  # int32 []


@struct.dataclass
class Diagnostics:
    """Sums over the gradient updates of the current chunk (per run, shape [])."""

    updates: jax.Array
    loss: jax.Array
    beta: jax.Array
    q_taken: jax.Array  # mean Q(s_j, a_j) of the minibatch: watches over-estimation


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
    eval_key: jax.Array  # constant; snapshot at step t is evaluated with fold_in(eval_key, t)
    step: jax.Array  # int32: env steps done
    episodes: jax.Array  # int32: training episodes completed
    episode_return: jax.Array
    episode_length: jax.Array  # int32
    eval_slots: EvalSlots
    episode_log: EpisodeLog
    diagnostics: Diagnostics


class ChunkMetrics(NamedTuple):
    """What one chunk returns to the host. Leading axes: [run, ...].

    eval_returns [run, eval_slots, eval_episodes]; eval_episode, eval_env_step,
    eval_flags [run, eval_slots]; eval_count [run] (slots valid, first ones).
    episode_returns, episode_lengths, episode_end_step [run, episode_slots];
    episode_count [run]. updates, loss_sum, beta_sum, q_sum [run].
    """

    eval_returns: jax.Array
    eval_episode: jax.Array
    eval_env_step: jax.Array
    eval_flags: jax.Array
    eval_count: jax.Array
    episode_returns: jax.Array
    episode_lengths: jax.Array
    episode_end_step: jax.Array
    episode_count: jax.Array
    updates: jax.Array
    loss_sum: jax.Array
    beta_sum: jax.Array
    q_sum: jax.Array
