"""The machine's limit for the paper's workload: dense-matmul throughput and update FLOPs.

Three things, all with XLA in this process:

1. Dense matmul GFLOP/s, float32 and bfloat16 (bfloat16 inputs with float32
   accumulation, which is what reaches this CPU's AMX units; a bfloat16 *output*
   does not, and is reported too so nobody is surprised by it).
2. The FLOPs of one gradient update of the paper's MLP (obs -> 100 -> 100 -> actions),
   counted from the matmul shapes (bias adds and ReLUs are < 1 % and left out):
   forward passes Q(s; θ) (differentiated), Q(s'; θ) (DDQN/VBDSQN only) and
   Q̂(s'; θ⁻), plus the backward pass of Q(s; θ) (weight gradients for every
   layer, input gradients for every layer but the first).
3. A microbenchmark of that update vmapped over runs (default batch 64 × 20 runs):
   the small batched matmuls of the real program, without env, buffer or sampling.

Usage:  python benchmarks/roofline.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np


def _median_time(fn, repeats: int, inner: int = 1) -> float:
    """Median seconds of `fn()` over `repeats` (each call already warm)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = fn()
        _block(out)
        times.append((time.perf_counter() - t0) / inner)
    return float(np.median(times))


def _block(x):
    import jax

    return jax.block_until_ready(x)


# ----------------------------------------------------------------------------- FLOPs


def dense_flops(sizes: tuple[int, ...]) -> int:
    """FLOPs of one forward pass of one sample through dense layers `sizes` (2·in·out each)."""
    return sum(2 * i * o for i, o in zip(sizes[:-1], sizes[1:]))


def backward_flops(sizes: tuple[int, ...]) -> int:
    """FLOPs of the backward pass of one sample: dW for every layer, dX for all but the first."""
    pairs = list(zip(sizes[:-1], sizes[1:]))
    dw = sum(2 * i * o for i, o in pairs)
    dx = sum(2 * i * o for i, o in pairs[1:])
    return dw + dx


@dataclass(frozen=True)
class UpdateFlops:
    sizes: tuple[int, ...]
    batch: int
    forward_per_sample: int
    backward_per_sample: int
    dqn_per_update: int  # Q(s) fwd+bwd, Q̂(s') fwd
    vbdsqn_per_update: int  # + Q(s'; θ) fwd (DDQN / Sarsa action / β)
    act_per_env_step: int  # one forward of one observation for ε-greedy acting


def update_flops(obs_dim: int = 4, n_actions: int = 2, hidden=(100, 100), batch: int = 32) -> UpdateFlops:
    sizes = (obs_dim, *hidden, n_actions)
    f, b = dense_flops(sizes), backward_flops(sizes)
    return UpdateFlops(
        sizes=sizes,
        batch=batch,
        forward_per_sample=f,
        backward_per_sample=b,
        dqn_per_update=batch * (2 * f + b),
        vbdsqn_per_update=batch * (3 * f + b),
        act_per_env_step=f,
    )


# ----------------------------------------------------------------------------- matmul


def matmul_gflops(n: int, dtype: str, accumulate_f32: bool, repeats: int = 7) -> float:
    import jax
    import jax.numpy as jnp

    dt = jnp.dtype(dtype)
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), dt)
    b = jax.random.normal(kb, (n, n), dt)
    pet = jnp.float32 if accumulate_f32 else None
    f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=pet))
    _block(f(a, b))
    t = _median_time(lambda: f(a, b), repeats, inner=max(1, 2048 // n))
    return 2 * n**3 / t / 1e9


# ----------------------------------------------------------------------------- MLP update


def _init_mlp(key, sizes, runs):
    import jax
    import jax.numpy as jnp

    params = []
    for k, (i, o) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        w = jax.random.normal(k, (runs, i, o), jnp.float32) * (1.0 / np.sqrt(i))
        params.append((w, jnp.zeros((runs, o), jnp.float32)))
    return params


def _mlp(params, x, matmul_dtype=None):
    import jax
    import jax.numpy as jnp

    for j, (w, b) in enumerate(params):
        if matmul_dtype is None:
            x = x @ w + b
        else:
            x = jnp.dot(x.astype(matmul_dtype), w.astype(matmul_dtype), preferred_element_type=jnp.float32) + b
        if j < len(params) - 1:
            x = jax.nn.relu(x)
    return x


def vmapped_update_bench(
    runs: int = 20,
    batch: int = 64,
    obs_dim: int = 4,
    n_actions: int = 2,
    hidden=(100, 100),
    steps: int = 500,
    repeats: int = 5,
    with_adam: bool = True,
    matmul_dtype: str | None = None,
) -> dict:
    """Time `steps` VBDSQN-shaped updates (3 forwards + backward [+ Adam]) in one lax.scan, vmapped over runs.

    Data are fixed random batches (no env, no buffer): this is the arithmetic alone.
    """
    import jax
    import jax.numpy as jnp
    import optax

    sizes = (obs_dim, *hidden, n_actions)
    mdt = None if matmul_dtype is None else jnp.dtype(matmul_dtype)
    key = jax.random.key(0)
    kp, ks, ks2, ka, kr = jax.random.split(key, 5)
    params = jax.tree.map(lambda x: x[0], _init_mlp(kp, sizes, 1))
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs, *x.shape)), params)
    s = jax.random.normal(ks, (runs, batch, obs_dim))
    s2 = jax.random.normal(ks2, (runs, batch, obs_dim))
    a = jax.random.randint(ka, (runs, batch), 0, n_actions)
    r = jax.random.normal(kr, (runs, batch))
    tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(1e-4, b1=0.95))

    def loss(p, tp, s, s2, a, r):
        q_tm1 = _mlp(p, s, mdt)
        q_t_online = _mlp(p, s2, mdt)
        q_t_target = _mlp(tp, s2, mdt)
        a_t = jnp.argmax(q_t_online, -1)
        y = r + 0.99 * jnp.take_along_axis(q_t_target, a_t[:, None], -1)[:, 0]
        qa = jnp.take_along_axis(q_tm1, a[:, None], -1)[:, 0]
        return jnp.mean((jax.lax.stop_gradient(y) - qa) ** 2)

    def one_run(p, s, s2, a, r):
        opt = tx.init(p)

        def body(carry, _):
            p, opt = carry
            g = jax.grad(loss)(p, p, s, s2, a, r)
            if with_adam:
                upd, opt = tx.update(g, opt, p)
                p = optax.apply_updates(p, upd)
            else:
                p = jax.tree.map(lambda x, y: x - 1e-4 * y, p, g)
            return (p, opt), ()

        (p, _), _ = jax.lax.scan(body, (p, opt), None, length=steps)
        return p

    f = jax.jit(jax.vmap(one_run))
    t0 = time.perf_counter()
    compiled = f.lower(params, s, s2, a, r).compile()
    compile_s = time.perf_counter() - t0
    _block(compiled(params, s, s2, a, r))
    t = _median_time(lambda: compiled(params, s, s2, a, r), repeats)
    fl = update_flops(obs_dim, n_actions, hidden, batch)
    ups = runs * steps / t
    return {
        "runs": runs,
        "batch": batch,
        "adam": with_adam,
        "matmul_dtype": matmul_dtype or "float32",
        "updates_per_s": ups,
        "gflops": ups * fl.vbdsqn_per_update / 1e9,
        "compile_s": compile_s,
    }


def measure(quick: bool = False) -> dict:
    """Everything this module measures, as one dict (peers.py embeds it in its results)."""
    import jax

    out = {
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "loadavg_before": os.getloadavg(),
        "matmul": [],
        "flops": {b: asdict(update_flops(batch=b)) for b in (32, 64)},
        "mlp_update": [],
    }
    sizes = (1024,) if quick else (1024, 2048)
    for n in sizes:
        for dtype, acc in (("float32", False), ("bfloat16", True), ("bfloat16", False)):
            out["matmul"].append(
                {"n": n, "dtype": dtype, "accumulate": "float32" if acc else dtype,
                 "gflops": matmul_gflops(n, dtype, acc)}
            )
    for runs, batch, adam, mdt in (
        (20, 64, False, None),
        (20, 64, True, None),
        (30, 64, True, None),
        (30, 32, True, None),
        (30, 64, True, "bfloat16"),
    ):
        out["mlp_update"].append(
            vmapped_update_bench(runs=runs, batch=batch, with_adam=adam, matmul_dtype=mdt,
                                 steps=200 if quick else 500)
        )
    out["loadavg_after"] = os.getloadavg()
    f32 = [m["gflops"] for m in out["matmul"] if m["dtype"] == "float32"]
    out["roofline_f32_gflops"] = max(f32)
    out["roofline_bf16_gflops"] = max(m["gflops"] for m in out["matmul"] if m["accumulate"] == "float32" and m["dtype"] == "bfloat16")
    return out


def roofline_updates_per_s(gflops: float, batch: int, algorithm: str = "vbdsqn") -> float:
    fl = update_flops(batch=batch)
    per = fl.vbdsqn_per_update if algorithm == "vbdsqn" else fl.dqn_per_update
    return gflops * 1e9 / per


def to_markdown(r: dict) -> str:
    lines = [f"Roofline (jax {r['jax']}, load avg before {r['loadavg_before'][0]:.2f}, after {r['loadavg_after'][0]:.2f})", ""]
    lines += ["| matmul | dtype | accumulate | GFLOP/s |", "|---|---|---|---|"]
    for m in r["matmul"]:
        lines.append(f"| {m['n']}² | {m['dtype']} | {m['accumulate']} | {m['gflops']:.0f} |")
    lines += ["", "| batch | FLOPs/update DQN | FLOPs/update VBDSQN | f32 roofline updates/s (VBDSQN) |", "|---|---|---|---|"]
    for b, fl in r["flops"].items():
        lines.append(
            f"| {b} | {fl['dqn_per_update']:,} | {fl['vbdsqn_per_update']:,} | "
            f"{roofline_updates_per_s(r['roofline_f32_gflops'], int(b)):,.0f} |"
        )
    lines += ["", "| vmapped update microbenchmark | updates/s summed | GFLOP/s | fraction of f32 roofline |", "|---|---|---|---|"]
    for m in r["mlp_update"]:
        lines.append(
            f"| {m['runs']} runs × batch {m['batch']}, {'grad+Adam' if m['adam'] else 'grad only'}, {m['matmul_dtype']} matmuls "
            f"| {m['updates_per_s']:,.0f} | {m['gflops']:.1f} | {m['gflops'] / r['roofline_f32_gflops']:.2f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", help="write the results here as JSON")
    p.add_argument("--quick", action="store_true", help="fewer sizes and steps")
    args = p.parse_args(argv)
    r = measure(quick=args.quick)
    print(to_markdown(r))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
