"""Compile time of `configs/lunar.yaml`'s program, per LunarLander backend.

    python benchmarks/lunar_compile.py                      # native, then the JAX port
    python benchmarks/lunar_compile.py --backends native

Each backend is timed in its own fresh subprocess with no persistent compilation cache
(JAX_COMPILATION_CACHE_DIR pointed at an empty directory, and the cache's minimum
compile time unset), so nothing compiled earlier is reused: the time is
`Experiment.lower(state).compile()` of the whole chunk program (training loop and
evaluation) at the config's shapes, on the config's devices (two, one per core).
The native library itself is built (or loaded from its cache) before the clock starts.
Writes benchmarks/results/lunar_compile.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from _timing import write_json

CHILD = r"""
import json, sys, time
from vbdsqn_jax import use_cpu_cores
use_cpu_cores()
from vbdsqn_jax.config import load
from vbdsqn_jax.experiment import Experiment
from vbdsqn_jax.envs.lunar_lander import native
native.available()  # the C++ build is not part of XLA's compile
config = load(sys.argv[1], ["backend=" + sys.argv[2]])
t = time.perf_counter()
exp = Experiment(config)
state = exp.init()
lowered = exp.lower(state)
t_lower = time.perf_counter() - t
t = time.perf_counter()
lowered.compile()
print(json.dumps(dict(backend=exp.program.env.backend, runs=exp.num_runs, devices=exp.num_devices,
                      init_and_lower_s=t_lower, compile_s=time.perf_counter() - t)))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/lunar.yaml")
    ap.add_argument("--backends", nargs="+", default=["native", "jax"], choices=["native", "jax"])
    ap.add_argument("--out", default="benchmarks/results/lunar_compile.json")
    args = ap.parse_args(argv)
    report = dict(config=args.config, load_before=os.getloadavg(), results=[])
    for backend in args.backends:
        with tempfile.TemporaryDirectory() as empty:
            env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": empty}
            env.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)
            t = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", CHILD, args.config, backend], env=env,
                                 capture_output=True, text=True)
            if res.returncode != 0:
                sys.exit(f"{backend}: the compile failed:\n{res.stderr}")
            r = json.loads(res.stdout.strip().splitlines()[-1])
            r["process_s"] = time.perf_counter() - t
            r["load"] = os.getloadavg()
        report["results"].append(r)
        print(f"{backend}: compile {r['compile_s']:.1f} s (init + lower {r['init_and_lower_s']:.1f} s; "
              f"{r['runs']} runs on {r['devices']} devices; load {', '.join(f'{x:.2f}' for x in r['load'])})", flush=True)
    write_json(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
