"""Host-side results: what the compiled chunks return, gathered into arrays and tables.

Evaluation points differ in number between runs (each run counts its own training
episodes), so the arrays are padded: NaN for returns, -1 for indices.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pandas as pd

from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.runs import RunSpec
from vbdsqn_jax.state import EVAL_BY_EPISODE, EVAL_BY_STEP, EVAL_FINAL, ChunkMetrics

SCHEDULES = {EVAL_BY_EPISODE: "episode", EVAL_BY_STEP: "step", EVAL_FINAL: "final"}


@dataclasses.dataclass
class Records:
    """Flat records, one entry per evaluation point / training episode / chunk and run."""

    eval_run: list = dataclasses.field(default_factory=list)
    eval_episode: list = dataclasses.field(default_factory=list)
    eval_env_step: list = dataclasses.field(default_factory=list)
    eval_flags: list = dataclasses.field(default_factory=list)
    eval_returns: list = dataclasses.field(default_factory=list)  # each [eval_episodes]
    ep_run: list = dataclasses.field(default_factory=list)
    ep_return: list = dataclasses.field(default_factory=list)
    ep_length: list = dataclasses.field(default_factory=list)
    ep_end_step: list = dataclasses.field(default_factory=list)
    diag_run: list = dataclasses.field(default_factory=list)
    diag_env_step: list = dataclasses.field(default_factory=list)
    diag_updates: list = dataclasses.field(default_factory=list)
    diag_loss: list = dataclasses.field(default_factory=list)
    diag_beta: list = dataclasses.field(default_factory=list)
    diag_q: list = dataclasses.field(default_factory=list)

    def add_chunk(self, metrics: ChunkMetrics, env_steps: np.ndarray) -> None:
        """Appends the valid entries of one chunk's metrics (numpy or jax arrays);
        `env_steps` [run] are the runs' step counts at the chunk's end."""
        m = ChunkMetrics(*(np.asarray(x) for x in metrics))
        num_runs = m.eval_count.shape[0]
        slot = np.arange(m.eval_flags.shape[1])
        run, idx = np.nonzero(slot[None, :] < m.eval_count[:, None])
        self.eval_run.extend(run.tolist())
        self.eval_episode.extend(m.eval_episode[run, idx].tolist())
        self.eval_env_step.extend(m.eval_env_step[run, idx].tolist())
        self.eval_flags.extend(m.eval_flags[run, idx].tolist())
        self.eval_returns.extend(list(m.eval_returns[run, idx]))
        slot = np.arange(m.episode_returns.shape[1])
        run, idx = np.nonzero(slot[None, :] < m.episode_count[:, None])
        self.ep_run.extend(run.tolist())
        self.ep_return.extend(m.episode_returns[run, idx].tolist())
        self.ep_length.extend(m.episode_lengths[run, idx].tolist())
        self.ep_end_step.extend(m.episode_end_step[run, idx].tolist())
        updates = np.maximum(m.updates, 1.0)
        for r in range(num_runs):
            if m.updates[r] > 0:
                self.diag_run.append(r)
                self.diag_env_step.append(int(env_steps[r]))
                self.diag_updates.append(int(m.updates[r]))
                self.diag_loss.append(float(m.loss_sum[r] / updates[r]))
                self.diag_beta.append(float(m.beta_sum[r] / updates[r]))
                self.diag_q.append(float(m.q_sum[r] / updates[r]))

    def to_dict(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, arrays: dict[str, np.ndarray]) -> "Records":
        out = cls()
        for f in dataclasses.fields(cls):
            value = arrays[f.name]
            setattr(out, f.name, list(value) if f.name == "eval_returns" else value.tolist())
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
        runs = self.runs
        algo = np.array([runs[i].algorithm for i in run_index], dtype=object)
        return {
            "run": run_index,
            "algorithm": algo,
            "label": np.array([ALGORITHMS[a].label for a in algo], dtype=object),
            "tau": np.array([np.nan if runs[i].tau is None else runs[i].tau for i in run_index], dtype=float),
            "seed": np.array([runs[i].seed for i in run_index], dtype=int),
        }

    def evaluations(self) -> pd.DataFrame:
        """Tidy table: run, algorithm, label, tau, seed, schedule, episode, env_step,
        eval_return (mean over evaluation episodes), eval_std, eval_returns (list).

        A snapshot taken for two schedules at once (e.g. the untrained policy) gives
        one row per schedule.
        """
        r = self.records
        rows = []
        flags = np.asarray(r.eval_flags, dtype=int)
        returns = np.asarray(r.eval_returns, dtype=float).reshape(len(flags), -1)
        for bit, name in SCHEDULES.items():
            sel = np.nonzero(flags & bit)[0]
            if sel.size == 0:
                continue
            run_index = np.asarray(r.eval_run, dtype=int)[sel]
            frame = pd.DataFrame(self._run_columns(run_index))
            frame["schedule"] = name
            frame["episode"] = np.asarray(r.eval_episode, dtype=int)[sel]
            frame["env_step"] = np.asarray(r.eval_env_step, dtype=int)[sel]
            frame["eval_return"] = returns[sel].mean(axis=1)
            frame["eval_std"] = returns[sel].std(axis=1)
            frame["eval_returns"] = list(returns[sel])
            rows.append(frame)
        if not rows:
            return pd.DataFrame(columns=["run", "algorithm", "label", "tau", "seed", "schedule", "episode", "env_step",
                                         "eval_return", "eval_std", "eval_returns"])
        out = pd.concat(rows, ignore_index=True)
        return out.sort_values(["run", "schedule", "env_step"], kind="stable").reset_index(drop=True)

    def episodes(self) -> pd.DataFrame:
        """Tidy table of training episodes: run, algorithm, label, tau, seed, episode, return, length, end_step."""
        r = self.records
        run_index = np.asarray(r.ep_run, dtype=int)
        frame = pd.DataFrame(self._run_columns(run_index))
        frame["return"] = np.asarray(r.ep_return, dtype=float)
        frame["length"] = np.asarray(r.ep_length, dtype=int)
        frame["end_step"] = np.asarray(r.ep_end_step, dtype=int)
        frame = frame.sort_values(["run", "end_step"], kind="stable").reset_index(drop=True)
        frame.insert(5, "episode", frame.groupby("run").cumcount() + 1)
        return frame

    def diagnostics(self) -> pd.DataFrame:
        """Per run and chunk: mean loss, mean β and mean Q(s, a) over the chunk's updates."""
        r = self.records
        run_index = np.asarray(r.diag_run, dtype=int)
        frame = pd.DataFrame(self._run_columns(run_index))
        frame["env_step"] = np.asarray(r.diag_env_step, dtype=int)
        frame["updates"] = np.asarray(r.diag_updates, dtype=int)
        frame["loss"] = np.asarray(r.diag_loss, dtype=float)
        frame["beta"] = np.asarray(r.diag_beta, dtype=float)
        frame["q"] = np.asarray(r.diag_q, dtype=float)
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
