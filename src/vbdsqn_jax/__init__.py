"""vbdsqn-jax: VBDSQN, DQN and Deep Sarsa as one vmapped, jit-compiled JAX program.

Loss functions (rlax style, one transition each; batch with `jax.vmap`):
`q_learning`, `double_q_learning`, `sarsa`, `value_difference_beta`, `vbdsqn`,
`mixed_td_error`, and the batched `mixed_td_errors` / `mse_loss`.

Training: `Config` → `run_experiment(config)` → `Results` (arrays and DataFrames).
On a multi-core CPU call `use_cpu_cores()` right after import, before JAX runs
anything, so the runs of an experiment are spread over the cores.
"""

from vbdsqn_jax.config import ALGORITHMS, Config, ConfigError
from vbdsqn_jax.losses import (
    double_q_learning,
    mixed_td_error,
    mixed_td_errors,
    mse_loss,
    q_learning,
    sarsa,
    value_difference_beta,
    vbdsqn,
)
from vbdsqn_jax.results import Results
from vbdsqn_jax.run import Runner, run_experiment
from vbdsqn_jax.train import Experiment, use_cpu_cores

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "Config",
    "ConfigError",
    "Experiment",
    "Results",
    "Runner",
    "double_q_learning",
    "mixed_td_error",
    "mixed_td_errors",
    "mse_loss",
    "q_learning",
    "run_experiment",
    "sarsa",
    "use_cpu_cores",
    "value_difference_beta",
    "vbdsqn",
]
