"""`python -m vbdsqn_jax.sweep CONFIG.yaml`: one experiment, end to end.

Trains algorithms × τ values × seeds as one compiled program in chunks, with a
progress bar; after every chunk the full state is checkpointed atomically into the
run directory; at the end the metrics tables and `report.md` (figures, Table 2,
Table 3) are written there.

    python -m vbdsqn_jax.sweep configs/cartpole.yaml
    python -m vbdsqn_jax.sweep configs/lunar.yaml --set seeds=4 total_steps=200000
    python -m vbdsqn_jax.sweep --resume runs/lunar-20261215-101500

Ctrl-C finishes the chunk in flight, saves a checkpoint and exits (code 130); a
second Ctrl-C stops at once (the previous checkpoint is intact). `--resume`
continues bit-identically to an uninterrupted run.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import IO, Sequence

import jax
import numpy as np
import yaml

from vbdsqn_jax import checkpoint
from vbdsqn_jax.config import Config, ConfigError, load, warnings_for
from vbdsqn_jax.run import Progress, Runner, estimate_memory, machine_memory
from vbdsqn_jax.train import DeviceError, Experiment, use_cpu_cores
from vbdsqn_jax.networks import dense_layers
from vbdsqn_jax.rundir import save_policies, save_tables

CONFIG_FILE = "config.yaml"
CHECKPOINT_FILE = "checkpoint.npz"
STATUS_FILE = "status.json"
LOCK_FILE = ".lock"
MEMORY_FRACTION = 0.75  # of the machine's memory, the most an experiment's state may take
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """A mistake on the command line; the message is one sentence."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, no usage dump
        raise UsageError(f"{message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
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
    # For tests: behave as if Ctrl-C arrived after this many chunks.
    p.add_argument("--stop-after-chunks", type=int, default=None, help=argparse.SUPPRESS)
    return p


def _write_status(run_dir: Path, runner: Runner, chunks: int, elapsed: float, complete: bool) -> None:
    n = runner.experiment.num_runs
    status = {
        "complete": complete,
        "env_step": runner.env_step,
        "total_steps": runner.config.total_steps,
        "runs": n,
        "chunks": chunks,
        "elapsed_s": round(elapsed, 3),
        "compile_s": None if runner.compile_seconds is None else round(runner.compile_seconds, 3),
    }
    tmp = run_dir / f".{STATUS_FILE}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(status, indent=2) + "\n")
    tmp.replace(run_dir / STATUS_FILE)


def _read_status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return {}


def _with_devices(config: Config) -> Config:
    """Creates the CPU devices the config asks for (0: one per core) before JAX runs
    anything, and records the count in the config, so a resumed or repeated run
    splits its runs the same way and reproduces the same bits."""
    count = use_cpu_cores(config.devices or None)
    return config if config.devices else config.replace(devices=count)


def _split_config_argument(args) -> None:
    """`--set k=v CONFIG` puts the config among the overrides (`--set` takes one or
    more values): take it back out."""
    if args.config is None:
        paths = [o for o in args.overrides if "=" not in o]
        if len(paths) == 1:
            args.config = paths[0]
            args.overrides = [o for o in args.overrides if "=" in o]


def _lock(run_dir: Path) -> IO:
    """An exclusive OS lock on the run directory for the life of this process (the OS
    releases it when the process ends, even by kill -9)."""
    handle = open(run_dir / LOCK_FILE, "a+")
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
    if run_dir.is_dir() and any(p.name != LOCK_FILE for p in run_dir.iterdir()):
        if not force:
            raise UsageError(f"run directory {run_dir} already exists; use --resume {run_dir} to continue it or --force to overwrite it")
        lock = _lock(run_dir)  # never empty a directory another sweep is writing
        for p in run_dir.iterdir():
            if p.name != LOCK_FILE:
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        return lock
    missing = [d for d in (run_dir, *run_dir.parents) if not d.exists()]
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        return _lock(run_dir)
    except OSError as err:
        for d in missing:  # innermost first
            try:
                d.rmdir()
            except OSError:
                pass
        raise UsageError(f"cannot create run directory {run_dir}: {err.strerror or err}") from None


def _size(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _check_memory(config: Config, force: bool) -> int:
    """The experiment's estimated state in bytes; refuses one that cannot fit."""
    need = estimate_memory(Experiment(config))
    have = machine_memory()
    if have and need > MEMORY_FRACTION * have and not force:
        raise UsageError(
            f"this experiment needs about {_size(need)} for its state, more than "
            f"{MEMORY_FRACTION:.0%} of this machine's {_size(have)}; use fewer seeds, "
            "a smaller buffer_size or eval_episodes, or --force to try anyway"
        )
    return need


def _describe_changes(saved: dict | None, config: Config) -> str | None:
    """The keys edited in config.yaml since the checkpoint was written, as a clause."""
    if not saved:
        return None
    now = config.to_dict()
    changed = [f"{k} {saved.get(k)!r} -> {now[k]!r}" for k in now if k in saved and saved[k] != now[k]]
    return ", ".join(changed) or None


def _prepare(args) -> tuple[Config, Path, Runner | None, IO]:
    """Resolves the config and run directory, locks it; restores the runner when
    resuming."""
    if args.resume:
        if args.config or args.overrides or args.out or args.force:
            raise UsageError("--resume takes only the run directory: a resumed run keeps its saved config")
        run_dir = Path(args.resume)
        if not (run_dir / CONFIG_FILE).is_file():
            raise UsageError(f"{run_dir} is not a run directory (it has no {CONFIG_FILE})")
        lock = _lock(run_dir)
        config = _with_devices(load(run_dir / CONFIG_FILE))
        ckpt = run_dir / CHECKPOINT_FILE
        if not ckpt.is_file() and not checkpoint.previous(ckpt).is_file():
            return config, run_dir, None, lock  # interrupted before the first checkpoint: start over
        runner, used, note = checkpoint.restore_latest(ckpt, config)
        if note:
            print(f"warning: {note}", file=sys.stderr)
        changes = _describe_changes(checkpoint.saved_config(used), config)
        if changes:
            print(f"note: {run_dir / CONFIG_FILE} was edited since the checkpoint ({changes}); "
                  "the run continues with the edited values", file=sys.stderr)
        return config, run_dir, runner, lock
    _split_config_argument(args)
    if not args.config:
        raise UsageError("give a config file (e.g. configs/cartpole.yaml) or --resume RUN_DIR")
    config = _with_devices(load(args.config, args.overrides))
    _check_memory(config, args.force)
    run_dir = Path(args.out) if args.out else Path("runs") / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    lock = _create_run_dir(run_dir, args.force)
    (run_dir / CONFIG_FILE).write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
    return config, run_dir, None, lock


def final_policies(runner: Runner) -> list:
    """The runs' final online Q-networks as numpy (kernel [run, in, out], bias [run, out])."""
    n = runner.experiment.num_runs  # without the padding runs
    params = jax.device_get(runner.state.params)
    return [(np.asarray(k)[:n], np.asarray(b)[:n]) for k, b in dense_layers(params)]


def _finish(run_dir: Path, runner: Runner, write_report: bool) -> None:
    save_tables(runner.results(), run_dir)
    save_policies(run_dir, final_policies(runner))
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


def run(args) -> int:
    config, run_dir, runner, _lock_handle = _prepare(args)  # the lock lives as long as this frame
    for warning in warnings_for(config):
        print(f"warning: {warning}", file=sys.stderr)
    _enable_compilation_cache()
    runner = runner or Runner(config)
    exp = runner.experiment
    have = machine_memory()
    memory = f"state ≈ {_size(estimate_memory(exp))}" + (f" of {_size(have)}" if have else "")
    print(f"run directory: {run_dir}  ({exp.num_runs} runs: {', '.join(config.algorithms)} × "
          f"τ {list(config.taus)} × {config.seeds} seeds, on {exp.num_devices} device(s); {memory})", file=sys.stderr)

    stop = {"requested": False}

    def on_sigint(signum, frame):
        if stop["requested"]:
            raise KeyboardInterrupt  # second Ctrl-C: stop now; the last checkpoint is intact
        stop["requested"] = True
        print("\ninterrupt: finishing the current chunk, then saving a checkpoint "
              "(Ctrl-C again to stop at once)", file=sys.stderr)

    previous = signal.signal(signal.SIGINT, on_sigint)
    bar = Progress(runner, enabled=not args.no_progress)
    chunks = int(_read_status(run_dir).get("chunks", 0))
    elapsed0 = float(_read_status(run_dir).get("elapsed_s", 0.0))
    start = time.perf_counter()
    try:
        while not runner.done:
            try:
                runner.run_chunk()
            except KeyboardInterrupt:  # the second Ctrl-C
                saved = (run_dir / CHECKPOINT_FILE).is_file()
                print("\nstopped; " + (f"the last checkpoint is intact: python -m vbdsqn_jax.sweep --resume {run_dir}"
                                        if saved else "no chunk had finished, so there is no checkpoint"), file=sys.stderr)
                return EXIT_INTERRUPTED
            chunks += 1
            checkpoint.save(run_dir / CHECKPOINT_FILE, runner)
            _write_status(run_dir, runner, chunks, elapsed0 + time.perf_counter() - start, complete=runner.done)
            bar.update()
            if args.stop_after_chunks is not None and chunks >= args.stop_after_chunks and not runner.done:
                stop["requested"] = True
            if stop["requested"] and not runner.done:
                bar.close()
                print(f"stopped at env step {runner.env_step} of {config.total_steps}; "
                      f"continue with: python -m vbdsqn_jax.sweep --resume {run_dir}", file=sys.stderr)
                return EXIT_INTERRUPTED
    finally:
        bar.close()
        signal.signal(signal.SIGINT, previous)
    _write_status(run_dir, runner, chunks, elapsed0 + time.perf_counter() - start, complete=True)
    checkpoint.previous(run_dir / CHECKPOINT_FILE).unlink(missing_ok=True)  # only a fallback while training
    _finish(run_dir, runner, write_report=not args.no_report)
    print(f"done: {run_dir / 'report.md' if not args.no_report else run_dir}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return run(args)
    except (UsageError, ConfigError, DeviceError, checkpoint.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("\nstopped", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
