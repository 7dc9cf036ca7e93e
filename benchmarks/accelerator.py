"""The training step and `configs/lunar.yaml`'s program on one accelerator, in one short run.

    python benchmarks/accelerator.py [--shapes cartpole:100,cartpole:1000,cartpole:10000,lunar.yaml,lunar:10000]
        [--steps 500] [--lunar-steps 5000] [--budget-s 420] [--out benchmarks/results/accelerator.json]

Everything runs on JAX's default device: a GPU where jax has one; on a CPU the same
script is a smoke run (`--shapes cartpole:4,lunar.yaml --steps 50 --lunar-steps 200`).
LunarLander is the JAX port (`backend: jax`): the native step is CPU-only. The JAX
port compiles in ~2 minutes on a CPU, CartPole in seconds, so the default order puts
the three CartPole sizes first, then the config, then LunarLander's step at 10,000
runs. Measured, in that order:

1. the device's dense-matmul rate: an 8192² (`--matmul`) matmul in float32 and in
   bfloat16 inputs with float32 accumulation, at JAX's default matmul precision, which
   the training step uses too (on NVIDIA GPUs since Ampere that lets float32 matmuls run
   as TF32; the report records the setting);
2. the training step at the paper's shape for every `ENV:RUNS` of `--shapes`: VBDSQN runs,
   MLP 2 × 100, batch 32, buffer 10,000, one update per env step, evaluation off.
   Compile seconds, one warm-up chunk that fills the buffer past learning starts, then
   two timed chunks of `--steps` env steps: env-steps/s summed over runs, the update's
   GFLOP/s (`roofline.update_flops`) and its fraction of the float32 rate;
3. `lunar.yaml` in `--shapes`: `configs/lunar.yaml`'s own program (100 runs, the paper's
   evaluation on) on the JAX port: compile seconds, then one chunk of `--lunar-steps`
   env steps from the start, with the greedy evaluations its episodes call for.

A measurement is skipped once `--budget-s` seconds have passed (an accelerator's time
is often short), and one that fails is recorded with its error while the rest go on.
`--out` (the device, jax's version and every measurement) is rewritten after each one,
so a run stopped part-way keeps what it measured. Needs the project's dependencies;
where PyPI cannot be reached, bring the wheels of gymnax, gymnasium and
farama-notifications and run from the checkout with `PYTHONPATH=src`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from vbdsqn_jax.devices import use_unrolled_threefry  # noqa: E402

use_unrolled_threefry()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from roofline import matmul_gflops  # noqa: E402
from update_speed import SHAPES, paper_step  # noqa: E402
from vbdsqn_jax.config import load  # noqa: E402
from vbdsqn_jax.experiment import Experiment  # noqa: E402


def _timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t0, out


def training_step(shape: str, runs: int, steps: int, f32_gflops: float) -> dict:
    """The paper-shaped training step of `runs` VBDSQN runs on one device, evaluation
    off (`update_speed.paper_step`, on the JAX port): two timed chunks after the warm-up."""
    compiled, state, extra, compile_s, flops = paper_step(shape, runs, steps, 2, 1, backend="jax")
    seconds = []
    for _ in range(2):
        before = int(np.asarray(state.step).sum())
        t, (state, m) = _timed(lambda: compiled(state, *extra))
        assert int(np.asarray(state.step).sum()) - before == np.asarray(state.step).size * steps  # whole chunk
        seconds.append(t)
    rate = runs * steps / min(seconds)
    return {"env": SHAPES[shape][0], "runs": runs, "steps": steps, "compile_s": compile_s, "chunk_s": seconds,
            "env_steps_per_s": rate, "updates_per_s_per_run": rate / runs, "gflops": rate * flops / 1e9,
            "fraction_of_f32": rate * flops / 1e9 / f32_gflops}


def lunar_config(steps: int) -> dict:
    """`configs/lunar.yaml` on the JAX port, one device: compile, then `steps` env steps
    of all its runs from the start, evaluations included."""
    config = load(HERE.parent / "configs" / "lunar.yaml", [f"chunk_steps={steps}", "backend=jax", "devices=1"])
    exp = Experiment(config)
    state = exp.init()
    compile_s, compiled = _timed(lambda: exp.lower(state).compile())
    seconds, (state, m) = _timed(lambda: compiled(state, exp.hparams, exp.budget, jnp.int32(steps)))
    counters = exp.counters(state)
    return {"runs": exp.num_runs, "steps": steps, "compile_s": compile_s, "chunk_s": seconds,
            "env_steps_per_s": float(counters.env_steps.sum()) / seconds,
            "episodes_per_run": float(np.mean(counters.episodes))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", default="cartpole:100,cartpole:1000,cartpole:10000,lunar.yaml,lunar:10000",
                   help=f"what to measure, in order: ENV:RUNS (ENV one of {', '.join(SHAPES)}) or lunar.yaml")
    p.add_argument("--steps", type=int, default=500, help="env steps per run in a timed chunk")
    p.add_argument("--lunar-steps", type=int, default=5000, help="env steps per run of the lunar.yaml chunk")
    p.add_argument("--budget-s", type=float, default=420.0, help="skip what is left once this many seconds have passed")
    p.add_argument("--matmul", type=int, default=8192, help="size of the square matmul that gives the device's rate")
    p.add_argument("--out", default="benchmarks/results/accelerator.json")
    a = p.parse_args(argv)
    shapes = a.shapes.split(",")
    for shape in shapes:
        env_key, _, runs = shape.partition(":")
        if shape != "lunar.yaml" and (env_key not in SHAPES or not runs.isdigit() or int(runs) < 1):
            print(f"error: --shapes has {shape!r}; each must be ENV:RUNS with ENV one of {', '.join(SHAPES)} "
                  "and RUNS a positive number, or lunar.yaml", file=sys.stderr)
            return 2
    start = time.perf_counter()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0]
    report = {"device": device.device_kind, "platform": device.platform, "jax": jax.__version__,
              "default_matmul_precision": jax.config.jax_default_matmul_precision, "measurements": []}
    print(f"# {device.platform}: {device.device_kind}, jax {jax.__version__}", flush=True)

    def measure(name: str, fn, **where) -> dict | None:
        if time.perf_counter() - start > a.budget_s:
            report["measurements"].append({"what": name, **where, "skipped": "out of --budget-s"})
            print(f"  {name} {where}: skipped (budget)", flush=True)
            return None
        try:
            result = fn()
        except Exception as err:  # noqa: BLE001 - recorded; the other measurements go on
            report["measurements"].append({"what": name, **where, "error": f"{type(err).__name__}: {err}"})
            traceback.print_exc()
            return None
        report["measurements"].append({"what": name, **where, **result})
        report["wall_s"] = time.perf_counter() - start
        out.write_text(json.dumps(report, indent=1))
        print(f"  {name} {where}: " + ", ".join(f"{k} {v:,.3g}" if isinstance(v, float) else f"{k} {v}"
                                                 for k, v in result.items() if k != "chunk_s"), flush=True)
        return result

    rates = measure("matmul", lambda: {"float32": matmul_gflops(a.matmul, "float32", False),
                                       "bfloat16": matmul_gflops(a.matmul, "bfloat16", True)},
                    n=a.matmul) or {"float32": float("nan")}
    for shape in shapes:
        if shape == "lunar.yaml":
            measure("configs/lunar.yaml", lambda: lunar_config(a.lunar_steps))
            continue
        env_key, _, runs = shape.partition(":")
        measure("training step", lambda: training_step(env_key, int(runs), a.steps, rates["float32"]),
                env=env_key, runs=int(runs))
    report["wall_s"] = time.perf_counter() - start
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out} ({report['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
