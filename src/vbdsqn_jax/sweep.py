"""`python -m vbdsqn_jax.sweep CONFIG.yaml`: one experiment, end to end.

Trains algorithms × τ values × seeds as one compiled program in chunks, with a
progress bar; after every chunk the full state is checkpointed atomically into the
run directory; at the end the metrics tables and `report.md` (figures, Table 2,
Table 3) are written there.

    python -m vbdsqn_jax.sweep configs/cartpole.yaml
    python -m vbdsqn_jax.sweep configs/lunar.yaml --set seeds=4 total_steps=200000
    python -m vbdsqn_jax.sweep --resume runs/lunar-20261215-101500

With `--distributed` the sweep is one of several processes (`jax.distributed`; see
the README) that split the runs over all their devices; process 0 writes the results.

Ctrl-C finishes the chunk in flight, saves a checkpoint and exits (code 130); a
second Ctrl-C stops at once (the previous checkpoint is intact). SIGTERM and SIGUSR1
(what SLURM, Kubernetes and `timeout` send before a kill; SLURM's `--signal` can send
either ahead of the time limit) do the same and exit with code 75 (EX_TEMPFAIL: try
again). `--resume` continues bit-identically to an uninterrupted run.

A write the file system refuses (full disk, quota, file-size limit) ends the sweep
with one sentence and exit code 74 (EX_IOERR): the file being written is left as it
was (the last checkpoint intact), and `--resume` continues once there is room.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import fcntl
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, NamedTuple, Sequence

import jax
import numpy as np
import yaml

from vbdsqn_jax import checkpoint, divergence, envs
from vbdsqn_jax.cli import EXIT_USAGE, OneLineParser, UsageError
from vbdsqn_jax.config import Config, ConfigError, evaluates, load, warnings_for
from vbdsqn_jax.devices import DeviceError, cpu_kind, use_unrolled_threefry, with_devices
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.runner import (Runner, estimate_disk, estimate_memory, estimate_time, machine_memory,
                               run_experiment)
from vbdsqn_jax.rundir import (CHECKPOINT, CONFIG, EXIT_WRITE_FAILED, LOCK, STATUS, WriteError, atomic_write, free_disk,
                               read_status, save_policies, save_tables, writable)

MEMORY_FRACTION = 0.75  # of the machine's memory, the most an experiment's state may take
EXIT_INTERRUPTED = 130
EXIT_PREEMPTED = 75  # EX_TEMPFAIL: stopped by SIGTERM / SIGUSR1, resume later
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="python -m vbdsqn_jax.sweep",
        description="Train DQN / DSN / VBDSQN × τ × seeds as one compiled JAX program and write a report.",
    )
    p.add_argument("config", nargs="?", help="YAML config (e.g. configs/cartpole.yaml)")
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config keys, e.g. --set seeds=4 total_steps=50000")
    p.add_argument("--out", help="run directory (default: runs/<config name>-<timestamp>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing run directory; start an experiment larger than the memory check allows")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-report", action="store_true", help="write the tables but not report.md and figures")
    p.add_argument("--keys", action="store_true", help="list every config key with its default and meaning, and exit")
    p.add_argument("--dry-run", action="store_true",
                   help="print the resolved config, the runs and the memory estimate, and exit without training")
    p.add_argument("--distributed", action="store_true",
                   help="one of several processes (jax.distributed: JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
                        "JAX_PROCESS_ID, or SLURM / Open MPI); each trains its block of runs, process 0 writes the results")
    # For tests: behave as if Ctrl-C arrived after this many chunks.
    p.add_argument("--stop-after-chunks", type=int, default=None, help=argparse.SUPPRESS)
    return p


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


SINGLE = Layout()


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The code that trains: "vbdsqn-jax 0.1.0, git 04729a3" (with ", local changes"
    when the checkout differs from that commit), or the version alone outside a git
    checkout."""
    from vbdsqn_jax import __version__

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
        return f"vbdsqn-jax {__version__}"
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", str(here.parent.parent / "src"))
    return f"vbdsqn-jax {__version__}, git {commit}" + (", local changes" if dirty else "")


def _write_status(run_dir: Path, runner: Runner, chunks: int, elapsed: float, complete: bool) -> None:
    n = runner.experiment.num_runs
    before = read_status(run_dir)
    # Every CPU kind the run was trained on (a resume may land on another machine).
    cpus = list(dict.fromkeys([*before.get("cpus", []), cpu_kind()]))
    status = {
        "complete": complete,
        "env_step": runner.env_step,
        "total_steps": runner.config.total_steps,
        "episodes": int(runner.episodes.min()),
        "total_episodes": runner.config.total_episodes,
        "runs": n,
        "chunks": chunks,
        "elapsed_s": round(elapsed, 3),
        "compile_s": None if runner.compile_seconds is None else round(runner.compile_seconds, 3),
        "cpus": cpus,
        # Every version of the code the run was trained with (a resume may run newer code).
        "code": list(dict.fromkeys([*before.get("code", []), code_version()])),
    }
    atomic_write(run_dir / STATUS, lambda p: p.write_text(json.dumps(status, indent=2) + "\n"))


def config_text(config: Config) -> str:
    """config.yaml: the resolved config, headed by the CPU kind it was started on (a
    comment, so the file still loads as a config)."""
    return (f"# started on {cpu_kind()}: the same config and devices give the same bits on this CPU kind\n"
            f"# code: {code_version()}\n"
            + yaml.safe_dump(config.to_dict(), sort_keys=False))


def _with_backend(config: Config, trained: dict | None = None) -> Config:
    """The config with `backend` resolved to the one the run uses (native or jax), so
    config.yaml, the checkpoint and the report record it. `trained`: the config a
    resumed run's checkpoint was written with; the run continues on its backend."""
    want = config.backend
    if trained is not None:
        # Checkpoints from before the native step have no backend: they ran the JAX port.
        was = trained.get("backend", "jax")
        if want == "auto":
            want = was
        elif want != was:
            raise UsageError(f"this run was trained with the {was} backend and its config.yaml now asks for {want}; "
                             f"a run resumes only on the backend it started with ({was})")
    try:
        return config.replace(backend=envs.resolve_backend(config.env, want))
    except ValueError as err:
        raise UsageError(str(err)) from None


def _trained_config(ckpt: Path) -> dict:
    """The config the latest readable checkpoint (or its fallback) was written with; {}
    when neither says (the restore that follows reports a damaged pair)."""
    for path in (ckpt, checkpoint.previous(ckpt)):
        try:
            saved = checkpoint.saved_config(path) if path.is_file() else None
        except checkpoint.CheckpointError:
            continue
        if saved is not None:
            return saved
    return {}


def split_config_argument(args) -> None:
    """`--set k=v CONFIG` puts the config among the overrides (`--set` takes one or
    more values): take it back out."""
    if args.config is None:
        paths = [o for o in args.overrides if "=" not in o]
        if len(paths) == 1:
            args.config = paths[0]
            args.overrides = [o for o in args.overrides if "=" in o]


def lock_run_dir(run_dir: Path, name: str = LOCK) -> IO:
    """An exclusive OS lock on the run directory (or, with several processes, on this
    process's part of it) for the life of this process (the OS releases it when the
    process ends, even by kill -9)."""
    handle = open(run_dir / name, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        owner = handle.read().strip() or "unknown"
        handle.close()
        raise UsageError(f"{run_dir} is in use by another sweep (pid {owner}); wait for it to end or stop it first") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def _create_run_dir(run_dir: Path, force: bool) -> IO:
    """Creates (or, with force, empties) the run directory and locks it. On failure,
    one sentence and nothing left behind."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"--out {run_dir} is a file, not a directory; give a directory path")
    if run_dir.is_dir() and any(not p.name.startswith(LOCK) for p in run_dir.iterdir()):
        if not force:
            raise UsageError(f"run directory {run_dir} already exists; use --resume {run_dir} to continue it or --force to overwrite it")
        lock = lock_run_dir(run_dir)  # never empty a directory another sweep is writing
        for p in run_dir.iterdir():
            if not p.name.startswith(LOCK):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        return lock
    missing = [d for d in (run_dir, *run_dir.parents) if not d.exists()]
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        return lock_run_dir(run_dir)
    except OSError as err:
        for d in missing:  # innermost first
            try:
                d.rmdir()
            except OSError:
                pass
        raise UsageError(f"cannot create run directory {run_dir}: {err.strerror or err}") from None


def _seeds(config: Config) -> str:
    """"10 seeds", or for a shard "2 seeds (4–5)" / "seed 4"."""
    if config.seeds == 1:
        return f"seed {config.first_seed}"
    return f"{config.seeds} seeds" + (f" ({config.seed_span})" if config.first_seed else "")


def _size(n: int) -> str:
    if n >= 2**30:
        return f"{n / 2**30:.1f} GiB"
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 2**10:.1f} KiB"


def disk_line(experiment: Experiment, run_dir: Path) -> str:
    """The run directory's expected size beside the free space where it goes."""
    c, need = experiment.config, estimate_disk(experiment)
    free = free_disk(run_dir)
    if c.episode_budget:
        size = f"about {_size(need.at(c.total_episodes))} at {c.total_episodes:,} episodes per run"
    else:
        size = f"about {_size(need.fixed)} + {_size(1000 * need.per_episode)} per 1,000 training episodes per run"
    return f"disk: {size}" + (f" ({_size(free)} free)" if free is not None else "")


def _check_disk(experiment: Experiment, run_dir: Path, force: bool) -> None:
    """Refuses a sweep whose run directory clearly cannot fit: its fixed part (three
    copies of the checkpoint while one is written, the final networks) alone exceeds
    the free space."""
    need, free = estimate_disk(experiment), free_disk(run_dir)
    sure = need.at(experiment.config.total_episodes) if experiment.config.episode_budget else need.fixed
    if free is not None and sure > free and not force:
        raise UsageError(f"the run directory needs about {_size(sure)} (three copies of the checkpoint while one is "
                         f"written, and the final networks) but only {_size(free)} is free where it goes ({run_dir}); free space, "
                         "give --out on another disk, or --force to try anyway")


def _exceeds_memory(state_bytes: int, have: int | None) -> bool:
    """Whether a state of `state_bytes` takes more than MEMORY_FRACTION of the machine's
    `have` bytes (False where the machine does not say)."""
    return bool(have) and state_bytes > MEMORY_FRACTION * have


def _check_memory(experiment: Experiment, force: bool) -> int:
    """The experiment's estimated state in bytes; refuses one that cannot fit."""
    need = estimate_memory(experiment)
    have = machine_memory()
    if _exceeds_memory(need, have) and not force:
        raise UsageError(
            f"this experiment needs about {_size(need)} for its state, more than "
            f"{MEMORY_FRACTION:.0%} of this machine's {_size(have)}; use fewer seeds, "
            "a smaller buffer_size or eval_episodes, or --force to try anyway"
        )
    return need


def _start_distributed(config: Config) -> tuple[Config, Layout]:
    """Starts JAX's distributed runtime (before JAX runs anything) and records the
    global device count in the config: `devices` devices over all processes, one per
    process by default."""
    hint = int(os.environ.get("JAX_NUM_PROCESSES") or os.environ.get("SLURM_NTASKS")
               or os.environ.get("OMPI_COMM_WORLD_SIZE") or 1)
    local = max(1, config.devices // hint) if config.devices else 1
    jax.config.update("jax_num_cpu_devices", local)  # CPU only; a GPU process keeps its GPUs
    kwargs = {k: int(os.environ[v]) for k, v in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID"))
              if os.environ.get(v)}
    try:
        jax.distributed.initialize(**kwargs)  # JAX reads JAX_COORDINATOR_ADDRESS, detects SLURM / Open MPI
    except (ValueError, RuntimeError) as err:
        raise UsageError(f"--distributed could not start JAX's distributed runtime ({err}); set "
                         "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID, or run under SLURM or Open MPI") from None
    layout = Layout(jax.process_index(), jax.process_count())
    if config.devices and config.devices % layout.count:
        raise UsageError(f"`devices` is {config.devices}, which {layout.count} processes cannot share evenly; "
                         "set it to a multiple of the process count")
    return (config if config.devices else config.replace(devices=len(jax.devices()))), layout


def _restore_common(ckpt: Path, config: Config, layout: Layout) -> tuple[Runner, Path, str | None]:
    """With several processes, every process restores the same chunk: a process killed
    while the others were writing a newer checkpoint leaves them one chunk ahead, and
    they go back to their previous checkpoint."""
    from jax.experimental import multihost_utils

    files = {p: checkpoint.progress(p) for p in (ckpt, checkpoint.previous(ckpt))}
    latest = files[ckpt] if files[ckpt] is not None else files[checkpoint.previous(ckpt)]
    everyone = multihost_utils.process_allgather(np.asarray(-1 if latest is None else latest, np.int64))
    common = int(np.min(everyone))
    chosen = [p for p, at in files.items() if at == common]
    if common < 0 or not chosen:
        raise UsageError(f"the processes' checkpoints in {ckpt.parent} are not at a common chunk "
                         f"(env steps {sorted(set(everyone.tolist()))}); rerun with --force to start over")
    note = None if chosen[0] == ckpt else f"{ckpt.name} was ahead of another process's; continuing from {chosen[0].name}"
    return checkpoint.restore(chosen[0], config), chosen[0], note


def _barrier(layout: Layout, name: str) -> None:
    if layout.count > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _check_layout(run_dir: Path, layout: Layout) -> None:
    """A run trained by several processes resumes with --distributed, and the other way round."""
    parts = sorted(p.name for p in run_dir.glob("checkpoint.p*.npz") if ".prev." not in p.name and ".corrupt." not in p.name)
    if layout.count == 1 and parts:
        raise UsageError(f"{run_dir} was trained by {len(parts)} processes; resume it with --distributed on as many")
    if layout.count > 1 and (run_dir / CHECKPOINT).is_file():
        raise UsageError(f"{run_dir} was trained by one process; resume it without --distributed")


class _Start(NamedTuple):
    """What `run` starts from: the config, the locked run directory (the lock lives
    as long as this tuple), this process's layout, and the runner restored from a
    checkpoint or the experiment a new one trains, with its estimated state bytes
    (None: not estimated yet)."""

    config: Config
    run_dir: Path
    lock: IO
    layout: Layout
    runner: Runner | None = None
    experiment: Experiment | None = None
    state_bytes: int | None = None


def _prepare(args) -> _Start:
    """Resolves the config and run directory, locks it; restores the runner when
    resuming. With --distributed, process 0 creates the directory."""
    layout = SINGLE
    if args.resume:
        if args.config or args.overrides or args.out or args.force:
            raise UsageError("--resume takes only the run directory: a resumed run keeps its saved config")
        run_dir = Path(args.resume)
        if not (run_dir / CONFIG).is_file():
            raise UsageError(f"{run_dir} is not a run directory (it has no {CONFIG})")
        config = load(run_dir / CONFIG)
        if args.distributed:
            config, layout = _start_distributed(config)
        else:
            config = with_devices(config)
        try:
            lock = lock_run_dir(run_dir, layout.lock)
            if not writable(run_dir):  # a lock file left writable in a directory that is not
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
        except OSError as err:
            raise UsageError(f"{run_dir} is not writable ({err.strerror or err}), so it cannot be resumed here; "
                             "copy it to a writable place and resume the copy") from None
        _check_layout(run_dir, layout)
        ckpt = run_dir / layout.checkpoint
        if not ckpt.is_file() and not checkpoint.previous(ckpt).is_file():
            # Interrupted before the first checkpoint: start over.
            return _Start(_with_backend(config), run_dir, lock, layout)
        config = _with_backend(config, _trained_config(ckpt))
        if layout.count > 1:
            runner, used, note = _restore_common(ckpt, config, layout)
        else:
            runner, used, note = checkpoint.restore_latest(ckpt, config)
        if note:
            print(f"warning: {note}", file=sys.stderr)
        seen = read_status(run_dir).get("cpus", [])
        if seen and cpu_kind() not in seen:
            print(f"note: this run was trained on {', '.join(seen)} and resumes on {cpu_kind()}; XLA:CPU may round the "
                  "last bits differently on another CPU kind, so it may not match an uninterrupted run bit for bit",
                  file=sys.stderr)
        changes = checkpoint.config_differences(checkpoint.saved_config(used), config)
        if changes:
            print(f"note: {run_dir / CONFIG} was edited since the checkpoint ({'; '.join(changes)}); "
                  "the run continues with the edited values", file=sys.stderr)
        return _Start(config, run_dir, lock, layout, runner=runner)
    split_config_argument(args)
    if not args.config:
        raise UsageError("give a config file (e.g. configs/cartpole.yaml) or --resume RUN_DIR")
    config = load(args.config, args.overrides)
    if not evaluates(config):
        raise UsageError("every evaluation is off (eval_every_episodes: 0, eval_every_steps: 0, eval_final: false); "
                         "the sweep's results are its evaluations, so turn at least one on")
    if args.distributed:
        if not args.out:
            raise UsageError("--distributed needs --out: every process must name the same run directory")
        config, layout = _start_distributed(config)
    else:
        config = with_devices(config)
    config = _with_backend(config)
    experiment = Experiment(config)
    state_bytes = _check_memory(experiment, args.force)
    run_dir = Path(args.out) if args.out else Path("runs") / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    _check_disk(experiment, run_dir, args.force)
    if layout.index == 0:
        lock = _create_run_dir(run_dir, args.force)
        atomic_write(run_dir / CONFIG, lambda p: p.write_text(config_text(config)))
    _barrier(layout, "run directory ready")
    if layout.index != 0:
        lock = lock_run_dir(run_dir, layout.lock)
    return _Start(config, run_dir, lock, layout, experiment=experiment, state_bytes=state_bytes)


def _finish(run_dir: Path, runner: Runner, policies: list, write_report: bool) -> None:
    save_tables(runner.results(), run_dir)
    save_policies(run_dir, policies)
    if write_report:
        from vbdsqn_jax import report  # matplotlib only when a report is wanted

        report.write_report(run_dir)


def _enable_compilation_cache() -> None:
    """Keep compiled programs on disk, so a resumed or repeated run skips compiling.

    JAX's own JAX_COMPILATION_CACHE_DIR wins; otherwise ~/.cache/vbdsqn_jax/xla.
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    jax.config.update("jax_compilation_cache_dir", str(root / "vbdsqn_jax" / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


class _Stopped(Exception):
    """Raised after a chunk's checkpoint when the user asked to stop."""


def print_keys() -> None:
    """Every config key, its default and its meaning, as a table."""
    from tabulate import tabulate

    from vbdsqn_jax.config import FIELDS, KEY_HELP

    defaults = Config().to_dict()
    rows = [(k, yaml.safe_dump(defaults[k], default_flow_style=True).strip().removesuffix("...").strip(), KEY_HELP[k])
            for k in FIELDS]
    print(tabulate(rows, headers=["key", "default", "meaning"]))


def _time_line(config: Config, experiment: Experiment, state_bytes: int, have: int | None) -> str:
    """The dry run's time estimate: the experiment's own program timed here and now,
    unless its state would not fit (timing it would build that state)."""
    if _exceeds_memory(state_bytes, have):
        return (f"time: not timed, since the state would take more than {MEMORY_FRACTION:.0%} of this machine's memory "
                "(timing builds it)")
    print(f"timing {experiment.num_runs} runs' training step on this machine (compiling first) ...",
          file=sys.stderr, flush=True)
    t = estimate_time(experiment)
    rate = experiment.num_runs / t.update_step_s
    at_most = "at most " if config.episode_budget else ""  # the step cap; episodes end it sooner
    return (f"time: {at_most}about {_duration(t.training_s)} of training on this machine ({rate:,.0f} env-steps/s "
            f"with updates, timed over {t.steps_timed} steps; compile {t.compile_s:.0f} s); the evaluation comes on "
            f"top (not timed: it follows the episode lengths the runs reach)")


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def dry_run(args) -> int:
    """What a sweep would do, without creating a run directory or training."""
    split_config_argument(args)
    if args.resume or not args.config:
        raise UsageError("--dry-run takes a config file (and --set overrides), not --resume")
    config = _with_backend(with_devices(load(args.config, args.overrides)))
    _enable_compilation_cache()  # the sweep that follows reuses the compile of the time estimate
    use_unrolled_threefry()  # the program as the sweep compiles it
    experiment = Experiment(config)
    bytes_ = estimate_memory(experiment)
    have = machine_memory()
    counts: dict[str, int] = {}
    for spec in experiment.runs:
        counts[spec.algorithm] = counts.get(spec.algorithm, 0) + 1
    print("# resolved config\n" + yaml.safe_dump(config.to_dict(), sort_keys=False))
    print(f"runs: {experiment.num_runs} ({', '.join(f'{a} {n}' for a, n in counts.items())}; τ {list(config.taus)}; "
          f"{_seeds(config)}) on {experiment.num_devices} device(s), {cpu_kind()}")
    if config.episode_budget:
        print(f"budget: {config.total_episodes:,} training episodes per run, at most {config.total_steps:,} env steps "
              f"({experiment.num_runs * config.total_steps:,} in all), in chunks of {config.chunk_steps:,}")
    else:
        print(f"env steps: {experiment.num_runs * config.total_steps:,} ({config.total_steps:,} per run), "
              f"in chunks of {config.chunk_steps:,}")
    print(f"memory: state ≈ {_size(bytes_)}" + (f" of {_size(have)}" if have else ""))
    print(disk_line(experiment, Path(args.out) if args.out else Path("runs")))
    print(_time_line(config, experiment, bytes_, have))
    for warning in warnings_for(config):
        print(f"warning: {warning}")
    print("nothing was trained (--dry-run)")
    return 0


def run(args) -> int:
    if args.keys:
        print_keys()
        return 0
    if args.dry_run:
        return dry_run(args)
    start_from = _prepare(args)  # holds the run directory's lock as long as this frame
    config, run_dir, layout = start_from.config, start_from.run_dir, start_from.layout
    for warning in warnings_for(config):
        print(f"warning: {warning}", file=sys.stderr)
    _enable_compilation_cache()
    use_unrolled_threefry()  # this process is the sweep's own: same bits, faster on CPU
    runner = start_from.runner or Runner(config, experiment=start_from.experiment)
    exp = runner.experiment
    have = machine_memory()
    state_bytes = start_from.state_bytes if start_from.state_bytes is not None else estimate_memory(exp)
    memory = f"state ≈ {_size(state_bytes)}" + (f" of {_size(have)}" if have else "")
    where = f"process {layout.index} of {layout.count}, " if layout.count > 1 else ""
    print(f"run directory: {run_dir}  ({exp.num_runs} runs: {', '.join(config.algorithms)} × "
          f"τ {list(config.taus)} × {_seeds(config)}, {where}on {exp.num_devices} device(s); {memory}; "
          f"{disk_line(exp, run_dir)})", file=sys.stderr)

    stop = {"requested": False, "code": EXIT_INTERRUPTED}

    def on_stop_signal(signum, frame):
        name = signal.Signals(signum).name
        if stop["requested"]:
            raise KeyboardInterrupt  # a second signal: stop now; the last checkpoint is intact
        stop["requested"] = True
        stop["code"] = EXIT_INTERRUPTED if signum == signal.SIGINT else EXIT_PREEMPTED
        again = "Ctrl-C again" if signum == signal.SIGINT else f"{name} again"
        print(f"\n{name}: finishing the current chunk, then saving a checkpoint ({again} to stop at once)",
              file=sys.stderr)

    before = read_status(run_dir)  # a resumed run's chunks and wall time so far
    chunks, elapsed0 = int(before.get("chunks", 0)), float(before.get("elapsed_s", 0.0))
    start = time.perf_counter()

    warned: set[int] = set()
    # The env step of the newest checkpoint on disk (None: none yet), for the sentence
    # a failed write ends with.
    saved = {"at": runner.env_step if start_from.runner is not None else None}

    def on_chunk(runner: Runner) -> None:
        nonlocal chunks
        chunks += 1
        checkpoint.save(run_dir / layout.checkpoint, runner)
        saved["at"] = runner.env_step
        if layout.index == 0:
            for row in divergence.diverged(runner.results().diagnostics(), config).itertuples():
                if row.run not in warned:
                    warned.add(row.run)
                    print(f"\nwarning: {divergence.describe(row, config)}", file=sys.stderr)
        if layout.index == 0:
            # complete only once the results are written (below), so a failed final write
            # never leaves a directory that says it is finished
            _write_status(run_dir, runner, chunks, elapsed0 + time.perf_counter() - start, False)
        if args.stop_after_chunks is not None and chunks >= args.stop_after_chunks:
            stop["requested"] = True
        if stop["requested"] and not runner.done:
            raise _Stopped

    previous = {sig: signal.signal(sig, on_stop_signal) for sig in STOP_SIGNALS}
    again = " --distributed" if layout.count > 1 else ""
    resume = f"python -m vbdsqn_jax.sweep --resume {run_dir}{again}"
    try:
        run_experiment(config, progress=not args.no_progress, on_chunk=on_chunk, runner=runner)
    except WriteError as err:
        kept = ("no chunk had been checkpointed yet, so --resume starts the run over" if saved["at"] is None
                else f"the last checkpoint (env step {saved['at']:,}) is intact")
        print(f"\nerror: {err}; {kept}: {err.remedy}, then run {resume}", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except _Stopped:
        print(f"stopped at env step {runner.env_step} of {config.total_steps}"
              + (f" ({int(runner.episodes.min())} of {config.total_episodes} episodes)" if config.episode_budget else "")
              + "; "
              f"continue with: python -m vbdsqn_jax.sweep --resume {run_dir}{again}", file=sys.stderr)
        return stop["code"]
    except KeyboardInterrupt:  # the second signal
        has_checkpoint = (run_dir / layout.checkpoint).is_file()
        print("\nstopped; " + (f"the last checkpoint is intact: python -m vbdsqn_jax.sweep --resume {run_dir}"
                                if has_checkpoint else "no chunk had finished, so there is no checkpoint"), file=sys.stderr)
        return stop["code"]
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    checkpoint.previous(run_dir / layout.checkpoint).unlink(missing_ok=True)  # only a fallback while training
    policies = runner.final_params()  # every process takes part in gathering them
    failed = False
    if layout.index == 0:  # the results are the same in every process; one writes them
        try:
            _finish(run_dir, runner, policies, write_report=not args.no_report)
            _write_status(run_dir, runner, chunks, elapsed0 + time.perf_counter() - start, True)
        except WriteError as err:
            print(f"error: {err}; the run finished and its last checkpoint is kept: {err.remedy}, then run {resume} "
                  "to write its results", file=sys.stderr)
            failed = True
        else:
            print(f"done: {run_dir / 'report.md' if not args.no_report else run_dir}", file=sys.stderr)
    _barrier(layout, "results written")  # the other processes wait for process 0 either way
    return EXIT_WRITE_FAILED if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return run(args)
    except (UsageError, ConfigError, DeviceError, checkpoint.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except WriteError as err:  # before training (config.yaml): nothing was trained
        print(f"error: {err}; nothing was trained: {err.remedy} and run the sweep again", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except KeyboardInterrupt:
        print("\nstopped", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
