"""Experiment configuration: one frozen dataclass, loaded from YAML and validated.

Defaults follow the paper (Section 3) where it speaks and `docs/readings.md` where it is
silent. Every user mistake raises `ConfigError` with one sentence that names the
source, the key and what is allowed; the command-line tools print it and exit 2.
"""

from __future__ import annotations

import contextvars
import dataclasses
import difflib
import itertools
import math
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from vbdsqn_jax import envs
from vbdsqn_jax.losses import BETA_RULES


class ConfigError(ValueError):
    """A configuration a user wrote is invalid; the message is one sentence."""


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """How one algorithm sets the shared mixed target (docs/readings.md's table).

    `y_off = max_weight · y_max + (1 − max_weight) · y_double`, and β per transition
    from the rule `beta_rule` of `losses.BETA_RULES`; for the "constant" rule β is
    `beta_constant`, or the config's `fixed_beta` when that is None.
    """

    name: str
    label: str
    max_weight: float
    beta_rule: str
    beta_constant: float | None = 0.0
    description: str = ""

    @property
    def uses_tau(self) -> bool:
        return BETA_RULES[self.beta_rule].uses_tau


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("dqn", "DQN", max_weight=1.0, beta_rule="constant", beta_constant=0.0,
                  description="max target, no Sarsa (Eq. 4)"),
        Algorithm("dsn", "DSN", max_weight=0.0, beta_rule="constant", beta_constant=1.0,
                  description="Deep Sarsa target only (β = 1)"),
        Algorithm("vbdsqn", "VBDSQN", max_weight=0.0, beta_rule="value_difference",
                  description="double target mixed with Sarsa by value-difference β (Table 1)"),
        Algorithm("ddqn", "DDQN", max_weight=0.0, beta_rule="constant", beta_constant=0.0,
                  description="double-estimator target, no Sarsa"),
        Algorithm("mix", "Fixed-β mix", max_weight=0.0, beta_rule="constant", beta_constant=None,
                  description="double target mixed with Sarsa by the constant `fixed_beta`"),
        Algorithm("tdsqn", "TD-β mix", max_weight=0.0, beta_rule="td_error",
                  description="double target mixed with Sarsa by β = |tanh(δ_off / 2τ)| of the TD error"),
        Algorithm("vbdsqn_target", "VBDSQN (β from Q̂)", max_weight=0.0, beta_rule="value_difference_target",
                  description="VBDSQN with Q(s', a') of β taken from the target network (a reading of Eq. 6)"),
    )
}

INITS = ("flax", "torch", "tensorflow")  # dense-layer initialisers (networks._initializers)
CLIPS = ("global_norm", "value")  # "gradients were clipped at 10": by global norm, or each element
MATMUL_DTYPES = ("float32", "bfloat16")

# The keys a `grid` may vary: every hyperparameter that is a traced per-run leaf of
# `runs.HParams`, so a new value is a new number in one compiled program.
GRID_KEYS = ("lr", "adam_b1", "adam_b2", "adam_eps", "max_grad_norm", "gamma", "fixed_beta", "eps_start", "eps_end",
             "eps_decay_steps", "target_period", "eval_epsilon")
# Why each other kind of key cannot vary inside one program.
_NOT_GRID = {
    **dict.fromkeys(("hidden", "init", "clip", "buffer_size", "batch_size", "eval_episodes", "eval_slots",
                     "episode_slots", "chunk_steps", "matmul_dtype", "env", "episode_cap", "backend", "devices"),
                    "it shapes the compiled program (its arrays, loops or environment), so every value needs a "
                    "program of its own: run one config per value"),
    **dict.fromkeys(("total_steps", "total_episodes", "learning_starts"),
                    "it is the step budget every run of a program shares: run one config per value"),
    **dict.fromkeys(("eval_every_episodes", "eval_every_steps", "eval_final"),
                    "it sets when the runs are evaluated, and every grid point is evaluated on the same schedule "
                    "so that their scores compare"),
    "tau": "τ has its own axis: list its values in `tau_sweep`",
    "tau_sweep": "τ has its own axis: list its values in `tau_sweep`",
    **dict.fromkeys(("seed", "seeds", "first_seed"), "seeds have their own axis: set `seeds` (and `first_seed`)"),
    **dict.fromkeys(("name", "algorithms", "tested", "baselines", "grid"),
                    "it is not a hyperparameter of a run (algorithms are their own axis: list them in `algorithms`)"),
}

# Other libraries' names of grid keys, for "did you mean".
_GRID_ALIASES = {"learning_rate": "lr", "discount": "gamma", "target_update_period": "target_period",
                 "epsilon_start": "eps_start", "epsilon_end": "eps_end"}

GridPoint = tuple[tuple[str, Any], ...]  # (key, value) per grid key, in the grid's order


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything that defines an experiment. Frozen: derive, never mutate.

    The runs of an experiment are `algorithms × τ values × seeds`; τ values only
    multiply algorithms that use τ (VBDSQN), whose τ values are `tau` followed by
    `tau_sweep`.
    """

    name: str = "experiment"
    env: str = "CartPole-v1"
    algorithms: tuple[str, ...] = ("dqn", "dsn", "vbdsqn")
    seeds: int = 10
    # Run seeds are first_seed..first_seed+seeds-1: a shard of a larger seed set,
    # trained on its own; `python -m vbdsqn_jax.merge` joins shards into one run
    # directory (run seed s is the same run in every shard layout).
    first_seed: int = 0
    seed: int = 0
    total_steps: int = 100_000
    # An episode budget: each run trains until it has completed this many training
    # episodes (then it stops stepping and learning), with `total_steps` as a cap.
    # null: the step budget alone. With it, `eps_decay_steps` must be stated (ε's
    # schedule is fixed in advance; docs/readings.md).
    total_episodes: int | None = None
    # Steps after which an episode is truncated (and bootstrapped); null keeps the
    # env's registered cap (CartPole-v1 1000, the paper's Δ; MountainCar-v0 200;
    # LunarLander 1000). Evaluation and the random-policy baseline use it too.
    episode_cap: int | None = None
    # Agent (paper, Section 3).
    hidden: tuple[int, ...] = (100, 100)
    # Dense-layer initialisation as each framework's default: tensorflow
    # (Glorot-uniform, zero biases; the paper's framework, so our default), flax
    # (LeCun-normal, zero biases), torch (weights and biases U(±1/sqrt(fan_in))).
    init: str = "tensorflow"
    lr: float = 1e-4
    adam_b1: float = 0.95
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    max_grad_norm: float = 10.0
    # How `max_grad_norm` clips: the gradient's global norm (default) or each element.
    clip: str = "global_norm"
    gamma: float = 0.99
    tau: float = 5.0
    tau_sweep: tuple[float, ...] = ()
    fixed_beta: float = 0.5
    eps_start: float = 0.5
    eps_end: float = 0.01
    eps_decay_steps: int | None = None
    buffer_size: int = 10_000
    batch_size: int = 32
    learning_starts: int = 1_000
    target_period: int = 300
    # Evaluation (greedy unless eval_epsilon > 0).
    eval_every_episodes: int = 100
    eval_episodes: int = 10
    eval_every_steps: int = 0
    eval_final: bool = True
    eval_epsilon: float = 0.0
    # Execution: what sets shapes and loop lengths of the compiled chunk.
    chunk_steps: int = 10_000
    eval_slots: int = 4
    # A run that ends more training episodes than this within one chunk ends the
    # chunk early: 4096 covers a 25,000-step chunk of CartPole's shortest episodes.
    episode_slots: int = 4096
    matmul_dtype: str = "float32"
    # LunarLander's step: native (C++ through XLA FFI, CPU), jax (the JAX port, any
    # device), or auto (native on CPU where it builds). A run directory's config.yaml
    # records the backend actually used; other envs always run in JAX.
    backend: str = "auto"
    # Devices the runs axis is split over; 0 = every local device. Part of the
    # config because XLA:CPU rounds the last bits differently per layout: the same
    # config with the same `devices` gives bit-identical results.
    devices: int = 0
    # The report's comparison (the paper's: VBDSQN against DQN and DSN): Table 3's
    # hypotheses "tested > baseline", the probability of improvement, and the τ
    # figure and table (of `tested`, when it uses τ).
    tested: str = "vbdsqn"
    baselines: tuple[str, ...] = ("dqn", "dsn")
    # A sensitivity grid: keys of GRID_KEYS, each with its values ({lr: [1e-4, 3e-4]}
    # in YAML). The runs are algorithms × τ values × grid points × seeds, one compiled
    # program; a grid key's own value is replaced by the grid's.
    grid: tuple[tuple[str, tuple[float, ...]], ...] = ()

    def __post_init__(self) -> None:
        validate(self, _SOURCE.get())

    @property
    def episode_budget(self) -> bool:
        """Whether runs stop at `total_episodes` training episodes (static: the
        program masks finished runs only when it is on)."""
        return self.total_episodes is not None

    @property
    def decay_steps(self) -> int:
        """Steps over which ε decays linearly: the paper's N, total training steps."""
        return self.total_steps if self.eps_decay_steps is None else self.eps_decay_steps

    @property
    def taus(self) -> tuple[float, ...]:
        """τ values of τ-using algorithms: `tau` first, then the sweep, without repeats."""
        return tuple(dict.fromkeys((float(self.tau), *map(float, self.tau_sweep))))

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(key for key, _ in self.grid)

    @property
    def grid_points(self) -> tuple[GridPoint, ...]:
        """Every combination of the grid's values, the first key varying slowest:
        ((("lr", 1e-4), ("target_period", 100)), ...); one empty point without a grid."""
        return tuple(tuple(zip(self.grid_keys, values)) for values in itertools.product(*(v for _, v in self.grid)))

    @property
    def run_seeds(self) -> range:
        """The run seeds, `first_seed..first_seed+seeds-1`."""
        return range(self.first_seed, self.first_seed + self.seeds)

    @property
    def seed_span(self) -> str:
        """The run seeds in words: "4", or "4–5" for several."""
        seeds = self.run_seeds
        return f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}–{seeds[-1]}"

    def replace(self, **changes: Any) -> "Config":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python values (lists, not tuples) suitable for YAML / JSON."""
        out = dataclasses.asdict(self)
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}
        out["grid"] = {key: list(values) for key, values in self.grid}
        return out


# One line per key, for `python -m vbdsqn_jax.sweep --keys` (a test checks every key has one).
KEY_HELP: dict[str, str] = {
    "name": "the experiment's name (run directories are named after it; default: the config file's stem)",
    "env": f"the environment, one registered in `vbdsqn_jax.envs`: {', '.join(envs.names())}",
    "algorithms": "the algorithms to train, each with every seed (and every τ for τ-using ones)",
    "seeds": "runs per algorithm and τ value",
    "first_seed": "the first run seed: run seeds are first_seed..first_seed+seeds-1 (a shard; see vbdsqn_jax.merge)",
    "seed": "the root seed; every run's key is derived from it and the run seed",
    "total_steps": "env steps per run (with total_episodes: the most a run may take)",
    "total_episodes": "training episodes per run; a run that has them stops (null: total_steps alone)",
    "episode_cap": "steps after which an episode is truncated (null: the env's registered cap)",
    "hidden": "hidden layer widths of the Q-network",
    "init": "dense-layer initialisation: tensorflow (Glorot-uniform), flax (LeCun-normal) or torch",
    "lr": "Adam's learning rate",
    "adam_b1": "Adam's β1",
    "adam_b2": "Adam's β2",
    "adam_eps": "Adam's ε",
    "max_grad_norm": "gradient clipping threshold",
    "clip": "how gradients are clipped: global_norm or value (each element)",
    "gamma": "the discount γ",
    "tau": "VBDSQN's temperature τ of Eq. 6 (the main value)",
    "tau_sweep": "further τ values for τ-using algorithms (the sensitivity sweep)",
    "fixed_beta": "β of the fixed-β mix algorithm",
    "eps_start": "ε of the ε-greedy policy at the start",
    "eps_end": "ε at the end of its linear decay",
    "eps_decay_steps": "env steps over which ε decays (null: total_steps)",
    "buffer_size": "replay buffer capacity per run",
    "batch_size": "minibatch size of an update",
    "learning_starts": "env steps before the first update",
    "target_period": "env steps between hard target-network copies",
    "eval_every_episodes": "evaluate every this many training episodes (0: off)",
    "eval_episodes": "episodes per evaluation",
    "eval_every_steps": "evaluate every this many env steps (0: off)",
    "eval_final": "evaluate at the end of training",
    "eval_epsilon": "ε of the evaluation policy (0: greedy)",
    "chunk_steps": "env steps per compiled chunk (a checkpoint and a progress update after each)",
    "eval_slots": "evaluation snapshots a run holds until they are played (a chunk records 16 times as many points)",
    "episode_slots": "training episodes a run can log within one chunk",
    "matmul_dtype": "matmul precision: float32 or bfloat16",
    "backend": f"the step of an env with a native one ({', '.join(s.name for s in envs.specs() if s.native)}): auto, "
               "native (C++ through XLA FFI, CPU) or jax",
    "devices": "XLA devices the runs are split over (0: every local device)",
    "tested": "the algorithm the report tests against the baselines (Table 3, probability of improvement)",
    "baselines": "the algorithms the tested one is compared with",
    "grid": f"a sensitivity grid, e.g. {{lr: [1e-4, 3e-4]}}: runs for every combination of the values, in one program "
            f"(keys: {', '.join(GRID_KEYS)})",
}


# Where the Config being built comes from, for its validation errors ("config" when
# built in code; the loader sets the file name or "--set").
_SOURCE: contextvars.ContextVar[str] = contextvars.ContextVar("config_source", default="config")

FIELDS: dict[str, dataclasses.Field] = {f.name: f for f in dataclasses.fields(Config)}
_HINTS = typing.get_type_hints(Config)


INT32_MAX = 2**31 - 1  # integer keys become int32 leaves or array dimensions
_INT_FIELDS = tuple(
    name for name, hint in _HINTS.items()
    if hint is int or typing.get_args(hint) in ((int, type(None)), (int, ...))
)


def _fail(source: str, message: str) -> typing.NoReturn:
    raise ConfigError(f"{source}: {message}")


def cut(text: str, limit: int = 60) -> str:
    """text, cut to `limit` characters: error messages echo what a user wrote, never a
    whole 100 kB string."""
    return text if len(text) <= limit else f"{text[: limit - 1]}…"


def show(value: Any, limit: int = 60) -> str:
    """repr(value), cut to `limit` characters."""
    return cut(repr(value), limit)


def validate(config: Config, source: str = "config") -> None:
    """Raises ConfigError naming the first key whose value is out of range."""
    c = config

    def need(ok: bool, key: str, allowed: str) -> None:
        if not ok:
            _fail(source, f"`{key}` is {show(getattr(c, key))}, but it must be {allowed}.")

    # Every integer is held as an int32 (a traced counter or an array dimension): a
    # larger value would wrap silently.
    for key in _INT_FIELDS:
        values = getattr(c, key)
        for v in values if isinstance(values, tuple) else (values,):
            if v is not None and not -INT32_MAX <= v <= INT32_MAX:
                _fail(source, f"`{key}` is {show(v)}, but it must be at most {INT32_MAX:,} in size (it is stored as a 32-bit integer).")
    if c.env not in envs.names():
        _fail(source, f"unknown env {show(c.env)}; valid envs are: {', '.join(envs.names())}.")
    need(len(c.algorithms) > 0, "algorithms", "a non-empty list")
    for name in c.algorithms:
        if name not in ALGORITHMS:
            _fail(source, f"unknown algorithm {show(name)} in `algorithms`; valid algorithms are: {', '.join(ALGORITHMS)}.")
    need(len(set(c.algorithms)) == len(c.algorithms), "algorithms", "a list without repeats")
    need(c.seeds >= 1, "seeds", "at least 1")
    need(c.first_seed >= 0, "first_seed", "a non-negative integer")
    need(c.first_seed + c.seeds <= INT32_MAX, "first_seed", f"such that first_seed + seeds is at most {INT32_MAX:,}")
    need(c.seed >= 0, "seed", "a non-negative integer")
    need(c.total_steps >= 1, "total_steps", "at least 1")
    need(c.total_episodes is None or c.total_episodes >= 1, "total_episodes", "at least 1, or null for the step budget alone")
    if c.total_episodes is not None and c.eps_decay_steps is None:
        _fail(source, "`total_episodes` is set, so ε cannot decay over total_steps (a cap, not the run's length); "
                      "set `eps_decay_steps` to the env steps ε decays over, e.g. 1000000.")
    need(c.episode_cap is None or c.episode_cap >= 1, "episode_cap", "at least 1, or null for the env's own cap")
    need(all(h >= 1 for h in c.hidden), "hidden", "a list of positive layer widths")
    need(c.lr > 0 and math.isfinite(c.lr), "lr", "a positive number")
    need(0 <= c.adam_b1 < 1, "adam_b1", "in [0, 1)")
    need(0 <= c.adam_b2 < 1, "adam_b2", "in [0, 1)")
    need(c.adam_eps > 0, "adam_eps", "positive")
    need(c.max_grad_norm > 0, "max_grad_norm", "positive")
    need(0 <= c.gamma <= 1, "gamma", "in [0, 1]")
    need(c.tau > 0 and math.isfinite(c.tau), "tau", "a positive number (τ > 0)")
    need(all(t > 0 and math.isfinite(t) for t in c.tau_sweep), "tau_sweep", "a list of positive numbers (τ > 0)")
    need(0 <= c.fixed_beta <= 1, "fixed_beta", "in [0, 1]")
    need(0 <= c.eps_start <= 1, "eps_start", "in [0, 1]")
    need(0 <= c.eps_end <= 1, "eps_end", "in [0, 1]")
    need(c.eps_decay_steps is None or c.eps_decay_steps >= 1, "eps_decay_steps", "at least 1, or null for total_steps")
    need(0 <= c.eval_epsilon <= 1, "eval_epsilon", "in [0, 1]")
    need(c.buffer_size >= 1, "buffer_size", "at least 1")
    need(c.batch_size >= 1, "batch_size", "at least 1")
    if c.batch_size > c.buffer_size:
        _fail(source, f"`batch_size` is {c.batch_size}, larger than `buffer_size` {c.buffer_size}; it must be at most the buffer size.")
    need(c.learning_starts >= 0, "learning_starts", "non-negative")
    need(c.target_period >= 1, "target_period", "at least 1")
    need(c.eval_every_episodes >= 0, "eval_every_episodes", "non-negative (0 turns episode-based evaluation off)")
    need(c.eval_episodes >= 1, "eval_episodes", "at least 1")
    need(c.eval_every_steps >= 0, "eval_every_steps", "non-negative (0 turns step-based evaluation off)")
    need(c.chunk_steps >= 1, "chunk_steps", "at least 1")
    need(c.eval_slots >= 2, "eval_slots", "at least 2")
    need(c.episode_slots >= 2, "episode_slots", "at least 2")
    need(c.matmul_dtype in MATMUL_DTYPES, "matmul_dtype", f"one of {', '.join(MATMUL_DTYPES)}")
    need(c.init in INITS, "init", f"one of {', '.join(INITS)}")
    need(c.clip in CLIPS, "clip", f"one of {', '.join(CLIPS)}")
    need(c.backend in envs.BACKENDS, "backend", f"one of {', '.join(envs.BACKENDS)}")
    need(c.devices >= 0, "devices", "a non-negative integer (0 = every local device)")
    if c.tested not in ALGORITHMS:
        _fail(source, f"unknown algorithm {show(c.tested)} in `tested`; valid algorithms are: {', '.join(ALGORITHMS)}.")
    for name in c.baselines:
        if name not in ALGORITHMS:
            _fail(source, f"unknown algorithm {show(name)} in `baselines`; valid algorithms are: {', '.join(ALGORITHMS)}.")
        if name == c.tested:
            _fail(source, f"`baselines` lists {show(name)}, the `tested` algorithm; list the algorithms it is compared with.")
    _validate_grid(c, source)


def _validate_grid(c: Config, source: str) -> None:
    """Each grid key is one of GRID_KEYS, given at least one value, none twice, each
    valid for its key (as the key's own value would be)."""
    seen = set()
    for key, values in c.grid:
        if key in seen:
            _fail(source, f"`grid` lists `{key}` twice; give each key once with all its values.")
        seen.add(key)
        if key not in GRID_KEYS:
            if key in _NOT_GRID:
                _fail(source, f"`grid` cannot vary `{key}`: {_NOT_GRID[key]}.")
            close = difflib.get_close_matches(key, [*GRID_KEYS, *_GRID_ALIASES], n=1, cutoff=0.5)
            close = [_GRID_ALIASES.get(c, c) for c in close]
            hint = f"did you mean `{close[0]}`?" if close else f"the keys a grid can vary are {', '.join(GRID_KEYS)}."
            _fail(source, f"`grid` has the unknown key `{key}`; {hint}")
        if not values:
            _fail(source, f"`grid` gives `{key}` no values; list at least one.")
        if len(set(values)) < len(values):
            _fail(source, f"`grid` lists a value of `{key}` twice ({show(list(values))}); give each value once.")
        for value in values:
            try:
                dataclasses.replace(c, grid=(), **{key: value})
            except ConfigError as err:
                message = str(err).split(": ", 1)[-1]
                _fail(source, f"in `grid`, {message[0].lower()}{message[1:]}")


def evaluates(config: Config) -> bool:
    """Whether the config evaluates at all (the sweep's tables and report need it;
    training alone, e.g. for a benchmark, does not)."""
    return bool(config.eval_every_episodes or config.eval_every_steps or config.eval_final)


def warnings_for(config: Config) -> list[str]:
    """Settings that are valid but rarely meant, as sentences for the user."""
    c = config
    out = []
    if c.total_steps <= c.learning_starts:
        out.append(f"total_steps ({c.total_steps:,}) is not above learning_starts ({c.learning_starts:,}): "
                   "the runs will never update their networks.")
    if c.eps_start < c.eps_end:
        out.append(f"eps_start ({c.eps_start}) is below eps_end ({c.eps_end}): exploration will grow during training.")
    return out


# ---------------------------------------------------------------------------------
# Loading: dict / YAML / `key=value` overrides -> Config, with one-sentence errors.


def _is_number_string(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def _coerce(key: str, value: Any, hint: Any, source: str) -> Any:
    """Converts a YAML value to the field's type, or raises ConfigError.

    PyYAML reads `1e-4` and `1e6` (no dot) as strings, so numeric strings are
    accepted for numbers; an integer field accepts a float only if it is integral.
    """
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner, source)
    if origin is tuple:
        (item, _) = typing.get_args(hint)
        if isinstance(value, (str, int, float)) and not isinstance(value, bool) and item is not str:
            value = [value]
        if isinstance(value, str) and item is str:
            value = [value]
        if not isinstance(value, (list, tuple)):
            _fail(source, f"`{key}` must be a list of {item.__name__}, not {show(value)}.")
        return tuple(_coerce(f"{key}[{i}]", v, item, source) for i, v in enumerate(value))
    if hint is bool:
        if isinstance(value, bool):
            return value
        _fail(source, f"`{key}` must be true or false, not {show(value)}.")
    if hint is int:
        if isinstance(value, str) and _is_number_string(value):
            value = float(value)
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        _fail(source, f"`{key}` must be an integer, not {show(value)}.")
    if hint is float:
        if isinstance(value, str) and _is_number_string(value):
            value = float(value)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        _fail(source, f"`{key}` must be a number, not {show(value)}.")
    if hint is str:
        if isinstance(value, str):
            return value
        _fail(source, f"`{key}` must be a string, not {show(value)}.")
    raise TypeError(f"unsupported field type {hint!r} for {key}")


def _coerce_grid(value: Any, source: str) -> tuple:
    """A YAML grid ({key: [values]}, or {} / null for none) as the Config holds it:
    ((key, (values...)), ...), each value of its key's type."""
    if value is None:
        return ()
    if not isinstance(value, Mapping):
        _fail(source, f"`grid` must map keys to lists of values (e.g. {{lr: [1e-4, 3e-4]}}), not {show(value)}.")
    out = []
    for key, values in value.items():
        key = str(key)
        hint = _HINTS.get(key, float)
        if typing.get_origin(hint) in (typing.Union, types.UnionType):  # eps_decay_steps: int | None
            hint = next(a for a in typing.get_args(hint) if a is not type(None))
        if not isinstance(values, (list, tuple)):
            values = [values]
        out.append((key, tuple(_coerce(f"grid.{key}[{i}]", v, hint, source) if hint in (int, float) else v
                               for i, v in enumerate(values))))
    return tuple(out)


def _check_key(key: str, source: str) -> None:
    if key not in FIELDS:
        close = difflib.get_close_matches(key, FIELDS, n=1, cutoff=0.5)
        hint = f"; did you mean `{close[0]}`?" if close else f"; valid keys are: {', '.join(FIELDS)}."
        _fail(source, f"unknown key `{key}`{hint}")


def from_dict(values: Mapping[str, Any], source: str = "config", base: Config | None = None) -> Config:
    """Builds a validated Config from plain values (as YAML gives them) over `base`."""
    if not isinstance(values, Mapping):
        _fail(source, f"the top level must be a mapping of keys to values, not {type(values).__name__}.")
    changes = {}
    for key, value in values.items():
        key = str(key)
        _check_key(key, source)
        changes[key] = _coerce_grid(value, source) if key == "grid" else _coerce(key, value, _HINTS[key], source)
    token = _SOURCE.set(source)  # so that __post_init__'s validation names this source
    try:
        return dataclasses.replace(base or Config(), **changes)
    finally:
        _SOURCE.reset(token)


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Parses `key=value` strings; values are YAML (`seeds=4`, `algorithms=[dqn,vbdsqn]`)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            _fail("--set", f"`{cut(pair)}` is not of the form key=value.")
        key, text = pair.split("=", 1)
        key = key.strip()
        try:
            out[key] = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError:
            _fail("--set", f"the value of `{key}` is not valid YAML: {show(text)}.")
    return out


def load(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Reads a YAML config file, applies `key=value` overrides, validates.

    A config's `name` defaults to the file's stem.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        _fail(source, "no such config file.")
    try:
        values = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or "cannot be parsed"
        _fail(source, f"malformed YAML{where}: {problem}.")
    if values is None or (isinstance(values, Mapping) and not values):
        _fail(source, "the file has no keys; a config names at least its `env` (see configs/).")
    if isinstance(values, Mapping) and "name" not in values:
        values = {"name": path.stem, **values}
    config = from_dict(values, source)
    if overrides:
        config = from_dict(parse_overrides(overrides), "--set", base=config)
    return config


def keys_table() -> str:
    """Every config key, its default and its meaning, as a plain-text table
    (`python -m vbdsqn_jax.sweep --keys`)."""
    from tabulate import tabulate

    defaults = Config().to_dict()
    rows = [(k, yaml.safe_dump(defaults[k], default_flow_style=True).strip().removesuffix("...").strip(), KEY_HELP[k])
            for k in FIELDS]
    return tabulate(rows, headers=["key", "default", "meaning"])


def with_backend(config: Config, trained: dict | None = None) -> Config:
    """The config with `backend` resolved to the one the run uses (native or jax), so
    config.yaml, the checkpoint and the report record it. `trained`: the config a
    resumed run's checkpoint was written with; the run continues on its backend.
    Raises ConfigError, one sentence, for a backend the env or the machine lacks."""
    want = config.backend
    if trained is not None:
        # Checkpoints from before the native step have no backend: they ran the JAX port.
        was = trained.get("backend", "jax")
        if want == "auto":
            want = was
        elif want != was:
            raise ConfigError(f"this run was trained with the {was} backend and its config.yaml now asks for {want}; "
                              f"a run resumes only on the backend it started with ({was})")
    try:
        return config.replace(backend=envs.resolve_backend(config.env, want))
    except ValueError as err:
        raise ConfigError(str(err)) from None
