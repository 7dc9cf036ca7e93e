"""Scaling of the sweep over processes: one process against two (`--distributed`).

    python benchmarks/distributed_scaling.py [--config configs/quickstart.yaml] [--repeats 2]

Runs the same sweep (default: the quickstart config, 20 CartPole runs, evaluation on)
as 1 process with 1 device, 2 local processes with 1 device each (`jax.distributed`,
coordinator on 127.0.0.1), and, for reference, 1 process with 2 devices, one after the
other, `--repeats` times in rotation. Each rate is env steps summed over runs per second
after the first chunk (the first one compiles), from the run directory's status.json:
`runs × (total_steps − first chunk's steps) / (elapsed_s − compile_s)`. Writes
benchmarks/results/distributed_scaling.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vbdsqn_jax.devices import cpu_kind

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("1 process, 1 device", "2 processes, 1 device each", "1 process, 2 devices")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep(config: str, out: Path, variant: str) -> dict:
    base = [sys.executable, "-m", "vbdsqn_jax.sweep", config, "--out", str(out), "--no-progress", "--no-report"]
    if variant.startswith("2 processes"):
        port = _free_port()
        procs = [
            subprocess.Popen([*base, "--distributed", "--set", "devices=2"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                                      JAX_PROCESS_ID=str(i)))
            for i in range(2)
        ]
    else:
        devices = 1 if variant.endswith("1 device") else 2
        procs = [subprocess.Popen([*base, "--set", f"devices={devices}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)]
    for p in procs:
        _, err = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"{variant}: the sweep failed:\n{err[-2000:]}")
    return rate(out, variant)


def rate(out: Path, variant: str) -> dict:
    """The steady rate of a finished run directory, from its status.json."""
    status = json.loads((out / "status.json").read_text())
    import yaml

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    runs = status["runs"]
    first = min(cfg["chunk_steps"], cfg["total_steps"])  # a chunk may end early; then this overcounts a little
    steady = runs * (status["total_steps"] - first) / (status["elapsed_s"] - status["compile_s"])
    return dict(variant=variant, runs=runs, elapsed_s=status["elapsed_s"], first_chunk_s=status["compile_s"],
                env_steps_per_s=steady, load=os.getloadavg())  # the load at the end of the run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/quickstart.yaml")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distributed_scaling.json"))
    a = p.parse_args()
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for variant in VARIANTS:
                rec = _sweep(a.config, Path(tmp) / f"{rep}-{VARIANTS.index(variant)}", variant)
                records.append({**rec, "repeat": rep})
                print(f"{variant}: {rec['env_steps_per_s']:,.0f} env-steps/s summed "
                      f"(first chunk {rec['first_chunk_s']:.0f} s, load {rec['load'][0]:.2f})", flush=True)
    summary = {}
    for variant in VARIANTS:
        rates = [r["env_steps_per_s"] for r in records if r["variant"] == variant]
        summary[variant] = dict(median=float(np.median(rates)), min=min(rates), max=max(rates))
    base = summary[VARIANTS[0]]["median"]
    print("\n| layout | env-steps/s summed, median (min–max) | vs 1 process, 1 device |\n|---|---|---|")
    for variant, s in summary.items():
        print(f"| {variant} | {s['median']:,.0f} ({s['min']:,.0f}–{s['max']:,.0f}) | {s['median'] / base:.2f}× |")
    Path(a.out).write_text(json.dumps(dict(
        started=time.strftime("%Y-%m-%d %H:%M:%S"), config=a.config, cpu=cpu_kind(),
        cpus=os.cpu_count(), records=records, summary=summary), indent=1))


if __name__ == "__main__":
    main()
