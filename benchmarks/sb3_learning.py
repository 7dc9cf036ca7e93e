"""Stable-Baselines3 DQN learning CartPole-v1 under the paper's protocol, written as
one of our run directories, so that `python -m vbdsqn_jax.report.compare` scores it
with the same statistics as our runs.

    pip install -e ".[bench]"
    python benchmarks/sb3_learning.py --seeds 10 --total-steps 200000 --out docs/results/sb3-cartpole [--jobs 2]
    python -m vbdsqn_jax.report.compare docs/results/sb3-cartpole docs/results/cartpole-init/torch

SB3's DQN with the paper's hyper-parameters and our defaults where the paper is
silent: MLP 2 × 100 ReLU (SB3's torch initialisation, `init: torch` on our side),
Adam lr 1e-4 with β1 = 0.95, gradient-norm clip 10, γ 0.99, batch 32, buffer 10,000,
learning starts 1,000, hard target copy every 300 env steps, one update per step, ε
from 0.5 to 0.01 linearly over the run, gymnasium CartPole-v1 capped at 1,000 steps,
and the squared TD error as the loss (SB3 uses the Huber loss: this script's process
replaces `torch.nn.functional.smooth_l1_loss` with `mse_loss`, which is the only place
SB3's DQN calls it). Differences that remain, by SB3's design: SB3 acts uniformly at
random for the first `learning_starts` steps (we act ε-greedily from step 0), and its
ε is annealed per env step from the first step of `learn`.

Evaluation as in our sweep: 10 greedy episodes of the current network before
training, every 100 training episodes and at the end, on a separate env. Each seed
runs in its own process (`--jobs` at a time, one torch thread each) and is kept in
`OUT/seeds/` as it finishes, so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

EVAL_EVERY_EPISODES = 100
EVAL_EPISODES = 10
CAP = 1000


def train_seed(seed: int, total_steps: int, out: Path) -> None:
    """One SB3 run; writes out/seed{seed}.json with its evaluations and episodes."""
    import gymnasium as gym
    import torch
    import torch.nn.functional as F
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    F.smooth_l1_loss = F.mse_loss  # the paper's loss (SB3's DQN calls smooth_l1_loss once, in train)
    env = gym.make("CartPole-v1", max_episode_steps=CAP)
    eval_env = gym.make("CartPole-v1", max_episode_steps=CAP)
    model = DQN(
        "MlpPolicy", env, learning_rate=1e-4, buffer_size=10_000, learning_starts=1_000, batch_size=32, tau=1.0,
        gamma=0.99, train_freq=1, gradient_steps=1, target_update_interval=300, exploration_fraction=1.0,
        exploration_initial_eps=0.5, exploration_final_eps=0.01, max_grad_norm=10.0, seed=seed, device="cpu",
        policy_kwargs=dict(net_arch=[100, 100], activation_fn=torch.nn.ReLU, optimizer_kwargs=dict(betas=(0.95, 0.999))),
        verbose=0,
    )
    evaluations, episodes = [], []
    eval_seed = iter(range(10**6 * (seed + 1), 10**6 * (seed + 2)))

    def evaluate(schedule: str, episode: int, step: int) -> None:
        returns = []
        for _ in range(EVAL_EPISODES):
            obs, _ = eval_env.reset(seed=next(eval_seed))
            total, done = 0.0, False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = eval_env.step(int(action))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
        evaluations.append(dict(schedule=schedule, episode=episode, env_step=step, eval_returns=returns))

    class Hooks(BaseCallback):
        def __init__(self):
            super().__init__()
            self.episode, self.ret, self.length = 0, 0.0, 0

        def _on_step(self) -> bool:
            self.ret += float(self.locals["rewards"][0])
            self.length += 1
            if self.locals["dones"][0]:
                self.episode += 1
                episodes.append(dict(episode=self.episode, ret=self.ret, length=self.length, end_step=self.num_timesteps))
                self.ret, self.length = 0.0, 0
                if self.episode % EVAL_EVERY_EPISODES == 0:
                    evaluate("episode", self.episode, self.num_timesteps)
            return True

    evaluate("episode", 0, 0)
    hooks = Hooks()
    model.learn(total_steps, callback=hooks)
    evaluate("final", hooks.episode, total_steps)
    (out / f"seed{seed}.json").write_text(json.dumps(dict(total_steps=total_steps, evaluations=evaluations, episodes=episodes)))


def write_run_dir(out: Path, seeds: int, total_steps: int) -> None:
    """The per-seed files as a run directory (config.yaml and the three tables)."""
    import yaml

    from vbdsqn_jax.config import Config
    from vbdsqn_jax.rundir import COLUMNS, DIAGNOSTICS, EPISODES, EVALUATIONS

    config = Config(name="sb3-cartpole", env="CartPole-v1", algorithms=("dqn",), seeds=seeds, total_steps=total_steps,
                    init="torch", eval_every_episodes=EVAL_EVERY_EPISODES, eval_episodes=EVAL_EPISODES, devices=1)
    ev, ep = [], []
    for seed in range(seeds):
        data = json.loads((out / "seeds" / f"seed{seed}.json").read_text())
        if data["total_steps"] != total_steps:
            raise SystemExit(f"{out}/seeds/seed{seed}.json ran {data['total_steps']:,} steps, not {total_steps:,}; use another --out")
        base = dict(run=seed, algorithm="dqn", label="DQN", tau=np.nan, seed=seed)
        for e in data["evaluations"]:
            r = np.asarray(e["eval_returns"], float)
            ev.append({**base, "schedule": e["schedule"], "episode": e["episode"], "env_step": e["env_step"],
                       "eval_return": float(r.mean()), "eval_std": float(r.std()), "eval_returns": r})
        for e in data["episodes"]:
            ep.append({**base, "episode": e["episode"], "return": e["ret"], "length": e["length"], "end_step": e["end_step"]})
    (out / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
    pd.DataFrame(ev, columns=COLUMNS[EVALUATIONS]).to_parquet(out / EVALUATIONS, index=False)
    pd.DataFrame(ep, columns=COLUMNS[EPISODES]).to_parquet(out / EPISODES, index=False)
    pd.DataFrame(columns=COLUMNS[DIAGNOSTICS]).to_parquet(out / DIAGNOSTICS, index=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--total-steps", type=int, default=200_000)
    p.add_argument("--out", default="docs/results/sb3-cartpole")
    p.add_argument("--jobs", type=int, default=2, help="seeds trained at once, one process and one torch thread each")
    p.add_argument("--seed", type=int, help=argparse.SUPPRESS)  # internal: train this seed in this process
    a = p.parse_args()
    out = Path(a.out)
    (out / "seeds").mkdir(parents=True, exist_ok=True)
    if a.seed is not None:
        train_seed(a.seed, a.total_steps, out / "seeds")
        return
    todo = [s for s in range(a.seeds) if not (out / "seeds" / f"seed{s}.json").is_file()]

    def run(seed: int) -> None:
        cmd = [sys.executable, __file__, "--seed", str(seed), "--total-steps", str(a.total_steps), "--out", str(out)]
        subprocess.run(cmd, check=True)
        print(f"seed {seed} done", flush=True)

    with ThreadPoolExecutor(max_workers=a.jobs) as pool:
        list(pool.map(run, todo))
    write_run_dir(out, a.seeds, a.total_steps)
    print(f"run directory: {out}")


if __name__ == "__main__":
    main()
