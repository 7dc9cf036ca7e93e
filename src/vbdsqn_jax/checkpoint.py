"""Checkpoints: the full training state and the records gathered so far, in one file.

Written atomically: to a temporary name in the same directory, flushed and fsynced,
then renamed over the old one, so a crash mid-write leaves the previous checkpoint
intact. Restoring rebuilds the pytree from the experiment's own structure, so a
checkpoint from another config is refused instead of silently misread.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.config import Config
from vbdsqn_jax.results import Records
from vbdsqn_jax.run import Runner
from vbdsqn_jax.train import Experiment

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not belong to this experiment."""


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def save(path: str | Path, runner: Runner) -> None:
    """Writes the runner's state and records to `path` atomically."""
    path = Path(path)
    leaves = jax.tree.leaves(runner.state)
    arrays = {
        f"state/{i:05d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
        for i, x in enumerate(jax.device_get(leaves))
    }
    for name, value in runner.records.to_dict().items():
        arrays[f"records/{name}"] = value
    arrays["meta/format"] = np.asarray(FORMAT_VERSION)
    arrays["meta/env_step"] = np.asarray(runner.env_step)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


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


def restore(path: str | Path, config: Config) -> Runner:
    """A Runner for `config` continuing from the checkpoint at `path`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file.")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path}: the checkpoint cannot be read ({err}).") from None
    if int(arrays.get("meta/format", -1)) != FORMAT_VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint format.")

    experiment = Experiment(config)
    template = jax.eval_shape(experiment.init)
    template_leaves, treedef = jax.tree.flatten(template)
    stored = sorted(k for k in arrays if k.startswith("state/"))
    if len(stored) != len(template_leaves):
        raise CheckpointError(f"{path}: the checkpoint does not match this config's training state.")
    leaves = []
    for name, spec in zip(stored, template_leaves):
        value = arrays[name]
        if _is_key(spec):
            leaf = jax.random.wrap_key_data(jnp.asarray(value))
            ok = leaf.shape == spec.shape
        else:
            leaf = jnp.asarray(value)
            ok = leaf.shape == spec.shape and leaf.dtype == spec.dtype
        if not ok:
            raise CheckpointError(f"{path}: the checkpoint does not match this config's training state.")
        leaves.append(leaf)
    state = experiment.place(jax.tree.unflatten(treedef, leaves))
    records = Records.from_dict({k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("records/")})
    return Runner(config, state=state, records=records, experiment=experiment)
