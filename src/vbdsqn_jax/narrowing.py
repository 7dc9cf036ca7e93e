"""Stepping only the runs that still train: under an episode budget, finished runs
leave the compiled program.

With `total_episodes` every run stops at its own env step. The compiled step masks
a finished run but still computes it, and a vmapped step costs about the same per
row whether its run trains or not, so the last runs to finish would step at the cost
of all of them (the committed 10,000-episode LunarLander sweeps computed 1.21x and
1.26x the run-steps their runs needed). So at a chunk end where the runs still
training fit in at most `NARROW_AT` of the program's rows, the runner gathers them
into a narrower program, the same compiled chunk at fewer rows on each of the
experiment's devices, and steps only them.

A run's bits do not depend on how many runs share its device (tests/test_bits.py)
nor on which of the devices it is on, so narrowing changes no result, bit for bit
(tests/test_narrowing.py). The device count stays: a program on one device rounds
differently from one split over two. Each new width compiles once (the compilation cache keeps
it for a resume). The full layout stays the state of record: checkpoints, counters
and final parameters are the experiment's own, the finished runs' rows as they left
the program.

One process only: under `jax.distributed` each process owns its devices' runs, and
the program keeps the width it started with.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.experiment import Experiment, padded_rows
from vbdsqn_jax.state import ChunkMetrics, TrainState, is_key

# Narrow when the runs still training need at most this fraction of the program's
# rows. Every narrowing compiles the chunk again (7-9 s for LunarLander on a 2-core
# EPYC), so a small shrink is not worth one; replayed on the committed
# 10,000-episode sweeps' finishing steps, 0.75 steps 1.03-1.04x the run-steps their
# runs need, with 4 compiles each (benchmarks/README.md).
NARROW_AT = 0.75


def plan(steps: np.ndarray, training: np.ndarray, devices: int, rows: int) -> np.ndarray | None:
    """Where a narrower program would put the runs still training, or None to keep
    the program as it is.

    Args:
      steps: int [run]: env steps done by each (real) run.
      training: bool [run]: the runs still training.
      devices: the experiment's devices (a narrower program uses them all).
      rows: the rows of the program running now.

    Returns:
      int [width]: the experiment's row that each row of the narrower program holds,
      the live runs in order and then copies of the last as padding; or None: no
      run trains, the live runs are not all at the same env step (the runs of one
      program share their buffers' write position, so only runs at the same step
      can share one), or they need more than `NARROW_AT` of `rows`.
    """
    live = np.flatnonzero(training)
    if live.size == 0 or np.unique(steps[live]).size > 1:
        return None
    # Always on all of the experiment's devices: XLA:CPU compiles a program for one
    # device differently from one split over several, and rounds differently.
    width = padded_rows(live.size, devices)
    if width > NARROW_AT * rows:
        return None
    return np.concatenate([live, np.repeat(live[-1:], width - live.size)])


def steps_left(training: np.ndarray, steps: np.ndarray, episodes: np.ndarray, steps_before: np.ndarray,
               episodes_before: np.ndarray, total_episodes: int, total_steps: int) -> int:
    """The env steps the slowest live run is likely to need still: its episodes to
    go at the mean length of its episodes in the last chunk (counters [run] after and
    before it), at most the step cap; the cap where a run ended no episode in it."""
    ended = episodes - episodes_before
    to_go = (total_episodes - episodes) * (steps - steps_before) / np.maximum(ended, 1)
    left = np.minimum(np.where(ended > 0, to_go, np.inf), total_steps - steps)
    return int(left[training].max(initial=0))


def pays(width: int, rows: int, step_seconds: float, steps_left: int, compile_seconds: float) -> bool:
    """Whether narrowing `rows` to `width` rows likely saves more than twice what it
    costs: the rows it drops, at the last chunk's cost of an env step (`step_seconds`)
    taken as proportional to the rows, over `steps_left`, against a compile.

    A LunarLander step costs in proportion to its rows down to 2 per device
    (benchmarks/README.md); the margin of two covers an estimate of the steps left
    that may be high and a compile estimate that may be low. So a short sweep,
    whose last runs finish within a few chunks, keeps its program (a compile would
    cost it more than it saves)."""
    return (1 - width / rows) * step_seconds * steps_left > 2 * compile_seconds


class HostTree:
    """A pytree of arrays held on the host as numpy (PRNG keys as their key data), to
    read rows from and write rows into.

    Args:
      tree: a pytree of jax arrays, leaves [rows, ...].
    """

    def __init__(self, tree: Any):
        leaves, self.treedef = jax.tree.flatten(tree)
        self.keys = [is_key(x) for x in leaves]
        self.leaves = [_host(x) for x in leaves]

    def take(self, rows: np.ndarray, sharding=None) -> Any:
        """The pytree of `rows` (int [width]) as jax arrays, placed by `sharding`
        (None: the default device)."""
        leaves = [jax.device_put(x[rows], sharding) for x in self.leaves]  # one transfer each
        leaves = [jax.random.wrap_key_data(x) if key else x for x, key in zip(leaves, self.keys)]
        return jax.tree.unflatten(self.treedef, leaves)

    def put(self, rows: np.ndarray, tree: Any) -> None:
        """Writes the leading rows of `tree` (jax arrays, leaves [>= len(rows), ...]) to
        `rows` (int, distinct)."""
        for x, value in zip(self.leaves, jax.tree.leaves(tree), strict=True):
            x[rows] = _host(value)[: len(rows)]

    def view(self) -> Any:
        """Every row, without a copy: read-only numpy views, PRNG keys wrapped as jax
        key arrays (jitted functions take numpy leaves as they take jax arrays)."""
        leaves = []
        for x, key in zip(self.leaves, self.keys):
            if key:
                leaves.append(jax.random.wrap_key_data(jnp.asarray(x)))
            else:
                x = x.view()
                x.flags.writeable = False
                leaves.append(x)
        return jax.tree.unflatten(self.treedef, leaves)


def _host(x) -> np.ndarray:
    return np.array(jax.device_get(jax.random.key_data(x) if is_key(x) else x))


class Narrowed:
    """The runs still training, stepped by a narrower program of the experiment's
    compiled chunk.

    Attributes:
      rows: int [width]: the experiment's row each row of this program holds; the
        first `live` are the live runs, the rest copies of the last (padding, whose
        state and metrics are dropped).
      live: how many rows are live runs.
      state: the program's TrainState, leaves [width, ...], placed.
    """

    def __init__(self, experiment: Experiment, rows: np.ndarray, full: HostTree):
        self.experiment = experiment
        self.rows = rows
        self.live = int(np.unique(rows).size)
        self._hparams = HostTree(experiment.hparams).take(rows, experiment.sharding)
        self.state: TrainState = full.take(rows, experiment.sharding)
        start = time.perf_counter()
        self._run = experiment.lower(self.state, self._hparams).compile()
        self.compile_seconds = time.perf_counter() - start

    def run_chunk(self) -> ChunkMetrics:
        """`Experiment.run_chunk` for the live runs: advances `state` and returns the
        chunk's metrics as numpy, leaves [width, ...]."""
        c = self.experiment
        self.state, metrics = self._run(self.state, self._hparams, c.budget, jnp.int32(c.config.chunk_steps))
        return jax.device_get(metrics)

    def counters(self, steps: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The experiment's [run] env steps and episodes: `steps` and `episodes` (as
        the full layout last held them) with the live runs' counts written in."""
        live = self.rows[: self.live]
        got_steps, got_episodes = jax.device_get((self.state.step, self.state.episodes))
        steps, episodes = steps.copy(), episodes.copy()
        steps[live], episodes[live] = got_steps[: self.live], got_episodes[: self.live]
        return steps, episodes

    def widen(self, metrics: ChunkMetrics, num_runs: int) -> ChunkMetrics:
        """A chunk's metrics (numpy, leaves [width, ...]) in the experiment's run
        order, leaves [num_runs, ...]: the runs outside this program logged nothing
        (every count 0)."""
        live = self.rows[: self.live]

        def widen(x):
            out = np.zeros((num_runs, *x.shape[1:]), x.dtype)
            out[live] = x[: self.live]
            return out

        return jax.tree.map(widen, metrics)

    def write_back(self, full: HostTree) -> None:
        """Writes the live runs' state into `full` (the experiment's layout)."""
        full.put(self.rows[: self.live], self.state)
