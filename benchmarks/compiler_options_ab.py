"""The trainer's step compiled with and without its compiler options, in one process.

    taskset -c 0 python benchmarks/compiler_options_ab.py [--env CartPole-v1] [--runs 50] [--chunks 8]
        [--also xla_cpu_use_fusion_emitters=false ...]

The same code (the working tree's), one device, `--runs` VBDSQN runs, evaluation off,
chunks of 1,000 env steps with one update each, the two compilations alternated chunk
by chunk so that a drift of the machine hits both alike:

- "exact": `devices.TRAINER_COMPILER_OPTIONS` (YNNPACK reductions off: every sum is
  XLA's own loop, whose order does not depend on the runs beside it);
- "default": XLA:CPU's defaults (YNNPACK reductions, rounded by size);
- with `--also KEY=VALUE[;KEY=VALUE]`, one more variant per argument: the trainer's
  options and those (any XLA debug option a jit's `compiler_options` takes), to try
  flags.

Prints the median µs per env step of each; pin it to one core (`taskset`) so that the
other core's load does not enter.
"""

from __future__ import annotations

import argparse
import time

from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--chunks", type=int, default=8, help="timed chunks of each compilation")
    p.add_argument("--also", nargs="*", default=[], metavar="KEY=VALUE[;KEY=VALUE]",
                   help="more variants: the trainer's options plus these XLA options")
    a = p.parse_args(argv)
    use_cpu_cores(1)
    use_unrolled_threefry()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vbdsqn_jax.config import Config
    from vbdsqn_jax.devices import TRAINER_COMPILER_OPTIONS, cpu_kind
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.train import Program

    steps = 1000
    config = Config(env=a.env, algorithms=("vbdsqn",), seeds=a.runs, total_steps=steps * (2 * a.chunks + 4),
                    chunk_steps=steps, eval_every_episodes=0, eval_final=False, episode_slots=steps // 8 + 2,
                    devices=1, learning_starts=1000)
    exp = Experiment(config)
    args = (exp.hparams, exp.budget, jnp.int32(steps))
    variants = {}
    options_of = {"exact": TRAINER_COMPILER_OPTIONS, "default": {}}
    for extra in a.also:  # KEY=VALUE, or several joined by ";"
        options = dict(TRAINER_COMPILER_OPTIONS)
        for item in extra.split(";"):
            key, _, value = item.partition("=")
            options[key] = {"true": True, "false": False}.get(value.lower(), value)  # XLA wants real bools
        options_of[f"exact+{extra}"] = options
    for name, options in options_of.items():
        chunk = jax.jit(Program.run_chunk, static_argnums=0, donate_argnums=1, compiler_options=options)
        state = exp.init()
        compiled = chunk.lower(exp.program, state, *args).compile()
        state, m = compiled(state, *args)  # fills the buffer past learning_starts
        jax.block_until_ready(m)
        variants[name] = {"compiled": compiled, "state": state, "times": []}
    for _ in range(a.chunks):
        for v in variants.values():
            t0 = time.perf_counter()
            v["state"], m = v["compiled"](v["state"], *args)
            jax.block_until_ready(m)
            v["times"].append(time.perf_counter() - t0)
    print(f"# {a.env}, {a.runs} runs on one device, {cpu_kind()}")
    for name, v in variants.items():
        t = float(np.median(v["times"]))
        print(f"{name:8s}\n    median {t / steps * 1e6:7,.0f} µs/step  {a.runs * steps / t:8,.0f} updates/s  "
              f"chunks {[round(x, 2) for x in v['times']]}")


if __name__ == "__main__":
    main()
