"""Host-side results: what the compiled chunks return, gathered into arrays and tables.

Evaluation points differ in number between runs (each run counts its own training
episodes), so the arrays are padded: NaN for returns, -1 for indices.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pandas as pd

from vbdsqn_jax import evaluation
from vbdsqn_jax.config import Config
from vbdsqn_jax.runs import RunSpec, identity_columns
from vbdsqn_jax.state import ChunkMetrics, EpisodeLog
from vbdsqn_jax.update import METRICS

# The typed records of a chunk whose fields are host columns ("run" comes first),
# each by its name in `ChunkMetrics`.
RECORD_TYPES = {"evaluations": evaluation.EvalRecord, "episodes": EpisodeLog}
# The columns each record table keeps (besides its "run" column). "updates" holds the
# agent's metrics, averaged over the chunk's updates: one column per name of
# `update.METRICS`, with the env step at the chunk's end.
RECORD_COLUMNS = {
    **{table: evaluation.record_columns(record) for table, record in RECORD_TYPES.items()},
    "updates": ("env_step", "updates", *METRICS),
}
class Records:
    """Flat records gathered chunk by chunk: per table ("evaluations", "episodes",
    "updates"), one list per column, one entry per evaluation point / training
    episode / chunk and run. `records["evaluations"]["returns"]` holds arrays
    [eval_episodes]."""

    def __init__(self):
        self.tables: dict[str, dict[str, list]] = {
            table: {name: [] for name in ("run", *columns)} for table, columns in RECORD_COLUMNS.items()
        }

    def __getitem__(self, table: str) -> dict[str, list]:
        return self.tables[table]

    def add_chunk(self, metrics: ChunkMetrics, env_steps: np.ndarray) -> None:
        """Appends the valid entries of one chunk's metrics (numpy or jax arrays);
        `env_steps` [run] are the runs' step counts at the chunk's end."""
        for table, record_type in RECORD_TYPES.items():
            record = getattr(metrics, table)
            fields = {f.metadata.get("column", f.name): np.asarray(getattr(record, f.name))
                      for f in dataclasses.fields(record_type)}
            columns = RECORD_COLUMNS[table]
            slot = np.arange(fields[columns[0]].shape[1])
            run, idx = np.nonzero(slot[None, :] < fields["count"][:, None])
            out = self.tables[table]
            out["run"].extend(run.tolist())
            for name in columns:
                values = fields[name][run, idx]
                out[name].extend(list(values) if values.ndim > 1 else values.tolist())
        sums = {k: np.asarray(v) for k, v in metrics.updates.items()}
        out = self.tables["updates"]
        for r in np.nonzero(sums["updates"] > 0)[0]:
            out["run"].append(int(r))
            out["env_step"].append(int(env_steps[r]))
            out["updates"].append(int(sums["updates"][r]))
            for name in METRICS:
                out[name].append(float(sums[name][r] / sums["updates"][r]))

    def to_dict(self) -> dict[str, np.ndarray]:
        """{"table/column": array}: the form checkpoints store."""
        return {f"{t}/{c}": np.asarray(v) for t, cols in self.tables.items() for c, v in cols.items()}

    @classmethod
    def from_dict(cls, arrays: dict[str, np.ndarray]) -> "Records":
        """The inverse of `to_dict`."""
        out = cls()
        for name, value in arrays.items():
            table, _, column = name.partition("/")
            if table in out.tables and column in out.tables[table]:
                out.tables[table][column] = list(value) if value.ndim > 1 else value.tolist()
        return out


class Results:
    """The results of an experiment.

    Padded arrays, leading axes [run, point]:
      eval_returns [run, point, eval_episodes] (NaN padding), eval_mean [run, point],
      eval_episode / eval_env_step [run, point] (-1 padding), for the episode-based
      schedule (or, if it is off, the step-based one); `schedule=` picks another.
    Tables: `evaluations()` (one row per run × evaluation point), `episodes()` (one
    row per training episode), `diagnostics()` (per run and chunk: loss, β, Q).
    """

    def __init__(self, config: Config, runs: Sequence[RunSpec], records: Records):
        self.config = config
        self.runs = tuple(runs)
        self.records = records

    @property
    def default_schedule(self) -> str:
        return "episode" if self.config.eval_every_episodes > 0 else "step"

    def _run_columns(self, run_index: np.ndarray) -> dict[str, np.ndarray]:
        return identity_columns(self.runs, run_index)

    def evaluations(self) -> pd.DataFrame:
        """Tidy table: run, algorithm, label, tau, seed, schedule, episode, env_step,
        eval_return (mean over evaluation episodes), eval_std, eval_returns (list).

        A snapshot taken for two schedules at once (e.g. the untrained policy) gives
        one row per schedule.
        """
        return evaluation.table(self.records["evaluations"], self._run_columns)

    def episodes(self) -> pd.DataFrame:
        """Tidy table of training episodes: run, algorithm, label, tau, seed, episode, return, length, end_step."""
        r = self.records["episodes"]
        run_index = np.asarray(r["run"], dtype=int)
        frame = pd.DataFrame(self._run_columns(run_index))
        frame["return"] = np.asarray(r["return"], dtype=float)
        frame["length"] = np.asarray(r["length"], dtype=int)
        frame["end_step"] = np.asarray(r["end_step"], dtype=int)
        frame = frame.sort_values(["run", "end_step"], kind="stable").reset_index(drop=True)
        frame.insert(5, "episode", frame.groupby("run").cumcount() + 1)
        return frame

    def diagnostics(self) -> pd.DataFrame:
        """Per run and chunk: env_step, updates, and the mean of every metric of
        `update.METRICS` (loss, β, Q(s, a)) over the chunk's updates."""
        r = self.records["updates"]
        run_index = np.asarray(r["run"], dtype=int)
        frame = pd.DataFrame(self._run_columns(run_index))
        frame["env_step"] = np.asarray(r["env_step"], dtype=int)
        frame["updates"] = np.asarray(r["updates"], dtype=int)
        for name in METRICS:
            frame[name] = np.asarray(r[name], dtype=float)
        return frame.sort_values(["run", "env_step"], kind="stable").reset_index(drop=True)

    # -- padded arrays ----------------------------------------------------------------

    def _padded(self, schedule: str | None):
        schedule = schedule or self.default_schedule
        table = self.evaluations()
        table = table[table.schedule == schedule]
        n_runs, n_eps = len(self.runs), self.config.eval_episodes
        points = int(table.groupby("run").size().max()) if len(table) else 0
        returns = np.full((n_runs, points, n_eps), np.nan)
        episode = np.full((n_runs, points), -1)
        env_step = np.full((n_runs, points), -1)
        for run, group in table.groupby("run"):
            k = len(group)
            returns[run, :k] = np.stack(group.eval_returns.to_numpy())
            episode[run, :k] = group.episode.to_numpy()
            env_step[run, :k] = group.env_step.to_numpy()
        return returns, episode, env_step

    def eval_returns(self, schedule: str | None = None) -> np.ndarray:
        """[run, point, eval_episodes] returns, NaN where a run has fewer points."""
        return self._padded(schedule)[0]

    def eval_mean(self, schedule: str | None = None) -> np.ndarray:
        """[run, point] mean evaluation return, NaN padded."""
        return self._padded(schedule)[0].mean(axis=-1)

    def eval_episode(self, schedule: str | None = None) -> np.ndarray:
        """[run, point] training episodes completed at each evaluation, -1 padded."""
        return self._padded(schedule)[1]

    def eval_env_step(self, schedule: str | None = None) -> np.ndarray:
        """[run, point] env steps done at each evaluation, -1 padded."""
        return self._padded(schedule)[2]

    def final_scores(self, schedule: str = "final") -> pd.DataFrame:
        """Mean evaluation return of the last evaluation per run of a schedule."""
        table = self.evaluations()
        table = table[table.schedule == schedule]
        return table.groupby("run").tail(1).reset_index(drop=True)
