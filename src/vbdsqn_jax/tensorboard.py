"""Live TensorBoard curves of a sweep, written on the host after every chunk.

    tensorboard --logdir RUN_DIR/tensorboard

`RUN_DIR/tensorboard/` holds one TensorBoard run per run of the sweep (named
`vbdsqn_tau5_seed3`, with the grid point when there is one) and one per configuration
(`mean/vbdsqn_tau5`): the mean and spread over its seeds. The x axis of a run's
curves is that run's env steps. Tags:

- `charts/episodic_return`, `charts/episodic_length` (every training episode, at the
  env step it ended), `charts/epsilon`, `charts/SPS` (per chunk);
- `losses/td_loss`, `losses/q_values`, `losses/beta` (β of VBDSQN's target and the
  other τ-using algorithms), the chunk's means over its updates;
- `eval/<schedule>/return` and `eval/<schedule>/return_std`: the paper's evaluation
  protocol (the greedy policy's mean return over the evaluation episodes), at each
  evaluation point;
- `status/diverged` = 1 where the divergence check flags the run;
- the run's hyperparameters (algorithm, τ, seed, grid values) in the HParams view,
  grouped by configuration so that all seeds of one sit together, with the score after
  convergence (the paper's Table 2 number) as the metric once the run ends.

The configuration runs have `eval_over_seeds/return_mean|lower|upper` (mean ± std over
seeds at each evaluation point, x = the training episode of the point, which the seeds
share under the paper's every-100-episodes schedule; env steps under the step
schedule), drawn as one band per configuration in the Custom Scalars view.

Everything is written from the same records the parquet tables are made of, never from
inside the compiled program (a callback's effects may be dropped or repeated). Each
sitting of a sweep appends to its own event file per run; the sizes of all files after
every chunk are kept in `sizes.json` (written before the chunk's checkpoint), so a
`--resume` first cuts every file back to its size at the checkpoint it resumes from
and then continues: the curves hold every point once, as an uninterrupted run's do.
Each resumed sitting's files start with TensorBoard's restart marker just past the
resumed step, so a TensorBoard that is watching drops what it had read past that step. Where
`sizes.json` has no entry for the checkpoint (a run directory from before this
existed), the curves are rebuilt from the records, without the SPS of earlier sittings.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import struct
import time
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pandas as pd
from tensorboardX.proto import api_pb2, event_pb2, plugin_hparams_pb2, summary_pb2
from tensorboardX.record_writer import masked_crc32c
from tensorboardX.summary import custom_scalars, scalar

from vbdsqn_jax import divergence, stats
from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.files import WriteError, atomic_write, read_json
from vbdsqn_jax.results import Records, Results
from vbdsqn_jax.runs import RunSpec

DIR = "tensorboard"
MEAN = "mean"
SIZES = "sizes.json"
SCORE_TAG = "hparams/score_after_convergence"
DIVERGED_TAG = "status/diverged"
_FILE = re.compile(r"^events\.out\.tfevents\.(\d{4})\.vbdsqn$")
_PLUGIN = "hparams"


def event_file(sitting: int) -> str:
    return f"events.out.tfevents.{sitting:04d}.vbdsqn"


def _number(value: float) -> str:
    return f"{value:g}".replace("+", "")


def config_name(spec: RunSpec) -> str:
    """The configuration a run belongs to: algorithm, τ and grid point, no seed."""
    parts = [spec.algorithm]
    if spec.tau is not None:
        parts.append(f"tau{_number(spec.tau)}")
    parts += [f"{key}{_number(float(value))}" for key, value in spec.point]
    return "_".join(parts)


def run_name(spec: RunSpec) -> str:
    """A run's TensorBoard run: its configuration and seed."""
    return f"{config_name(spec)}_seed{spec.seed}"


def records_key(records: Records) -> str:
    """What identifies a chunk boundary of a sweep: how many rows each table holds."""
    return ":".join(str(len(records[t]["run"])) for t in ("evaluations", "episodes", "updates"))


class _EventFile:
    """One append-only TensorBoard event file (TFRecord framing of `Event` protos)."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = open(path, "ab")
        if self._file.tell() == 0:
            self.write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))

    def write(self, event: event_pb2.Event) -> None:
        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))
        self._file.write(header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data)))

    def scalars(self, step: int, values: dict[str, float], wall_time: float) -> None:
        summary = summary_pb2.Summary(value=[v for tag, x in values.items() for v in scalar(tag, float(x)).value])
        self.write(event_pb2.Event(wall_time=wall_time, step=int(step), summary=summary))

    def summary(self, summary: summary_pb2.Summary, step: int = 0) -> None:
        self.write(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def flush(self) -> int:
        self._file.flush()
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


def _hparams_summary(tag: str, data: plugin_hparams_pb2.HParamsPluginData) -> summary_pb2.Summary:
    meta = summary_pb2.SummaryMetadata(plugin_data=summary_pb2.SummaryMetadata.PluginData(
        plugin_name=_PLUGIN, content=data.SerializeToString()))
    return summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag, metadata=meta)])


def run_hparams(config: Config, spec: RunSpec) -> dict:
    """The hyperparameters a run shows in TensorBoard's HParams view."""
    out = {"algorithm": spec.algorithm, "tau": float("nan") if spec.tau is None else float(spec.tau),
           "seed": float(spec.seed), "env": config.env}
    out.update({key: float(value) for key, value in spec.point})
    return out


def _session_start(config: Config, spec: RunSpec) -> summary_pb2.Summary:
    info = plugin_hparams_pb2.SessionStartInfo(group_name=config_name(spec), start_time_secs=time.time())
    for key, value in run_hparams(config, spec).items():
        if isinstance(value, str):
            info.hparams[key].string_value = value
        elif math.isnan(value):
            info.hparams[key].string_value = "-"  # an algorithm without τ
        else:
            info.hparams[key].number_value = value
    return _hparams_summary("_hparams_/session_start_info", plugin_hparams_pb2.HParamsPluginData(session_start_info=info))


def _experiment(config: Config, runs: Sequence[RunSpec]) -> summary_pb2.Summary:
    keys = list(run_hparams(config, runs[0]))
    infos = [api_pb2.HParamInfo(name=k, type=api_pb2.DATA_TYPE_STRING if k in ("algorithm", "env", "tau")
                                else api_pb2.DATA_TYPE_FLOAT64) for k in keys]
    metrics = [api_pb2.MetricInfo(name=api_pb2.MetricName(tag=SCORE_TAG), display_name="score after convergence")]
    experiment = api_pb2.Experiment(name=config.name, hparam_infos=infos, metric_infos=metrics)
    return _hparams_summary("_hparams_/experiment", plugin_hparams_pb2.HParamsPluginData(experiment=experiment))


def _session_end() -> summary_pb2.Summary:
    info = plugin_hparams_pb2.SessionEndInfo(status=api_pb2.STATUS_SUCCESS, end_time_secs=time.time())
    return _hparams_summary("_hparams_/session_end_info", plugin_hparams_pb2.HParamsPluginData(session_end_info=info))


def _layout(schedules: Sequence[str]) -> summary_pb2.Summary:
    charts = {f"evaluation return, mean ± std over seeds ({s})": [
        "Margin", [f"eval_over_seeds/{s}/return_mean", f"eval_over_seeds/{s}/return_lower", f"eval_over_seeds/{s}/return_upper"]]
        for s in schedules}
    return custom_scalars({"vbdsqn-jax": charts})


class Curves:
    """The sweep's TensorBoard event files (`RUN_DIR/tensorboard`), appended chunk by
    chunk from `Results` (the records so far). Process 0 of a distributed sweep writes
    them, as it writes every other result file."""

    def __init__(self, run_dir: Path, config: Config, runs: Sequence[RunSpec], eps: dict[str, np.ndarray],
                 results: Results | None = None, env_steps: np.ndarray | None = None):
        """eps: the runs' ε schedule, {"eps_start", "eps_end", "eps_decay_steps"} [run].
        results, env_steps: a resumed sweep's records and its runs' env steps [run] at
        the checkpoint (None for a new sweep)."""
        self._setup(run_dir, config, runs, eps)
        if results is None:
            if self.root.exists():
                shutil.rmtree(self.root)  # --force over an old run directory
            self.sitting = 0
            self._start()
            return
        self._sizes = self._read_sizes()
        resumed_from = self._cut_back(self._sizes.get(records_key(results.records)))
        steps = np.zeros(len(self.runs), int) if env_steps is None else np.asarray(env_steps)
        self._previous_step = {spec.index: int(steps[spec.index]) for spec in self.runs}
        if resumed_from is None:  # rebuilt from the records: every point but earlier sittings' SPS
            self._sizes = {}
            self.sitting = 0
            self._start()
            tables = tables_of(results)
            self._write_rows(tables, results.default_schedule, None, time.time())
            self._evals = tables["evaluations"]
            self._seen = row_counts(results.records)
            self._save_sizes(results.records)
            return
        self.sitting = resumed_from
        self._mark_written(tables_of(results))
        self._seen = row_counts(results.records)
        self._layout_written = True
        for spec in self.runs:  # a watching TensorBoard drops what it read past the resumed step
            self._restart(run_name(spec), self._previous_step[spec.index] + 1)

    def _setup(self, run_dir: Path, config: Config, runs: Sequence[RunSpec], eps: dict[str, np.ndarray]) -> None:
        self.root = Path(run_dir) / DIR
        self.config, self.runs = config, tuple(runs)
        self._names = [run_name(spec) for spec in self.runs]
        self._eps = {k: np.asarray(v, dtype=np.float64) for k, v in eps.items()}
        self._files: dict[str, _EventFile] = {}
        self._means_written: dict[tuple, int] = {}
        self._flagged: set[int] = set()
        self._previous_step: dict[int, int] = {}  # run -> env step at the last chunk end (for SPS)
        self._layout_written = False
        self._sizes: dict[str, dict] = {}
        self._seen = row_counts(Records())  # records rows already written
        self._evals = pd.DataFrame()  # every evaluation so far, for the configuration means

    def _start(self) -> None:
        self._file(None).summary(_experiment(self.config, self.runs))
        for spec in self.runs:
            self._file(run_name(spec)).summary(_session_start(self.config, spec))

    # -- files -------------------------------------------------------------------

    def _file(self, name: str | None) -> _EventFile:
        key = name or ""
        if key not in self._files:
            self._files[key] = _EventFile(self.root / key / event_file(self.sitting))
        return self._files[key]

    def _restart(self, name: str, step: int) -> None:
        self._file(name).write(event_pb2.Event(wall_time=time.time(), step=int(step),
                                               session_log=event_pb2.SessionLog(status=event_pb2.SessionLog.START)))

    def _read_sizes(self) -> dict:
        return read_json(self.root / SIZES)

    def _cut_back(self, sizes: dict | None) -> int | None:
        """Cuts every event file back to its size at the checkpoint the sweep resumes
        from and returns the next sitting's number; None (and nothing cut) where those
        sizes are not known or a file is shorter than they say."""
        files = sorted(self.root.rglob("events.out.tfevents.*")) if self.root.exists() else []
        if sizes is None or not all((self.root / rel).is_file() and (self.root / rel).stat().st_size >= size
                                    for rel, size in sizes.items()):
            if self.root.exists():
                shutil.rmtree(self.root)
            return None
        for f in files:
            rel = f.relative_to(self.root).as_posix()
            if rel not in sizes:
                f.unlink()
            elif f.stat().st_size > sizes[rel]:
                with open(f, "r+b") as handle:
                    handle.truncate(sizes[rel])
        numbers = [int(m.group(1)) for f in files if (m := _FILE.match(f.name))]
        return max(numbers, default=-1) + 1

    def _save_sizes(self, key: str | Records) -> None:
        """Records the size of every event file at this chunk boundary (before the
        chunk's checkpoint is written), keeping the entries of earlier boundaries too."""
        sizes = {f.relative_to(self.root).as_posix(): f.stat().st_size for f in sorted(self.root.rglob("events.out.tfevents.*"))}
        for f in self._files.values():
            sizes[f.path.relative_to(self.root).as_posix()] = f.flush()
        self._sizes[key if isinstance(key, str) else records_key(key)] = sizes
        self._sizes = dict(list(self._sizes.items())[-4:])  # the checkpoint's, its previous one's, and newer
        atomic_write(self.root / SIZES, lambda tmp: tmp.write_text(json.dumps(self._sizes)))

    # -- what has been written ---------------------------------------------------

    def _mark_written(self, tables: dict[str, pd.DataFrame]) -> None:
        self._means_written = {key: len(points) for key, points in self._mean_points(tables["evaluations"]).items()}
        self._flagged = {int(r) for r in divergence.diverged(tables["updates"], self.config)["run"]}
        self._evals = tables["evaluations"]

    # -- writing -----------------------------------------------------------------

    def add_chunk(self, results: Results, seconds: float) -> None:
        """Appends what the last chunk added to `results` (the records after it; the
        chunk took `seconds` of wall time) and records the files' sizes for a resume."""
        new, self._seen = rows_since(results, self._seen)  # a chunk's writes cost its rows, not the sweep's
        self.add_tables(new, results.default_schedule, records_key(results.records), seconds)

    def add_tables(self, new: dict[str, pd.DataFrame], default_schedule: str, key: str, seconds: float | None) -> None:
        """`add_chunk` from the tables of the chunk's new rows (`tables_of`); `key` names
        the chunk boundary (`records_key`)."""
        try:
            self._write_rows(new, default_schedule, seconds, time.time(), fresh=True)
            self._save_sizes(key)
        except WriteError:
            raise
        except OSError as err:  # a full disk, a quota: the sweep's one sentence, exit 74
            raise WriteError.of(self.root, err) from None

    def _write_rows(self, tables: dict[str, pd.DataFrame], default_schedule: str, seconds: float | None, now: float,
                    means: bool = True, fresh: bool = False) -> None:
        """Writes every row of the tables (all rows of a rebuild, or a chunk's new rows:
        fresh) and the configuration means they complete."""
        for run, step, values in points(tables, self.runs, self._eps, self._previous_step, seconds):
            self._file(self._names[run]).scalars(step, values, now)
        for run, step in newly_diverged(tables["updates"], self.config, self._flagged):
            self._file(self._names[run]).scalars(step, {DIVERGED_TAG: 1.0}, now)
        if means:
            if fresh:
                parts = [f for f in (self._evals, tables["evaluations"]) if len(f)]
                self._evals = pd.concat(parts, ignore_index=True) if len(parts) > 1 else (parts[0] if parts else self._evals)
            self._write_means(self._evals if fresh else tables["evaluations"], default_schedule, now)

    def _mean_points(self, ev: pd.DataFrame) -> dict[tuple, list]:
        """Per (configuration, schedule): the evaluation points every seed has reached,
        as (x, mean, std) over seeds, from the evaluations table `ev`."""
        out: dict[tuple, list] = {}
        if not len(ev):
            return out
        configs = {spec.index: config_name(spec) for spec in self.runs}
        seeds = pd.Series(configs).value_counts()
        run, schedule_of, step, episode = (ev[c].to_numpy() for c in ("run", "schedule", "env_step", "episode"))
        returns = ev["eval_return"].to_numpy().astype(float)
        config_of = np.array([configs[r] for r in run])
        for name, schedule in dict.fromkeys(zip(config_of, schedule_of)):
            rows = np.flatnonzero((config_of == name) & (schedule_of == schedule))
            rows = rows[np.lexsort((step[rows], run[rows]))]  # each run's points in env-step order
            ids, starts, counts = np.unique(run[rows], return_index=True, return_counts=True)
            if len(ids) < seeds[name]:
                out[(name, schedule)] = []
                continue
            # [point, run], one contiguous row per point: the i-th point of every seed
            # in run order, added in the order it always has been.
            take = rows[(starts[:, None] + np.arange(counts.min())).T]
            xs = episode if schedule == "episode" else step
            out[(name, schedule)] = [(int(np.round(np.mean(x))), float(v.mean()), float(v.std()))
                                     for x, v in zip(np.ascontiguousarray(xs[take]), np.ascontiguousarray(returns[take]))]
        return out

    def _write_means(self, ev: pd.DataFrame, default_schedule: str, now: float) -> None:
        means = self._mean_points(ev)
        for (name, schedule), points in means.items():
            done = self._means_written.get((name, schedule), 0)
            if len(points) <= done:
                continue
            out = self._file(f"{MEAN}/{name}")
            for x, mean, std in points[done:]:
                tag = f"eval_over_seeds/{schedule}/return"
                out.scalars(x, {f"{tag}_mean": mean, f"{tag}_lower": mean - std, f"{tag}_upper": mean + std}, now)
            self._means_written[(name, schedule)] = len(points)
        if not self._layout_written:
            self._file(None).summary(_layout(sorted({s for _, s in means} or {default_schedule})))
            self._layout_written = True

    def finish(self, results: Results) -> None:
        """The sweep's end: every run's score after convergence as its HParams metric."""
        try:
            self._finish(tables_of(results), results.default_schedule)
            self._save_sizes(results.records)
        except WriteError:
            raise
        except OSError as err:
            raise WriteError.of(self.root, err) from None

    def _finish(self, tables: dict[str, pd.DataFrame], default_schedule: str) -> None:
        for run, (step, score) in final_scores(tables, default_schedule).items():
            out = self._file(self._names[run])
            out.scalars(step, {SCORE_TAG: score}, time.time())
            out.summary(_session_end(), step)
        for f in self._files.values():
            f.flush()

    @classmethod
    def write_finished(cls, run_dir: Path, config: Config, runs: Sequence[RunSpec], eps: dict[str, np.ndarray],
                       tables: dict[str, pd.DataFrame], default_schedule: str, copy_from: Sequence[Path] = ()) -> None:
        """The curves of a finished run directory written whole from its tables
        (`merge`): each run's own curves are copied from the first of `copy_from` (the
        shards' run directories) that has them, with their SPS; the others are written
        from the tables; the configuration means and HParams from the joined tables."""
        self = cls.__new__(cls)
        self._setup(run_dir, config, runs, eps)
        if self.root.exists():
            shutil.rmtree(self.root)
        self.sitting = 0
        copied = set()
        for shard in copy_from:
            for spec in self.runs:
                source = Path(shard) / DIR / run_name(spec)
                if spec.index not in copied and source.is_dir():
                    shutil.copytree(source, self.root / run_name(spec))
                    copied.add(spec.index)
        self._file(None).summary(_experiment(config, self.runs))
        for spec in self.runs:
            if spec.index not in copied:
                self._file(run_name(spec)).summary(_session_start(config, spec))
        own = {name: frame[~frame["run"].isin(copied)] if len(frame) else frame for name, frame in tables.items()}
        self._write_rows(own, default_schedule, None, time.time(), means=False)
        self._write_means(tables["evaluations"], default_schedule, time.time())
        self._finish(own, default_schedule)
        self.close()

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}


def rows_since(results: Results, seen: dict[str, int]) -> tuple[dict[str, pd.DataFrame], dict[str, int]]:
    """The tables (`tables_of`) of the records rows after the first `seen[table]` of
    each table, and the new counts: what the last chunk added."""
    records = results.records
    new = Records()
    for table, columns in new.tables.items():
        for column in columns:
            columns[column] = records[table][column][seen[table]:]
    return tables_of(Results(results.config, results.runs, new)), row_counts(records)


def row_counts(records: Records) -> dict[str, int]:
    """How many rows each records table holds."""
    return {table: len(columns["run"]) for table, columns in records.tables.items()}


def newly_diverged(updates: pd.DataFrame, config: Config, flagged: set[int]) -> list[tuple[int, int]]:
    """(run, env step) of each run the divergence check flags in `updates` that is not
    in `flagged` yet, which this adds them to."""
    out = []
    for row in divergence.diverged(updates, config).itertuples():
        if int(row.run) not in flagged:
            flagged.add(int(row.run))
            out.append((int(row.run), int(row.env_step)))
    return out


def final_scores(tables: dict[str, pd.DataFrame], default_schedule: str) -> dict[int, tuple[int, float]]:
    """Each run's score after convergence (the paper's Table 2 number, on the
    `default_schedule` evaluations) with its last env step: {run: (env step, score)}."""
    ev = tables["evaluations"]
    ev = ev[ev["schedule"] == default_schedule] if len(ev) else ev
    if not len(ev):
        return {}
    last = tables["updates"].groupby("run")["env_step"].max().to_dict() if len(tables["updates"]) else {}
    return {int(row.run): (int(last.get(int(row.run), 0)), float(row.score)) for row in stats.after_convergence(ev).itertuples()}


def points(tables: dict[str, pd.DataFrame], runs: Sequence[RunSpec], eps: dict[str, np.ndarray],
           previous_step: dict[int, int], seconds: float | None) -> Iterator[tuple[int, int, dict[str, float]]]:
    """Every row of the tables as (run, env step, {tag: value}): the per-run scalars of
    the curves (TensorBoard's and W&B's). Evaluations, then episodes, then the chunk's
    update means with ε and, given the chunk's `seconds`, SPS since each run's env step
    in `previous_step` (which this updates to the chunk's last step)."""
    ev = tables["evaluations"]
    if len(ev):
        for row in ev.itertuples():
            yield int(row.run), int(row.env_step), {f"eval/{row.schedule}/return": row.eval_return,
                                                    f"eval/{row.schedule}/return_std": row.eval_std}
    episodes = tables["episodes"]
    if len(episodes):
        for run, end_step, ret, length in zip(episodes["run"], episodes["end_step"], episodes["return"], episodes["length"]):
            yield int(run), int(end_step), {"charts/episodic_return": ret, "charts/episodic_length": length}
    updates = tables["updates"]
    if not len(updates):
        return
    e = eps
    for run, rows in updates.groupby("run", sort=False):
        run = int(run)
        uses_tau = ALGORITHMS[runs[run].algorithm].uses_tau
        steps = rows["env_step"].to_numpy()
        frac = np.clip(steps / e["eps_decay_steps"][run], 0.0, 1.0)
        epsilon = e["eps_start"][run] + frac * (e["eps_end"][run] - e["eps_start"][run])
        columns = [("charts/epsilon", epsilon), ("losses/td_loss", rows["loss"].to_numpy()),
                   ("losses/q_values", rows["q"].to_numpy())] + ([("losses/beta", rows["beta"].to_numpy())] if uses_tau else [])
        for i, step in enumerate(steps.tolist()):
            yield run, step, {tag: column[i] for tag, column in columns}
        last = int(steps[-1])
        if seconds and last - previous_step.get(run, 0) > 0:
            yield run, last, {"charts/SPS": (last - previous_step.get(run, 0)) / seconds}
        previous_step[run] = last


def event_bytes(tags: Sequence[str], step: int = 1_000_000) -> int:
    """What one event of scalars `tags` takes in an event file (framing included): the
    disk estimate of `--dry-run`."""
    summary = summary_pb2.Summary(value=[v for tag in tags for v in scalar(tag, 1.0).value])
    return len(event_pb2.Event(wall_time=time.time(), step=step, summary=summary).SerializeToString()) + 16


EPISODE_TAGS = ("charts/episodic_return", "charts/episodic_length")
EVALUATION_TAGS = ("eval/episode/return", "eval/episode/return_std")
CHUNK_TAGS = ("charts/epsilon", "losses/td_loss", "losses/q_values", "losses/beta")


def tables_of(results: Results) -> dict[str, pd.DataFrame]:
    """The three tables the curves are written from, as the run directory stores them."""
    return {"evaluations": results.evaluations(), "episodes": results.episodes(), "updates": results.diagnostics()}


def eps_schedule(config: Config, runs: Sequence[RunSpec]) -> dict[str, np.ndarray]:
    """The runs' ε schedules as host arrays [run] (made from the config: an experiment's
    own HParams may be spread over other processes' devices)."""
    from vbdsqn_jax.runs import make_hparams

    hparams = make_hparams(config, tuple(runs))
    return {k: np.asarray(getattr(hparams, k)) for k in ("eps_start", "eps_end", "eps_decay_steps")}
