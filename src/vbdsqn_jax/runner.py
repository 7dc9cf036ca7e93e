"""Running an experiment from the host: the chunk loop, progress, results.

    >>> from vbdsqn_jax import Config, run_experiment
    >>> results = run_experiment(Config(env="CartPole-v1", seeds=4, total_steps=50_000))
    >>> results.evaluations()          # tidy DataFrame, one row per run × evaluation
    >>> results.eval_mean()            # [run, point] array

The host calls the same compiled chunk again and again; between chunks it gathers
metrics, updates the progress bar and (in `vbdsqn_jax.sweep`) writes checkpoints.
"""

from __future__ import annotations

import time
from typing import Callable

import jax
import numpy as np
from tqdm.auto import tqdm

from vbdsqn_jax import narrowing
from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.results import Records, Results
from vbdsqn_jax.devices import to_host
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.state import ChunkMetrics, TrainState


# How a Runner treats finished runs under an episode budget (`Runner(narrow=...)`).
NARROW_MODES = ("auto", "always", "never")


class Runner:
    """An experiment in progress: the compiled Experiment, its state and its records.

    The experiment holds the config (`Runner.config` is the experiment's); a Runner
    adds only what changes as the runs train.
    """

    def __init__(self, experiment: Experiment, state: TrainState | None = None, records: Records | None = None,
                 *, narrow: str = "auto"):
        """Args:
          experiment: the Experiment to run.
          state, records: where to continue from (a restore); a new start by default.
          narrow: under an episode budget, whether to step only the runs still
            training once enough have finished (`vbdsqn_jax.narrowing`; the same
            bits either way): "auto" where it likely saves more than its compile
            costs, "always" wherever it drops rows, "never". One process only.
        """
        if narrow not in NARROW_MODES:
            raise ValueError(f"narrow is {narrow!r}; it must be one of {', '.join(NARROW_MODES)}")
        self.experiment = experiment
        self.records = Records() if records is None else records
        self.compile_seconds: float | None = None
        self.chunk_seconds: float | None = None  # wall time of the last chunk
        self.narrow = narrow if experiment.config.episode_budget and jax.process_count() == 1 else "never"
        # One entry per narrowing in this sitting: the env step, the new width, the
        # live runs and the seconds its compile took.
        self.narrowings: list[dict] = []
        self.state = experiment.init() if state is None else state

    @property
    def config(self) -> Config:
        return self.experiment.config

    @property
    def state(self) -> TrainState:
        """The TrainState of every run, leaves [run, ...] (the experiment's layout,
        padding runs included). While a narrower program steps the live runs, reading
        it writes them back into the full layout, which the host holds: the leaves are
        then read-only numpy arrays (PRNG keys stay jax key arrays)."""
        if self._narrowed is None:
            return self._state
        self._narrowed.write_back(self._full)
        return self._full.view()

    @state.setter
    def state(self, state: TrainState) -> None:
        self._state, self._narrowed, self._full, self._before = state, None, None, None
        self._count_steps()

    @property
    def live_runs(self) -> int:
        """How many runs still train (all of them under a step budget, until the end)."""
        return int(np.count_nonzero(self.experiment.training(self.env_steps, self.episodes)))

    @property
    def width(self) -> int:
        """Rows of the program that steps the runs now: the experiment's (padded) run
        count, or fewer once it steps only the live runs."""
        if self._narrowed is not None:
            return int(self._narrowed.rows.size)
        return int(jax.tree.leaves(self.experiment.hparams)[0].shape[0])

    def _narrow(self) -> None:
        """Moves the runs still training into a narrower program where
        `narrowing.plan` finds one (and, under "auto", `narrowing.pays` says it saves
        more than it costs); the finished runs' state stays on the host."""
        training = self.experiment.training(self.env_steps, self.episodes)
        planned = narrowing.plan(self.env_steps, training, self.experiment.num_devices, self.width)
        if planned is None:
            return
        if self.narrow == "auto":
            if self._before is None:  # no chunk yet in this sitting to judge by
                return
            steps_before, episodes_before = self._before
            c = self.config
            left = narrowing.steps_left(training, self.env_steps, self.episodes, steps_before, episodes_before,
                                        c.total_episodes, c.total_steps)
            stepping = self.chunk_seconds - self._compiled_in_chunk  # the last narrowing's compile left out
            step_seconds = stepping / max(int((self.env_steps - steps_before).max()), 1)
            compile_seconds = self._narrowed.compile_seconds if self._narrowed is not None else self.compile_seconds
            if not narrowing.pays(planned.size, self.width, step_seconds, left, compile_seconds):
                return
        if self._narrowed is None:
            self._full = narrowing.HostTree(self._state)
            self._state = None  # its device memory is freed
        else:
            self._narrowed.write_back(self._full)
        self._narrowed = narrowing.Narrowed(self.experiment, planned, self._full)
        self.narrowings.append({"env_step": int(self.env_steps.max()), "width": int(planned.size),
                                "live": int(training.sum()), "compile_s": round(self._narrowed.compile_seconds, 3)})

    @classmethod
    def restore(cls, path, config: Config, *, narrow: str = "auto") -> "Runner":
        """The Runner of `config` continuing from the checkpoint file at `path`
        (`checkpoint.restore`; a run directory's is `RunDir.checkpoint_file`)."""
        from vbdsqn_jax import checkpoint

        experiment = Experiment(config)
        state, records = checkpoint.restore(path, experiment)
        return cls(experiment, state, records, narrow=narrow)

    def _count_steps(self) -> None:
        """Reads the runs' counters, once per chunk (with several processes this
        gathers from all of them, so it is never read anywhere else).

        Sets env_steps ([run] env steps done by each run; runs on different devices
        may differ between chunks), episodes ([run] training episodes), env_step
        (the env steps of the run furthest behind) and done (every run has its
        budget: `Experiment.counters`).
        """
        if self._narrowed is None:
            self.env_steps, self.episodes, self.done = self.experiment.counters(self._state)
        else:
            self.env_steps, self.episodes = self._narrowed.counters(self.env_steps, self.episodes)
            self.done = not self.experiment.training(self.env_steps, self.episodes).any()
        self.env_step = int(self.env_steps.min())

    def progress(self, chunks: int, elapsed_s: float, complete: bool) -> dict:
        """How far the runs are, as a run directory's status.json records it: the
        budget and what the slowest run has of it, the chunks and wall time so far
        (`elapsed_s`, over every sitting), the first chunk's compile time."""
        c = self.config
        return {
            "complete": complete, "env_step": self.env_step, "total_steps": c.total_steps,
            "episodes": int(self.episodes.min()), "total_episodes": c.total_episodes,
            "runs": self.experiment.num_runs, "chunks": chunks, "elapsed_s": round(elapsed_s, 3),
            "compile_s": None if self.compile_seconds is None else round(self.compile_seconds, 3),
        }

    def run_chunk(self) -> ChunkMetrics:
        """Runs one compiled chunk and records its metrics."""
        first = self.compile_seconds is None
        start = time.perf_counter()
        n = self.experiment.num_runs
        narrowings = len(self.narrowings)
        if self.narrow != "never":
            self._narrow()
        self._compiled_in_chunk = self._narrowed.compile_seconds if len(self.narrowings) > narrowings else 0.0
        self._before = (self.env_steps, self.episodes)
        if self._narrowed is None:
            self._state, metrics = self.experiment.run_chunk(self._state)
            metrics = jax.tree.map(lambda x: np.asarray(x)[:n], to_host(metrics))  # drop the padding runs, if any
        else:
            metrics = self._narrowed.widen(self._narrowed.run_chunk(), n)
        self._count_steps()
        self.chunk_seconds = time.perf_counter() - start
        if first:
            self.compile_seconds = self.chunk_seconds
        self.records.add_chunk(metrics, self.env_steps)
        return metrics

    def final_params(self):
        """The runs' final online Q-network parameters as numpy, without padding runs:
        a params pytree with leaves [run, ...] (what `RunDir.save_policies` writes).
        With several processes every process must call it (it gathers)."""
        n = self.experiment.num_runs
        return jax.tree.map(lambda x: np.asarray(x)[:n], to_host(self.state.params))

    def results(self) -> Results:
        return Results(self.experiment.config, self.experiment.runs, self.records)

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
        # Under an episode budget runs finish one by one (and are then no longer stepped).
        live = f"{self.runner.live_runs} training " if self.by_episodes else ""
        self.bar.set_postfix_str(chunk + live + " ".join(f"{k} {v:.1f}" for k, v in scores.items()), refresh=True)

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
    if runner is None:
        experiment = Experiment(config)
        runner = Runner(experiment)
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
