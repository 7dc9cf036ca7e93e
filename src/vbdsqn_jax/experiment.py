"""An experiment ready to run: its runs, their traced numbers and the compiled
program, placed on the devices the config asks for."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.config import Config
from vbdsqn_jax.devices import resolve_devices, split_runs, to_host
from vbdsqn_jax.runs import make_hparams, run_specs
from vbdsqn_jax.state import ChunkMetrics, TrainState
from vbdsqn_jax.train import Program, Static, compiled_init, compiled_run_chunk


class Experiment:
    """An experiment ready to run: its runs, their hyper-parameters, the program.

    With several devices the runs axis is split over them; if the run count does not
    divide evenly it is padded with copies of the last run, whose results are
    dropped (`num_runs` counts real runs, the state's leading axis all of them).

    Attributes:
      config: the Config.
      runs: one RunSpec per (real) run, in the order of the [run] axis.
      hparams: HParams with leaves [padded runs].
      program: the Program (env, network and the pure step functions).
      num_devices: devices the runs axis is split over.
    """

    def __init__(self, config: Config):
        self.config = config
        self.runs = run_specs(config)
        self.program = Program(Static.from_config(config))
        self.num_devices = min(resolve_devices(config.devices), len(self.runs))
        padded = -(-len(self.runs) // self.num_devices) * self.num_devices
        specs = self.runs + (self.runs[-1],) * (padded - len(self.runs))
        hparams = make_hparams(config, specs)
        if self.num_devices > 1:
            devices = tuple(jax.devices()[: self.num_devices])
            self._init, self._chunk, self.sharding = split_runs(self.program.init, self.program.run_chunk, devices)
            hparams = jax.device_put(hparams, self.sharding)
        else:
            self._init = functools.partial(compiled_init, self.program)
            self._chunk = functools.partial(compiled_run_chunk, self.program)
            self.sharding = None
        self.hparams = hparams

    @property
    def num_runs(self) -> int:
        return len(self.runs)

    def init(self) -> TrainState:
        """The initial TrainState of every run (leaves [run, ...])."""
        return self._init(self.hparams)

    def place(self, state: TrainState) -> TrainState:
        """Puts a state (e.g. read from a checkpoint) where `run_chunk` expects it."""
        return state if self.sharding is None else jax.device_put(state, self.sharding)

    def run_chunk(self, state: TrainState) -> tuple[TrainState, ChunkMetrics]:
        """Advances every run by up to `chunk_steps` env steps, then evaluates.

        A chunk ends early when a run's evaluation snapshots or episode log are full
        (on several devices, per device). The input state is donated (its memory is
        reused): do not use it again.
        """
        return self._chunk(state, self.hparams, jnp.int32(self.config.chunk_steps))

    def lower(self, state: TrainState):
        """`run_chunk` lowered for `state`; `.compile()` it to time compilation. The
        compiled function takes `(state, hparams, chunk_steps)`."""
        args = (state, self.hparams, jnp.int32(self.config.chunk_steps))
        if self.sharding is None:
            return compiled_run_chunk.lower(self.program, *args)
        return self._chunk.lower(*args)

    def env_steps(self, state: TrainState) -> np.ndarray:
        """[run] env steps done by each (real) run."""
        return np.asarray(to_host(state.step))[: self.num_runs]

    def done(self, state: TrainState) -> bool:
        """Whether every run has reached `total_steps`."""
        return int(self.env_steps(state).min()) >= self.config.total_steps
