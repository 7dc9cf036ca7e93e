"""vbdsqn_jax's trainer, run by peers.py in a subprocess (our own venv).

One Experiment of `runs` seeds of one algorithm (DQN or VBDSQN), evaluation off.
The compiled chunk (`Experiment.run_chunk`, a while_loop over vmapped env steps) is
lowered and compiled apart (compile time), called once to warm up (it fills the
buffer past learning starts), then `repeats` times. Env steps are counted from the
state's step counters, so a chunk that ended early (full episode log) is still
counted right; episode_slots is sized so that it does not.
"""

from __future__ import annotations

import time

import _timing

A = _timing.args()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vbdsqn_jax.config import Config  # noqa: E402

try:  # the current layout; the sweep CLI opts in to the unrolled PRNG lowering too
    from vbdsqn_jax.devices import use_cpu_cores, use_unrolled_threefry
    from vbdsqn_jax.experiment import Experiment

    if A.get("threefry", "unrolled") == "unrolled":
        use_unrolled_threefry()
except ImportError:  # the trainer before its split into modules (it always unrolled)
    from vbdsqn_jax.train import Experiment, use_cpu_cores

# Devices for the runs axis (0: one per core), created before JAX runs anything.
DEVICES = use_cpu_cores(A.get("devices") or None)


def main():
    runs, chunk = A["runs"], A["chunk"]
    cfg = Config(
        env="CartPole-v1",
        algorithms=(A["algorithm"],),
        seeds=runs,
        total_steps=chunk * (A["repeats"] + 3),
        batch_size=A["batch"],
        buffer_size=A["buffer_size"],
        target_period=A["target_period"],
        lr=A["lr"],
        learning_starts=A["learning_starts"],
        hidden=tuple(A["hidden"]),
        chunk_steps=chunk,
        eval_every_episodes=0,
        eval_final=False,
        # CartPole episodes are >= 8 steps, so this many slots never fill in a chunk.
        episode_slots=chunk // 8 + 2,
        matmul_dtype=A.get("matmul_dtype", "float32"),
        devices=DEVICES,
    )
    exp = Experiment(cfg)
    state = exp.init()
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    # Since the step budget left HParams (`Experiment.budget`) the compiled chunk takes it too.
    extra = (exp.hparams, *([exp.budget] if hasattr(exp, "budget") else []), jnp.int32(chunk))
    compiled = exp.lower(state).compile()
    compile_s = time.perf_counter() - t0
    box = {"s": state}

    def call():
        s, m = compiled(box["s"], *extra)
        jax.block_until_ready(m)
        box["s"] = s

    load0 = _timing.loadavg()
    warm = _timing.timed(call, 1)
    steps_before = np.asarray(box["s"].step).sum()
    times, cpu = [], []
    done = []
    for _ in range(A["repeats"]):
        s0 = int(np.asarray(box["s"].step).sum())
        times += _timing.timed(call, 1, cpu)
        done.append(int(np.asarray(box["s"].step).sum()) - s0)
    assert len(set(done)) == 1 and done[0] == runs * chunk, (done, runs * chunk)
    steps = done[0]
    rec = {
        "system": "vbdsqn_jax" + ("" if cfg.matmul_dtype == "float32" else f" ({cfg.matmul_dtype})")
        + (" (rolled threefry)" if A.get("threefry") == "rolled" else "")
        + (f" ({getattr(exp, 'num_devices', 1)} dev)" if runs > 1 else ""),
        "algorithm": A["algorithm"],
        "runs": runs,
        "batch": A["batch"],
        "chunk": chunk,
        "compile_s": compile_s,
        "warmup_s": warm[0],
        "loadavg": [load0, _timing.loadavg()],
        "jax": jax.__version__,
        "global_step": int(steps_before) + steps * A["repeats"],
        **_timing.summarize(times, steps, steps, cpu),
    }
    _timing.emit(rec)


main()
