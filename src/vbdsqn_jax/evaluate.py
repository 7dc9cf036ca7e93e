"""`python -m vbdsqn_jax.evaluate RUN_DIR [--gymnasium]`: re-score a run's final policies.

Every run's final Q-network (the run directory's `policies.npz`, or the parameters in
its checkpoint) plays `--episodes` episodes with the run's evaluation policy (greedy,
or ε-greedy with `eval_epsilon`) in our JAX environment and, with `--gymnasium`, in
the gymnasium environment that environment reproduces (CartPole-v1 and MountainCar-v0
with our episode caps, LunarLander on gymnasium's Box2D `LunarLander-v3`). Both
scores of each run go to `RUN_DIR/rescored.csv` (or `--out FILE`, which a read-only
run directory needs); the printed table compares them per
algorithm and τ with a paired t-test over runs: the same networks, two simulators.
The JAX side is the trainer's own evaluation: by default each run's own keys, so it
replays the run's final in-training evaluation exactly.

    python -m vbdsqn_jax.evaluate docs/results/lunar-paper --gymnasium
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats as scipy_stats
from tabulate import tabulate

from vbdsqn_jax import envs, evaluation
from vbdsqn_jax.checkpoint import CheckpointError
from vbdsqn_jax.cli import EXIT_USAGE, UsageError
from vbdsqn_jax.config import Config, ConfigError
from vbdsqn_jax.devices import TRAINER_COMPILER_OPTIONS, with_devices
from vbdsqn_jax.files import EXIT_WRITE_FAILED, WriteError, atomic_write, make_dirs, writable
from vbdsqn_jax.rundir import CONFIG, RESCORED, RunDir, RunDirError
from vbdsqn_jax.runs import identity_columns, make_hparams, run_specs
from vbdsqn_jax.train import Program, Static, run_keys

def _program(config: Config, episodes: int) -> Program:
    """The run's program, shaped for one snapshot per run and `episodes` episodes."""
    return Program(dataclasses.replace(Static.from_config(config), eval_episodes=episodes, eval_slots=1))


def jax_returns(config: Config, params, episodes: int, seed: int | None = None) -> np.ndarray:
    """Returns f32 [run, episodes] of the runs' policies in our JAX environment.

    params: the runs' Q-network parameters (leaves [run, ...], as `RunDir.policies` reads them).
    The episodes are played by the trainer's own evaluation (`evaluation.evaluate`, one
    snapshot per run taken at the final env step) with each run's evaluation policy.
    With `seed` None they use each run's own evaluation keys, so with `episodes`
    equal to the config's `eval_episodes` they are the episodes of the run's final
    in-training evaluation, bit for bit; an integer seed plays fresh episodes.
    """
    program = _program(config, episodes)
    runs = run_specs(config)
    hparams = make_hparams(config, runs)
    n = len(runs)
    if seed is None:
        eval_key = jax.vmap(lambda hp: run_keys(hp)[3])(hparams)
    else:
        eval_key = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.key(seed), jnp.arange(n))
    slots = evaluation.final_snapshots(params, config.total_steps)
    # Compiled as the trainer's programs are, so it replays their evaluation bit for bit.
    evaluate = jax.jit(program.evaluate, compiler_options=TRAINER_COMPILER_OPTIONS)
    return np.asarray(evaluate(slots, eval_key, hparams))[:, 0]


def gymnasium_returns(config: Config, params, episodes: int, seed: int = 0) -> np.ndarray:
    """Returns f64 [run, episodes] of the runs' policies (params leaves [run, ...]) in
    gymnasium's environment, with our episode cap. Episode e of run r is seeded
    seed + r * episodes + e; the Q-values come from the same network as in training."""
    try:
        import gymnasium
    except ImportError:
        raise UsageError('gymnasium is not installed; pip install -e ".[gymnasium]" to score in it') from None
    env_id = envs.spec(config.env).gymnasium_id
    if env_id is None:
        known = ", ".join(s.name for s in envs.specs() if s.gymnasium_id)
        raise UsageError(f"{config.env} has no gymnasium counterpart; gymnasium scoring knows {known}")
    _, env_params = envs.make(config.env, config.episode_cap)
    cap = int(env_params.max_steps_in_episode)
    q_values = jax.jit(_program(config, episodes).agent.q_values)
    vec = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make(env_id, max_episode_steps=cap) for _ in range(episodes)]
    )
    rng = np.random.default_rng(seed)
    n_runs = jax.tree.leaves(params)[0].shape[0]
    out = np.zeros((n_runs, episodes))
    try:
        for run in range(n_runs):
            net = jax.tree.map(lambda p: jnp.asarray(p[run]), params)
            obs, _ = vec.reset(seed=[seed + run * episodes + e for e in range(episodes)])
            alive = np.ones(episodes, bool)
            while alive.any():
                q = np.asarray(q_values(net, jnp.asarray(obs, jnp.float32)))
                explore = rng.random(episodes) < config.eval_epsilon
                action = np.where(explore, rng.integers(0, q.shape[-1], episodes), q.argmax(-1))
                obs, reward, terminated, truncated, _ = vec.step(action)
                out[run] += np.where(alive, reward, 0.0)
                alive &= ~(terminated | truncated)
    finally:
        vec.close()
    return out


def _policies(run_dir: RunDir, config: Config):
    """The final networks of a finished run, or of an unfinished one its checkpoint's."""
    params = run_dir.policies()
    if params is not None:
        return params
    if not run_dir.checkpoint_file.is_file():
        raise UsageError(f"{run_dir} has neither policies.npz nor checkpoint.npz, so there are no networks to score")
    from vbdsqn_jax.runner import Runner

    # Read only: no fallback to the previous checkpoint, which would move files aside.
    return Runner.restore(run_dir.checkpoint_file, with_devices(config)).final_params()


def rescore(run_dir: Path, episodes: int | None, gymnasium: bool, seed: int | None = None) -> pd.DataFrame:
    """One row per run: its identity and the mean / std return in each environment.

    episodes None: the run's eval_episodes. seed None: the JAX side plays each run's
    own evaluation episodes (`jax_returns`) and gymnasium's are seeded from 0."""
    run_dir = RunDir(run_dir)
    config = run_dir.config()
    try:
        envs.resolve_backend(config.env, config.backend)
    except ValueError as err:
        raise UsageError(f"{run_dir / CONFIG} asks for it: {err}") from None
    episodes = config.eval_episodes if episodes is None else episodes
    params = _policies(run_dir, config)
    runs = run_specs(config)
    held = jax.tree.leaves(params)[0].shape[0]
    if len(runs) != held:
        raise UsageError(f"{run_dir}: policies.npz holds {held} networks but the config has {len(runs)} runs")
    table = pd.DataFrame(identity_columns(runs, np.arange(len(runs))))
    table["episodes"] = episodes
    ours = jax_returns(config, params, episodes, seed)
    table["jax_mean"], table["jax_std"] = ours.mean(1), ours.std(1)
    if gymnasium:
        theirs = gymnasium_returns(config, params, episodes, 0 if seed is None else seed)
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
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes per run and environment (default: the run's eval_episodes)")
    p.add_argument("--gymnasium", action="store_true", help="also score in the gymnasium environment")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of fresh evaluation episodes (default: each run's own evaluation keys, so the JAX side "
                        "replays the run's final in-training evaluation when --episodes is its eval_episodes; "
                        "gymnasium's episodes are seeded from 0)")
    p.add_argument("--out", default=None, help=f"where to write the per-run scores (default: RUN_DIR/{RESCORED})")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.episodes is not None and args.episodes < 1:
            raise UsageError(f"--episodes is {args.episodes}, but it must be at least 1")
        run_dir = Path(args.run_dir)
        out = Path(args.out) if args.out else run_dir / RESCORED
        if not writable(out.parent):  # before minutes of re-scoring, not after
            raise UsageError(f"{out.parent} is not writable, so {out.name} cannot be written there; "
                             "give --out FILE in a writable place")
        table = rescore(run_dir, args.episodes, args.gymnasium, args.seed)
        make_dirs(out.parent)
        atomic_write(out, lambda p: table.to_csv(p, index=False))
    except (UsageError, ConfigError, RunDirError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except WriteError as err:
        print(f"error: {err}; nothing else was written: {err.remedy} and re-score again", file=sys.stderr)
        return EXIT_WRITE_FAILED
    print(f"{run_dir}: final networks, {int(table.episodes.iloc[0])} episodes per run and environment")
    print(summary(table))
    print(f"per run: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
