"""What one small-batch LunarLander step costs, split into the velocity iterations
and everything else.

    taskset -c 0 python benchmarks/lunar_step_latency.py [--envs 50]
        [--velocity-iterations 90 180 360] [--repeats 5] [--rounds 2]

The trainer's acting step runs ~50 worlds per core (100 runs on 2 cores), where a
batched env step is latency-bound: its cost is its kernel count more than its
width. This times `jax.vmap(env.step)` (auto-reset, random actions, 100 steps per
`lax.scan` call, after a 300-step warm-up) at `--envs` worlds on one XLA device for
each velocity-iteration count, with position iterations at gymnasium's 60. A
straight-line fit of ms/step against the count splits the step into a per-iteration
cost (slope: the island's, the TOI sub-steps' and the resets' velocity sweeps) and
the rest (intercept: collision, TOI root finding, position iterations, resets,
observation and reward). Pin it to one core (`taskset -c 0`): one unpinned device on
a 2-core machine runs ~1.7x slower. Every setting compiles its own program, in its
own process, and the settings alternate over `--rounds` so that drift of the
machine's speed hits them all alike; reports medians. Writes
benchmarks/results/lunar_step_latency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
from _timing import write_json

HERE = os.path.dirname(os.path.abspath(__file__))


def one_setting(envs: int, velocity_iterations: int, repeats: int) -> dict:
    """ms per batched step at one setting (runs in a child process)."""
    import jax

    from lunar_lander_speed import random_rollout

    from vbdsqn_jax.envs.lunar_lander import LunarLander

    env = LunarLander(velocity_iterations, 60)
    params = env.default_params
    run = jax.jit(random_rollout(env, envs, 100))
    state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), envs), params)[1]
    t = time.perf_counter()
    state, _ = jax.block_until_ready(run(state, jax.random.key(1)))
    compile_s = time.perf_counter() - t
    for i in range(2):  # the rest of the 300-step warm-up
        state, _ = jax.block_until_ready(run(state, jax.random.key(2 + i)))
    walls = []
    for r in range(repeats):
        t = time.perf_counter()
        state, _ = jax.block_until_ready(run(state, jax.random.key(100 + r)))
        walls.append(time.perf_counter() - t)
    return dict(velocity_iterations=velocity_iterations, envs=envs, compile_s=compile_s,
                ms_per_step=1000 * float(np.median(walls)) / 100, load=os.getloadavg()[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=50)
    ap.add_argument("--velocity-iterations", type=int, nargs="+", default=[90, 180, 360])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "lunar_step_latency.json"))
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(one_setting(args.envs, args.child, args.repeats)))
        return 0

    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "--xla_force_host_platform_device_count=1")}
    samples: dict[int, list[dict]] = {vi: [] for vi in args.velocity_iterations}
    for rnd in range(args.rounds):
        for vi in args.velocity_iterations:
            cmd = [sys.executable, __file__, "--child", str(vi), "--envs", str(args.envs),
                   "--repeats", str(args.repeats)]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            rec = json.loads(out.strip().splitlines()[-1])
            samples[vi].append(rec)
            print(f"round {rnd + 1}: {vi:4d} velocity iterations  {rec['ms_per_step']:.3f} ms/step"
                  f"  (compile {rec['compile_s']:.0f} s, load {rec['load']:.2f})", flush=True)
    vis = np.array(args.velocity_iterations, float)
    ms = np.array([np.median([s["ms_per_step"] for s in samples[vi]]) for vi in args.velocity_iterations])
    slope, intercept = np.polyfit(vis, ms, 1) if len(vis) > 1 else (float("nan"), float("nan"))
    print(f"{args.envs} worlds: {1000 * slope:.2f} µs per velocity iteration, {intercept:.3f} ms/step besides"
          f" (at 180: {180 * slope / (180 * slope + intercept):.0%} of the step in velocity iterations)")
    write_json(dict(
        cpu=platform.processor() or platform.machine(), envs=args.envs, samples=samples,
        median_ms_per_step={str(int(v)): float(m) for v, m in zip(vis, ms)},
        us_per_velocity_iteration=1000 * float(slope), ms_per_step_besides=float(intercept),
    ), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
