"""Helpers shared by the peer workers (numpy and the standard library only: every venv has them)."""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np


def loadavg() -> float:
    return os.getloadavg()[0]


def summarize(times: list[float], steps_per_call: int, updates_per_call: int) -> dict:
    """Median/min/max throughput of repeated timed calls, each doing the same work."""
    t = np.asarray(times)
    med = float(np.median(t))
    return {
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


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def args() -> dict:
    return json.loads(sys.argv[1])
