"""Where a late LunarLander chunk spends its time: acting, learning, evaluating.

    python benchmarks/lunar_late_profile.py RUN_DIR [--steps 2000] [--repeats 3] [--runs N]
        [--devices D] [--parts PART ...] [--refs REF,REF --rounds R]

RUN_DIR is a LunarLander run directory with a checkpoint (e.g. `configs/lunar.yaml`
stopped part-way): its landers have learned to fly, so episodes are long and contacts
common, which a fresh sweep's first chunks never show. From that state, on `--devices`
XLA devices (the sweep uses one per core, each running its share of the runs), each
measured call advances every run by `--steps` env steps:

- chunk: the sweep's compiled chunk as configured (training, then the evaluation of
  the snapshots those steps took);
- training: the same chunk with evaluation switched off (no snapshots);
- acting: the env step and ε-greedy policy of every run, without the update (and
  the same from the runs' initial state, for the early-training cost);
- cartpole training: the same-shaped program on CartPole-v1 without evaluation, whose
  env is nearly free: what the update alone costs at this shape;
- one evaluation: the greedy evaluation of one snapshot per run (`eval_episodes`
  episodes each), the work one evaluation point costs;
- sparse evaluation: the same for every 25th run only, as at a chunk end where few
  runs' snapshots are due: it should cost ~1/25 of one evaluation.

learning = training − acting. The evaluation share of the config follows from the
run's own episode lengths: one evaluation per run every `eval_every_episodes` training
episodes. Reports medians of `--repeats` calls (after one compiling call) and writes
benchmarks/results/lunar_late_profile.json.

With `--refs A,B` the same measurement runs on the code of each git ref ("." is the
working tree), one fresh process per ref, refs alternating over `--rounds` rounds
(the first round times every part, later rounds the parts of `--ab-parts`); `--out`
then holds every process's report and the per-round ratios B / A of each part's time.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _timing import write_json
from lunar_eval_lanes import one_evaluation_point

from vbdsqn_jax import use_cpu_cores, use_unrolled_threefry

use_cpu_cores()  # as the sweep: one XLA device per core (--devices says how many to use)
use_unrolled_threefry()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from vbdsqn_jax.runner import Runner  # noqa: E402
from vbdsqn_jax.config import load  # noqa: E402
from vbdsqn_jax.experiment import Experiment  # noqa: E402
from vbdsqn_jax.rundir import CONFIG  # noqa: E402


PARTS = ("chunk", "training", "acting", "acting from step 0", "cartpole training", "one evaluation",
         "sparse evaluation")


def without_evaluation(hp):
    """hp with every evaluation schedule off: no snapshots, so a chunk only trains."""
    return hp.replace(eval_every_episodes=jnp.zeros_like(hp.eval_every_episodes),
                      eval_every_steps=jnp.zeros_like(hp.eval_every_steps),
                      eval_final=jnp.zeros_like(hp.eval_final))


def timed(name: str, fn, repeats: int) -> tuple[float, list[float]]:
    """(compile + first call s, [s of each later call]); fn() returns arrays to block on."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    print(f"{name:>15}: compile + first {first:7.1f} s, then {', '.join(f'{x:.2f}' for x in times)} s", flush=True)
    return first, times


def compare_refs(args) -> int:
    """Runs this script once per ref and round (a fresh process on that ref's code) and
    writes their reports with the ratio of each part's median time, B over A."""
    from update_speed import alternating_refs

    refs = args.refs.split(",")
    passed = [str(args.run_dir), "--steps", str(args.steps), "--repeats", str(args.repeats), "--runs",
              str(args.runs), "--devices", str(args.devices)]
    reports = alternating_refs(__file__, refs, args.rounds,
                               lambda r: [*passed, "--parts", *(args.parts if r == 0 else args.ab_parts)],
                               "lunar_late_profile")
    ratios = {}
    for part in PARTS:
        pairs = [(a["median_s"][part], b["median_s"][part]) for r in range(args.rounds)
                 for a in reports if a["ref"] == refs[0] and a["round"] == r and part in a["median_s"]
                 for b in reports if b["ref"] == refs[-1] and b["round"] == r and part in b["median_s"]]
        if pairs:
            ratios[part] = [tb / ta for ta, tb in pairs]
            print(f"{part}: time {refs[-1]} / {refs[0]} = {', '.join(f'{x:.3f}' for x in ratios[part])}")
    from vbdsqn_jax.devices import cpu_kind

    write_json(dict(refs=refs, rounds=args.rounds, cpu=cpu_kind(), cores=os.cpu_count(), reports=reports,
                    time_ratios=ratios), args.out)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--steps", type=int, default=2000, help="env steps per run in each timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", type=int, default=0,
                    help="time RUNS runs (default: the checkpoint's): fewer takes the first RUNS, more repeats "
                         "the checkpoint's runs in turn (e.g. 100 from a 20-run checkpoint: configs/lunar.yaml's "
                         "shape, each late run five times); the sweep puts runs/devices on each core")
    ap.add_argument("--devices", type=int, default=1,
                    help="XLA devices (one per core) to split the runs over, as the sweep does (default 1)")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS, help="what to time (default: all)")
    ap.add_argument("--out", default="benchmarks/results/lunar_late_profile.json")
    ap.add_argument("--refs", help="A,B: time the code of each git ref ('.': the working tree), alternating")
    ap.add_argument("--rounds", type=int, default=2, help="with --refs: rounds of every ref")
    ap.add_argument("--ab-parts", nargs="+", default=["training", "acting"], choices=PARTS,
                    help="with --refs: the parts timed again after the first round")
    args = ap.parse_args(argv)
    if args.refs:
        return compare_refs(args)

    # Restored on the devices it was saved from, then moved (without any padding
    # runs) to the --devices devices, split over them as the sweep splits its runs.
    runner = Runner.restore(args.run_dir / "checkpoint.npz", load(args.run_dir / CONFIG))
    config = load(args.run_dir / CONFIG, [f"chunk_steps={args.steps}", f"devices={args.devices}"])
    experiment = Experiment(config)
    program, hparams = experiment.program, experiment.hparams
    n_runs = args.runs or experiment.num_runs
    if n_runs < 1 or n_runs % args.devices:
        sys.exit(f"--runs must be positive and a multiple of --devices {args.devices}")
    mesh = Mesh(np.array(jax.devices()[: args.devices]), ("runs",))
    per_run = NamedSharding(mesh, PartitionSpec("runs"))
    # Run i of the timed batch is checkpoint run i mod its runs: a run's cost depends on
    # its own state only (no run reads another's), so repeats time like distinct runs.
    pick = np.arange(n_runs) % experiment.num_runs
    first = lambda tree: jax.tree.map(lambda x: jax.device_put(x[pick], per_run), tree)  # noqa: E731
    start, hparams = first(runner.state), first(hparams)

    def on_devices(fn, n_args):
        """fn(*args with leading [run] axes), each device running its own runs."""
        runs = (PartitionSpec("runs"),) * n_args
        return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=runs, out_specs=PartitionSpec("runs"),
                                     check_vma=False))
    at_step = int(runner.env_step)
    if at_step + (args.repeats + 1) * args.steps > config.total_steps:
        sys.exit(f"{args.run_dir} is at env step {at_step:,} of {config.total_steps:,}: fewer than (--repeats + 1) x "
                 f"--steps steps are left to time; use a checkpoint from earlier in the run")
    print(f"{args.run_dir}: {n_runs} runs at env step {at_step:,}; {args.steps} steps per run per call", flush=True)

    def copy(state):
        """A fresh copy of `state` (the chunk donates its input)."""
        def leaf(x):
            if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                return jax.random.wrap_key_data(jnp.copy(jax.random.key_data(x)))
            return jnp.copy(x)
        return jax.tree.map(leaf, state)

    def chained(advance, state):
        """A call that advances a copy of `state` on from where the last call left it,
        as the sweep's chunks do (its input is donated, so the copy keeps `start`)."""
        box = [copy(state)]

        def call():
            box[0] = advance(box[0])
            return box[0].step
        return call

    results = {}

    # The sweep's chunk, as configured, and with evaluation off (same compiled program:
    # the schedule is traced).
    chunk = experiment.chunk_fn
    n = jnp.int32(args.steps)
    if "chunk" in args.parts:
        results["chunk"] = timed("chunk", chained(lambda s: chunk(s, hparams, experiment.budget, n)[0], start), args.repeats)
    quiet = without_evaluation(hparams)
    if "training" in args.parts:
        results["training"] = timed("training", chained(lambda s: chunk(s, quiet, experiment.budget, n)[0], start), args.repeats)

    def act_steps(state, hp):
        def body(s, _):
            s, *_ = jax.vmap(program.act, in_axes=(0, 0, None))(s, hp, experiment.budget)
            return s, None
        # Return what the env computed, or XLA drops the env step as dead code.
        out = jax.lax.scan(body, state, None, length=args.steps)[0]
        return out.step, out.obs, out.episode_return

    act = on_devices(act_steps, 2)

    if "acting" in args.parts:
        results["acting"] = timed("acting", lambda: act(copy(start), hparams), args.repeats)
    if "acting from step 0" in args.parts:  # the same, from the runs' initial state (short, untrained episodes)
        fresh = first(experiment.init())
        results["acting from step 0"] = timed("acting from step 0", lambda: act(copy(fresh), hparams), args.repeats)

    if "cartpole training" in args.parts:
        # The same-shaped program on CartPole-v1 (learning starts at once): its env is
        # nearly free, so this is what the update costs at this shape.
        cp = Experiment(load(args.run_dir / CONFIG, [f"chunk_steps={args.steps}", f"devices={args.devices}", "env=CartPole-v1",
                                                      "learning_starts=1", "backend=auto"]))
        cp_state, cp_quiet = first(cp.init()), without_evaluation(first(cp.hparams))
        results["cartpole training"] = timed(
            "cartpole training", chained(lambda s: cp.chunk_fn(s, cp_quiet, cp.budget, n)[0], cp_state), args.repeats)

    evaluate = on_devices(program.evaluate, 3)
    one = one_evaluation_point(start.eval_slots, start.params)
    if "one evaluation" in args.parts:  # slot 0 of every run holds its current network
        results["one evaluation"] = timed("one evaluation", lambda: evaluate(one, start.eval_key, hparams), args.repeats)
    if "sparse evaluation" in args.parts:  # the same for every 25th run only: what a chunk end with few due costs
        sparse = one.replace(count=(jnp.arange(n_runs) % 25 == 0).astype(jnp.int32))
        results["sparse evaluation"] = timed(
            "sparse evaluation", lambda: evaluate(sparse, start.eval_key, hparams), args.repeats)

    med = {k: float(np.median(t)) for k, (_, t) in results.items()}
    steps = n_runs * args.steps
    summary = {f"env_steps_per_s_{k}": steps / med[k] for k in PARTS[:5] if k in med}
    if {"training", "acting"} <= med.keys():
        summary["share_acting_of_training"] = med["acting"] / med["training"]
        summary["share_learning_of_training"] = 1 - med["acting"] / med["training"]
    if {"training", "acting", "cartpole training"} <= med.keys():
        summary["learning_over_cartpole_training"] = (med["training"] - med["acting"]) / med["cartpole training"]
        summary["training_ratio_lunar_to_cartpole"] = med["cartpole training"] / med["training"]
    if {"one evaluation", "sparse evaluation"} <= med.keys():
        summary["sparse_over_one_evaluation"] = med["sparse evaluation"] / med["one evaluation"]
    if {"training", "one evaluation"} <= med.keys():
        lengths = np.asarray(runner.records["episodes"]["length"], float)
        recent = lengths[-min(len(lengths), 20 * n_runs):]
        per_eval_steps = float(recent.mean()) * config.eval_every_episodes  # training steps per evaluation, per run
        eval_per_train_s = med["one evaluation"] / (med["training"] / args.steps * per_eval_steps)
        summary["mean_recent_training_episode_length"] = float(recent.mean())
        summary["evaluation_s_per_training_s"] = eval_per_train_s
        summary["env_steps_per_s_with_paper_evaluation"] = steps / (med["training"] * (1 + eval_per_train_s))
    report = dict(
        jax=jax.__version__, cpu=platform.processor() or platform.machine(), load=os.getloadavg(),
        run_dir=str(args.run_dir), at_env_step=at_step, runs=n_runs, args={k: str(v) for k, v in vars(args).items()},
        compile_and_first_s={k: f for k, (f, _) in results.items()},
        repeat_s={k: t for k, (_, t) in results.items()}, median_s=med, summary=summary,
    )
    for k, v in summary.items():
        print(f"{k}: {v:,.3f}")
    write_json(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
