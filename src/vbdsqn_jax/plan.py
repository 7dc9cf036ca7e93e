"""What an experiment will take before it runs: memory, disk and time, estimated
here, and the sweep's refusals of what cannot fit.

    python -m vbdsqn_jax.sweep configs/lunar.yaml --dry-run

The memory and disk figures come from the experiment's shapes (nothing is
allocated); the time is measured: the experiment's own program is compiled and a
few hundred of its steps are timed on this machine (`estimate_time`), so no rates
from another machine are written in code.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from vbdsqn_jax.cli import UsageError
from vbdsqn_jax.config import Config, warnings_for
from vbdsqn_jax.devices import cpu_kind
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.files import free_disk

MEMORY_FRACTION = 0.75  # of the machine's memory, the most an experiment's state may take


def _nbytes(tree) -> int:
    total = 0
    for leaf in jax.tree.leaves(tree):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            total += int(np.prod(leaf.shape)) * 8  # a threefry key is 2 x uint32
        else:
            total += int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
    return total


def estimate_memory(experiment: Experiment) -> int:
    """Bytes the experiment holds while it trains, estimated without allocating.

    The training state (replay buffers, parameters, optimizer and target networks,
    evaluation snapshots, logs) plus the evaluation's lanes (environment state and
    observation of every (run, slot, episode), three copies: the loop carry, its next
    value and the sub-batch being stepped). Under an episode budget the state counts
    twice: once runs finish, the host holds the whole state beside the narrower
    program that steps the live runs (`narrowing`). XLA's temporaries come on top;
    they are small next to the buffers.
    """
    c = experiment.config
    state = _nbytes(experiment.state_shapes()) * (2 if c.episode_budget else 1)
    lane = _nbytes(jax.eval_shape(lambda k: experiment.program.env.reset(k, experiment.program.env_params), jax.random.key(0)))
    lanes = experiment.num_runs * c.eval_slots * c.eval_episodes
    return state + 3 * lanes * lane


# Host records are numpy arrays of 8-byte numbers: an episode's row (run, return,
# length, end_step), an evaluation point's row (run, episode, env step, flags) beside
# its returns.
_EPISODE_ROW = 4 * 8
_EVALUATION_ROW = 4 * 8


@dataclasses.dataclass(frozen=True)
class DiskEstimate:
    """What a run directory will take on disk, in bytes.

    fixed: what it needs whatever the runs do: three copies of the checkpoint (the
      training state and the records of step-scheduled evaluations: the checkpoint,
      its previous copy, and the next one while it is written), and the final
      networks.
    per_episode: what each training episode of every run adds (its log row and its
      share of episode-scheduled evaluations), in both checkpoints and the tables.
    """

    fixed: int
    per_episode: int

    def at(self, episodes: int) -> int:
        """The size with `episodes` training episodes per run."""
        return self.fixed + self.per_episode * episodes


def estimate_disk(experiment: Experiment) -> DiskEstimate:
    """A run directory's size from the experiment's shapes, without allocating; with
    its TensorBoard event files (`tensorboard`: one event per training episode, per
    evaluation point and per chunk of every run, and the configuration means)."""
    from vbdsqn_jax import tensorboard as tb

    c, runs = experiment.config, experiment.num_runs
    shapes = experiment.state_shapes()
    point = _EVALUATION_ROW + 4 * c.eval_episodes
    step_points = (c.total_steps // c.eval_every_steps if c.eval_every_steps else 0) + 1 + int(c.eval_final)
    checkpoints = 3  # the checkpoint, its previous copy, and the next one being written
    copies = checkpoints + 1  # and the tables
    chunks = -(-c.total_steps // c.chunk_steps)
    events = runs * (step_points * 2 * tb.event_bytes(tb.EVALUATION_TAGS) + chunks * tb.event_bytes((*tb.CHUNK_TAGS, "charts/SPS")))
    fixed = checkpoints * _nbytes(shapes) + copies * runs * step_points * point + _nbytes(shapes.params) + events
    episode_events = tb.event_bytes(tb.EPISODE_TAGS)
    if c.eval_every_episodes:  # the run's point and its share of its configuration's mean
        episode_events += 2 * tb.event_bytes(tb.EVALUATION_TAGS) / c.eval_every_episodes
    episode = _EPISODE_ROW + (point / c.eval_every_episodes if c.eval_every_episodes else 0)
    return DiskEstimate(fixed=int(fixed), per_episode=int(copies * runs * episode + runs * episode_events))


@dataclasses.dataclass(frozen=True)
class TimeEstimate:
    """How long an experiment's training takes on this machine, from a short timing of
    its own compiled program (`estimate_time`), in seconds.

    compile_s: building the initial state and compiling the chunk (from JAX's
      persistent cache, if it is on and holds the program, as a second run finds it).
    acting_step_s, update_step_s: one env step of every run, without and with its
      gradient update (acting alone before `learning_starts`, acting and learning
      after), evaluation off.
    training_s: the budget's env steps at those rates, compile included (with an
      episode budget, its step cap: an upper bound). The evaluation is not timed: its
      cost follows the episode lengths the runs reach.
    """

    compile_s: float
    acting_step_s: float
    update_step_s: float
    training_s: float
    steps_timed: int


def estimate_time(experiment: Experiment, steps: int = 200) -> TimeEstimate:
    """Times `steps` env steps of every run of the experiment's own program, without
    and with updates, and scales them to the budget. Takes the compile plus a few
    seconds; the state it trains is thrown away.

    The timed chunks run under a budget of their own (no end, learning from the first
    row or never) and with evaluation off; budget and schedules are traced, so this is
    the program the sweep runs, and with the persistent cache on, the sweep reuses its
    compile.
    """
    c = experiment.config
    steps = max(1, min(steps, c.chunk_steps))
    no_eval = experiment.hparams.replace(
        eval_every_episodes=jnp.zeros_like(experiment.hparams.eval_every_episodes),
        eval_every_steps=jnp.zeros_like(experiment.hparams.eval_every_steps),
        eval_final=jnp.zeros_like(experiment.hparams.eval_final),
    )
    endless = 2**31 - 1
    t0 = time.perf_counter()
    state = experiment.init()
    compiled = experiment.lower(state).compile()
    compile_s = time.perf_counter() - t0

    def seconds_per_step(state, learning_starts: int):
        """(state, s per env step of every run), the best of two timed chunks."""
        budget = experiment.budget.replace(total_steps=jnp.int32(endless),
                                           learning_starts=jnp.int32(learning_starts),
                                           total_episodes=jnp.int32(0))
        best = float("inf")
        for _ in range(2):
            before = experiment.env_steps(state)
            t = time.perf_counter()
            state, metrics = compiled(state, no_eval, budget, jnp.int32(steps))
            jax.block_until_ready(metrics)
            done = float(np.mean(experiment.env_steps(state) - before))
            best = min(best, (time.perf_counter() - t) / max(done, 1.0))
        return state, best

    state, acting = seconds_per_step(state, endless)  # fills the buffer's first rows, too
    state, update = seconds_per_step(state, 1)
    del state
    learning = min(c.learning_starts, c.total_steps)
    total = compile_s + learning * acting + (c.total_steps - learning) * update
    return TimeEstimate(compile_s=compile_s, acting_step_s=acting, update_step_s=update, training_s=total,
                        steps_timed=steps)


def machine_memory() -> int | None:
    """Physical memory in bytes, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def seeds_text(config: Config) -> str:
    """"10 seeds", or for a shard "2 seeds (4–5)" / "seed 4"."""
    if config.seeds == 1:
        return f"seed {config.first_seed}"
    return f"{config.seeds} seeds" + (f" ({config.seed_span})" if config.first_seed else "")


def grid_text(config: Config) -> str:
    """" × 4 lr values (3e-05, 0.0001, 0.0003, 0.001)" per grid key, or "" without a grid."""
    return "".join(f" × {len(values)} {key} value{'s' if len(values) > 1 else ''} ({', '.join(f'{v:g}' for v in values)})"
                   for key, values in config.grid)


def size_text(n: int) -> str:
    if n >= 2**30:
        return f"{n / 2**30:.1f} GiB"
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 2**10:.1f} KiB"


def disk_line(experiment: Experiment, run_dir: Path) -> str:
    """The run directory's expected size beside the free space where it goes."""
    c, need = experiment.config, estimate_disk(experiment)
    free = free_disk(run_dir)
    if c.episode_budget:
        size = f"about {size_text(need.at(c.total_episodes))} at {c.total_episodes:,} episodes per run"
    else:
        size = f"about {size_text(need.fixed)} + {size_text(1000 * need.per_episode)} per 1,000 training episodes per run"
    return f"disk: {size}" + (f" ({size_text(free)} free)" if free is not None else "")


def check_disk(experiment: Experiment, run_dir: Path, force: bool) -> None:
    """Refuses a sweep whose run directory clearly cannot fit: its fixed part (three
    copies of the checkpoint while one is written, the final networks) alone exceeds
    the free space."""
    need, free = estimate_disk(experiment), free_disk(run_dir)
    sure = need.at(experiment.config.total_episodes) if experiment.config.episode_budget else need.fixed
    if free is not None and sure > free and not force:
        raise UsageError(f"the run directory needs about {size_text(sure)} (three copies of the checkpoint while one is "
                         f"written, and the final networks) but only {size_text(free)} is free where it goes ({run_dir}); free space, "
                         "give --out on another disk, or --force to try anyway")


def exceeds_memory(state_bytes: int, have: int | None) -> bool:
    """Whether a state of `state_bytes` takes more than MEMORY_FRACTION of the machine's
    `have` bytes (False where the machine does not say)."""
    return bool(have) and state_bytes > MEMORY_FRACTION * have


def check_memory(experiment: Experiment, force: bool) -> int:
    """The experiment's estimated state in bytes; refuses one that cannot fit."""
    need = estimate_memory(experiment)
    have = machine_memory()
    if exceeds_memory(need, have) and not force:
        raise UsageError(
            f"this experiment needs about {size_text(need)} for its state, more than "
            f"{MEMORY_FRACTION:.0%} of this machine's {size_text(have)}; use fewer seeds, "
            "a smaller buffer_size or eval_episodes, or --force to try anyway"
        )
    return need


def time_line(config: Config, experiment: Experiment, state_bytes: int, have: int | None) -> str:
    """The dry run's time estimate: the experiment's own program timed here and now,
    unless its state would not fit (timing it would build that state)."""
    if exceeds_memory(state_bytes, have):
        return (f"time: not timed, since the state would take more than {MEMORY_FRACTION:.0%} of this machine's memory "
                "(timing builds it)")
    print(f"timing {experiment.num_runs} runs' training step on this machine (compiling first) ...",
          file=sys.stderr, flush=True)
    t = estimate_time(experiment)
    rate = experiment.num_runs / t.update_step_s
    at_most = "at most " if config.episode_budget else ""  # the step cap; episodes end it sooner
    return (f"time: {at_most}about {duration_text(t.training_s)} of training on this machine ({rate:,.0f} env-steps/s "
            f"with updates, timed over {t.steps_timed} steps; compile {t.compile_s:.0f} s); the evaluation comes on "
            f"top (not timed: it follows the episode lengths the runs reach)")


def duration_text(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def memory_line(state_bytes: int) -> str:
    """"state ≈ 48.1 MiB of 23.5 GiB": the estimated state beside the machine's memory."""
    have = machine_memory()
    return f"state ≈ {size_text(state_bytes)}" + (f" of {size_text(have)}" if have else "")


def dry_run(config: Config, out: Path) -> None:
    """Prints what a sweep of `config` (devices and backend resolved) writing under
    `out` would do: the resolved config, the runs, the budget, the memory, disk and
    time it would take, and the config's warnings. Trains nothing and creates no run
    directory; the time estimate compiles the program (into the persistent cache, if
    on, where the sweep that follows finds it)."""
    experiment = Experiment(config)
    state_bytes = estimate_memory(experiment)
    counts: dict[str, int] = {}
    for spec in experiment.runs:
        counts[spec.algorithm] = counts.get(spec.algorithm, 0) + 1
    print("# resolved config\n" + yaml.safe_dump(config.to_dict(), sort_keys=False))
    print(f"runs: {experiment.num_runs} ({', '.join(f'{a} {n}' for a, n in counts.items())}; τ {list(config.taus)}"
          f"{grid_text(config)}; {seeds_text(config)}) on {experiment.num_devices} device(s), {cpu_kind()}")
    if config.episode_budget:
        print(f"budget: {config.total_episodes:,} training episodes per run, at most {config.total_steps:,} env steps "
              f"({experiment.num_runs * config.total_steps:,} in all), in chunks of {config.chunk_steps:,}")
    else:
        print(f"env steps: {experiment.num_runs * config.total_steps:,} ({config.total_steps:,} per run), "
              f"in chunks of {config.chunk_steps:,}")
    print(f"memory: {memory_line(state_bytes)}")
    print(disk_line(experiment, out))
    print(time_line(config, experiment, state_bytes, machine_memory()))
    for warning in warnings_for(config):
        print(f"warning: {warning}")
    print("nothing was trained (--dry-run)")
