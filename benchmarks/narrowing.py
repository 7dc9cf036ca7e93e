"""What stepping only the runs still training saves an episode-budget sweep.

    python benchmarks/narrowing.py replay RUN_DIR [RUN_DIR ...]
    python benchmarks/narrowing.py measure CONFIG [--set KEY=VALUE ...] [--rounds 2]

`replay` reads finished episode-budget run directories (e.g. the committed
docs/results/readings/lunar-10k-*): each run's last training episode gives the env
step at which it finished. It replays the runner's chunk loop over those steps, with
the run directory's `chunk_steps` and devices, and counts the rows the program steps
with and without narrowing (`narrowing.plan`, the runner's own rule), against the
run-steps the runs needed. It is a model: it leaves out evaluation, and without
`--speeds` it takes a step to cost the same per row at every width and leaves out the
compiles too (with it, each chunk is timed by the measured step at its width, and
each narrowing costs `--compile-seconds`).

`measure` trains CONFIG (with the overrides) to its end twice per round, once as the
sweep does (`Runner(narrow="auto")`) and once never narrowing (`--modes` picks two
others), each in a fresh process with an empty compilation cache of its own (so each
pays its compiles, as a first sweep does), the order alternating round by round. It
reports the wall time of each, the ratio within each round and its median, the
narrowings (env step, width, compile seconds), and checks that both trained the same
bits (a digest of the records and final networks).

Writes benchmarks/results/narrowing.json (or `--out`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def step_seconds(speeds: Path, shape: str) -> tuple[np.ndarray, np.ndarray]:
    """(widths, seconds per env step of a program of that many runs) from an
    `update_speed.py` report: the working tree's turns of `shape`, median per width."""
    records = [r for r in json.loads(speeds.read_text())["records"] if r["ref"] == "." and r["shape"] == shape]
    widths = sorted({r["runs"] for r in records})
    if not widths:
        raise SystemExit(f"narrowing: {speeds} has no turns of the working tree's {shape} shape")
    seconds = [np.median([r["runs"] / r["env_steps_per_s"] for r in records if r["runs"] == w]) for w in widths]
    return np.asarray(widths, float), np.asarray(seconds)


def replay(run_dir: Path, curve: tuple[np.ndarray, np.ndarray] | None = None, compile_s: float = 25.0) -> dict:
    """The chunk loop of a finished episode-budget run, replayed without narrowing,
    narrowing wherever `plan` allows ("always") and, given `curve` (`step_seconds`),
    as the sweep does ("auto": also where `pays` says a compile of `compile_s`
    seconds is worth it, told the slowest live run's true steps to go); with `curve`
    each is also timed by the measured cost of a step at each width (interpolated
    between the widths measured), compiles included."""
    import pandas as pd

    from vbdsqn_jax.config import load
    from vbdsqn_jax.experiment import padded_rows
    from vbdsqn_jax.narrowing import pays, plan

    config = load(run_dir / "config.yaml")
    if not config.episode_budget:
        raise SystemExit(f"narrowing: {run_dir} trained to a step budget; replay takes episode-budget runs")
    finish = pd.read_parquet(run_dir / "episodes.parquet").groupby("run").end_step.max().sort_index().to_numpy()
    devices = min(config.devices or 2, len(finish))
    full = padded_rows(len(finish), devices)

    def stepped(narrow: str) -> tuple[int, float, list[int]]:
        """(rows × env steps, seconds by `curve`, the widths narrowed to)."""
        t, rows, total, seconds, widths = 0, full, 0, 0.0, []
        while (finish > t).any():
            training = finish > t
            planned = plan(np.where(training, t, finish), training, devices, rows) if narrow != "never" else None
            if planned is not None and narrow == "auto":
                left = int(finish[training].max()) - t
                if not pays(planned.size, rows, float(np.interp(rows, *curve)), left, compile_s):
                    planned = None
            if planned is not None:
                rows = planned.size
                widths.append(rows)
                seconds += compile_s
            step = min(config.chunk_steps, int(finish[training].max()) - t)
            total, t = total + rows * step, t + step
            if curve is not None:
                seconds += step * float(np.interp(rows, *curve))
        return total, seconds, widths

    needed = int(finish.sum())
    wide, wide_s, _ = stepped("never")
    narrow, narrow_s, widths = stepped("always")
    out = {"run_dir": str(run_dir), "runs": len(finish), "devices": devices, "chunk_steps": config.chunk_steps,
           "finish_steps": [int(finish.min()), int(finish.max())], "needed_run_steps": needed,
           "wide_over_needed": wide / needed, "narrow_over_needed": narrow / needed, "model_speedup": wide / narrow,
           "narrowings": len(widths), "widths": [full, *widths]}
    if curve is not None:
        _, auto_s, auto_widths = stepped("auto")
        out.update(timed_wide_s=wide_s, timed_narrow_s=narrow_s, timed_speedup=wide_s / narrow_s,
                   timed_auto_s=auto_s, timed_auto_speedup=wide_s / auto_s, auto_widths=[full, *auto_widths],
                   compile_s=compile_s, curve={"widths": curve[0].tolist(), "step_s": curve[1].tolist()})
    return out


def train(config_path: str, overrides: list[str], narrow: str) -> dict:
    """Trains the config to its end in this process; returns times, widths and a digest."""
    from vbdsqn_jax.config import load
    from vbdsqn_jax.devices import use_unrolled_threefry, with_devices

    config = with_devices(load(config_path, overrides))
    use_unrolled_threefry()
    import jax

    from vbdsqn_jax.devices import cpu_kind
    from vbdsqn_jax.experiment import Experiment
    from vbdsqn_jax.runner import Runner

    start = time.perf_counter()
    runner = Runner(Experiment(config), narrow=narrow)
    chunks = []
    while not runner.done:
        runner.run_chunk()
        chunks.append({"seconds": runner.chunk_seconds, "width": runner.width, "live": runner.live_runs,
                       "env_step": int(runner.env_steps.max())})
    wall = time.perf_counter() - start
    digest = hashlib.sha256()
    for name, column in sorted(runner.records.to_dict().items()):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(np.asarray(column, dtype=float)).tobytes())
    for leaf in jax.tree.leaves(runner.final_params()):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    return {"narrow": narrow, "wall_s": wall, "chunks": chunks, "narrowings": runner.narrowings,
            "runs": runner.experiment.num_runs,
            "run_steps": int(runner.env_steps.sum()), "digest": digest.hexdigest(), "cpu": cpu_kind(),
            "load": os.getloadavg()[0]}


def measure(args) -> dict:
    base, tried = args.modes.split(",")
    rounds = []
    for r in range(args.rounds):
        turns = {}
        for narrow in (base, tried) if r % 2 == 0 else (tried, base):
            with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as d:
                out = Path(d) / "turn.json"
                env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache, "PYTHONWARNINGS": "ignore"}
                print(f"[narrowing] round {r}, narrow={narrow}", flush=True)
                cmd = [sys.executable, __file__, "--turn", json.dumps([args.config, args.set, narrow]), "--out", str(out)]
                subprocess.run(cmd, check=True, env=env)
                turns[narrow] = json.loads(out.read_text())
        same = turns[tried]["digest"] == turns[base]["digest"]
        ratio = turns[base]["wall_s"] / turns[tried]["wall_s"]
        print(f"round {r}: {base} {turns[base]['wall_s']:.1f} s, {tried} {turns[tried]['wall_s']:.1f} s: "
              f"{ratio:.3f}x; narrowings {turns[tried]['narrowings']}; same bits: {same}", flush=True)
        if not same:
            raise SystemExit(f"narrowing: {tried} trained different bits from {base}")
        rounds.append({base: turns[base], tried: turns[tried], "speedup": ratio})
    speedups = [x["speedup"] for x in rounds]
    print(f"speed-up, median of {len(speedups)}: {np.median(speedups):.3f}x (range {min(speedups):.3f}-{max(speedups):.3f})")
    return {"config": args.config, "overrides": args.set, "modes": [base, tried], "rounds": rounds,
            "speedup_median": float(np.median(speedups))}


def main(argv=None) -> None:
    sys.path.insert(0, str(HERE))
    from _timing import write_json

    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--turn":
        config, overrides, narrow = json.loads(sys.argv[2])
        Path(sys.argv[4]).write_text(json.dumps(train(config, overrides, narrow)))
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("replay", help="replay finished episode-budget run directories' chunk loops")
    r.add_argument("run_dirs", nargs="+", type=Path)
    r.add_argument("--speeds", type=Path, help="an update_speed.py report whose lunar turns time a step at each width")
    r.add_argument("--compile-seconds", type=float, default=25.0, help="what one narrowing's compile costs")
    m = sub.add_parser("measure", help="train a config with and without narrowing, alternating")
    m.add_argument("config")
    m.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    m.add_argument("--rounds", type=int, default=2)
    m.add_argument("--modes", default="never,auto", help="the baseline's and the tried `Runner(narrow=...)` modes")
    for parser in (r, m):
        parser.add_argument("--out", default=str(HERE / "results" / "narrowing.json"))
    args = p.parse_args(argv)
    if args.mode == "replay":
        curve = step_seconds(args.speeds, "lunar") if args.speeds else None
        report = {"replay": [replay(d, curve, args.compile_seconds) for d in args.run_dirs]}
        for x in report["replay"]:
            print(f"{x['run_dir']}: {x['runs']} runs finishing at {x['finish_steps'][0]:,}-{x['finish_steps'][1]:,} "
                  f"env steps; rows stepped over run-steps needed: {x['wide_over_needed']:.3f} without narrowing, "
                  f"{x['narrow_over_needed']:.3f} with ({x['narrowings']} narrowings, widths {x['widths']}): "
                  f"a model speed-up of {x['model_speedup']:.3f}x"
                  + (f"; timed by the measured step at each width, with {x['compile_s']:.0f} s per compile: "
                     f"{x['timed_wide_s'] / 3600:.2f} h without, {x['timed_narrow_s'] / 3600:.2f} h always "
                     f"({x['timed_speedup']:.3f}x), {x['timed_auto_s'] / 3600:.2f} h as the sweep narrows "
                     f"({x['timed_auto_speedup']:.3f}x, widths {x['auto_widths']})" if curve is not None else ""))
    else:
        report = measure(args)
    write_json(report, args.out)


if __name__ == "__main__":
    main()
