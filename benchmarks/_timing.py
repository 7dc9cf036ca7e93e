"""Helpers shared by the peer workers (numpy and the standard library only: every venv has them)."""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np


def loadavg() -> float:
    return os.getloadavg()[0]


def summarize(times: list[float], steps_per_call: int, updates_per_call: int, cpu: list[float] | None = None) -> dict:
    """Median/min/max throughput of repeated timed calls, each doing the same work.

    `cpu`: the process's CPU seconds (all threads) of each call, if measured.
    """
    t = np.asarray(times)
    med = float(np.median(t))
    extra = {}
    if cpu:
        extra = {"cpu_s": [float(x) for x in cpu], "env_steps_per_cpu_s": steps_per_call / float(np.median(cpu)),
                 "cpu_per_wall": float(np.sum(cpu) / np.sum(t))}
    return {
        **extra,
        "repeat_s": [float(x) for x in t],
        "median_s": med,
        "env_steps_per_s": steps_per_call / med,
        "env_steps_per_s_min": steps_per_call / float(t.max()),
        "env_steps_per_s_max": steps_per_call / float(t.min()),
        "updates_per_s": updates_per_call / med,
        "s_per_run_million_steps": med / steps_per_call * 1e6,
    }


def emit(record: dict) -> None:
    """One JSON line on stdout, tagged so the parent can find it among library noise."""
    print("@@RESULT " + json.dumps(record), flush=True)


def timed(fn, repeats: int, cpu: list | None = None) -> list[float]:
    """Wall seconds of `repeats` calls; appends each call's process CPU seconds to `cpu`."""
    out = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        out.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return out


def args() -> dict:
    return json.loads(sys.argv[1])


def write_json(report: dict, path: str) -> None:
    """Writes a benchmark's report (creating its folder) and says where."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as fh:
        json.dump(report, fh, indent=1)
    print(f"wrote {path}")
