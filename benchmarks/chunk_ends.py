"""The sweep's own loop from a late state: what the chunk ends cost it on several devices.

    python benchmarks/chunk_ends.py RUN_DIR [--steps 12500] [--refs A,B --rounds R]

RUN_DIR is a run directory with a checkpoint (e.g. a finished `configs/cartpole-lr.yaml`:
its runs have learned, and some have collapsed to short episodes). From that state the
sweep's host loop (`Experiment.run_chunk` and the records it reads back, chunk after
chunk, as `runner.Runner` does) advances every run by `--steps` env steps on every
core's device, with the run's config except `episode_slots`, which comes from the
code's own default (so each ref runs as a fresh sweep of its code would). Reported:
env steps per second of the whole loop, the chunks it took, the CPU seconds per wall
second, and for every chunk the env step at which each device's runs stopped (a device
that stops early idles its core until the other has finished its chunk).

With `--refs A,B` the same measurement runs on the code of each git ref ("." is the
working tree), one fresh process per ref, refs alternating over `--rounds` rounds, and
the per-round ratios B / A of the loop's speed are reported. Writes
benchmarks/results/chunk_ends.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def measure(run_dir: Path, steps: int) -> dict:
    """One ref's measurement, in this process (its code is whatever imports as vbdsqn_jax)."""
    from vbdsqn_jax import use_cpu_cores, use_unrolled_threefry

    use_cpu_cores()
    use_unrolled_threefry()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vbdsqn_jax import checkpoint
    from vbdsqn_jax.config import Config, load
    from vbdsqn_jax.devices import cpu_kind
    from vbdsqn_jax.experiment import Experiment

    saved = load(run_dir / "config.yaml")
    state, _ = checkpoint.restore(run_dir / "checkpoint.npz", Experiment(saved))
    at = int(np.asarray(state.step).min())
    config = saved.replace(total_steps=at + steps, episode_slots=Config().episode_slots)
    experiment = Experiment(config)
    runs = experiment.num_runs
    empty_log = jax.vmap(lambda _: experiment.program.empty_log())(state.step)
    state = experiment.place(state.replace(episode_log=empty_log))
    devices = config.devices
    per_device = -(-runs // devices)

    t = time.perf_counter()  # compile (chunk_steps is traced: one step compiles the program)
    state, _ = experiment.chunk_fn(state, experiment.hparams, experiment.budget, jnp.int32(1))
    jax.block_until_ready(state.step)
    compile_s = time.perf_counter() - t
    counters = experiment.counters(state)  # the host reads them once per chunk, as the runner does
    start = counters.env_steps.copy()

    chunks, ends = 0, []
    t, c = time.perf_counter(), time.process_time()
    while not counters.done:
        state, metrics = experiment.run_chunk(state)
        jax.device_get(metrics)
        counters = experiment.counters(state)
        chunks += 1
        step = counters.env_steps
        ends.append([int(step[d * per_device:(d + 1) * per_device].max()) for d in range(devices)])
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    done = int((counters.env_steps - start).sum())
    return dict(cpu=cpu_kind(), cores=os.cpu_count(), load=list(os.getloadavg()), run_dir=str(run_dir), runs=runs,
                devices=devices, at_env_step=at, steps=steps, chunk_steps=config.chunk_steps,
                episode_slots=config.episode_slots, eval_slots=config.eval_slots, compile_s=compile_s, wall_s=wall,
                env_steps_per_s=done / wall, chunks=chunks, cpu_per_wall=cpu / wall, device_chunk_ends=ends)


def compare(args) -> dict:
    from update_speed import alternating_refs

    refs = args.refs.split(",")
    reports = alternating_refs(__file__, refs, args.rounds, lambda r: [str(args.run_dir), "--steps", str(args.steps)],
                               "chunk_ends")
    speed = {(x["ref"], x["round"]): x["env_steps_per_s"] for x in reports}
    ratios = [speed[refs[-1], r] / speed[refs[0], r] for r in range(args.rounds)]
    print(f"loop speed {refs[-1]} / {refs[0]}: {', '.join(f'{x:.3f}' for x in ratios)}")
    return dict(refs=refs, rounds=args.rounds, reports=reports, speed_ratios=ratios)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--steps", type=int, default=12_500, help="env steps every run advances in the timed loop")
    ap.add_argument("--refs", help="A,B: time the code of each git ref ('.': the working tree), alternating")
    ap.add_argument("--rounds", type=int, default=2, help="with --refs: rounds of every ref")
    ap.add_argument("--out", default=str(HERE / "results" / "chunk_ends.json"))
    args = ap.parse_args(argv)
    report = compare(args) if args.refs else measure(args.run_dir, args.steps)
    if not args.refs:
        print(f"{report['env_steps_per_s']:,.0f} env-steps/s over {report['chunks']} chunks, "
              f"{report['cpu_per_wall']:.2f} CPU s per s; device chunk ends {report['device_chunk_ends']}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
