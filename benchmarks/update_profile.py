"""Where one training step's microseconds go: the compiled program's kernels, counted and timed.

    taskset -c 0 python benchmarks/update_profile.py [--env CartPole-v1] [--runs 50] [--steps 1000] [--kernels 40]

One XLA device (one core's share of a sweep's runs: 50 of 100 on 2 cores), VBDSQN
runs at the paper's shape (2 × 100, batch 32, buffer 10,000), evaluation off. After a
warm-up chunk that fills the buffer past learning starts:

1. the optimised HLO of the chunk: per loop body and per branch of the update's
   `lax.cond`, how many fusions, dot calls (library GEMMs: `ynn_fusion`s and `dot`s)
   and copies run per step;
2. a `jax.profiler` trace of one chunk of `--steps` steps, its kernel events summed by
   the JAX operation they came from (the HLO's `op_name`), in µs per step. The
   profiler's per-kernel events cost a little each, so read shares, not absolutes;
   with `--kernels N`, also the N slowest kernels themselves, each with its HLO
   instruction, kind and output shape (what a 100 x 100 Adam pass or a transpose
   costs is read off here);
3. the step without updates (learning never starts): what acting, the env and the
   buffer write cost.

Prints both; writes nothing. benchmarks/README.md has what it showed.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry

use_cpu_cores(1)
use_unrolled_threefry()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vbdsqn_jax.config import Config  # noqa: E402
from vbdsqn_jax.experiment import Experiment  # noqa: E402


def computations(hlo: str) -> dict[str, list[str]]:
    out, current = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            current = m.group(1)
            out[current] = []
        elif current:
            out[current].append(line)
    return out


def op_counts(lines: list[str]) -> collections.Counter:
    c = collections.Counter()
    for line in lines:
        m = re.match(r"\s+(?:ROOT )?%([\w.\-]+) = \S+ ([a-z][\w\-]*)\(", line)
        if m:
            c["ynn GEMM" if m.group(1).startswith("ynn_fusion") and "dot" in line else m.group(2)] += 1
    return c


def compiled_chunk(env: str, runs: int, steps: int, learning_starts: int):
    config = Config(env=env, algorithms=("vbdsqn",), seeds=runs, total_steps=steps * 10, chunk_steps=steps,
                    eval_every_episodes=0, eval_final=False, episode_slots=steps // 8 + 2, devices=1,
                    learning_starts=learning_starts)
    exp = Experiment(config)
    state = exp.init()
    compiled = exp.lower(state).compile()
    extra = (exp.hparams, exp.budget, jnp.int32(steps))
    state, m = compiled(state, *extra)
    jax.block_until_ready(m)
    return compiled, state, extra


def timed(compiled, state, extra, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = compiled(state, *extra)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return state, float(np.median(times))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--kernels", type=int, default=0, help="also list the N slowest kernels with their shapes")
    a = p.parse_args(argv)

    compiled, state, extra = compiled_chunk(a.env, a.runs, a.steps, 1000)
    hlo = compiled.as_text()
    comps = computations(hlo)
    print(f"# {a.env}, {a.runs} runs on one device, jax {jax.__version__}\n\nkernels per step (optimised HLO):")
    for name, lines in comps.items():
        c = op_counts(lines)
        if c["fusion"] + c["dot"] + c["ynn GEMM"] > 15:
            print(f"  {name[:48]:48s} fusions {c['fusion']:3d} (GEMMs {c['ynn GEMM']:2d})  dots {c['dot']:2d}  "
                  f"copies {c['copy']:2d}  conds {c['conditional']}")

    state, t = timed(compiled, state, extra)
    print(f"\nstep: {t / a.steps * 1e6:,.0f} µs ({a.runs * a.steps / t:,.0f} updates/s)")

    names = {m.group(1): m.group(2) for m in re.finditer(r'^\s+(?:ROOT )?%([\w.\-]+) = .*?metadata=\{op_name="([^"]*)"', hlo, re.M)}
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            state, m = compiled(state, *extra)
            jax.block_until_ready(m)
        events = json.load(gzip.open(glob.glob(d + "/**/*.trace.json.gz", recursive=True)[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    by_op, by_kernel = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in names and not e["name"].startswith(("cond", "while")):
            op = re.sub(r"^jit\(run_chunk\)/while/body/", "", names[e["name"]])
            by_op[re.sub(r"^cond/branch_1_fun/", "update: ", op)] += e["dur"]
            by_kernel[e["name"]] += e["dur"]
    total = sum(by_op.values())
    print(f"\nkernel time by JAX operation (µs per step; {total / a.steps:,.0f} µs of kernels in all):")
    for op, us in by_op.most_common(25):
        print(f"  {us / a.steps:8.1f}  {100 * us / total:5.1f} %  {op[:110]}")

    if a.kernels:
        shapes = {m.group(1): (m.group(3), m.group(2)) for m in re.finditer(
            r"^\s+(?:ROOT )?%([\w.\-]+) = (\S+?) ([a-z][\w\-]*)\(", hlo, re.M)}
        print(f"\nthe {a.kernels} slowest kernels (µs per step, instruction, kind, output shape):")
        for name, us in by_kernel.most_common(a.kernels):
            kind, shape = shapes.get(name, ("?", "(a tuple)"))  # custom calls return tuples
            print(f"  {us / a.steps:8.1f}  {name[:36]:36s} {kind:8s} {shape}")

    acting, state2, extra2 = compiled_chunk(a.env, a.runs, a.steps, 10**9)
    _, t_act = timed(acting, state2, extra2)
    print(f"\nthe step without updates (acting, env, buffer write): {t_act / a.steps * 1e6:,.0f} µs "
          f"({100 * t_act / t:.1f} % of the step); load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
