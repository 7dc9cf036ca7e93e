"""LunarLander: 600 matched heuristic episodes, ours vs gymnasium, outcome by outcome.

    python benchmarks/lunar_lander_matched.py     # ~5 minutes on 2 cores

Fidelity check 2 at 6x its size, on fresh draws (keys fold_in(777, batch)): gymnasium
is fed our terrain, initial force and dispersion draws, both envs run gymnasium's
heuristic, and the script prints the (ours, gymnasium) outcome pairs (0 running,
1 landed asleep, 2 crashed, 3 out of bounds, 4 time limit) and every episode whose
outcome differs as (batch, index, ours, gymnasium, return ours, return gymnasium,
length ours, length gymnasium). Output of a run: results/lunar_lander_matched.txt.
"""

from __future__ import annotations

import collections

import jax
import numpy as np

from vbdsqn_jax.envs.lunar_lander import LunarLander
from vbdsqn_jax.envs.lunar_lander import reference as R


def main() -> int:
    roll = R.Rollout(LunarLander(), chunk=100)
    res = []
    for b in range(3):
        keys = jax.random.split(jax.random.fold_in(jax.random.key(777), b), 200)
        h, f, d = jax.vmap(lambda k: R.episode_draws(k, R.MAX_STEPS))(keys)
        ours = R.summarize_ours(roll.run(h, f, d, heuristic=True))
        for i in range(200):
            g = R.run_gymnasium(np.asarray(h[i]), np.asarray(f[i]), np.asarray(d[i]), "heuristic")
            o = ours[i]
            res.append((b, i, o.outcome, g.outcome, o.ret, g.ret, len(o.rewards), len(g.rewards)))
        print(b, flush=True)
    print(collections.Counter((r[2], r[3]) for r in res))
    for r in res:
        if r[2] != r[3]:
            print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
