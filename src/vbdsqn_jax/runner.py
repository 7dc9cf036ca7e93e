"""Running an experiment from the host: the chunk loop, progress, results.

    >>> from vbdsqn_jax import Config, run_experiment
    >>> results = run_experiment(Config(env="CartPole-v1", seeds=4, total_steps=50_000))
    >>> results.evaluations()          # tidy DataFrame, one row per run × evaluation
    >>> results.eval_mean()            # [run, point] array

The host calls the same compiled chunk again and again; between chunks it gathers
metrics, updates the progress bar and (in `vbdsqn_jax.sweep`) writes checkpoints.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.results import Records, Results
from vbdsqn_jax.devices import to_host
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.state import ChunkMetrics, TrainState


def _nbytes(tree) -> int:
    total = 0
    for leaf in jax.tree.leaves(tree):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            total += int(np.prod(leaf.shape)) * 8  # a threefry key is 2 x uint32
        else:
            total += int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
    return total


def estimate_memory(experiment: Experiment) -> int:
    """Bytes the experiment holds while it trains, estimated without allocating.

    The training state (replay buffers, parameters, optimizer and target networks,
    evaluation snapshots, logs) plus the evaluation's lanes (environment state and
    observation of every (run, slot, episode), three copies: the loop carry, its next
    value and the sub-batch being stepped). XLA's temporaries come on top; they are
    small next to the buffers.
    """
    c = experiment.config
    state = _nbytes(experiment.state_shapes())
    lane = _nbytes(jax.eval_shape(lambda k: experiment.program.env.reset(k, experiment.program.env_params), jax.random.key(0)))
    lanes = experiment.num_runs * c.eval_slots * c.eval_episodes
    return state + 3 * lanes * lane


# Host records are numpy arrays of 8-byte numbers: an episode's row (run, return,
# length, end_step), an evaluation point's row (run, episode, env step, flags) beside
# its returns.
_EPISODE_ROW = 4 * 8
_EVALUATION_ROW = 4 * 8


@dataclasses.dataclass(frozen=True)
class DiskEstimate:
    """What a run directory will take on disk, in bytes.

    fixed: what it needs whatever the runs do: three copies of the checkpoint (the
      training state and the records of step-scheduled evaluations: the checkpoint,
      its previous copy, and the next one while it is written), and the final
      networks.
    per_episode: what each training episode of every run adds (its log row and its
      share of episode-scheduled evaluations), in both checkpoints and the tables.
    """

    fixed: int
    per_episode: int

    def at(self, episodes: int) -> int:
        """The size with `episodes` training episodes per run."""
        return self.fixed + self.per_episode * episodes


def estimate_disk(experiment: Experiment) -> DiskEstimate:
    """A run directory's size from the experiment's shapes, without allocating."""
    c, runs = experiment.config, experiment.num_runs
    shapes = experiment.state_shapes()
    point = _EVALUATION_ROW + 4 * c.eval_episodes
    step_points = (c.total_steps // c.eval_every_steps if c.eval_every_steps else 0) + 1 + int(c.eval_final)
    checkpoints = 3  # the checkpoint, its previous copy, and the next one being written
    copies = checkpoints + 1  # and the tables
    fixed = checkpoints * _nbytes(shapes) + copies * runs * step_points * point + _nbytes(shapes.params)
    episode = _EPISODE_ROW + (point / c.eval_every_episodes if c.eval_every_episodes else 0)
    return DiskEstimate(fixed=int(fixed), per_episode=int(copies * runs * episode))


@dataclasses.dataclass(frozen=True)
class TimeEstimate:
    """How long an experiment's training takes on this machine, from a short timing of
    its own compiled program (`estimate_time`), in seconds.

    compile_s: building the initial state and compiling the chunk (from JAX's
      persistent cache, if it is on and holds the program, as a second run finds it).
    acting_step_s, update_step_s: one env step of every run, without and with its
      gradient update (acting alone before `learning_starts`, acting and learning
      after), evaluation off.
    training_s: the budget's env steps at those rates, compile included (with an
      episode budget, its step cap: an upper bound). The evaluation is not timed: its
      cost follows the episode lengths the runs reach.
    """

    compile_s: float
    acting_step_s: float
    update_step_s: float
    training_s: float
    steps_timed: int


def estimate_time(experiment: Experiment, steps: int = 200) -> TimeEstimate:
    """Times `steps` env steps of every run of the experiment's own program, without
    and with updates, and scales them to the budget. Takes the compile plus a few
    seconds; the state it trains is thrown away.

    The timed chunks run under a budget of their own (no end, learning from the first
    row or never) and with evaluation off; budget and schedules are traced, so this is
    the program the sweep runs, and with the persistent cache on, the sweep reuses its
    compile.
    """
    c = experiment.config
    steps = max(1, min(steps, c.chunk_steps))
    no_eval = experiment.hparams.replace(
        eval_every_episodes=jnp.zeros_like(experiment.hparams.eval_every_episodes),
        eval_every_steps=jnp.zeros_like(experiment.hparams.eval_every_steps),
        eval_final=jnp.zeros_like(experiment.hparams.eval_final),
    )
    endless = 2**31 - 1
    t0 = time.perf_counter()
    state = experiment.init()
    compiled = experiment.lower(state).compile()
    compile_s = time.perf_counter() - t0

    def seconds_per_step(state, learning_starts: int):
        """(state, s per env step of every run), the best of two timed chunks."""
        budget = experiment.budget.replace(total_steps=jnp.int32(endless),
                                           learning_starts=jnp.int32(learning_starts),
                                           total_episodes=jnp.int32(0))
        best = float("inf")
        for _ in range(2):
            before = experiment.env_steps(state)
            t = time.perf_counter()
            state, metrics = compiled(state, no_eval, budget, jnp.int32(steps))
            jax.block_until_ready(metrics)
            done = float(np.mean(experiment.env_steps(state) - before))
            best = min(best, (time.perf_counter() - t) / max(done, 1.0))
        return state, best

    state, acting = seconds_per_step(state, endless)  # fills the buffer's first rows, too
    state, update = seconds_per_step(state, 1)
    del state
    learning = min(c.learning_starts, c.total_steps)
    total = compile_s + learning * acting + (c.total_steps - learning) * update
    return TimeEstimate(compile_s=compile_s, acting_step_s=acting, update_step_s=update, training_s=total,
                        steps_timed=steps)


def machine_memory() -> int | None:
    """Physical memory in bytes, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


class Runner:
    """An experiment in progress: the compiled Experiment, its state and its records."""

    def __init__(
        self,
        config: Config,
        state: TrainState | None = None,
        records: Records | None = None,
        experiment: Experiment | None = None,
    ):
        self.experiment = experiment or Experiment(config)
        self.config = config
        self.state = self.experiment.init() if state is None else state
        self.records = Records() if records is None else records
        self.compile_seconds: float | None = None
        self.chunk_seconds: float | None = None  # wall time of the last chunk
        self._count_steps()

    def _count_steps(self) -> None:
        """Reads the runs' counters, once per chunk (with several processes this
        gathers from all of them, so it is never read anywhere else).

        Sets env_steps ([run] env steps done by each run; runs on different devices
        may differ between chunks), episodes ([run] training episodes), env_step
        (the env steps of the run furthest behind) and done (every run has its
        budget: `Experiment.finished`).
        """
        self.env_steps: np.ndarray = self.experiment.env_steps(self.state)
        self.episodes: np.ndarray = self.experiment.episodes(self.state)
        self.env_step = int(self.env_steps.min())
        self.done = bool(self.experiment.finished(self.env_steps, self.episodes).all())

    def run_chunk(self) -> ChunkMetrics:
        """Runs one compiled chunk and records its metrics."""
        first = self.compile_seconds is None
        start = time.perf_counter()
        self.state, metrics = self.experiment.run_chunk(self.state)
        n = self.experiment.num_runs  # drop the padding runs, if any
        metrics = jax.tree.map(lambda x: np.asarray(x)[:n], to_host(metrics))
        self._count_steps()
        self.chunk_seconds = time.perf_counter() - start
        if first:
            self.compile_seconds = self.chunk_seconds
        self.records.add_chunk(metrics, self.env_steps)
        return metrics

    def final_params(self):
        """The runs' final online Q-network parameters as numpy, without padding runs:
        a params pytree with leaves [run, ...] (what `rundir.save_policies` writes).
        With several processes every process must call it (it gathers)."""
        n = self.experiment.num_runs
        return jax.tree.map(lambda x: np.asarray(x)[:n], to_host(self.state.params))

    def results(self) -> Results:
        return Results(self.config, self.experiment.runs, self.records)

    def latest_scores(self) -> dict[str, float]:
        """Mean of each algorithm's runs' latest evaluation return (for progress bars)."""
        r = self.records["evaluations"]
        if not r["run"]:
            return {}
        latest: dict[int, float] = {}
        for run, returns in zip(r["run"], r["returns"]):
            latest[run] = float(np.mean(returns))
        by_algo: dict[str, list[float]] = {}
        for run, score in latest.items():
            by_algo.setdefault(ALGORITHMS[self.experiment.runs[run].algorithm].label, []).append(score)
        return {k: float(np.mean(v)) for k, v in by_algo.items()}


class Progress:
    """A tqdm bar over env steps summed over runs (so its rate is the program's
    throughput), with the latest mean evaluation return per algorithm."""

    def __init__(self, runner: Runner, enabled: bool = True):
        self.runner = runner
        n = runner.experiment.num_runs
        c = runner.config
        # With an episode budget the bar counts training episodes: that is the budget.
        self.by_episodes = c.episode_budget
        self.bar = tqdm(
            total=(c.total_episodes if self.by_episodes else c.total_steps) * n,
            initial=self._done(),
            unit="episode" if self.by_episodes else "step",
            unit_scale=True,
            desc=f"{runner.config.name} [{n} runs]",
            disable=not enabled,
            dynamic_ncols=True,
            smoothing=0.1,
        )
        self._last = self._done()
        # The bar moves once per chunk, and the first chunk also compiles the program.
        self.bar.set_postfix_str("compiling, then the first chunk", refresh=True)

    def _done(self) -> int:
        """Progress summed over runs, capped per run at its budget."""
        r = self.runner
        if self.by_episodes:
            return int(np.minimum(r.episodes, r.config.total_episodes).sum())
        return int(r.env_steps.sum())

    def update(self) -> None:
        done = self._done()
        self.bar.update(done - self._last)
        self._last = done
        scores = self.runner.latest_scores()
        # How long a chunk takes: what a scheduler's signal lead time must cover.
        chunk = f"chunk {self.runner.chunk_seconds:.0f}s " if self.runner.chunk_seconds is not None else ""
        self.bar.set_postfix_str(chunk + " ".join(f"{k} {v:.1f}" for k, v in scores.items()), refresh=True)

    def close(self) -> None:
        self.bar.close()


def run_experiment(
    config: Config,
    *,
    progress: bool = True,
    on_chunk: Callable[[Runner], None] | None = None,
    runner: Runner | None = None,
) -> Results:
    """Trains every run of `config` to its budget (`total_steps`, or `total_episodes`)
    and returns the Results.

    Args:
      config: the experiment.
      progress: show a progress bar (env steps summed over runs, steps/s, ETA, the
        latest mean evaluation return per algorithm).
      on_chunk: called with the Runner after every chunk (checkpointing, logging);
        it may raise to stop.
      runner: continue this Runner (e.g. restored from a checkpoint) instead of a new one.
    """
    runner = runner or Runner(config)
    bar = Progress(runner, enabled=progress)
    try:
        while not runner.done:
            runner.run_chunk()
            bar.update()
            if on_chunk is not None:
                on_chunk(runner)
    finally:
        bar.close()
    return runner.results()
