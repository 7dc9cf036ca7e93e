"""The evaluation protocol in one place: schedule → snapshot → rollout → record → table.

- **Schedule.** At every env step each `Schedule` of `SCHEDULES` says whether the
  step completes one of its evaluation points (`flags`: one bit per schedule).
- **Snapshot.** A step with any bit set copies the run's parameters into its next
  free `EvalSlots` slot (`snapshot`). Runs cross evaluation boundaries at different
  steps (each counts its own episodes), which is why evaluation goes through
  snapshots: nothing in the vmapped step waits for one run's evaluation.
- **Rollout.** When some run's slots are full, and at the end of the chunk, every
  used slot plays `eval_episodes` episodes of its run's evaluation policy
  (`evaluate`: waves of `rollout.returns`) and the slots are free again.
- **Record.** The points are appended to the chunk's `EvalRecord` (typed, leaves
  [run, points, ...]), which the chunk returns; on the host `results.Records`
  gathers its fields as columns, named by the fields.
- **Table.** `table` makes the evaluations table: one row per (snapshot, schedule),
  with one column per record field, and `COLUMNS` names them.

Adding a schedule is one `Schedule` in `SCHEDULES` (its bit is its position; the
report prefers schedules in this order). Adding a recorded field is one field of
`EvalRecord` filled in `record`; it becomes a column of the host records, the
checkpoint and the evaluations table.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from flax import struct

from vbdsqn_jax import rollout
from vbdsqn_jax.runs import Budget, HParams

# -- schedules --------------------------------------------------------------------------


class Moment(NamedTuple):
    """One run right after an env step, as a schedule sees it (no [run] axis)."""

    hp: HParams
    budget: Budget
    done: jax.Array  # bool []: an episode ended at this step
    episodes: jax.Array  # int32 []: training episodes completed
    step: jax.Array  # int32 []: env steps done
    episode_budget: bool  # static: the runs stop at `total_episodes`


def _off(hp: HParams) -> jax.Array:
    return jnp.zeros((), bool)


@dataclasses.dataclass(frozen=True)
class Schedule:
    """One evaluation schedule.

    name: the `schedule` column of the evaluations table.
    due: `due(moment)` -> bool [], whether the env step completes an evaluation
      point (traced; a period of 0 in HParams turns a periodic schedule off).
    at_start: `at_start(hp)` -> bool [], whether the untrained policy (env step 0)
      is the schedule's point 0.
    """

    name: str
    due: Callable[[Moment], jax.Array]
    at_start: Callable[[HParams], jax.Array] = _off


def _every_episodes(m: Moment) -> jax.Array:
    every = jnp.maximum(m.hp.eval_every_episodes, 1)
    return (m.hp.eval_every_episodes > 0) & m.done & (m.episodes % every == 0)


def _every_steps(m: Moment) -> jax.Array:
    every = jnp.maximum(m.hp.eval_every_steps, 1)
    return (m.hp.eval_every_steps > 0) & (m.step % every == 0)


def _final(m: Moment) -> jax.Array:
    last = m.step == m.budget.total_steps
    if m.episode_budget:  # the final evaluation also comes with the run's last episode
        last = last | (m.done & (m.episodes == m.budget.total_episodes))
    return m.hp.eval_final & last


SCHEDULES: tuple[Schedule, ...] = (
    Schedule("episode", _every_episodes, at_start=lambda hp: hp.eval_every_episodes > 0),  # the paper's
    Schedule("step", _every_steps, at_start=lambda hp: hp.eval_every_steps > 0),
    Schedule("final", _final),
)


def bit(name: str) -> int:
    """The flag bit of the schedule `name` (KeyError for an unknown one)."""
    for i, s in enumerate(SCHEDULES):
        if s.name == name:
            return 1 << i
    raise KeyError(f"unknown evaluation schedule {name!r}; the schedules are {', '.join(names())}")


def names() -> tuple[str, ...]:
    """The schedules' names, in the order the report prefers them."""
    return tuple(s.name for s in SCHEDULES)


def flags(moment: Moment) -> jax.Array:
    """The bits of the schedules whose point `moment`'s env step completes. int32 []."""
    out = jnp.int32(0)
    for i, s in enumerate(SCHEDULES):
        out = out | jnp.where(s.due(moment), 1 << i, 0)
    return out


def first_flags(hp: HParams) -> jax.Array:
    """The bits of the schedules whose point 0 is the untrained policy. int32 []."""
    out = jnp.int32(0)
    for i, s in enumerate(SCHEDULES):
        out = out | jnp.where(s.at_start(hp), 1 << i, 0)
    return out


# -- snapshots --------------------------------------------------------------------------


@struct.dataclass
class EvalSlots:
    """Parameter snapshots waiting for evaluation. Leaves [slots, ...] per run."""

    params: Any
    episode: jax.Array  # int32 [slots]: training episodes completed at the snapshot
    env_step: jax.Array  # int32 [slots]: env steps done at the snapshot
    flags: jax.Array  # int32 [slots]: schedule bits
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


def snapshot(slots: EvalSlots, params: Any, episode: jax.Array, env_step: jax.Array, flags: jax.Array) -> EvalSlots:
    """Takes a snapshot of `params` into the next free slot where `flags` is non-zero.

    The trainer plays the snapshots before the slots can overflow (`has_room`); were
    they full, the last slot would be overwritten.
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


def final_snapshots(params: Any, env_step: int) -> EvalSlots:
    """One snapshot per run of final networks (leaves [run, ...]) taken at `env_step`
    for the final schedule: slots leaves [run, 1, ...], as the trainer's last chunk
    holds them (`python -m vbdsqn_jax.evaluate` replays its evaluation)."""
    n = jax.tree.leaves(params)[0].shape[0]
    return EvalSlots(
        params=jax.tree.map(lambda p: jnp.asarray(p)[:, None], params),
        episode=jnp.zeros((n, 1), jnp.int32),
        env_step=jnp.full((n, 1), env_step, jnp.int32),
        flags=jnp.full((n, 1), bit("final"), jnp.int32),
        count=jnp.ones((n,), jnp.int32),
    )


# -- the rollout ------------------------------------------------------------------------


def evaluate(slots: EvalSlots, eval_key: jax.Array, hp: HParams, *, q_values: rollout.ApplyFn, env: Any,
             env_params: Any, eval_episodes: int, lane_capacity: int | None, wave: int | None = None) -> jax.Array:
    """Returns of `eval_episodes` episodes of the evaluation policy per snapshot.

    Args: slots, eval_key, hp with leading [run] axes; q_values, env, env_params: the
    agent's Q-function and the env; eval_episodes, lane_capacity (the env's
    `EnvSpec.lane_capacity`) and wave (snapshots evaluated together, default one per
    run) are static. Returns f32 [run, slots, eval_episodes]; unused slots (index >=
    count) score 0.

    The used (run, slot) snapshots are packed into a queue and played `wave` at a
    time by `rollout.returns`, so a chunk that took one snapshot per run costs one
    wave whatever the number of slots. A snapshot's returns depend on nothing but its
    run's key, its step and its parameters: not on the other snapshots of its wave.
    """
    n_runs, n_slots = slots.env_step.shape
    n_eps = eval_episodes
    n_jobs = n_runs * n_slots
    wave = min(wave or n_runs, n_jobs)
    capacity = rollout.lane_capacity(lane_capacity, wave * n_eps)
    jobs = lambda x: x.reshape((n_jobs,) + x.shape[2:])  # noqa: E731  [run, slots, ...] -> [job, ...]

    keys, k_reset = jax.vmap(jax.vmap(rollout.snapshot_keys, in_axes=(None, 0)))(eval_key, slots.env_step)
    used = jobs(jnp.arange(n_slots)[None, :] < slots.count[:, None])
    # The used jobs first, then padding (n_jobs) up to a whole number of waves.
    (queue,) = jnp.nonzero(used, size=-(-n_jobs // wave) * wave, fill_value=n_jobs)
    job_eps = jobs(jnp.broadcast_to(hp.eval_epsilon[:, None], (n_runs, n_slots)))
    job_params, job_keys, job_reset = jax.tree.map(jobs, (slots.params, keys, k_reset))

    def evaluate_wave(w, returns):
        idx = jax.lax.dynamic_slice_in_dim(queue, w * wave, wave)  # [wave] jobs; n_jobs is padding
        take = lambda x: x[jnp.minimum(idx, n_jobs - 1)]  # noqa: E731
        params, keys, k_reset, eps = jax.tree.map(take, (job_params, job_keys, job_reset, job_eps))
        total = rollout.returns(q_values, params, env, env_params, keys, k_reset, n_eps, eps,
                                valid=idx < n_jobs, capacity=capacity)
        return returns.at[idx].set(total, mode="drop", unique_indices=True)

    n_waves = -(-jnp.sum(used) // wave)
    returns = jax.lax.fori_loop(0, n_waves, evaluate_wave, jnp.zeros((n_jobs, n_eps), jnp.float32))
    return returns.reshape((n_runs, n_slots, n_eps))


# -- the record -------------------------------------------------------------------------


# A chunk plays its snapshots whenever some run's slots are full and keeps the points
# in its record, which holds this many times a run's snapshot slots: so the slots
# never end a chunk, and every device's chunk ends at the same env step.
RECORD_SLOTS_PER_SLOT = 16


@struct.dataclass
class EvalRecord:
    """One chunk's evaluation points, leaves [run, points, ...]: a run's first `count`
    entries are its points of this chunk, in the order they were taken. Every field
    but `count` is a column of the host records (`results.Records`) under its name."""

    episode: jax.Array  # int32 [run, points]: training episodes completed at the snapshot
    env_step: jax.Array  # int32 [run, points]: env steps done at the snapshot
    flags: jax.Array  # int32 [run, points]: schedule bits
    returns: jax.Array  # f32 [run, points, eval_episodes]
    count: jax.Array  # int32 [run]


def empty_record(eval_slots: int, eval_episodes: int) -> EvalRecord:
    """One run's empty record (no [run] axis): room for `RECORD_SLOTS_PER_SLOT` times
    `eval_slots` points."""
    n = RECORD_SLOTS_PER_SLOT * eval_slots
    return EvalRecord(episode=jnp.zeros((n,), jnp.int32), env_step=jnp.zeros((n,), jnp.int32),
                      flags=jnp.zeros((n,), jnp.int32), returns=jnp.zeros((n, eval_episodes), jnp.float32),
                      count=jnp.int32(0))


def record_has_room(record: EvalRecord, slots: EvalSlots) -> jax.Array:
    """Whether one run's record can take every slot of `slots` (no [run] axis): bool []."""
    return record.count + slots.episode.shape[0] <= record.episode.shape[0]


def append(record: EvalRecord, slots: EvalSlots, returns: jax.Array) -> EvalRecord:
    """One run's record with its used snapshots (`slots`, no [run] axis) and their
    returns (f32 [slots, eval_episodes], from `evaluate`) added after its points.

    Writes all the slots at `record.count` (the unused ones land past the new count
    and are overwritten or ignored), so the record must have room (`record_has_room`).
    """
    at = lambda store, value: jax.lax.dynamic_update_slice_in_dim(store, value, record.count, 0)  # noqa: E731
    return EvalRecord(episode=at(record.episode, slots.episode), env_step=at(record.env_step, slots.env_step),
                      flags=at(record.flags, slots.flags), returns=at(record.returns, returns),
                      count=record.count + slots.count)


def record_columns(record_type: type) -> tuple[str, ...]:
    """The host columns of a record type: its fields but `count`, each named by its
    `column` metadata or its own name."""
    return tuple(f.metadata.get("column", f.name) for f in dataclasses.fields(record_type) if f.name != "count")


# -- the table --------------------------------------------------------------------------

# Record fields the table turns into other columns: `flags` into `schedule`, `returns`
# into their mean, std and list; every other field is a column as it is.
_DERIVED = ("flags", "returns")
EXTRA_COLUMNS = tuple(c for c in record_columns(EvalRecord) if c not in _DERIVED)
COLUMNS = ("schedule", *EXTRA_COLUMNS, "eval_return", "eval_std", "eval_returns")


def table(columns: dict[str, list], run_columns: Callable[[np.ndarray], dict]) -> pd.DataFrame:
    """The evaluations table from the host records' evaluation columns (`columns`, as
    `results.Records["evaluations"]`): one row per (snapshot, schedule), a snapshot
    taken for two schedules at once (e.g. the untrained policy) giving one row each.
    run_columns: run indices -> the run-identity columns. Sorted by run, schedule
    name and env step."""
    flags = np.asarray(columns["flags"], dtype=int)
    empty = pd.DataFrame(columns=[*run_columns(np.zeros(0, int)), *COLUMNS])
    if flags.size == 0:  # no evaluation point yet
        return empty
    returns = np.asarray(columns["returns"], dtype=float).reshape(len(flags), -1)
    run = np.asarray(columns["run"], dtype=int)
    rows = []
    for name in names():
        sel = np.nonzero(flags & bit(name))[0]
        if sel.size == 0:
            continue
        frame = pd.DataFrame(run_columns(run[sel]))
        frame["schedule"] = name
        for column in EXTRA_COLUMNS:
            frame[column] = np.asarray(columns[column])[sel]
        frame["eval_return"] = returns[sel].mean(axis=1)
        frame["eval_std"] = returns[sel].std(axis=1)
        frame["eval_returns"] = list(returns[sel])
        rows.append(frame)
    if not rows:  # points of schedules this installation does not have
        return empty
    out = pd.concat(rows, ignore_index=True)
    return out.sort_values(["run", "schedule", "env_step"], kind="stable").reset_index(drop=True)
