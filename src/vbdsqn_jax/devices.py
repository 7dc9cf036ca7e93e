"""Where the runs axis runs: XLA:CPU devices per core, splitting the runs over
devices (and processes, with `jax.distributed`), and gathering results to the host."""

from __future__ import annotations

import functools
import os
import sys
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def cpu_kind() -> str:
    """The host CPU as it matters for reproducibility: its model name and the vector
    instruction sets XLA:CPU picks its code by (AVX-512, AMX), e.g. "AMD EPYC (AVX2)".

    XLA:CPU vectorises per instruction set, so the same config and `devices` give the
    same bits on the same CPU kind; another kind may round the last bits differently.
    """
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        import platform

        return platform.processor() or platform.machine() or "unknown CPU"
    lines = info.splitlines()
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(("model name", "Model"))), "unknown CPU")
    flags = set(next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith(("flags", "Features"))), []))
    isa = [label for flag, label in (("avx512f", "AVX-512"), ("amx_tile", "AMX")) if flag in flags]
    if not isa and "avx2" in flags:
        isa = ["AVX2"]
    return f"{name} ({', '.join(isa)})" if isa else name


# XLA:CPU gives a reduction (a bias gradient, the clip's global norm) to YNNPACK or to
# its own loop by the reduction's size, and the two add in different orders, so one
# run's training would depend on how many runs share its device. The trainer's programs
# keep XLA:CPU's default library calls for dots and leave every reduction to XLA's own
# loop, which adds in the same order at every size (tests/test_bits.py).
TRAINER_COMPILER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"
}


class DeviceError(ValueError):
    """The config asks for more devices than JAX has; the message says what to do."""


def use_cpu_cores(count: int | None = None) -> int:
    """Makes XLA:CPU expose `count` devices (default: every core) so that one
    experiment can spread its runs over the cores; returns the device count.

    XLA runs one program's small matmuls on about one core, so runs split over
    devices are ~1.8-2x faster on 2 cores (benchmarks/README.md). Must be called
    before JAX runs anything; later it leaves the devices as they are.
    """
    count = count or os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        pass  # backends already initialised: keep what they have
    return len(jax.devices())


def use_unrolled_threefry(unrolled: bool = True) -> bool:
    """Opt-in: lowers JAX's threefry PRNG on CPU without its loop (with False, back
    to JAX's default). Process-wide; returns False, changing nothing, where JAX's
    private module has moved.

    XLA:CPU gets a *rolled* threefry by default (a 5-trip while loop per random
    draw, ~16 per env step); the unrolled lowering (JAX's GPU one) computes the same
    bits, compiles faster here and runs without the loop overhead (measured in
    benchmarks/README.md). It changes how every JAX program of the process lowers,
    so only entry points that own their process call it (the sweep CLI, the
    benchmarks); a library user opts in by calling it once.
    """
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        rule = tf._threefry2x32_lowering_rule if unrolled else tf._threefry2x32_cpu_lowering_rule
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
    except (ImportError, AttributeError):
        return False
    return True


def with_devices(config):
    """Creates the CPU devices a `Config` asks for (0: one per core) before JAX runs
    anything, and returns the config with the count recorded, so a resumed or
    repeated run splits its runs the same way and reproduces the same bits."""
    count = use_cpu_cores(config.devices or None)
    return config if config.devices else config.replace(devices=count)


def start_distributed(config):
    """Starts JAX's distributed runtime (before JAX runs anything) for a `Config` and
    returns (the config with the global device count recorded: `devices` devices over
    all processes, one per process by default; this process's index; the process
    count). Raises DeviceError, one sentence, when the runtime cannot start or the
    processes cannot share `devices` evenly."""
    hint = int(os.environ.get("JAX_NUM_PROCESSES") or os.environ.get("SLURM_NTASKS")
               or os.environ.get("OMPI_COMM_WORLD_SIZE") or 1)
    local = max(1, config.devices // hint) if config.devices else 1
    jax.config.update("jax_num_cpu_devices", local)  # CPU only; a GPU process keeps its GPUs
    try:
        join_distributed()
    except (ValueError, RuntimeError) as err:
        raise DeviceError(f"--distributed could not start JAX's distributed runtime ({err}); set "
                          "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID, or run under SLURM or Open MPI") from None
    index, count = jax.process_index(), jax.process_count()
    if config.devices and config.devices % count:
        raise DeviceError(f"`devices` is {config.devices}, which {count} processes cannot share evenly; "
                          "set it to a multiple of the process count")
    return (config if config.devices else config.replace(devices=len(jax.devices()))), index, count


def join_distributed() -> tuple[int, int]:
    """Connects this process to JAX's distributed runtime (JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID, or SLURM / Open MPI) and returns (its index, the
    process count), creating no devices. Raises what `jax.distributed.initialize` raises."""
    from jax._src import distributed

    kwargs = {k: int(os.environ[v]) for k, v in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID"))
              if os.environ.get(v)}
    # The sweep takes SIGTERM itself (every process stops after the same chunk:
    # `cohort.agree`); JAX's preemption service would take it over from the start-up.
    jax.config.update("jax_enable_preemption_service", False)
    jax.distributed.initialize(**kwargs)
    return distributed.global_state.process_id, distributed.global_state.num_processes


def barrier(name: str) -> None:
    """Waits until every process of a `jax.distributed` run reaches `name` (nothing
    to wait for in a single process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def enable_compilation_cache() -> None:
    """Keeps compiled programs on disk, so a resumed or repeated run skips compiling.

    JAX's own JAX_COMPILATION_CACHE_DIR wins; otherwise ~/.cache/vbdsqn_jax/xla
    ($XDG_CACHE_HOME/vbdsqn_jax/xla), made private to this user. A cached program is
    machine code that XLA loads and runs, so the cache stays off where it cannot be
    made (a read-only home) or where another user could write it (said in one line).
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    from pathlib import Path

    from vbdsqn_jax.files import trust_problem

    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    cache = root / "vbdsqn_jax" / "xla"
    try:
        cache.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        cache.mkdir(mode=0o700, exist_ok=True)
    except OSError:
        return
    problem = trust_problem(cache)
    if problem:
        print(f"note: XLA's compilation cache is off: {problem}", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def resolve_devices(requested: int) -> int:
    """Devices to split the runs axis over: `requested`, or every device for 0 (with
    `jax.distributed`, the devices of every process)."""
    available = len(jax.devices())
    if requested == 0:
        return available
    if requested > available:
        raise DeviceError(
            f"the config asks for {requested} devices but JAX has {available}; call "
            f"vbdsqn_jax.use_cpu_cores({requested}) before JAX runs anything (the sweep CLI does), "
            "or set devices to at most that"
        )
    return requested


@functools.lru_cache(maxsize=16)
def split_runs(program, devices: tuple) -> tuple[Callable, Callable, NamedSharding]:
    """A program's `init(hparams)` and `run_chunk(state, hparams, budget,
    chunk_steps)` (a `train.Program`, or anything hashable with those two methods),
    jitted with the runs axis (the leading axis of state and hparams) split over
    `devices`; the budget and chunk_steps (scalars) are replicated.

    Cached by (program, devices): a second experiment with the same static config (a
    resume, a re-run in the same process, the tests) reuses the jitted functions, and
    with them their traces and executables. (The key is the program: its bound
    methods compare by identity.)

    Each device trains its block of runs with its own while loop: runs never talk
    to each other, so no collective is needed, and a device whose block needs an
    early chunk end does not stop the others. Results are the same as on one device
    (a run's randomness depends on nothing but itself).
    """
    init, run_chunk = program.init, program.run_chunk
    mesh = Mesh(np.array(devices), ("runs",))
    runs = PartitionSpec("runs")
    sharded_init = jax.jit(
        jax.shard_map(init, mesh=mesh, in_specs=(runs,), out_specs=runs, check_vma=False),
        compiler_options=TRAINER_COMPILER_OPTIONS,
    )
    sharded_chunk = jax.jit(
        jax.shard_map(
            run_chunk, mesh=mesh, in_specs=(runs, runs, PartitionSpec(), PartitionSpec()), out_specs=(runs, runs), check_vma=False
        ),
        donate_argnums=0,
        compiler_options=TRAINER_COMPILER_OPTIONS,
    )
    return sharded_init, sharded_chunk, NamedSharding(mesh, runs)


def to_host(tree):
    """The values of a pytree of arrays as numpy, whole: with several processes
    (`jax.distributed`) each process holds only its devices' runs, and the pieces are
    gathered from all of them (every process must call this together)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    leaves, treedef = jax.tree.flatten(tree)
    spread = [isinstance(x, jax.Array) and not x.is_fully_addressable for x in leaves]
    if not all(spread):
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    # One program gathers every leaf (process_allgather compiles and runs one per leaf,
    # ~14 ms each over gloo: a chunk's records are a hundred leaves).
    whole = [x.sharding.update(spec=PartitionSpec()) for x in leaves]
    gathered = jax.jit(_same, out_shardings=tuple(whole))(*leaves)
    return jax.tree.unflatten(treedef, [np.asarray(x.addressable_data(0)) for x in gathered])


def _same(*xs):
    return xs
