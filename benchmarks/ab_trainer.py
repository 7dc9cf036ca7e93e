"""A/B timing of the trainer's fast paths (train.FUSED_ONLINE_PASS, train.UNROLLED_THREEFRY).

Every variant is compiled first (the switches are read at trace time), then all are
timed round-robin for `--repeats` rounds, so machine noise hits each alike; medians.
Also checks that every variant computes the same parameters as the plain path after
the warm-up chunk (the switches change the arithmetic's grouping, not its meaning).

Usage: .venv/bin/python benchmarks/ab_trainer.py [--runs 10] [--batch 32] [--chunk 3000]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import train
from vbdsqn_jax.config import Config

SWITCHES = ("FUSED_ONLINE_PASS", "UNROLLED_THREEFRY")


def variants():
    yield "plain", {k: False for k in SWITCHES}
    for k in SWITCHES:
        yield f"only {k}", {**{j: False for j in SWITCHES}, k: True}
    for k in SWITCHES:
        yield f"all but {k}", {**{j: True for j in SWITCHES}, k: False}
    yield "all", {k: True for k in SWITCHES}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--chunk", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--algorithm", default="vbdsqn")
    p.add_argument("--eval-every-episodes", type=int, default=0)
    p.add_argument("--matmul-dtype", default="float32")
    a = p.parse_args(argv)
    cfg = Config(env="CartPole-v1", algorithms=(a.algorithm,), seeds=a.runs, total_steps=a.chunk * 1000,
                 batch_size=a.batch, chunk_steps=a.chunk, eval_every_episodes=a.eval_every_episodes,
                 eval_final=False, episode_slots=a.chunk // 8 + 2, matmul_dtype=a.matmul_dtype)
    saved = {k: getattr(train, k) for k in SWITCHES}
    runs = {}
    for name, sw in variants():
        for k, v in sw.items():
            setattr(train, k, v)
        jax.clear_caches()  # the switches are read at trace time; jit caches by Static
        exp = train.Experiment(cfg)
        train.use_threefry_lowering(sw["UNROLLED_THREEFRY"])  # process-wide: set per variant
        state = exp.init()
        extra = (exp.hparams, jnp.int32(a.chunk))
        t0 = time.perf_counter()
        f = train._run_chunk.lower(exp.program, state, *extra).compile()
        ct = time.perf_counter() - t0
        state, m = f(state, *extra)
        jax.block_until_ready(m)
        runs[name] = dict(extra=extra, f=f, state=state, compile=ct, times=[], cpu=[],
                          p0=jax.tree.map(np.asarray, state.params))
    for k, v in saved.items():
        setattr(train, k, v)
    ref = runs["plain"]["p0"]
    load0 = os.getloadavg()[0]
    for _ in range(a.repeats):
        for r in runs.values():
            t0, c0 = time.perf_counter(), time.process_time()
            r["state"], m = r["f"](r["state"], *r["extra"])
            jax.block_until_ready(m)
            r["times"].append(time.perf_counter() - t0)
            r["cpu"].append(time.process_time() - c0)
    print(f"runs {a.runs}, batch {a.batch}, chunk {a.chunk}, {a.algorithm}, eval_every_episodes "
          f"{a.eval_every_episodes}, {a.matmul_dtype}; load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    # On this shared 2-core machine wall time swings ±25 % with the other users' load;
    # the process's CPU time (all threads) is the steadier measure of the work done.
    print("| variant | env-steps/s summed (wall) | vs plain | env-steps per CPU-s | vs plain | CPU/wall "
          "| compile s | max abs Δparam after warm-up chunk |")
    print("|---|---|---|---|---|---|---|---|")
    base = cbase = None
    for name, r in runs.items():
        sps = a.runs * a.chunk / float(np.median(r["times"]))
        cps = a.runs * a.chunk / float(np.median(r["cpu"]))
        base, cbase = base or sps, cbase or cps
        util = float(np.sum(r["cpu"]) / np.sum(r["times"]))
        dp = max(float(np.max(np.abs(x - y))) for x, y in zip(jax.tree.leaves(r["p0"]), jax.tree.leaves(ref)))
        print(f"| {name} | {sps:,.0f} | {sps / base:.2f}× | {cps:,.0f} | {cps / cbase:.2f}× | {util:.2f} "
              f"| {r['compile']:.1f} | {dp:.1e} |")


if __name__ == "__main__":
    main()
