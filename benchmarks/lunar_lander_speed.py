"""LunarLander speed and fidelity report.

    python benchmarks/lunar_lander_speed.py                # speed table + fidelity
    python benchmarks/lunar_lander_speed.py --no-fidelity  # speed only
    python benchmarks/lunar_lander_speed.py --backends native jax --envs 1 64 1024 --no-fidelity \
        --out benchmarks/results/lunar_native.json        # the native step against the JAX port

Speed: steps/s of `jax.vmap(env.step)` (gymnax step with auto-reset, random actions,
at least 100 steps and 100k env steps inside one `lax.scan` per call) for 64, 256 and
1024 environments on one XLA CPU device and split over two (`pmap`, one device per
core), timed after a 300-step warm-up so the batch mixes flying, touching, crashing
and restarting landers; median of 3 timed scans, compile time apart. Each backend
(`--backends`: native, the C++ step through XLA FFI; jax, the JAX port) is timed in
the same process; the JAX port on two devices only, as the baseline. gymnasium's single-env Box2D speed is
measured in the same run, before (median of 3) and after ours. The machine's load
average is printed with every number: on a shared machine other processes take
cores and every figure moves.

Fidelity, per iteration setting (the checks of tests/envs/test_lunar_lander.py,
reported here, asserted there):
1. free flight, 20 seeds, random actions: max |obs difference| over contact-free steps;
2. 100 matched heuristic episodes: outcome agreement, median |return difference|;
3. 200 independent episodes a side: heuristic and random mean returns.
Results are written to benchmarks/results/lunar_lander.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# Two XLA CPU devices, one per core, must be requested before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

from _timing import write_json  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from vbdsqn_jax.devices import cpu_kind  # noqa: E402
from vbdsqn_jax.envs.lunar_lander import LunarLander  # noqa: E402
from vbdsqn_jax.envs.lunar_lander import reference as R  # noqa: E402


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def gymnasium_speed(steps: int) -> float:
    from gymnasium.envs.box2d.lunar_lander import LunarLander as GymLander

    env = GymLander()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, _, _ = env.step(int(rng.integers(4)))
        if term:
            env.reset()
    return steps / (time.perf_counter() - t)


def random_rollout(env, n: int, steps: int):
    """`run(state, key) -> (state, reward sum)`: `steps` batched steps of `n` envs
    (`jax.vmap(env.step)`, auto-reset) with uniformly random actions, in one `lax.scan`."""
    params = env.default_params

    def run(state, key):
        def body(st, k):
            k1, k2 = jax.random.split(k)
            a = jax.random.randint(k2, (n,), 0, 4)
            _, st, r, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k1, n), st, a, params
            )
            return st, r.sum()

        state, rs = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, rs.sum()

    return run


def ours_speed(env, n_envs: int, steps: int, devices: int = 1, warmup: int = 300,
               repeats: int = 3) -> dict:
    """steps/s of `jax.vmap(env.step)` (auto-reset, random actions) on `devices` XLA
    CPU devices, timed after `warmup` steps so that the batch mixes flying, touching,
    crashing and restarting landers; median of `repeats` timed scans."""
    params = env.default_params
    n = n_envs // devices
    run = random_rollout(env, n, steps)

    def reset(key):
        return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, n), params)[1]

    keys = lambda seed: jax.random.split(jax.random.key(seed), devices)  # noqa: E731
    run_p, reset_p = jax.pmap(run), jax.pmap(reset)
    t = time.perf_counter()
    state = reset_p(keys(0))
    state, _ = jax.block_until_ready(run_p(state, keys(1)))  # compiles
    compile_s = time.perf_counter() - t
    for i in range(max(0, warmup // steps - 1)):
        state, _ = jax.block_until_ready(run_p(state, keys(2 + i)))
    walls, cpus = [], []
    for r in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        state, _ = jax.block_until_ready(run_p(state, keys(100 + r)))
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    wall = float(np.median(walls))
    return dict(envs=n_envs, devices=devices, steps_per_s=n_envs * steps / wall,
                steps_per_s_min=n_envs * steps / max(walls), steps_per_s_max=n_envs * steps / min(walls),
                compile_s=compile_s, run_s=wall, cpu_s=float(np.median(cpus)), load=load())


def fidelity(env, gym_cache: dict) -> dict:
    """The fidelity checks 1-3 for one env setting (same draws as the tests)."""
    roll = R.Rollout(env, chunk=100)
    res = {}
    # 1. free flight
    keys = jax.random.split(jax.random.key(11), 200)
    h, f, d = jax.vmap(lambda k: R.episode_draws(k, R.MAX_STEPS))(keys)
    acts = jax.random.randint(jax.random.key(12), (200, R.MAX_STEPS), 0, 4)
    ours_r = R.summarize_ours(roll.run(h, f, d, acts, heuristic=False))
    worst = 0.0
    for i in range(20):
        g = gym_cache.setdefault(("free", i), R.run_gymnasium(
            np.asarray(h[i]), np.asarray(f[i]), np.asarray(d[i]), np.asarray(acts[i]), 100))
        o = ours_r[i]
        lim = min([101, len(g.obs), len(o.obs)] + [c for c in (g.contact_step, o.contact_step) if c > 0])
        worst = max(worst, float(np.abs(g.obs[:lim] - o.obs[:lim]).max()))
    res["free_flight_max_obs_diff"] = worst
    # 2. matched heuristic
    keys = jax.random.split(jax.random.key(21), 200)
    h, f, d = jax.vmap(lambda k: R.episode_draws(k, R.MAX_STEPS))(keys)
    ours_h = R.summarize_ours(roll.run(h, f, d, heuristic=True))
    agree, diffs = 0, []
    for i in range(100):
        g = gym_cache.setdefault(("matched", i), R.run_gymnasium(
            np.asarray(h[i]), np.asarray(f[i]), np.asarray(d[i]), "heuristic"))
        agree += g.outcome == ours_h[i].outcome
        diffs.append(abs(g.ret - ours_h[i].ret))
    res["matched_outcome_agree_of_100"] = int(agree)
    res["matched_median_abs_return_diff"] = float(np.median(diffs))
    # 3. in distribution
    if "heur" not in gym_cache:
        gym_cache["heur"] = [R.run_gymnasium_seeded(10_000 + i, "heuristic").ret for i in range(200)]
        rng = np.random.default_rng(7)
        gym_cache["rand"] = [R.run_gymnasium_seeded(20_000 + i, "random", rng).ret for i in range(200)]
    for name, ours, theirs in (("heuristic", ours_h, gym_cache["heur"]), ("random", ours_r, gym_cache["rand"])):
        r_o = np.array([e.ret for e in ours])
        r_g = np.array(theirs)
        _, se = R.mean_difference(r_o, r_g)
        res[f"{name}_mean_return_ours"] = float(r_o.mean())
        res[f"{name}_mean_return_gymnasium"] = float(r_g.mean())
        res[f"{name}_mean_diff_se"] = se
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100, help="steps per timed scan")
    ap.add_argument("--envs", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--reduced", type=str, nargs="*", default=[],
                    help="reduced velocity,position iteration settings")
    ap.add_argument("--no-fidelity", action="store_true")
    ap.add_argument("--backends", nargs="+", default=["jax"], choices=["native", "jax"],
                    help="LunarLander backends to time (and check, for fidelity)")
    ap.add_argument("--out", default="benchmarks/results/lunar_lander.json")
    args = ap.parse_args(argv)
    settings = [(180, 60)] + [tuple(int(x) for x in s.split(",")) for s in args.reduced]
    report = dict(jax=jax.__version__, devices=[str(d) for d in jax.devices()], speed=[], fidelity={})

    gs = [gymnasium_speed(20_000) for _ in range(3)]
    g = float(np.median(gs))
    report["gymnasium_steps_per_s"] = g
    report["gymnasium_steps_per_s_runs"] = gs
    print(f"gymnasium LunarLander-v3, 1 env, random actions: {g:,.0f} steps/s "
          f"(median of {[round(x) for x in gs]}, {load()})", flush=True)
    n_dev = min(2, len(jax.devices()))
    report["cpu"] = cpu_kind()
    print(f"CPU: {report['cpu']}", flush=True)
    for backend in args.backends:
        for vi, pi in settings:
            env = LunarLander(vi, pi, backend=backend)
            counts = args.envs if (vi, pi) == (180, 60) else [1024]
            for n in counts:
                # The JAX port is the baseline: two devices only (its compiles take minutes).
                for d in sorted({1, n_dev}) if backend == "native" else [n_dev]:
                    if n % d:
                        continue
                    steps = max(args.steps, 100_000 // n)
                    r = dict(backend=backend, iterations=f"{vi}/{pi}", **ours_speed(env, n, steps, devices=d))
                    r["vs_gymnasium"] = r["steps_per_s"] / g
                    report["speed"].append(r)
                    print(f"{backend} {vi}/{pi}: {n:5d} envs, {d} device(s): {r['steps_per_s']:10,.0f} steps/s "
                          f"= {r['vs_gymnasium']:.2f}x gymnasium (min-max {r['steps_per_s_min']:,.0f}-"
                          f"{r['steps_per_s_max']:,.0f}; compile {r['compile_s']:.0f}s, run {r['run_s']:.2f}s, "
                          f"cpu {r['cpu_s']:.2f}s, {r['load']})", flush=True)
    g_after = gymnasium_speed(20_000)
    report["gymnasium_steps_per_s_after"] = g_after
    print(f"gymnasium again after ours: {g_after:,.0f} steps/s ({load()})", flush=True)
    if not args.no_fidelity:
        cache = {}
        for backend in args.backends:
            for vi, pi in settings:
                t = time.perf_counter()
                res = fidelity(LunarLander(vi, pi, backend=backend), cache)
                report["fidelity"][f"{backend} {vi}/{pi}"] = res
                print(f"fidelity {backend} {vi}/{pi} ({time.perf_counter() - t:.0f}s): " + json.dumps(res), flush=True)
    write_json(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
