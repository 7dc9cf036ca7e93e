"""LunarLander sweep throughput beside the same-shaped CartPole sweep, one invocation.

    python benchmarks/lunar_sweep_speed.py                       # 20 runs x 150k steps each
    python benchmarks/lunar_sweep_speed.py --seeds 20 --total-steps 100000
    python benchmarks/lunar_sweep_speed.py --backend jax   # LunarLander on the JAX port

Both sweeps are `configs/lunar.yaml` (the paper's protocol: 50 greedy episodes every
100 training episodes, DQN, DSN, VBDSQN and the τ sweep) with only `env` changed, and
`--seeds`, `--total-steps`, `--chunk-steps` applied to both. The first chunk compiles
the program and is reported apart (compile + first chunk); throughput is env steps
summed over runs per second over the remaining chunks, training and evaluation
together (evaluation steps are not counted as env steps, so evaluation shows as a
lower rate). LunarLander runs on `--backend` (auto: the native step on CPU where it
builds). Writes benchmarks/results/lunar_sweep_speed.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from _timing import write_json

from vbdsqn_jax import use_cpu_cores

use_cpu_cores()

import jax  # noqa: E402

from vbdsqn_jax.config import load  # noqa: E402
from vbdsqn_jax.devices import cpu_kind  # noqa: E402
from vbdsqn_jax.experiment import Experiment  # noqa: E402
from vbdsqn_jax.runner import Runner  # noqa: E402


def load_average() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def measure(config) -> dict:
    runner = Runner(Experiment(config))
    t = time.perf_counter()
    runner.run_chunk()
    first = time.perf_counter() - t
    start_steps = int(runner.env_steps.sum())
    evals_before = len(runner.records["evaluations"]["run"])
    t, c = time.perf_counter(), time.process_time()
    chunks = 0
    while not runner.done:
        runner.run_chunk()
        chunks += 1
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    steps = int(runner.env_steps.sum()) - start_steps
    episodes = len(runner.records["evaluations"]["run"]) - evals_before
    return dict(
        env=config.env, backend=runner.experiment.program.env_backend, runs=runner.experiment.num_runs, devices=runner.experiment.num_devices,
        compile_and_first_chunk_s=first, timed_chunks=chunks, timed_env_steps=steps,
        timed_s=wall, cpu_s=cpu, env_steps_per_s=steps / wall if wall > 0 else float("nan"),
        evaluations_in_timed_chunks=episodes, load=load_average(),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/lunar.yaml")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--total-steps", type=int, default=150_000)
    ap.add_argument("--chunk-steps", type=int, default=25_000)
    ap.add_argument("--envs", nargs="+", default=["LunarLander-v2", "CartPole-v1"])
    ap.add_argument("--backend", default="auto", choices=["auto", "native", "jax"], help="LunarLander's step")
    ap.add_argument("--out", default="benchmarks/results/lunar_sweep_speed.json")
    args = ap.parse_args(argv)
    report = dict(
        jax=jax.__version__, cpu=cpu_kind(),
        devices=[str(d) for d in jax.devices()], device_kind=jax.devices()[0].device_kind,
        args=vars(args), sweeps=[],
    )
    print(f"devices: {len(jax.devices())} x {jax.devices()[0].device_kind} ({jax.default_backend()})", flush=True)
    for env in args.envs:
        config = load(args.config, [
            f"env={env}", f"seeds={args.seeds}", f"total_steps={args.total_steps}",
            f"chunk_steps={args.chunk_steps}",
        ] + ([f"backend={args.backend}"] if env.startswith("LunarLander") else []))
        r = measure(config)
        report["sweeps"].append(r)
        print(f"{env}: {r['runs']} runs on {r['devices']} device(s): {r['env_steps_per_s']:,.0f} env-steps/s "
              f"summed ({r['timed_env_steps']:,} steps in {r['timed_s']:.0f} s, {r['evaluations_in_timed_chunks']} "
              f"evaluations; compile + first chunk {r['compile_and_first_chunk_s']:.0f} s; load {r['load']})",
              flush=True)
    rates = {r["env"]: r["env_steps_per_s"] for r in report["sweeps"]}
    if len(rates) == 2:
        a, b = args.envs
        report["ratio"] = rates[a] / rates[b]
        print(f"{a} / {b}: {report['ratio']:.2f}")
    write_json(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
