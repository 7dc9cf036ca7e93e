"""`python -m vbdsqn_jax.evaluate RUN_DIR [--gymnasium]`: re-score a run's final policies.

Every run's final Q-network (the run directory's `policies.npz`, or the parameters in
its checkpoint) plays `--episodes` episodes with the run's evaluation policy (greedy,
or ε-greedy with `eval_epsilon`) in our JAX environment and, with `--gymnasium`, in
the gymnasium environment that environment reproduces (CartPole-v1 and MountainCar-v0
with our episode caps, LunarLander on gymnasium's Box2D `LunarLander-v3`). Both
scores of each run go to `RUN_DIR/rescored.csv`; the printed table compares them per
algorithm and τ with a paired t-test over runs: the same networks, two simulators.

    python -m vbdsqn_jax.evaluate docs/results/lunar-paper --gymnasium
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats as scipy_stats
from tabulate import tabulate

from vbdsqn_jax import envs, lanes
from vbdsqn_jax.config import ALGORITHMS, Config, ConfigError, load
from vbdsqn_jax.rundir import CONFIG, RunDirError, load_policies
from vbdsqn_jax.agent import epsilon_greedy
from vbdsqn_jax.runs import run_specs

Layers = list[tuple[np.ndarray, np.ndarray]]  # (kernel [run, in, out], bias [run, out])
GYMNASIUM_IDS = {"CartPole-v1": "CartPole-v1", "MountainCar-v0": "MountainCar-v0",
                 "LunarLander-v2": "LunarLander-v3", "LunarLander-v3": "LunarLander-v3"}
RESCORED = "rescored.csv"
EXIT_USAGE = 2


class UsageError(Exception):
    """A mistake on the command line; the message is one sentence."""


def _q_values(layers, obs):
    """The Q-network's forward pass: layers [(kernel [in, out], bias [out])], obs
    [..., in] -> [..., A] (ReLU between layers, as `networks.QNetwork`)."""
    x = obs
    for i, (kernel, bias) in enumerate(layers):
        x = x @ kernel + bias
        if i < len(layers) - 1:
            x = jnp.maximum(x, 0) if isinstance(x, jax.Array) else np.maximum(x, 0)
    return x


def jax_returns(config: Config, layers: Layers, episodes: int, seed: int = 0) -> np.ndarray:
    """Returns f32 [run, episodes] of the policies in our JAX environment.

    All runs' episodes are one pool of lanes; only running episodes step the env.
    """
    env, env_params = envs.make(config.env, config.episode_cap, config.backend)
    n_runs = layers[0][0].shape[0]
    n = n_runs * episodes
    eps = config.eval_epsilon
    jlayers = [(jnp.asarray(k), jnp.asarray(b)) for k, b in layers]

    @jax.jit
    def play(key):
        k_reset, key = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), env_params)

        def step(k, s, a):
            obs, s, r, term, trunc, _ = env.step(k, s, a, env_params)
            return obs, s, r.astype(jnp.float32), term | trunc

        def body(carry):
            obs, state, key, alive, ret = carry
            key, k_act, k_env = jax.random.split(key, 3)
            q = jax.vmap(_q_values)(jlayers, obs.reshape(n_runs, episodes, -1).astype(jnp.float32))
            action = epsilon_greedy(k_act, q.reshape(n, -1), eps)
            stay = (obs, state, jnp.zeros((n,), jnp.float32), ~alive)
            obs, state, r, done = lanes.where_lanes(alive, step, (jax.random.split(k_env, n), state, action), stay)
            return obs, state, key, alive & ~done, ret + jnp.where(alive, r, 0.0)

        carry = (obs, state, key, jnp.ones((n,), bool), jnp.zeros((n,), jnp.float32))
        return jax.lax.while_loop(lambda c: jnp.any(c[3]), body, carry)[4]

    return np.asarray(play(jax.random.key(seed))).reshape(n_runs, episodes)


def gymnasium_returns(config: Config, layers: Layers, episodes: int, seed: int = 0) -> np.ndarray:
    """Returns f64 [run, episodes] of the policies in gymnasium's environment, with our
    episode cap. Episode e of run r is seeded seed + r * episodes + e."""
    try:
        import gymnasium
    except ImportError:
        raise UsageError('gymnasium is not installed; pip install -e ".[gymnasium]" to score in it') from None
    env_id = GYMNASIUM_IDS.get(config.env)
    if env_id is None:
        raise UsageError(f"{config.env} has no gymnasium counterpart; gymnasium scoring knows {', '.join(GYMNASIUM_IDS)}")
    _, env_params = envs.make(config.env, config.episode_cap)
    cap = int(env_params.max_steps_in_episode)
    vec = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make(env_id, max_episode_steps=cap) for _ in range(episodes)]
    )
    rng = np.random.default_rng(seed)
    n_runs = layers[0][0].shape[0]
    out = np.zeros((n_runs, episodes))
    try:
        for run in range(n_runs):
            net = [(k[run], b[run]) for k, b in layers]
            obs, _ = vec.reset(seed=[seed + run * episodes + e for e in range(episodes)])
            alive = np.ones(episodes, bool)
            while alive.any():
                q = _q_values(net, np.asarray(obs, np.float32))
                explore = rng.random(episodes) < config.eval_epsilon
                action = np.where(explore, rng.integers(0, q.shape[-1], episodes), q.argmax(-1))
                obs, reward, terminated, truncated, _ = vec.step(action)
                out[run] += np.where(alive, reward, 0.0)
                alive &= ~(terminated | truncated)
    finally:
        vec.close()
    return out


def _policies(run_dir: Path, config: Config) -> Layers:
    layers = load_policies(run_dir)
    if layers is not None:
        return layers
    ckpt = run_dir / "checkpoint.npz"
    if not ckpt.is_file():
        raise UsageError(f"{run_dir} has neither policies.npz nor checkpoint.npz, so there are no networks to score")
    from vbdsqn_jax import checkpoint
    from vbdsqn_jax.sweep import _with_devices, final_policies

    return final_policies(checkpoint.restore(ckpt, _with_devices(config)))


def rescore(run_dir: Path, episodes: int, gymnasium: bool, seed: int = 0) -> pd.DataFrame:
    """One row per run: its identity and the mean / std return in each environment."""
    if not (run_dir / CONFIG).is_file():
        raise UsageError(f"{run_dir} is not a run directory (it has no {CONFIG})")
    config = load(run_dir / CONFIG)
    try:
        envs.resolve_backend(config.env, config.backend)
    except ValueError as err:
        raise UsageError(f"{run_dir / CONFIG} asks for it: {err}") from None
    layers = _policies(run_dir, config)
    runs = run_specs(config)
    if len(runs) != layers[0][0].shape[0]:
        raise UsageError(f"{run_dir}: policies.npz holds {layers[0][0].shape[0]} networks but the config has {len(runs)} runs")
    table = pd.DataFrame({
        "run": [r.index for r in runs],
        "algorithm": [r.algorithm for r in runs],
        "label": [ALGORITHMS[r.algorithm].label for r in runs],
        "tau": [r.tau for r in runs],
        "seed": [r.seed for r in runs],
        "episodes": episodes,
    })
    ours = jax_returns(config, layers, episodes, seed)
    table["jax_mean"], table["jax_std"] = ours.mean(1), ours.std(1)
    if gymnasium:
        theirs = gymnasium_returns(config, layers, episodes, seed)
        table["gymnasium_mean"], table["gymnasium_std"] = theirs.mean(1), theirs.std(1)
    return table


def summary(table: pd.DataFrame) -> str:
    """Per algorithm and τ: mean ± std over runs in each environment and, with both,
    the paired difference and its two-sided p-value."""
    rows = []
    both = "gymnasium_mean" in table
    spread = lambda x: f"{x.mean():.1f} ± {x.std(ddof=1) if len(x) > 1 else 0.0:.1f}"  # noqa: E731
    for (label, tau), g in table.groupby(["label", "tau"], sort=False, dropna=False):
        name = label if pd.isna(tau) else f"{label} τ={tau:g}"
        row = {"algorithm": name, "runs": len(g), "JAX env": spread(g.jax_mean)}
        if both:
            d = g.gymnasium_mean - g.jax_mean
            row["gymnasium"] = spread(g.gymnasium_mean)
            row["gymnasium − JAX"] = f"{d.mean():+.1f}"
            testable = len(g) > 1 and d.std() > 0
            row["paired p"] = f"{scipy_stats.ttest_rel(g.gymnasium_mean, g.jax_mean).pvalue:.2f}" if testable else "–"
        rows.append(row)
    return tabulate(rows, headers="keys", tablefmt="github")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vbdsqn_jax.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a run directory written by the sweep")
    p.add_argument("--episodes", type=int, default=50, help="episodes per run and environment (default 50)")
    p.add_argument("--gymnasium", action="store_true", help="also score in the gymnasium environment")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes (default 0)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.episodes < 1:
            raise UsageError(f"--episodes is {args.episodes}, but it must be at least 1")
        run_dir = Path(args.run_dir)
        table = rescore(run_dir, args.episodes, args.gymnasium, args.seed)
    except (UsageError, ConfigError, RunDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    table.to_csv(run_dir / RESCORED, index=False)
    print(f"{run_dir}: final networks, {args.episodes} episodes per run and environment")
    print(summary(table))
    print(f"per run: {run_dir / RESCORED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
