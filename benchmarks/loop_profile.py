"""Where a test tier's time goes: a pytest plugin that records every test's cost, and a
summary of what it recorded.

Record (one JSON line per test and per xdist worker, into DIR):

    rm -rf DIR && PYTHONPATH=benchmarks LOOP_PROFILE_DIR=DIR JAX_COMPILATION_CACHE_DIR=$(mktemp -d) \\
        .venv/bin/python -m pytest -p loop_profile -m "not slow" -n auto --dist loadgroup

(an empty XLA cache, so that the numbers are a cold run's, as CI's are). Then

    python benchmarks/loop_profile.py DIR [--top 25] [--json OUT]

prints, as tables: each worker's busy time, the CPU time by kind (the tests' own
processes, their subprocesses, XLA's backend compile, lowering, tracing, writing
reports), each module's and the costliest tests' CPU time, and the programs compiled
most (by JAX's name for them: `jit(run_chunk)` is a training chunk).

Per test it records the wall time, the CPU time of the worker (getrusage SELF) and of
the subprocesses it waited for (CHILDREN), JAX's compile events (jax.monitoring: backend
compile per program, lowering, tracing, persistent-cache hits) and the time spent in
`vbdsqn_jax.report.write_report`. A subprocess's own compiles are inside its CPU time,
not in the compile columns.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import sys
import time
from pathlib import Path

# jax.monitoring's duration events, by the column they are summed into.
EVENTS = {
    "/jax/core/compile/backend_compile_duration": "xla_compile",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowering",
    "/jax/core/compile/jaxpr_trace_duration": "tracing",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_reads",
}

# -- the plugin (runs inside pytest's processes) -------------------------------------

_events: list[tuple[str, float]] = []
_compiles: list[tuple[str, float]] = []
_reports: list[float] = []


def _listener(event: str, duration: float, **kwargs) -> None:
    _events.append((event, duration))
    if event == "/jax/core/compile/backend_compile_duration":
        _compiles.append((str(kwargs.get("fun_name", "?")), duration))


def _cpu(who) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def pytest_configure(config) -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listener)
    from vbdsqn_jax import report

    write_report = report.write_report

    def timed(*args, **kwargs):
        start = time.process_time()
        try:
            return write_report(*args, **kwargs)
        finally:
            _reports.append(time.process_time() - start)

    report.write_report = timed  # the sweep, the merge and `report` look it up on the module


def _snapshot() -> tuple:
    return (len(_events), len(_compiles), len(_reports), _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN),
            time.time())


def _record(item, before: tuple) -> None:
    events, compiles, reports, own, children, start = before
    row = {"test": item.nodeid, "worker": os.environ.get("PYTEST_XDIST_WORKER", "main"), "start": start,
           "wall": time.time() - start, "cpu_own": _cpu(resource.RUSAGE_SELF) - own,
           "cpu_children": _cpu(resource.RUSAGE_CHILDREN) - children,
           "reports": _reports[reports:], "compiles": _compiles[compiles:]}
    for name in EVENTS.values():
        row[name] = 0.0
    for event, duration in _events[events:]:
        if event in EVENTS:
            row[EVENTS[event]] += duration
    out = Path(os.environ.get("LOOP_PROFILE_DIR", "loop-profile"))
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{row['worker']}.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


try:
    import pytest
except ImportError:  # the summary needs no pytest
    pytest = None

if pytest is not None:
    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        """Brackets a test's setup, call and teardown (a shared fixture's cost lands on
        the first test that asks for it)."""
        before = _snapshot()
        try:
            return (yield)
        finally:
            _record(item, before)


# -- the summary ---------------------------------------------------------------------


def load(directory: Path) -> list[dict]:
    rows = []
    for path in sorted(Path(directory).glob("*.jsonl")):
        rows += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        raise SystemExit(f"error: {directory} holds no *.jsonl records; record a tier with -p loop_profile first")
    return rows


def _cpu_total(row: dict) -> float:
    return row["cpu_own"] + row["cpu_children"]


def summarize(rows: list[dict], top: int) -> dict:
    """The tables as lists of dicts (seconds rounded to 0.1)."""
    r1 = lambda x: round(x, 1)  # noqa: E731
    t0 = min(r["start"] for r in rows)
    workers = []
    for worker in sorted({r["worker"] for r in rows}):
        mine = [r for r in rows if r["worker"] == worker]
        workers.append({"worker": worker, "tests": len(mine), "busy_s": r1(sum(r["wall"] for r in mine)),
                        "last_end_s": r1(max(r["start"] + r["wall"] for r in mine) - t0),
                        "cpu_own_s": r1(sum(r["cpu_own"] for r in mine)),
                        "cpu_children_s": r1(sum(r["cpu_children"] for r in mine))})
    total = sum(_cpu_total(r) for r in rows)
    kinds = {"tests' processes": sum(r["cpu_own"] for r in rows), "their subprocesses": sum(r["cpu_children"] for r in rows),
             "XLA backend compile (wall)": sum(r["xla_compile"] for r in rows),
             "lowering to MLIR": sum(r["lowering"] for r in rows), "tracing": sum(r["tracing"] for r in rows),
             "persistent-cache reads": sum(r["cache_reads"] for r in rows),
             "write_report (CPU)": sum(sum(r["reports"]) for r in rows)}
    by_kind = [{"what": k, "seconds": r1(v), "share_of_cpu": f"{v / total:.0%}"} for k, v in kinds.items()]
    modules: dict[str, dict] = collections.defaultdict(lambda: collections.Counter())
    for r in rows:
        m = modules[r["test"].split("::")[0]]
        m["tests"] += 1
        m["cpu_s"] += _cpu_total(r)
        m["children_s"] += r["cpu_children"]
        m["xla_compile_s"] += r["xla_compile"]
        m["reports_s"] += sum(r["reports"])
    by_module = sorted(({"module": name, **{k: (r1(v) if k != "tests" else v) for k, v in m.items()}}
                        for name, m in modules.items()), key=lambda m: -m["cpu_s"])
    by_test = [{"test": r["test"], "cpu_s": r1(_cpu_total(r)), "children_s": r1(r["cpu_children"]),
                "xla_compile_s": r1(r["xla_compile"]), "programs": len(r["compiles"]), "reports": len(r["reports"]),
                "wall_s": r1(r["wall"])} for r in sorted(rows, key=lambda r: -_cpu_total(r))[:top]]
    programs: dict[str, list] = collections.defaultdict(list)
    for r in rows:
        for name, seconds in r["compiles"]:
            programs[name].append(seconds)
    by_program = [{"program": name, "compiles": len(s), "seconds": r1(sum(s)), "mean_s": round(sum(s) / len(s), 2)}
                  for name, s in sorted(programs.items(), key=lambda kv: -sum(kv[1]))[:top]]
    return {"tests": len(rows), "cpu_s": r1(total), "programs_compiled": sum(len(s) for s in programs.values()),
            "workers": workers, "by_kind": by_kind, "by_module": by_module, "by_test": by_test, "by_program": by_program}


def main(argv: list[str] | None = None) -> int:
    from tabulate import tabulate

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", type=Path, help="the LOOP_PROFILE_DIR of a recorded tier")
    parser.add_argument("--top", type=int, default=25, help="rows of the test and program tables (default 25)")
    parser.add_argument("--json", type=Path, help="also write the tables here as JSON")
    args = parser.parse_args(argv)
    s = summarize(load(args.directory), args.top)
    print(f"{s['tests']} tests, {s['cpu_s']} CPU-seconds, {s['programs_compiled']} programs compiled in the tests' processes\n")
    for title, key in (("Workers", "workers"), ("Where the CPU time goes (compile, lowering and tracing are "
                                                 "inside the tests' processes' time)", "by_kind"),
                       ("By module", "by_module"), (f"The {args.top} costliest tests", "by_test"),
                       (f"The {args.top} costliest programs to compile", "by_program")):
        print(f"## {title}\n\n{tabulate(s[key], headers='keys', tablefmt='github')}\n")
    if args.json:
        args.json.write_text(json.dumps(s, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
