"""Does the JAX port's batched LunarLander step give every episode the per-episode
step's bits, on draws other than the slow test's? A program like that of
`tests/envs/test_lunar_lander.py::test_every_episode_gets_the_per_episode_steps_bits_in_a_batch_and_in_any_wave[jax]`
(48 worlds, 250 steps, every draw from one key argument, here split over the lanes
rather than folded in by lane index), run for several keys:
prints how many of the rollout's values differ between `jax.vmap(env.step)` (the
batched step) and the vmapped gymnax `Environment.step` (the per-episode one).

    python benchmarks/lunar_batched_vs_plain.py --keys 0-11 [--backend native]
"""

import argparse
import time

import jax

jax.config.update("jax_num_cpu_devices", 2)

import numpy as np  # noqa: E402
from gymnax.environments.environment import Environment  # noqa: E402

from vbdsqn_jax.envs.lunar_lander import make_lunar_lander  # noqa: E402


def rollouts(backend: str, n: int, steps: int):
    env = make_lunar_lander(backend)
    params = env.default_params

    def roll(step_fn):
        @jax.jit
        def run(key):
            _, st = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, n), params)

            def body(st, k):
                k1, k2 = jax.random.split(k)
                a = jax.random.randint(k2, (n,), 0, 4)
                out = jax.vmap(step_fn, in_axes=(0, 0, 0, None))(jax.random.split(k1, n), st, a, params)
                return out[1], (out[0], out[2], out[3], out[4], out[1].world.leg_contact)

            return jax.lax.scan(body, st, jax.random.split(key, steps))

        return run

    return roll(env.step), roll(lambda *a: Environment.step(env, *a))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keys", default="0-11", help="a range a-b of PRNG keys")
    p.add_argument("--backend", default="jax", choices=("jax", "native"))
    p.add_argument("--worlds", type=int, default=48)
    p.add_argument("--steps", type=int, default=250)
    args = p.parse_args()
    lo, hi = map(int, args.keys.split("-"))
    batched, plain = rollouts(args.backend, args.worlds, args.steps)
    for k in range(lo, hi + 1):
        start = time.time()
        x, y = batched(jax.random.key(k)), plain(jax.random.key(k))
        leaves = list(zip(jax.tree.leaves(x), jax.tree.leaves(y)))
        differ = sum(int(np.sum(np.asarray(u) != np.asarray(v))) for u, v in leaves)
        worst = max(float(np.max(np.abs(np.asarray(u, float) - np.asarray(v, float)))) for u, v in leaves)
        total = sum(np.asarray(u).size for u, _ in leaves)
        print(f"key {k}: {differ} of {total} values differ (largest difference {worst:.2g}; {time.time() - start:.0f} s)",
              flush=True)


if __name__ == "__main__":
    main()
