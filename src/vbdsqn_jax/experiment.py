"""An experiment ready to run: its runs, their traced numbers and the compiled
program, placed on the devices the config asks for."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.config import Config
from vbdsqn_jax.devices import resolve_devices, split_runs, to_host
from vbdsqn_jax import schedule
from vbdsqn_jax.runs import HParams, runs_axis
from vbdsqn_jax.state import ChunkMetrics, TrainState
from vbdsqn_jax.train import Program, Static, compiled_init, compiled_run_chunk


# XLA:CPU compiles a vmapped program whose [run] axis has length 1 differently (the
# size-1 axis is simplified away), and gymnax's CartPole step then rounds its last
# bits differently from the same step at any longer axis (a lone run's first
# difference was at env step 740). From two runs on, a run's bits do not depend on
# how many runs share its device (tests/test_bits.py), so a lone run on a device is
# trained beside a copy of itself.
MIN_RUNS_PER_DEVICE = 2


def padded_rows(runs: int, devices: int) -> int:
    """Rows of the [run] axis for `runs` runs split over `devices` devices: the same
    rows on each device and at least `MIN_RUNS_PER_DEVICE` of them (the extra rows
    are padding)."""
    return max(-(-runs // devices), MIN_RUNS_PER_DEVICE) * devices


def _padded(hparams: HParams, runs: int) -> HParams:
    """`hparams` with copies of its last run appended up to `runs` runs, on the host
    (numpy leaves: eager jnp would compile a program per leaf shape)."""
    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], runs - x.shape[0], axis=0)])

    return jax.tree.map(pad, hparams)


class Counters(NamedTuple):
    """How far the runs are, read from the state once per chunk."""

    env_steps: np.ndarray  # int [run]: env steps done by each (real) run
    episodes: np.ndarray  # int [run]: training episodes completed by each (real) run
    done: bool  # every run has its budget


class Experiment:
    """An experiment ready to run: its runs, their hyper-parameters, the program.

    With several devices the runs axis is split over them; if the run count does not
    divide evenly it is padded with copies of the last run, whose results are
    dropped (`num_runs` counts real runs, the state's leading axis all of them).
    Every device holds at least `MIN_RUNS_PER_DEVICE` runs, padded the same way.

    Attributes:
      config: the Config.
      runs: one RunSpec per (real) run, in the order of the [run] axis.
      hparams: HParams with leaves [padded runs].
      budget: the Budget every run shares (total_steps, learning_starts).
      program: the Program (env, network and the pure step functions).
      num_devices: devices the runs axis is split over.
      init_fn, chunk_fn: the compiled `Program.init(hparams)` and
        `Program.run_chunk(state, hparams, budget, chunk_steps)`, placed on those
        devices (for callers that pass their own hparams, e.g. profilers).
    """

    def __init__(self, config: Config):
        # The config is read once, top down: the program's static shape, then the
        # runs and their numbers, then the devices they are split over.
        self.config = config
        self.program = Program(Static.from_config(config))
        self.runs, hparams, self.budget = runs_axis(config)
        self.num_devices = min(resolve_devices(config.devices), len(self.runs))
        hparams = _padded(hparams, padded_rows(len(self.runs), self.num_devices))
        if self.num_devices > 1:
            devices = tuple(jax.devices()[: self.num_devices])
            self.init_fn, self.chunk_fn, self.sharding = split_runs(self.program, devices)
        else:
            self.init_fn = functools.partial(compiled_init, self.program)
            self.chunk_fn = functools.partial(compiled_run_chunk, self.program)
            self.sharding = None
        self.hparams = jax.device_put(hparams, self.sharding)  # from the host: a transfer, not a program

    @property
    def num_runs(self) -> int:
        return len(self.runs)

    def init(self) -> TrainState:
        """The initial TrainState of every run (leaves [run, ...])."""
        return self.init_fn(self.hparams)

    @functools.cached_property
    def _state_shapes(self) -> TrainState:
        return jax.eval_shape(self.program.init, self.hparams)

    def state_shapes(self) -> TrainState:
        """The shapes and dtypes of `init()`'s state, without computing it (traced once
        per experiment: the memory and disk estimates and a restore all ask). Traces the
        program's own function: the compiled one sets compiler options, which only a
        top-level jit may."""
        return self._state_shapes

    def place(self, state: TrainState) -> TrainState:
        """Puts a state (e.g. read from a checkpoint) where `run_chunk` expects it."""
        return state if self.sharding is None else jax.device_put(state, self.sharding)

    def run_chunk(self, state: TrainState) -> tuple[TrainState, ChunkMetrics]:
        """Advances every run by up to `chunk_steps` env steps, evaluating the
        snapshots they take on the way.

        A chunk ends early only when a run's episode log or evaluation record is full
        (on several devices, per device). The input state is donated (its memory is
        reused): do not use it again.
        """
        return self.chunk_fn(state, self.hparams, self.budget, jnp.int32(self.config.chunk_steps))

    def lower(self, state: TrainState, hparams: HParams | None = None):
        """`run_chunk` lowered for `state` (and `hparams`, by default the experiment's:
        another run count gives another program); `.compile()` it to time compilation.
        The compiled function takes `(state, hparams, budget, chunk_steps)`."""
        args = (state, self.hparams if hparams is None else hparams, self.budget, jnp.int32(self.config.chunk_steps))
        if self.sharding is None:
            return compiled_run_chunk.lower(self.program, *args)
        return self.chunk_fn.lower(*args)

    def counters(self, state: TrainState) -> Counters:
        """How far every (real) run is: its env steps and training episodes, and
        whether all have their budget (`total_steps`, or with an episode budget
        `total_episodes` or the step cap). With several processes this gathers from
        all of them, so every process must call it together."""
        steps, episodes = to_host((state.step, state.episodes))
        steps, episodes = np.asarray(steps)[: self.num_runs], np.asarray(episodes)[: self.num_runs]
        return Counters(steps, episodes, not bool(np.any(self.training(steps, episodes))))

    def training(self, steps: np.ndarray, episodes: np.ndarray) -> np.ndarray:
        """bool [run]: the runs still training, from the host's copy of their counters
        ([run] each): the device's own rule (`schedule.training`)."""
        return np.asarray(schedule.training(self.budget, steps, episodes, self.config.episode_budget))

    def env_steps(self, state: TrainState) -> np.ndarray:
        """[run] env steps done by each (real) run."""
        return self.counters(state).env_steps

    def done(self, state: TrainState) -> bool:
        """Whether every run has its budget."""
        return self.counters(state).done
