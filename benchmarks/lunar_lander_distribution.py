"""LunarLander check 3 (in distribution) with enough episodes to resolve +-5.

    python benchmarks/lunar_lander_distribution.py              # 2000 episodes a side
    python benchmarks/lunar_lander_distribution.py --episodes 400

Fidelity check 3 compares mean returns over 200 independent episodes a side; returns
have a standard deviation near 100, so the difference of two such means has a standard
error near 10 and +-5 cannot be resolved there. This script runs the same comparison
(our env from our own draws, gymnasium from `reset(seed=...)`, gymnasium's heuristic
and a uniform random policy) with many more episodes, and reports the difference of
means with its standard error and 95% confidence interval, Welch's t-test, and the
outcome frequencies (landed asleep / crashed / out of bounds / time limit) of both
sides with a chi-square test. Default fidelity (180/60 iterations). Writes
benchmarks/results/lunar_lander_distribution.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
from scipy import stats

from vbdsqn_jax.envs.lunar_lander import LunarLander
from vbdsqn_jax.envs.lunar_lander import env as E
from vbdsqn_jax.envs.lunar_lander import reference as R

OUTCOMES = {E.OUTCOME_LANDED: "landed", E.OUTCOME_CRASHED: "crashed",
            E.OUTCOME_OUT_OF_BOUNDS: "out_of_bounds", R.OUTCOME_TIME_LIMIT: "time_limit"}


def ours(policy: str, n: int, batch: int, seed: int) -> list[R.Episode]:
    roll = R.Rollout(LunarLander(), chunk=100)
    eps = []
    for b in range(0, n, batch):
        key = jax.random.fold_in(jax.random.key(seed), b)
        k_draw, k_act = jax.random.split(key)
        h, f, d = jax.vmap(lambda k: R.episode_draws(k, R.MAX_STEPS))(jax.random.split(k_draw, batch))
        acts = jax.random.randint(k_act, (batch, R.MAX_STEPS), 0, 4)
        out = roll.run(h, f, d, acts, heuristic=policy == "heuristic")
        eps += R.summarize_ours(out)
        print(f"  ours {policy}: {len(eps)}/{n} episodes", flush=True)
    return eps[:n]


def gymnasium(policy: str, n: int, seed: int) -> list[R.Episode]:
    rng = np.random.default_rng(seed)
    return [R.run_gymnasium_seeded(seed * 1_000_000 + i, policy, rng) for i in range(n)]


def compare(o: list[R.Episode], g: list[R.Episode]) -> dict:
    r_o, r_g = np.array([e.ret for e in o]), np.array([e.ret for e in g])
    diff, se = R.mean_difference(r_o, r_g)
    welch = stats.ttest_ind(r_o, r_g, equal_var=False)
    counts = np.array([[sum(e.outcome == k for e in side) for k in OUTCOMES] for side in (o, g)])
    keep = counts.sum(0) > 0
    chi2 = stats.chi2_contingency(counts[:, keep])
    return {
        "episodes": [len(o), len(g)],
        "mean_ours": float(r_o.mean()), "mean_gymnasium": float(r_g.mean()),
        "std_ours": float(r_o.std(ddof=1)), "std_gymnasium": float(r_g.std(ddof=1)),
        "diff": float(diff), "se": se, "ci95": [float(diff - 1.96 * se), float(diff + 1.96 * se)],
        "welch_p": float(welch.pvalue),
        "outcomes_ours": dict(zip(OUTCOMES.values(), counts[0].tolist())),
        "outcomes_gymnasium": dict(zip(OUTCOMES.values(), counts[1].tolist())),
        "outcomes_chi2_p": float(chi2.pvalue),
        "mean_length_ours": float(np.mean([len(e.rewards) for e in o])),
        "mean_length_gymnasium": float(np.mean([len(e.rewards) for e in g])),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=2000, help="episodes a side, per policy")
    ap.add_argument("--batch", type=int, default=200, help="our episodes per compiled rollout")
    ap.add_argument("--out", default="benchmarks/results/lunar_lander_distribution.json")
    a = ap.parse_args(argv)
    res = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "load_before": os.getloadavg(),
           "jax": jax.__version__, "iterations": [180, 60]}
    for i, policy in enumerate(("heuristic", "random")):
        t = time.perf_counter()
        o = ours(policy, a.episodes, a.batch, seed=100 + i)
        g = gymnasium(policy, a.episodes, seed=200 + i)
        res[policy] = {**compare(o, g), "seconds": time.perf_counter() - t}
        c = res[policy]
        print(f"{policy}: ours {c['mean_ours']:.2f} gymnasium {c['mean_gymnasium']:.2f} "
              f"diff {c['diff']:+.2f} (s.e. {c['se']:.2f}, 95% CI {c['ci95'][0]:+.2f}..{c['ci95'][1]:+.2f}, "
              f"Welch p {c['welch_p']:.3f}); outcomes ours {c['outcomes_ours']} "
              f"gymnasium {c['outcomes_gymnasium']} (chi-square p {c['outcomes_chi2_p']:.3f})", flush=True)
    res["load_after"] = os.getloadavg()
    with open(a.out, "w") as fh:
        json.dump(res, fh, indent=1)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
