"""How many evaluation lanes are alive per turn, and what the sub-batch width costs.

    python benchmarks/lunar_eval_lanes.py RUN_DIR [--runs 50] [--capacities 64 256 1024]

The greedy evaluation steps only the live episodes, the env's `EnvSpec.lane_capacity` at a
time (see `evaluation.evaluate`). Whether a different width, or one chosen per turn
from the number of live episodes, would pay depends on how the live count falls
during a wave. This script answers both from a run directory's checkpoint, for two
sets of networks: the checkpoint's (late in training) and freshly initialised ones
(what the first evaluation points see).

1. The live-lane profile: one evaluation point of `--runs` runs (slot 0 of each run
   holds the network), the number of live lanes recorded at every turn of the loop.
2. The evaluation timed at each `--capacities` width, each in its own process on
   one XLA device (one core's share of the sweep: pin the script with `taskset -c 0`
   and keep other work off the machine), rounds alternating the widths.
3. From both, the cost per sub-batch call at each width, and the predicted time of
   an evaluation that picks the width per turn (the cheapest way to cover the live
   lanes with the measured widths); and whether every width gave the same returns
   (it must, for widths that are multiples of 16 and at most the wave's lanes).

Writes benchmarks/results/lunar_eval_lanes.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
NETWORKS = ("checkpoint", "init")


def one_evaluation_point(slots, params):
    """Eval slots [run, slot, ...] whose slot 0 of every run holds `params` [run, ...]
    and is the only one used: one evaluation point of every run."""
    import jax
    import jax.numpy as jnp

    return slots.replace(count=jnp.ones_like(slots.count),
                         params=jax.tree.map(lambda s, p: s.at[:, 0].set(p), slots.params, params))


def child(run_dir: Path, runs: int, capacity: int, repeats: int, profile: bool) -> dict:
    """Times (and with `profile`, records the live lanes of) one evaluation point."""
    from vbdsqn_jax import use_cpu_cores, use_unrolled_threefry

    use_cpu_cores()  # as the run directory was saved; only the first device computes
    use_unrolled_threefry()
    import jax
    import jax.numpy as jnp

    import dataclasses

    from vbdsqn_jax import envs, lanes, rollout
    from vbdsqn_jax.runner import Runner
    from vbdsqn_jax.config import load
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.rundir import CONFIG

    for name in ("LunarLander-v2", "LunarLander-v3"):  # one capacity per child process
        envs.register(dataclasses.replace(envs.spec(name), lane_capacity=capacity), replace=True)
    counts: list[int] = []
    if profile:
        # Spy on the evaluation's own calls only (the env uses lanes internally too).
        def spy(pred, fn, args, default, cap=None):
            jax.debug.callback(lambda n: counts.append(int(n)), jnp.sum(pred))
            return lanes.where_lanes(pred, fn, args, default, cap)

        rollout.lanes = types.SimpleNamespace(**{**vars(lanes), "where_lanes": spy})

    runner = Runner.restore(run_dir / "checkpoint.npz", load(run_dir / CONFIG))
    experiment = Experiment(load(run_dir / CONFIG, ["devices=1"]))
    device = jax.devices()[0]
    first = lambda tree: jax.tree.map(lambda x: jax.device_put(x[:runs], device), tree)  # noqa: E731
    start, hp = first(runner.state), first(experiment.hparams)
    evaluate = jax.jit(experiment.program.evaluate)
    out = {}
    for name in NETWORKS:
        params = start.params if name == "checkpoint" else first(experiment.init()).params
        one = one_evaluation_point(start.eval_slots, params)
        t = time.perf_counter()
        returns = jax.block_until_ready(evaluate(one, start.eval_key, hp))
        first_s = time.perf_counter() - t
        live = counts[1:]  # the first call is the wave's reset
        counts.clear()
        times = []
        for _ in range(0 if profile else repeats):
            t = time.perf_counter()
            jax.block_until_ready(evaluate(one, start.eval_key, hp))
            times.append(time.perf_counter() - t)
        out[name] = dict(first_call_s=first_s, seconds=times, live=live,
                         mean_return=float(np.asarray(returns)[:, 0].mean()))
    return out


def calls(live: list[int], width: int) -> int:
    return sum(math.ceil(n / width) for n in live)


@functools.lru_cache(maxsize=None)
def _cheapest(n: int, costs: tuple[tuple[int, float], ...]) -> float:
    """Cheapest cover of n live lanes by sub-batches of the given (width, cost) kinds."""
    if n <= 0:
        return 0.0
    return min(c + _cheapest(n - w, costs) for w, c in costs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--runs", type=int, default=50, help="runs evaluated (default 50: one core's share of 100)")
    ap.add_argument("--capacities", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "lunar_eval_lanes.json"))
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(args.run_dir, args.runs, args.child, args.repeats, args.profile)))
        return 0

    def run(capacity: int, profile: bool) -> dict:
        cmd = [sys.executable, __file__, str(args.run_dir), "--child", str(capacity), "--runs", str(args.runs),
               "--repeats", str(args.repeats)] + (["--profile"] if profile else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    profile = run(max(args.capacities), profile=True)
    live = {name: profile[name]["live"] for name in NETWORKS}
    for name in NETWORKS:
        n = np.array(live[name])
        print(f"{name} networks: {len(n)} turns, {n.sum():,} lane-steps over {args.runs * 50:,} lanes; live lanes "
              f"min {n.min()} median {np.median(n):.0f}; turns with <= 64 / 256 live: "
              f"{(n <= 64).sum()} / {(n <= 256).sum()}", flush=True)

    seconds: dict[str, dict[int, list[float]]] = {name: {w: [] for w in args.capacities} for name in NETWORKS}
    first_call_s: dict[str, dict[int, float]] = {name: {} for name in NETWORKS}
    mean_return: dict[str, dict[int, float]] = {name: {} for name in NETWORKS}
    for rnd in range(args.rounds):
        for w in args.capacities:
            rec = run(w, profile=False)
            for name in NETWORKS:
                seconds[name][w] += rec[name]["seconds"]
                first_call_s[name][w] = rec[name]["first_call_s"]  # compile + first call
                mean_return[name][w] = rec[name]["mean_return"]
                print(f"round {rnd + 1}: width {w:5d}, {name} networks: "
                      f"{np.median(rec[name]['seconds']):.2f} s per evaluation point", flush=True)

    summary = {}
    for name in NETWORKS:
        med = {w: float(np.median(seconds[name][w])) for w in args.capacities}
        per_call = {w: med[w] / calls(live[name], w) for w in args.capacities}
        costs = tuple((w, per_call[w]) for w in args.capacities)
        picked = sum(_cheapest(n, costs) for n in live[name])
        best = min(med, key=med.get)
        # The width must not change a single return: each lane's arithmetic is its own
        # as long as every width is a whole number of 16-lane vectors (a sub-batch is
        # never wider than the wave's --runs x 50 lanes, so keep those >= the widths).
        same = len({mean_return[name][w] for w in args.capacities} | {profile[name]["mean_return"]}) == 1
        summary[name] = dict(seconds=med, ms_per_call={w: 1000 * c for w, c in per_call.items()},
                             first_call_s=first_call_s[name], mean_return=mean_return[name],
                             returns_identical_across_widths=same,
                             predicted_per_turn_width_s=picked, best_fixed_width=best,
                             per_turn_over_best_fixed=picked / med[best])
        print(f"{name} networks: " + ", ".join(f"width {w}: {med[w]:.2f} s ({1000 * per_call[w]:.2f} ms/call)"
                                              for w in args.capacities)
              + f"; width picked per turn (predicted): {picked:.2f} s, {picked / med[best]:.2f}x the best fixed width"
              + ("; returns identical at every width" if same else "; returns differ between widths"))
    from _timing import write_json

    write_json(dict(cpu=platform.processor() or platform.machine(), run_dir=str(args.run_dir), runs=args.runs,
                    live_lanes=live, seconds=seconds, summary=summary, load=os.getloadavg()[0]), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
