"""Stable-Baselines3 DQN on gymnasium CartPole-v1, run by peers.py in a subprocess.

Same work as the JAX systems: 2x100 ReLU, Adam lr 1e-4, batch 32/64, buffer 10,000,
hard target copy every 300 env steps (tau=1), one gradient step per env step,
gradient-norm clip 10, DQN target. One warm-up `learn` fills the buffer past
learning starts (and warms torch); then `repeats` timed `learn` calls of `chunk` steps
continue the same run (reset_num_timesteps=False), each doing one update per step.
"""

from __future__ import annotations

import time

import _timing

A = _timing.args()

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402

torch.set_num_threads(A["threads"])


def main():
    t0 = time.perf_counter()
    env = gym.make("CartPole-v1", max_episode_steps=1000)
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=A["lr"],
        buffer_size=A["buffer_size"],
        learning_starts=A["learning_starts"],
        batch_size=A["batch"],
        tau=1.0,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=A["target_period"],
        exploration_fraction=1.0,
        exploration_initial_eps=0.5,
        exploration_final_eps=0.01,
        max_grad_norm=10.0,
        policy_kwargs=dict(net_arch=list(A["hidden"]), activation_fn=torch.nn.ReLU),
        device="cpu",
        seed=A.get("seed", 0),
        verbose=0,
    )
    setup_s = time.perf_counter() - t0
    load0 = _timing.loadavg()
    warm = _timing.timed(lambda: model.learn(A["learning_starts"] + A["warmup"], reset_num_timesteps=False), 1)
    cpu = []
    times = _timing.timed(lambda: model.learn(A["chunk"], reset_num_timesteps=False), A["repeats"], cpu)
    rec = {
        "system": f"sb3 ({A['threads']} thread{'s' if A['threads'] > 1 else ''})",
        "algorithm": "dqn",
        "runs": 1,
        "batch": A["batch"],
        "chunk": A["chunk"],
        "compile_s": setup_s,
        "warmup_s": warm[0],
        "loadavg": [load0, _timing.loadavg()],
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "global_step": int(model.num_timesteps),
        **_timing.summarize(times, A["chunk"], A["chunk"], cpu),
    }
    _timing.emit(rec)


main()
