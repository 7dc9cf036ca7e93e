"""Checkpoints: the full training state and the records gathered so far, in one file.

Written atomically: to a unique temporary name in the same directory, flushed and
fsynced, then renamed over the old one, whose previous version is kept beside it
(`checkpoint.prev.npz`), so neither a crash mid-write nor a file damaged later leaves
a run without a readable checkpoint. Restoring rebuilds the pytree from the
experiment's own structure, so a checkpoint from another config is refused instead of
silently misread; the config it was written with is stored too, so a resume can say
what was edited since.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import yaml

import jax
import numpy as np

from vbdsqn_jax.config import Config
from vbdsqn_jax.files import atomic_savez, npz_problem
from vbdsqn_jax.results import Records
from vbdsqn_jax.state import TrainState, is_key

if TYPE_CHECKING:  # restoring takes the experiment's template; this module builds none
    from vbdsqn_jax.experiment import Experiment

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not belong to this experiment."""


class CorruptCheckpoint(CheckpointError):
    """The checkpoint file cannot be read (truncated, empty, not a checkpoint)."""

    def __init__(self, path: Path, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"{path}: the checkpoint cannot be read ({reason}).")


def previous(path: str | Path) -> Path:
    """Where the checkpoint before `path`'s latest write is kept."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def _local(x) -> np.ndarray:
    """This process's part of a state leaf: all of it in a single process; with
    `jax.distributed`, the runs on this process's devices, in run order."""
    x = jax.random.key_data(x) if is_key(x) else x
    if isinstance(x, np.ndarray):  # a state the host holds (`Runner.state` of a narrowed run)
        return x
    if x.is_fully_addressable:
        return np.asarray(jax.device_get(x))
    shards = sorted(x.addressable_shards, key=lambda sh: sh.index[0].start or 0)
    return np.concatenate([np.asarray(sh.data) for sh in shards])


class Restored(NamedTuple):
    """What a restore gives: the state (placed for the experiment's devices), the
    records gathered so far, the file they came from, and a sentence when that was a
    fallback (None otherwise)."""

    state: TrainState
    records: Records
    path: Path
    note: str | None = None


def save(path: str | Path, *, state: TrainState, records: Records, config: Config, env_steps: np.ndarray) -> None:
    """Writes `state` and `records` to `path` atomically. With several processes each
    writes its own file, holding the runs of its devices.

    env_steps: [run] env steps done by each (real) run, read once per chunk by the
    runner (it gathers across processes).
    """
    path = Path(path)
    leaves = jax.tree.leaves(state)
    arrays = {f"state/{i:05d}": _local(x) for i, x in enumerate(leaves)}
    for name, value in records.to_dict().items():
        arrays[f"records/{name}"] = value
    arrays["meta/format"] = np.asarray(FORMAT_VERSION)
    arrays["meta/env_step"] = np.asarray(int(np.min(env_steps)))
    # Env steps of all runs together: the same in every process's file at the same chunk.
    arrays["meta/progress"] = np.asarray(int(np.sum(env_steps)), np.int64)
    arrays["meta/config"] = np.asarray(yaml.safe_dump(config.to_dict(), sort_keys=False))
    atomic_savez(path, arrays, durable=True, previous=previous(path))


# What reading a truncated, empty or foreign file raises.
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile)


def _read(path: Path, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays of the checkpoint at `path` (only `keys` of them, if given: an npz
    reads entries on demand, so a few metadata entries cost no reading of the state)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            wanted = data.files if keys is None else [k for k in (*keys, "meta/format") if k in data.files]
            arrays = {k: data[k] for k in wanted}
    except _READ_ERRORS as err:
        raise CorruptCheckpoint(path, npz_problem(path, err)) from None
    if int(arrays.get("meta/format", -1)) != FORMAT_VERSION:
        raise CorruptCheckpoint(path, "unsupported checkpoint format")
    return arrays


def progress(path: str | Path) -> int | None:
    """How far the checkpoint at `path` is (env steps of all runs), None if it cannot
    be read; with several processes, files at the same chunk give the same number."""
    try:
        value = _read(Path(path), ("meta/progress",)).get("meta/progress")
    except CorruptCheckpoint:
        return None
    return None if value is None else int(value)


class Progress(NamedTuple):
    """What a checkpoint says of how far its sweep is, with its records."""

    records: Records
    env_step: int  # of the run furthest behind
    path: Path


def records(path: str | Path) -> Progress:
    """The records in the checkpoint at `path` (none of its state is read: a report of
    a sweep that is still training reads them; the sweep replaces the file by a
    rename, so the reader keeps the version it opened). Raises CorruptCheckpoint."""
    path = Path(path)
    names = tuple(Records().to_dict())
    arrays = _read(path, ("meta/env_step", *(f"records/{name}" for name in names)))
    missing = [n for n in names if f"records/{n}" not in arrays]
    if missing or "meta/env_step" not in arrays:
        raise CorruptCheckpoint(path, f"it lacks {', '.join(missing) or 'meta/env_step'}")
    records = Records.from_dict({k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("records/")})
    return Progress(records, int(arrays["meta/env_step"]), path)


def saved_config(path: str | Path) -> dict | None:
    """The config (as a dict) the checkpoint at `path` was written with; None for a
    checkpoint from before configs were stored in it."""
    text = _read(Path(path), ("meta/config",)).get("meta/config")
    return None if text is None else yaml.safe_load(str(text))


def config_differences(saved: dict | None, config: Config) -> list[str]:
    """The keys whose value in `config` differs from the config a checkpoint was
    trained with (`saved_config`), one clause each: "`hidden` is [64, 64] in
    config.yaml but the checkpoint was trained with [100, 100]"."""
    if not saved:
        return []
    now = yaml.safe_load(yaml.safe_dump(config.to_dict(), sort_keys=False))  # tuples as YAML lists
    return [f"`{k}` is {_shown(now[k])} in config.yaml but the checkpoint was trained with {_shown(saved[k])}"
            if k in saved else f"`{k}` is {_shown(now[k])} in config.yaml and the checkpoint's config has no `{k}`"
            for k in now if k not in saved or saved[k] != now[k]]


def _shown(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _mismatch(path: Path, arrays: dict[str, np.ndarray], config: Config) -> CheckpointError:
    text = arrays.get("meta/config")
    differences = config_differences(None if text is None else yaml.safe_load(str(text)), config)
    if not differences:
        return CheckpointError(f"{path}: the checkpoint does not match this config's training state; "
                               "it was written by another version of the code or config, so start a new run")
    return CheckpointError(f"{path}: the checkpoint does not match this config's training state: "
                           f"{'; '.join(differences)}; undo the edit of config.yaml, or start a new run")


def restore(path: str | Path, experiment: "Experiment") -> tuple[TrainState, Records]:
    """The state and records of the checkpoint at `path` (with `jax.distributed`,
    this process's file), rebuilt on `experiment`'s template and placed for its
    devices; a checkpoint of another config is refused (CheckpointError)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file.")
    arrays = _read(path)
    config = experiment.config
    template_leaves, treedef = jax.tree.flatten(experiment.state_shapes())
    stored = sorted(k for k in arrays if k.startswith("state/"))
    if len(stored) != len(template_leaves):
        raise _mismatch(path, arrays, config)
    processes = jax.process_count()
    leaves = []
    for name, spec in zip(stored, template_leaves):
        value = arrays[name]
        want = (spec.shape[0] // processes, *spec.shape[1:])  # this process's runs
        if is_key(spec):
            ok = value.shape[: len(want)] == want
        else:
            ok = value.shape == want and value.dtype == spec.dtype
        if not ok:
            raise _mismatch(path, arrays, config)
        # Straight from the host array to where `run_chunk` expects it: a transfer, where
        # `jnp.asarray` and then a move to the devices would compile one copy and one
        # split per distinct leaf shape (tens of programs, a second of a resume).
        if processes > 1:  # this process's runs become its part of the global array
            leaf = jax.make_array_from_process_local_data(experiment.sharding, value, (spec.shape[0], *value.shape[1:]))
        else:
            leaf = jax.device_put(value, experiment.sharding)
        leaves.append(jax.random.wrap_key_data(leaf) if is_key(spec) else leaf)
    state = jax.tree.unflatten(treedef, leaves)
    records = Records.from_dict({k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("records/")})
    return state, records


def restore_latest(path: str | Path, experiment: "Experiment") -> Restored:
    """Restores from `path`, or from the previous checkpoint if `path` cannot be read.

    Raises CheckpointError when neither file gives a checkpoint of this experiment.
    """
    path = Path(path)
    prev = previous(path)
    if not path.is_file() and prev.is_file():  # a save that failed between its two renames
        note = f"{path.name} is missing; continuing from the previous checkpoint, {prev.name}, one chunk earlier."
        return Restored(*restore(prev, experiment), prev, note)
    try:
        return Restored(*restore(path, experiment), path)
    except CorruptCheckpoint as err:
        if not prev.is_file():
            raise CheckpointError(f"{path}: the checkpoint cannot be read ({err.reason}) and there is no "
                                  "previous one to fall back to; rerun with --force to start the run over.") from None
        try:
            restored = restore(prev, experiment)
        except CorruptCheckpoint as also:
            raise CheckpointError(f"{path}: the checkpoint cannot be read ({err.reason}), nor its previous one, "
                                  f"{prev.name} ({also.reason}); rerun with --force to start the run over.") from None
        # Set the damaged file aside, so the next save does not keep it as "previous".
        aside = path.with_name(f"{path.stem}.corrupt{path.suffix}")
        os.replace(path, aside)
        note = (f"{path.name} cannot be read ({err.reason}) and was moved to {aside.name}; continuing from "
                f"the previous checkpoint, {prev.name}, one chunk earlier.")
        return Restored(*restored, prev, note)


def restore_common(path: str | Path, experiment: "Experiment") -> Restored:
    """With several processes, every process restores the same chunk: a process killed
    while the others were writing a newer checkpoint leaves them one chunk ahead, and
    they go back to their previous checkpoint. Every process must call it together."""
    from jax.experimental import multihost_utils

    path = Path(path)
    files = {p: progress(p) for p in (path, previous(path))}
    latest = files[path] if files[path] is not None else files[previous(path)]
    everyone = multihost_utils.process_allgather(np.asarray(-1 if latest is None else latest, np.int64))
    common = int(np.min(everyone))
    chosen = [p for p, at in files.items() if at == common]
    if common < 0 or not chosen:
        raise CheckpointError(f"the processes' checkpoints in {path.parent} are not at a common chunk "
                              f"(env steps {sorted(set(everyone.tolist()))}); rerun with --force to start over")
    note = None if chosen[0] == path else f"{path.name} was ahead of another process's; continuing from {chosen[0].name}"
    return Restored(*restore(chosen[0], experiment), chosen[0], note)


def trained_config(path: str | Path) -> dict:
    """The config the latest readable checkpoint at `path` (or its fallback) was
    written with; {} when neither says (the restore that follows reports a damaged
    pair)."""
    path = Path(path)
    for candidate in (path, previous(path)):
        try:
            saved = saved_config(candidate) if candidate.is_file() else None
        except CheckpointError:
            continue
        if saved is not None:
            return saved
    return {}
