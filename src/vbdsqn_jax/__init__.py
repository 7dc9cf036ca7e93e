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

import importlib

# The public API, loaded on first use (PEP 562): `import vbdsqn_jax` stays cheap, so
# `python -m vbdsqn_jax.sweep` reaches its own first line (where it takes over the stop
# signals) before jax is imported.
_EXPORTS = {
    "ALGORITHMS": "config", "Config": "config", "ConfigError": "config",
    "use_cpu_cores": "devices", "use_unrolled_threefry": "devices",
    "Experiment": "experiment",
    "BETA_RULES": "losses", "TargetCoefficients": "losses", "adaptive_td_error": "losses",
    "double_q_learning": "losses", "mixed_td_error": "losses", "mse_loss": "losses", "q_learning": "losses",
    "sarsa": "losses", "value_difference_beta": "losses", "vbdsqn": "losses",
    "Results": "results",
    "Runner": "runner", "run_experiment": "runner",
    "RunDir": "rundir",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"vbdsqn_jax.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'vbdsqn_jax' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_EXPORTS])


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
