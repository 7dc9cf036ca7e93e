"""The run directory: the one place that knows its files, their formats and who may
write them.

A run directory holds

    config.yaml            the resolved config (`Config.to_dict()`), headed by the CPU
                           kind and the code it was started with
    evaluations.parquet    `Results.evaluations()`; `eval_returns` is a list column
    episodes.parquet       `Results.episodes()`
    diagnostics.parquet    `Results.diagnostics()`
    policies.npz           the final Q-network of every run
    status.json            progress, wall time, the CPU kinds and code versions
    checkpoint.npz         the full training state (while training; with several
                           processes one `checkpoint.p{i}.npz` each)
    .lock                  the OS lock of the sweep writing it (`.lock.p{i}`)

and, once `vbdsqn_jax.report` has read it, `report.md`, `figures/`, `tables/` and
`random_policy.json` (the cached random-policy baseline); a report of a sweep that
has not finished goes to `partial/` (from the checkpoint's records), which the
sweep removes when it writes its results.

`RunDir` is the directory as an object: its paths, its lock, its status, its tables,
its policies and its checkpoint, for the process of a `Layout` that writes it. Every
file goes through `files.atomic_write`, so a crash mid-write leaves the previous one
intact.
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import json
import os
import shutil
import subprocess
import zipfile
from importlib import metadata
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import yaml
from flax import traverse_util

from vbdsqn_jax import checkpoint, evaluation, runs
from vbdsqn_jax import config as config_lib
from vbdsqn_jax.config import Config, ConfigError
from vbdsqn_jax.devices import cpu_kind
from vbdsqn_jax.files import atomic_savez, atomic_write, npz_problem, parquet_problem, read_json

if TYPE_CHECKING:
    from vbdsqn_jax.results import Records

CONFIG = "config.yaml"
EVALUATIONS = "evaluations.parquet"
EPISODES = "episodes.parquet"
DIAGNOSTICS = "diagnostics.parquet"
TABLE_FILES = (EVALUATIONS, EPISODES, DIAGNOSTICS)
POLICIES = "policies.npz"  # the final Q-network of every run (numpy), for re-scoring
# Written while training (the sweep):
CHECKPOINT = "checkpoint.npz"  # the full state; with several processes checkpoint.p{i}.npz
STATUS = "status.json"  # progress, wall time, CPU kinds
LOCK = ".lock"  # the OS lock of the sweep writing the directory
# Written by the report and the re-scorer:
REPORT = "report.md"
FIGURES = "figures"
TABLES = "tables"
RANDOM_CACHE = "random_policy.json"  # the measured random-policy baseline
RESCORED = "rescored.csv"  # `python -m vbdsqn_jax.evaluate`
PARTIAL = "partial"  # the report of a sweep that has not finished (removed when it has)

RUN_COLUMNS = list(runs.RUN_COLUMNS)
COLUMNS = {
    EVALUATIONS: [*RUN_COLUMNS, *evaluation.COLUMNS],
    EPISODES: [*RUN_COLUMNS, "episode", "return", "length", "end_step"],
    DIAGNOSTICS: [*RUN_COLUMNS, "env_step", "updates", "loss", "beta", "q"],
}


class RunDirError(ValueError):
    """A run directory cannot be read, created or locked; the message is one sentence
    naming the path."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which process this is and the run-directory files it owns: a single process
    owns checkpoint.npz and .lock, process i of several checkpoint.p{i}.npz and
    .lock.p{i}; process 0 writes everything else."""

    index: int = 0
    count: int = 1

    def _name(self, name: str) -> str:
        if self.count == 1:
            return name
        stem, dot, ext = name.partition(".") if not name.startswith(".") else (name, "", "")
        return f"{stem}.p{self.index}{dot}{ext}"

    @property
    def checkpoint(self) -> str:
        return self._name(CHECKPOINT)

    @property
    def lock(self) -> str:
        return self._name(LOCK)

    @property
    def writes_results(self) -> bool:
        """Whether this process writes the shared files (config, tables, status)."""
        return self.index == 0


SINGLE = Layout()


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The code that trains: "vbdsqn-jax 0.1.0, git 04729a3" (with ", local changes"
    when the checkout differs from that commit), or the version alone outside a git
    checkout."""
    try:
        version = metadata.version("vbdsqn-jax")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        version = "unknown version"
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            p = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return p.stdout.strip() if p.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    commit = git("rev-parse", "--short", "HEAD") if top and Path(top).resolve() == here.parent.parent else None
    if not commit:  # not this project's own checkout (an installed copy inside another repository, say)
        return f"vbdsqn-jax {version}"
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", str(here.parent.parent / "src"))
    return f"vbdsqn-jax {version}, git {commit}" + (", local changes" if dirty else "")


@dataclasses.dataclass(frozen=True)
class RunTables:
    """What a run directory holds: the config and the three tidy tables."""

    run_dir: Path
    config: Config
    evaluations: pd.DataFrame
    episodes: pd.DataFrame
    diagnostics: pd.DataFrame
    # For tables read from the checkpoint of a sweep that has not finished
    # (`RunDir.tables(partial=True)`): how far it is; None for a finished run.
    partial: "Partial | None" = None


@dataclasses.dataclass(frozen=True)
class Partial:
    """How far an unfinished sweep's checkpoint is."""

    env_step: int  # of the run furthest behind
    episodes: int  # training episodes of the run furthest behind
    checkpoint: Path
    training: bool  # a live sweep holds the directory's lock


def _to_arrow_ready(frame: pd.DataFrame) -> pd.DataFrame:
    frame = frame.copy()
    if "eval_returns" in frame:
        frame["eval_returns"] = [np.asarray(v, dtype=float).tolist() for v in frame["eval_returns"]]
    return frame


def _header(text: str) -> str:
    """The leading comment lines of a config.yaml's text."""
    lines = text.splitlines(keepends=True)
    return "".join(lines[: next((i for i, ln in enumerate(lines) if not ln.startswith("#")), len(lines))])


def _flock(handle: IO) -> bool:
    """Takes an exclusive OS lock on `handle` without waiting; False if another holds it."""
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


@dataclasses.dataclass(frozen=True)
class RunDir:
    """The run directory at `path`, as the process of `layout` sees it.

        run_dir = RunDir("runs/cartpole-20261221-101500")
        run_dir.tables()        # RunTables: the config and the three tables
        run_dir.status()        # status.json as a dict
        run_dir.policies()      # the final networks, leaves [run, ...]

    A sweep creates (`create`) or locks (`lock`) it, writes its config, checkpoints
    and status while training, and its tables and policies at the end; `merge`,
    `report` and `evaluate` read it. Only this class knows the file names.
    """

    path: Path
    layout: Layout = SINGLE

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    @property
    def checkpoint_file(self) -> Path:
        """This process's checkpoint."""
        return self.path / self.layout.checkpoint

    def is_run_dir(self) -> bool:
        return (self.path / CONFIG).is_file()

    # -- the lock -----------------------------------------------------------------

    def lock(self) -> IO:
        """An exclusive OS lock on the directory (with several processes, on this
        process's part of it) for as long as the returned handle is open; the OS
        releases it when the process ends, even by kill -9."""
        handle = open(self.path / self.layout.lock, "a+")
        if not _flock(handle):
            handle.seek(0)
            owner = handle.read().strip() or "unknown"
            handle.close()
            raise RunDirError(f"{self.path} is in use by another sweep (pid {owner}); wait for it to end or stop it first")
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return handle

    def in_use(self) -> bool:
        """Whether a live process holds one of the directory's locks (`.lock`,
        `.lock.p{i}`); a lock file a finished sweep left behind is free."""
        for path in self.path.glob(LOCK + "*"):
            with open(path, "a+") as handle:
                if not _flock(handle):
                    return True
                fcntl.flock(handle, fcntl.LOCK_UN)
        return False

    def create(self, force: bool) -> IO:
        """Creates (or, with force, empties) the directory and locks it; returns the
        lock. On failure, one sentence and nothing left behind."""
        path = self.path
        if path.exists() and not path.is_dir():
            raise RunDirError(f"--out {path} is a file, not a directory; give a directory path")
        if path.is_dir() and any(not p.name.startswith(LOCK) for p in path.iterdir()):
            if not force:
                raise RunDirError(f"run directory {path} already exists; use --resume {path} to continue it or "
                                  "--force to overwrite it")
            lock = self.lock()  # never empty a directory another sweep is writing
            for p in path.iterdir():
                if not p.name.startswith(LOCK):
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            return lock
        missing = [d for d in (path, *path.parents) if not d.exists()]
        try:
            path.mkdir(parents=True, exist_ok=True)
            return self.lock()
        except OSError as err:
            for d in missing:  # innermost first
                try:
                    d.rmdir()
                except OSError:
                    pass
            raise RunDirError(f"cannot create run directory {path}: {err.strerror or err}") from None

    def check_layout(self) -> None:
        """A run trained by several processes resumes with as many, and one trained by
        one process resumes in one."""
        parts = self._process_checkpoints()
        if self.layout.count == 1 and parts:
            raise RunDirError(f"{self.path} was trained by {len(parts)} processes; resume it with --distributed on as many")
        if self.layout.count > 1 and (self.path / CHECKPOINT).is_file():
            raise RunDirError(f"{self.path} was trained by one process; resume it without --distributed")

    # -- config and status --------------------------------------------------------

    def config(self) -> Config:
        """The config in config.yaml."""
        if not self.is_run_dir():
            raise RunDirError(f"{self.path} is not a run directory: it has no {CONFIG}")
        path = self.path / CONFIG
        try:
            text = path.read_text()
            body = text[len(_header(text)):]
        except (OSError, UnicodeDecodeError):
            body = ""  # config_lib.load names what is wrong with it
        # write_config opens the document with `---` and closes it with `...`: a file cut
        # at a line boundary is still YAML, and would load with defaults for the rest.
        if body.startswith("---") and body.rstrip().splitlines()[-1] != "...":
            raise RunDirError(f"{path} lacks the `...` line that ends a run's config: it was cut short (a disk "
                              "that filled, a copy that stopped) or that line was edited away; restore it whole")
        try:
            return config_lib.load(path)
        except ConfigError as err:
            raise RunDirError(str(err)) from None

    def write_config(self, config: Config, header: str | None = None) -> None:
        """Writes config.yaml. header: comment lines to head it with; by default the
        ones it has (or, for a new file, the CPU kind and code that start the run)."""
        path = self.path / CONFIG
        if header is None:
            header = _header(path.read_text()) if path.is_file() else (
                f"# started on {cpu_kind()}: the same config and devices give the same bits on this CPU kind\n"
                f"# code: {code_version()}\n")
        text = header + yaml.safe_dump(config.to_dict(), sort_keys=False, explicit_start=True, explicit_end=True)
        atomic_write(path, lambda p: p.write_text(text))

    def status(self) -> dict:
        """status.json as a dict; {} when it is missing or unreadable."""
        return read_json(self.path / STATUS)

    def write_status(self, status: dict) -> None:
        atomic_write(self.path / STATUS, lambda p: p.write_text(json.dumps(status, indent=2) + "\n"))

    def record_progress(self, progress: dict) -> None:
        """Writes status.json: `progress` (how far the runs are, wall time), with every
        CPU kind and code version the run was trained with (a resume may land on
        another machine, or run newer code)."""
        before = self.status()
        self.write_status({**progress,
                           "cpus": list(dict.fromkeys([*before.get("cpus", []), cpu_kind()])),
                           "code": list(dict.fromkeys([*before.get("code", []), code_version()]))})

    # -- tables and policies ------------------------------------------------------

    def save_results(self, results) -> None:
        """Writes `results` (a `vbdsqn_jax.Results`): config.yaml and the three tables."""
        self.save_frames(results.config, {EVALUATIONS: results.evaluations(), EPISODES: results.episodes(),
                                          DIAGNOSTICS: results.diagnostics()})

    def save_frames(self, config: Config, frames: dict[str, pd.DataFrame], header: str | None = None) -> None:
        """Writes config.yaml (`write_config`) and the three tables (`frames`, keyed
        by file name, with the columns of COLUMNS), each atomically."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.write_config(config, header)
        for name in TABLE_FILES:
            frame = _to_arrow_ready(frames[name])
            atomic_write(self.path / name, lambda p, f=frame: f.to_parquet(p, index=False))

    def unfinished(self) -> bool:
        """Whether the sweep has not written its tables yet but has a checkpoint: it is
        training, or it was stopped."""
        return self.is_run_dir() and not any((self.path / name).is_file() for name in TABLE_FILES) and bool(
            self._checkpoints())

    def _process_checkpoints(self) -> list[str]:
        """The names of the processes' own checkpoints (`checkpoint.p{i}.npz`) of a
        distributed run, without their fallbacks and set-aside copies."""
        return sorted(p.name for p in self.path.glob("checkpoint.p*.npz")
                      if ".prev." not in p.name and ".corrupt." not in p.name)

    def _checkpoints(self) -> list[Path]:
        """Every process's checkpoints, newest first (each one's records hold every run)."""
        paths = [self.path / n for n in (CHECKPOINT, *self._process_checkpoints())]
        return [p for p in (*paths, *(checkpoint.previous(p) for p in paths)) if p.is_file()]

    def tables(self, partial: bool = False) -> "RunTables":
        """The config and the three tables. partial: a sweep that has not finished
        (`unfinished`) gives the tables of its newest readable checkpoint, with
        `RunTables.partial` saying how far it is.

        Raises:
          RunDirError: the directory is missing, is not a run directory, lacks a
            file, or a file cannot be read or lacks a column; one sentence naming
            the path.
        """
        if partial and self.unfinished():
            return self._checkpoint_tables()
        run_dir = self.path
        if not run_dir.exists():
            raise RunDirError(f"{run_dir}: no such directory.")
        if not run_dir.is_dir():
            raise RunDirError(f"{run_dir}: not a directory; give a run directory written by the sweep.")
        expected = ", ".join((CONFIG, *TABLE_FILES))
        if not self.is_run_dir():
            raise RunDirError(f"{run_dir} is not a run directory: it has no {CONFIG} (a run directory holds {expected}).")
        missing = [name for name in TABLE_FILES if not (run_dir / name).is_file()]
        if missing and len(missing) == len(TABLE_FILES) and self._checkpoints():
            raise RunDirError(f"{run_dir}: its sweep has not finished (it has a checkpoint but no {', '.join(TABLE_FILES)}); "
                              f"python -m vbdsqn_jax.report {run_dir} writes a partial report of what it has trained.")
        if missing:
            raise RunDirError(f"{run_dir}: missing {', '.join(missing)} (a run directory holds {expected}).")
        config = self.config()
        tables = {}
        for name in TABLE_FILES:
            path = run_dir / name
            try:
                frame = pd.read_parquet(path)
            except Exception as err:  # pyarrow raises several types for a damaged file
                raise RunDirError(f"{path} cannot be read as Parquet ({parquet_problem(err)}).") from None
            absent = [c for c in COLUMNS[name] if c not in frame.columns]
            if absent:
                raise RunDirError(f"{path} lacks the column(s) {', '.join(absent)}.")
            tables[name] = frame
        evaluations = tables[EVALUATIONS]
        evaluations["eval_returns"] = [np.asarray(v, dtype=float) for v in evaluations["eval_returns"]]
        return RunTables(run_dir, config, evaluations, tables[EPISODES], tables[DIAGNOSTICS])

    def _checkpoint_tables(self) -> "RunTables":
        from vbdsqn_jax.results import Results

        config = self.config()
        reasons = []
        for path in self._checkpoints():
            try:
                saved = checkpoint.records(path)
            except checkpoint.CheckpointError as err:
                reasons.append(str(err).rstrip("."))
                continue
            results = Results(config, runs.run_specs(config), saved.records)
            try:
                frames = (results.evaluations(), results.episodes(), results.diagnostics())
            except (IndexError, ValueError) as err:  # records of another config's runs
                reasons.append(f"{path}: its records do not fit {CONFIG} ({err})")
                continue
            episodes = frames[1].groupby("run").size()
            fewest = int(episodes.reindex(range(len(results.runs)), fill_value=0).min()) if len(results.runs) else 0
            return RunTables(self.path, config, *frames,
                             partial=Partial(saved.env_step, fewest, path, training=self.in_use()))
        raise RunDirError(f"{self.path}: its sweep has not finished and no checkpoint can be read ({'; '.join(reasons)}).")

    def save_policies(self, params: Any, name: str = POLICIES) -> Path:
        """Writes the runs' final Q-network parameters: a flax params pytree whose
        leaves have a leading [run] axis, one array per leaf named by its path
        ("params/Dense_0/kernel"), so any network's parameters round-trip."""
        path = self.path / name
        atomic_savez(path, {k: np.asarray(v) for k, v in traverse_util.flatten_dict(params, sep="/").items()})
        return path

    def policies(self, name: str = POLICIES) -> dict | None:
        """The params pytree `save_policies` wrote (leaves [run, ...]), or None when
        there is none. Files from before parameters were stored by path (entries
        "layer{i}/kernel") are read as the MLP's `Dense_{i}` layers they were."""
        path = self.path / name
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:  # cut short, overwritten
            raise RunDirError(f"{path}: cannot be read ({npz_problem(path, err)}).") from None
        if all(k.startswith("layer") for k in arrays):
            arrays = {"params/Dense_" + k.removeprefix("layer"): v for k, v in arrays.items()}
        return traverse_util.unflatten_dict(arrays, sep="/")

    # -- the checkpoint -----------------------------------------------------------

    def has_checkpoint(self) -> bool:
        """Whether this process has a checkpoint (or its fallback) to resume from."""
        return self.checkpoint_file.is_file() or checkpoint.previous(self.checkpoint_file).is_file()

    def save_checkpoint(self, state, records: "Records", config: Config, env_steps: np.ndarray) -> None:
        """Writes this process's checkpoint (`checkpoint.save`)."""
        checkpoint.save(self.checkpoint_file, state=state, records=records, config=config, env_steps=env_steps)

    def restore(self, experiment) -> checkpoint.Restored:
        """The state and records of this process's latest readable checkpoint for
        `experiment` (with several processes, the newest chunk all of them have)."""
        if self.layout.count > 1:
            return checkpoint.restore_common(self.checkpoint_file, experiment)
        return checkpoint.restore_latest(self.checkpoint_file, experiment)

    def trained_config(self) -> dict:
        """The config this process's checkpoint was written with ({} when none says)."""
        return checkpoint.trained_config(self.checkpoint_file)

    def drop_partial_report(self) -> None:
        """Removes the partial report (`partial/`) once the full one is written."""
        shutil.rmtree(self.path / PARTIAL, ignore_errors=True)

    def drop_fallback(self) -> None:
        """Removes the previous checkpoint, kept only as a fallback while training."""
        checkpoint.previous(self.checkpoint_file).unlink(missing_ok=True)
