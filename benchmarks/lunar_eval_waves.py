"""What the evaluation's waves buy: snapshots played one run's worth at a time, or all at once.

    python benchmarks/lunar_eval_waves.py RUN_DIR [--runs 10] [--used 1 2 4] [--repeats 3]

`evaluation.evaluate` plays a chunk's snapshots in waves of one per run (`wave` = runs),
so a chunk that took one snapshot per run plays one wave whatever `eval_slots` is.
The alternative is one wave of every slot (`wave` = runs x eval_slots): unused slots
then step nothing (their lanes start dead), but the policy still runs on their lanes
every turn, while two used slots share one loop instead of two. This script times one
evaluation of RUN_DIR's checkpoint networks with 1, 2 and 4 slots used per run, both
ways, in one process on one XLA device (pin it with `taskset -c 0` and keep other work
off the machine), and checks that both give the same returns.

Writes benchmarks/results/lunar_eval_waves.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def slots_used(slots, params, used: int):
    """Eval slots [run, slot, ...] whose first `used` slots of every run hold `params`
    [run, ...], at distinct steps (so each slot plays its own episodes)."""
    import jax
    import jax.numpy as jnp

    n_slots = slots.env_step.shape[1]
    held = jax.tree.map(lambda s, p: jnp.broadcast_to(p[:, None], s.shape).astype(s.dtype), slots.params, params)
    steps = jnp.broadcast_to(jnp.arange(n_slots, dtype=slots.env_step.dtype) * 1000 + 1, slots.env_step.shape)
    return slots.replace(count=jnp.full_like(slots.count, used), params=held, env_step=steps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--used", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "lunar_eval_waves.json"))
    args = ap.parse_args(argv)

    from vbdsqn_jax import use_cpu_cores, use_unrolled_threefry

    use_cpu_cores()
    use_unrolled_threefry()
    import jax

    from vbdsqn_jax.runner import Runner
    from vbdsqn_jax.config import load
    from vbdsqn_jax.devices import cpu_kind
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.rundir import CHECKPOINT, CONFIG

    config = load(args.run_dir / CONFIG)
    runner = Runner.restore(args.run_dir / CHECKPOINT, config)
    experiment = Experiment(load(args.run_dir / CONFIG, ["devices=1"]))
    device = jax.devices()[0]
    first = lambda tree: jax.tree.map(lambda x: jax.device_put(x[: args.runs], device), tree)  # noqa: E731
    start, hp = first(runner.state), first(experiment.hparams)
    n_slots = config.eval_slots
    ways = {"waves": None, "one wave": args.runs * n_slots}
    evaluate = {name: jax.jit(lambda s, k, h, w=w: experiment.program.evaluate(s, k, h, wave=w)) for name, w in ways.items()}
    rows = []
    for used in args.used:
        slots = slots_used(start.eval_slots, start.params, min(used, n_slots))
        returns, seconds = {}, {name: [] for name in ways}
        for name, fn in evaluate.items():
            returns[name] = np.asarray(jax.block_until_ready(fn(slots, start.eval_key, hp)))  # compile + warm-up
        for _ in range(args.repeats):
            for name, fn in evaluate.items():  # alternate the two ways
                t = time.perf_counter()
                jax.block_until_ready(fn(slots, start.eval_key, hp))
                seconds[name].append(time.perf_counter() - t)
        med = {name: float(np.median(s)) for name, s in seconds.items()}
        same = bool(np.array_equal(returns["waves"], returns["one wave"]))
        rows.append(dict(used=used, seconds=seconds, median_s=med, one_wave_over_waves=med["one wave"] / med["waves"],
                         returns_identical=same))
        print(f"{used} of {n_slots} slots used per run: waves {med['waves']:.2f} s, one wave {med['one wave']:.2f} s "
              f"({med['one wave'] / med['waves']:.2f}x); returns {'identical' if same else 'DIFFER'}", flush=True)

    from _timing import write_json

    write_json(dict(cpu=cpu_kind(), run_dir=str(args.run_dir), runs=args.runs,
                    eval_slots=n_slots, eval_episodes=config.eval_episodes, rows=rows, load=os.getloadavg()[0]),
               args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
