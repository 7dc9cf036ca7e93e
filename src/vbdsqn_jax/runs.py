"""The runs axis of an experiment and the traced numbers of each run.

An experiment's runs are `algorithms × τ values (τ-using algorithms only) × grid
points × seeds` (`run_specs`; without a `grid`, one point). Everything that differs between runs, and everything the compiled
program should not be specialised on, is a leaf of `HParams` with a leading [run]
axis (`make_hparams`), so all runs share one program; what all runs share (the step
budget) is a `Budget` of scalars (`make_budget`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vbdsqn_jax import losses
from vbdsqn_jax.config import ALGORITHMS, Config, GridPoint


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What distinguishes one run; `tau` is None for algorithms that do not use τ;
    `point` holds the run's value of every grid key, (("lr", 3e-4), ...)."""

    index: int
    algorithm: str
    tau: float | None
    seed: int
    point: GridPoint = ()

    @property
    def key(self) -> tuple:
        """The run's identity across run directories: (algorithm, τ, grid point, seed)."""
        return self.algorithm, self.tau, self.point, self.seed


def run_specs(config: Config) -> tuple[RunSpec, ...]:
    """The runs axis: algorithms × τ values (τ-using algorithms only) × grid points ×
    seeds."""
    specs = []
    for name in config.algorithms:
        taus = config.taus if ALGORITHMS[name].uses_tau else (None,)
        for tau in taus:
            for point in config.grid_points:
                for seed in config.run_seeds:
                    specs.append(RunSpec(len(specs), name, tau, seed, point))
    return tuple(specs)


# The columns that name a run in every table of a run directory.
RUN_COLUMNS = ("run", "algorithm", "label", "tau", "seed")


def identity_columns(runs: tuple[RunSpec, ...], index: np.ndarray) -> dict[str, np.ndarray]:
    """The RUN_COLUMNS of the rows of runs `index` (int [rows]): run index, algorithm,
    its label, τ (NaN for an algorithm without one) and seed, one array each, then one
    column per grid key with the run's value."""
    index = np.asarray(index, dtype=int)
    algo = np.array([runs[i].algorithm for i in index], dtype=object)
    out = {
        "run": index,
        "algorithm": algo,
        "label": np.array([ALGORITHMS[a].label for a in algo], dtype=object),
        "tau": np.array([np.nan if runs[i].tau is None else runs[i].tau for i in index], dtype=float),
        "seed": np.array([runs[i].seed for i in index], dtype=int),
    }
    for j, (key, value) in enumerate(runs[0].point if runs else ()):
        out[key] = np.array([runs[i].point[j][1] for i in index], dtype=type(value))
    return out


def _leaf(dtype) -> dataclasses.Field:
    """A traced HParams field stored as `dtype`."""
    return struct.field(pytree_node=True, metadata={"dtype": dtype})


@struct.dataclass
class HParams:
    """Per-run numbers, all traced. Every leaf has shape [] per run ([run] stacked),
    except `beta_weights` ([len(losses.BETA_RULES)] per run).

    The one declaration of the traced numbers: a field whose name is a Config key
    takes that key's value (`make_hparams`); the others are derived per run there.
    """

    root_seed: jax.Array = _leaf(jnp.int32)  # config.seed
    seed: jax.Array = _leaf(jnp.int32)  # run key = fold_in(key(root_seed), seed)
    lr: jax.Array = _leaf(jnp.float32)
    adam_b1: jax.Array = _leaf(jnp.float32)
    adam_b2: jax.Array = _leaf(jnp.float32)
    adam_eps: jax.Array = _leaf(jnp.float32)
    max_grad_norm: jax.Array = _leaf(jnp.float32)
    gamma: jax.Array = _leaf(jnp.float32)
    tau: jax.Array = _leaf(jnp.float32)
    max_weight: jax.Array = _leaf(jnp.float32)  # weight of the DQN max target in y_off
    beta_weights: jax.Array = _leaf(jnp.float32)  # [rules]: blend of losses.BETA_RULES
    beta_constant: jax.Array = _leaf(jnp.float32)  # β of the "constant" rule
    eps_start: jax.Array = _leaf(jnp.float32)
    eps_end: jax.Array = _leaf(jnp.float32)
    eps_decay_steps: jax.Array = _leaf(jnp.float32)
    target_period: jax.Array = _leaf(jnp.int32)
    eval_every_episodes: jax.Array = _leaf(jnp.int32)  # 0 = off
    eval_every_steps: jax.Array = _leaf(jnp.int32)  # 0 = off
    eval_final: jax.Array = _leaf(jnp.bool_)
    eval_epsilon: jax.Array = _leaf(jnp.float32)

    def target_coefficients(self) -> losses.TargetCoefficients:
        """The numbers that select this run's algorithm of the TD family."""
        return losses.TargetCoefficients(self.max_weight, self.beta_weights, self.beta_constant, self.tau)


@struct.dataclass
class Budget:
    """The numbers every run shares: traced scalars with no [run] axis (not HParams
    leaves), so they cannot differ between runs by mistake. They bound the one loop
    all runs step in and gate the vmapped update.
    """

    total_steps: jax.Array  # int32 []: env steps of every run (with an episode budget, the cap)
    learning_starts: jax.Array  # int32 []: the first env step followed by an update
    total_episodes: jax.Array  # int32 []: training episodes per run (0: no episode budget)


def runs_axis(config: Config) -> tuple[tuple[RunSpec, ...], HParams, Budget]:
    """Everything an experiment's runs are, from its config, in one place: the runs
    (`run_specs`), their traced numbers (`make_hparams`, leaves [run, ...]) and the
    budget they share (`make_budget`)."""
    specs = run_specs(config)
    return specs, make_hparams(config, specs), make_budget(config)


def make_budget(config: Config) -> Budget:
    return Budget(
        total_steps=jnp.int32(config.total_steps),
        learning_starts=jnp.int32(config.learning_starts),
        total_episodes=jnp.int32(config.total_episodes or 0),
    )


def _run_values(config: Config, run: RunSpec) -> dict:
    """The HParams values of one run that are not a Config key of the same name."""
    algo = ALGORITHMS[run.algorithm]
    return dict(
        root_seed=config.seed,
        seed=run.seed,
        # τ-free algorithms still get a finite τ: their rules ignore it.
        tau=config.tau if run.tau is None else run.tau,
        max_weight=algo.max_weight,
        beta_weights=losses.beta_weights(algo.beta_rule),
        beta_constant=config.fixed_beta if algo.beta_constant is None else algo.beta_constant,
        eps_decay_steps=config.decay_steps,
    )


def make_hparams(config: Config, runs: tuple[RunSpec, ...]) -> HParams:
    """Stacks the traced numbers of every run: leaves of shape [run] (or [run, rules])."""
    fields = dataclasses.fields(HParams)
    # A grid point's values replace the config's own, and what derives from them too
    # (fixed_beta's β, eps_decay_steps' decay): each run reads the config at its point.
    at_point = {point: config.replace(grid=(), **dict(point)) if point else config for point in {r.point for r in runs}}
    # The runs of one (grid point, algorithm, τ) differ only in their seed: one row each
    # (a sweep of 100,000 seeds builds 3 rows, not 300,000), the seeds a column.
    keys = [(run.point, run.algorithm, run.tau) for run in runs]
    shared: dict = {}
    for key, run in zip(keys, runs):
        if key not in shared:
            c = at_point[run.point]
            shared[key] = {f.name: getattr(c, f.name) for f in fields if hasattr(config, f.name)} | _run_values(c, run)
    rows = [shared[key] for key in keys]
    columns = {f.name: [row[f.name] for row in rows] for f in fields} | {"seed": [run.seed for run in runs]}
    # Converted on the host and transferred (jnp.asarray with a dtype compiles one
    # conversion per column).
    return HParams(**{f.name: jax.device_put(np.asarray(columns[f.name], f.metadata["dtype"])) for f in fields})
