"""The training step against the machine's own limit, A/B against a git ref, chunk by chunk.

    python benchmarks/update_speed.py [--refs main,.] [--shapes cartpole:10,cartpole:30,cartpole:100,lunar:100]
        [--rounds 8] [--steps 2000] [--out benchmarks/results/update_speed.json]

For every shape, one process per ref (the code at `ref`, exported with `git archive`;
"." is the working tree) builds the paper's training step (MLP 2 × 100, batch 32,
buffer 10,000, one update per env step, evaluation off) for `runs` VBDSQN runs split
over one XLA device per core, as the sweep runs them, compiles it and runs one warm-up
chunk that fills the replay buffer past learning starts. Then the processes take turns:
in each of `--rounds` rounds every ref times one chunk of `--steps` env steps of every
run while the others wait (they use no CPU), in an order that alternates round by
round. Each turn also times the f32 GEMM rate: one 2048² float32 matmul per device,
all devices at once (the cores' dense-matmul limit).

A shared machine drifts by more than the effects measured here (up to 1.4x between
minutes, benchmarks/README.md), so the ratio is taken within a round, between turns
seconds apart, and its median over rounds is reported with its range. Env-steps/s are
summed over runs; every timed env step does one update, so GFLOP/s = env-steps/s ×
the update's FLOPs (`roofline.update_flops`: three forward passes and one backward
pass of the MLP), and the fraction is that over the GEMM rate of the same turn.

Prints one line per round and a table of medians; writes every turn, the CPU model and
the load to `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

SHAPES = {"cartpole": ("CartPole-v1", 4, 2), "lunar": ("LunarLander-v2", 8, 4)}


# ----------------------------------------------------------------------------- the step

LEARNING_STARTS = 1000


def paper_step(shape: str, runs: int, steps: int, timed_chunks: int, devices: int, backend: str = "auto"):
    """The training step at the paper's shape, compiled and warm: `runs` VBDSQN runs of
    `shape` (a key of `SHAPES`) over `devices` devices, MLP 2 × 100, batch 32, buffer
    10,000, evaluation off, chunks of `steps` env steps, after the chunks that fill the
    buffer past learning starts (so every timed step updates), with a budget for
    `timed_chunks` more.

    Returns (compiled, state, extra, compile_s, flops): a chunk is `compiled(state,
    *extra)`; `flops` is one update's (`roofline.update_flops`)."""
    import jax
    import jax.numpy as jnp

    import roofline
    from vbdsqn_jax.config import Config
    from vbdsqn_jax.experiment import Experiment

    env, obs_dim, n_actions = SHAPES[shape]
    warmup = -(-LEARNING_STARTS // steps)
    config = Config(
        env=env, algorithms=("vbdsqn",), seeds=runs, total_steps=steps * (timed_chunks + warmup), chunk_steps=steps,
        eval_every_episodes=0, eval_final=False, episode_slots=steps // 8 + 2, devices=devices,
        learning_starts=LEARNING_STARTS, backend=backend,
    )
    exp = Experiment(config)
    state = exp.init()
    t0 = time.perf_counter()
    compiled = exp.lower(state).compile()
    compile_s = time.perf_counter() - t0
    extra = (exp.hparams, exp.budget, jnp.int32(steps))
    for _ in range(warmup):
        state, m = compiled(state, *extra)
        jax.block_until_ready(m)
    return compiled, state, extra, compile_s, roofline.update_flops(obs_dim, n_actions, (100, 100), 32).vbdsqn_per_update


# ----------------------------------------------------------------------------- the worker


def worker(args: dict) -> None:
    """Runs in its own process: compiles one shape's training step, then times one chunk
    and the GEMM rate per line read from stdin, printing one `@@TURN` record each."""
    from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry

    devices = use_cpu_cores(args["devices"] or None)
    use_unrolled_threefry()
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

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

    compiled, state, extra, compile_s, flops = paper_step(args["shape"], runs, steps, args["rounds"] + 1, devices,
                                                          args.get("backend", "auto"))
    print("@@READY " + json.dumps({"compile_s": compile_s}), flush=True)
    for line in sys.stdin:  # one line per turn; EOF ends the worker
        del line
        before = int(np.asarray(state.step).sum())
        t0 = time.perf_counter()
        state, m = compiled(state, *extra)
        jax.block_until_ready(m)
        seconds = time.perf_counter() - t0
        assert int(np.asarray(state.step).sum()) - before == np.asarray(state.step).size * steps  # no chunk ended early
        gemm_gflops = gemm_rate()
        rate = runs * steps / seconds
        print("@@TURN " + json.dumps({
            "ref": args["ref"], "shape": args["shape"], "runs": runs, "devices": devices, "steps": steps,
            "seconds": seconds, "env_steps_per_s": rate, "gflops": rate * flops / 1e9, "gemm_gflops": gemm_gflops,
            "fraction": rate * flops / 1e9 / gemm_gflops, "loadavg": os.getloadavg(), "jax": jax.__version__,
        }), flush=True)


# ----------------------------------------------------------------------------- the driver


def source(ref: str) -> Path:
    """src/ of the working tree (".") or of git `ref`, exported under benchmarks/.venvs/."""
    if ref == ".":
        return HERE.parent / "src"
    from peers import source_at

    return source_at(ref)


def ref_env(ref: str) -> dict:
    """The environment of a process that runs git `ref`'s code (and imports benchmarks/)."""
    return {**os.environ, "PYTHONPATH": f"{source(ref)}{os.pathsep}{HERE}", "PYTHONWARNINGS": "ignore"}


def alternating_refs(script: str, refs: list[str], rounds: int, argv, tag: str) -> list[dict]:
    """Runs `script` once per ref and round, each in a fresh process on that ref's code,
    the refs' order reversed every other round so that neither always goes first.

    argv(round) gives the script's arguments; the script must write its report as JSON
    to the path that follows them as `--out`. Returns the reports, each with its
    "ref" and "round".
    """
    reports = []
    for r in range(rounds):
        for ref in refs if r % 2 == 0 else refs[::-1]:
            with tempfile.TemporaryDirectory() as d:
                out = Path(d) / "report.json"
                env = ref_env(ref)
                print(f"[{tag}] round {r}, {ref}", flush=True)
                subprocess.run([sys.executable, script, *argv(r), "--out", str(out)], check=True, env=env)
                reports.append({"ref": ref, "round": r, **json.loads(out.read_text())})
    return reports


class Worker:
    """One ref's training step of one shape, compiled and warm, timing a chunk per `turn()`."""

    def __init__(self, ref: str, shape: str, runs: int, a):
        args = {"ref": ref, "shape": shape, "runs": runs, "steps": a.steps, "rounds": a.rounds, "devices": a.devices,
                "backend": a.backend}
        env = ref_env(ref)
        self.name = f"{ref} {shape}:{runs}"
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", json.dumps(args)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.ready = self._read("@@READY ")

    def _read(self, tag: str) -> dict:
        for line in self.proc.stdout:
            if line.startswith(tag):
                return json.loads(line[len(tag):])
        self.proc.wait()
        raise SystemExit(f"update_speed: {self.name} failed:\n{self.proc.stderr.read()[-3000:]}")

    def turn(self) -> dict:
        self.proc.stdin.write("turn\n")
        self.proc.stdin.flush()
        return self._read("@@TURN ")

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--refs", default="main,.", help="git refs to compare ('.': the working tree); on a branch, name the commit you started from")
    p.add_argument("--shapes", default="cartpole:10,cartpole:30,cartpole:100,lunar:100", help="ENV:RUNS, ENV in cartpole, lunar")
    p.add_argument("--rounds", type=int, default=8, help="turns of every ref, alternating, per shape")
    p.add_argument("--steps", type=int, default=2000, help="env steps of every run per timed chunk")
    p.add_argument("--devices", type=int, default=0, help="XLA devices (0: one per core, as the sweep)")
    p.add_argument("--backend", default="auto", help="LunarLander's step: auto, native or jax")
    p.add_argument("--out", default=str(HERE / "results" / "update_speed.json"))
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        worker(json.loads(a.worker))
        return

    from vbdsqn_jax.devices import cpu_kind

    refs = a.refs.split(",")
    shapes = [(s.split(":")[0], int(s.split(":")[1])) for s in a.shapes.split(",")]
    records, summary = [], []
    table = ["| shape | " + " | ".join(f"{ref} env-steps/s | fraction" for ref in refs)
             + f" | {refs[-1]} / {refs[0]}: median (range) |", "|---|" + "---|---|" * len(refs) + "---|"]
    for shape, runs in shapes:
        workers = {ref: Worker(ref, shape, runs, a) for ref in refs}
        turns = {ref: [] for ref in refs}
        for r in range(a.rounds):
            for ref in refs if r % 2 == 0 else refs[::-1]:
                rec = {**workers[ref].turn(), "round": r, "compile_s": workers[ref].ready["compile_s"]}
                turns[ref].append(rec)
                records.append(rec)
            print(f"[update_speed] {shape}:{runs:<4} round {r}: " + ", ".join(
                f"{ref} {turns[ref][-1]['env_steps_per_s']:,.0f} ({turns[ref][-1]['fraction']:.2f})" for ref in refs)
                + f"; load {os.getloadavg()[0]:.2f}", flush=True)
        for w in workers.values():
            w.close()
        ratios = [b["env_steps_per_s"] / t["env_steps_per_s"] for t, b in zip(turns[refs[0]], turns[refs[-1]])]
        row = []
        for ref in refs:
            rate = float(np.median([x["env_steps_per_s"] for x in turns[ref]]))
            frac = float(np.median([x["fraction"] for x in turns[ref]]))
            row.append(f"{rate:,.0f} | {frac:.2f}")
            summary.append({"ref": ref, "shape": shape, "runs": runs, "env_steps_per_s": rate, "fraction": frac})
        summary.append({"shape": shape, "runs": runs, "ratio": f"{refs[-1]}/{refs[0]}", "median": float(np.median(ratios)),
                        "min": min(ratios), "max": max(ratios), "rounds": len(ratios)})
        table.append(f"| {shape}:{runs} | " + " | ".join(row)
                     + f" | {np.median(ratios):.2f} ({min(ratios):.2f}–{max(ratios):.2f}) |")
    print("\n" + "\n".join(table))
    out = {"cpu": cpu_kind(), "cores": os.cpu_count(), "args": vars(a), "started_load": records[0]["loadavg"],
           "records": records, "summary": summary, "table": table, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
