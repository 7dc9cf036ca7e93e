"""vbdsqn-jax: VBDSQN, DQN and Deep Sarsa as one vmapped, jit-compiled JAX program.

Loss functions (rlax style, one transition each; batch with `jax.vmap`):
`q_learning`, `double_q_learning`, `sarsa`, `value_difference_beta`, `vbdsqn`,
`mixed_td_error`, `adaptive_td_error` (the one the trainer vmaps: any algorithm of
the family, β from a rule of `BETA_RULES`), and `mse_loss`.

Training: `Config` → `run_experiment(config)` → `Results` (arrays and DataFrames);
`RunDir(path)` reads and writes a run directory (the sweep's output).
On a multi-core CPU call `use_cpu_cores()` right after import, before JAX runs
anything, so the runs of an experiment are spread over the cores; on CPU,
`use_unrolled_threefry()` makes the PRNG faster for every program of the process
(same bits; the sweep CLI calls both).
"""

from vbdsqn_jax.config import ALGORITHMS, Config, ConfigError
from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.losses import (
    BETA_RULES,
    TargetCoefficients,
    adaptive_td_error,
    double_q_learning,
    mixed_td_error,
    mse_loss,
    q_learning,
    sarsa,
    value_difference_beta,
    vbdsqn,
)
from vbdsqn_jax.results import Results
from vbdsqn_jax.runner import Runner, run_experiment
from vbdsqn_jax.rundir import RunDir

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "BETA_RULES",
    "Config",
    "ConfigError",
    "Experiment",
    "Results",
    "RunDir",
    "Runner",
    "TargetCoefficients",
    "adaptive_td_error",
    "double_q_learning",
    "mixed_td_error",
    "mse_loss",
    "q_learning",
    "run_experiment",
    "sarsa",
    "use_cpu_cores",
    "use_unrolled_threefry",
    "value_difference_beta",
    "vbdsqn",
]
