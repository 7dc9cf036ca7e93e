"""The training step against the machine's own limit, A/B against a git ref.

    python benchmarks/update_speed.py [--refs main,.] [--shapes cartpole:10,cartpole:30,cartpole:100,lunar:100]
        [--rounds 2] [--repeats 3] [--steps 2000] [--out benchmarks/results/update_speed.json]

For every (ref, shape) a fresh process (the code at `ref`, exported with `git archive`;
"." is the working tree) builds the paper's training step (MLP 2 × 100, batch 32,
buffer 10,000, one update per env step, evaluation off) for `runs` VBDSQN runs split
over one XLA device per core, as the sweep runs them, and times it:

- the f32 GEMM rate: one 2048² float32 matmul per device, all devices at once (the
  cores' dense-matmul limit), measured before and after the step in the same process;
- the training step: `--repeats` chunks of `--steps` env steps of every run after one
  warm-up chunk that fills the replay buffer past learning starts. Env-steps/s are
  summed over runs; every timed env step does one update, so GFLOP/s = env-steps/s ×
  the update's FLOPs (`roofline.update_flops`: three forward passes and one backward
  pass of the MLP), and the fraction is that over the GEMM rate.

Refs and shapes alternate in `--rounds` rounds, so that a drift of the machine hits
every system alike. Prints one line per measurement and a table of medians; writes
every record, the CPU model and the load to `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

SHAPES = {"cartpole": ("CartPole-v1", 4, 2), "lunar": ("LunarLander-v2", 8, 4)}


# ----------------------------------------------------------------------------- the worker


def worker(args: dict) -> dict:
    """Runs in its own process: the GEMM rate and the training step of one shape."""
    from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry

    devices = use_cpu_cores(args["devices"] or None)
    use_unrolled_threefry()
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import roofline
    from vbdsqn_jax.config import Config
    from vbdsqn_jax.experiment import Experiment

    env, obs_dim, n_actions = SHAPES[args["shape"]]
    runs, steps = args["runs"], args["steps"]

    mesh = Mesh(np.array(jax.devices()[:devices]), ("d",))
    sharded = NamedSharding(mesh, PartitionSpec("d"))
    n = 2048
    a = jax.device_put(jax.random.normal(jax.random.key(0), (devices, n, n)), sharded)
    gemm = jax.jit(jax.shard_map(lambda x: x @ x, mesh=mesh, in_specs=PartitionSpec("d"), out_specs=PartitionSpec("d")))

    def gemm_rate() -> float:
        jax.block_until_ready(gemm(a))
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(gemm(a))
            times.append(time.perf_counter() - t0)
        return devices * 2 * n**3 / float(np.median(times)) / 1e9

    config = Config(
        env=env, algorithms=("vbdsqn",), seeds=runs, total_steps=steps * (args["repeats"] + 3), chunk_steps=steps,
        eval_every_episodes=0, eval_final=False, episode_slots=steps // 8 + 2, devices=devices,
        learning_starts=1000, backend=args.get("backend", "auto"),
    )
    exp = Experiment(config)
    state = exp.init()
    t0 = time.perf_counter()
    compiled = exp.lower(state).compile()
    compile_s = time.perf_counter() - t0
    extra = (exp.hparams, exp.budget, jnp.int32(steps))
    gemm_before = gemm_rate()
    state, m = compiled(state, *extra)
    jax.block_until_ready(m)
    times = []
    for _ in range(args["repeats"]):
        before = int(np.asarray(state.step).sum())
        t0 = time.perf_counter()
        state, m = compiled(state, *extra)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
        assert int(np.asarray(state.step).sum()) - before == np.asarray(state.step).size * steps  # no chunk ended early
    gemm_after = gemm_rate()
    rate = runs * steps / float(np.median(times))
    flops = roofline.update_flops(obs_dim, n_actions, (100, 100), 32).vbdsqn_per_update
    gemm_gflops = float(np.median([gemm_before, gemm_after]))
    return {
        "ref": args["ref"], "shape": args["shape"], "runs": runs, "devices": devices, "steps": steps,
        "compile_s": compile_s, "repeat_s": times, "env_steps_per_s": rate,
        "gflops": rate * flops / 1e9, "gemm_gflops": [gemm_before, gemm_after],
        "fraction": rate * flops / 1e9 / gemm_gflops, "loadavg": os.getloadavg(), "jax": jax.__version__,
    }


# ----------------------------------------------------------------------------- the driver


def source(ref: str) -> Path:
    """src/ of the working tree (".") or of git `ref`, exported under benchmarks/.venvs/."""
    if ref == ".":
        return HERE.parent / "src"
    from peers import source_at

    return source_at(ref)


def run(ref: str, shape: str, runs: int, a) -> dict:
    args = {"ref": ref, "shape": shape, "runs": runs, "steps": a.steps, "repeats": a.repeats, "devices": a.devices,
            "backend": a.backend}
    env = {**os.environ, "PYTHONPATH": f"{source(ref)}{os.pathsep}{HERE}", "PYTHONWARNINGS": "ignore"}
    p = subprocess.run([sys.executable, __file__, "--worker", json.dumps(args)], capture_output=True, text=True, env=env)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("@@RESULT ")]
    if p.returncode or not lines:
        raise SystemExit(f"update_speed: {ref} {shape}:{runs} failed:\n{p.stdout[-2000:]}{p.stderr[-3000:]}")
    return json.loads(lines[-1][len("@@RESULT "):])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--refs", default="main,.", help="git refs to compare ('.': the working tree); on a branch, name the commit you started from")
    p.add_argument("--shapes", default="cartpole:10,cartpole:30,cartpole:100,lunar:100", help="ENV:RUNS, ENV in cartpole, lunar")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--steps", type=int, default=2000, help="env steps of every run per timed chunk")
    p.add_argument("--devices", type=int, default=0, help="XLA devices (0: one per core, as the sweep)")
    p.add_argument("--backend", default="auto", help="LunarLander's step: auto, native or jax")
    p.add_argument("--out", default=str(HERE / "results" / "update_speed.json"))
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print("@@RESULT " + json.dumps(worker(json.loads(a.worker))), flush=True)
        return

    from vbdsqn_jax.devices import cpu_kind

    refs = a.refs.split(",")
    shapes = [(s.split(":")[0], int(s.split(":")[1])) for s in a.shapes.split(",")]
    records = []
    for r in range(a.rounds):
        for shape, runs in shapes:
            for ref in refs if r % 2 == 0 else refs[::-1]:
                rec = run(ref, shape, runs, a)
                rec["round"] = r
                records.append(rec)
                print(f"[update_speed] round {r} {ref:>8} {shape}:{runs:<4} {rec['env_steps_per_s']:9,.0f} env-steps/s "
                      f"{rec['gflops']:6.1f} GFLOP/s, GEMM {np.median(rec['gemm_gflops']):6.1f}: fraction {rec['fraction']:.2f} "
                      f"(load {rec['loadavg'][0]:.2f})", flush=True)
    print("\n| shape | " + " | ".join(f"{ref} env-steps/s | fraction" for ref in refs) + " | ratio |")
    print("|---|" + "---|---|" * len(refs) + "---|")
    summary = []
    for shape, runs in shapes:
        row, rates = [], []
        for ref in refs:
            recs = [x for x in records if x["ref"] == ref and x["shape"] == shape and x["runs"] == runs]
            rate = float(np.median([x["env_steps_per_s"] for x in recs]))
            frac = float(np.median([x["fraction"] for x in recs]))
            rates.append(rate)
            row.append(f"{rate:,.0f} | {frac:.2f}")
            summary.append({"ref": ref, "shape": shape, "runs": runs, "env_steps_per_s": rate, "fraction": frac})
        print(f"| {shape}:{runs} | " + " | ".join(row) + f" | {rates[-1] / rates[0]:.2f} |")
    out = {"cpu": cpu_kind(), "cores": os.cpu_count(), "args": vars(a), "started_load": records[0]["loadavg"],
           "records": records, "summary": summary, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
