"""The run directory: the one place that knows its file names and formats.

A run directory holds

    config.yaml            the resolved config (`Config.to_dict()`)
    evaluations.parquet    `Results.evaluations()`; `eval_returns` is a list column
    episodes.parquet       `Results.episodes()`
    diagnostics.parquet    `Results.diagnostics()`

and, once `vbdsqn_jax.report` has read it, `report.md`, `figures/`, `tables/` and
`random_policy.json` (the cached random-policy baseline).

`save_tables` writes each file to a temporary name and renames it, so a crash
mid-write leaves the previous file intact (the sweep calls it after every chunk).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import yaml
from flax import traverse_util

from vbdsqn_jax import config as config_lib
from vbdsqn_jax.config import Config, ConfigError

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

RUN_COLUMNS = ["run", "algorithm", "label", "tau", "seed"]
COLUMNS = {
    EVALUATIONS: [*RUN_COLUMNS, "schedule", "episode", "env_step", "eval_return", "eval_std", "eval_returns"],
    EPISODES: [*RUN_COLUMNS, "episode", "return", "length", "end_step"],
    DIAGNOSTICS: [*RUN_COLUMNS, "env_step", "updates", "loss", "beta", "q"],
}


class RunDirError(ValueError):
    """A run directory cannot be read; the message is one sentence naming the path."""


# sysexits.h's EX_IOERR: what the command-line tools exit with when a write fails.
EXIT_WRITE_FAILED = 74


class WriteError(OSError):
    """A file could not be written (full disk, quota, file-size limit, no permission).

    Raised by `atomic_write` after removing its temporary file, so the previous file
    at `path` is untouched. The message is one sentence naming the file and the reason.
    """

    def __init__(self, path: Path, reason: str, code: int | None = None):
        self.path, self.reason, self.code = Path(path), reason, code
        super().__init__(f"cannot write {path} ({reason})")

    @classmethod
    def of(cls, path: Path, err: OSError) -> "WriteError":
        """The WriteError of writing `path` that failed with `err`, its reason and number."""
        code = getattr(err, "errno", None)
        return cls(path, _reason(err), code if isinstance(code, int) else None)

    @property
    def remedy(self) -> str:
        """What lets the write succeed next time: room, or permission."""
        if self.code in (errno.EACCES, errno.EPERM, errno.EROFS):
            return f"make {self.path.parent} writable (or copy the run directory somewhere writable)"
        return "free space"


def _reason(err: BaseException) -> str:
    """"File too large", "No space left on device": the OS's words for the error
    number where there is one (pyarrow wraps them in its own), else the first line."""
    code = getattr(err, "errno", None)
    if isinstance(code, int) and code > 0:
        return os.strerror(code)
    text = str(err).strip()
    return getattr(err, "strerror", None) or (text.splitlines()[0] if text else type(err).__name__)


def _existing(path: str | Path) -> Path | None:
    """`path`, or the nearest parent of it that exists (where it would be created);
    None when a parent cannot be searched."""
    path = Path(path).absolute()
    try:
        while not path.exists() and path != path.parent:
            path = path.parent
    except OSError:
        return None
    return path


def writable(directory: str | Path) -> bool:
    """Whether files can be created in `directory` (or in the nearest existing parent
    it would be created in)."""
    existing = _existing(directory)
    return existing is not None and os.access(existing, os.W_OK | os.X_OK)


def free_disk(path: str | Path) -> int | None:
    """Free bytes on the file system `path` is (or would be created) on; None if unknown."""
    existing = _existing(path)
    try:
        return None if existing is None else shutil.disk_usage(existing).free
    except OSError:
        return None


def make_dirs(directory: Path) -> Path:
    """Creates `directory` and its parents; a refusal is a WriteError naming it."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WriteError.of(directory, err) from None
    return directory


@dataclasses.dataclass(frozen=True)
class RunTables:
    """What a run directory holds: the config and the three tidy tables."""

    run_dir: Path
    config: Config
    evaluations: pd.DataFrame
    episodes: pd.DataFrame
    diagnostics: pd.DataFrame


def atomic_write(path: Path, write: Callable[[Path], object], *, durable: bool = False,
                 previous: Path | None = None) -> None:
    """Calls `write(tmp)` on a temporary name beside `path`, then renames it over
    `path`: a crash mid-write leaves the previous file intact. The one atomic write of
    the project's files.

    durable: fsync the file and its directory (checkpoints). previous: where the old
    file is moved first, so a file damaged later still has its predecessor.

    Raises WriteError when the file system refuses the write; the temporary file is
    removed and `path` keeps its previous content.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    moved = False
    try:
        write(tmp)
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        if previous is not None and path.exists():
            os.replace(path, previous)
            moved = True
        os.replace(tmp, path)
    except OSError as err:  # pyarrow's and matplotlib's write errors are OSErrors too
        if moved and not path.exists():  # put the old file back where it was
            with contextlib.suppress(OSError):
                os.replace(previous, path)
        raise WriteError.of(path, err) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    if durable:
        _fsync_dir(path.parent)


def atomic_savez(path: Path, arrays: dict[str, np.ndarray], *, durable: bool = False,
                 previous: Path | None = None) -> None:
    """`np.savez` of `arrays` to exactly `path` through `atomic_write` (same options)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to the name
            np.savez(f, **arrays)

    atomic_write(path, write, durable=durable, previous=previous)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _to_arrow_ready(frame: pd.DataFrame) -> pd.DataFrame:
    frame = frame.copy()
    if "eval_returns" in frame:
        frame["eval_returns"] = [np.asarray(v, dtype=float).tolist() for v in frame["eval_returns"]]
    return frame


def save_tables(results, run_dir: str | Path) -> Path:
    """Writes `results` (a `vbdsqn_jax.Results`) as a run directory; returns its path.

    Creates the directory if needed and replaces the four files atomically.
    """
    return save_frames(run_dir, results.config, {EVALUATIONS: results.evaluations(), EPISODES: results.episodes(),
                                                 DIAGNOSTICS: results.diagnostics()})


def save_frames(run_dir: str | Path, config: Config, frames: dict[str, pd.DataFrame], header: str = "") -> Path:
    """Writes config.yaml and the three tables (`frames`, keyed by file name, with
    the columns of COLUMNS) atomically; returns the directory's path.

    header: comment lines to head config.yaml with; by default the ones it already
    has are kept (the CPU kind the sweep started on).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(config.to_dict(), sort_keys=False)
    old = run_dir / CONFIG
    if not header and old.is_file():
        lines = old.read_text().splitlines(keepends=True)
        header = "".join(ln for ln in lines[: next((i for i, ln in enumerate(lines) if not ln.startswith("#")), len(lines))])
    atomic_write(run_dir / CONFIG, lambda p: p.write_text(header + text))
    for name in TABLE_FILES:
        frame = _to_arrow_ready(frames[name])
        atomic_write(run_dir / name, lambda p, f=frame: f.to_parquet(p, index=False))
    return run_dir


def read_status(run_dir: str | Path) -> dict:
    """The run directory's status.json as a dict; {} when it is missing or unreadable."""
    try:
        return json.loads((Path(run_dir) / STATUS).read_text())
    except (OSError, ValueError):
        return {}


def save_policies(run_dir: str | Path, params: Any, name: str = POLICIES) -> Path:
    """Writes the runs' final Q-network parameters: a flax params pytree whose leaves
    have a leading [run] axis, one array per leaf named by its path
    ("params/Dense_0/kernel"), so any network's parameters round-trip."""
    path = Path(run_dir) / name
    atomic_savez(path, {k: np.asarray(v) for k, v in traverse_util.flatten_dict(params, sep="/").items()})
    return path


def load_policies(run_dir: str | Path, name: str = POLICIES) -> dict | None:
    """The params pytree `save_policies` wrote (leaves [run, ...]), or None when the
    run directory has none. Files from before parameters were stored by path (entries
    "layer{i}/kernel") are read as the MLP's `Dense_{i}` layers they were."""
    path = Path(run_dir) / name
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, KeyError, EOFError) as err:
        raise RunDirError(f"{path}: cannot be read ({err}).") from None
    if all(k.startswith("layer") for k in arrays):
        arrays = {"params/Dense_" + k.removeprefix("layer"): v for k, v in arrays.items()}
    return traverse_util.unflatten_dict(arrays, sep="/")


def load_tables(run_dir: str | Path) -> RunTables:
    """Reads a run directory written by `save_tables`.

    Raises:
      RunDirError: the directory is missing, is not a run directory, lacks a file,
        or a file cannot be read or lacks a column; one sentence naming the path.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise RunDirError(f"{run_dir}: no such directory.")
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: not a directory; give a run directory written by the sweep.")
    expected = ", ".join((CONFIG, *TABLE_FILES))
    if not (run_dir / CONFIG).is_file():
        raise RunDirError(f"{run_dir} is not a run directory: it has no {CONFIG} (a run directory holds {expected}).")
    missing = [name for name in TABLE_FILES if not (run_dir / name).is_file()]
    if missing:
        raise RunDirError(f"{run_dir}: missing {', '.join(missing)} (a run directory holds {expected}).")
    try:
        config = config_lib.load(run_dir / CONFIG)
    except ConfigError as err:
        raise RunDirError(str(err)) from None
    tables = {}
    for name in TABLE_FILES:
        path = run_dir / name
        try:
            frame = pd.read_parquet(path)
        except Exception as err:  # pyarrow raises several types for a damaged file
            reason = str(err).strip().splitlines()[0].rstrip(".") if str(err).strip() else type(err).__name__
            raise RunDirError(f"{path} cannot be read as Parquet ({reason}).") from None
        absent = [c for c in COLUMNS[name] if c not in frame.columns]
        if absent:
            raise RunDirError(f"{path} lacks the column(s) {', '.join(absent)}.")
        tables[name] = frame
    evaluations = tables[EVALUATIONS]
    evaluations["eval_returns"] = [np.asarray(v, dtype=float) for v in evaluations["eval_returns"]]
    return RunTables(run_dir, config, evaluations, tables[EPISODES], tables[DIAGNOSTICS])
