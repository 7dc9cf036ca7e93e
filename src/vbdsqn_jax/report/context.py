"""What a report is made from: which runs are compared, and the Context that the
figures and tables read."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from vbdsqn_jax import evaluation, paper, stats
from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.files import make_dirs
from vbdsqn_jax.rundir import FIGURES, TABLES, RunTables

RANDOM_EPISODES = 100

COLORS = {"dqn": "#1f77b4", "dsn": "#ff7f0e", "vbdsqn": "#2ca02c", "ddqn": "#d62728", "mix": "#9467bd",
          "tdsqn": "#8c564b", "vbdsqn_target": "#17becf"}
CURVE_GRID = 201
CURVE_REPS = 2_000


# ---------------------------------------------------------------------------------
# Which runs are compared.


def uses_tau(algorithm: str) -> bool:
    return ALGORITHMS[algorithm].uses_tau if algorithm in ALGORITHMS else False


def algorithm_label(algorithm: str) -> str:
    return ALGORITHMS[algorithm].label if algorithm in ALGORITHMS else algorithm


def _algorithms(config: Config, table: pd.DataFrame) -> list[str]:
    """Algorithms present in `table`, in the config's order."""
    present = set(table["algorithm"]) if len(table) else set()
    order = [a for a in config.algorithms if a in present]
    return order + sorted(present - set(order))


def main_point(config: Config) -> tuple:
    """The grid point a report of one run directory shows: per grid key the config's
    own value where the grid has it, else the grid's first value (() without a grid)."""
    return tuple((key, getattr(config, key) if getattr(config, key) in values else values[0])
                 for key, values in config.grid)


def at_point(table: pd.DataFrame, point: tuple) -> pd.DataFrame:
    """The rows of `table` (with one column per grid key) at the grid point `point`."""
    keep = np.ones(len(table), bool)
    for key, value in point:
        keep &= np.isclose(table[key].to_numpy(dtype=float), float(value), rtol=1e-12, atol=0.0)
    return table[keep]


def main_runs(config: Config, table: pd.DataFrame) -> pd.DataFrame:
    """Rows of τ-free algorithms, and of τ-using ones at τ = config.tau only; with a
    grid, at its main point (`main_point`) only."""
    if not len(table):
        return table
    uses = table["algorithm"].map(uses_tau).astype(bool)
    at_tau = np.isclose(table["tau"].to_numpy(dtype=float), float(config.tau))
    return at_point(table[~uses | at_tau], main_point(config))


def legend(config: Config, algorithm: str) -> str:
    return f"{algorithm_label(algorithm)} (τ = {config.tau:g})" if uses_tau(algorithm) else algorithm_label(algorithm)


def _tau_values(config: Config, table: pd.DataFrame) -> list[float]:
    rows = table[table["algorithm"].map(uses_tau).astype(bool)] if len(table) else table
    present = set(np.round(rows["tau"].dropna().astype(float), 12)) if len(rows) else set()
    return [t for t in config.taus if round(t, 12) in present]


def schedules(evaluations: pd.DataFrame) -> list[str]:
    """The evaluation schedules present, in the order the statistics prefer them
    (`evaluation.SCHEDULES`: the paper's episode schedule first, then the step
    schedule, then the final one)."""
    return [s for s in evaluation.names() if (evaluations["schedule"] == s).any()]


def band_text(ci: str) -> str:
    return "mean ± 1 std across seeds" if ci == "std" else "mean and 95% bootstrap CI across seeds"


# ---------------------------------------------------------------------------------


class Context:
    """What every figure and table of one report reads: the run's tables and
    config, the evaluation schedule the statistics use, the algorithms and τ values
    present, the after-convergence scores, and the notes collected on the way."""

    def __init__(self, tables: RunTables, ci: str, window: float, random_episodes: int, reps: int,
                 out: Path | None = None):
        # A grid's report is of one point (`main_point`): its runs, and the config with
        # that point's values (`report.sensitivity` covers the whole grid).
        self.grid_config = tables.config
        self.point = main_point(tables.config)
        if self.point:
            tables = dataclasses.replace(
                tables, config=tables.config.replace(grid=(), **dict(self.point)),
                **{name: at_point(getattr(tables, name), self.point) for name in ("evaluations", "episodes", "diagnostics")})
        self.t = tables
        self.c = tables.config
        self.ci = ci
        self.window = window
        self.random_episodes = random_episodes
        self.reps = reps
        self.notes: list[str] = []
        self.dir = tables.run_dir  # what is read
        self.out = Path(out) if out is not None else self.dir  # where the report is written
        for sub in (FIGURES, TABLES):
            make_dirs(self.out / sub)
        self.paper_env = paper.paper_env(self.c.env)
        self.paper_figs = paper.FIGURES.get(self.paper_env or "", {})
        ev = tables.evaluations
        self.schedules = schedules(ev)
        self.schedule = self.schedules[0] if self.schedules else None
        self.ev = ev[ev["schedule"] == self.schedule] if self.schedule else ev.iloc[:0]
        self.algorithms = _algorithms(self.c, tables.evaluations)
        # The comparison is the config's: `tested` against `baselines` (Table 3, the
        # probability of improvement); the τ figure and table are of `tested` when it
        # uses τ. τ-using algorithms get the β panel.
        self.tau_algorithms = [a for a in self.algorithms if uses_tau(a)]
        self.tested = self.c.tested if self.c.tested in self.algorithms else None
        self.baselines = [a for a in self.c.baselines if a in self.algorithms]
        self.taus = _tau_values(self.c, self.ev)
        self.scores = stats.after_convergence(self.ev, window) if len(self.ev) else None

    def rng(self) -> np.random.Generator:
        """A fresh generator per use, so each number is reproducible on its own."""
        return np.random.default_rng(self.c.seed)

    def fig_ref(self, kind: str) -> str:
        n = self.paper_figs.get(kind)
        return f" (cf. paper Fig. {n})" if n else ""
